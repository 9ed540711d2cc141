"""The frozen data of an episode and of one of its frames.

`Episode` is built once at reset: the scene, its detections and the scene's `SceneTruth` (the
protocol frames, the ground truth the metric takes, the episode's and each frame's, the track-major
ground truth padded so that a step's past and future windows are plain slices, and the scene's map
resampled for the observation). The truth does not depend on the perception, so it is built once per
scene and shared by the episodes on it.
`FrameState` is built at every step from the tracker's output: which tracks fill the slots, and
their past. Observation, targets and forecasts are functions of these two (observation.py,
targets.py, actions.py); nothing else carries state between them.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from v4c_env.env.config import FUTURE_10HZ, MAX_BUFFER_BYTES, EnvConfig, buffer_bytes
from v4c_env.metrics.forecasting import GroundTruthAgents
from v4c_env.metrics.forecasting_core import ScoredTruth, score_truth
from v4c_env.perception.detections import Detections
from v4c_env.perception.tracker import SweepTracks
from v4c_env.scene import ForecastFrames, Scene, SceneMap, forecast_frames


@dataclass(frozen=True)
class MapArrays:
    """Every polyline of a scene's map resampled to `map_points`, city frame.

    Attributes:
        points: (M, P, 2) float64; mask: (M, P) bool; types: (M,) int64, index into MAP_TYPES.
        centre: (M, 2) and radius: (M,) of each polyline, to skip far ones cheaply.
        source: the SceneMap they come from (an episode on the same map reuses them).
    """

    points: np.ndarray
    mask: np.ndarray
    types: np.ndarray
    centre: np.ndarray
    radius: np.ndarray
    source: SceneMap

    @staticmethod
    def of(scene_map: SceneMap, map_points: int) -> MapArrays:
        m = scene_map
        groups = ((m.lanes, 0), (m.lane_left_boundaries, 1), (m.lane_right_boundaries, 1), (m.crosswalks, 2))
        points, types = [], []
        for polylines, kind in groups:
            count = polylines.mask.sum(axis=1)
            keep = count >= 2
            points.append(resample(polylines.points[keep, :, :2], count[keep], map_points))
            types.append(np.full(int(keep.sum()), kind, np.int64))
        p = np.concatenate(points)
        centre = p.mean(axis=1)
        radius = np.linalg.norm(p - centre[:, None], axis=-1).max(axis=1, initial=0.0)
        return MapArrays(p, np.ones(p.shape[:2], bool), np.concatenate(types), centre, radius, scene_map)


@dataclass(frozen=True)
class SceneTruth:
    """What an episode takes from its scene alone, whatever the perception: built once per scene and
    reused by every episode on it (the env keeps the last `scene_cache` of them).

    Attributes:
        scene: the scene it is the truth of.
        frames: the protocol's 2 Hz frames; last_frame: the last one with ground-truth futures.
        ground_truth: the episode's GroundTruthAgents; frame_ground_truth: each frame's, 0..last_frame.
        scored, frame_scored: the same scored within the config's max_range_m (what the metric takes).
        gt_xy: (N, history_steps - 1 + num_sweeps + FUTURE_10HZ, 2) float64 and gt_valid (same, bool):
            the scene's track centres track-major, padded before and after, so that the past window
            of sweep s is [s, s + history_steps) and its 10 Hz future follows it.
        map: the resampled map (None without include_map).
        ego_yaw: (num_sweeps,) the scene's `ego_yaw` (a property that computes it from the rotations).
    """

    scene: Scene
    frames: ForecastFrames
    last_frame: int
    ground_truth: GroundTruthAgents
    frame_ground_truth: tuple[GroundTruthAgents, ...]
    scored: ScoredTruth
    frame_scored: tuple[ScoredTruth, ...]
    gt_xy: np.ndarray
    gt_valid: np.ndarray
    map: MapArrays | None
    ego_yaw: np.ndarray

    @staticmethod
    def of(scene: Scene, config: EnvConfig, map_cache: MapArrays | None = None) -> SceneTruth:
        """The truth of `scene`; `map_cache` (another scene's map) is reused when it is this map."""
        frames = forecast_frames(scene)
        has_future = frames.num_future.any(axis=1)
        last_frame = int(np.flatnonzero(has_future)[-1]) if has_future.any() else 0
        ground_truth = GroundTruthAgents.from_forecast_frames(frames, scene.class_ids)
        frame_gt = tuple(
            GroundTruthAgents.from_forecast_frames(frames, scene.class_ids, [f]) for f in range(last_frame + 1)
        )
        scene_map = None
        if config.include_map:
            reuse = map_cache is not None and map_cache.source is scene.map
            scene_map = map_cache if reuse else MapArrays.of(scene.map, config.map_points)
        pad = config.history_steps - 1
        n, t = scene.num_tracks, scene.num_sweeps
        size = n * (pad + t + FUTURE_10HZ) * (2 * 8 + 1)
        total = size + sum(buffer_bytes(config).values())
        if total > MAX_BUFFER_BYTES:
            raise ValueError(
                f"EnvConfig.history_steps={config.history_steps}: with the padded ground truth of scene "
                f"{scene.scene_id} ({n} objects, {size / 1e9:.1f} GB) the env's buffers would take "
                f"{total / 1e9:.1f} GB, "
                f"over the limit of {MAX_BUFFER_BYTES / 1e9:.1f} GB per env: lower history_steps"
            )
        gt_xy = np.zeros((n, pad + t + FUTURE_10HZ, 2))
        gt_valid = np.zeros((n, pad + t + FUTURE_10HZ), bool)
        gt_xy[:, pad : pad + t] = np.where(scene.valid[..., None], scene.boxes[..., :2], 0.0).transpose(1, 0, 2)
        gt_valid[:, pad : pad + t] = scene.valid.T
        gt_xy.flags.writeable = gt_valid.flags.writeable = False
        scored = score_truth(ground_truth, config.max_range_m)
        frame_scored = tuple(score_truth(gt, config.max_range_m) for gt in frame_gt)
        ego_yaw = scene.ego_yaw
        ego_yaw.flags.writeable = False
        return SceneTruth(
            scene, frames, last_frame, ground_truth, frame_gt, scored, frame_scored, gt_xy, gt_valid, scene_map, ego_yaw
        )


@dataclass(frozen=True)
class Episode:
    """Everything about the current episode that does not change while it runs: the scene, its
    detections (the perception's output, num_sweeps Detections) and the scene's `SceneTruth`, whose
    fields it also offers by name (`frames`, `last_frame`, `ground_truth`, `frame_ground_truth`,
    `gt_xy`, `gt_valid`, `map`)."""

    scene: Scene
    detections: tuple[Detections, ...]
    truth: SceneTruth

    @staticmethod
    def build(scene: Scene, detections, config: EnvConfig, truth: SceneTruth | None = None) -> Episode:
        """The episode of `scene` seen through `detections`; `truth` is the scene's, built when not given."""
        if truth is None:
            truth = SceneTruth.of(scene, config)
        elif truth.scene is not scene:
            raise ValueError(f"the truth given is scene {truth.scene.scene_id}'s, not scene {scene.scene_id}'s")
        return Episode(scene, tuple(detections), truth)

    @property
    def frames(self) -> ForecastFrames:
        return self.truth.frames

    @property
    def last_frame(self) -> int:
        return self.truth.last_frame

    @property
    def ground_truth(self) -> GroundTruthAgents:
        return self.truth.ground_truth

    @property
    def frame_ground_truth(self) -> tuple[GroundTruthAgents, ...]:
        return self.truth.frame_ground_truth

    @property
    def gt_xy(self) -> np.ndarray:
        return self.truth.gt_xy

    @property
    def gt_valid(self) -> np.ndarray:
        return self.truth.gt_valid

    @property
    def map(self) -> MapArrays | None:
        return self.truth.map

    def ego_pose(self, sweep: int) -> tuple[np.ndarray, float]:
        """The ego's (2,) city position and yaw at `sweep`."""
        return self.scene.ego_translation[sweep, :2], float(self.truth.ego_yaw[sweep])


@dataclass(frozen=True)
class FrameState:
    """One frame of the episode as the tracker saw it.

    Attributes:
        frame: the 2 Hz frame index; sweep: its 10 Hz sweep.
        tracks: the tracker's output at `sweep` (city frame, sorted by track id).
        slots: (n,) int64 rows of `tracks` filling the observation's slots 0..n-1, nearest the ego
            first, n <= max_tracks; overflow: tracks left out.
        history_boxes: (n, history_steps, 7) float64 city-frame past of the slots, oldest first, 0
            where not valid; history_valid: (n, history_steps) bool.
        past_xy: (n, history_steps, 2) the history's centres, 0 where not valid.
    """

    frame: int
    sweep: int
    tracks: SweepTracks
    slots: np.ndarray
    overflow: int
    history_boxes: np.ndarray
    history_valid: np.ndarray
    past_xy: np.ndarray


def resample(xy: np.ndarray, count: np.ndarray, num: int) -> np.ndarray:
    """Polylines resampled to `num` points evenly spaced along their length.

    Args:
        xy: (M, P, 2) points, the first count[i] of row i valid; count: (M,) >= 2.

    Returns:
        (M, num, 2); a polyline of zero length repeats its first point.
    """
    m, p = xy.shape[:2]
    if m == 0:
        return np.zeros((0, num, 2))
    step = np.diff(xy, axis=1)
    seg = np.sqrt(np.einsum("mpc,mpc->mp", step, step))
    seg[np.arange(p - 1)[None, :] >= (count - 1)[:, None]] = 0.0  # padding adds no length
    s = np.concatenate([np.zeros((m, 1)), np.cumsum(seg, axis=1)], axis=1)  # (M, P) arc length
    t = np.linspace(0.0, 1.0, num)[None, :] * s[:, -1:]  # (M, num)
    # Segment j holds t when s[j] <= t, the last such j before the last point.
    j = (s[:, None, 1:] <= t[:, :, None]).sum(axis=-1)
    j = np.minimum(j, (count - 2)[:, None])
    rows = np.arange(m)[:, None]
    s0, length = s[rows, j], seg[rows, j]
    with np.errstate(invalid="ignore", divide="ignore"):
        frac = np.where(length > 0, (t - s0) / length, 0.0)
    frac = np.clip(frac, 0.0, 1.0)[..., None]
    return xy[rows, j] * (1.0 - frac) + xy[rows, j + 1] * frac

"""The observation: the tracks filling the slots, their features, the ego's past and the map near it,
all in the ego frame of the current sweep (x forward, y left), padded with masks.

`frame_state` picks the slots from the tracker's output; `observe` turns an Episode and a FrameState
into the observation dict (shapes in `observation_space`).
"""

from __future__ import annotations

import numba
import numpy as np
from gymnasium import spaces

from v4c_env.env.config import FEATURES, MAP_TYPES, EnvConfig
from v4c_env.env.episode import Episode, FrameState, MapArrays
from v4c_env.geometry import SWEEP_HZ, city_to_ego, norm2, wrap_scalar
from v4c_env.perception.tracker import SweepTracks, Tracker
from v4c_env.taxonomy import NUM_CLASSES

POSITION_BOUND_M = 1.0e4
# The AV2 ego vehicle (a Ford Fusion): length, width, height in metres, for the ego's features.
EGO_SIZE_M = (4.9, 1.9, 1.7)
_SWEEP_HZ = float(SWEEP_HZ)  # a float constant for the compiled features


def observation_space(config: EnvConfig) -> spaces.Dict:
    c = config
    bound = np.float32(POSITION_BOUND_M)
    obs = {
        "tracks": spaces.Box(-bound, bound, (c.max_tracks, c.history_steps, len(FEATURES)), np.float32),
        "tracks_mask": spaces.Box(0, 1, (c.max_tracks, c.history_steps), np.int8),
        "track_valid": spaces.Box(0, 1, (c.max_tracks,), np.int8),
        "track_class": spaces.Box(0, NUM_CLASSES - 1, (c.max_tracks,), np.int64),
        "track_score": spaces.Box(0.0, 1.0, (c.max_tracks,), np.float32),
        "track_id": spaces.Box(0, np.iinfo(np.int64).max, (c.max_tracks,), np.int64),
        "ego": spaces.Box(-bound, bound, (c.history_steps, len(FEATURES)), np.float32),
        "ego_mask": spaces.Box(0, 1, (c.history_steps,), np.int8),
    }
    if c.include_map:
        obs["map"] = spaces.Box(-bound, bound, (c.max_map_polylines, c.map_points, 2), np.float32)
        obs["map_mask"] = spaces.Box(0, 1, (c.max_map_polylines, c.map_points), np.int8)
        obs["map_type"] = spaces.Box(0, len(MAP_TYPES) - 1, (c.max_map_polylines,), np.int64)
    return spaces.Dict(obs)


def frame_state(
    config: EnvConfig, episode: Episode, tracker: Tracker, tracks: SweepTracks, frame: int, sweep: int
) -> FrameState:
    """The slots of `tracks` (the tracker's output at `sweep`): nearest the ego first, cut to max_tracks."""
    h = config.history_steps
    ego_xy, _ = episode.ego_pose(sweep)
    order = np.argsort(norm2(tracks.boxes[:, :2] - ego_xy), kind="stable")
    slots = order[: config.max_tracks]
    overflow = max(0, len(tracks) - config.max_tracks)
    if len(slots):
        hist = tracker.history(tracks.track_ids[slots], horizon=h)
        boxes, valid = hist.boxes, hist.valid
        past_xy = np.where(valid[..., None], boxes[..., :2], 0.0)
    else:
        boxes, valid, past_xy = np.zeros((0, h, 7)), np.zeros((0, h), bool), np.zeros((0, h, 2))
    return FrameState(frame, sweep, tracks, slots, overflow, boxes, valid, past_xy)


def observe(config: EnvConfig, episode: Episode, state: FrameState) -> dict:
    """The observation of `state` (see V4CForecastEnv's docstring)."""
    c = config
    h = c.history_steps
    ego_xy, ego_yaw = episode.ego_pose(state.sweep)
    slots = state.slots
    n = len(slots)
    tracks = state.tracks

    obs_tracks = np.zeros((c.max_tracks, h, len(FEATURES)), np.float32)
    mask = np.zeros((c.max_tracks, h), np.int8)
    if n:
        obs_tracks[:n] = features(state.history_boxes, state.history_valid, ego_xy, ego_yaw)
        mask[:n] = state.history_valid
    valid = np.zeros(c.max_tracks, np.int8)
    valid[:n] = 1
    cls = np.zeros(c.max_tracks, np.int64)
    cls[:n] = tracks.class_ids[slots]
    score = np.zeros(c.max_tracks, np.float32)
    score[:n] = np.clip(tracks.scores[slots], 0, 1)
    ids = np.zeros(c.max_tracks, np.int64)
    ids[:n] = tracks.track_ids[slots]

    scene = episode.scene
    sweeps = state.sweep - h + 1 + np.arange(h)
    ego_valid = sweeps >= 0
    s = np.clip(sweeps, 0, None)
    ego_box = np.zeros((1, h, 7))
    ego_box[0, :, :3] = scene.ego_translation[s]
    ego_box[0, :, 3:6] = EGO_SIZE_M
    ego_box[0, :, 6] = scene.ego_yaw[s]
    obs = {
        "tracks": obs_tracks,
        "tracks_mask": mask,
        "track_valid": valid,
        "track_class": cls,
        "track_score": score,
        "track_id": ids,
        "ego": features(ego_box, ego_valid[None], ego_xy, ego_yaw)[0],
        "ego_mask": ego_valid.astype(np.int8),
    }
    if c.include_map:
        obs.update(map_near(c, episode.map, ego_xy, ego_yaw))
    return obs


def map_near(config: EnvConfig, arrays: MapArrays, ego_xy: np.ndarray, ego_yaw: float) -> dict:
    """The max_map_polylines polylines nearest the ego within map_radius_m (nearest point), ego frame."""
    c = config
    out_points = np.zeros((c.max_map_polylines, c.map_points, 2), np.float32)
    out_mask = np.zeros((c.max_map_polylines, c.map_points), np.int8)
    out_type = np.zeros(c.max_map_polylines, np.int64)
    if len(arrays.points):
        near = _nearest_polylines(
            arrays.points, arrays.centre, arrays.radius, float(ego_xy[0]), float(ego_xy[1]), float(c.map_radius_m)
        )[: c.max_map_polylines]
        k = len(near)
        out_points[:k] = city_to_ego(arrays.points[near], ego_xy, ego_yaw)
        out_mask[:k] = arrays.mask[near]
        out_type[:k] = arrays.types[near]
    return {"map": out_points, "map_mask": out_mask, "map_type": out_type}


@numba.njit(cache=True)
def _nearest_polylines(points, centre, radius, ego_x, ego_y, radius_m):
    """Indices of the polylines (M, P, 2) with a point closer than radius_m to the ego, nearest
    first (squared distance of the nearest point; ties in index order). A polyline whose disc
    (centre, radius) lies beyond radius_m is skipped without looking at its points."""
    m, p = points.shape[0], points.shape[1]
    limit = radius_m**2
    skip = radius_m + 1e-6 * (1.0 + radius_m)  # slack for the rounding of the disc
    found = np.empty(m, dtype=np.int64)
    dist = np.empty(m)
    n = 0
    for i in range(m):
        cx, cy = centre[i, 0] - ego_x, centre[i, 1] - ego_y
        if np.sqrt(cx * cx + cy * cy) - radius[i] >= skip:
            continue
        best = np.inf
        for k in range(p):
            dx, dy = points[i, k, 0] - ego_x, points[i, k, 1] - ego_y
            best = min(best, dx * dx + dy * dy)
        if best < limit:
            found[n] = i
            dist[n] = best
            n += 1
    return found[:n][np.argsort(dist[:n], kind="mergesort")]


def features(boxes: np.ndarray, valid: np.ndarray, ego_xy: np.ndarray, ego_yaw: float) -> np.ndarray:
    """(n, h, 8) float32 FEATURES from (n, h, 7) city-frame boxes and (n, h) validity; velocity by
    backward differences at 10 Hz (0 where the previous step is missing); 0 where not valid."""
    xy = city_to_ego(boxes[..., :2], ego_xy, ego_yaw)
    return _features(np.ascontiguousarray(boxes, dtype=np.float64), valid, xy, float(ego_yaw))


@numba.njit(cache=True)
def _features(boxes, valid, xy, ego_yaw):
    """`features` from the ego-frame centres xy (n, h, 2), computed per step."""
    n, h = valid.shape
    out = np.zeros((n, h, 8), dtype=np.float32)
    bound = POSITION_BOUND_M
    for i in range(n):
        for k in range(h):
            if not valid[i, k]:
                continue
            row = (
                xy[i, k, 0],
                xy[i, k, 1],
                wrap_scalar(boxes[i, k, 6] - ego_yaw),
                (xy[i, k, 0] - xy[i, k - 1, 0]) * _SWEEP_HZ if k > 0 and valid[i, k - 1] else 0.0,
                (xy[i, k, 1] - xy[i, k - 1, 1]) * _SWEEP_HZ if k > 0 and valid[i, k - 1] else 0.0,
                boxes[i, k, 3],
                boxes[i, k, 4],
                boxes[i, k, 5],
            )
            for f in range(8):
                out[i, k, f] = min(max(row[f], -bound), bound)
    return out

"""The scene model every scene source fills, and the ground-truth side of the forecasting protocol.

A `Scene` is one log: per 10 Hz sweep, the ground-truth boxes of every track in the city frame, the
ego pose, and the vector map. Arrays are track-major and padded, with a mask next to each
(`valid[t, n]` says whether track `n` is annotated at sweep `t`), so that later stages index them
without building dictionaries.

Protocol helpers (Argoverse 2 end-to-end forecasting, `av2` 0.3.6):

- `forecast_frames(scene)`: the 2 Hz ground-truth frames (every 5th sweep, from the first), the boxes
  that count in them (annotated and seen by the LiDAR, `visibility > 0`), and every agent's
  ground-truth future: the next frames in which the same track is present, stopping at the first
  gap, 1 to 6 steps of 0.5 s.
- `motion_profile(...)`: static / linear / non-linear of a trajectory, as the official evaluator
  computes it.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

# SWEEP_HZ, rotation_z and wrap_angle are re-exported for callers that still import them from here;
# their home is v4c_env.geometry.
from v4c_env.geometry import FRAME_DT_S, FRAME_STRIDE, SWEEP_HZ, norm2, rotation_z, wrap_angle, yaw_of  # noqa: F401
from v4c_env.taxonomy import CATEGORIES, LINEAR, MEAN_SPEED_BY_ID, NON_LINEAR, STATIC

FUTURE_STEPS = 6  # +0.5 ... +3.0 s

# Lane types and lane-boundary paint of the AV2 map format (av2.map.lane_segment).
LANE_TYPES: tuple[str, ...] = ("VEHICLE", "BIKE", "BUS")
MARK_TYPES: tuple[str, ...] = (
    "DASH_SOLID_YELLOW",
    "DASH_SOLID_WHITE",
    "DASHED_WHITE",
    "DASHED_YELLOW",
    "DOUBLE_SOLID_YELLOW",
    "DOUBLE_SOLID_WHITE",
    "DOUBLE_DASH_YELLOW",
    "DOUBLE_DASH_WHITE",
    "SOLID_YELLOW",
    "SOLID_WHITE",
    "SOLID_DASH_WHITE",
    "SOLID_DASH_YELLOW",
    "SOLID_BLUE",
    "NONE",
    "UNKNOWN",
)

BOX_FIELDS = ("x", "y", "z", "length", "width", "height", "yaw")


def _check(name: str, array: np.ndarray, shape: tuple, dtype_kind: str) -> None:
    """Raise a ValueError naming `name` unless `array` has `shape` (None = any) and dtype kind."""
    if not isinstance(array, np.ndarray):
        raise ValueError(f"{name} must be a numpy array, got {type(array).__name__}")
    if array.ndim != len(shape) or any(s is not None and s != a for s, a in zip(shape, array.shape)):
        raise ValueError(f"{name} has shape {array.shape}, expected {shape}")
    if array.dtype.kind not in dtype_kind:
        raise ValueError(f"{name} has dtype {array.dtype}, expected kind {dtype_kind!r}")


@dataclass(frozen=True)
class Polylines:
    """A padded set of polylines (or closed polygons) in the city frame.

    Attributes:
        points: (num_polylines, max_points, 3) float64, x, y, z in metres; padding is 0.
        mask: (num_polylines, max_points) bool, True where a point exists (a prefix of each row).
        kind: (num_polylines,) int16, a type index whose meaning the owning field documents.
    """

    points: np.ndarray
    mask: np.ndarray
    kind: np.ndarray

    def __post_init__(self) -> None:
        _check("Polylines.points", self.points, (None, None, 3), "f")
        n, p, _ = self.points.shape
        _check("Polylines.mask", self.mask, (n, p), "b")
        _check("Polylines.kind", self.kind, (n,), "iu")
        if not np.isfinite(self.points).all():
            raise ValueError("Polylines.points contains NaN or infinity")

    def __len__(self) -> int:
        return self.points.shape[0]

    @staticmethod
    def from_list(polylines: list[np.ndarray], kinds: list[int] | None = None) -> Polylines:
        """Pad a list of (num_points_i, 2 or 3) arrays; z defaults to 0."""
        n = len(polylines)
        p = max((len(x) for x in polylines), default=1)
        points = np.zeros((n, p, 3))
        mask = np.zeros((n, p), dtype=bool)
        for i, line in enumerate(polylines):
            line = np.asarray(line, dtype=np.float64)
            points[i, : len(line), : line.shape[1]] = line
            mask[i, : len(line)] = True
        kind = np.asarray(kinds if kinds is not None else [0] * n, dtype=np.int16).reshape(n)
        return Polylines(points, mask, kind)


@dataclass(frozen=True)
class SceneMap:
    """The vector map of a scene (AV2 map semantics), in the city frame.

    Attributes:
        lanes: lane centrelines, kind = index into LANE_TYPES.
        lane_left_boundaries, lane_right_boundaries: the lane's boundaries, row-aligned with `lanes`,
            kind = index into MARK_TYPES (the paint).
        lane_is_intersection: (num_lanes,) bool.
        lane_successors: (num_lanes, max_successors) int32, row indices into `lanes`, -1 padded.
        lane_left_neighbor, lane_right_neighbor: (num_lanes,) int32, row index or -1.
        crosswalks: pedestrian crossings as closed polygons, kind 0.
        drivable_areas: drivable-area polygons, kind 0.
        sidewalks: walkable polylines beside roads, kind 0 (the synthetic world's; AV2 maps have none).
    """

    lanes: Polylines
    lane_left_boundaries: Polylines
    lane_right_boundaries: Polylines
    lane_is_intersection: np.ndarray
    lane_successors: np.ndarray
    lane_left_neighbor: np.ndarray
    lane_right_neighbor: np.ndarray
    crosswalks: Polylines
    drivable_areas: Polylines
    sidewalks: Polylines = field(default_factory=lambda: Polylines.from_list([]))

    def __post_init__(self) -> None:
        n = len(self.lanes)
        if len(self.lane_left_boundaries) != n or len(self.lane_right_boundaries) != n:
            raise ValueError("lane boundaries must be row-aligned with lanes")
        _check("SceneMap.lane_is_intersection", self.lane_is_intersection, (n,), "b")
        _check("SceneMap.lane_successors", self.lane_successors, (n, None), "i")
        _check("SceneMap.lane_left_neighbor", self.lane_left_neighbor, (n,), "i")
        _check("SceneMap.lane_right_neighbor", self.lane_right_neighbor, (n,), "i")
        for name in ("lane_successors", "lane_left_neighbor", "lane_right_neighbor"):
            ref = getattr(self, name)
            if ref.size and (ref.min() < -1 or ref.max() >= n):
                raise ValueError(f"SceneMap.{name} refers to a lane outside 0..{n - 1}")
        if self.lanes.kind.size and self.lanes.kind.max() >= len(LANE_TYPES):
            raise ValueError("SceneMap.lanes.kind outside LANE_TYPES")

    @staticmethod
    def empty() -> SceneMap:
        none = Polylines.from_list([])
        return SceneMap(
            lanes=none,
            lane_left_boundaries=none,
            lane_right_boundaries=none,
            lane_is_intersection=np.zeros(0, dtype=bool),
            lane_successors=np.zeros((0, 1), dtype=np.int32),
            lane_left_neighbor=np.zeros(0, dtype=np.int32),
            lane_right_neighbor=np.zeros(0, dtype=np.int32),
            crosswalks=none,
            drivable_areas=none,
        )


@dataclass(frozen=True)
class Scene:
    """One log: ground truth at every 10 Hz sweep, ego poses and the map, in the city frame.

    Attributes:
        scene_id: the log id (AV2) or `synthetic-<split>-<index>`.
        city: city name (AV2) or `synthetic`.
        timestamps_ns: (num_sweeps,) int64, strictly increasing.
        ego_translation: (num_sweeps, 3) float64 (any float dtype given is widened to float64, as are
            the other float arrays), ego position in the city frame.
        ego_rotation: (num_sweeps, 3, 3) float64, city_R_ego.
        boxes: (num_sweeps, num_tracks, 7) float64, x, y, z (box centre), length, width, height, yaw;
            0 where not valid.
        velocities: (num_sweeps, num_tracks, 3) float64, m/s in the city frame; 0 where not valid.
        valid: (num_sweeps, num_tracks) bool, True where the track is annotated.
        visibility: (num_sweeps, num_tracks) int32, LiDAR points inside the box (AV2
            `num_interior_pts`; the synthetic world simulates them, 0 for a hidden object).
        track_ids: (num_tracks,) str, unique.
        class_ids: (num_tracks,) int16, index into taxonomy.CATEGORIES.
        map: the vector map.
    """

    scene_id: str
    city: str
    timestamps_ns: np.ndarray
    ego_translation: np.ndarray
    ego_rotation: np.ndarray
    boxes: np.ndarray
    velocities: np.ndarray
    valid: np.ndarray
    visibility: np.ndarray
    track_ids: np.ndarray
    class_ids: np.ndarray
    map: SceneMap

    def __post_init__(self) -> None:
        t = self.timestamps_ns.shape[0] if isinstance(self.timestamps_ns, np.ndarray) else None
        _check("Scene.timestamps_ns", self.timestamps_ns, (None,), "i")
        n = self.track_ids.shape[0] if isinstance(self.track_ids, np.ndarray) else None
        _check("Scene.track_ids", self.track_ids, (None,), "UO")
        _check("Scene.ego_translation", self.ego_translation, (t, 3), "f")
        _check("Scene.ego_rotation", self.ego_rotation, (t, 3, 3), "f")
        _check("Scene.boxes", self.boxes, (t, n, 7), "f")
        _check("Scene.velocities", self.velocities, (t, n, 3), "f")
        _check("Scene.valid", self.valid, (t, n), "b")
        _check("Scene.visibility", self.visibility, (t, n), "iu")
        _check("Scene.class_ids", self.class_ids, (n,), "iu")
        # The pipeline computes in float64 (its compiled kernels are typed for it): a float16/32 scene
        # is widened once here rather than crash in a kernel or round differently from the oracle.
        for name in ("ego_translation", "ego_rotation", "boxes", "velocities"):
            value = getattr(self, name)
            if value.dtype != np.float64:
                object.__setattr__(self, name, value.astype(np.float64))
        if t == 0:
            raise ValueError(f"scene {self.scene_id}: no sweeps")
        if np.any(np.diff(self.timestamps_ns) <= 0):
            raise ValueError(f"scene {self.scene_id}: timestamps_ns not strictly increasing")
        for name in ("ego_translation", "ego_rotation", "boxes", "velocities"):
            if not np.isfinite(getattr(self, name)).all():
                raise ValueError(f"scene {self.scene_id}: {name} contains NaN or infinity")
        if n and (self.class_ids.min() < 0 or self.class_ids.max() >= len(CATEGORIES)):
            raise ValueError(f"scene {self.scene_id}: class_ids outside 0..{len(CATEGORIES) - 1}")
        if len(set(self.track_ids.tolist())) != n:
            raise ValueError(f"scene {self.scene_id}: track_ids are not unique")
        if (self.boxes[..., 3:6][self.valid] <= 0).any():
            raise ValueError(f"scene {self.scene_id}: a valid box has a non-positive size")

    @property
    def num_sweeps(self) -> int:
        return self.timestamps_ns.shape[0]

    @property
    def num_tracks(self) -> int:
        return self.track_ids.shape[0]

    @property
    def ego_yaw(self) -> np.ndarray:
        """(num_sweeps,) float64, heading of the ego in the city frame."""
        return yaw_of(self.ego_rotation)

    def frame_sweeps(self) -> np.ndarray:
        """(num_frames,) int64: the sweep index of each 2 Hz ground-truth frame (every 5th, from 0)."""
        return np.arange(0, self.num_sweeps, FRAME_STRIDE)


@dataclass(frozen=True)
class ForecastFrames:
    """The ground truth of the forecasting protocol at the 2 Hz frames of a scene.

    Attributes:
        sweeps: (num_frames,) int64, sweep index of each frame.
        present: (num_frames, num_tracks) bool, annotated and visible (visibility > 0).
        xy: (num_frames, num_tracks, 2) float64, box centres in the city frame (0 where absent).
        future_xy: (num_frames, num_tracks, 6, 2) float64, ground-truth future, 0 past its length.
        num_future: (num_frames, num_tracks) int64, 0..6; an agent of the protocol has num_future >= 1.
        profile: (num_frames, num_tracks) int8, STATIC / LINEAR / NON_LINEAR, -1 where num_future == 0.
        ego_xy: (num_frames, 2) float64.
    """

    sweeps: np.ndarray
    present: np.ndarray
    xy: np.ndarray
    future_xy: np.ndarray
    num_future: np.ndarray
    profile: np.ndarray
    ego_xy: np.ndarray

    @property
    def future_mask(self) -> np.ndarray:
        """(num_frames, num_tracks, 6) bool."""
        return np.arange(FUTURE_STEPS) < self.num_future[..., None]

    def agents(self, max_range_m: float = 50.0) -> np.ndarray:
        """(num_frames, num_tracks) bool: agents of the protocol (a future, strictly within range)."""
        dist = norm2(self.xy - self.ego_xy[:, None, :])
        return (self.num_future > 0) & (dist < max_range_m)


def forecast_frames(scene: Scene) -> ForecastFrames:
    """The 2 Hz ground-truth frames of `scene` with every agent's future and motion profile."""
    sweeps = scene.frame_sweeps()
    present = scene.valid[sweeps] & (scene.visibility[sweeps] > 0)
    xy = np.where(present[..., None], scene.boxes[sweeps, :, :2], 0.0)
    num_frames, num_tracks = present.shape

    future_xy = np.zeros((num_frames, num_tracks, FUTURE_STEPS, 2))
    num_future = np.zeros((num_frames, num_tracks), dtype=np.int64)
    alive = np.ones((num_frames, num_tracks), dtype=bool)
    for step in range(FUTURE_STEPS):
        later = np.zeros((num_frames, num_tracks), dtype=bool)
        later_xy = np.zeros((num_frames, num_tracks, 2))
        shift = step + 1
        if shift < num_frames:
            later[:-shift] = present[shift:]
            later_xy[:-shift] = xy[shift:]
        alive &= later & present
        future_xy[:, :, step] = np.where(alive[..., None], later_xy, 0.0)
        num_future += alive

    profile = np.full((num_frames, num_tracks), -1, dtype=np.int8)
    has = num_future > 0
    if has.any():
        classes = np.broadcast_to(scene.class_ids[None, :], has.shape)[has]
        profile[has] = motion_profile(xy[has], future_xy[has], num_future[has], classes)
    ego_xy = scene.ego_translation[sweeps, :2]
    return ForecastFrames(sweeps, present, xy, future_xy, num_future, profile, ego_xy)


# The official FORECAST_SCALAR = np.linspace(0, 1, 7); indexing it (rather than n / 6) keeps the
# tolerances bit-identical to the official evaluator's.
_FORECAST_SCALAR = np.linspace(0, 1, FUTURE_STEPS + 1)


def motion_profile(
    current_xy: np.ndarray,
    future_xy: np.ndarray,
    num_future: np.ndarray,
    class_ids: np.ndarray,
    tolerance_steps: np.ndarray | int | None = None,
) -> np.ndarray:
    """Static / linear / non-linear of trajectories, as `av2.evaluation.forecasting.utils.trajectory_type`.

    v = (future[0] - current) / 0.5; tolerance = 1 + (tolerance_steps / 6) * mean speed of the class;
    static if |final - current| < tolerance, else linear if |final - (current + 0.5 n v)| < tolerance,
    else non-linear, with n = num_future and final = future[n - 1].

    Args:
        current_xy: (M, 2) float64.
        future_xy: (M, S, 2) float64, S >= max(num_future).
        num_future: (M,) int, 1..S, the steps that exist.
        class_ids: (M,) int.
        tolerance_steps: (M,) or scalar int 0..6 scaling the tolerance; defaults to num_future (ground
            truth). The official evaluator uses the number of modes K for predictions (a quirk).

    Returns:
        (M,) int8, taxonomy.STATIC / LINEAR / NON_LINEAR.
    """
    num_future = np.asarray(num_future)
    rows = np.arange(len(num_future))
    first = future_xy[:, 0]
    final = future_xy[rows, num_future - 1]
    velocity = (first - current_xy) / FRAME_DT_S
    time = num_future * FRAME_DT_S
    linear_target = current_xy + time[:, None] * velocity
    steps = num_future if tolerance_steps is None else tolerance_steps
    tolerance = 1 + _FORECAST_SCALAR[steps] * MEAN_SPEED_BY_ID[class_ids]
    static = norm2(final - current_xy) < tolerance
    linear = norm2(final - linear_target) < tolerance
    return np.where(static, STATIC, np.where(linear, LINEAR, NON_LINEAR)).astype(np.int8)

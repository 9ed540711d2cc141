"""The tracker's data: its configuration, the Kalman model of AB3DMOT, and what it outputs.

Shared by the tracker's backends (`tracker_reference.py`, filterpy; `tracker_batched.py`, compiled
kernels) and by `tracker.py`, which composes them.

- State [x, y, z, theta, l, w, h, vx, vy, vz] per track, a constant-velocity Kalman filter with no dt
  (velocity in metres per sweep): F = I + (position <- velocity), H = [I7 | 0],
  P0 = diag(10 x7, 10000 x3), Q = diag(1 x7, 0.01 x3), R = I7.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numba
import numpy as np

from v4c_env.config import check_fields, checked, integer, number
from v4c_env.geometry import SWEEP_HZ, wrap_angle
from v4c_env.perception.detections import Detections
from v4c_env.taxonomy import NUM_CLASSES

DIM_X = 10
DIM_Z = 7
# Box order (Scene: x, y, z, l, w, h, yaw) <-> state order (x, y, z, theta, l, w, h).
BOX_TO_STATE = np.array([0, 1, 2, 6, 3, 4, 5])
STATE_TO_BOX = np.array([0, 1, 2, 4, 5, 6, 3])

F = np.eye(DIM_X)
F[0, 7] = F[1, 8] = F[2, 9] = 1.0
H = np.eye(DIM_Z, DIM_X)
P0 = np.diag([10.0] * 7 + [10000.0] * 3)
Q = np.diag([1.0] * 7 + [0.01] * 3)
R = np.eye(DIM_Z)


@dataclass(frozen=True)
class TrackerConfig:
    """Parameters of AB3DMOT as the seed runs it.

    Attributes:
        iou_threshold: a greedy match with 3-D IoU below this is dropped (0.1; must be > 0: 0 would
            let a detection match any track of its class however far, IoU 0 >= 0).
        max_age: a track unmatched for this many sweeps in a row ends (3).
        max_gap: longest gap (sweeps) filled by interpolation when a track is matched again; 0
            disables it. A surviving track misses at most max_age - 1 sweeps, so 2 fills every gap.
        history: sweeps of past kept per track for `Tracker.history` (21: 2 s at 10 Hz + now).
        sweep_hz: sweep rate, turns velocities from metres per sweep into m/s.
    """

    iou_threshold: float = checked(0.1, number(low=0.0, high=1.0, low_open=True))
    max_age: int = checked(3, integer(low=1))
    max_gap: int = checked(2, integer(low=0))
    history: int = checked(21, integer(low=1))
    sweep_hz: float = checked(float(SWEEP_HZ), number(low=0.0, low_open=True))

    def __post_init__(self) -> None:
        check_fields(self)


def orientation_correction(theta_pred, theta_obs):
    """AB3DMOT's orientation correction of a prediction before its update.

    Both angles are wrapped to [-pi, pi); a prediction more than 90 degrees off the observation is
    turned by pi (a detector's heading is often reversed); a remaining difference of at least 3pi/2
    (the two sides of the seam) is removed by moving the prediction by 2pi, so the innovation on
    theta stays within pi/2.

    Args:
        theta_pred, theta_obs: scalars or arrays of the same shape.

    Returns:
        (theta_pred, theta_obs), corrected; theta_pred may leave [-pi, pi), the update's wrap fixes it.
    """
    pred = wrap_angle(theta_pred)
    obs = wrap_angle(theta_obs)
    diff = np.abs(obs - pred)
    flip = (diff > np.pi / 2) & (diff < 3 * np.pi / 2)
    pred = np.where(flip, wrap_angle(pred + np.pi), pred)
    seam = np.abs(obs - pred) >= 3 * np.pi / 2
    return np.where(seam, pred + np.where(obs > 0, 2 * np.pi, -2 * np.pi), pred), obs


def fill_velocity(start: np.ndarray, end: np.ndarray, steps, hz: float) -> np.ndarray:
    """(..., 3) mean velocity (m/s) of a gap fill from box `start` to `end` over `steps` sweeps."""
    return (end[..., :3] - start[..., :3]) / np.asarray(steps, dtype=np.float64)[..., None] * hz


@dataclass(frozen=True)
class SweepTracks:
    """Tracks output for one sweep, sorted by track id.

    Attributes:
        sweep_index: index of the sweep since the tracker's reset.
        timestamp_ns: the sweep's timestamp.
        track_ids: (n,) int64, unique over the log and over classes.
        boxes: (n, 7) float64, x, y, z, length, width, height, yaw in the city frame.
        class_ids: (n,) int16, index into taxonomy.CATEGORIES.
        scores: (n,) float64, mean score of the detections matched to the track so far.
        velocities: (n, 3) float64, m/s in the city frame (the filter's velocity; for an
            interpolated box, the mean velocity over its gap).
        hits: (n,) int64, detections matched to the track so far.
        interpolated: (n,) bool, True for a box filled in by gap interpolation.
    """

    sweep_index: int
    timestamp_ns: int
    track_ids: np.ndarray
    boxes: np.ndarray
    class_ids: np.ndarray
    scores: np.ndarray
    velocities: np.ndarray
    hits: np.ndarray
    interpolated: np.ndarray

    def __len__(self) -> int:
        return self.track_ids.shape[0]

    @staticmethod
    def empty(sweep_index: int, timestamp_ns: int) -> SweepTracks:
        return SweepTracks(
            sweep_index,
            timestamp_ns,
            np.zeros(0, dtype=np.int64),
            np.zeros((0, 7)),
            np.zeros(0, dtype=np.int16),
            np.zeros(0),
            np.zeros((0, 3)),
            np.zeros(0, dtype=np.int64),
            np.zeros(0, dtype=bool),
        )

    @staticmethod
    def concatenate(parts: Sequence[SweepTracks]) -> SweepTracks:
        """Merge outputs of the same sweep (e.g. its own and later gap fills), sorted by track id."""
        if not parts:
            raise ValueError("SweepTracks.concatenate needs at least one part")
        if len(parts) == 1:
            return parts[0]
        ids = np.concatenate([p.track_ids for p in parts])
        order = np.argsort(ids, kind="stable")

        def cat(name):
            return np.concatenate([getattr(p, name) for p in parts])[order]

        return SweepTracks(
            parts[0].sweep_index,
            parts[0].timestamp_ns,
            ids[order],
            cat("boxes"),
            cat("class_ids"),
            cat("scores"),
            cat("velocities"),
            cat("hits"),
            cat("interpolated"),
        )


@dataclass(frozen=True)
class TrackHistory:
    """The recent past of some live tracks, oldest sweep first, the last column being the current sweep.

    Attributes:
        track_ids: (n,) int64.
        class_ids: (n,) int16.
        boxes: (n, horizon, 7) float64 output boxes (updated or interpolated), 0 where not valid.
        valid: (n, horizon) bool, True where the track has a box (interpolated ones included).
        interpolated: (n, horizon) bool, True where the box was filled in by gap interpolation.
        timestamps_ns: (horizon,) int64, timestamp of each sweep, 0 for sweeps before the first.
    """

    track_ids: np.ndarray
    class_ids: np.ndarray
    boxes: np.ndarray
    valid: np.ndarray
    interpolated: np.ndarray
    timestamps_ns: np.ndarray

    def __len__(self) -> int:
        return self.track_ids.shape[0]


@dataclass(frozen=True)
class TrackerState:
    """The filters of every live track (for tests and analysis), sorted by track id.

    Attributes:
        track_ids: (n,) int64. class_ids: (n,) int16.
        x: (n, 10) float64 state [x, y, z, theta, l, w, h, vx, vy, vz], velocity in metres per sweep.
        P: (n, 10, 10) float64 covariances.
        time_since_update: (n,) int64, 0 for a track updated in the last sweep.
        hits: (n,) int64. score_sum: (n,) float64.
    """

    track_ids: np.ndarray
    class_ids: np.ndarray
    x: np.ndarray
    P: np.ndarray
    time_since_update: np.ndarray
    hits: np.ndarray
    score_sum: np.ndarray


@dataclass(frozen=True)
class GapFills:
    """The gap fills of one step as flat rows sorted by (sweep, track id); split into SweepTracks only
    when asked for (the environment reads histories, not fills)."""

    sweep_index: np.ndarray  # (E,) int64
    track_ids: np.ndarray
    boxes: np.ndarray
    class_ids: np.ndarray
    scores: np.ndarray
    velocities: np.ndarray
    hits: np.ndarray

    def split(self, timestamp_of) -> tuple[SweepTracks, ...]:
        out = []
        sweeps, starts = np.unique(self.sweep_index, return_index=True)
        ends = np.append(starts[1:], self.sweep_index.size)
        for sweep, a, b in zip(sweeps.tolist(), starts.tolist(), ends.tolist()):
            out.append(
                SweepTracks(
                    sweep,
                    timestamp_of(sweep),
                    self.track_ids[a:b],
                    self.boxes[a:b],
                    self.class_ids[a:b],
                    self.scores[a:b],
                    self.velocities[a:b],
                    self.hits[a:b],
                    np.ones(b - a, dtype=bool),
                )
            )
        return tuple(out)


def check_detections(detections: Detections, sweep: int, last_timestamp: int | None) -> tuple:
    """Checked (boxes (m, 7) float64, class_ids (m,) int16, scores (m,) float64, timestamp) of one
    sweep's detections, the arrays C-contiguous.

    Detections validates itself on construction, but its arrays stay writable, and the tracker must
    not silently track NaN; every error names the field and the sweep.
    """
    timestamp = getattr(detections, "timestamp_ns", None)
    where = f"tracker sweep {sweep} (timestamp_ns {timestamp})"
    missing = [f for f in ("boxes", "class_ids", "scores") if not hasattr(detections, f)]
    if missing:
        raise ValueError(
            f"{where}: expected a Detections, got {type(detections).__name__} without {', '.join(missing)}"
        )
    try:
        timestamp = int(timestamp)
    except (TypeError, ValueError):
        raise ValueError(f"{where}: timestamp_ns must be an integer") from None
    if last_timestamp is not None and timestamp <= last_timestamp:
        raise ValueError(
            f"{where}: timestamp_ns goes backwards (previous sweep at {last_timestamp}); "
            "sweeps must be fed in strictly increasing time"
        )
    boxes = np.asarray(detections.boxes, dtype=np.float64)
    class_ids = np.asarray(detections.class_ids)
    scores = np.asarray(detections.scores, dtype=np.float64)
    m = scores.shape[0] if scores.ndim == 1 else -1
    if scores.ndim != 1:
        raise ValueError(f"{where}: scores has shape {scores.shape}, expected (num_detections,)")
    if boxes.shape != (m, 7):
        raise ValueError(f"{where}: boxes has shape {boxes.shape}, expected ({m}, 7)")
    if class_ids.shape != (m,) or (m and class_ids.dtype.kind not in "iu"):
        raise ValueError(
            f"{where}: class_ids has shape {class_ids.shape} and dtype {class_ids.dtype}, expected ({m},) integers"
        )
    if m == 0 or _values_valid(boxes, class_ids, scores, NUM_CLASSES):
        return np.ascontiguousarray(boxes), class_ids.astype(np.int16), np.ascontiguousarray(scores), timestamp
    # Something is wrong: find it and name it.
    if not np.isfinite(boxes).all():
        rows = np.nonzero(~np.isfinite(boxes).all(axis=1))[0]
        raise ValueError(f"{where}: boxes contains NaN or infinity (rows {rows[:5].tolist()})")
    if boxes[:, 3:6].min() <= 0:
        rows = np.nonzero((boxes[:, 3:6] <= 0).any(axis=1))[0]
        raise ValueError(f"{where}: boxes has a non-positive length, width or height (rows {rows[:5].tolist()})")
    if class_ids.min() < 0 or class_ids.max() >= NUM_CLASSES:
        raise ValueError(f"{where}: class_ids has an unknown class id (valid: 0..{NUM_CLASSES - 1})")
    raise ValueError(f"{where}: scores must be finite and in [0, 1]")


@numba.njit(cache=True)
def _values_valid(boxes, class_ids, scores, num_classes):
    """Whether boxes (m, 7) are finite with positive sizes, class ids in 0..num_classes-1 and
    scores in [0, 1] (not NaN): one pass instead of a dozen whole-array checks a sweep."""
    for i in range(boxes.shape[0]):
        for j in range(7):
            if not math.isfinite(boxes[i, j]):
                return False
        if not (boxes[i, 3] > 0.0 and boxes[i, 4] > 0.0 and boxes[i, 5] > 0.0):
            return False
        if not (0 <= class_ids[i] < num_classes and 0.0 <= scores[i] <= 1.0):  # NaN fails both
            return False
    return True

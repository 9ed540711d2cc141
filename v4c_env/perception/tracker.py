"""AB3DMOT, the training-free 3-D multi-object tracker of the seed pipeline, run online in the city frame.

The algorithm (DESIGN.md §4, AB3DMOT as Valeo4Cast runs it on Argoverse 2):

- State [x, y, z, theta, l, w, h, vx, vy, vz] per track, a constant-velocity Kalman filter with no dt
  (velocity in metres per sweep): F = I + (position <- velocity), H = [I7 | 0],
  P0 = diag(10 x7, 10000 x3), Q = diag(1 x7, 0.01 x3), R = I7.
- Each sweep: predict every live track and wrap theta to [-pi, pi); associate per class on the 3-D
  IoU of predicted boxes and detections, greedily (all same-class pairs by decreasing IoU, first come
  first served), then drop matches with IoU < 0.1; for a match, correct the orientation of the
  prediction (flip it by pi when pi/2 < |theta_obs - theta_pred| < 3pi/2, then bring it within pi of
  the observation), update, and wrap theta again; every unmatched detection starts a track; a track
  unmatched for `max_age` = 3 sweeps in a row ends. No minimum number of hits.
- Output of a sweep: every track updated (or started) in that sweep, with its id, its updated box,
  class, score = the mean of the detection scores it was matched to, and velocity (state velocity x
  10 Hz, m/s).
- Gap interpolation (the paper's fragment fix): when a track that missed its object for g <=
  `max_gap` sweeps is matched again, the g missing sweeps get boxes linearly interpolated between the
  last box before the gap and the new one. They enter the track's history (valid, flagged as
  interpolated) and `Tracker.fills`, so `run_tracker` adds them to the earlier sweeps' outputs.

Two backends give the same tracks:

- `"filterpy"`, the reference (`tracker_reference.py`): one `filterpy.kalman.KalmanFilter` per
  track and per-class lists, as the seed code does.
- `"batched"` (the default, used by the environment; `tracker_batched.py`): all tracks in two
  tables and one compiled call per sweep (`tracker_kernels.py`) that predicts, associates on the
  same-class pairs whose footprints can meet, updates on the structurally non-zero entries of the
  covariances, fills gaps, ends and starts tracks, as plain loops. Outputs equal the reference's to
  ~1e-13 (the tests hold them to 1e-9 on streams of hundreds of sweeps).

The data types (config, outputs, the Kalman model) live in `tracks.py` and are re-exported here.

Choices the seed code leaves open, fixed here so both backends agree: a detection's yaw is wrapped to
[-pi, pi) when it starts a track; ties in IoU go to the lower detection index, then the older track;
track ids are unique over all classes, given in the order of the detections that start them.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from v4c_env.assignment import greedy_by_score
from v4c_env.perception.detections import Detections
from v4c_env.perception.tracker_batched import BatchedBackend
from v4c_env.perception.tracker_reference import FilterpyBackend
from v4c_env.perception.tracks import (
    GapFills,
    SweepTracks,
    TrackerConfig,
    TrackerState,
    TrackHistory,
    check_detections,
    orientation_correction,
)

__all__ = [
    "BACKENDS",
    "SweepTracks",
    "Tracker",
    "TrackerConfig",
    "TrackerState",
    "TrackHistory",
    "TrackingLog",
    "greedy_match",
    "orientation_correction",
    "run_tracker",
]

BACKENDS = ("batched", "filterpy")


class Tracker:
    """Online AB3DMOT: feed one sweep of detections at a time, in time order.

    Args:
        config: a TrackerConfig (defaults: the seed's parameters).
        backend: "batched" (fast, the default) or "filterpy" (the reference).

    Example:
        tracker = Tracker()
        for detections in sweeps:
            tracks = tracker.step(detections)        # SweepTracks of this sweep
            past = tracker.history(horizon=21)       # TrackHistory of those tracks
    """

    def __init__(self, config: TrackerConfig | None = None, *, backend: str = "batched"):
        if config is None:
            config = TrackerConfig()
        if not isinstance(config, TrackerConfig):
            raise ValueError(f"config must be a TrackerConfig, got {type(config).__name__}")
        if backend not in BACKENDS:
            raise ValueError(f"backend must be one of {BACKENDS}, got {backend!r}")
        self.config = config
        self.backend = backend
        self.reset()

    def reset(self) -> None:
        """Forget every track; ids start again from 0."""
        self._impl = (BatchedBackend if self.backend == "batched" else FilterpyBackend)(self.config)
        self._sweep = -1
        self._last_timestamp: int | None = None
        # Long enough for the history window and for every sweep a gap fill can reach back to.
        self._timestamps = np.zeros(max(self.config.history, self.config.max_gap + 1), dtype=np.int64)
        self._last_output = SweepTracks.empty(-1, 0)
        self._raw_fills: GapFills | None = None
        self._fills: tuple[SweepTracks, ...] | None = ()

    @property
    def num_sweeps(self) -> int:
        """Sweeps processed since the last reset."""
        return self._sweep + 1

    @property
    def fills(self) -> tuple[SweepTracks, ...]:
        """Gap-interpolated boxes created by the last `step`, one SweepTracks per earlier sweep, in sweep order.

        Their `timestamp_ns` is that sweep's timestamp and `interpolated` is all True.
        """
        if self._fills is None:
            ring = self._timestamps.shape[0]
            self._fills = self._raw_fills.split(lambda s: int(self._timestamps[s % ring]))
        return self._fills

    def step(self, detections: Detections) -> SweepTracks:
        """Track one sweep.

        Args:
            detections: the sweep's detections in the city frame; its timestamp must be later than
                the previous sweep's. An empty sweep is fine (no track is output; live tracks age).

        Returns:
            SweepTracks of every track updated or started in this sweep, sorted by id.

        Raises:
            ValueError naming the field and the sweep, for NaN or infinite boxes or scores, non-positive
            sizes, unknown class ids, wrong shapes, or a timestamp that does not move forward. The
            tracker's state is unchanged then.
        """
        sweep = self._sweep + 1
        boxes, class_ids, scores, timestamp = check_detections(detections, sweep, self._last_timestamp)
        output, fills = self._impl.step(boxes, class_ids, scores, sweep, timestamp)
        self._sweep = sweep
        self._last_timestamp = timestamp
        ring = self._timestamps.shape[0]
        self._timestamps[sweep % ring] = timestamp
        self._raw_fills = fills
        self._fills = () if fills is None else None  # built on first access
        self._last_output = output
        return output

    def history(self, track_ids: np.ndarray | None = None, horizon: int | None = None) -> TrackHistory:
        """Recent past of live tracks: their output and interpolated boxes over the last `horizon` sweeps.

        Args:
            track_ids: (n,) ids of live tracks; default, the tracks output by the last step, in order.
            horizon: sweeps to return, 1..config.history (default config.history); the last
                column is the current sweep.

        Returns:
            TrackHistory with (n, horizon) arrays.

        Raises:
            ValueError for a horizon out of range or track ids that are not live.
        """
        horizon = self.config.history if horizon is None else int(horizon)
        if not 1 <= horizon <= self.config.history:
            raise ValueError(f"horizon must be in 1..{self.config.history}, got {horizon}")
        if track_ids is None:
            track_ids = self._last_output.track_ids  # output by the last step, hence live
        else:
            track_ids = np.ascontiguousarray(np.asarray(track_ids, dtype=np.int64).reshape(-1))
        ring = self._timestamps.shape[0]
        sweeps = self._sweep - horizon + 1 + np.arange(horizon)
        timestamps = np.where(sweeps >= 0, self._timestamps[sweeps % ring], 0)
        return self._impl.history(track_ids, horizon, self._sweep, timestamps)

    def state(self) -> TrackerState:
        """The filters of every live track (coasting ones included), sorted by id."""
        return self._impl.state()


def greedy_match(
    iou: np.ndarray, det_index: np.ndarray, trk_index: np.ndarray, threshold: float
) -> tuple[np.ndarray, np.ndarray]:
    """AB3DMOT's greedy assignment over candidate pairs, as the tracker takes it: by decreasing IoU,
    a pair is taken when both are free; pairs below `threshold` are dropped (taking them greedily
    first and dropping them afterwards, as AB3DMOT does, gives the same matches: every pair above
    comes first).

    Args:
        iou: (P,) float64 IoU of each candidate pair.
        det_index, trk_index: (P,) int64 in row-major order (by detection, then track): ties in
            IoU go to the lower detection index, then the lower track index (AB3DMOT's stable
            order over its (detections, tracks) matrix).
        threshold: the minimum IoU of a match.

    Returns:
        (matched_det, matched_trk): (k,) int64 each, in greedy order.
    """
    det_index = np.ascontiguousarray(det_index, dtype=np.int64)
    trk_index = np.ascontiguousarray(trk_index, dtype=np.int64)
    taken = greedy_by_score(np.ascontiguousarray(iou, dtype=np.float64), det_index, trk_index, float(threshold))
    return det_index[taken], trk_index[taken]


@dataclass(frozen=True)
class TrackingLog:
    """Tracker output over a whole log: one SweepTracks per input sweep, gap fills merged in.

    Attributes:
        sweeps: tuple of SweepTracks, sweeps[i] for the i-th input sweep, sorted by track id;
            `interpolated` marks the boxes filled in later by gap interpolation.
    """

    sweeps: tuple[SweepTracks, ...]

    def __len__(self) -> int:
        return len(self.sweeps)

    def flat(self) -> dict[str, np.ndarray]:
        """All rows of all sweeps, for converting to evaluator formats.

        Returns:
            dict of sweep_index (K,) int64, timestamp_ns (K,) int64, track_ids (K,) int64,
            boxes (K, 7), class_ids (K,) int16, scores (K,), velocities (K, 3), hits (K,),
            interpolated (K,) bool.
        """
        parts = self.sweeps
        count = [len(p) for p in parts]
        return {
            "sweep_index": np.repeat(np.arange(len(parts), dtype=np.int64), count),
            "timestamp_ns": np.repeat(np.array([p.timestamp_ns for p in parts], dtype=np.int64), count),
            "track_ids": np.concatenate([p.track_ids for p in parts]) if parts else np.zeros(0, np.int64),
            "boxes": np.concatenate([p.boxes for p in parts]) if parts else np.zeros((0, 7)),
            "class_ids": np.concatenate([p.class_ids for p in parts]) if parts else np.zeros(0, np.int16),
            "scores": np.concatenate([p.scores for p in parts]) if parts else np.zeros(0),
            "velocities": np.concatenate([p.velocities for p in parts]) if parts else np.zeros((0, 3)),
            "hits": np.concatenate([p.hits for p in parts]) if parts else np.zeros(0, np.int64),
            "interpolated": np.concatenate([p.interpolated for p in parts]) if parts else np.zeros(0, bool),
        }


def run_tracker(
    detections: Sequence[Detections], config: TrackerConfig | None = None, *, backend: str = "batched"
) -> TrackingLog:
    """Track a whole log offline: the online tracker's outputs plus every later gap fill.

    Args:
        detections: one Detections per sweep, in time order.
        config, backend: as for Tracker.

    Returns:
        TrackingLog with len(detections) sweeps.
    """
    tracker = Tracker(config, backend=backend)
    parts: list[list[SweepTracks]] = []
    for det in detections:
        parts.append([tracker.step(det)])
        for fill in tracker.fills:
            parts[fill.sweep_index].append(fill)
    return TrackingLog(tuple(SweepTracks.concatenate(p) for p in parts))

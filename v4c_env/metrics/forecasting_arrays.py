"""The array side of the AV2 forecasting metric: its constants, inputs and result.

`GroundTruthAgents` and `PredictionArrays` are flat per-agent arrays (what the environment builds
each step, and what `forecasting_official` makes of the official dictionaries);
`ForecastingResult` holds every (profile, class) cell. The protocol is described in
`v4c_env.metrics.forecasting`.
"""

from __future__ import annotations

import warnings
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from v4c_env.taxonomy import CATEGORIES, NUM_CLASSES, PROFILES

DISTANCE_THRESHOLDS_M: tuple[float, ...] = (0.5, 1.0, 2.0, 4.0)
TP_THRESHOLD_INDEX = 2  # ADE / FDE come from the 2 m matches
MAX_DISPLACEMENT_M = 50.0
NUM_RECALL_SAMPLES = 101
NUM_DECIMALS = 3
FUTURE_STEPS = 6
TIME_DELTA_S = 0.5
COMPAT_MODES = ("av2", "fixed")
# The official FORECAST_SCALAR; indexing it (rather than computing n / 6) keeps tolerances bit-identical.
FORECAST_SCALAR = np.linspace(0, 1, FUTURE_STEPS + 1)
NUM_PROFILES = len(PROFILES)
NUM_THRESHOLDS = len(DISTANCE_THRESHOLDS_M)


def norm2(v: np.ndarray) -> np.ndarray:
    """Euclidean norms of (..., 2) vectors, bit-identical to `np.linalg.norm` of each 2-vector."""
    return np.sqrt(np.vecdot(v, v))


@dataclass(frozen=True)
class GroundTruthAgents:
    """Ground-truth agents (boxes with a future) of a set of 2 Hz frames, flattened.

    Order matters where the official evaluator's does: agents are in frame order, then in the order
    of the frame's boxes (ties in matching distance go to the earlier agent).

    Attributes:
        frame: (G,) int64, index of the agent's frame, 0..num_frames-1, non-decreasing.
        class_id: (G,) int64, index into taxonomy.CATEGORIES, or -1 for a box of an unscored category.
        xy: (G, 2) float64, centre in the city frame.
        ego_xy: (G, 2) float64, the ego position the agent's range is measured from.
        future_xy: (G, 6, 2) float64, ground-truth future, 0 past num_future.
        num_future: (G,) int64, 1..6.
        frame_ego_xy: (F, 2) float64, the ego position predictions of each frame are measured from.
        frame_evaluated: (F,) bool, whether the frame is scored (it has at least one agent).
        frame_names: optional (log_id, timestamp_ns) of each frame, for error messages.
    """

    frame: np.ndarray
    class_id: np.ndarray
    xy: np.ndarray
    ego_xy: np.ndarray
    future_xy: np.ndarray
    num_future: np.ndarray
    frame_ego_xy: np.ndarray
    frame_evaluated: np.ndarray
    frame_names: tuple | None = field(default=None, compare=False)

    def __post_init__(self) -> None:
        g = len(self.frame)
        f = len(self.frame_ego_xy)
        checks = (
            ("frame", self.frame, (g,), "iu"),
            ("class_id", self.class_id, (g,), "iu"),
            ("xy", self.xy, (g, 2), "f"),
            ("ego_xy", self.ego_xy, (g, 2), "f"),
            ("future_xy", self.future_xy, (g, FUTURE_STEPS, 2), "f"),
            ("num_future", self.num_future, (g,), "iu"),
            ("frame_ego_xy", self.frame_ego_xy, (f, 2), "f"),
            ("frame_evaluated", self.frame_evaluated, (f,), "b"),
        )
        for name, arr, shape, kinds in checks:
            if not isinstance(arr, np.ndarray) or arr.shape != shape or arr.dtype.kind not in kinds:
                raise ValueError(
                    f"GroundTruthAgents.{name}: expected shape {shape} of kind {kinds!r}, got "
                    f"{getattr(arr, 'shape', type(arr).__name__)} {getattr(arr, 'dtype', '')}"
                )
        if g:
            if self.frame.min() < 0 or self.frame.max() >= f or np.any(np.diff(self.frame) < 0):
                raise ValueError("GroundTruthAgents.frame must be non-decreasing indices into the frames")
            if self.num_future.min() < 1 or self.num_future.max() > FUTURE_STEPS:
                raise ValueError("GroundTruthAgents.num_future must be within 1..6")
            if self.class_id.min() < -1 or self.class_id.max() >= NUM_CLASSES:
                raise ValueError(f"GroundTruthAgents.class_id must be within -1..{NUM_CLASSES - 1}")
        for name in ("xy", "ego_xy", "future_xy", "frame_ego_xy"):
            if not np.isfinite(getattr(self, name)).all():
                raise ValueError(f"GroundTruthAgents.{name} contains NaN or infinity")

    @property
    def num_frames(self) -> int:
        return len(self.frame_ego_xy)

    @staticmethod
    def from_forecast_frames(
        forecast_frames, class_ids: np.ndarray, frames: Sequence[int] | np.ndarray | None = None
    ) -> GroundTruthAgents:
        """The agents of a scene's `ForecastFrames` (scene.forecast_frames), optionally of some frames.

        Args:
            forecast_frames: a `v4c_env.scene.ForecastFrames`.
            class_ids: (num_tracks,) int, the scene's class ids.
            frames: indices of the frames to keep, in the order they get in the result (frame index j
                of the result is `frames[j]`); all frames by default.
        """
        ff = forecast_frames
        sel = np.arange(ff.present.shape[0]) if frames is None else np.asarray(frames, dtype=np.int64)
        has = ff.num_future[sel] > 0  # (F, T); ForecastFrames only gives a future to present boxes
        frame, track = np.nonzero(has)
        ego = ff.ego_xy[sel].astype(np.float64)
        return GroundTruthAgents(
            frame=frame.astype(np.int64),
            class_id=np.asarray(class_ids, dtype=np.int64)[track],
            xy=ff.xy[sel][frame, track].astype(np.float64),
            ego_xy=ego[frame],
            future_xy=ff.future_xy[sel][frame, track].astype(np.float64),
            num_future=ff.num_future[sel][frame, track].astype(np.int64),
            frame_ego_xy=ego,
            frame_evaluated=has.any(axis=1),
        )


@dataclass(frozen=True)
class PredictionArrays:
    """Forecasts of tracked objects, flattened over frames.

    Within a frame, array order is the order of the official prediction list (it breaks ties in
    detection score); across frames, frame order counts, whatever the array order.

    Attributes:
        frame: (P,) int, index of the ground-truth frame (GroundTruthAgents) the forecast is made at.
        trajectories: (P, K, 6, 2) float, city-frame positions at +0.5 ... +3.0 s; float64, or
            float32 (the motion profiles are then computed in float32, as the official code does).
        mode_scores: (P, K) float, score of each mode.
        detection_scores: (P,) float.
        class_id: (P,) int, index into taxonomy.CATEGORIES.
        xy: (P, 2) float, current centre in the city frame (float32 with float32 trajectories).
        num_modes: (P,) int, modes that exist (a prefix of K); all K by default.
    """

    frame: np.ndarray
    trajectories: np.ndarray
    mode_scores: np.ndarray
    detection_scores: np.ndarray
    class_id: np.ndarray
    xy: np.ndarray
    num_modes: np.ndarray | None = None
    # (P,) bool: profile computed in float32; set by the official-format reader per agent.
    profile_float32: np.ndarray | None = field(default=None, repr=False)

    def __post_init__(self) -> None:
        p, k = self._check_shapes()
        self._check_values(p, k)

    def _check_shapes(self) -> tuple[int, int]:
        """(P, K) once every field has its shape and dtype."""
        if np.ndim(self.frame) != 1:
            raise ValueError(f"PredictionArrays.frame must be 1-D, got shape {np.shape(self.frame)}")
        p = np.shape(self.frame)[0]
        traj = self.trajectories
        shape_ok = isinstance(traj, np.ndarray) and traj.ndim == 4 and traj.shape[0] == p
        if not shape_ok or traj.shape[2:] != (FUTURE_STEPS, 2):
            raise ValueError(f"PredictionArrays.trajectories must have shape ({p}, K, 6, 2), got {np.shape(traj)}")
        k = traj.shape[1]
        if k < 1:
            raise ValueError("PredictionArrays.trajectories has K = 0 modes")
        for name, arr, shape in (
            ("mode_scores", self.mode_scores, (p, k)),
            ("detection_scores", self.detection_scores, (p,)),
            ("class_id", self.class_id, (p,)),
            ("xy", self.xy, (p, 2)),
        ):
            if not isinstance(arr, np.ndarray) or arr.shape != shape:
                raise ValueError(f"PredictionArrays.{name} must have shape {shape}, got {np.shape(arr)}")
        for name in ("trajectories", "mode_scores", "detection_scores", "xy"):
            arr = getattr(self, name)
            if arr.dtype.kind not in "fiu" or arr.dtype == np.float16 or arr.dtype.itemsize > 8:
                raise ValueError(f"PredictionArrays.{name} has dtype {arr.dtype}; use float64 or float32")
        for name in ("frame", "class_id"):
            if getattr(self, name).dtype.kind not in "iu":
                raise ValueError(f"PredictionArrays.{name} must be integer")
        nm = self.num_modes
        if nm is not None and (not isinstance(nm, np.ndarray) or nm.shape != (p,) or nm.dtype.kind not in "iu"):
            raise ValueError(f"PredictionArrays.num_modes must be ({p},) int")
        return p, k

    def _check_values(self, p: int, k: int) -> None:
        if self.num_modes is not None:
            nm = self.num_modes
            bad = np.flatnonzero((nm < 1) | (nm > k))
            if bad.size:
                raise ValueError(
                    f"prediction {bad[0]}: num_modes {nm[bad[0]]} outside 1..{k} (K = 0 is not a forecast)"
                )
        checks = (
            (self.trajectories.reshape(p, k * FUTURE_STEPS * 2), "trajectories"),
            (self.mode_scores.reshape(p, k), "mode_scores"),
            (self.detection_scores.reshape(p, 1), "detection_scores"),
            (self.xy.reshape(p, 2), "xy"),
        )
        for arr, name in checks:
            if arr.dtype.kind != "f" or np.isfinite(arr).all():  # the common case: one pass
                continue
            ok = np.isfinite(arr)
            if self.num_modes is not None and name in ("trajectories", "mode_scores"):
                per = arr.shape[1] // k  # values of one mode; modes past num_modes are padding
                ok |= ~np.repeat(np.arange(k)[None, :] < self.num_modes[:, None], per, axis=1)
            bad = np.flatnonzero(~ok.all(axis=1))
            if bad.size:
                raise ValueError(f"prediction {bad[0]}: {name} contains NaN or infinity")
        if p and (self.class_id.min() < 0 or self.class_id.max() >= NUM_CLASSES):
            bad = np.flatnonzero((self.class_id < 0) | (self.class_id >= NUM_CLASSES))
            raise ValueError(f"prediction {bad[0]}: class_id {self.class_id[bad[0]]} is not a category")
        if p and self.frame.min() < 0:
            bad = np.flatnonzero(self.frame < 0)
            raise ValueError(f"prediction {bad[0]}: negative frame index")

    def __len__(self) -> int:
        return len(self.frame)


# ---------------------------------------------------------------------------------------------------
# Result
# ---------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class ForecastingResult:
    """Every (profile, class) cell of the metric.

    Attributes:
        map_f: (3, 26) float64, mAP_F per (profile, class); NaN where the cell has no ground truth.
        ade, fde: (3, 26) float64, at the 2 m matches; NaN where no ground truth, 50 with no true positive.
        ap: (3, 26, 4) float64, AP per distance threshold (before the mean and any rounding).
        num_gt: (3, 26) int64, ground-truth agents of each cell.
        compat: the compatibility mode that produced it.
    """

    map_f: np.ndarray
    ade: np.ndarray
    fde: np.ndarray
    ap: np.ndarray
    num_gt: np.ndarray
    compat: str = "av2"

    @property
    def cells(self) -> dict[str, dict[str, dict[str, float]]]:
        """{profile: {class: {"mAP_F", "ADE", "FDE"}}} for all 78 cells, as the official result."""
        return {
            profile: {
                name: {
                    "mAP_F": float(self.map_f[s, c]),
                    "ADE": float(self.ade[s, c]),
                    "FDE": float(self.fde[s, c]),
                }
                for c, name in enumerate(CATEGORIES)
            }
            for s, profile in enumerate(PROFILES)
        }

    @property
    def summary(self) -> dict:
        """Headline figures: nanmeans over the cells (as the official runner), overall and per profile."""
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)  # all-NaN slices are NaN, on purpose
            out = {
                "mean_mAP_F": float(np.nanmean(self.map_f.ravel().tolist())),
                "mean_ADE": float(np.nanmean(self.ade.ravel().tolist())),
                "mean_FDE": float(np.nanmean(self.fde.ravel().tolist())),
                "num_cells": int(np.isfinite(self.map_f).sum()),
                "per_profile": {
                    profile: {
                        "mAP_F": float(np.nanmean(self.map_f[s])),
                        "ADE": float(np.nanmean(self.ade[s])),
                        "FDE": float(np.nanmean(self.fde[s])),
                        "num_cells": int(np.isfinite(self.map_f[s]).sum()),
                    }
                    for s, profile in enumerate(PROFILES)
                },
            }
        return out

    @property
    def mean_map_f(self) -> float:
        return self.summary["mean_mAP_F"]

    def to_dict(self) -> dict:
        """{"cells": ..., "summary": ...}; NaN stays float NaN (the CLI writes it as null)."""
        return {"cells": self.cells, "summary": self.summary}


def headline_metrics(result: ForecastingResult) -> dict:
    """{"mAP_F", "non_linear_mAP_F", "ADE", "FDE"}: nanmeans over the cells, as the official runner
    reports them (NaN, without a warning, when no cell has ground truth)."""
    return {
        "mAP_F": _nanmean(result.map_f),
        "non_linear_mAP_F": _nanmean(result.map_f[PROFILES.index("non-linear")]),
        "ADE": _nanmean(result.ade),
        "FDE": _nanmean(result.fde),
    }


def _nanmean(x: np.ndarray) -> float:
    """`np.nanmean(x)` of a float64 array, bit for bit (NaN, without a warning, when all are NaN):
    the same sum over the array with its NaNs as zeros, divided by the count, in 4 calls not 20."""
    nan = np.isnan(x)
    count = nan.size - np.count_nonzero(nan)
    if count == 0:
        return float("nan")
    return float(np.add.reduce(np.where(nan, 0.0, x), axis=None) / count)

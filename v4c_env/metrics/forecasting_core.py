"""The core of the AV2 forecasting metric: arrays in, cells out (`evaluate_arrays`).

The protocol and the compatibility modes are described in `v4c_env.metrics.forecasting`; the inputs
and the result are the dataclasses of `forecasting_arrays`.

Exactness. In `compat="av2"` every cell equals the official `av2` 0.3.6 evaluator's bit for bit: the
same floating-point operations in the same order where rounding could change a comparison or a
rounded figure. Distances use `np.vecdot`, which calls the same BLAS dot kernel as the official
`np.linalg.norm` of a 2-vector (a fused multiply-add on most CPUs, so `sqrt(x*x + y*y)` would differ
in the last bit); per-agent errors are summed left to right as `np.mean` does for six values; AP,
the cell means and the rounding to 3 decimals call the same numpy functions on the same arrays.

Speed. In `evaluate_arrays`, gathering, candidate pairs (closer than the largest threshold; a
spatial hash for many frames at once) and the pair errors are vectorised; the greedy matching, which
is sequential in score order, and the AP, ADE and FDE of every cell are plain compiled loops
(`forecasting_kernels`). `evaluate_scored` (the environment's reward and episode metrics) takes the
ground truth scored once (`score_truth`) and, for float64 forecasts in frame order, runs everything
as one compiled kernel (`forecasting_kernels.frame_cells`); its distances are what `np.vecdot`
computes, sqrt(fma(y, y, x*x)) on numpy builds whose BLAS dot fuses and sqrt(x*x + y*y) on those
that do not: a probe at import picks the form that equals numpy's on this machine (if neither does,
the numpy path runs; it stays the kernel's test oracle).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from v4c_env.metrics.forecasting_arrays import (
    COMPAT_MODES,
    DISTANCE_THRESHOLDS_M,
    FORECAST_SCALAR,
    FUTURE_STEPS,
    MAX_DISPLACEMENT_M,
    NUM_DECIMALS,
    NUM_PROFILES,
    NUM_RECALL_SAMPLES,
    TIME_DELTA_S,
    TP_THRESHOLD_INDEX,
    ForecastingResult,
    GroundTruthAgents,
    PredictionArrays,
    norm2,
)
from v4c_env.metrics.forecasting_kernels import frame_cells, norms2, pair_errors, score_cells
from v4c_env.taxonomy import MEAN_SPEED_BY_ID, NUM_CLASSES

_RECALL_POINTS = np.linspace(0, 1, NUM_RECALL_SAMPLES)
_THRESHOLDS = np.array(DISTANCE_THRESHOLDS_M)
# The protocol's constants, as `score_cells` and `frame_cells` take them (their last arguments).
_CELL_CONSTANTS = (
    _THRESHOLDS,
    TP_THRESHOLD_INDEX,
    FORECAST_SCALAR,
    MEAN_SPEED_BY_ID,
    _RECALL_POINTS,
    MAX_DISPLACEMENT_M,
    NUM_PROFILES,
    NUM_CLASSES,
)
_CELL = 4.5  # spatial-hash cell (m), > the largest threshold so that rounding never loses a pair


def check_options(top_k, max_range_m, compat) -> None:
    """Raises ValueError naming the option when top_k, max_range_m or compat is not valid."""
    if compat not in COMPAT_MODES:
        raise ValueError(f"compat must be one of {COMPAT_MODES}, got {compat!r}")
    if isinstance(top_k, bool) or not isinstance(top_k, (int, np.integer)):
        raise ValueError(f"top_k must be an integer, got {top_k!r}")
    if compat == "av2" and top_k not in (1, 5):
        raise ValueError(f"top_k must be 1 or 5 with compat='av2' (the official code), got {top_k}")
    if top_k < 1:
        raise ValueError(f"top_k must be >= 1, got {top_k}")
    if isinstance(max_range_m, bool) or not isinstance(max_range_m, (int, float, np.integer, np.floating)):
        raise ValueError(f"max_range_m must be a number, got {max_range_m!r}")
    if not (math.isfinite(max_range_m) and max_range_m > 0):
        raise ValueError(f"max_range_m must be finite and > 0, got {max_range_m}")


def evaluate_arrays(
    predictions: PredictionArrays,
    ground_truth: GroundTruthAgents,
    top_k: int = 5,
    max_range_m: float = 50,
    compat: str = "av2",
    describe: Callable[[int], str] | None = None,
) -> ForecastingResult:
    """The metric on array inputs (one frame, an episode, or a whole split).

    Args:
        predictions: forecasts; `frame` indexes `ground_truth`'s frames.
        ground_truth: agents with futures.
        top_k: 1 (the top-scored mode) or 5 (the best of five modes); compat="fixed" takes any >= 1.
        max_range_m: agents count when strictly closer than this to the ego (2-D).
        compat: "av2" (official figures) or "fixed" (quirks corrected, see v4c_env.metrics.forecasting).
        describe: how an error message names prediction i ("prediction i" by default; the official
            reader names the log, timestamp and agent).

    Returns:
        ForecastingResult with every (profile, class) cell.
    """
    check_options(top_k, max_range_m, compat)
    if len(predictions) and predictions.frame.max() >= ground_truth.num_frames:
        bad = int(np.argmax(predictions.frame >= ground_truth.num_frames))
        raise ValueError(
            f"prediction {bad}: frame {predictions.frame[bad]} is not a ground-truth frame "
            f"(there are {ground_truth.num_frames})"
        )
    where = describe if describe is not None else (lambda i: f"prediction {i}")
    g = _scored_ground_truth(ground_truth, float(max_range_m))
    return _evaluate(predictions, ground_truth, g, top_k, float(max_range_m), compat, where)


@dataclass(frozen=True)
class ScoredTruth:
    """Ground truth with its range filter and motion profiles done (`score_truth`): they do not
    depend on the forecasts, so a frame scored many times (the environment's reward) does them once."""

    ground_truth: GroundTruthAgents
    max_range_m: float
    agents: _Agents
    frame_start: np.ndarray  # (F + 1,) int64: the agents of frame f are frame_start[f]..frame_start[f + 1]


def score_truth(ground_truth: GroundTruthAgents, max_range_m: float = 50) -> ScoredTruth:
    """`ground_truth` scored for `evaluate_scored` with this range (as `evaluate_arrays` would)."""
    check_options(5, max_range_m, "av2")
    agents = _scored_ground_truth(ground_truth, float(max_range_m))
    start = np.searchsorted(agents.frame, np.arange(ground_truth.num_frames + 1)).astype(np.int64)
    return ScoredTruth(ground_truth, float(max_range_m), agents, start)


def evaluate_scored(
    predictions: PredictionArrays, truth: ScoredTruth, top_k: int = 5, compat: str = "av2"
) -> ForecastingResult:
    """`evaluate_arrays(predictions, truth.ground_truth, top_k, truth.max_range_m, compat)`, the
    same cells, with the ground truth scored beforehand. Float64 forecasts with every mode, in frame
    order (the environment's step and episode) run as one compiled kernel
    (`forecasting_kernels.frame_cells`)."""
    gt = truth.ground_truth
    if not _frame_kernel_applies(predictions, truth, top_k, compat):
        check_options(top_k, truth.max_range_m, compat)
        if len(predictions) and predictions.frame.max() >= gt.num_frames:
            return evaluate_arrays(predictions, gt, top_k, truth.max_range_m, compat)  # its error message
        where = lambda i: f"prediction {i}"  # noqa: E731
        return _evaluate(predictions, gt, truth.agents, top_k, truth.max_range_m, compat, where)
    g = truth.agents
    ap, ade, fde, num_gt = frame_cells(
        predictions.xy,
        predictions.trajectories,
        predictions.mode_scores,
        predictions.detection_scores,
        predictions.class_id,
        predictions.frame,
        gt.frame_ego_xy,
        gt.frame_evaluated,
        truth.max_range_m,
        truth.frame_start,
        g.cls,
        g.xy,
        g.future,
        g.num_future,
        g.profile,
        top_k,
        compat == "av2",
        *_CELL_CONSTANTS,
        _FUSED_NORMS,
    )
    return _result(ap, ade, fde, num_gt, compat)


def _frame_kernel_applies(pred: PredictionArrays, truth: ScoredTruth, top_k, compat) -> bool:
    """Whether `frame_cells` computes these cells: float64 arrays, every mode existing, forecasts
    in frame order, valid options (anything else, errors included, takes the numpy path)."""
    k = pred.trajectories.shape[1]
    gt = truth.ground_truth
    arrays = (pred.xy, pred.trajectories, pred.mode_scores, pred.detection_scores, gt.xy, gt.future_xy, gt.frame_ego_xy)
    return (
        _FUSED_NORMS is not None
        and gt.class_id.dtype == np.int64
        and gt.num_future.dtype == np.int64
        and pred.num_modes is None
        and pred.profile_float32 is None
        and pred.class_id.dtype == np.int64
        and all(a.dtype == np.float64 for a in arrays)
        and pred.frame.dtype == np.int64
        and _in_frame_order(pred.frame, gt.num_frames)
        and k >= 1
        and compat in COMPAT_MODES
        and type(top_k) is int
        and (top_k in (1, 5) if compat == "av2" else top_k >= 1)
        and not (compat == "av2" and (k > FUTURE_STEPS or (top_k == 5 and k < 5)))
    )


def _in_frame_order(frame: np.ndarray, num_frames: int) -> bool:
    if len(frame) == 0:
        return True
    if num_frames == 1:  # one frame: all must be 0
        return frame[0] == 0 and frame[-1] == 0 and not frame.any()
    return frame[0] >= 0 and frame[-1] < num_frames and not (np.diff(frame) < 0).any()


def _kernel_norm_form() -> bool | None:
    """The `fused` argument of `forecasting_kernels.norm2_scalar` that gives numpy's `norm2` bit for
    bit on this CPU and numpy build (values of every scale, signs, zeros, subnormals, near-ties), or
    None when neither form does (the frame kernel then never runs)."""
    rng = np.random.default_rng(0)
    v = rng.standard_normal((4096, 2)) * 10.0 ** rng.integers(-8, 8, (4096, 1))
    v[:8] = [[0, 0], [-0.0, 0], [3, 4], [1e-310, 1e-310], [1e300, 1e-300], [0.1, 0.2], [-2.5, 0], [0, -1e-9]]
    with np.errstate(over="ignore"):
        reference = norm2(v)
        for fused in (True, False):
            if np.array_equal(norms2(v, fused), reference):
                return fused
    return None


def _gt_profiles(xy, future, n, class_id) -> np.ndarray:
    """(G,) int profile of ground-truth agents, the operations of the official trajectory_type."""
    if len(n) == 0:
        return np.zeros(0, dtype=np.int64)
    rows = np.arange(len(n))
    velocity = (future[:, 0] - xy) / TIME_DELTA_S
    time = n * TIME_DELTA_S
    linear_target = xy + time[:, None] * velocity
    final = future[rows, n - 1]
    threshold = 1 + FORECAST_SCALAR[n] * MEAN_SPEED_BY_ID[np.maximum(class_id, 0)]
    static = norm2(final - xy) < threshold
    linear = norm2(final - linear_target) < threshold
    return np.where(static, 0, np.where(linear, 1, 2))


def _pred_profiles(traj, xy, class_id, tol_steps) -> np.ndarray:
    """(P,) int profile of one mode per prediction; traj (P, 6, 2) and xy in the computing dtype."""
    velocity = (traj[:, 0] - xy) / TIME_DELTA_S
    linear_target = xy + (FUTURE_STEPS * TIME_DELTA_S) * velocity
    final = traj[:, -1]
    threshold = 1 + FORECAST_SCALAR[tol_steps] * MEAN_SPEED_BY_ID[class_id]
    static = norm2(final - xy) < threshold
    linear = norm2(final - linear_target) < threshold
    return np.where(static, 0, np.where(linear, 1, 2))


_DENSE_PAIRS = 1 << 15  # below this many (pred, gt) combinations, testing them all is cheaper than hashing


def _candidate_pairs(p_key, p_xy, g_key, g_xy, ref_xy_p, ref_xy_g, max_dist):
    """All (pred, gt) pairs of equal key closer than `max_dist` (in no particular order).

    Returns:
        ep, eg: (E,) int64 indices; ed: (E,) float64 distances, as the official center_distance.
    """
    if len(p_key) * len(g_key) <= _DENSE_PAIRS:
        return _dense_pairs(p_key, p_xy, g_key, g_xy, max_dist)
    return _hashed_pairs(p_key, p_xy, g_key, g_xy, ref_xy_p, ref_xy_g, max_dist)


def _dense_pairs(p_key, p_xy, g_key, g_xy, max_dist):
    """`_candidate_pairs` by testing every combination (one frame of the environment)."""
    ep, eg = np.nonzero(p_key[:, None] == g_key[None, :])
    ed = norm2(g_xy[eg] - p_xy[ep])
    keep = ed < max_dist
    return ep[keep], eg[keep], ed[keep]


def _hashed_pairs(p_key, p_xy, g_key, g_xy, ref_xy_p, ref_xy_g, max_dist):
    """`_candidate_pairs` via a spatial hash, for many frames at once.

    Coordinates are hashed relative to a per-agent reference point (the frame's ego), which keeps
    the cell indices small; a cell larger than `max_dist` and clipping (which only merges far cells)
    guarantee no pair is lost to rounding.
    """
    empty = (np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros(0))
    if len(p_key) == 0 or len(g_key) == 0:
        return empty
    # Cells beyond +-lim (147 km at 4.5 m) merge, which only adds candidates; a small lim keeps the
    # hash (key * span + cx) * span + cy within int64 for up to 10^8 frames.
    lim = 1 << 15

    def cells(xy, ref):
        c = np.floor((xy - ref) / _CELL)
        return np.clip(c, -lim, lim).astype(np.int64) + lim

    pc = cells(p_xy, ref_xy_p)
    gc = cells(g_xy, ref_xy_g)
    span = 2 * lim + 3
    g_hash = (g_key * span + gc[:, 0]) * span + gc[:, 1]
    order = np.argsort(g_hash, kind="stable")
    g_sorted = g_hash[order]
    eps, egs = [], []
    for dx in (-1, 0, 1):
        # Cells (cx + dx, cy - 1 .. cy + 1) are one contiguous range of hashes.
        row = (p_key * span + pc[:, 0] + dx) * span + pc[:, 1]
        lo = np.searchsorted(g_sorted, row - 1, side="left")
        hi = np.searchsorted(g_sorted, row + 1, side="right")
        cnt = hi - lo
        if not cnt.any():
            continue
        ep = np.repeat(np.arange(len(row)), cnt)
        start = np.repeat(lo - np.cumsum(cnt) + cnt, cnt)
        eps.append(ep)
        egs.append(order[start + np.arange(len(ep))])
    if not eps:
        return empty
    ep = np.concatenate(eps)
    eg = np.concatenate(egs)
    ed = norm2(g_xy[eg] - p_xy[ep])
    keep = ed < max_dist
    return ep[keep], eg[keep], ed[keep]


def _check_modes(num_modes: np.ndarray, top_k: int, compat: str, where) -> None:
    """What the official code cannot take (it raises IndexError there), as a ValueError."""
    if compat != "av2":
        return
    bad = np.flatnonzero(num_modes > FUTURE_STEPS)
    if bad.size:
        raise ValueError(
            f"{where(bad[0])}: K = {num_modes[bad[0]]} modes; the official evaluator takes at most 6 "
            "(use compat='fixed')"
        )
    if top_k == 5:
        bad = np.flatnonzero(num_modes < 5)
        if bad.size:
            raise ValueError(
                f"{where(bad[0])}: K = {num_modes[bad[0]]} modes with top_k=5; the official evaluator "
                "reads five modes (use top_k=1 or compat='fixed')"
            )


@dataclass(frozen=True)
class _Agents:
    """The scored ground truth (G agents) or predictions (P), gathered for the matching."""

    frame: np.ndarray  # (N,) int64
    cls: np.ndarray  # (N,) int64
    xy: np.ndarray  # (N, 2) float64
    profile: np.ndarray  # (N,) int64: ground truth's motion profile, a prediction's false-positive cohort
    future: np.ndarray | None = None  # ground truth (G, 6, 2)
    num_future: np.ndarray | None = None  # ground truth (G,)
    det: np.ndarray | None = None  # predictions (P,) detection score
    num_modes: np.ndarray | None = None  # predictions (P,)
    scores: np.ndarray | None = None  # predictions (P, K), -inf past num_modes
    traj: np.ndarray | None = None  # predictions (P, K, 6, 2) float64
    top_mode: np.ndarray | None = None  # predictions (P,)


def _scored_ground_truth(gt: GroundTruthAgents, max_range_m: float) -> _Agents:
    """Ground truth within range, of a scored class."""
    sel = np.flatnonzero((norm2(gt.xy - gt.ego_xy) < max_range_m) & (gt.class_id >= 0))
    xy, fut, n, cls = gt.xy[sel], gt.future_xy[sel], gt.num_future[sel], gt.class_id[sel]
    return _Agents(gt.frame[sel], cls, xy, _gt_profiles(xy, fut, n, cls), future=fut, num_future=n)


def _scored_predictions(
    pred: PredictionArrays, gt: GroundTruthAgents, num_modes: np.ndarray, max_range_m: float, compat: str
) -> _Agents:
    """Predictions of scored frames within range, in the official order (frame, then list order)."""
    k_max = pred.trajectories.shape[1]
    frame_all = pred.frame.astype(np.int64)
    xy_all = pred.xy.astype(np.float64)
    if len(pred):
        inside = gt.frame_evaluated[frame_all] & (norm2(xy_all - gt.frame_ego_xy[frame_all]) < max_range_m)
    else:
        inside = np.zeros(0, dtype=bool)
    sel = np.flatnonzero(inside)
    if (np.diff(frame_all[sel]) < 0).any():  # a stable sort of sorted frames changes nothing
        sel = sel[np.argsort(frame_all[sel], kind="stable")]
    num_p = len(sel)
    cls = pred.class_id[sel].astype(np.int64, copy=False)
    xy = xy_all[sel]
    p_k = num_modes[sel]
    scores = pred.mode_scores[sel].astype(np.float64, copy=False)
    if pred.num_modes is not None:
        scores = np.where(np.arange(k_max)[None, :] < p_k[:, None], scores, -np.inf)
    traj = pred.trajectories[sel].astype(np.float64, copy=False)
    rows = np.arange(num_p)
    top_mode = np.argmax(scores, axis=1) if num_p else np.zeros(0, dtype=np.int64)

    # Cohort of an unmatched prediction: the profile of its top-scored mode.
    tol_steps = p_k if compat == "av2" else np.full(num_p, FUTURE_STEPS)
    if pred.profile_float32 is not None:
        f32 = pred.profile_float32[sel]
    else:
        f32 = np.full(num_p, pred.trajectories.dtype == np.float32 and pred.xy.dtype == np.float32)
    if not f32.any():  # all in float64: no split
        fp_prof = _pred_profiles(traj[rows, top_mode], xy, cls, tol_steps)
    else:
        fp_prof = np.empty(num_p, dtype=np.int64)
        for mask, dtype in ((~f32, np.float64), (f32, np.float32)):
            if mask.any():
                fp_prof[mask] = _pred_profiles(
                    traj[rows[mask], top_mode[mask]].astype(dtype),
                    xy[mask].astype(dtype),
                    cls[mask],
                    tol_steps[mask],
                )
    return _Agents(
        frame_all[sel],
        cls,
        xy,
        fp_prof,
        det=pred.detection_scores[sel].astype(np.float64, copy=False),
        num_modes=p_k,
        scores=scores,
        traj=traj,
        top_mode=top_mode,
    )


def _pair_errors(p: _Agents, g: _Agents, ep, eg, top_k: int, compat: str):
    """ADE and FDE over the ground truth's n steps of each candidate pair, with its chosen mode."""
    num_p, k_max = p.scores.shape
    if top_k == 1:
        modes = p.top_mode[:, None]
        mode_ok = np.ones((num_p, 1), dtype=bool)
    elif compat == "av2":
        modes = np.broadcast_to(np.arange(5), (num_p, 5))
        mode_ok = np.ones((num_p, 5), dtype=bool)
    else:
        kc = min(top_k, k_max)
        modes = np.argsort(-p.scores, axis=1, kind="stable")[:, :kc]
        mode_ok = np.arange(kc)[None, :] < p.num_modes[:, None]
    err = norm2(g.future[eg][:, None] - p.traj[ep[:, None], modes[ep]])  # (E, Kc, 6)
    return pair_errors(err, g.num_future[eg], np.ascontiguousarray(mode_ok[ep]), top_k != 1)


def _evaluate(pred: PredictionArrays, gt: GroundTruthAgents, g: _Agents, top_k, max_range_m, compat, where):
    k_max = pred.trajectories.shape[1]
    num_modes = np.full(len(pred), k_max, dtype=np.int64) if pred.num_modes is None else pred.num_modes.astype(np.int64)
    _check_modes(num_modes, top_k, compat, where)
    p = _scored_predictions(pred, gt, num_modes, max_range_m, compat)
    num_p = len(p.frame)

    # Priority: per class, decreasing detection score; ties as the official sorted(...)[::-1].
    pos = np.arange(num_p)
    tie = -pos if compat == "av2" else pos
    order = np.lexsort((tie, -p.det, p.cls))

    # Candidate pairs (same frame and class, closer than the largest threshold).
    ep, eg, ed = _candidate_pairs(
        p.frame * NUM_CLASSES + p.cls,
        p.xy,
        g.frame * NUM_CLASSES + g.cls,
        g.xy,
        gt.frame_ego_xy[p.frame],
        gt.frame_ego_xy[g.frame],
        DISTANCE_THRESHOLDS_M[-1],
    )
    e_ade, e_fde = _pair_errors(p, g, ep, eg, top_k, compat)
    # The edges of each prediction contiguous, nearest first (ties: the earlier ground truth).
    by_pred = np.lexsort((eg, ed, ep))
    edge_start = np.searchsorted(ep[by_pred], np.arange(num_p + 1))
    ap, ade, fde, num_gt = score_cells(
        order,
        p.cls,
        p.profile,
        edge_start,
        eg[by_pred],
        ed[by_pred],
        e_ade[by_pred],
        e_fde[by_pred],
        g.profile,
        g.cls,
        g.num_future,
        *_CELL_CONSTANTS,
    )
    return _result(ap, ade, fde, num_gt, compat)


def _result(ap, ade, fde, num_gt, compat) -> ForecastingResult:
    if compat == "av2":
        # The official round(np.mean(list of 4 APs), 3) per cell; np.mean over the last axis and
        # np.round give the same bits row by row (tested), NaN where there is no ground truth.
        map_f = np.round(np.mean(ap, axis=-1), NUM_DECIMALS)
        ade = np.round(ade, NUM_DECIMALS)
        fde = np.round(fde, NUM_DECIMALS)
    else:
        map_f = np.mean(ap, axis=-1)
    return ForecastingResult(map_f=map_f, ade=ade, fde=fde, ap=ap, num_gt=num_gt, compat=compat)


_FUSED_NORMS = _kernel_norm_form()  # None: every metric runs as numpy's (the oracle)

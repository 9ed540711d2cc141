"""Track <-> ground-truth assignment: the four finetuning strategies of Valeo4Cast.

A predicted track is given the future of the ground-truth object it is matched to, so that a
forecaster can be finetuned on imperfect tracked pasts. The paper compares four strategies,
{one-to-one, many-to-one} x {distance at t = 0, mean distance over the past steps both exist at},
with a 2 m threshold; an unmatched track gets no target.

- one-to-one: a minimum-cost assignment (scipy's Hungarian solver) on the distance, pairs at or beyond
  the threshold forbidden: each ground truth serves at most one track.
- many-to-one: every track takes its nearest ground truth under the threshold, so duplicates of one
  object (left by the ensembling, or by a fragmented track) all learn its future.
- t0: the distance between the current centres.
- past: the mean centre distance over the history steps where both the track and the ground truth
  exist; none in common means no match.

Matching ignores classes: a track whose class is wrong still follows the object it tracks, and its
target carries the ground truth's class.
"""

from __future__ import annotations

from dataclasses import dataclass

import numba
import numpy as np
from scipy.optimize import linear_sum_assignment

from v4c_env.summation import pairwise_sum

STRATEGIES: tuple[str, ...] = ("one_to_one_t0", "one_to_one_past", "many_to_one_t0", "many_to_one_past")
DEFAULT_THRESHOLD_M = 2.0


@dataclass(frozen=True)
class Match:
    """The result of matching P tracks to G ground-truth objects.

    Attributes:
        gt_index: (P,) int64, the matched ground truth, -1 for an unmatched track.
        distance: (P,) float64, the matching distance, inf for an unmatched track.
    """

    gt_index: np.ndarray
    distance: np.ndarray

    @property
    def matched(self) -> np.ndarray:
        return self.gt_index >= 0


def distances(
    track_xy: np.ndarray,
    track_mask: np.ndarray,
    gt_xy: np.ndarray,
    gt_mask: np.ndarray,
    over: str,
) -> np.ndarray:
    """(P, G) distances between tracks and ground truth, inf where they cannot be compared.

    The plain numpy definition (and the oracle of `match_all`'s compiled pass).

    Args:
        track_xy: (P, H, 2) centres over the history, the last step being now.
        track_mask: (P, H) bool.
        gt_xy: (G, H, 2), the same sweeps.
        gt_mask: (G, H) bool.
        over: "t0" (the last step only) or "past" (mean over the steps both exist at).
    """
    _check_histories(track_xy, track_mask, gt_xy, gt_mask)
    if over not in ("t0", "past"):
        raise ValueError(f"distance must be 't0' or 'past', got {over!r}")
    if over == "t0":
        diff = track_xy[:, None, -1] - gt_xy[None, :, -1]
        d = np.sqrt(np.einsum("pgc,pgc->pg", diff, diff))
        return np.where(track_mask[:, None, -1] & gt_mask[None, :, -1], d, np.inf)
    both = track_mask[:, None] & gt_mask[None]  # (P, G, H)
    diff = track_xy[:, None] - gt_xy[None]
    d = np.sqrt(np.einsum("pghc,pghc->pgh", diff, diff))
    count = both.sum(axis=-1)
    total = np.where(both, d, 0.0).sum(axis=-1)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(count > 0, total / count, np.inf)


def _check_histories(track_xy, track_mask, gt_xy, gt_mask) -> None:
    for name, value in (("track_xy", track_xy), ("gt_xy", gt_xy)):
        if np.ndim(value) != 3 or np.shape(value)[2] != 2:
            raise ValueError(f"{name} must have shape (n, H, 2), got {np.shape(value)}")
    p, g, h = len(track_xy), len(gt_xy), track_xy.shape[1]
    if gt_xy.shape[1] != h or np.shape(track_mask) != (p, h) or np.shape(gt_mask) != (g, h):
        raise ValueError(
            f"histories disagree: track_xy {track_xy.shape}, track_mask {np.shape(track_mask)}, "
            f"gt_xy {gt_xy.shape}, gt_mask {np.shape(gt_mask)}"
        )


def match(
    track_xy: np.ndarray,
    track_mask: np.ndarray,
    gt_xy: np.ndarray,
    gt_mask: np.ndarray,
    strategy: str,
    threshold_m: float = DEFAULT_THRESHOLD_M,
) -> Match:
    """Match tracks to ground truth with one of `STRATEGIES` (shapes as in `distances`)."""
    cardinality, over = split_strategy(strategy)
    p, g = track_xy.shape[0], gt_xy.shape[0]
    if p == 0 or g == 0:
        return assign(np.full((p, g), np.inf), cardinality, threshold_m)
    return assign(distances(track_xy, track_mask, gt_xy, gt_mask, over), cardinality, threshold_m)


def split_strategy(strategy: str) -> tuple[str, str]:
    """("one_to_one" | "many_to_one", "t0" | "past") of a strategy name."""
    if strategy not in STRATEGIES:
        raise ValueError(f"unknown matching strategy {strategy!r}; valid strategies: {', '.join(STRATEGIES)}")
    cardinality, over = strategy.rsplit("_", 1)
    return cardinality, over


def assign(d: np.ndarray, cardinality: str, threshold_m: float = DEFAULT_THRESHOLD_M) -> Match:
    """Assignment on a (P, G) distance matrix: "one_to_one" or "many_to_one", pairs < threshold_m."""
    if cardinality not in ("one_to_one", "many_to_one"):
        raise ValueError(f"cardinality must be 'one_to_one' or 'many_to_one', got {cardinality!r}")
    if np.ndim(d) != 2:
        raise ValueError(f"distances must be a (P, G) matrix, got shape {np.shape(d)}")
    p, g = d.shape
    gt_index = np.full(p, -1, dtype=np.int64)
    distance = np.full(p, np.inf)
    if p == 0 or g == 0:
        return Match(gt_index, distance)
    allowed = d < threshold_m
    if cardinality == "many_to_one":
        best = np.argmin(d, axis=1)
        ok = allowed[np.arange(p), best]
        gt_index[ok] = best[ok]
        distance[ok] = d[np.arange(p), best][ok]
        return Match(gt_index, distance)
    # Only tracks and objects with an allowed pair take part; forbidden pairs cost more than any set
    # of allowed ones, so the solver never trades an allowed match for them.
    rows_in = np.flatnonzero(allowed.any(axis=1))
    cols_in = np.flatnonzero(allowed.any(axis=0))
    if rows_in.size == 0:
        return Match(gt_index, distance)
    sub = d[rows_in][:, cols_in]
    sub_allowed = sub < threshold_m
    cost = np.where(sub_allowed, sub, threshold_m * (sub.shape[0] + sub.shape[1] + 1))
    rows, cols = linear_sum_assignment(cost)
    keep = sub_allowed[rows, cols]
    gt_index[rows_in[rows[keep]]] = cols_in[cols[keep]]
    distance[rows_in[rows[keep]]] = sub[rows[keep], cols[keep]]
    return Match(gt_index, distance)


def match_all(
    track_xy: np.ndarray,
    track_mask: np.ndarray,
    gt_xy: np.ndarray,
    gt_mask: np.ndarray,
    threshold_m: float = DEFAULT_THRESHOLD_M,
) -> dict[str, Match]:
    """`{strategy: match(..., strategy, threshold_m)}` for all four `STRATEGIES` at once (shapes as in
    `distances`): both distances in one compiled pass, pairs provably at or beyond the threshold
    skipped, the many-to-one choice compiled, the one-to-one assignment scipy's."""
    _check_histories(track_xy, track_mask, gt_xy, gt_mask)
    by_over = _distance_matrices(
        np.ascontiguousarray(track_xy, dtype=np.float64),
        np.ascontiguousarray(track_mask, dtype=np.bool_),
        np.ascontiguousarray(gt_xy, dtype=np.float64),
        np.ascontiguousarray(gt_mask, dtype=np.bool_),
        float(threshold_m),
    )
    out = {}
    for strategy in STRATEGIES:
        cardinality, over = split_strategy(strategy)
        d = by_over[0] if over == "t0" else by_over[1]
        if cardinality == "many_to_one":
            out[strategy] = Match(*_nearest_below(d, float(threshold_m)))
        else:
            out[strategy] = _one_to_one(d, float(threshold_m))
    return out


def _one_to_one(d: np.ndarray, threshold_m: float) -> Match:
    """`assign(d, "one_to_one", threshold_m)`: the block of tracks and objects with an allowed pair
    gathered by a compiled loop, then scipy's solver on it, as there."""
    rows_in, cols_in, cost = _allowed_block(d, threshold_m)
    gt_index = np.full(d.shape[0], -1, dtype=np.int64)
    distance = np.full(d.shape[0], np.inf)
    if rows_in.size:
        rows, cols = linear_sum_assignment(cost)
        _keep_allowed(d, threshold_m, rows_in[rows], cols_in[cols], gt_index, distance)
    return Match(gt_index, distance)


@numba.njit(cache=True)
def _allowed_block(d, threshold):
    """Rows and columns of `d` with an entry below the threshold, and the cost `assign` gives the
    solver on that block (forbidden pairs cost more than any set of allowed ones)."""
    p, g = d.shape
    row_ok = np.zeros(p, dtype=np.bool_)
    col_ok = np.zeros(g, dtype=np.bool_)
    for i in range(p):
        for j in range(g):
            if d[i, j] < threshold:
                row_ok[i] = col_ok[j] = True
    rows_in, cols_in = np.flatnonzero(row_ok), np.flatnonzero(col_ok)
    forbidden = threshold * (rows_in.size + cols_in.size + 1)
    cost = np.empty((rows_in.size, cols_in.size))
    for a in range(rows_in.size):
        for b in range(cols_in.size):
            v = d[rows_in[a], cols_in[b]]
            cost[a, b] = v if v < threshold else forbidden
    return rows_in, cols_in, cost


@numba.njit(cache=True)
def _keep_allowed(d, threshold, rows, cols, gt_index, distance):
    """The solver's pairs that are allowed, into gt_index and distance (in place)."""
    for k in range(rows.size):
        v = d[rows[k], cols[k]]
        if v < threshold:
            gt_index[rows[k]] = cols[k]
            distance[rows[k]] = v


@numba.njit(cache=True)
def _distance_matrices(track_xy, track_mask, gt_xy, gt_mask, max_m):
    """(t0, past) (P, G) distances as `distances` computes them, bit for bit below max_m; one
    provably >= max_m may be inf: for t0 its square, for the past the bounding boxes of the two
    histories that far apart (every shared step is), or the distances of the first shared steps
    already summing to max_m times their number (the rest only adds)."""
    p, h = track_mask.shape
    g = gt_mask.shape[0]
    t0 = np.full((p, g), np.inf)
    past = np.full((p, g), np.inf)
    t_box = _bounding_boxes(track_xy, track_mask)
    g_box = _bounding_boxes(gt_xy, gt_mask)
    step = np.empty(h)
    bound = max_m * (1.0 + 1e-6) + 1e-6  # slack for the rounding of the bounds
    last = h - 1
    for i in range(p):
        for j in range(g):
            if track_mask[i, last] and gt_mask[j, last]:
                dx = track_xy[i, last, 0] - gt_xy[j, last, 0]
                dy = track_xy[i, last, 1] - gt_xy[j, last, 1]
                squared = dx * dx + dy * dy
                if squared < bound * bound:
                    t0[i, j] = np.sqrt(squared)
            gap_x = max(0.0, t_box[i, 0] - g_box[j, 2], g_box[j, 0] - t_box[i, 2])
            gap_y = max(0.0, t_box[i, 1] - g_box[j, 3], g_box[j, 1] - t_box[i, 3])
            if gap_x * gap_x + gap_y * gap_y >= bound * bound:  # also a history without a step (inf)
                continue
            count = 0
            for k in range(h):
                count += track_mask[i, k] and gt_mask[j, k]
            if count == 0:
                continue
            far = bound * count
            running = 0.0
            for k in range(h):
                if track_mask[i, k] and gt_mask[j, k]:
                    dx = track_xy[i, k, 0] - gt_xy[j, k, 0]
                    dy = track_xy[i, k, 1] - gt_xy[j, k, 1]
                    step[k] = np.sqrt(dx * dx + dy * dy)
                    running += step[k]
                    if running >= far:
                        break
                else:
                    step[k] = 0.0
            else:
                past[i, j] = pairwise_sum(step, 0, h) / count
    return t0, past


@numba.njit(cache=True)
def _bounding_boxes(xy, mask):
    """(n, 4) lo_x, lo_y, hi_x, hi_y of each history's valid points (inf, inf, -inf, -inf if none)."""
    n, h = mask.shape
    box = np.empty((n, 4))
    for i in range(n):
        box[i, 0] = box[i, 1] = np.inf
        box[i, 2] = box[i, 3] = -np.inf
        for k in range(h):
            if mask[i, k]:
                box[i, 0] = min(box[i, 0], xy[i, k, 0])
                box[i, 1] = min(box[i, 1], xy[i, k, 1])
                box[i, 2] = max(box[i, 2], xy[i, k, 0])
                box[i, 3] = max(box[i, 3], xy[i, k, 1])
    return box


@numba.njit(cache=True)
def _nearest_below(d, threshold):
    """Many-to-one: each row's first smallest entry (`np.argmin`), kept when below the threshold."""
    p, g = d.shape
    gt_index = np.full(p, -1, dtype=np.int64)
    distance = np.full(p, np.inf)
    for i in range(p):
        best = 0
        for j in range(1, g):
            if d[i, j] < d[i, best]:
                best = j
        if g and d[i, best] < threshold:
            gt_index[i] = best
            distance[i] = d[i, best]
    return gt_index, distance

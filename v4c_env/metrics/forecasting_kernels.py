"""The compiled half of the forecasting metric: greedy matching, AP, ADE and FDE of every cell, as
plain loops (numba) over candidate pairs that `forecasting_core` found and measured.

Exactness. Every float operation that reaches a figure is numpy's: the same IEEE operations in the
same order. Sums are numpy's (`summation.pairwise_sum`), and `interp` is `np.interp`'s algorithm
(bracket by the largest xp <= x, exact hits and the last point take fp, the slope of a bracket as
numpy computes it); tests hold both to numpy on random inputs, and the whole metric to the official
av2 evaluator.
"""

from __future__ import annotations

import math

import numba
import numpy as np

from v4c_env.geometry import fma
from v4c_env.summation import pairwise_sum


@numba.njit(cache=True, error_model="numpy")
def interp(x, xp, fp, n, right, out):
    """`np.interp(x, xp[:n], fp[:n], right=right)` into out (len(x),); xp non-decreasing, n >= 1."""
    slopes = np.empty(max(n - 1, 0))
    precomputed = n <= x.size  # numpy precomputes the slopes when there are no more than points
    if precomputed:
        for i in range(n - 1):
            slopes[i] = (fp[i + 1] - fp[i]) / (xp[i + 1] - xp[i])
    j = 0
    for i in range(x.size):
        v = x[i]
        if n == 1:
            out[i] = fp[0] if v == xp[0] else (fp[0] if v < xp[0] else right)
            continue
        if v < xp[0]:
            out[i] = fp[0]
            continue
        if v > xp[n - 1]:
            out[i] = right
            continue
        # The largest j with xp[j] <= v (x is sorted in our use, so start from the last bracket).
        if j > 0 and xp[j] > v:
            j = 0
        while j + 1 < n and xp[j + 1] <= v:
            j += 1
        if j == n - 1 or xp[j] == v:
            out[i] = fp[j]
            continue
        slope = slopes[j] if precomputed else (fp[j + 1] - fp[j]) / (xp[j + 1] - xp[j])
        value = slope * (v - xp[j]) + fp[j]
        if np.isnan(value):
            value = slope * (v - xp[j + 1]) + fp[j + 1]
            if np.isnan(value) and fp[j] == fp[j + 1]:
                value = fp[j]
        out[i] = value


@numba.njit(cache=True, error_model="numpy")
def pair_errors(err, num_future, mode_ok, best_of):
    """ADE and FDE of each candidate pair over the ground truth's n steps.

    Args:
        err: (E, Kc, 6) float64 distances of each pair's modes to the ground truth at each step.
        num_future: (E,) int64 n, 1..6; mode_ok: (E, Kc) bool, the modes that exist.
        best_of: take the mode of least ADE (top_k > 1; no mode when every ADE is infinite, as the
            official loop: a miss with FDE inf); else the one mode given.

    Returns:
        e_ade, e_fde: (E,) float64. The ADE is summed step by step as the official np.mean of the
        n errors (the padding adds exact zeros).
    """
    num_e, num_k, num_steps = err.shape
    e_ade = np.empty(num_e)
    e_fde = np.empty(num_e)
    for e in range(num_e):
        n = num_future[e]
        best, best_ade = 0, np.inf
        for k in range(num_k):
            total = err[e, k, 0]
            for step in range(1, num_steps):
                total = total + (err[e, k, step] if step < n else 0.0)
            ade = total / n if mode_ok[e, k] else np.inf
            if k == 0 or ade < best_ade:  # np.argmin: the first least
                best, best_ade = k, ade
        e_ade[e] = best_ade
        fde = err[e, best, n - 1]
        e_fde[e] = np.inf if best_of and np.isinf(best_ade) else fde
    return e_ade, e_fde


@numba.njit(cache=True)
def greedy_cohorts(order, edge_start, eg, ed, g_profile, num_g, thresholds, num_profiles):
    """The official greedy matching of every (threshold, profile) cohort.

    Predictions in priority `order` (P,) each take their nearest untaken ground truth of the
    cohort's profile closer than the threshold; the edges (candidate pairs) of prediction p are
    edge_start[p]..edge_start[p + 1], nearest first, ties by ground-truth index (eg), ed their
    distances.

    Returns:
        (T, S, P) int64: the edge each prediction (in priority order) matched with, or -1.
    """
    num_p = order.size
    won = np.full((thresholds.size, num_profiles, num_p), -1, dtype=np.int64)
    taken = np.zeros(num_g, dtype=np.bool_)
    for t in range(thresholds.size):
        for s in range(num_profiles):
            taken[:] = False
            for q in range(num_p):
                p = order[q]
                for e in range(edge_start[p], edge_start[p + 1]):
                    if ed[e] >= thresholds[t]:
                        break
                    g = eg[e]
                    if g_profile[g] == s and not taken[g]:
                        taken[g] = True
                        won[t, s, q] = e
                        break
    return won


@numba.njit(cache=True, error_model="numpy")
def average_precision(matched, hit, fp_prof, cls, num_gt, recall_points):
    """AP of every (profile, class, threshold) cell: the official
    `np.mean(np.interp(recall_points, recall, precision, right=0))` of each cell's sequence (its
    class's predictions in priority order that are matched in the cell or fall in its profile as
    false positives).

    Args:
        matched, hit: (T, S, P) bool over predictions in priority order (class blocks contiguous).
        fp_prof: (P,) int64 profile of each prediction's top-scored mode; cls: (P,) int64, sorted.
        num_gt: (S, C) int64 ground-truth count of each cell; recall_points: (R,) float64.

    Returns:
        (S, C, T) float64: AP, 0 for a cell with ground truth but no true positive, NaN without.
    """
    num_t, num_s, num_p = matched.shape
    num_c = num_gt.shape[1]
    ap = np.full((num_s, num_c, num_t), np.nan)
    for s in range(num_s):
        for c in range(num_c):
            if num_gt[s, c] > 0:
                ap[s, c, :] = 0.0
    precision = np.empty(num_p)
    recall = np.empty(num_p)
    values = np.empty(recall_points.size)
    a = 0
    while a < num_p:
        c = cls[a]
        b = a
        while b < num_p and cls[b] == c:
            b += 1
        for s in range(num_s):
            if num_gt[s, c] == 0:
                continue
            npos = float(num_gt[s, c])
            for t in range(num_t):
                n = 0
                tp = 0
                for q in range(a, b):
                    if matched[t, s, q] or fp_prof[q] == s:
                        tp += hit[t, s, q]
                        n += 1
                        precision[n - 1] = tp / n
                        recall[n - 1] = tp / npos
                if tp == 0:
                    continue
                interp(recall_points, recall, precision, n, 0.0, values)
                ap[s, c, t] = pairwise_sum(values, 0, values.size) / values.size
        a = b
    return ap


@numba.njit(cache=True, error_model="numpy")
def score_cells(
    order,
    cls,
    fp_prof,
    edge_start,
    eg,
    ed,
    e_ade,
    e_fde,
    g_profile,
    g_cls,
    g_num_future,
    thresholds,
    tp_threshold,
    scalar,
    speed,
    recall_points,
    max_displacement,
    num_profiles,
    num_classes,
):
    """Matching, AP, ADE and FDE of every cell from the candidate pairs.

    Args:
        order: (P,) int64 predictions in priority order (class blocks, then decreasing score);
            cls (P,) int64 and fp_prof (P,) int64 (the profile of the top-scored mode) by prediction.
        edge_start: (P + 1,) int64; the edges of prediction p are edge_start[p]..edge_start[p + 1],
            nearest first, ties by ground-truth index. eg: (E,) int64 their ground truth; ed, e_ade,
            e_fde: (E,) float64 distance, ADE and FDE (with the chosen mode).
        g_profile, g_cls, g_num_future: (G,) int64 of the scored ground truth.
        thresholds: (T,) float64 distances; tp_threshold: the index whose matches give ADE and FDE;
        scalar: (7,) FORECAST_SCALAR; speed: (C,) mean speed by class.

    Returns:
        ap (S, C, T), ade (S, C), fde (S, C) float64, and num_gt (S, C) int64.
    """
    num_g = g_profile.size
    num_gt = np.zeros((num_profiles, num_classes), dtype=np.int64)
    for g in range(num_g):
        num_gt[g_profile[g], g_cls[g]] += 1
    won = greedy_cohorts(order, edge_start, eg, ed, g_profile, num_g, thresholds, num_profiles)
    num_t, num_s, num_p = won.shape
    matched = won >= 0
    hit = np.zeros(won.shape, dtype=np.bool_)
    for t in range(num_t):
        for s in range(num_s):
            for q in range(num_p):
                e = won[t, s, q]
                if e >= 0:
                    g = eg[e]
                    hit[t, s, q] = e_fde[e] < thresholds[t] + scalar[g_num_future[g]] * speed[g_cls[g]]
    cls_o = cls[order]
    ap = average_precision(matched, hit, fp_prof[order], cls_o, num_gt, recall_points)

    ade = np.full((num_s, num_classes), np.nan)
    fde = np.full((num_s, num_classes), np.nan)
    t = tp_threshold
    errors_a = np.empty(num_p)
    errors_f = np.empty(num_p)
    for s in range(num_s):
        for c in range(num_classes):
            if num_gt[s, c] == 0:
                continue
            n = 0
            any_hit = False
            for q in range(num_p):
                if cls_o[q] == c and matched[t, s, q]:
                    errors_a[n] = e_ade[won[t, s, q]]
                    errors_f[n] = e_fde[won[t, s, q]]
                    any_hit |= hit[t, s, q]
                    n += 1
            if not any_hit:
                ade[s, c] = fde[s, c] = max_displacement
                continue
            ade[s, c] = min(pairwise_sum(errors_a, 0, n) / n, max_displacement)
            fde[s, c] = min(pairwise_sum(errors_f, 0, n) / n, max_displacement)
    return ap, ade, fde, num_gt


@numba.njit(cache=True)
def norm2_scalar(x, y, fused):
    """The norm of one 2-vector as `np.vecdot` computes it: with `fused`, x*x then one fused
    multiply-add (BLAS dot on an FMA CPU), else x*x + y*y rounded twice (numpy builds whose vecdot
    does not fuse). `forecasting_core` picks the form that equals numpy's at import, or none."""
    if fused:
        return math.sqrt(fma(y, y, x * x))
    return math.sqrt(x * x + y * y)


@numba.njit(cache=True)
def norms2(v, fused):
    """(N,) `norm2_scalar` of each row of (N, 2) float64 v (the import-time check)."""
    out = np.empty(v.shape[0])
    for i in range(v.shape[0]):
        out[i] = norm2_scalar(v[i, 0], v[i, 1], fused)
    return out


@numba.njit(cache=True)
def _pred_profile(traj, p, mode, px, py, threshold, fused):
    """The official trajectory_type of prediction p's mode (float64), as `forecasting_core`'s numpy."""
    vx = (traj[p, mode, 0, 0] - px) / 0.5
    vy = (traj[p, mode, 0, 1] - py) / 0.5
    lx = px + 3.0 * vx
    ly = py + 3.0 * vy
    fx = traj[p, mode, traj.shape[2] - 1, 0]
    fy = traj[p, mode, traj.shape[2] - 1, 1]
    if norm2_scalar(fx - px, fy - py, fused) < threshold:
        return 0
    if norm2_scalar(fx - lx, fy - ly, fused) < threshold:
        return 1
    return 2


@numba.njit(cache=True)
def _gather(xy, traj, scores, cls, frame, ego_xy, evaluated, max_range, av2, scalar, speed, fused):
    """The forecasts of scored frames in range of their frame's ego, in list order: (Q,) their
    rows, classes, top-scored modes and false-positive cohorts (the profile of the top mode)."""
    num_all, num_k, num_steps = traj.shape[0], traj.shape[1], traj.shape[2]
    sel = np.empty(num_all, dtype=np.int64)
    num_p = 0
    for i in range(num_all):
        f = frame[i]
        if evaluated[f] and norm2_scalar(xy[i, 0] - ego_xy[f, 0], xy[i, 1] - ego_xy[f, 1], fused) < max_range:
            sel[num_p] = i
            num_p += 1
    p_cls = np.empty(num_p, dtype=np.int64)
    top_mode = np.empty(num_p, dtype=np.int64)
    fp_prof = np.empty(num_p, dtype=np.int64)
    tol = num_k if av2 else num_steps
    for q in range(num_p):
        i = sel[q]
        p_cls[q] = cls[i]
        best = 0
        for k in range(1, num_k):  # np.argmax: the first largest
            if scores[i, k] > scores[i, best]:
                best = k
        top_mode[q] = best
        threshold = 1 + scalar[tol] * speed[cls[i]]
        fp_prof[q] = _pred_profile(traj, i, best, xy[i, 0], xy[i, 1], threshold, fused)
    return sel[:num_p], p_cls, top_mode, fp_prof


@numba.njit(cache=True)
def _priority(p_cls, p_det, av2):
    """The official priority, `np.lexsort((tie, -det, cls))` as stable sorts by each key in turn:
    by class, decreasing detection score, ties the later forecast first (av2) or the earlier."""
    num_p = p_cls.size
    order = np.arange(num_p)[::-1].copy() if av2 else np.arange(num_p)
    order = order[np.argsort(-p_det[order], kind="mergesort")]
    return order[np.argsort(p_cls[order], kind="mergesort")]


@numba.njit(cache=True)
def _modes(scores, sel, top_mode, top_k, av2):
    """(Q, Kc) the modes each forecast's pairs are scored with: its top mode (top_k 1), modes 0..4
    (the official top 5), or its top_k best-scored (`np.argsort(-scores, kind="stable")`)."""
    num_p, num_k = sel.size, scores.shape[1]
    num_kc = 1 if top_k == 1 else (5 if av2 else min(top_k, num_k))
    modes = np.empty((num_p, num_kc), dtype=np.int64)
    rank = np.empty(num_k, dtype=np.int64)
    for q in range(num_p):
        if top_k == 1:
            modes[q, 0] = top_mode[q]
            continue
        for k in range(num_k):
            rank[k] = k
        if not av2:
            for a in range(1, num_k):
                m = rank[a]
                b = a
                while b > 0 and -scores[sel[q], rank[b - 1]] > -scores[sel[q], m]:
                    rank[b] = rank[b - 1]
                    b -= 1
                rank[b] = m
        modes[q, :] = rank[:num_kc]
    return modes


@numba.njit(cache=True)
def _edges(xy, frame, sel, p_cls, g_start, g_cls, g_xy, max_dist, fused):
    """The candidate pairs (same frame and class, closer than max_dist) of each forecast, nearest
    first, ties by ground-truth index: edge_start (Q + 1,), eg (E,) int64, ed (E,) float64
    distances; the ground truth of frame f is g_start[f]..g_start[f + 1]."""
    num_p = sel.size
    size = 0
    for q in range(num_p):
        size += g_start[frame[sel[q]] + 1] - g_start[frame[sel[q]]]
    edge_start = np.zeros(num_p + 1, dtype=np.int64)
    eg = np.empty(size, dtype=np.int64)
    ed = np.empty(size)
    num_e = 0
    for q in range(num_p):
        i = sel[q]
        first = num_e
        for g in range(g_start[frame[i]], g_start[frame[i] + 1]):
            if g_cls[g] != p_cls[q]:
                continue
            d = norm2_scalar(g_xy[g, 0] - xy[i, 0], g_xy[g, 1] - xy[i, 1], fused)
            if not d < max_dist:
                continue
            b = num_e
            while b > first and ed[b - 1] > d:  # equal distances keep ground-truth order
                ed[b] = ed[b - 1]
                eg[b] = eg[b - 1]
                b -= 1
            ed[b] = d
            eg[b] = g
            num_e += 1
        edge_start[q + 1] = num_e
    return edge_start, eg[:num_e], ed[:num_e]


@numba.njit(cache=True, error_model="numpy")
def _frame_pair_errors(traj, sel, modes, edge_start, eg, g_future, g_num_future, best_of, fused):
    """`pair_errors` of the edges, the distances as `forecasting_core._pair_errors` takes them."""
    num_e, num_kc, num_steps = eg.size, modes.shape[1], traj.shape[2]
    err = np.empty((num_e, num_kc, num_steps))
    e_num_future = np.empty(num_e, dtype=np.int64)
    for q in range(sel.size):
        i = sel[q]
        for e in range(edge_start[q], edge_start[q + 1]):
            g = eg[e]
            e_num_future[e] = g_num_future[g]
            for k in range(num_kc):
                m = modes[q, k]
                for s in range(num_steps):
                    dx = g_future[g, s, 0] - traj[i, m, s, 0]
                    err[e, k, s] = norm2_scalar(dx, g_future[g, s, 1] - traj[i, m, s, 1], fused)
    return pair_errors(err, e_num_future, np.ones((num_e, num_kc), dtype=np.bool_), best_of)


@numba.njit(cache=True, error_model="numpy")
def frame_cells(
    xy,
    traj,
    scores,
    det,
    cls,
    frame,
    ego_xy,
    evaluated,
    max_range,
    g_start,
    g_cls,
    g_xy,
    g_future,
    g_num_future,
    g_profile,
    top_k,
    av2,
    thresholds,
    tp_threshold,
    scalar,
    speed,
    recall_points,
    max_displacement,
    num_profiles,
    num_classes,
    fused,
):
    """Every cell of the metric, from forecasts and their scored ground truth: the gathering,
    candidate pairs and pair errors of `forecasting_core` as loops, then `score_cells`.

    Args:
        xy (P, 2), traj (P, K, 6, 2), scores (P, K), det (P,) float64, cls and frame (P,) int64:
            the forecasts, frames non-decreasing, every mode existing.
        ego_xy: (F, 2) each frame's ego; evaluated: (F,) whether it is scored; max_range: metres.
        g_start: (F + 1,) int64, the ground truth of frame f is g_start[f]..g_start[f + 1];
        g_cls, g_num_future, g_profile (G,) int64, g_xy (G, 2), g_future (G, 6, 2) float64: the
            scored ground truth.
        top_k: 1, or the best of top_k modes; av2: the official modes 0..4 for top_k 5 and the
            official ties (else the top_k best-scored modes and ties to the earlier forecast).
        fused: the form of `norm2_scalar` that equals numpy's on this machine.

    Returns:
        As `score_cells`.
    """
    sel, p_cls, top_mode, fp_prof = _gather(
        xy, traj, scores, cls, frame, ego_xy, evaluated, max_range, av2, scalar, speed, fused
    )
    order = _priority(p_cls, det[sel], av2)
    modes = _modes(scores, sel, top_mode, top_k, av2)
    edge_start, eg, ed = _edges(xy, frame, sel, p_cls, g_start, g_cls, g_xy, thresholds[thresholds.size - 1], fused)
    e_ade, e_fde = _frame_pair_errors(traj, sel, modes, edge_start, eg, g_future, g_num_future, top_k != 1, fused)
    return score_cells(
        order,
        p_cls,
        fp_prof,
        edge_start,
        eg,
        ed,
        e_ade,
        e_fde,
        g_profile,
        g_cls,
        g_num_future,
        thresholds,
        tp_threshold,
        scalar,
        speed,
        recall_points,
        max_displacement,
        num_profiles,
        num_classes,
    )

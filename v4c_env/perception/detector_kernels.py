"""The detector's compiled loops (numba): the error processes' recursions, the per-box arithmetic of
one simulated model, the clutter's sweep loop, pair search and the ensembling's greedy merge.

Every kernel does the arithmetic of the plain-numpy version it replaced in the same order, so the
results are equal bit for bit (tests/perception/detector_oracle.py keeps those versions as the
oracles). Transcendental functions (exp, log1p, pow, arctan2, the logistic) stay numpy ufunc calls
on arrays, between the kernels: numpy evaluates them with its own SIMD code, whose last bit differs
from the C library's that a compiled loop calls.

The clutter kernel draws its random numbers itself, from the numpy Generator passed in: numba's
Generator methods consume the bit generator's stream as numpy's do and give the same numbers, so
the loop makes numpy's draws, in numpy's order, without a Python call per sweep.
"""

from __future__ import annotations

import math

import numba
import numpy as np


@numba.njit(cache=True)
def argsort_stable(keys):
    """(K,) int64 order of float64 `keys` (no NaN), ascending, equal keys in input order: a
    bottom-up merge sort, which numba compiles far faster than np.argsort's kinds."""
    n = keys.size
    order = np.arange(n)
    buffer = np.empty(n, dtype=np.int64)
    width = 1
    while width < n:
        for lo in range(0, n, 2 * width):
            mid, hi = min(lo + width, n), min(lo + 2 * width, n)
            a, b = lo, mid
            for k in range(lo, hi):
                if a < mid and (b >= hi or keys[order[a]] <= keys[order[b]]):
                    buffer[k] = order[a]
                    a += 1
                else:
                    buffer[k] = order[b]
                    b += 1
        order, buffer = buffer, order
        width *= 2
    return order


@numba.njit(cache=True)
def ar1_spans(eps, start, rho):
    """Stationary unit-variance AR(1) processes along each span start[n]:start[n + 1] of the rows
    of `eps` (S, M), one per column with coefficient rho[m] (M,): written over their innovations,
    which it returns. A span's first row is its innovation, the stationary law."""
    scale = np.sqrt(1.0 - rho * rho)
    for n in range(start.size - 1):
        for s in range(start[n] + 1, start[n + 1]):
            for m in range(eps.shape[1]):
                eps[s, m] = scale[m] * eps[s, m] + rho[m] * eps[s - 1, m]
    return eps


@numba.njit(cache=True)
def markov_spans(u, p_on, p_off, start, p_first):
    """(S,) bool two-state chains along each span start[n]:start[n + 1], stepped from uniforms
    `u` (S,): chain n is on at its span's first row with probability p_first[n] (N,), then
    switches on with p_on (S,) per row (clipped to [0, 1]) and off with p_off."""
    out = np.empty(u.size, dtype=np.bool_)
    for n in range(start.size - 1):
        if start[n + 1] == start[n]:
            continue
        state = u[start[n]] < p_first[n]
        out[start[n]] = state
        for s in range(start[n] + 1, start[n + 1]):
            if state:
                state = u[s] >= p_off
            else:
                state = u[s] < min(max(p_on[s], 0.0), 1.0)
            out[s] = state
    return out


@numba.njit(cache=True)
def first_invalid(boxes, velocities, visibility, valid):
    """(4, 2) int64: the first valid (sweep, track), in row-major order, whose box has a NaN or
    infinity, whose velocity has one, whose box has a size <= 0, whose visibility is negative;
    (-1, -1) where there is none. boxes (T, N, 7), velocities (T, N, D), visibility and valid (T, N)."""
    found = np.full((4, 2), -1, dtype=np.int64)
    T, N = valid.shape
    for t in range(T):
        for n in range(N):
            if not valid[t, n]:
                continue
            bad = (
                not _finite(boxes[t, n]),
                not _finite(velocities[t, n]),
                boxes[t, n, 3] <= 0 or boxes[t, n, 4] <= 0 or boxes[t, n, 5] <= 0,
                visibility[t, n] < 0,
            )
            for check in range(4):
                if bad[check] and found[check, 0] == -1:
                    found[check, 0] = t
                    found[check, 1] = n
    return found


@numba.njit(cache=True)
def _finite(values):
    for v in values:
        if not math.isfinite(v):
            return False
    return True


@numba.njit(cache=True)
def ego_frame(boxes, ego_translation, ego_rotation, valid):
    """Per sweep and track: the centre in the ego frame (T, N, 3), city_R_ego^T (c - t), and the
    2-D distance to the ego (T, N), 0 where not `valid` (padding rows hold the city origin)."""
    T, N = valid.shape
    ego = np.empty((T, N, 3))
    distance = np.zeros((T, N))
    for t in range(T):
        for n in range(N):
            dx = boxes[t, n, 0] - ego_translation[t, 0]
            dy = boxes[t, n, 1] - ego_translation[t, 1]
            dz = boxes[t, n, 2] - ego_translation[t, 2]
            for i in range(3):
                ego[t, n, i] = ego_rotation[t, 0, i] * dx + ego_rotation[t, 1, i] * dy + ego_rotation[t, 2, i] * dz
            if valid[t, n]:
                distance[t, n] = np.sqrt(dx * dx + dy * dy)
    return ego, distance


@numba.njit(cache=True)
def close_pairs(xy, group, radius):
    """Pairs (i < j) of points of one group with |xy[i] - xy[j]| <= radius, sorted by i then j, and
    their distances: xy (N, 2) float64, group (N,) int64."""
    n = xy.shape[0]
    by_group = np.arange(n)
    for a in range(1, n):
        if group[a] < group[a - 1]:
            by_group = argsort_stable(group.astype(np.float64))
            break
    # The x window only prunes; the rounding of sqrt(dx * dx) may sit an ulp below |dx|.
    window = radius * (1.0 + 1e-12) + 1e-12
    rows = [0]  # typed dummies, dropped at the end
    cols = [0]
    dists = [0.0]
    lo = 0
    while lo < n:
        hi = lo + 1
        while hi < n and group[by_group[hi]] == group[by_group[lo]]:
            hi += 1
        x = np.empty(hi - lo)
        for k in range(hi - lo):
            x[k] = xy[by_group[lo + k], 0]
        by_x = argsort_stable(x)
        members = np.empty(hi - lo, dtype=np.int64)
        for k in range(hi - lo):
            members[k] = by_group[lo + by_x[k]]
        for a in range(members.size):
            i = members[a]
            for b in range(a + 1, members.size):
                j = members[b]
                if xy[j, 0] - xy[i, 0] > window:
                    break
                dx = xy[i, 0] - xy[j, 0]
                dy = xy[i, 1] - xy[j, 1]
                d = np.sqrt(dx * dx + dy * dy)
                if d <= radius:
                    rows.append(min(i, j))
                    cols.append(max(i, j))
                    dists.append(d)
        lo = hi
    keys = np.empty(len(rows) - 1)
    for k in range(keys.size):
        keys[k] = rows[k + 1] * n + cols[k + 1]
    keep = argsort_stable(keys)
    i_out = np.empty(keep.size, dtype=np.int64)
    j_out = np.empty(keep.size, dtype=np.int64)
    d_out = np.empty(keep.size)
    for k in range(keep.size):
        i_out[k], j_out[k], d_out[k] = rows[keep[k] + 1], cols[keep[k] + 1], dists[keep[k] + 1]
    return i_out, j_out, d_out


@numba.njit(cache=True)
def rank_boxes(sweep, class_ids, scores, num_classes, num_sweeps):
    """(N,) int64 order by sweep, class, decreasing score, then input order; and the start of each
    (sweep, class) run in it (R + 1,). sweep in [0, num_sweeps), class_ids in [0, num_classes)."""
    n = scores.size
    # A counting sort by (sweep, class) keeps the input order within a run ...
    start = np.zeros(num_sweeps * num_classes + 1, dtype=np.int64)
    for a in range(n):
        start[sweep[a] * num_classes + class_ids[a] + 1] += 1
    start = np.cumsum(start)
    fill = start[:-1].copy()
    order = np.empty(n, dtype=np.int64)
    for a in range(n):
        key = sweep[a] * num_classes + class_ids[a]
        order[fill[key]] = a
        fill[key] += 1
    runs = np.zeros(start.size, dtype=np.int64)
    num_runs = 0
    for key in range(start.size - 1):
        lo, hi = start[key], start[key + 1]
        if hi == lo:
            continue
        # ... and a stable sort by decreasing score within it.
        _sort_by_decreasing_score(order, lo, hi, scores)
        num_runs += 1
        runs[num_runs] = hi
    return order, runs[: num_runs + 1].copy()


@numba.njit(cache=True)
def greedy_merge(order, run_starts, boxes, sin_yaw, cos_yaw, scores, radius):
    """The seed's greedy merge over ranked boxes: in rank order, a box that no earlier reference
    took is a reference and takes the later boxes of its run (sweep, class) closer than `radius`.

    Returns ref_rows (M,) input rows of the references in rank order, and per reference the sum of
    weights (M,), of weighted x, y, z, l, w, h (M, 6) and of weighted sin and cos of yaw (M,), each
    added in rank order (the order in which np.bincount adds them).
    """
    n = order.size
    xy = np.empty((n, 2))
    for a in range(n):
        xy[a, 0] = boxes[order[a], 0]
        xy[a, 1] = boxes[order[a], 1]
    owner = np.full(n, -1, dtype=np.int64)
    for r in range(run_starts.size - 1):
        lo, hi = run_starts[r], run_starts[r + 1]
        if hi - lo <= _SHORT_RUN:
            for a in range(lo, hi):
                if owner[a] == -1:
                    owner[a] = a
                    for b in range(a + 1, hi):
                        if owner[b] == -1 and _closer(xy, a, b, radius):
                            owner[b] = a
        else:
            _merge_long_run(xy, owner, lo, hi, radius)
    slot = np.full(n, -1, dtype=np.int64)
    m = 0
    for a in range(n):
        if owner[a] == a:
            slot[a] = m
            m += 1
    ref_rows = np.empty(m, dtype=np.int64)
    total = np.zeros(m)
    merged = np.zeros((m, 6))
    sin_sum = np.zeros(m)
    cos_sum = np.zeros(m)
    for a in range(n):
        row = order[a]
        k = slot[owner[a]]
        if owner[a] == a:
            ref_rows[k] = row
        w = max(scores[row], 1e-9)
        total[k] += w
        for c in range(6):
            merged[k, c] += w * boxes[row, c]
        sin_sum[k] += w * sin_yaw[row]
        cos_sum[k] += w * cos_yaw[row]
    return ref_rows, total, merged, sin_sum, cos_sum


@numba.njit(cache=True)
def _sort_by_decreasing_score(index, lo, hi, scores):
    """Stable in-place sort of index[lo:hi] by decreasing scores[index]: insertion for the short
    slices (runs of a class, a sweep's few classes), a merge sort for long ones."""
    if hi - lo > 64:
        negated = np.empty(hi - lo)
        part = np.empty(hi - lo, dtype=np.int64)
        for k in range(hi - lo):
            part[k] = index[lo + k]
            negated[k] = -scores[part[k]]
        by_score = argsort_stable(negated)
        for k in range(hi - lo):
            index[lo + k] = part[by_score[k]]
        return
    for a in range(lo + 1, hi):
        k = index[a]
        b = a
        while b > lo and scores[index[b - 1]] < scores[k]:
            index[b] = index[b - 1]
            b -= 1
        index[b] = k


# Runs up to this long are merged by testing every later box; longer ones through an x-sorted window.
_SHORT_RUN = 48


@numba.njit(cache=True)
def _closer(xy, a, b, radius):
    dx = xy[a, 0] - xy[b, 0]
    dy = xy[a, 1] - xy[b, 1]
    return np.sqrt(dx * dx + dy * dy) < radius


@numba.njit(cache=True)
def _merge_long_run(xy, owner, lo, hi, radius):
    """`greedy_merge`'s pass over the ranked boxes lo..hi-1 of one run, each reference scanning
    the boxes within `radius` of its x in the run sorted by x."""
    by_x = lo + argsort_stable(xy[lo:hi, 0])
    position = np.empty(hi - lo, dtype=np.int64)
    for p in range(hi - lo):
        position[by_x[p] - lo] = p
    # The x window only prunes; the exact test decides.
    window = radius * (1.0 + 1e-12) + 1e-12
    for a in range(lo, hi):
        if owner[a] != -1:
            continue
        owner[a] = a
        p = position[a - lo]
        for step in (-1, 1):
            q = p + step
            while 0 <= q < hi - lo and abs(xy[by_x[q], 0] - xy[a, 0]) <= window:
                b = by_x[q]
                if owner[b] == -1 and _closer(xy, a, b, radius):
                    owner[b] = a
                q += step


@numba.njit(cache=True)
def order_by_score(ref_rows, sweep, scores, num_sweeps):
    """Positions of the references (given in rank order) per sweep by decreasing score, ties in
    rank order; and each sweep's end in that order (num_sweeps,)."""
    m = ref_rows.size
    ends = np.zeros(num_sweeps, dtype=np.int64)
    for k in range(m):
        ends[sweep[ref_rows[k]]] += 1
    ends = np.cumsum(ends)
    final = np.arange(m)
    ref_scores = np.empty(m)
    for k in range(m):
        ref_scores[k] = scores[ref_rows[k]]
    lo = 0
    for t in range(num_sweeps):
        hi = ends[t]
        _sort_by_decreasing_score(final, lo, hi, ref_scores)
        lo = hi
    return final, ends


@numba.njit(cache=True)
def true_boxes(
    boxes,
    errors,
    far,
    sparse,
    cos_yaw,
    sin_yaw,
    loc,
    centre_sigma,
    size_sigma_log,
    yaw_sigma,
    yaw_ambiguity,
    flipped,
):
    """The localisation of K detected objects, from their true boxes (K, 7) and unit errors
    (K, 8: miss latent, centre (3), size (3), yaw): centre (K, 3), the exponents of the size
    factors (K, 3), and the yaw before its wrap (K,).

    centre_sigma, yaw_sigma: (base, per 50 m, sparse) of `PerceptionConfig`; far, sparse,
    cos_yaw, sin_yaw, yaw_ambiguity (K,); flipped (K,) bool.
    """
    K = boxes.shape[0]
    centre = np.empty((K, 3))
    size_arg = np.empty((K, 3))
    yaw = np.empty(K)
    size_scale = loc * size_sigma_log
    for k in range(K):
        sigma_c = loc * (centre_sigma[0] + centre_sigma[1] * far[k] + centre_sigma[2] * sparse[k])
        # Boxes are less certain along their length than across it.
        along = 1.25 * sigma_c * errors[k, 1]
        across = 0.7 * sigma_c * errors[k, 2]
        c, s = cos_yaw[k], sin_yaw[k]
        centre[k, 0] = boxes[k, 0] + (c * along - s * across)
        centre[k, 1] = boxes[k, 1] + (s * along + c * across)
        centre[k, 2] = boxes[k, 2] + 0.5 * sigma_c * errors[k, 3]
        sigma_size = size_scale * (1.0 + far[k] + sparse[k])
        for d in range(3):
            size_arg[k, d] = sigma_size * errors[k, 4 + d]
        sigma_yaw = loc * (yaw_sigma[0] + yaw_sigma[1] * far[k] + yaw_sigma[2] * sparse[k]) * yaw_ambiguity[k]
        yaw[k] = boxes[k, 6] + sigma_yaw * errors[k, 7] + math.pi * flipped[k]
    return centre, size_arg, yaw


@numba.njit(cache=True)
def score_logits(errors, log_points, far, class_logit, confused, score_noise, coefficients):
    """(K,) score logits of K boxes from their unit errors (K, 8, as `true_boxes`): coefficients
    are (base, visibility gain, range gain, error gain, model bias, noise); log_points, far,
    class_logit, score_noise (K,); confused (K,) bool."""
    base, visibility, range_gain, error_gain, bias, noise = coefficients
    out = np.empty(errors.shape[0])
    for k in range(out.size):
        e0, e1, e2 = errors[k, 1], errors[k, 2], errors[k, 3]
        error = np.sqrt((e0 * e0 + e1 * e1 + e2 * e2) / 3.0)
        out[k] = (
            base
            + visibility * log_points[k]
            - range_gain * far[k]
            - error_gain * error
            + 0.5 * class_logit[k]
            - 0.5 * confused[k]
            + bias
            + noise * score_noise[k]
        )
    return out


@numba.njit(cache=True)
def clutter_draws(rng, num_sweeps, rate, death):
    """The clutter's random numbers, sweep by sweep, as `detector.clutter` describes them.

    Each sweep: a death uniform per live object (if any), the Poisson count of births, the births'
    draws (if any: Chebyshev radius in [0, 1), ring side in 0..3, position along the side in
    [-1, 1), class uniform, (3,) log sizes, yaw in [-pi, pi), score-logit noise), then per live
    object its emission uniform, (2,) jitter and score noise.

    Returns the births (B rows: sweep, radius, side, along, class uniform, log size (B, 3), yaw,
    logit noise) and the live rows (L rows: sweep, object id, emission uniform, jitter (L, 2),
    score noise).
    """
    birth_sweep = [0]  # each list starts with a typed dummy, dropped at the end
    radius = [0.0]
    side = [0]
    along = [0.0]
    class_u = [0.0]
    log_size = [0.0]
    yaw = [0.0]
    logit_noise = [0.0]
    row_sweep = [0]
    row_id = [0]
    shown_u = [0.0]
    jitter = [0.0]
    score_noise = [0.0]
    alive = np.zeros(0, dtype=np.int64)
    num_born = 0
    for t in range(num_sweeps):
        survivors = 0
        for a in range(alive.size):
            if rng.random() >= death:
                alive[survivors] = alive[a]
                survivors += 1
        alive = alive[:survivors]
        count = rng.poisson(rate)
        if count:
            # One Generator call per variable and birth sweep, filled in order: the stream of
            # numpy's vectorised calls of the same sizes.
            for _ in range(count):
                birth_sweep.append(t)
                radius.append(rng.random())
            for _ in range(count):
                side.append(rng.integers(0, 4))
            for _ in range(count):
                along.append(rng.uniform(-1.0, 1.0))
            for _ in range(count):
                class_u.append(rng.random())
            for _ in range(3 * count):
                log_size.append(rng.normal(0.0, 0.15))
            for _ in range(count):
                yaw.append(rng.uniform(-math.pi, math.pi))
            for _ in range(count):
                logit_noise.append(rng.standard_normal())
            alive = np.concatenate((alive, np.arange(num_born, num_born + count)))
            num_born += count
        for a in range(alive.size):
            row_sweep.append(t)
            row_id.append(alive[a])
            shown_u.append(rng.random())
        for _ in range(2 * alive.size):
            jitter.append(rng.normal(0.0, 0.1))
        for _ in range(alive.size):
            score_noise.append(rng.standard_normal())
    births = (
        _ints(birth_sweep),
        _floats(radius),
        _ints(side),
        _floats(along),
        _floats(class_u),
        _floats(log_size).reshape(-1, 3),
        _floats(yaw),
        _floats(logit_noise),
    )
    rows = (_ints(row_sweep), _ints(row_id), _floats(shown_u), _floats(jitter).reshape(-1, 2), _floats(score_noise))
    return births, rows


@numba.njit(cache=True)
def _floats(values):
    out = np.empty(len(values) - 1)
    for k in range(out.size):
        out[k] = values[k + 1]
    return out


@numba.njit(cache=True)
def _ints(values):
    out = np.empty(len(values) - 1, dtype=np.int64)
    for k in range(out.size):
        out[k] = values[k + 1]
    return out

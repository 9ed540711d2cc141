"""The compiled backend's sweep: AB3DMOT's predict, association, update, gap fills, deaths and
births as plain loops (numba) over one float and one integer table of tracks.

Tables (one row per track; `slots` (cap,) int64 lists the rows of the n live tracks in id order,
then the free rows, so that a death moves one index instead of the track's history):

- `f` (cap, FLOAT_WIDTH) float64: the state x [x, y, z, theta, l, w, h, vx, vy, vz] (X), the
  covariance's non-zero entries (PD, PXV, PVX, below), the sum of the matched scores (SCORE), the
  last output box in box order (LAST_BOX, where a gap fill starts).
- `k` (cap, 5) int64: ID, CLS, TSU (sweeps since the last update), HITS, LAST_SWEEP.
- `past` (cap, history, 7) float64 ring of output boxes (column sweep % history), and `flags`
  (cap, history) int8 of its VALID and INTERPOLATED bits (a box whose flags are 0 is stale).

The Kalman filter: P0, Q and R are diagonal and F only adds each velocity onto its position, so P
stays zero outside its diagonal and the three (position, velocity) 2 x 2 blocks: PD (10) is its
diagonal, PXV (3) P[pos, vel] and PVX (3) P[vel, pos], in state order. Every entry of filterpy's
dense products F P F^T, K = P H^T inv(S), (I - K H) P (I - K H)^T + K R K^T is then a sum of at
most two non-zero products, written out below in filterpy's order, which keeps the states within
rounding of filterpy's (tests/perception/test_tracker_kernels.py holds the kernels to a numpy
version of these equations bit for bit, and test_tracker.py both backends to the same tracks).
"""

from __future__ import annotations

import math

import numba
import numpy as np

from v4c_env.assignment import greedy_by_score
from v4c_env.geometry import wrap_scalar
from v4c_env.perception.boxes import INSIDE_EPS, iou_3d_from_area, pair_bev_intersection
from v4c_env.perception.tracks import BOX_TO_STATE, P0, STATE_TO_BOX, Q, R

# The model's diagonals (tracks.P0, Q, R), one value for the observed rows and one for the velocities.
Q_OBSERVED, Q_VELOCITY = float(Q[0, 0]), float(Q[7, 7])
R_OBSERVED = float(R[0, 0])
P0_OBSERVED, P0_VELOCITY = float(P0[0, 0]), float(P0[7, 7])

# Float table columns: state, covariance diagonal, P[pos, vel], P[vel, pos], score sum, last box.
X, PD, PXV, PVX, SCORE, LAST_BOX = 0, 10, 20, 23, 26, 27
FLOAT_WIDTH = 34
# Integer table columns.
ID, CLS, TSU, HITS, LAST_SWEEP = range(5)
INT_WIDTH = 5
VALID, INTERPOLATED = 1, 2  # bits of the history flags
# Gap fill columns: float (box 7, score, velocity 3), int (sweep, id, class, hits).
FILL_BOX, FILL_SCORE, FILL_VELOCITY = 0, 7, 8
FILL_FLOAT_WIDTH = 11
FILL_SWEEP, FILL_ID, FILL_CLS, FILL_HITS = range(4)
FILL_INT_WIDTH = 4


@numba.njit(cache=True)
def predict(f, rows):
    """x = F x and P = F P F^T + Q of the tracks `rows` of table f, in place.

    F P is P with each velocity row added onto its position row; (F P) F^T adds each velocity
    column onto its position column. theta has no velocity: it keeps the wrap of its last update.
    """
    for i in rows:
        for a in range(3):
            v = 7 + a
            f[i, X + a] += f[i, X + v]
            f[i, PD + a] += f[i, PVX + a]  # rows
            f[i, PXV + a] += f[i, PD + v]
            f[i, PD + a] += f[i, PXV + a]  # columns
            f[i, PVX + a] += f[i, PD + v]
        for d in range(7):
            f[i, PD + d] += Q_OBSERVED
        for v in range(7, 10):
            f[i, PD + v] += Q_VELOCITY


@numba.njit(cache=True)
def update(f, i, z):
    """Kalman update of track i of table f with the observation z (7,) in state order, in place.

    AB3DMOT's orientation correction first: the observed theta is wrapped; a prediction more than
    90 degrees off is turned by pi, one across the seam moved by 2 pi; theta is wrapped after the
    update. With H = [I7 | 0] and a diagonal S = P_obs + R, the gain has one entry per observed row
    (kd) and one per velocity row (kv); the covariance follows filterpy's Joseph form with R = I.
    """
    obs = wrap_scalar(z[3])
    pred = f[i, X + 3]
    diff = abs(obs - pred)
    if math.pi / 2 < diff < 3 * math.pi / 2:
        pred = wrap_scalar(pred + math.pi)
    if abs(obs - pred) >= 3 * math.pi / 2:
        pred += 2 * math.pi if obs > 0 else -2 * math.pi
    f[i, X + 3] = pred
    for d in range(7):
        pd = f[i, PD + d]
        y = (obs if d == 3 else z[d]) - f[i, X + d]
        inv_s = 1.0 / (pd + R_OBSERVED)  # filterpy multiplies by inv(S)
        kd = pd * inv_s
        a = 1.0 - kd  # diagonal of I - K H
        m_xx = a * pd  # (I - K H) P
        if d < 3:
            v = 7 + d
            pxv, pvx, pvv = f[i, PXV + d], f[i, PVX + d], f[i, PD + v]
            kv = pvx * inv_s
            f[i, X + v] += kv * y
            nkv = -kv
            m_xv = a * pxv
            m_vx = nkv * pd + pvx
            m_vv = nkv * pxv + pvv
            f[i, PD + v] = (m_vx * nkv + m_vv) + kv * kv
            f[i, PVX + d] = m_vx * a + kv * kd
            f[i, PXV + d] = (m_xx * nkv + m_xv) + kd * kv
        f[i, X + d] += kd * y
        f[i, PD + d] = m_xx * a + kd * kd
    f[i, X + 3] = wrap_scalar(f[i, X + 3])


def dense_covariance(f: np.ndarray) -> np.ndarray:
    """(n, 10, 10) covariances of the rows of a float table f (n, FLOAT_WIDTH)."""
    n = f.shape[0]
    P = np.zeros((n, 10, 10))
    diag = np.arange(10)
    P[:, diag, diag] = f[:, PD : PD + 10]
    P[:, diag[:3], diag[7:]] = f[:, PXV : PXV + 3]
    P[:, diag[7:], diag[:3]] = f[:, PVX : PVX + 3]
    return P


@numba.njit(cache=True)
def predicted_boxes(f, rows):
    """(n, 7) boxes (box order) of the tracks `rows` (n,) after `predict`, without changing f: the
    position moved by one sweep of velocity, with the same rounding as `predict`."""
    out = np.empty((rows.size, 7))
    for r in range(rows.size):
        i = rows[r]
        for b in range(7):
            out[r, b] = f[i, X + STATE_TO_BOX[b]]
        for a in range(3):
            out[r, a] += f[i, X + 7 + a]
    return out


@numba.njit(cache=True)
def _scan(px, py, pr, x, y, reach, lo, hi, found):
    """Positions q in lo..hi-1 with (px, py) within pr + reach[q] of (x[q], y[q]), into found;
    returns their count."""
    count = 0
    for q in range(lo, hi):
        dx, dy, rr = px - x[q], py - y[q], pr + reach[q]
        if dx * dx + dy * dy <= rr * rr:
            found[count] = q
            count += 1
    return count


@numba.njit(cache=True)
def same_class_pairs(det_xy, det_reach, det_cls, trk_xy, trk_reach, trk_cls):
    """The (detection, track) pairs of the same class within reach (|xy_d - xy_t| <= reach_d +
    reach_t, as dx^2 + dy^2 <= reach^2 in float64), in row-major order.

    AB3DMOT compares every detection with every track of its class; so does this loop, on the
    tracks bucketed by class (a few dozen per class in a driving scene: a plain scan is cheaper
    than any search structure). det_xy (m, 2), trk_xy (n, 2) float64; reach (m,), (n,) float64;
    classes (m,), (n,) int >= 0. Returns det_index, trk_index (P,) int64.
    """
    m, n = det_xy.shape[0], trk_xy.shape[0]
    num_classes = max(det_cls.max(), trk_cls.max()) + 1
    start = np.zeros(num_classes + 1, dtype=np.int64)  # class c: bucket[start[c]:start[c + 1]]
    for t in range(n):
        start[trk_cls[t] + 1] += 1
    for c in range(num_classes):
        start[c + 1] += start[c]
    fill = start[:-1].copy()
    bucket = np.empty(n, dtype=np.int64)  # by class, then track index
    x, y, reach = np.empty(n), np.empty(n), np.empty(n)
    for t in range(n):
        q = fill[trk_cls[t]]
        fill[trk_cls[t]] += 1
        bucket[q], x[q], y[q], reach[q] = t, trk_xy[t, 0], trk_xy[t, 1], trk_reach[t]
    found = np.empty(n, dtype=np.int64)
    det_index = np.empty(4 * m + 16, dtype=np.int64)
    trk_index = np.empty(det_index.size, dtype=np.int64)
    p = 0
    for d in range(m):
        c = det_cls[d]
        count = _scan(det_xy[d, 0], det_xy[d, 1], det_reach[d], x, y, reach, start[c], start[c + 1], found)
        if p + count > det_index.size:  # grown here, not in the scan: it keeps the scan tight
            det_index = np.concatenate((det_index, np.empty(p + count, dtype=np.int64)))
            trk_index = np.concatenate((trk_index, np.empty(p + count, dtype=np.int64)))
        for j in range(count):
            det_index[p], trk_index[p] = d, bucket[found[j]]
            p += 1
    return det_index[:p].copy(), trk_index[:p].copy()


@numba.njit(cache=True)
def _box_terms(boxes, class_ids):
    """(class ids as int64, reach, cos yaw, sin yaw), (m,) each, of boxes (m, 7)."""
    m = boxes.shape[0]
    cls, reach, cos, sin = np.empty(m, dtype=np.int64), np.empty(m), np.empty(m), np.empty(m)
    for d in range(m):
        cls[d] = class_ids[d]
        reach[d] = 0.5 * math.hypot(boxes[d, 3], boxes[d, 4]) + INSIDE_EPS
        cos[d], sin[d] = math.cos(boxes[d, 6]), math.sin(boxes[d, 6])
    return cls, reach, cos, sin


@numba.njit(cache=True)
def candidates(f, k, rows, boxes, class_ids):
    """The same-class (detection, track) pairs whose footprints' circumscribed circles meet, in
    row-major order, and their 3-D IoU with the tracks' predicted boxes.

    Args:
        f, k: the tables; rows (n,) the live tracks' rows in id order; boxes (m, 7) detections,
            class_ids (m,) int.

    Returns:
        det_index (P,) int64 into the detections, trk_index (P,) int64 into `rows`, iou (P,)
        float64, nearly_aligned (P,) bool: pairs whose IoU needs the vertex kernel
        (`boxes.paired_iou_3d`) instead of the value here; predicted (n, 7) the tracks' predicted
        boxes.
    """
    m, n = boxes.shape[0], rows.size
    trk = predicted_boxes(f, rows)
    if m == 0 or n == 0:
        empty = np.zeros(0, dtype=np.int64)
        return empty, empty.copy(), np.zeros(0), np.zeros(0, dtype=np.bool_), trk
    # Reach: the footprint's circumradius plus the margin of boxes.overlapping_pairs.
    det_cls, det_reach, det_cos, det_sin = _box_terms(boxes, class_ids)
    trk_cls = np.empty(n, dtype=np.int64)
    for r in range(n):
        trk_cls[r] = k[rows[r], CLS]
    _, trk_reach, trk_cos, trk_sin = _box_terms(trk, trk_cls)
    di, ti = same_class_pairs(boxes[:, :2], det_reach, det_cls, trk[:, :2], trk_reach, trk_cls)
    iou = np.empty(di.size)
    nearly_aligned = np.empty(di.size, dtype=np.bool_)
    for p in range(di.size):
        d, t = di[p], ti[p]
        area, nearly_aligned[p] = pair_bev_intersection(
            boxes[d], trk[t], det_cos[d], det_sin[d], trk_cos[t], trk_sin[t]
        )
        iou[p] = iou_3d_from_area(boxes[d], trk[t], area)
    return di, ti, iou, nearly_aligned, trk


@numba.njit(cache=True)
def _fill_gaps(f, k, past, flags, matched, gap, new_boxes, sweep, max_gap, sweep_hz, fill_f, fill_k):
    """Interpolate the missed sweeps of the tracks in rows `matched` (id order), just updated to new_boxes
    but not yet their last box; one fill row per (track, missed sweep), by (sweep, id). Returns the
    number of fill rows."""
    history = past.shape[1]
    longest = 0
    for g in gap:
        if g <= max_gap:
            longest = max(longest, g)
    count = 0
    for back in range(longest, 0, -1):  # oldest missed sweep first
        for q in range(matched.size):
            g = gap[q]
            if g < back or g > max_gap:
                continue
            i = matched[q]
            steps = g + 1  # sweeps from the last box before the gap to the new one
            fraction = (steps - back) / steps
            # interpolation.interpolate_boxes: linear; yaw along the box axis' short arc.
            for b in range(6):
                start = f[i, LAST_BOX + b]
                fill_f[count, FILL_BOX + b] = start + fraction * (new_boxes[q, b] - start)
            start_yaw = f[i, LAST_BOX + 6]
            turn = wrap_scalar(new_boxes[q, 6] - start_yaw)
            if abs(turn) > math.pi / 2:
                turn = wrap_scalar(turn + math.pi)
            fill_f[count, FILL_BOX + 6] = wrap_scalar(start_yaw + fraction * turn)
            fill_f[count, FILL_SCORE] = f[i, SCORE] / k[i, HITS]
            for a in range(3):  # tracks.fill_velocity
                fill_f[count, FILL_VELOCITY + a] = (new_boxes[q, a] - f[i, LAST_BOX + a]) / steps * sweep_hz
            fill_k[count, FILL_SWEEP] = sweep - back
            fill_k[count, FILL_ID] = k[i, ID]
            fill_k[count, FILL_CLS] = k[i, CLS]
            fill_k[count, FILL_HITS] = k[i, HITS]
            if back < history:  # the oldest fills may have left the history ring
                col = (sweep - back) % history
                for b in range(7):
                    past[i, col, b] = fill_f[count, FILL_BOX + b]
                flags[i, col] = VALID | INTERPOLATED
            count += 1
    return count


@numba.njit(cache=True)
def _age(f, k, flags, rows, col):
    """Predict the tracks `rows`, one more sweep since their update, ring column `col` emptied."""
    predict(f, rows)
    for i in rows:
        k[i, TSU] += 1
        flags[i, col] = 0


@numba.njit(cache=True)
def _update_matched(tables, rows, det_of_track, sweep, detections, config, fill_f, fill_k):
    """Update each track rows[r] with its detection det_of_track[r] (-1: none), interpolate the
    gaps this closes and make the new box the track's last; returns the number of fill rows."""
    f, k, past, flags = tables
    boxes, _, scores = detections
    _, _, max_gap, sweep_hz = config
    col = sweep % past.shape[1]
    matched = np.empty(rows.size, dtype=np.int64)  # in id order, so the gap fills come out sorted
    det_of_matched = np.empty(rows.size, dtype=np.int64)
    count = 0
    for r in range(rows.size):
        if det_of_track[r] >= 0:
            matched[count], det_of_matched[count] = rows[r], det_of_track[r]
            count += 1
    matched = matched[:count]
    gap = np.empty(count, dtype=np.int64)
    new_boxes = np.empty((count, 7))
    z = np.empty(7)
    for q in range(count):
        i = matched[q]
        d = det_of_matched[q]
        for s in range(7):
            z[s] = boxes[d, BOX_TO_STATE[s]]
        update(f, i, z)
        for b in range(7):
            new_boxes[q, b] = f[i, X + STATE_TO_BOX[b]]
        f[i, SCORE] += scores[d]
        k[i, TSU] = 0
        k[i, HITS] += 1
        gap[q] = (sweep - 1) - k[i, LAST_SWEEP]
    num_fills = _fill_gaps(f, k, past, flags, matched, gap, new_boxes, sweep, max_gap, sweep_hz, fill_f, fill_k)
    for q in range(matched.size):
        i = matched[q]
        k[i, LAST_SWEEP] = sweep
        for b in range(7):
            f[i, LAST_BOX + b] = new_boxes[q, b]
            past[i, col, b] = new_boxes[q, b]
        flags[i, col] = VALID
    return num_fills


@numba.njit(cache=True)
def _end_lost(k, slots, n, max_age):
    """End the tracks unmatched for max_age sweeps: the others keep their order in slots[:live],
    the freed rows come next; returns live."""
    ended = np.empty(n, dtype=np.int64)
    live = 0
    for r in range(n):
        i = slots[r]
        if k[i, TSU] < max_age:
            slots[live] = i
            live += 1
        else:
            ended[r - live] = i
    slots[live:n] = ended[: n - live]
    return live


@numba.njit(cache=True)
def _start(tables, i, track_id, detections, d, sweep):
    """Row i becomes a new track of detection d: its box (yaw wrapped), velocity 0, P = P0."""
    f, k, past, flags = tables
    boxes, class_ids, scores = detections
    history = past.shape[1]
    col = sweep % history
    for c in range(FLOAT_WIDTH):
        f[i, c] = 0.0
    for b in range(7):
        f[i, LAST_BOX + b] = boxes[d, b]
    f[i, LAST_BOX + 6] = wrap_scalar(boxes[d, 6])
    for s in range(7):
        f[i, X + s] = f[i, LAST_BOX + BOX_TO_STATE[s]]
        f[i, PD + s] = P0_OBSERVED
    for v in range(7, 10):
        f[i, PD + v] = P0_VELOCITY
    f[i, SCORE] = scores[d]
    k[i, ID] = track_id
    k[i, CLS] = class_ids[d]
    k[i, TSU] = 0
    k[i, HITS] = 1
    k[i, LAST_SWEEP] = sweep
    for s in range(history):
        flags[i, s] = 0
    for b in range(7):
        past[i, col, b] = f[i, LAST_BOX + b]
    flags[i, col] = VALID


@numba.njit(cache=True)
def _output(tables, rows, sweep, sweep_hz, out):
    """Every track of `rows` updated or started at this sweep, in order, into the `out` arrays."""
    f, k, past, _ = tables
    ids, boxes, class_ids, scores, velocities, hits = out
    col = sweep % past.shape[1]
    o = 0
    for i in rows:
        if k[i, TSU] != 0:
            continue
        ids[o] = k[i, ID]
        for b in range(7):
            boxes[o, b] = past[i, col, b]
        class_ids[o] = k[i, CLS]
        scores[o] = f[i, SCORE] / k[i, HITS]
        for a in range(3):
            velocities[o, a] = f[i, X + 7 + a] * sweep_hz
        hits[o] = k[i, HITS]
        o += 1


@numba.njit(cache=True)
def advance(tables, slots, n, next_id, sweep, detections, pairs, config, out, fills):
    """One sweep of AB3DMOT on the tables, given the candidate pairs (det_index, trk_index, iou)
    of `candidates`.

    Predict every track; take the greedy matches (decreasing IoU, row-major ties, at least the
    IoU threshold); update the matched tracks and interpolate their gaps; end the tracks unmatched
    for max_age sweeps; start a track per unmatched detection, in detection order.

    Args:
        tables: (f, k, past, flags); slots (cap,) their rows, n live tracks first, at least m free
            rows after them (m detections).
        detections: (boxes (m, 7), class_ids (m,), scores (m,)).
        config: (iou_threshold, max_age, max_gap, sweep_hz).
        out: (ids, boxes, class_ids, scores, velocities, hits), m rows each: the sweep's output.
        fills: (fill_f, fill_k) with room for m * min(max_gap, max_age - 1) rows (a live track
            has missed at most max_age - 1 sweeps): the gap fills, by (sweep, id).

    Returns:
        (live tracks, next id, fill rows).
    """
    f, k, past, flags = tables
    boxes, class_ids, scores = detections
    det_index, trk_index, iou = pairs
    iou_threshold, max_age, _, sweep_hz = config
    rows = slots[:n]
    _age(f, k, flags, rows, sweep % past.shape[1])
    det_of_track = np.full(n, -1, dtype=np.int64)
    det_matched = np.zeros(boxes.shape[0], dtype=np.bool_)
    for e in greedy_by_score(iou, det_index, trk_index, iou_threshold):
        det_of_track[trk_index[e]] = det_index[e]
        det_matched[det_index[e]] = True
    num_fills = _update_matched(tables, rows, det_of_track, sweep, detections, config, fills[0], fills[1])
    live = _end_lost(k, slots, n, max_age)
    for d in range(boxes.shape[0]):
        if not det_matched[d]:
            _start(tables, slots[live], next_id, detections, d, sweep)
            live += 1
            next_id += 1
    _output(tables, slots[:live], sweep, sweep_hz, out)
    return live, next_id, num_fills


@numba.njit(cache=True)
def step(tables, slots, n, next_id, sweep, detections, config, out, fills):
    """`candidates` then `advance` (same arguments), in one call; returns (-1, next_id, 0) and
    changes nothing when a pair is nearly aligned (the caller then fixes those IoUs and calls
    `advance` itself)."""
    f, k, _, _ = tables
    det_index, trk_index, iou, nearly_aligned, _ = candidates(f, k, slots[:n], detections[0], detections[1])
    if nearly_aligned.any():
        return -1, next_id, 0
    return advance(tables, slots, n, next_id, sweep, detections, (det_index, trk_index, iou), config, out, fills)


@numba.njit(cache=True)
def gather_history(k, past, flags, rows, track_ids, sweep, boxes, valid, interpolated, class_ids):
    """The last `horizon` ring columns (boxes (q, horizon, 7), valid and interpolated (q, horizon)
    bool, class_ids (q,)) of the live tracks `track_ids` (q,), sweep being the current one; rows
    (n,) the live tracks' rows in id order.

    Returns:
        -1, or the position in track_ids of the first id that is not a live track.
    """
    history = past.shape[1]
    horizon = valid.shape[1]
    for q in range(track_ids.size):
        lo, hi = 0, rows.size  # binary search for the id
        while lo < hi:
            mid = (lo + hi) // 2
            if k[rows[mid], ID] < track_ids[q]:
                lo = mid + 1
            else:
                hi = mid
        if lo == rows.size or k[rows[lo], ID] != track_ids[q]:
            return q
        i = rows[lo]
        class_ids[q] = k[i, CLS]
        for j in range(horizon):
            c = (sweep - horizon + 1 + j) % history
            valid[q, j] = flags[i, c] != 0
            interpolated[q, j] = flags[i, c] > VALID  # flags are 0, VALID or VALID | INTERPOLATED
            for b in range(7):
                boxes[q, j, b] = past[i, c, b] if valid[q, j] else 0.0  # 0 where not valid
    return -1

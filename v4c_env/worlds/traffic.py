"""Kernels of the synthetic world's traffic: curve speed limits along paths, the nearest leader of
each vehicle, signals and waits, and one sweep of the simulation (poses, obstacle gaps, the
Intelligent Driver Model). Plain loops compiled by numba; tests/worlds/test_traffic.py holds them
to numpy versions of the same equations."""

from __future__ import annotations

import math

import numba
import numpy as np

LATERAL_ACCELERATION = 2.0  # m/s^2 allowed on curves
CURVE_DECELERATION = 1.5  # m/s^2 used to slow down before a curve
CORRIDOR_MARGIN_M = 0.3  # added to the half widths of two vehicles: one is in the other's lane
LOOK_AHEAD_M = 60.0
PATH_STEP_M = 0.5  # spacing of the points of every agent's path


def curve_speed_limits(flat: np.ndarray, start: np.ndarray, count: np.ndarray, step_m: float) -> np.ndarray:
    """Speed limit at every path point: lateral acceleration under 2 m/s^2 on curves, approached with
    a deceleration of at most 1.5 m/s^2.

    Args:
        flat: (P, 2) points of every path, path i being flat[start[i] : start[i] + count[i]],
            spaced `step_m` apart.

    Returns:
        (P,) float64 m/s; 30 on paths of fewer than 5 points.
    """
    d1, d2, speed = _path_derivatives(np.ascontiguousarray(flat, dtype=np.float64), start, count, step_m)
    # numpy's pow, not the kernel's: the two round differently, and the limits decide the traffic.
    return _curve_limits(d1, d2, speed**3, start, count, 2 * CURVE_DECELERATION * step_m)


@numba.njit(cache=True)
def _gradient(f, a, c, step, out):
    """np.gradient(f[a : a + c], step, axis=0) of (P, 2) points into out[a : a + c]."""
    for k in range(2):
        out[a, k] = (f[a + 1, k] - f[a, k]) / step
        for i in range(a + 1, a + c - 1):
            out[i, k] = (f[i + 1, k] - f[i - 1, k]) / (2.0 * step)
        out[a + c - 1, k] = (f[a + c - 1, k] - f[a + c - 2, k]) / step


@numba.njit(cache=True)
def _path_derivatives(flat, start, count, step):
    """First and second derivatives (P, 2) along each path of 5 points or more, as np.gradient
    gives them, and the speed |d1| (P,) (0 on shorter paths)."""
    d1 = np.zeros(flat.shape)
    d2 = np.zeros(flat.shape)
    speed = np.zeros(flat.shape[0])
    for p in range(start.size):
        a, c = start[p], count[p]
        if c < 5:
            continue
        _gradient(flat, a, c, step, d1)
        _gradient(d1, a, c, step, d2)
        for i in range(a, a + c):
            speed[i] = math.sqrt(d1[i, 0] * d1[i, 0] + d1[i, 1] * d1[i, 1])
    return d1, d2, speed


@numba.njit(cache=True)
def _curve_limits(d1, d2, speed3, start, count, two_b_ds):
    """The limits from curvature |d1 x d2| / |d1|^3 (speed3 (P,) = |d1|^3), then anticipated:
    v(s)^2 <= v(s')^2 + 2 b (s' - s) for every s' ahead, in one backward pass per path."""
    limit = np.full(d1.shape[0], 30.0)
    for p in range(start.size):
        a, c = start[p], count[p]
        if c < 5:
            continue
        for i in range(a, a + c):
            kappa = abs(d1[i, 0] * d2[i, 1] - d1[i, 1] * d2[i, 0]) / max(speed3[i], 1e-6)
            limit[i] = math.sqrt(LATERAL_ACCELERATION / max(kappa, 1e-4))
        for i in range(a + c - 2, a - 1, -1):
            limit[i] = min(limit[i], math.sqrt(limit[i + 1] ** 2 + two_b_ds))
    return limit


# Leaders are looked for among the objects in the cells of a square grid that the row's look-ahead
# corridor (widened by CELL_MARGIN_M, far above any rounding) overlaps; ties go to the lowest index,
# so the result is the one of a scan over every object.
CELL_M = 16.0
CELL_MARGIN_M = 1.0


@numba.njit(cache=True)
def _cells(xy, cell):
    """A grid over xy (N, 2): origin (2,), shape (nx, ny), and the objects of cell (cx, cy) as
    members[offsets[cx * ny + cy] : offsets[cx * ny + cy + 1]], in increasing order."""
    x0, y0, x1, y1 = xy[0, 0], xy[0, 1], xy[0, 0], xy[0, 1]
    for j in range(xy.shape[0]):
        x0, y0, x1, y1 = min(x0, xy[j, 0]), min(y0, xy[j, 1]), max(x1, xy[j, 0]), max(y1, xy[j, 1])
    nx = int((x1 - x0) / cell) + 1
    ny = int((y1 - y0) / cell) + 1
    index = np.empty(xy.shape[0], dtype=np.int64)
    offsets = np.zeros(nx * ny + 1, dtype=np.int64)
    for j in range(xy.shape[0]):
        index[j] = int((xy[j, 0] - x0) / cell) * ny + int((xy[j, 1] - y0) / cell)
        offsets[index[j] + 1] += 1
    for c in range(nx * ny):
        offsets[c + 1] += offsets[c]
    fill = offsets[:-1].copy()
    members = np.empty(xy.shape[0], dtype=np.int64)
    for j in range(xy.shape[0]):
        members[fill[index[j]]] = j
        fill[index[j]] += 1
    return x0, y0, nx, ny, offsets, members


@numba.njit(cache=True)
def nearest_leaders(rows, xy, yaw, v, size):
    """Gap to, and speed of, the nearest object ahead of each of `rows` in its corridor.

    Args:
        rows: (R,) int, the vehicles asking; xy: (N, 2); yaw, v: (N,); size: (N, 3).

    Returns:
        gap (R,) float64 (inf when nothing is ahead, else at least 0.05 m) and the leader's speed
        along the row's heading (R,) float64 (0 when nothing is ahead).
    """
    gap = np.full(rows.size, np.inf)
    speed = np.zeros(rows.size)
    if rows.size == 0:
        return gap, speed
    x0, y0, nx, ny, offsets, members = _cells(xy, CELL_M)
    widest = 0.0
    for j in range(size.shape[0]):
        widest = max(widest, size[j, 1])
    for k in range(rows.size):
        i = rows[k]
        hx, hy = math.cos(yaw[i]), math.sin(yaw[i])
        # The corridor's bounding box: lon in (0.1, LOOK_AHEAD_M), |lat| under the widest corridor.
        half = (size[i, 1] + widest) / 2 + CORRIDOR_MARGIN_M + CELL_MARGIN_M
        lo_x, hi_x, lo_y, hi_y = np.inf, -np.inf, np.inf, -np.inf
        for lon in (-CELL_MARGIN_M, LOOK_AHEAD_M + CELL_MARGIN_M):
            for lat in (-half, half):
                cx, cy = xy[i, 0] + lon * hx + lat * hy, xy[i, 1] + lon * hy - lat * hx
                lo_x, hi_x, lo_y, hi_y = min(lo_x, cx), max(hi_x, cx), min(lo_y, cy), max(hi_y, cy)
        best, leader = np.inf, -1
        for gx in range(max(int(math.floor((lo_x - x0) / CELL_M)), 0), min(int((hi_x - x0) / CELL_M), nx - 1) + 1):
            for gy in range(max(int(math.floor((lo_y - y0) / CELL_M)), 0), min(int((hi_y - y0) / CELL_M), ny - 1) + 1):
                for m in range(offsets[gx * ny + gy], offsets[gx * ny + gy + 1]):
                    j = members[m]
                    if j == i:
                        continue
                    rx, ry = xy[j, 0] - xy[i, 0], xy[j, 1] - xy[i, 1]
                    lon = rx * hx + ry * hy
                    lat = rx * hy - ry * hx
                    corridor = (size[i, 1] + size[j, 1]) / 2 + CORRIDOR_MARGIN_M
                    if lon > 0.1 and abs(lat) < corridor and lon < LOOK_AHEAD_M:
                        g = lon - (size[i, 0] + size[j, 0]) / 2
                        if g < best or (g == best and j < leader):
                            best, leader = g, j
        if leader >= 0:
            gap[k] = max(best, 0.05)
            speed[k] = max(v[leader] * math.cos(yaw[leader] - yaw[i]), 0.0)
    return gap, speed


ALL_RED_S = 2.0  # each half of a signal cycle ends with this much all-red
COMFORT_STOP_DECELERATION = 4.0  # m/s^2: nearer than v^2 / 2b to a stop line, a vehicle goes on
HOLD_TIMED, HOLD_PED_SIGNAL = 0, 1  # kinds of waits along a path


@numba.njit(cache=True)
def signal_green(offset, cycle, node, axis, t):
    """May traffic along `axis` (0 or 1) cross signalised `node` at time `t` (s)? Axis 0 in the
    first half of the node's cycle, axis 1 in the second, each half ending with 2 s of all-red."""
    phase = (t + offset[node]) % cycle[node]
    half = cycle[node] / 2
    if axis == 0:
        return phase < half - ALL_RED_S
    return phase >= half and phase < 2 * half - ALL_RED_S


@numba.njit(cache=True)
def wait_gaps(rows, s, v, length, t, dt, offset, cycle, stops, holds, pointers, waited, gap, lead_v):
    """Lower each row's IDM gap (in place) to its next red stop line or wait along its path.

    Args:
        rows: (R,) agent rows; s, v, length: (N,) path position, speed, box length.
        t, dt: time of this sweep and the sweep period (s).
        offset, cycle: (num_nodes,) the signals' phase offsets and cycle lengths (s).
        stops: (N, 2) int64 first index and count of each agent's stop lines in `stop_table`,
            followed by the (S, 3) float64 table (s, node, axis), sorted by s; passed as a tuple.
        holds: likewise for waits, table (H, 4) (s, kind, a, b): HOLD_TIMED waits `a` seconds once
            stopped; HOLD_PED_SIGNAL crosses on the green of node `a` across axis `b`.
        pointers: (N, 2) int64 each agent's next stop line and next wait (updated).
        waited: (N,) float64 time spent at the current timed wait (updated).
        gap, lead_v: (R,) the IDM gap and the obstacle's speed, lowered where a wait is nearer.
    """
    stop_index, stop_table = stops
    hold_index, hold_table = holds
    for k in range(rows.size):
        i = rows[k]
        first, count = stop_index[i, 0], stop_index[i, 1]
        while pointers[i, 0] < count and stop_table[first + pointers[i, 0], 0] < s[i] - 0.5:
            pointers[i, 0] += 1
        if pointers[i, 0] < count:
            row = first + pointers[i, 0]
            d = stop_table[row, 0] - s[i] - length[i] / 2
            red = not signal_green(offset, cycle, int(stop_table[row, 1]), int(stop_table[row, 2]), t)
            if d > v[i] ** 2 / (2 * COMFORT_STOP_DECELERATION) and red and d < gap[k]:
                gap[k], lead_v[k] = d, 0.0
        first, count = hold_index[i, 0], hold_index[i, 1]
        if pointers[i, 1] < count:
            row = first + pointers[i, 1]
            d = hold_table[row, 0] - s[i]
            if hold_table[row, 1] == HOLD_TIMED:
                if d < 1.5 and v[i] < 0.2:
                    waited[i] += dt
                release = waited[i] >= hold_table[row, 2]
            else:
                node, axis = int(hold_table[row, 2]), 1 - int(hold_table[row, 3])
                release = d < 3.0 and signal_green(offset, cycle, node, axis, t)
            if release or d < -2.0:
                pointers[i, 1] += 1
                waited[i] = 0.0
            elif d + 0.5 < gap[k]:
                gap[k], lead_v[k] = max(d + 0.5, 0.05), 0.0


def flat_table(rows: list, width: int) -> tuple[np.ndarray, np.ndarray]:
    """Per-agent lists of tuples as ((N, 2) int64 first index and count, (total, width) float64)."""
    count = np.array([len(r) for r in rows], dtype=np.int64)
    index = np.column_stack([np.concatenate([[0], np.cumsum(count)[:-1]]), count]).astype(np.int64)
    table = np.array([tuple(e) for r in rows for e in r], dtype=np.float64).reshape(-1, width)
    return index, table


# --------------------------------------------------------------------------------------------
# One sweep of the simulation, in three kernels around the one numpy call that must stay numpy:
# the IDM's (v / desired) ** 4, whose SIMD pow rounds differently from libm's (the scenes stay
# bit-identical to those of the numpy simulation only if it is numpy's).


@numba.njit(cache=True)
def place_agents(t, s, v, followers, paths, standing, static_pose, jitter, noise, drift, history, dt):
    """Poses of every agent at sweep `t`, written into the history; followers first take their
    leader's path position and speed, standing agents drift.

    Args:
        s, v: (N,) path position and speed (the followers' rows updated).
        followers: (row (F,) int64, leader (F,) int64, s offset (F,), lateral offset (F,) metres to
            the right), a tuple.
        paths: (flat (P, 2), start (N,) int64, count (N,) int64, heading (P,), speed limit (P,)),
            agent i's points being flat[start[i] : start[i] + count[i]], PATH_STEP_M apart.
        standing: (N,) bool; static_pose: (N, 3) x, y, yaw of the standing agents.
        jitter: (N,) drift scale; noise: (N, 2) this sweep's standard normal draws.
        drift: (N, 2) the standing agents' AR(1) drift (updated).
        history: (xy (T, N, 2), yaw (T, N), velocity (T, N, 2)), a tuple, row t written (velocity
            from t = 1 on, by finite difference over `dt`).
    """
    follow_row, follow_leader, follow_ds, follow_lateral = followers
    flat, start, count, heading, _ = paths
    xy_hist, yaw_hist, vel_hist = history
    for k in range(follow_row.size):
        i, leader = follow_row[k], follow_leader[k]
        s[i] = s[leader] + follow_ds[k]
        v[i] = v[leader]
    for i in range(s.size):
        u = min(max(s[i] / PATH_STEP_M, 0.0), count[i] - 1.000001)
        i0 = math.floor(u)
        f = u - i0
        g = start[i] + i0
        xy_hist[t, i, 0] = flat[g, 0] * (1 - f) + flat[g + 1, 0] * f
        xy_hist[t, i, 1] = flat[g, 1] * (1 - f) + flat[g + 1, 1] * f
        yaw_hist[t, i] = heading[g + 1] if f > 0.5 else heading[g]
    for k in range(follow_row.size):
        i, lateral = follow_row[k], follow_lateral[k]
        xy_hist[t, i, 0] = xy_hist[t, i, 0] + lateral * math.sin(yaw_hist[t, i])
        xy_hist[t, i, 1] = xy_hist[t, i, 1] + lateral * -math.cos(yaw_hist[t, i])
    for i in range(s.size):
        for c in range(2):
            drift[i, c] = 0.9 * drift[i, c] + noise[i, c] * jitter[i]
        if standing[i]:
            xy_hist[t, i, 0] = static_pose[i, 0] + drift[i, 0]
            xy_hist[t, i, 1] = static_pose[i, 1] + drift[i, 1]
            yaw_hist[t, i] = static_pose[i, 2]
        if t:
            for c in range(2):
                vel_hist[t, i, c] = (xy_hist[t, i, c] - xy_hist[t - 1, i, c]) / dt


@numba.njit(cache=True)
def obstacle_gaps(
    t, dt, rows, yields, s, v, v0, size, path_end, paths, history, signals, stops, holds, pointers, waited
):
    """The IDM inputs of every path follower `rows` (R,) at sweep `t` (`dt` s apart): the gap to
    its nearest obstacle (a leader if it `yields` (R,) bool, a red stop line, a wait, or the end of
    its route `path_end` (N,) metres), the obstacle's speed, and its speed over its desired speed
    (its own, capped by the curve limit at its position, at least 0.5 m/s).

    `signals` is (offset, cycle), the others are as in `place_agents` and `wait_gaps`, whose
    pointers and waited times are updated. Returns gap, lead_v and ratio, each (R,) float64.
    """
    _, start, count, _, speed_limit = paths
    xy, yaw = history[0][t], history[1][t]
    gap = np.empty(rows.size)
    for k in range(rows.size):
        gap[k] = path_end[rows[k]] - s[rows[k]] + 1.0
    lead_v = np.zeros(rows.size)
    asking = np.empty(rows.size, dtype=np.int64)
    m = 0
    for k in range(rows.size):
        if yields[k]:
            asking[m] = rows[k]
            m += 1
    if m:
        g_leader, v_leader = nearest_leaders(asking[:m], xy, yaw, v, size)
        m = 0
        for k in range(rows.size):
            if yields[k]:
                if g_leader[m] < gap[k]:
                    gap[k], lead_v[k] = g_leader[m], v_leader[m]
                m += 1
    offset, cycle = signals
    wait_gaps(rows, s, v, size[:, 0], t * dt, dt, offset, cycle, stops, holds, pointers, waited, gap, lead_v)
    ratio = np.empty(rows.size)
    for k in range(rows.size):
        i = rows[k]
        point = min(max(int(s[i] / PATH_STEP_M), 0), count[i] - 1)
        desired = max(min(v0[i], speed_limit[start[i] + point]), 0.5)
        ratio[k] = v[i] / desired
    return gap, lead_v, ratio


@numba.njit(cache=True)
def idm_advance(rows, s, v, v0, path_end, gap, lead_v, ratio4, dt):
    """One sweep of the Intelligent Driver Model for `rows`, with parameters for vehicles (desired
    speed over 3 m/s) and for pedestrians and slow riders: speeds v and path positions s (N,)
    updated in place. ratio4 (R,) is (speed / desired speed) ** 4."""
    for k in range(rows.size):
        i = rows[k]
        vehicle = v0[i] > 3.0
        a_max = 1.5 if vehicle else 1.0
        b_comf = 2.0 if vehicle else 1.5
        s_min = 2.0 if vehicle else 0.5
        headway = 1.4 if vehicle else 0.6
        star = s_min + max(0.0, v[i] * headway + v[i] * (v[i] - lead_v[k]) / (2 * math.sqrt(a_max * b_comf)))
        q = star / max(gap[k], 0.05)
        acc = min(max(a_max * (1 - ratio4[k] - q * q), -8.0), a_max)
        v[i] = max(v[i] + acc * dt, 0.0)
        s[i] = min(s[i] + v[i] * dt, path_end[i])

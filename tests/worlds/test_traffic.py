"""The compiled traffic kernels equal numpy versions of the same equations (the oracles below): the
curve speed limits, the nearest leader (a scan over every object) and a whole simulation sweep."""

import numpy as np
import pytest

from v4c_env.worlds.traffic import (
    curve_speed_limits,
    flat_table,
    idm_advance,
    nearest_leaders,
    obstacle_gaps,
    place_agents,
    wait_gaps,
)


def _numpy_leaders(rows, xy, yaw, v, size):
    heading = np.stack([np.cos(yaw[rows]), np.sin(yaw[rows])], axis=1)
    rel = xy[None, :, :] - xy[rows][:, None, :]
    lon = np.einsum("rnk,rk->rn", rel, heading)
    lat = rel[..., 0] * heading[:, None, 1] - rel[..., 1] * heading[:, None, 0]
    corridor = (size[rows, 1][:, None] + size[None, :, 1]) / 2 + 0.3
    ahead = (lon > 0.1) & (np.abs(lat) < corridor) & (lon < 60.0)
    ahead[np.arange(len(rows)), rows] = False
    gap = np.where(ahead, lon - (size[rows, 0][:, None] + size[None, :, 0]) / 2, np.inf)
    j = np.argmin(gap, axis=1)
    g = gap[np.arange(len(rows)), j]
    lead_speed = np.maximum(v[j] * np.cos(yaw[j] - yaw[rows]), 0.0)
    return np.where(np.isfinite(g), np.maximum(g, 0.05), np.inf), np.where(np.isfinite(g), lead_speed, 0.0)


@pytest.mark.parametrize("seed, n", [(0, 2), (1, 30), (2, 300)])
def test_nearest_leaders_equal_numpy(seed, n):
    rng = np.random.default_rng(seed)
    xy = rng.uniform(-80, 80, (n, 2))
    xy[n // 2 :, 1] = rng.normal(0, 1, n - n // 2)  # a lane along x: many leaders
    yaw = np.where(rng.random(n) < 0.7, rng.normal(0, 0.05, n), rng.uniform(-np.pi, np.pi, n))
    v = rng.uniform(0, 15, n)
    size = np.column_stack([rng.uniform(0.5, 12, n), rng.uniform(0.5, 2.6, n), np.ones(n)])
    rows = np.sort(rng.choice(n, max(1, n // 2), replace=False))
    gap, speed = nearest_leaders(rows, xy, yaw, v, size)
    ref_gap, ref_speed = _numpy_leaders(rows, xy, yaw, v, size)
    np.testing.assert_allclose(gap, ref_gap, rtol=0, atol=1e-12)
    np.testing.assert_allclose(speed, ref_speed, rtol=0, atol=1e-12)
    if n > 2:
        assert np.isfinite(gap).any() and np.isinf(gap).any()


def test_nearest_leaders_ties_and_cell_borders_as_a_scan_over_every_object():
    # Objects on the grid's cell borders (multiples of 16 m from the lowest x and y) and at the
    # look-ahead's edge; rows 1 and 2 tie as leaders of row 0 from two cells (the lower y first):
    # the lower index wins, as in a scan over every object.
    xy = np.array([[0, 0], [16, 0.6], [16, 0.4], [32, 1], [59.95, 0], [16, 3], [-16, 0], [-16, -15.5]])
    n = len(xy)
    yaw = np.zeros(n)
    yaw[3] = np.pi  # oncoming
    v = np.arange(n, dtype=float) + 1.0
    size = np.tile([4.0, 2.0, 1.5], (n, 1))
    rows = np.arange(n)
    gap, speed = nearest_leaders(rows, xy, yaw, v, size)
    ref_gap, ref_speed = _numpy_leaders(rows, xy, yaw, v, size)
    assert np.array_equal(gap, ref_gap) and np.array_equal(speed, ref_speed)
    assert gap[0] == 12.0 and speed[0] == v[1]  # row 1, not the equal row 2
    assert gap[6] == 12.0 and speed[6] == v[0]
    assert np.isinf(gap[4]) and speed[4] == 0.0


def test_curve_speed_limits_equal_the_python_loop():
    rng = np.random.default_rng(3)
    paths = []
    for c in (3, 40, 200):
        s = np.arange(c) * 0.5
        paths.append(np.column_stack([s, 5.0 * np.sin(s / rng.uniform(3, 20))]))
    count = np.array([len(p) for p in paths])
    start = np.concatenate([[0], np.cumsum(count)[:-1]])
    flat = np.concatenate(paths)
    ours = curve_speed_limits(flat, start, count, 0.5)
    expected = np.full(len(flat), 30.0)
    for a, c in zip(start, count):
        if c < 5:
            continue
        d1 = np.gradient(flat[a : a + c], 0.5, axis=0)
        d2 = np.gradient(d1, 0.5, axis=0)
        kappa = np.abs(d1[:, 0] * d2[:, 1] - d1[:, 1] * d2[:, 0]) / np.maximum(np.linalg.norm(d1, axis=1) ** 3, 1e-6)
        out = np.sqrt(2.0 / np.maximum(kappa, 1e-4))
        for i in range(c - 2, -1, -1):
            out[i] = min(out[i], np.sqrt(out[i + 1] ** 2 + 2 * 1.5 * 0.5))
        expected[a : a + c] = out
    assert np.array_equal(ours, expected)
    assert (ours[: count[0]] == 30.0).all() and ours.min() < 10.0


# --------------------------------------------------------------------------------------------
# One sweep of the simulation: the kernels against the numpy equations they replaced.


def _numpy_sweep(t, state, noise):
    """The numpy version of one sweep (place, followers, drift, IDM), on the same state layout."""
    p = state
    flat, start, count, heading, speed_limit = p["paths"]
    s, v, drift = p["s"], p["v"], p["drift"]
    for i, leader, ds in zip(*p["followers"][:3]):
        s[i] = s[leader] + ds
        v[i] = v[leader]
    u = np.clip(s / 0.5, 0, count - 1.000001)
    i0 = np.floor(u).astype(int)
    f = (u - i0)[:, None]
    g = start + i0
    xy, yaw = flat[g] * (1 - f) + flat[g + 1] * f, heading[g + (f[:, 0] > 0.5)]
    for i, lateral in zip(p["followers"][0], p["followers"][3]):
        xy[i] = xy[i] + lateral * np.array([np.sin(yaw[i]), -np.cos(yaw[i])])
    drift[:] = 0.9 * drift + noise * p["jitter"][:, None]
    standing = p["standing"]
    xy[standing] = p["static_pose"][standing, :2] + drift[standing]
    yaw[standing] = p["static_pose"][standing, 2]
    xy_hist, yaw_hist, vel_hist = p["history"]
    xy_hist[t], yaw_hist[t] = xy, yaw
    if t:
        vel_hist[t] = (xy - xy_hist[t - 1]) / 0.1
    rows, yields, size = p["rows"], p["yields"], p["size"]
    gap = p["path_end"][rows] - s[rows] + 1.0
    lead_v = np.zeros(len(rows))
    if yields.any():
        g_leader, v_leader = _numpy_leaders(rows[yields], xy, yaw, v, size)
        better = g_leader < gap[yields]
        gap[yields] = np.where(better, g_leader, gap[yields])
        lead_v[yields] = np.where(better, v_leader, 0.0)
    wait_gaps(rows, s, v, size[:, 0], t * 0.1, 0.1, *p["signals"], *p["waits"], p["pointers"], p["waited"], gap, lead_v)
    v0 = p["v0"][rows]
    point = np.clip((s[rows] / 0.5).astype(int), 0, count[rows] - 1)
    desired = np.maximum(np.minimum(v0, speed_limit[start[rows] + point]), 0.5)
    vehicle = v0 > 3.0
    a_max = np.where(vehicle, 1.5, 1.0)
    b_comf = np.where(vehicle, 2.0, 1.5)
    s_min = np.where(vehicle, 2.0, 0.5)
    headway = np.where(vehicle, 1.4, 0.6)
    vr = v[rows]
    star = s_min + np.maximum(0.0, vr * headway + vr * (vr - lead_v) / (2 * np.sqrt(a_max * b_comf)))
    acc = a_max * (1 - (vr / desired) ** 4 - (star / np.maximum(gap, 0.05)) ** 2)
    v[rows] = np.maximum(vr + np.clip(acc, -8.0, a_max) * 0.1, 0.0)
    s[rows] = np.minimum(s[rows] + v[rows] * 0.1, p["path_end"][rows])


def _kernel_sweep(t, state, noise):
    p = state
    place_agents(
        t,
        p["s"],
        p["v"],
        p["followers"],
        p["paths"],
        p["standing"],
        p["static_pose"],
        p["jitter"],
        noise,
        p["drift"],
        p["history"],
        0.1,
    )
    gap, lead_v, ratio = obstacle_gaps(
        t,
        0.1,
        p["rows"],
        p["yields"],
        p["s"],
        p["v"],
        p["v0"],
        p["size"],
        p["path_end"],
        p["paths"],
        p["history"],
        p["signals"],
        *p["waits"],
        p["pointers"],
        p["waited"],
    )
    idm_advance(p["rows"], p["s"], p["v"], p["v0"], p["path_end"], gap, lead_v, ratio**4, 0.1)


def _random_world(seed, n, T):
    """Random agents on winding paths 0.5 m apart along a few shared roads (so that they lead
    each other), some standing, some following a leader, with stop lines and waits."""
    rng = np.random.default_rng(seed)
    paths, stops, holds = [], [], []
    kinds = rng.choice(3, n, p=[0.3, 0.6, 0.1])  # 0 standing, 1 path follower, 2 follows row 1
    kinds[0], kinds[1] = 1, 1
    for i in range(n):
        if kinds[i] == 0:
            paths.append(np.zeros((2, 2)))
            stops.append([])
            holds.append([])
            continue
        m = int(rng.integers(3, 400))
        lane = rng.integers(3)
        heading = np.cumsum(rng.normal(0, 0.02, m)) + lane * np.pi / 2
        start_xy = rng.uniform(-20, 20, 2) * (lane == 2)
        paths.append(start_xy + np.cumsum(0.5 * np.column_stack([np.cos(heading), np.sin(heading)]), axis=0))
        stops.append(
            sorted((rng.uniform(0, m * 0.5), rng.integers(4), rng.integers(2)) for _ in range(rng.integers(3)))
        )
        holds.append(
            sorted(
                (rng.uniform(0, m * 0.5), rng.integers(2), rng.uniform(0, 4), rng.integers(2))
                for _ in range(rng.integers(3))
            )
        )
    count = np.array([len(q) for q in paths], dtype=np.int64)
    start = np.concatenate([[0], np.cumsum(count)[:-1]]).astype(np.int64)
    flat = np.concatenate(paths)
    tangent = np.gradient(flat, axis=0)
    heading = np.arctan2(tangent[:, 1], tangent[:, 0])
    follow = np.nonzero(kinds == 2)[0]
    rows = np.nonzero(kinds == 1)[0]
    return {
        "paths": (flat, start, count, heading, curve_speed_limits(flat, start, count, 0.5)),
        "s": rng.uniform(0, 20, n),
        "v": rng.uniform(0, 12, n),
        "v0": np.where(rng.random(n) < 0.7, rng.uniform(4, 14, n), rng.uniform(0.8, 2.5, n)),
        "drift": np.zeros((n, 2)),
        "followers": (
            follow,
            np.ones(len(follow), dtype=np.int64),
            rng.uniform(-8, 1, len(follow)),
            rng.uniform(-1, 1, len(follow)),
        ),
        "standing": kinds == 0,
        "static_pose": rng.uniform(-50, 50, (n, 3)),
        "jitter": rng.uniform(0, 0.05, n),
        "history": (np.zeros((T, n, 2)), np.zeros((T, n)), np.zeros((T, n, 2))),
        "rows": rows,
        "yields": rng.random(len(rows)) < 0.8,
        "size": np.column_stack([rng.uniform(0.5, 12, n), rng.uniform(0.5, 2.6, n), np.ones(n)]),
        "path_end": (count - 1) * 0.5,
        "signals": (rng.uniform(0, 60, 4), rng.uniform(20, 32, 4)),
        "waits": (flat_table(stops, 3), flat_table(holds, 4)),
        "pointers": np.zeros((n, 2), dtype=np.int64),
        "waited": np.zeros(n),
    }


@pytest.mark.parametrize("seed, n", [(0, 2), (1, 40), (2, 250)])
def test_simulation_kernels_equal_the_numpy_sweep(seed, n):
    T = 40
    ours, theirs = _random_world(seed, n, T), _random_world(seed, n, T)
    noise = np.random.default_rng(seed + 100).normal(0, 1, (T, n, 2))
    for t in range(T):
        _kernel_sweep(t, ours, noise[t])
        _numpy_sweep(t, theirs, noise[t])
    for name in ("s", "v", "drift", "pointers", "waited"):
        assert np.array_equal(ours[name], theirs[name]), name
    for a, b in zip(ours["history"], theirs["history"]):
        assert np.array_equal(a, b)
    assert (ours["v"][ours["rows"]] > 0).any() and (ours["history"][2] != 0).any()

"""The compiled half of the forecasting metric against plain loops and numpy: the greedy matching
and the AP (np.interp, np.mean) cell by cell. test_forecasting.py holds the whole metric to the
official evaluator."""

from __future__ import annotations

import numpy as np
import pytest

from v4c_env.metrics import forecasting as F
from v4c_env.metrics import forecasting_kernels as kernels
from v4c_env.taxonomy import CATEGORIES, PROFILES

hypothesis = pytest.importorskip("hypothesis")
from hypothesis import given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402


def test_interp_is_numpys_interp():
    rng = np.random.default_rng(2)
    points = np.linspace(0, 1, 101)
    out = np.empty(101)
    for n in [1, 2, 3, 7, 50, 100, 101, 102, 250]:  # either side of numpy's precomputed slopes
        for _ in range(30):
            tp = np.cumsum(rng.random(n) < rng.random())  # recall with repeats, as in an AP
            npos = max(1, int(tp[-1])) + int(rng.integers(0, 5))
            xp, fp = tp / float(npos), tp / np.arange(1, n + 1)
            kernels.interp(points, xp, fp, n, 0.0, out)
            assert np.array_equal(out, np.interp(points, xp, fp, right=0))
            x = np.sort(rng.uniform(-0.2, 1.2, 40))
            xp, fp = np.sort(rng.random(n)), rng.random(n)
            got = np.empty(40)
            kernels.interp(x, xp, fp, n, 0.0, got)
            assert np.array_equal(got, np.interp(x, xp, fp, right=0))


def _sequential_greedy(order, edges, thresholds, g_profile, num_profiles):
    """The official loop, cohort by cohort: predictions in priority order, each takes its nearest
    untaken ground truth of the cohort's profile within the threshold (ties: the earlier one)."""
    won = np.full((len(thresholds), num_profiles, len(order)), -1)
    for t, d in enumerate(thresholds):
        for s in range(num_profiles):
            taken = set()
            for q, p in enumerate(order):
                free = [(dist, g, e) for e, (pp, g, dist) in enumerate(edges) if pp == p and g not in taken]
                free = [x for x in free if g_profile[x[1]] == s and x[0] < d]
                if free:
                    _, g, e = min(free)
                    taken.add(g)
                    won[t, s, q] = e
    return won


@settings(max_examples=150, deadline=None)
@given(
    num_p=st.integers(0, 25),
    num_g=st.integers(1, 10),
    density=st.floats(0.05, 1.0),
    seed=st.integers(0, 2**31),
)
def test_compiled_greedy_is_the_sequential_greedy(num_p, num_g, density, seed):
    rng = np.random.default_rng(seed)
    pairs = [(p, g) for p in range(num_p) for g in range(num_g) if rng.random() < density]
    dist = rng.choice([0.0, 0.5, 1.0, 1.5, 2.0, 3.0], size=len(pairs))  # many equal distances
    edges = sorted((p, g, d) for (p, g), d in zip(pairs, dist.tolist()))
    edges.sort(key=lambda e: (e[0], e[2], e[1]))  # the kernel's edge order: nearest first, then gt
    ep = np.array([e[0] for e in edges], dtype=np.int64)
    eg = np.array([e[1] for e in edges], dtype=np.int64)
    ed = np.array([e[2] for e in edges], dtype=np.float64)
    edge_start = np.searchsorted(ep, np.arange(num_p + 1))
    order = rng.permutation(num_p).astype(np.int64)
    g_profile = rng.integers(0, 3, num_g).astype(np.int64)
    thresholds = np.array(F.DISTANCE_THRESHOLDS_M)
    ours = kernels.greedy_cohorts(order, edge_start, eg, ed, g_profile, num_g, thresholds, 3)
    assert np.array_equal(ours, _sequential_greedy(order.tolist(), edges, thresholds, g_profile, 3))


def _looped_average_precision(matched, hit, fp_prof, cls, num_gt):
    """The official AP, one cell at a time: the oracle of kernels.average_precision."""
    num_t, num_s, num_p = matched.shape
    bounds = np.searchsorted(cls, np.arange(num_gt.shape[1] + 1))
    ap = np.full((num_s, num_gt.shape[1], num_t), np.nan)
    for s, c in zip(*np.nonzero(num_gt)):
        a, b = bounds[c], bounds[c + 1]
        for t in range(num_t):
            tp = hit[t, s, a:b][matched[t, s, a:b] | (fp_prof[a:b] == s)]
            if not tp.any():
                ap[s, c, t] = 0.0
                continue
            tp_cum = np.cumsum(tp).astype(float)
            precision = tp_cum / np.arange(1, len(tp) + 1)
            recall = tp_cum / float(num_gt[s, c])
            ap[s, c, t] = np.mean(np.interp(np.linspace(0, 1, 101), recall, precision, right=0))
    return ap


@settings(max_examples=300, deadline=None)
@given(
    num_p=st.integers(0, 160),
    max_gt=st.integers(1, 40),
    hit_rate=st.floats(0.0, 1.0),
    seed=st.integers(0, 2**31),
)
def test_compiled_average_precision_is_the_per_cell_loop(num_p, max_gt, hit_rate, seed):
    rng = np.random.default_rng(seed)
    num_t, num_s, num_c = len(F.DISTANCE_THRESHOLDS_M), len(PROFILES), len(CATEGORIES)
    classes = rng.choice(num_c, size=rng.integers(1, 5), replace=False)
    cls = np.sort(rng.choice(classes, size=num_p))
    num_gt = np.zeros((num_s, num_c), dtype=np.int64)
    num_gt[:, classes] = rng.integers(0, max_gt + 1, size=(num_s, len(classes)))
    matched = rng.random((num_t, num_s, num_p)) < rng.random()
    hit = matched & (rng.random((num_t, num_s, num_p)) < hit_rate)
    fp_prof = rng.integers(0, num_s, size=num_p)
    recall_points = np.linspace(0, 1, 101)
    ours = kernels.average_precision(matched, hit, fp_prof, cls.astype(np.int64), num_gt, recall_points)
    np.testing.assert_array_equal(ours, _looped_average_precision(matched, hit, fp_prof, cls, num_gt))

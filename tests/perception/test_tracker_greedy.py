"""AB3DMOT's greedy assignment as the tracker takes it (`tracker.greedy_match`): best pairs first,
the threshold after assignment, ties by detection then track, equal to a plain sequential greedy."""

from __future__ import annotations

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from v4c_env.perception.tracker import greedy_match


def test_greedy_match_takes_best_pairs_first():
    # det 0 overlaps tracks 0 (0.5) and 1 (0.9); det 1 overlaps track 1 (0.6) and track 0 (0.05).
    iou = np.array([0.5, 0.9, 0.05, 0.6])
    det = np.array([0, 0, 1, 1])
    trk = np.array([0, 1, 0, 1])
    d, t = greedy_match(iou, det, trk, 0.1)
    assert sorted(zip(d.tolist(), t.tolist())) == [(0, 1)]  # (1, 0) is below the threshold
    d, t = greedy_match(iou, det, trk, 0.0)
    assert sorted(zip(d.tolist(), t.tolist())) == [(0, 1), (1, 0)]
    d, t = greedy_match(np.array([0.5, 0.5]), np.array([0, 0]), np.array([0, 1]), 0.1)
    assert (d.tolist(), t.tolist()) == ([0], [0])  # ties: the older track
    d, t = greedy_match(np.zeros(0), np.zeros(0, np.int64), np.zeros(0, np.int64), 0.1)
    assert d.size == t.size == 0


def _sequential_greedy(iou, det, trk, threshold):
    order = sorted(range(len(iou)), key=lambda i: (-iou[i], i))
    taken_d, taken_t, out = set(), set(), []
    for i in order:
        if iou[i] >= threshold and det[i] not in taken_d and trk[i] not in taken_t:
            taken_d.add(det[i])
            taken_t.add(trk[i])
            out.append((int(det[i]), int(trk[i])))
    return sorted(out)


@settings(max_examples=150, deadline=None)
@given(
    st.lists(
        st.tuples(st.integers(0, 6), st.integers(0, 6), st.sampled_from([0.05, 0.1, 0.3, 0.5, 0.7, 0.9])),
        max_size=30,
        unique_by=lambda p: (p[0], p[1]),
    )
)
def test_greedy_match_equals_sequential_greedy(pairs):
    pairs = sorted(pairs)  # row-major, as the candidate search gives them
    det = np.array([p[0] for p in pairs], dtype=np.int64)
    trk = np.array([p[1] for p in pairs], dtype=np.int64)
    iou = np.array([p[2] for p in pairs], dtype=np.float64)
    d, t = greedy_match(iou, det, trk, 0.1)
    assert sorted(zip(d.tolist(), t.tolist())) == _sequential_greedy(iou, det, trk, 0.1)


def test_greedy_match_long_chain():
    # (d0,t0) 1.0 > (d1,t0) > (d1,t1) > (d2,t1) > ...: every round can take only one pair.
    n = 30
    det = np.array([i for k in range(n) for i in (k, k + 1)][: 2 * n - 1], dtype=np.int64)
    trk = np.array([k for k in range(n) for _ in (0, 1)][: 2 * n - 1], dtype=np.int64)
    iou = np.linspace(1.0, 0.5, det.size)
    rows = np.lexsort((trk, det))
    det, trk, iou = det[rows], trk[rows], iou[rows]
    d, t = greedy_match(iou, det, trk, 0.1)
    assert sorted(zip(d.tolist(), t.tolist())) == _sequential_greedy(iou, det, trk, 0.1)
    assert sorted(zip(d.tolist(), t.tolist())) == [(k, k) for k in range(n)]

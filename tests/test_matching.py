"""The four finetuning matching strategies on hand-built cases, and properties against brute force."""

import itertools

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from v4c_env.matching import STRATEGIES, assign, distances, match, match_all


def still(points, h=4):
    """(n, h, 2) histories standing at `points`, all steps valid."""
    xy = np.repeat(np.asarray(points, float)[:, None, :], h, axis=1)
    return xy, np.ones(xy.shape[:2], bool)


def test_one_to_one_gives_each_object_one_track_many_to_one_shares_it():
    tracks, tmask = still([[0.0, 0.0], [0.5, 0.0], [10.0, 0.0]])
    gt, gmask = still([[0.2, 0.0]])
    one = match(tracks, tmask, gt, gmask, "one_to_one_t0")
    many = match(tracks, tmask, gt, gmask, "many_to_one_t0")
    assert one.gt_index.tolist() == [0, -1, -1]
    assert many.gt_index.tolist() == [0, 0, -1]
    np.testing.assert_allclose(many.distance[:2], [0.2, 0.3])
    assert np.isinf(many.distance[2])


def test_one_to_one_minimises_total_distance_not_greedy():
    # Greedy would give track 0 the object at 0.9 and leave track 1 unmatched.
    tracks, tmask = still([[0.0, 0.0], [1.8, 0.0]])
    gt, gmask = still([[0.9, 0.0], [-1.0, 0.0]])
    one = match(tracks, tmask, gt, gmask, "one_to_one_t0")
    assert one.gt_index.tolist() == [1, 0]


def test_threshold_is_strict():
    tracks, tmask = still([[0.0, 0.0]])
    gt, gmask = still([[2.0, 0.0]])
    for strategy in STRATEGIES:
        assert match(tracks, tmask, gt, gmask, strategy).gt_index.tolist() == [-1]


def test_past_distance_uses_only_shared_steps():
    # A track near an object now but far from it before matches on t0, not on the past mean.
    tracks = np.array([[[5.0, 0.0], [5.0, 0.0], [0.0, 0.0]]])
    tmask = np.ones((1, 3), bool)
    gt = np.zeros((1, 3, 2))
    gmask = np.ones((1, 3), bool)
    assert match(tracks, tmask, gt, gmask, "one_to_one_t0").gt_index.tolist() == [0]
    assert match(tracks, tmask, gt, gmask, "one_to_one_past").gt_index.tolist() == [-1]
    tmask[0, :2] = False  # the far steps did not exist: the shared past is only now
    assert match(tracks, tmask, gt, gmask, "many_to_one_past").gt_index.tolist() == [0]
    gmask[0, 2] = False
    tmask[0, 2] = False
    assert np.isinf(distances(tracks, tmask, gt, gmask, "past")).all()


def test_empty_inputs_and_unknown_strategy():
    empty = np.zeros((0, 3, 2)), np.zeros((0, 3), bool)
    some = still([[0.0, 0.0]], h=3)
    for strategy in STRATEGIES:
        assert match(*empty, *some, strategy).gt_index.shape == (0,)
        assert match(*some, *empty, strategy).gt_index.tolist() == [-1]
    with pytest.raises(ValueError, match="unknown matching strategy 'nearest'.*one_to_one_t0"):
        match(*some, *some, "nearest")


coords = st.lists(st.tuples(st.floats(-4, 4), st.floats(-4, 4)), min_size=0, max_size=5)


@settings(max_examples=80, deadline=None)
@given(coords, coords)
def test_one_to_one_is_an_optimal_matching(track_points, gt_points):
    tracks, tmask = still(np.reshape(track_points, (-1, 2)), h=2)
    gt, gmask = still(np.reshape(gt_points, (-1, 2)), h=2)
    result = match(tracks, tmask, gt, gmask, "one_to_one_t0")
    taken = result.gt_index[result.matched]
    assert len(set(taken.tolist())) == len(taken)
    assert (result.distance[result.matched] < 2.0).all()
    # Brute force: no valid one-to-one matching has more pairs, or as many at a lower total distance.
    d = distances(tracks, tmask, gt, gmask, "t0")
    best = (0, 0.0)
    p, g = d.shape
    if p >= g:
        assignments = ([(perm[j], j) for j in range(g)] for perm in itertools.permutations(range(p), g))
    else:
        assignments = ([(i, perm[i]) for i in range(p)] for perm in itertools.permutations(range(g), p))
    for assignment in assignments:
        pairs = [(i, j) for i, j in assignment if d[i, j] < 2.0]
        best = max(best, (len(pairs), -sum(d[i, j] for i, j in pairs)))
    got = (int(result.matched.sum()), -float(result.distance[result.matched].sum()))
    assert got[0] == best[0]
    assert got[1] == pytest.approx(best[1], abs=1e-9)


@settings(max_examples=60, deadline=None)
@given(st.integers(0, 4), st.integers(0, 4), st.integers(1, 6), st.integers(0, 2**31 - 1))
def test_past_distance_is_the_mean_over_shared_steps(p, g, h, seed):
    rng = np.random.default_rng(seed)
    track_xy, gt_xy = rng.normal(0, 2, (p, h, 2)), rng.normal(0, 2, (g, h, 2))
    if h > 1:  # far-apart pairs now, near in the past: the pruning must not lose them
        track_xy[:, -1] += rng.normal(0, 5, (p, 2))
    track_mask, gt_mask = rng.random((p, h)) < 0.7, rng.random((g, h)) < 0.7
    d = distances(track_xy, track_mask, gt_xy, gt_mask, "past")
    for i in range(p):
        for j in range(g):
            shared = track_mask[i] & gt_mask[j]
            if shared.any():
                expected = np.mean(np.linalg.norm(track_xy[i, shared] - gt_xy[j, shared], axis=1))
                assert d[i, j] == pytest.approx(expected, rel=1e-12)
            else:
                assert np.isinf(d[i, j])
    for strategy in ("one_to_one_past", "many_to_one_past"):
        m = match(track_xy, track_mask, gt_xy, gt_mask, strategy)
        assert (m.distance[m.matched] < 2.0).all()


def test_mismatched_histories_are_named():
    tracks, tmask = still([[0.0, 0.0]], h=3)
    gt, gmask = still([[0.0, 0.0]], h=4)
    with pytest.raises(ValueError, match="histories disagree"):
        distances(tracks, tmask, gt, gmask, "past")
    with pytest.raises(ValueError, match="cardinality"):
        assign(np.zeros((0, 0)), "all_to_all")


@settings(max_examples=80, deadline=None)
@given(coords, coords)
def test_many_to_one_takes_the_nearest(track_points, gt_points):
    tracks, tmask = still(np.reshape(track_points, (-1, 2)), h=2)
    gt, gmask = still(np.reshape(gt_points, (-1, 2)), h=2)
    result = match(tracks, tmask, gt, gmask, "many_to_one_t0")
    d = distances(tracks, tmask, gt, gmask, "t0")
    for i in range(len(tracks)):
        if d.shape[1] and d[i].min() < 2.0:
            assert result.distance[i] == d[i].min()
        else:
            assert result.gt_index[i] == -1


@settings(max_examples=150, deadline=None)
@given(
    st.integers(0, 12),
    st.integers(0, 12),
    st.integers(1, 25),
    st.sampled_from([0.5, 2.0, 5.0]),
    st.integers(0, 2**31 - 1),
)
def test_match_all_is_each_strategy_matched_alone(p, g, h, threshold, seed):
    """The compiled pass (shared distances, pruning, many-to-one) against the numpy definitions."""
    rng = np.random.default_rng(seed)
    track_xy = rng.normal(0, 2, (p, h, 2)) + rng.normal(0, 3, (p, 1, 2))
    gt_xy = rng.normal(0, 2, (g, h, 2))
    if p and g:  # exact ties and coincident points
        gt_xy[0] = track_xy[0]
        track_xy[-1] = track_xy[0]
    track_xy = np.round(track_xy, int(rng.integers(0, 3)))
    track_mask, gt_mask = rng.random((p, h)) < 0.7, rng.random((g, h)) < 0.7
    got = match_all(track_xy, track_mask, gt_xy, gt_mask, threshold)
    assert list(got) == list(STRATEGIES)
    for strategy in STRATEGIES:
        expected = match(track_xy, track_mask, gt_xy, gt_mask, strategy, threshold)
        np.testing.assert_array_equal(got[strategy].gt_index, expected.gt_index)
        np.testing.assert_array_equal(got[strategy].distance, expected.distance)
    with pytest.raises(ValueError, match="histories disagree"):
        match_all(track_xy, track_mask[:, :0], gt_xy, gt_mask, threshold)

"""Endpoint NMS and Valeo4Cast's post-processing rules."""

from __future__ import annotations

import numpy as np
import pytest

from agents.mtr.postprocess import endpoint_nms, valeo4cast_postprocess
from v4c_env.taxonomy import class_id


def _lines(ends):
    """(1, Q, 6, 2) straight trajectories to the given endpoints."""
    ends = np.asarray(ends, np.float64)
    return (ends[:, None, :] * np.linspace(1 / 6, 1, 6)[None, :, None])[None]


def test_nms_suppresses_endpoints_within_threshold():
    traj = _lines([[10, 0], [11, 0], [0, 10], [20, 0]])
    scores = np.array([[0.4, 0.3, 0.2, 0.1]])
    out, s = endpoint_nms(traj, scores, np.ones((1, 4), bool), num_modes=3, threshold_m=2.5)
    np.testing.assert_allclose(out[0, :, -1], [[10, 0], [0, 10], [20, 0]])  # [11, 0] suppressed by [10, 0]
    np.testing.assert_allclose(s[0], [0.4, 0.2, 0.1])


def test_nms_fills_with_best_suppressed_then_repeats():
    traj = _lines([[10, 0], [10.5, 0], [11, 0]])
    scores = np.array([[0.5, 0.3, 0.2]])
    valid = np.array([[True, True, False]])
    out, s = endpoint_nms(traj, scores, valid, num_modes=4)
    # One survivor; the suppressed valid query fills a slot; then the best repeats; the invalid never
    # appears; the output is sorted by score, best first.
    np.testing.assert_allclose(out[0, :, -1, 0], [10, 10, 10, 10.5])
    np.testing.assert_allclose(s[0], [0.5, 0.5, 0.5, 0.3])


def test_nms_output_is_sorted_when_a_suppressed_query_fills_a_slot():
    # [10.5, 0] (0.4) is suppressed by [10, 0] (0.5); [30, 0] (0.1) survives; the 0.4 one fills slot 3.
    traj = _lines([[10, 0], [10.5, 0], [30, 0]])
    scores = np.array([[0.5, 0.4, 0.1]])
    out, s = endpoint_nms(traj, scores, np.ones((1, 3), bool), num_modes=3)
    np.testing.assert_allclose(s[0], [0.5, 0.4, 0.1])
    np.testing.assert_allclose(out[0, :, -1, 0], [10, 10.5, 30])
    # ... and the post-processing then replaces the 0.1 mode, not the 0.4 one
    post, ps = valeo4cast_postprocess(out, s, np.zeros((1, 2)), np.array([class_id("REGULAR_VEHICLE")]))
    np.testing.assert_allclose(ps[0], [0.5, 0.4, 1.0])
    np.testing.assert_array_equal(post[0, :2], out[0, :2])
    np.testing.assert_array_equal(post[0, 2], 0.0)


def test_postprocess_replaces_the_lowest_scored_mode_in_any_order():
    traj = np.random.default_rng(1).normal(0, 5, (2, 4, 6, 2))
    scores = np.array([[0.1, 0.5, 0.3, 0.1000001], [0.3, 0.2, 0.05, 0.45]])
    current = np.array([[1.0, 2.0], [3.0, 4.0]])
    classes = np.array([class_id("REGULAR_VEHICLE")] * 2)
    out, s = valeo4cast_postprocess(traj, scores, current, classes)
    for row, worst in ((0, 0), (1, 2)):
        np.testing.assert_array_equal(out[row, worst], np.broadcast_to(current[row], (6, 2)))
        expected = scores[row].copy()
        expected[worst] = 1.0
        np.testing.assert_array_equal(s[row], expected)
        keep = np.arange(4) != worst
        np.testing.assert_array_equal(out[row, keep], traj[row, keep])
    with pytest.raises(ValueError, match="finite"):
        valeo4cast_postprocess(traj, np.full((2, 4), np.nan), current, classes)


def test_nms_bad_inputs():
    traj = _lines([[1, 0]])
    with pytest.raises(ValueError, match="at least one valid query"):
        endpoint_nms(traj, np.ones((1, 1)), np.zeros((1, 1), bool), 2)
    with pytest.raises(ValueError, match="shapes disagree"):
        endpoint_nms(traj, np.ones((1, 2)), np.ones((1, 2), bool), 2)
    with pytest.raises(ValueError, match="num_modes"):
        endpoint_nms(traj, np.ones((1, 1)), np.ones((1, 1), bool), 0)


def test_postprocess_static_mode_and_always_static_classes():
    k = 5
    traj = np.random.default_rng(0).normal(0, 5, (3, k, 6, 2))
    scores = np.tile(np.array([0.4, 0.3, 0.15, 0.1, 0.05]), (3, 1))
    current = np.array([[1.0, 2.0], [3.0, 4.0], [5.0, 6.0]])
    classes = np.array([class_id("REGULAR_VEHICLE"), class_id("BOLLARD"), class_id("STOP_SIGN")])
    out, s = valeo4cast_postprocess(traj, scores, current, classes)
    for row in (0, 2):  # STOP_SIGN is in the static group but is not an always-static class
        np.testing.assert_array_equal(out[row, :-1], traj[row, :-1])
        np.testing.assert_array_equal(out[row, -1], np.broadcast_to(current[row], (6, 2)))
        np.testing.assert_allclose(s[row], [0.4, 0.3, 0.15, 0.1, 1.0])
        assert np.argmax(s[row]) == k - 1  # the static mode is the top-scored one
    np.testing.assert_array_equal(out[1], np.broadcast_to(current[1], (k, 6, 2)))
    np.testing.assert_array_equal(s[1], [1, 0, 0, 0, 0])  # probability 1 on the static mode
    assert (s > 0).any(axis=1).all()  # the env needs a positive score per live slot
    np.testing.assert_array_equal(scores[0], [0.4, 0.3, 0.15, 0.1, 0.05])  # inputs untouched


def test_postprocess_single_mode_keeps_the_forecast():
    traj = np.ones((1, 1, 6, 2))
    out, s = valeo4cast_postprocess(traj, np.array([[0.7]]), np.zeros((1, 2)), np.array([class_id("PEDESTRIAN")]))
    np.testing.assert_array_equal(out, traj)
    np.testing.assert_array_equal(s, [[0.7]])

"""The detector's compiled kernels against the plain-numpy detector (detector_oracle.py), bit for bit:
the same detections for the same Generator state, and the Generator left in the same state."""

from __future__ import annotations

import dataclasses

import detector_oracle as oracle
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from test_detector import make_scene, ring

from v4c_env.perception import detector_kernels as kernels
from v4c_env.perception.config import PRESETS, PerceptionConfig
from v4c_env.perception.detector import SceneGeometry, detect_scene, object_spans, shared_errors, simulate_model
from v4c_env.perception.ensemble import close_pairs, ensemble_sweeps


@pytest.fixture(scope="module")
def synthetic_scene():
    synthetic = pytest.importorskip("v4c_env.worlds.synthetic")
    return synthetic.generate_scene("val", 0)


def _hand_scenes():
    rng = np.random.default_rng(5)
    crowd = make_scene(rng.uniform(-30, 30, (60, 2)), num_sweeps=25, moving=True, points=rng.integers(0, 40, 60))
    crowd.valid[3, ::4] = False
    far = make_scene(ring(12, 70.0), num_sweeps=12, points=3)
    single = make_scene(ring(5, 20.0), num_sweeps=1)
    empty = make_scene(np.zeros((0, 2)), num_sweeps=8)
    return [crowd, far, single, empty]


def _assert_same_detections(got, want):
    assert len(got) == len(want)
    for a, b in zip(got, want):
        for x, y in zip((a.boxes, a.class_ids, a.scores, a.gt_index), b):
            assert x.dtype == y.dtype and x.shape == y.shape
            np.testing.assert_array_equal(x, y)


@pytest.mark.parametrize("preset", [p for p in PRESETS if p != "oracle"])
def test_detect_scene_equals_the_numpy_detector_on_a_synthetic_scene(synthetic_scene, preset):
    config = PerceptionConfig.preset(preset)
    for seed in (0, 1):
        a, b = np.random.default_rng(seed), np.random.default_rng(seed)
        _assert_same_detections(
            detect_scene(synthetic_scene, config, a), oracle.detect_scene(synthetic_scene, config, b)
        )
        assert a.random() == b.random()  # the same numbers were drawn


@pytest.mark.parametrize(
    "overrides",
    [
        {},
        # A clutter rate past 10 per sweep: the Poisson draw takes its rejection method.
        {"clutter_per_sweep": 12.0, "false_positive_rate": 2.0},
        {"false_positive_rate": 0.0},  # no clutter at all
        {"noise_level": 0.0},
        {"confusion_share": 1.0, "confusion_rate": 0.3},
    ],
)
def test_simulate_model_equals_the_numpy_model_on_hand_built_scenes(overrides):
    config = PerceptionConfig.preset("valeo4cast", **overrides)
    for scene in _hand_scenes():
        for seed in (3, 4):
            a, b = np.random.default_rng(seed), np.random.default_rng(seed)
            geometry = SceneGeometry(scene, config.accumulated_sweeps)
            shared = shared_errors(scene, config, a)
            want_shared = oracle.shared_errors(scene, config, b)
            for field in dataclasses.fields(shared):
                got_field, want_field = getattr(shared, field.name), getattr(want_shared, field.name)
                for x, y in zip(*((got_field, want_field) if field.name == "spans" else ([got_field], [want_field]))):
                    np.testing.assert_array_equal(x, y)
            for model in config.models:
                got = simulate_model(scene, config, model, a, shared, geometry)
                want = oracle.simulate_model(scene, config, model, b, want_shared, oracle.Geometry(scene, 5))
                for x, y in zip(got, want):
                    assert x.dtype == y.dtype
                    np.testing.assert_array_equal(x, y)
            assert a.random() == b.random()


def test_scene_geometry_equals_the_numpy_geometry(synthetic_scene):
    for scene in [synthetic_scene, *_hand_scenes()]:
        got, want = SceneGeometry(scene, 5), oracle.Geometry(scene, 5)
        for name in ("ego_xyz", "range", "points", "neighbours"):
            np.testing.assert_array_equal(getattr(got, name), getattr(want, name))


def _random_valid(rng, num_steps, n):
    """(num_steps, n) annotation masks with never-seen tracks, short tracks and gaps."""
    return rng.random((num_steps, n)) < rng.choice([0.0, 0.1, 0.5, 0.9, 1.0], size=n)


@settings(max_examples=40, deadline=None)
@given(st.integers(0, 2**31 - 1), st.integers(1, 40), st.integers(0, 9), st.sampled_from([0.0, 0.5, 0.9, 0.99]))
def test_ar1_spans_equal_the_recursion_over_the_grid(seed, num_steps, n, rho):
    rng = np.random.default_rng(seed)
    spans = object_spans(_random_valid(rng, num_steps, n))
    eps = rng.standard_normal((len(spans.flat), 3))
    rhos = np.array([rho, 0.3, 0.0])
    want = oracle.ar1(oracle.on_grid(eps, spans, (num_steps, n)), spans, rhos)
    np.testing.assert_array_equal(kernels.ar1_spans(eps.copy(), spans.start, rhos), want)


@settings(max_examples=40, deadline=None)
@given(st.integers(0, 2**31 - 1), st.integers(1, 60), st.integers(0, 12), st.sampled_from([0.0, 0.05, 0.3, 1.0]))
def test_markov_spans_equal_the_loop_free_numpy_chains(seed, num_steps, n, p_off):
    rng = np.random.default_rng(seed)
    spans = object_spans(_random_valid(rng, num_steps, n))
    # Per-sweep and per-object rates, with the extremes 0 and 1 among them and one past 1.
    p_on = rng.choice([0.0, 0.02, 0.2, 0.7, 1.0, 1.5], size=(num_steps, n))
    u = rng.random(len(spans.flat))
    p_first = rng.choice([0.0, 0.3, 1.0], size=n)
    got = kernels.markov_spans(u, p_on.reshape(-1)[spans.flat], p_off, spans.start, p_first)
    want = oracle.markov(oracle.on_grid(u, spans, (num_steps, n)), p_on, p_off, spans, p_first)
    np.testing.assert_array_equal(got, want)


def test_object_spans_run_from_first_to_last_annotation():
    valid = np.array([[0, 1, 0, 0], [1, 0, 0, 0], [0, 1, 0, 1]], dtype=bool)
    spans = object_spans(valid)
    np.testing.assert_array_equal(spans.start, [0, 1, 4, 4, 5])
    np.testing.assert_array_equal(spans.first, [1, 0, 0, 2])
    np.testing.assert_array_equal(spans.flat, [4, 1, 5, 9, 11])
    np.testing.assert_array_equal(spans.track, [0, 1, 1, 1, 3])
    np.testing.assert_array_equal(spans.cell[spans.flat], np.arange(5))
    assert (spans.cell >= 0).sum() == 5


@settings(max_examples=40, deadline=None)
@given(st.integers(0, 2**31 - 1), st.integers(0, 200), st.integers(1, 30), st.sampled_from([0.0, 5000.0]))
def test_close_pairs_equal_the_tree_pairs(seed, n, num_groups, origin):
    rng = np.random.default_rng(seed)
    xy = origin + rng.uniform(-8, 8, (n, 2))
    xy[n // 2 :] = xy[: n - n // 2] + rng.normal(0, 0.7, (n - n // 2, 2))
    group = rng.integers(0, num_groups, n)  # unsorted groups
    if n >= 2:
        xy[1] = xy[0] + [1.0, 0.0]  # a pair exactly at the radius
        group[1] = group[0]
    i, j, d = close_pairs(xy, group, 1.0)
    wi, wj, wd = oracle.close_pairs(xy, group, 1.0)
    want = sorted(zip(wi.tolist(), wj.tolist(), wd.tolist()))
    assert list(zip(i.tolist(), j.tolist(), d.tolist())) == want


def _boxes(rng, n, spread):
    centres = rng.uniform(-spread, spread, (n, 2))
    centres[n // 2 :] = centres[: n - n // 2] + rng.normal(0, 0.4, (n - n // 2, 2))
    yaw = rng.uniform(-np.pi, np.pi, n)
    return np.column_stack([centres, rng.normal(0, 1, n), rng.uniform(0.5, 5, (n, 3)), yaw])


@settings(max_examples=40, deadline=None)
@given(
    st.integers(0, 2**31 - 1),
    st.integers(0, 400),
    st.integers(1, 8),
    st.sampled_from([0.5, 1.0, 2.0]),
    st.sampled_from([(0, 3), (0, 30), (5, 10**6)]),
)
def test_ensemble_sweeps_equals_the_numpy_ensembling(seed, n, num_sweeps, radius, class_range):
    rng = np.random.default_rng(seed)
    boxes = _boxes(rng, n, 6.0)
    classes = rng.integers(*class_range, n)  # few, many and sparse class ids
    scores = np.round(rng.random(n), 1)  # ties, broken by the input order
    scores[: n // 10] = 0.0
    gt = rng.integers(-1, 50, n)
    sweep = rng.integers(0, num_sweeps, n)
    if n >= 2:  # two boxes of equal score at one place with opposite headings: no mean heading
        boxes[1, :6] = boxes[0, :6]
        boxes[:2, 6] = [0.5, 0.5 - np.pi]
        classes[1], scores[1], sweep[1] = classes[0], scores[0], sweep[0]
    got = ensemble_sweeps(boxes, classes, scores, radius, gt, sweep, num_sweeps)
    want = oracle.ensemble_sweeps(boxes, classes, scores, radius, gt, sweep, num_sweeps)
    assert len(got) == len(want) == num_sweeps
    for a, b in zip(got, want):
        for x, y in zip(a, b):
            assert x.dtype == y.dtype
            np.testing.assert_array_equal(x, y)


def test_ensemble_sweeps_equals_the_numpy_ensembling_on_long_runs():
    """Hundreds of boxes of one class in a sweep take the x-sorted window instead of the scan."""
    rng = np.random.default_rng(11)
    for n, spread in ((600, 10.0), (300, 2.0)):
        boxes = _boxes(rng, n, spread)
        scores = np.round(rng.random(n), 2)
        args = (boxes, np.zeros(n, dtype=np.int16), scores, 1.0, None, rng.integers(0, 2, n), 2)
        for a, b in zip(ensemble_sweeps(*args), oracle.ensemble_sweeps(*args)):
            for x, y in zip(a, b):
                np.testing.assert_array_equal(x, y)


def test_ensemble_rejects_negative_class_ids():
    boxes = np.zeros((2, 7))
    boxes[:, 3:6] = 1
    with pytest.raises(ValueError, match="class ids"):
        ensemble_sweeps(boxes, np.array([0, -1]), np.array([0.5, 0.4]), 1.0, None, np.array([0, 0]), 1)


def test_clutter_draws_are_the_numpy_draws():
    """The compiled loop's draws are the numpy loop's, call for call, sweep by sweep."""
    for seed in range(5):
        for rate in (0.0, 0.3, 3.9, 14.0):
            a, b = np.random.default_rng(seed), np.random.default_rng(seed)
            births, rows = kernels.clutter_draws(a, 40, rate, 0.2)
            want_births, want_rows = [], []
            alive, born = np.zeros(0, dtype=np.int64), 0
            for t in range(40):
                if len(alive):
                    alive = alive[b.random(len(alive)) >= 0.2]
                count = b.poisson(rate)
                if count:
                    radius, side_u, along, class_u, log_size, yaw_u, noise = oracle.draw_clutter_births(b, count)
                    side, along, yaw = (
                        oracle.side_of_ring(side_u),
                        oracle.uniform(along, -1.0, 1.0),
                        oracle.uniform(yaw_u, -np.pi, np.pi),
                    )
                    want_births.append((np.full(count, t), radius, side, along, class_u, log_size, yaw, noise))
                    alive = np.concatenate([alive, np.arange(born, born + count)])
                    born += count
                n = len(alive)
                want_rows.append((np.full(n, t), alive, b.random(n), b.normal(0.0, 0.1, (n, 2)), b.standard_normal(n)))
            assert a.random() == b.random()
            assert len(births[0]) == born
            for got, want in ((births, want_births), (rows, want_rows)):
                for x, column in zip(got, zip(*want)):
                    np.testing.assert_array_equal(x, np.concatenate(column))

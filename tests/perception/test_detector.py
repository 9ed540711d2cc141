"""The detector error model, the seed's ensembling and PerceptionConfig.

Hand-built scenes keep most tests independent of data; the calibration-style checks (presets
ordered, noise_level monotone) run the official evaluators on the real logs and the synthetic world
over a prefix of sweeps, to stay fast.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from v4c_env.perception.config import CLUTTER_CLASS_PROB, PRESETS, DetectorModel, PerceptionConfig
from v4c_env.perception.detections import Detections
from v4c_env.perception.detector import (
    CLUTTER_CLASS_CDF,
    CROWD_RADIUS_M,
    SceneGeometry,
    detect_scene,
    detection_probability,
    oracle_detections,
)
from v4c_env.perception.ensemble import close_pairs, ensemble, ensemble_sweeps
from v4c_env.scene import Scene, SceneMap
from v4c_env.taxonomy import CATEGORY_TO_ID, NUM_CLASSES

VEHICLE = CATEGORY_TO_ID["REGULAR_VEHICLE"]
PEDESTRIAN = CATEGORY_TO_ID["PEDESTRIAN"]


def make_scene(
    xy: np.ndarray,
    class_ids=None,
    points: int | np.ndarray = 200,
    num_sweeps: int = 40,
    moving: bool = False,
    scene_id: str = "test",
) -> Scene:
    """A scene of objects at fixed ego-relative positions `xy` (N, 2), ego static at the origin.

    `moving` makes every object drive at 10 m/s along x (the ego follows, so ranges stay put).
    """
    xy = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
    n = len(xy)
    t = np.arange(num_sweeps)
    shift = (t * 1.0 if moving else t * 0.0)[:, None]
    boxes = np.zeros((num_sweeps, n, 7))
    boxes[..., 0] = xy[None, :, 0] + shift
    boxes[..., 1] = xy[None, :, 1]
    boxes[..., 2] = 0.8
    boxes[..., 3:6] = (4.5, 1.9, 1.6)
    boxes[..., 6] = 0.3
    ego = np.zeros((num_sweeps, 3))
    ego[:, 0] = shift[:, 0]
    velocities = np.zeros((num_sweeps, n, 3))
    velocities[..., 0] = 10.0 if moving else 0.0
    classes = np.full(n, VEHICLE, dtype=np.int16) if class_ids is None else np.asarray(class_ids, np.int16)
    vis = np.broadcast_to(np.asarray(points, dtype=np.int32), (num_sweeps, n)).copy()
    return Scene(
        scene_id=scene_id,
        city="test",
        timestamps_ns=(np.arange(num_sweeps, dtype=np.int64) * 100_000_000) + 1_000,
        ego_translation=ego,
        ego_rotation=np.repeat(np.eye(3)[None], num_sweeps, axis=0),
        boxes=boxes,
        velocities=velocities,
        valid=np.ones((num_sweeps, n), dtype=bool),
        visibility=vis,
        track_ids=np.array([f"t{i}" for i in range(n)], dtype=object),
        class_ids=classes,
        map=SceneMap.empty(),
    )


def ring(n: int, radius: float, rng=None) -> np.ndarray:
    angle = np.linspace(0, 2 * np.pi, n, endpoint=False)
    return np.stack([radius * np.cos(angle), radius * np.sin(angle)], axis=1)


def detect(scene, seed=0, preset="valeo4cast", **overrides):
    return detect_scene(scene, PerceptionConfig.preset(preset, **overrides), np.random.default_rng(seed))


# --- ensembling -------------------------------------------------------------------------------


def test_ensemble_merges_within_radius_into_score_weighted_average():
    boxes = np.array([[0.0, 0.0, 1.0, 4.0, 2.0, 1.5, 0.1], [0.6, 0.0, 1.2, 5.0, 2.0, 1.5, 0.3]])
    out, cls, scores, gt = ensemble(boxes, np.array([VEHICLE, VEHICLE]), np.array([0.9, 0.3]), 1.0, np.array([4, 7]))
    assert out.shape == (1, 7)
    w = np.array([0.9, 0.3]) / 1.2
    np.testing.assert_allclose(out[0, :6], w @ boxes[:, :6])
    np.testing.assert_allclose(out[0, 6], np.arctan2(w @ np.sin(boxes[:, 6]), w @ np.cos(boxes[:, 6])))
    assert scores[0] == 0.9 and gt[0] == 4 and cls[0] == VEHICLE


def test_ensemble_keeps_boxes_beyond_radius_as_duplicates():
    boxes = np.zeros((2, 7))
    boxes[:, 3:6] = 1.0
    boxes[1, 0] = 1.5
    out, _, scores, _ = ensemble(boxes, np.array([VEHICLE, VEHICLE]), np.array([0.8, 0.7]), 1.0)
    assert len(out) == 2
    np.testing.assert_allclose(scores, [0.8, 0.7])
    np.testing.assert_allclose(out, boxes)


def test_ensemble_is_per_class():
    boxes = np.zeros((2, 7))
    boxes[:, 3:6] = 1.0
    out, cls, _, _ = ensemble(boxes, np.array([VEHICLE, PEDESTRIAN]), np.array([0.8, 0.7]), 1.0)
    assert len(out) == 2 and set(cls.tolist()) == {VEHICLE, PEDESTRIAN}


def test_ensemble_is_greedy_from_the_highest_score():
    # A (0.9) at 0, B (0.8) at 0.8, C (0.7) at 1.6, r = 1: A takes B; C is outside A's radius and
    # B is gone, so C stays alone (a non-greedy clustering would chain all three).
    boxes = np.zeros((3, 7))
    boxes[:, 3:6] = 1.0
    boxes[:, 0] = [0.0, 0.8, 1.6]
    out, _, scores, _ = ensemble(boxes, np.full(3, VEHICLE), np.array([0.9, 0.8, 0.7]), 1.0)
    assert len(out) == 2
    np.testing.assert_allclose(out[0, 0], (0.9 * 0.0 + 0.8 * 0.8) / 1.7)
    np.testing.assert_allclose(out[1, 0], 1.6)
    # The order of the input does not change the result.
    perm = [2, 0, 1]
    out2, _, scores2, _ = ensemble(boxes[perm], np.full(3, VEHICLE), np.array([0.9, 0.8, 0.7])[perm], 1.0)
    np.testing.assert_allclose(out2, out)
    np.testing.assert_allclose(scores2, scores)


def test_ensemble_strict_radius_and_flipped_minority():
    boxes = np.zeros((3, 7))
    boxes[:, 3:6] = 1.0
    boxes[:, 6] = [0.5, 0.5 + np.pi, 0.5]
    boxes[2, 0] = 1.0  # exactly at the radius: not merged
    out, _, _, _ = ensemble(boxes, np.full(3, VEHICLE), np.array([0.9, 0.4, 0.5]), 1.0)
    assert len(out) == 2
    # The flipped box is a minority of the weight: the merged heading stays the reference's.
    np.testing.assert_allclose(out[0, 6], 0.5, atol=1e-12)


def test_ensemble_empty_and_many_boxes():
    out, cls, scores, gt = ensemble(np.zeros((0, 7)), np.zeros(0, int), np.zeros(0), 1.0)
    assert out.shape == (0, 7) and cls.shape == scores.shape == gt.shape == (0,)
    rng = np.random.default_rng(0)
    n = 6000
    boxes = np.concatenate([rng.uniform(-150, 150, (n, 3)), np.ones((n, 3)), rng.uniform(-3, 3, (n, 1))], axis=1)
    out, _, scores, _ = ensemble(boxes, rng.integers(0, 3, n), rng.random(n), 1.0)
    assert 0 < len(out) <= n and np.all(np.diff(scores) <= 0)


def test_ensemble_rejects_bad_input():
    good = np.zeros((1, 7))
    good[:, 3:6] = 1
    with pytest.raises(ValueError, match="NaN"):
        bad = good.copy()
        bad[0, 0] = np.nan
        ensemble(bad, np.array([0]), np.array([0.5]), 1.0)
    with pytest.raises(ValueError, match="shape|same"):
        ensemble(good, np.array([0, 1]), np.array([0.5]), 1.0)
    with pytest.raises(ValueError, match="radius"):
        ensemble(good, np.array([0]), np.array([0.5]), 0.0)


# --- configuration ----------------------------------------------------------------------------


def test_presets_and_unknown_names():
    assert set(PRESETS) == {"oracle", "clean", "valeo4cast", "noisy", "severe"}
    for name in PRESETS:
        assert PerceptionConfig.preset(name).name == name
    with pytest.raises(ValueError, match="valid presets: oracle, clean, valeo4cast, noisy, severe"):
        PerceptionConfig.preset("perfect")
    with pytest.raises(ValueError, match="valid keys: .*noise_level"):
        PerceptionConfig.preset("clean", noise=0.3)
    with pytest.raises(ValueError, match="valid keys"):
        PerceptionConfig.from_dict({"preset": "valeo4cast", "bogus": 1})
    with pytest.raises(ValueError, match="valid keys"):
        PerceptionConfig().replace(miss=2.0)
    config = PerceptionConfig.from_dict({"preset": "noisy", "miss_rate": 2.0, "ghost_score_factor": [0.1, 0.2]})
    assert config.noise_level == 1.8 and config.miss_rate == 2.0 and config.ghost_score_factor == (0.1, 0.2)
    hash(config)


def test_config_is_frozen_and_validated():
    config = PerceptionConfig()
    with pytest.raises(dataclasses.FrozenInstanceError):
        config.noise_level = 2.0  # type: ignore[misc]
    for key, value in [
        ("noise_level", -1.0),
        ("miss_rate", float("nan")),
        ("localization_noise", float("inf")),
        ("false_positive_rate", -0.1),
        ("miss_correlation", 1.0),
        ("ghost_rate", 1.5),
        ("ensemble_radius_m", 0.0),
        ("clutter_lifetime_sweeps", 0.5),
        ("ghost_score_factor", (0.8, 0.2)),
        ("models", ()),
        ("oracle", 1),
    ]:
        with pytest.raises(ValueError, match=key):
            PerceptionConfig(**{key: value})
    with pytest.raises(ValueError, match="range_m"):
        DetectorModel("x", -5.0)


# --- the detector ------------------------------------------------------------------------------


def test_oracle_is_ground_truth_with_score_one():
    scene = make_scene(ring(10, 20.0), points=np.r_[np.zeros(2, int), np.full(8, 50)])
    dets = detect(scene, preset="oracle")
    assert len(dets) == scene.num_sweeps
    for t, d in enumerate(dets):
        assert d.timestamp_ns == scene.timestamps_ns[t]
        np.testing.assert_array_equal(d.gt_index, np.arange(2, 10))
        np.testing.assert_allclose(d.boxes, scene.boxes[t, 2:])
        assert (d.scores == 1).all()
    assert [len(d) for d in oracle_detections(scene)] == [8] * scene.num_sweeps


def test_determinism_per_seed():
    scene = make_scene(ring(30, 30.0), points=20)
    a, b, c = detect(scene, 3), detect(scene, 3), detect(scene, 4)
    for x, y in zip(a, b):
        np.testing.assert_array_equal(x.boxes, y.boxes)
        np.testing.assert_array_equal(x.scores, y.scores)
        np.testing.assert_array_equal(x.class_ids, y.class_ids)
    assert any(len(x) != len(z) or not np.array_equal(x.boxes, z.boxes) for x, z in zip(a, c))


@pytest.mark.parametrize("preset", ["valeo4cast", "severe"])
def test_detector_output_passes_the_detections_checks(preset):
    """detect_scene builds its Detections unchecked: the checked constructor accepts every one."""
    rng = np.random.default_rng(7)
    scene = make_scene(rng.uniform(-60, 60, (80, 2)), num_sweeps=20, moving=True, points=rng.integers(0, 30, 80))
    dets = detect(scene, 7, preset, false_positive_rate=3.0)
    assert sum(map(len, dets)) > 100
    for d in dets:
        Detections(d.timestamp_ns, d.boxes, d.class_ids, d.scores, d.gt_index)  # raises if a check fails
        assert d.boxes.dtype == d.scores.dtype == np.float64
        assert d.class_ids.dtype == np.int16 and d.gt_index.dtype == np.int32


def test_unchecked_detections_skip_the_checks_that_the_constructor_makes():
    bad = (5, np.full((1, 7), np.nan), np.zeros(1, dtype=np.int16), np.ones(1), np.zeros(1, dtype=np.int32))
    with pytest.raises(ValueError, match="NaN"):
        Detections(*bad)
    unchecked = Detections.unchecked(*bad)
    assert unchecked.timestamp_ns == 5 and len(unchecked) == 1 and unchecked.boxes is bad[1]
    with pytest.raises(dataclasses.FrozenInstanceError):
        unchecked.scores = np.zeros(1)


def _recall(scene, dets) -> np.ndarray:
    """(T, N) bool: track n found at sweep t."""
    found = np.zeros(scene.valid.shape, dtype=bool)
    for t, d in enumerate(dets):
        found[t, d.gt_index[d.gt_index >= 0]] = True
    return found


def test_misses_grow_with_range_and_fewer_points_and_persist():
    peds = np.full(60, PEDESTRIAN)
    near = make_scene(ring(60, 15.0), peds, points=2, num_sweeps=80)
    far = make_scene(ring(60, 50.0), peds, points=2, num_sweeps=80)
    dense = make_scene(ring(60, 15.0), peds, points=100, num_sweeps=80)
    sparse = make_scene(ring(60, 15.0), peds, points=1, num_sweeps=80)
    hidden = make_scene(ring(60, 15.0), peds, points=0, num_sweeps=80)
    out_of_grid = make_scene(ring(60, 110.0), peds, points=100, num_sweeps=80)
    recall = {
        name: _recall(s, detect(s))
        for name, s in [
            ("near", near),
            ("far", far),
            ("dense", dense),
            ("sparse", sparse),
            ("hidden", hidden),
            ("out", out_of_grid),
        ]
    }
    print({k: v.mean() for k, v in recall.items()})
    # At a given point count range costs a little (the points already carry most of it).
    assert recall["near"].mean() > recall["far"].mean() + 0.03
    assert recall["dense"].mean() > recall["sparse"].mean() + 0.05
    assert recall["hidden"].mean() < 0.5 * recall["sparse"].mean()
    assert recall["out"].mean() == 0.0
    # Temporal correlation: a miss is followed by a miss far more often than misses occur.
    miss = ~recall["far"]
    p_miss = miss.mean()
    p_again = (miss[1:] & miss[:-1]).sum() / miss[:-1].sum()
    assert 0.05 < p_miss < 0.95 and p_again > p_miss + 0.2


def test_detection_probability_model():
    config, model = PerceptionConfig(), PerceptionConfig().models[0]
    p = detection_probability(
        config, model, np.array([VEHICLE, CATEGORY_TO_ID["WHEELCHAIR"]]), np.array([30.0, 30.0]), np.array([20.0, 20.0])
    )
    assert p[0] > p[1]  # rare classes are missed more
    assert (
        detection_probability(
            config.replace(miss_rate=0.0), model, np.array([VEHICLE]), np.array([3.0]), np.array([40.0])
        )[0]
        == 1.0
    )
    more = detection_probability(
        config.replace(miss_rate=3.0), model, np.array([VEHICLE]), np.array([3.0]), np.array([40.0])
    )
    less = detection_probability(config, model, np.array([VEHICLE]), np.array([3.0]), np.array([40.0]))
    assert more[0] < less[0]


def _errors(scene, dets):
    """Centre error and |yaw error| of true-positive boxes (all sweeps)."""
    centre, yaw = [], []
    for t, d in enumerate(dets):
        tp = d.gt_index >= 0
        centre.append(np.linalg.norm(d.boxes[tp, :2] - scene.boxes[t, d.gt_index[tp], :2], axis=1))
        diff = (d.boxes[tp, 6] - scene.boxes[t, d.gt_index[tp], 6] + np.pi) % (2 * np.pi) - np.pi
        yaw.append(np.abs(diff))
    return np.concatenate(centre), np.concatenate(yaw)


def test_localisation_grows_with_range_yaw_flips_and_knob():
    kw = dict(false_positive_rate=0.0)  # no ghosts: every true-positive row is its object's box
    # Objects far apart, so that the ensembling never merges two of them.
    near = make_scene(ring(12, 10.0), points=30, num_sweeps=100)
    far = make_scene(ring(12, 50.0), points=30, num_sweeps=100)
    e_near, yaw_near = _errors(near, detect(near, **kw))
    e_far, _ = _errors(far, detect(far, **kw))
    assert np.median(e_far) > 1.5 * np.median(e_near)
    assert np.mean(yaw_near > 2.5) > 0.01  # heading flips by pi happen
    e_loud, _ = _errors(near, detect(near, localization_noise=3.0, **kw))
    assert np.median(e_loud) > 2 * np.median(e_near)


def test_false_positives_score_lower_and_scale_with_knob():
    scene = make_scene(ring(40, 25.0), points=30, num_sweeps=60)
    dets = detect(scene)
    tp = np.concatenate([d.scores[d.gt_index >= 0] for d in dets])
    fp_rows = [d.gt_index < 0 for d in dets]
    fp = np.concatenate([d.scores[m] for d, m in zip(dets, fp_rows)])
    assert len(fp) > 0 and np.median(fp) < np.median(tp)
    more = sum(int((d.gt_index < 0).sum()) for d in detect(scene, false_positive_rate=4.0))
    none = sum(int((d.gt_index < 0).sum()) for d in detect(scene, false_positive_rate=0.0))
    assert none == 0 and more > 2 * len(fp)
    # Scores rank like a detector's: well-seen near objects score above sparse far ones.
    far = make_scene(ring(40, 60.0), points=3, num_sweeps=60)
    far_tp = np.concatenate([d.scores[d.gt_index >= 0] for d in detect(far, false_positive_rate=0.0)])
    assert np.median(far_tp) < np.median(tp)


def test_class_confusion_stays_within_similar_classes():
    scene = make_scene(ring(60, 20.0), class_ids=np.full(60, CATEGORY_TO_ID["LARGE_VEHICLE"]), points=30)
    dets = detect(scene, false_positive_rate=0.0, noise_level=2.0)
    labels = np.concatenate([d.class_ids for d in dets])
    other = set(labels.tolist()) - {CATEGORY_TO_ID["LARGE_VEHICLE"]}
    assert other, "a rare class is sometimes labelled as a similar one"
    allowed = {CATEGORY_TO_ID[c] for c in ("REGULAR_VEHICLE", "BOX_TRUCK", "TRUCK", "TRUCK_CAB")}
    assert other <= allowed


def test_ensemble_leaves_duplicates_in_detector_output():
    scene = make_scene(ring(40, 45.0), points=10, num_sweeps=40)
    dets = detect(scene)
    dup = sum(int((d.gt_index >= 0).sum() - len(np.unique(d.gt_index[d.gt_index >= 0]))) for d in dets)
    assert dup > 0


def test_noise_level_zero_finds_every_visible_object_in_the_grid():
    scene = make_scene(ring(20, 30.0), points=5)
    found = _recall(scene, detect(scene, noise_level=0.0))
    assert found.all()


# --- bad input ----------------------------------------------------------------------------------


def _corrupt(scene: Scene, field: str, index, value) -> None:
    """Change `field` after validation (the numpy arrays of a frozen Scene stay writable)."""
    getattr(scene, field)[index] = value


@pytest.mark.parametrize(
    "field, index, value, message",
    [
        ("boxes", (3, 1, 0), np.nan, r"Scene\.boxes at sweep 3, track 1 .*NaN"),
        ("boxes", (5, 0, 2), np.inf, r"Scene\.boxes at sweep 5, track 0 .*NaN or infinity"),
        ("boxes", (7, 2, 4), -1.0, r"Scene\.boxes at sweep 7, track 2 .*non-positive size"),
        ("class_ids", (1,), 99, r"Scene\.class_ids\[1\] = 99 .*first at sweep 0"),
        ("ego_translation", (4, 0), np.nan, r"Scene\.ego_translation at sweep 4"),
    ],
)
def test_bad_scene_values_name_field_and_sweep(field, index, value, message):
    scene = make_scene(ring(4, 20.0), num_sweeps=10)
    _corrupt(scene, field, index, value)
    for preset in ("valeo4cast", "oracle"):
        with pytest.raises(ValueError, match=message):
            detect(scene, preset=preset)


def test_empty_sweeps_and_scene_without_objects():
    scene = make_scene(ring(5, 20.0), num_sweeps=12)
    scene.valid[4:7] = False  # sweeps 4..6 are empty
    dets = detect(scene)
    assert all(((d.gt_index >= 0).sum() == 0) for d in dets[4:7])
    empty = make_scene(np.zeros((0, 2)), num_sweeps=5)
    dets = detect(empty)
    assert len(dets) == 5 and all((d.gt_index < 0).all() for d in dets)
    assert all(len(d) == 0 for d in detect(empty, preset="oracle"))


def test_thousands_of_boxes_in_a_sweep():
    rng = np.random.default_rng(1)
    scene = make_scene(rng.uniform(-60, 60, (3000, 2)), num_sweeps=3, points=20)
    dets = detect(scene)
    assert len(dets) == 3 and all(len(d) > 1000 for d in dets)
    assert all(np.isfinite(d.boxes).all() and (d.boxes[:, 3:6] > 0).all() for d in dets)


def test_rejects_non_scene_and_bad_arguments():
    scene = make_scene(ring(3, 10.0))
    with pytest.raises(ValueError, match="Scene"):
        detect_scene("scene", PerceptionConfig(), np.random.default_rng(0))  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="PerceptionConfig"):
        detect_scene(scene, {"noise_level": 1}, np.random.default_rng(0))  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="Generator"):
        detect_scene(scene, PerceptionConfig(), 0)  # type: ignore[arg-type]
    assert NUM_CLASSES == 26


# --- calibration-style checks with the official evaluators ----------------------------------------


def _prefix(scene: Scene, num_sweeps: int) -> Scene:
    """The first `num_sweeps` sweeps of a scene."""
    s = slice(0, min(num_sweeps, scene.num_sweeps))
    return dataclasses.replace(
        scene,
        timestamps_ns=scene.timestamps_ns[s],
        ego_translation=scene.ego_translation[s],
        ego_rotation=scene.ego_rotation[s],
        boxes=scene.boxes[s],
        velocities=scene.velocities[s],
        valid=scene.valid[s],
        visibility=scene.visibility[s],
    )


def _ordered(scenes):
    pytest.importorskip("trackeval")
    from v4c_env.perception.report import evaluate_config

    results = {name: evaluate_config(scenes, PerceptionConfig.preset(name)) for name in PRESETS}
    order = list(PRESETS)
    for metric in ("CDS", "HOTA"):
        values = [results[name][metric] for name in order]
        assert all(a > b for a, b in zip(values, values[1:])), (metric, results)
    assert results["oracle"]["CDS"] == 1.0 and results["oracle"]["HOTA"] > 0.9
    return results


def test_presets_ordered_on_av2(av2_scenes):
    _ordered([_prefix(s, 60) for s in av2_scenes])


def test_presets_ordered_on_synthetic():
    synthetic = pytest.importorskip("v4c_env.worlds.synthetic")
    _ordered([_prefix(s, 60) for s in synthetic.generate_split("val", 2)])


def test_noise_level_moves_hota_monotonically(av2_scenes):
    pytest.importorskip("trackeval")
    from v4c_env.perception.report import evaluate_config

    scenes = [_prefix(s, 60) for s in av2_scenes]
    hota = [evaluate_config(scenes, PerceptionConfig(noise_level=k))["HOTA"] for k in (0.25, 1.0, 2.5)]
    assert hota[0] > hota[1] > hota[2]


def test_hidden_objects_are_never_certain():
    config, model = PerceptionConfig(noise_level=0.0), PerceptionConfig().models[0]
    p = detection_probability(
        config, model, np.array([VEHICLE, VEHICLE]), np.array([0.0, 50.0]), np.array([10.0, 10.0])
    )
    assert p[1] == 1.0 and p[0] == pytest.approx(config.hidden_detection_prob)


def _reference_ensemble(boxes, class_ids, scores, radius_m):
    """The seed's greedy merge written as the plain loop it describes (the oracle of the fast one)."""
    out = []
    for cls in np.unique(class_ids):
        idx = np.flatnonzero(class_ids == cls)
        idx = idx[np.argsort(-scores[idx], kind="stable")]
        taken = np.zeros(len(idx), dtype=bool)
        for ref in range(len(idx)):
            if taken[ref]:
                continue
            d = np.linalg.norm(boxes[idx, :2] - boxes[idx[ref], :2], axis=1)
            members = np.flatnonzero(~taken & ((d < radius_m) | (np.arange(len(idx)) == ref)))
            taken[members] = True
            rows = idx[members]
            w = np.maximum(scores[rows], 1e-9)
            w = w / w.sum()
            merged = np.empty(7)
            merged[:6] = w @ boxes[rows, :6]
            merged[6] = np.arctan2(w @ np.sin(boxes[rows, 6]), w @ np.cos(boxes[rows, 6]))
            out.append((scores[idx[ref]], cls, merged))
    out.sort(key=lambda x: -x[0])  # stable: ties keep class, then rank order
    return (
        np.array([m for _, _, m in out]).reshape(-1, 7),
        np.array([c for _, c, _ in out]),
        np.array([s for s, _, _ in out]),
    )


@settings(max_examples=60, deadline=None)
@given(st.integers(0, 2**31 - 1), st.integers(0, 120), st.sampled_from([0.5, 1.0, 2.0]))
def test_ensemble_equals_the_plain_greedy_loop(seed, n, radius):
    rng = np.random.default_rng(seed)
    centres = rng.uniform(-6, 6, (n, 2))
    # Clusters of near-duplicates, as three models give, plus ties in score.
    centres[n // 2 :] = centres[: n - n // 2] + rng.normal(0, 0.4, (n - n // 2, 2))
    boxes = np.column_stack([centres, rng.normal(0, 1, n), rng.uniform(0.5, 5, (n, 3)), rng.uniform(-np.pi, np.pi, n)])
    classes = rng.integers(0, 3, n)
    scores = np.round(rng.random(n), 1)
    got, got_cls, got_scores, _ = ensemble(boxes, classes, scores, radius)
    want, want_cls, want_scores = _reference_ensemble(boxes, classes, scores, radius)
    np.testing.assert_array_equal(got_cls, want_cls)
    np.testing.assert_array_equal(got_scores, want_scores)
    np.testing.assert_allclose(got, want, atol=1e-9)


@settings(max_examples=30, deadline=None)
@given(st.integers(0, 2**31 - 1), st.integers(0, 300), st.integers(1, 6))
def test_ensemble_sweeps_equals_one_call_per_sweep(seed, n, num_sweeps):
    """The scene-wide ensembling gives, bit for bit, what one `ensemble` call per sweep gives."""
    rng = np.random.default_rng(seed)
    centres = rng.uniform(-5, 5, (n, 2))
    centres[n // 2 :] = centres[: n - n // 2] + rng.normal(0, 0.4, (n - n // 2, 2))
    boxes = np.column_stack([centres, rng.normal(0, 1, n), rng.uniform(0.5, 5, (n, 3)), rng.uniform(-np.pi, np.pi, n)])
    classes = rng.integers(0, 3, n).astype(np.int16)
    scores = np.round(rng.random(n), 1)  # ties, broken by the input order within a sweep
    gt = rng.integers(-1, 50, n)
    sweep = rng.integers(0, num_sweeps, n)
    got = ensemble_sweeps(boxes, classes, scores, 1.0, gt, sweep, num_sweeps)
    assert len(got) == num_sweeps
    for t, merged in enumerate(got):
        rows = np.flatnonzero(sweep == t)
        want = ensemble(boxes[rows], classes[rows], scores[rows], 1.0, gt[rows])
        for a, b in zip(merged, want):
            assert a.dtype == b.dtype
            np.testing.assert_array_equal(a, b)


def test_ensemble_sweeps_rejects_bad_sweeps():
    good = np.zeros((2, 7))
    good[:, 3:6] = 1
    args = (good, np.array([0, 0]), np.array([0.5, 0.4]), 1.0, None)
    with pytest.raises(ValueError, match="sweep"):
        ensemble_sweeps(*args, np.array([0, 3]), 3)
    with pytest.raises(ValueError, match="sweep"):
        ensemble_sweeps(*args, np.array([0]), 3)


def test_crowd_neighbours_count_same_sweep_objects_within_radius():
    rng = np.random.default_rng(2)
    scene = make_scene(rng.uniform(-4, 4, (40, 2)), num_sweeps=6, moving=True)
    scene.valid[2, ::3] = False
    scene.valid[4] = False
    scene.valid[5, 1:] = False  # a sweep with a single object
    got = SceneGeometry(scene).neighbours
    want = np.zeros(scene.valid.shape)
    for t in range(scene.num_sweeps):
        idx = np.flatnonzero(scene.valid[t])
        xy = scene.boxes[t, idx, :2]
        d = np.linalg.norm(xy[:, None] - xy[None], axis=-1)
        want[t, idx] = (d <= CROWD_RADIUS_M).sum(axis=1) - 1
    np.testing.assert_array_equal(got, want)
    assert want.max() > 0


def test_clutter_class_draw_is_generator_choice():
    """The clutter classes come from one uniform each through `CLUTTER_CLASS_CDF`: the numbers
    Generator.choice(p=CLUTTER_CLASS_PROB) gives for the same draws."""
    for seed in range(20):
        a, b = np.random.default_rng(seed), np.random.default_rng(seed)
        for count in (1, 3, 40):
            want = a.choice(NUM_CLASSES, size=count, p=CLUTTER_CLASS_PROB)
            got = np.searchsorted(CLUTTER_CLASS_CDF, b.random(count), side="right")
            np.testing.assert_array_equal(got, want)
        assert a.random() == b.random()  # the same numbers were used


@settings(max_examples=40, deadline=None)
@given(st.integers(0, 2**31 - 1), st.integers(0, 200), st.integers(1, 30), st.sampled_from([0.0, 5000.0]))
def test_close_pairs_are_the_same_group_pairs_within_the_radius(seed, n, num_groups, origin):
    rng = np.random.default_rng(seed)
    # City-frame coordinates (far from the origin), clusters, and a pair exactly at the radius.
    xy = origin + rng.uniform(-8, 8, (n, 2))
    xy[n // 2 :] = xy[: n - n // 2] + rng.normal(0, 0.7, (n - n // 2, 2))
    group = rng.integers(0, num_groups, n)
    if n >= 2:
        xy[1] = xy[0] + [1.0, 0.0]
        group[1] = group[0]
    i, j, d = close_pairs(xy, group, 1.0)
    dist = np.linalg.norm(xy[:, None] - xy[None], axis=-1)
    want = {(a, b) for a, b in zip(*np.nonzero((dist <= 1.0) & (group[:, None] == group[None]))) if a < b}
    assert set(zip(i.tolist(), j.tolist())) == want and len(i) == len(want)
    np.testing.assert_array_equal(d, dist[i, j])

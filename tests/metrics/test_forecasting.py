"""The AV2 end-to-end forecasting metric: exact against the official evaluator, hand cases, compat, bad input."""

from __future__ import annotations

import copy
import math
import pickle
import random
import re
import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).parent))
from hand_cases import STEPS, agent, cell, check_against_official, good_case, gt_frames, path, ts  # noqa: E402
from oracle_cases import max_cell_difference, official, random_case  # noqa: E402

from v4c_env.metrics import forecasting as F  # noqa: E402
from v4c_env.metrics import forecasting_core as core  # noqa: E402  the internals under test
from v4c_env.metrics.forecasting import evaluate  # noqa: E402
from v4c_env.taxonomy import CATEGORIES, PROFILES  # noqa: E402

hypothesis = pytest.importorskip("hypothesis")
from hypothesis import HealthCheck, assume, given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402


def _av2():
    return pytest.importorskip("av2.evaluation.forecasting.eval", reason="the av2 extra is not installed")


# ------------------------------------------------------------------------------------------------
# Numerical ground rules
# ------------------------------------------------------------------------------------------------


def test_vecdot_is_the_official_norm():
    """The exactness rests on np.vecdot computing what np.linalg.norm does for a 2-vector."""
    rng = np.random.default_rng(0)
    for dtype in (np.float64, np.float32):
        v = (rng.normal(size=(20000, 2)) * rng.choice([1e-3, 1, 30, 1e4], size=(20000, 1))).astype(dtype)
        ours = F.norm2(v)
        ref = np.array([np.linalg.norm(x) for x in v])
        assert np.array_equal(ours, ref)


# ------------------------------------------------------------------------------------------------
# Exact against the official evaluator
# ------------------------------------------------------------------------------------------------


@settings(max_examples=120, deadline=None, suppress_health_check=[HealthCheck.filter_too_much, HealthCheck.too_slow])
@given(
    rng=st.randoms(use_true_random=False),
    top_k=st.sampled_from([1, 5]),
    f32=st.booleans(),
    dense=st.booleans(),
)
def test_random_inputs_match_official(rng: random.Random, top_k: int, f32: bool, dense: bool):
    _av2()
    dtype = np.float32 if f32 else np.float64
    preds, gt = random_case(rng, top_k=top_k, dtype=dtype, dense=dense)
    try:
        ref = official(preds, gt, top_k, 50)
    except (IndexError, KeyError):
        # The official code crashes on a frame whose agents are all out of range; no figure to compare.
        assume(False)
    before = copy.deepcopy(preds)
    ours = evaluate(preds, gt, top_k=top_k, max_range_m=50)
    assert max_cell_difference(ours.cells, ref) <= 1e-9
    # Our evaluator leaves its inputs alone (the official one writes into them).
    assert pickle.dumps(before) == pickle.dumps(preds)
    # The fixed mode takes the same input without complaint.
    evaluate(preds, gt, top_k=top_k, compat="fixed")


@settings(max_examples=100, deadline=None)
@given(
    num_p=st.integers(0, 60),
    num_g=st.integers(0, 60),
    spread=st.sampled_from([3.0, 10.0, 1e4]),
    seed=st.integers(0, 2**31),
)
def test_dense_and_hashed_candidate_pairs_agree(num_p, num_g, spread, seed):
    rng = np.random.default_rng(seed)
    p_key, g_key = rng.integers(0, 4, num_p), rng.integers(0, 4, num_g)
    ref = np.array([2.5e3, -1.2e3])
    p_xy = ref + rng.uniform(-spread, spread, (num_p, 2))
    g_xy = ref + rng.uniform(-spread, spread, (num_g, 2))
    g_xy[: min(num_p, num_g) // 2] = p_xy[: min(num_p, num_g) // 2] + rng.choice([0.0, 4.0, -4.0], 2)  # at the bound
    refs_p, refs_g = np.tile(ref, (num_p, 1)), np.tile(ref, (num_g, 1))
    dense = core._dense_pairs(p_key, p_xy, g_key, g_xy, 4.0)
    hashed = core._hashed_pairs(p_key, p_xy, g_key, g_xy, refs_p, refs_g, 4.0)
    as_set = lambda e: sorted(zip(e[0].tolist(), e[1].tolist(), e[2].tolist()))  # noqa: E731
    assert as_set(dense) == as_set(hashed)


def _perturbed(preds, seed: int, k: int = 5):
    """Noisy multi-mode forecasts, misses and false positives, with tied and distinct scores."""
    rng = np.random.default_rng(seed)
    out = {}
    for log, frames in preds.items():
        out[log] = {}
        for t, agents in frames.items():
            new = []
            for a in agents:
                if rng.random() < 0.15:
                    continue
                base = a["prediction_m"][0]
                modes = (
                    base[None]
                    + rng.normal(0, rng.choice([0.1, 0.5, 2.0]), size=(k, 6, 2)) * np.linspace(0.2, 1, 6)[None, :, None]
                )
                modes[0] = base
                new.append(
                    {
                        "prediction_m": modes,
                        "score": rng.random(k),
                        "detection_score": float(rng.choice([1.0, 0.5, rng.random()])),
                        "current_translation_m": a["current_translation_m"] + rng.normal(0, 0.3, 2),
                        "name": a["name"],
                    }
                )
            for _ in range(rng.poisson(2)):
                cur = new[0]["current_translation_m"] + rng.uniform(-20, 20, 2) if new else np.zeros(2)
                fp = copy.deepcopy(new[0]) if new else None
                if fp is not None:
                    fp["current_translation_m"] = cur
                    fp["prediction_m"] = cur + STEPS[None] * rng.normal(0, 2, (k, 1, 2))
                    new.append(fp)
            out[log][t] = new
    return out


@pytest.fixture(scope="module")
def real(av2_scenes):
    from v4c_env.metrics.ground_truth import (
        constant_velocity_predictions,
        official_ground_truth,
        oracle_predictions,
    )

    return {
        "gt": official_ground_truth(av2_scenes),
        "oracle": oracle_predictions(av2_scenes),
        "cv": constant_velocity_predictions(av2_scenes),
    }


@pytest.mark.parametrize("kind", ["oracle", "cv", "perturbed", "perturbed-k6"])
@pytest.mark.parametrize("top_k", [5, 1])
def test_real_logs_match_official(real, kind, top_k):
    _av2()
    if kind.startswith("perturbed"):
        preds = _perturbed(real["cv"], seed=top_k, k=6 if kind.endswith("k6") else 5)
    else:
        preds = real[kind]
    ref = official(preds, real["gt"], top_k, 50)
    assert max_cell_difference(evaluate(preds, real["gt"], top_k=top_k).cells, ref) <= 1e-9


def _readme_log_order(av2_mini_dir: Path) -> list[str]:
    """Log ids in the order the README of av2_mini lists them (the order of the reference runs)."""
    text = (av2_mini_dir / "README.md").read_text()
    return re.findall(r"^- ([0-9a-f-]{36}) ", text, flags=re.M)


@pytest.mark.parametrize("kind", ["oracle", "cv"])
def test_reference_figures(av2_mini_dir, av2_scenes, reference_stats, kind):
    """shared/reference/av2_mini_stats.json, reproduced by the official evaluator and by ours.

    With detection scores all 1, ties decide the order of true and false positives, and the official
    order follows the logs' order in the ground-truth dict: the reference runs list the logs as the
    README does.
    """
    from v4c_env.metrics.ground_truth import (
        constant_velocity_predictions,
        official_ground_truth,
        oracle_predictions,
    )

    order = _readme_log_order(av2_mini_dir)
    scenes = sorted(av2_scenes, key=lambda s: order.index(s.scene_id))
    gt = official_ground_truth(scenes)
    preds = (oracle_predictions if kind == "oracle" else constant_velocity_predictions)(scenes)
    expected = reference_stats[f"av2_eval_{kind}"]
    ours = evaluate(preds, gt, top_k=5, max_range_m=50).summary
    for key in ("mean_mAP_F", "mean_ADE", "mean_FDE"):
        assert abs(ours[key] - expected[key]) <= 5e-5, (key, ours[key], expected[key])
    assert ours["num_cells"] == expected["cells"]
    try:
        _av2()
    except pytest.skip.Exception:
        return
    ref = official(preds, gt, 5, 50)
    values = [m["mAP_F"] for classes in ref.values() for m in classes.values()]
    assert abs(np.nanmean(values) - expected["mean_mAP_F"]) <= 5e-5
    assert abs(np.nanmean(values) - ours["mean_mAP_F"]) <= 1e-12


def test_arrays_entry_point_matches_dicts(real, av2_scenes):
    """GroundTruthAgents.from_forecast_frames + PredictionArrays give the dict path's figures."""
    from v4c_env.scene import forecast_frames

    preds = _perturbed(real["cv"], seed=3)
    by_dict = evaluate(preds, real["gt"], top_k=5)
    gts, frame_offset, arrays = [], 0, []
    for scene in av2_scenes:
        ff = forecast_frames(scene)
        g = F.GroundTruthAgents.from_forecast_frames(ff, scene.class_ids)
        gts.append(g)
        for f, sweep in enumerate(ff.sweeps):
            for a in preds[scene.scene_id][int(scene.timestamps_ns[sweep])]:
                arrays.append((frame_offset + f, a))
        frame_offset += g.num_frames
    gt = F.GroundTruthAgents(
        frame=np.concatenate([g.frame + sum(x.num_frames for x in gts[:i]) for i, g in enumerate(gts)]),
        class_id=np.concatenate([g.class_id for g in gts]),
        xy=np.concatenate([g.xy for g in gts]),
        ego_xy=np.concatenate([g.ego_xy for g in gts]),
        future_xy=np.concatenate([g.future_xy for g in gts]),
        num_future=np.concatenate([g.num_future for g in gts]),
        frame_ego_xy=np.concatenate([g.frame_ego_xy for g in gts]),
        frame_evaluated=np.concatenate([g.frame_evaluated for g in gts]),
    )
    p = F.PredictionArrays(
        frame=np.array([f for f, _ in arrays]),
        trajectories=np.stack([a["prediction_m"] for _, a in arrays]),
        mode_scores=np.stack([a["score"] for _, a in arrays]),
        detection_scores=np.array([a["detection_score"] for _, a in arrays]),
        class_id=np.array([CATEGORIES.index(a["name"]) for _, a in arrays]),
        xy=np.stack([a["current_translation_m"] for _, a in arrays]),
    )
    by_arrays = F.evaluate_arrays(p, gt, top_k=5)
    assert max_cell_difference(by_arrays.cells, by_dict.cells) == 0.0

    # One frame at a time, as the environment calls it: the frame's own figures.
    scene = av2_scenes[0]
    ff = forecast_frames(scene)
    f = 4
    one = F.GroundTruthAgents.from_forecast_frames(ff, scene.class_ids, frames=[f])
    sel = [i for i, (fr, _) in enumerate(arrays) if fr == f]
    p1 = F.PredictionArrays(
        frame=np.zeros(len(sel), dtype=np.int64),
        trajectories=p.trajectories[sel],
        mode_scores=p.mode_scores[sel],
        detection_scores=p.detection_scores[sel],
        class_id=p.class_id[sel],
        xy=p.xy[sel],
    )
    res = F.evaluate_arrays(p1, one, top_k=5)
    assert res.num_gt.sum() == int(ff.agents()[f].sum())
    # The same as the whole scene's agents with only frame f's kept.
    whole = F.GroundTruthAgents.from_forecast_frames(ff, scene.class_ids)
    keep = whole.frame == f
    masked = F.GroundTruthAgents(
        frame=np.zeros(int(keep.sum()), dtype=np.int64),
        class_id=whole.class_id[keep],
        xy=whole.xy[keep],
        ego_xy=whole.ego_xy[keep],
        future_xy=whole.future_xy[keep],
        num_future=whole.num_future[keep],
        frame_ego_xy=whole.frame_ego_xy[[f]],
        frame_evaluated=whole.frame_evaluated[[f]],
    )
    assert max_cell_difference(F.evaluate_arrays(p1, masked).cells, res.cells) == 0.0


# ------------------------------------------------------------------------------------------------
# Hand-computed cases (DESIGN.md section 3)
# ------------------------------------------------------------------------------------------------


def test_perfect_forecasts_stay_below_one():
    """A shortened future is linear for the ground truth but static for the full-length forecast.

    B moves 1 m per frame for two frames then disappears. At frame 0 its 2-step future is linear
    (|2 - 0| = 2 >= 1 + (2/6) 2.36), but the perfect forecast, padded at its last point, ends 2 m away
    after 3 s, within the prediction tolerance 1 + (5/6) 2.36 = 2.97: static. Unmatched in the static
    cohort (A is 20 m away), it is a false positive there, served first (detection score 0.95).
    Static: FP, TP, TP over 2 ground truths -> precision (0, 1/2, 2/3) at recall (0, 1/2, 1):
    AP = (sum_{i<=50} i/100 + sum_{i>50} (1/2 + (i/100 - 1/2)/3)) / 101 = 42/101 at every threshold.
    Linear: one TP -> AP 1. mAP_F = (0.416 + 1) / 2 = 0.708 < 1.
    """
    tracks = {
        "A": ("REGULAR_VEHICLE", {0: (20.0, 0.0), 1: (20.0, 0.0)}),
        "B": ("REGULAR_VEHICLE", {0: (0.0, 0.0), 1: (1.0, 0.0), 2: (2.0, 0.0)}),
    }
    gt = gt_frames(tracks, 3)
    preds = {
        "log": {
            ts(0): [
                agent((20, 0), [path([(20, 0)])] * 5, det=0.9),
                agent((0, 0), [path([(1, 0), (2, 0)])] * 5, det=0.95),
            ],
            ts(1): [agent((1, 0), [path([(2, 0)])] * 5, det=0.8)],
            ts(2): [],
        }
    }
    r = evaluate(preds, gt)
    assert np.allclose(r.ap[PROFILES.index("static"), CATEGORIES.index("REGULAR_VEHICLE")], 42 / 101)
    assert cell(r, "static")["mAP_F"] == round(42 / 101, 3)
    assert cell(r, "linear")["mAP_F"] == 1.0
    assert math.isnan(cell(r, "non-linear")["mAP_F"])
    assert cell(r, "static")["ADE"] == 0.0 and cell(r, "linear")["FDE"] == 0.0
    assert r.summary["mean_mAP_F"] == pytest.approx((0.416 + 1.0) / 2)
    assert r.summary["mean_mAP_F"] < 1.0
    check_against_official(preds, gt)


def _fp_case(top_mode_static: bool):
    """A static A and a linear C, both forecast perfectly, and a false positive D far from both.

    D's modes: a static one and a moving one; the top-scored one decides D's cohort.
    """
    tracks = {
        "A": ("REGULAR_VEHICLE", {f: (20.0, 0.0) for f in range(7)}),
        "C": ("REGULAR_VEHICLE", {f: (-20.0, 3.0 * f) for f in range(7)}),
    }
    gt = gt_frames(tracks, 7)
    c_path = np.array([(-20.0, 3.0 * (i + 1)) for i in range(6)])
    still = path([(0, -30)])
    moving = np.array([(0.0, -30 + 3.0 * (i + 1)) for i in range(6)])
    scores = [0.9, 0.1] if top_mode_static else [0.1, 0.9]
    preds = {"log": {ts(f): [] for f in range(7)}}
    preds["log"][ts(0)] = [
        agent((0, -30), [still, moving], scores=scores, det=0.99),
        agent((20, 0), [path([(20, 0)])] * 2, det=0.5),
        agent((-20, 0), [c_path] * 2, det=0.5),
    ]
    return preds, gt


def test_false_positive_lands_in_the_cohort_of_its_top_mode():
    """D, served first, costs precision only in the cohort of its top-scored mode: P = (0, 1/2)."""
    fp_ap = np.mean(np.interp(np.linspace(0, 1, 101), [0.0, 1.0], [0.0, 0.5], right=0))  # = 0.25
    for top_static in (True, False):
        preds, gt = _fp_case(top_static)
        r = evaluate(preds, gt, top_k=1)
        hurt, spared = ("static", "linear") if top_static else ("linear", "static")
        # Frames 1..5 have ground truth but no forecast: recall stops at 1/6.
        assert (
            r.ap[PROFILES.index(spared), CATEGORIES.index("REGULAR_VEHICLE"), 0]
            > r.ap[PROFILES.index(hurt), CATEGORIES.index("REGULAR_VEHICLE"), 0]
        )
        check_against_official(preds, gt, top_k=1)
    # One frame only, so that the hand figure is exact: GT A, one TP, one FP before it.
    tracks = {"A": ("REGULAR_VEHICLE", {0: (20.0, 0.0), 1: (20.0, 0.0)})}
    gt = gt_frames(tracks, 2)
    still = path([(0, -30)])
    moving = np.array([(0.0, -30 + 3.0 * (i + 1)) for i in range(6)])
    for scores, expected in (([0.9, 0.1], fp_ap), ([0.1, 0.9], 1.0)):
        preds = {
            "log": {
                ts(0): [
                    agent((0, -30), [still, moving], scores=scores, det=0.99),
                    agent((20, 0), [path([(20, 0)])] * 2, det=0.5),
                ],
                ts(1): [],
            }
        }
        r = evaluate(preds, gt, top_k=1)
        assert cell(r, "static")["mAP_F"] == round(expected, 3)
        check_against_official(preds, gt, top_k=1)


def test_no_true_positive_gives_ap_zero_and_ade_fde_50():
    """Matched at every threshold at frame 0, but the forecast ends 12 m off (> 4 + 2.36 m): AP 0, and
    ADE = FDE = 50 rather than the match's 7 and 12. (Frames 1..5 have ground truth and no forecast.)"""
    tracks = {"A": ("REGULAR_VEHICLE", {f: (10.0, 0.0) for f in range(7)})}
    gt = gt_frames(tracks, 7)
    wrong = np.array([(10.0 + 2.0 * (i + 1), 0.0) for i in range(6)])
    preds = {"log": {ts(0): [agent((10, 0), [wrong] * 5)]}}
    r = evaluate(preds, gt)
    assert cell(r, "static") == {"mAP_F": 0.0, "ADE": 50.0, "FDE": 50.0}
    assert math.isnan(cell(r, "linear")["mAP_F"]) and math.isnan(cell(r, "linear")["ADE"])
    assert r.summary["num_cells"] == 1
    check_against_official(preds, gt)


def test_range_is_strict_and_two_dimensional():
    """An object exactly 50 m away does not count; one at 49.9 m does, whatever its height."""
    tracks = {
        "far": ("PEDESTRIAN", {f: (30.0, 40.0) for f in range(3)}),
        "near": ("BOLLARD", {f: (49.9, 0.0) for f in range(3)}),
    }
    gt = gt_frames(tracks, 3)
    for frame in gt["log"]:
        frame["translation_m"][:, 2] = 100.0
    preds = {"log": {ts(0): [agent((30, 40), [path([(30, 40)])] * 5, name="PEDESTRIAN")]}}
    r = evaluate(preds, gt)
    assert math.isnan(cell(r, "static", "PEDESTRIAN")["mAP_F"])
    assert cell(r, "static", "BOLLARD")["mAP_F"] == 0.0
    check_against_official(preds, gt)


# ------------------------------------------------------------------------------------------------
# compat="fixed"
# ------------------------------------------------------------------------------------------------


def test_fixed_profile_tolerance_does_not_depend_on_k():
    """A false positive that moves 1.5 m in 3 s: static with K = 6 (tolerance 3.36), linear with
    K = 1 (tolerance 1.39) in av2; static for any K in fixed."""
    tracks = {
        "A": ("REGULAR_VEHICLE", {0: (20.0, 0.0), 1: (20.0, 0.0)}),
        "C": ("REGULAR_VEHICLE", {0: (-20.0, 0.0), 1: (-20.0, 3.0)}),
    }
    gt = gt_frames(tracks, 2)
    slow = np.array([(0.0, -30 + 0.25 * (i + 1)) for i in range(6)])
    results = {}
    for compat in ("av2", "fixed"):
        for k in (1, 6):
            preds = {
                "log": {
                    ts(0): [
                        agent((0, -30), [slow] * k, det=0.99),
                        agent((20, 0), [path([(20, 0)])] * k, det=0.5),
                        agent((-20, 0), [np.array([(-20.0, 3.0 * (i + 1)) for i in range(6)])] * k, det=0.5),
                    ]
                }
            }
            results[compat, k] = evaluate(preds, gt, top_k=1, compat=compat)
    assert cell(results["av2", 6], "static")["mAP_F"] < 1.0  # the FP counts as static
    assert cell(results["av2", 1], "static")["mAP_F"] == 1.0  # ... or not, depending on K
    assert cell(results["fixed", 1], "static")["mAP_F"] == cell(results["fixed", 6], "static")["mAP_F"] < 1.0


def test_fixed_accepts_any_k_and_av2_refuses_what_the_official_code_cannot_take():
    tracks = {"A": ("REGULAR_VEHICLE", {f: (10.0, 0.0) for f in range(3)})}
    gt = gt_frames(tracks, 3)
    for k, top_k in ((7, 1), (9, 5), (3, 5)):
        preds = {"log": {ts(0): [agent((10, 0), [path([(10, 0)])] * k)]}}
        with pytest.raises(ValueError, match=r"log log timestamp \d+ agent 0"):
            evaluate(preds, gt, top_k=top_k)
        r = evaluate(preds, gt, top_k=top_k, compat="fixed")
        assert r.ap[0, CATEGORIES.index("REGULAR_VEHICLE"), 0] > 0
    with pytest.raises(ValueError, match="top_k"):
        evaluate({}, gt, top_k=3)
    assert np.isfinite(evaluate({}, gt, top_k=3, compat="fixed").map_f).sum() == 1


def test_fixed_top_k_takes_the_best_scored_modes():
    """The right mode is the 6th, top-scored: av2 top_k=5 never looks at it; fixed does."""
    tracks = {"A": ("REGULAR_VEHICLE", {f: (10.0, 0.0) for f in range(7)})}
    gt = gt_frames(tracks, 7)
    wrong = path([(18.0, 0.0)])  # 8 m off at every step, beyond 4 + 2.36 m
    right = path([(10, 0)])
    preds = {"log": {ts(f): [agent((10, 0), [wrong] * 5 + [right], scores=[0.1] * 5 + [0.5])] for f in range(7)}}
    assert cell(evaluate(preds, gt, top_k=5), "static")["mAP_F"] == 0.0
    assert cell(evaluate(preds, gt, top_k=5, compat="fixed"), "static")["mAP_F"] == 1.0
    check_against_official(preds, gt)


def test_ties_in_detection_score():
    """Two forecasts with equal detection scores at one object: av2 serves the one listed last."""
    tracks = {"A": ("REGULAR_VEHICLE", {0: (10.0, 0.0), 1: (10.0, 0.0)})}
    gt = gt_frames(tracks, 2)
    good = agent((10, 0), [path([(10, 0)])] * 5, det=0.7)
    bad = agent((10.2, 0), [np.array([(10.0 + 3.0 * (i + 1), 0.0) for i in range(6)])] * 5, det=0.7)
    for order, av2_good_first in (([good, bad], False), ([bad, good], True)):
        preds = {"log": {ts(0): order}}
        r = evaluate(preds, gt)
        assert (cell(r, "static")["mAP_F"] == 1.0) == av2_good_first
        check_against_official(preds, gt)
        fixed = evaluate(preds, gt, compat="fixed")
        # fixed serves the one listed first, and the 0.2 m offset never decides (it is within 0.5 m).
        assert (cell(fixed, "static")["mAP_F"] == 1.0) == (order[0] is good)


def test_fixed_does_not_round():
    rng = random.Random(5)
    preds, gt = random_case(rng, top_k=5)
    av2 = evaluate(preds, gt)
    fixed = evaluate(preds, gt, compat="fixed")
    finite = np.isfinite(av2.map_f)
    assert np.allclose(np.round(av2.map_f[finite] * 1000), av2.map_f[finite] * 1000)
    assert np.allclose(fixed.ap.mean(axis=-1)[finite], fixed.map_f[finite])


# ------------------------------------------------------------------------------------------------
# Command line
# ------------------------------------------------------------------------------------------------


def test_cli_evaluate_json_and_errors(tmp_path, capsys):
    import json

    from v4c_env.cli import main

    preds, gt = good_case()
    p, g = tmp_path / "p.pkl", tmp_path / "gt.pkl"
    p.write_bytes(pickle.dumps(preds))
    g.write_bytes(pickle.dumps(gt))
    assert main(["evaluate", "--predictions", str(p), "--ground-truth", str(g), "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert set(out) == {"cells", "summary"}
    assert list(out["cells"]) == ["static", "linear", "non-linear"]
    assert all(list(classes) == list(CATEGORIES) for classes in out["cells"].values())
    assert out["cells"]["linear"]["BUS"] == {"mAP_F": None, "ADE": None, "FDE": None}
    assert (
        out["cells"]["static"]["REGULAR_VEHICLE"]["mAP_F"]
        == evaluate(preds, gt).cells["static"]["REGULAR_VEHICLE"]["mAP_F"]
    )
    assert main(["evaluate", "--predictions", str(p), "--ground-truth", str(g), "--top-k", "1"]) == 0
    assert "REGULAR_VEHICLE" in capsys.readouterr().out

    bad = tmp_path / "bad.pkl"
    bad.write_bytes(b"not a pickle at all")
    assert main(["evaluate", "--predictions", str(bad), "--ground-truth", str(g)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "not a readable pickle" in err[0]
    broken = copy.deepcopy(preds)
    broken["log"][ts(0)][1]["score"] = np.ones(3)
    p.write_bytes(pickle.dumps(broken))
    assert main(["evaluate", "--predictions", str(p), "--ground-truth", str(g)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and f"log log timestamp {ts(0)} agent 1" in err[0]
    assert main(["evaluate", "--predictions", str(tmp_path / "none.pkl"), "--ground-truth", str(g)]) == 2


def test_cli_make_ground_truth(av2_mini_dir, tmp_path, capsys):
    from v4c_env.cli import main

    out = tmp_path / "gt.pkl"
    assert main(["make-ground-truth", "--av2", str(av2_mini_dir), "--out", str(out)]) == 0
    gt = pickle.loads(out.read_bytes())
    assert len(gt) == 2
    frame = next(iter(gt.values()))[0]
    assert set(F.GT_FRAME_KEYS) <= set(frame) and "seq_id" in frame
    assert frame["translation_m"].shape[1] == 3 and frame["ego_translation_m"].shape == frame["translation_m"].shape
    assert main(["make-ground-truth", "--av2", str(tmp_path / "nowhere"), "--out", str(out)]) == 2


def test_headline_means_are_numpys_nanmean():
    import warnings

    rng = np.random.default_rng(4)
    for share in (0.0, 0.3, 0.9, 1.0):
        cells = rng.random((3, 3, 26)) * rng.choice([1.0, 50.0], size=(3, 3, 26))
        cells[rng.random(cells.shape) < share] = np.nan
        result = F.ForecastingResult(
            map_f=cells[0], ade=cells[1], fde=cells[2], ap=np.zeros((3, 26, 4)), num_gt=np.zeros((3, 26), np.int64)
        )
        got = F.headline_metrics(result)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)
            expected = [np.nanmean(cells[0]), np.nanmean(cells[0][PROFILES.index("non-linear")])]
            expected += [np.nanmean(cells[1]), np.nanmean(cells[2])]
        for value, ref in zip(got.values(), expected):
            assert (math.isnan(value) and math.isnan(ref)) or value == ref

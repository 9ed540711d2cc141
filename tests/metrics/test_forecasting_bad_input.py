"""The forecasting metric on bad input: every malformed prediction, frame, container or ground truth
is a ValueError naming what is wrong (the agent, frame or field), never a crash deep in numpy."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).parent))
from hand_cases import check_against_official, good_case, ts  # noqa: E402
from oracle_cases import max_cell_difference  # noqa: E402

from v4c_env.metrics import forecasting as F  # noqa: E402
from v4c_env.metrics.forecasting import evaluate  # noqa: E402
from v4c_env.taxonomy import CATEGORIES  # noqa: E402


def _mutate(fn):
    preds, gt = good_case()
    fn(preds, gt)
    return preds, gt


A1 = lambda p: p["log"][ts(0)][1]  # noqa: E731  the second agent of frame 0

BAD_PREDICTIONS = {
    "missing key": lambda p, g: A1(p).pop("score"),
    "prediction_m not (K, 6, 2)": lambda p, g: A1(p).update(prediction_m=np.zeros((5, 5, 2))),
    "prediction_m 2-D": lambda p, g: A1(p).update(prediction_m=np.zeros((6, 2))),
    "score not (K,)": lambda p, g: A1(p).update(score=np.ones(4)),
    "K = 0": lambda p, g: A1(p).update(prediction_m=np.zeros((0, 6, 2)), score=np.zeros(0)),
    "NaN coordinate": lambda p, g: A1(p)["prediction_m"].__setitem__((2, 3, 1), np.nan),
    "infinite coordinate": lambda p, g: A1(p)["current_translation_m"].__setitem__(0, np.inf),
    "NaN score": lambda p, g: A1(p)["score"].__setitem__(0, np.nan),
    "infinite detection score": lambda p, g: A1(p).update(detection_score=float("inf")),
    "string detection score": lambda p, g: A1(p).update(detection_score="0.5"),
    "array detection score": lambda p, g: A1(p).update(detection_score=np.ones(2)),
    "unknown class": lambda p, g: A1(p).update(name="SPACESHIP"),
    "3-D current translation": lambda p, g: A1(p).update(current_translation_m=np.zeros(3)),
    "float16": lambda p, g: A1(p).update(prediction_m=A1(p)["prediction_m"].astype(np.float16)),
    "agent not a dict": lambda p, g: p["log"][ts(0)].__setitem__(1, [1, 2, 3]),
}


@pytest.mark.parametrize("case", list(BAD_PREDICTIONS))
def test_bad_predictions_name_the_agent(case):
    preds, gt = _mutate(BAD_PREDICTIONS[case])
    with pytest.raises(ValueError, match=rf"log log timestamp {ts(0)} agent 1\b"):
        evaluate(preds, gt)


def test_bad_frames_and_containers():
    preds, gt = good_case()
    with pytest.raises(ValueError, match=rf"log log timestamp {ts(9)}"):
        evaluate({"log": {ts(9): []}}, gt)
    with pytest.raises(ValueError, match="log other"):
        evaluate({"other": {ts(0): []}}, gt)
    with pytest.raises(ValueError, match="predictions must be a dict"):
        evaluate([1, 2], gt)
    with pytest.raises(ValueError, match="expected a list of agents"):
        evaluate({"log": {ts(0): "agents"}}, gt)
    with pytest.raises(ValueError, match="compat"):
        evaluate(preds, gt, compat="v1")
    with pytest.raises(ValueError, match="max_range_m"):
        evaluate(preds, gt, max_range_m=float("nan"))


BAD_GROUND_TRUTH = {
    "missing key": (lambda g: g["log"][1].pop("track_id"), "frame 1: missing keys"),
    "unknown class": (lambda g: g["log"][1]["name"].__setitem__(0, "SPACESHI"), "box 0: unknown category"),
    "NaN translation": (lambda g: g["log"][1]["translation_m"].__setitem__((0, 0), np.nan), "NaN"),
    "wrong shape": (lambda g: g["log"][1].update(translation_m=np.zeros(3)), "translation_m must be"),
    "repeated timestamp": (lambda g: g["log"][1].update(timestamp_ns=ts(0)), "repeated timestamp"),
    "not a list": (lambda g: g.update(log="frames"), "expected a list of frames"),
    "frame not a dict": (lambda g: g["log"].__setitem__(1, None), "frame 1: expected a dict"),
    "float32 translation": (
        lambda g: g["log"][1].update(translation_m=g["log"][1]["translation_m"].astype(np.float32)),
        "expected float64",
    ),
}


@pytest.mark.parametrize("case", list(BAD_GROUND_TRUTH))
def test_bad_ground_truth(case):
    preds, gt = good_case()
    fn, message = BAD_GROUND_TRUTH[case]
    fn(gt)
    with pytest.raises(ValueError, match=message):
        evaluate({}, gt)


def test_lenient_containers():
    """Object arrays of agents (as the official filters leave them), numpy timestamps, np.str_ names,
    a log without frames, and a missing frame (no forecast there) all read as the obvious thing."""
    preds, gt = good_case()
    ref = evaluate(preds, gt)
    agents = preds["log"][ts(0)]
    for a in agents:
        a["name"] = np.str_(a["name"])
    arr = np.empty(len(agents), dtype=object)
    arr[:] = agents
    alt = {"log": {np.int64(ts(0)): arr}, "empty": {}}
    gt["empty"] = []
    assert max_cell_difference(evaluate(alt, gt).cells, ref.cells) == 0.0
    assert evaluate({}, gt).map_f[0, CATEGORIES.index("REGULAR_VEHICLE")] == 0.0


def test_unscored_av2_categories_are_ignored_like_the_official():
    preds, gt = good_case()
    gt["log"][0]["name"] = np.array(["ANIMAL"])
    r = evaluate(preds, gt)
    assert r.num_gt.sum() == 1  # frame 1's box only
    check_against_official(preds, gt)


def test_prediction_arrays_validation():
    good = dict(
        frame=np.zeros(2, dtype=np.int64),
        trajectories=np.zeros((2, 5, 6, 2)),
        mode_scores=np.ones((2, 5)),
        detection_scores=np.ones(2),
        class_id=np.zeros(2, dtype=np.int64),
        xy=np.zeros((2, 2)),
    )
    F.PredictionArrays(**good)
    for key, value, message in (
        ("trajectories", np.zeros((2, 5, 5, 2)), "trajectories"),
        ("trajectories", np.zeros((2, 0, 6, 2)), "K = 0"),
        ("mode_scores", np.ones((2, 4)), "mode_scores"),
        ("class_id", np.array([0, 26]), "prediction 1: class_id"),
        ("xy", np.array([[0.0, 0.0], [np.nan, 0.0]]), "prediction 1: xy"),
    ):
        with pytest.raises(ValueError, match=message):
            F.PredictionArrays(**{**good, key: value})

"""The one-frame compiled metric (`evaluate_scored` -> `forecasting_kernels.frame_cells`) against
the numpy path (`evaluate_arrays`), cell for cell, bit for bit."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from v4c_env.metrics import forecasting_core as core
from v4c_env.metrics import forecasting_kernels as kernels
from v4c_env.metrics.forecasting_arrays import GroundTruthAgents, PredictionArrays, norm2
from v4c_env.taxonomy import NUM_CLASSES


def _frame(rng, num_p, num_g, num_k, spread, ties):
    """One frame: ground truth around the ego, forecasts near some of it (duplicates, ties)."""
    ego = rng.normal(0, 100, 2)
    g_xy = ego + rng.uniform(-spread, spread, (num_g, 2))
    n = rng.integers(1, 7, num_g)
    future = g_xy[:, None] + np.cumsum(rng.normal(0, 1.5, (num_g, 6, 2)), axis=1)
    future[np.arange(6)[None, :] >= n[:, None]] = 0.0
    classes = rng.integers(-1, min(NUM_CLASSES, 4), num_g)
    gt = GroundTruthAgents(
        frame=np.zeros(num_g, np.int64),
        class_id=classes.astype(np.int64),
        xy=g_xy,
        ego_xy=np.broadcast_to(ego, (num_g, 2)).copy(),
        future_xy=future,
        num_future=n.astype(np.int64),
        frame_ego_xy=ego[None].copy(),
        frame_evaluated=np.array([num_g > 0]),
    )
    near = rng.integers(0, max(num_g, 1), num_p)
    xy = (g_xy[near] if num_g else np.zeros((num_p, 2)) + ego) + rng.normal(0, 1.0, (num_p, 2))
    xy[rng.random(num_p) < 0.2] = ego + rng.uniform(-60, 60, 2)
    traj = xy[:, None, None] + np.cumsum(rng.normal(0, 1.5, (num_p, num_k, 6, 2)), axis=2)
    scores = rng.choice([0.1, 0.5, 0.9], (num_p, num_k)) if ties else rng.random((num_p, num_k))
    det = rng.choice([0.3, 0.7], num_p) if ties else rng.random(num_p)
    cls = np.where(rng.random(num_p) < 0.8, classes[near] if num_g else 0, rng.integers(0, 4, num_p))
    pred = PredictionArrays(
        frame=np.zeros(num_p, np.int64),
        trajectories=traj,
        mode_scores=scores,
        detection_scores=det,
        class_id=np.maximum(cls, 0).astype(np.int64),
        xy=xy,
    )
    return pred, gt


def _same(a, b):
    for name in ("map_f", "ade", "fde", "ap", "num_gt"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name), err_msg=name)


def test_a_kernel_norm_is_numpys_on_this_machine():
    assert core._FUSED_NORMS is not None  # else the kernel never runs and the tests below compare numpy to itself
    v = np.random.default_rng(1).normal(0, 30, (1000, 2))
    np.testing.assert_array_equal(kernels.norms2(v, core._FUSED_NORMS), norm2(v))


@pytest.mark.parametrize("compat, top_k, num_k", [("av2", 5, 6), ("av2", 1, 6), ("av2", 5, 5), ("fixed", 3, 6)])
def test_compiled_frame_is_the_numpy_metric(compat, top_k, num_k):
    rng = np.random.default_rng(hash((compat, top_k, num_k)) % 2**32)
    for case in range(150):
        num_p, num_g = int(rng.integers(0, 30)), int(rng.integers(0, 30))
        pred, gt = _frame(rng, num_p, num_g, num_k, spread=float(rng.choice([5, 40, 70])), ties=case % 3 == 0)
        if case % 2:  # the env's scores are a view with the action's strides
            pred = dataclasses.replace(pred, mode_scores=np.asfortranarray(pred.mode_scores))
        truth = core.score_truth(gt, 50)
        assert core._frame_kernel_applies(pred, truth, top_k, compat)
        _same(core.evaluate_scored(pred, truth, top_k, compat), core.evaluate_arrays(pred, gt, top_k, 50, compat))


def test_other_inputs_take_the_numpy_path_with_its_errors():
    rng = np.random.default_rng(3)
    pred, gt = _frame(rng, 10, 10, 4, spread=20, ties=False)
    truth = core.score_truth(gt, 50)
    assert not core._frame_kernel_applies(pred, truth, 5, "av2")
    with pytest.raises(ValueError, match="top_k=5"):
        core.evaluate_scored(pred, truth, 5, "av2")
    _same(core.evaluate_scored(pred, truth, 1, "av2"), core.evaluate_arrays(pred, gt, 1, 50, "av2"))


def _episode(rng, num_frames, num_k, ties):
    """Several frames in one GroundTruthAgents / PredictionArrays (frame order), some unscored."""
    preds, gts = [], []
    for _ in range(num_frames):
        pred, gt = _frame(rng, int(rng.integers(0, 25)), int(rng.integers(0, 25)), num_k, 40.0, ties)
        preds.append(pred)
        gts.append(gt)
    g_frame = np.concatenate([np.full(len(g.frame), f, np.int64) for f, g in enumerate(gts)])
    gt = GroundTruthAgents(
        frame=g_frame,
        **{
            name: np.concatenate([getattr(g, name) for g in gts])
            for name in ("class_id", "xy", "ego_xy", "future_xy", "num_future", "frame_ego_xy", "frame_evaluated")
        },
    )
    pred = PredictionArrays(
        frame=np.concatenate([np.full(len(p.frame), f, np.int64) for f, p in enumerate(preds)]),
        **{
            name: np.concatenate([getattr(p, name) for p in preds])
            for name in ("trajectories", "mode_scores", "detection_scores", "class_id", "xy")
        },
    )
    return pred, gt


@pytest.mark.parametrize("compat, top_k", [("av2", 5), ("av2", 1), ("fixed", 2)])
def test_compiled_episode_is_the_numpy_metric(compat, top_k):
    rng = np.random.default_rng(7 + top_k)
    for case in range(30):
        pred, gt = _episode(rng, int(rng.integers(1, 12)), 6, ties=case % 2 == 0)
        truth = core.score_truth(gt, 50)
        assert core._frame_kernel_applies(pred, truth, top_k, compat)
        _same(core.evaluate_scored(pred, truth, top_k, compat), core.evaluate_arrays(pred, gt, top_k, 50, compat))
    pred, gt = _episode(rng, 6, 6, ties=False)
    truth = core.score_truth(gt, 50)
    assert len(np.unique(pred.frame)) > 1
    unsorted = dataclasses.replace(pred, frame=pred.frame[::-1].copy())
    assert not core._frame_kernel_applies(unsorted, truth, top_k, compat)
    _same(core.evaluate_scored(unsorted, truth, top_k, compat), core.evaluate_arrays(unsorted, gt, top_k, 50, compat))

"""`v4c perf model` with a tiny MTR: it reports every figure and formats its table (speed itself is
measured by the command, not asserted here)."""

from __future__ import annotations

import math

import pytest
import torch

from agents.mtr.model import SIZES
from agents.mtr.policy import MTRPolicy
from v4c_env.perf import model as perf_model
from v4c_env.worlds import synthetic

TINY = SIZES["tiny"]


@pytest.fixture(scope="module")
def scenes():
    return (synthetic.generate_scene("train", 0, synthetic.SyntheticWorldConfig(num_sweeps=61)),)


def test_perf_model_reports_every_figure(scenes):
    threads = torch.get_num_threads()
    policy = MTRPolicy(TINY, seed=0)
    result = perf_model.run(quick=True, forecaster=policy, tracks=40, scenes=scenes)
    assert torch.get_num_threads() == threads  # restored
    assert result["parameters"] == policy.num_parameters
    assert result["inference"]["tracks"] == 40 and result["inference"]["calls"] == 3
    assert 0 < result["inference"]["ms_per_step"] <= result["inference"]["ms_per_step_median"]
    t = result["training"]
    assert t["frames"] == 8 and t["steps"] == math.ceil(8 / t["batch_size"]) and t["samples_per_s"] > 0
    assert t["default_threads"] == 2 and t["default_threads_seconds_per_step"] > 0
    assert policy.steps["pretrain"] == 0  # the measured model was not trained
    table = perf_model.format_table(result)
    assert "parameters" in table and "ms/step" in table and "samples (frames)/s" in table


def test_observation_fills_every_slot(scenes):
    obs = perf_model._observation(24, scenes)
    assert obs["track_valid"].astype(bool).all()
    xy = obs["tracks"][:, -1, :2]
    assert len({tuple(p) for p in xy.round(3)}) == 24  # copies are moved: 24 distinct tracks

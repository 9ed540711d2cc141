"""The shipped checkpoints: `mtr` and `mtr-pretrained` load through the forecaster registry and act."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

from agents.mtr import shipped
from agents.mtr.policy import MTRPolicy
from v4c_env.forecasters import check_action, load_forecaster


@pytest.mark.parametrize("name, phases", [("mtr", {"pretrain", "finetune"}), ("mtr-pretrained", {"pretrain"})])
def test_shipped_checkpoint_loads_by_name_and_acts(name, phases, env_kwargs):
    policy = load_forecaster(name)
    assert isinstance(policy, MTRPolicy) and policy._optimizer is None  # weights only
    assert {phase for phase, epochs in policy.progress.items() if epochs} == phases
    assert "args" in policy.metadata  # how it was trained travels with it
    env = gym.make("V4CForecast-v0", **env_kwargs)
    obs, _ = env.reset(seed=0)
    action = policy.predict(obs)
    check_action(action, obs, policy.num_modes, name)
    assert np.isfinite(env.step(action)[1])


def test_shipped_files_are_small():
    for path in (shipped.FINETUNED, shipped.PRETRAINED):
        assert path.stat().st_size <= 10 * 2**20


def test_unknown_ablation_name():
    with pytest.raises(ValueError, match="valid names: one_to_one_t0"):
        shipped.ablation("nearest")


def test_a_name_with_a_checkpoint_loads_that_file():
    policy = load_forecaster("mtr", checkpoint=shipped.PRETRAINED)  # the name, other weights
    assert isinstance(policy, MTRPolicy)
    assert {phase for phase, epochs in policy.progress.items() if epochs} == {"pretrain"}

"""The shipped checkpoints: `mtr` and `mtr-pretrained` load through the forecaster registry and act."""

from __future__ import annotations

import dataclasses

import gymnasium as gym
import numpy as np
import pytest

from agents import train_mtr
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


def test_the_shipped_model_is_the_training_scripts_default_recipe():
    """`mtr` came from `python agents/train_mtr.py` with its defaults (the README says so): the
    arguments stored in the checkpoint are the script's current defaults, bar where files went."""
    saved = dict(shipped.finetuned().metadata["args"])
    defaults = dataclasses.asdict(train_mtr.Args())
    for where in ("out_dir", "cache_dir", "progress", "threads", "device"):
        saved.pop(where), defaults.pop(where)
    assert saved == defaults
    assert shipped.pretrained().metadata["args"] == shipped.finetuned().metadata["args"]


def test_unknown_ablation_name():
    with pytest.raises(ValueError, match="valid names: pretrained, one_to_one_t0"):
        shipped.ablation("nearest")


def test_a_name_with_a_checkpoint_loads_that_file():
    policy = load_forecaster("mtr", checkpoint=shipped.PRETRAINED)  # the name, other weights
    assert isinstance(policy, MTRPolicy)
    assert {phase for phase, epochs in policy.progress.items() if epochs} == {"pretrain"}


@pytest.mark.parametrize("name", shipped.ABLATIONS)
def test_every_ablation_checkpoint_loads(name):
    policy = shipped.ablation(name)
    phases = {phase for phase, epochs in policy.progress.items() if epochs}
    assert phases == (
        {"pretrain"} if name == "pretrained" else {"finetune"} if name == "no_pretraining" else {"pretrain", "finetune"}
    )

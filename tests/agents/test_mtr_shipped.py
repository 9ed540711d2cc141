"""The shipped checkpoints: `mtr` and `mtr-pretrained` load through the forecaster registry and act."""

from __future__ import annotations

import dataclasses
from pathlib import Path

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


WHERE = ("out_dir", "cache_dir", "progress", "threads", "device")  # where files went, how fast it ran
FINETUNING_ONLY = ("finetune_episodes", "finetune_epochs", "perception", "eval_episodes")  # pretraining reads none


def _without(args: dict, names: tuple) -> dict:
    return {k: v for k, v in args.items() if k not in names}


def test_the_shipped_model_is_the_training_scripts_default_recipe():
    """`mtr` is `python agents/train_mtr.py` with its defaults, run in two steps (the checkpoints' README
    says so): `mtr-pretrained` is the pretraining of a run whose pretraining arguments are the defaults',
    and `mtr` finetuned it (`--init-from`, `--pretrain-epochs 0`) with the defaults' other arguments.
    Two steps give the weights of one (test_train_mtr)."""
    defaults = dataclasses.asdict(train_mtr.Args())
    fine = shipped.finetuned().metadata["args"]
    assert Path(fine["init_from"]).name == shipped.PRETRAINED.name and fine["pretrain_epochs"] == 0
    two_step = WHERE + ("init_from", "pretrain_epochs")
    assert _without(fine, two_step) == _without(defaults, two_step)
    pre = shipped.pretrained().metadata["args"]
    assert _without(pre, WHERE + FINETUNING_ONLY) == _without(defaults, WHERE + FINETUNING_ONLY)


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


@pytest.mark.parametrize("name", [n for n in shipped.ABLATIONS if n != "pretrained"])
def test_each_ablation_is_the_shipped_recipe_with_one_change(name):
    """The ablation set compares like with like: each file is the shipped `mtr`'s finetuning with only
    its matching strategy changed, or (`no_pretraining`) without the `--init-from` pretraining."""
    fine = shipped.finetuned().metadata["args"]
    args = shipped.ablation(name).metadata["args"]
    ignored = WHERE + ("resume", "overwrite", "eval_episodes")  # how the run went, not what it trained
    changed = ("init_from",) if name == "no_pretraining" else ("strategy",)
    assert _without(args, ignored + changed) == _without(fine, ignored + changed)
    if name == "no_pretraining":
        assert args["init_from"] == "" and args["pretrain_epochs"] == 0
    else:
        assert args["strategy"] == name and args["init_from"] == fine["init_from"]

"""Train the MTR forecaster the Valeo4Cast way, top to bottom (CleanRL style: one file, read in order).

1. Pretrain on oracle perception (the ground-truth tracks, curated): targets of the oracle tracks.
2. Finetune on imperfect perception (detector + AB3DMOT) with the targets of a matching strategy
   (default many_to_one_past, the paper's best).
3. Evaluate on synthetic:val against ConstantVelocityForecaster, in the same run, on the same episodes.

    python agents/train_mtr.py --scenes 64 --pretrain-episodes 8 --finetune-episodes 8 --out-dir runs/mtr
    python agents/train_mtr.py --out-dir runs/mtr --resume     # continues from runs/mtr/last.pt

A checkpoint is written atomically after every epoch (last.pt); the training data are regenerated
from the seed on resume (observations do not depend on actions, so the same seed gives the same data).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import tempfile
import time
from dataclasses import dataclass, fields
from pathlib import Path

import gymnasium as gym
import numpy as np
import torch

import v4c_env  # noqa: F401  (registers V4CForecast-v0)
from agents.mtr.data import collect_frames
from agents.mtr.model import MTRConfig
from agents.mtr.policy import MTRPolicy
from baselines.forecasters import ConstantVelocityForecaster
from v4c_env.matching import STRATEGIES
from v4c_env.worlds import synthetic

METRICS = ("mAP_F", "non_linear_mAP_F", "ADE", "FDE")
FINETUNE_SEED_OFFSET = 10_000  # finetuning episodes differ from pretraining ones
EVAL_SEED_OFFSET = 20_000


@dataclass(frozen=True)
class Args:
    seed: int = 0
    """seed of the data, the weights and the batch order"""
    scenes: int = 64
    """synthetic:train scenes the training episodes draw from (synthetic:val for evaluation)"""
    num_sweeps: int = 156
    """sweeps per synthetic scene (156 = the 15.5 s of an AV2 log; fewer for quick runs)"""
    pretrain_episodes: int = 8
    """episodes of oracle perception for pretraining"""
    finetune_episodes: int = 8
    """episodes of imperfect perception for finetuning"""
    eval_episodes: int = 4
    """synthetic:val episodes of the final evaluation"""
    pretrain_epochs: int = 3
    finetune_epochs: int = 2
    batch_size: int = 8
    """frames per batch"""
    lr: float = 1e-3
    strategy: str = "many_to_one_past"
    """matching strategy of the finetuning targets"""
    perception: str = "valeo4cast"
    """perception preset of finetuning and evaluation"""
    model: str = "{}"
    """MTRConfig overrides as JSON, e.g. '{"d_model": 32}'"""
    out_dir: str = "runs/mtr"
    resume: bool = False
    """continue from out_dir/last.pt"""
    threads: int = 1
    """torch threads (1: deterministic and polite on a shared machine)"""


def parse_args(argv=None) -> Args:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    for f in fields(Args):
        flag = "--" + f.name.replace("_", "-")
        if f.type in ("bool", bool):
            parser.add_argument(flag, action="store_true")
        else:
            kind = {"int": int, "float": float, "str": str}[f.type if isinstance(f.type, str) else f.type.__name__]
            parser.add_argument(flag, type=kind, default=f.default)
    args = Args(**vars(parser.parse_args(argv)))
    if args.strategy not in STRATEGIES:
        parser.error(f"--strategy must be one of {', '.join(STRATEGIES)}")
    return args


def scene_source(split: str, args: Args):
    """The env's `scenes` argument: the split's spec, or generated scenes when num_sweeps is not 156."""
    if args.num_sweeps == synthetic.SyntheticWorldConfig().num_sweeps:
        return {"scenes": f"synthetic:{split}", "num_scenes": args.scenes}
    config = synthetic.SyntheticWorldConfig(num_sweeps=args.num_sweeps)
    return {"scenes": tuple(synthetic.generate_scene(split, i, config) for i in range(args.scenes))}


def evaluate(forecaster, episodes: int, seed: int, env_kwargs: dict) -> dict:
    """Mean over episodes of the episode metrics (mAP_f, non-linear mAP_f, ADE, FDE) and the mean reward."""
    env = gym.make("V4CForecast-v0", **env_kwargs)
    per_episode = []
    for episode in range(episodes):
        obs, _ = env.reset(seed=seed + episode)
        rewards = []
        while True:
            obs, reward, terminated, truncated, info = env.step(forecaster.predict(obs))
            rewards.append(reward)
            if terminated or truncated:
                break
        per_episode.append({**info["episode_metrics"], "mean_reward": float(np.mean(rewards))})
    env.close()
    keys = list(METRICS) + ["mean_reward"]
    return {k: float(np.nanmean([m[k] for m in per_episode])) for k in keys}


def write_json(path: Path, value) -> None:
    fd, tmp = tempfile.mkstemp(prefix=path.name + ".", suffix=".tmp", dir=path.parent)
    with os.fdopen(fd, "w") as f:
        json.dump(value, f, indent=2)
    os.replace(tmp, path)


def main(argv=None) -> dict:
    args = parse_args(argv)
    config = MTRConfig.from_dict(json.loads(args.model))  # a bad key fails before anything is written
    torch.set_num_threads(args.threads)
    out = Path(args.out_dir)
    out.mkdir(parents=True, exist_ok=True)
    checkpoint = out / "last.pt"
    start = time.perf_counter()

    # ---- the policy: fresh, or the last checkpoint of an interrupted run
    if args.resume and checkpoint.is_file():
        policy = MTRPolicy.load(checkpoint)
        print(f"resumed from {checkpoint}: epochs done {policy.progress}")
    else:
        policy = MTRPolicy(config, seed=args.seed, lr=args.lr)
    print(f"MTR: {policy.num_parameters:,} parameters, config {dataclasses.asdict(policy.config)}")

    def save_checkpoint(policy, phase, epoch, metrics):
        policy.save(checkpoint)

    train_scenes = scene_source("train", args)

    # ---- 1. pretraining on oracle perception
    if policy.progress["pretrain"] < args.pretrain_epochs:
        t = time.perf_counter()
        frames = collect_frames(args.pretrain_episodes, args.strategy, args.seed, perception="oracle", **train_scenes)
        print(f"pretraining data: {len(frames)} frames from {args.pretrain_episodes} oracle episodes "
              f"({time.perf_counter() - t:.1f} s)")  # fmt: skip
        policy.learn(frames, args.pretrain_epochs, phase="pretrain", batch_size=args.batch_size,
                     callback=save_checkpoint)  # fmt: skip

    # ---- 2. finetuning on imperfect perception, targets of the matching strategy
    if policy.progress["finetune"] < args.finetune_epochs:
        t = time.perf_counter()
        frames = collect_frames(args.finetune_episodes, args.strategy, args.seed + FINETUNE_SEED_OFFSET,
                                perception=args.perception, **train_scenes)  # fmt: skip
        print(f"finetuning data: {len(frames)} frames from {args.finetune_episodes} {args.perception} episodes, "
              f"{args.strategy} targets ({time.perf_counter() - t:.1f} s)")  # fmt: skip
        policy.learn(frames, args.finetune_epochs, phase="finetune", batch_size=args.batch_size,
                     callback=save_checkpoint)  # fmt: skip
    policy.save(out / "final.pt")

    # ---- 3. evaluation on synthetic:val against constant velocity, the same episodes for both
    t = time.perf_counter()
    val = {**scene_source("val", args), "perception": args.perception, "num_modes": policy.config.num_modes}
    seed = args.seed + EVAL_SEED_OFFSET
    results = {
        "MTR": evaluate(policy, args.eval_episodes, seed, val),
        "ConstantVelocity": evaluate(ConstantVelocityForecaster(policy.config.num_modes), args.eval_episodes, seed, val),
    }
    print(f"evaluation on synthetic:val, {args.eval_episodes} episodes, {args.perception} perception "
          f"({time.perf_counter() - t:.1f} s)")  # fmt: skip
    print(f"{'forecaster':<18}" + "".join(f"{k:>18}" for k in METRICS))
    for name, m in results.items():
        print(f"{name:<18}" + "".join(f"{m[k]:>18.4f}" for k in METRICS))
    summary = {"args": dataclasses.asdict(args), "parameters": policy.num_parameters, "progress": policy.progress,
               "results": results, "wall_s": time.perf_counter() - start}  # fmt: skip
    write_json(out / "results.json", summary)
    return summary


if __name__ == "__main__":
    main()

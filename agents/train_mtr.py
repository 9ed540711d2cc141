"""Train the MTR forecaster the Valeo4Cast way, top to bottom (CleanRL style: one file, read in order).

1. Pretrain on oracle perception (the ground-truth tracks, curated): targets of the oracle tracks.
2. Finetune on imperfect perception (detector + AB3DMOT) with the targets of a matching strategy
   (default many_to_one_past, the paper's best).
3. Evaluate on synthetic:val against ConstantVelocityForecaster with `v4c_env.evaluation`, on the same
   episodes (pooled into one protocol figure), with and without the static-mode post-processing.

    python agents/train_mtr.py --out-dir runs/mtr           # the default: CPU size, 2 threads, 5,208 steps, 18-35 min
    python agents/train_mtr.py --out-dir runs/mtr --resume  # continues from runs/mtr/last.pt
    torchrun --nproc-per-node 2 agents/train_mtr.py --out-dir runs/ddp --threads 1  # data-parallel (gloo, NCCL)

The frames of each stage are rolled out once and cached on disk (`--cache-dir`, `agents/mtr/cache.py`);
training makes many passes over them. `last.pt` (with the optimizer) is written atomically after every
epoch, `pretrained.pt` when pretraining ends and `final.pt` at the end (both without optimizer state);
every checkpoint carries the run's arguments, so a resumed run is checked against those it continues.
A folder that holds a run is never written into without `--resume` or `--overwrite`.

Every user error (bad flag, bad file, a non-finite loss) ends with one line on stderr and exit code 2.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import sys
import time
from dataclasses import dataclass, field, fields
from pathlib import Path

import torch
import torch.distributed as dist

import v4c_env  # noqa: F401  (registers V4CForecast-v0)
from agents.mtr.cache import cached_frames
from agents.mtr.model import SIZES, MTRConfig
from agents.mtr.policy import MTRPolicy, state_checksum
from baselines.forecasters import ConstantVelocityForecaster
from v4c_env import fileio
from v4c_env.evaluation import evaluate_forecaster
from v4c_env.matching import STRATEGIES
from v4c_env.perception.config import PerceptionConfig
from v4c_env.worlds import synthetic

METRICS = ("mean_mAP_F", "non_linear_mAP_F", "mean_ADE", "mean_FDE")
FINETUNE_SEED_OFFSET = 10_000  # finetuning episodes differ from pretraining ones
EVAL_SEED_OFFSET = 20_000
MIN_SWEEPS = 10  # 1 s of sweeps: an episode with at least a few forecast steps
RUN_FILES = ("last.pt", "pretrained.pt", "final.pt", "args.json", "results.json")


def _help(text: str) -> dict:
    return {"help": text}


@dataclass(frozen=True)
class Args:
    """The run's arguments (the flags of the script: `--num-sweeps` for num_sweeps); checked on creation.

    A resumed run (--resume) must have the arguments of the run it continues (stored in its
    checkpoint), except those in RESUMABLE.
    """

    seed: int = field(default=0, metadata=_help("seed of the data, the weights and the batch order"))
    scenes: int = field(
        default=256,
        metadata=_help("synthetic:train scenes the training episodes draw from (synthetic:val for evaluation)"),
    )
    num_sweeps: int = field(
        default=156,
        metadata=_help(
            f"sweeps per synthetic scene (156 = the 15.5 s of an AV2 log; fewer for quick runs, at least {MIN_SWEEPS})"
        ),
    )
    pretrain_episodes: int = field(default=96, metadata=_help("episodes of oracle perception for pretraining"))
    finetune_episodes: int = field(default=96, metadata=_help("episodes of imperfect perception for finetuning"))
    eval_episodes: int = field(default=4, metadata=_help("synthetic:val episodes of the final evaluation (0: none)"))
    pretrain_epochs: int = field(
        default=4, metadata=_help("total pretraining epochs (passes over the cached frames; 0: none)")
    )
    finetune_epochs: int = field(default=3, metadata=_help("total finetuning epochs (0: none)"))
    batch_size: int = field(default=4, metadata=_help("frames per optimiser step"))
    max_agents: int = field(
        default=48,
        metadata=_help("agents decoded per step at most (half moving, half static when there are enough); 0: all"),
    )
    lr: float = field(default=1e-3, metadata=_help("AdamW peak learning rate (warm-up, then cosine decay per phase)"))
    strategy: str = field(
        default="many_to_one_past",
        metadata=_help(f"matching strategy of the finetuning targets, one of {', '.join(STRATEGIES)}"),
    )
    perception: str = field(default="valeo4cast", metadata=_help("perception preset of finetuning and evaluation"))
    size: str = field(default="cpu", metadata=_help(f"model size, one of {', '.join(SIZES)} (paper: for GPUs)"))
    model: str = field(default="{}", metadata=_help("""MTRConfig overrides as JSON, e.g. '{"d_model": 32}'"""))
    init_from: str = field(
        default="",
        metadata=_help(
            "start from this checkpoint's weights (a pretrained.pt) and only finetune; needs --pretrain-epochs 0"
        ),
    )
    out_dir: str = field(default="runs/mtr", metadata=_help("folder of the checkpoints, args.json and results.json"))
    cache_dir: str = field(default="runs/cache", metadata=_help("folder of the rollout cache (shared by runs)"))
    device: str = field(
        default="cpu", metadata=_help("torch device (cpu, cuda); under torchrun cuda means cuda:LOCAL_RANK")
    )
    resume: bool = field(default=False, metadata=_help("continue from out_dir/last.pt (same arguments but epochs)"))
    overwrite: bool = field(default=False, metadata=_help("replace the run that out_dir holds (its files are deleted)"))
    progress: bool = field(default=False, metadata=_help("tqdm progress bars on stderr"))
    threads: int = field(
        default=2,
        metadata=_help(
            "torch threads per process (2: the two cores the default is sized for; the same threads give the "
            "same weights, other counts round differently; under torchrun on 2 cores give 1)"
        ),
    )

    def __post_init__(self):
        def integer(name, low):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < low:
                raise ValueError(f"{name} must be an integer >= {low}, got {value!r}")

        integer("seed", 0)
        for name in ("scenes", "pretrain_episodes", "finetune_episodes", "batch_size", "threads"):
            integer(name, 1)
        for name in ("pretrain_epochs", "finetune_epochs", "eval_episodes", "max_agents"):
            integer(name, 0)
        integer("num_sweeps", MIN_SWEEPS)
        if (
            isinstance(self.lr, bool)
            or not isinstance(self.lr, (int, float))
            or not (math.isfinite(self.lr) and self.lr > 0)
        ):
            raise ValueError(f"lr must be a finite number > 0, got {self.lr!r}")
        if self.strategy not in STRATEGIES:
            raise ValueError(f"strategy must be one of {', '.join(STRATEGIES)}, got {self.strategy!r}")
        PerceptionConfig.preset(self.perception)  # a ValueError naming the valid presets
        self.model_config()
        for name in ("out_dir", "cache_dir"):
            if not isinstance(getattr(self, name), str) or not getattr(self, name):
                raise ValueError(f"{name} must be a non-empty path, got {getattr(self, name)!r}")
        for name in ("resume", "overwrite", "progress"):
            if not isinstance(getattr(self, name), bool):
                raise ValueError(f"{name} must be a bool, got {getattr(self, name)!r}")
        if self.resume and self.overwrite:
            raise ValueError("--resume and --overwrite exclude each other (continue the run, or replace it)")
        if self.init_from and self.pretrain_epochs:
            raise ValueError("--init-from starts from a pretrained checkpoint: give --pretrain-epochs 0")
        if self.device.split(":")[0] not in ("cpu", "cuda"):
            raise ValueError(f"device must be cpu, cuda or cuda:N, got {self.device!r}")

    def model_overrides(self) -> dict:
        try:
            overrides = json.loads(self.model)
        except (TypeError, json.JSONDecodeError) as error:
            raise ValueError(
                f"model must be a JSON object of MTRConfig overrides, got {self.model!r}: {error}"
            ) from None
        if not isinstance(overrides, dict):
            raise ValueError(f"model must be a JSON object of MTRConfig overrides, got {self.model!r}")
        return overrides

    def model_config(self) -> MTRConfig:
        return MTRConfig.size(self.size, **self.model_overrides())


RESUMABLE = (
    "pretrain_epochs",
    "finetune_epochs",
    "eval_episodes",
    "threads",
    "resume",
    "overwrite",
    "out_dir",
    "cache_dir",
    "progress",
    "device",
)


def _comparable(args: dict) -> dict:
    values = {k: v for k, v in args.items() if k not in RESUMABLE}
    if isinstance(values.get("model"), str):
        try:
            values["model"] = json.loads(values["model"])  # '{"a": 1}' and '{"a":1}' are the same
        except json.JSONDecodeError:
            pass
    return values


def check_resume(saved: dict, args: Args) -> None:
    """A ValueError listing the arguments of `args` that differ from those of the run it resumes."""
    old, new = _comparable(saved), _comparable(dataclasses.asdict(args))
    differ = [
        f"{k}: {old.get(k, '<missing>')!r} -> {new.get(k, '<missing>')!r}"
        for k in sorted(set(old) | set(new))
        if old.get(k, "<missing>") != new.get(k, "<missing>")
    ]
    if differ:
        raise ValueError(
            "--resume with arguments that differ from the checkpoint's run (only "
            f"{', '.join(RESUMABLE)} may change): " + "; ".join(differ)
        )


class _Parser(argparse.ArgumentParser):
    """argparse with the project's error policy: one line on stderr, exit code 2 (no usage dump)."""

    def error(self, message):
        self.exit(2, f"{self.prog}: error: {message}\n")


def parse_args(argv=None) -> Args:
    parser = _Parser(
        prog="train_mtr", description=__doc__.split("\n")[0], formatter_class=argparse.ArgumentDefaultsHelpFormatter
    )
    for f in fields(Args):
        flag = "--" + f.name.replace("_", "-")
        if f.type in ("bool", bool):
            parser.add_argument(flag, action="store_true", help=f.metadata["help"])
        else:
            kind = {"int": int, "float": float, "str": str}[f.type if isinstance(f.type, str) else f.type.__name__]
            parser.add_argument(flag, type=kind, default=f.default, help=f.metadata["help"])
    namespace = parser.parse_args(argv)
    try:
        return Args(**vars(namespace))
    except ValueError as error:
        parser.error(str(error))


def scene_source(split: str, args: Args):
    """The env's `scenes` argument: the split's spec, or generated scenes when num_sweeps is not 156."""
    if args.num_sweeps == synthetic.SyntheticWorldConfig().num_sweeps:
        return {"scenes": f"synthetic:{split}", "num_scenes": args.scenes}
    config = synthetic.SyntheticWorldConfig(num_sweeps=args.num_sweeps)
    return {"scenes": tuple(synthetic.generate_scene(split, i, config) for i in range(args.scenes))}


def write_json(path: Path, value) -> None:
    """Write `value` as JSON atomically (the checkpoints' `fileio.atomic_write`)."""
    text = json.dumps(value, indent=2)  # a value that is not JSON fails before the file is touched
    fileio.atomic_write(path, lambda f: f.write(text), binary=False, make_parents=True)


def prepare_out_dir(args: Args) -> Path | None:
    """Check the run folder against --resume / --overwrite and return the checkpoint to resume (or
    None). Refuses (ValueError) a folder that holds a run without either flag, and --resume with
    nothing to resume; --overwrite deletes the old run's files. Orphan temp files of killed saves go."""
    out = Path(args.out_dir)
    if out.exists() and not out.is_dir():
        raise ValueError(f"out_dir {out} is a file, not a folder")
    present = [name for name in RUN_FILES if (out / name).exists()]
    checkpoint = out / "last.pt"
    if args.resume:
        if not checkpoint.is_file():
            what = f"it holds {', '.join(present)} but no last.pt" if present else "it holds no run"
            raise ValueError(f"--resume: nothing to resume in {out} ({what})")
    elif present and not args.overwrite:
        raise ValueError(
            f"{out} holds a run ({', '.join(present)}): give --resume to continue it, "
            "--overwrite to replace it, or another --out-dir"
        )
    _barrier()  # every process has checked the folder before the first one writes to it
    if _rank() == 0 and out.is_dir():
        removed = fileio.remove_orphan_temps(out)
        if removed:
            print(f"removed {len(removed)} temp files of interrupted saves in {out}")
        if args.overwrite:
            for name in present:
                (out / name).unlink()
    return checkpoint if args.resume else None


def _rank() -> int:
    return dist.get_rank() if dist.is_available() and dist.is_initialized() else 0


def _barrier() -> None:
    if dist.is_available() and dist.is_initialized():
        dist.barrier()


def stage_frames(args: Args, stage: str, train_scenes: dict, strategy: str) -> list:
    """The frames of a stage from the rollout cache (rolled out by rank 0 if missing)."""
    perception = "oracle" if stage == "pretrain" else args.perception
    episodes = args.pretrain_episodes if stage == "pretrain" else args.finetune_episodes
    seed = args.seed + (0 if stage == "pretrain" else FINETUNE_SEED_OFFSET)
    key = {
        "perception": perception,
        "episodes": episodes,
        "seed": seed,
        "scenes": args.scenes,
        "num_sweeps": args.num_sweeps,
    }
    t = time.perf_counter()
    if _rank() == 0:
        frames = cached_frames(
            args.cache_dir, key, episodes, seed, progress=args.progress, perception=perception, **train_scenes
        )
        _barrier()
    else:
        _barrier()
        frames = cached_frames(args.cache_dir, key, episodes, seed, log=None, perception=perception, **train_scenes)
    frames = frames[strategy]
    if _rank() == 0:
        print(
            f"{stage} data: {len(frames)} frames from {episodes} {perception} episodes, {strategy} targets "
            f"({time.perf_counter() - t:.1f} s)",
            flush=True,
        )
    return frames


def tensorboard_writer(out: Path):
    """A TensorBoard SummaryWriter on out/tb, or None when tensorboard is not installed (optional extra)."""
    try:
        from torch.utils.tensorboard import SummaryWriter
    except ImportError:
        return None
    return SummaryWriter(str(out / "tb"))


def evaluate(policy, args: Args) -> dict:
    """MTR and constant velocity on the same synthetic:val episodes, with and without post-processing."""
    val = scene_source("val", args)
    env_kwargs = {k: v for k, v in val.items() if k != "scenes"}
    env_kwargs["num_modes"] = policy.config.num_modes
    results = {}
    for name, forecaster in (
        ("MTR", policy),
        ("ConstantVelocity", ConstantVelocityForecaster(policy.config.num_modes)),
    ):
        for post in (False, True):
            r = evaluate_forecaster(
                forecaster,
                scenes=val["scenes"],
                perception=args.perception,
                episodes=args.eval_episodes,
                seed=args.seed + EVAL_SEED_OFFSET,
                postprocess=post,
                env_kwargs=env_kwargs,
                progress=args.progress,
            )
            results[name + (" + postprocess" if post else "")] = {k: r[k] for k in METRICS + ("cohort",)}
    print(f"evaluation on synthetic:val, {args.eval_episodes} episodes pooled, {args.perception} perception")
    print(f"{'forecaster':<30}" + "".join(f"{k:>18}" for k in METRICS))
    for name, m in results.items():
        print(f"{name:<30}" + "".join(f"{m[k]:>18.4f}" for k in METRICS))
    return results


def build_policy(args: Args, resume_from: Path | None) -> MTRPolicy:
    """The run's policy: the last checkpoint of an interrupted run, a pretrained one, or a fresh one."""
    config = args.model_config()
    device = args.device
    if device == "cuda" and "LOCAL_RANK" in os.environ:
        device = f"cuda:{os.environ['LOCAL_RANK']}"
    if resume_from is not None:
        policy = MTRPolicy.load(resume_from, device=device)
        check_resume(policy.metadata.get("args", {}), args)
        print(f"resumed from {resume_from}: epochs done {policy.progress}")
        return policy
    if args.init_from:
        policy = MTRPolicy.load(args.init_from, device=device)
        if policy.progress["finetune"]:
            raise ValueError(f"--init-from {args.init_from}: the checkpoint is already finetuned")
        if dataclasses.asdict(policy.config) != dataclasses.asdict(config):
            raise ValueError(f"--init-from {args.init_from}: its MTRConfig differs from --size/--model's")
        policy.seed, policy.lr = args.seed, args.lr  # this run's batch order and learning rate
        print(f"initialised from {args.init_from}: epochs done {policy.progress}")
        return policy
    return MTRPolicy(config, seed=args.seed, lr=args.lr, device=device)


def main(argv=None) -> dict:
    args = parse_args(argv)  # bad arguments exit before anything is written
    resume_from = prepare_out_dir(args)
    out = Path(args.out_dir)
    torch.set_num_threads(args.threads)
    start = time.perf_counter()
    policy = build_policy(args, resume_from)
    policy.metadata = {"args": dataclasses.asdict(args), "command": " ".join(sys.argv)}
    if _rank() == 0:
        out.mkdir(parents=True, exist_ok=True)
        write_json(out / "args.json", dataclasses.asdict(args))
    print(f"MTR: {policy.num_parameters:,} parameters, config {dataclasses.asdict(policy.config)}", flush=True)
    writer = tensorboard_writer(out) if _rank() == 0 else None

    def save_checkpoint(policy, phase, epoch, metrics):
        if _rank() == 0:
            policy.save(out / "last.pt")

    def log_step(policy, phase, step, parts, lr):
        if writer is not None:
            for key, value in parts.items():
                writer.add_scalar(f"{phase}/{key}", value, step)
            writer.add_scalar(f"{phase}/lr", lr, step)

    train_scenes = scene_source("train", args)
    max_agents = args.max_agents or None
    common = dict(
        batch_size=args.batch_size,
        max_agents=max_agents,
        callback=save_checkpoint,
        step_callback=log_step,
        progress=args.progress,
        log=lambda line: print(line, flush=True),
    )

    # ---- 1. pretraining on oracle perception
    if policy.progress["pretrain"] < args.pretrain_epochs:
        frames = stage_frames(args, "pretrain", train_scenes, args.strategy)
        policy.learn(frames, args.pretrain_epochs, phase="pretrain", **common)
        if _rank() == 0:
            policy.save(out / "pretrained.pt", include_optimizer=False)

    # ---- 2. finetuning on imperfect perception, targets of the matching strategy
    if policy.progress["finetune"] < args.finetune_epochs:
        frames = stage_frames(args, "finetune", train_scenes, args.strategy)
        policy.learn(frames, args.finetune_epochs, phase="finetune", **common)
    if writer is not None:
        writer.close()
    train_s = time.perf_counter() - start
    summary = {
        "args": dataclasses.asdict(args),
        "parameters": policy.num_parameters,
        "progress": policy.progress,
        "steps": policy.steps,
        "train_s": train_s,
    }
    if dist.is_available() and dist.is_initialized():  # the processes must end with the same weights
        print(f"rank {_rank()} weights {state_checksum({'model': policy.model.state_dict()})[:16]}", flush=True)
    if _rank() != 0:
        return summary
    policy.save(out / "final.pt", include_optimizer=False)

    # ---- 3. evaluation on synthetic:val against constant velocity, the same episodes for both
    if args.eval_episodes:
        summary["results"] = evaluate(policy, args)
    summary["wall_s"] = time.perf_counter() - start
    write_json(out / "results.json", summary)
    return summary


def cli(argv=None) -> int:
    """`main` with the exit-2 policy: a user error (bad flag, bad or missing file, non-finite loss) is
    one line on stderr, never a traceback. Under torchrun the process group is set up here."""
    distributed = int(os.environ.get("WORLD_SIZE", "1")) > 1
    try:
        if distributed:
            dist.init_process_group("nccl" if torch.cuda.is_available() else "gloo")
        main(argv)
    except (ValueError, OSError) as error:
        print(f"train_mtr: error: {error}", file=sys.stderr)
        return 2
    finally:
        if distributed and dist.is_initialized():
            dist.destroy_process_group()
    return 0


if __name__ == "__main__":
    sys.exit(cli())

"""The training script end to end at a tiny size: pretrain, finetune, checkpoints, resume, evaluation."""

from __future__ import annotations

import dataclasses
import importlib.util
import json
import os
import subprocess
import sys

import pytest
from mtr_tiny import TINY

from agents import train_mtr
from agents.mtr.policy import MTRPolicy, state_checksum

TINY_RUN = [
    "--scenes",
    "1",
    "--num-sweeps",
    "31",
    "--pretrain-episodes",
    "1",
    "--finetune-episodes",
    "1",
    "--eval-episodes",
    "1",
    "--batch-size",
    "3",
    "--model",
    json.dumps(TINY),
]


RESULT_NAMES = {"MTR", "MTR + postprocess", "ConstantVelocity", "ConstantVelocity + postprocess"}


def test_pretrain_finetune_evaluate_then_resume(tmp_path, capsys):
    out = tmp_path / "run"
    cache = ["--cache-dir", str(tmp_path / "cache")]
    first = train_mtr.main(
        TINY_RUN + cache + ["--pretrain-epochs", "1", "--finetune-epochs", "1", "--out-dir", str(out)]
    )
    assert first["progress"] == {"pretrain": 1, "finetune": 1}
    assert set(first["results"]) == RESULT_NAMES
    for m in first["results"].values():
        assert set(m) == {"mean_mAP_F", "non_linear_mAP_F", "mean_ADE", "mean_FDE", "cohort"}
        assert 0.0 <= m["mean_mAP_F"] <= 1.0
    assert json.loads((out / "results.json").read_text())["progress"] == first["progress"]
    last = MTRPolicy.load(out / "last.pt")
    assert last.progress == {"pretrain": 1, "finetune": 1}
    assert last.metadata["args"]["finetune_epochs"] == 1  # the arguments travel inside the checkpoint
    for name in ("pretrained.pt", "final.pt"):  # end products: weights without optimizer state
        assert MTRPolicy.load(out / name)._optimizer is None
    assert MTRPolicy.load(out / "pretrained.pt").progress == {"pretrain": 1, "finetune": 0}
    assert len(list((tmp_path / "cache").glob("*.npz"))) == 2  # one rollout per stage, cached
    if importlib.util.find_spec("tensorboard") is not None:  # the optional extra: scalars per step
        assert list((out / "tb").glob("events.out.tfevents.*"))
    else:
        assert not (out / "tb").exists()
    capsys.readouterr()

    second = train_mtr.main(
        TINY_RUN + cache + ["--pretrain-epochs", "1", "--finetune-epochs", "2", "--out-dir", str(out), "--resume"]
    )
    log = capsys.readouterr().out
    assert "resumed from" in log and "rollout cache:" in log  # the frames came from the cache
    assert "[pretrain]" not in log and "pretrain data" not in log  # pretraining was done
    assert log.count("[finetune] epoch") == 1 and "[finetune] epoch 2/2" in log
    assert second["progress"] == {"pretrain": 1, "finetune": 2}
    assert MTRPolicy.load(out / "last.pt").progress == {"pretrain": 1, "finetune": 2}
    assert json.loads((out / "args.json").read_text())["finetune_epochs"] == 2

    # The data would be rebuilt from changed arguments: refused, naming every field that differs.
    changed = (
        TINY_RUN
        + cache
        + [
            "--finetune-epochs",
            "3",
            "--out-dir",
            str(out),
            "--resume",
            "--seed",
            "1",
            "--strategy",
            "one_to_one_t0",
            "--lr",
            "0.01",
        ]
    )
    with pytest.raises(ValueError, match="differ") as error:
        train_mtr.main(changed)
    message = str(error.value)
    for name in ("seed", "strategy", "lr"):
        assert f"{name}:" in message
    assert "finetune_epochs:" not in message and "[finetune]" not in capsys.readouterr().out
    assert MTRPolicy.load(out / "last.pt").progress == {"pretrain": 1, "finetune": 2}  # nothing ran
    # args.json is for people: the checkpoint's own copy decides, so a stale or missing one changes nothing.
    (out / "args.json").write_text(json.dumps({"seed": 99}))
    with pytest.raises(ValueError, match="seed: 0 -> 1"):
        train_mtr.main(changed)


def test_run_folders_are_protected(tmp_path):
    out = tmp_path / "run"
    run = TINY_RUN + [
        "--cache-dir",
        str(tmp_path / "cache"),
        "--eval-episodes",
        "0",
        "--pretrain-epochs",
        "1",
        "--finetune-epochs",
        "0",
        "--out-dir",
        str(out),
    ]
    with pytest.raises(ValueError, match="nothing to resume .* holds no run"):
        train_mtr.main(run + ["--resume"])
    train_mtr.main(run)
    before = (out / "last.pt").read_bytes()
    with pytest.raises(ValueError, match="holds a run .*--resume.*--overwrite"):
        train_mtr.main(run + ["--seed", "1"])
    assert (out / "last.pt").read_bytes() == before  # untouched
    # A run killed before its first epoch leaves only args.json: neither a new run nor a resume may use it.
    killed = tmp_path / "killed"
    killed.mkdir()
    (killed / "args.json").write_text("{}")
    dead = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True, text=True)
    orphan = killed / f".last.pt.{int(dead.stdout)}.abc123.tmp"  # v4c_env.fileio's temp name, its writer gone
    orphan.write_bytes(b"half a checkpoint")
    with pytest.raises(ValueError, match="holds a run"):
        train_mtr.main(run[:-1] + [str(killed)])
    with pytest.raises(ValueError, match="no last.pt"):
        train_mtr.main(run[:-1] + [str(killed), "--resume"])
    train_mtr.main(run[:-1] + [str(killed), "--overwrite", "--seed", "2"])
    assert MTRPolicy.load(killed / "last.pt").metadata["args"]["seed"] == 2
    assert not list(killed.glob(".*.tmp"))  # the orphan was cleaned up
    with pytest.raises(ValueError, match="exclude each other"):
        train_mtr.Args(resume=True, overwrite=True)


def test_user_errors_are_one_line_and_exit_2(tmp_path, capsys):
    cases = [
        ["--model", "[1]"],
        ["--model", '{"d_model": "wide"}'],
        ["--strategy", "nearest"],
        ["--epochs", "3"],
        ["--out-dir", str(tmp_path / "nothing"), "--resume"],
        ["--init-from", str(tmp_path / "missing.pt"), "--pretrain-epochs", "0", "--out-dir", str(tmp_path / "a")],
    ]
    (tmp_path / "file").write_text("x")
    cases.append(["--out-dir", str(tmp_path / "file")])
    (tmp_path / "junk.pt").write_bytes(b"junk")
    cases.append(["--init-from", str(tmp_path / "junk.pt"), "--pretrain-epochs", "0", "--out-dir", str(tmp_path / "b")])
    for argv in cases:
        with pytest.raises(SystemExit) as exit_info:
            sys.exit(train_mtr.cli(argv))
        err = capsys.readouterr().err
        assert exit_info.value.code == 2, argv
        assert len(err.strip().splitlines()) == 1 and "Traceback" not in err, (argv, err)
        assert "error" in err


def test_a_non_finite_loss_stops_the_run_with_exit_2(tmp_path, capsys):
    out = tmp_path / "run"
    argv = TINY_RUN + [
        "--cache-dir",
        str(tmp_path / "cache"),
        "--lr",
        "1e6",
        "--pretrain-epochs",
        "30",
        "--batch-size",
        "1",
        "--out-dir",
        str(out),
    ]
    assert train_mtr.cli(argv) == 2
    err = capsys.readouterr().err
    assert "non-finite loss" in err and len(err.strip().splitlines()) == 1
    assert not (out / "final.pt").exists()
    if (out / "last.pt").exists():  # a checkpoint written before the loss went bad is a good one
        MTRPolicy.load(out / "last.pt")


def test_data_parallel_run_with_two_processes(tmp_path):
    """torchrun, 2 local processes (gloo on CPU): each takes half of every batch, gradients are averaged,
    and both end with the same weights."""
    out = tmp_path / "ddp"
    argv = TINY_RUN + [
        "--cache-dir",
        str(tmp_path / "cache"),
        "--pretrain-epochs",
        "1",
        "--finetune-epochs",
        "1",
        "--eval-episodes",
        "0",
        "--batch-size",
        "4",
        "--threads",
        "1",  # one per process: the two processes fill the two cores
        "--out-dir",
        str(out),
    ]
    env = dict(os.environ, OMP_NUM_THREADS="1")
    command = [
        sys.executable,
        "-m",
        "torch.distributed.run",
        "--standalone",
        "--nproc-per-node",
        "2",
        train_mtr.__file__,
    ]
    result = subprocess.run(command + argv, capture_output=True, text=True, env=env, timeout=300)
    assert result.returncode == 0, result.stderr[-2000:]
    digests = dict(line.split()[1:4:2] for line in result.stdout.splitlines() if line.startswith("rank "))
    assert set(digests) == {"0", "1"} and digests["0"] == digests["1"]
    assert result.stdout.count("[pretrain] epoch 1/1") == 1  # rank 0 logs
    assert MTRPolicy.load(out / "final.pt").progress == {"pretrain": 1, "finetune": 1}


def test_bad_arguments_exit_with_a_message(capsys, tmp_path):
    with pytest.raises(SystemExit):
        train_mtr.parse_args(["--strategy", "nearest"])
    assert "strategy must be one of" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        train_mtr.main(["--model", '{"width": 3}', "--out-dir", str(tmp_path / "run"), "--cache-dir", str(tmp_path)])
    assert "unknown MTRConfig keys" in capsys.readouterr().err
    assert not (tmp_path / "run").exists()


@pytest.mark.parametrize(
    "kwargs, message",
    [
        ({"perception": "lidar9000"}, "unknown perception preset"),
        ({"strategy": "nearest"}, "strategy"),
        ({"scenes": 0}, "scenes"),
        ({"batch_size": 0}, "batch_size"),
        ({"eval_episodes": -1}, "eval_episodes"),
        ({"pretrain_epochs": -1}, "pretrain_epochs"),
        ({"threads": 0}, "threads"),
        ({"seed": -1}, "seed"),
        ({"scenes": True}, "scenes"),
        ({"lr": 0.0}, "lr"),
        ({"lr": float("nan")}, "lr"),
        ({"num_sweeps": 3}, "num_sweeps"),
        ({"model": "{bad json"}, "JSON"),
        ({"model": "[1]"}, "JSON object"),
        ({"model": '{"width": 3}'}, "unknown MTRConfig"),
        ({"model": '{"map_per_query": 9, "map_pool": 4}'}, "map_per_query"),
    ],
)
def test_args_are_checked_on_creation(kwargs, message):
    with pytest.raises(ValueError, match=message):
        train_mtr.Args(**kwargs)


def test_args_defaults_are_valid_and_zero_epochs_allowed():
    train_mtr.Args()
    train_mtr.Args(pretrain_epochs=0, num_sweeps=train_mtr.MIN_SWEEPS)


def test_help_describes_every_flag(capsys):
    with pytest.raises(SystemExit):
        train_mtr.parse_args(["--help"])
    text = " ".join(capsys.readouterr().out.split())
    for f in dataclasses.fields(train_mtr.Args):
        assert " ".join(f.metadata["help"].split()) in text, f.name
    assert "(default: many_to_one_past)" in text and "(default: 156)" in text


def test_finetuning_from_a_runs_pretrained_checkpoint_gives_the_full_runs_weights(tmp_path):
    # The ablation set and any two-step run rely on it: --init-from pretrained.pt, then finetuning,
    # ends with the weights of the run that pretrained and finetuned in one go.
    cache = ["--cache-dir", str(tmp_path / "cache")]
    full = tmp_path / "full"
    train_mtr.main(TINY_RUN + cache + ["--pretrain-epochs", "1", "--finetune-epochs", "2", "--out-dir", str(full)])
    two_step = tmp_path / "two_step"
    train_mtr.main(
        TINY_RUN
        + cache
        + ["--init-from", str(full / "pretrained.pt"), "--pretrain-epochs", "0", "--finetune-epochs", "2"]
        + ["--out-dir", str(two_step)]
    )
    a, b = MTRPolicy.load(full / "final.pt"), MTRPolicy.load(two_step / "final.pt")
    assert a.progress == b.progress == {"pretrain": 1, "finetune": 2}
    assert state_checksum({"model": a.model.state_dict()}) == state_checksum({"model": b.model.state_dict()})

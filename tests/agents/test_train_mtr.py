"""The training script end to end at a tiny size: pretrain, finetune, checkpoints, resume, evaluation."""

from __future__ import annotations

import json

import pytest
from mtr_tiny import TINY

from agents import train_mtr
from agents.mtr.policy import MTRPolicy

TINY_RUN = ["--scenes", "1", "--num-sweeps", "31", "--pretrain-episodes", "1", "--finetune-episodes", "1",
            "--eval-episodes", "1", "--batch-size", "3", "--model", json.dumps(TINY)]  # fmt: skip


def test_pretrain_finetune_evaluate_then_resume(tmp_path, capsys):
    out = tmp_path / "run"
    first = train_mtr.main(TINY_RUN + ["--pretrain-epochs", "1", "--finetune-epochs", "1", "--out-dir", str(out)])
    assert first["progress"] == {"pretrain": 1, "finetune": 1}
    for name in ("MTR", "ConstantVelocity"):
        assert set(first["results"][name]) == {"mAP_F", "non_linear_mAP_F", "ADE", "FDE", "mean_reward"}
        assert 0.0 <= first["results"][name]["mAP_F"] <= 1.0
    assert json.loads((out / "results.json").read_text())["progress"] == first["progress"]
    assert MTRPolicy.load(out / "last.pt").progress == {"pretrain": 1, "finetune": 1}
    capsys.readouterr()

    second = train_mtr.main(TINY_RUN + ["--pretrain-epochs", "1", "--finetune-epochs", "2", "--out-dir", str(out),
                                        "--resume"])  # fmt: skip
    log = capsys.readouterr().out
    assert "resumed from" in log
    assert "[pretrain]" not in log and "pretraining data" not in log  # pretraining was done
    assert log.count("[finetune] epoch") == 1 and "[finetune] epoch 2/2" in log
    assert second["progress"] == {"pretrain": 1, "finetune": 2}
    assert MTRPolicy.load(out / "last.pt").progress == {"pretrain": 1, "finetune": 2}


def test_bad_arguments_exit_with_a_message(capsys, tmp_path):
    with pytest.raises(SystemExit):
        train_mtr.parse_args(["--strategy", "nearest"])
    assert "--strategy must be one of" in capsys.readouterr().err
    with pytest.raises(ValueError, match="unknown MTRConfig keys"):
        train_mtr.main(["--model", '{"width": 3}', "--out-dir", str(tmp_path / "run")])
    assert not (tmp_path / "run").exists()

"""The MTR checkpoints shipped in the package (`agents/mtr/checkpoints/`), as zero-argument factories.

`v4c_env.forecasters.load_forecaster("mtr")` calls `finetuned()`, `load_forecaster("mtr-pretrained")`
calls `pretrained()` (entry points `v4c.forecasters` in pyproject.toml). How each file was trained, and
its training log, are in `agents/mtr/checkpoints/README.md`; `ablation(name)` loads the ablation
checkpoints listed there (their pretrained weights, the four matching strategies, and no pretraining).
"""

from __future__ import annotations

from pathlib import Path

from agents.mtr.policy import MTRPolicy

CHECKPOINTS = Path(__file__).resolve().parent / "checkpoints"
FINETUNED = CHECKPOINTS / "mtr_valeo4cast.pt"
PRETRAINED = CHECKPOINTS / "mtr_pretrained.pt"
ABLATIONS = ("pretrained", "one_to_one_t0", "one_to_one_past", "many_to_one_t0", "many_to_one_past", "no_pretraining")


def _load(path: Path) -> MTRPolicy:
    if not path.is_file():
        raise FileNotFoundError(f"shipped MTR checkpoint {path} is missing (a checkout without package data?)")
    return MTRPolicy.load(path)


def finetuned() -> MTRPolicy:
    """The default MTR: pretrained on oracle perception, finetuned on `valeo4cast` with many-to-one /
    mean-past matching (the `mtr` forecaster)."""
    return _load(FINETUNED)


def pretrained() -> MTRPolicy:
    """The same model after pretraining only (the `mtr-pretrained` forecaster)."""
    return _load(PRETRAINED)


def ablation(name: str) -> MTRPolicy:
    """An ablation checkpoint: one run's pretrained weights (`pretrained`), finetuned from them with
    one of the four matching strategies, or `no_pretraining` (finetuned only). Today that run is the
    shipped pair's. A ValueError for an unknown name."""
    if name not in ABLATIONS:
        raise ValueError(f"unknown MTR ablation {name!r}; valid names: {', '.join(ABLATIONS)}")
    return _load(CHECKPOINTS / f"ablation_{name}.pt")


# `mtr --checkpoint PATH` (and `mtr-pretrained --checkpoint PATH`) loads PATH as an MTR: the names
# stand for the model, the factories for its shipped weights.
finetuned.load = MTRPolicy.load
pretrained.load = MTRPolicy.load

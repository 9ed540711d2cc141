"""Shared fixtures: the real AV2 logs of ../shared/av2_mini (tests skip cleanly without them)."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
AV2_MINI = Path(os.environ.get("V4C_AV2_MINI", REPO.parent / "shared" / "av2_mini"))
REFERENCE = AV2_MINI.parent / "reference" / "av2_mini_stats.json"


@pytest.fixture(scope="session")
def av2_mini_dir() -> Path:
    if not (AV2_MINI.is_dir() and any(AV2_MINI.glob("*/annotations.feather"))):
        pytest.skip(f"real AV2 logs not found at {AV2_MINI}")
    pytest.importorskip("av2", reason="the av2 extra is not installed")
    return AV2_MINI


@pytest.fixture(scope="session")
def av2_scenes(av2_mini_dir):
    from v4c_env.worlds.av2 import load_scenes

    return load_scenes(av2_mini_dir)


@pytest.fixture(scope="session")
def reference_stats() -> dict:
    import json

    if not REFERENCE.is_file():
        pytest.skip(f"reference figures not found at {REFERENCE}")
    return json.loads(REFERENCE.read_text())

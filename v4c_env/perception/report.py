"""The perception report: each preset's detections and tracks scored by the official AV2 evaluators.

For every preset and scene: simulate the ensembled detections (`detector.detect_scene`), track them
with AB3DMOT plus gap interpolation (`tracker.run_tracker`), then score the detections with the
official detection evaluator (CDS, AP; 150 m) and the tracks with the official tracking evaluator
(HOTA, MOTA, ID switches; 50 m). Seeds: scene i of a run uses `default_rng([seed, i])` for every
preset, so presets differ only by their parameters.
"""

from __future__ import annotations

import math
from typing import Sequence

import numpy as np

from v4c_env.perception.config import PRESETS, PerceptionConfig
from v4c_env.perception.detector import detect_scene
from v4c_env.scene import Scene

REPORT_FIELDS = ("CDS", "AP", "HOTA", "MOTA", "id_switches")
DEFAULT_PRESETS = tuple(PRESETS)


def parse_presets(text: str | Sequence[str] | None) -> tuple[str, ...]:
    """Preset names from "a,b,c" (or a sequence); unknown names are a ValueError listing the valid ones."""
    if text is None:
        return DEFAULT_PRESETS
    names = [n.strip() for n in (text.split(",") if isinstance(text, str) else text) if n.strip()]
    unknown = [n for n in names if n not in PRESETS]
    if unknown or not names:
        raise ValueError(f"unknown perception preset(s) {unknown or names}; valid presets: {', '.join(PRESETS)}")
    return tuple(dict.fromkeys(names))


def evaluate_config(
    scenes: Sequence[Scene],
    config: PerceptionConfig,
    seed: int = 0,
    sweeps: Sequence[int] | None = None,
) -> dict[str, float]:
    """CDS, AP (official detection evaluator) and HOTA, MOTA, id_switches (official tracking
    evaluator) of `config` on `scenes`.

    Args:
        sweeps: sweep indices scored in every scene (default all); detection and tracking always run
            over every sweep, so a subset changes what is scored, not the tracks.
    """
    from v4c_env.metrics.detection import evaluate_detections
    from v4c_env.metrics.tracking import evaluate_tracking
    from v4c_env.perception.tracker import run_tracker

    if not scenes:
        raise ValueError("the perception report needs at least one scene")
    detections = [detect_scene(s, config, np.random.default_rng([seed, i])) for i, s in enumerate(scenes)]
    tracks = [run_tracker(d).sweeps for d in detections]
    detection, _ = evaluate_detections(scenes, detections, sweeps=sweeps)
    tracking = evaluate_tracking(scenes, tracks, sweeps=sweeps)
    return {
        "CDS": detection["CDS"],
        "AP": detection["AP"],
        "HOTA": tracking["HOTA"],
        "MOTA": tracking["MOTA"],
        "id_switches": tracking["id_switches"],
    }


def perception_report(
    scenes: Sequence[Scene], presets: Sequence[str] = DEFAULT_PRESETS, seed: int = 0
) -> dict[str, dict[str, float]]:
    """{preset: {CDS, AP, HOTA, MOTA, id_switches}} on `scenes`."""
    return {name: evaluate_config(scenes, PerceptionConfig.preset(name), seed) for name in parse_presets(presets)}


def run_report(
    av2_dir: str | None = None,
    presets: str | Sequence[str] | None = None,
    num_scenes: int = 10,
    seed: int = 0,
) -> dict[str, dict[str, dict[str, float]]]:
    """The report on the synthetic `val` split (`num_scenes` scenes) and, with `av2_dir`, on every
    AV2 log under it: {"synthetic": {...}, "av2": {...}}."""
    names = parse_presets(presets)
    if not isinstance(num_scenes, int) or num_scenes < 1:
        raise ValueError(f"--scenes must be a positive integer, got {num_scenes!r}")
    from v4c_env.worlds import synthetic

    out = {"synthetic": perception_report(synthetic.generate_split("val", num_scenes), names, seed)}
    if av2_dir:
        from v4c_env.worlds.av2 import load_scenes

        out["av2"] = perception_report(load_scenes(av2_dir), names, seed)
    return out


def format_table(report: dict[str, dict[str, dict[str, float]]]) -> str:
    """A plain-text table per scene source."""

    width = 2 + max(len(f) for f in REPORT_FIELDS)

    def cell(value) -> str:
        if isinstance(value, int):
            return f"{value:>{width}d}"
        return f"{'nan':>{width}}" if value is None or not math.isfinite(value) else f"{value:>{width}.3f}"

    lines = []
    for source, rows in report.items():
        lines.append(f"{source}")
        lines.append(f"  {'preset':<12}" + "".join(f"{f:>{width}}" for f in REPORT_FIELDS))
        for preset, values in rows.items():
            lines.append(f"  {preset:<12}" + "".join(cell(values[f]) for f in REPORT_FIELDS))
    return "\n".join(lines)

"""`v4c benchmark ablations`: the paper's Tables 3-4 next to this project's figures.

Rows (DESIGN.md §4): no finetuning (the pretrained MTR), finetuning with each of the four matching
strategies, the best strategy without post-processing, and without pretraining; all under the
`valeo4cast` perception, on synthetic val and on the real logs of `av2_mini` when they are there.
Every row is a forecaster spec with an optional checkpoint; a row whose checkpoint is not there, or
whose forecaster does not load, is reported as missing (with why), never estimated.

The comparisons the paper draws (finetuning beats none, post-processing helps, pretraining helps) are
paired differences over the same episodes, with 95 % bootstrap intervals; each is called reproduced
(interval above 0 in the paper's direction), not resolved (interval across 0) or reversed.
"""

from __future__ import annotations

import dataclasses
import datetime
import json
import sys
import time
from dataclasses import dataclass
from pathlib import Path

from v4c_env.benchmark import bootstrap
from v4c_env.benchmark.cells import Data, Group, code_digest, run_group, scenes_of
from v4c_env.benchmark.executors import SerialExecutor
from v4c_env.benchmark.robustness import clean_json, machine
from v4c_env.benchmark.store import CellStore, check_writable
from v4c_env.fileio import atomic_write
from v4c_env.perception.config import PerceptionConfig

PERCEPTION = "valeo4cast"
CHECKPOINTS = Path("agents") / "mtr" / "checkpoints"
# The policy class that loads an MTR checkpoint (a module:Attr spec; v4c_env imports nothing of agents).
MTR_CLASS = "agents.mtr.policy:MTRPolicy"
AV2_CANDIDATES = (Path("..") / "shared" / "av2_mini", Path("/work/shared/av2_mini"))


@dataclass(frozen=True)
class Row:
    """One row of the ablation table.

    Attributes:
        name: the row's label.
        forecaster: what `load_forecaster` loads.
        checkpoint: a checkpoint file (relative paths: to the current folder, else to the project root).
        postprocess: with the static-mode post-processing.
        paper_map, paper_nonlinear: the paper's validation figures (%), None where it gives none.
    """

    name: str
    forecaster: str
    checkpoint: str | None = None
    postprocess: bool = True
    paper_map: float | None = None
    paper_nonlinear: float | None = None


@dataclass(frozen=True)
class Comparison:
    """A direction the paper reports: row `better` above row `worse` in mAP_f."""

    name: str
    better: str
    worse: str


NO_FINETUNING = "no finetuning (pretrained only)"
STRATEGY_ROWS = {
    "one_to_one_t0": "finetuned, one-to-one, t=0",
    "one_to_one_past": "finetuned, one-to-one, past",
    "many_to_one_t0": "finetuned, many-to-one, t=0",
    "many_to_one_past": "finetuned, many-to-one, past",
}
NO_POSTPROCESS = "many-to-one past without post-processing"
NO_PRETRAINING = "many-to-one past without pretraining"
SHIPPED_PRETRAINED = "shipped mtr-pretrained"
SHIPPED = "shipped mtr (many-to-one, past)"
SHIPPED_NO_POSTPROCESS = "shipped mtr without post-processing"
PAPER = {  # DESIGN.md §4: validation mAP_f / non-linear mAP_f (%)
    "one_to_one_t0": (62.1, 64.7),
    "one_to_one_past": (61.2, 60.2),
    "many_to_one_t0": (62.6, 65.0),
    "many_to_one_past": (63.0, 67.5),
}


def default_rows() -> tuple[Row, ...]:
    """The paper's rows on the ablation checkpoints (`agents/mtr/checkpoints/ablation_<name>.pt`: one
    run's pretrained weights, the four strategies finetuned from them, and one finetuned without
    pretraining), and the shipped `mtr-pretrained` / `mtr` next to them: today the same run, kept as
    rows of their own so that the set stays one run when the shipped pair is retrained."""

    def ckpt(name: str) -> str:
        return str(CHECKPOINTS / f"ablation_{name}.pt")

    rows = [Row(NO_FINETUNING, MTR_CLASS, ckpt("pretrained"), True, 43.3, 33.6)]
    rows += [Row(label, MTR_CLASS, ckpt(name), True, *PAPER[name]) for name, label in STRATEGY_ROWS.items()]
    rows += [
        Row(NO_POSTPROCESS, MTR_CLASS, ckpt("many_to_one_past"), False, 54.6, None),
        Row(NO_PRETRAINING, MTR_CLASS, ckpt("no_pretraining"), True, 62.9, None),
        Row(SHIPPED_PRETRAINED, "mtr-pretrained", None, True, 43.3, 33.6),
        Row(SHIPPED, "mtr", None, True, 63.0, 67.5),
        Row(SHIPPED_NO_POSTPROCESS, "mtr", None, False, 54.6, None),
    ]
    return tuple(rows)


def default_comparisons() -> tuple[Comparison, ...]:
    """The paper's directions: each strategy beats no finetuning; post-processing and pretraining help."""
    best = STRATEGY_ROWS["many_to_one_past"]
    out = [
        Comparison(f"finetuning ({name.replace('_', ' ')}) beats none", label, NO_FINETUNING)
        for name, label in STRATEGY_ROWS.items()
    ]
    out += [
        Comparison("post-processing helps (ablation model)", best, NO_POSTPROCESS),
        Comparison("pretraining helps", best, NO_PRETRAINING),
        Comparison("finetuning (shipped mtr) beats its pretraining", SHIPPED, SHIPPED_PRETRAINED),
        Comparison("post-processing helps (shipped mtr)", SHIPPED, SHIPPED_NO_POSTPROCESS),
    ]
    return tuple(out)


@dataclass(frozen=True)
class Source:
    """Episodes to evaluate every row on."""

    name: str
    data: Data


def find_av2(explicit: str | None) -> Path | None:
    """The av2_mini folder: `explicit` (which must exist), else the first default that does."""
    if explicit:
        path = Path(explicit)
        if not path.is_dir():
            raise ValueError(f"--av2 {explicit}: not a directory")
        return path
    return next((p for p in AV2_CANDIDATES if p.is_dir()), None)


def default_sources(av2: str | None, quick: bool) -> tuple[Source, ...]:
    sources = [
        Source("synthetic val", Data("synthetic:val", episodes=6 if quick else 16, resamples=50 if quick else 200))
    ]
    path = find_av2(av2)
    if path is not None:
        # Each log is one episode; repetitions draw new perception on the same logs.
        from v4c_env.worlds.av2 import log_dirs

        logs = len(log_dirs(path))
        sources.append(
            Source(
                f"av2 {path.name}",
                Data(f"av2:{path}", episodes=logs, seeds=2 if quick else 4, resamples=50 if quick else 200),
            )
        )
    return tuple(sources)


def resolve_checkpoint(checkpoint: str | None) -> Path | None:
    """An existing checkpoint path, relative to the current folder or else the project root; None if absent."""
    if checkpoint is None:
        return None
    path = Path(checkpoint)
    candidates = [path] if path.is_absolute() else [path, Path(__file__).resolve().parents[2] / path]
    return next((p.resolve() for p in candidates if p.is_file()), None)


def _availability(rows) -> dict[str, str | None]:
    """{row name: None if it can run, else why not}."""
    from v4c_env.forecasters import ForecasterError, load_forecaster

    out, loaded = {}, {}
    for row in rows:
        if row.checkpoint is not None and resolve_checkpoint(row.checkpoint) is None:
            out[row.name] = f"missing: no checkpoint {row.checkpoint}"
            continue
        key = (row.forecaster, row.checkpoint)
        if key not in loaded:
            try:
                ckpt = resolve_checkpoint(row.checkpoint)
                load_forecaster(row.forecaster, ckpt)
                loaded[key] = None
            except ForecasterError as error:
                loaded[key] = f"missing: {error}"
        out[row.name] = loaded[key]
    return out


def _groups(rows, available, data: Data, progress: bool) -> list[Group]:
    config = PerceptionConfig.preset(PERCEPTION)
    flags: dict[tuple, list[bool]] = {}
    for row in rows:
        if available[row.name] is None:
            ckpt = resolve_checkpoint(row.checkpoint)
            flags.setdefault((row.forecaster, str(ckpt) if ckpt else None), []).append(row.postprocess)
    return [Group(spec, config, tuple(sorted(set(pp))), data, ckpt, progress) for (spec, ckpt), pp in flags.items()]


def run(rows, sources, out, *, quick: bool = False, progress: bool = True, comparisons=None) -> dict:
    """Evaluate every available row on every source (resuming from `out/cells`); write results.json and
    results.md under `out`."""
    start = time.perf_counter()
    out = check_writable(out)
    store = CellStore(out / "cells")
    comparisons = default_comparisons() if comparisons is None else comparisons
    available = _availability(rows)
    results = {
        "rows": [r.__dict__ for r in rows],
        "available": available,
        "sources": {},
        "comparisons": {},
        "perception": PERCEPTION,
        "quick": quick,
    }
    code = code_digest()
    for source in sources:
        source = dataclasses.replace(source, data=dataclasses.replace(source.data, code=code))
        try:
            scenes_of(source.data.scenes, source.data.episodes)
        except (ValueError, FileNotFoundError, ImportError) as error:
            results["sources"][source.name] = {"skipped": str(error)}
            print(f"ablations: {source.name} skipped: {error}", file=sys.stderr)
            continue
        groups = _groups(rows, available, source.data, progress)
        cells = {}
        todo = []
        for group in groups:
            wanted = []
            for cell in group.cells():
                saved = store.load(cell)
                if saved is None:
                    wanted.append(cell.postprocess)
                else:
                    cells[(cell.forecaster, cell.checkpoint, cell.postprocess)] = saved
            if wanted:
                todo.append(
                    Group(group.forecaster, group.config, tuple(wanted), group.data, group.checkpoint, progress)
                )
        by_key = {c.key: c for g in groups for c in g.cells()}

        def save(result, by_key=by_key, cells=cells):
            cell = by_key[result["key"]]
            store.save(cell, result)
            cells[(cell.forecaster, cell.checkpoint, cell.postprocess)] = result

        SerialExecutor().run(run_group, todo, save)
        figures = {}
        for row in rows:
            if available[row.name] is not None:
                continue
            ckpt = resolve_checkpoint(row.checkpoint)
            figures[row.name] = cells[(row.forecaster, str(ckpt) if ckpt else None, row.postprocess)]
        results["sources"][source.name] = {
            "scenes": source.data.scenes,
            "episodes": source.data.episodes * source.data.seeds,
            "resamples": source.data.resamples,
            "rows": {n: _summary(c) for n, c in figures.items()},
        }
        results["comparisons"][source.name] = [_compare(c, figures) for c in comparisons]
    results["wall_s"] = time.perf_counter() - start
    results["machine"] = machine()
    results["date"] = datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds")
    atomic_write(out / "results.json", lambda f: json.dump(clean_json(results), f, indent=1), binary=False)
    atomic_write(out / "results.md", lambda f: f.write("# Ablations\n\n" + format_table(results) + "\n"), binary=False)
    return results


def _summary(cell: dict) -> dict:
    out = {}
    for name in ("mAP_F", "non_linear_mAP_F"):
        low, high = bootstrap.percentile_interval(cell["replicates"][name])
        out[name] = {"value": 100 * cell["metrics"][name], "low": 100 * low, "high": 100 * high}
    out["replicates"] = cell["replicates"]["mAP_F"]
    return out


def _compare(comparison: Comparison, figures: dict) -> dict:
    a, b = figures.get(comparison.better), figures.get(comparison.worse)
    entry = {"name": comparison.name, "better": comparison.better, "worse": comparison.worse}
    if a is None or b is None:
        entry["verdict"] = "missing row"
        return entry
    diff = a["metrics"]["mAP_F"] - b["metrics"]["mAP_F"]
    low, high = bootstrap.interval_of_difference(a["replicates"]["mAP_F"], b["replicates"]["mAP_F"])
    verdict = "reproduced" if low > 0 else ("reversed" if high < 0 else "not resolved (interval spans 0)")
    entry.update(diff=100 * diff, low=100 * low, high=100 * high, verdict=verdict)
    return entry


def _fmt(entry) -> str:
    if not entry:
        return "-"
    return f"{entry['value']:.1f} [{entry['low']:.1f}, {entry['high']:.1f}]"


def format_table(results: dict) -> str:
    names = [s for s, v in results["sources"].items() if "rows" in v]
    header = ["row", "paper mAP_f", "paper non-lin."]
    for s in names:
        header += [f"{s} mAP_f [95% CI]", f"{s} non-lin."]
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    for row in results["rows"]:
        why = results["available"][row["name"]]
        cells = [
            row["name"].strip(),
            f"{row['paper_map']}" if row["paper_map"] is not None else "-",
            f"{row['paper_nonlinear']}" if row["paper_nonlinear"] is not None else "-",
        ]
        for s in names:
            fig = results["sources"][s]["rows"].get(row["name"])
            if fig is None:
                cells += ["missing" if why else "-", ""]
            else:
                cells += [_fmt(fig["mAP_F"]), _fmt(fig["non_linear_mAP_F"])]
        lines.append("| " + " | ".join(cells) + " |")
    lines.append("")
    lines.append(f"perception {results['perception']}; mAP_f in %; intervals: 95 % bootstrap over episodes.")
    for name, why in results["available"].items():
        if why:
            lines.append(f"- {name.strip()}: {why}")
    for s, v in results["sources"].items():
        if "skipped" in v:
            lines.append(f"{s}: skipped ({v['skipped']})")
            continue
        lines.append(f"\n{s} ({v['episodes']} episodes): the paper's directions, mAP_f difference [95 % paired CI]")
        for c in results["comparisons"][s]:
            if "diff" in c:
                lines.append(f"- {c['name']}: {c['diff']:+.1f} [{c['low']:+.1f}, {c['high']:+.1f}] -> {c['verdict']}")
            else:
                lines.append(f"- {c['name']}: {c['verdict']}")
    return "\n".join(lines)


def default_out(quick: bool) -> Path:
    day = datetime.datetime.now(datetime.timezone.utc).strftime("%Y-%m-%d")
    return Path("runs") / "ablations" / (f"{day}-quick" if quick else day)


__all__ = ["Comparison", "Row", "Source", "default_rows", "default_sources", "format_table", "run"]

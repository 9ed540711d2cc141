"""`v4c perf` with no name: every speed benchmark of the project, shortened, in one table.

Each benchmark module of this package (`metrics`, `tracker`, `env`, and `scenes` / `model` where this
version has them) runs with smaller sizes than its own command uses, so that the whole suite takes a
few minutes on 2 cores; each ratio is measured in the same run as its reference. The summary table
gives one line per figure (what, V4C, reference, ratio); each benchmark's own table follows it.
"""

from __future__ import annotations

import importlib
import importlib.util
import inspect
import os
import platform
import time

# (module, keyword arguments of its run() that shorten it); arguments a module's run() does not take
# are left out, so a benchmark keeps working here when its signature changes.
SUITE = (
    ("metrics", {"sizes": (2048, 8192)}),
    ("tracker", {"num_sweeps": 150, "batched_passes": 3}),
    ("env", {"steps": 2000}),
    ("scenes", {"quick": True}),
    ("model", {"quick": True}),
)


def run() -> dict:
    """{name: {"result", "wall_s"} or {"skipped": why}} for every benchmark of SUITE."""
    out = {"machine": _machine()}
    for name, kwargs in SUITE:
        module_name = f"v4c_env.perf.{name}"
        if importlib.util.find_spec(module_name) is None:
            out[name] = {"skipped": "not in this version"}
            continue
        module = importlib.import_module(module_name)
        accepted = inspect.signature(module.run).parameters
        start = time.perf_counter()
        try:
            result = module.run(**{k: v for k, v in kwargs.items() if k in accepted})
        except ImportError as error:  # an optional extra (av2 for the official evaluator) missing
            out[name] = {"skipped": f"needs {error.name or error}"}
            continue
        out[name] = {"result": result, "wall_s": time.perf_counter() - start}
    return out


def _machine() -> dict:
    """CPUs and the load average when the suite started: a busy machine slows every wall-clock figure."""
    cpus = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    return {
        "platform": platform.platform(),
        "processor": platform.processor() or platform.machine(),
        "cpus": cpus,
        "load_average_1min": load,
    }


def _metrics_rows(r: dict) -> list[tuple]:
    return [
        (
            f"forecasting metric, {row['gt_agents']} GT agents",
            f"{row['v4c_s']:.4f} s",
            f"official av2 {row['official_s']:.3f} s",
            f"{row['speedup']:.0f}x faster",
        )
        for row in r["rows"]
    ]


def _tracker_rows(r: dict) -> list[tuple]:
    b, f = r["batched"], r["filterpy"]
    return [
        (
            "AB3DMOT tracker, batched backend",
            f"{b['fps']:.0f} frames/s",
            f"filterpy {f['fps']:.1f} frames/s",
            f"{r['ratio_batched_over_filterpy']:.0f}x faster" + ("" if r["same_tracks"] else ", TRACKS DIFFER"),
        ),
        (
            "  vs the seed's public AB3DMOT (paper)",
            f"{b['fps']:.0f} frames/s",
            f"{r['reference_fps']['seed_public_ab3dmot']} frames/s",
            f"{b['fps'] / r['reference_fps']['seed_public_ab3dmot']:.0f}x",
        ),
    ]


def _env_rows(r: dict) -> list[tuple]:
    cv = r["constant_velocity"]
    rows = [
        ("env step(), constant-velocity actions", f"{cv['steps_per_s']:.0f} steps/s", "", ""),
        ("env with resets (cached scenes)", f"{cv['steps_per_s_with_resets']:.0f} steps/s", "", ""),
        ("env reset (perception of a scene)", f"{cv['reset_s']:.3f} s", "", ""),
        ("env memory", f"{r['memory_mb']['env_after_steps']:.0f} MB after {r['memory_mb']['steps']} steps", "", ""),
    ]
    fresh = r.get("constant_velocity_new_scenes")
    if fresh:
        rows.insert(
            3,
            (
                "env, a new synthetic scene every reset",
                f"{fresh['steps_per_s_with_resets']:.0f} steps/s",
                f"cached scenes {cv['steps_per_s_with_resets']:.0f}",
                "",
            ),
        )
    lean = r.get("constant_velocity_no_targets")
    if lean:
        rows.insert(
            1,
            (
                "env step(), include_targets=False",
                f"{lean['steps_per_s']:.0f} steps/s",
                f"with targets {cv['steps_per_s']:.0f}",
                f"{lean['steps_per_s'] / cv['steps_per_s']:.2f}x",
            ),
        )
    return rows


def _model_rows(r: dict) -> list[tuple]:
    i, t = r["inference"], r["training"]
    return [
        (f"MTR inference, {i['tracks']} tracks", f"{i['ms_per_step']:.1f} ms/step", f"{r['parameters']:,} params", ""),
        ("MTR training, 1 thread", f"{t['samples_per_s']:.2f} samples/s", f"batch {t['batch_size']}", ""),
        (
            f"MTR training, {t['default_threads']} threads",
            f"{t['default_threads_seconds_per_step']:.2f} s/step",
            f"1 thread {t['seconds_per_step']:.2f} s/step",
            f"{t['seconds_per_step'] / t['default_threads_seconds_per_step']:.2f}x",
        ),
    ]


_SUMMARIES = {"metrics": _metrics_rows, "tracker": _tracker_rows, "env": _env_rows, "model": _model_rows}


def format_table(result: dict) -> str:
    rows = [("figure", "V4C", "reference", "ratio")]
    details, notes = [], []
    for name, entry in result.items():
        if name == "machine":
            notes.append(
                f"machine: {entry['cpus']} CPUs, load average {entry['load_average_1min']:.1f} at the start "
                f"({entry['processor']}, {entry['platform']})"
            )
            continue
        if "skipped" in entry:
            notes.append(f"{name}: skipped ({entry['skipped']})")
            continue
        summary = _SUMMARIES.get(name)
        if summary is not None:
            try:
                rows += summary(entry["result"])
            except (KeyError, TypeError, ZeroDivisionError):
                notes.append(f"{name}: no summary for this result's layout; see its table below")
        module = importlib.import_module(f"v4c_env.perf.{name}")
        details.append(f"## {name} ({entry['wall_s']:.0f} s)\n{module.format_table(entry['result'])}")
    widths = [max(len(str(r[i])) for r in rows) for i in range(4)]
    lines = ["  ".join(str(c).ljust(w) for c, w in zip(r, widths)).rstrip() for r in rows]
    lines.insert(1, "  ".join("-" * w for w in widths))
    return "\n".join(lines + [""] + notes + [""] + details)

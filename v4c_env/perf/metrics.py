"""`v4c perf metrics`: the official forecasting evaluator and V4C's on the same inputs, at three sizes.

The workload is synthetic and deterministic (official formats, no data needed): 2 Hz logs of 32 frames
in which about 45 tracks (the class mix of real AV2 logs) move around a driving ego and drop out now
and then, so that futures of every length 1..6 occur; a forecast of 5 noisy modes for 90 % of the
boxes, plus false positives, with distinct detection scores. Sizes are counted in ground-truth agents
(boxes with a future within 50 m): about 2k, 8k and 32k.

Times are in-process wall-clock seconds, the best of 5 runs for V4C and of 2 for the official
evaluator (1 at the largest size), with the garbage collector off while timing (as timeit does):
`official` is `av2.evaluation.forecasting.eval.evaluate` on
deep copies (it mutates its inputs; the copy is not timed), `v4c` is `v4c_env.metrics.forecasting.
evaluate` on the same dicts (conversion included), `v4c_arrays` is `evaluate_arrays` on arrays built
beforehand (the environment calls `evaluate_scored`, the same cells with the ground truth scored once
per scene and, for its float64 forecasts, one compiled kernel; tests/metrics/test_forecasting_frame.py
holds it to `evaluate_arrays`). Each run also checks that every cell agrees.
"""

from __future__ import annotations

import contextlib
import copy
import functools
import gc
import io
import time

import numpy as np

from v4c_env.metrics import forecasting

SIZES = (2048, 8192, 32768)
FRAMES_PER_LOG = 32
TRACKS_PER_LOG = 40
# Approximate class mix of real AV2 sensor logs (share of agents).
CLASS_MIX = {
    "REGULAR_VEHICLE": 0.48,
    "PEDESTRIAN": 0.21,
    "BOLLARD": 0.13,
    "BICYCLE": 0.07,
    "SIGN": 0.03,
    "MOTORCYCLE": 0.02,
    "BOX_TRUCK": 0.02,
    "CONSTRUCTION_CONE": 0.02,
    "BUS": 0.02,
}


def make_inputs(num_agents: int, seed: int = 0) -> tuple[dict, dict, int]:
    """(predictions, ground_truth, number of ground-truth agents) in the official formats."""
    rng = np.random.default_rng(seed)
    names = np.array(list(CLASS_MIX))
    mix = np.array(list(CLASS_MIX.values()))
    mix = mix / mix.sum()
    gt: dict = {}
    preds: dict = {}
    count = 0
    log = 0
    steps = np.arange(1, 7)[:, None] * 0.5
    while count < num_agents:
        log_id = f"perf-{seed}-{log:04d}"
        cls = rng.choice(len(names), size=TRACKS_PER_LOG, p=mix)
        start = rng.uniform(-40, 40, size=(TRACKS_PER_LOG, 2))
        speed = np.where(np.isin(names[cls], ["BOLLARD", "SIGN", "CONSTRUCTION_CONE"]), 0.0, 1.0)
        vel = rng.normal(0, 3, size=(TRACKS_PER_LOG, 2)) * speed[:, None]
        turn = rng.normal(0, 0.3, size=(TRACKS_PER_LOG, 2)) * speed[:, None]
        present = rng.random((FRAMES_PER_LOG, TRACKS_PER_LOG)) < 0.93
        frames, frame_preds = [], {}
        for f in range(FRAMES_PER_LOG):
            t = f * 0.5
            ego = np.array([2.0 * t, 0.0, 0.0])
            xy_all = start + vel * t + turn * t**2
            idx = np.flatnonzero(present[f])
            n = len(idx)
            xy = xy_all[idx]
            ts = 10**9 + f * 500_000_000
            frames.append(
                {
                    "translation_m": np.column_stack([xy, np.ones(n)]),
                    "size": np.ones((n, 3)),
                    "yaw": np.zeros(n),
                    "velocity_m_per_s": np.column_stack([vel[idx], np.zeros(n)]),
                    "label": cls[idx].astype(np.int64),
                    "name": names[cls[idx]],
                    "track_id": np.array([f"{log_id}-{i}" for i in idx]),
                    "ego_translation_m": np.tile(ego, (n, 1)),
                    "timestamp_ns": ts,
                    "seq_id": log_id,
                }
            )
            agents = []
            for j, i in enumerate(idx):
                if rng.random() < 0.1:
                    continue  # a miss
                future = start[i] + vel[i] * (t + steps) + turn[i] * (t + steps) ** 2
                agents.append(_agent(rng, xy[j], future, names[cls[i]]))
            for _ in range(rng.poisson(4)):  # false positives
                cur = ego[:2] + rng.uniform(-45, 45, size=2)
                future = cur + steps * rng.normal(0, 2, size=2)
                agents.append(_agent(rng, cur, future, names[rng.choice(len(names), p=mix)]))
            frame_preds[ts] = agents
        gt[log_id] = frames
        preds[log_id] = frame_preds
        count += _count_agents(frames)
        log += 1
    return preds, gt, count


def _agent(rng, cur, future, name) -> dict:
    noise = rng.choice([0.05, 0.3, 1.0, 3.0])
    modes = future[None] + rng.normal(0, noise, size=(5, 6, 2)) * np.linspace(0.2, 1, 6)[None, :, None]
    score = rng.random(5)
    return {
        "prediction_m": modes,
        "score": score / score.sum(),
        "detection_score": float(rng.random()),
        "current_translation_m": cur + rng.normal(0, 0.2, size=2),
        "name": str(name),
        "instance_id": 0,
    }


def _count_agents(frames) -> int:
    gt = forecasting.ground_truth_from_official({"log": frames})
    return int((np.linalg.norm(gt.xy - gt.ego_xy, axis=1) < 50).sum())


def _time(fn, repeat: int) -> float:
    """Best wall-clock time of `repeat` calls, the garbage collector off during each (as timeit)."""
    best = np.inf
    for _ in range(repeat):
        gc.collect()
        gc.disable()
        try:
            start = time.perf_counter()
            fn()
            best = min(best, time.perf_counter() - start)
        finally:
            gc.enable()
    return best


def run(sizes=SIZES) -> dict:
    """Times (s) of the official evaluator and V4C's at each size, their ratio, and the largest cell gap."""
    from av2.evaluation.forecasting import eval as av2_eval

    rows = []
    for size in sizes:
        preds, gt, agents = make_inputs(size)
        num_preds = sum(len(a) for frames in preds.values() for a in frames.values())
        t_official = np.inf
        for _ in range(2 if size <= 8192 else 1):  # best of two where it is affordable
            p_copy, g_copy = copy.deepcopy(preds), copy.deepcopy(gt)
            holder = {}

            def official_run(holder=holder, p_copy=p_copy, g_copy=g_copy):
                with contextlib.redirect_stderr(io.StringIO()):  # tqdm
                    holder["result"] = av2_eval.evaluate(p_copy, g_copy, 5, 50, None)

            t_official = min(t_official, _time(official_run, 1))
            official = holder["result"]

        ours = forecasting.evaluate(preds, gt, top_k=5, max_range_m=50)
        t_ours = _time(functools.partial(forecasting.evaluate, preds, gt, top_k=5, max_range_m=50), 5)
        g_arr = forecasting.ground_truth_from_official(gt, 50)
        p_arr, _ = forecasting.predictions_from_official(preds, g_arr)
        t_arrays = _time(functools.partial(forecasting.evaluate_arrays, p_arr, g_arr, top_k=5, max_range_m=50), 5)
        rows.append(
            {
                "gt_agents": agents,
                "predictions": num_preds,
                "official_s": t_official,
                "v4c_s": t_ours,
                "v4c_arrays_s": t_arrays,
                "speedup": t_official / t_ours,
                "speedup_arrays": t_official / t_arrays,
                "v4c_us_per_agent": 1e6 * t_ours / agents,
                "max_cell_difference": _max_difference(ours.cells, official),
            }
        )
    return {"benchmark": "metrics", "top_k": 5, "max_range_m": 50, "rows": rows}


def _max_difference(ours: dict, official: dict) -> float:
    worst = 0.0
    for profile, classes in official.items():
        for name, metrics in classes.items():
            for key, value in metrics.items():
                mine = ours[profile][name][key]
                if np.isnan(value) != np.isnan(mine):
                    return float("inf")
                if not np.isnan(value):
                    worst = max(worst, abs(mine - float(value)))
    return worst


def format_table(result: dict) -> str:
    head = (
        f"{'GT agents':>9} {'preds':>7} {'official s':>10} {'v4c s':>8} {'arrays s':>8} "
        f"{'speedup':>8} {'(arrays)':>8} {'us/agent':>8} {'max diff':>8}"
    )
    lines = [f"forecasting metric, top_k={result['top_k']}, max_range_m={result['max_range_m']}", head]
    for r in result["rows"]:
        lines.append(
            f"{r['gt_agents']:>9} {r['predictions']:>7} {r['official_s']:>10.3f} {r['v4c_s']:>8.4f} "
            f"{r['v4c_arrays_s']:>8.4f} {r['speedup']:>7.0f}x {r['speedup_arrays']:>7.0f}x "
            f"{r['v4c_us_per_agent']:>8.2f} {r['max_cell_difference']:>8.1e}"
        )
    return "\n".join(lines)


__all__ = ["run", "format_table", "make_inputs"]

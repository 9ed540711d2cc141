"""`v4c perf model`: size and speed of the shipped MTR forecaster (`load_forecaster("mtr")`).

Reported: the number of parameters; inference milliseconds per env step (one `predict` of an
observation with 128 live tracks and the map, the env's default `max_tracks`: slots beyond the
scene's own tracks are filled with copies of them moved a few metres, so every slot is decoded); and
training samples (frames) per second of one pass over rollout frames at the training script's default
batch size and decoded-agent cap, with a fresh model of the same configuration (the shipped weights
stay untouched; its intention points are fitted and one step is run before the clock starts).

Inference and the first training pass run on one thread (`torch.set_num_threads(1)`); a second pass
runs on the training script's default threads (`--threads`, 2), the rate the default recipe trains
at. Wall clock, best of several predict calls (a shared machine's other load only ever slows a call
down). `v4c_env` does not import `agents` statically: the model comes through the forecaster
registry, its training helpers through importlib.
"""

from __future__ import annotations

import importlib
import platform
import time

import numpy as np

TRACKS = 128


def _observation(tracks: int, scenes="synthetic:train", seed: int = 0) -> dict:
    """An observation of the default env with `tracks` live slots (copies of live tracks moved 3-9 m)."""
    import gymnasium as gym

    import v4c_env  # noqa: F401  (registers V4CForecast-v0)

    env = gym.make("V4CForecast-v0", scenes=scenes, max_tracks=tracks, include_targets=False)
    obs, _ = env.reset(seed=seed)
    for _ in range(4):  # a few steps in: the tracks have histories
        obs, *_ = env.step(env.action_space.sample())
    env.close()
    obs = {k: np.array(v) for k, v in obs.items()}
    live = int(obs["track_valid"].astype(bool).sum())
    rng = np.random.default_rng(seed)
    for slot in range(live, tracks):
        source = slot % max(live, 1)
        for key in ("tracks", "tracks_mask", "track_class"):
            obs[key][slot] = obs[key][source]
        obs["tracks"][slot, :, :2] += rng.uniform(3.0, 9.0, 2) * rng.choice([-1, 1], 2)
        obs["track_valid"][slot] = 1
    return obs


def _training_frames(episodes: int, scenes="synthetic:train", seed: int = 0) -> list:
    data = importlib.import_module("agents.mtr.data")
    return data.collect_frames(episodes, "many_to_one_past", seed, perception="valeo4cast", scenes=scenes)


def run(quick: bool = False, forecaster=None, tracks: int = TRACKS, scenes="synthetic:train") -> dict:
    """Measure the shipped MTR (or `forecaster`, an MTRPolicy).

    Args:
        quick: fewer predict calls and training frames (the `v4c perf` suite).
        tracks: live tracks of the timed observation.
        scenes: the env's scene source for the observation and the training frames.

    Returns:
        dict: `parameters`, `config`, `inference` {tracks, ms_per_step (best), ms_per_step_median,
        calls}, `training` {frames, batch_size, max_agents, steps (per pass), samples_per_s,
        seconds_per_step, seconds (the one-thread pass), default_threads, default_threads_samples_per_s,
        default_threads_seconds_per_step}, `machine`, `torch`, `threads` (of inference).
    """
    import torch

    from v4c_env.forecasters import load_forecaster

    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        policy = forecaster if forecaster is not None else load_forecaster("mtr")
        obs = _observation(tracks, scenes)
        policy.predict(obs)  # warm-up: first-call allocations
        times = []
        for _ in range(3 if quick else 10):
            t = time.perf_counter()
            policy.predict(obs)
            times.append(time.perf_counter() - t)
        defaults = importlib.import_module("agents.train_mtr").Args()
        frames = _training_frames(1, scenes)[: 8 if quick else 32]
        fresh = type(policy)(policy.config, seed=0)
        fit = dict(batch_size=defaults.batch_size, max_agents=defaults.max_agents or None, log=None)
        fresh.learn(frames, epochs=0, **fit)  # fits the intention points, untimed
        # one untimed step first: the first step of a process pays torch's one-off set-up (2.9 s against
        # 0.4 s on one thread), which the pass timed first would otherwise carry alone
        fresh.learn(frames[: defaults.batch_size], epochs=1, **fit)
        passes, steps = [], 0
        for epoch, n in enumerate((1, defaults.threads), start=2):  # one pass (epoch) on each
            torch.set_num_threads(n)
            before = fresh.steps["pretrain"]
            t = time.perf_counter()
            fresh.learn(frames, epochs=epoch, **fit)
            passes.append(time.perf_counter() - t)
            steps = fresh.steps["pretrain"] - before
    finally:
        torch.set_num_threads(threads)
    return {
        "parameters": int(policy.num_parameters),
        "config": {
            k: getattr(policy.config, k) for k in ("d_model", "encoder_layers", "decoder_layers", "num_intentions")
        },
        "inference": {
            "tracks": tracks,
            "ms_per_step": 1000.0 * min(times),
            "ms_per_step_median": 1000.0 * float(np.median(times)),
            "calls": len(times),
        },
        "training": {
            "frames": len(frames),
            "batch_size": defaults.batch_size,
            "max_agents": defaults.max_agents,
            "steps": steps,
            "samples_per_s": len(frames) / passes[0],
            "seconds_per_step": passes[0] / steps,
            "seconds": passes[0],
            "default_threads": defaults.threads,
            "default_threads_samples_per_s": len(frames) / passes[1],
            "default_threads_seconds_per_step": passes[1] / steps,
        },
        "machine": f"{platform.machine()} {platform.processor() or ''}".strip(),
        "torch": torch.__version__,
        "threads": 1,
    }


def format_table(result: dict) -> str:
    i, t = result["inference"], result["training"]
    c = result["config"]
    rows = [
        f"MTR forecaster: {result['parameters']:,} parameters (d_model {c['d_model']}, {c['encoder_layers']} encoder / "
        f"{c['decoder_layers']} decoder layers, {c['num_intentions']} queries per class group), 1 thread",
        f"  inference  {i['tracks']} tracks: {i['ms_per_step']:.1f} ms/step best, {i['ms_per_step_median']:.1f} ms "
        f"median of {i['calls']}",
        f"  training   {t['samples_per_s']:.2f} samples (frames)/s at batch {t['batch_size']}, max {t['max_agents']} "
        f"agents/step ({t['frames']} frames, {t['steps']} steps, {t['seconds_per_step']:.2f} s/step)",
        f"  training   {t['default_threads_samples_per_s']:.2f} samples (frames)/s on {t['default_threads']} threads "
        f"(train_mtr's default), {t['default_threads_seconds_per_step']:.2f} s/step",
    ]
    return "\n".join(rows)

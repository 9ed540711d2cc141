"""`v4c perf env`: steps per second and memory of one V4CForecast-v0 at real AV2 density.

One environment on one core (the process is pinned to a single CPU while it runs), the default
configuration (synthetic scenes, `valeo4cast` perception: about 60-90 detections per sweep, the
AB3DMOT tracker, the map), driven by random and by constant-velocity actions. Reported: steps per
second of `step()` alone and with the episode resets counted in (a reset simulates the perception
of a whole scene; wall clock, and per second of process CPU time, which other jobs on a shared machine
do not inflate), the time of one reset, and the resident memory the environment adds after
10,000 steps. Each row starts after one untimed episode (the first call of each compiled kernel loads
it from numba's cache, or compiles it on a first run: seconds, once). Another row drives the same
scenes with `include_targets=False` (evaluation and benchmark runs, which need no finetuning
targets), and the last one the default env, where every
reset draws a new synthetic scene, generated (the on-disk scene cache off: a first run's cost).
"""

from __future__ import annotations

import os
import time

import numpy as np

STEPS = 10_000
NUM_SCENES = 8


def _rss_mb() -> float:
    try:
        with open("/proc/self/statm") as f:
            return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 1e6
    except OSError:
        import resource

        return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1e3


def _drive(env, policy, steps: int) -> dict:
    step_time = reset_time = 0.0
    cpu_time = 0.0  # step + reset, process CPU time: what a loaded machine does not inflate
    resets = 0
    detections = []
    # One untimed episode first: the compiled kernels load (or, on an empty numba cache, compile)
    # at their first call, a one-time cost that is not the env's speed.
    obs, _ = env.reset(seed=0)
    done = False
    while not done:
        obs, _, terminated, truncated, _ = env.step(policy(obs))
        done = terminated or truncated
    obs, _ = env.reset(seed=0)
    for _ in range(steps):
        action = policy(obs)
        t, c = time.perf_counter(), time.process_time()
        obs, _, terminated, truncated, _ = env.step(action)
        step_time += time.perf_counter() - t
        if terminated or truncated:
            t = time.perf_counter()
            obs, _ = env.reset()
            reset_time += time.perf_counter() - t
        cpu_time += time.process_time() - c
        if terminated or truncated:
            resets += 1
            detections.append(np.mean([len(d) for d in env.unwrapped.episode.detections]))
    return {
        "steps": steps,
        "resets": resets,
        "steps_per_s": steps / step_time,
        "steps_per_s_with_resets": steps / (step_time + reset_time),
        "steps_per_cpu_s_with_resets": steps / cpu_time,
        "reset_s": reset_time / max(resets, 1),
        "detections_per_sweep": float(np.mean(detections)) if detections else float("nan"),
    }


def _new_scenes(forecaster, steps: int) -> dict:
    """The default env (100,000 scenes: every reset a new one), scenes generated as on a first run."""
    import gymnasium as gym

    saved = os.environ.get("V4C_CACHE")
    os.environ["V4C_CACHE"] = "off"
    try:
        env = gym.make("V4CForecast-v0")
        try:
            return _drive(env, forecaster.predict, steps)
        finally:
            env.close()
    finally:
        if saved is None:
            del os.environ["V4C_CACHE"]
        else:
            os.environ["V4C_CACHE"] = saved


def run(steps: int = STEPS) -> dict:
    import gymnasium as gym

    import v4c_env  # noqa: F401
    from v4c_env.forecasters import load_forecaster

    affinity = os.sched_getaffinity(0) if hasattr(os, "sched_getaffinity") else None
    if affinity:
        os.sched_setaffinity(0, {min(affinity)})
    try:
        before = _rss_mb()
        env = gym.make("V4CForecast-v0", num_scenes=NUM_SCENES, scene_cache=NUM_SCENES)
        env.reset(seed=0)
        for i in range(NUM_SCENES):  # scenes generated once, as a training run's cache would hold them
            env.reset(options={"scene_index": i})
        space = env.action_space
        space.seed(0)

        def random_policy(obs):
            action = space.sample()
            action["trajectories"] = obs["tracks"][:, -1, None, None, :2] + action["trajectories"] * 0.01
            return action

        cv = load_forecaster("cv")  # by its registered name: v4c_env imports no baselines module
        if cv.num_modes != space["scores"].shape[1]:
            raise ValueError(
                f"the cv forecaster gives {cv.num_modes} modes, the default env takes {space['scores'].shape[1]}"
            )
        results = {
            "random": _drive(env, random_policy, min(steps, 2000)),
            "constant_velocity": _drive(env, cv.predict, steps),
        }
        results["memory_mb"] = {"env_after_steps": _rss_mb() - before, "steps": steps}
        env.close()
        lean = gym.make("V4CForecast-v0", num_scenes=NUM_SCENES, scene_cache=NUM_SCENES, include_targets=False)
        lean.reset(seed=0)
        for i in range(NUM_SCENES):
            lean.reset(options={"scene_index": i})
        results["constant_velocity_no_targets"] = _drive(lean, cv.predict, min(steps, 3000))
        lean.close()
        results["constant_velocity_new_scenes"] = _new_scenes(cv, min(steps, 1000))
    finally:
        if affinity:
            os.sched_setaffinity(0, affinity)
    return results


def format_table(result: dict) -> str:
    rows = [
        (
            "actions",
            "steps",
            "steps/s (step)",
            "steps/s (with resets)",
            "per CPU s (with resets)",
            "reset (s)",
            "detections/sweep",
        )
    ]
    for name in ("random", "constant_velocity", "constant_velocity_no_targets", "constant_velocity_new_scenes"):
        r = result[name]
        rows.append(
            (
                name,
                str(r["steps"]),
                f"{r['steps_per_s']:.0f}",
                f"{r['steps_per_s_with_resets']:.0f}",
                f"{r['steps_per_cpu_s_with_resets']:.0f}",
                f"{r['reset_s']:.3f}",
                f"{r['detections_per_sweep']:.0f}",
            )
        )
    widths = [max(len(r[i]) for r in rows) for i in range(len(rows[0]))]
    lines = ["  ".join(c.ljust(w) for c, w in zip(r, widths)) for r in rows]
    mem = result["memory_mb"]
    lines.append(f"memory added by one env after {mem['steps']} steps: {mem['env_after_steps']:.0f} MB")
    return "\n".join(lines)

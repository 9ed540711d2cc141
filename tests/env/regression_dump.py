"""The env's regression dump: every output of a few episodes per perception preset, flattened into named
arrays, so that a refactor of the environment can be checked to change nothing.

`python tests/env/regression_dump.py` rewrites the golden file from the current code (only do that when
an output is meant to change, and say why in the commit); `test_regression.py` compares against it.
The golden file was first written before the environment was split into `v4c_env/env/` (issue 12),
and rewritten once since, when the detector began drawing its error processes over each object's
annotated span only (new random draws, the same error laws; the perception report stayed in its bands).
"""

from __future__ import annotations

import hashlib
import sys
from pathlib import Path

import gymnasium as gym
import numpy as np

GOLDEN = Path(__file__).resolve().parent / "data" / "regression_dump.npz"
PRESETS = ("oracle", "valeo4cast", "noisy", "severe")
SEEDS = (0, 1)
# Small enough for a file under 2 MB, large enough that valeo4cast overflows the track slots.
ENV_KWARGS = dict(scenes="synthetic:val", num_scenes=2, max_tracks=32, max_map_polylines=48)
METRICS = ("mAP_F", "non_linear_mAP_F", "ADE", "FDE")
# Arrays above this many bytes are kept as a digest and a fingerprint only (the file stays < 2 MB).
FULL_BYTES = 16_384


def _stack(items: list[dict], prefix: str, out: dict) -> None:
    for key in items[0]:
        out[f"{prefix}/{key}"] = np.stack([np.asarray(item[key]) for item in items])


def episode_arrays(env, forecaster, seed: int, prefix: str) -> dict[str, np.ndarray]:
    """Observations, rewards, infos (targets included), forecasts and metrics of one episode."""
    out: dict[str, np.ndarray] = {}
    obs, info = env.reset(seed=seed)
    observations, infos, rewards, frame_metrics = [obs], [info], [], []
    done = False
    while not done:
        obs, reward, terminated, truncated, info = env.step(forecaster.predict(obs))
        observations.append(obs)
        infos.append(info)
        rewards.append(reward)
        frame_metrics.append([info["frame_metrics"][m] for m in METRICS])
        done = terminated or truncated
    base = env.unwrapped
    out[f"{prefix}/scene_id"] = np.array(base.scene.scene_id)
    _stack(observations, f"{prefix}/obs", out)
    for key in ("frame", "sweep", "timestamp_ns", "num_tracks", "overflow"):
        out[f"{prefix}/info/{key}"] = np.array([i[key] for i in infos])
    for strategy in infos[0]["targets"]:
        _stack([i["targets"][strategy] for i in infos], f"{prefix}/targets/{strategy}", out)
    out[f"{prefix}/rewards"] = np.array(rewards)
    out[f"{prefix}/frame_metrics"] = np.array(frame_metrics)
    out[f"{prefix}/episode_metrics"] = np.array([info["episode_metrics"][m] for m in METRICS])
    out[f"{prefix}/metrics_now"] = np.array([base.episode_metrics()[m] for m in METRICS])
    pred = base.episode_predictions()
    for key in ("frame", "trajectories", "mode_scores", "detection_scores", "class_id", "xy"):
        out[f"{prefix}/pred/{key}"] = getattr(pred, key)
    gt = base.episode_ground_truth()
    for key in gt.__dataclass_fields__:
        value = getattr(gt, key)
        if key == "frame_names":
            value = np.array([f"{log}:{ts}" for log, ts in value or ()])
        out[f"{prefix}/gt/{key}"] = np.asarray(value)
    official = base.official_predictions()[base.scene.scene_id]
    out[f"{prefix}/official/timestamps"] = np.array(sorted(official))
    out[f"{prefix}/official/count"] = np.array([len(official[t]) for t in sorted(official)])
    return out


def collect() -> dict[str, np.ndarray]:
    import v4c_env  # noqa: F401  (registers V4CForecast-v0)
    from baselines.forecasters import ConstantVelocityForecaster

    out: dict[str, np.ndarray] = {}
    for preset in PRESETS:
        env = gym.make("V4CForecast-v0", perception=preset, **ENV_KWARGS)
        forecaster = ConstantVelocityForecaster(num_modes=env.unwrapped.config.num_modes)
        for seed in SEEDS:
            out.update(episode_arrays(env, forecaster, seed, f"{preset}/seed{seed}"))
        env.close()
    return out


def digest(value: np.ndarray) -> str:
    """SHA-256 of an array's dtype, shape and bytes: equal digests mean bit-identical arrays."""
    value = np.ascontiguousarray(value)
    h = hashlib.sha256(f"{value.dtype.str}{value.shape}".encode())
    h.update(value.tobytes())
    return h.hexdigest()


def fingerprint(value: np.ndarray) -> np.ndarray:
    """(3,) float64 sums of a numeric array (plain, absolute, index-weighted), to say how far a
    digest mismatch is from the golden array."""
    flat = np.asarray(value, np.float64).ravel()
    flat = np.where(np.isfinite(flat), flat, 0.0)
    weights = np.linspace(0.0, 1.0, flat.size)
    return np.array([flat.sum(), np.abs(flat).sum(), (flat * weights).sum()])


def golden_record(arrays: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """What the golden file holds: every array's digest, small arrays in full, large ones' fingerprints."""
    out = {}
    for name, value in arrays.items():
        out[f"digest:{name}"] = np.array(digest(value))
        if value.nbytes <= FULL_BYTES or value.dtype.kind not in "biuf":
            out[f"full:{name}"] = value
        else:
            out[f"print:{name}"] = fingerprint(value)
    return out


if __name__ == "__main__":
    arrays = collect()
    GOLDEN.parent.mkdir(parents=True, exist_ok=True)
    np.savez_compressed(GOLDEN, **golden_record(arrays))
    size = GOLDEN.stat().st_size
    print(f"wrote {GOLDEN} ({len(arrays)} arrays, {size / 1e6:.2f} MB)", file=sys.stderr)

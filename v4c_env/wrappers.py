"""Views of V4CForecastEnv for other kinds of learners.

- `SB3View`: what stable-baselines3 takes: a Dict of 1-D float32 Boxes (or one flat Box) and a flat
  Box action in [-1, 1], scaled to metres around each track's current position.
- `FocalAgentView`: one track per step, for single-agent forecasters.
- `NoiseSchedule`: draws the perception noise level of every episode from a range.
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from v4c_env.perception.config import PerceptionConfig


class SB3View(gym.Wrapper):
    """Flat spaces for stable-baselines3.

    Observation: every key of the Dict observation flattened to a 1-D float32 Box (`flatten=False`),
    or all of them concatenated in key order into one Box (`flatten=True`).

    Action: `Box(-1, 1, (max_tracks * K * 6 * 2 + max_tracks * K,), float32)`. The first part, times
    `trajectory_scale_m`, is each mode's displacement from the track's current position (ego frame);
    the last part maps to mode scores in [0.01, 1], so that every live track keeps a positive score.
    """

    def __init__(self, env: gym.Env, trajectory_scale_m: float = 30.0, flatten: bool = False):
        super().__init__(env)
        if not trajectory_scale_m > 0:
            raise ValueError(f"trajectory_scale_m must be positive, got {trajectory_scale_m}")
        self.trajectory_scale_m = float(trajectory_scale_m)
        self.flatten = flatten
        inner = env.observation_space
        self._keys = list(inner.spaces)
        boxes = {
            k: spaces.Box(
                np.asarray(s.low, np.float32).ravel(), np.asarray(s.high, np.float32).ravel(), dtype=np.float32
            )
            for k, s in inner.spaces.items()
        }
        if flatten:
            low = np.concatenate([b.low for b in boxes.values()])
            high = np.concatenate([b.high for b in boxes.values()])
            self.observation_space = spaces.Box(low, high, dtype=np.float32)
        else:
            self.observation_space = spaces.Dict(boxes)
        traj = env.action_space["trajectories"].shape
        self._traj_shape = traj
        self._score_shape = env.action_space["scores"].shape
        size = int(np.prod(traj) + np.prod(self._score_shape))
        self.action_space = spaces.Box(-1.0, 1.0, (size,), np.float32)
        self._current_xy = np.zeros((traj[0], 2), np.float32)

    def _convert(self, obs: dict):
        self._current_xy = obs["tracks"][:, -1, :2].copy()
        flat = {k: np.asarray(obs[k], np.float32).ravel() for k in self._keys}
        return np.concatenate([flat[k] for k in self._keys]) if self.flatten else flat

    def reset(self, **kwargs):
        obs, info = self.env.reset(**kwargs)
        return self._convert(obs), info

    def step(self, action):
        action = np.asarray(action, dtype=np.float32)
        if action.shape != self.action_space.shape:
            raise ValueError(f"action has shape {action.shape}, expected {self.action_space.shape}")
        if not np.isfinite(action).all():
            raise ValueError("action contains NaN or infinity")
        action = np.clip(action, -1.0, 1.0)
        n = int(np.prod(self._traj_shape))
        offsets = action[:n].reshape(self._traj_shape) * self.trajectory_scale_m
        trajectories = self._current_xy[:, None, None, :] + offsets
        scores = 0.01 + 0.99 * (action[n:].reshape(self._score_shape) + 1.0) / 2.0
        obs, reward, terminated, truncated, info = self.env.step(
            {"trajectories": trajectories.astype(np.float32), "scores": scores.astype(np.float32)}
        )
        return self._convert(obs), float(reward), terminated, truncated, info


class FocalAgentView(gym.Wrapper):
    """One track per step: the forecaster sees a focal track (and its context) and forecasts it alone.

    Every step answers the focal track; once every track of the frame has been answered, the frame's
    forecasts go to the environment, which moves to the next frame. The frame's reward comes with the
    step that completes it (0 on the others). Frames without tracks are passed over.

    Observation: the inner observation plus `focal` (history_steps, 8), `focal_mask` (history_steps,),
    `focal_class` (), `focal_score` (), `focal_slot` () of the focal track.
    Action: `{"trajectories": (K, 6, 2), "scores": (K,)}` for the focal track, ego frame.
    """

    def __init__(self, env: gym.Env):
        super().__init__(env)
        inner = env.observation_space
        h = inner["tracks"].shape[1]
        extra = {
            "focal": spaces.Box(inner["tracks"].low[0], inner["tracks"].high[0], dtype=np.float32),
            "focal_mask": spaces.Box(0, 1, (h,), np.int8),
            "focal_class": spaces.Box(inner["track_class"].low[0], inner["track_class"].high[0], (), np.int64),
            "focal_score": spaces.Box(0.0, 1.0, (), np.float32),
            "focal_slot": spaces.Box(0, inner["tracks"].shape[0] - 1, (), np.int64),
        }
        self.observation_space = spaces.Dict({**inner.spaces, **extra})
        traj = env.action_space["trajectories"]
        score = env.action_space["scores"]
        self.action_space = spaces.Dict(
            {
                "trajectories": spaces.Box(traj.low[0], traj.high[0], dtype=np.float32),
                "scores": spaces.Box(score.low[0], score.high[0], dtype=np.float32),
            }
        )
        self._obs = None

    def _focal(self) -> dict:
        obs, k = self._obs, self._slot
        return {
            **obs,
            "focal": obs["tracks"][k],
            "focal_mask": obs["tracks_mask"][k],
            "focal_class": np.asarray(obs["track_class"][k], np.int64),
            "focal_score": np.asarray(obs["track_score"][k], np.float32),
            "focal_slot": np.asarray(k, np.int64),
        }

    def _start_frame(self, obs, info, reward=0.0, terminated=False, truncated=False):
        """Skip frames without tracks; returns the first frame that has one, or the episode's end."""
        while not (terminated or truncated) and not obs["track_valid"].any():
            obs, r, terminated, truncated, info = self.env.step(self._blank_action())
            reward += r
        self._obs, self._info = obs, info
        self._slot = 0
        self._pending = self._blank_action()
        return reward, terminated, truncated

    def _blank_action(self) -> dict:
        space = self.env.action_space
        return {
            "trajectories": np.zeros(space["trajectories"].shape, np.float32),
            "scores": np.full(space["scores"].shape, 1.0 / space["scores"].shape[1], np.float32),
        }

    def reset(self, **kwargs):
        obs, info = self.env.reset(**kwargs)
        _, terminated, _ = self._start_frame(obs, info)
        self._done = terminated
        return self._focal(), self._info

    def step(self, action):
        if self._obs is None:
            raise ValueError("step() called before reset()")
        if self._done:
            raise ValueError("step() called after the episode ended; call reset()")
        # Checked before it joins the frame's action, so a bad one leaves the frame as it was.
        for name in ("trajectories", "scores"):
            value = np.asarray(action[name])
            expected = self.action_space[name].shape
            if value.shape != expected:
                raise ValueError(f"action['{name}'] has shape {value.shape}, expected {expected}")
            if value.dtype.kind != "f" or not np.isfinite(value).all():
                raise ValueError(f"action['{name}'] must be finite floats")
        scores = np.asarray(action["scores"])
        if (scores < 0).any() or not (scores > 0).any():
            raise ValueError("action['scores'] must be >= 0 with at least one positive")
        for name in ("trajectories", "scores"):
            self._pending[name][self._slot] = action[name]
        self._slot += 1
        if self._slot < int(self._obs["track_valid"].sum()):
            return self._focal(), 0.0, False, False, self._info
        obs, reward, terminated, truncated, info = self.env.step(self._pending)
        reward, terminated, truncated = self._start_frame(obs, info, reward, terminated, truncated)
        self._done = terminated or truncated
        return self._focal(), float(reward), terminated, truncated, self._info


class NoiseSchedule(gym.Wrapper):
    """Draws each episode's perception noise level uniformly from `noise_levels` = (low, high).

    The base is the environment's own perception configuration (or the preset / PerceptionConfig
    given as `base`); `noise_level` multiplies its miss odds, localisation noise, false positives, yaw
    flips and class confusion. The draw uses the wrapper's own generator, seeded by
    `reset(seed=...)` (unseeded until then, as Gymnasium's own generators are), and is reported as
    `info["noise_level"]`.
    """

    def __init__(self, env: gym.Env, noise_levels: tuple[float, float] = (0.5, 2.0),
                 base: str | PerceptionConfig | None = None):  # fmt: skip
        super().__init__(env)
        low, high = noise_levels
        if not 0 <= low <= high:
            raise ValueError(f"noise_levels must be (low, high) with 0 <= low <= high, got {noise_levels}")
        self.noise_levels = (float(low), float(high))
        if base is None:
            self.base = env.unwrapped.config.perception_config
        else:
            self.base = base if isinstance(base, PerceptionConfig) else PerceptionConfig.preset(base)
        self._rng = np.random.default_rng()

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        if seed is not None:
            self._rng = np.random.default_rng(seed)
        level = float(self._rng.uniform(*self.noise_levels))
        self.env.unwrapped.set_perception(self.base.replace(noise_level=level))
        obs, info = self.env.reset(seed=seed, options=options)
        info["noise_level"] = level
        return obs, info


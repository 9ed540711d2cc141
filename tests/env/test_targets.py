"""targets(): the compiled fill against the numpy statement of the targets (ground_truth_futures,
city_to_ego, the masks by multiplication), bit for bit, over an episode's frames."""

from __future__ import annotations

import gymnasium as gym
import numpy as np

import v4c_env  # noqa: F401  (registers the env)
from baselines.forecasters import ConstantVelocityForecaster
from v4c_env.env.targets import empty_targets, ground_truth_futures, targets
from v4c_env.geometry import city_to_ego
from v4c_env.matching import STRATEGIES, match_all


def _numpy_targets(config, episode, state):
    scene, sweep, h = episode.scene, state.sweep, config.history_steps
    candidates = np.flatnonzero(scene.valid[sweep] & (scene.visibility[sweep] > 0))
    future, future_mask, f10, f10_mask = ground_truth_futures(config, episode, sweep, candidates)
    ego_xy, ego_yaw = episode.ego_pose(sweep)
    future = city_to_ego(future, ego_xy, ego_yaw) * future_mask[..., None]
    f10 = city_to_ego(f10, ego_xy, ego_yaw) * f10_mask[..., None]
    gt_xy = episode.gt_xy[candidates, sweep : sweep + h]
    gt_valid = episode.gt_valid[candidates, sweep : sweep + h]
    matches = match_all(state.past_xy, state.history_valid, gt_xy, gt_valid, config.matching_threshold_m)
    out = {}
    for k, strategy in enumerate(STRATEGIES):
        t = {name: value[k] for name, value in empty_targets(config.max_tracks, len(STRATEGIES)).items()}
        g = matches[strategy].gt_index
        rows = np.flatnonzero(g >= 0)
        t["matched"][rows] = True
        t["gt_class"][rows] = scene.class_ids[candidates[g[rows]]]
        t["distance"][rows] = matches[strategy].distance[rows]
        t["future"][rows], t["future_mask"][rows] = future[g[rows]], future_mask[g[rows]]
        t["future_10hz"][rows], t["future_10hz_mask"][rows] = f10[g[rows]], f10_mask[g[rows]]
        out[strategy] = t
    return out


def test_targets_are_the_numpy_targets_bit_for_bit():
    env = gym.make("V4CForecast-v0", num_scenes=1, max_tracks=32)
    base = env.unwrapped
    obs, _ = env.reset(seed=3)
    cv = ConstantVelocityForecaster(num_modes=env.action_space["scores"].shape[1])
    checked = 0
    for _ in range(12):
        ours = targets(base.config, base.episode, base.current_frame)
        theirs = _numpy_targets(base.config, base.episode, base.current_frame)
        for strategy in STRATEGIES:
            for name, value in theirs[strategy].items():
                got = ours[strategy][name]
                assert got.dtype == value.dtype and got.tobytes() == value.tobytes(), (strategy, name)
        checked += int(ours[STRATEGIES[0]]["matched"].sum())
        obs, _, done, _, _ = env.step(cv.predict(obs))
        if done:
            break
    assert checked > 0

"""Episode and SceneTruth: the perception-free part of an episode is built once per scene and shared."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

import v4c_env  # noqa: F401
from v4c_env.env.episode import Episode, SceneTruth

KWARGS = dict(scenes="synthetic:val", num_scenes=2, scene_cache=2, max_tracks=16, max_map_polylines=16)


def _rollout(env, seed, scene_index):
    obs, _ = env.reset(seed=seed, options={"scene_index": scene_index})
    space = env.action_space
    rewards = []
    for _ in range(4):
        zero = {"trajectories": np.zeros(space["trajectories"].shape, np.float32)}
        zero["scores"] = np.ones(space["scores"].shape, np.float32)
        obs, reward, *_ = env.step(zero)
        rewards.append(reward)
    return obs, rewards


def test_a_scene_played_again_reuses_its_truth_and_gives_the_same_outputs():
    env = gym.make("V4CForecast-v0", **KWARGS)
    fresh = gym.make("V4CForecast-v0", **KWARGS)
    env.reset(seed=0, options={"scene_index": 0})
    first = env.unwrapped.episode.truth
    env.reset(options={"scene_index": 1})
    obs, rewards = _rollout(env, 5, 0)
    assert env.unwrapped.episode.truth is first  # cached, not rebuilt
    obs_fresh, rewards_fresh = _rollout(fresh, 5, 0)  # built from scratch
    assert rewards == rewards_fresh
    for key in obs:
        np.testing.assert_array_equal(obs[key], obs_fresh[key])


@pytest.mark.parametrize("scene_cache, kept", [(1, False), (2, True)])
def test_the_truth_cache_keeps_the_last_scene_cache_scenes(scene_cache, kept):
    # Given as a sequence, the scenes are the same objects on every reset: only the bound evicts.
    source = gym.make("V4CForecast-v0", **KWARGS)
    scenes = []
    for i in range(2):
        source.reset(seed=0, options={"scene_index": i})
        scenes.append(source.unwrapped.scene)
    env = gym.make("V4CForecast-v0", **{**KWARGS, "scenes": tuple(scenes), "scene_cache": scene_cache})
    env.reset(seed=0, options={"scene_index": 0})
    first = env.unwrapped.episode.truth
    env.reset(options={"scene_index": 1})
    env.reset(options={"scene_index": 0})
    assert (env.unwrapped.episode.truth is first) == kept
    assert env.unwrapped.episode.scene is scenes[0]


def test_episode_refuses_another_scenes_truth():
    env = gym.make("V4CForecast-v0", **KWARGS)
    env.reset(seed=0, options={"scene_index": 0})
    episode = env.unwrapped.episode
    env.reset(options={"scene_index": 1})
    other = env.unwrapped.episode.scene
    with pytest.raises(ValueError, match="truth given is scene"):
        Episode.build(other, episode.detections, env.unwrapped.config, episode.truth)
    rebuilt = Episode.build(episode.scene, episode.detections, env.unwrapped.config)
    assert isinstance(rebuilt.truth, SceneTruth) and rebuilt.last_frame == episode.last_frame

"""The info of a frame: its identity and, with include_targets, the finetuning targets of each
matching strategy (which ground-truth object each track slot stands for, and that object's future)."""

from __future__ import annotations

import numba
import numpy as np

from v4c_env.env.config import FUTURE_10HZ, EnvConfig
from v4c_env.env.episode import Episode, FrameState
from v4c_env.geometry import FRAME_STRIDE, city_to_ego
from v4c_env.matching import STRATEGIES, match_all
from v4c_env.scene import FUTURE_STEPS


def frame_info(config: EnvConfig, episode: Episode, state: FrameState) -> dict:
    """`frame`, `sweep`, `timestamp_ns`, `num_tracks`, `overflow` and, with include_targets, `targets`."""
    info = {
        "frame": state.frame,
        "sweep": state.sweep,
        "timestamp_ns": int(episode.scene.timestamps_ns[state.sweep]),
        "num_tracks": len(state.tracks),
        "overflow": state.overflow,
    }
    if config.include_targets:
        info["targets"] = targets(config, episode, state)
    return info


def targets(config: EnvConfig, episode: Episode, state: FrameState) -> dict[str, dict[str, np.ndarray]]:
    """`{strategy: {matched, gt_class, distance, future, future_mask, future_10hz, future_10hz_mask}}`
    per track slot (shapes in `empty_targets`), futures in the ego frame of the state's sweep."""
    c = config
    scene, sweep, h = episode.scene, state.sweep, c.history_steps
    # Targets are the protocol's objects: annotated and seen by the LiDAR now.
    candidates = np.flatnonzero(scene.valid[sweep] & (scene.visibility[sweep] > 0))
    gt_xy = episode.gt_xy[candidates, sweep : sweep + h]  # padded: index sweep + pad is now
    gt_valid = episode.gt_valid[candidates, sweep : sweep + h]

    future, future_mask, f10, f10_mask = ground_truth_futures(config, episode, sweep, candidates)
    ego_xy, ego_yaw = episode.ego_pose(sweep)
    future = city_to_ego(future, ego_xy, ego_yaw) * future_mask[..., None]
    f10 = city_to_ego(f10, ego_xy, ego_yaw) * f10_mask[..., None]
    matches = match_all(state.past_xy, state.history_valid, gt_xy, gt_valid, c.matching_threshold_m)
    gt_index = np.stack([matches[strategy].gt_index for strategy in STRATEGIES])
    distance = np.stack([matches[strategy].distance for strategy in STRATEGIES])
    t = empty_targets(c.max_tracks, len(STRATEGIES))
    _fill(
        gt_index,
        distance,
        scene.class_ids[candidates].astype(np.int64),
        future,
        future_mask,
        f10,
        f10_mask,
        *t.values(),
    )
    return {strategy: {name: value[k] for name, value in t.items()} for k, strategy in enumerate(STRATEGIES)}


@numba.njit(cache=True)
def _fill(gt_index, distance, gt_class, future, future_mask, f10, f10_mask, *t):
    """Each strategy's targets from its (S, n) matches, in place into the arrays of `empty_targets`."""
    matched, t_class, t_distance, t_future, t_future_mask, t_f10, t_f10_mask = t
    for k in range(gt_index.shape[0]):
        for i in range(gt_index.shape[1]):
            g = gt_index[k, i]
            if g < 0:
                continue
            matched[k, i] = True
            t_class[k, i] = gt_class[g]
            t_distance[k, i] = distance[k, i]
            for step in range(future.shape[1]):
                t_future[k, i, step, 0], t_future[k, i, step, 1] = future[g, step, 0], future[g, step, 1]
                t_future_mask[k, i, step] = future_mask[g, step]
            for step in range(f10.shape[1]):
                t_f10[k, i, step, 0], t_f10[k, i, step, 1] = f10[g, step, 0], f10[g, step, 1]
                t_f10_mask[k, i, step] = f10_mask[g, step]


def ground_truth_futures(config: EnvConfig, episode: Episode, sweep: int, objects: np.ndarray):
    """City-frame futures of scene `objects` from `sweep` (a frame's sweep).

    2 Hz: the protocol's (visible at each frame, stopping at the first gap), (n, 6, 2) and mask. 10 Hz:
    the annotated boxes of the next 30 sweeps, stopping at the first sweep without one, (n, 30, 2) and
    mask; boxes the LiDAR misses for a moment (occluded, still annotated) are kept, as they are where
    the object really is.
    """
    f = sweep // FRAME_STRIDE
    future = episode.frames.future_xy[f, objects]
    future_mask = np.arange(FUTURE_STEPS) < episode.frames.num_future[f, objects, None]  # frames.future_mask of them
    later = slice(sweep + config.history_steps, sweep + config.history_steps + FUTURE_10HZ)
    f10 = episode.gt_xy[objects, later]
    f10_mask = np.logical_and.accumulate(episode.gt_valid[objects, later], axis=1)
    return future, future_mask, f10, f10_mask


def empty_targets(max_tracks: int, num_strategies: int) -> dict[str, np.ndarray]:
    """The targets of no match, for S = num_strategies: (S, max_tracks) matched bool, gt_class int64
    (-1), distance float32 (inf), future (S, max_tracks, 6, 2) float32 and its mask (S, max_tracks,
    6), future_10hz (S, max_tracks, 30, 2) and its mask."""
    s, t = num_strategies, max_tracks
    return {
        "matched": np.zeros((s, t), bool),
        "gt_class": np.full((s, t), -1, np.int64),
        "distance": np.full((s, t), np.inf, np.float32),
        "future": np.zeros((s, t, FUTURE_STEPS, 2), np.float32),
        "future_mask": np.zeros((s, t, FUTURE_STEPS), bool),
        "future_10hz": np.zeros((s, t, FUTURE_10HZ, 2), np.float32),
        "future_10hz_mask": np.zeros((s, t, FUTURE_10HZ), bool),
    }

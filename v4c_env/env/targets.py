"""The info of a frame: its identity and, with include_targets, the finetuning targets of each
matching strategy (which ground-truth object each track slot stands for, and that object's future)."""

from __future__ import annotations

import numba
import numpy as np

from v4c_env.env.config import FUTURE_10HZ, EnvConfig
from v4c_env.env.episode import Episode, FrameState
from v4c_env.geometry import FRAME_STRIDE, rotation_2d, transform_point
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
    matches = match_all(state.past_xy, state.history_valid, gt_xy, gt_valid, c.matching_threshold_m)
    t = empty_targets(c.max_tracks, len(STRATEGIES))
    ego_xy, ego_yaw = episode.ego_pose(sweep)
    r = rotation_2d(ego_yaw)
    _fill(
        np.stack([matches[strategy].gt_index for strategy in STRATEGIES]),
        np.stack([matches[strategy].distance for strategy in STRATEGIES]),
        candidates,
        scene.class_ids.astype(np.int64, copy=False),
        episode.frames.future_xy[sweep // FRAME_STRIDE],
        episode.frames.num_future[sweep // FRAME_STRIDE],
        episode.gt_xy,
        episode.gt_valid,
        sweep + h,
        float(ego_xy[0]),
        float(ego_xy[1]),
        r[0, 0],
        r[0, 1],
        r[1, 0],
        r[1, 1],
        *t.values(),
    )
    return {strategy: {name: value[k] for name, value in t.items()} for k, strategy in enumerate(STRATEGIES)}


@numba.njit(cache=True)
def _fill(gt_index, distance, objects, class_ids, future, num_future, gt_xy, gt_valid, later, ox, oy, *r_t):
    """Each strategy's targets from its (S, n) matches to `objects` (n,), in place into the arrays
    of `empty_targets`: the matched objects' futures of `ground_truth_futures` (the frame's
    `future` (T, 6, 2) and `num_future` (T,); the padded `gt_xy`, `gt_valid` from index `later`),
    moved into the ego frame (ego at ox, oy, rotation r00, r01, r10, r11) as `city_to_ego` does
    and zeroed past their masks by the same multiplication."""
    r00, r01, r10, r11 = r_t[0], r_t[1], r_t[2], r_t[3]
    matched, t_class, t_distance, t_future, t_future_mask, t_f10, t_f10_mask = r_t[4:]
    for k in range(gt_index.shape[0]):
        for i in range(gt_index.shape[1]):
            g = gt_index[k, i]
            if g < 0:
                continue
            o = objects[g]
            matched[k, i] = True
            t_class[k, i] = class_ids[o]
            t_distance[k, i] = distance[k, i]
            for step in range(t_future.shape[2]):
                keep = step < num_future[o]
                a, b = transform_point(future[o, step, 0], future[o, step, 1], ox, oy, True, r00, r01, r10, r11, False)
                t_future[k, i, step, 0], t_future[k, i, step, 1] = a * keep, b * keep
                t_future_mask[k, i, step] = keep
            alive = True
            for step in range(t_f10.shape[2]):
                alive = alive and gt_valid[o, later + step]
                x, y = gt_xy[o, later + step, 0], gt_xy[o, later + step, 1]
                a, b = transform_point(x, y, ox, oy, True, r00, r01, r10, r11, False)
                t_f10[k, i, step, 0], t_f10[k, i, step, 1] = a * alive, b * alive
                t_f10_mask[k, i, step] = alive


def ground_truth_futures(config: EnvConfig, episode: Episode, sweep: int, objects: np.ndarray):
    """City-frame futures of scene `objects` from `sweep` (a frame's sweep): what `targets` gathers
    for the matched objects in its kernel, in numpy (the tests' oracle).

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

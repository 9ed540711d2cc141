"""The action: its space, its checks (every error names the field and the track slot), and what it
becomes: the frame's forecasts in the city frame, as the forecasting metric takes them."""

from __future__ import annotations

import numba
import numpy as np
from gymnasium import spaces

from v4c_env.env.config import EnvConfig
from v4c_env.env.episode import Episode, FrameState
from v4c_env.geometry import ego_to_city
from v4c_env.metrics.forecasting import PredictionArrays
from v4c_env.scene import FUTURE_STEPS
from v4c_env.taxonomy import CATEGORIES


def action_space(config: EnvConfig) -> spaces.Dict:
    b = np.float32(config.trajectory_bound_m)
    return spaces.Dict(
        {
            "trajectories": spaces.Box(-b, b, (config.max_tracks, config.num_modes, FUTURE_STEPS, 2), np.float32),
            "scores": spaces.Box(0.0, 1.0, (config.max_tracks, config.num_modes), np.float32),
        }
    )


def _as_array(action: dict, name: str, shape: tuple) -> np.ndarray:
    """action[name] as a float64 array of `shape` (a copy), or a ValueError naming the field."""
    value = action[name]
    if not isinstance(value, np.ndarray):
        try:
            value = np.asarray(value)
        except ValueError as error:
            raise ValueError(f"action['{name}'] is not an array: {error}") from None
    if value.shape != shape:
        raise ValueError(f"action['{name}'] has shape {value.shape}, expected {shape}")
    if value.dtype.kind != "f":
        raise ValueError(f"action['{name}'] has dtype {value.dtype}, expected float32 or float64")
    return value.astype(np.float64)


def check_action(config: EnvConfig, action, live: int) -> tuple[np.ndarray, np.ndarray]:
    """(max_tracks, K, 6, 2) trajectories and (max_tracks, K) scores as float64, or a ValueError naming
    the field and the first bad track slot; `live` slots need a positive score somewhere."""
    c = config
    if not isinstance(action, dict) or set(action) != {"trajectories", "scores"}:
        got = sorted(action) if isinstance(action, dict) else type(action).__name__
        raise ValueError(f"action must be a dict with keys ['scores', 'trajectories'], got {got}")
    trajectories = _as_array(action, "trajectories", (c.max_tracks, c.num_modes, FUTURE_STEPS, 2))
    scores = _as_array(action, "scores", (c.max_tracks, c.num_modes))
    if not _values_ok(trajectories.reshape(c.max_tracks, -1), scores, float(c.trajectory_bound_m), live):
        _raise_value_error(c, trajectories, scores, live)
    return trajectories, scores


@numba.njit(cache=True)
def _values_ok(trajectories, scores, bound, live):
    """Whether every value passes `_raise_value_error`'s checks (one pass, no temporaries)."""
    for i in range(trajectories.shape[0]):
        for v in trajectories[i]:
            if not abs(v) <= bound:  # NaN fails too
                return False
        positive = False
        for v in scores[i]:
            if not (0.0 <= v <= 1 + 1e-6):
                return False
            positive |= v > 0
        if i < live and not positive:
            return False
    return True


def _raise_value_error(config: EnvConfig, trajectories: np.ndarray, scores: np.ndarray, live: int) -> None:
    """The ValueError of the first check the values fail, naming the field and the first bad slot."""
    c = config
    for name, value in (("trajectories", trajectories), ("scores", scores)):
        if not np.isfinite(value).all():
            slot = int(np.argwhere(~np.isfinite(value))[0][0])
            raise ValueError(f"action['{name}'] contains NaN or infinity (track slot {slot})")
    if (np.abs(trajectories) > c.trajectory_bound_m).any():
        slot = int(np.argwhere(np.abs(trajectories) > c.trajectory_bound_m)[0][0])
        raise ValueError(
            f"action['trajectories'] exceeds trajectory_bound_m={c.trajectory_bound_m} (track slot {slot})"
        )
    if (scores > 1 + 1e-6).any():
        slot = int(np.argwhere(scores > 1 + 1e-6)[0][0])
        raise ValueError(f"action['scores'] is above 1 (track slot {slot})")
    if (scores < 0).any():
        slot = int(np.argwhere(scores < 0)[0][0])
        raise ValueError(f"action['scores'] is negative (track slot {slot})")
    dead = np.flatnonzero(~(scores[:live] > 0).any(axis=1))
    raise ValueError(f"action['scores'] are all zero for live track slot {int(dead[0])}")


def frame_predictions(
    episode: Episode, state: FrameState, trajectories: np.ndarray, scores: np.ndarray
) -> PredictionArrays:
    """The checked action's forecasts of the live slots, city frame, as frame 0 (one frame's metric)."""
    rows = state.slots
    n = len(rows)
    ego_xy, ego_yaw = episode.ego_pose(state.sweep)
    tracks = state.tracks
    return PredictionArrays(
        frame=np.zeros(n, dtype=np.int64),
        trajectories=ego_to_city(trajectories[:n], ego_xy, ego_yaw),
        mode_scores=scores[:n],
        detection_scores=tracks.scores[rows].astype(np.float64),
        class_id=tracks.class_ids[rows].astype(np.int64),
        xy=tracks.boxes[rows, :2].astype(np.float64),
    )


def concatenate(parts: list[PredictionArrays], num_modes: int) -> PredictionArrays:
    """One PredictionArrays of the frames' forecasts, the list index being the episode frame."""
    if not parts:
        k = num_modes
        empty = (np.zeros(0, np.int64), np.zeros((0, k, FUTURE_STEPS, 2)), np.zeros((0, k)), np.zeros(0))
        return PredictionArrays(*empty, np.zeros(0, np.int64), np.zeros((0, 2)))
    return PredictionArrays(
        frame=np.concatenate([np.full(len(p), f, dtype=np.int64) for f, p in enumerate(parts)]),
        trajectories=np.concatenate([p.trajectories for p in parts]),
        mode_scores=np.concatenate([p.mode_scores for p in parts]),
        detection_scores=np.concatenate([p.detection_scores for p in parts]),
        class_id=np.concatenate([p.class_id for p in parts]),
        xy=np.concatenate([p.xy for p in parts]),
    )


def official(episode: Episode, pred: PredictionArrays) -> dict:
    """`pred` (episode frames) in the official format `{log_id: {timestamp_ns: [agent, ...]}}`."""
    out: dict = {}
    for i in range(len(pred)):
        sweep = int(episode.frames.sweeps[pred.frame[i]])
        ts = int(episode.scene.timestamps_ns[sweep])
        out.setdefault(ts, []).append(
            {
                "prediction_m": pred.trajectories[i],
                "score": pred.mode_scores[i],
                "detection_score": float(pred.detection_scores[i]),
                "current_translation_m": pred.xy[i],
                "name": CATEGORIES[pred.class_id[i]],
            }
        )
    return {episode.scene.scene_id: out}

"""The observation: the tracks filling the slots, their features, the ego's past and the map near it,
all in the ego frame of the current sweep (x forward, y left), padded with masks.

`frame_state` picks the slots from the tracker's output; `observe` turns an Episode and a FrameState
into the observation dict (shapes in `observation_space`).
"""

from __future__ import annotations

import numba
import numpy as np
from gymnasium import spaces

from v4c_env.env.config import FEATURES, MAP_TYPES, EnvConfig
from v4c_env.env.episode import Episode, FrameState, MapArrays
from v4c_env.geometry import SWEEP_HZ, norm2, rotation_2d, transform_point, wrap_scalar
from v4c_env.perception.tracker import SweepTracks, Tracker
from v4c_env.taxonomy import NUM_CLASSES

POSITION_BOUND_M = 1.0e4
# The AV2 ego vehicle (a Ford Fusion): length, width, height in metres, for the ego's features.
EGO_SIZE_M = (4.9, 1.9, 1.7)
_SWEEP_HZ = float(SWEEP_HZ)  # a float constant for the compiled features


def observation_space(config: EnvConfig) -> spaces.Dict:
    c = config
    bound = np.float32(POSITION_BOUND_M)
    obs = {
        "tracks": spaces.Box(-bound, bound, (c.max_tracks, c.history_steps, len(FEATURES)), np.float32),
        "tracks_mask": spaces.Box(0, 1, (c.max_tracks, c.history_steps), np.int8),
        "track_valid": spaces.Box(0, 1, (c.max_tracks,), np.int8),
        "track_class": spaces.Box(0, NUM_CLASSES - 1, (c.max_tracks,), np.int64),
        "track_score": spaces.Box(0.0, 1.0, (c.max_tracks,), np.float32),
        "track_id": spaces.Box(0, np.iinfo(np.int64).max, (c.max_tracks,), np.int64),
        "ego": spaces.Box(-bound, bound, (c.history_steps, len(FEATURES)), np.float32),
        "ego_mask": spaces.Box(0, 1, (c.history_steps,), np.int8),
    }
    if c.include_map:
        obs["map"] = spaces.Box(-bound, bound, (c.max_map_polylines, c.map_points, 2), np.float32)
        obs["map_mask"] = spaces.Box(0, 1, (c.max_map_polylines, c.map_points), np.int8)
        obs["map_type"] = spaces.Box(0, len(MAP_TYPES) - 1, (c.max_map_polylines,), np.int64)
    return spaces.Dict(obs)


def frame_state(
    config: EnvConfig, episode: Episode, tracker: Tracker, tracks: SweepTracks, frame: int, sweep: int
) -> FrameState:
    """The slots of `tracks` (the tracker's output at `sweep`): nearest the ego first, cut to max_tracks."""
    h = config.history_steps
    ego_xy, _ = episode.ego_pose(sweep)
    order = np.argsort(norm2(tracks.boxes[:, :2] - ego_xy), kind="stable")
    slots = order[: config.max_tracks]
    overflow = max(0, len(tracks) - config.max_tracks)
    if len(slots):
        hist = tracker.history(tracks.track_ids[slots], horizon=h)
        boxes, valid = hist.boxes, hist.valid
        past_xy = np.where(valid[..., None], boxes[..., :2], 0.0)
    else:
        boxes, valid, past_xy = np.zeros((0, h, 7)), np.zeros((0, h), bool), np.zeros((0, h, 2))
    return FrameState(frame, sweep, tracks, slots, overflow, boxes, valid, past_xy)


def observe(config: EnvConfig, episode: Episode, state: FrameState) -> dict:
    """The observation of `state` (see V4CForecastEnv's docstring)."""
    c = config
    h = c.history_steps
    ego_xy, ego_yaw = episode.ego_pose(state.sweep)
    pose = _pose(ego_xy, ego_yaw)
    slots = state.slots
    n = len(slots)
    tracks = state.tracks
    obs_tracks = np.zeros((c.max_tracks, h, len(FEATURES)), np.float32)
    mask = np.zeros((c.max_tracks, h), np.int8)
    valid = np.zeros(c.max_tracks, np.int8)
    cls = np.zeros(c.max_tracks, np.int64)
    score = np.zeros(c.max_tracks, np.float32)
    ids = np.zeros(c.max_tracks, np.int64)
    if n:
        _features(np.ascontiguousarray(state.history_boxes, dtype=np.float64), state.history_valid, *pose, obs_tracks)
        _slot_fields(
            state.history_valid, slots, tracks.class_ids, tracks.scores, tracks.track_ids, mask, valid, cls, score, ids
        )
    ego = np.zeros((h, len(FEATURES)), np.float32)
    ego_mask = np.zeros(h, np.int8)
    scene = episode.scene
    _ego_features(scene.ego_translation, episode.truth.ego_yaw, state.sweep, np.array(EGO_SIZE_M), *pose, ego, ego_mask)
    obs = {
        "tracks": obs_tracks,
        "tracks_mask": mask,
        "track_valid": valid,
        "track_class": cls,
        "track_score": score,
        "track_id": ids,
        "ego": ego,
        "ego_mask": ego_mask,
    }
    if c.include_map:
        obs.update(map_near(c, episode.map, ego_xy, ego_yaw))
    return obs


def _pose(ego_xy: np.ndarray, ego_yaw: float) -> tuple:
    """The ego pose as the compiled helpers take it: x, y, yaw and `rotation_2d(yaw)`'s entries."""
    r = rotation_2d(ego_yaw)
    return float(ego_xy[0]), float(ego_xy[1]), float(ego_yaw), r[0, 0], r[0, 1], r[1, 0], r[1, 1]


@numba.njit(cache=True)
def _slot_fields(history_valid, slots, class_ids, scores, track_ids, mask, valid, cls, score, ids):
    """The per-slot fields of the observation, in place (scores clipped to [0, 1])."""
    for i in range(slots.size):
        t = slots[i]
        for k in range(history_valid.shape[1]):
            mask[i, k] = history_valid[i, k]
        valid[i] = 1
        cls[i] = class_ids[t]
        score[i] = min(max(scores[t], 0.0), 1.0)
        ids[i] = track_ids[t]


@numba.njit(cache=True)
def _ego_features(translation, yaw, sweep, size, ox, oy, ego_yaw, r00, r01, r10, r11, out, out_mask):
    """The ego's features over the history ending at `sweep` (masked before sweep 0), in place."""
    h = out_mask.size
    boxes = np.zeros((1, h, 7))
    valid = np.zeros((1, h), dtype=np.bool_)
    for k in range(h):
        s = max(sweep - h + 1 + k, 0)
        valid[0, k] = sweep - h + 1 + k >= 0
        out_mask[k] = valid[0, k]
        boxes[0, k, 0], boxes[0, k, 1], boxes[0, k, 2] = translation[s, 0], translation[s, 1], translation[s, 2]
        boxes[0, k, 3], boxes[0, k, 4], boxes[0, k, 5] = size[0], size[1], size[2]
        boxes[0, k, 6] = yaw[s]
    _features(boxes, valid, ox, oy, ego_yaw, r00, r01, r10, r11, out.reshape((1, h, out.shape[1])))


def map_near(config: EnvConfig, arrays: MapArrays, ego_xy: np.ndarray, ego_yaw: float) -> dict:
    """The max_map_polylines polylines nearest the ego within map_radius_m (nearest point), ego frame."""
    c = config
    out_points = np.zeros((c.max_map_polylines, c.map_points, 2), np.float32)
    out_mask = np.zeros((c.max_map_polylines, c.map_points), np.int8)
    out_type = np.zeros(c.max_map_polylines, np.int64)
    if len(arrays.points):
        near = _nearest_polylines(
            arrays.points, arrays.centre, arrays.radius, float(ego_xy[0]), float(ego_xy[1]), float(c.map_radius_m)
        )[: c.max_map_polylines]
        _fill_map(
            arrays.points, arrays.mask, arrays.types, near, *_pose(ego_xy, ego_yaw), out_points, out_mask, out_type
        )
    return {"map": out_points, "map_mask": out_mask, "map_type": out_type}


@numba.njit(cache=True)
def _fill_map(points, mask, types, near, ox, oy, ego_yaw, r00, r01, r10, r11, out_points, out_mask, out_type):
    """Polylines `near` of the map into the first rows of the outputs, ego frame (as `city_to_ego`)."""
    for j in range(near.size):
        i = near[j]
        for k in range(points.shape[1]):
            x, y = transform_point(points[i, k, 0], points[i, k, 1], ox, oy, True, r00, r01, r10, r11, False)
            out_points[j, k, 0], out_points[j, k, 1] = x, y
            out_mask[j, k] = mask[i, k]
        out_type[j] = types[i]


@numba.njit(cache=True)
def _nearest_polylines(points, centre, radius, ego_x, ego_y, radius_m):
    """Indices of the polylines (M, P, 2) with a point closer than radius_m to the ego, nearest
    first (squared distance of the nearest point; ties in index order). A polyline whose disc
    (centre, radius) lies beyond radius_m is skipped without looking at its points."""
    m, p = points.shape[0], points.shape[1]
    limit = radius_m**2
    skip = radius_m + 1e-6 * (1.0 + radius_m)  # slack for the rounding of the disc
    found = np.empty(m, dtype=np.int64)
    dist = np.empty(m)
    n = 0
    for i in range(m):
        cx, cy = centre[i, 0] - ego_x, centre[i, 1] - ego_y
        if np.sqrt(cx * cx + cy * cy) - radius[i] >= skip:
            continue
        best = np.inf
        for k in range(p):
            dx, dy = points[i, k, 0] - ego_x, points[i, k, 1] - ego_y
            best = min(best, dx * dx + dy * dy)
        if best < limit:
            found[n] = i
            dist[n] = best
            n += 1
    return found[:n][np.argsort(dist[:n], kind="mergesort")]


def features(boxes: np.ndarray, valid: np.ndarray, ego_xy: np.ndarray, ego_yaw: float) -> np.ndarray:
    """(n, h, 8) float32 FEATURES from (n, h, 7) city-frame boxes and (n, h) validity; velocity by
    backward differences at 10 Hz (0 where the previous step is missing); 0 where not valid."""
    out = np.zeros(valid.shape + (8,), dtype=np.float32)
    _features(np.ascontiguousarray(boxes, dtype=np.float64), valid, *_pose(ego_xy, ego_yaw), out)
    return out


@numba.njit(cache=True)
def _features(boxes, valid, ox, oy, ego_yaw, r00, r01, r10, r11, out):
    """`features` into the zeros of out (n, h, 8), the centres moved to the ego frame as
    `city_to_ego` does (`transform_point`), computed per step."""
    n, h = valid.shape
    bound = POSITION_BOUND_M
    for i in range(n):
        px, py = 0.0, 0.0
        for k in range(h):
            x, y = transform_point(boxes[i, k, 0], boxes[i, k, 1], ox, oy, True, r00, r01, r10, r11, False)
            previous = k > 0 and valid[i, k - 1]
            if valid[i, k]:
                row = (
                    x,
                    y,
                    wrap_scalar(boxes[i, k, 6] - ego_yaw),
                    (x - px) * _SWEEP_HZ if previous else 0.0,
                    (y - py) * _SWEEP_HZ if previous else 0.0,
                    boxes[i, k, 3],
                    boxes[i, k, 4],
                    boxes[i, k, 5],
                )
                for f in range(8):
                    out[i, k, f] = min(max(row[f], -bound), bound)
            px, py = x, y

"""The tracker's reference backend: filterpy, one KalmanFilter per track and per-class lists, as the
seed code runs AB3DMOT. Readable and slow; the compiled backend (`tracker_batched.py`) is tested
to give the same tracks.
"""

from __future__ import annotations

import numpy as np

from v4c_env.geometry import wrap_angle
from v4c_env.perception.boxes import iou_3d
from v4c_env.perception.interpolation import interpolate_boxes
from v4c_env.perception.tracks import (
    BOX_TO_STATE,
    DIM_X,
    DIM_Z,
    P0,
    STATE_TO_BOX,
    F,
    GapFills,
    H,
    Q,
    R,
    SweepTracks,
    TrackerConfig,
    TrackerState,
    TrackHistory,
    fill_velocity,
    orientation_correction,
)


class _FilterpyTrack:
    __slots__ = (
        "kf",
        "track_id",
        "class_id",
        "time_since_update",
        "hits",
        "score_sum",
        "last_sweep",
        "last_box",
        "past",
    )

    def __init__(self, box: np.ndarray, track_id: int, class_id: int, score: float, sweep: int):
        from filterpy.kalman import KalmanFilter

        kf = KalmanFilter(dim_x=DIM_X, dim_z=DIM_Z)
        kf.F = F.copy()
        kf.H = H.copy()
        kf.P = P0.copy()
        kf.Q = Q.copy()
        kf.R = R.copy()
        state = box[BOX_TO_STATE].copy()
        state[3] = wrap_angle(state[3])
        kf.x[:DIM_Z, 0] = state
        self.kf = kf
        self.track_id = track_id
        self.class_id = class_id
        self.time_since_update = 0
        self.hits = 1
        self.score_sum = float(score)
        self.last_sweep = sweep
        self.last_box = state[STATE_TO_BOX]
        self.past: dict[int, tuple[np.ndarray, bool]] = {sweep: (self.last_box, False)}

    def box(self) -> np.ndarray:
        return self.kf.x[:DIM_Z, 0][STATE_TO_BOX].copy()


def _associate(boxes: np.ndarray, tracks: list[_FilterpyTrack], threshold: float) -> list[tuple[int, int]]:
    """AB3DMOT's greedy association of one class: (detection row, track row) pairs by decreasing
    3-D IoU (ties: lower detection, then older track), first come first served, then those below
    the threshold dropped."""
    predicted = np.stack([t.box() for t in tracks])
    aff = iou_3d(boxes, predicted)  # (dets, tracks), as AB3DMOT's affinity
    order = np.argsort(-aff.reshape(-1), kind="stable")
    det_taken = [False] * len(boxes)
    trk_taken = [False] * len(tracks)
    matches = []
    for k in order:
        d, t = divmod(int(k), len(tracks))
        if not (det_taken[d] or trk_taken[t]):
            det_taken[d] = trk_taken[t] = True
            matches.append((d, t))
    return [(d, t) for d, t in matches if aff[d, t] >= threshold]


class FilterpyBackend:
    """The reference: readable, per-track, as the seed code; slow."""

    def __init__(self, config: TrackerConfig):
        self.config = config
        self.tracks: dict[int, list[_FilterpyTrack]] = {}
        self.next_id = 0

    def _all(self) -> list[_FilterpyTrack]:
        return sorted((t for ts in self.tracks.values() for t in ts), key=lambda t: t.track_id)

    def step(self, boxes, class_ids, scores, sweep, timestamp):
        cfg = self.config
        for tracks in self.tracks.values():
            for trk in tracks:
                trk.kf.predict()
                trk.kf.x[3, 0] = wrap_angle(trk.kf.x[3, 0])
                trk.time_since_update += 1

        fills: dict[int, list[tuple[_FilterpyTrack, np.ndarray, np.ndarray]]] = {}
        unmatched_all: list[int] = []
        for c in sorted(set(self.tracks) | set(np.unique(class_ids).tolist())):
            tracks = self.tracks.get(c, [])
            det_idx = np.nonzero(class_ids == c)[0]
            matches = _associate(boxes[det_idx], tracks, cfg.iou_threshold) if tracks and det_idx.size else []
            matched_dets = {d for d, _ in matches}
            unmatched_all.extend(int(det_idx[d]) for d in range(det_idx.size) if d not in matched_dets)
            for d, t in matches:
                trk = tracks[t]
                det = int(det_idx[d])
                z = boxes[det][BOX_TO_STATE].copy()
                pred, obs = orientation_correction(trk.kf.x[3, 0], z[3])
                trk.kf.x[3, 0] = pred
                z[3] = obs
                trk.kf.update(z)
                trk.kf.x[3, 0] = wrap_angle(trk.kf.x[3, 0])
                gap = sweep - trk.last_sweep - 1
                new_box = trk.box()
                if 1 <= gap <= cfg.max_gap:
                    for k in range(1, gap + 1):
                        filled = interpolate_boxes(trk.last_box, new_box, k / (gap + 1))
                        trk.past[trk.last_sweep + k] = (filled, True)
                        velocity = fill_velocity(trk.last_box, new_box, gap + 1, cfg.sweep_hz)
                        fills.setdefault(trk.last_sweep + k, []).append((trk, filled, velocity))
                trk.time_since_update = 0
                trk.hits += 1
                trk.score_sum += float(scores[det])
                trk.last_sweep = sweep
                trk.last_box = new_box
                trk.past[sweep] = (new_box, False)

        for det in sorted(unmatched_all):
            c = int(class_ids[det])
            trk = _FilterpyTrack(boxes[det], self.next_id, c, scores[det], sweep)
            self.next_id += 1
            self.tracks.setdefault(c, []).append(trk)

        updated = [t for t in self._all() if t.time_since_update == 0]
        output = self._sweep_tracks(
            sweep,
            timestamp,
            updated,
            [t.box() for t in updated],
            [t.kf.x[7:, 0] * cfg.sweep_hz for t in updated],
        )
        fill_out = None
        if fills:
            rows = sorted((s, trk.track_id, trk, box, vel) for s, fs in fills.items() for trk, box, vel in fs)
            fill_out = GapFills(
                np.array([r[0] for r in rows], dtype=np.int64),
                np.array([r[1] for r in rows], dtype=np.int64),
                np.stack([r[3] for r in rows]),
                np.array([r[2].class_id for r in rows], dtype=np.int16),
                np.array([r[2].score_sum / r[2].hits for r in rows]),
                np.stack([r[4] for r in rows]),
                np.array([r[2].hits for r in rows], dtype=np.int64),
            )

        oldest = sweep - cfg.history + 1
        for c in list(self.tracks):
            alive = [t for t in self.tracks[c] if t.time_since_update < cfg.max_age]
            for t in alive:
                for s in [s for s in t.past if s < oldest]:
                    del t.past[s]
            if alive:
                self.tracks[c] = alive
            else:
                del self.tracks[c]
        return output, fill_out

    @staticmethod
    def _sweep_tracks(sweep, timestamp, tracks, boxes, velocities) -> SweepTracks:
        if not tracks:
            return SweepTracks.empty(sweep, timestamp)
        order = np.argsort([t.track_id for t in tracks], kind="stable")
        tracks = [tracks[i] for i in order]
        n = len(tracks)
        return SweepTracks(
            sweep,
            timestamp,
            np.array([t.track_id for t in tracks], dtype=np.int64),
            np.stack([boxes[i] for i in order]).astype(np.float64),
            np.array([t.class_id for t in tracks], dtype=np.int16),
            np.array([t.score_sum / t.hits for t in tracks]),
            np.stack([velocities[i] for i in order]).astype(np.float64),
            np.array([t.hits for t in tracks], dtype=np.int64),
            np.zeros(n, dtype=bool),
        )

    def history(self, track_ids, horizon, sweep, timestamps):
        by_id = {t.track_id: t for t in self._all()}
        missing = [tid for tid in track_ids.tolist() if tid not in by_id]
        if missing:
            raise ValueError(f"history: track_ids {missing[:5]} are not live tracks")
        n = len(track_ids)
        boxes = np.zeros((n, horizon, 7))
        valid = np.zeros((n, horizon), dtype=bool)
        interp = np.zeros((n, horizon), dtype=bool)
        class_ids = np.zeros(n, dtype=np.int16)
        for i, tid in enumerate(track_ids.tolist()):
            trk = by_id[tid]
            class_ids[i] = trk.class_id
            for j in range(horizon):
                entry = trk.past.get(sweep - horizon + 1 + j)
                if entry is not None:
                    boxes[i, j], interp[i, j] = entry
                    valid[i, j] = True
        return TrackHistory(track_ids.copy(), class_ids, boxes, valid, interp, timestamps)

    def state(self) -> TrackerState:
        tracks = self._all()
        return TrackerState(
            np.array([t.track_id for t in tracks], dtype=np.int64),
            np.array([t.class_id for t in tracks], dtype=np.int16),
            np.array([t.kf.x[:, 0] for t in tracks]).reshape(-1, DIM_X),
            np.array([t.kf.P for t in tracks]).reshape(-1, DIM_X, DIM_X),
            np.array([t.time_since_update for t in tracks], dtype=np.int64),
            np.array([t.hits for t in tracks], dtype=np.int64),
            np.array([t.score_sum for t in tracks], dtype=np.float64),
        )

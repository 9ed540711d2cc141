"""The tracker's compiled backend: every track a row of the tables of `tracker_kernels` (`slots`
lists the live ones in id order), and one compiled call per sweep (`tracker_kernels.step`:
predict, association, update, gap fills, deaths, births, output).

Per-class association and one greedy pass over all same-class pairs are the same thing, since
classes never compete for a detection. The filterpy reference (`tracker_reference.py`) gives the
same tracks.
"""

from __future__ import annotations

import numpy as np

from v4c_env.perception import tracker_kernels as kernels
from v4c_env.perception.boxes import paired_iou_3d
from v4c_env.perception.tracks import GapFills, SweepTracks, TrackerConfig, TrackerState, TrackHistory


class _PendingFills:
    """A step's gap fills as the kernel wrote them (copies), turned into GapFills only when asked
    for: the environment reads histories, not fills."""

    def __init__(self, fill_f: np.ndarray, fill_k: np.ndarray):
        self.fill_f, self.fill_k = fill_f, fill_k

    def split(self, timestamp_of) -> tuple[SweepTracks, ...]:
        f, k = self.fill_f, self.fill_k
        box, vel = kernels.FILL_BOX, kernels.FILL_VELOCITY
        fills = GapFills(
            k[:, kernels.FILL_SWEEP].copy(),
            k[:, kernels.FILL_ID].copy(),
            f[:, box : box + 7].copy(),
            k[:, kernels.FILL_CLS].astype(np.int16),
            f[:, kernels.FILL_SCORE].copy(),
            f[:, vel : vel + 3].copy(),
            k[:, kernels.FILL_HITS].copy(),
        )
        return fills.split(timestamp_of)


class BatchedBackend:
    """AB3DMOT on the tables of `tracker_kernels` (f, k, past, flags), with spare rows for births;
    the live tracks are rows slots[:n], in id order."""

    def __init__(self, config: TrackerConfig, capacity: int = 64):
        self.config = config
        self.n = 0
        self.next_id = 0
        self._kernel_config = (float(config.iou_threshold), config.max_age, config.max_gap, float(config.sweep_hz))
        self.slots = np.zeros(0, dtype=np.int64)
        self._allocate(capacity)
        self._fill_f = np.zeros((0, kernels.FILL_FLOAT_WIDTH))
        self._fill_k = np.zeros((0, kernels.FILL_INT_WIDTH), dtype=np.int64)

    def _allocate(self, capacity: int) -> None:
        """Tables with `capacity` rows, the current rows kept where they are, the new ones free."""
        history = self.config.history
        tables = (
            np.zeros((capacity, kernels.FLOAT_WIDTH)),
            np.zeros((capacity, kernels.INT_WIDTH), dtype=np.int64),
            np.zeros((capacity, history, 7)),
            np.zeros((capacity, history), dtype=np.int8),
        )
        old = self.slots.size
        if old:
            for new, current in zip(tables, self.tables):
                new[:old] = current
        self.tables = tables
        self.slots = np.concatenate([self.slots, np.arange(old, capacity, dtype=np.int64)])

    def step(self, boxes, class_ids, scores, sweep, timestamp):
        m, n = boxes.shape[0], self.n
        if n + m > self.slots.size:
            self._allocate(max(2 * (n + m), 64))
        fill_rows = m * min(self.config.max_gap, self.config.max_age - 1)  # see kernels.advance
        if fill_rows > self._fill_f.shape[0]:
            self._fill_f = np.zeros((2 * fill_rows, kernels.FILL_FLOAT_WIDTH))
            self._fill_k = np.zeros((2 * fill_rows, kernels.FILL_INT_WIDTH), dtype=np.int64)
        fills = (self._fill_f, self._fill_k)
        out = (
            np.empty(m, dtype=np.int64),
            np.empty((m, 7)),
            np.empty(m, dtype=np.int16),
            np.empty(m),
            np.empty((m, 3)),
            np.empty(m, dtype=np.int64),
        )
        detections = (boxes, class_ids, scores)  # C-contiguous (tracks.check_detections): one compiled layout
        config, tables, slots = self._kernel_config, self.tables, self.slots
        live, next_id, num_fills = kernels.step(tables, slots, n, self.next_id, sweep, detections, config, out, fills)
        if live < 0:  # a nearly aligned pair: its IoU from the vertex kernel (rare)
            det, trk, iou, nearly, predicted = kernels.candidates(tables[0], tables[1], slots[:n], *detections[:2])
            iou[nearly] = paired_iou_3d(boxes[det[nearly]], predicted[trk[nearly]])
            pairs = (det, trk, iou)
            live, next_id, num_fills = kernels.advance(
                tables, slots, n, self.next_id, sweep, detections, pairs, config, out, fills
            )
        self.n, self.next_id = live, next_id
        output = SweepTracks(sweep, timestamp, *out, np.zeros(m, dtype=bool))
        if not num_fills:
            return output, None
        return output, _PendingFills(self._fill_f[:num_fills].copy(), self._fill_k[:num_fills].copy())

    def history(self, track_ids, horizon, sweep, timestamps):
        q = track_ids.shape[0]
        boxes = np.empty((q, horizon, 7))
        valid = np.empty((q, horizon), dtype=bool)
        interpolated = np.empty((q, horizon), dtype=bool)
        class_ids = np.empty(q, dtype=np.int16)
        _, k, past, flags = self.tables
        rows = self.slots[: self.n]
        unknown = kernels.gather_history(k, past, flags, rows, track_ids, sweep, boxes, valid, interpolated, class_ids)
        if unknown >= 0:
            missing = track_ids[~np.isin(track_ids, k[rows, kernels.ID])]
            raise ValueError(f"history: track_ids {missing[:5].tolist()} are not live tracks")
        return TrackHistory(track_ids.copy(), class_ids, boxes, valid, interpolated, timestamps)

    def state(self) -> TrackerState:
        rows = self.slots[: self.n]
        f, k = self.tables[0][rows], self.tables[1][rows]
        x = kernels.X
        return TrackerState(
            k[:, kernels.ID].copy(),
            k[:, kernels.CLS].astype(np.int16),
            f[:, x : x + 10].copy(),
            kernels.dense_covariance(f),
            k[:, kernels.TSU].copy(),
            k[:, kernels.HITS].copy(),
            f[:, kernels.SCORE].copy(),
        )

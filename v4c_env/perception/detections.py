"""The per-sweep containers that flow from the detector to the tracker and the evaluators."""

from __future__ import annotations

from dataclasses import dataclass, fields

import numpy as np

from v4c_env.taxonomy import NUM_CLASSES


@dataclass(frozen=True)
class Detections:
    """The detections of one sweep, in the city frame.

    Attributes:
        timestamp_ns: the sweep's timestamp.
        boxes: (num_detections, 7) float64, x, y, z, length, width, height, yaw.
        class_ids: (num_detections,) int16, index into taxonomy.CATEGORIES.
        scores: (num_detections,) float64 in [0, 1].
        gt_index: (num_detections,) int32, the Scene track a detection came from, -1 for a false
            positive (for analysis and tests only; the tracker never reads it).
    """

    timestamp_ns: int
    boxes: np.ndarray
    class_ids: np.ndarray
    scores: np.ndarray
    gt_index: np.ndarray

    def __post_init__(self) -> None:
        where = f"detections at {self.timestamp_ns}"
        n = len(self.scores)
        if self.boxes.shape != (n, 7):
            raise ValueError(f"{where}: boxes has shape {self.boxes.shape}, expected ({n}, 7)")
        for name in ("class_ids", "gt_index"):
            if getattr(self, name).shape != (n,):
                raise ValueError(f"{where}: {name} has shape {getattr(self, name).shape}, expected ({n},)")
        if not np.isfinite(self.boxes).all():
            raise ValueError(f"{where}: boxes contain NaN or infinity")
        if (self.boxes[:, 3:6] <= 0).any():
            raise ValueError(f"{where}: boxes have a non-positive size")
        if not np.isfinite(self.scores).all() or (self.scores < 0).any() or (self.scores > 1).any():
            raise ValueError(f"{where}: scores must be finite and in [0, 1]")
        if n and (self.class_ids.min() < 0 or self.class_ids.max() >= NUM_CLASSES):
            raise ValueError(f"{where}: class_ids outside 0..{NUM_CLASSES - 1}")

    @classmethod
    def unchecked(
        cls, timestamp_ns: int, boxes: np.ndarray, class_ids: np.ndarray, scores: np.ndarray, gt_index: np.ndarray
    ) -> Detections:
        """Detections without `__post_init__`'s checks, for a producer whose arrays hold, by
        construction, what the checks test (the detector's ensembling); user input goes through
        the checked constructor."""
        self = object.__new__(cls)
        for name, value in zip(_FIELDS, (timestamp_ns, boxes, class_ids, scores, gt_index)):
            object.__setattr__(self, name, value)
        return self

    def __len__(self) -> int:
        return len(self.scores)

    @staticmethod
    def empty(timestamp_ns: int) -> Detections:
        return Detections(
            timestamp_ns,
            np.zeros((0, 7)),
            np.zeros(0, dtype=np.int16),
            np.zeros(0),
            np.zeros(0, dtype=np.int32),
        )


_FIELDS = tuple(field.name for field in fields(Detections))


def check_sweep_boxes(where: str, boxes: np.ndarray, class_ids: np.ndarray, scores: np.ndarray | None = None) -> None:
    """A ValueError starting with `where` for non-finite boxes or scores, non-positive sizes or
    unknown class ids of one sweep's (n, 7) boxes."""
    if not np.isfinite(boxes).all():
        raise ValueError(f"{where}: boxes contain NaN or infinity")
    if (boxes[:, 3:6] <= 0).any():
        raise ValueError(f"{where}: boxes have a non-positive size")
    if len(class_ids) and (class_ids.min() < 0 or class_ids.max() >= NUM_CLASSES):
        raise ValueError(f"{where}: class_ids outside 0..{NUM_CLASSES - 1}")
    if scores is not None and not np.isfinite(scores).all():
        raise ValueError(f"{where}: scores contain NaN or infinity")

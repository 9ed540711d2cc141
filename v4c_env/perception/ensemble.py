"""The seed pipeline's greedy confidence-weighted ensembling of several detectors' boxes.

Per class and timestep: take the boxes by decreasing score; the highest remaining one is the
reference; every remaining box of that class whose 2-D centre lies within `radius_m` of the
reference (the reference included) is merged into one box, the score-weighted average of centre,
size and orientation; the merged boxes leave the pool. Nothing is filtered by score, so boxes
farther than the radius from every reference survive as duplicates, as in the seed.

Orientation is averaged as a score-weighted circular mean, so that a box flipped by pi in a minority
of models does not pull the heading to a right angle; the merged box keeps its reference's score.

`ensemble` merges one sweep; `ensemble_sweeps` merges every sweep of a scene in one pass with the
same result, bit for bit (the detector's path), as compiled loops (`detector_kernels`);
`close_pairs` finds the same-group pairs within a radius for the detector's crowd count.
"""

from __future__ import annotations

import numpy as np

from v4c_env.perception import detector_kernels as kernels


def ensemble(
    boxes: np.ndarray,
    class_ids: np.ndarray,
    scores: np.ndarray,
    radius_m: float,
    gt_index: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Greedy confidence-weighted merging of one sweep's boxes (of all models together).

    Args:
        boxes: (N, 7) float64, x, y, z, length, width, height, yaw.
        class_ids: (N,) int.
        scores: (N,) float64, > 0 for a weighted average (0-score boxes get a tiny weight).
        radius_m: merge radius on the 2-D centre distance (strictly less than).
        gt_index: (N,) int or None, carried from each merged box's reference (for analysis).

    Returns:
        boxes (M, 7), class_ids (M,) int16, scores (M,), gt_index (M,) int32 (-1 if None was
        given), M <= N, ordered by decreasing score.

    Raises:
        ValueError: on mismatched shapes, non-finite values, a negative class id or a
            non-positive radius.
    """
    n = len(np.asarray(scores))
    return ensemble_sweeps(boxes, class_ids, scores, radius_m, gt_index, np.zeros(n, dtype=np.int64), 1)[0]


def ensemble_sweeps(
    boxes: np.ndarray,
    class_ids: np.ndarray,
    scores: np.ndarray,
    radius_m: float,
    gt_index: np.ndarray | None,
    sweep: np.ndarray,
    num_sweeps: int,
) -> list[tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]]:
    """`ensemble` of every sweep of a scene in one pass: the same result as one call per sweep.

    Args:
        boxes, class_ids, scores, radius_m, gt_index: as for `ensemble`, the boxes of all sweeps.
        sweep: (N,) int in [0, num_sweeps), the sweep of each box; only boxes of one sweep merge.
            Equal scores within a sweep keep the input order, as in `ensemble`.
        num_sweeps: how many sweeps to return (sweeps without a box give empty arrays).

    Returns:
        num_sweeps tuples as `ensemble` returns them.

    Raises:
        ValueError: on mismatched shapes, non-finite values, a non-positive radius, a negative
            class id or a sweep outside [0, num_sweeps).
    """
    boxes = np.asarray(boxes, dtype=np.float64)
    class_ids = np.asarray(class_ids)
    scores = np.asarray(scores, dtype=np.float64)
    sweep = np.asarray(sweep)
    n = len(scores)
    if boxes.shape != (n, 7) or class_ids.shape != (n,):
        raise ValueError(
            f"ensemble: boxes {boxes.shape}, class_ids {class_ids.shape}, scores {scores.shape} "
            f"do not describe the same (N, 7) / (N,) boxes"
        )
    if gt_index is None:
        gt_index = np.full(n, -1, dtype=np.int32)
    gt_index = np.asarray(gt_index)
    if gt_index.shape != (n,):
        raise ValueError(f"ensemble: gt_index has shape {gt_index.shape}, expected ({n},)")
    if sweep.shape != (n,):
        raise ValueError(f"ensemble: sweep has shape {sweep.shape}, expected ({n},)")
    if n and (sweep.min() < 0 or sweep.max() >= num_sweeps):
        raise ValueError(f"ensemble: sweep indices must lie in [0, {num_sweeps})")
    if not np.isfinite(boxes).all():
        raise ValueError("ensemble: boxes contain NaN or infinity")
    if not np.isfinite(scores).all():
        raise ValueError("ensemble: scores contain NaN or infinity")
    if not (np.isfinite(radius_m) and radius_m > 0):
        raise ValueError(f"ensemble: radius_m must be > 0, got {radius_m!r}")

    # Rank by sweep, class, then decreasing score (stable: equal scores keep the input order).
    # Within a sweep this is the rank order of a single-sweep call, so every sum adds the same
    # numbers in the same order as one call per sweep would.
    sweep = sweep.astype(np.int64)
    keys = class_ids.astype(np.int64)
    if n and keys.min() < 0:
        raise ValueError(f"ensemble: class ids must be >= 0, got {int(keys.min())}")
    num_classes = int(keys.max(initial=0)) + 1
    if num_sweeps * num_classes > 4 * n + 1024:
        # Sparse class ids: their ranks (np.unique sorts) keep the order with a short key range.
        _, keys = np.unique(keys, return_inverse=True)
        num_classes = int(keys.max(initial=0)) + 1
    order, runs = kernels.rank_boxes(sweep, keys.astype(np.int64), scores, num_classes, num_sweeps)
    # The seed's greedy pass: in rank order, a box that no earlier reference merged is a reference and
    # merges the later boxes of its sweep and class within the radius.
    yaw = np.ascontiguousarray(boxes[:, 6])
    ref_rows, total, merged, sin, cos = kernels.greedy_merge(
        order, runs, boxes, np.sin(yaw), np.cos(yaw), scores, float(radius_m)
    )
    out = np.empty((len(ref_rows), 7))
    out[:, :6] = merged / total[:, None]
    out[:, 6] = np.arctan2(sin / total, cos / total)
    # Exactly opposite headings of equal weight have no mean: keep the reference's.
    degenerate = (np.abs(sin) < 1e-12 * total) & (np.abs(cos) < 1e-12 * total)
    out[degenerate, 6] = boxes[ref_rows[degenerate], 6]

    # Per sweep by decreasing score, ties in rank order; then cut into sweeps.
    final, ends = kernels.order_by_score(ref_rows, sweep, scores, num_sweeps)
    ref_rows = ref_rows[final]
    columns = (
        out[final],
        class_ids[ref_rows].astype(np.int16),
        scores[ref_rows],
        gt_index[ref_rows].astype(np.int32),
    )
    ends = ends.tolist()
    return [tuple(c[a:b] for c in columns) for a, b in zip([0] + ends[:-1], ends)]


def close_pairs(xy: np.ndarray, group: np.ndarray, radius_m: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The pairs of points of the same group within `radius_m` (inclusive) of each other.

    Args:
        xy: (N, 2) float64 points.
        group: (N,) int >= 0.
        radius_m: > 0.

    Returns:
        i, j (K,) int64 with i < j, sorted by i then j, and their distances (K,).
    """
    xy = np.ascontiguousarray(xy, dtype=np.float64).reshape(-1, 2)
    group = np.ascontiguousarray(group, dtype=np.int64)
    if group.shape != (len(xy),):
        raise ValueError(f"close_pairs: group has shape {group.shape}, expected ({len(xy)},)")
    return kernels.close_pairs(xy, group, float(radius_m))

"""The seed pipeline's greedy confidence-weighted ensembling of several detectors' boxes.

Per class and timestep: take the boxes by decreasing score; the highest remaining one is the
reference; every remaining box of that class whose 2-D centre lies within `radius_m` of the
reference (the reference included) is merged into one box, the score-weighted average of centre,
size and orientation; the merged boxes leave the pool. Nothing is filtered by score, so boxes
farther than the radius from every reference survive as duplicates, as in the seed.

Orientation is averaged as a score-weighted circular mean, so that a box flipped by pi in a minority
of models does not pull the heading to a right angle; the merged box keeps its reference's score.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree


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
        ValueError: on mismatched shapes, non-finite values or a non-positive radius.
    """
    boxes = np.asarray(boxes, dtype=np.float64)
    class_ids = np.asarray(class_ids)
    scores = np.asarray(scores, dtype=np.float64)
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
    if not np.isfinite(boxes).all():
        raise ValueError("ensemble: boxes contain NaN or infinity")
    if not np.isfinite(scores).all():
        raise ValueError("ensemble: scores contain NaN or infinity")
    if not (np.isfinite(radius_m) and radius_m > 0):
        raise ValueError(f"ensemble: radius_m must be > 0, got {radius_m!r}")

    out_boxes, out_classes, out_scores, out_gt = [], [], [], []
    for cls in np.unique(class_ids):
        idx = np.flatnonzero(class_ids == cls)
        # Stable sort so that equal scores keep the input order (deterministic results).
        idx = idx[np.argsort(-scores[idx], kind="stable")]
        xy = boxes[idx, :2]
        neighbours = cKDTree(xy).query_ball_point(xy, r=radius_m, p=2.0, return_sorted=False)
        taken = np.zeros(len(idx), dtype=bool)
        for ref in range(len(idx)):
            if taken[ref]:
                continue
            members = np.array([j for j in neighbours[ref] if not taken[j]], dtype=np.int64)
            # query_ball_point includes the boundary; the merge rule is strict.
            d = np.linalg.norm(xy[members] - xy[ref], axis=1)
            members = members[(d < radius_m) | (members == ref)]
            taken[members] = True
            rows = idx[members]
            w = np.maximum(scores[rows], 1e-9)
            w = w / w.sum()
            merged = np.empty(7)
            merged[:6] = w @ boxes[rows, :6]
            merged[6] = np.arctan2(w @ np.sin(boxes[rows, 6]), w @ np.cos(boxes[rows, 6]))
            if not np.isfinite(merged[6]) or (
                abs(w @ np.sin(boxes[rows, 6])) < 1e-12 and abs(w @ np.cos(boxes[rows, 6])) < 1e-12
            ):
                merged[6] = boxes[idx[ref], 6]  # exactly opposite headings, equal weights
            out_boxes.append(merged)
            out_classes.append(cls)
            out_scores.append(scores[idx[ref]])
            out_gt.append(gt_index[idx[ref]])

    if not out_scores:
        return np.zeros((0, 7)), np.zeros(0, dtype=np.int16), np.zeros(0), np.zeros(0, dtype=np.int32)
    order = np.argsort(-np.asarray(out_scores), kind="stable")
    return (
        np.asarray(out_boxes)[order],
        np.asarray(out_classes, dtype=np.int16)[order],
        np.asarray(out_scores, dtype=np.float64)[order],
        np.asarray(out_gt, dtype=np.int32)[order],
    )

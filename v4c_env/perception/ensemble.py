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

    if n == 0:
        return np.zeros((0, 7)), np.zeros(0, dtype=np.int16), np.zeros(0), np.zeros(0, dtype=np.int32)

    # Rank by class, then decreasing score (stable: equal scores keep the input order).
    order = np.lexsort((np.arange(n), -scores, class_ids))
    ranked_xy = boxes[order, :2]
    ranked_cls = class_ids[order]
    # Same-class pairs closer than the radius (strictly), as (earlier, later) ranks.
    spread = np.abs(ranked_xy).max() + 4 * radius_m + 1.0
    keyed = ranked_xy + (ranked_cls[:, None].astype(np.float64) * 3.0 * spread) * np.array([1.0, 0.0])
    pairs = cKDTree(keyed).query_pairs(r=radius_m, p=2.0, output_type="ndarray")
    if len(pairs):
        pairs = np.sort(pairs, axis=1)
        d = np.linalg.norm(ranked_xy[pairs[:, 0]] - ranked_xy[pairs[:, 1]], axis=1)
        pairs = pairs[(d < radius_m) & (ranked_cls[pairs[:, 0]] == ranked_cls[pairs[:, 1]])]
    earlier, later = (pairs[:, 0], pairs[:, 1]) if len(pairs) else (np.zeros(0, int), np.zeros(0, int))

    # The greedy pass in rounds: a box is a reference when no earlier box within the radius is one
    # (such a reference would have merged it); it is merged away when one is. Every round settles
    # at least the earliest unsettled box, usually all but a few.
    REF, MERGED, OPEN = 1, 0, -1
    state = np.full(n, OPEN)
    while (state == OPEN).any():
        blocked = np.zeros(n, dtype=bool)
        np.logical_or.at(blocked, later, state[earlier] == OPEN)
        merged_by_ref = np.zeros(n, dtype=bool)
        np.logical_or.at(merged_by_ref, later, state[earlier] == REF)
        open_now = state == OPEN
        state[open_now & merged_by_ref] = MERGED
        state[open_now & ~merged_by_ref & ~blocked] = REF

    # A merged box belongs to the earliest reference within the radius: the first to sweep it up.
    owner = np.where(state == REF, np.arange(n), n)
    ref_pair = state[earlier] == REF
    np.minimum.at(owner, later[ref_pair], earlier[ref_pair])

    w = np.maximum(scores[order], 1e-9)
    total = np.bincount(owner, weights=w, minlength=n)
    merged = np.stack([np.bincount(owner, weights=w * boxes[order, k], minlength=n) for k in range(6)], axis=1)
    sin = np.bincount(owner, weights=w * np.sin(boxes[order, 6]), minlength=n)
    cos = np.bincount(owner, weights=w * np.cos(boxes[order, 6]), minlength=n)
    refs = np.flatnonzero(state == REF)
    out = np.empty((len(refs), 7))
    out[:, :6] = merged[refs] / total[refs, None]
    out[:, 6] = np.arctan2(sin[refs] / total[refs], cos[refs] / total[refs])
    # Exactly opposite headings of equal weight have no mean: keep the reference's.
    degenerate = (np.abs(sin[refs]) < 1e-12 * total[refs]) & (np.abs(cos[refs]) < 1e-12 * total[refs])
    out[degenerate, 6] = boxes[order[refs[degenerate]], 6]

    ref_rows = order[refs]
    final = np.lexsort((np.arange(len(refs)), -scores[ref_rows]))
    return (
        out[final],
        class_ids[ref_rows][final].astype(np.int16),
        scores[ref_rows][final].astype(np.float64),
        gt_index[ref_rows][final].astype(np.int32),
    )

"""Intention points: k-means centres of training endpoints in each agent's own frame, per class group.

MTR seeds its motion queries with these points (64 per group): each query specialises in the futures
ending near its point, and the positive mode of a training sample is the point nearest its endpoint.
"""

from __future__ import annotations

import numpy as np
import torch

from agents.mtr.data import Frame, agent_pose, to_agent
from v4c_env.taxonomy import GROUP_BY_ID, GROUPS

NUM_GROUPS = len(GROUPS)


def kmeans(points: np.ndarray, k: int, seed: int = 0, iterations: int = 100) -> np.ndarray:
    """Deterministic k-means (k-means++ initialisation from `seed`, Lloyd iterations).

    Args:
        points: (N, 2) float; k: wanted centres, reduced to the number of distinct points.

    Returns:
        (k', 2) float32 centres, k' = min(k, distinct points), sorted by (distance from the origin,
        angle) so that the order does not depend on the initialisation's draw order.
    """
    points = np.asarray(points, np.float64)
    if points.ndim != 2 or points.shape[1] != 2 or len(points) == 0:
        raise ValueError(f"points must be a non-empty (N, 2) array, got shape {points.shape}")
    if not np.isfinite(points).all():
        raise ValueError("points contain NaN or infinity")
    if not isinstance(k, (int, np.integer)) or k < 1:
        raise ValueError(f"k must be an integer >= 1, got {k!r}")
    k = min(int(k), len(np.unique(points, axis=0)))
    rng = np.random.default_rng(seed)
    centres = [points[rng.integers(len(points))]]
    d2 = np.sum((points - centres[0]) ** 2, axis=1)
    for _ in range(1, k):
        # k-means++: the next centre drawn with probability proportional to the squared distance.
        centres.append(points[rng.choice(len(points), p=d2 / d2.sum())])
        d2 = np.minimum(d2, np.sum((points - centres[-1]) ** 2, axis=1))
    centres = np.array(centres)
    for _ in range(iterations):
        dist = np.sum((points[:, None] - centres[None]) ** 2, axis=-1)  # (N, k)
        label = dist.argmin(axis=1)
        new = centres.copy()
        for j in range(k):
            members = points[label == j]
            if len(members):
                new[j] = members.mean(axis=0)
            else:  # an empty cluster restarts at the point worst served by the others
                new[j] = points[dist.min(axis=1).argmax()]
        if np.allclose(new, centres):
            break
        centres = new
    order = np.lexsort((np.arctan2(centres[:, 1], centres[:, 0]), np.round(np.hypot(*centres.T), 6)))
    return centres[order].astype(np.float32)


def endpoints(frames: list[Frame]) -> tuple[np.ndarray, np.ndarray]:
    """Endpoints (N, 2) in the agent frame and class groups (N,) of the full-length (6-step) target
    futures of `frames`; a shortened future's last point is not a 3 s endpoint, so it is left out."""
    xy, groups = [], []
    for f in frames:
        full = f.targets["matched"] & f.targets["future_mask"].all(axis=1)
        if not full.any():
            continue
        tracks = torch.from_numpy(f.obs["tracks"][full])
        origin, heading = agent_pose(tracks, torch.from_numpy(f.obs["tracks_mask"][full]).bool())
        end = torch.from_numpy(f.targets["future"][full][:, -1:].astype(np.float32))
        xy.append(to_agent(end, origin, heading)[:, 0].numpy())
        groups.append(GROUP_BY_ID[f.obs["track_class"][full]])
    if not xy:
        return np.zeros((0, 2), np.float32), np.zeros(0, np.int64)
    return np.concatenate(xy), np.concatenate(groups)


def fit_intentions(frames: list[Frame], num_points: int = 64, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Intention points of every class group from the endpoints of `frames`.

    Returns:
        points (NUM_GROUPS, num_points, 2) float32 and mask (NUM_GROUPS, num_points) bool: group g has
        min(num_points, distinct endpoints) points; a group without endpoints gets the single point
        (0, 0), the stationary future, so that each group has at least one query.
    """
    xy, groups = endpoints(frames)
    points = np.zeros((NUM_GROUPS, num_points, 2), np.float32)
    mask = np.zeros((NUM_GROUPS, num_points), bool)
    for g in range(NUM_GROUPS):
        mine = xy[groups == g]
        centres = kmeans(mine, num_points, seed=seed + g) if len(mine) else np.zeros((1, 2), np.float32)
        points[g, : len(centres)] = centres
        mask[g, : len(centres)] = True
    return points, mask

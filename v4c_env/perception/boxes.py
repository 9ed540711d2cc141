"""Rotated box geometry in numpy: bird's-eye-view (BEV) intersection, BEV IoU and 3-D IoU.

Boxes follow the Scene convention, (..., 7) float64 rows of x, y, z (box centre), length, width,
height, yaw, with length along the heading. The BEV footprint of a box is the rectangle of its
length and width rotated by yaw; the 3-D intersection is the BEV intersection times the overlap
of the vertical extents [z - h/2, z + h/2].

The kernel works on aligned pairs: the intersection of two convex quadrilaterals is the convex
polygon whose vertices are the corners of each box inside the other plus the crossings of their
edges, so it gathers those (at most 4 + 4 + 16) points, orders them by angle around their mean
and takes the shoelace area. That needs no per-pair branching, so thousands of pairs cost a few
numpy calls. Matrix functions (N x M) first discard pairs whose circumscribed circles are apart,
which is most pairs in a driving scene, and run the kernel on the rest only, in chunks, so that a
sweep with thousands of boxes stays within memory.
"""

from __future__ import annotations

import numpy as np

# A corner within this distance (metres) of the other box's boundary counts as inside, so that
# touching and shared edges keep their vertices despite rounding.
_INSIDE_EPS = 1e-9
# Edges whose cross product is below this are parallel; their shared points are corners that the
# inside test already collects.
_PARALLEL_EPS = 1e-12
# Pairs per kernel call: bounds the (chunk, 24, 2) temporaries to a few tens of megabytes.
_PAIR_CHUNK = 65536
# Entries of the (rows, M) distance matrix computed at once by `overlapping_pairs`.
_PREFILTER_CHUNK = 1 << 20


def _as_boxes(name: str, boxes) -> np.ndarray:
    """`boxes` as an (N, 7) float64 array; a ValueError names `name` unless finite with sizes >= 0."""
    array = np.asarray(boxes, dtype=np.float64)
    if array.ndim != 2 or array.shape[1] != 7:
        raise ValueError(f"{name} has shape {array.shape}, expected (N, 7)")
    if not np.isfinite(array).all():
        raise ValueError(f"{name} contains NaN or infinity")
    if (array[:, 3:6] < 0).any():
        raise ValueError(f"{name} has a negative length, width or height")
    return array


def box_corners_bev(boxes: np.ndarray) -> np.ndarray:
    """BEV corners of boxes, counter-clockwise from front-left.

    Args:
        boxes: (..., 7) x, y, z, length, width, height, yaw.

    Returns:
        (..., 4, 2) float64 corner coordinates.
    """
    boxes = np.asarray(boxes, dtype=np.float64)
    half_l = 0.5 * boxes[..., 3, None]
    half_w = 0.5 * boxes[..., 4, None]
    local_x = np.array([1.0, -1.0, -1.0, 1.0]) * half_l
    local_y = np.array([1.0, 1.0, -1.0, -1.0]) * half_w
    c = np.cos(boxes[..., 6, None])
    s = np.sin(boxes[..., 6, None])
    x = boxes[..., 0, None] + c * local_x - s * local_y
    y = boxes[..., 1, None] + s * local_x + c * local_y
    return np.stack([x, y], axis=-1)


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]


def _inside(points: np.ndarray, boxes: np.ndarray) -> np.ndarray:
    """(P, K) bool: points (P, K, 2) inside (or on the boundary of) the BEV rectangles (P, 7)."""
    c = np.cos(boxes[:, 6, None])
    s = np.sin(boxes[:, 6, None])
    dx = points[..., 0] - boxes[:, 0, None]
    dy = points[..., 1] - boxes[:, 1, None]
    along = dx * c + dy * s
    across = dy * c - dx * s
    return (np.abs(along) <= 0.5 * boxes[:, 3, None] + _INSIDE_EPS) & (
        np.abs(across) <= 0.5 * boxes[:, 4, None] + _INSIDE_EPS
    )


def _pair_intersection_kernel(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(P,) BEV intersection areas of aligned pairs of (P, 7) boxes, unchecked."""
    if a.shape[0] == 0:
        return np.zeros(0)
    # Work relative to a's centre: city coordinates reach 1e4 m, where corner rounding would
    # otherwise dominate the tolerance of the inside test.
    origin = a[:, :2].copy()
    a = a.copy()
    b = b.copy()
    a[:, :2] = 0.0
    b[:, :2] -= origin
    ca = box_corners_bev(a)  # (P, 4, 2)
    cb = box_corners_bev(b)

    a_in_b = _inside(ca, b)
    b_in_a = _inside(cb, a)

    # Edge i of a runs p_i -> p_i + r_i, edge j of b runs q_j -> q_j + s_j; they cross at
    # p + t r with t, u in [0, 1].
    p = ca[:, :, None, :]
    r = (np.roll(ca, -1, axis=1) - ca)[:, :, None, :]
    q = cb[:, None, :, :]
    s = (np.roll(cb, -1, axis=1) - cb)[:, None, :, :]
    denom = _cross(r, s)  # (P, 4, 4)
    qp = q - p
    parallel = np.abs(denom) <= _PARALLEL_EPS
    safe = np.where(parallel, 1.0, denom)
    t = _cross(qp, s) / safe
    u = _cross(qp, r) / safe
    crossing = ~parallel & (t >= 0.0) & (t <= 1.0) & (u >= 0.0) & (u <= 1.0)
    crossings = (p + t[..., None] * r).reshape(-1, 16, 2)

    points = np.concatenate([ca, cb, crossings], axis=1)  # (P, 24, 2)
    mask = np.concatenate([a_in_b, b_in_a, crossing.reshape(-1, 16)], axis=1)
    count = mask.sum(axis=1)
    centre = (points * mask[..., None]).sum(axis=1) / np.maximum(count, 1)[:, None]
    rel = points - centre[:, None, :]
    angle = np.where(mask, np.arctan2(rel[..., 1], rel[..., 0]), np.inf)
    order = np.argsort(angle, axis=1, kind="stable")
    rel = np.take_along_axis(rel, order[..., None], axis=1)
    ordered_mask = np.take_along_axis(mask, order, axis=1)
    # Absent points repeat the first vertex: their shoelace terms vanish and the last real vertex
    # still closes onto the first.
    rel = np.where(ordered_mask[..., None], rel, rel[:, :1, :])
    area = 0.5 * np.abs(_cross(rel, np.roll(rel, -1, axis=1)).sum(axis=1))
    # The intersection lies in both footprints; the bound makes a degenerate box's exactly 0 and
    # keeps the IoU of identical boxes at most 1 despite rounding.
    area = np.minimum(area, np.minimum(a[:, 3] * a[:, 4], b[:, 3] * b[:, 4]))
    return np.where(count >= 3, area, 0.0)


def _pair_intersection(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    if a.shape[0] <= _PAIR_CHUNK:
        return _pair_intersection_kernel(a, b)
    return np.concatenate(
        [
            _pair_intersection_kernel(a[i : i + _PAIR_CHUNK], b[i : i + _PAIR_CHUNK])
            for i in range(0, a.shape[0], _PAIR_CHUNK)
        ]
    )


def _height_overlap(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    top = np.minimum(a[:, 2] + 0.5 * a[:, 5], b[:, 2] + 0.5 * b[:, 5])
    bottom = np.maximum(a[:, 2] - 0.5 * a[:, 5], b[:, 2] - 0.5 * b[:, 5])
    return np.maximum(top - bottom, 0.0)


def _ratio(inter: np.ndarray, area_a: np.ndarray, area_b: np.ndarray) -> np.ndarray:
    """inter / (area_a + area_b - inter), 0 where the union is empty (two degenerate boxes)."""
    union = area_a + area_b - inter
    return np.where(union > 0.0, inter / np.where(union > 0.0, union, 1.0), 0.0)


def _pair_iou_3d(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(P,) 3-D IoU of aligned pairs of checked (P, 7) boxes."""
    inter = _pair_intersection(a, b) * _height_overlap(a, b)
    vol_a = a[:, 3] * a[:, 4] * a[:, 5]
    vol_b = b[:, 3] * b[:, 4] * b[:, 5]
    return _ratio(inter, vol_a, vol_b)


def _pair_iou_bev(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    inter = _pair_intersection(a, b)
    return _ratio(inter, a[:, 3] * a[:, 4], b[:, 3] * b[:, 4])


def _overlapping_pairs(
    a: np.ndarray,
    b: np.ndarray,
    groups_a: np.ndarray | None = None,
    groups_b: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Unchecked `overlapping_pairs`."""
    n, m = a.shape[0], b.shape[0]
    if n == 0 or m == 0:
        empty = np.zeros(0, dtype=np.int64)
        return empty, empty
    # Half-diagonal = circumradius of the footprint; the small margin keeps touching pairs, whose
    # IoU is 0 anyway, from being dropped by rounding.
    radius_a = 0.5 * np.hypot(a[:, 3], a[:, 4]) + _INSIDE_EPS
    radius_b = 0.5 * np.hypot(b[:, 3], b[:, 4]) + _INSIDE_EPS
    rows = max(1, _PREFILTER_CHUNK // m)
    found_a, found_b = [], []
    for start in range(0, n, rows):
        stop = min(n, start + rows)
        dx = a[start:stop, 0, None] - b[None, :, 0]
        dy = a[start:stop, 1, None] - b[None, :, 1]
        reach = radius_a[start:stop, None] + radius_b[None, :]
        near = dx * dx + dy * dy <= reach * reach
        if groups_a is not None:
            near &= groups_a[start:stop, None] == groups_b[None, :]
        ia, ib = np.nonzero(near)
        found_a.append(ia + start)
        found_b.append(ib)
    return np.concatenate(found_a), np.concatenate(found_b)


def overlapping_pairs(
    boxes_a: np.ndarray,
    boxes_b: np.ndarray,
    groups_a: np.ndarray | None = None,
    groups_b: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Index pairs whose BEV footprints may intersect (their circumscribed circles meet).

    Every pair with a positive intersection is returned; some returned pairs may not intersect.

    Args:
        boxes_a: (N, 7). boxes_b: (M, 7).
        groups_a, groups_b: optional (N,) and (M,) integer labels (e.g. class ids); when given,
            only pairs with equal labels are returned.

    Returns:
        (ia, ib): two (P,) int64 arrays, sorted by ia then ib (row-major).
    """
    a = _as_boxes("boxes_a", boxes_a)
    b = _as_boxes("boxes_b", boxes_b)
    if (groups_a is None) != (groups_b is None):
        raise ValueError("groups_a and groups_b must be given together")
    if groups_a is not None:
        groups_a = np.asarray(groups_a)
        groups_b = np.asarray(groups_b)
        if groups_a.shape != (a.shape[0],) or groups_b.shape != (b.shape[0],):
            raise ValueError("groups_a and groups_b must have shapes (N,) and (M,)")
    return _overlapping_pairs(a, b, groups_a, groups_b)


def _matrix(pair_fn, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    out = np.zeros((a.shape[0], b.shape[0]))
    ia, ib = _overlapping_pairs(a, b)
    if ia.size:
        out[ia, ib] = pair_fn(a[ia], b[ib])
    return out


def bev_intersection_area(boxes_a: np.ndarray, boxes_b: np.ndarray) -> np.ndarray:
    """BEV intersection areas (m²) of every box of `boxes_a` with every box of `boxes_b`.

    Args:
        boxes_a: (N, 7). boxes_b: (M, 7).

    Returns:
        (N, M) float64.
    """
    return _matrix(_pair_intersection, _as_boxes("boxes_a", boxes_a), _as_boxes("boxes_b", boxes_b))


def bev_iou(boxes_a: np.ndarray, boxes_b: np.ndarray) -> np.ndarray:
    """Rotated BEV IoU, (N, M) float64 in [0, 1]; 0 where both footprints are empty.

    Args:
        boxes_a: (N, 7). boxes_b: (M, 7).
    """
    return _matrix(_pair_iou_bev, _as_boxes("boxes_a", boxes_a), _as_boxes("boxes_b", boxes_b))


def iou_3d(boxes_a: np.ndarray, boxes_b: np.ndarray) -> np.ndarray:
    """3-D IoU (BEV intersection x height overlap over the union volume), (N, M) float64 in [0, 1].

    0 where both boxes have zero volume.

    Args:
        boxes_a: (N, 7). boxes_b: (M, 7).
    """
    return _matrix(_pair_iou_3d, _as_boxes("boxes_a", boxes_a), _as_boxes("boxes_b", boxes_b))


def paired_bev_intersection_area(boxes_a: np.ndarray, boxes_b: np.ndarray) -> np.ndarray:
    """BEV intersection areas of aligned pairs: (P, 7) and (P, 7) -> (P,) float64."""
    a, b = _paired("bev_intersection_area", boxes_a, boxes_b)
    return _pair_intersection(a, b)


def paired_bev_iou(boxes_a: np.ndarray, boxes_b: np.ndarray) -> np.ndarray:
    """BEV IoU of aligned pairs: (P, 7) and (P, 7) -> (P,) float64."""
    a, b = _paired("bev_iou", boxes_a, boxes_b)
    return _pair_iou_bev(a, b)


def paired_iou_3d(boxes_a: np.ndarray, boxes_b: np.ndarray) -> np.ndarray:
    """3-D IoU of aligned pairs: (P, 7) and (P, 7) -> (P,) float64."""
    a, b = _paired("iou_3d", boxes_a, boxes_b)
    return _pair_iou_3d(a, b)


def _paired(name: str, boxes_a, boxes_b) -> tuple[np.ndarray, np.ndarray]:
    a = _as_boxes("boxes_a", boxes_a)
    b = _as_boxes("boxes_b", boxes_b)
    if a.shape != b.shape:
        raise ValueError(f"paired {name}: boxes_a {a.shape} and boxes_b {b.shape} differ in shape")
    return a, b

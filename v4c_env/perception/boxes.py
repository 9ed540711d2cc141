"""Rotated box geometry in numpy: bird's-eye-view (BEV) intersection, BEV IoU and 3-D IoU.

Boxes follow the Scene convention, (..., 7) float64 rows of x, y, z (box centre), length, width,
height, yaw, with length along the heading. The BEV footprint of a box is the rectangle of its
length and width rotated by yaw; the 3-D intersection is the BEV intersection times the overlap
of the vertical extents [z - h/2, z + h/2].

The kernel works on pairs of boxes, stacked field first as (7, 2, P) so that every numpy call
handles both boxes of all P pairs along a long last axis: it clips each edge of each box to the
other box's slabs and sums the clipped edges' cross products (Green's theorem), with no per-pair
branching, so thousands of pairs cost a few numpy calls; nearly aligned pairs fall back to a
vertex kernel (corners inside the other box plus edge crossings, ordered by angle, shoelace area)
and exactly aligned ones to the rectangle overlap. Matrix functions (N x M) first discard pairs
whose circumscribed circles are apart, which is most pairs in a driving scene, and run the kernel
on the rest only, in chunks, so that a sweep with thousands of boxes stays within memory.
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
# Up to this many N x M entries the candidate search is one dense distance matrix; above, a sort
# along x (fewer numpy calls per candidate, and memory linear in the candidates).
_DENSE_PAIRS = 2048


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


# Corner signs along the half-length (u) and half-width (v) axes, counter-clockwise from front-left,
# and the edge vectors corner[i] -> corner[i + 1] in the same axes.
_SX = np.array([1.0, -1.0, -1.0, 1.0])
_SY = np.array([1.0, 1.0, -1.0, -1.0])
_RU = np.array([-2.0, 0.0, 2.0, 0.0])
_RV = np.array([0.0, -2.0, 0.0, 2.0])
_NEXT = np.r_[1:24, 0]  # successor of each of the 24 candidate vertices, cyclically


def _pair_intersection_points(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(P,) BEV intersection areas of aligned pairs of (P, 7) boxes, unchecked, from the vertices of
    the intersection polygon (robust for any pair; `_stacked_intersection_kernel` uses it only for
    nearly but not quite aligned footprints, where edge clipping is ill-conditioned).

    Both boxes of a pair are processed as one (2, P) stack, and x and y are kept in separate
    arrays: the tracker calls this with ~100 pairs a sweep, where the number of numpy calls, not
    their size, sets the cost.
    """
    p = a.shape[0]
    if p == 0:
        return np.zeros(0)
    ab = np.stack([a, b])  # (2, P, 7)
    c = np.cos(ab[..., 6])
    s = np.sin(ab[..., 6])
    hl = 0.5 * ab[..., 3]
    hw = 0.5 * ab[..., 4]
    ux, uy, vx, vy = (c * hl)[..., None], (s * hl)[..., None], (-s * hw)[..., None], (c * hw)[..., None]
    # Centres relative to a's: city coordinates reach 1e4 m, where corner rounding would otherwise
    # dominate the tolerance of the inside test.
    cx = np.zeros((2, p, 1))
    cy = np.zeros((2, p, 1))
    cx[1, :, 0] = b[:, 0] - a[:, 0]
    cy[1, :, 0] = b[:, 1] - a[:, 1]
    X = cx + ux * _SX + vx * _SY  # (2, P, 4) corners
    Y = cy + uy * _SX + vy * _SY

    # Corners of each box in the other's frame (index [::-1] swaps a and b).
    relx = X - cx[::-1]
    rely = Y - cy[::-1]
    co = c[::-1, :, None]
    so = s[::-1, :, None]
    inside = (np.abs(relx * co + rely * so) <= hl[::-1, :, None] + _INSIDE_EPS) & (
        np.abs(rely * co - relx * so) <= hw[::-1, :, None] + _INSIDE_EPS
    )

    # Edge i of a runs p_i -> p_i + r_i, edge j of b runs q_j -> q_j + s_j; they cross at p + t r
    # with t, u in [0, 1]. Axes: (P, edge of a, edge of b).
    RX = ux * _RU + vx * _RV
    RY = uy * _RU + vy * _RV
    rx, ry = RX[0][:, :, None], RY[0][:, :, None]
    sx, sy = RX[1][:, None, :], RY[1][:, None, :]
    qpx = X[1][:, None, :] - X[0][:, :, None]
    qpy = Y[1][:, None, :] - Y[0][:, :, None]
    denom = rx * sy - ry * sx
    # Parallel edges share only points that are corners, which the inside test collects.
    parallel = np.abs(denom) <= _PARALLEL_EPS
    denom[parallel] = 1.0
    t = (qpx * sy - qpy * sx) / denom
    u = (qpx * ry - qpy * rx) / denom
    crossing = ~parallel & (np.abs(t - 0.5) <= 0.5) & (np.abs(u - 0.5) <= 0.5)  # t, u in [0, 1]
    px = X[0][:, :, None] + t * rx
    py = Y[0][:, :, None] + t * ry

    PX = np.concatenate([X[0], X[1], px.reshape(p, 16)], axis=1)  # (P, 24)
    PY = np.concatenate([Y[0], Y[1], py.reshape(p, 16)], axis=1)
    mask = np.concatenate([inside[0], inside[1], crossing.reshape(p, 16)], axis=1)
    count = mask.sum(axis=1)
    inv = 1.0 / np.maximum(count, 1)
    PX -= (np.where(mask, PX, 0.0).sum(axis=1) * inv)[:, None]
    PY -= (np.where(mask, PY, 0.0).sum(axis=1) * inv)[:, None]
    # The intersection is convex and contains the mean of its vertices: angle order is polygon order.
    angle = np.where(mask, np.arctan2(PY, PX), np.inf)
    order = np.argsort(angle, axis=1)
    rows = np.arange(p)[:, None]
    PX = PX[rows, order]
    PY = PY[rows, order]
    ordered = mask[rows, order]
    # Absent points repeat the first vertex: their shoelace terms vanish and the last real vertex
    # still closes onto the first.
    PX = np.where(ordered, PX, PX[:, :1])
    PY = np.where(ordered, PY, PY[:, :1])
    area = 0.5 * np.abs((PX * PY[:, _NEXT] - PY * PX[:, _NEXT]).sum(axis=1))
    # The intersection lies in both footprints; the bound makes a degenerate box's exactly 0 and
    # keeps the IoU of identical boxes at most 1 despite rounding.
    area = np.minimum(area, np.minimum(a[:, 3] * a[:, 4], b[:, 3] * b[:, 4]))
    return np.where(count >= 3, area, 0.0)


# Relative yaw (|sin cos| of it) up to which two footprints count as aligned (the overlap is a
# rectangle), and up to which edge clipping, dividing by the sine, is left to the vertex kernel.
_ALIGNED = 1e-9
_SKEW = 1e-6


def _point_matrix() -> np.ndarray:
    """(16, 6): the u and v coordinates of a box's 4 corners (counter-clockwise from front-left)
    and 4 edges (corner i -> i + 1) in a clipping frame, from its length axis times l (u, v), its
    width axis times w (u, v; stored negated in u, see the kernel) and its centre (u, v)."""
    along = np.array([0.5, -0.5, -0.5, 0.5, -1.0, 0.0, 1.0, 0.0])  # corners (+-l/2, +-w/2), edges
    across = np.array([0.5, 0.5, -0.5, -0.5, 0.0, -1.0, 0.0, 1.0])
    corner = np.array([1.0] * 4 + [0.0] * 4)  # edges are vectors: no centre
    zero = np.zeros(8)
    u = np.column_stack([along, -across, zero, zero, corner, zero])
    v = np.column_stack([zero, zero, along, across, zero, corner])
    return np.vstack([u, v])


_POINTS = _point_matrix()
_LOW_HIGH = np.array([-1.0, 1.0])[:, None, None, None]  # a slab's ends: centre -+ half size


def _stacked_intersection_kernel(g: np.ndarray) -> np.ndarray:
    """(P,) BEV intersection areas of pairs of boxes stacked field first, g = (7, 2, P) with
    g[:, 0] the first box of each pair (a) and g[:, 1] the second (b); unchecked.

    Green's theorem on the boundary of the intersection: it consists of the part of each edge of
    a inside b and of each edge of b inside a (each a single segment, the boxes being convex), so
    area = sum over those segments p + t r, t in [t0, t1], of (t1 - t0) cross(p, r) / 2, with p
    taken about a's centre and each segment clipped against the other box's slabs in that box's
    axes (slab clipping, no branching). Aligned footprints (relative yaw a multiple of pi/2, where
    edges coincide and the clipping divides by zero) take the exact rectangle overlap instead;
    nearly aligned ones the vertex kernel.

    The tracker calls this with ~100 pairs a sweep, where the number of numpy calls, not their
    size, sets the cost: every array keeps the pairs on its last axis (numpy's inner loops are then
    long), both boxes of a pair and both axes of a point go through each call together, and one
    small matrix product places all corners and edges.
    """
    p = g.shape[2]
    if p == 0:
        return np.zeros(0)
    c = np.cos(g[6])  # (2, P): a, b
    s = np.sin(g[6])
    ca, cb = c
    sa, sb = s
    cos_rel = ca * cb + sa * sb  # b's yaw relative to a's
    sin_rel = ca * sb - sa * cb
    dx = g[0, 1] - g[0, 0]  # the difference first: city coordinates reach 1e4 m
    dy = g[1, 1] - g[1, 0]
    # b's centre minus a's along box k's length (centre[0, k]) and width (centre[1, k]) axes.
    centre = np.empty((2, 2, p))
    np.add(dx * c, dy * s, out=centre[0])
    np.subtract(dy * c, dx * s, out=centre[1])
    # Each box in the other's axes: a's turned by -rel (into b's), b's by +rel (into a's), both
    # about a's centre, so that Green's sum has one origin.
    turn = np.empty((2, p))
    np.negative(sin_rel, out=turn[0])
    turn[1] = sin_rel
    basis = np.empty((6, 2, p))
    np.multiply(cos_rel, g[3], out=basis[0])
    np.multiply(turn, g[4], out=basis[1])  # the width axis's u is -turn w: _POINTS negates it
    np.multiply(turn, g[3], out=basis[2])
    np.multiply(cos_rel, g[4], out=basis[3])
    basis[4:, 0] = 0.0
    basis[4:, 1] = centre[:, 0]
    # Each entry is a sum of at most two exact products (the matrix holds 0, +-1/2, +-1): the
    # same value whatever the BLAS's order.
    points = (_POINTS @ basis.reshape(6, 2 * p)).reshape(2, 8, 2, p)  # (u / v, 8, box, P)
    start, step = points[:, :4], points[:, 4:]
    # The clipping box's slabs about a's centre: b's, centred at centre[:, 1] in b's axes, clip
    # a's edges; a's, centred at 0, clip b's. Both ends at once: (low / high, u / v, 1, box, P).
    half = 0.5 * g[3:5, ::-1]  # (l / w, box, P): the clipping box's half sizes
    middle = np.zeros((2, 2, p))
    middle[:, 0] = centre[:, 1]
    bounds = (middle + _LOW_HIGH * half)[:, :, None]
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):  # aligned pairs, replaced below
        t = (bounds - start) / step  # (low / high, u / v, 4 edges, box, P)
    enter = np.minimum(t[0], t[1])
    leave = np.maximum(t[0], t[1])
    t0 = np.maximum(enter[0], enter[1])
    t1 = np.minimum(leave[0], leave[1])
    np.maximum(t0, 0.0, out=t0)
    np.minimum(t1, 1.0, out=t1)
    # The clipped part of each edge weighs its parameter length (when positive) times cross(p, r).
    weighted = np.fmax(t1 - t0, 0.0) * (start[0] * step[1] - start[1] * step[0])  # (4, box, P)
    # Explicit sums: an axis reduction may sum in another order for P = 1, and both tracker
    # backends must see identical values whatever the other pairs of the call.
    w = (weighted[0] + weighted[1]) + (weighted[2] + weighted[3])
    area = 0.5 * (w[0] + w[1])
    # The intersection lies in both footprints; the bound makes a degenerate box's exactly 0 (fmax
    # drops its NaN) and keeps the IoU of identical boxes at most 1 despite rounding.
    footprint = g[3] * g[4]
    area = np.fmin(np.fmax(area, 0.0), np.minimum(footprint[0], footprint[1]))
    skew = np.abs(cos_rel * sin_rel)
    near = skew <= _SKEW
    if near.any():
        aligned = skew <= _ALIGNED
        if aligned.any():
            area[aligned] = _aligned_overlap(
                g[3:5, :, aligned], centre[0, 0, aligned], centre[1, 0, aligned], cos_rel[aligned], sin_rel[aligned]
            )
        near &= ~aligned
        if near.any():
            area[near] = _pair_intersection_points(g[:, 0, near].T, g[:, 1, near].T)
    return area


def _aligned_overlap(size, cu, cv, cos_rel, sin_rel) -> np.ndarray:
    """(k,) exact overlap of footprints whose axes are parallel: size (l / w, box, k), (cu, cv)
    b's centre in a's axes, (cos_rel, sin_rel) b's relative yaw (a multiple of pi/2 to rounding)."""
    straight = np.abs(cos_rel) >= np.abs(sin_rel)
    eu = 0.5 * np.where(straight, size[0, 1], size[1, 1])  # b's half extents along a's axes
    ev = 0.5 * np.where(straight, size[1, 1], size[0, 1])
    hl, hw = 0.5 * size[0, 0], 0.5 * size[1, 0]
    ou = np.minimum(hl, cu + eu) - np.maximum(-hl, cu - eu)
    ov = np.minimum(hw, cv + ev) - np.maximum(-hw, cv - ev)
    return np.maximum(ou, 0.0) * np.maximum(ov, 0.0)


def _stacked_intersection(g: np.ndarray) -> np.ndarray:
    if g.shape[2] <= _PAIR_CHUNK:
        return _stacked_intersection_kernel(g)
    return np.concatenate(
        [_stacked_intersection_kernel(g[:, :, i : i + _PAIR_CHUNK]) for i in range(0, g.shape[2], _PAIR_CHUNK)]
    )


def _stack_pairs(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(7, 2, P) field-first stack of aligned pairs of (P, 7) boxes, C-contiguous (the kernel reads
    each field as a contiguous row)."""
    g = np.empty((7, 2, a.shape[0]))
    g[:, 0] = a.T
    g[:, 1] = b.T
    return g


def _stacked_iou_3d(g: np.ndarray) -> np.ndarray:
    """(P,) 3-D IoU of pairs of checked boxes stacked field first, g = (7, 2, P)."""
    half_h = 0.5 * g[5]
    top = g[2] + half_h
    bottom = g[2] - half_h
    height = np.minimum(top[0], top[1]) - np.maximum(bottom[0], bottom[1])
    inter = _stacked_intersection(g) * np.maximum(height, 0.0)
    volume = g[3] * g[4] * g[5]
    union = volume[0] + volume[1] - inter
    # A zero union means two empty boxes: IoU 0, not NaN.
    return inter / np.where(union > 0.0, union, np.inf)


def _pair_intersection(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(P,) BEV intersection areas of aligned pairs of checked (P, 7) boxes."""
    return _stacked_intersection(_stack_pairs(a, b))


def _pair_iou_3d(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(P,) 3-D IoU of aligned pairs of checked (P, 7) boxes."""
    return _stacked_iou_3d(_stack_pairs(a, b))


def _pair_iou_bev(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    inter = _pair_intersection(a, b)
    union = a[:, 3] * a[:, 4] + b[:, 3] * b[:, 4] - inter
    # 0 where the union is empty (two degenerate boxes).
    return np.where(union > 0.0, inter / np.where(union > 0.0, union, 1.0), 0.0)


def _overlapping_pairs(
    a: np.ndarray,
    b: np.ndarray,
    groups_a: np.ndarray | None = None,
    groups_b: np.ndarray | None = None,
    ordered: bool = True,
    num_groups: int | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Unchecked `overlapping_pairs`; `ordered=False` skips the row-major sort (the tracker sorts
    the pairs by IoU anyway); `num_groups` says the labels are integers in [0, num_groups), which
    lets the sweep along x use each group's own largest box (the tracker's classes)."""
    n, m = a.shape[0], b.shape[0]
    if n == 0 or m == 0:
        empty = np.zeros(0, dtype=np.int64)
        return empty, empty
    # Half-diagonal = circumradius of the footprint; the small margin keeps touching pairs, whose
    # IoU is 0 anyway, from being dropped by rounding.
    radius_a = 0.5 * np.hypot(a[:, 3], a[:, 4]) + _INSIDE_EPS
    radius_b = 0.5 * np.hypot(b[:, 3], b[:, 4]) + _INSIDE_EPS
    if n * m <= _DENSE_PAIRS:
        return _dense_pairs(a, b, radius_a, radius_b, groups_a, groups_b)
    return _sorted_pairs(a, b, radius_a, radius_b, groups_a, groups_b, ordered, num_groups)


def _dense_pairs(a, b, radius_a, radius_b, groups_a, groups_b):
    dx = a[:, 0, None] - b[None, :, 0]
    dy = a[:, 1, None] - b[None, :, 1]
    reach = radius_a[:, None] + radius_b[None, :]
    near = dx * dx + dy * dy <= reach * reach
    if groups_a is not None:
        near &= groups_a[:, None] == groups_b[None, :]
    ia, ib = np.nonzero(near)
    return ia.astype(np.int64), ib.astype(np.int64)


def _sorted_pairs(a, b, radius_a, radius_b, groups_a, groups_b, ordered=True, num_groups=None):
    """Sweep along x: candidates of a box of `a` are the boxes of `b` (of its group) within its reach in x.

    Groups are laid side by side on the x axis (group g shifted by g spans), so one sort and two
    binary searches serve all of them; memory stays linear in the number of candidates, which a
    sweep with thousands of boxes needs. The tracker calls this every sweep with ~100 boxes a
    side, where the number of numpy calls sets the cost: coordinates are read as 1-D columns.
    """
    n, m = a.shape[0], b.shape[0]
    xa, ya, xb, yb = a[:, 0], a[:, 1], b[:, 0], b[:, 1]
    if num_groups is None:
        reach = radius_a + radius_b.max()
    else:
        # A bus's reach need not widen a pedestrian's window: the largest radius of each group.
        largest = np.zeros(num_groups)
        np.maximum.at(largest, groups_b, radius_b)
        reach = radius_a + largest[groups_a]
    if groups_a is not None:
        # Group g's keys lie within g span +- max |x|: more than any reach from the next group's.
        span = 2.0 * (np.abs(np.concatenate((xa, xb))).max() + reach.max()) + 1.0
        key_a = groups_a * span + xa
        key_b = groups_b * span + xb
    else:
        key_a, key_b = xa, xb
    order_b = key_b.argsort(kind="stable")
    sorted_b = key_b[order_b]
    # The margin absorbs the rounding of the shifted keys (~1e-16 of them); the exact test below
    # decides.
    window = reach + 1e-9 * (1.0 + np.abs(key_a))
    lo = sorted_b.searchsorted(key_a - window, side="left")
    count = sorted_b.searchsorted(key_a + window, side="right") - lo
    # Candidate j of box i sits at sorted position lo[i] + j, i.e. at its flat index plus
    # lo[i] - (number of candidates before box i).
    ia = np.arange(n).repeat(count)
    ib = order_b[np.arange(ia.size) + (lo - (count.cumsum() - count)).repeat(count)]
    dx = xa[ia] - xb[ib]
    dy = ya[ia] - yb[ib]
    rr = radius_a[ia] + radius_b[ib]
    # Groups need no check here: their key ranges lie more than any reach apart.
    keep = dx * dx + dy * dy <= rr * rr
    ia, ib = ia[keep], ib[keep]
    if not ordered:
        return ia, ib
    order = np.argsort(ia * m + ib, kind="stable")
    return ia[order], ib[order]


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

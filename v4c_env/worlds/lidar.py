"""The synthetic world's LiDAR: how many points each object returns at one sweep.

Points grow with the box's apparent width and visible height and fall with range. Five rays sweep
each object; along a ray, a nearer object casts a shadow whose top is the line from the sensor over
that object's roof, so a car behind a car still shows its upper part and a pedestrian its head,
while a truck hides what is behind it. Buildings hide everything.

The occlusion test is a plain loop compiled by numba: each ray looks only at the objects in its
bearing bin, nearest first, and stops at the first one not nearer than its target;
tests/worlds/test_lidar.py holds it to a numpy version of the same equations (every target x ray x
occluder).
"""

from __future__ import annotations

import math

import numba
import numpy as np

LIDAR_HEIGHT_M = 1.9  # roof-mounted sensors of the AV2 vehicle
LIDAR_RANGE_EXPONENT = 1.7  # fitted to the points-per-box against range of real AV2 logs
# Where the five rays cross an object, as fractions of its half angle seen from the sensor.
RAY_FRACTIONS = np.linspace(-0.8, 0.8, 5)
# An occluder must be this much nearer than its target (m) to cast a shadow on it.
NEARER_MARGIN_M = 0.5


def lidar_visibility(
    ego_xy: np.ndarray,
    xy: np.ndarray,
    yaw: np.ndarray,
    size: np.ndarray,
    buildings: np.ndarray,
    points_constant: float,
    max_range_m: float,
    sensor_height_m: float = LIDAR_HEIGHT_M,
) -> np.ndarray:
    """Expected LiDAR points inside each box of one sweep (before sampling noise).

    Args:
        ego_xy: (2,) sensor position; xy: (N, 2) box centres; yaw: (N,); size: (N, 3) length,
            width, height; buildings: (B, 4) xmin, ymin, xmax, ymax.
        points_constant: points of a 1 m x 1 m face at 1 m.
        max_range_m: no points beyond this range.

    Returns:
        (N,) float64.
    """
    xy = np.asarray(xy, dtype=np.float64)
    every = np.ones((1, xy.shape[0]), dtype=bool)
    ego = np.reshape(ego_xy, (1, 2))
    yaw = np.reshape(yaw, (1, -1))
    return lidar_points(ego, xy[None], yaw, size, every, buildings, points_constant, max_range_m, sensor_height_m)[0]


def lidar_points(
    ego_xy: np.ndarray,
    xy: np.ndarray,
    yaw: np.ndarray,
    size: np.ndarray,
    active: np.ndarray,
    buildings: np.ndarray,
    points_constant: float,
    max_range_m: float,
    sensor_height_m: float = LIDAR_HEIGHT_M,
) -> np.ndarray:
    """`lidar_visibility` of every sweep of a log at once, among the objects `active` at each sweep.

    Args:
        ego_xy: (T, 2); xy: (T, N, 2); yaw: (T, N); size: (N, 3); active: (T, N) bool, the objects
            that exist for the sensor at each sweep (the others neither return points nor occlude).

    Returns:
        (T, N) float64, 0 where not active.
    """
    sweep, obj = np.nonzero(active)  # sweep-major: each sweep's objects are one run
    rel = np.asarray(xy, dtype=np.float64)[sweep, obj] - ego_xy[sweep]
    r = np.maximum(np.linalg.norm(rel, axis=1), 0.5)
    bearing = np.arctan2(rel[:, 1], rel[:, 0])
    view = bearing - yaw[sweep, obj]
    size = size[obj]
    apparent = np.abs(size[:, 0] * np.sin(view)) + np.abs(size[:, 1] * np.cos(view))
    half_angle = np.arctan2(apparent / 2, r)
    height = np.ascontiguousarray(size[:, 2], dtype=np.float64)
    runs = np.searchsorted(sweep, np.arange(ego_xy.shape[0] + 1))
    seen = _ray_visibility(
        runs,
        bearing,
        half_angle,
        r,
        height,
        np.asarray(ego_xy, dtype=np.float64),
        np.asarray(buildings, dtype=np.float64).reshape(-1, 4),
        sensor_height_m,
    )
    visible = seen.mean(axis=1)
    # Fewer beams reach far objects, but the returns spread less than the inverse square of range.
    points = points_constant * apparent * np.minimum(height, 2.5) / r**LIDAR_RANGE_EXPONENT * visible
    out = np.zeros(active.shape)
    out[sweep, obj] = np.where(r < max_range_m, points, 0.0)
    return out


# Rays look for occluders only among the objects whose bearing interval (bearing +- half angle, widened
# by BIN_MARGIN_RAD) overlaps the ray's bearing bin. The margin is far above the float32 test's
# resolution (~4e-4 rad near a half angle), so no object that passes the test is left out.
NUM_BEARING_BINS = 720
BIN_MARGIN_RAD = 0.01


@numba.njit(cache=True)
def _bearing_bins(bearing, half_angle, r):
    """Objects by bearing bin, nearest first in each bin: (NUM_BEARING_BINS + 1,) int64 offsets into
    (total,) int64 objects."""
    width = 2 * np.pi / NUM_BEARING_BINS
    n = bearing.size
    first = np.empty(n, dtype=np.int64)
    last = np.empty(n, dtype=np.int64)
    count = np.zeros(NUM_BEARING_BINS + 1, dtype=np.int64)
    for j in range(n):
        first[j] = math.floor((bearing[j] - half_angle[j] - BIN_MARGIN_RAD + np.pi) / width)
        last[j] = math.floor((bearing[j] + half_angle[j] + BIN_MARGIN_RAD + np.pi) / width)
        for b in range(first[j], last[j] + 1):
            count[b % NUM_BEARING_BINS + 1] += 1
    for b in range(NUM_BEARING_BINS):
        count[b + 1] += count[b]
    offsets = count
    members = np.empty(offsets[-1], dtype=np.int64)
    fill = offsets[:-1].copy()
    for j in range(n):
        for b in range(first[j], last[j] + 1):
            members[fill[b % NUM_BEARING_BINS]] = j
            fill[b % NUM_BEARING_BINS] += 1
    # Nearest first: an insertion sort of each bin by range (bins hold a few objects).
    for b in range(NUM_BEARING_BINS):
        for m in range(offsets[b] + 1, offsets[b + 1]):
            j = members[m]
            while m > offsets[b] and r[members[m - 1]] > r[j]:
                members[m] = members[m - 1]
                m -= 1
            members[m] = j
    return offsets, members


@numba.njit(cache=True)
def _ray_visibility(runs, bearing, half_angle, r, height, ego_xy, buildings, sensor_height):
    """(M, 5) visible fraction of each object's height along each of its rays; the objects of
    sweep t are rows runs[t] : runs[t + 1] of bearing, half_angle, r, height (M,), seen from
    ego_xy[t] (T, 2). Ray k of an object has bearing `bearing + RAY_FRACTIONS[k] * half_angle`.

    Ray k of target i meets object j when its direction is within j's half angle of j's bearing
    (cos of the difference > cos of the half angle, as half angles < pi/2); a nearer j's shadow at
    i's range is the line from the sensor over j's roof. A ray that crosses a building sees nothing.

    The ray test and the shadow heights are float32 (a visibility fraction needs no more), and the
    float32 dot product rounds as one fused multiply-add, as numpy's float32 matmul does on this
    project's machines: the scenes stay bit-identical to those of the earlier numpy version.
    """
    fractions = RAY_FRACTIONS
    num_rays = fractions.size
    seen = np.empty((r.size, num_rays))
    width = 2 * np.pi / NUM_BEARING_BINS
    # Per object: its direction and the cos of its half angle, float32 as the ray test wants them.
    obj_x32 = np.empty(r.size, np.float32)
    obj_y32 = np.empty(r.size, np.float32)
    cos_half32 = np.empty(r.size, np.float32)
    for j in range(r.size):
        obj_x32[j], obj_y32[j] = math.cos(bearing[j]), math.sin(bearing[j])
        cos_half32[j] = math.cos(half_angle[j])
    for t in range(runs.size - 1):
        a, z = runs[t], runs[t + 1]
        offsets, members = _bearing_bins(bearing[a:z], half_angle[a:z], r[a:z])
        for i in range(a, z):
            for k in range(num_rays):
                ray_bearing = bearing[i] + fractions[k] * half_angle[i]
                dir_x, dir_y = math.cos(ray_bearing), math.sin(ray_bearing)
                ray_x, ray_y = np.float64(np.float32(dir_x)), np.float64(np.float32(dir_y))
                b = math.floor((ray_bearing + np.pi) / width) % NUM_BEARING_BINS
                top = np.float32(0.0)
                # Nearest occluders first: the loop ends at the first one not nearer than the target,
                # or once the shadow covers the target's whole height (the order does not change a max).
                for m in range(offsets[b], offsets[b + 1]):
                    j = a + members[m]
                    if not r[j] < r[i] - NEARER_MARGIN_M:
                        break
                    first = np.float32(ray_x * np.float64(obj_x32[j]))
                    dot = np.float32(ray_y * np.float64(obj_y32[j]) + np.float64(first))
                    if dot > cos_half32[j]:
                        shadow = sensor_height + (height[j] - sensor_height) * (r[i] / r[j])
                        top = max(top, np.float32(max(shadow, 0.0)))
                        if np.float64(top) >= height[i]:
                            break
                fraction = min(max((height[i] - np.float64(top)) / height[i], 0.0), 1.0)
                if fraction > 0.0 and buildings.shape[0]:
                    length = r[i] - 1.0
                    dx = (ego_xy[t, 0] + dir_x * length) - ego_xy[t, 0]
                    dy = (ego_xy[t, 1] + dir_y * length) - ego_xy[t, 1]
                    if _segment_hits_boxes(ego_xy[t, 0], ego_xy[t, 1], dx, dy, buildings):
                        fraction = 0.0
                seen[i, k] = fraction
    return seen


@numba.njit(cache=True)
def _segment_hits_boxes(x0, y0, dx, dy, boxes):
    """Does the segment (x0, y0) -> (x0 + dx, y0 + dy) cross any axis-aligned box (slab test)?"""
    # A zero direction component becomes 1e-12: its slab is then all or nothing, as it should be.
    inv_x = 1.0 / (1e-12 if abs(dx) < 1e-12 else dx)
    inv_y = 1.0 / (1e-12 if abs(dy) < 1e-12 else dy)
    for b in range(boxes.shape[0]):
        tx1 = (boxes[b, 0] - x0) * inv_x
        tx2 = (boxes[b, 2] - x0) * inv_x
        ty1 = (boxes[b, 1] - y0) * inv_y
        ty2 = (boxes[b, 3] - y0) * inv_y
        t_near = max(min(tx1, tx2), min(ty1, ty2))
        t_far = min(max(tx1, tx2), max(ty1, ty2))
        if t_near <= t_far and t_far >= 0.0 and t_near <= 1.0:
            return True
    return False

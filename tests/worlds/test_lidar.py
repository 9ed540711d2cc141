"""The compiled LiDAR visibility equals its numpy version (the oracle below: the same equations as
whole-array numpy calls, float32 where the kernel is float32), and behaves like a LiDAR."""

import numpy as np
import pytest

from v4c_env.worlds.lidar import LIDAR_HEIGHT_M, LIDAR_RANGE_EXPONENT, RAY_FRACTIONS, lidar_points, lidar_visibility


def _numpy_visibility(ego_xy, xy, yaw, size, buildings, points_constant, max_range_m, sensor_height_m=LIDAR_HEIGHT_M):
    rel = xy - ego_xy
    r = np.maximum(np.linalg.norm(rel, axis=1), 0.5)
    bearing = np.arctan2(rel[:, 1], rel[:, 0])
    view = bearing - yaw
    apparent = np.abs(size[:, 0] * np.sin(view)) + np.abs(size[:, 1] * np.cos(view))
    half_angle = np.arctan2(apparent / 2, r)
    height = size[:, 2]
    ray_bearing = bearing[:, None] + RAY_FRACTIONS[None, :] * half_angle[:, None]
    ray_dir = np.stack([np.cos(ray_bearing), np.sin(ray_bearing)], axis=-1)
    obj_dir = np.stack([np.cos(bearing), np.sin(bearing)], axis=-1)
    covers = (ray_dir.astype(np.float32) @ obj_dir.T.astype(np.float32)) > np.cos(half_angle).astype(np.float32)
    nearer = r[None, :] < r[:, None] - 0.5
    shadow = sensor_height_m + (height[None, :] - sensor_height_m) * (r[:, None] / r[None, :])
    shadow = np.where(nearer, np.maximum(shadow, 0.0), 0.0).astype(np.float32)
    top = (covers * shadow[:, None, :]).max(axis=2).astype(np.float64)
    seen = np.clip((height[:, None] - top) / height[:, None], 0.0, 1.0)
    if len(buildings):
        end = ego_xy + ray_dir * (r[:, None, None] - 1.0)
        d = end.reshape(-1, 2) - ego_xy
        with np.errstate(divide="ignore", invalid="ignore"):
            inv = 1.0 / np.where(np.abs(d) < 1e-12, 1e-12, d)
            t1 = (buildings[None, :, 0:2] - ego_xy) * inv[:, None, :]
            t2 = (buildings[None, :, 2:4] - ego_xy) * inv[:, None, :]
        t_near = np.minimum(t1, t2).max(axis=2)
        t_far = np.maximum(t1, t2).min(axis=2)
        hidden = ((t_near <= t_far) & (t_far >= 0) & (t_near <= 1)).any(axis=1).reshape(seen.shape)
        seen = np.where(hidden, 0.0, seen)
    visible = seen.mean(axis=1)
    points = points_constant * apparent * np.minimum(height, 2.5) / r**LIDAR_RANGE_EXPONENT * visible
    return np.where(r < max_range_m, points, 0.0)


def _random_sweep(seed, n, num_buildings):
    rng = np.random.default_rng(seed)
    ego = rng.uniform(-50, 50, 2)
    xy = ego + rng.uniform(-120, 120, (n, 2))
    yaw = rng.uniform(-np.pi, np.pi, n)
    size = np.column_stack([rng.uniform(0.3, 12, n), rng.uniform(0.3, 3, n), rng.uniform(0.5, 4, n)])
    lo = rng.uniform(-150, 150, (num_buildings, 2))
    buildings = np.column_stack([lo, lo + rng.uniform(5, 40, (num_buildings, 2))])
    return ego, xy, yaw, size, buildings


@pytest.mark.parametrize("seed, n, num_buildings", [(0, 1, 0), (1, 40, 0), (2, 300, 12), (3, 150, 30)])
def test_kernel_is_bit_identical_to_numpy(seed, n, num_buildings):
    args = _random_sweep(seed, n, num_buildings)
    ours = lidar_visibility(*args, 7500.0, 200.0)
    assert np.array_equal(ours, _numpy_visibility(*args, 7500.0, 200.0))


def test_kernel_on_a_real_sweep_is_bit_identical():
    from v4c_env.worlds.city import build_city

    rng = np.random.default_rng(5)
    city = build_city(rng, (3, 3), (70.0, 110.0), 0.5, 0.75, 0.15)
    ego, xy, yaw, size, _ = _random_sweep(7, 250, 0)
    args = (ego * 0 + city.buildings[:, :2].mean(axis=0), xy, yaw, size, city.buildings)
    assert np.array_equal(lidar_visibility(*args, 7500.0, 200.0), _numpy_visibility(*args, 7500.0, 200.0))


def test_every_sweep_at_once_equals_numpy_sweep_by_sweep():
    """lidar_points over a log: each sweep sees only its active objects (the others neither return
    points nor occlude); sweeps with no active object are all zeros."""
    rng = np.random.default_rng(11)
    T, n = 6, 120
    ego, xy0, yaw0, size, buildings = _random_sweep(12, n, 8)
    ego_xy = ego + np.cumsum(rng.normal(0, 3, (T, 2)), axis=0)
    xy = xy0 + np.cumsum(rng.normal(0, 0.5, (T, n, 2)), axis=0)
    yaw = yaw0 + rng.normal(0, 0.1, (T, n))
    active = rng.random((T, n)) < 0.7
    active[2] = False
    ours = lidar_points(ego_xy, xy, yaw, size, active, buildings, 7500.0, 200.0)
    for t in range(T):
        on = active[t]
        expected = np.zeros(n)
        if on.any():
            expected[on] = _numpy_visibility(ego_xy[t], xy[t, on], yaw[t, on], size[on], buildings, 7500.0, 200.0)
        assert np.array_equal(ours[t], expected), t
    assert (ours[~active] == 0).all() and (ours > 0).sum() > 100


def test_occluder_hides_the_lower_part_and_a_building_all():
    ego = np.zeros(2)
    car = [4.6, 1.9, 1.6]
    xy = np.array([[10.0, 0.0], [20.0, 0.0], [40.0, 30.0]])
    size = np.array([[4.6, 1.9, 3.5], car, car])  # a truck in front of a car, a car far aside
    yaw = np.zeros(3)
    alone = lidar_visibility(ego, xy[1:2], yaw[:1], size[1:2], np.zeros((0, 4)), 7500.0, 200.0)
    behind_truck = lidar_visibility(ego, xy, yaw, size, np.zeros((0, 4)), 7500.0, 200.0)
    assert behind_truck[1] == 0.0 < alone[0] and behind_truck[0] > 0
    building = np.array([[30.0, 20.0, 35.0, 25.0]])  # between the ego and the far car
    assert lidar_visibility(ego, xy[2:], yaw[2:], size[2:], building, 7500.0, 200.0)[0] == 0.0
    assert lidar_visibility(ego, xy[2:], yaw[2:], size[2:], building, 7500.0, 40.0)[0] == 0.0

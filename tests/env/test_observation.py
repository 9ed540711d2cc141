"""The compiled observation parts against their plain numpy definitions, bit for bit."""

from __future__ import annotations

import numpy as np
import pytest

from v4c_env.env.config import EnvConfig
from v4c_env.env.observation import POSITION_BOUND_M, features, map_near
from v4c_env.geometry import SWEEP_HZ, city_to_ego, norm2, wrap_angle


def _numpy_features(boxes, valid, ego_xy, ego_yaw):
    out = np.empty(boxes.shape[:2] + (8,))
    xy = out[..., :2]
    xy[...] = city_to_ego(boxes[..., :2], ego_xy, ego_yaw)
    out[..., 2] = wrap_angle(boxes[..., 6] - ego_yaw)
    out[:, 0, 3:5] = 0.0
    velocity = out[:, 1:, 3:5]
    velocity[...] = (xy[:, 1:] - xy[:, :-1]) * float(SWEEP_HZ)
    velocity[~(valid[:, 1:] & valid[:, :-1])] = 0.0
    out[..., 5:8] = boxes[..., 3:6]
    out[~valid] = 0.0
    np.clip(out, -POSITION_BOUND_M, POSITION_BOUND_M, out=out)
    return out.astype(np.float32)


def _numpy_nearest(points, centre, radius, ego_xy, radius_m, count):
    maybe = np.flatnonzero(norm2(centre - ego_xy) - radius < radius_m)
    off = points[maybe] - ego_xy
    dist = np.einsum("mpc,mpc->mp", off, off).min(axis=1)
    keep = dist < radius_m**2
    return maybe[keep][np.argsort(dist[keep], kind="stable")][:count]


@pytest.mark.parametrize("seed", range(6))
def test_features_are_the_numpy_features(seed):
    rng = np.random.default_rng(seed)
    n, h = int(rng.integers(0, 30)), int(rng.integers(1, 25))
    boxes = rng.normal(0, 1, (n, h, 7))
    boxes[..., :2] = rng.normal(0, 60, (n, 1, 2)) + rng.normal(0, 1, (n, h, 2))
    boxes[..., 6] = rng.uniform(-12, 12, (n, h))
    if n:
        boxes[0, :, 0] = 3e4  # beyond the position bound: clipped
    valid = rng.random((n, h)) < 0.7
    ego_xy, ego_yaw = rng.normal(0, 50, 2), float(rng.uniform(-4, 4))
    got = features(boxes, valid, ego_xy, ego_yaw)
    assert got.dtype == np.float32 and got.shape == (n, h, 8)
    np.testing.assert_array_equal(got, _numpy_features(boxes, valid, ego_xy, ego_yaw))


@pytest.mark.parametrize("seed", range(6))
def test_map_near_is_the_numpy_search(seed):
    rng = np.random.default_rng(seed)
    m, p = int(rng.integers(1, 400)), 20
    start = rng.uniform(-150, 150, (m, 1, 2))
    points = start + np.cumsum(rng.normal(0, 2, (m, p, 2)), axis=1)
    points[: m // 4] = np.round(points[: m // 4])  # equal distances: ties keep the index order
    centre = points.mean(axis=1)
    radius = np.linalg.norm(points - centre[:, None], axis=-1).max(axis=1)

    class Arrays:  # the MapArrays fields map_near reads
        pass

    arrays = Arrays()
    arrays.points, arrays.centre, arrays.radius = points, centre, radius
    arrays.mask = np.ones((m, p), bool)
    arrays.types = rng.integers(0, 3, m)
    config = EnvConfig(max_map_polylines=int(rng.integers(1, 300)), map_points=p)
    ego_xy, ego_yaw = np.round(rng.uniform(-30, 30, 2)), float(rng.uniform(-3, 3))
    got = map_near(config, arrays, ego_xy, ego_yaw)
    near = _numpy_nearest(points, centre, radius, ego_xy, config.map_radius_m, config.max_map_polylines)
    k = len(near)
    np.testing.assert_array_equal(got["map_type"][:k], arrays.types[near])
    np.testing.assert_array_equal(got["map"][:k], city_to_ego(points[near], ego_xy, ego_yaw).astype(np.float32))
    assert not got["map_mask"][k:].any() and not got["map"][k:].any()

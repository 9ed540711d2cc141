import math

import numpy as np
import pytest

from v4c_env import geometry as G


def test_wrap_angle_range_and_identity_in_range():
    rng = np.random.default_rng(0)
    x = rng.uniform(-math.pi, math.pi, 1000)
    assert np.array_equal(G.wrap_angle(x), x)  # bit-identical, not merely close
    far = rng.uniform(-50, 50, 1000)
    w = G.wrap_angle(far)
    assert ((w >= -math.pi) & (w < math.pi)).all()
    np.testing.assert_allclose(np.cos(w), np.cos(far), atol=1e-12)
    np.testing.assert_allclose(np.sin(w), np.sin(far), atol=1e-12)
    assert G.wrap_angle(math.pi) == -math.pi
    assert G.wrap_angle(-math.pi) == -math.pi
    # (a + pi) % 2pi - pi gives +pi here (the sum rounds to 2pi); the wrap must stay below pi.
    assert G.wrap_angle(np.nextafter(-math.pi, -4.0)) < math.pi
    assert G.wrap_angle(np.zeros((2, 0))).shape == (2, 0)


def _numpy_wrap(angle):
    """The rule as numpy calls: the oracle of the compiled wrap."""
    angle = np.asarray(angle, dtype=np.float64)
    wrapped = (angle + np.pi) % G.TWO_PI - np.pi
    wrapped = np.where(wrapped >= np.pi, wrapped - G.TWO_PI, wrapped)
    return np.where((angle >= -np.pi) & (angle < np.pi), angle, wrapped)


def test_compiled_wrap_is_the_numpy_rule_bit_for_bit():
    rng = np.random.default_rng(3)
    edges = [math.pi, -math.pi, np.nextafter(math.pi, 0), np.nextafter(-math.pi, -4), 3 * math.pi, -3 * math.pi]
    edges += [G.TWO_PI, -G.TWO_PI, 0.0, -0.0, 1e300, -1e300, np.inf, -np.inf, np.nan, 5e-324]
    values = np.concatenate([rng.uniform(-50, 50, 20000), rng.normal(0, 1e6, 2000), edges])
    with np.errstate(invalid="ignore"):
        expected = _numpy_wrap(values)
    got = G.wrap_angle(values)
    np.testing.assert_array_equal(got, expected)
    assert np.array_equal(np.signbit(got), np.signbit(expected))
    assert G.wrap_scalar(values[5]) == expected[5]
    # Shapes, layouts and scalars are kept; the result is a new array.
    grid = values[:600].reshape(20, 30)
    np.testing.assert_array_equal(G.wrap_angle(grid.T), expected[:600].reshape(20, 30).T)
    np.testing.assert_array_equal(G.wrap_angle(grid[:, ::3]), expected[:600].reshape(20, 30)[:, ::3])
    assert G.wrap_angle(7.0).shape == () and G.wrap_angle(7.0) == _numpy_wrap(7.0)
    assert G.wrap_angle(grid) is not grid


def test_compiled_frame_transforms_are_numpys_matmul():
    """Within a rounding of the terms anywhere; bit for bit where numpy's matmul uses FMA (BLAS on a
    current CPU), which is probed per case: numpy 2.4.6 fuses a matrix of points but not one point."""
    rng = np.random.default_rng(5)

    def fused(a, m, out):  # numpy's product differs from x*a + y*b rounded twice: it used FMA
        return bool((out != a[..., :1] * m[0] + a[..., 1:] * m[1]).any())

    for shape in [(2,), (0, 2), (5, 2), (80, 21, 2), (55, 6, 2), (7, 5, 6, 2)]:
        for dtype in (np.float64, np.float32):
            ego, yaw = rng.normal(0, 300, 2), float(rng.uniform(-4, 4))
            xy = (ego + rng.normal(0, 60, shape)).astype(dtype)
            local = G.city_to_ego(xy, ego, yaw)
            back = G.ego_to_city(local, ego, yaw)
            ref_local = (xy - ego) @ G.rotation_2d(yaw)
            ref_back = local @ G.rotation_2d(yaw).T + ego
            assert local.shape == shape and local.dtype == ref_local.dtype == np.float64
            # Fused or not, each output is within a rounding or two of the terms' magnitudes.
            eps, rot = np.finfo(np.float64).eps, np.abs(G.rotation_2d(yaw))
            assert np.all(np.abs(local - ref_local) <= 2 * eps * (np.abs(xy - ego) @ rot))
            assert np.all(np.abs(back - ref_back) <= 2 * eps * (np.abs(local) @ rot.T + np.abs(ego)))
            if fused(xy - ego, G.rotation_2d(yaw), ref_local):
                np.testing.assert_array_equal(local, ref_local)
            if fused(local, G.rotation_2d(yaw).T, local @ G.rotation_2d(yaw).T):
                np.testing.assert_array_equal(back, ref_back)
    # numpy's own expression where the compiled one does not apply: a float32 pose, a batch of poses
    xy32, ego32 = rng.normal(0, 9, (4, 2)).astype(np.float32), np.float32([1.0, 2.0])
    assert G.city_to_ego(xy32, ego32, np.float32(0.3)).dtype == np.float32
    yaws = np.array([0.1, 0.2, 0.3, 0.4])
    for pts, ego in ((xy32, ego32), (xy32.astype(np.float64), np.array([1.0, 2.0]))):
        expected = (pts[:, None, :] - ego) @ G.rotation_2d(yaws[:, None])
        np.testing.assert_array_equal(G.city_to_ego(pts[:, None, :], ego, yaws[:, None]), expected)
        np.testing.assert_array_equal(G.city_to_ego(pts, ego, yaws[:1]), (pts - ego) @ G.rotation_2d(yaws[:1]))


def test_rotations_and_frame_transforms_invert():
    yaw = np.array([0.3, -2.0])
    r2 = G.rotation_2d(yaw)
    r3 = G.rotation_z(yaw)
    np.testing.assert_allclose(r3[..., :2, :2], r2)
    for one in (0.3, np.float32(0.3), np.float64(-2.0)):  # a scalar's matrix is the stacked one's
        single = G.rotation_2d(one)
        assert single.dtype == G.rotation_2d(np.array([one])).dtype
        np.testing.assert_array_equal(single, G.rotation_2d(np.array([one]))[0])
    np.testing.assert_allclose(G.yaw_of(r3), yaw)
    np.testing.assert_allclose(r2 @ np.array([1.0, 0.0]), np.stack([np.cos(yaw), np.sin(yaw)], -1))
    pts = np.random.default_rng(1).normal(size=(4, 3, 2)) * 20
    ego, ego_yaw = np.array([5.0, -3.0]), 0.7
    local = G.city_to_ego(pts, ego, ego_yaw)
    np.testing.assert_allclose(G.ego_to_city(local, ego, ego_yaw), pts, atol=1e-12)
    # a point straight ahead of the ego is on its +x axis
    ahead = ego + 4.0 * np.array([math.cos(ego_yaw), math.sin(ego_yaw)])
    np.testing.assert_allclose(G.city_to_ego(ahead, ego, ego_yaw), [4.0, 0.0], atol=1e-12)


def test_box_corners_counter_clockwise_from_front_left():
    box = np.array([1.0, 2.0, 0.0, 4.0, 2.0, 1.5, math.pi / 2])
    corners = G.box_corners_bev(box)
    np.testing.assert_allclose(corners, [[0.0, 4.0], [0.0, 0.0], [2.0, 0.0], [2.0, 4.0]], atol=1e-12)
    x, y = corners[:, 0], corners[:, 1]
    area = 0.5 * np.sum(x * np.roll(y, -1) - np.roll(x, -1) * y)
    assert area == pytest.approx(8.0)  # positive: counter-clockwise


def test_rates():
    assert G.SWEEP_HZ * G.SWEEP_DT_S == 1.0
    assert G.FRAME_DT_S == 0.5 and G.FRAME_HZ == 2.0 and G.FRAME_STRIDE == 5

"""The compiled kernels of the tracker: the Kalman predict and update equal a whole-array numpy
version of the same equations bit for bit (the oracle below: the numpy backend's code before the
kernels) and filterpy's dense filter; the candidate search equals the shared pair search and its
IoUs the box module's."""

import numpy as np
import pytest

from v4c_env.assignment import pairs_within
from v4c_env.geometry import wrap_angle
from v4c_env.perception import tracker_kernels as kernels
from v4c_env.perception.boxes import INSIDE_EPS, iou_3d, paired_iou_3d
from v4c_env.perception.tracker_kernels import dense_covariance, predict, update
from v4c_env.perception.tracks import P0, F, H, Q, R


def _table(x, Pd, Pxv, Pvx):
    f = np.zeros((x.shape[0], kernels.FLOAT_WIDTH))
    f[:, kernels.X : kernels.X + 10] = x
    f[:, kernels.PD : kernels.PD + 10] = Pd
    f[:, kernels.PXV : kernels.PXV + 3] = Pxv
    f[:, kernels.PVX : kernels.PVX + 3] = Pvx
    return f


def _untable(f):
    return (
        f[:, kernels.X : kernels.X + 10],
        f[:, kernels.PD : kernels.PD + 10],
        f[:, kernels.PXV : kernels.PXV + 3],
        f[:, kernels.PVX : kernels.PVX + 3],
    )


def _numpy_predict(x, Pd, Pxv, Pvx):
    x[:, :3] += x[:, 7:]
    Pd[:, :3] += Pvx
    Pxv += Pd[:, 7:]
    Pd[:, :3] += Pxv
    Pvx += Pd[:, 7:]
    Pd[:, :7] += 1.0
    Pd[:, 7:] += 0.01


def _numpy_update(rows, z, x, Pd, Pxv, Pvx):
    obs = wrap_angle(z[:, 3])
    pred = x[rows, 3]
    diff = np.abs(obs - pred)
    flip = (diff > np.pi / 2) & (diff < 3 * np.pi / 2)
    pred = np.where(flip, wrap_angle(pred + np.pi), pred)
    seam = np.abs(obs - pred) >= 3 * np.pi / 2
    pred = np.where(seam, pred + np.where(obs > 0, 2 * np.pi, -2 * np.pi), pred)
    xs, pd, pxv, pvx = x[rows], Pd[rows], Pxv[rows], Pvx[rows]
    xs[:, 3] = pred
    z = z.copy()
    z[:, 3] = obs
    y = z - xs[:, :7]
    si = 1.0 / (pd[:, :7] + 1.0)
    kd = pd[:, :7] * si
    kv = pvx * si[:, :3]
    xs[:, :7] += kd * y
    xs[:, 7:] += kv * y[:, :3]
    a = 1.0 - kd
    nkv = -kv
    mxx = a * pd[:, :7]
    mxv = a[:, :3] * pxv
    mvx = nkv * pd[:, :3] + pvx
    mvv = nkv * pxv + pd[:, 7:]
    pd[:, 7:] = (mvx * nkv + mvv) + kv * kv
    pvx[:] = mvx * a[:, :3] + kv * kd[:, :3]
    pxv[:] = (mxx[:, :3] * nkv + mxv) + kd[:, :3] * kv
    pd[:, :7] = mxx * a + kd * kd
    xs[:, 3] = wrap_angle(xs[:, 3])
    x[rows], Pd[rows], Pxv[rows], Pvx[rows] = xs, pd, pxv, pvx


def _random_filters(rng, n):
    x = np.column_stack(
        [
            rng.normal(3000, 50, (n, 3)),
            rng.uniform(-np.pi, np.pi, n),
            rng.uniform(0.3, 9, (n, 3)),
            rng.normal(0, 1, (n, 3)),
        ]
    )
    Pd = rng.uniform(0.5, 10000, (n, 10))
    Pxv = rng.uniform(-50, 50, (n, 3))
    return x, Pd, Pxv, Pxv.copy()


@pytest.mark.parametrize("seed", range(4))
def test_kernels_equal_the_numpy_equations_bit_for_bit(seed):
    rng = np.random.default_rng(seed)
    n = 120
    theirs = _random_filters(rng, n)
    f = _table(*theirs)
    for _ in range(5):
        predict(f, np.arange(n))
        _numpy_predict(*theirs)
        rows = np.sort(rng.choice(n, n // 2, replace=False))
        z = f[rows, :7] + rng.normal(0, 0.3, (rows.size, 7))
        z[:, 3] = rng.uniform(-3 * np.pi, 3 * np.pi, rows.size)  # flips and seams
        for row, obs in zip(rows, z):
            update(f, row, obs)
        _numpy_update(rows, z, *theirs)
        for a, b in zip(_untable(f), theirs):
            assert np.array_equal(a, b)


def test_kernels_follow_filterpy():
    from filterpy.kalman import KalmanFilter

    rng = np.random.default_rng(9)
    kf = KalmanFilter(dim_x=10, dim_z=7)
    kf.F, kf.H, kf.P, kf.Q, kf.R = F.copy(), H.copy(), P0.copy(), Q.copy(), R.copy()
    x = np.zeros((1, 10))
    x[0, :7] = kf.x[:7, 0] = [10.0, 5.0, 1.0, 0.3, 4.5, 1.9, 1.6]
    f = _table(x, np.diag(P0)[None], np.zeros((1, 3)), np.zeros((1, 3)))
    for _ in range(20):
        kf.predict()
        predict(f, np.array([0]))
        z = kf.x[:7, 0] + rng.normal(0, 0.2, 7)
        kf.update(z)
        update(f, 0, z)
        np.testing.assert_allclose(f[0, :10], kf.x[:, 0], rtol=0, atol=1e-9)
        np.testing.assert_allclose(dense_covariance(f)[0], kf.P, rtol=0, atol=1e-9)


def _random_boxes(rng, n, spread=30.0):
    yaw = rng.uniform(-4, 4, n)
    yaw[: n // 4] = rng.choice([0.0, np.pi / 2, -np.pi, np.pi - 1e-7, 1e-8], n // 4)  # aligned, nearly aligned
    return np.column_stack(
        [
            rng.uniform(-spread, spread, (n, 2)) + [4000.0, -1200.0],
            rng.uniform(-1, 1, n),
            rng.uniform(0.3, 8, (n, 2)),
            rng.uniform(0.5, 3, n),
            yaw,
        ]
    )


@pytest.mark.parametrize("seed", range(4))
def test_same_class_pairs_equal_the_shared_pair_search(seed):
    rng = np.random.default_rng(seed)
    m, n = rng.integers(1, 120, 2)
    det, trk = rng.uniform(0, 40, (m, 2)), rng.uniform(0, 40, (n, 2))
    det_reach, trk_reach = rng.uniform(0, 4, m), rng.uniform(0, 4, n)
    trk_reach[:3] = 0.0
    det_cls, trk_cls = rng.integers(0, 5, m), rng.integers(2, 9, n)
    ours = kernels.same_class_pairs(det, det_reach, det_cls, trk, trk_reach, trk_cls)
    theirs = pairs_within(det, trk, det_reach, trk_reach, det_cls, trk_cls)
    for a, b in zip(ours, theirs):
        np.testing.assert_array_equal(a, b)


@pytest.mark.parametrize("seed", range(4))
def test_candidates_are_the_overlapping_same_class_pairs_with_the_box_modules_iou(seed):
    rng = np.random.default_rng(seed)
    m, n = 70, 90
    boxes, cls = _random_boxes(rng, m), rng.integers(0, 3, m)
    track_boxes = np.vstack([boxes[: m // 2] + rng.normal(0, 0.3, (m // 2, 7)), _random_boxes(rng, n - m // 2)])
    track_boxes[:, 3:6] = np.abs(track_boxes[:, 3:6])
    track_boxes[: m // 4, 6] = boxes[: m // 4, 6]  # exactly aligned pairs
    velocity = rng.normal(0, 0.5, (n, 3))
    f = np.zeros((n + 5, kernels.FLOAT_WIDTH))
    k = np.zeros((n + 5, kernels.INT_WIDTH), dtype=np.int64)
    rows = rng.permutation(n + 5)[:n]  # live rows anywhere in the table
    f[rows, kernels.X : kernels.X + 7] = track_boxes[:, list(kernels.BOX_TO_STATE)]
    f[rows, kernels.X + 7 : kernels.X + 10] = velocity
    k[rows, kernels.CLS] = np.concatenate([cls[: m // 2], rng.integers(0, 3, n - m // 2)])
    det, trk, iou, nearly, predicted = kernels.candidates(f, k, rows, boxes, cls)
    moved = track_boxes.copy()
    moved[:, :3] += velocity
    np.testing.assert_array_equal(predicted, moved)
    reach = 0.5 * np.hypot(boxes[:, 3], boxes[:, 4]) + INSIDE_EPS
    trk_reach = 0.5 * np.hypot(moved[:, 3], moved[:, 4]) + INSIDE_EPS
    expected = pairs_within(boxes[:, :2], moved[:, :2], reach, trk_reach, cls, k[rows, kernels.CLS])
    np.testing.assert_array_equal(det, expected[0])
    np.testing.assert_array_equal(trk, expected[1])
    assert nearly.any() and (~nearly).any()
    # the kernel's IoU is the box module's, bit for bit, where it does not defer to the vertex kernel
    exact = paired_iou_3d(boxes[det], moved[trk])
    np.testing.assert_array_equal(iou[~nearly], exact[~nearly])
    dense = iou_3d(boxes, moved)
    dense[cls[:, None] != k[rows, kernels.CLS][None]] = 0.0
    assert dense.any()
    dense[det, trk] = 0.0
    assert not dense.any()  # no overlapping same-class pair is left out

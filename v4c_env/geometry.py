"""The bottom layer: angles, rotations, frame transforms, box corners and the sensor rates.

Imports nothing of the project (numpy and numba only), so every other module can use it.
Conventions: the city and ego frames are right-handed with z up; the ego frame has x forward and y
left; a yaw is the angle of a box's length axis from the frame's x axis, counter-clockwise. Boxes
are (..., 7) x, y, z (centre), length, width, height, yaw.
"""

from __future__ import annotations

import math

import numba
import numpy as np
from llvmlite import ir as llvm_ir
from numba import types
from numba.core import cgutils
from numba.extending import intrinsic

SWEEP_HZ = 10  # LiDAR sweeps (and ground-truth annotations) per second
SWEEP_DT_S = 1.0 / SWEEP_HZ
FRAME_STRIDE = 5  # sweeps per 2 Hz forecasting frame
FRAME_DT_S = FRAME_STRIDE / SWEEP_HZ
FRAME_HZ = SWEEP_HZ / FRAME_STRIDE

TWO_PI = 2.0 * np.pi


def wrap_angle(angle: np.ndarray | float) -> np.ndarray:
    """Angles wrapped to [-pi, pi), shape kept, float64 (a new array: never the input itself).

    An angle already in [-pi, pi) is returned bit-identical, so wrapping twice (or wrapping a
    difference that is already small) never drifts; `(a + pi) % 2pi - pi` alone moves in-range
    values by an ulp and can return pi itself for a value just below -pi. One compiled loop
    (`wrap_scalar`, the rule for kernels too): a chain of numpy calls costs ~10x more on the small
    arrays the tracker wraps.
    """
    out = np.array(angle, dtype=np.float64, order="C")
    _wrap_in_place(out.reshape(-1))
    return out


@numba.njit(cache=True)
def wrap_scalar(angle):
    """One angle wrapped to [-pi, pi), the rule of `wrap_angle`; compiled, callable from kernels.

    The float % is Python's (numpy's np.remainder): fmod, moved into the divisor's sign.
    """
    if -math.pi <= angle < math.pi:
        return angle
    wrapped = (angle + math.pi) % TWO_PI - math.pi
    return wrapped - TWO_PI if wrapped >= math.pi else wrapped


@numba.njit(cache=True)
def _wrap_in_place(flat):
    for i in range(flat.size):
        flat[i] = wrap_scalar(flat[i])


def rotation_2d(yaw: np.ndarray | float) -> np.ndarray:
    """(..., 2, 2) rotations by `yaw` of shape (...): R @ v turns v counter-clockwise."""
    c, s = np.cos(yaw), np.sin(yaw)
    if np.ndim(yaw) == 0:  # one pose per frame transform: spare the stacking
        return np.array([[c, -s], [s, c]])
    return np.stack([np.stack([c, -s], axis=-1), np.stack([s, c], axis=-1)], axis=-2)


def rotation_z(yaw: np.ndarray | float) -> np.ndarray:
    """(..., 3, 3) rotations about z by `yaw` of shape (...)."""
    c, s = np.cos(yaw), np.sin(yaw)
    out = np.zeros(np.shape(yaw) + (3, 3))
    out[..., 0, 0] = c
    out[..., 0, 1] = -s
    out[..., 1, 0] = s
    out[..., 1, 1] = c
    out[..., 2, 2] = 1.0
    return out


def yaw_of(rotation: np.ndarray) -> np.ndarray:
    """(...,) heading of (..., 3, 3) or (..., 2, 2) rotation matrices."""
    return np.arctan2(rotation[..., 1, 0], rotation[..., 0, 0])


def city_to_ego(xy: np.ndarray, ego_xy: np.ndarray, ego_yaw: float) -> np.ndarray:
    """(..., 2) city-frame points into the ego frame of a pose (ego_xy (2,), ego_yaw scalar):
    `(xy - ego_xy) @ rotation_2d(ego_yaw)`."""
    rotation = rotation_2d(ego_yaw)
    ego = np.asarray(ego_xy, dtype=np.float64)
    points = np.asarray(xy)
    if not _compiled_case(points, ego_xy, rotation):
        return (points - ego_xy) @ rotation
    flat = np.ascontiguousarray(points, dtype=np.float64).reshape(-1, 2)
    out = _transform(flat, ego[0], ego[1], True, rotation[0, 0], rotation[0, 1], rotation[1, 0], rotation[1, 1], False)
    return out.reshape(points.shape)


def ego_to_city(xy: np.ndarray, ego_xy: np.ndarray, ego_yaw: float) -> np.ndarray:
    """(..., 2) ego-frame points into the city frame, `xy @ rotation_2d(ego_yaw).T + ego_xy`; the
    inverse of `city_to_ego`."""
    rotation = rotation_2d(ego_yaw)
    ego = np.asarray(ego_xy, dtype=np.float64)
    points = np.asarray(xy)
    if not _compiled_case(points, ego_xy, rotation):
        return points @ rotation.T + ego_xy
    flat = np.ascontiguousarray(points, dtype=np.float64).reshape(-1, 2)
    out = _transform(flat, ego[0], ego[1], False, rotation[0, 0], rotation[1, 0], rotation[0, 1], rotation[1, 1], True)
    return out.reshape(points.shape)


def _compiled_case(points: np.ndarray, ego_xy, rotation: np.ndarray) -> bool:
    """Whether numpy would compute the transform in float64 from float64 inputs (else it runs as
    numpy's own expression: another dtype, a batch of poses, or a shape to complain about)."""
    ego = np.asarray(ego_xy)
    return (
        rotation.shape == (2, 2)
        and rotation.dtype == np.float64
        and points.dtype.kind == "f"
        and points.shape[-1:] == (2,)
        and ego.shape == (2,)
        and np.result_type(points.dtype, ego.dtype) == np.float64
    )


@numba.njit(cache=True)
def _transform(xy, ox, oy, subtract, r00, r01, r10, r11, add):
    """(n, 2) points ((xy - o) if subtract) @ [[r00, r01], [r10, r11]] (+ o if add), each entry as
    numpy's matmul computes it through BLAS on an FMA CPU: fma(y, r1j, x * r0j), one rounding
    less than x * r0j + y * r1j (tests hold it to numpy's matmul, within one ulp anywhere)."""
    out = np.empty_like(xy)
    for i in range(xy.shape[0]):
        out[i, 0], out[i, 1] = transform_point(xy[i, 0], xy[i, 1], ox, oy, subtract, r00, r01, r10, r11, add)
    return out


@numba.njit(cache=True)
def transform_point(x, y, ox, oy, subtract, r00, r01, r10, r11, add):
    """One point of `_transform`, for kernels: `city_to_ego` of (x, y) is
    `transform_point(x, y, ox, oy, True, *rotation_2d(yaw).ravel(), False)`, bit for bit."""
    if subtract:
        x, y = x - ox, y - oy
    a, b = fma(y, r10, x * r00), fma(y, r11, x * r01)
    if add:
        a, b = a + ox, b + oy
    return a, b


@intrinsic
def fma(typingctx, a, b, c):
    """a * b + c with one rounding (LLVM's llvm.fma: the CPU's instruction, or libm's exact fma),
    for float64 a, b, c in compiled code."""
    sig = types.float64(types.float64, types.float64, types.float64)

    def codegen(context, builder, signature, args):
        double = llvm_ir.DoubleType()
        fn = cgutils.get_or_insert_function(builder.module, llvm_ir.FunctionType(double, [double] * 3), "llvm.fma.f64")
        return builder.call(fn, args)

    return sig, codegen


def norm2(v: np.ndarray) -> np.ndarray:
    """Norms of (..., 2) vectors, bit-identical to the official `np.linalg.norm` of each 2-vector.

    `np.linalg.norm` of one vector calls a BLAS dot (a fused multiply-add on most CPUs); `np.vecdot`
    calls the same kernel, whereas `sqrt(x*x + y*y)` can differ in the last bit and flip a comparison
    at a threshold.
    """
    return np.sqrt(np.vecdot(v, v))


# Corner signs along the half-length and half-width axes, counter-clockwise from front-left.
CORNER_SIGNS_LENGTH = np.array([1.0, -1.0, -1.0, 1.0])
CORNER_SIGNS_WIDTH = np.array([1.0, 1.0, -1.0, -1.0])


def box_corners_bev(boxes: np.ndarray) -> np.ndarray:
    """Bird's-eye-view corners of boxes, counter-clockwise from front-left.

    Args:
        boxes: (..., 7) x, y, z, length, width, height, yaw.

    Returns:
        (..., 4, 2) float64; append corner 0 for a closed outline.
    """
    boxes = np.asarray(boxes, dtype=np.float64)
    local_x = CORNER_SIGNS_LENGTH * (0.5 * boxes[..., 3, None])
    local_y = CORNER_SIGNS_WIDTH * (0.5 * boxes[..., 4, None])
    c = np.cos(boxes[..., 6, None])
    s = np.sin(boxes[..., 6, None])
    x = boxes[..., 0, None] + c * local_x - s * local_y
    y = boxes[..., 1, None] + s * local_x + c * local_y
    return np.stack([x, y], axis=-1)

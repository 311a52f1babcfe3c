"""Quaternions (w, x, y, z), rotation matrices and ZYX Euler angles; body FRD to world NED."""

from __future__ import annotations

import numpy as np
import numpy.typing as npt

from cubelog.jit import njit

FloatArray = npt.NDArray[np.float64]


@njit(cache=True)
def rot_of_quat(
    w: float, x: float, y: float, z: float
) -> tuple[float, float, float, float, float, float, float, float, float]:
    """Rotation matrix R (body to world) of a unit quaternion, as a row-major 9-tuple."""
    return (
        1.0 - 2.0 * (y * y + z * z),
        2.0 * (x * y - w * z),
        2.0 * (x * z + w * y),
        2.0 * (x * y + w * z),
        1.0 - 2.0 * (x * x + z * z),
        2.0 * (y * z - w * x),
        2.0 * (x * z - w * y),
        2.0 * (y * z + w * x),
        1.0 - 2.0 * (x * x + y * y),
    )


@njit(cache=True)
def quat_to_rot(q: FloatArray) -> FloatArray:
    """Rotation matrix R (body to world) of a unit quaternion (w, x, y, z)."""
    t = rot_of_quat(q[0], q[1], q[2], q[3])
    r = np.empty((3, 3))
    for i in range(3):
        for j in range(3):
            r[i, j] = t[3 * i + j]
    return r


@njit(cache=True)
def quat_mul_t(
    a0: float, a1: float, a2: float, a3: float, b0: float, b1: float, b2: float, b3: float
) -> tuple[float, float, float, float]:
    """Hamilton product a * b of quaternions given by their components."""
    return (
        a0 * b0 - a1 * b1 - a2 * b2 - a3 * b3,
        a0 * b1 + a1 * b0 + a2 * b3 - a3 * b2,
        a0 * b2 - a1 * b3 + a2 * b0 + a3 * b1,
        a0 * b3 + a1 * b2 - a2 * b1 + a3 * b0,
    )


@njit(cache=True)
def quat_mul(a: FloatArray, b: FloatArray) -> FloatArray:
    """Hamilton product a * b."""
    return np.array(quat_mul_t(a[0], a[1], a[2], a[3], b[0], b[1], b[2], b[3]))


@njit(cache=True)
def quat_integrate_t(
    q0: float, q1: float, q2: float, q3: float, o0: float, o1: float, o2: float, h: float
) -> tuple[float, float, float, float]:
    """:func:`quat_integrate` on components."""
    wx, wy, wz = o0 * h, o1 * h, o2 * h
    angle = np.sqrt(wx * wx + wy * wy + wz * wz)
    if angle < 1e-12:
        d0 = 1.0
        d1 = 0.5 * wx
        d2 = 0.5 * wy
        d3 = 0.5 * wz
    else:
        s = np.sin(0.5 * angle) / angle
        d0 = np.cos(0.5 * angle)
        d1 = wx * s
        d2 = wy * s
        d3 = wz * s
    a, b, c, d = quat_mul_t(q0, q1, q2, q3, d0, d1, d2, d3)
    n = np.sqrt(a**2 + b**2 + c**2 + d**2)
    return a / n, b / n, c / n, d / n


@njit(cache=True)
def quat_integrate(q: FloatArray, omega: FloatArray, h: float) -> FloatArray:
    """Rotate q by the body rate omega over h (exact for constant omega), renormalised."""
    return np.array(quat_integrate_t(q[0], q[1], q[2], q[3], omega[0], omega[1], omega[2], h))


@njit(cache=True)
def euler_of_quat(w: float, x: float, y: float, z: float) -> tuple[float, float, float]:
    """ZYX Euler angles (roll, pitch, yaw) of a quaternion given by its components, rad."""
    roll = np.arctan2(2.0 * (w * x + y * z), 1.0 - 2.0 * (x * x + y * y))
    sp = 2.0 * (w * y - z * x)
    if sp > 1.0:
        sp = 1.0
    elif sp < -1.0:
        sp = -1.0
    pitch = np.arcsin(sp)
    yaw = np.arctan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))
    return roll, pitch, yaw


@njit(cache=True)
def euler_from_quat(q: FloatArray) -> FloatArray:
    """ZYX Euler angles [roll, pitch, yaw] of q, rad."""
    return np.array(euler_of_quat(q[0], q[1], q[2], q[3]))


@njit(cache=True)
def quat_of_euler(roll: float, pitch: float, yaw: float) -> tuple[float, float, float, float]:
    """Unit quaternion (w, x, y, z) of ZYX Euler angles, as a tuple."""
    cr, sr = np.cos(0.5 * roll), np.sin(0.5 * roll)
    cp, sp = np.cos(0.5 * pitch), np.sin(0.5 * pitch)
    cy, sy = np.cos(0.5 * yaw), np.sin(0.5 * yaw)
    return (
        cr * cp * cy + sr * sp * sy,
        sr * cp * cy - cr * sp * sy,
        cr * sp * cy + sr * cp * sy,
        cr * cp * sy - sr * sp * cy,
    )


@njit(cache=True)
def quat_from_euler(roll: float, pitch: float, yaw: float) -> FloatArray:
    """Unit quaternion of ZYX Euler angles."""
    return np.array(quat_of_euler(roll, pitch, yaw))


def euler_from_quats(q: FloatArray) -> FloatArray:
    """Vectorised ZYX Euler angles of (N, 4) quaternions (w, x, y, z): (N, 3)."""
    w, x, y, z = q[:, 0], q[:, 1], q[:, 2], q[:, 3]
    roll = np.arctan2(2.0 * (w * x + y * z), 1.0 - 2.0 * (x * x + y * y))
    pitch = np.arcsin(np.clip(2.0 * (w * y - z * x), -1.0, 1.0))
    yaw = np.arctan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))
    return np.column_stack([roll, pitch, yaw])


@njit(cache=True)
def matvec(a: FloatArray, x: FloatArray) -> FloatArray:
    """a @ x for small dense matrices, as a plain loop (no BLAS call overhead)."""
    n, m = a.shape
    out = np.zeros(n)
    for i in range(n):
        s = 0.0
        for j in range(m):
            s += a[i, j] * x[j]
        out[i] = s
    return out


@njit(cache=True)
def mattvec(a: FloatArray, x: FloatArray) -> FloatArray:
    """a.T @ x for small dense matrices, as a plain loop."""
    n, m = a.shape
    out = np.zeros(m)
    for j in range(m):
        s = 0.0
        for i in range(n):
            s += a[i, j] * x[i]
        out[j] = s
    return out


# Tuple-valued 3-vector helpers for compiled loops: they return scalars in registers (no array
# allocation), and numba compiles them into the caller, where LLVM inlines them. Each sum is
# written in the order of :func:`matvec`'s loop (starting from 0.0), so both give the same bits.


@njit(cache=True)
def cross3(
    a0: float, a1: float, a2: float, b0: float, b1: float, b2: float
) -> tuple[float, float, float]:
    """a x b (the same operations as ``np.cross``)."""
    return a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0


@njit(cache=True)
def mv3(
    m: tuple[float, float, float, float, float, float, float, float, float],
    v0: float,
    v1: float,
    v2: float,
) -> tuple[float, float, float]:
    """m @ v for a row-major 3x3 ``m`` (9-tuple), summed as :func:`matvec` does."""
    return (
        0.0 + m[0] * v0 + m[1] * v1 + m[2] * v2,
        0.0 + m[3] * v0 + m[4] * v1 + m[5] * v2,
        0.0 + m[6] * v0 + m[7] * v1 + m[8] * v2,
    )


@njit(cache=True)
def mtv3(
    m: tuple[float, float, float, float, float, float, float, float, float],
    v0: float,
    v1: float,
    v2: float,
) -> tuple[float, float, float]:
    """m.T @ v for a row-major 3x3 ``m`` (9-tuple), summed as :func:`mattvec` does."""
    return (
        0.0 + m[0] * v0 + m[3] * v1 + m[6] * v2,
        0.0 + m[1] * v0 + m[4] * v1 + m[7] * v2,
        0.0 + m[2] * v0 + m[5] * v1 + m[8] * v2,
    )


@njit(cache=True)
def mat3(a: FloatArray) -> tuple[float, float, float, float, float, float, float, float, float]:
    """A 3x3 array as a row-major 9-tuple."""
    return (a[0, 0], a[0, 1], a[0, 2], a[1, 0], a[1, 1], a[1, 2], a[2, 0], a[2, 1], a[2, 2])

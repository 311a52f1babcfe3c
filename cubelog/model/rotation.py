"""Quaternions (w, x, y, z), rotation matrices and ZYX Euler angles; body FRD to world NED."""

from __future__ import annotations

import numpy as np
import numpy.typing as npt
from numba import njit

FloatArray = npt.NDArray[np.float64]


@njit(cache=True)
def quat_to_rot(q: FloatArray) -> FloatArray:
    """Rotation matrix R (body to world) of a unit quaternion (w, x, y, z)."""
    w, x, y, z = q[0], q[1], q[2], q[3]
    r = np.empty((3, 3))
    r[0, 0] = 1.0 - 2.0 * (y * y + z * z)
    r[0, 1] = 2.0 * (x * y - w * z)
    r[0, 2] = 2.0 * (x * z + w * y)
    r[1, 0] = 2.0 * (x * y + w * z)
    r[1, 1] = 1.0 - 2.0 * (x * x + z * z)
    r[1, 2] = 2.0 * (y * z - w * x)
    r[2, 0] = 2.0 * (x * z - w * y)
    r[2, 1] = 2.0 * (y * z + w * x)
    r[2, 2] = 1.0 - 2.0 * (x * x + y * y)
    return r


@njit(cache=True)
def quat_mul(a: FloatArray, b: FloatArray) -> FloatArray:
    """Hamilton product a * b."""
    out = np.empty(4)
    out[0] = a[0] * b[0] - a[1] * b[1] - a[2] * b[2] - a[3] * b[3]
    out[1] = a[0] * b[1] + a[1] * b[0] + a[2] * b[3] - a[3] * b[2]
    out[2] = a[0] * b[2] - a[1] * b[3] + a[2] * b[0] + a[3] * b[1]
    out[3] = a[0] * b[3] + a[1] * b[2] - a[2] * b[1] + a[3] * b[0]
    return out


@njit(cache=True)
def quat_integrate(q: FloatArray, omega: FloatArray, h: float) -> FloatArray:
    """Rotate q by the body rate omega over h (exact for constant omega), renormalised."""
    wx, wy, wz = omega[0] * h, omega[1] * h, omega[2] * h
    angle = np.sqrt(wx * wx + wy * wy + wz * wz)
    dq = np.empty(4)
    if angle < 1e-12:
        dq[0] = 1.0
        dq[1] = 0.5 * wx
        dq[2] = 0.5 * wy
        dq[3] = 0.5 * wz
    else:
        s = np.sin(0.5 * angle) / angle
        dq[0] = np.cos(0.5 * angle)
        dq[1] = wx * s
        dq[2] = wy * s
        dq[3] = wz * s
    out = quat_mul(q, dq)
    n = np.sqrt(out[0] ** 2 + out[1] ** 2 + out[2] ** 2 + out[3] ** 2)
    return out / n


@njit(cache=True)
def euler_from_quat(q: FloatArray) -> FloatArray:
    """ZYX Euler angles [roll, pitch, yaw] of q, rad."""
    w, x, y, z = q[0], q[1], q[2], q[3]
    out = np.empty(3)
    out[0] = np.arctan2(2.0 * (w * x + y * z), 1.0 - 2.0 * (x * x + y * y))
    sp = 2.0 * (w * y - z * x)
    if sp > 1.0:
        sp = 1.0
    elif sp < -1.0:
        sp = -1.0
    out[1] = np.arcsin(sp)
    out[2] = np.arctan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))
    return out


@njit(cache=True)
def quat_from_euler(roll: float, pitch: float, yaw: float) -> FloatArray:
    """Unit quaternion of ZYX Euler angles."""
    cr, sr = np.cos(0.5 * roll), np.sin(0.5 * roll)
    cp, sp = np.cos(0.5 * pitch), np.sin(0.5 * pitch)
    cy, sy = np.cos(0.5 * yaw), np.sin(0.5 * yaw)
    out = np.empty(4)
    out[0] = cr * cp * cy + sr * sp * sy
    out[1] = sr * cp * cy - cr * sp * sy
    out[2] = cr * sp * cy + sr * cp * sy
    out[3] = cr * cp * sy - sr * sp * cy
    return out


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

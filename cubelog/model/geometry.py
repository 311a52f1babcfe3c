"""Thruster geometry and the wrench it produces (paper Eqs. 1-3, 6 and 10).

All functions are numba-compiled so that the simulation and replay kernels call the same code as
the Python API. ``geo`` is the array ``[r, l, xi]`` (see :func:`geo_array`).

Frames: body FRD. With both servos at 0 every thrust points along -z (up).

| thruster | position r_i     | direction u_i                 | yaw sign s_i |
|----------|------------------|-------------------------------|--------------|
| 1        | [ r,  0,  l]     | [0, sin th1, -cos th1]        | +1           |
| 2        | [ 0, -r, -l]     | [-sin th2, 0, -cos th2]       | -1           |
| 3        | [-r,  0,  l]     | [0, sin th1, -cos th1]        | +1           |
| 4        | [ 0,  r, -l]     | [-sin th2, 0, -cos th2]       | -1           |

This table reproduces Eq. (6) exactly (see ``tests/test_geometry.py``).
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt

from cubelog.jit import njit
from cubelog.model.params import VehicleParams
from cubelog.model.rotation import matvec

FloatArray = npt.NDArray[np.float64]

YAW_SIGNS = np.array([1.0, -1.0, 1.0, -1.0])


def geo_array(vehicle: VehicleParams) -> FloatArray:
    """``[r, l, xi]`` for the compiled functions."""
    return np.array([vehicle.r, vehicle.l, vehicle.xi], dtype=np.float64)


@njit(cache=True)
def thruster_positions(geo: FloatArray) -> FloatArray:
    """Thruster positions r_i in the body frame, (4, 3) m."""
    r = geo[0]
    l = geo[1]
    out = np.empty((4, 3))
    out[0, 0], out[0, 1], out[0, 2] = r, 0.0, l
    out[1, 0], out[1, 1], out[1, 2] = 0.0, -r, -l
    out[2, 0], out[2, 1], out[2, 2] = -r, 0.0, l
    out[3, 0], out[3, 1], out[3, 2] = 0.0, r, -l
    return out


@njit(cache=True)
def thruster_directions(th1: float, th2: float) -> FloatArray:
    """Unit thrust directions u_i (Eq. 2), (4, 3)."""
    s1, c1 = np.sin(th1), np.cos(th1)
    s2, c2 = np.sin(th2), np.cos(th2)
    out = np.empty((4, 3))
    for i in (0, 2):
        out[i, 0], out[i, 1], out[i, 2] = 0.0, s1, -c1
    for i in (1, 3):
        out[i, 0], out[i, 1], out[i, 2] = -s2, 0.0, -c2
    return out


@njit(cache=True)
def m_tau_sc(
    xc: float, yc: float, zc: float, s1: float, c1: float, s2: float, c2: float, geo: FloatArray
) -> tuple[float, float, float, float, float, float, float, float, float, float, float, float]:
    """:func:`m_tau` from the CoM's components and the servo angles' sines and cosines, as a
    row-major 12-tuple (no allocation: for compiled loops that reuse the sines and cosines)."""
    r = geo[0]
    l = geo[1]
    xi = geo[2]
    return (
        -(l - zc) * s1 + yc * c1,
        (r + yc) * c2 + xi * s2,
        -(l - zc) * s1 + yc * c1,
        -(r - yc) * c2 + xi * s2,
        (r - xc) * c1 + xi * s1,
        (l + zc) * s2 - xc * c2,
        -(r + xc) * c1 + xi * s1,
        (l + zc) * s2 - xc * c2,
        (r - xc) * s1 - xi * c1,
        -(r + yc) * s2 + xi * c2,
        -(r + xc) * s1 - xi * c1,
        (r - yc) * s2 + xi * c2,
    )


@njit(cache=True)
def m_tau(pc: FloatArray, th1: float, th2: float, geo: FloatArray) -> FloatArray:
    """M_tau(p_c, C2) of Eq. (6): torque about the CoM ``pc`` per unit thrust, (3, 4)."""
    t = m_tau_sc(pc[0], pc[1], pc[2], np.sin(th1), np.cos(th1), np.sin(th2), np.cos(th2), geo)
    m = np.empty((3, 4))
    for i in range(3):
        for j in range(4):
            m[i, j] = t[4 * i + j]
    return m


@njit(cache=True)
def mapping_matrix(pc: FloatArray, th1: float, th2: float, geo: FloatArray) -> FloatArray:
    """M(p_c, C2) of Eq. (10): [tau; F_z] per unit thrust, (4, 4)."""
    m = np.empty((4, 4))
    m[:3, :] = m_tau(pc, th1, th2, geo)
    c1, c2 = np.cos(th1), np.cos(th2)
    m[3, 0] = -c1
    m[3, 1] = -c2
    m[3, 2] = -c1
    m[3, 3] = -c2
    return m


@njit(cache=True)
def net_force_sc(
    f1: float, f2: float, f3: float, f4: float, s1: float, c1: float, s2: float, c2: float
) -> tuple[float, float, float]:
    """:func:`net_force` from the thrusts and the servo angles' sines and cosines."""
    fa1 = f1 + f3
    fa2 = f2 + f4
    return -fa2 * s2, fa1 * s1, -fa1 * c1 - fa2 * c2


@njit(cache=True)
def net_force(c1: FloatArray, th1: float, th2: float) -> FloatArray:
    """Body force of Eq. (3), N."""
    return np.array(
        net_force_sc(c1[0], c1[1], c1[2], c1[3], np.sin(th1), np.cos(th1), np.sin(th2), np.cos(th2))
    )


@njit(cache=True)
def torque(c1: FloatArray, th1: float, th2: float, pc: FloatArray, geo: FloatArray) -> FloatArray:
    """Body torque about the CoM ``pc`` (Eq. 1 / Eq. 6), N m."""
    return matvec(m_tau(pc, th1, th2, geo), c1)


def torque_cross_product(
    c1: FloatArray, th1: float, th2: float, pc: FloatArray, geo: FloatArray
) -> FloatArray:
    """Eq. (1) written as the sum of ((r_i - p_c) x u_i + s_i xi u_i) F_i (reference form)."""
    pos = thruster_positions(geo)
    dirs = thruster_directions(th1, th2)
    total = np.zeros(3)
    for i in range(4):
        total += (np.cross(pos[i] - pc, dirs[i]) + YAW_SIGNS[i] * geo[2] * dirs[i]) * c1[i]
    return total

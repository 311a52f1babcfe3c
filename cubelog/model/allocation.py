"""Sequential two-step control allocation (paper Sec. III-A, Eqs. 9-11).

Step 1 solves M(p_hat, C2) C1 = [T; F_z] for the thrusts with the servo angles in force (from the
servo model or measured). Step 2 turns the collective thrusts into servo commands with
asin(F_y / F_A1) and asin(F_x / -F_A2). Saturation is clipped and reported in the returned flags,
never hidden.
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt

from cubelog.jit import njit
from cubelog.model.geometry import m_tau_sc
from cubelog.model.params import VehicleParams

FloatArray = npt.NDArray[np.float64]

# Saturation flags (bit mask) returned by :func:`allocate`.
THRUST_LOW = 1
THRUST_HIGH = 2
SERVO1_SAT = 4
SERVO2_SAT = 8
SERVO_SAT = SERVO1_SAT | SERVO2_SAT
THRUST_SAT = THRUST_LOW | THRUST_HIGH
NOT_SETTLED = 16
"""From :func:`allocate_settled` only: the servo angles did not settle (with the flags seen on
the way, e.g. a cycle between a saturated and an unsaturated round)."""


def limits_array(vehicle: VehicleParams) -> FloatArray:
    """``[thrust_min, thrust_max, servo_limit]`` for :func:`allocate`."""
    return np.array([vehicle.thrust_min, vehicle.thrust_max, vehicle.servo_limit])


@njit(cache=True)
def solve4(a: FloatArray, b: FloatArray) -> FloatArray:
    """Solve a 4x4 linear system by Gaussian elimination with partial pivoting."""
    x = b.copy()
    solve4_inplace(a.copy(), x)
    return x


@njit(cache=True, inline="always")
def solve4_inplace(m: FloatArray, x: FloatArray) -> None:
    """:func:`solve4` overwriting ``m`` (eliminated) and ``x`` (right-hand side -> solution)."""
    n = 4
    for col in range(n):
        piv = col
        best = abs(m[col, col])
        for row in range(col + 1, n):
            if abs(m[row, col]) > best:
                best = abs(m[row, col])
                piv = row
        if piv != col:
            for k in range(n):
                tmp = m[col, k]
                m[col, k] = m[piv, k]
                m[piv, k] = tmp
            tmp = x[col]
            x[col] = x[piv]
            x[piv] = tmp
        inv = 1.0 / m[col, col]
        for row in range(col + 1, n):
            f = m[row, col] * inv
            if f != 0.0:
                for k in range(col, n):
                    m[row, k] -= f * m[col, k]
                x[row] -= f * x[col]
    for row in range(n - 1, -1, -1):
        s = x[row]
        for k in range(row + 1, n):
            s -= m[row, k] * x[k]
        x[row] = s / m[row, row]


@njit(cache=True)
def allocate(
    torque_des: FloatArray,
    force_des: FloatArray,
    p_hat: FloatArray,
    th1: float,
    th2: float,
    geo: FloatArray,
    limits: FloatArray,
) -> tuple[FloatArray, FloatArray, int]:
    """Allocate a desired body wrench to thrusts and servo angles.

    Args:
        torque_des: Desired body torque, N m (3).
        force_des: Desired body force, N (3), dither included.
        p_hat: CoM estimate used by the allocation, m (3).
        th1, th2: Servo angles in force (servo model output or measured), rad.
        geo: ``[r, l, xi]``.
        limits: ``[thrust_min, thrust_max, servo_limit]``.

    Returns:
        (C1 thrust commands (4) N, C2 servo commands (2) rad, saturation flags).
    """
    m = np.empty((4, 4))
    c1 = np.empty(4)
    c2 = np.empty(2)
    s1, co1, s2, co2 = np.sin(th1), np.cos(th1), np.sin(th2), np.cos(th2)
    c2[0], c2[1], flags = allocate_sc(
        (torque_des[0], torque_des[1], torque_des[2]),
        (force_des[0], force_des[1], force_des[2]),
        (p_hat[0], p_hat[1], p_hat[2]),
        (s1, co1, s2, co2),
        geo,
        (limits[0], limits[1], limits[2]),
        m,
        c1,
    )
    return c1, c2, flags


@njit(cache=True)
def allocate_sc(
    tau: tuple[float, float, float],
    force: tuple[float, float, float],
    p_hat: tuple[float, float, float],
    servo_sc: tuple[float, float, float, float],
    geo: FloatArray,
    limits: tuple[float, float, float],
    m: FloatArray,
    c1: FloatArray,
) -> tuple[float, float, int]:
    """:func:`allocate` without allocation, for compiled loops.

    Args:
        tau, force, p_hat: As in :func:`allocate`, as tuples.
        servo_sc: (sin th1, cos th1, sin th2, cos th2) of the servo angles in force.
        geo: As in :func:`allocate`.
        limits: (thrust_min, thrust_max, servo_limit).
        m: (4, 4) scratch, overwritten.
        c1: (4,) output: the thrust commands.

    Returns:
        (C2 servo command 1, C2 servo command 2, saturation flags).
    """
    s1, co1, s2, co2 = servo_sc
    t = m_tau_sc(p_hat[0], p_hat[1], p_hat[2], s1, co1, s2, co2, geo)
    for i in range(3):
        for j in range(4):
            m[i, j] = t[4 * i + j]
    m[3, 0] = -co1
    m[3, 1] = -co2
    m[3, 2] = -co1
    m[3, 3] = -co2
    c1[0] = tau[0]
    c1[1] = tau[1]
    c1[2] = tau[2]
    c1[3] = force[2]
    solve4_inplace(m, c1)
    flags = 0
    for i in range(4):
        if c1[i] < limits[0]:
            c1[i] = limits[0]
            flags |= THRUST_LOW
        elif c1[i] > limits[1]:
            c1[i] = limits[1]
            flags |= THRUST_HIGH
    fa1 = c1[0] + c1[2]
    fa2 = c1[1] + c1[3]
    s1 = force[1] / fa1
    s2 = force[0] / (-fa2)
    lim = limits[2]
    if s1 > 1.0:
        s1 = 1.0
    elif s1 < -1.0:
        s1 = -1.0
    if s2 > 1.0:
        s2 = 1.0
    elif s2 < -1.0:
        s2 = -1.0
    a = np.arcsin(s1)
    b = np.arcsin(s2)
    if a > lim:
        a = lim
        flags |= SERVO1_SAT
    elif a < -lim:
        a = -lim
        flags |= SERVO1_SAT
    if b > lim:
        b = lim
        flags |= SERVO2_SAT
    elif b < -lim:
        b = -lim
        flags |= SERVO2_SAT
    return a, b, flags


def allocate_settled(
    torque_des: FloatArray,
    force_des: FloatArray,
    p_hat: FloatArray,
    vehicle: VehicleParams,
    iterations: int = 1000,
) -> tuple[FloatArray, FloatArray, int]:
    """Allocation once the servos have settled on their commands (fixed point of the two steps).

    Iterates until the servo angles move by less than 1e-15 rad, at most ``iterations`` times:
    near large tilts each round only takes a few per cent off the remaining change (hypothesis
    found a feasible wrench still 4e-6 N m off after 100 rounds; 1000 settle it to 1e-15).
    Near a servo limit the rounds can also cycle for good (hypothesis found one alternating
    between a saturated and an unsaturated round): then the flags are ``NOT_SETTLED`` with
    every flag of the last 100 rounds, never 0.

    Returns:
        (C1, C2, flags) with C2 the settled servo angles (the last round's when not settled).
    """
    from cubelog.model.geometry import geo_array

    geo = geo_array(vehicle)
    lim = limits_array(vehicle)
    th = np.zeros(2)
    c1 = np.zeros(4)
    flags = 0
    seen = 0
    t_des = np.asarray(torque_des, float)
    f_des = np.asarray(force_des, float)
    p = np.asarray(p_hat, float)
    for k in range(iterations):
        c1, c2, flags = allocate(
            t_des,
            f_des,
            p,
            th[0],
            th[1],
            geo,
            lim,
        )
        if np.max(np.abs(c2 - th)) < 1e-15:
            return c1, c2, flags
        if k >= iterations - 100:
            seen |= flags
        th = c2
    return c1, th, flags | seen | NOT_SETTLED

"""High-level controllers: cascaded position PID and attitude PID with yaw hold.

- Position (world NED): a = a_sp + Kp e + Ki int(e) + Kd e_dot, with Table 1's X/Y gains and
  assumed Z gains; the body force command is F = R^T m_nom (a - g). Attitude setpoints are level.
- Attitude: tau = P e - D w + I int(e) per axis, Table 1's roll/pitch P and D plus the integral
  action needed to hover with a payload (see ``docs/model.md``); yaw hold with assumed gains.
"""

from __future__ import annotations

import math

import numpy as np
import numpy.typing as npt

from cubelog.jit import njit
from cubelog.model.params import ControllerParams
from cubelog.model.rotation import mat3, mtv3

FloatArray = npt.NDArray[np.float64]

G_ATT_P = 0
G_ATT_D = 1
G_ATT_I = 2
G_YAW_P = 3
G_YAW_D = 4
G_YAW_I = 5
G_POS_P = 6
G_POS_I = 7
G_POS_D = 8
G_Z_P = 9
G_Z_I = 10
G_Z_D = 11
G_INT_ATT = 12
G_INT_POS = 13
G_MAX_ACC = 14
G_SIZE = 15


def gains_array(c: ControllerParams) -> FloatArray:
    """Controller gains vector for the compiled controllers."""
    return np.array(
        [
            c.att_p,
            c.att_d,
            c.att_i,
            c.yaw_p,
            c.yaw_d,
            c.yaw_i,
            c.pos_p,
            c.pos_i,
            c.pos_d,
            c.z_p,
            c.z_i,
            c.z_d,
            c.int_limit_att,
            c.int_limit_pos,
            c.max_tilt_cmd,
        ]
    )


@njit(cache=True, error_model="numpy")
def _clip(x: float, lim: float) -> float:
    if x > lim:
        return lim
    if x < -lim:
        return -lim
    return x


@njit(cache=True, error_model="numpy")
def _pid(
    e: float,
    ev: float,
    acc_sp: float,
    integ: FloatArray,
    i: int,
    gains: tuple[float, float, float],
    lim: float,
    dt: float,
) -> float:
    """Acceleration command of axis ``i`` (position error ``e``, velocity error ``ev``) with the
    (P, I, D) ``gains``; ``integ[i]`` is updated in place, within +-``lim``."""
    integ[i] = _clip(integ[i] + e * dt, lim)
    return acc_sp + gains[0] * e + gains[1] * integ[i] + gains[2] * ev


Vec3 = tuple[float, float, float]


@njit(cache=True, error_model="numpy")
def position_control_t(
    pos: Vec3,
    vel: Vec3,
    sp_pos: Vec3,
    sp_vel: Vec3,
    sp_acc: Vec3,
    integ: FloatArray,
    k: FloatArray,
    mass: float,
    g: float,
    r_est: tuple[float, float, float, float, float, float, float, float, float],
    dt: float,
) -> Vec3:
    """:func:`position_control` on tuples (the attitude estimate as a row-major 9-tuple),
    allocating nothing, for compiled loops. ``integ`` (3) is updated in place."""
    xy = (k[G_POS_P], k[G_POS_I], k[G_POS_D])
    z = (k[G_Z_P], k[G_Z_I], k[G_Z_D])
    lim = k[G_INT_POS]
    a0 = _pid(sp_pos[0] - pos[0], sp_vel[0] - vel[0], sp_acc[0], integ, 0, xy, lim, dt)
    a1 = _pid(sp_pos[1] - pos[1], sp_vel[1] - vel[1], sp_acc[1], integ, 1, xy, lim, dt)
    a2 = _pid(sp_pos[2] - pos[2], sp_vel[2] - vel[2], sp_acc[2], integ, 2, z, lim, dt)
    h = math.sqrt(a0 * a0 + a1 * a1)
    if h > k[G_MAX_ACC]:  # then h > 0 (the limit is validated non-negative)
        a0 *= k[G_MAX_ACC] / h
        a1 *= k[G_MAX_ACC] / h
    return mtv3(r_est, mass * a0, mass * a1, mass * (a2 - g))


@njit(cache=True)
def position_control(
    pos: FloatArray,
    vel: FloatArray,
    sp_pos: FloatArray,
    sp_vel: FloatArray,
    sp_acc: FloatArray,
    integ: FloatArray,
    k: FloatArray,
    mass: float,
    g: float,
    r_est: FloatArray,
    dt: float,
) -> FloatArray:
    """Body force command (without dither), N; ``integ`` (3) is updated in place."""
    return np.array(
        position_control_t(
            (pos[0], pos[1], pos[2]),
            (vel[0], vel[1], vel[2]),
            (sp_pos[0], sp_pos[1], sp_pos[2]),
            (sp_vel[0], sp_vel[1], sp_vel[2]),
            (sp_acc[0], sp_acc[1], sp_acc[2]),
            integ,
            k,
            mass,
            g,
            mat3(r_est),
            dt,
        )
    )


@njit(cache=True, error_model="numpy")
def attitude_control_t(
    e0: float,
    e1: float,
    e2: float,
    rates: tuple[float, float, float],
    integ: FloatArray,
    k: FloatArray,
    dt: float,
) -> tuple[float, float, float]:
    """:func:`attitude_control` on the attitude error (-roll, -pitch, wrapped yaw error)."""
    integ[0] = _clip(integ[0] + e0 * dt, k[G_INT_ATT])
    integ[1] = _clip(integ[1] + e1 * dt, k[G_INT_ATT])
    integ[2] = _clip(integ[2] + e2 * dt, k[G_INT_ATT])
    return (
        k[G_ATT_P] * e0 - k[G_ATT_D] * rates[0] + k[G_ATT_I] * integ[0],
        k[G_ATT_P] * e1 - k[G_ATT_D] * rates[1] + k[G_ATT_I] * integ[1],
        k[G_YAW_P] * e2 - k[G_YAW_D] * rates[2] + k[G_YAW_I] * integ[2],
    )


@njit(cache=True, error_model="numpy")
def yaw_error(yaw_sp: float, yaw: float) -> float:
    """yaw_sp - yaw wrapped to [-pi, pi], rad."""
    dy = yaw_sp - yaw
    return math.atan2(math.sin(dy), math.cos(dy))


@njit(cache=True)
def attitude_control(
    euler: FloatArray,
    rates: FloatArray,
    yaw_sp: float,
    integ: FloatArray,
    k: FloatArray,
    dt: float,
) -> FloatArray:
    """Body torque command, N m, for level roll/pitch and yaw ``yaw_sp``; ``integ`` in place."""
    e2 = yaw_error(yaw_sp, euler[2])
    return np.array(
        attitude_control_t(-euler[0], -euler[1], e2, (rates[0], rates[1], rates[2]), integ, k, dt)
    )

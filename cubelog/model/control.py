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
from numba import njit

from cubelog.model.params import ControllerParams
from cubelog.model.rotation import mattvec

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


@njit(cache=True)
def _clip(x: float, lim: float) -> float:
    if x > lim:
        return lim
    if x < -lim:
        return -lim
    return x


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
    acc = np.empty(3)
    for i in range(3):
        e = sp_pos[i] - pos[i]
        ev = sp_vel[i] - vel[i]
        integ[i] = _clip(integ[i] + e * dt, k[G_INT_POS])
        if i < 2:
            acc[i] = sp_acc[i] + k[G_POS_P] * e + k[G_POS_I] * integ[i] + k[G_POS_D] * ev
        else:
            acc[i] = sp_acc[i] + k[G_Z_P] * e + k[G_Z_I] * integ[i] + k[G_Z_D] * ev
    h = math.sqrt(acc[0] * acc[0] + acc[1] * acc[1])
    if h > k[G_MAX_ACC]:
        acc[0] *= k[G_MAX_ACC] / h
        acc[1] *= k[G_MAX_ACC] / h
    fw = np.empty(3)
    fw[0] = mass * acc[0]
    fw[1] = mass * acc[1]
    fw[2] = mass * (acc[2] - g)
    return mattvec(r_est, fw)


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
    e = np.empty(3)
    e[0] = -euler[0]
    e[1] = -euler[1]
    dy = yaw_sp - euler[2]
    e[2] = math.atan2(math.sin(dy), math.cos(dy))
    tau = np.empty(3)
    for i in range(3):
        integ[i] = _clip(integ[i] + e[i] * dt, k[G_INT_ATT])
    for i in range(2):
        tau[i] = k[G_ATT_P] * e[i] - k[G_ATT_D] * rates[i] + k[G_ATT_I] * integ[i]
    tau[2] = k[G_YAW_P] * e[2] - k[G_YAW_D] * rates[2] + k[G_YAW_I] * integ[2]
    return tau

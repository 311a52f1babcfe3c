"""The compiled closed-loop simulation: sensors, controllers, allocation, onboard ESC and plant.

One call of :func:`run` flies a whole scenario. The Python in :mod:`cubelog.sim.simulate` prepares
the inputs (setpoints, noise drawn from a seeded generator, constants) and names the outputs; the
loop itself never leaves compiled code.

Per control step k at t_k = k dt: sensors are sampled from the plant state (each at its own
stride; values are held between updates), the position and attitude controllers form the desired
wrench, the ESC dither is added to the force, the allocation uses the held measured servo angles
and the current estimate, the onboard ESC advances one sample, and the plant integrates
``n_sub`` physics substeps under the new commands.
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt
from numba import njit

from cubelog.model.allocation import allocate
from cubelog.model.control import attitude_control, position_control
from cubelog.model.esc import S_GAMMA, S_PHAT, S_V, esc_run, geometry_terms
from cubelog.model.plant import (
    X_ACC,
    X_DOMEGA,
    X_OMEGA,
    X_POS,
    X_QUAT,
    X_SERVO,
    X_THRUST,
    X_VEL,
    plant_step,
)
from cubelog.model.rotation import (
    euler_from_quat,
    mattvec,
    matvec,
    quat_from_euler,
    quat_to_rot,
)

FloatArray = npt.NDArray[np.float64]

# Output columns (one row per control step).
O_GYRO = 0
O_ACCEL = 3
O_ATT_Q = 6
O_POS = 10
O_SERVO_MEAS = 14
O_C1 = 16
O_C2 = 20
O_FDES = 22
O_TDES = 25
O_DITHER = 28
O_PHAT = 31
O_FLAGS = 34
O_TRUE_Q = 35
O_TRUE_POS = 39
O_TRUE_VEL = 42
O_SERVO_ACT = 45
O_THRUST_ACT = 47
O_EULER = 51
O_GAMMA = 54
O_V = 57
O_SIZE = 60

# Sensor constants.
N_ATT_STRIDE = 0
N_MOCAP_STRIDE = 1
N_SERVO_STRIDE = 2
N_SERVO_Q = 3
N_VEL_BETA = 4
N_CRASH_ANGLE = 5
N_GROUND_Z = 6
N_SIZE = 7

# Crash reasons.
CRASH_NONE = 0
CRASH_ATTITUDE = 1
CRASH_GROUND = 2


# Controller and sensor-hold state (carried between chunks of a run).
C_POS_INT = 0
C_ATT_INT = 3
C_ATT_EULER = 6
C_ATT_Q = 9
C_POS_MEAS = 13
C_POS_PREV = 16
C_VEL_EST = 19
C_SERVO_MEAS = 22
C_SIZE = 24


def initial_controller_state() -> FloatArray:
    """Controller state at rest, attitude estimate level."""
    cs = np.zeros(C_SIZE)
    cs[C_ATT_Q] = 1.0
    return cs


@njit(cache=True)
def run(
    k_start: int,
    k_stop: int,
    n_sub: int,
    dt: float,
    x: FloatArray,
    plant_k: FloatArray,
    inertia: FloatArray,
    inertia_inv: FloatArray,
    pc_true: FloatArray,
    geo: FloatArray,
    limits: FloatArray,
    gains: FloatArray,
    mass_nominal: float,
    esc_coef: FloatArray,
    esc_state: FloatArray,
    esc_active: npt.NDArray[np.bool_],
    dither: FloatArray,
    sp_pos: FloatArray,
    sp_vel: FloatArray,
    sp_acc: FloatArray,
    sp_yaw: FloatArray,
    sens: FloatArray,
    gyro_bias: FloatArray,
    accel_bias: FloatArray,
    n_gyro: FloatArray,
    n_accel: FloatArray,
    n_att: FloatArray,
    n_pos: FloatArray,
    cs: FloatArray,
    out: FloatArray,
) -> tuple[int, int]:
    """Fly control steps ``k_start`` to ``k_stop``; returns (next step, crash reason).

    The plant state ``x``, the estimator state ``esc_state`` and the controller state ``cs`` are
    updated in place, so a run can be split into chunks (for a progress bar).
    """
    g = plant_k[1]
    h = dt / n_sub
    att_stride = int(sens[N_ATT_STRIDE])
    mocap_stride = int(sens[N_MOCAP_STRIDE])
    servo_stride = int(sens[N_SERVO_STRIDE])
    quantum = sens[N_SERVO_Q]
    beta = sens[N_VEL_BETA]
    pos_int = cs[C_POS_INT : C_POS_INT + 3]
    att_int = cs[C_ATT_INT : C_ATT_INT + 3]
    att_euler = cs[C_ATT_EULER : C_ATT_EULER + 3]
    att_q = cs[C_ATT_Q : C_ATT_Q + 4]
    pos_meas = cs[C_POS_MEAS : C_POS_MEAS + 3]
    pos_prev = cs[C_POS_PREV : C_POS_PREV + 3]
    vel_est = cs[C_VEL_EST : C_VEL_EST + 3]
    servo_meas = cs[C_SERVO_MEAS : C_SERVO_MEAS + 2]
    gyro = np.empty(3)
    accel = np.empty(3)
    d = np.empty(3)
    gyro2 = np.empty((1, 3))
    d2 = np.empty((1, 3))
    tgeom2 = np.empty((1, 3))
    force2 = np.empty((1, 3))
    no_dw = np.zeros((1, 3))
    active1 = np.zeros(1, dtype=np.bool_)
    phat1 = np.empty((1, 3))
    none3 = np.empty((0, 3))
    r_off = -pc_true  # body origin relative to the CoM, body frame
    for k in range(k_start, k_stop):
        q = x[X_QUAT : X_QUAT + 4]
        r = quat_to_rot(q)
        euler = euler_from_quat(q)
        w = x[X_OMEGA : X_OMEGA + 3]
        dw = x[X_DOMEGA : X_DOMEGA + 3]
        origin = x[X_POS : X_POS + 3] + matvec(r, r_off)
        # Crash detection on the true state.
        if abs(euler[0]) > sens[N_CRASH_ANGLE] or abs(euler[1]) > sens[N_CRASH_ANGLE]:
            return k, CRASH_ATTITUDE
        if origin[2] >= sens[N_GROUND_Z]:
            return k, CRASH_GROUND
        # Sensors.
        # Specific force at the body origin: a_origin - g, in body axes.
        wr = np.cross(w, r_off)
        a_rel = np.cross(dw, r_off) + np.cross(w, wr)
        acc_w = x[X_ACC : X_ACC + 3].copy()
        acc_w[2] -= g
        sf = mattvec(r, acc_w) + a_rel
        for i in range(3):
            gyro[i] = w[i] + gyro_bias[i] + n_gyro[k, i]
            accel[i] = sf[i] + accel_bias[i] + n_accel[k, i]
        if k % att_stride == 0:
            for i in range(3):
                att_euler[i] = euler[i] + n_att[k, i]
            att_q[:] = quat_from_euler(att_euler[0], att_euler[1], att_euler[2])
        if k % mocap_stride == 0:
            for i in range(3):
                pos_prev[i] = pos_meas[i]
                pos_meas[i] = origin[i] + n_pos[k, i]
            if k > 0:
                for i in range(3):
                    raw = (pos_meas[i] - pos_prev[i]) / (mocap_stride * dt)
                    vel_est[i] += beta * (raw - vel_est[i])
        if k % servo_stride == 0:
            for i in range(2):
                servo_meas[i] = np.round(x[X_SERVO + i] / quantum) * quantum
        # Controllers.
        r_est = quat_to_rot(att_q)
        fb = position_control(
            pos_meas,
            vel_est,
            sp_pos[k],
            sp_vel[k],
            sp_acc[k],
            pos_int,
            gains,
            mass_nominal,
            g,
            r_est,
            dt,
        )
        tau = attitude_control(att_euler, gyro, sp_yaw[k], att_int, gains, dt)
        for i in range(3):
            d[i] = dither[k, i]
            fb[i] += d[i]
        phat = esc_state[S_PHAT : S_PHAT + 3].copy()
        c1, c2, flags = allocate(tau, fb, phat, servo_meas[0], servo_meas[1], geo, limits)
        for i in range(3):
            gyro2[0, i] = gyro[i]
            d2[0, i] = d[i]
        geometry_terms(c1, servo_meas[0], servo_meas[1], geo, tgeom2[0], force2[0])
        active1[0] = esc_active[k]
        esc_run(
            esc_state,
            esc_coef,
            gyro2,
            tgeom2,
            force2,
            d2,
            active1,
            no_dw,
            phat1,
            none3,
            none3,
            none3,
            1,
        )
        # Log this step.
        row = out[k]
        for i in range(3):
            row[O_GYRO + i] = gyro[i]
            row[O_ACCEL + i] = accel[i]
            row[O_POS + i] = pos_meas[i]
            row[O_FDES + i] = fb[i]
            row[O_TDES + i] = tau[i]
            row[O_DITHER + i] = d[i]
            row[O_PHAT + i] = esc_state[S_PHAT + i]
            row[O_TRUE_POS + i] = origin[i]
            row[O_TRUE_VEL + i] = x[X_VEL + i]
            row[O_EULER + i] = euler[i]
            row[O_GAMMA + i] = esc_state[S_GAMMA + i]
            row[O_V + i] = esc_state[S_V + i]
        for i in range(4):
            row[O_ATT_Q + i] = att_q[i]
            row[O_C1 + i] = c1[i]
            row[O_TRUE_Q + i] = q[i]
            row[O_THRUST_ACT + i] = x[X_THRUST + i]
        for i in range(2):
            row[O_SERVO_MEAS + i] = servo_meas[i]
            row[O_C2 + i] = c2[i]
            row[O_SERVO_ACT + i] = x[X_SERVO + i]
        row[O_FLAGS] = flags
        # Physics.
        for _ in range(n_sub):
            plant_step(x, c1, c2, h, plant_k, inertia, inertia_inv, pc_true, geo)
    return k_stop, CRASH_NONE

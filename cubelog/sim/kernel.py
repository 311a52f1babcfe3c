"""The compiled closed-loop simulation: sensors, controllers, allocation, onboard ESC and plant.

One call of :func:`run` flies a whole scenario. The Python in :mod:`cubelog.sim.simulate` prepares
the inputs (setpoints, noise drawn from a seeded generator, constants) and names the outputs; the
loop itself never leaves compiled code.

Per control step k at t_k = k dt: sensors are sampled from the plant state (each at its own
stride; values are held between updates), the position and attitude controllers form the desired
wrench, the ESC dither is added to the force, the allocation uses the held measured servo angles
and the current estimate, the onboard ESC advances one sample, and the plant integrates
``n_sub`` physics substeps under the new commands.

How the loop is written (measured with ``benchmarks/bench_sim.py`` and ablations of this loop):

- The small vector arithmetic goes through helpers that take and return tuples of floats
  (:mod:`cubelog.model.rotation`: ``rot_of_quat``, ``mv3``, ``mtv3``, ``cross3``; the geometry,
  control and allocation ``*_sc``/``*_t`` functions). numba compiles them into this module and
  LLVM inlines them, so they cost nothing; the array functions of the public API wrap the same
  helpers. Forcing numba-level ``inline="always"`` on ``plant_step`` and ``esc_run`` measured no
  different (within 5 %), so they stay ordinary calls.
- What a helper cannot do here: returning an array allocates (about 30 ns each, and there were
  some 25 per step), and each array argument of a call compiled with Python's error model costs
  an atomic reference count in and out; hence the tuples, the scratch arrays allocated once
  below, and numpy's error model on the loop's callees. The 4x4 solve keeps arrays (partial
  pivoting swaps rows), inlined into the allocation. The onboard ESC stays the one-sample
  ``esc_run`` shared with replay (so replay reproduces the onboard estimate to the last bit);
  its geometry terms come from ``geometry_terms_sc``, the body of replay's ``geometry_terms``,
  given the held servo angles' sines and cosines this loop already has (computing them again
  every step was up to a tenth of the step in an ablation).
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt

from cubelog.jit import njit
from cubelog.model.allocation import allocate_sc
from cubelog.model.control import attitude_control_t, position_control_t, yaw_error
from cubelog.model.esc import S_GAMMA, S_PHAT, S_V, esc_run, geometry_terms_sc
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
from cubelog.model.rotation import cross3, euler_of_quat, mtv3, mv3, quat_of_euler, rot_of_quat

FloatArray = npt.NDArray[np.float64]

# The onboard ESC step, compiled from the same source as the replay's esc_run but with numpy's
# error model: with Python's (numba's default), every division carries a ZeroDivisionError path,
# and that path keeps numba from dropping the reference counting of the 12 array arguments, which
# cost a fifth of the loop. Its divisors (dt, the stride 1) are never zero here. Not cached on its
# own (the cache index would not tell it from esc_run); it is compiled into :func:`run`. (With
# NUMBA_DISABLE_JIT, esc_run is the plain Python function.)
_esc_run = njit(error_model="numpy")(getattr(esc_run, "py_func", esc_run))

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
N_GYRO_SD = 7  # the noise inputs are standard normal draws, scaled here by these
N_ACCEL_SD = 8
N_ATT_SD = 9
N_POS_SD = 10
N_SIZE = 11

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


@njit(cache=True, error_model="numpy")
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
    crash_angle = sens[N_CRASH_ANGLE]
    ground_z = sens[N_GROUND_Z]
    gyro_sd, accel_sd = sens[N_GYRO_SD], sens[N_ACCEL_SD]
    att_sd, pos_sd = sens[N_ATT_SD], sens[N_POS_SD]
    pos_int = cs[C_POS_INT : C_POS_INT + 3]
    att_int = cs[C_ATT_INT : C_ATT_INT + 3]
    att_euler = cs[C_ATT_EULER : C_ATT_EULER + 3]
    att_q = cs[C_ATT_Q : C_ATT_Q + 4]
    pos_meas = cs[C_POS_MEAS : C_POS_MEAS + 3]
    pos_prev = cs[C_POS_PREV : C_POS_PREV + 3]
    vel_est = cs[C_VEL_EST : C_VEL_EST + 3]
    servo_meas = cs[C_SERVO_MEAS : C_SERVO_MEAS + 2]
    # Scratch arrays, allocated once: the loop below allocates nothing (the helpers it calls
    # return tuples), which is most of its speed.
    m4 = np.empty((4, 4))
    c1 = np.empty(4)
    c2 = np.empty(2)
    gyro2 = np.empty((1, 3))
    d2 = np.empty((1, 3))
    tgeom2 = np.empty((1, 3))
    force2 = np.empty((1, 3))
    no_dw = np.zeros((1, 3))
    active1 = np.zeros(1, dtype=np.bool_)
    phat1 = np.empty((1, 3))
    none3 = np.empty((0, 3))
    lims = (limits[0], limits[1], limits[2])
    ro0, ro1, ro2 = -pc_true[0], -pc_true[1], -pc_true[2]  # body origin from the CoM, body
    # Values that change only at a sensor's rate are derived again only when it updates.
    r_est = rot_of_quat(att_q[0], att_q[1], att_q[2], att_q[3])
    servo_sc = _sin_cos2(servo_meas[0], servo_meas[1])
    # Phases of the sensor strides (k % stride, counted: an integer division per sensor and step
    # was a sixth of the loop's time).
    ph_att = k_start % att_stride
    ph_mocap = k_start % mocap_stride
    ph_servo = k_start % servo_stride
    for k in range(k_start, k_stop):
        q0, q1, q2, q3 = x[X_QUAT], x[X_QUAT + 1], x[X_QUAT + 2], x[X_QUAT + 3]
        r = rot_of_quat(q0, q1, q2, q3)
        euler = euler_of_quat(q0, q1, q2, q3)
        w0, w1, w2 = x[X_OMEGA], x[X_OMEGA + 1], x[X_OMEGA + 2]
        ro = mv3(r, ro0, ro1, ro2)
        origin = (x[X_POS] + ro[0], x[X_POS + 1] + ro[1], x[X_POS + 2] + ro[2])
        # Crash detection on the true state.
        if abs(euler[0]) > crash_angle or abs(euler[1]) > crash_angle:
            return k, CRASH_ATTITUDE
        if origin[2] >= ground_z:
            return k, CRASH_GROUND
        # Sensors.
        # Specific force at the body origin: a_origin - g, in body axes.
        wr = cross3(w0, w1, w2, ro0, ro1, ro2)
        a1 = cross3(x[X_DOMEGA], x[X_DOMEGA + 1], x[X_DOMEGA + 2], ro0, ro1, ro2)
        a2 = cross3(w0, w1, w2, wr[0], wr[1], wr[2])
        sf = mtv3(r, x[X_ACC], x[X_ACC + 1], x[X_ACC + 2] - g)
        gyro = (
            w0 + gyro_bias[0] + n_gyro[k, 0] * gyro_sd,
            w1 + gyro_bias[1] + n_gyro[k, 1] * gyro_sd,
            w2 + gyro_bias[2] + n_gyro[k, 2] * gyro_sd,
        )
        accel = (
            sf[0] + (a1[0] + a2[0]) + accel_bias[0] + n_accel[k, 0] * accel_sd,
            sf[1] + (a1[1] + a2[1]) + accel_bias[1] + n_accel[k, 1] * accel_sd,
            sf[2] + (a1[2] + a2[2]) + accel_bias[2] + n_accel[k, 2] * accel_sd,
        )
        if ph_att == 0:
            for i in range(3):
                att_euler[i] = euler[i] + n_att[k, i] * att_sd
            aq = quat_of_euler(att_euler[0], att_euler[1], att_euler[2])
            for i in range(4):
                att_q[i] = aq[i]
            r_est = rot_of_quat(aq[0], aq[1], aq[2], aq[3])
        if ph_mocap == 0:
            for i in range(3):
                pos_prev[i] = pos_meas[i]
                pos_meas[i] = origin[i] + n_pos[k, i] * pos_sd
            if k > 0:
                for i in range(3):
                    raw = (pos_meas[i] - pos_prev[i]) / (mocap_stride * dt)
                    vel_est[i] += beta * (raw - vel_est[i])
        if ph_servo == 0:
            for i in range(2):
                servo_meas[i] = np.round(x[X_SERVO + i] / quantum) * quantum
            servo_sc = _sin_cos2(servo_meas[0], servo_meas[1])
        ph_att = ph_att + 1 if ph_att + 1 < att_stride else 0
        ph_mocap = ph_mocap + 1 if ph_mocap + 1 < mocap_stride else 0
        ph_servo = ph_servo + 1 if ph_servo + 1 < servo_stride else 0
        # Controllers.
        f = position_control_t(
            (pos_meas[0], pos_meas[1], pos_meas[2]),
            (vel_est[0], vel_est[1], vel_est[2]),
            (sp_pos[k, 0], sp_pos[k, 1], sp_pos[k, 2]),
            (sp_vel[k, 0], sp_vel[k, 1], sp_vel[k, 2]),
            (sp_acc[k, 0], sp_acc[k, 1], sp_acc[k, 2]),
            pos_int,
            gains,
            mass_nominal,
            g,
            r_est,
            dt,
        )
        tau = attitude_control_t(
            -att_euler[0],
            -att_euler[1],
            yaw_error(sp_yaw[k], att_euler[2]),
            gyro,
            att_int,
            gains,
            dt,
        )
        d = (dither[k, 0], dither[k, 1], dither[k, 2])
        fb = (f[0] + d[0], f[1] + d[1], f[2] + d[2])
        phat = (esc_state[S_PHAT], esc_state[S_PHAT + 1], esc_state[S_PHAT + 2])
        c2[0], c2[1], flags = allocate_sc(tau, fb, phat, servo_sc, geo, lims, m4, c1)
        for i in range(3):
            gyro2[0, i] = gyro[i]
            d2[0, i] = d[i]
        geometry_terms_sc(
            c1, servo_sc[0], servo_sc[1], servo_sc[2], servo_sc[3], geo, tgeom2[0], force2[0]
        )
        active1[0] = esc_active[k]
        _esc_run(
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
            row[O_THRUST_ACT + i] = x[X_THRUST + i]
        row[O_TRUE_Q] = q0
        row[O_TRUE_Q + 1] = q1
        row[O_TRUE_Q + 2] = q2
        row[O_TRUE_Q + 3] = q3
        for i in range(2):
            row[O_SERVO_MEAS + i] = servo_meas[i]
            row[O_C2 + i] = c2[i]
            row[O_SERVO_ACT + i] = x[X_SERVO + i]
        row[O_FLAGS] = flags
        # Physics.
        for _ in range(n_sub):
            plant_step(x, c1, c2, h, plant_k, inertia, inertia_inv, pc_true, geo)
    return k_stop, CRASH_NONE


@njit(cache=True, error_model="numpy")
def _sin_cos2(a: float, b: float) -> tuple[float, float, float, float]:
    """(sin a, cos a, sin b, cos b)."""
    return np.sin(a), np.cos(a), np.sin(b), np.cos(b)

"""The compiled closed loop of a fixed-rotor multirotor (a standard quad, hexa or octa).

One call of :func:`run_multirotor` flies control steps ``k_start`` to ``k_stop``; the Python in
:mod:`cubelog.sim.multirotor` prepares the inputs (the vehicle's geometry and mixer, setpoints,
seeded noise) and names the outputs. Per control step:

- sensors from the true state: gyro (bias and noise), the specific force at the body origin,
  the attitude (Euler angles with noise, at the attitude rate), the position of the body origin
  (noise, at the mocap rate) and a filtered velocity from its differences;
- the position PID gives the desired world force m (a_sp + Kp e + Kd e_v + Ki int e - g), the
  thrust is its projection on the current thrust axis, the desired attitude aligns that axis
  with it at the yaw setpoint;
- the attitude PID on the rotation error e_R = vee(R_d' R - R' R_d) / 2 (per-axis gains from the
  inertia, integral action to hold a CoM offset's torque);
- the mixer: thrusts = pinv(A) [tau; T] (A the vehicle's torque about the nominal CoM and
  thrust per unit rotor thrust), clipped to the rotor limits;
- the plant: rotor first-order lag, rigid body about the TRUE CoM (torque sum_i
  ((r_i - p_c) x u_i + spin_i km_i u_i) F_i), semi-implicit Euler, exact quaternion update.
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt

from cubelog.jit import njit
from cubelog.model.rotation import (
    euler_from_quat,
    mattvec,
    matvec,
    quat_from_euler,
    quat_integrate,
    quat_to_rot,
)

FloatArray = npt.NDArray[np.float64]

# State vector: CoM position (world NED), velocity, quaternion, body rates, last world
# acceleration, last angular acceleration, then the N rotor thrusts.
X_POS = 0
X_VEL = 3
X_QUAT = 6
X_OMEGA = 10
X_ACC = 13
X_DOMEGA = 16
X_THRUST = 19

# Output columns; the N thrust commands start at O_CMD.
O_GYRO = 0
O_ACCEL = 3
O_ATT_Q = 6
O_POS = 10
O_FDES = 13
O_TDES = 16
O_EULER = 19
O_TRUE_POS = 22
O_CMD = 25

# Gains vector.
G_KP = 0  # 3, position, 1/s^2
G_KD = 3  # 3, 1/s
G_KI = 6  # 3, 1/s^3
G_KR = 9  # 3, attitude, N m/rad
G_KW = 12  # 3, N m s/rad
G_KIA = 15  # 3, N m/(rad s)
G_INT_LIM = 18  # position integrator limit, m s
G_SIZE = 19

# Controller state.
C_POS_INT = 0
C_ATT_INT = 3
C_ATT_EULER = 6
C_ATT_Q = 9
C_POS_MEAS = 13
C_POS_PREV = 16
C_VEL_EST = 19
C_SIZE = 22

# Sensor constants.
N_ATT_STRIDE = 0
N_MOCAP_STRIDE = 1
N_VEL_BETA = 2
N_CRASH_ANGLE = 3
N_GROUND_Z = 4
N_SIZE = 5

CRASH_NONE = 0
CRASH_ATTITUDE = 1
CRASH_GROUND = 2


@njit(cache=True)
def attitude_error(r_des: FloatArray, r: FloatArray, out: FloatArray) -> None:
    """e_R = vee(R_d' R - R' R_d) / 2 into ``out`` (3,)."""
    e = r_des.T @ r - r.T @ r_des
    out[0] = 0.5 * e[2, 1]
    out[1] = 0.5 * e[0, 2]
    out[2] = 0.5 * e[1, 0]


@njit(cache=True)
def desired_rotation(force_w: FloatArray, axis_b: FloatArray, yaw: float) -> FloatArray:
    """The rotation that points the body thrust direction ``axis_b`` (unit, body) along the
    world force ``force_w``, at heading ``yaw`` (for ``axis_b`` = -z: the usual geometric
    construction b3 = -f/|f|, b2 = b3 x b1c / |.|, b1 = b2 x b3)."""
    n = np.sqrt(force_w[0] ** 2 + force_w[1] ** 2 + force_w[2] ** 2)
    b3 = np.empty(3)
    if n < 1e-9:
        b3[0], b3[1], b3[2] = 0.0, 0.0, 1.0
    else:
        for i in range(3):
            b3[i] = -force_w[i] / n
    b1c = np.array([np.cos(yaw), np.sin(yaw), 0.0])
    b2 = np.cross(b3, b1c)
    b2 /= np.sqrt(b2[0] ** 2 + b2[1] ** 2 + b2[2] ** 2)
    b1 = np.cross(b2, b3)
    rd = np.empty((3, 3))
    for i in range(3):
        rd[i, 0] = b1[i]
        rd[i, 1] = b2[i]
        rd[i, 2] = b3[i]
    return rd


@njit(cache=True)
def run_multirotor(
    k_start: int,
    k_stop: int,
    n_sub: int,
    dt: float,
    x: FloatArray,
    mass_true: float,
    mass_nominal: float,
    g: float,
    inertia: FloatArray,
    inertia_inv: FloatArray,
    pc_true: FloatArray,
    positions: FloatArray,
    directions: FloatArray,
    yaw_moment: FloatArray,
    mixer: FloatArray,
    thrust_min: float,
    thrust_max: float,
    rotor_alpha: float,
    gains: FloatArray,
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

    ``x`` and ``cs`` are updated in place (a run can be split into chunks). ``directions``
    (N, 3) are the fixed thrust directions, ``yaw_moment`` (N,) spin * km, ``mixer`` (N, 4)
    maps [tau_x, tau_y, tau_z, T] to rotor thrusts, ``rotor_alpha`` is the rotor lag's gain
    per physics substep.
    """
    nr = positions.shape[0]
    h = dt / n_sub
    att_stride = int(sens[N_ATT_STRIDE])
    mocap_stride = int(sens[N_MOCAP_STRIDE])
    beta = sens[N_VEL_BETA]
    # the common thrust direction in the body (mean of the unit directions)
    axis_b = np.zeros(3)
    for i in range(nr):
        for j in range(3):
            axis_b[j] += directions[i, j]
    axis_b /= np.sqrt(axis_b[0] ** 2 + axis_b[1] ** 2 + axis_b[2] ** 2)
    pos_int = cs[C_POS_INT : C_POS_INT + 3]
    att_int = cs[C_ATT_INT : C_ATT_INT + 3]
    att_euler = cs[C_ATT_EULER : C_ATT_EULER + 3]
    att_q = cs[C_ATT_Q : C_ATT_Q + 4]
    pos_meas = cs[C_POS_MEAS : C_POS_MEAS + 3]
    pos_prev = cs[C_POS_PREV : C_POS_PREV + 3]
    vel_est = cs[C_VEL_EST : C_VEL_EST + 3]
    gyro = np.empty(3)
    accel = np.empty(3)
    force_w = np.empty(3)
    e_r = np.empty(3)
    tau = np.empty(3)
    wrench = np.empty(4)
    cmd = np.empty(nr)
    lever = np.empty((nr, 3))
    for i in range(nr):
        for j in range(3):
            lever[i, j] = positions[i, j] - pc_true[j]
    r_off = -pc_true
    lim = gains[G_INT_LIM]
    for k in range(k_start, k_stop):
        q = x[X_QUAT : X_QUAT + 4]
        r = quat_to_rot(q)
        euler = euler_from_quat(q)
        w = x[X_OMEGA : X_OMEGA + 3]
        dw = x[X_DOMEGA : X_DOMEGA + 3]
        origin = x[X_POS : X_POS + 3] + matvec(r, r_off)
        if abs(euler[0]) > sens[N_CRASH_ANGLE] or abs(euler[1]) > sens[N_CRASH_ANGLE]:
            return k, CRASH_ATTITUDE
        if origin[2] >= sens[N_GROUND_Z]:
            return k, CRASH_GROUND
        # sensors: specific force at the body origin, in body axes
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
        # position control: the desired world force
        for i in range(3):
            e = sp_pos[k, i] - pos_meas[i]
            pos_int[i] = min(max(pos_int[i] + e * dt, -lim), lim)
            a = (
                sp_acc[k, i]
                + gains[G_KP + i] * e
                + gains[G_KD + i] * (sp_vel[k, i] - vel_est[i])
                + gains[G_KI + i] * pos_int[i]
            )
            force_w[i] = mass_nominal * a
        force_w[2] -= mass_nominal * g
        r_est = quat_to_rot(att_q)
        thrust_dir_w = matvec(r_est, axis_b)
        t_mag = force_w[0] * thrust_dir_w[0] + force_w[1] * thrust_dir_w[1]
        t_mag += force_w[2] * thrust_dir_w[2]
        t_mag = max(t_mag, 0.0)
        # attitude control
        rd = desired_rotation(force_w, axis_b, sp_yaw[k])
        attitude_error(rd, r_est, e_r)
        for i in range(3):
            att_int[i] += e_r[i] * dt
            tau[i] = -gains[G_KR + i] * e_r[i] - gains[G_KW + i] * gyro[i]
            tau[i] -= gains[G_KIA + i] * att_int[i]
        # mixer
        wrench[0] = tau[0]
        wrench[1] = tau[1]
        wrench[2] = tau[2]
        wrench[3] = t_mag
        for i in range(nr):
            c = 0.0
            for j in range(4):
                c += mixer[i, j] * wrench[j]
            cmd[i] = min(max(c, thrust_min), thrust_max)
        row = out[k]
        for i in range(3):
            row[O_GYRO + i] = gyro[i]
            row[O_ACCEL + i] = accel[i]
            row[O_POS + i] = pos_meas[i]
            row[O_FDES + i] = t_mag * axis_b[i]
            row[O_TDES + i] = tau[i]
            row[O_EULER + i] = euler[i]
            row[O_TRUE_POS + i] = origin[i]
        for i in range(4):
            row[O_ATT_Q + i] = att_q[i]
        for i in range(nr):
            row[O_CMD + i] = cmd[i]
        # physics about the true CoM
        for _ in range(n_sub):
            f_b = np.zeros(3)
            t_b = np.zeros(3)
            for i in range(nr):
                x[X_THRUST + i] += rotor_alpha * (cmd[i] - x[X_THRUST + i])
                fi = x[X_THRUST + i]
                u0, u1, u2 = directions[i, 0], directions[i, 1], directions[i, 2]
                l0, l1, l2 = lever[i, 0], lever[i, 1], lever[i, 2]
                f_b[0] += u0 * fi
                f_b[1] += u1 * fi
                f_b[2] += u2 * fi
                c = yaw_moment[i]
                t_b[0] += (l1 * u2 - l2 * u1 + c * u0) * fi
                t_b[1] += (l2 * u0 - l0 * u2 + c * u1) * fi
                t_b[2] += (l0 * u1 - l1 * u0 + c * u2) * fi
            w = x[X_OMEGA : X_OMEGA + 3]
            jw = inertia @ w
            dwn = inertia_inv @ (t_b - np.cross(w, jw))
            for i in range(3):
                x[X_DOMEGA + i] = dwn[i]
                x[X_OMEGA + i] += dwn[i] * h
            x[X_QUAT : X_QUAT + 4] = quat_integrate(
                x[X_QUAT : X_QUAT + 4], x[X_OMEGA : X_OMEGA + 3], h
            )
            rr = quat_to_rot(x[X_QUAT : X_QUAT + 4])
            acc = matvec(rr, f_b) / mass_true
            acc[2] += g
            for i in range(3):
                x[X_ACC + i] = acc[i]
                x[X_VEL + i] += acc[i] * h
                x[X_POS + i] += x[X_VEL + i] * h
    return k_stop, CRASH_NONE

"""The plant: 6-DOF rigid body about the true CoM (Eq. 4) with rotor and servo dynamics.

State vector layout (``X_*``): CoM position (world NED), CoM velocity, quaternion (body FRD to
world NED), body rates, actual thrusts, actual servo angles, and the last linear (world) and angular
(body) accelerations, which the accelerometer model needs.

- Rotors: first-order lag toward the (already bounded) thrust command; the force of thruster i
  is the rotor state times its true gain ``thrust_scale * thrust_gains[i]``.
- Servos: first-order lag with a rate limit and the hard +-0.3 rad stop, on the encoder angle;
  the thrusters tilt by the encoder angle plus the true servo offset.
- Rigid body: m a = R F + m g; J w_dot = T + T_bias - w x J w, T about the true CoM (Eq. 6 with
  p_c true), T_bias the unmodelled constant torque.

The true lags, gains, offsets and torque come from :class:`cubelog.model.params.PlantErrors`
(neutral by default: the plant is the model).
  Integrated with semi-implicit Euler and an exact quaternion update at the physics rate.
"""

from __future__ import annotations

import math

import numpy as np
import numpy.typing as npt

from cubelog.jit import njit
from cubelog.model.geometry import m_tau_sc, net_force_sc
from cubelog.model.params import PlantErrors, VehicleParams
from cubelog.model.rotation import cross3, mat3, mv3, quat_integrate_t, rot_of_quat

FloatArray = npt.NDArray[np.float64]

X_POS = 0
X_VEL = 3
X_QUAT = 6
X_OMEGA = 10
X_THRUST = 13
X_SERVO = 17
X_ACC = 19
X_DOMEGA = 22
X_SIZE = 25

# Plant constants vector.
V_MASS = 0
V_G = 1
V_ROTOR_K = 2
V_SERVO_TAU = 3
V_SERVO_RATE = 4
V_SERVO_LIMIT = 5
V_GAIN = 6  # 4 true thrust gains
V_TORQUE_BIAS = 10  # 3, N m body
V_SERVO_OFFSET = 13  # 2, rad
V_SIZE = 15


def plant_constants(
    vehicle: VehicleParams, true_mass: float, h: float, errors: PlantErrors | None = None
) -> FloatArray:
    """Plant constants for :func:`plant_step` at physics step ``h``.

    Args:
        vehicle: The model's vehicle parameters.
        true_mass: True mass, kg.
        h: Physics step, s.
        errors: How the true plant differs from the model (default: not at all).

    Returns:
        The constants vector (``V_*`` layout).
    """
    e = errors if errors is not None else PlantErrors()
    v = np.zeros(V_SIZE)
    v[V_MASS] = true_mass
    v[V_G] = vehicle.g
    v[V_ROTOR_K] = 1.0 - math.exp(-h / (vehicle.rotor_tau * e.rotor_tau_scale))
    v[V_SERVO_TAU] = vehicle.servo_tau * e.servo_tau_scale
    v[V_SERVO_RATE] = vehicle.servo_rate
    v[V_SERVO_LIMIT] = vehicle.servo_limit
    v[V_GAIN : V_GAIN + 4] = [vehicle.thrust_scale * g for g in e.thrust_gains]
    v[V_TORQUE_BIAS : V_TORQUE_BIAS + 3] = e.torque_bias
    v[V_SERVO_OFFSET : V_SERVO_OFFSET + 2] = e.servo_offset
    return v


@njit(cache=True, error_model="numpy")
def servo_step(th: float, cmd: float, h: float, tau: float, rate: float, lim: float) -> float:
    """One servo angle after ``h`` seconds towards ``cmd``: first-order lag ``tau``, rate
    limit ``rate``, hard stops at +-``lim``."""
    thd = (cmd - th) / tau
    if thd > rate:
        thd = rate
    elif thd < -rate:
        thd = -rate
    th += thd * h
    if th > lim:
        th = lim
    elif th < -lim:
        th = -lim
    return th


@njit(cache=True, error_model="numpy")
def servo_response(
    cmd: FloatArray, dts: FloatArray, tau: float, rate: float, lim: float
) -> FloatArray:
    """Servo angles (n, k) of commands ``cmd`` (n, k), the step before sample ``i`` lasting
    ``dts[i]`` s, from the first command (:func:`servo_step`, as in :func:`plant_step`)."""
    out = np.empty_like(cmd)
    for j in range(cmd.shape[1]):
        th = cmd[0, j]
        for i in range(cmd.shape[0]):
            th = servo_step(th, cmd[i, j], dts[i], tau, rate, lim)
            out[i, j] = th
    return out


@njit(cache=True, error_model="numpy")
def plant_step(
    x: FloatArray,
    c1_cmd: FloatArray,
    c2_cmd: FloatArray,
    h: float,
    v: FloatArray,
    inertia: FloatArray,
    inertia_inv: FloatArray,
    pc: FloatArray,
    geo: FloatArray,
) -> None:
    """Advance the plant state ``x`` by ``h`` seconds in place.

    Compiled with numpy's error model (a division by zero gives inf, not ZeroDivisionError): its
    divisors, the servo lag and the mass, are validated positive by the scenario, and without
    the exception path numba drops the reference counting of the array arguments.
    """
    k = v[V_ROTOR_K]
    for i in range(4):
        x[X_THRUST + i] += (c1_cmd[i] - x[X_THRUST + i]) * k
    for i in range(2):
        x[X_SERVO + i] = servo_step(
            x[X_SERVO + i], c2_cmd[i], h, v[V_SERVO_TAU], v[V_SERVO_RATE], v[V_SERVO_LIMIT]
        )
    # No array is allocated below: the helpers return tuples (see cubelog.model.rotation).
    t0 = x[X_THRUST] * v[V_GAIN]
    t1 = x[X_THRUST + 1] * v[V_GAIN + 1]
    t2 = x[X_THRUST + 2] * v[V_GAIN + 2]
    t3 = x[X_THRUST + 3] * v[V_GAIN + 3]
    th1 = x[X_SERVO] + v[V_SERVO_OFFSET]
    th2 = x[X_SERVO + 1] + v[V_SERVO_OFFSET + 1]
    s1, c1, s2, c2 = np.sin(th1), np.cos(th1), np.sin(th2), np.cos(th2)
    fb = net_force_sc(t0, t1, t2, t3, s1, c1, s2, c2)
    m = m_tau_sc(pc[0], pc[1], pc[2], s1, c1, s2, c2, geo)
    tq0 = 0.0 + m[0] * t0 + m[1] * t1 + m[2] * t2 + m[3] * t3 + v[V_TORQUE_BIAS]
    tq1 = 0.0 + m[4] * t0 + m[5] * t1 + m[6] * t2 + m[7] * t3 + v[V_TORQUE_BIAS + 1]
    tq2 = 0.0 + m[8] * t0 + m[9] * t1 + m[10] * t2 + m[11] * t3 + v[V_TORQUE_BIAS + 2]
    q0, q1, q2, q3 = x[X_QUAT], x[X_QUAT + 1], x[X_QUAT + 2], x[X_QUAT + 3]
    r = rot_of_quat(q0, q1, q2, q3)
    w0, w1, w2 = x[X_OMEGA], x[X_OMEGA + 1], x[X_OMEGA + 2]
    jw = mv3(mat3(inertia), w0, w1, w2)
    gyro_term = cross3(w0, w1, w2, jw[0], jw[1], jw[2])
    dw = mv3(mat3(inertia_inv), tq0 - gyro_term[0], tq1 - gyro_term[1], tq2 - gyro_term[2])
    mass = v[V_MASS]
    af = mv3(r, fb[0], fb[1], fb[2])
    acc = (af[0] / mass, af[1] / mass, af[2] / mass + v[V_G])
    for i in range(3):
        x[X_VEL + i] += acc[i] * h
        x[X_POS + i] += x[X_VEL + i] * h
        x[X_OMEGA + i] += dw[i] * h
        x[X_ACC + i] = acc[i]
        x[X_DOMEGA + i] = dw[i]
    qn = quat_integrate_t(q0, q1, q2, q3, x[X_OMEGA], x[X_OMEGA + 1], x[X_OMEGA + 2], h)
    x[X_QUAT] = qn[0]
    x[X_QUAT + 1] = qn[1]
    x[X_QUAT + 2] = qn[2]
    x[X_QUAT + 3] = qn[3]

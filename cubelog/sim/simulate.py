"""Run a scenario through the compiled closed loop and collect the result.

:func:`simulate` prepares everything the kernel needs (true mass properties, setpoints, dither
schedule, seeded noise), runs :func:`cubelog.sim.kernel.run` in chunks (so a progress bar can
follow) and returns a :class:`SimResult` with the per-step arrays and the summary.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from itertools import pairwise
from typing import Any

import numpy as np
import numpy.typing as npt

from cubelog.model.allocation import SERVO_SAT, allocate_settled, limits_array
from cubelog.model.control import gains_array
from cubelog.model.esc import coefficients, initial_state
from cubelog.model.geometry import geo_array
from cubelog.model.plant import X_POS, X_QUAT, X_SERVO, X_SIZE, X_THRUST, plant_constants
from cubelog.sim import kernel as K
from cubelog.sim.scenario import Scenario, true_bare_inertia

FloatArray = npt.NDArray[np.float64]


@dataclass(frozen=True)
class MassProperties:
    """True mass, CoM (body, m) and inertia about the CoM (kg m^2) of vehicle plus payload."""

    mass: float
    com: FloatArray
    inertia: FloatArray


def mass_properties(scenario: Scenario) -> MassProperties:
    """Combine the bare vehicle and the point-mass payload (parallel-axis theorem).

    The bare vehicle's inertia is the TRUE one (``vehicle.inertia`` with the scenario's
    ``plant_errors`` inertia scale and products).
    """
    v = scenario.params.vehicle
    mb, mp = v.bare_mass, scenario.payload.mass
    cb = np.array(v.bare_com, float)
    pp = np.array(scenario.payload.position, float)
    m = mb + mp
    pc = (mb * cb + mp * pp) / m
    inertia = true_bare_inertia(scenario)
    for mass, pos in ((mb, cb), (mp, pp)):
        r = pos - pc
        inertia = inertia + mass * (np.dot(r, r) * np.eye(3) - np.outer(r, r))
    return MassProperties(m, pc, inertia)


def _window(t: FloatArray, start: float, stop: float) -> slice:
    """The steps with ``start <= t < stop`` of the increasing times ``t``, as a slice (the same
    rows as the boolean mask, without a pass over every step)."""
    return slice(
        int(np.searchsorted(t, start, side="left")), int(np.searchsorted(t, stop, side="left"))
    )


def min_jerk_setpoints(
    scenario: Scenario, t: FloatArray
) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
    """Position, velocity, acceleration (N, 3) and yaw (N) setpoints at increasing times ``t``."""
    wps = scenario.waypoints
    n = len(t)
    pos = np.empty((n, 3))
    vel = np.zeros((n, 3))
    acc = np.zeros((n, 3))
    yaw = np.empty(n)
    pos[:] = wps[0].position
    yaw[:] = wps[0].yaw
    for a, b in pairwise(wps):
        seg = _window(t, a.time, b.time)  # t >= a.time and t < b.time (t increases)
        if seg.start >= seg.stop:
            continue
        big_t = b.time - a.time
        s = (t[seg] - a.time) / big_t
        f = 10 * s**3 - 15 * s**4 + 6 * s**5
        fd = (30 * s**2 - 60 * s**3 + 30 * s**4) / big_t
        fdd = (60 * s - 180 * s**2 + 120 * s**3) / big_t**2
        dp = np.subtract(b.position, a.position)
        pos[seg] = np.asarray(a.position) + np.outer(f, dp)
        vel[seg] = np.outer(fd, dp)
        acc[seg] = np.outer(fdd, dp)
        yaw[seg] = a.yaw + f * (b.yaw - a.yaw)
    last = wps[-1]
    after = _window(t, last.time, np.inf)
    pos[after] = last.position
    yaw[after] = last.yaw
    return pos, vel, acc, yaw


@dataclass
class SimResult:
    """A finished simulation.

    Attributes:
        scenario: What was flown.
        mass: True mass properties.
        dt_ns: Control period, ns. Step k is at ``scenario.start_time_ns + k * dt_ns``.
        steps: Steps flown (fewer than planned after a crash).
        crash_reason: 0 none, 1 attitude beyond ``crash_angle``, 2 ground.
        out: (steps, kernel.O_SIZE) per-step values; see the ``O_*`` columns in the kernel.
        setpoint_pos, setpoint_yaw: The setpoints of each step.
        imu_stamp_error_ns: Random error of each logged IMU timestamp, ns (None without
            ``plant_errors.imu_time_jitter``); the constant ``imu_time_offset`` comes on top.
    """

    scenario: Scenario
    mass: MassProperties
    dt_ns: int
    steps: int
    crash_reason: int
    out: FloatArray
    setpoint_pos: FloatArray
    setpoint_yaw: FloatArray
    imu_stamp_error_ns: npt.NDArray[np.int64] | None = None

    @property
    def crashed(self) -> bool:
        """Whether the flight ended in a crash."""
        return self.crash_reason != K.CRASH_NONE

    @property
    def time_s(self) -> FloatArray:
        """Time of each step, s since the start."""
        return np.arange(self.steps, dtype=np.float64) * (self.dt_ns * 1e-9)

    @property
    def time_ns(self) -> npt.NDArray[np.int64]:
        """Absolute time of each step, ns since the Unix epoch."""
        return self.scenario.start_time_ns + np.arange(self.steps, dtype=np.int64) * self.dt_ns

    def col(self, start: int, width: int = 1) -> FloatArray:
        """Columns ``start:start+width`` of the per-step output."""
        return self.out[:, start : start + width]

    def summary(self) -> dict[str, Any]:
        """The numbers ``cubelog simulate`` prints (see its ``--json`` keys)."""
        sc = self.scenario
        t = self.time_s
        dt = self.dt_ns * 1e-9
        window = t >= (sc.translation_start if sc.translation_start is not None else 10.0)
        euler = self.col(K.O_EULER, 3)
        if self.steps and window.any():
            max_roll = float(np.max(np.abs(euler[window, 0])))
            max_pitch = float(np.max(np.abs(euler[window, 1])))
        elif self.steps:
            max_roll = float(np.max(np.abs(euler[:, 0])))
            max_pitch = float(np.max(np.abs(euler[:, 1])))
        else:
            max_roll = max_pitch = 0.0
        flags = self.out[:, K.O_FLAGS].astype(np.int64)
        sat = float(np.count_nonzero(flags & SERVO_SAT) * dt)
        phat = self.col(K.O_PHAT, 3)
        est = phat[-1] if self.steps else np.array(sc.params.esc.p0)
        return {
            "scenario": sc.name,
            "esc": sc.esc,
            "duration_s": round(self.steps * dt, 9),
            "crashed": self.crashed,
            "crash_reason": {0: None, 1: "attitude", 2: "ground"}[self.crash_reason],
            "com_true": [float(x) for x in self.mass.com],
            "com_est_final": [float(x) for x in est],
            "max_abs_roll_rad": max_roll,
            "max_abs_pitch_rad": max_pitch,
            "servo_saturated_s": sat,
        }


def simulate(
    scenario: Scenario, progress: Callable[[int, int], None] | None = None, chunk_s: float = 5.0
) -> SimResult:
    """Fly a scenario.

    Args:
        scenario: The scenario (validated by the caller or here).
        progress: Called as ``progress(steps_done, steps_total)`` after each chunk.
        chunk_s: Simulated seconds per kernel call.

    Returns:
        The result, cut at the crash if there was one.
    """
    scenario.validate()
    p = scenario.params
    rates = scenario.rates
    n = scenario.n_steps
    dt_ns = round(1e9 / rates.control)
    dt = dt_ns * 1e-9
    t = np.arange(n, dtype=np.float64) * dt
    mp = mass_properties(scenario)
    geo = geo_array(p.vehicle)
    h = dt / rates.physics_substeps
    errors = scenario.plant_errors
    plant_k = plant_constants(p.vehicle, mp.mass, h, errors)
    sp_pos, sp_vel, sp_acc, sp_yaw = min_jerk_setpoints(scenario, t)

    esc_active = np.zeros(n, dtype=np.bool_)
    dither = np.zeros((n, 3))
    if scenario.esc == "on":
        stop = scenario.esc_stop if scenario.esc_stop is not None else np.inf
        on = _window(t, scenario.esc_start, stop)
        esc_active[on] = True
        tau = t[on] - scenario.esc_start
        d1 = p.esc.a1 * np.sin(p.esc.w1 * tau)
        d2 = p.esc.a2 * np.sin(p.esc.w2 * tau)
        dither[on, 0] = d1
        dither[on, 1] = d1
        dither[on, 2] = d2

    rng = np.random.default_rng(scenario.seed)
    s = p.sensors
    # One draw for the four sensors (the same stream, in the same order, as four draws); the
    # kernel scales each sample by its sensor's noise as it reads it (the same product as
    # scaling the blocks here, without four passes over them).
    noise = rng.standard_normal((4, n, 3))
    n_gyro, n_accel, n_att, n_pos = noise
    stamp_err: npt.NDArray[np.int64] | None = None
    if errors.imu_time_jitter > 0:  # drawn last: the other draws do not depend on it
        lim = 0.45 * dt
        jit = np.clip(rng.standard_normal(n) * errors.imu_time_jitter, -lim, lim)
        stamp_err = np.round(jit * 1e9).astype(np.int64)

    # Start in trimmed hover (as after take-off): the integrators hold the payload's torque and
    # weight and the unmodelled torque bias, the actuators the matching commands.
    g = p.vehicle.g
    force0 = np.array([0.0, 0.0, -mp.mass * g])
    dp = mp.com - np.array(p.esc.p0, float)
    torque0 = np.cross(dp, force0) - np.array(errors.torque_bias, float)
    c1_0, c2_0, _ = allocate_settled(torque0, force0, np.array(p.esc.p0, float), p.vehicle)
    x = np.zeros(X_SIZE)
    x[X_QUAT] = 1.0
    x[X_POS : X_POS + 3] = sp_pos[0] + mp.com  # CoM = origin + R p_c, level
    x[X_THRUST : X_THRUST + 4] = c1_0
    x[X_SERVO : X_SERVO + 2] = c2_0
    sens = np.zeros(K.N_SIZE)
    sens[K.N_ATT_STRIDE] = rates.control // rates.attitude
    sens[K.N_MOCAP_STRIDE] = rates.control // rates.mocap
    sens[K.N_SERVO_STRIDE] = rates.control // rates.servo
    sens[K.N_SERVO_Q] = s.servo_quantum
    sens[K.N_VEL_BETA] = 0.3
    sens[K.N_CRASH_ANGLE] = scenario.crash_angle
    sens[K.N_GROUND_Z] = scenario.ground_z
    sens[K.N_GYRO_SD] = s.gyro_noise
    sens[K.N_ACCEL_SD] = s.accel_noise
    sens[K.N_ATT_SD] = s.att_noise
    sens[K.N_POS_SD] = s.pos_noise
    cs = K.initial_controller_state()
    cs[K.C_POS_MEAS : K.C_POS_MEAS + 3] = sp_pos[0]
    c = p.controller
    cs[K.C_ATT_INT] = torque0[0] / c.att_i if c.att_i else 0.0
    cs[K.C_ATT_INT + 1] = torque0[1] / c.att_i if c.att_i else 0.0
    cs[K.C_ATT_INT + 2] = torque0[2] / c.yaw_i if c.yaw_i else 0.0
    if c.z_i:
        cs[K.C_POS_INT + 2] = g * (1.0 - mp.mass / p.vehicle.mass) / c.z_i
    cs[K.C_SERVO_MEAS : K.C_SERVO_MEAS + 2] = np.round(c2_0 / s.servo_quantum) * s.servo_quantum
    esc_state = initial_state(p.esc.p0)
    coef = coefficients(p.esc, dt)
    out = np.zeros((n, K.O_SIZE))
    args: tuple[Any, ...] = (
        rates.physics_substeps,
        dt,
        x,
        plant_k,
        mp.inertia,
        np.linalg.inv(mp.inertia),
        mp.com,
        geo,
        limits_array(p.vehicle),
        gains_array(p.controller),
        p.vehicle.mass,
        coef,
        esc_state,
        esc_active,
        dither,
        sp_pos,
        sp_vel,
        sp_acc,
        sp_yaw,
        sens,
        np.array(s.gyro_bias, float) + np.array(errors.gyro_bias, float),
        np.array(s.accel_bias, float),
        n_gyro,
        n_accel,
        n_att,
        n_pos,
        cs,
        out,
    )
    chunk = max(1, int(chunk_s * rates.control))
    k = 0
    reason = K.CRASH_NONE
    while k < n:
        stop = min(n, k + chunk)
        k_next, reason = K.run(k, stop, *args)
        if progress is not None:
            progress(k_next, n)
        if reason != K.CRASH_NONE:
            k = k_next
            break
        k = k_next
    return SimResult(
        scenario,
        mp,
        dt_ns,
        k,
        reason,
        out[:k],
        sp_pos[:k],
        sp_yaw[:k],
        None if stamp_err is None else stamp_err[:k],
    )

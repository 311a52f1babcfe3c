"""Fly a standard multirotor (``cubelog simulate --vehicle quad-x``) and write it as a cubelog log.

The vehicle is any fixed-rotor :class:`~cubelog.vehicle.description.Vehicle` whose thrusts all
point along body -z (a quad, hexa or octa: :func:`cubelog.vehicle.frames.standard` or a vehicle
file). The scenario is the cube's (:class:`cubelog.sim.scenario.Scenario`): its duration, seed,
waypoints, rates and sensors, and its payload, which moves the true CoM away from the vehicle's
centre (the bare vehicle's CoM is its body origin). Its ESC window (``esc_start`` to
``esc_stop``, ``esc = "on"``) becomes the excitation window: a fixed-rotor vehicle cannot dither
its force sideways, so the setpoint moves instead (:data:`EXCITATION`: sines on x, y, z and yaw
at incommensurate frequencies), which tilts the vehicle and varies its total thrust; that is
what makes x and y of the CoM observable against the torque bias, the inertia and the thrust
gains (``shared/notes/identification.md``).

The controller (:mod:`cubelog.sim.multirotor_kernel`) is a position PID, a geometric attitude
PID with gains from the vehicle's inertia, and the mixer pinv(A). The log holds the same topics
as the cube's (docs/log-schema.md) without the servo, dither and onboard-estimate topics; the
metadata carry the vehicle file (:data:`cubelog.vehicle.file.LOG_METADATA_KEY`; the vehicle as
flown: its mass and inertia include the payload) and parameters whose mass and J_hat are the
true ones, so that ``cubelog replay`` needs no option.
"""

from __future__ import annotations

import dataclasses
import json
import math
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from cubelog import schema as S
from cubelog.errors import SimulationError
from cubelog.model.params import dumps_toml, to_dict
from cubelog.parsers.base import LogMeta
from cubelog.sim import multirotor_kernel as K
from cubelog.sim.logs import schema_record, write_topics
from cubelog.sim.scenario import Scenario
from cubelog.sim.simulate import min_jerk_setpoints
from cubelog.table import Topic
from cubelog.vehicle.description import Vehicle
from cubelog.vehicle.file import LOG_METADATA_KEY, dumps_vehicle

FloatArray = npt.NDArray[np.float64]


@dataclass(frozen=True)
class Excitation:
    """Setpoint sines added in the excitation window (ramped in and out over ``ramp`` s).

    Attributes:
        amplitude: x, y, z amplitudes, m (world NED).
        frequency: x, y, z frequencies, Hz.
        yaw_amplitude: rad.
        yaw_frequency: Hz.
        ramp: Ramp time, s.
    """

    amplitude: tuple[float, float, float] = (0.25, 0.25, 0.15)
    frequency: tuple[float, float, float] = (0.31, 0.43, 0.57)
    yaw_amplitude: float = 0.3
    yaw_frequency: float = 0.23
    ramp: float = 2.0


EXCITATION = Excitation()
"""The excitation every multirotor flight gets in its ESC window: peak setpoint accelerations of
0.95 (x), 1.8 (y) and 1.9 m/s^2 (z, about 20 % of the hover thrust), up to about 0.3 rad of
tilt in flight (``cubelog simulate --vehicle quad-x`` prints max |roll|)."""

ATTITUDE_WN = (12.0, 12.0, 5.0)
"""Attitude loop natural frequency per axis, rad/s (gains kr = J wn^2, kw = 2 zeta J wn)."""
ATTITUDE_ZETA = 0.8
ATTITUDE_WI = 1.0
"""Attitude integral corner, rad/s (ki = kr wi)."""
POSITION_WN = 2.0
"""Position loop natural frequency, rad/s (kp = wn^2, kd = 2 wn, ki = 0.3 wn^3)."""
THRUST_MIN = 0.05
"""Least rotor thrust, N (a spinning rotor)."""


@dataclass
class MultirotorResult:
    """A finished multirotor flight.

    Attributes:
        scenario: What was flown.
        vehicle: The vehicle flown.
        mass: True mass, kg.
        com: True CoM in the body frame, m.
        inertia: True inertia about the CoM, kg m^2.
        dt_ns: Control period, ns.
        steps: Steps flown.
        crash_reason: 0 none, 1 attitude, 2 ground.
        out: (steps, O_CMD + N) per-step values (``O_*`` of the kernel).
        setpoint_pos, setpoint_yaw: Setpoints of each step.
    """

    scenario: Scenario
    vehicle: Vehicle
    mass: float
    com: FloatArray
    inertia: FloatArray
    dt_ns: int
    steps: int
    crash_reason: int
    out: FloatArray
    setpoint_pos: FloatArray
    setpoint_yaw: FloatArray

    @property
    def crashed(self) -> bool:
        """Whether the flight ended in a crash."""
        return self.crash_reason != K.CRASH_NONE

    @property
    def time_ns(self) -> npt.NDArray[np.int64]:
        """Absolute time of each step, ns."""
        return self.scenario.start_time_ns + np.arange(self.steps, dtype=np.int64) * self.dt_ns

    def summary(self) -> dict[str, Any]:
        """What ``cubelog simulate`` prints for a multirotor."""
        euler = self.out[:, K.O_EULER : K.O_EULER + 3]
        cmd = self.out[:, K.O_CMD : K.O_CMD + self.vehicle.n_thrusters]
        return {
            "scenario": self.scenario.name,
            "vehicle": self.vehicle.name,
            "esc": "excitation " + self.scenario.esc,
            "duration_s": round(self.steps * self.dt_ns * 1e-9, 9),
            "crashed": self.crashed,
            "crash_reason": {0: None, 1: "attitude", 2: "ground"}[self.crash_reason],
            "com_true": [float(v) for v in self.com],
            "com_est_final": [math.nan] * 3,
            "max_abs_roll_rad": float(np.max(np.abs(euler[:, 0]))) if self.steps else 0.0,
            "max_abs_pitch_rad": float(np.max(np.abs(euler[:, 1]))) if self.steps else 0.0,
            "servo_saturated_s": 0.0,
            "mean_thrust_n": [float(v) for v in cmd.mean(axis=0)] if self.steps else [],
        }


def check_flyable(vehicle: Vehicle) -> None:
    """The multirotor simulator flies fixed rotors thrusting along body -z.

    Raises:
        SimulationError: For a tilting vehicle or another thrust axis, or a missing mass or
            inertia.
    """
    axis = vehicle.common_axis()
    if axis is None or not np.allclose(axis, (0.0, 0.0, -1.0), atol=1e-9):
        raise SimulationError(
            f"vehicle {vehicle.name!r}: the multirotor simulator flies fixed rotors that all "
            "thrust along body -z (the cube flies with the cube simulator: --vehicle cube)"
        )
    j = np.asarray(vehicle.inertia, dtype=np.float64)
    if not math.isfinite(vehicle.mass) or not np.all(np.isfinite(j)):
        raise SimulationError(
            f"vehicle {vehicle.name!r}: the simulator needs its mass and inertia "
            "(vehicle-file keys mass and inertia)"
        )
    if not all(math.isfinite(t.curve.max_thrust) for t in vehicle.thrusters):
        raise SimulationError(
            f"vehicle {vehicle.name!r}: the simulator needs each rotor's largest thrust "
            "(vehicle-file key thrusters[i].curve.max_thrust)"
        )


def mixer_matrix(vehicle: Vehicle) -> FloatArray:
    """pinv(A), A (4, N): torque about the body origin and thrust (along -z) per unit thrust."""
    u = vehicle.directions()[0]
    pos = vehicle.positions()
    c = np.array([t.spin * t.km for t in vehicle.thrusters])
    a = np.empty((4, vehicle.n_thrusters))
    a[:3] = (np.cross(pos, u) + c[:, None] * u).T
    a[3] = -u[:, 2]
    return np.asarray(np.linalg.pinv(a), dtype=np.float64)


def excitation_setpoints(
    scenario: Scenario, t: FloatArray, ex: Excitation = EXCITATION
) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
    """The scenario's minimum-jerk setpoints plus the excitation in its ESC window."""
    pos, vel, acc, yaw = min_jerk_setpoints(scenario, t)
    if scenario.esc != "on":
        return pos, vel, acc, yaw
    stop = scenario.esc_stop if scenario.esc_stop is not None else float(t[-1]) + 1.0
    tau = t - scenario.esc_start
    env = np.clip(np.minimum(tau, stop - t) / ex.ramp, 0.0, 1.0)
    env = env * env * (3.0 - 2.0 * env)  # smoothstep
    for i in range(3):
        w = 2.0 * math.pi * ex.frequency[i]
        a = ex.amplitude[i] * env
        pos[:, i] += a * np.sin(w * tau)
        vel[:, i] += a * w * np.cos(w * tau)
        acc[:, i] -= a * w * w * np.sin(w * tau)
    yaw = yaw + ex.yaw_amplitude * env * np.sin(2.0 * math.pi * ex.yaw_frequency * tau)
    return pos, vel, acc, yaw


def true_mass_properties(
    scenario: Scenario, vehicle: Vehicle
) -> tuple[float, FloatArray, FloatArray]:
    """Vehicle (CoM at the body origin) plus the scenario's point payload: mass, CoM, inertia."""
    mb, mp = vehicle.mass, scenario.payload.mass
    pp = np.asarray(scenario.payload.position, dtype=np.float64)
    m = mb + mp
    pc = mp * pp / m
    j = np.asarray(vehicle.inertia, dtype=np.float64).copy()
    for mass, pos in ((mb, np.zeros(3)), (mp, pp)):
        r = pos - pc
        j = j + mass * (np.dot(r, r) * np.eye(3) - np.outer(r, r))
    return m, pc, j


def simulate_multirotor(
    scenario: Scenario,
    vehicle: Vehicle,
    progress: Callable[[int, int], None] | None = None,
    chunk_s: float = 5.0,
) -> MultirotorResult:
    """Fly a scenario with a fixed-rotor multirotor (module docstring).

    Raises:
        ConfigError: For a bad scenario.
        SimulationError: For a vehicle the simulator cannot fly.
    """
    scenario.validate()
    check_flyable(vehicle)
    rates = scenario.rates
    n = scenario.n_steps
    dt_ns = round(1e9 / rates.control)
    dt = dt_ns * 1e-9
    t = np.arange(n, dtype=np.float64) * dt
    g = scenario.params.vehicle.g
    mass, com, inertia = true_mass_properties(scenario, vehicle)
    sp_pos, sp_vel, sp_acc, sp_yaw = excitation_setpoints(scenario, t)
    nr = vehicle.n_thrusters
    u = np.ascontiguousarray(vehicle.directions()[0])
    pos = np.ascontiguousarray(vehicle.positions())
    yaw_moment = np.array([t_.spin * t_.km for t_ in vehicle.thrusters])
    mixer = np.ascontiguousarray(mixer_matrix(vehicle))
    t_max = min(t_.curve.max_thrust for t_ in vehicle.thrusters)
    tau_r = max(t_.tau for t_ in vehicle.thrusters)
    h = dt / rates.physics_substeps
    alpha = 1.0 if tau_r <= 0 else 1.0 - math.exp(-h / tau_r)
    jd = np.diag(inertia)
    wn = np.asarray(ATTITUDE_WN)
    kr = jd * wn**2
    gains = np.zeros(K.G_SIZE)
    gains[K.G_KP : K.G_KP + 3] = POSITION_WN**2
    gains[K.G_KD : K.G_KD + 3] = 2.0 * POSITION_WN
    gains[K.G_KI : K.G_KI + 3] = 0.3 * POSITION_WN**3
    gains[K.G_KR : K.G_KR + 3] = kr
    gains[K.G_KW : K.G_KW + 3] = 2.0 * ATTITUDE_ZETA * jd * wn
    gains[K.G_KIA : K.G_KIA + 3] = kr * ATTITUDE_WI
    gains[K.G_INT_LIM] = 2.0
    rng = np.random.default_rng(scenario.seed)
    s = scenario.params.sensors
    n_gyro = rng.standard_normal((n, 3)) * s.gyro_noise
    n_accel = rng.standard_normal((n, 3)) * s.accel_noise
    n_att = rng.standard_normal((n, 3)) * s.att_noise
    n_pos = rng.standard_normal((n, 3)) * s.pos_noise
    # start in trimmed hover: the rotors and the attitude integrator hold the CoM's torque
    # about the CoM the torque is tau_origin - p_c x F: level hover needs tau_origin = p_c x F
    lift = np.array([0.0, 0.0, -mass * g])
    torque0 = np.cross(com, lift)
    c0 = mixer @ np.array([torque0[0], torque0[1], torque0[2], mass * g])
    x = np.zeros(K.X_THRUST + nr)
    x[K.X_QUAT] = 1.0
    x[K.X_POS : K.X_POS + 3] = sp_pos[0] + com
    x[K.X_THRUST :] = np.clip(c0, THRUST_MIN, t_max)
    cs = np.zeros(K.C_SIZE)
    cs[K.C_ATT_Q] = 1.0
    cs[K.C_POS_MEAS : K.C_POS_MEAS + 3] = sp_pos[0]
    ki = gains[K.G_KIA : K.G_KIA + 3]
    cs[K.C_ATT_INT : K.C_ATT_INT + 3] = np.where(ki > 0, -torque0 / np.where(ki > 0, ki, 1.0), 0.0)
    sens = np.zeros(K.N_SIZE)
    sens[K.N_ATT_STRIDE] = rates.control // rates.attitude
    sens[K.N_MOCAP_STRIDE] = rates.control // rates.mocap
    sens[K.N_VEL_BETA] = 0.3
    sens[K.N_CRASH_ANGLE] = scenario.crash_angle
    sens[K.N_GROUND_Z] = scenario.ground_z
    out = np.zeros((n, K.O_CMD + nr))
    args: tuple[Any, ...] = (
        rates.physics_substeps,
        dt,
        x,
        mass,
        mass,
        g,
        np.ascontiguousarray(inertia),
        np.ascontiguousarray(np.linalg.inv(inertia)),
        com,
        pos,
        u,
        yaw_moment,
        mixer,
        THRUST_MIN,
        t_max,
        alpha,
        gains,
        sp_pos,
        sp_vel,
        sp_acc,
        sp_yaw,
        sens,
        np.asarray(s.gyro_bias, dtype=np.float64),
        np.asarray(s.accel_bias, dtype=np.float64),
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
        k, reason = K.run_multirotor(k, min(n, k + chunk), *args)
        if progress is not None:
            progress(k, n)
        if reason != K.CRASH_NONE:
            break
    return MultirotorResult(
        scenario,
        vehicle,
        mass,
        com,
        inertia,
        dt_ns,
        k,
        reason,
        out[:k],
        sp_pos[:k],
        sp_yaw[:k],
    )


def _cols(names: list[str], values: FloatArray) -> dict[str, FloatArray]:
    return {nm: np.ascontiguousarray(values[:, i]) for i, nm in enumerate(names)}


def _xyz(prefix: str) -> list[str]:
    return [f"{prefix}.{a}" for a in "xyz"]


def _xyzw(prefix: str) -> list[str]:
    return [f"{prefix}.{a}" for a in "xyzw"]


def multirotor_topics(result: MultirotorResult) -> list[Topic]:
    """The schema topics of a multirotor flight (no servo, dither or onboard-estimate topics)."""
    sc = result.scenario
    rates = sc.rates
    t = result.time_ns
    out = result.out
    nr = result.vehicle.n_thrusters

    def every(rate: int) -> npt.NDArray[np.intp]:
        return np.arange(0, result.steps, rates.control // rate)

    def topic(spec: S.TopicSpec, tt: npt.NDArray[np.int64], cols: dict[str, FloatArray]) -> Topic:
        static: dict[str, object] = {}
        if spec.name == S.THRUST_CMD.name:
            static["name"] = [f"thrust_{i + 1}" for i in range(nr)]
        units = {k: v[0] for k, v in spec.fields.items() if k in cols}
        return Topic(spec.name, spec.type, tt, cols, spec.frame_id, units, static)

    q = out[:, K.O_ATT_Q : K.O_ATT_Q + 4][:, [1, 2, 3, 0]]
    ia, im, isp, it = (
        every(rates.attitude),
        every(rates.mocap),
        every(rates.setpoint),
        every(rates.truth),
    )
    yaw = result.setpoint_yaw[isp]
    q_sp = np.column_stack(
        [np.zeros_like(yaw), np.zeros_like(yaw), np.sin(yaw / 2), np.cos(yaw / 2)]
    )
    return [
        topic(
            S.IMU,
            t,
            {
                **_cols(_xyz("angular_velocity"), out[:, K.O_GYRO : K.O_GYRO + 3]),
                **_cols(_xyz("linear_acceleration"), out[:, K.O_ACCEL : K.O_ACCEL + 3]),
            },
        ),
        topic(S.ATTITUDE, t[ia], _cols(_xyzw("quaternion"), q[ia])),
        topic(
            S.MOCAP_POSE,
            t[im],
            {
                **_cols(_xyz("pose.position"), out[im, K.O_POS : K.O_POS + 3]),
                **_cols(_xyzw("pose.orientation"), q[im]),
            },
        ),
        topic(
            S.SETPOINT,
            t[isp],
            {
                **_cols(_xyz("pose.position"), result.setpoint_pos[isp]),
                **_cols(_xyzw("pose.orientation"), q_sp),
            },
        ),
        topic(
            S.THRUST_CMD,
            t,
            _cols([f"effort[{i}]" for i in range(nr)], out[:, K.O_CMD : K.O_CMD + nr]),
        ),
        topic(
            S.WRENCH_DES,
            t,
            {
                **_cols(_xyz("wrench.force"), out[:, K.O_FDES : K.O_FDES + 3]),
                **_cols(_xyz("wrench.torque"), out[:, K.O_TDES : K.O_TDES + 3]),
            },
        ),
        topic(S.COM_TRUE, t[it], _cols(_xyz("point"), np.tile(result.com, (len(it), 1)))),
    ]


def multirotor_meta(result: MultirotorResult) -> LogMeta:
    """Metadata: the vehicle file, parameters with the true mass and J_hat, the scenario."""
    sc = result.scenario
    v = result.vehicle
    jd = tuple(float(x) for x in np.diag(result.inertia))
    vp = dataclasses.replace(
        sc.params.vehicle, mass=result.mass, bare_mass=v.mass, inertia=(jd[0], jd[1], jd[2])
    )
    esc = dataclasses.replace(sc.params.esc, j_hat=(jd[0], jd[1], jd[2]), p0=(0.0, 0.0, 0.0))
    params = dataclasses.replace(sc.params, vehicle=vp, esc=esc)
    meta = LogMeta(start_ns=sc.start_time_ns)
    meta.metadata["cubelog.vehicle"] = {"toml": dumps_toml(to_dict(params))}
    flown = dataclasses.replace(
        v,
        mass=float(result.mass),
        inertia=tuple(tuple(float(x) for x in row) for row in result.inertia),  # type: ignore[arg-type]
    )
    meta.metadata[LOG_METADATA_KEY] = {"toml": dumps_vehicle(flown)}
    meta.metadata["cubelog.scenario"] = {
        "toml": sc.to_toml(),
        "name": sc.name,
        "seed": str(sc.seed),
        "control_rate_hz": str(sc.rates.control),
        "esc": sc.esc,
        "vehicle": v.name,
        "com_true": " ".join(repr(float(x)) for x in result.com),
        "mass_true": repr(float(result.mass)),
        "crashed": str(result.crashed).lower(),
        "excitation": json.dumps(dataclasses.asdict(EXCITATION)),
    }
    meta.metadata["cubelog.schema"] = schema_record()
    return meta


def write_multirotor_log(result: MultirotorResult, path: str | Path, fmt: str = "mcap") -> None:
    """Write a multirotor flight as a log in format ``fmt`` (a :mod:`cubelog.parsers` name).

    Raises:
        SimulationError: When the output cannot be written.
    """
    write_topics(path, fmt, multirotor_topics(result), multirotor_meta(result))


def summary_lines(s: dict[str, Any], out: str | Path) -> list[str]:
    """What ``cubelog simulate --vehicle`` prints."""
    com = ", ".join(f"{1000 * v:+.1f}" for v in s["com_true"])
    thrust = ", ".join(f"{v:.2f}" for v in s["mean_thrust_n"])
    crashed = f"yes ({s['crash_reason']})" if s["crashed"] else "no"
    return [
        f"scenario        {s['scenario']} (vehicle {s['vehicle']}, {s['esc']})",
        f"duration        {s['duration_s']:.1f} s",
        f"CoM truth       [{com}] mm",
        f"max |roll|      {s['max_abs_roll_rad']:.4f} rad",
        f"max |pitch|     {s['max_abs_pitch_rad']:.4f} rad",
        f"mean thrust     [{thrust}] N",
        f"crashed         {crashed}",
        f"log             {out}",
    ]


def fly_and_write(
    scenario: Scenario, vehicle: str | Path, out: str | Path, fmt: str, dialect: str = "cubelog"
) -> tuple[list[str], dict[str, Any]]:
    """``cubelog simulate --vehicle``: resolve the vehicle, fly, write the log.

    Args:
        scenario: The scenario.
        vehicle: A vehicle name or file.
        out: The log to write.
        fmt: A :mod:`cubelog.parsers` format name.
        dialect: ``cubelog`` (the log schema) or an autopilot's (``px4``: what PX4 would log,
            :mod:`cubelog.sim.dialects`).

    Returns:
        The printed lines and the JSON summary.

    Raises:
        ConfigError: For a bad vehicle.
        SimulationError: For a vehicle the simulator cannot fly, or an unwritable output.
    """
    from cubelog.vehicle.file import resolve_vehicle

    veh = resolve_vehicle(vehicle)
    result = simulate_multirotor(scenario, veh)
    if dialect == "cubelog":
        write_multirotor_log(result, out, fmt)
    else:
        from cubelog.sim.dialects import write_dialect_log

        write_dialect_log(result, out, fmt, dialect, veh, multirotor_topics(result))
    s = result.summary()
    s["com_est_final"] = None
    return summary_lines(s, out), s

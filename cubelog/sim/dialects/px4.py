"""The PX4 dialect: a simulation as PX4 (>= 1.14) would log it in a ULog file.

Topics with PX4's own names and fields (``msg/*.msg`` of PX4-Autopilot), float32 as PX4 logs them,
timestamps in µs since boot (boot 1 s before the flight):

- ``sensor_combined`` (``gyro_rad``, ``accelerometer_m_s2``), ``vehicle_angular_velocity`` and
  ``vehicle_acceleration`` (``xyz``), ``vehicle_attitude`` (``q`` w, x, y, z),
  ``vehicle_local_position`` (``x, y, z``), all FRD / NED as in PX4;
- ``actuator_motors.control[i]`` = thrust / ``CA_ROTORn_CT`` in [0, 1] (NaN for unused motors),
  ``actuator_servos.control[j]`` in [-1, 1] over ``CA_SV_TLj_MINA..MAXA``, and
  ``actuator_outputs.output[k]`` the PWM of each channel (``PWM_MAIN_MINn..MAXn``, ``THR_MDL_FAC``
  0: linear);
- the parameters that describe the vehicle to PX4's control allocation (:func:`ca_params`).

:func:`cubelog.vehicle.px4.from_params` reads them back into the same vehicle.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from cubelog import schema as S
from cubelog.model.params import VehicleParams
from cubelog.parsers.base import LogMeta
from cubelog.parsers.ulog import write as write_ulog_file
from cubelog.sim.logs import sim_topics
from cubelog.table import Topic
from cubelog.vehicle.description import Vehicle, cube

FloatArray = npt.NDArray[np.float64]
N_MOTORS = 12
N_SERVOS = 8
N_OUTPUTS = 16
PWM_MIN = 1000.0
PWM_MAX = 2000.0
BOOT_LEAD_NS = 1_000_000_000


def thrust_scale(vehicle: Vehicle, vp: VehicleParams) -> list[float]:
    """``CA_ROTORn_CT`` of each thruster: its max thrust, N (the parameters' ``thrust_max`` for
    a curve in newtons)."""
    return [
        t.curve.max_thrust if not math.isnan(t.curve.max_thrust) else vp.thrust_max
        for t in vehicle.thrusters
    ]


def tilt_direction_deg(axis: tuple[float, float, float]) -> float:
    """PX4's ``CA_SV_TLj_TD`` for a tilt axis: tilting by +a turns the thrust towards
    ``TD`` (deg from the nose), i.e. the axis is ``(sin TD, -cos TD, 0)``."""
    return math.degrees(math.atan2(axis[0], -axis[1])) % 360.0


def ca_params(vehicle: Vehicle, vp: VehicleParams) -> dict[str, float]:
    """The PX4 parameters that describe ``vehicle`` (control allocation, outputs, thrust model).

    Args:
        vehicle: The vehicle.
        vp: Hardware parameters (the max thrust of thrusters whose curve is in newtons).

    Returns:
        Parameter name -> value.
    """
    p: dict[str, float] = {
        "SYS_AUTOSTART": 0.0,
        "MAV_TYPE": 2.0,
        "CA_AIRFRAME": 8.0 if vehicle.servos else 0.0,
        "CA_ROTOR_COUNT": float(vehicle.n_thrusters),
        "CA_SV_TL_COUNT": float(len(vehicle.servos)),
        "THR_MDL_FAC": 0.0,
    }
    for i, (t, ct) in enumerate(zip(vehicle.thrusters, thrust_scale(vehicle, vp), strict=True)):
        for a, x in zip("XYZ", t.position, strict=True):
            p[f"CA_ROTOR{i}_P{a}"] = float(x)
        for a, x in zip("XYZ", t.axis, strict=True):
            p[f"CA_ROTOR{i}_A{a}"] = float(x)
        p[f"CA_ROTOR{i}_CT"] = float(ct)
        p[f"CA_ROTOR{i}_KM"] = float(-t.spin * t.km)
        p[f"CA_ROTOR{i}_TILT"] = 0.0 if t.servo is None else float(t.servo + 1)
        k = i + 1
        p[f"PWM_MAIN_FUNC{k}"] = 101.0 + i
    for j, s in enumerate(vehicle.servos):
        p[f"CA_SV_TL{j}_MINA"] = math.degrees(s.angle_min)
        p[f"CA_SV_TL{j}_MAXA"] = math.degrees(s.angle_max)
        axes = [t.tilt_axis for t in vehicle.thrusters if t.servo == j and t.tilt_axis]
        p[f"CA_SV_TL{j}_TD"] = tilt_direction_deg(axes[0]) if axes else 0.0
        p[f"CA_SV_TL{j}_CT"] = 0.0
        p[f"PWM_MAIN_FUNC{vehicle.n_thrusters + j + 1}"] = 201.0 + j
    for k in range(1, vehicle.n_thrusters + len(vehicle.servos) + 1):
        p[f"PWM_MAIN_MIN{k}"] = PWM_MIN
        p[f"PWM_MAIN_MAX{k}"] = PWM_MAX
    return p


def _f32(x: FloatArray) -> npt.NDArray[np.float32]:
    return np.ascontiguousarray(x, dtype=np.float32)


def _arr(prefix: str, values: FloatArray, width: int) -> dict[str, np.ndarray]:
    """Columns ``prefix[0..width-1]`` (float32), NaN beyond the values' columns."""
    out: dict[str, np.ndarray] = {}
    for i in range(width):
        col = values[:, i] if i < values.shape[1] else np.full(len(values), np.nan)
        out[f"{prefix}[{i}]"] = _f32(col)
    return out


def actuator_commands(
    result: Flown, vehicle: Vehicle, topics: dict[str, Topic] | None = None
) -> tuple[npt.NDArray[np.int64], FloatArray, FloatArray]:
    """Time, ``actuator_motors.control`` (n, N) and ``actuator_servos.control`` (n, S)."""
    vp = result.scenario.params.vehicle
    topics = topics if topics is not None else _canonical(result)
    thr = topics[S.THRUST_CMD.name]
    f = np.column_stack([np.asarray(thr.columns[c], dtype=np.float64) for c in thr.columns])
    ct = np.array(thrust_scale(vehicle, vp))
    motors = np.clip(f / ct, 0.0, 1.0)
    srv = topics.get(S.SERVO_CMD.name)
    if srv is None or not vehicle.servos:
        return np.asarray(thr.time_ns), motors, np.zeros((len(f), 0))
    a = np.column_stack([np.asarray(srv.columns[c], dtype=np.float64) for c in srv.columns])
    lo = np.array([s.angle_min for s in vehicle.servos])
    hi = np.array([s.angle_max for s in vehicle.servos])
    servos = np.clip(2.0 * (a - lo) / (hi - lo) - 1.0, -1.0, 1.0)
    return np.asarray(thr.time_ns), motors, servos


Flown = Any
"""A :class:`~cubelog.sim.simulate.SimResult` (the cube) or a
:class:`~cubelog.sim.multirotor.MultirotorResult` (a standard multirotor)."""


def _canonical(result: Flown) -> dict[str, Topic]:
    """The canonical (cubelog schema) topics of the cube simulator's result."""
    return {t.name: t for t in sim_topics(result)}


def px4_topics(
    result: Flown, vehicle: Vehicle, canonical: list[Topic] | None = None
) -> list[Topic]:
    """The PX4 topics of a simulation, in µs-since-boot time (ns in ``Topic.time_ns``).

    Args:
        result: The simulation.
        vehicle: The vehicle flown.
        canonical: Its canonical (cubelog schema) topics, when the caller has them (a standard
            multirotor's, :func:`cubelog.sim.multirotor.multirotor_topics`); default: the cube
            simulator's.
    """
    topics = _canonical(result) if canonical is None else {t.name: t for t in canonical}
    boot = result.scenario.start_time_ns - BOOT_LEAD_NS

    def cols(t: Topic, names: list[str]) -> FloatArray:
        return np.column_stack([np.asarray(t.columns[c], dtype=np.float64) for c in names])

    imu = topics[S.IMU.name]
    t_imu = np.asarray(imu.time_ns) - boot
    gyro = cols(imu, [f"angular_velocity.{a}" for a in "xyz"])
    acc = cols(imu, [f"linear_acceleration.{a}" for a in "xyz"])
    n = len(t_imu)
    dt_us = np.full(n, 1_000_000 // result.scenario.rates.control, np.uint32)
    sample = (t_imu // 1000).astype(np.uint64)
    out = [
        Topic(
            "sensor_combined",
            "sensor_combined",
            t_imu,
            {
                **_arr("gyro_rad", gyro, 3),
                "gyro_integral_dt": dt_us,
                "accelerometer_timestamp_relative": np.zeros(n, np.int32),
                **_arr("accelerometer_m_s2", acc, 3),
                "accelerometer_integral_dt": dt_us,
            },
        ),
        Topic(
            "vehicle_angular_velocity",
            "vehicle_angular_velocity",
            t_imu,
            {"timestamp_sample": sample, **_arr("xyz", gyro, 3)},
        ),
        Topic(
            "vehicle_acceleration",
            "vehicle_acceleration",
            t_imu,
            {"timestamp_sample": sample, **_arr("xyz", acc, 3)},
        ),
    ]
    att = topics[S.ATTITUDE.name]
    q = cols(att, [f"quaternion.{a}" for a in "wxyz"])
    t_att = np.asarray(att.time_ns) - boot
    out.append(
        Topic(
            "vehicle_attitude",
            "vehicle_attitude",
            t_att,
            {"timestamp_sample": (t_att // 1000).astype(np.uint64), **_arr("q", q, 4)},
        )
    )
    pose = topics[S.MOCAP_POSE.name]
    pos = cols(pose, [f"pose.position.{a}" for a in "xyz"])
    out.append(
        Topic(
            "vehicle_local_position",
            "vehicle_local_position",
            np.asarray(pose.time_ns) - boot,
            {a: _f32(pos[:, i]) for i, a in enumerate("xyz")},
        )
    )
    t_act, motors, servos = actuator_commands(result, vehicle, topics)
    t_act = t_act - boot
    na = len(t_act)
    samp = (t_act // 1000).astype(np.uint64)
    out.append(
        Topic(
            "actuator_motors",
            "actuator_motors",
            t_act,
            {
                "timestamp_sample": samp,
                "reversible_flags": np.zeros(na, np.uint16),
                **_arr("control", motors, N_MOTORS),
            },
        )
    )
    if vehicle.servos:
        out.append(
            Topic(
                "actuator_servos",
                "actuator_servos",
                t_act,
                {"timestamp_sample": samp, **_arr("control", servos, N_SERVOS)},
            )
        )
    pwm = np.column_stack(
        [PWM_MIN + motors * (PWM_MAX - PWM_MIN)]
        + ([0.5 * (PWM_MIN + PWM_MAX) + servos * 0.5 * (PWM_MAX - PWM_MIN)] if servos.size else [])
    )
    out.append(
        Topic(
            "actuator_outputs",
            "actuator_outputs",
            t_act,
            {
                "noutputs": np.full(na, pwm.shape[1], np.uint32),
                **_arr("output", np.round(pwm), N_OUTPUTS),
            },
        )
    )
    return out


def write_ulog(
    result: Flown,
    path: str | Path,
    vehicle: Vehicle | None = None,
    canonical: list[Topic] | None = None,
) -> None:
    """Write a simulation as a PX4 ULog (see the module docstring).

    Args:
        result: The simulation.
        path: The ``.ulg`` file (overwritten).
        vehicle: The vehicle flown (default: the cube of the scenario's parameters).
        canonical: The flight's canonical topics (see :func:`px4_topics`).

    Raises:
        OSError: When the file cannot be written.
    """
    vp = result.scenario.params.vehicle
    v = vehicle or getattr(result, "vehicle", None) or cube(vp)
    meta = LogMeta(params=ca_params(v, vp))
    meta.metadata["ulog.info"] = {
        "sys_name": "PX4",
        "ver_hw": "CUBELOG_SIM",
        "ver_sw": "cubelog-simulator",
    }
    write_ulog_file(Path(path), px4_topics(result, v, canonical), meta, native=True)

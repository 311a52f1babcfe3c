"""Turn a :class:`SimResult` into the topics of the cubelog log schema, and write them.

Every input of the onboard estimator and allocation is logged at the rate it ran (gyro, thrust
and servo commands, measured servo angles, force command with dither, the dither itself), as
ArduPilot's LOG_REPLAY does for its EKF, so that replay can reproduce the onboard estimate exactly.
The writers themselves live in :mod:`cubelog.parsers`.
"""

from __future__ import annotations

import dataclasses
import json
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from cubelog import schema as S
from cubelog.model.params import dumps_toml, to_dict
from cubelog.parsers.base import LogMeta
from cubelog.sim import kernel as K
from cubelog.sim.simulate import SimResult
from cubelog.table import Topic
from cubelog.version import __version__

FloatArray = npt.NDArray[np.float64]


def _cols(names: Sequence[str], values: FloatArray) -> dict[str, FloatArray]:
    return {n: np.ascontiguousarray(values[:, i]) for i, n in enumerate(names)}


def _xyz(prefix: str) -> list[str]:
    return [f"{prefix}.{a}" for a in "xyz"]


def _xyzw(prefix: str) -> list[str]:
    return [f"{prefix}.{a}" for a in "xyzw"]


def _wxyz_to_xyzw(q: FloatArray) -> FloatArray:
    return q[:, [1, 2, 3, 0]]


def _topic(spec: S.TopicSpec, t: npt.NDArray[np.int64], cols: dict[str, FloatArray]) -> Topic:
    static: dict[str, object] = {}
    if spec.name in S.JOINT_NAMES:
        static["name"] = list(S.JOINT_NAMES[spec.name])
    units = {k: v[0] for k, v in spec.fields.items() if k in cols}
    return Topic(spec.name, spec.type, t, cols, spec.frame_id, units, static)


def sim_topics(result: SimResult) -> list[Topic]:
    """The schema topics of a simulation, each at its own rate."""
    sc = result.scenario
    rates = sc.rates
    t = result.time_ns
    n = result.steps

    def every(rate: int) -> npt.NDArray[np.intp]:
        return np.arange(0, n, rates.control // rate)

    out = result.out
    topics: list[Topic] = []
    t_imu = t + round(sc.imu_time_offset * 1e9)
    if result.imu_stamp_error_ns is not None:
        t_imu = t_imu + result.imu_stamp_error_ns
    topics.append(
        _topic(
            S.IMU,
            t_imu,
            {
                **_cols(_xyz("angular_velocity"), out[:, K.O_GYRO : K.O_GYRO + 3]),
                **_cols(_xyz("linear_acceleration"), out[:, K.O_ACCEL : K.O_ACCEL + 3]),
            },
        )
    )
    ia = every(rates.attitude)
    topics.append(
        _topic(
            S.ATTITUDE,
            t[ia],
            _cols(_xyzw("quaternion"), _wxyz_to_xyzw(out[ia, K.O_ATT_Q : K.O_ATT_Q + 4])),
        )
    )
    im = every(rates.mocap)
    topics.append(
        _topic(
            S.MOCAP_POSE,
            t[im],
            {
                **_cols(_xyz("pose.position"), out[im, K.O_POS : K.O_POS + 3]),
                **_cols(
                    _xyzw("pose.orientation"), _wxyz_to_xyzw(out[im, K.O_ATT_Q : K.O_ATT_Q + 4])
                ),
            },
        )
    )
    isp = every(rates.setpoint)
    yaw = result.setpoint_yaw[isp]
    q_sp = np.column_stack(
        [np.zeros_like(yaw), np.zeros_like(yaw), np.sin(yaw / 2), np.cos(yaw / 2)]
    )
    topics.append(
        _topic(
            S.SETPOINT,
            t[isp],
            {
                **_cols(_xyz("pose.position"), result.setpoint_pos[isp]),
                **_cols(_xyzw("pose.orientation"), q_sp),
            },
        )
    )
    topics.append(
        _topic(
            S.THRUST_CMD, t, _cols([f"effort[{i}]" for i in range(4)], out[:, K.O_C1 : K.O_C1 + 4])
        )
    )
    topics.append(
        _topic(
            S.SERVO_CMD, t, _cols([f"position[{i}]" for i in range(2)], out[:, K.O_C2 : K.O_C2 + 2])
        )
    )
    iv = every(rates.servo)
    topics.append(
        _topic(
            S.SERVO_MEAS,
            t[iv],
            _cols(
                [f"position[{i}]" for i in range(2)], out[iv, K.O_SERVO_MEAS : K.O_SERVO_MEAS + 2]
            ),
        )
    )
    topics.append(
        _topic(
            S.WRENCH_DES,
            t,
            {
                **_cols(_xyz("wrench.force"), out[:, K.O_FDES : K.O_FDES + 3]),
                **_cols(_xyz("wrench.torque"), out[:, K.O_TDES : K.O_TDES + 3]),
            },
        )
    )
    topics.append(_topic(S.DITHER, t, _cols(_xyz("vector"), out[:, K.O_DITHER : K.O_DITHER + 3])))
    topics.append(_topic(S.COM_EST, t, _cols(_xyz("point"), out[:, K.O_PHAT : K.O_PHAT + 3])))
    it = every(rates.truth)
    truth = np.tile(result.mass.com, (len(it), 1))
    topics.append(_topic(S.COM_TRUE, t[it], _cols(_xyz("point"), truth)))
    return topics


def plant_truth(result: SimResult) -> dict[str, Any] | None:
    """The true plant's deviations from the model, for scoring nuisance-parameter estimates.

    Returns:
        The ``cubelog.plant_truth`` values (see docs/log-schema.md), or None when the plant is
        the model (neutral ``plant_errors``, ``thrust_scale`` 1, no IMU time offset).
    """
    sc = result.scenario
    v = sc.params.vehicle
    e = sc.plant_errors
    if e.neutral and v.thrust_scale == 1.0 and sc.imu_time_offset == 0.0:
        return None
    stamps = result.imu_stamp_error_ns
    return {
        "mass_kg": float(result.mass.mass),
        "com_m": [float(x) for x in result.mass.com],
        "inertia_kg_m2": [[float(x) for x in row] for row in result.mass.inertia],
        "inertia_model_kg_m2": [float(x) for x in v.inertia],
        "inertia_scale": list(e.inertia_scale),
        "inertia_products_kg_m2": list(e.inertia_products),
        "thrust_gains": [v.thrust_scale * g for g in e.thrust_gains],
        "thrust_scale": v.thrust_scale,
        "torque_bias_n_m": list(e.torque_bias),
        "gyro_bias_rad_s": [
            a + b for a, b in zip(sc.params.sensors.gyro_bias, e.gyro_bias, strict=True)
        ],
        "gyro_bias_extra_rad_s": list(e.gyro_bias),
        "rotor_tau_s": v.rotor_tau * e.rotor_tau_scale,
        "rotor_tau_model_s": v.rotor_tau,
        "servo_tau_s": v.servo_tau * e.servo_tau_scale,
        "servo_tau_model_s": v.servo_tau,
        "servo_offset_rad": list(e.servo_offset),
        "imu_time_offset_s": sc.imu_time_offset,
        "imu_time_jitter_s": e.imu_time_jitter,
        "imu_time_jitter_std_drawn_s": None if stamps is None else float(np.std(stamps) * 1e-9),
    }


def sim_meta(result: SimResult) -> LogMeta:
    """Metadata records: vehicle parameters, scenario (full TOML plus flat keys) and, when the
    plant differs from the model, its truth (``cubelog.plant_truth``, JSON)."""
    sc = result.scenario
    params = to_dict(sc.params)
    scenario = dataclasses.replace(sc)
    sdict = scenario.to_dict()
    sdict.pop("params", None)
    summary = result.summary()
    meta = LogMeta(start_ns=sc.start_time_ns)
    meta.metadata["cubelog.vehicle"] = {"toml": dumps_toml(params)}
    meta.metadata["cubelog.scenario"] = {
        "toml": sc.to_toml(),
        "name": sc.name,
        "seed": str(sc.seed),
        "control_rate_hz": str(sc.rates.control),
        "esc": sc.esc,
        "com_true": " ".join(repr(float(x)) for x in result.mass.com),
        "mass_true": repr(float(result.mass.mass)),
        "crashed": str(summary["crashed"]).lower(),
    }
    truth = plant_truth(result)
    if truth is not None:
        meta.metadata["cubelog.plant_truth"] = {"json": json.dumps(truth, sort_keys=True)}
    meta.metadata["cubelog.schema"] = schema_record()
    return meta


def schema_record() -> dict[str, str]:
    """The ``cubelog.schema`` metadata record every simulated log carries."""
    return {
        "name": S.SCHEMA_NAME,
        "version": str(S.SCHEMA_VERSION),
        "writer": f"cubelog {__version__}",
    }


def write_sim_log(result: SimResult, path: str | Path, fmt: str = "mcap") -> None:
    """Write a simulation as a log in format ``fmt`` (a :mod:`cubelog.parsers` format name).

    Raises:
        SimulationError: When the output cannot be written.
    """
    write_topics(path, fmt, sim_topics(result), sim_meta(result))


def write_topics(path: str | Path, fmt: str, topics: list[Topic], meta: LogMeta) -> None:
    """Write simulated topics and metadata with the writer of format ``fmt`` (``csv``: the
    parquet export's CSV kind); shared by the cube's and the multirotor simulator's logs.

    Raises:
        SimulationError: For a format without a writer, or an output that cannot be written.
    """
    from cubelog.errors import SimulationError
    from cubelog.parsers import format_module

    kwargs: dict[str, str] = {}
    if fmt == "csv":
        fmt, kwargs = "parquet", {"kind": "csv"}
    try:
        module = format_module(fmt)
    except (KeyError, ModuleNotFoundError):
        raise SimulationError(f"{path}: no writer for format {fmt!r}") from None
    writer = getattr(module, "write", None)
    if writer is None:
        raise SimulationError(f"{path}: no writer for format {fmt!r}")
    try:
        writer(Path(path), topics, meta, **kwargs)
    except OSError as exc:
        raise SimulationError(f"{path}: cannot write the log ({exc.strerror or exc})") from None

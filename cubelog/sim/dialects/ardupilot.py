"""The ArduPilot dialect: a simulation as ArduPilot would log it (DataFlash ``.bin``, MAVLink tlog).

ArduPilot has no standard parameters for the cube's geometry: its fully-actuated frames are Lua
scripts. The log says ``FRAME_CLASS`` 17 (dynamic scripting matrix), puts the four motors on
outputs 1-4 (``SERVOn_FUNCTION`` 33-36) and the two tilt servos on outputs 5-6 (``Script1``,
``Script2``: 94, 95); :mod:`cubelog.vehicle.ardupilot` reads such a log as the default cube, with
a note. The outputs are PWM (µs, integers, as ArduPilot logs them) through ArduPilot's thrust
curve (:data:`MOT_PARAMS`: ``MOT_PWM_MIN/MAX``, ``MOT_SPIN_MIN/MAX``, ``MOT_THST_EXPO``, with the
cube's max thrust at full throttle) and a linear servo range (``SERVOn_MIN..MAX`` over the
servo's angle range).

DataFlash messages use ArduPilot's formats (``libraries/AP_Logger/LogStructure.h``): ``IMU``
(``QBffffffIIfBBHH``), ``RATE`` (deg/s), ``ATT`` (centidegrees), ``RCOU`` (``QHHHHHHHHHHHHHH``),
``MOTB`` and ``PARM``; they are packed here with the format table of
:mod:`cubelog.parsers.dataflash` (whose own writer writes only cubelog-schema messages). The tlog
holds ``HEARTBEAT``, ``PARAM_VALUE``, ``RAW_IMU`` (mg, mrad/s), ``ATTITUDE`` and
``SERVO_OUTPUT_RAW``, packed by pymavlink.
"""

from __future__ import annotations

import struct
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from cubelog import schema as S
from cubelog.errors import SimulationError
from cubelog.parsers.dataflash import FMT_STRUCT, FMT_TYPE, FORMAT_CHARS, HEADER
from cubelog.sim.logs import sim_topics
from cubelog.sim.simulate import SimResult
from cubelog.vehicle.ardupilot import SCRIPT_FUNCTIONS, motor_function
from cubelog.vehicle.description import ThrustCurve, Vehicle, cube

FloatArray = npt.NDArray[np.float64]
MOT_PARAMS: dict[str, float] = {
    "MOT_PWM_MIN": 1000.0,
    "MOT_PWM_MAX": 2000.0,
    "MOT_SPIN_MIN": 0.15,
    "MOT_SPIN_MAX": 0.95,
    "MOT_THST_EXPO": 0.65,
}
"""The motor parameters the dialect writes (ArduPilot's defaults, PWM 1000..2000 us)."""
SERVO_PWM = (1000.0, 2000.0)
FRAME_CLASS_SCRIPTED = 17
BOOT_LEAD_NS = 1_000_000_000
N_RCOU = 14


def _check(vehicle: Vehicle) -> None:
    if vehicle.structure != "cube":
        raise SimulationError(
            f"the ArduPilot dialect writes the cube only (ArduPilot has no parameters for the "
            f"geometry of {vehicle.name!r}); use --dialect px4"
        )


def motor_curve(vehicle: Vehicle, thrust_max: float) -> ThrustCurve:
    """The thrust curve of :data:`MOT_PARAMS` with ``thrust_max`` N at full throttle."""
    p = MOT_PARAMS
    return ThrustCurve(
        "pwm",
        p["MOT_PWM_MIN"],
        p["MOT_PWM_MAX"],
        p["MOT_SPIN_MIN"],
        p["MOT_SPIN_MAX"],
        p["MOT_THST_EXPO"],
        thrust_max,
    )


def ardupilot_params(vehicle: Vehicle, hover_rel: float) -> dict[str, float]:
    """The ArduPilot parameters of the dialect (frame, motors, outputs).

    Args:
        vehicle: The vehicle (the cube).
        hover_rel: Mean relative thrust in the flight (``MOT_THST_HOVER``).
    """
    p = {"FRAME_CLASS": float(FRAME_CLASS_SCRIPTED), "FRAME_TYPE": 0.0, **MOT_PARAMS}
    p["MOT_THST_HOVER"] = float(hover_rel)
    for k in range(1, vehicle.n_thrusters + 1):
        p[f"SERVO{k}_FUNCTION"] = float(motor_function(k))
    for j in range(len(vehicle.servos)):
        p[f"SERVO{vehicle.n_thrusters + j + 1}_FUNCTION"] = float(SCRIPT_FUNCTIONS[j])
    for n in range(1, vehicle.n_thrusters + len(vehicle.servos) + 1):
        p[f"SERVO{n}_MIN"], p[f"SERVO{n}_MAX"] = SERVO_PWM
        p[f"SERVO{n}_TRIM"] = 0.5 * sum(SERVO_PWM)
    return p


def outputs(result: SimResult, vehicle: Vehicle) -> tuple[npt.NDArray[np.int64], FloatArray, float]:
    """Time, PWM of every output (n, motors + servos) and the mean relative thrust."""
    vp = result.scenario.params.vehicle
    topics = {t.name: t for t in sim_topics(result)}
    thr, srv = topics[S.THRUST_CMD.name], topics[S.SERVO_CMD.name]
    f = np.column_stack([np.asarray(thr.columns[c], dtype=np.float64) for c in thr.columns])
    a = np.column_stack([np.asarray(srv.columns[c], dtype=np.float64) for c in srv.columns])
    curve = motor_curve(vehicle, vp.thrust_max)
    motors = curve.command(np.clip(f, 0.0, vp.thrust_max))
    lo, hi = SERVO_PWM
    s_lo = np.array([s.angle_min for s in vehicle.servos])
    s_hi = np.array([s.angle_max for s in vehicle.servos])
    servos = lo + (np.clip(a, s_lo, s_hi) - s_lo) / (s_hi - s_lo) * (hi - lo)
    pwm = np.round(np.column_stack([motors, servos]))
    return np.asarray(thr.time_ns), pwm, float(np.mean(f) / vp.thrust_max)


def _euler(q: FloatArray) -> FloatArray:
    """ZYX Euler angles (roll, pitch, yaw), rad, of (n, 4) quaternions (w, x, y, z)."""
    w, x, y, z = q.T
    roll = np.arctan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y))
    pitch = np.arcsin(np.clip(2 * (w * y - z * x), -1.0, 1.0))
    yaw = np.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
    return np.column_stack([roll, pitch, yaw])


def _signals(result: SimResult) -> dict[str, tuple[npt.NDArray[np.int64], FloatArray]]:
    topics = {t.name: t for t in sim_topics(result)}

    def get(name: str, cols: list[str]) -> tuple[npt.NDArray[np.int64], FloatArray]:
        t = topics[name]
        v = np.column_stack([np.asarray(t.columns[c], dtype=np.float64) for c in cols])
        return np.asarray(t.time_ns), v

    return {
        "gyro": get(S.IMU.name, [f"angular_velocity.{a}" for a in "xyz"]),
        "accel": get(S.IMU.name, [f"linear_acceleration.{a}" for a in "xyz"]),
        "att": get(S.ATTITUDE.name, [f"quaternion.{a}" for a in "wxyz"]),
    }


# ------------------------------------------------------------------ DataFlash

# name -> (type id, format, columns)
DF_MESSAGES: dict[str, tuple[int, str, str]] = {
    "PARM": (64, "QNf", "TimeUS,Name,Value"),
    "IMU": (150, "QBffffffIIfBBHH", "TimeUS,I,GyrX,GyrY,GyrZ,AccX,AccY,AccZ,EG,EA,T,GH,AH,GHz,AHz"),
    "RATE": (151, "Qffffffffffff", "TimeUS,RDes,R,ROut,PDes,P,POut,YDes,Y,YOut,ADes,A,AOut"),
    "ATT": (152, "QccccCCCCB", "TimeUS,DesRoll,Roll,DesPitch,Pitch,DesYaw,Yaw,ErrRP,ErrYaw,AEKF"),
    "RCOU": (153, "Q" + "H" * N_RCOU, ",".join(["TimeUS", *[f"C{i}" for i in range(1, 15)]])),
    "MOTB": (154, "QffffB", "TimeUS,LiftMax,BatVolt,ThLimit,ThrAvMx,FailFlags"),
}


def _df_dtype(fmt: str, cols: str) -> np.dtype[Any]:
    fields: list[Any] = [("h", "u1", (3,))]
    for ch, name in zip(fmt, cols.split(","), strict=True):
        dt, count, _ = FORMAT_CHARS[ch]
        fields.append((name, dt, (count,)) if count > 1 else (name, dt))
    return np.dtype(fields)


def _df_rows(name: str, t_us: npt.NDArray[np.int64], values: dict[str, Any]) -> np.ndarray:
    """Records of one message type; ``values`` in physical units (the format's scale undone)."""
    tid, fmt, cols = DF_MESSAGES[name]
    dtype = _df_dtype(fmt, cols)
    rec = np.zeros(len(t_us), dtype=dtype)
    rec["h"] = (HEADER[0], HEADER[1], tid)
    rec["TimeUS"] = t_us
    for ch, col in zip(fmt, cols.split(","), strict=True):
        if col in values and col != "TimeUS":
            scale = FORMAT_CHARS[ch][2]
            v = np.asarray(values[col])
            rec[col] = np.round(v / scale) if scale is not None else v
    return rec


def write_dataflash(result: SimResult, path: str | Path, vehicle: Vehicle | None = None) -> None:
    """Write a simulation as an ArduPilot DataFlash log (see the module docstring).

    Args:
        result: The simulation.
        path: The ``.bin`` file (overwritten).
        vehicle: The vehicle (default: the cube of the scenario's parameters).

    Raises:
        SimulationError: For a vehicle that is not the cube.
        OSError: When the file cannot be written.
    """
    v = vehicle or cube(result.scenario.params.vehicle)
    _check(v)
    boot = result.scenario.start_time_ns - BOOT_LEAD_NS
    sig = _signals(result)
    t_act, pwm, hover = outputs(result, v)
    params = ardupilot_params(v, hover)
    formats = [("FMT", (FMT_TYPE, "BBnNZ", "Type,Length,Name,Format,Columns"))]
    formats += list(DF_MESSAGES.items())
    head = b"".join(
        HEADER
        + bytes([FMT_TYPE])
        + FMT_STRUCT.pack(tid, _df_dtype(f, c).itemsize, n.encode(), f.encode(), c.encode())
        for n, (tid, f, c) in formats
    )
    groups: list[np.ndarray] = []
    times: list[npt.NDArray[np.int64]] = []
    names = sorted(params)
    t0 = np.full(len(names), 1000, np.int64)
    groups.append(
        _df_rows(
            "PARM",
            t0,
            {"Name": [n.encode()[:16] for n in names], "Value": [params[n] for n in names]},
        )
    )
    times.append(t0)
    t_imu, gyro = sig["gyro"]
    _, acc = sig["accel"]
    ti = (t_imu - boot) // 1000
    n = len(ti)
    imu = {f"Gyr{a}": gyro[:, i] for i, a in enumerate("XYZ")}
    imu |= {f"Acc{a}": acc[:, i] for i, a in enumerate("XYZ")}
    imu |= {"I": np.zeros(n), "T": np.full(n, 40.0), "GH": np.ones(n), "AH": np.ones(n)}
    groups.append(_df_rows("IMU", ti, imu))
    times.append(ti)
    deg = np.degrees(gyro)
    groups.append(_df_rows("RATE", ti, {"R": deg[:, 0], "P": deg[:, 1], "Y": deg[:, 2]}))
    times.append(ti)
    t_att, q = sig["att"]
    ta = (t_att - boot) // 1000
    e = np.degrees(_euler(q))
    groups.append(_df_rows("ATT", ta, {"Roll": e[:, 0], "Pitch": e[:, 1], "Yaw": e[:, 2] % 360.0}))
    times.append(ta)
    tr = (t_act - boot) // 1000
    groups.append(_df_rows("RCOU", tr, {f"C{i + 1}": pwm[:, i] for i in range(pwm.shape[1])}))
    times.append(tr)
    step = max(1, result.scenario.rates.control // 10)
    tm = tr[::step]
    ones = np.ones(len(tm))
    groups.append(
        _df_rows("MOTB", tm, {"LiftMax": ones, "BatVolt": ones, "ThLimit": ones, "ThrAvMx": ones})
    )
    times.append(tm)
    Path(path).write_bytes(head + _interleave(groups, times))


def _interleave(groups: list[np.ndarray], times: list[npt.NDArray[np.int64]]) -> bytes:
    """Fixed-size record groups merged into one byte string in time order (stable by group)."""
    all_t = np.concatenate(times)
    lens = np.concatenate([np.full(len(g), g.dtype.itemsize, np.int64) for g in groups])
    order = np.argsort(all_t, kind="stable")
    start_sorted = np.zeros(len(all_t), np.int64)
    np.cumsum(lens[order][:-1], out=start_sorted[1:])
    start = np.empty_like(start_sorted)
    start[order] = start_sorted
    out = np.empty(int(lens.sum()), np.uint8)
    pos = 0
    for g in groups:
        rows = g.view(np.uint8).reshape(len(g), g.dtype.itemsize)
        dest = start[pos : pos + len(g), None] + np.arange(g.dtype.itemsize)[None, :]
        out[dest] = rows
        pos += len(g)
    return out.tobytes()


# ------------------------------------------------------------------ MAVLink tlog


def write_tlog(result: SimResult, path: str | Path, vehicle: Vehicle | None = None) -> None:
    """Write a simulation as an ArduPilot MAVLink telemetry log (see the module docstring).

    Args:
        result: The simulation.
        path: The ``.tlog`` file (overwritten).
        vehicle: The vehicle (default: the cube of the scenario's parameters).

    Raises:
        SimulationError: For a vehicle that is not the cube.
        OSError: When the file cannot be written.
    """
    import os

    os.environ.setdefault("MAVLINK20", "1")
    from pymavlink.dialects.v20 import ardupilotmega as mav_mod

    v = vehicle or cube(result.scenario.params.vehicle)
    _check(v)
    boot = result.scenario.start_time_ns - BOOT_LEAD_NS
    mav = mav_mod.MAVLink(None, srcSystem=1, srcComponent=1)
    sig = _signals(result)
    t_act, pwm, hover = outputs(result, v)
    params = ardupilot_params(v, hover)
    msgs: list[tuple[int, Any]] = []
    t_first = int(t_act[0]) // 1000 if len(t_act) else 0
    msgs.append((t_first, mav_mod.MAVLink_heartbeat_message(2, 3, 0, 0, 4, 3)))
    names = sorted(params)
    for i, n in enumerate(names):
        msgs.append(
            (t_first, mav_mod.MAVLink_param_value_message(n.encode(), params[n], 9, len(names), i))
        )
    t_imu, gyro = sig["gyro"]
    _, acc = sig["accel"]
    mg = np.round(acc / 9.80665e-3).astype(int).tolist()
    mrad = np.round(gyro * 1000.0).astype(int).tolist()
    for t, a, g in zip((t_imu // 1000).tolist(), mg, mrad, strict=True):
        msgs.append((t, mav_mod.MAVLink_raw_imu_message(t - boot // 1000, *a, *g, 0, 0, 0, 0, 0)))
    t_att, q = sig["att"]
    for t, e in zip((t_att // 1000).tolist(), _euler(q).tolist(), strict=True):
        ms = ((t - boot // 1000) // 1000) & 0xFFFFFFFF
        msgs.append((t, mav_mod.MAVLink_attitude_message(ms, *e, 0.0, 0.0, 0.0)))
    width = pwm.shape[1]
    for t, row in zip((t_act // 1000).tolist(), pwm.astype(int).tolist(), strict=True):
        ch = row + [0] * (16 - width)
        us = (t - boot // 1000) & 0xFFFFFFFF
        msgs.append((t, mav_mod.MAVLink_servo_output_raw_message(us, 0, *ch)))
    msgs.sort(key=lambda m: m[0])
    out = bytearray()
    for seq, (t, m) in enumerate(msgs):
        mav.seq = seq & 0xFF
        out += struct.pack(">Q", t) + m.pack(mav)
    Path(path).write_bytes(bytes(out))

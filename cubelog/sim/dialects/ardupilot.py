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

_STRUCT_NP = {"Q": "<u8", "q": "<i8", "I": "<u4", "i": "<i4", "H": "<u2", "h": "<i2"}
_STRUCT_NP |= {"B": "u1", "b": "i1", "f": "<f4", "d": "<f8", "c": "S1"}


def _payload_dtype(cls: Any) -> np.dtype[Any]:
    """The wire layout of a pymavlink message class (fields in wire order, all extensions)."""
    import re

    codes = re.findall(r"(\d*)([a-zA-Z])", cls.unpacker.format)
    fields: list[Any] = []
    for name, (count, ch) in zip(cls.ordered_fieldnames, codes, strict=True):
        if ch == "s":
            fields.append((name, f"S{int(count or 1)}"))
        elif count and int(count) > 1:
            fields.append((name, _STRUCT_NP[ch], (int(count),)))
        else:
            fields.append((name, _STRUCT_NP[ch]))
    return np.dtype(fields)


def _x25(data: npt.NDArray[np.uint8]) -> npt.NDArray[np.uint32]:
    """MAVLink's CRC-16/MCRF4XX of every row of (n, k) bytes, vectorised over the rows."""
    crc: npt.NDArray[np.uint32] = np.full(len(data), 0xFFFF, np.uint32)
    for k in range(data.shape[1]):
        tmp = (data[:, k].astype(np.uint32) ^ (crc & 0xFF)) & 0xFF
        tmp = (tmp ^ (tmp << 4)) & 0xFF
        crc = (((crc >> 8) ^ (tmp << 8) ^ (tmp << 3) ^ (tmp >> 4)) & 0xFFFF).astype(np.uint32)
    return crc


def _frames(
    cls: Any, t_us: npt.NDArray[np.int64], seq: npt.NDArray[np.int64], values: dict[str, Any]
) -> np.ndarray:
    """tlog records (8-byte big-endian time, MAVLink v2 frame with the full payload) of one
    message type, packed as numpy rows (the same bytes pymavlink packs, untruncated)."""
    pdt = _payload_dtype(cls)
    n = len(t_us)
    rec = np.zeros(
        n,
        dtype=np.dtype([("t", ">u8"), ("hdr", "u1", (10,)), ("payload", pdt), ("crc", "<u2")]),
    )
    rec["t"] = t_us
    hdr = rec["hdr"]
    hdr[:, 0] = 0xFD
    hdr[:, 1] = pdt.itemsize
    hdr[:, 4] = seq & 0xFF
    hdr[:, 5] = 1
    hdr[:, 6] = 1
    hdr[:, 7] = cls.id & 0xFF
    hdr[:, 8] = (cls.id >> 8) & 0xFF
    hdr[:, 9] = (cls.id >> 16) & 0xFF
    for name, v in values.items():
        rec["payload"][name] = v
    raw = rec.view(np.uint8).reshape(n, rec.dtype.itemsize)
    body = raw[:, 9 : 18 + pdt.itemsize]  # header after the magic byte, then the payload
    extra = np.full((n, 1), cls.crc_extra, np.uint8)
    rec["crc"] = _x25(np.hstack([body, extra])).astype(np.uint16)
    return rec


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
    from pymavlink.dialects.v20 import ardupilotmega as mav

    v = vehicle or cube(result.scenario.params.vehicle)
    _check(v)
    boot_us = (result.scenario.start_time_ns - BOOT_LEAD_NS) // 1000
    sig = _signals(result)
    t_act, pwm, hover = outputs(result, v)
    params = ardupilot_params(v, hover)
    names = sorted(params)
    t0 = int(t_act[0]) // 1000 if len(t_act) else 0
    t_imu = np.asarray(sig["gyro"][0]) // 1000
    t_att = np.asarray(sig["att"][0]) // 1000
    t_out = t_act // 1000
    plan: list[tuple[Any, npt.NDArray[np.int64], dict[str, Any]]] = [
        (
            mav.MAVLink_heartbeat_message,
            np.array([t0], np.int64),
            {"type": 2, "autopilot": 3, "system_status": 4, "mavlink_version": 3},
        ),
        (
            mav.MAVLink_param_value_message,
            np.full(len(names), t0, np.int64),
            {
                "param_id": [nm.encode()[:16] for nm in names],
                "param_value": [params[nm] for nm in names],
                "param_type": 9,
                "param_count": len(names),
                "param_index": np.arange(len(names)),
            },
        ),
    ]
    gyro, acc = sig["gyro"][1], sig["accel"][1]
    imu: dict[str, Any] = {"time_usec": t_imu - boot_us}
    imu |= {f"{a}acc": np.round(acc[:, i] / 9.80665e-3) for i, a in enumerate("xyz")}
    imu |= {f"{a}gyro": np.round(gyro[:, i] * 1000.0) for i, a in enumerate("xyz")}
    plan.append((mav.MAVLink_raw_imu_message, t_imu, imu))
    e = _euler(sig["att"][1])
    att: dict[str, Any] = {"time_boot_ms": ((t_att - boot_us) // 1000) & 0xFFFFFFFF}
    att |= {k: e[:, i] for i, k in enumerate(("roll", "pitch", "yaw"))}
    plan.append((mav.MAVLink_attitude_message, t_att, att))
    srv: dict[str, Any] = {"time_usec": (t_out - boot_us) & 0xFFFFFFFF}
    srv |= {f"servo{i + 1}_raw": pwm[:, i] for i in range(pwm.shape[1])}
    plan.append((mav.MAVLink_servo_output_raw_message, t_out, srv))
    times = [t for _, t, _ in plan]
    all_t = np.concatenate(times)
    rank = np.empty(len(all_t), np.int64)
    rank[np.argsort(all_t, kind="stable")] = np.arange(len(all_t))
    groups, pos = [], 0
    for cls, t, vals in plan:
        groups.append(_frames(cls, t, rank[pos : pos + len(t)], vals))
        pos += len(t)
    Path(path).write_bytes(_interleave(groups, times))

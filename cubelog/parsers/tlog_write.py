"""MAVLink tlog writer: cubelog-schema topics as standard MAVLink v2 messages, and back.

:func:`write` frames the messages in bulk from numpy payloads built with pymavlink's definitions
(byte-identical to pymavlink's ``pack``) or packs them with pymavlink one at a time;
:func:`schema_topics` maps a tlog read back to the schema topics. See
:mod:`cubelog.parsers.tlog` and ``docs/formats-mavlink.md``.
"""

from __future__ import annotations

import struct
import warnings
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from cubelog import schema
from cubelog.parsers import _mavframe as mf
from cubelog.parsers.base import LogMeta, ParsedLog
from cubelog.parsers.tlog_dialect import META_PREFIX, _dialect, _mavlink
from cubelog.table import Topic

# array_id and name of the DEBUG_FLOAT_ARRAY messages, by schema topic.
DEBUG_ARRAYS: dict[str, tuple[int, str]] = {
    schema.SETPOINT.name: (1, "SETPOINT"),
    schema.SERVO_MEAS.name: (2, "SERVO_MEAS"),
    schema.WRENCH_DES.name: (3, "WRENCH_DES"),
    schema.DITHER.name: (4, "DITHER"),
    schema.COM_EST.name: (5, "COM_EST"),
    schema.COM_TRUE.name: (6, "COM_TRUE"),
}


# ACTUATOR_OUTPUT_STATUS: schema topic -> (active bitmask, first actuator index)
ACTUATOR_BLOCKS: dict[str, tuple[int, int]] = {
    schema.THRUST_CMD.name: (0x0F, 0),
    schema.SERVO_CMD.name: (0x30, 4),
}


SYSID = 1
COMPID = 1


def _cols(topic: Topic, names: Sequence[str]) -> npt.NDArray[np.float64]:
    try:
        return np.column_stack([np.asarray(topic.columns[c], dtype=np.float64) for c in names])
    except KeyError as exc:
        raise ValueError(f"topic {topic.name}: missing column {exc}") from None


def _builders(topic: Topic, t0_us: int) -> tuple[Any, list[Any]]:
    """The pymavlink message class and per-row argument tuples of one schema topic."""
    mod = _mavlink()
    spec = schema.BY_NAME[topic.name]
    fields = list(spec.fields)
    t_us = (np.asarray(topic.time_ns, dtype=np.int64) // 1000).tolist()
    x = _cols(topic, fields).tolist() if len(topic) else []
    args: list[tuple[Any, ...]]
    if topic.name == schema.IMU.name:
        cls = mod.MAVLink_highres_imu_message
        args = [
            (t, r[3], r[4], r[5], r[0], r[1], r[2], 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0x3F, 0)
            for t, r in zip(t_us, x, strict=True)
        ]
    elif topic.name == schema.ATTITUDE.name:
        cls = mod.MAVLink_attitude_quaternion_message
        z4 = [0.0, 0.0, 0.0, 0.0]
        args = [
            (((t - t0_us) // 1000) & 0xFFFFFFFF, r[3], r[0], r[1], r[2], 0.0, 0.0, 0.0, z4)
            for t, r in zip(t_us, x, strict=True)
        ]
    elif topic.name == schema.MOCAP_POSE.name:
        cls = mod.MAVLink_att_pos_mocap_message
        cov = [float("nan")] + [0.0] * 20
        args = [
            (t, [r[6], r[3], r[4], r[5]], r[0], r[1], r[2], cov)
            for t, r in zip(t_us, x, strict=True)
        ]
    elif topic.name in ACTUATOR_BLOCKS:
        cls = mod.MAVLink_actuator_output_status_message
        active, first = ACTUATOR_BLOCKS[topic.name]
        pre = [0.0] * first
        post = [0.0] * (32 - first - len(fields))
        args = [(t, active, pre + r + post) for t, r in zip(t_us, x, strict=True)]
    elif topic.name in DEBUG_ARRAYS:
        cls = mod.MAVLink_debug_float_array_message
        aid, label = DEBUG_ARRAYS[topic.name]
        pad = [0.0] * (58 - len(fields))
        lb = label.encode()
        args = [(t, lb, aid, r + pad) for t, r in zip(t_us, x, strict=True)]
    else:  # pragma: no cover - guarded by the caller
        raise ValueError(topic.name)
    return cls, args


def _text_msgs(meta: LogMeta) -> list[tuple[int, int, bytes, int]]:
    """(severity, id, text, chunk_seq) STATUSTEXT chunks holding the metadata TOML texts.

    The chunks of one text share an ``id`` and number ``chunk_seq`` 0, 1, 2 ... (MAVLink keeps
    it in a uint8: it counts on modulo 256 for a text of more than 256 chunks)."""
    out: list[tuple[int, int, bytes, int]] = []
    for k, (key, rec) in enumerate(sorted(meta.metadata.items()), start=1):
        body = rec.get("toml")
        if body is None:
            continue
        raw = f"{META_PREFIX}{key}\n{body}".encode()
        chunks = [raw[i : i + 50] for i in range(0, len(raw), 50)]
        if len(chunks[-1]) == 50:
            chunks.append(b"")
        out.extend((7, k, c, seq & 0xFF) for seq, c in enumerate(chunks))
    return out


def _records(topic: Topic, t0_us: int) -> tuple[int, np.ndarray]:
    """The message id and the full payloads (structured array) of one schema topic."""
    mod = _mavlink()
    spec = schema.BY_NAME[topic.name]
    fields = list(spec.fields)
    x = _cols(topic, fields) if len(topic) else np.zeros((0, len(fields)))
    t_us = np.asarray(topic.time_ns, dtype=np.int64) // 1000
    if topic.name == schema.IMU.name:
        cls = mod.MAVLink_highres_imu_message
    elif topic.name == schema.ATTITUDE.name:
        cls = mod.MAVLink_attitude_quaternion_message
    elif topic.name == schema.MOCAP_POSE.name:
        cls = mod.MAVLink_att_pos_mocap_message
    elif topic.name in ACTUATOR_BLOCKS:
        cls = mod.MAVLink_actuator_output_status_message
    else:
        cls = mod.MAVLink_debug_float_array_message
    mdef = _dialect().defs[cls.id]
    rec = np.zeros(len(topic), dtype=mdef.dtype)
    if topic.name == schema.IMU.name:
        for k, f in enumerate(("xgyro", "ygyro", "zgyro", "xacc", "yacc", "zacc")):
            rec[f] = x[:, k]
        rec["time_usec"] = t_us
        rec["fields_updated"] = 0x3F
    elif topic.name == schema.ATTITUDE.name:
        rec["time_boot_ms"] = ((t_us - t0_us) // 1000) & 0xFFFFFFFF
        for k, f in enumerate(("q2", "q3", "q4", "q1")):
            rec[f] = x[:, k]
    elif topic.name == schema.MOCAP_POSE.name:
        rec["time_usec"] = t_us
        for k, f in enumerate(("x", "y", "z")):
            rec[f] = x[:, k]
        for k, j in enumerate((1, 2, 3, 0)):
            rec["q"][:, j] = x[:, 3 + k]
        rec["covariance"][:, 0] = np.nan
    elif topic.name in ACTUATOR_BLOCKS:
        active, first = ACTUATOR_BLOCKS[topic.name]
        rec["time_usec"] = t_us
        rec["active"] = active
        rec["actuator"][:, first : first + len(fields)] = x
    else:
        aid, label = DEBUG_ARRAYS[topic.name]
        rec["time_usec"] = t_us
        rec["name"] = label.encode()
        rec["array_id"] = aid
        rec["data"][:, : len(fields)] = x
    return int(cls.id), rec


def _head_frames(meta: LogMeta, mav: Any) -> list[bytes]:
    """PARAM_VALUE and STATUSTEXT (metadata) frames, packed by pymavlink."""
    mod = _mavlink()
    frames: list[bytes] = []
    names = sorted(meta.params)
    for i, pname in enumerate(names):
        msg = mod.MAVLink_param_value_message(
            pname.encode()[:16], float(meta.params[pname]), 9, len(names), i
        )
        mav.seq = len(frames) & 0xFF
        frames.append(msg.pack(mav))
    for sev, tid, txt, seq in _text_msgs(meta):
        msg = mod.MAVLink_statustext_message(sev, txt, tid, seq)
        mav.seq = len(frames) & 0xFF
        frames.append(msg.pack(mav))
    return frames


def write(
    path: str | Path,
    topics: Sequence[Topic],
    meta: LogMeta | None = None,
    engine: str = "numpy",
) -> None:
    """Write cubelog-schema topics as a MAVLink v2 tlog.

    Topics: ``/imu`` -> HIGHRES_IMU, ``/attitude`` -> ATTITUDE_QUATERNION, ``/mocap/pose`` ->
    ATT_POS_MOCAP, thrust and servo commands -> ACTUATOR_OUTPUT_STATUS (``active`` 0x0F and
    0x30), the other schema topics -> DEBUG_FLOAT_ARRAY (``array_id`` 1..6). Parameters become
    PARAM_VALUE (float32, names cut to 16 bytes) and metadata TOML texts chunked STATUSTEXT, all
    at the first timestamp, packed by pymavlink. Records are in time order, sequence numbers
    count up, source 1/1. Topics not in the schema are skipped with a warning.

    Args:
        path: Output file (overwritten).
        topics: Schema topics (absolute ``time_ns``).
        meta: Parameters and metadata to store.
        engine: ``"numpy"`` (default): payloads built as numpy structured arrays from
            pymavlink's message definitions and framed in one compiled pass (byte-identical to
            pymavlink's ``pack``, checked by the tests); ``"pymavlink"``: every message packed
            by pymavlink (about 15x slower).

    Raises:
        ValueError: When a schema topic lacks one of its columns, or for an unknown engine.
        OSError: When the file cannot be written.
    """
    if engine not in ("numpy", "pymavlink"):
        raise ValueError(f"unknown engine {engine!r}")
    mod = _mavlink()
    meta = meta or LogMeta()
    use = []
    for t in topics:
        if t.name in schema.BY_NAME:
            use.append(t)
        else:
            warnings.warn(
                f"tlog.write: topic {t.name} is not in the cubelog schema; skipped", stacklevel=2
            )
    firsts = [int(t.time_ns[0]) for t in use if len(t)]
    if meta.start_ns is not None:
        firsts.append(int(meta.start_ns))
    t0_us = (min(firsts) // 1000) if firsts else 0
    mav = mod.MAVLink(None, srcSystem=SYSID, srcComponent=COMPID)
    head = _head_frames(meta, mav)
    head_bytes = b"".join(struct.pack(">Q", t0_us) + f for f in head)
    times = [np.asarray(t.time_ns, dtype=np.int64) // 1000 for t in use]
    sizes = [len(tt) for tt in times]
    all_t = np.concatenate(times) if times else np.empty(0, np.int64)
    order = np.argsort(all_t, kind="stable")
    if engine == "pymavlink":
        _write_pymavlink(path, use, t0_us, head_bytes, len(head), order, all_t, sizes, mav)
        return
    rank = np.empty(all_t.size, np.int64)
    rank[order] = np.arange(all_t.size)
    blocks: list[tuple[int, np.ndarray, npt.NDArray[np.int64]]] = []
    lens = np.empty(all_t.size, np.int64)
    pos = 0
    for t, size in zip(use, sizes, strict=True):
        msgid, rec = _records(t, t0_us)
        rows = rec.view(np.uint8).reshape(size, rec.dtype.itemsize)
        nz = rows != 0
        last = rows.shape[1] - np.argmax(nz[:, ::-1], axis=1)
        plen = np.where(nz.any(axis=1), last, 1).astype(np.int64)
        blocks.append((msgid, rows, plen))
        lens[pos : pos + size] = 20 + plen
        pos += size
    dest_sorted = np.zeros(all_t.size, np.int64)
    if all_t.size:
        np.cumsum(lens[order][:-1], out=dest_sorted[1:])
    dest = dest_sorted[rank] + len(head_bytes)
    out = np.empty(len(head_bytes) + int(lens.sum()), np.uint8)
    out[: len(head_bytes)] = np.frombuffer(head_bytes, np.uint8)
    d = _dialect()
    pos = 0
    for (msgid, rows, plen), tt in zip(blocks, times, strict=True):
        sl = slice(pos, pos + tt.size)
        mf.pack_tlog_v2(
            rows,
            plen,
            tt,
            rank[sl] + len(head),
            SYSID,
            COMPID,
            msgid,
            int(d.crc_extra[msgid]),
            dest[sl],
            out,
        )
        pos += tt.size
    out.tofile(str(path))


def _write_pymavlink(
    path: str | Path,
    use: list[Topic],
    t0_us: int,
    head_bytes: bytes,
    n_head: int,
    order: npt.NDArray[np.int64],
    all_t: npt.NDArray[np.int64],
    sizes: list[int],
    mav: Any,
) -> None:
    """The pymavlink engine of :func:`write`: every data message packed by pymavlink."""
    plans = [_builders(t, t0_us) for t in use]
    which = (
        np.concatenate([np.full(n, k, np.int64) for k, n in enumerate(sizes)])
        if sizes
        else np.empty(0, np.int64)
    )
    row = np.concatenate([np.arange(n) for n in sizes]) if sizes else np.empty(0, np.int64)
    out = bytearray(head_bytes)
    seq = n_head
    for k, r, t in zip(
        which[order].tolist(), row[order].tolist(), all_t[order].tolist(), strict=True
    ):
        cls, args = plans[k]
        mav.seq = seq & 0xFF
        seq += 1
        out += struct.pack(">Q", t)
        out += cls(*args[r]).pack(mav)
    Path(path).write_bytes(bytes(out))


def schema_topics(log: ParsedLog) -> dict[str, Topic]:
    """The cubelog-schema topics of a tlog written by :func:`write`.

    HIGHRES_IMU, ATTITUDE_QUATERNION, ATT_POS_MOCAP, ACTUATOR_OUTPUT_STATUS (by ``active``) and
    DEBUG_FLOAT_ARRAY (by ``array_id``) of the plain-named (most frequent) source are mapped
    back; values are float64 holding the float32 values of the file.

    Args:
        log: A tlog read with :class:`Reader`.

    Returns:
        Schema topic name to topic, in schema order, for those present.
    """
    out: dict[str, Topic] = {}

    def put(spec: schema.TopicSpec, t: npt.NDArray[np.int64], cols: dict[str, Any]) -> None:
        units = {k: v[0] for k, v in spec.fields.items()}
        out[spec.name] = Topic(
            spec.name,
            spec.type,
            t,
            {k: np.asarray(v, dtype=np.float64) for k, v in cols.items()},
            spec.frame_id,
            units,
        )

    top = log.topics
    if "HIGHRES_IMU" in top:
        m = top["HIGHRES_IMU"]
        c = m.columns
        put(
            schema.IMU,
            m.time_ns,
            {
                "angular_velocity.x": c["xgyro"],
                "angular_velocity.y": c["ygyro"],
                "angular_velocity.z": c["zgyro"],
                "linear_acceleration.x": c["xacc"],
                "linear_acceleration.y": c["yacc"],
                "linear_acceleration.z": c["zacc"],
            },
        )
    if "ATTITUDE_QUATERNION" in top:
        m = top["ATTITUDE_QUATERNION"]
        c = m.columns
        put(
            schema.ATTITUDE,
            m.time_ns,
            {
                "quaternion.x": c["q2"],
                "quaternion.y": c["q3"],
                "quaternion.z": c["q4"],
                "quaternion.w": c["q1"],
            },
        )
    if "ATT_POS_MOCAP" in top:
        m = top["ATT_POS_MOCAP"]
        c = m.columns
        put(
            schema.MOCAP_POSE,
            m.time_ns,
            {
                "pose.position.x": c["x"],
                "pose.position.y": c["y"],
                "pose.position.z": c["z"],
                "pose.orientation.x": c["q[1]"],
                "pose.orientation.y": c["q[2]"],
                "pose.orientation.z": c["q[3]"],
                "pose.orientation.w": c["q[0]"],
            },
        )
    if "ACTUATOR_OUTPUT_STATUS" in top:
        m = top["ACTUATOR_OUTPUT_STATUS"]
        for name, (active, first) in ACTUATOR_BLOCKS.items():
            sel = m.columns["active"] == active
            spec = schema.BY_NAME[name]
            cols = {f: m.columns[f"actuator[{first + i}]"][sel] for i, f in enumerate(spec.fields)}
            if np.any(sel):
                put(spec, m.time_ns[sel], cols)
    if "DEBUG_FLOAT_ARRAY" in top:
        m = top["DEBUG_FLOAT_ARRAY"]
        for name, (aid, _label) in DEBUG_ARRAYS.items():
            sel = m.columns["array_id"] == aid
            spec = schema.BY_NAME[name]
            cols = {f: m.columns[f"data[{i}]"][sel] for i, f in enumerate(spec.fields)}
            if np.any(sel):
                put(spec, m.time_ns[sel], cols)
    return {s.name: out[s.name] for s in schema.TOPICS if s.name in out}

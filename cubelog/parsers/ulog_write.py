"""PX4 ULog writer: cubelog-schema topics as ULog messages, and back.

:func:`write` writes the header, formats, info and parameter records and the data messages
(interleaved in time order) from numpy records; :func:`ulog_topic_name` is the ULog message name
of a topic; :func:`schema_topics` maps a ULog read back to the schema topics. See
:mod:`cubelog.parsers.ulog`.
"""

from __future__ import annotations

import json
import re
import struct
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from cubelog.parsers.base import LogMeta, ParsedLog
from cubelog.parsers.ulog_format import MAGIC, MAX_RECORD
from cubelog.table import Topic

_LEVELS = {
    "EMERGENCY": 0,
    "EMERG": 0,
    "ALERT": 1,
    "CRITICAL": 2,
    "FATAL": 2,
    "ERROR": 3,
    "WARNING": 4,
    "WARN": 4,
    "NOTICE": 5,
    "INFO": 6,
    "DEBUG": 7,
}


_ARRAY_COL = re.compile(r"^(.*)\[(\d+)\]$")


def ulog_topic_name(name: str) -> str:
    """The ULog message name the writer uses for a topic.

    ``/actuators/thrust_command`` -> ``cubelog_thrust_command``, ``/imu`` -> ``cubelog_imu``,
    ``/mocap/pose`` -> ``cubelog_mocap_pose``: the last path component (the whole path for
    ``pose`` names, which are ambiguous), characters outside ``[A-Za-z0-9_]`` replaced by ``_``.

    Args:
        name: ROS topic name (or any topic name).

    Returns:
        The ULog format name.
    """
    parts = [p for p in name.split("/") if p]
    last = parts[-1] if parts else "topic"
    if last == "pose" and len(parts) > 1:
        last = "_".join(parts[-2:])
    return "cubelog_" + re.sub(r"[^A-Za-z0-9_]", "_", last)


def _field_name(col: str) -> str:
    return re.sub(r"[^A-Za-z0-9_]", "_", col)


def _ulog_type(dtype: np.dtype[Any]) -> tuple[str, str]:
    """(ULog type, numpy little-endian code) for a column dtype."""
    kind, size = dtype.kind, dtype.itemsize
    if kind == "b":
        return "bool", "u1"
    if kind == "i" and size in (1, 2, 4, 8):
        return f"int{size * 8}_t", f"<i{size}"
    if kind == "u" and size in (1, 2, 4, 8):
        return f"uint{size * 8}_t", f"<u{size}"
    if kind == "f" and size == 4:
        return "float", "<f4"
    return "double", "<f8"


def _fields_for(topic: Topic) -> list[tuple[str, str, int, list[str], str]]:
    """Group columns into ULog fields: (ulog type, field name, array size, columns, np code).

    Columns ``x[0] .. x[n-1]`` (all indices, from 0) form one array field, placed where its
    first column is; any other column is a scalar field.
    """
    groups: dict[str, list[tuple[int, str]]] = {}
    for col in topic.columns:
        m = _ARRAY_COL.match(col)
        if m:
            groups.setdefault(m.group(1), []).append((int(m.group(2)), col))
    arrays = {k for k, v in groups.items() if sorted(i for i, _ in v) == list(range(len(v)))}
    fields: list[tuple[str, str, int, list[str], str]] = []
    used: set[str] = {"timestamp"}
    done: set[str] = set()
    for col in topic.columns:
        m = _ARRAY_COL.match(col)
        if m and m.group(1) in arrays:
            key = m.group(1)
            if key in done:
                continue
            done.add(key)
            cols = [c for _, c in sorted(groups[key])]
            dtype = np.result_type(*[np.asarray(topic.columns[c]).dtype for c in cols])
            utype, code = _ulog_type(dtype)
            fields.append((utype, _unique(_field_name(key), used), len(cols), cols, code))
        else:
            utype, code = _ulog_type(np.asarray(topic.columns[col]).dtype)
            fields.append((utype, _unique(_field_name(col), used), 0, [col], code))
    return fields


def _unique(name: str, used: set[str]) -> str:
    base = name or "field"
    out = base
    i = 1
    while out in used:
        out = f"{base}_{i}"
        i += 1
    used.add(out)
    return out


def _record(msg_type: bytes, payload: bytes) -> bytes:
    if len(payload) > MAX_RECORD:
        raise ValueError(f"ULog record of {len(payload)} bytes is too long")
    return struct.pack("<HB", len(payload), msg_type[0]) + payload


def _info(key: str, value: str, multi: bool = False, continued: bool = False) -> bytes:
    raw = value.encode("utf-8")
    tk = f"char[{len(raw)}] {key}".encode()
    body = bytes([len(tk)]) + tk + raw
    if multi:
        return _record(b"M", bytes([1 if continued else 0]) + body)
    return _record(b"I", body)


def _info_records(key: str, value: str) -> list[bytes]:
    """One 'I' record, or several 'M' continuation records for a long value."""
    if len(f"char[{10**6}] {key}".encode()) > 255 or " " in key:
        return []
    raw = value.encode("utf-8")
    room = MAX_RECORD - 1 - 1 - len(f"char[{MAX_RECORD}] {key}".encode()) - 1
    if len(raw) <= room:
        return [_info(key, value)]
    out: list[bytes] = []
    start = 0
    while start < len(raw):
        end = min(start + room, len(raw))
        # do not cut inside a UTF-8 sequence
        while end < len(raw) and (raw[end] & 0xC0) == 0x80:
            end -= 1
        out.append(_info(key, raw[start:end].decode("utf-8"), True, start > 0))
        start = end
    return out


def _param(name: str, value: float) -> bytes | None:
    v = float(value)
    if v.is_integer() and -(2**31) <= v < 2**31:
        tk = f"int32_t {name}".encode()
        body = struct.pack("<i", int(v))
    else:
        tk = f"double {name}".encode()
        body = struct.pack("<d", v)
    if len(tk) > 255 or " " in name or not name:
        return None
    return _record(b"P", bytes([len(tk)]) + tk + body)


def _level(sev: str) -> int:
    s = sev.strip().upper()
    if s.isdigit():
        return max(0, min(7, int(s)))
    return _LEVELS.get(s, 6)


def write(
    path: str | Path, topics: Sequence[Topic], meta: LogMeta | None = None, native: bool = False
) -> None:
    """Write topics as a ULog file (see the module docstring for the mapping).

    Args:
        path: The ``.ulg`` file to create (overwritten).
        topics: The topics; each becomes one ULog message format and subscription.
        meta: Metadata (as info strings), parameters (``P`` records) and text (``L`` records).
        native: Write what an autopilot would (the autopilot-dialect writers): topic names are
            used as the message names, the info records are ``meta.metadata["ulog.info"]``
            (e.g. ``sys_name = "PX4"``), and no cubelog records are added.

    Raises:
        ValueError: When a topic needs a record longer than 65535 bytes or times are negative.
    """
    meta = meta or LogMeta()
    path = Path(path)
    first = [int(t.time_ns[0]) for t in topics if len(t)]
    first += [int(t[0]) for t in meta.text]
    start_us = max(0, min(first) // 1000) if first else 0

    head = bytearray(MAGIC + b"\x01" + struct.pack("<Q", start_us))
    head += _record(b"B", bytes(8) + bytes(8) + bytes(24))

    names: list[str] = []
    used_names: set[str] = set()
    plans: list[tuple[Topic, str, list[tuple[str, str, int, list[str], str]]]] = []
    for topic in topics:
        uname = _unique(topic.name if native else ulog_topic_name(topic.name), used_names)
        fields = _fields_for(topic)
        plans.append((topic, uname, fields))
        names.append(uname)
        fmt = (
            uname
            + ":uint64_t timestamp;"
            + "".join(f"{ut}[{n}] {fn};" if n else f"{ut} {fn};" for ut, fn, n, _, _ in fields)
        )
        head += _record(b"F", fmt.encode())

    infos = [_info("sys_name", "cubelog"), _info("ver_sw", "cubelog")]
    if native:
        infos = [
            r for k, v in meta.metadata.get("ulog.info", {}).items() for r in _info_records(k, v)
        ]
    for rec_name, kv in ({} if native else meta.metadata).items():
        if rec_name.startswith("ulog."):
            continue
        for key, value in kv.items():
            infos.extend(_info_records(f"{rec_name}/{key}", str(value)))
    for topic, uname, fields in [] if native else plans:
        desc = {
            "name": topic.name,
            "type": topic.type,
            "frame_id": topic.frame_id,
            "units": dict(topic.units),
            "static": {k: _jsonable(v) for k, v in topic.static.items()},
            "columns": {
                (f"{fn}[{i}]" if n else fn): col
                for _, fn, n, cols, _ in fields
                for i, col in enumerate(cols)
            },
        }
        infos.extend(_info_records(f"cubelog_topic:{uname}", json.dumps(desc)))
    for info_rec in infos:
        head += info_rec
    for pname, pvalue in meta.params.items():
        prec = _param(str(pname), pvalue)
        if prec is not None:
            head += prec
    for msg_id, uname in enumerate(names):
        head += _record(b"A", struct.pack("<BH", 0, msg_id) + uname.encode())

    # data records: one fixed-size group per topic, plus text records
    groups: list[tuple[np.ndarray, np.ndarray]] = []  # (times_us, uint8 (n, size))
    for msg_id, (topic, _uname, fields) in enumerate(plans):
        n = len(topic)
        if n == 0:
            continue
        # record header names that no field can take (field names are [A-Za-z0-9_])
        dt: list[Any] = [("@size", "<u2"), ("@type", "u1"), ("@msg_id", "<u2")]
        dt.append(("timestamp", "<u8"))
        for _ut, fn, arr, _cols, code in fields:
            dt.append((fn, code, (arr,)) if arr else (fn, code))
        dtype = np.dtype(dt)
        if dtype.itemsize - 3 > MAX_RECORD:
            raise ValueError(f"topic {topic.name}: record too long for ULog")
        t_ns = np.asarray(topic.time_ns, dtype=np.int64)
        if np.any(t_ns < 0):
            raise ValueError(f"topic {topic.name}: negative timestamps cannot be written")
        rec: np.ndarray = np.zeros(n, dtype=dtype)
        rec["@size"] = dtype.itemsize - 3
        rec["@type"] = ord("D")
        rec["@msg_id"] = msg_id
        t_us = (t_ns // 1000).astype(np.uint64)
        rec["timestamp"] = t_us
        for _ut, fn, arr, cols, _code in fields:
            if arr:
                for i, c in enumerate(cols):
                    rec[fn][:, i] = topic.columns[c]
            else:
                rec[fn] = topic.columns[cols[0]]
        groups.append((t_us, rec.view(np.uint8).reshape(n, dtype.itemsize)))
    for t, sev, txt in meta.text:
        payload = struct.pack("<BQ", ord("0") + _level(sev), max(0, int(t) // 1000))
        payload += txt.encode("utf-8")[: MAX_RECORD - 9]
        raw = np.frombuffer(_record(b"L", payload), dtype=np.uint8)
        groups.append((np.array([max(0, int(t) // 1000)], np.uint64), raw.reshape(1, -1)))

    body = _interleave(groups)
    with path.open("wb") as f:
        f.write(bytes(head))
        body.tofile(f)


def _interleave(groups: list[tuple[np.ndarray, np.ndarray]]) -> np.ndarray:
    """Merge fixed-size record groups into one byte buffer in time order (stable by group)."""
    if not groups:
        return np.zeros(0, np.uint8)
    times = np.concatenate([g[0] for g in groups])
    gid = np.concatenate([np.full(len(g[0]), i, np.int64) for i, g in enumerate(groups)])
    sizes = np.array([g[1].shape[1] for g in groups], np.int64)
    order = np.lexsort((gid, times))
    rec_size = sizes[gid]
    out_start = np.empty(len(times), np.int64)
    out_start[order] = np.concatenate(([0], np.cumsum(rec_size[order])[:-1]))
    out = np.empty(int(rec_size.sum()), np.uint8)
    pos = 0
    chunk = 1 << 16
    for _t, recs in groups:
        n, s = recs.shape
        starts = out_start[pos : pos + n]
        ar = np.arange(s, dtype=np.int64)
        for a in range(0, n, chunk):
            b = min(n, a + chunk)
            out[(starts[a:b, None] + ar).ravel()] = recs[a:b].ravel()
        pos += n
    return out


def _jsonable(value: object) -> object:
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, tuple | list):
        return [_jsonable(v) for v in value]
    if isinstance(value, np.generic):
        return value.item()
    return value


def schema_topics(log: ParsedLog) -> dict[str, Topic]:
    """Restore the original topics of a ULog written by :func:`write`.

    Topics without a ``cubelog_topic:<name>`` info record are returned unchanged.

    Args:
        log: A ULog read with :class:`Reader`.

    Returns:
        Original topic name to topic, with the original type, frame, units, static values and
        column names; times are those read (µs resolution).
    """
    info = log.meta.metadata.get("ulog.info", {})
    out: dict[str, Topic] = {}
    for name, topic in log.topics.items():
        desc_s = info.get(f"cubelog_topic:{topic.type}")
        if desc_s is None:
            multi = log.meta.metadata.get("ulog.info_multiple", {})
            desc_s = multi.get(f"cubelog_topic:{topic.type}")
        if desc_s is None:
            out[name] = topic
            continue
        try:
            desc: Mapping[str, Any] = json.loads(desc_s)
        except ValueError:
            out[name] = topic
            continue
        mapping: Mapping[str, str] = desc.get("columns", {})
        cols = {mapping.get(k, k): v for k, v in topic.columns.items()}
        static = dict(desc.get("static", {}))
        out[str(desc.get("name", name))] = Topic(
            str(desc.get("name", name)),
            str(desc.get("type", topic.type)),
            topic.time_ns,
            cols,
            str(desc.get("frame_id", "")),
            dict(desc.get("units", {})),
            static,
        )
    return out

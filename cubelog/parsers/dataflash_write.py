"""ArduPilot DataFlash (``.bin``) writer: cubelog-schema topics as standard log messages, and back.

:func:`write` writes the FMT/FMTU/UNIT/MULT header and the messages of :data:`MESSAGES` in bulk
from numpy records; :func:`schema_topics` maps a log read back to the schema topics (absolute
times). See :mod:`cubelog.parsers.dataflash`.
"""

from __future__ import annotations

import struct
import warnings
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import numpy.typing as npt

from cubelog import schema
from cubelog.parsers import _mavframe as mf
from cubelog.parsers.base import LogMeta, ParsedLog
from cubelog.parsers.dataflash_format import (
    BOOT_LEAD_US,
    FMT_STRUCT,
    FMT_TYPE,
    FORMAT_CHARS,
    HEADER,
)
from cubelog.table import Topic

_T_PARM, _T_MSG, _T_FMTU, _T_UNIT, _T_MULT, _T_CTIM, _T_CMTA = 64, 91, 177, 178, 179, 198, 199

# schema topic -> (message name, type id, column names aligned with the schema fields)
MESSAGES: dict[str, tuple[str, int, tuple[str, ...]]] = {
    schema.IMU.name: ("CIMU", 200, ("GyrX", "GyrY", "GyrZ", "AccX", "AccY", "AccZ")),
    schema.ATTITUDE.name: ("CATT", 201, ("QX", "QY", "QZ", "QW")),
    schema.MOCAP_POSE.name: ("CPOS", 202, ("PX", "PY", "PZ", "QX", "QY", "QZ", "QW")),
    schema.SETPOINT.name: ("CSPT", 203, ("PX", "PY", "PZ", "QX", "QY", "QZ", "QW")),
    schema.THRUST_CMD.name: ("CTHR", 204, ("C0", "C1", "C2", "C3")),
    schema.SERVO_CMD.name: ("CSRC", 205, ("C0", "C1")),
    schema.SERVO_MEAS.name: ("CSRM", 206, ("M0", "M1")),
    schema.WRENCH_DES.name: ("CWRN", 207, ("FX", "FY", "FZ", "TX", "TY", "TZ")),
    schema.DITHER.name: ("CDTH", 208, ("X", "Y", "Z")),
    schema.COM_EST.name: ("CCOM", 209, ("X", "Y", "Z")),
    schema.COM_TRUE.name: ("CTRU", 210, ("X", "Y", "Z")),
}


_HEAD_FORMATS: tuple[tuple[int, str, str, str], ...] = (
    (FMT_TYPE, "FMT", "BBnNZ", "Type,Length,Name,Format,Columns"),
    (_T_UNIT, "UNIT", "QbZ", "TimeUS,Id,Label"),
    (_T_MULT, "MULT", "Qbd", "TimeUS,Id,Mult"),
    (_T_FMTU, "FMTU", "QBNN", "TimeUS,FmtType,UnitIds,MultIds"),
    (_T_PARM, "PARM", "QNf", "TimeUS,Name,Value"),
    (_T_MSG, "MSG", "QZ", "TimeUS,Message"),
    (_T_CTIM, "CTIM", "QQ", "TimeUS,EpochUS"),
    (_T_CMTA, "CMTA", "QZHZ", "TimeUS,Key,Seq,Text"),
)


_UNIT_IDS = "abcdefghijklmnopqrtuvwxyzABCDEFGHIJKLMNOPQRSTUVWXYZ"


def _fmt_len(fmt: str) -> int:
    return 3 + sum(np.dtype(FORMAT_CHARS[c][0]).itemsize * FORMAT_CHARS[c][1] for c in fmt)


def _rec(t: int, body: bytes) -> bytes:
    return HEADER + bytes([t]) + body


def _fmt_record(t: int, name: str, fmt: str, cols: str) -> bytes:
    return _rec(
        FMT_TYPE, FMT_STRUCT.pack(t, _fmt_len(fmt), name.encode(), fmt.encode(), cols.encode())
    )


def _fmtu_record(t: int, units: str, mults: str, time_us: int = BOOT_LEAD_US) -> bytes:
    return _rec(_T_FMTU, struct.pack("<QB16s16s", time_us, t, units.encode(), mults.encode()))


def write(path: str | Path, topics: Sequence[Topic], meta: LogMeta | None = None) -> None:
    """Write cubelog-schema topics as a DataFlash log, one custom message type per topic.

    ``TimeUS`` is µs since "boot", 1 s before the log's first timestamp (floored to µs), so
    that no record is stamped 0; the Unix time of ``TimeUS = 0`` is stored in one ``CTIM``
    record (the reader shifts the times back to Unix time). All values are float64 (``d``).
    Parameters become PARM records (float32 values, names cut to 16 bytes); metadata texts
    become ``CMTA`` records (key, chunk number, 64-byte chunk). Topics not in the schema are
    skipped with a warning.

    Args:
        path: Output file (overwritten).
        topics: Schema topics (absolute ``time_ns``).
        meta: Parameters and metadata to store.

    Raises:
        ValueError: When a schema topic lacks one of its columns.
        OSError: When the file cannot be written.
    """
    meta = meta or LogMeta()
    use: list[Topic] = []
    for t in topics:
        if t.name in MESSAGES:
            use.append(t)
        else:
            warnings.warn(
                f"dataflash.write: topic {t.name} is not in the cubelog schema; skipped",
                stacklevel=2,
            )
    firsts = [int(t.time_ns[0]) for t in use if len(t)]
    if meta.start_ns is not None:
        firsts.append(int(meta.start_ns))
    # "boot" is 1 s before the first timestamp, so that no record is stamped TimeUS = 0
    t0_us = (min(firsts) // 1000 if firsts else 0) - BOOT_LEAD_US
    hdr_t = BOOT_LEAD_US
    # units used by the topics, plus seconds for TimeUS
    used_units = {u for t in use for u, _ in schema.BY_NAME[t.name].fields.values()}
    unit_names = list(dict.fromkeys(["s", *sorted(used_units)]))
    unit_id = {u: _UNIT_IDS[i] for i, u in enumerate(unit_names)}
    head: list[bytes] = [_fmt_record(t, n, f, c) for t, n, f, c in _HEAD_FORMATS]
    for t in use:
        name, tid, cols = MESSAGES[t.name]
        head.append(_fmt_record(tid, name, "Q" + "d" * len(cols), ",".join(("TimeUS", *cols))))
    head += [
        _rec(_T_UNIT, struct.pack("<Qb64s", hdr_t, ord(unit_id[u]), u.encode())) for u in unit_names
    ]
    head += [
        _rec(_T_MULT, struct.pack("<Qbd", hdr_t, ord(c), m))
        for c, m in (("-", 0.0), ("0", 1.0), ("F", 1e-6))
    ]
    head += [
        _fmtu_record(t, "-" * n, "-" * n)
        for t, n in (
            (_T_UNIT, 3),
            (_T_MULT, 3),
            (_T_FMTU, 4),
            (_T_PARM, 3),
            (_T_MSG, 2),
            (_T_CTIM, 2),
            (_T_CMTA, 4),
        )
    ]
    for t in use:
        spec = schema.BY_NAME[t.name]
        name, tid, cols = MESSAGES[t.name]
        uids = unit_id["s"] + "".join(unit_id[u] for u, _ in spec.fields.values())
        head.append(_fmtu_record(tid, uids, "F" + "0" * len(cols)))
    head.append(_rec(_T_CTIM, struct.pack("<QQ", hdr_t, t0_us)))
    for pname in sorted(meta.params):
        head.append(
            _rec(
                _T_PARM,
                struct.pack("<Q16sf", hdr_t, pname.encode()[:16], float(meta.params[pname])),
            )
        )
    for key, recd in sorted(meta.metadata.items()):
        body = recd.get("toml")
        if body is None:
            continue
        raw = body.encode()
        for seq, i in enumerate(range(0, max(len(raw), 1), 64)):
            head.append(
                _rec(
                    _T_CMTA,
                    struct.pack("<Q64sH64s", hdr_t, key.encode()[:64], seq, raw[i : i + 64]),
                )
            )
    head_bytes = b"".join(head)
    # data records, one structured array per topic, interleaved by time
    blocks: list[tuple[npt.NDArray[np.uint8], npt.NDArray[np.int64]]] = []
    for t in use:
        spec = schema.BY_NAME[t.name]
        name, tid, cols = MESSAGES[t.name]
        dtype = np.dtype([("h", "u1", (3,)), ("TimeUS", "<u8")] + [(c, "<f8") for c in cols])
        arr = np.empty(len(t), dtype=dtype)
        arr["h"] = (0xA3, 0x95, tid)
        t_us = np.asarray(t.time_ns, dtype=np.int64) // 1000
        arr["TimeUS"] = t_us - t0_us
        for c, fld in zip(cols, spec.fields, strict=True):
            try:
                arr[c] = np.asarray(t.columns[fld], dtype=np.float64)
            except KeyError:
                raise ValueError(f"topic {t.name}: missing column {fld!r}") from None
        blocks.append((arr.view(np.uint8).reshape(len(t), dtype.itemsize), t_us))
    n_all = sum(b[1].size for b in blocks)
    all_t = np.concatenate([b[1] for b in blocks]) if blocks else np.empty(0, np.int64)
    lens = (
        np.concatenate([np.full(b[1].size, b[0].shape[1], np.int64) for b in blocks])
        if blocks
        else np.empty(0, np.int64)
    )
    order = np.argsort(all_t, kind="stable")
    dest_sorted = np.empty(n_all, np.int64)
    if n_all:
        dest_sorted[0] = 0
        np.cumsum(lens[order][:-1], out=dest_sorted[1:])
    dest = np.empty(n_all, np.int64)
    dest[order] = dest_sorted + len(head_bytes)
    out = np.empty(len(head_bytes) + int(lens.sum()), np.uint8)
    out[: len(head_bytes)] = np.frombuffer(head_bytes, np.uint8)
    pos = 0
    for rows, tt in blocks:
        mf.scatter_rows(
            rows, np.full(tt.size, rows.shape[1], np.int64), dest[pos : pos + tt.size], out
        )
        pos += tt.size
    out.tofile(str(path))


def schema_topics(log: ParsedLog) -> dict[str, Topic]:
    """The cubelog-schema topics of a DataFlash log written by :func:`write`.

    Args:
        log: A log read with :class:`Reader`.

    Returns:
        Schema topic name to topic, in schema order, with Unix ``time_ns`` when the boot epoch
        is known (``CTIM``: already Unix; GPS: boot epoch added), else boot-relative.
    """
    clock = log.meta.metadata.get("dataflash.clock", {})
    epoch = int(clock.get("boot_epoch_ns", "0")) if clock.get("time_base") == "boot" else 0
    out: dict[str, Topic] = {}
    for spec in schema.TOPICS:
        name, _, cols = MESSAGES[spec.name]
        m = log.topics.get(name)
        if m is None or not all(c in m.columns for c in cols):
            continue
        out[spec.name] = Topic(
            spec.name,
            spec.type,
            m.time_ns + epoch,
            {
                f: np.asarray(m.columns[c], np.float64)
                for f, c in zip(spec.fields, cols, strict=True)
            },
            spec.frame_id,
            {k: v[0] for k, v in spec.fields.items()},
        )
    return out

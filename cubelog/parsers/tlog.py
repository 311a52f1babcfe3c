"""MAVLink telemetry logs (``.tlog``): a compiled reader and a pymavlink-based writer.

Format
    A tlog is a sequence of records, each an 8-byte big-endian timestamp (µs since the Unix
    epoch, the time the ground station received the frame) followed by one MAVLink v1 (``0xFE``)
    or v2 (``0xFD``) frame. Messages are those of the ``ardupilotmega`` dialect, taken from
    pymavlink's generated module (ids, wire field order, types, array lengths, CRC_EXTRA).

Reading
    :func:`cubelog.parsers._mavframe.scan_tlog` frames the whole file in one compiled pass: it
    checks magic, length, message id and the x25 CRC with CRC_EXTRA. A structurally complete
    frame with a bad CRC or an unknown id, followed by the next record, is skipped and counted
    in ``damage.bad_frames``; anything else that is not a good record (garbage, a cut) is passed
    over byte by byte until the next good frame, counted in ``damage.bytes_skipped``; a file that
    ends inside a record sets ``damage.truncated``. The payloads of each message id are copied
    into one zero-padded matrix (MAVLink v2 strips trailing zero bytes) and viewed with one numpy
    structured dtype. Each message name becomes one :class:`~cubelog.table.Topic` (``RAW_IMU``,
    ``ATTITUDE``), ``type`` = message name, ``time_ns`` = tlog timestamp × 1000 (absolute), one
    column per field in the message definition's order (arrays as ``name[i]``; char[] fields go
    to ``static`` when constant and are dropped otherwise), units from pymavlink's field units.
    When a message comes from several (sysid, compid), the most frequent source keeps the plain
    name and the others are ``NAME@sys.comp``. PARAM_VALUE also fills ``meta.params`` (last value
    wins); STATUSTEXT fills ``meta.text`` (chunked texts, ``id != 0``, are joined);
    ``meta.start_ns`` is the first record's timestamp.

Writing
    :func:`write` writes cubelog-schema topics as standard MAVLink v2 messages (see
    ``docs/formats-mavlink.md`` for the table), either framed in bulk from numpy payloads built
    with pymavlink's definitions (default, byte-identical to pymavlink's ``pack``) or packed by
    pymavlink one message at a time; :func:`schema_topics` maps them back to the schema topics.
"""

from __future__ import annotations

import os
import re
import struct
import warnings
from collections.abc import Collection, Sequence
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from cubelog import schema
from cubelog.errors import LogFormatError
from cubelog.parsers import _mavframe as mf
from cubelog.parsers.base import (
    BytesReader,
    Damage,
    LogMeta,
    ParsedLog,
    Progress,
    check_times,
)
from cubelog.table import Topic

FORMAT = "tlog"
DETECT_BYTES = 4096
# console text before the first frame: how far detection looks, and how many records in a row
PREFIX_BYTES = 65536
PREFIX_RUN = 4
_MIN_US = 0
_MAX_US = 4_102_444_800_000_000  # 2100-01-01 in µs
_SEVERITY = ("EMERGENCY", "ALERT", "CRITICAL", "ERROR", "WARNING", "NOTICE", "INFO", "DEBUG")
META_PREFIX = "cubelog-meta "
# messages that carry several keyed streams (or come in bursts): repeated stamps are no damage
MULTIPLEXED = frozenset(
    {
        "PARAM_VALUE",
        "PARAM_EXT_VALUE",
        "STATUSTEXT",
        "NAMED_VALUE_FLOAT",
        "NAMED_VALUE_INT",
        "DEBUG_VECT",
        "DEBUG_FLOAT_ARRAY",
        "ACTUATOR_OUTPUT_STATUS",
        "MISSION_ITEM",
        "MISSION_ITEM_INT",
    }
)
# for the export: message types whose repeated stamps are no damage
REPEATED_STAMPS_OK = MULTIPLEXED
# payload offset of a good frame in the second record at the latest: 2 x (8 + 10 + 13) + 255 + 2
_SECOND_RECORD_MAX = 2 * (8 + 10 + 13) + 255 + 2

_STRUCT_TO_NP = {
    "Q": "<u8",
    "q": "<i8",
    "I": "<u4",
    "i": "<i4",
    "H": "<u2",
    "h": "<i2",
    "B": "u1",
    "b": "i1",
    "f": "<f4",
    "d": "<f8",
    "c": "S1",
}


def _mavlink() -> Any:
    """pymavlink's ardupilotmega v2 dialect module (``MAVLINK20`` set before import)."""
    os.environ.setdefault("MAVLINK20", "1")
    from pymavlink.dialects.v20 import ardupilotmega

    return ardupilotmega


@dataclass(frozen=True)
class _MsgDef:
    """Decoding plan of one message id."""

    name: str
    size: int
    dtype: np.dtype[Any]
    columns: tuple[tuple[str, str, int], ...]  # (column, wire field, index or -1)
    chars: tuple[str, ...]
    units: dict[str, str]


@dataclass(frozen=True)
class _Dialect:
    crc_extra: npt.NDArray[np.int16]
    max_len: npt.NDArray[np.int16]
    defs: dict[int, _MsgDef]


def _msg_def(cls: Any) -> _MsgDef:
    fmt = cls.unpacker.format
    fmt = fmt.decode() if isinstance(fmt, bytes) else fmt
    tokens = re.findall(r"(\d*)([A-Za-z?])", fmt.lstrip("<"))
    fields: list[tuple[str, Any]] = []
    chars: list[str] = []
    kinds: dict[str, tuple[str, int]] = {}
    for fname, (count_s, code) in zip(cls.ordered_fieldnames, tokens, strict=True):
        count = int(count_s) if count_s else 1
        if code == "s":
            fields.append((fname, f"S{count}"))
            chars.append(fname)
            kinds[fname] = ("s", 1)
        elif code == "c":
            fields.append((fname, "S1"))
            chars.append(fname)
            kinds[fname] = ("s", 1)
        elif count > 1:
            fields.append((fname, (_STRUCT_TO_NP[code], (count,))))
            kinds[fname] = ("a", count)
        else:
            fields.append((fname, _STRUCT_TO_NP[code]))
            kinds[fname] = ("n", 1)
    dtype = np.dtype(fields)
    if dtype.itemsize != cls.unpacker.size:
        raise ValueError(f"{cls.msgname}: dtype size {dtype.itemsize} != {cls.unpacker.size}")
    cols: list[tuple[str, str, int]] = []
    units: dict[str, str] = {}
    field_units = getattr(cls, "fieldunits_by_name", {}) or {}
    for fname in cls.fieldnames:
        kind, count = kinds[fname]
        if kind == "s":
            continue
        unit = field_units.get(fname)
        if kind == "a":
            for i in range(count):
                cols.append((f"{fname}[{i}]", fname, i))
                if unit:
                    units[f"{fname}[{i}]"] = unit
        else:
            cols.append((fname, fname, -1))
            if unit:
                units[fname] = unit
    return _MsgDef(cls.msgname, int(cls.unpacker.size), dtype, tuple(cols), tuple(chars), units)


@lru_cache(maxsize=1)
def _dialect() -> _Dialect:
    mod = _mavlink()
    top = max(mod.mavlink_map) + 1
    crc_extra = np.full(top, -1, dtype=np.int16)
    max_len = np.zeros(top, dtype=np.int16)
    defs: dict[int, _MsgDef] = {}
    for mid, cls in mod.mavlink_map.items():
        crc_extra[mid] = cls.crc_extra
        max_len[mid] = cls.unpacker.size
        defs[mid] = _msg_def(cls)
    return _Dialect(crc_extra, max_len, defs)


@dataclass
class _Frames:
    pos: npt.NDArray[np.int64]
    plen: npt.NDArray[np.int16]
    mid: npt.NDArray[np.int32]
    src: npt.NDArray[np.int32]
    ts: npt.NDArray[np.int64]
    bad_frames: int
    bytes_skipped: int
    truncated: bool
    end: int


def scan(data: npt.NDArray[np.uint8]) -> _Frames:
    """Frame a whole tlog held in memory.

    Args:
        data: The file as a ``uint8`` array.

    Returns:
        The good frames (payload offset, length, id, source, timestamp µs) and damage counts.
    """
    d = _dialect()
    n = int(data.shape[0])
    cap = n // 16 + 1
    pos = np.empty(cap, np.int64)
    plen = np.empty(cap, np.int16)
    mid = np.empty(cap, np.int32)
    src = np.empty(cap, np.int32)
    ts = np.empty(cap, np.int64)
    stats = np.zeros(6, np.int64)
    stats[5] = 1
    k = mf.scan_tlog(data, 0, d.crc_extra, d.max_len, pos, plen, mid, src, ts, stats)
    return _Frames(
        pos[:k],
        plen[:k],
        mid[:k],
        src[:k],
        ts[:k],
        int(stats[0]),
        int(stats[1]),
        bool(stats[2]),
        int(stats[4]),
    )


def detect(path: Path, head: bytes) -> bool:
    """Whether a file is a MAVLink tlog, by content.

    Either the file starts with an 8-byte big-endian timestamp between 1970 and 2100 followed
    by a MAVLink magic byte, and the framing scan of its first 4 KiB finds good frames (known
    message, good CRC) from the first or second record on: at least two, or one in a file that
    small; or, after other bytes (console text), a run of good records starts within the first
    64 KiB (:func:`first_frame`).

    Args:
        path: The file (up to 4 KiB are read).
        head: The first bytes of the file.

    Returns:
        True when the content is a tlog.
    """
    framed = len(head) >= 9 and head[8] in (mf.MAGIC_V1, mf.MAGIC_V2)
    if framed and _MIN_US <= int.from_bytes(head[:8], "big") < _MAX_US:
        try:
            if path.is_dir():
                return False
            with path.open("rb") as f:
                buf = f.read(DETECT_BYTES)
        except OSError:
            return False
        fr = scan(np.frombuffer(buf, dtype=np.uint8).copy())
        early = bool(fr.pos.size) and fr.pos[0] <= _SECOND_RECORD_MAX
        if early and (fr.pos.size >= 2 or len(buf) < DETECT_BYTES):
            return True
    return first_frame(path) is not None


def first_frame(path: Path) -> int | None:
    """Where the first run of tlog records starts within the first ``PREFIX_BYTES`` of a file
    whose first bytes are not MAVLink (MAVProxy writes console text before the first frame).

    A run is ``PREFIX_RUN`` records back to back, each a timestamp between 1970 and 2100 and a
    frame of a known message with a good CRC; a shorter file qualifies with two.

    Returns:
        The byte offset of the first record of the run, or None.
    """
    try:
        if path.is_dir():
            return None
        with path.open("rb") as f:
            buf = f.read(PREFIX_BYTES + DETECT_BYTES)
    except OSError:
        return None
    if not buf:
        return None
    fr = scan(np.frombuffer(buf, dtype=np.uint8).copy())
    if fr.pos.size < 2:
        return None
    # a record is 8 bytes of time plus the frame; back to back = the next record starts where
    # this frame ends (payload offset + payload + CRC (+ signature), header before the payload)
    good_t = (fr.ts >= _MIN_US) & (fr.ts < _MAX_US)
    starts = _record_starts(np.frombuffer(buf, dtype=np.uint8), fr)
    ends = _record_ends(np.frombuffer(buf, dtype=np.uint8), fr)
    adjacent = np.zeros(fr.pos.size, dtype=bool)
    adjacent[:-1] = ends[:-1] == starts[1:]
    need = PREFIX_RUN if len(buf) >= PREFIX_BYTES else 2
    run = 0
    for i in np.flatnonzero(good_t).tolist():
        if starts[i] > PREFIX_BYTES:
            break
        run = run + 1 if run and adjacent[i - 1] and good_t[i - 1] else 1
        if run >= need:
            return int(starts[i - run + 1])
    return None


def _record_starts(data: npt.NDArray[np.uint8], fr: _Frames) -> npt.NDArray[np.int64]:
    """Byte offset of each record (its 8-byte timestamp) from the payload offsets."""
    v2 = data[np.maximum(fr.pos - 10, 0)] == mf.MAGIC_V2
    return fr.pos - np.where(v2, 10, 6) - 8


def _record_ends(data: npt.NDArray[np.uint8], fr: _Frames) -> npt.NDArray[np.int64]:
    """Byte offset just past each record."""
    hdr = np.where(data[np.maximum(fr.pos - 10, 0)] == mf.MAGIC_V2, 10, 6)
    signed = (hdr == 10) & ((data[np.maximum(fr.pos - 8, 0)] & 1) == 1)
    return fr.pos + fr.plen.astype(np.int64) + 2 + np.where(signed, 13, 0)


def _fill_times(t: npt.NDArray[np.int64]) -> npt.NDArray[np.int64]:
    """Replace -1 entries by the previous valid one (leading ones by the first valid one)."""
    valid = t >= 0
    if not np.any(valid):
        return np.zeros_like(t)
    pos = np.where(valid, np.arange(t.size), 0)
    np.maximum.accumulate(pos, out=pos)
    out = t[pos]
    first = int(np.argmax(valid))
    out[:first] = t[first]
    return out


def _decode_str(raw: bytes) -> str:
    return raw.split(b"\0", 1)[0].decode("utf-8", "replace")


class Reader(BytesReader):
    """Reads a MAVLink tlog with compiled framing and bulk per-message decoding.

    Args:
        path: The ``.tlog`` file.
    """

    EXPECTED = "a MAVLink tlog"

    def read(
        self, topics: Collection[str] | None = None, progress: Progress | None = None
    ) -> ParsedLog:
        """Parse the whole log.

        Args:
            topics: Only decode these topics (``RAW_IMU``, ``HEARTBEAT@255.190``) or message
                names (all sources); the others are listed in ``undecoded``.
            progress: Called with (bytes done, total bytes).

        Returns:
            The topics, metadata and damage.

        Raises:
            LogFormatError: When the file holds no good MAVLink frame at all.
        """
        if self._data is None:
            self.open()
        data = self._data
        assert data is not None
        total = int(data.size)
        if progress:
            progress(0, total)
        fr = scan(data)
        if progress:
            progress(total, total)
        if fr.pos.size == 0:
            raise LogFormatError(self.path, "no MAVLink frame with a good CRC found", 0)
        damage = Damage(
            bad_frames=fr.bad_frames, bytes_skipped=fr.bytes_skipped, truncated=fr.truncated
        )
        if fr.bad_frames:
            damage.warn(f"{fr.bad_frames} frame(s) with a bad CRC or unknown message id skipped")
        lead = int(_record_starts(data, fr)[0]) if fr.pos.size else 0
        if lead > 0:
            damage.warn(
                f"the first {lead} byte(s) are not MAVLink records (console text?); skipped"
            )
        if fr.bytes_skipped > lead:
            damage.warn(
                f"{fr.bytes_skipped - lead} byte(s) of garbage skipped while resynchronising"
            )
        if fr.truncated:
            damage.warn(f"the file ends inside a record at byte {fr.end} (truncated)")
        odd = (fr.ts < _MIN_US) | (fr.ts >= _MAX_US)
        if np.any(odd):
            n_odd = int(np.count_nonzero(odd))
            damage.warn(
                f"{n_odd} record(s) with a timestamp outside 1970-2100; "
                "given the previous record's time"
            )
            fr.ts = _fill_times(np.where(odd, -1, fr.ts))
        meta = LogMeta(start_ns=int(fr.ts[0]) * 1000)
        try:
            result, undecoded = _decode(data, fr, topics, meta, damage)
        except (ValueError, KeyError, IndexError, TypeError, OverflowError, MemoryError) as exc:
            # a safety net: damaged input must never surface as a raw exception
            raise LogFormatError(self.path, f"cannot decode frames: {exc!r}") from None
        return ParsedLog(str(self.path), FORMAT, result, meta, damage, undecoded)


def _decode(
    data: npt.NDArray[np.uint8],
    fr: _Frames,
    wanted: Collection[str] | None,
    meta: LogMeta,
    damage: Damage,
) -> tuple[dict[str, Topic], dict[str, tuple[str, int]]]:
    d = _dialect()
    key = fr.mid.astype(np.int64) << 16 | fr.src.astype(np.int64)
    order = np.argsort(key, kind="stable")
    skey = key[order]
    uniq, starts, counts = np.unique(skey, return_index=True, return_counts=True)
    groups: dict[int, list[tuple[int, npt.NDArray[np.int64]]]] = {}
    for u, s, c in zip(uniq.tolist(), starts.tolist(), counts.tolist(), strict=True):
        groups.setdefault(u >> 16, []).append((u & 0xFFFF, order[s : s + c]))
    wanted_set = set(wanted) if wanted is not None else None
    named: list[tuple[int, str, int, npt.NDArray[np.int64]]] = []
    for msgid, srcs in groups.items():
        mdef = d.defs[msgid]
        srcs.sort(key=lambda x: (-len(x[1]), x[0]))
        for rank, (src, idx) in enumerate(srcs):
            name = mdef.name if rank == 0 else f"{mdef.name}@{src >> 8}.{src & 0xFF}"
            named.append((int(idx[0]), name, msgid, idx))
    named.sort()
    result: dict[str, Topic] = {}
    undecoded: dict[str, tuple[str, int]] = {}
    texts: list[tuple[int, int, int, int, int, bytes]] = []
    params: list[tuple[int, bytes, float]] = []
    for _, name, msgid, idx in named:
        mdef = d.defs[msgid]
        special = mdef.name in ("PARAM_VALUE", "STATUSTEXT")
        keep = wanted_set is None or name in wanted_set or mdef.name in wanted_set
        if not keep and not special:
            undecoded[name] = (mdef.name, int(idx.size))
            continue
        rows = np.empty((idx.size, mdef.size), dtype=np.uint8)  # gather_rows zero-pads
        mf.gather_rows(data, fr.pos[idx], fr.plen[idx].astype(np.int64), rows)
        rec = rows.view(mdef.dtype).reshape(idx.size)
        time_ns = fr.ts[idx] * 1000
        if mdef.name == "PARAM_VALUE":
            params.extend(
                zip(
                    idx.tolist(), rec["param_id"].tolist(), rec["param_value"].tolist(), strict=True
                )
            )
        elif mdef.name == "STATUSTEXT":
            for t, sev, txt, tid, seq, i in zip(
                time_ns.tolist(),
                rec["severity"].tolist(),
                rec["text"].tolist(),
                rec["id"].tolist(),
                rec["chunk_seq"].tolist(),
                idx.tolist(),
                strict=True,
            ):
                texts.append((i, t, sev, tid, seq, txt))
        if not keep:
            undecoded[name] = (mdef.name, int(idx.size))
            continue
        cols: dict[str, np.ndarray] = {}
        for col, fname, i in mdef.columns:
            cols[col] = np.ascontiguousarray(rec[fname] if i < 0 else rec[fname][:, i])
        static: dict[str, object] = {}
        for fname in mdef.chars:
            v = rec[fname]
            if v.size and bool(np.all(v == v[0])):
                static[fname] = _decode_str(bytes(v[0]))
        topic = Topic(name, mdef.name, time_ns, cols, units=dict(mdef.units), static=static)
        result[name] = _check_times(topic, damage, mdef.name in MULTIPLEXED)
    params.sort(key=lambda x: x[0])
    for _, pid, val in params:  # in file order: the last value wins
        meta.params[_decode_str(pid)] = float(val)
    _texts(texts, meta)
    return result, undecoded


def _check_times(topic: Topic, damage: Damage, allow_duplicates: bool) -> Topic:
    """:func:`check_times`, not counting repeated stamps of multiplexed messages as damage."""
    sub = Damage()
    topic = check_times(topic, sub)
    if allow_duplicates and sub.duplicate_timestamps:
        sub.duplicate_timestamps.clear()
        sub.warnings = [w for w in sub.warnings if not w.endswith("duplicate timestamp(s)")]
    damage.warnings.extend(sub.warnings)
    damage.unsorted_topics.extend(sub.unsorted_topics)
    damage.zero_timestamps.update(sub.zero_timestamps)
    damage.duplicate_timestamps.update(sub.duplicate_timestamps)
    damage.time_outliers.update(sub.time_outliers)
    return topic


def _texts(texts: list[tuple[int, int, int, int, int, bytes]], meta: LogMeta) -> None:
    """Fill ``meta.text`` (and cubelog metadata) from STATUSTEXT rows in file order."""
    texts.sort()
    pending: dict[int, tuple[int, int, list[bytes]]] = {}
    done: list[tuple[int, int, bytes]] = []
    for _, t, sev, tid, _seq, txt in texts:
        if tid == 0:
            done.append((t, sev, txt))
            continue
        t0, sev0, parts = pending.setdefault(tid, (t, sev, []))
        parts.append(txt)
        if len(txt) < 50:
            done.append((t0, sev0, b"".join(parts)))
            del pending[tid]
    for t0, sev0, parts in pending.values():
        done.append((t0, sev0, b"".join(parts)))
    done.sort(key=lambda x: x[0])
    for t, sev, raw in done:
        text = raw.decode("utf-8", "replace")
        if text.startswith(META_PREFIX) and "\n" in text:
            head, body = text[len(META_PREFIX) :].split("\n", 1)
            meta.metadata[head.strip()] = {"toml": body}
            continue
        meta.text.append((int(t), _SEVERITY[sev] if 0 <= sev < 8 else str(sev), text))


# --------------------------------------------------------------------------------------------
# Writing
# --------------------------------------------------------------------------------------------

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


__all__ = ["FORMAT", "Reader", "detect", "scan", "schema_topics", "write"]

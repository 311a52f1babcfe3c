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

from collections.abc import Collection
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import numpy.typing as npt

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
from cubelog.parsers.tlog_dialect import META_PREFIX, _dialect
from cubelog.parsers.tlog_dialect import _mavlink as _mavlink
from cubelog.parsers.tlog_write import ACTUATOR_BLOCKS as ACTUATOR_BLOCKS
from cubelog.parsers.tlog_write import COMPID as COMPID
from cubelog.parsers.tlog_write import DEBUG_ARRAYS as DEBUG_ARRAYS
from cubelog.parsers.tlog_write import SYSID as SYSID
from cubelog.parsers.tlog_write import _builders as _builders
from cubelog.parsers.tlog_write import _head_frames as _head_frames
from cubelog.parsers.tlog_write import _records as _records
from cubelog.parsers.tlog_write import _text_msgs as _text_msgs
from cubelog.parsers.tlog_write import _write_pymavlink as _write_pymavlink
from cubelog.parsers.tlog_write import schema_topics, write
from cubelog.table import Topic

FORMAT = "tlog"
DETECT_BYTES = 4096
# console text before the first frame: how far detection looks, and how many records in a row
PREFIX_BYTES = 65536
PREFIX_RUN = 4
_MIN_US = 0
_MAX_US = 4_102_444_800_000_000  # 2100-01-01 in µs
_SEVERITY = ("EMERGENCY", "ALERT", "CRITICAL", "ERROR", "WARNING", "NOTICE", "INFO", "DEBUG")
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


__all__ = ["FORMAT", "Reader", "detect", "scan", "schema_topics", "write"]

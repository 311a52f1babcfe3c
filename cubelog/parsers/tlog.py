"""MAVLink telemetry logs (``.tlog``): a compiled reader and a pymavlink-based writer.

Format
    A tlog is a sequence of records, each an 8-byte big-endian timestamp (µs since the Unix
    epoch, the time the ground station received the frame) followed by one MAVLink v1 (``0xFE``)
    or v2 (``0xFD``) frame. Messages are those of the ``ardupilotmega`` dialect, taken from
    pymavlink's generated module (ids, wire field order, types, array lengths, CRC_EXTRA).

Reading
    The file is read twice in bounded windows (:mod:`cubelog.parsers._mavdecode`), never held whole
    in memory. A compiled scan (:func:`cubelog.parsers._mavdecode.scan_tlog_window`) frames every
    record: it checks magic, length, message id and the x25 CRC with CRC_EXTRA. A structurally
    complete frame with a bad CRC or an unknown id, followed by the next record, is skipped and
    counted in ``damage.bad_frames``; anything else that is not a good record (garbage, a cut) is
    passed over byte by byte until the next good frame, counted in ``damage.bytes_skipped``; a file
    that ends inside a record sets ``damage.truncated``. Then, with the columns allocated from the
    counts of each (message id, source), a compiled decode pass (:mod:`cubelog.parsers._mavcolumns`)
    copies every field of every payload straight into its column (bytes past the payload read as
    zero: MAVLink v2 strips trailing zero bytes), at the offsets of pymavlink's struct format. Each
    message name becomes one :class:`~cubelog.table.Topic` (``RAW_IMU``, ``ATTITUDE``), ``type`` =
    message name, ``time_ns`` = tlog timestamp × 1000 (absolute), one column per field in the
    message definition's order (arrays as ``name[i]``; char[] fields go to ``static`` when constant
    and are dropped otherwise), units from pymavlink's field units. When a message comes from
    several (sysid, compid), the most frequent source keeps the plain name and the others are
    ``NAME@sys.comp``. PARAM_VALUE also fills ``meta.params`` (last value wins); STATUSTEXT fills
    ``meta.text`` (chunked texts, ``id != 0``, are joined); ``meta.start_ns`` is the first record's
    timestamp.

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
from cubelog.parsers import _mavcolumns as mc
from cubelog.parsers import _mavframe as mf
from cubelog.parsers.base import (
    Damage,
    FileWindows,
    LogMeta,
    ParsedLog,
    Progress,
    WindowReader,
    check_times,
)
from cubelog.parsers.pagealloc import without_hugepage_advice
from cubelog.parsers.tlog_dialect import META_PREFIX, _dialect
from cubelog.parsers.tlog_dialect import _mavlink as _mavlink
from cubelog.parsers.tlog_index import Scan, column_fields, layout, scan_buffer, scan_windows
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
# bytes the reader holds of the file at a time
WINDOW = 1 << 21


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
    """Frame a whole tlog held in memory (the first kilobytes of a file, for detection).

    Args:
        data: The file as a ``uint8`` array.

    Returns:
        The good frames (payload offset, length, id, source, timestamp µs) and damage counts.
    """
    sc = scan_buffer(data)
    q = sc.off + 8
    pos = q + np.where(data[q] == mf.MAGIC_V2, 10, 6)
    stamp = data[sc.off[:, None] + np.arange(8)]
    return _Frames(
        pos,
        data[q + 1].astype(np.int16),
        sc.gmid[sc.gid],
        sc.gsrc[sc.gid],
        np.ascontiguousarray(stamp).view(">i8").reshape(sc.off.size).astype(np.int64),
        sc.bad_frames,
        sc.bytes_skipped,
        sc.truncated,
        sc.end,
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


def _decode_str(raw: bytes) -> str:
    return raw.split(b"\0", 1)[0].decode("utf-8", "replace")


class Reader(WindowReader):
    """Reads a MAVLink tlog in bounded windows with compiled framing and decoding.

    Args:
        path: The ``.tlog`` file.
    """

    EXPECTED = "a MAVLink tlog"

    @without_hugepage_advice  # the columns' pages found without compaction stalls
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
        if self._size is None:
            self.open()
        with FileWindows(self.path, WINDOW) as fw:
            sc = scan_windows(fw, progress)
            if sc.off.size == 0:
                raise LogFormatError(self.path, "no MAVLink frame with a good CRC found", 0)
            damage = Damage(
                bad_frames=sc.bad_frames, bytes_skipped=sc.bytes_skipped, truncated=sc.truncated
            )
            if sc.bad_frames:
                damage.warn(
                    f"{sc.bad_frames} frame(s) with a bad CRC or unknown message id skipped"
                )
            lead = int(sc.off[0])
            if lead > 0:
                damage.warn(
                    f"the first {lead} byte(s) are not MAVLink records (console text?); skipped"
                )
            if sc.bytes_skipped > lead:
                damage.warn(
                    f"{sc.bytes_skipped - lead} byte(s) of garbage skipped while resynchronising"
                )
            if sc.truncated:
                damage.warn(f"the file ends inside a record at byte {sc.end} (truncated)")
            try:
                return _decode(self.path, fw, sc, topics, damage)
            except (ValueError, KeyError, IndexError, TypeError, OverflowError, MemoryError) as exc:
                # a safety net: damaged input must never surface as a raw exception
                raise LogFormatError(self.path, f"cannot decode frames: {exc!r}") from None


def _decode(
    path: Path,
    fw: FileWindows,
    sc: Scan,
    wanted: Collection[str] | None,
    damage: Damage,
) -> ParsedLog:
    d = _dialect()
    groups: dict[int, list[tuple[int, int]]] = {}
    for g, (mid, src) in enumerate(zip(sc.gmid.tolist(), sc.gsrc.tolist(), strict=True)):
        groups.setdefault(mid, []).append((src, g))
    wanted_set = set(wanted) if wanted is not None else None
    named: list[tuple[int, str, int, int]] = []
    for msgid, srcs in groups.items():
        mdef = d.defs[msgid]
        srcs.sort(key=lambda x: (-int(sc.gcount[x[1]]), x[0]))
        for rank, (src, g) in enumerate(srcs):
            name = mdef.name if rank == 0 else f"{mdef.name}@{src >> 8}.{src & 0xFF}"
            named.append((int(sc.gfirst[g]), name, msgid, g))
    named.sort()
    decode: dict[int, tuple[bool, bool]] = {}
    for _, name, msgid, g in named:
        mname = d.defs[msgid].name
        special = mname in ("PARAM_VALUE", "STATUSTEXT")
        keep = wanted_set is None or name in wanted_set or mname in wanted_set
        if keep or special:
            decode[g] = (keep, special)
    lay, places = layout(sc, decode)
    kept = mc.make_columns(lay.out_bytes)
    out = kept.u1
    scratch = np.empty(lay.scratch_bytes, np.uint8)
    times = np.empty(lay.rows, np.int64)
    g_row = np.zeros(sc.gmid.size, np.int64)
    tstate = np.array([-1, 0, -1], np.int64)
    ops = mc.make_op_table(lay.op_src, lay.op_size, lay.op_dst, lay.op_buf)
    wk = mc.make_work(sc.gmid.size, sc.windows)
    for base, i0, i1 in sc.windows:
        data = fw.read(base)
        mc.decode_tlog_window(
            data, base, sc.off, sc.gid, i0, i1, lay.g_time, g_row, lay.g_op0, lay.g_op1,
            ops, kept, scratch, times, tstate, _MIN_US, _MAX_US, wk,
        )  # fmt: skip
    # the record index is not needed any more: free it before the topics are built
    record_idx = {g: np.flatnonzero(sc.gid == g) for g, (_, sp) in decode.items() if sp}
    sc.off, sc.gid = np.empty(0, np.int64), np.empty(0, np.int32)
    n_odd = int(tstate[1])
    first_us = int(tstate[2])
    if n_odd:
        damage.warn(
            f"{n_odd} record(s) with a timestamp outside 1970-2100; "
            "given the previous record's time"
        )
        if first_us < 0:
            times[:] = 0
        else:
            times[times == mc.NO_TIME] = first_us * 1000
    meta = LogMeta(start_ns=max(first_us, 0) * 1000)
    bufs = (out, scratch)

    def view(g: int, key: str) -> np.ndarray:
        b, at, dt = places[g][key]
        n = int(sc.gcount[g])
        return bufs[b][at : at + n * dt.itemsize].view(dt)

    result: dict[str, Topic] = {}
    undecoded: dict[str, tuple[str, int]] = {}
    texts: list[tuple[int, int, int, int, int, bytes]] = []
    params: list[tuple[int, bytes, float]] = []
    for _, name, msgid, g in named:
        mdef = d.defs[msgid]
        n = int(sc.gcount[g])
        if g not in decode:
            undecoded[name] = (mdef.name, n)
            continue
        keep, special = decode[g]
        t0 = int(lay.g_time[g])
        time_ns = times[t0 : t0 + n]
        if special:
            rec = view(g, "")
            idx = record_idx[g]
            if mdef.name == "PARAM_VALUE":
                params.extend(
                    zip(
                        idx.tolist(),
                        rec["param_id"].tolist(),
                        rec["param_value"].tolist(),
                        strict=True,
                    )
                )
            else:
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
            undecoded[name] = (mdef.name, n)
            continue
        cols = {col: view(g, col) for col, *_ in column_fields(msgid)}
        static: dict[str, object] = {}
        for fname in mdef.chars:
            v = view(g, fname)
            if v.size and bool(np.all(v == v[0])):
                static[fname] = _decode_str(bytes(v[0]))
        topic = Topic(name, mdef.name, time_ns, cols, units=dict(mdef.units), static=static)
        result[name] = _check_times(topic, damage, mdef.name in MULTIPLEXED)
    params.sort(key=lambda x: x[0])
    for _, pid, val in params:  # in file order: the last value wins
        meta.params[_decode_str(pid)] = float(val)
    _texts(texts, meta)
    return ParsedLog(str(path), FORMAT, result, meta, damage, undecoded)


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

"""ROS 1 bags (``#ROSBAG V2.0``): reader and writer.

Reading
    The bag header, connection records, chunk infos and chunk headers are read with
    ``rosbags.rosbag1.Reader`` (bz2 and lz4 chunks are decompressed with its decompressors). Its
    per-message index parsing is replaced by a vectorised one (the 12-byte index entries are
    read with ``np.frombuffer``), and messages are cut out of each decompressed chunk at the
    indexed offsets in one compiled pass instead of one header parse per message; the chunks
    after the first ones are read by two threads (:mod:`cubelog.parsers.ros1_chunks`). A topic of
    one fixed layout is decoded straight into its columns chunk by chunk; any other is then
    decoded at once with ``cdr.decode_bulk(..., ros1=True)`` (per message with
    ``cdr.decode_each`` when messages differ in shape), with the types defined in the bag's
    connection records registered on top of ROS 1 Noetic
    (``rostypes.typestore_for(..., ros1=True)``). Type names are rosbags' ``pkg/msg/Type`` form
    (``sensor_msgs/msg/Imu``, ``tf/msg/tfMessage``).

    Columns follow the cubelog convention (:mod:`cubelog.parsers.cdr`); the header ``seq`` is
    dropped; ``time_ns`` is the header stamp where non-zero, else the bag's receive time;
    ``header.frame_id`` becomes ``Topic.frame_id``. Connections of one topic are joined.

    When rosbags cannot open the bag (damaged or missing index, unindexed or truncated bag) the
    file is scanned record by record instead, and every readable connection and message is
    kept (``damage`` says what was lost).

Writing
    :func:`write` uses ``rosbags.rosbag1.Writer`` with the ROS 1 Noetic types (so md5sums are
    right), messages serialised with ``cdr.encode_bulk(..., ros1=True)`` and stamped with
    ``time_ns`` (header stamp and receive time). ``meta.metadata`` and ``meta.params`` are
    written as one ``std_msgs/msg/String`` message on ``/cubelog/metadata`` holding JSON
    ``{"metadata": {...}, "params": {...}}``; the reader turns it back into ``meta``.
"""

from __future__ import annotations

import json
import re
from collections.abc import Collection, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from cubelog.errors import LogFormatError
from cubelog.parsers import cdr
from cubelog.parsers.base import Damage, LogMeta, ParsedLog, Progress, ReaderBase
from cubelog.parsers.magic import ROS1_PREFIX
from cubelog.parsers.magic import detect_ros1 as detect
from cubelog.parsers.pagealloc import without_hugepage_advice
from cubelog.parsers.ros1_chunks import ChunkPlan, read_chunks
from cubelog.parsers.ros1_records import (
    _OP_IDX,
    MAGIC,
    METADATA_TOPIC,
    _Conn,
    _Msgs,
)
from cubelog.parsers.ros1_recover import _partial_chunk as _partial_chunk
from cubelog.parsers.ros1_recover import _scan as _scan
from cubelog.parsers.ros1_write import write
from cubelog.parsers.ros_decode import decode_topic, finish_topic, typestore

FORMAT = "ros1"

__all__ = ["FORMAT", "METADATA_TOPIC", "Reader", "detect", "write"]

_IDX_DTYPE = np.dtype([("sec", "<u4"), ("nsec", "<u4"), ("offset", "<u4")])


# ---------------------------------------------------------------- fast (indexed) path


def _fast_reader_class() -> Any:
    from rosbags.rosbag1 import Reader as RbReader
    from rosbags.rosbag1.reader import Header, read_uint32

    class _FastReader(RbReader):  # type: ignore[misc]
        """rosbags' reader with the per-entry index parsing replaced by numpy."""

        def __init__(self, path: Path) -> None:
            super().__init__(path)
            self.np_index: dict[int, list[tuple[int, np.ndarray]]] = {}

        def read_index_data(self, pos: int, indexes: dict[int, list[Any]]) -> None:
            assert self.bio
            header = Header.read(self.bio, None)
            if header.get_uint8("op") != _OP_IDX:
                raise ValueError("expected an index data record")
            if header.get_uint32("ver") != 1:
                raise ValueError("index data version is not 1")
            conn = header.get_uint32("conn")
            count = header.get_uint32("count")
            size = read_uint32(self.bio)
            if size != count * 12:
                raise ValueError("index data size does not match its count")
            raw = self.bio.read(size)
            if len(raw) != size:
                raise ValueError("index data cut")
            self.np_index.setdefault(conn, []).append((pos, np.frombuffer(raw, _IDX_DTYPE)))

    return _FastReader


def _sink_store(conns: list[_Conn], topics: Collection[str] | None) -> tuple[Any, set[int]]:
    """The ROS 1 typestore of the bag and the connections that may be decoded straight into
    columns (the only connection of a wanted topic with a known type)."""
    defs: dict[str, tuple[str, str]] = {}
    by_topic: dict[str, list[_Conn]] = {}
    for c in conns:
        if c.msgdef.strip():
            defs.setdefault(c.msgtype, ("ros1msg", c.msgdef))
        by_topic.setdefault(c.topic, []).append(c)
    store, _failed = typestore(defs, ros1=True)
    ok = {
        g[0].id
        for name, g in by_topic.items()
        if len(g) == 1
        and name != METADATA_TOPIC
        and (topics is None or name in topics)
        and g[0].msgtype in store.fielddefs
    }
    return store, ok


def _read_indexed(
    path: Path,
    damage: Damage,
    progress: Progress | None,
    topics: Collection[str] | None = None,
    sinks: bool = True,
) -> tuple[list[_Conn], dict[int, _Msgs]]:
    """Read a healthy indexed bag. Raises on any problem (the caller then scans).

    With ``sinks``, a connection whose messages all have the fixed layout of its first one is
    decoded chunk by chunk straight into its columns (``_Msgs.sink``); one that changes shape
    later is read again without.
    """
    fast = _fast_reader_class()(path)
    fast.open()
    try:
        conns = [
            _Conn(
                int(c.id),
                str(c.topic),
                str(c.msgtype),
                str(c.msgdef.data),
                str(c.ext.callerid or ""),
            )
            for c in fast.connections
        ]
        by_chunk: dict[int, list[tuple[int, np.ndarray]]] = {}
        for cid, entries in fast.np_index.items():
            for pos, arr in entries:
                in_chunk = by_chunk.setdefault(pos, [])
                if in_chunk and in_chunk[-1][0] == cid:  # a damaged index: scan instead
                    raise ValueError(f"two index records of connection {cid} in one chunk")
                in_chunk.append((cid, arr))
        msgs: dict[int, _Msgs] = {c.id: _Msgs() for c in conns}
        for cid, entries in fast.np_index.items():
            if cid in msgs:
                msgs[cid].total = sum(len(arr) for _pos, arr in entries)
        store, can_sink = _sink_store(conns, topics) if sinks else (None, set())
        types = {c.id: c.msgtype for c in conns}
        chunks = [(fast.chunks[pos], entries) for pos, entries in sorted(by_chunk.items())]
        assert fast.bio is not None
        plan = ChunkPlan(chunks, msgs, store, can_sink, types)
        redo = read_chunks(plan, fast.bio.fileno(), progress)
    finally:
        fast.close()
    if redo:  # shapes that change within a connection: read those the general way
        _conns, again = _read_indexed(path, Damage(), None, sinks=False)
        for cid in redo:
            msgs[cid] = again[cid]
    for m in msgs.values():
        m.flush()
    return conns, msgs


# ---------------------------------------------------------------- reader


class _DamagedVersionLine(Exception):
    """The bag starts with ``#ROSBAG`` but not with its 2.0 version line (read as 2.0)."""


class Reader(ReaderBase):
    """Reads a ROS 1 bag.

    Args:
        path: The ``.bag`` file.
    """

    def open(self) -> None:
        """Check the magic.

        Raises:
            LogFormatError: When the file cannot be read or is not a ROS 1 bag v2.0.
        """
        try:
            with self.path.open("rb") as f:
                head = f.read(len(MAGIC))
        except OSError as exc:
            raise LogFormatError(self.path, f"cannot read: {exc.strerror or exc}") from None
        if not head.startswith(ROS1_PREFIX):
            raise LogFormatError(self.path, "not a ROS 1 bag (expected '#ROSBAG V2.0')", 0)
        other = re.match(rb"#ROSBAG V(\d+)\.\d+\n", head)
        if other and other.group(1) != b"2":  # V1.2, the format before 2.0 (a flipped digit of
            version = head[9:-1].decode()  # V2.0 reads as damaged 2.0)
            raise LogFormatError(self.path, f"ROS bag version {version} (only 2.0 is read)", 8)
        self._version_line_ok = head == MAGIC  # else damaged: read as 2.0, with a warning

    def close(self) -> None:
        """Nothing to release."""

    @without_hugepage_advice  # the columns' pages found without compaction stalls
    def read(
        self, topics: Collection[str] | None = None, progress: Progress | None = None
    ) -> ParsedLog:
        """Read and decode the bag.

        Args:
            topics: Decode only these topics (others go to ``undecoded``).
            progress: Called as ``progress(chunks done, chunks total)``.

        Returns:
            The parsed log.

        Raises:
            LogFormatError: When nothing can be read.
        """
        self.open()
        try:
            return self._read(topics, progress)
        except LogFormatError:
            raise
        except MemoryError:
            raise LogFormatError(self.path, "out of memory while reading the bag") from None
        except Exception as exc:  # never let a library error escape on damaged input
            raise LogFormatError(
                self.path, f"cannot read bag: {type(exc).__name__}: {exc}"
            ) from None

    def _read(self, topics: Collection[str] | None, progress: Progress | None) -> ParsedLog:
        damage = Damage()
        try:
            if not getattr(self, "_version_line_ok", True):  # rosbags refuses it: scan
                raise _DamagedVersionLine("its version line is damaged, expected '#ROSBAG V2.0'")
            conns, msgs = _read_indexed(self.path, damage, progress, topics)
        except Exception as exc:  # rosbags ReaderError, struct/Value/Assertion errors ...
            why = f"{type(exc).__name__}: {exc}"
            if isinstance(exc, _DamagedVersionLine):
                why = str(exc)
            damage.warn(f"the bag index cannot be used ({why}); scanned the records instead")
            data = self.path.read_bytes()
            conns, msgs = _scan(data, damage)
            if not conns and not any(m.count() for m in msgs.values()):
                raise LogFormatError(
                    self.path, f"no readable connection or message ({exc})", len(MAGIC)
                ) from None
        return self._decode(conns, msgs, topics, damage)

    def _decode(
        self,
        conns: list[_Conn],
        msgs: dict[int, _Msgs],
        topics: Collection[str] | None,
        damage: Damage,
    ) -> ParsedLog:
        want = set(topics) if topics is not None else None
        defs: dict[str, tuple[str, str]] = {}
        by_topic: dict[str, list[_Conn]] = {}
        for c in conns:
            if c.msgdef.strip():
                defs.setdefault(c.msgtype, ("ros1msg", c.msgdef))
            group = by_topic.setdefault(c.topic, [])
            if group and group[0].msgtype != c.msgtype:
                damage.warn(f"{c.topic}: connection {c.id} has type {c.msgtype}; skipped")
                continue
            group.append(c)
        store, failed = typestore(defs, ros1=True)
        meta = LogMeta()
        meta.metadata["rosbag1"] = {"connections": str(len(conns))}
        result = ParsedLog(str(self.path), FORMAT, {}, meta, damage)
        first: list[int] = []
        for name, group in by_topic.items():
            msgtype = group[0].msgtype
            # Take the topic's parts out of ``msgs`` so that they are freed once joined.
            got = [msgs.pop(c.id, _Msgs()) for c in group]
            sink = got[0].sink if len(got) == 1 else None
            if sink is not None and sink.filled == got[0].total and msgtype in store.fielddefs:
                # decoded chunk by chunk already
                times = sink.log_time()
                if len(times):
                    first.append(int(times.min()))
                cols, static = sink.columns(), sink.static()
                topic = finish_topic(name, msgtype, times, cols, static, [], damage)
                result.topics[name] = topic
                continue
            times_l = [t for m in got for t in m.times]
            parts = [p for m in got for p in m.parts]
            del got
            payloads = _join_parts(parts)
            del parts
            times = np.concatenate(times_l) if times_l else np.zeros(0, np.int64)
            if len(times):
                first.append(int(times.min()))
            if name == METADATA_TOPIC and msgtype == "std_msgs/msg/String":
                self._metadata(store, _as_list(payloads), meta, damage)
                continue
            if want is not None and name not in want:
                result.undecoded[name] = (msgtype, len(payloads))
                continue
            if msgtype not in store.fielddefs:
                result.undecoded[name] = (msgtype, len(payloads))
                why = failed.get(msgtype, "no definition in the bag or the ROS 1 Noetic types")
                damage.warn(f"{name}: unknown message type {msgtype} ({why}); not decoded")
                continue
            if len(group) > 1 and len(times):
                order = np.argsort(times, kind="stable")
                times = times[order]
                if isinstance(payloads, np.ndarray):
                    payloads = payloads[order]
                else:
                    payloads = [payloads[i] for i in order.tolist()]
            result.topics[name] = decode_topic(
                store, name, msgtype, times, payloads, damage, ros1=True
            )
        meta.start_ns = min(first) if first else None
        return result

    @staticmethod
    def _metadata(store: Any, payloads: Sequence[bytes], meta: LogMeta, damage: Damage) -> None:
        for raw in payloads:
            try:
                text = store.deserialize_ros1(raw, "std_msgs/msg/String").data
                doc = json.loads(text)
                for rec, kv in dict(doc.get("metadata", {})).items():
                    meta.metadata.setdefault(str(rec), {}).update(
                        {str(k): str(v) for k, v in dict(kv).items()}
                    )
                meta.params.update({str(k): float(v) for k, v in doc.get("params", {}).items()})
                meta.text.extend((int(t), str(s), str(x)) for t, s, x in doc.get("text", []))
            except Exception as exc:  # bad JSON, bad message: keep going
                damage.warn(f"{METADATA_TOPIC}: cannot read metadata ({type(exc).__name__})")


def _join_parts(parts: list[list[bytes] | np.ndarray]) -> list[bytes] | np.ndarray:
    """One array when every part is an array of one width, else one list of payloads."""
    if parts and all(isinstance(p, np.ndarray) for p in parts):
        widths = {p.shape[1] for p in parts if isinstance(p, np.ndarray)}
        if len(widths) == 1:
            arrays = [p for p in parts if isinstance(p, np.ndarray)]
            return arrays[0] if len(arrays) == 1 else np.concatenate(arrays)
    out: list[bytes] = []
    for p in parts:
        out.extend(cdr.as_payloads(p) if isinstance(p, np.ndarray) else p)
    return out


def _as_list(payloads: list[bytes] | np.ndarray) -> list[bytes]:
    return cdr.as_payloads(payloads) if isinstance(payloads, np.ndarray) else payloads

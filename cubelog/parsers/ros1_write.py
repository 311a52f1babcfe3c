"""ROS 1 bag writer (ROS 1 Noetic types), see :mod:`~.ros1`.

The bag is the one ``rosbags.rosbag1.Writer`` writes, byte for byte (``tests/test_ros1.py``
compares them): the connection records at the head of the first chunk (the metadata topic's,
its message, then the topics'), uncompressed chunks closed after the message that takes them
over 1 MiB, an index-data record per connection after each chunk, then the connection and
chunk-info records, and the bag header with the index position. rosbags writes each message
through a Python call (15 µs each on a slow machine: 3.9-4.2 s for the 264,400 messages of a
40 s simulated flight); here every message record of all topics is laid out at once by one
compiled pass, and only the per-chunk records are built in Python. The price is memory: the
records of the whole bag are held until it is written (about the bag's size, beside the
topics' serialised messages), where rosbags holds one chunk.
"""

from __future__ import annotations

import json
import struct
from collections.abc import Sequence
from pathlib import Path
from typing import BinaryIO

import numpy as np
import numpy.typing as npt

from cubelog.jit import njit
from cubelog.parsers.base import LogMeta
from cubelog.parsers.ros1_records import METADATA_TOPIC
from cubelog.parsers.ros2_write import message_order, serialize_topic_packed
from cubelog.table import Topic

CHUNK_THRESHOLD = 1 << 20
"""A chunk is closed after the message that takes its data over this (rosbags' threshold)."""

OP_MSGDATA, OP_BAGHEADER, OP_IDXDATA, OP_CHUNK, OP_CHUNK_INFO, OP_CONNECTION = 2, 3, 4, 5, 6, 7

_U32 = struct.Struct("<I")
_MSG_PREFIX = np.dtype(
    [
        ("header_len", "<u4"),
        ("op_len", "<u4"),
        ("op", "S4"),
        ("conn_len", "<u4"),
        ("conn_key", "S5"),
        ("conn", "<u4"),
        ("time_len", "<u4"),
        ("time_key", "S5"),
        ("sec", "<u4"),
        ("nsec", "<u4"),
        ("data_len", "<u4"),
    ]
)
"""A message-data record up to its data: header (op, conn, time) and the data's length."""
MSG_PREFIX = _MSG_PREFIX.itemsize  # 46


def _record(op: int | None, fields: Sequence[tuple[str, bytes]]) -> bytes:
    """A record header: its length, then ``op=`` (when given) and each ``name=value``."""
    parts = [] if op is None else [b"op=" + bytes([op])]
    parts += [name.encode() + b"=" + value for name, value in fields]
    data = b"".join(_U32.pack(len(p)) + p for p in parts)
    return _U32.pack(len(data)) + data


def _time(t: int) -> bytes:
    return struct.pack("<II", t // 1_000_000_000, t % 1_000_000_000)


def _connection(cid: int, topic: str, typ: str, md5: str, msgdef: str) -> bytes:
    """A connection record: its header (conn, topic), then the connection header as data."""
    head = _record(OP_CONNECTION, [("conn", _U32.pack(cid)), ("topic", topic.encode())])
    fields = [("topic", topic), ("type", typ), ("md5sum", md5), ("message_definition", msgdef)]
    return head + _record(None, [(k, v.encode()) for k, v in fields])


@njit(cache=True)
def _lay_out(
    out: npt.NDArray[np.uint8],
    pos: npt.NDArray[np.int64],
    prefix: npt.NDArray[np.uint8],
    src: npt.NDArray[np.uint8],
    start: npt.NDArray[np.int64],
    size: npt.NDArray[np.int64],
) -> None:
    """Message ``k``'s record at ``out[pos[k]:]``: its 46-byte prefix, then its data
    ``src[start[k]:start[k] + size[k]]``."""
    for k in range(pos.shape[0]):
        p = pos[k]
        out[p : p + MSG_PREFIX] = prefix[k]  # slices copy in wide words, byte loops not
        p += MSG_PREFIX
        s = start[k]
        out[p : p + size[k]] = src[s : s + size[k]]


class _Chunks:
    """The chunks as rosbags fills them: data appended, closed past the threshold."""

    def __init__(self, f: BinaryIO) -> None:
        self.f = f
        self.parts: list[bytes | memoryview] = []
        self.size = 0
        self.times: list[npt.NDArray[np.int64]] = []
        self.conns: list[npt.NDArray[np.int64]] = []
        self.offsets: list[npt.NDArray[np.int64]] = []
        self.info: list[bytes] = []

    def add(self, data: bytes | memoryview) -> None:
        """Data that is not a message (a connection record)."""
        self.parts.append(data)
        self.size += len(data)

    def messages(
        self,
        data: memoryview,
        rel: npt.NDArray[np.int64],
        times: npt.NDArray[np.int64],
        conns: npt.NDArray[np.int64],
    ) -> None:
        """Message records ``data`` (record k at ``rel[k]``), closing chunks as rosbags does:
        after the first message whose record ends past the threshold."""
        n = len(rel)
        ends = np.append(rel[1:], len(data)) if n else rel
        start = 0
        while start < n:
            base = int(rel[start]) - self.size  # record ``start`` lands at the chunk's size
            # the first record ending past the threshold (the one at ``start`` when connection
            # records alone took the chunk past it: rosbags checks after each message)
            last = max(int(np.searchsorted(ends, base + CHUNK_THRESHOLD, side="right")), start)
            stop = min(last + 1, n)
            lo, hi = int(rel[start]), int(ends[stop - 1])
            self.parts.append(data[lo:hi])
            self.offsets.append(rel[start:stop] - base)
            self.times.append(times[start:stop])
            self.conns.append(conns[start:stop])
            self.size += hi - lo
            start = stop
            if last < n:
                self.close()

    def close(self) -> None:
        """Write the open chunk (when it holds anything) and its index-data records."""
        if self.size == 0:
            return
        f = self.f
        pos = f.tell()
        f.write(_record(OP_CHUNK, [("compression", b"none"), ("size", _U32.pack(self.size))]))
        f.write(_U32.pack(self.size))
        for part in self.parts:
            f.write(part)
        times = np.concatenate(self.times) if self.times else np.zeros(0, np.int64)
        conns = np.concatenate(self.conns) if self.conns else np.zeros(0, np.int64)
        offs = np.concatenate(self.offsets) if self.offsets else np.zeros(0, np.int64)
        _, first = np.unique(conns, return_index=True)
        order = conns[np.sort(first)]  # connections in the order of their first message
        counts = []
        for cid in order.tolist():
            sel = conns == cid
            entries = np.empty(int(sel.sum()), dtype=[("s", "<u4"), ("ns", "<u4"), ("o", "<u4")])
            t = times[sel]
            entries["s"] = t // 1_000_000_000
            entries["ns"] = t % 1_000_000_000
            entries["o"] = offs[sel]
            head = [("ver", _U32.pack(1)), ("conn", _U32.pack(cid))]
            f.write(_record(OP_IDXDATA, [*head, ("count", _U32.pack(len(entries)))]))
            f.write(_U32.pack(entries.nbytes) + entries.tobytes())
            counts.append((cid, len(entries)))
        start = int(times.min()) if len(times) else 0
        end = int(times.max()) if len(times) else 0
        fields = [
            ("ver", _U32.pack(1)),
            ("chunk_pos", struct.pack("<Q", pos)),
            ("start_time", _time(start)),
            ("end_time", _time(end)),
            ("count", _U32.pack(len(counts))),
        ]
        pairs = b"".join(_U32.pack(c) + _U32.pack(k) for c, k in counts)
        self.info.append(_record(OP_CHUNK_INFO, fields) + _U32.pack(len(pairs)) + pairs)
        self.parts, self.size = [], 0
        self.times, self.conns, self.offsets = [], [], []


def _bag_header(index_pos: int, conns: int, chunks: int) -> bytes:
    """The bag header record, padded to 4096 bytes."""
    fields = [
        ("index_pos", struct.pack("<Q", index_pos)),
        ("conn_count", _U32.pack(conns)),
        ("chunk_count", _U32.pack(chunks)),
    ]
    head = _record(OP_BAGHEADER, fields)
    pad = 4096 - 4 - len(head)
    return head + _U32.pack(pad) + b" " * pad


def write(path: str | Path, topics: Sequence[Topic], meta: LogMeta | None = None) -> None:
    """Write topics as a ROS 1 bag (uncompressed chunks, ROS 1 Noetic types).

    Args:
        path: The ``.bag`` file to write; an existing file is replaced.
        topics: Topics in the cubelog schema naming; ROS 2 type names (``sensor_msgs/msg/Imu``)
            are looked up in the Noetic store.
        meta: Metadata, parameters and text, written as JSON on ``/cubelog/metadata``.

    Raises:
        IsADirectoryError: When ``path`` is a folder.
        ValueError: For a topic whose type is unknown or whose columns are not its fields, two
            topics of one name and type, or a time outside unsigned 32-bit seconds.
    """
    from rosbags.typesys import Stores, get_typestore
    from rosbags.typesys.msg import denormalize_msgtype

    meta = meta or LogMeta()
    path = Path(path)
    if path.is_dir():
        raise IsADirectoryError(f"{path} is a folder")
    store = get_typestore(Stores.ROS1_NOETIC)
    doc = {
        "metadata": {k: dict(v) for k, v in meta.metadata.items() if not k.startswith("rosbag")},
        "params": {k: float(v) for k, v in meta.params.items()},
        "text": [list(t) for t in meta.text],
    }
    String = store.types["std_msgs/msg/String"]
    meta_raw = bytes(store.serialize_ros1(String(data=json.dumps(doc)), "std_msgs/msg/String"))
    payloads = [serialize_topic_packed(store, t, ros1=True) for t in topics]
    conns = [(METADATA_TOPIC, "std_msgs/msg/String"), *((t.name, t.type) for t in topics)]
    if len(set(conns)) < len(conns):  # rosbags' writer refuses a connection added twice
        twice = sorted({c for c in conns if conns.count(c) > 1})
        raise ValueError(f"a ROS 1 bag holds one connection per topic and type: {twice} twice")
    conn_records = []
    for cid, (name, typ) in enumerate(conns):
        msgdef, md5 = store.generate_msgdef(typ)
        conn_records.append(_connection(cid, name, denormalize_msgtype(typ), md5, msgdef))

    # every topic message in time order (ties: topic order, then row order), as records
    tid, _, allt, row = message_order(topics)  # row: the message among all topics' rows
    t0 = int(allt[0]) if len(allt) else 0
    if len(allt) and (t0 < 0 or int(allt[-1]) >= 2**32 * 1_000_000_000):
        raise ValueError("ROS 1 bag times are unsigned 32-bit seconds: a stamp is out of range")
    base = np.zeros(len(payloads) + 1, dtype=np.int64)
    np.cumsum([len(b) for b, _ in payloads], out=base[1:])
    src = np.concatenate([b for b, _ in payloads]) if payloads else np.zeros(0, np.uint8)
    starts = np.concatenate([o[:-1] for _, o in payloads]) if payloads else allt
    sizes = np.concatenate([np.diff(o) for _, o in payloads]) if payloads else allt
    start, size = base[tid] + starts[row], sizes[row]
    prefix = np.zeros(len(allt), dtype=_MSG_PREFIX)
    prefix["header_len"], prefix["op_len"], prefix["op"] = 38, 4, b"op=\x02"
    prefix["conn_len"], prefix["conn_key"], prefix["conn"] = 9, b"conn=", tid + 1
    prefix["time_len"], prefix["time_key"] = 13, b"time="
    prefix["sec"] = allt // 1_000_000_000
    prefix["nsec"] = allt % 1_000_000_000
    prefix["data_len"] = size
    rel = np.zeros(len(allt), dtype=np.int64)
    np.cumsum(MSG_PREFIX + size[:-1], out=rel[1:])
    out = np.empty(int(rel[-1] + MSG_PREFIX + size[-1]) if len(rel) else 0, dtype=np.uint8)
    prefix_bytes = prefix.view(np.uint8).reshape(len(allt), MSG_PREFIX)
    _lay_out(out, rel, prefix_bytes, src, start, size)

    if path.exists():
        path.unlink()  # like the other file writers: replace an existing file
    with path.open("xb") as f:
        f.write(b"#ROSBAG V2.0\n")
        f.write(_bag_header(0, 0, 0))
        chunks = _Chunks(f)
        chunks.add(conn_records[0])
        meta_rec = _record(OP_MSGDATA, [("conn", _U32.pack(0)), ("time", _time(t0))])
        meta_rec += _U32.pack(len(meta_raw)) + meta_raw
        chunks.messages(
            memoryview(meta_rec),
            np.zeros(1, np.int64),
            np.array([t0], np.int64),
            np.zeros(1, np.int64),
        )
        for rec in conn_records[1:]:
            chunks.add(rec)
        chunks.messages(out.data, rel, allt, tid + 1)
        chunks.close()
        index_pos = f.tell()
        for rec in conn_records:
            f.write(rec)
        for info in chunks.info:
            f.write(info)
        f.seek(13)
        f.write(_bag_header(index_pos, len(conn_records), len(chunks.info)))

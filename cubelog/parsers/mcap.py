"""MCAP (ros2 profile, CDR, ROS 1 or JSON messages): reader and writer.

Writing (:func:`write`) builds the chunk, message index and summary records directly (numpy for
the message records, the ``mcap`` library's record classes for the rest), because the library's
per-message ``Writer.add_message`` is too slow for a million messages. The result is a standard
indexed MCAP (chunk and message indexes, statistics, metadata index, summary offsets, CRCs):
``mcap.reader.make_reader`` seeks in it and ``mcap_ros2.decoder.DecoderFactory`` decodes it.

Reading (:class:`Reader`):

- With a summary (chunk indexes), each chunk is read at its offset, decompressed, and the
  messages of each channel are cut out of it by its message indexes as one 2-D array (no
  per-message Python); chunks without usable message indexes are walked record by record.
  When the statistics count more messages than the indexes list, the chunks are walked.
- Without a readable summary (no summary section, or a truncated / damaged end) the file is
  read front to back with the library's ``StreamReader`` (the machinery of
  ``NonSeekingReader``), which keeps every record before the damage. A file that ends inside
  a record sets ``damage.truncated`` with a warning naming the record and the bytes lost; the
  complete messages of a cut *uncompressed* chunk are recovered too.
- A damaged chunk (bad length, compression or CRC) is skipped with a warning and counted in
  ``damage.bad_frames``; messages that rosbags cannot deserialise are dropped the same way.
- Each channel is decoded in bulk (:func:`cubelog.parsers.cdr.decode_auto`: one structured
  dtype per message shape, rosbags per message only for odd shapes). Types come from the
  file's schemas (``ros2msg``, ``ros2idl``, ``ros1msg``) on top of the stock ROS 2 Humble /
  ROS 1 Noetic types (:mod:`cubelog.parsers.rostypes`). JSON channels are decoded with
  ``json.loads``: numeric leaves become columns (``a.b``, ``a.c[1]``), constant strings static.
- Column naming is that of :mod:`cubelog.parsers.cdr`. Topic time is the header stamp where
  non-zero, else the MCAP log time (:func:`cubelog.parsers.cdr.header_time_ns`); the stamp
  columns are removed. Constant strings go to ``Topic.static`` (``header.frame_id`` to
  ``Topic.frame_id``); non-numeric varying fields are dropped.
- Channels with no messages, channels left out by ``topics=``, and channels whose schema or
  encoding cannot be decoded (with a warning) are listed in ``ParsedLog.undecoded`` as
  (type, message count). Metadata records go to ``meta.metadata`` (a later record with the
  same name replaces an earlier one); ``meta.start_ns`` is the first log time.
- Lengths are checked against the file size before anything is read or allocated.
"""

from __future__ import annotations

import io
import json
import os
import struct
import zlib
from collections.abc import Callable, Collection, Mapping, MutableMapping, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field, replace
from functools import lru_cache
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt
from numba import njit

from cubelog import __version__
from cubelog.errors import LogFormatError
from cubelog.parsers import cdr
from cubelog.parsers.base import Damage, LogMeta, ParsedLog, Progress, ReaderBase, check_times
from cubelog.parsers.rostypes import normalise_msgtype
from cubelog.table import Topic

__all__ = ["FORMAT", "MAGIC", "Reader", "detect", "write"]

FORMAT = "mcap"
MAGIC = b"\x89MCAP0\r\n"
LIBRARY = f"cubelog {__version__}"
CHUNK_SIZE = 4 * 1024 * 1024

_OP_MESSAGE = 0x05
_OP_CHUNK = 0x06
_OP_MESSAGE_INDEX = 0x07


@lru_cache(maxsize=2)
def _base_store(ros1: bool = False) -> Any:
    from rosbags.typesys import Stores, get_typestore

    return get_typestore(Stores.ROS1_NOETIC if ros1 else Stores.ROS2_HUMBLE)


@lru_cache(maxsize=16)
def _cached_store(
    key: tuple[tuple[str, tuple[str, str]], ...], ros1: bool
) -> tuple[Any, dict[str, str]]:
    """Typestores by their definitions: one MCAP's schemas are parsed (and compiled) once."""
    from cubelog.parsers.rostypes import typestore_with_failures

    return typestore_with_failures(dict(key), ros1=ros1)


def detect(path: Path, head: bytes) -> bool:
    """Whether ``path`` is an MCAP file (by its magic bytes).

    Args:
        path: The file or folder.
        head: Its first bytes (empty for a folder).

    Returns:
        True for a file starting with ``\\x89MCAP0\\r\\n``.
    """
    return Path(path).is_file() and head.startswith(MAGIC)


# --------------------------------------------------------------------------------------------
# Writer


def _record_dtype(size: int) -> np.dtype:
    return np.dtype(
        [
            ("op", "u1"),
            ("len", "<u8"),
            ("chan", "<u2"),
            ("seq", "<u4"),
            ("log", "<u8"),
            ("pub", "<u8"),
            ("data", "u1", (size,)),
        ]
    )


def _compressor(compression: str) -> tuple[str, Callable[[bytes], bytes]]:
    if compression == "zstd":
        import zstandard

        ctx = zstandard.ZstdCompressor(level=1)
        return "zstd", ctx.compress
    if compression == "lz4":
        import lz4.frame

        return "lz4", lz4.frame.compress
    if compression in ("", "none"):
        return "", bytes
    raise ValueError(f"unknown MCAP compression {compression!r} (zstd, lz4 or none)")


# What ``ros2 bag record`` stores for a reliable, volatile publisher (rosbag2's YAML list of QoS
# profile dicts; the MCAP ros2 profile requires the key on every channel).
OFFERED_QOS = (
    "- history: 3\n  depth: 0\n  reliability: 1\n  durability: 2\n  deadline:\n    sec: 0\n"
    "    nsec: 0\n  lifespan:\n    sec: 0\n    nsec: 0\n  liveliness: 1\n"
    "  liveliness_lease_duration:\n    sec: 0\n    nsec: 0\n"
    "  avoid_ros_namespace_conventions: false"
)


def write(
    path: str | Path,
    topics: Sequence[Topic],
    meta: LogMeta,
    *,
    compression: str = "zstd",
    chunk_size: int = CHUNK_SIZE,
) -> None:
    """Write topics as an MCAP file (ros2 profile, CDR messages, ``ros2msg`` schemas).

    One channel per topic (with the ``offered_qos_profiles`` metadata of ``OFFERED_QOS``), one
    schema per message type (the concatenated definition text that ``ros2 bag`` writes),
    messages interleaved in log-time order across topics (ties in topic order) with
    ``log_time = publish_time = time_ns`` and ``sequence`` = row number. Each ``meta.metadata``
    entry becomes a Metadata record. The output depends only on the input.

    Args:
        path: Output file (overwritten).
        topics: Topics in the cubelog schema (see :func:`cubelog.parsers.cdr.layout_for_topic`).
        meta: Metadata to store.
        compression: ``"zstd"``, ``"lz4"`` or ``"none"``.
        chunk_size: Target uncompressed chunk size in bytes.

    Raises:
        ValueError: For an unknown type or column, negative times, or a bad compression name.
        OSError: When the file cannot be written.
    """
    from mcap.data_stream import RecordBuilder
    from mcap.opcode import Opcode
    from mcap.records import (
        Channel,
        ChunkIndex,
        DataEnd,
        Footer,
        Header,
        Metadata,
        MetadataIndex,
        Schema,
        Statistics,
        SummaryOffset,
    )

    comp_name, compress = _compressor(compression)
    ts = _base_store(False)

    schemas: dict[str, Schema] = {}
    channels: list[Channel] = []
    records: list[npt.NDArray[np.uint8]] = []  # per channel: (n, 31 + size) message records
    sizes: list[int] = []
    times: list[npt.NDArray[np.int64]] = []
    for cid, topic in enumerate(topics, start=1):
        layout = cdr.layout_for_topic(ts, topic)
        if topic.type not in schemas:
            text = ts.generate_msgdef(topic.type, ros_version=2)[0]
            schemas[topic.type] = Schema(
                id=len(schemas) + 1, data=text.encode(), encoding="ros2msg", name=topic.type
            )
        channels.append(
            Channel(
                id=cid,
                topic=topic.name,
                message_encoding="cdr",
                metadata={"offered_qos_profiles": OFFERED_QOS},
                schema_id=schemas[topic.type].id,
            )
        )
        t = np.asarray(topic.time_ns, dtype=np.int64)
        if len(t) and t.min() < 0:
            raise ValueError(f"{topic.name}: negative timestamps cannot be written to MCAP")
        payload = cdr.encode_bulk(layout, topic)
        rsize = 31 + layout.size
        recs = np.zeros(len(t), dtype=_record_dtype(layout.size))
        recs["op"] = _OP_MESSAGE
        recs["len"] = 22 + layout.size
        recs["chan"] = cid
        recs["seq"] = np.arange(len(t), dtype=np.uint64) & 0xFFFFFFFF
        recs["log"] = t
        recs["pub"] = t
        recs["data"] = payload
        records.append(recs.view(np.uint8).reshape(len(t), rsize))
        sizes.append(rsize)
        times.append(t)

    counts = np.array([len(t) for t in times], dtype=np.int64)
    n_total = int(counts.sum())
    all_t = np.concatenate(times) if times else np.zeros(0, dtype=np.int64)
    all_chan = np.repeat(np.arange(1, len(topics) + 1, dtype=np.int64), counts)
    all_size = np.repeat(np.array(sizes, dtype=np.int64), counts)
    order = np.argsort(all_t, kind="stable")
    row_ord = (np.arange(n_total, dtype=np.int64) - np.repeat(np.cumsum(counts) - counts, counts))[
        order
    ]
    t_ord = all_t[order]
    c_ord = all_chan[order]
    end_off = np.cumsum(all_size[order])
    start_off = end_off - all_size[order]

    with open(path, "wb") as f:
        builder = RecordBuilder()
        f.write(MAGIC)
        Header(profile="ros2", library=LIBRARY).write(builder)
        for schema in schemas.values():
            schema.write(builder)
        for channel in channels:
            channel.write(builder)
        f.write(builder.end())
        metadata_indexes: list[MetadataIndex] = []
        for name, record in meta.metadata.items():
            offset = f.tell()
            Metadata(name=str(name), metadata={str(k): str(v) for k, v in record.items()}).write(
                builder
            )
            blob = builder.end()
            f.write(blob)
            metadata_indexes.append(MetadataIndex(offset=offset, length=len(blob), name=name))

        chunk_indexes: list[ChunkIndex] = []
        a = 0
        while a < n_total:
            b = int(np.searchsorted(end_off, start_off[a] + chunk_size, side="right"))
            b = max(b, a + 1)
            offs = start_off[a:b] - start_off[a]
            ct = t_ord[a:b]
            cc = c_ord[a:b]
            buf = np.empty(int(end_off[b - 1] - start_off[a]), dtype=np.uint8)
            rows = row_ord[a:b]
            for cid in np.unique(cc).tolist():
                sel = cc == cid
                rec = records[cid - 1]
                win = np.lib.stride_tricks.sliding_window_view(buf, rec.shape[1], writeable=True)
                win[offs[sel]] = rec[rows[sel]]
            data = buf.tobytes()
            compressed = compress(data)
            t0, t1 = int(ct.min()), int(ct.max())
            comp_b = comp_name.encode()
            head = struct.pack(
                "<BQQQQI",
                _OP_CHUNK,
                8 + 8 + 8 + 4 + 4 + len(comp_b) + 8 + len(compressed),
                t0,
                t1,
                len(data),
                zlib.crc32(data),
            )
            head += struct.pack("<I", len(comp_b)) + comp_b + struct.pack("<Q", len(compressed))
            chunk_start = f.tell()
            f.write(head)
            f.write(compressed)
            chunk_len = len(head) + len(compressed)
            index_start = f.tell()
            index_offsets: dict[int, int] = {}
            index_blobs: list[bytes] = []
            pos = index_start
            for cid in np.unique(cc).tolist():
                sel = cc == cid
                entries = np.empty((int(sel.sum()), 2), dtype="<u8")
                entries[:, 0] = ct[sel]
                entries[:, 1] = offs[sel]
                body = entries.tobytes()
                blob = (
                    struct.pack("<BQHI", _OP_MESSAGE_INDEX, 2 + 4 + len(body), cid, len(body))
                    + body
                )
                index_offsets[int(cid)] = pos
                pos += len(blob)
                index_blobs.append(blob)
            f.write(b"".join(index_blobs))
            chunk_indexes.append(
                ChunkIndex(
                    message_start_time=t0,
                    message_end_time=t1,
                    chunk_start_offset=chunk_start,
                    chunk_length=chunk_len,
                    message_index_offsets=index_offsets,
                    message_index_length=pos - index_start,
                    compression=comp_name,
                    compressed_size=len(compressed),
                    uncompressed_size=len(data),
                )
            )
            a = b

        DataEnd(data_section_crc=0).write(builder)
        f.write(builder.end())

        summary_start = f.tell()
        sb = RecordBuilder()
        offsets: list[SummaryOffset] = []

        def group(opcode: int, records: Sequence[Any]) -> None:
            start = sb.count
            for r in records:
                r.write(sb)
            if records:
                offsets.append(
                    SummaryOffset(
                        group_opcode=opcode,
                        group_start=summary_start + start,
                        group_length=sb.count - start,
                    )
                )

        stats = Statistics(
            attachment_count=0,
            channel_count=len(channels),
            channel_message_counts={i + 1: int(c) for i, c in enumerate(counts.tolist()) if c > 0},
            chunk_count=len(chunk_indexes),
            message_count=n_total,
            message_end_time=int(all_t.max()) if n_total else 0,
            message_start_time=int(all_t.min()) if n_total else 0,
            metadata_count=len(metadata_indexes),
            schema_count=len(schemas),
        )
        group(Opcode.SCHEMA, list(schemas.values()))
        group(Opcode.CHANNEL, channels)
        group(Opcode.STATISTICS, [stats])
        group(Opcode.CHUNK_INDEX, chunk_indexes)
        group(Opcode.METADATA_INDEX, metadata_indexes)
        summary_offset_start = summary_start + sb.count
        for so in offsets:
            so.write(sb)
        summary = sb.end()
        crc = zlib.crc32(summary)
        crc = zlib.crc32(
            struct.pack("<BQQQ", Opcode.FOOTER, 20, summary_start, summary_offset_start), crc
        )
        f.write(summary)
        Footer(
            summary_start=summary_start, summary_offset_start=summary_offset_start, summary_crc=crc
        ).write(builder)
        f.write(builder.end())
        f.write(MAGIC)


# --------------------------------------------------------------------------------------------
# Reader

_MAX_CHUNK = 4 * 2**30
_FOOTER_LEN = 1 + 8 + 20  # opcode, record length, summary_start, summary_offset_start, crc
_PARTS: dict[int, str] = {
    0x01: "header",
    0x02: "footer",
    0x03: "schema",
    0x04: "channel",
    0x05: "message",
    0x06: "chunk",
    0x07: "message index",
    0x08: "chunk index",
    0x09: "attachment",
    0x0A: "attachment index",
    0x0B: "statistics",
    0x0C: "metadata",
    0x0D: "metadata index",
    0x0E: "summary offset",
    0x0F: "data end",
}


class _BoundedFile:
    """A read-only file whose ``read(n)`` never asks for more than what is left in the file.

    The ``mcap`` library reads length fields and then ``read(length)``; on a damaged file a
    length of 2**60 would otherwise make Python allocate that much before finding the end.
    """

    def __init__(self, f: io.BufferedReader, size: int) -> None:
        self._f = f
        self._size = size

    def readable(self) -> bool:
        return True

    def seekable(self) -> bool:
        return True

    def read(self, n: int | None = -1) -> bytes:
        left = max(0, self._size - self._f.tell())
        if n is None or n < 0 or n > left:
            n = left
        return self._f.read(n)

    def seek(self, offset: int, whence: int = io.SEEK_SET) -> int:
        return self._f.seek(offset, whence)

    def tell(self) -> int:
        return self._f.tell()


class _Damaged(Exception):
    """A record that cannot be decoded (bad length, compression, CRC)."""


@dataclass
class _Block:
    """Messages of one channel from one chunk (or from top-level message records)."""

    log_time: npt.NDArray[np.int64]
    fixed: npt.NDArray[np.uint8] | None = None  # (n, size) when all payloads have one size
    payloads: list[bytes] | None = None
    first: int = 0  # offset of the first message in its chunk (for the order of topics)


@dataclass
class _Channel:
    id: int
    topic: str
    encoding: str
    schema_id: int
    blocks: list[_Block] = field(default_factory=list)
    count: int = 0
    expected: int = 0  # message count from the summary statistics (0: unknown)
    buf: npt.NDArray[np.uint8] | None = None  # same-size messages, preallocated
    buf_times: list[npt.NDArray[np.int64]] = field(default_factory=list)
    filled: int = 0

    def flush(self) -> None:
        """Move the preallocated buffer's rows into ``blocks`` (as one block)."""
        if self.buf is not None:
            log = np.concatenate(self.buf_times) if self.buf_times else np.zeros(0, np.int64)
            self.blocks.append(_Block(log, fixed=self.buf[: self.filled]))
            self.buf = None
            self.buf_times = []
            self.filled = 0


def _decompress(compression: str, data: bytes, size: int) -> bytes:
    if size > _MAX_CHUNK:
        raise _Damaged(f"chunk claims {size} uncompressed bytes")
    if compression == "":
        out = data
    elif compression == "zstd":
        import zstandard

        try:
            out = zstandard.ZstdDecompressor().decompress(data, max_output_size=size)
        except zstandard.ZstdError as exc:
            raise _Damaged(f"zstd: {exc}") from None
    elif compression == "lz4":
        import lz4.frame

        try:
            out = lz4.frame.decompress(data)
        except RuntimeError as exc:
            raise _Damaged(f"lz4: {exc}") from None
    else:
        raise _Damaged(f"unsupported chunk compression {compression!r}")
    if len(out) != size:
        raise _Damaged(f"chunk decompresses to {len(out)} bytes, header says {size}")
    return out


def _parse_chunk(rec: bytes) -> tuple[int, int, bytes]:
    """A chunk record body -> (start time, crc, uncompressed records)."""
    if len(rec) < 40:
        raise _Damaged("chunk record too short")
    t0, _t1, usize, crc, clen = struct.unpack_from("<QQQII", rec, 0)
    pos = 32
    if pos + clen + 8 > len(rec):
        raise _Damaged("chunk compression name overruns the record")
    comp = rec[pos : pos + clen].decode("utf-8", "replace")
    pos += clen
    (dlen,) = struct.unpack_from("<Q", rec, pos)
    pos += 8
    if pos + dlen > len(rec):
        raise _Damaged("chunk data overruns the record")
    data = _decompress(comp, rec[pos : pos + dlen], usize)
    if crc and zlib.crc32(data) != crc:
        raise _Damaged("chunk CRC mismatch")
    return t0, crc, data


@njit(cache=True, nogil=True)
def _gather_rows(arr: npt.NDArray[np.uint8], offs: npt.NDArray[np.int64], width: int) -> Any:
    out = np.empty((len(offs), width), dtype=np.uint8)
    for i in range(len(offs)):
        o = offs[i]
        for j in range(width):
            out[i, j] = arr[o + j]
    return out


def _gather(arr: npt.NDArray[np.uint8], offs: npt.NDArray[np.int64], width: int) -> np.ndarray:
    """Rows ``arr[o : o + width]`` for each offset, as one C-contiguous (n, width) array
    (a compiled copy loop: numpy's fancy indexing over a sliding window is 5x slower)."""
    if width == 0 or len(offs) == 0:
        return np.zeros((len(offs), width), dtype=np.uint8)
    offs = np.ascontiguousarray(offs, dtype=np.int64)
    if width < 0 or int(offs.min()) < 0 or int(offs.max()) + width > len(arr):
        raise _Damaged("message index points outside its chunk")
    return _gather_rows(arr, offs, width)  # type: ignore[no-any-return]


def _split_indexed(
    data: bytes, index: Mapping[int, npt.NDArray[np.int64]]
) -> dict[int, _Block] | None:
    """Cut a chunk's messages out by its message indexes; None when the indexes do not fit."""
    arr = np.frombuffer(data, dtype=np.uint8)
    out: dict[int, _Block] = {}
    total = 0
    for cid, offs in index.items():
        if len(offs) == 0:
            continue
        offs = np.sort(offs)
        if offs[-1] + 31 > len(data) or np.any(np.diff(offs) < 31):
            return None
        head = _gather(arr, offs, 31)
        if np.any(head[:, 0] != _OP_MESSAGE):
            return None
        length = np.ascontiguousarray(head[:, 1:9]).view("<u8").ravel().astype(np.int64)
        chan = np.ascontiguousarray(head[:, 9:11]).view("<u2").ravel()
        log = np.ascontiguousarray(head[:, 15:23]).view("<u8").ravel().astype(np.int64)
        if np.any(chan != cid) or np.any(length < 22) or np.any(offs + 9 + length > len(data)):
            return None
        total += len(offs)
        size = int(length[0]) - 22
        if np.all(length == length[0]) and size > 0:
            out[cid] = _Block(log, fixed=_gather(arr, offs + 31, size), first=int(offs[0]))
        else:
            out[cid] = _Block(
                log,
                payloads=[
                    data[o + 31 : o + 9 + n]
                    for o, n in zip(offs.tolist(), length.tolist(), strict=True)
                ],
                first=int(offs[0]),
            )
    return out


def _split_walk(data: bytes, partial: bool = False) -> tuple[dict[int, _Block], list[Any]]:
    """Walk a chunk's records one by one -> (blocks by channel, schema/channel records).

    With ``partial`` (a chunk cut short), stop quietly at the first incomplete record.
    """
    from mcap.data_stream import ReadDataStream
    from mcap.records import Channel, Schema

    per: dict[int, tuple[list[int], list[bytes]]] = {}
    firsts: dict[int, int] = {}
    others: list[Any] = []
    pos, end = 0, len(data)
    while pos < end:
        if pos + 9 > end:
            if partial:
                break
            raise _Damaged("chunk ends inside a record header")
        op, length = struct.unpack_from("<BQ", data, pos)
        body = pos + 9
        if body + length > end:
            if partial:
                break
            raise _Damaged("record overruns its chunk")
        if op == _OP_MESSAGE:
            if length < 22:
                raise _Damaged("message record too short")
            cid, _seq, log, _pub = struct.unpack_from("<HIQQ", data, body)
            firsts.setdefault(cid, pos)
            times, pays = per.setdefault(cid, ([], []))
            times.append(log)
            pays.append(data[body + 22 : body + length])
        elif op in (0x03, 0x04):
            stream = ReadDataStream(io.BytesIO(data[body : body + length]))
            others.append(Schema.read(stream) if op == 0x03 else Channel.read(stream))
        pos = body + length
    blocks = {
        cid: _Block(np.array(t, dtype=np.uint64).astype(np.int64), payloads=p, first=firsts[cid])
        for cid, (t, p) in per.items()
    }
    return blocks, others


def _parse_message_indexes(blob: bytes) -> dict[int, npt.NDArray[np.int64]]:
    out: dict[int, npt.NDArray[np.int64]] = {}
    pos = 0
    while pos + 15 <= len(blob):
        op, length, cid, rlen = struct.unpack_from("<BQHI", blob, pos)
        if op != _OP_MESSAGE_INDEX or rlen % 16 or 6 + rlen > length:
            raise _Damaged("bad message index record")
        start = pos + 15
        if start + rlen > len(blob):
            raise _Damaged("message index overruns")
        ent = np.frombuffer(blob, dtype="<u8", count=rlen // 8, offset=start).reshape(-1, 2)
        out[cid] = ent[:, 1].astype(np.int64)
        pos += 9 + length
    return out


def _flatten_json(obj: Any, prefix: str, out: dict[str, Any]) -> None:
    if isinstance(obj, dict):
        for k, v in obj.items():
            _flatten_json(v, f"{prefix}{k}.", out)
    elif isinstance(obj, list):
        base = prefix[:-1]
        for i, v in enumerate(obj):
            _flatten_json(v, f"{base}[{i}].", out)
        if obj and all(isinstance(v, str) for v in obj):
            out[base] = tuple(obj)
    else:
        out[prefix[:-1]] = obj


def _decode_json(
    payloads: Sequence[bytes], bad: list[int]
) -> tuple[dict[str, np.ndarray], dict[str, object]]:
    """JSON messages -> numeric leaves as columns (NaN where missing), constant strings static.

    Messages that are not JSON objects are left out and their indices appended to ``bad``.
    """
    rows: list[dict[str, Any]] = []
    for i, p in enumerate(payloads):
        row: dict[str, Any] = {}
        try:
            obj = json.loads(p)
            if not isinstance(obj, dict):
                raise ValueError("not an object")
            _flatten_json(obj, "", row)
        except (ValueError, UnicodeDecodeError, RecursionError):
            bad.append(i)
            continue
        rows.append(row)
    keys: dict[str, None] = {}
    for r in rows:
        for k in r:
            keys.setdefault(k, None)
    cols: dict[str, np.ndarray] = {}
    static: dict[str, object] = {}
    for k in keys:
        vals: list[Any] = [r.get(k) for r in rows]
        kinds = {type(v) for v in vals}
        if kinds <= {int, float, bool} and kinds:
            if kinds == {bool}:
                cols[k] = np.array(vals, dtype=bool)
            elif kinds == {int} and all(-(2**63) <= v < 2**63 for v in vals):
                cols[k] = np.array(vals, dtype=np.int64)
            else:
                cols[k] = np.array([float(v) for v in vals], dtype=np.float64)
        elif kinds <= {int, float, bool, type(None)} and kinds - {type(None)}:
            cols[k] = np.array([np.nan if v is None else float(v) for v in vals])
        elif kinds <= {str, tuple} and all(v == vals[0] for v in vals):
            static[k] = list(vals[0]) if isinstance(vals[0], tuple) else vals[0]
    if "header.stamp.nsec" in cols and "header.stamp.nanosec" not in cols:
        cols["header.stamp.nanosec"] = cols.pop("header.stamp.nsec")
    return cols, static


class Reader(ReaderBase):
    """Reads an MCAP file into topics (see the module docstring for the decoding rules).

    Args:
        path: The ``.mcap`` file.
    """

    def __init__(self, path: str | Path) -> None:
        super().__init__(path)
        self._f: io.BufferedReader | None = None
        self._size = 0

    def open(self) -> None:
        """Open the file and check its magic.

        Raises:
            LogFormatError: When it cannot be opened or is not an MCAP file.
        """
        if self._f is not None:
            return
        try:
            f = open(self.path, "rb")  # noqa: SIM115 - closed in close()
        except OSError as exc:
            raise LogFormatError(self.path, f"cannot open: {exc.strerror}") from None
        head = f.read(len(MAGIC))
        if head != MAGIC:
            f.close()
            raise LogFormatError(self.path, "not an MCAP file (bad magic)", 0)
        self._size = f.seek(0, io.SEEK_END)
        self._f = f

    def close(self) -> None:
        """Close the file."""
        if self._f is not None:
            self._f.close()
            self._f = None

    def read(
        self, topics: Collection[str] | None = None, progress: Progress | None = None
    ) -> ParsedLog:
        """Read (and decode) the whole file.

        Args:
            topics: Decode only these topics (others go to ``undecoded``); all when None.
            progress: Called as ``progress(bytes_done, bytes_total)``.

        Returns:
            The parsed log; damage (truncation, bad chunks) is reported in ``damage``.

        Raises:
            LogFormatError: When the file is not MCAP or nothing at all can be read.
        """
        self.open()
        assert self._f is not None
        try:
            return self._read(topics, progress)
        except LogFormatError:
            raise
        except MemoryError:
            raise LogFormatError(self.path, "a record length is absurd (out of memory)") from None
        except Exception as exc:  # never let a library error escape on damaged input
            raise LogFormatError(
                self.path, f"cannot read MCAP: {type(exc).__name__}: {exc}"
            ) from None

    # -- internals ---------------------------------------------------------------------------

    def _read_at(self, offset: int, length: int) -> bytes:
        assert self._f is not None
        if offset < 0 or length < 0 or offset + length > self._size:
            raise _Damaged(f"record at {offset} (+{length}) is outside the file")
        self._f.seek(offset)
        data = self._f.read(length)
        if len(data) != length:
            raise _Damaged("short read")
        return data

    def _read(self, topics: Collection[str] | None, progress: Progress | None) -> ParsedLog:
        from mcap.reader import SeekingReader

        assert self._f is not None
        damage = Damage()
        meta = LogMeta()
        want = set(topics) if topics is not None else None
        st = _State(want)
        summary = None
        crc_note = self._summary_crc_problem()
        if crc_note:
            damage.warn(f"{crc_note}; the summary is not trusted, read the file linearly")
            self._read_linear(st, meta, damage, progress)
            return self._finish(st, meta, damage)
        try:
            self._f.seek(0)
            bounded: Any = _BoundedFile(self._f, self._size)
            summary = SeekingReader(bounded, record_size_limit=self._size).get_summary()
        except Exception as exc:
            st.summary_error = f"{type(exc).__name__}: {exc}"
        if summary is not None and summary.chunk_indexes:
            try:
                self._read_indexed(summary, st, meta, damage, progress)
                stats = summary.statistics
                if (
                    stats is not None
                    and not damage.bad_frames
                    and any(
                        st.counts().get(cid, 0) != n
                        for cid, n in stats.channel_message_counts.items()
                    )
                ):
                    # the message indexes miss messages the statistics count: walk the chunks
                    st = _State(want)
                    meta = LogMeta()
                    self._read_indexed(summary, st, meta, damage, progress, use_index=False)
            except Exception as exc:
                damage.warn(f"the MCAP index is damaged ({exc}); read the file linearly instead")
                st = _State(want)
                meta = LogMeta()
                self._read_linear(st, meta, damage, progress)
        else:
            self._read_linear(st, meta, damage, progress)
        return self._finish(st, meta, damage)

    def _summary_crc_problem(self) -> str:
        """Why the summary section fails its CRC (empty when it passes or has none).

        The footer's ``summary_crc`` covers the bytes from ``summary_start`` through the footer's
        ``summary_offset_start`` field; 0 means not computed.
        """
        assert self._f is not None
        tail = _FOOTER_LEN + len(MAGIC)
        if self._size < len(MAGIC) + tail:
            return ""
        self._f.seek(self._size - tail)
        foot = self._f.read(tail)
        if foot[-len(MAGIC) :] != MAGIC or foot[0] != 0x02:
            return ""
        length, start, offset_start, crc = struct.unpack_from("<QQQI", foot, 1)
        footer_at = self._size - tail
        if length != 20 or crc == 0 or start == 0:
            return ""
        if not len(MAGIC) <= start <= footer_at or not (offset_start == 0 or start <= offset_start):
            return f"the footer points at a summary outside the file (byte {start})"
        self._f.seek(start)
        body = self._f.read(footer_at - start)
        got = zlib.crc32(foot[: _FOOTER_LEN - 4], zlib.crc32(body))
        if got != crc:
            return f"the summary section (bytes {start}-{footer_at}) fails its CRC"
        return ""

    def _read_indexed(
        self,
        summary: Any,
        st: _State,
        meta: LogMeta,
        damage: Damage,
        progress: Progress | None,
        use_index: bool = True,
    ) -> None:
        from mcap.data_stream import ReadDataStream
        from mcap.records import Metadata

        for schema in summary.schemas.values():
            st.schemas[schema.id] = schema
        for ch in summary.channels.values():
            st.add_channel(ch)
        if summary.statistics is not None:
            for cid, n in summary.statistics.channel_message_counts.items():
                if cid in st.channels and 0 < n <= self._size:
                    st.channels[cid].expected = int(n)
        for mi in summary.metadata_indexes:
            try:
                blob = self._read_at(mi.offset, mi.length)
                if blob[0] != 0x0C:
                    raise _Damaged("not a metadata record")
                md = Metadata.read(ReadDataStream(io.BytesIO(blob[9:])))
                meta.metadata[md.name] = dict(md.metadata)
            except Exception as exc:
                damage.bad_frames += 1
                damage.warn(f"metadata record at byte {mi.offset} is damaged ({exc}); skipped")
        stats = summary.statistics
        if not summary.metadata_indexes and (stats is None or stats.metadata_count):
            self._skim_metadata(meta, damage)
        chunks = sorted(summary.chunk_indexes, key=lambda c: c.chunk_start_offset)
        done = 0
        # Reading, decompressing and CRC-checking chunks release the GIL: two threads do that
        # ahead (a bounded window), while this thread cuts the messages out in file order.
        window = 4
        with ThreadPoolExecutor(max_workers=2) as pool:
            futures = [
                pool.submit(self._prepare_chunk, ci, st, use_index) for ci in chunks[:window]
            ]
            for i, ci in enumerate(chunks):
                if i + window < len(chunks):
                    futures.append(
                        pool.submit(self._prepare_chunk, chunks[i + window], st, use_index)
                    )
                try:
                    self._add_chunk(futures[i].result(), st, use_index)
                except (_Damaged, struct.error, IndexError, ValueError) as exc:
                    damage.bad_frames += 1
                    damage.warn(
                        f"chunk at byte {ci.chunk_start_offset} ({ci.chunk_length} bytes) is "
                        f"damaged ({exc}); its messages are lost"
                    )
                futures[i] = None  # type: ignore[call-overload]
                done += ci.chunk_length
                if progress is not None:
                    progress(min(done, self._size), self._size)

    def _skim_metadata(self, meta: LogMeta, damage: Damage) -> None:
        """Metadata records without a metadata index: hop over the top-level records."""
        from mcap.data_stream import ReadDataStream
        from mcap.records import Metadata

        pos = 8
        while pos + 9 <= self._size:
            op, length = struct.unpack_from("<BQ", self._read_at(pos, 9))
            if op in (0x02, 0x0F) or pos + 9 + length > self._size:  # footer, data end
                break
            if op == 0x0C:
                try:
                    body = self._read_at(pos + 9, length)
                    md = Metadata.read(ReadDataStream(io.BytesIO(body)))
                    meta.metadata[md.name] = dict(md.metadata)
                except Exception as exc:
                    damage.bad_frames += 1
                    damage.warn(f"metadata record at byte {pos} is damaged ({exc}); skipped")
            pos += 9 + length

    def _pread(self, offset: int, length: int) -> bytes:
        """Thread-safe :meth:`_read_at` (positional read)."""
        assert self._f is not None
        if offset < 0 or length < 0 or offset + length > self._size:
            raise _Damaged(f"record at {offset} (+{length}) is outside the file")
        data = os.pread(self._f.fileno(), length, offset)
        if len(data) != length:
            raise _Damaged("short read")
        return data

    def _prepare_chunk(self, ci: Any, st: _State, use_index: bool) -> tuple[Any, Any]:
        """Read, check and decompress one chunk (runs in a worker thread).

        Returns:
            (index, data): data is None when no wanted channel is in the chunk.
        """
        rec = self._pread(ci.chunk_start_offset, ci.chunk_length)
        if rec[0] != _OP_CHUNK:
            raise _Damaged("chunk index does not point at a chunk")
        (rlen,) = struct.unpack_from("<Q", rec, 1)
        if 9 + rlen != len(rec):
            raise _Damaged("chunk length disagrees with its index")
        index = None
        if ci.message_index_offsets and ci.message_index_length:
            try:
                idx_blob = self._pread(
                    ci.chunk_start_offset + ci.chunk_length, ci.message_index_length
                )
                index = _parse_message_indexes(idx_blob)
            except _Damaged:
                index = None
            if index is not None and (
                set(index) != set(ci.message_index_offsets)
                or any(c not in st.channels for c in index)
            ):
                index = None
        if index is not None and not any(st.wanted_id(c) for c in index):
            return index, None
        _t0, _crc, data = _parse_chunk(rec[9:])
        return index, data

    def _add_chunk(self, prepared: tuple[Any, Any], st: _State, use_index: bool) -> None:
        """Cut a prepared chunk's messages out by its message indexes when they fit, else walk
        it record by record."""
        index, data = prepared
        if data is None:
            for cid, offs in index.items():  # nothing wanted here: only count
                st.count_only(cid, len(offs))
            return
        blocks = _split_indexed(data, index) if index is not None and use_index else None
        if blocks is None:
            blocks, others = _split_walk(data)
            st.add_records(others)
        st.add_blocks(blocks)

    def _read_linear(
        self, st: _State, meta: LogMeta, damage: Damage, progress: Progress | None
    ) -> None:
        from mcap.records import Channel, Chunk, Footer, Message, Metadata, Schema
        from mcap.stream_reader import StreamReader

        assert self._f is not None
        self._f.seek(0)
        bounded: Any = _BoundedFile(self._f, self._size)
        reader = StreamReader(bounded, emit_chunks=True, record_size_limit=self._size)
        good_end = reported = 8
        top: dict[int, tuple[list[int], list[bytes]]] = {}
        complete = False
        try:
            for record in reader.records:
                if isinstance(record, Schema):
                    st.schemas[record.id] = record
                elif isinstance(record, Channel):
                    st.add_channel(record)
                elif isinstance(record, Message):
                    times, pays = top.setdefault(record.channel_id, ([], []))
                    times.append(record.log_time)
                    pays.append(record.data)
                elif isinstance(record, Chunk):
                    try:
                        usize = record.uncompressed_size
                        data = _decompress(record.compression, record.data, usize)
                        if record.uncompressed_crc and zlib.crc32(data) != record.uncompressed_crc:
                            raise _Damaged("chunk CRC mismatch")
                        blocks, others = _split_walk(data)
                        st.add_records(others)
                        st.add_blocks(blocks)
                    except (_Damaged, struct.error, ValueError, UnicodeDecodeError) as exc:
                        damage.bad_frames += 1
                        damage.warn(
                            f"chunk ending at byte {self._f.tell()} is damaged ({exc}); "
                            "its messages are lost"
                        )
                elif isinstance(record, Metadata):
                    meta.metadata[record.name] = dict(record.metadata)
                elif isinstance(record, Footer):
                    complete = True
                good_end = self._f.tell()
                if progress is not None and (good_end - reported >= 1 << 20 or complete):
                    reported = good_end
                    progress(good_end, self._size)
                if complete:
                    break
        except Exception as exc:
            lost = self._size - good_end
            if good_end <= 8 and not st.channels:
                raise LogFormatError(
                    self.path, f"no readable MCAP record ({type(exc).__name__}: {exc})", 8
                ) from None
            name = type(exc).__name__
            cut, salvaged = self._salvage(good_end, st)
            eof = cut or name in ("EndOfFile", "error")
            if eof:
                damage.truncated = True
                part = _PARTS.get(self._opcode_at(good_end), "record")
                extra = f"; {salvaged} message(s) recovered from it" if salvaged else ""
                damage.warn(
                    f"file is truncated: it ends inside a {part} record that starts at byte "
                    f"{good_end}; the last {lost} bytes (that incomplete record, and the summary) "
                    f"are lost{extra}"
                )
            else:
                damage.bad_frames += 1
                damage.warn(
                    f"bad record after byte {good_end} ({name}: {exc}); "
                    f"the remaining {lost} bytes are not read"
                )
        if not complete and not damage.truncated and not damage.bad_frames:
            damage.truncated = True
            damage.warn(f"file ends at byte {good_end} without a footer")
        for cid, (times, pays) in top.items():
            st.add_blocks(
                {cid: _Block(np.array(times, dtype=np.uint64).astype(np.int64), payloads=pays)}
            )

    def _opcode_at(self, offset: int) -> int:
        try:
            return self._read_at(offset, 1)[0]
        except _Damaged:
            return -1

    def _salvage(self, start: int, st: _State) -> tuple[bool, int]:
        """After a failed record at ``start``: does the file end inside it, and the number of
        messages recovered from it (complete messages of a cut uncompressed chunk)."""
        avail = self._size - start
        if avail < 9:
            return True, 0
        op, length = struct.unpack_from("<BQ", self._read_at(start, 9))
        if start + 9 + length <= self._size:
            return False, 0
        if op != _OP_CHUNK or avail < 9 + 40:
            return True, 0
        body = self._read_at(start + 9, avail - 9)
        clen = struct.unpack_from("<I", body, 28)[0]
        if clen != 0 or len(body) < 40:  # only uncompressed chunks can be read in part
            return True, 0
        try:
            blocks, others = _split_walk(body[40:], partial=True)
        except (_Damaged, struct.error, ValueError, UnicodeDecodeError):
            return True, 0
        st.add_records(others)
        st.add_blocks(blocks)
        return True, sum(len(b.log_time) for b in blocks.values())

    def _finish(self, st: _State, meta: LogMeta, damage: Damage) -> ParsedLog:
        defs2: dict[str, tuple[str, str]] = {}
        defs1: dict[str, tuple[str, str]] = {}
        for schema in st.schemas.values():
            text = schema.data.decode("utf-8", "replace")
            if schema.encoding in ("ros2msg", "ros2idl"):
                defs2[schema.name] = (schema.encoding, text)
            elif schema.encoding == "ros1msg":
                defs1[schema.name] = (schema.encoding, text)
        stores: dict[bool, tuple[Any, dict[str, str]]] = {}
        if defs2:
            stores[False] = _cached_store(tuple(sorted(defs2.items())), False)
        if defs1:
            stores[True] = _cached_store(tuple(sorted(defs1.items())), True)

        result = ParsedLog(str(self.path), FORMAT, {}, meta, damage)
        starts: list[int] = []
        for ch in st.ordered_channels():
            ch.flush()
            schema = st.schemas.get(ch.schema_id)
            mtype = normalise_msgtype(schema.name) if schema is not None else ""
            if ch.count == 0 or not ch.blocks:
                result.undecoded[ch.topic] = (mtype, ch.count)
                continue
            log = np.concatenate([b.log_time for b in ch.blocks])
            starts.append(int(log.min()))
            bad: list[int] = []
            try:
                cols, static = self._decode_channel(ch, schema, stores, bad)
            except _Undecodable as exc:
                ch.blocks = []
                result.undecoded[ch.topic] = (mtype, ch.count)
                result.undecoded_spans[ch.topic] = (int(log.min()), int(log.max()))
                damage.warn(
                    f"{ch.topic}: {ch.count} message(s) of {mtype or '?'} not decoded: {exc}"
                )
                continue
            ch.blocks = []  # the decoded columns hold what they need: free the raw messages
            if bad:
                damage.bad_frames += len(bad)
                damage.warn(f"{ch.topic}: {len(bad)} message(s) cannot be deserialised; dropped")
                keep = np.ones(len(log), dtype=bool)
                keep[bad] = False
                log = log[keep]
            if len(log) == 0:  # every message was bad
                result.undecoded[ch.topic] = (mtype, ch.count)
                continue
            time_ns = cdr.header_time_ns(cols, log)
            frame_id = static.pop("header.frame_id", "")
            topic = Topic(
                ch.topic,
                mtype,
                time_ns,
                cols,
                frame_id if isinstance(frame_id, str) else "",
                {},
                static,
            )
            if ch.topic in result.topics:  # two channels on one topic: keep both
                topic = replace(topic, name=f"{ch.topic}#{ch.id}")
            result.topics[topic.name] = check_times(topic, damage)
        for name, (mtype, count) in st.skipped.items():
            result.undecoded.setdefault(name, (mtype, count))
        if starts:
            meta.start_ns = min(starts)
        return result

    def _decode_channel(
        self,
        ch: _Channel,
        schema: Any,
        stores: Mapping[bool, tuple[Any, dict[str, str]]],
        bad: list[int],
    ) -> tuple[MutableMapping[str, np.ndarray], dict[str, object]]:
        enc = ch.encoding
        if enc == "json":
            return _decode_json(_payload_list(ch.blocks), bad)
        if schema is None:
            raise _Undecodable("channel has no schema")
        ros1 = enc == "ros1"
        if enc not in ("cdr", "ros1"):
            raise _Undecodable(f"message encoding {enc!r} is not supported")
        if ros1 not in stores:
            raise _Undecodable(f"schema encoding {schema.encoding!r} does not match {enc}")
        store, failed = stores[ros1]
        msgtype = normalise_msgtype(schema.name)
        if schema.name in failed or msgtype not in store.fielddefs:
            raise _Undecodable(failed.get(schema.name, "schema not understood"))
        payloads: Sequence[bytes] | np.ndarray
        widths = {b.fixed.shape[1] if b.fixed is not None else -1 for b in ch.blocks}
        if len(widths) == 1 and -1 not in widths:
            fixed = [b.fixed for b in ch.blocks if b.fixed is not None]
            payloads = fixed[0] if len(fixed) == 1 else np.concatenate(fixed)
        else:
            payloads = _payload_list(ch.blocks)
        try:
            cols, static, _bulk = cdr.decode_auto(store, msgtype, payloads, ros1=ros1, bad=bad)
        except ValueError as exc:
            raise _Undecodable(str(exc)) from None
        return cols, static


class _Undecodable(Exception):
    """A channel whose messages cannot be decoded."""


def _payload_list(blocks: Sequence[_Block]) -> list[bytes]:
    out: list[bytes] = []
    for b in blocks:
        if b.payloads is not None:
            out.extend(b.payloads)
        elif b.fixed is not None:
            raw = b.fixed.tobytes()
            w = b.fixed.shape[1]
            out.extend(raw[i : i + w] for i in range(0, len(raw), w))
    return out


class _State:
    """What the reader has collected so far."""

    def __init__(self, want: set[str] | None) -> None:
        self.want = want
        self.schemas: dict[int, Any] = {}
        self.channels: dict[int, _Channel] = {}
        self.first_seen: dict[int, int] = {}
        self.skipped: dict[str, tuple[str, int]] = {}
        self.summary_error = ""

    def add_channel(self, ch: Any) -> None:
        if ch.id not in self.channels:
            self.channels[ch.id] = _Channel(ch.id, ch.topic, ch.message_encoding, ch.schema_id)

    def add_records(self, records: Sequence[Any]) -> None:
        from mcap.records import Schema

        for r in records:
            if isinstance(r, Schema):
                self.schemas.setdefault(r.id, r)
            else:
                self.add_channel(r)

    def wanted_id(self, cid: int) -> bool:
        ch = self.channels.get(cid)
        return ch is None or self.want is None or ch.topic in self.want

    def count_only(self, cid: int, n: int) -> None:
        ch = self.channels.get(cid)
        if ch is not None:
            self.first_seen.setdefault(cid, len(self.first_seen))
            ch.count += n

    def counts(self) -> dict[int, int]:
        return {cid: ch.count for cid, ch in self.channels.items()}

    def add_blocks(self, blocks: Mapping[int, _Block]) -> None:
        for cid in sorted(blocks, key=lambda c: blocks[c].first):
            block = blocks[cid]
            ch = self.channels.get(cid)
            if ch is None:
                continue
            self.first_seen.setdefault(cid, len(self.first_seen))
            ch.count += len(block.log_time)
            if self.want is not None and ch.topic not in self.want:
                continue
            rows = block.fixed
            if rows is not None and ch.expected:
                # Copy same-size messages straight into one array per channel, so that a
                # topic is never held twice (per-chunk blocks and their concatenation).
                if ch.buf is None and not ch.blocks:
                    ch.buf = np.empty((ch.expected, rows.shape[1]), dtype=np.uint8)
                if (
                    ch.buf is not None
                    and rows.shape[1] == ch.buf.shape[1]
                    and ch.filled + len(rows) <= len(ch.buf)
                ):
                    ch.buf[ch.filled : ch.filled + len(rows)] = rows
                    ch.filled += len(rows)
                    ch.buf_times.append(block.log_time)
                    continue
            ch.flush()
            ch.blocks.append(block)

    def ordered_channels(self) -> list[_Channel]:
        seen = sorted(self.first_seen, key=lambda c: self.first_seen[c])
        rest = [c for c in self.channels if c not in self.first_seen]
        out: list[_Channel] = []
        for cid in seen + rest:
            ch = self.channels[cid]
            if self.want is not None and ch.topic not in self.want:
                schema = self.schemas.get(ch.schema_id)
                self.skipped[ch.topic] = (schema.name if schema else "", ch.count)
                continue
            out.append(ch)
        return out

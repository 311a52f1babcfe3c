"""MCAP writer: topics in the cubelog schema to a standard indexed MCAP (ros2 profile, CDR).

:func:`write` builds the chunk, message index and summary records directly (numpy for the
message records, the ``mcap`` library's record classes for the rest), because the library's
per-message ``Writer.add_message`` is too slow for a million messages. The result is a standard
indexed MCAP (chunk and message indexes, statistics, metadata index, summary offsets, CRCs):
``mcap.reader.make_reader`` seeks in it and ``mcap_ros2.decoder.DecoderFactory`` decodes it.
Each chunk's message records are laid out by one compiled pass per channel (header fields and
the CDR bytes from :func:`cubelog.parsers.cdr.encode_bulk`). Chunks of :data:`PAIR_CHUNK` bytes
and more are compressed in two worker threads while the next ones are laid out; the file is the
same byte for byte as when written in one thread.
"""

from __future__ import annotations

import struct
import threading
import zlib
from collections import deque
from collections.abc import Callable, Sequence
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from cubelog.jit import njit
from cubelog.parsers import cdr
from cubelog.parsers.base import LogMeta
from cubelog.parsers.mcap_container import (
    MAGIC,
    OP_CHUNK,
    OP_MESSAGE,
    OP_MESSAGE_INDEX,
    crc32,
)
from cubelog.table import Topic
from cubelog.version import __version__

__all__ = ["CHUNK_SIZE", "LIBRARY", "OFFERED_QOS", "PAIR_CHUNK", "write"]

LIBRARY = f"cubelog {__version__}"
CHUNK_SIZE = 4 * 1024 * 1024
PAIR_CHUNK = 512 * 1024
"""Chunks of at least this target size are compressed in worker threads (see :func:`write`)."""


@lru_cache(maxsize=2)
def _base_store(ros1: bool = False) -> Any:
    from rosbags.typesys import Stores, get_typestore

    return get_typestore(Stores.ROS1_NOETIC if ros1 else Stores.ROS2_HUMBLE)


@njit(cache=True, nogil=True)
def _lay_out(
    out: npt.NDArray[np.uint8],
    pos: npt.NDArray[np.int64],
    cid: int,
    row: npt.NDArray[np.int64],
    time: npt.NDArray[np.int64],
    payload: npt.NDArray[np.uint8],
) -> None:
    """Message ``k`` of channel ``cid`` as a Message record at ``out[pos[k]:]``: opcode,
    record length, channel id, sequence ``row[k]`` (its low 32 bits), log and publish time
    ``time[k]``, all little-endian, then its CDR message, row ``row[k]`` of ``payload``."""
    n = payload.shape[1]
    length = 22 + n
    for k in range(pos.shape[0]):
        p = pos[k]
        r = row[k]
        t = time[k]
        out[p] = OP_MESSAGE
        for b in range(8):
            out[p + 1 + b] = (length >> (8 * b)) & 0xFF
        out[p + 9] = cid & 0xFF
        out[p + 10] = (cid >> 8) & 0xFF
        for b in range(4):
            out[p + 11 + b] = (r >> (8 * b)) & 0xFF
        for b in range(8):
            v = (t >> (8 * b)) & 0xFF
            out[p + 15 + b] = v
            out[p + 23 + b] = v
        out[p + 31 : p + 31 + n] = payload[r]  # a slice copies in wide words, a byte loop not


@dataclass(frozen=True)
class _ChunkBody:
    """One chunk before compression: its records' bytes (a view of the laid-out messages), their
    offsets in it and log times, its channels and, per channel, the positions of that channel's
    messages in it."""

    data: memoryview
    offs: npt.NDArray[np.int64]
    times: npt.NDArray[np.int64]
    cids: list[int]
    sels: list[npt.NDArray[np.intp]]


def _pack(compress: Callable[[memoryview], bytes], data: memoryview) -> tuple[bytes, int]:
    """A chunk's compressed bytes and the CRC-32 of its uncompressed ones (in the worker)."""
    return compress(data), crc32(data)


def _compressor(compression: str) -> tuple[str, Callable[[memoryview], bytes]]:
    if compression == "zstd":
        import zstandard

        local = threading.local()  # a compressor is not thread-safe: one per thread

        def compress(data: memoryview) -> bytes:
            ctx = getattr(local, "ctx", None)
            if ctx is None:
                ctx = local.ctx = zstandard.ZstdCompressor(level=1)
            return ctx.compress(data)  # type: ignore[no-any-return]

        return "zstd", compress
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
    payloads: list[npt.NDArray[np.uint8]] = []  # per channel: (n, size) CDR messages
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
        payloads.append(cdr.encode_bulk(layout, topic))
        sizes.append(31 + layout.size)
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
    # per channel, its messages' places in file order (``by_chan[first[c - 1]:first[c]]``)
    by_chan = np.argsort(c_ord, kind="stable")
    first = np.concatenate(([0], np.cumsum(counts)))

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

        def build(a: int, b: int) -> _ChunkBody:
            """Chunk ``a .. b`` (message rows in file order) laid out uncompressed, one compiled
            pass per channel."""
            offs = start_off[a:b] - start_off[a]
            buf = np.empty(int(end_off[b - 1] - start_off[a]), dtype=np.uint8)
            cids: list[int] = []
            sels: list[npt.NDArray[np.intp]] = []
            for c in range(1, len(topics) + 1):
                mine = by_chan[first[c - 1] : first[c]]
                sel = mine[np.searchsorted(mine, a) : np.searchsorted(mine, b)] - a
                if len(sel):
                    sel_abs = sel + a
                    _lay_out(buf, offs[sel], c, row_ord[sel_abs], t_ord[sel_abs], payloads[c - 1])
                    cids.append(c)
                    sels.append(sel)
            return _ChunkBody(buf.data, offs, t_ord[a:b], cids, sels)

        def put(body: _ChunkBody, compressed: bytes, data_crc: int) -> None:
            """Write a chunk (compressed, with the CRC of its uncompressed bytes) and its
            message indexes."""
            t0, t1 = int(body.times.min()), int(body.times.max())
            comp_b = comp_name.encode()
            head = struct.pack(
                "<BQQQQI",
                OP_CHUNK,
                8 + 8 + 8 + 4 + 4 + len(comp_b) + 8 + len(compressed),
                t0,
                t1,
                len(body.data),
                data_crc,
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
            for cid, sel in zip(body.cids, body.sels, strict=True):
                entries = np.empty((len(sel), 2), dtype="<u8")
                entries[:, 0] = body.times[sel]
                entries[:, 1] = body.offs[sel]
                blob_body = entries.tobytes()
                blob = (
                    struct.pack(
                        "<BQHI", OP_MESSAGE_INDEX, 2 + 4 + len(blob_body), cid, len(blob_body)
                    )
                    + blob_body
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
                    uncompressed_size=len(body.data),
                )
            )

        # Two workers compress (and CRC) chunks while this thread lays out the next ones (all
        # three release the GIL); chunks are written in order, at most three in flight. Small or
        # uncompressed chunks are packed here: handing them over would cost more than it saves.
        threaded = bool(comp_name) and chunk_size >= PAIR_CHUNK
        with ThreadPoolExecutor(max_workers=2, thread_name_prefix="cubelog-mcap") as pool:
            pending: deque[tuple[_ChunkBody, Future[tuple[bytes, int]]]] = deque()
            a = 0
            while a < n_total:
                b = int(np.searchsorted(end_off, start_off[a] + chunk_size, side="right"))
                b = max(b, a + 1)
                body = build(a, b)
                a = b
                if not threaded:
                    put(body, *_pack(compress, body.data))
                    continue
                pending.append((body, pool.submit(_pack, compress, body.data)))
                if len(pending) > 2:
                    done, packed = pending.popleft()
                    put(done, *packed.result())
            while pending:
                done, packed = pending.popleft()
                put(done, *packed.result())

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

"""MCAP writer: topics in the cubelog schema to a standard indexed MCAP (ros2 profile, CDR).

:func:`write` builds the chunk, message index and summary records directly (numpy for the
message records, the ``mcap`` library's record classes for the rest), because the library's
per-message ``Writer.add_message`` is too slow for a million messages. The result is a standard
indexed MCAP (chunk and message indexes, statistics, metadata index, summary offsets, CRCs):
``mcap.reader.make_reader`` seeks in it and ``mcap_ros2.decoder.DecoderFactory`` decodes it.
Chunks of :data:`PAIR_CHUNK` bytes and more are compressed in a worker thread while the next
one is laid out; the file is the same byte for byte as when written in one thread.
"""

from __future__ import annotations

import struct
import zlib
from collections.abc import Callable, Sequence
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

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
"""Chunks of at least this target size are compressed in a worker thread (see :func:`write`)."""


@lru_cache(maxsize=2)
def _base_store(ros1: bool = False) -> Any:
    from rosbags.typesys import Stores, get_typestore

    return get_typestore(Stores.ROS1_NOETIC if ros1 else Stores.ROS2_HUMBLE)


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


@dataclass(frozen=True)
class _ChunkBody:
    """One chunk before compression: its records' bytes, their offsets in it and log times,
    its channels and, per channel, the positions of that channel's messages in it."""

    data: bytes
    offs: npt.NDArray[np.int64]
    times: npt.NDArray[np.int64]
    cids: list[int]
    sels: list[npt.NDArray[np.intp]]


def _pack(compress: Callable[[bytes], bytes], data: bytes) -> tuple[bytes, int]:
    """A chunk's compressed bytes and the CRC-32 of its uncompressed ones (in the worker)."""
    return compress(data), crc32(data)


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
        recs["op"] = OP_MESSAGE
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

        def build(a: int, b: int) -> _ChunkBody:
            """Chunk ``a .. b`` (message rows in file order) laid out uncompressed."""
            offs = start_off[a:b] - start_off[a]
            cc = c_ord[a:b]
            buf = np.empty(int(end_off[b - 1] - start_off[a]), dtype=np.uint8)
            rows = row_ord[a:b]
            cids = np.unique(cc).tolist()
            sels = [np.flatnonzero(cc == cid) for cid in cids]
            for cid, sel in zip(cids, sels, strict=True):
                rec = records[cid - 1]
                win = np.lib.stride_tricks.sliding_window_view(buf, rec.shape[1], writeable=True)
                win[offs[sel]] = rec[rows[sel]]
            return _ChunkBody(buf.tobytes(), offs, t_ord[a:b], cids, sels)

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

        # One worker compresses (and CRCs) each chunk while this thread lays out the next one
        # (both release the GIL); chunks are written in order, at most two in flight. Small or
        # uncompressed chunks are packed here: handing them over would cost more than it saves.
        threaded = bool(comp_name) and chunk_size >= PAIR_CHUNK
        with ThreadPoolExecutor(max_workers=1, thread_name_prefix="cubelog-mcap") as pool:
            pending: tuple[_ChunkBody, Future[tuple[bytes, int]]] | None = None
            a = 0
            while a < n_total:
                b = int(np.searchsorted(end_off, start_off[a] + chunk_size, side="right"))
                b = max(b, a + 1)
                body = build(a, b)
                a = b
                if not threaded:
                    put(body, *_pack(compress, body.data))
                    continue
                packed = pool.submit(_pack, compress, body.data)
                if pending is not None:
                    put(pending[0], *pending[1].result())
                pending = (body, packed)
            if pending is not None:
                put(pending[0], *pending[1].result())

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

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
  A channel whose messages all have the fixed layout of its first one (and whose count the
  statistics give) is decoded in one compiled pass per chunk straight into its preallocated
  columns (:mod:`cubelog.parsers.cdr_columns`), so its raw messages are never held whole; a
  channel that changes shape later in the file is read again and decoded the general way.
  When the statistics count more messages than the indexes list, the chunks are walked.
- Both cores work: two threads read, decompress and CRC-check the next chunks (the zstd, read
  and CRC calls release the GIL) while the chunk in hand is decoded; a chunk of at least
  :data:`~cubelog.parsers.mcap_container.PAIR_MIN` sink messages is decoded in two halves at
  once (each channel's first half here, its second half in a second thread, into disjoint
  rows: :func:`~cubelog.parsers.mcap_container.sink_many`), and the sink channels' times are
  built in two threads from :data:`~cubelog.parsers.mcap_decode.PAIR_ROWS` rows. Smaller
  chunks and logs are decoded in one pass. The columns are the same either way.
- Without a readable summary (no summary section, or a truncated / damaged end) the file is
  read front to back with the library's ``StreamReader`` (the machinery of
  ``NonSeekingReader``), which keeps every record before the damage; Message Index records
  are read past unparsed, and each chunk's records are found by one compiled pass
  (:func:`~cubelog.parsers.mcap_container.split_walk`). A file that ends inside a record sets
  ``damage.truncated`` with a warning naming the record and the bytes lost; the complete
  messages of a cut chunk are recovered too (a compressed one's start decompressed).
- A damaged chunk (bad length, compression or CRC) is skipped with a warning and counted in
  ``damage.bad_frames``; messages that rosbags cannot deserialise are dropped the same way.
- Each channel is decoded in bulk (:func:`cubelog.parsers.cdr.decode_auto`: one structured
  dtype per message shape, rosbags per message only for odd shapes). Types come from the
  file's schemas (``ros2msg``, ``ros2idl``, ``ros1msg``): alone when they define every type
  they use, else on top of the stock ROS 2 Humble / ROS 1 Noetic types
  (:mod:`cubelog.parsers.rostypes`). JSON channels are decoded with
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

The work is split by seam: :mod:`~cubelog.parsers.mcap_container` (record and chunk framing,
decompression, message indexes), :mod:`~cubelog.parsers.mcap_decode` (per-channel collection
and bulk decoding to topics), :mod:`~cubelog.parsers.mcap_recover` (reading without a trusted
summary, damage recovery) and :mod:`~cubelog.parsers.mcap_write` (the writer). This module holds
the reader that ties them together and keeps the public names (``write`` included).
"""

from __future__ import annotations

import io
import os
import struct
from collections.abc import Collection
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any

import numpy as np

from cubelog.errors import LogFormatError
from cubelog.parsers.base import Damage, LogMeta, ParsedLog, Progress, ReaderBase
from cubelog.parsers.magic import detect_mcap as detect
from cubelog.parsers.mcap_container import (
    MAGIC,
    OP_CHUNK,
    BoundedFile,
    BufferPool,
    Damaged,
    parse_chunk_into,
    parse_message_indexes,
    split_indexed,
    split_walk,
)
from cubelog.parsers.mcap_decode import FORMAT, Channel, State, finish
from cubelog.parsers.mcap_recover import Recovery
from cubelog.parsers.mcap_write import CHUNK_SIZE as CHUNK_SIZE
from cubelog.parsers.mcap_write import LIBRARY as LIBRARY
from cubelog.parsers.mcap_write import OFFERED_QOS as OFFERED_QOS
from cubelog.parsers.mcap_write import write
from cubelog.parsers.pagealloc import without_hugepage_advice

__all__ = ["FORMAT", "MAGIC", "Reader", "detect", "write"]


class Reader(Recovery, ReaderBase):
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

    @without_hugepage_advice  # the columns' pages found without compaction stalls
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

    def _read(self, topics: Collection[str] | None, progress: Progress | None) -> ParsedLog:
        from mcap.reader import SeekingReader

        assert self._f is not None
        damage = Damage()
        meta = LogMeta()
        want = set(topics) if topics is not None else None
        st = State(want)
        summary = None
        crc_note = self._summary_crc_problem()
        if crc_note:
            damage.warn(f"{crc_note}; the summary is not trusted, read the file linearly")
            self._read_linear(st, meta, damage, progress)
            return finish(self.path, st, meta, damage)
        try:
            self._f.seek(0)
            bounded: Any = BoundedFile(self._f, self._size)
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
                    st = State(want)
                    meta = LogMeta()
                    self._read_indexed(summary, st, meta, damage, progress, use_index=False)
            except Exception as exc:
                damage.warn(f"the MCAP index is damaged ({exc}); read the file linearly instead")
                st = State(want)
                meta = LogMeta()
                self._read_linear(st, meta, damage, progress)
        else:
            self._read_linear(st, meta, damage, progress)
        return finish(self.path, st, meta, damage)

    def _read_indexed(
        self,
        summary: Any,
        st: State,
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
                    raise Damaged("not a metadata record")
                md = Metadata.read(ReadDataStream(io.BytesIO(blob[9:])))
                meta.metadata[md.name] = dict(md.metadata)
            except Exception as exc:
                damage.bad_frames += 1
                damage.warn(f"metadata record at byte {mi.offset} is damaged ({exc}); skipped")
        stats = summary.statistics
        if not summary.metadata_indexes and (stats is None or stats.metadata_count):
            self._skim_metadata(meta, damage)
        chunks = sorted(summary.chunk_indexes, key=lambda c: c.chunk_start_offset)
        st.enable_sinks()
        self._read_chunks(chunks, st, damage, progress, use_index)
        redo = [cid for cid, ch in st.channels.items() if ch.redo]
        if redo:
            # channels whose messages change shape in the file: read again, collecting blocks
            again = State({st.channels[cid].topic for cid in redo})
            again.schemas = st.schemas
            for cid, ch in st.channels.items():
                again.channels[cid] = Channel(ch.id, ch.topic, ch.encoding, ch.schema_id)
                again.channels[cid].expected = ch.expected
            self._read_chunks(chunks, again, Damage(), None, use_index)
            for cid in redo:
                st.channels[cid] = again.channels[cid]

    def _read_chunks(
        self,
        chunks: list[Any],
        st: State,
        damage: Damage,
        progress: Progress | None,
        use_index: bool,
    ) -> None:
        """Read, decompress and cut out the chunks, in file order."""
        done = 0
        # Reading, decompressing and CRC-checking chunks release the GIL: two threads do that
        # ahead (a bounded window), while this thread cuts the messages out in file order.
        # Chunks are decompressed into reusable buffers (one per chunk in flight).
        window = 2
        buffers = BufferPool(window + 1)  # futures i .. i + window hold one each at most
        with ThreadPoolExecutor(max_workers=2) as pool:
            futures = [
                pool.submit(self._prepare_chunk, ci, st, use_index, buffers)
                for ci in chunks[:window]
            ]
            for i, ci in enumerate(chunks):
                if i + window < len(chunks):
                    futures.append(
                        pool.submit(
                            self._prepare_chunk, chunks[i + window], st, use_index, buffers
                        )
                    )
                try:
                    index, data, buf = futures[i].result()
                    try:
                        self._add_chunk((index, data), st, use_index)
                    finally:
                        buffers.give(buf)
                except (Damaged, struct.error, IndexError, ValueError) as exc:
                    damage.bad_frames += 1
                    damage.warn(
                        f"chunk at byte {ci.chunk_start_offset} ({ci.chunk_length} bytes) is "
                        f"damaged ({exc}); its messages are lost"
                    )
                futures[i] = None  # type: ignore[call-overload]
                done += ci.chunk_length
                if progress is not None:
                    progress(min(done, self._size), self._size)

    def _pread(self, offset: int, length: int) -> bytes:
        """Thread-safe :meth:`_read_at` (positional read)."""
        assert self._f is not None
        if offset < 0 or length < 0 or offset + length > self._size:
            raise Damaged(f"record at {offset} (+{length}) is outside the file")
        data = os.pread(self._f.fileno(), length, offset)
        if len(data) != length:
            raise Damaged("short read")
        return data

    def _prepare_chunk(
        self, ci: Any, st: State, use_index: bool, buffers: BufferPool
    ) -> tuple[Any, Any, Any]:
        """Read, check and decompress one chunk (runs in a worker thread).

        Returns:
            (index, data, buffer): data is None when no wanted channel is in the chunk; the
            buffer of ``buffers`` it is in (None: not from the pool) goes back when done.
        """
        rec = self._pread(ci.chunk_start_offset, ci.chunk_length)
        if rec[0] != OP_CHUNK:
            raise Damaged("chunk index does not point at a chunk")
        (rlen,) = struct.unpack_from("<Q", rec, 1)
        if 9 + rlen != len(rec):
            raise Damaged("chunk length disagrees with its index")
        index = None
        if ci.message_index_offsets and ci.message_index_length:
            try:
                idx_blob = self._pread(
                    ci.chunk_start_offset + ci.chunk_length, ci.message_index_length
                )
                index = parse_message_indexes(idx_blob)
            except Damaged:
                index = None
            if index is not None and (
                set(index) != set(ci.message_index_offsets)
                or any(c not in st.channels for c in index)
            ):
                index = None
        if index is not None and not any(st.wanted_id(c) for c in index):
            return index, None, None
        # no copy of the compressed bytes; decompressed into a buffer of the pool
        data, buf = parse_chunk_into(memoryview(rec)[9:], buffers)
        return index, data, buf

    def _add_chunk(self, prepared: tuple[Any, Any], st: State, use_index: bool) -> None:
        """Cut a prepared chunk's messages out by its message indexes when they fit, else walk
        it record by record."""
        index, data = prepared
        if data is None:
            for cid, offs in index.items():  # nothing wanted here: only count
                st.count_only(cid, len(offs))
            return
        done: list[tuple[int, int, int]] = []
        skipped: set[int] = set()
        if index is not None and use_index and st.want is not None:
            # channels not wanted are only counted, their messages are not cut out
            skipped = {cid for cid in index if not st.wanted_id(cid)}
            for cid in skipped:
                st.count_only(cid, len(index[cid]))
            index = {cid: offs for cid, offs in index.items() if cid not in skipped}
        if index is not None and use_index:
            # channels with a column sink are decoded straight from the chunk
            done, index = st.sink_chunk(data, index)
        if isinstance(data, np.ndarray) and (index is None or not use_index or index):
            data = data.tobytes()  # messages cut out below outlive the reusable buffer
        blocks = split_indexed(data, index) if index is not None and use_index else None
        if blocks is None:
            blocks, others = split_walk(data)
            st.add_records(others)
            taken = {cid for _f, cid, _n in done} | skipped
            blocks = {cid: b for cid, b in blocks.items() if cid not in taken}
        st.add_parts(done, blocks)


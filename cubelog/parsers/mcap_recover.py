"""MCAP damage recovery: reading a file whose summary or index cannot be trusted.

:class:`Recovery` is the part of :class:`cubelog.parsers.mcap.Reader` that reads without the
summary: the summary CRC check that decides it, the front-to-back read with the library's
``StreamReader`` (which keeps every record before the damage), the salvage of the complete
messages of a cut chunk (the start of a compressed one decompressed), and the metadata records
of a file without a metadata index. Each loss is reported in
:class:`~cubelog.parsers.base.Damage` with a warning.
"""

from __future__ import annotations

import io
import struct
import zlib
from pathlib import Path
from typing import Any

import numpy as np

from cubelog.errors import LogFormatError
from cubelog.parsers.base import Damage, LogMeta, Progress
from cubelog.parsers.mcap_container import (
    FOOTER_LEN,
    MAGIC,
    OP_CHUNK,
    OP_MESSAGE_INDEX,
    PARTS,
    Block,
    BoundedFile,
    Damaged,
    decompress,
    decompress_prefix,
    split_walk,
)
from cubelog.parsers.mcap_decode import State


class _Skipped:
    """A record read past, not parsed."""


SKIPPED = _Skipped()


def _without_message_indexes(stream_reader: Any) -> Any:
    """The mcap library's ``StreamReader`` that reads past Message Index records without
    parsing them: a front-to-back read takes the messages from the chunks, and the library
    parses an index entry at a time (1.46 M calls for a 150 s log cut short, most of its
    read). The stock class where its record loop is not the expected one: ``records`` calling
    ``self._read_record(opcode, length)`` and reading through ``self._stream``
    (``tests/test_mcap.py`` compares the two on a real file)."""
    import inspect

    dispatch = getattr(stream_reader, "_read_record", None)
    records = getattr(getattr(stream_reader, "records", None), "fget", None) or getattr(
        stream_reader, "records", None
    )
    names = getattr(getattr(records, "__code__", None), "co_names", ())
    try:
        params = list(inspect.signature(dispatch).parameters) if callable(dispatch) else []
    except (TypeError, ValueError):
        params = []
    if params != ["self", "opcode", "length"] or not {"_read_record", "_stream"} <= set(names):
        return stream_reader

    class Skipping(stream_reader):  # type: ignore[misc, valid-type]
        def _read_record(self, opcode: int, length: int) -> Any:
            if opcode == OP_MESSAGE_INDEX:
                self._stream.read(length)
                return SKIPPED  # yielded (not None), so the reader's place moves past it
            return super()._read_record(opcode, length)

    return Skipping


class Recovery:
    """Reading an MCAP file front to back, and what is left of a damaged one (a mixin of the
    reader: it needs the open file ``_f``, its ``_size`` and ``path``)."""

    path: Path
    _f: io.BufferedReader | None
    _size: int

    def _read_at(self, offset: int, length: int) -> bytes:
        assert self._f is not None
        if offset < 0 or length < 0 or offset + length > self._size:
            raise Damaged(f"record at {offset} (+{length}) is outside the file")
        self._f.seek(offset)
        data = self._f.read(length)
        if len(data) != length:
            raise Damaged("short read")
        return data

    def _summary_crc_problem(self) -> str:
        """Why the summary section fails its CRC (empty when it passes or has none).

        The footer's ``summary_crc`` covers the bytes from ``summary_start`` through the footer's
        ``summary_offset_start`` field; 0 means not computed.
        """
        assert self._f is not None
        tail = FOOTER_LEN + len(MAGIC)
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
        got = zlib.crc32(foot[: FOOTER_LEN - 4], zlib.crc32(body))
        if got != crc:
            return f"the summary section (bytes {start}-{footer_at}) fails its CRC"
        return ""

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

    def _read_linear(
        self, st: State, meta: LogMeta, damage: Damage, progress: Progress | None
    ) -> None:
        from mcap.records import Channel, Chunk, Footer, Message, Metadata, Schema
        from mcap.stream_reader import StreamReader

        assert self._f is not None
        self._f.seek(0)
        bounded: Any = BoundedFile(self._f, self._size)
        reader = _without_message_indexes(StreamReader)(
            bounded, emit_chunks=True, record_size_limit=self._size
        )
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
                        data = decompress(record.compression, record.data, usize)
                        if record.uncompressed_crc and zlib.crc32(data) != record.uncompressed_crc:
                            raise Damaged("chunk CRC mismatch")
                        blocks, others = split_walk(data)
                        st.add_records(others)
                        st.add_blocks(blocks)
                    except (Damaged, struct.error, ValueError, UnicodeDecodeError) as exc:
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
                part = PARTS.get(self._opcode_at(good_end), "record")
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
                {cid: Block(np.array(times, dtype=np.uint64).astype(np.int64), payloads=pays)}
            )

    def _opcode_at(self, offset: int) -> int:
        try:
            return self._read_at(offset, 1)[0]
        except Damaged:
            return -1

    def _salvage(self, start: int, st: State) -> tuple[bool, int]:
        """After a failed record at ``start``: does the file end inside it, and the number of
        messages recovered from it (complete messages of a cut uncompressed chunk)."""
        avail = self._size - start
        if avail < 9:
            return True, 0
        op, length = struct.unpack_from("<BQ", self._read_at(start, 9))
        if start + 9 + length <= self._size:
            return False, 0
        if op != OP_CHUNK or avail < 9 + 40:
            return True, 0
        body = self._read_at(start + 9, avail - 9)
        usize, _crc, clen = struct.unpack_from("<QII", body, 16)
        try:
            compression = body[32 : 32 + clen].decode()
            head = 32 + clen + 8  # the compression name, then the records' length
            if len(body) <= head:
                return True, 0
            # a cut chunk: the messages that its bytes left (decompressed, when compressed) hold
            data = decompress_prefix(compression, memoryview(body)[head:], usize)
            blocks, others = split_walk(data, partial=True)
        except (Damaged, struct.error, ValueError, UnicodeDecodeError):
            return True, 0
        st.add_records(others)
        st.add_blocks(blocks)
        return True, sum(len(b.log_time) for b in blocks.values())

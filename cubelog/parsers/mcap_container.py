"""MCAP container framing: record and chunk layout, decompression, message indexes.

What the reader needs to cut messages out of an MCAP file without per-message Python: the
opcodes, the bounded file the ``mcap`` library reads through, chunk decompression and CRC
checks, and the two ways of splitting a chunk into per-channel blocks (by its message indexes,
as one 2-D array per channel, or record by record). See :mod:`cubelog.parsers.mcap`.
"""

from __future__ import annotations

import io
import queue
import struct
import zlib
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import numpy.typing as npt

from cubelog.jit import njit
from cubelog.parsers import magic
from cubelog.parsers._bytes import load_u64, readonly
from cubelog.parsers.parallel import pair

MAGIC = magic.MCAP

OP_MESSAGE = 0x05
OP_CHUNK = 0x06
OP_MESSAGE_INDEX = 0x07

MAX_CHUNK = 4 * 2**30


def _crc_function() -> Callable[[Any], int]:
    """The CRC-32 (zlib's polynomial) of a bytes-like object: ``fastcrc`` where installed
    (pymavlink depends on it; some 7x faster than zlib on a 4 MB chunk), else ``zlib``."""
    try:
        from fastcrc import crc32 as fast
    except ImportError:
        return zlib.crc32
    if fast.iso_hdlc(b"123456789") != zlib.crc32(b"123456789"):
        return zlib.crc32  # pragma: no cover - another polynomial: never trust it
    return fast.iso_hdlc  # type: ignore[no-any-return]


crc32: Callable[[Any], int] = _crc_function()
"""CRC-32 of a whole record (as ``zlib.crc32(data)``), the fastest implementation installed."""
FOOTER_LEN = 1 + 8 + 20  # opcode, record length, summary_start, summary_offset_start, crc
PARTS: dict[int, str] = {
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


class BoundedFile:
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


class Damaged(Exception):
    """A record that cannot be decoded (bad length, compression, CRC)."""


@dataclass
class Block:
    """Messages of one channel from one chunk (or from top-level message records)."""

    log_time: npt.NDArray[np.int64]
    fixed: npt.NDArray[np.uint8] | None = None  # (n, size) when all payloads have one size
    payloads: list[bytes] | None = None
    first: int = 0  # offset of the first message in its chunk (for the order of topics)


def decompress_prefix(compression: str, data: bytes | memoryview, size: int) -> bytes:
    """The bytes that the start of a cut compressed chunk decompresses to (at most ``size``).

    The compressed bytes were cut, not changed, so what they decompress to is the chunk's own
    start. zstd frames decode block by block; input is fed 1 KiB at a time, so that a damaged
    frame cannot expand far past ``size``. lz4 frames decode to their last whole sequence
    (:func:`cubelog.parsers.lz4_prefix.lz4_frame_prefix`), at most ``size`` bytes.

    Raises:
        Damaged: For an unknown compression, a size over :data:`MAX_CHUNK`, or bytes that are
            not the start of a frame of that compression.
    """
    if size > MAX_CHUNK:
        raise Damaged(f"chunk claims {size} uncompressed bytes")
    if compression == "":
        return bytes(data[:size])
    if compression == "lz4":  # to the last whole sequence, not only the last whole block
        from cubelog.parsers.lz4_prefix import lz4_frame_prefix  # damaged files only

        try:
            return lz4_frame_prefix(data, size)
        except ValueError as exc:
            raise Damaged(f"lz4: {exc}") from None
    if compression != "zstd":
        raise Damaged(f"unsupported chunk compression {compression!r}")
    import zstandard

    piece = 1024  # a zstd RLE block of 4 bytes can stand for 128 KiB: at most ~32 MiB a piece
    parts: list[bytes] = []
    got = 0
    dec = zstandard.ZstdDecompressor().decompressobj()
    try:
        for a in range(0, len(data), piece):
            out = dec.decompress(data[a : a + piece])
            parts.append(out)
            got += len(out)
            if got >= size:
                break
    except Exception as exc:  # ZstdError for a bad frame; never a traceback on a damaged file
        if not parts:
            raise Damaged(f"zstd: {exc}") from None
    return b"".join(parts)[:size]


def decompress(compression: str, data: bytes | memoryview, size: int) -> bytes:
    if size > MAX_CHUNK:
        raise Damaged(f"chunk claims {size} uncompressed bytes")
    if compression == "":
        out = bytes(data)
    elif compression == "zstd":
        import zstandard

        try:
            out = zstandard.ZstdDecompressor().decompress(data, max_output_size=size)
        except zstandard.ZstdError as exc:
            raise Damaged(f"zstd: {exc}") from None
    elif compression == "lz4":
        import lz4.frame

        try:
            out = lz4.frame.decompress(data)
        except RuntimeError as exc:
            raise Damaged(f"lz4: {exc}") from None
    else:
        raise Damaged(f"unsupported chunk compression {compression!r}")
    if len(out) != size:
        raise Damaged(f"chunk decompresses to {len(out)} bytes, header says {size}")
    return out


class BufferPool:
    """Reusable uint8 buffers for decompressed chunks, so that each chunk is decompressed into
    memory already held instead of a fresh bytes object (a fresh multi-megabyte object per
    chunk per thread leaves the allocator's arenas holding several chunks' worth).

    Args:
        n: Buffers in the pool (at least the chunks in flight at once).
    """

    def __init__(self, n: int) -> None:
        self._free: queue.SimpleQueue[npt.NDArray[np.uint8]] = queue.SimpleQueue()
        for _ in range(n):
            self._free.put(np.empty(0, dtype=np.uint8))

    def take(self, size: int) -> npt.NDArray[np.uint8]:
        """A buffer of at least ``size`` bytes (waits for one to be given back)."""
        buf = self._free.get()
        if len(buf) < size:
            buf = np.empty(size, dtype=np.uint8)
        return buf

    def give(self, buf: npt.NDArray[np.uint8] | None) -> None:
        """Hand a buffer back (None: nothing was taken)."""
        if buf is not None:
            self._free.put(buf)


def decompress_into(
    compression: str, data: bytes | memoryview, size: int, pool: BufferPool
) -> tuple[npt.NDArray[np.uint8], npt.NDArray[np.uint8] | None]:
    """:func:`decompress` into a buffer of ``pool`` (zstd and uncompressed chunks; others
    into a fresh array).

    Returns:
        (the ``size`` uncompressed bytes, the pool buffer they are in, to give back when done;
        None when not from the pool).

    Raises:
        Damaged: As :func:`decompress`.
    """
    if size > MAX_CHUNK:
        raise Damaged(f"chunk claims {size} uncompressed bytes")
    if compression not in ("", "zstd"):
        return np.frombuffer(decompress(compression, data, size), dtype=np.uint8), None
    buf = pool.take(size)
    try:
        out = buf[:size]
        if compression == "":
            if len(data) != size:
                raise Damaged(f"chunk decompresses to {len(data)} bytes, header says {size}")
            out[:] = np.frombuffer(data, dtype=np.uint8)
            return out, buf
        import zstandard

        view = out.data
        got = 0
        try:
            with zstandard.ZstdDecompressor().stream_reader(data) as r:
                while got < size:
                    n = r.readinto(view[got:])
                    if not n:
                        break
                    got += n
                extra = len(r.read(1)) if got == size else 0
        except zstandard.ZstdError as exc:
            raise Damaged(f"zstd: {exc}") from None
        if got != size or extra:
            more = "more" if extra else str(got)
            raise Damaged(f"chunk decompresses to {more} bytes, header says {size}")
        return out, buf
    except BaseException:
        pool.give(buf)
        raise


def _chunk_header(rec: bytes | memoryview) -> tuple[int, int, int, str, bytes | memoryview]:
    """A chunk record body -> (start time, uncompressed size, crc, compression, compressed
    data: a slice of ``rec``, so no copy of a memoryview).

    Raises:
        Damaged: When a field overruns the record.
    """
    if len(rec) < 40:
        raise Damaged("chunk record too short")
    t0, _t1, usize, crc, clen = struct.unpack_from("<QQQII", rec, 0)
    pos = 32
    if pos + clen + 8 > len(rec):
        raise Damaged("chunk compression name overruns the record")
    comp = bytes(rec[pos : pos + clen]).decode("utf-8", "replace")
    pos += clen
    (dlen,) = struct.unpack_from("<Q", rec, pos)
    pos += 8
    if pos + dlen > len(rec):
        raise Damaged("chunk data overruns the record")
    return t0, usize, crc, comp, rec[pos : pos + dlen]


def parse_chunk(rec: bytes | memoryview) -> tuple[int, int, bytes]:
    """A chunk record body -> (start time, crc, uncompressed records).

    ``rec`` may be a memoryview (of the whole record read): the compressed data is handed to
    the decompressor without a copy.
    """
    t0, usize, crc, comp, body = _chunk_header(rec)
    data = decompress(comp, body, usize)
    if crc and crc32(data) != crc:
        raise Damaged("chunk CRC mismatch")
    return t0, crc, data


def parse_chunk_into(
    rec: bytes | memoryview, pool: BufferPool
) -> tuple[npt.NDArray[np.uint8], npt.NDArray[np.uint8] | None]:
    """:func:`parse_chunk` decompressing into a buffer of ``pool``.

    Returns:
        (the uncompressed records, the pool buffer to give back when done with them, or None).

    Raises:
        Damaged: As :func:`parse_chunk`.
    """
    _t0, usize, crc, comp, body = _chunk_header(rec)
    data, buf = decompress_into(comp, body, usize, pool)
    if crc and crc32(data) != crc:
        pool.give(buf)
        raise Damaged("chunk CRC mismatch")
    return data, buf


@njit(cache=True, nogil=True)
def _gather_rows(arr: npt.NDArray[np.uint8], offs: npt.NDArray[np.int64], width: int) -> Any:
    out = np.empty((len(offs), width), dtype=np.uint8)
    for i in range(len(offs)):
        o = offs[i]
        for j in range(width):
            out[i, j] = arr[o + j]
    return out


def gather(arr: npt.NDArray[np.uint8], offs: npt.NDArray[np.int64], width: int) -> np.ndarray:
    """Rows ``arr[o : o + width]`` for each offset, as one C-contiguous (n, width) array
    (a compiled copy loop: numpy's fancy indexing over a sliding window is 5x slower)."""
    if width == 0 or len(offs) == 0:
        return np.zeros((len(offs), width), dtype=np.uint8)
    offs = np.ascontiguousarray(offs, dtype=np.int64)
    if width < 0 or int(offs.min()) < 0 or int(offs.max()) + width > len(arr):
        raise Damaged("message index points outside its chunk")
    return _gather_rows(readonly(arr), offs, width)  # type: ignore[no-any-return]


@njit(cache=True, nogil=True)
def _message_heads(
    data: npt.NDArray[np.uint8],
    offs: npt.NDArray[np.int64],
    chan: int,
    size: int,
    log_out: npt.NDArray[np.int64],
) -> bool:
    """Check that each record at ``offs`` (sorted) is a message of channel ``chan`` with a
    ``size``-byte payload, and write its log time; False at the first that is not."""
    end = len(data)
    prev = -31
    for i in range(len(offs)):
        if offs[i] - prev < 31 or offs[i] + 31 + size > end or offs[i] < 0:
            return False
        prev = offs[i]
        o = np.uint64(offs[i])  # unsigned: no negative-index wraparound in the loads
        if data[o] != OP_MESSAGE:
            return False
        length = np.int64(0)
        t = np.int64(0)
        for b in range(8):
            length |= np.int64(data[o + np.uint64(1 + b)]) << (8 * b)
            t |= np.int64(data[o + np.uint64(15 + b)]) << (8 * b)
        c = np.int64(data[o + np.uint64(9)]) | np.int64(data[o + np.uint64(10)]) << 8
        if length != 22 + size or c != chan:
            return False
        log_out[i] = t
    return True


def sink_indexed(data: Any, offs: npt.NDArray[np.int64], cid: int, sink: Any) -> bool:
    """Decode one channel's messages of a chunk straight into its column sink.

    Args:
        data: The decompressed chunk (bytes or a uint8 array).
        offs: The channel's message offsets in it (from the message index).
        cid: The channel id.
        sink: A :class:`cubelog.parsers.cdr_columns.ColumnSink`.

    Returns:
        Whether they were decoded (False: they do not fit the sink, nothing was written).
    """
    arr = readonly(data)
    offs = np.sort(offs, kind="stable")
    log = np.empty(len(offs), dtype=np.int64)
    if not _message_heads(arr, offs, cid, sink.layout.size, log):
        return False
    return bool(sink.add_at(arr, offs + 31, log))


PAIR_MIN = 8192
"""Messages of one chunk that go to column sinks from which their decoding is split in two
halves run at once (fewer are decoded in one pass; see :func:`sink_many`)."""


def sink_many(data: Any, jobs: Sequence[tuple[int, npt.NDArray[np.int64], Any]]) -> list[bool]:
    """Decode several channels' messages of one chunk straight into their column sinks.

    From :data:`PAIR_MIN` messages on, each channel's messages are split in two halves (by
    position in the chunk) and the first halves of all channels are decoded in this thread
    while a second thread decodes the second halves into the rows after them
    (:func:`cubelog.parsers.parallel.pair`; the kernels release the GIL). The result is that
    of :func:`sink_indexed` on each channel in turn.

    Args:
        data: The decompressed chunk (bytes or a uint8 array).
        jobs: (channel id, its message offsets in the chunk, its
            :class:`cubelog.parsers.cdr_columns.ColumnSink`), one sink per channel.

    Returns:
        Per job, whether its messages were decoded (False: they do not fit the sink; no row
        of it was counted).
    """
    arr = readonly(data)
    if sum(len(offs) for _c, offs, _s in jobs) < PAIR_MIN:
        return [sink_indexed(arr, offs, cid, sink) for cid, offs, sink in jobs]
    parts = [(cid, np.sort(offs, kind="stable"), sink) for cid, offs, sink in jobs]
    rooms = [sink.filled + len(offs) <= sink.capacity for _c, offs, sink in parts]

    def half(second: bool) -> list[bool]:
        out: list[bool] = []
        for (cid, offs, sink), room in zip(parts, rooms, strict=True):
            h = len(offs) // 2
            lo, hi = (h, len(offs)) if second else (0, h)
            if not room:
                out.append(False)
                continue
            at = sink.filled + lo
            log = sink.log[at : at + hi - lo]  # the rows' log times, counted only if all fit
            pos = offs[lo:hi]
            out.append(
                len(log) == len(pos)
                and bool(_message_heads(arr, pos, cid, sink.layout.size, log))
                and sink.fill_rows(arr, pos + 31, at)
            )
        return out

    first, second = pair(lambda: half(False), lambda: half(True))
    done: list[bool] = []
    for (_cid, offs, sink), a, b in zip(parts, first, second, strict=True):
        h = len(offs) // 2
        ok = a and b and (h == 0 or int(offs[h]) - int(offs[h - 1]) >= 31)
        if ok:
            sink.commit(len(offs))
        done.append(ok)
    return done


def split_indexed(
    data: bytes, index: Mapping[int, npt.NDArray[np.int64]]
) -> dict[int, Block] | None:
    """Cut a chunk's messages out by its message indexes; None when the indexes do not fit."""
    arr = np.frombuffer(data, dtype=np.uint8)
    out: dict[int, Block] = {}
    total = 0
    for cid, offs in index.items():
        if len(offs) == 0:
            continue
        offs = np.sort(offs, kind="stable")
        if offs[-1] + 31 > len(data) or np.any(np.diff(offs) < 31):
            return None
        head = gather(arr, offs, 31)
        if np.any(head[:, 0] != OP_MESSAGE):
            return None
        length = np.ascontiguousarray(head[:, 1:9]).view("<u8").ravel().astype(np.int64)
        chan = np.ascontiguousarray(head[:, 9:11]).view("<u2").ravel()
        log = np.ascontiguousarray(head[:, 15:23]).view("<u8").ravel().astype(np.int64)
        if np.any(chan != cid) or np.any(length < 22) or np.any(offs + 9 + length > len(data)):
            return None
        total += len(offs)
        size = int(length[0]) - 22
        if np.all(length == length[0]) and size > 0:
            out[cid] = Block(log, fixed=gather(arr, offs + 31, size), first=int(offs[0]))
        else:
            out[cid] = Block(
                log,
                payloads=[
                    data[o + 31 : o + 9 + n]
                    for o, n in zip(offs.tolist(), length.tolist(), strict=True)
                ],
                first=int(offs[0]),
            )
    return out


@njit(cache=True, nogil=True)
def _record_heads(
    data: npt.NDArray[np.uint8], pos: npt.NDArray[np.int64], ops: npt.NDArray[np.uint8]
) -> tuple[int, int]:
    """The records of a chunk one after the other: their start and opcode into ``pos``/``ops``
    (room for ``len(data) // 9 + 1``). Returns (records, status): 0 all complete, 1 the data
    ends inside a record header, 2 a record runs past the data (counted up to it)."""
    end = len(data)
    p = 0
    n = 0
    while p < end:
        if p + 9 > end:
            return n, 1
        length = load_u64(data, p + 1)
        if length > np.uint64(end - p - 9):
            return n, 2
        pos[n] = p
        ops[n] = data[p]
        n += 1
        p += 9 + int(length)
    return n, 0


def split_walk(data: bytes, partial: bool = False) -> tuple[dict[int, Block], list[Any]]:
    """Walk a chunk's records -> (blocks by channel, schema/channel records).

    One compiled pass finds the records; the messages are then cut out per channel as
    :func:`split_indexed` does from message indexes (the same blocks the record-by-record walk
    gives, which is the fallback when they do not fit).

    With ``partial`` (a chunk cut short), stop quietly at the first incomplete record.
    """
    from mcap.data_stream import ReadDataStream
    from mcap.records import Channel, Schema

    arr = readonly(data)
    pos = np.empty(len(data) // 9 + 1, dtype=np.int64)
    ops = np.empty(len(pos), dtype=np.uint8)
    n, status = _record_heads(arr, pos, ops)
    if status and not partial:
        raise Damaged(
            "chunk ends inside a record header" if status == 1 else "record overruns its chunk"
        )
    pos, ops = pos[:n], ops[:n]
    msgs = pos[ops == OP_MESSAGE]
    others: list[Any] = []
    for p in pos[(ops == 0x03) | (ops == 0x04)].tolist():
        (length,) = struct.unpack_from("<Q", data, p + 1)
        stream = ReadDataStream(io.BytesIO(data[p + 9 : p + 9 + length]))
        others.append(Schema.read(stream) if data[p] == 0x03 else Channel.read(stream))
    blocks: dict[int, Block] | None = {}
    if len(msgs):
        cids = gather(arr, msgs + 9, 2).view("<u2").ravel()
        blocks = split_indexed(data, {int(c): msgs[cids == c] for c in np.unique(cids)})
    if blocks is not None:
        return blocks, others
    return _split_walk_each(data, partial)


def _split_walk_each(data: bytes, partial: bool) -> tuple[dict[int, Block], list[Any]]:
    """:func:`split_walk` record by record (where a message record is odd: it raises then)."""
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
            raise Damaged("chunk ends inside a record header")
        op, length = struct.unpack_from("<BQ", data, pos)
        body = pos + 9
        if body + length > end:
            if partial:
                break
            raise Damaged("record overruns its chunk")
        if op == OP_MESSAGE:
            if length < 22:
                raise Damaged("message record too short")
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
        cid: Block(np.array(t, dtype=np.uint64).astype(np.int64), payloads=p, first=firsts[cid])
        for cid, (t, p) in per.items()
    }
    return blocks, others


def parse_message_indexes(blob: bytes) -> dict[int, npt.NDArray[np.int64]]:
    out: dict[int, npt.NDArray[np.int64]] = {}
    pos = 0
    while pos + 15 <= len(blob):
        op, length, cid, rlen = struct.unpack_from("<BQHI", blob, pos)
        if op != OP_MESSAGE_INDEX or rlen % 16 or 6 + rlen > length:
            raise Damaged("bad message index record")
        start = pos + 15
        if start + rlen > len(blob):
            raise Damaged("message index overruns")
        ent = np.frombuffer(blob, dtype="<u8", count=rlen // 8, offset=start).reshape(-1, 2)
        out[cid] = ent[:, 1].astype(np.int64)
        pos += 9 + length
    return out

"""The chunk pass of an indexed ROS 1 bag: each chunk's messages cut out at their indexed
offsets, straight into the column sinks of fixed-layout connections or collected per chunk.

The chunks are read in file order until every connection that may be decoded straight into
columns has met its first message (which starts its sink, or shows that it has no fixed
layout). The chunks after those are then read by two threads at once, the first half of them
here and the second in :func:`cubelog.parsers.parallel.pair`'s worker, when they hold at least
:data:`PAIR_MIN` messages and at least half of them go to sinks: each sink connection's rows
per chunk follow from the index, so each thread fills its own rows. The reads (``os.pread``),
decompression and compiled kernels release the GIL. The result is the same as one pass: the
collected messages of the second half are held until both halves are done, then appended after
the first half's, in chunk order (a same-size connection's are copied into its one buffer and
let go one chunk at a time, so at the peak they are held twice).

Each chunk holds at most one index record per connection (the caller checks it: a repeated one
would give two entries the same rows).
"""

from __future__ import annotations

import os
from collections import deque
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from typing import Any

import numpy as np
import numpy.typing as npt

from cubelog.parsers.base import Progress
from cubelog.parsers.cdr_columns import ColumnSink, start_sink
from cubelog.parsers.parallel import pair
from cubelog.parsers.ros1_records import _Msgs, locate_messages

__all__ = ["PAIR_MIN", "ChunkPlan", "read_chunks"]

PAIR_MIN = 16384
"""Messages in the chunks after the sinks have started from which two threads read them."""

_Got = list[bytes] | npt.NDArray[np.uint8]


@dataclass
class ChunkPlan:
    """What the chunk pass reads and where it puts it.

    Attributes:
        chunks: Per chunk in file order, its rosbags chunk info and its index entries
            ``(connection id, entries)`` (structured ``sec``, ``nsec``, ``offset``).
        msgs: The messages of each connection (filled in place).
        store: The typestore the sinks decode with (None: no sinks).
        can_sink: Connections that may be decoded straight into columns.
        types: Message type of each connection.
    """

    chunks: list[tuple[Any, list[tuple[int, npt.NDArray[Any]]]]]
    msgs: dict[int, _Msgs]
    store: Any
    can_sink: set[int]
    types: dict[int, str]


def _chunk_bytes(fd: int, chunk: Any) -> bytes:
    """A chunk's decompressed data (``os.pread``: no shared file position between threads)."""
    comp = os.pread(fd, chunk.datasize, chunk.datapos)
    if len(comp) != chunk.datasize:
        raise ValueError("chunk cut")
    raw: bytes = chunk.decompressor(comp)
    return raw


def _times(arr: npt.NDArray[Any]) -> npt.NDArray[np.int64]:
    t: npt.NDArray[np.int64] = arr["sec"].astype(np.int64) * 1_000_000_000
    t += arr["nsec"].astype(np.int64)
    return t


def _extract(raw: bytes, offs: npt.NDArray[Any], conn_id: int) -> _Got:
    """Cut message payloads out of a decompressed chunk at indexed offsets, vectorised.

    Returns:
        An ``(n, size)`` uint8 array when all messages have one size, else a list of payloads.

    Raises:
        ValueError: When the records at the offsets do not all look like message records of
            ``conn_id`` with one header length.
    """
    buf, dstart, dlen = _located(raw, offs, conn_id)
    if len(dstart) == 0:
        return []
    if dlen[0] > 0 and np.all(dlen == dlen[0]):
        size = int(dlen[0])
        got: npt.NDArray[np.uint8] = np.lib.stride_tricks.sliding_window_view(buf, size)[dstart]
        return got
    dend = dstart + dlen
    return [raw[a:b] for a, b in zip(dstart.tolist(), dend.tolist(), strict=True)]


def _located(
    raw: bytes, offs: npt.NDArray[Any], conn_id: int
) -> tuple[npt.NDArray[np.uint8], npt.NDArray[np.int64], npt.NDArray[np.int64]]:
    loc = locate_messages(raw, offs, conn_id)
    if loc is None:
        raise ValueError("indexed offsets do not point at message records")
    return loc


def _one_size(dlen: npt.NDArray[np.int64]) -> int:
    """The size all messages have (0 when they differ or are empty)."""
    size = int(dlen[0])
    return size if size > 0 and bool(np.all(dlen == size)) else 0


def _to_sink(
    m: _Msgs, store: Any, msgtype: str, raw: bytes, offs: npt.NDArray[Any], cid: int, t: Any
) -> bool:
    """Decode one chunk's messages of a connection straight from the chunk into its column
    sink (one compiled pass; the sink is started from the connection's first message).

    Returns:
        Whether they were decoded; False (nothing written) when they are not all one size of
        that layout, or the connection has collected messages the general way already.
    """
    if m.parts or m.buf is not None:
        return False
    buf, dstart, dlen = _located(raw, offs, cid)
    if len(dstart) == 0:
        return m.sink is not None
    size = _one_size(dlen)
    if not size:
        return False
    if m.sink is None:
        first = raw[int(dstart[0]) : int(dstart[0]) + size]
        m.sink = start_sink(store, msgtype, first, m.total, ros1=True)
        if m.sink is None:
            return False
    return size == m.sink.layout.size and bool(m.sink.add_at(buf, dstart, t))


def _fill_rows(
    sink: ColumnSink, raw: bytes, offs: npt.NDArray[Any], cid: int, t: Any, row0: int
) -> bool:
    """Decode one chunk's messages of a started sink into its rows ``row0 ..`` (their log
    times too) without counting them. False when they do not fit its layout."""
    buf, dstart, dlen = _located(raw, offs, cid)
    if len(dstart) == 0:
        return True
    if _one_size(dlen) != sink.layout.size or not sink.fill_rows(buf, dstart, row0):
        return False
    sink.log[row0 : row0 + len(dstart)] = t
    return True


def read_chunks(plan: ChunkPlan, fd: int, progress: Progress | None) -> set[int]:
    """Read every chunk of the plan into ``plan.msgs`` (see the module docstring).

    Args:
        plan: The chunks and where their messages go.
        fd: The bag's file descriptor.
        progress: Called as ``progress(chunks done, chunks total)`` (in this thread).

    Returns:
        The connections whose sink met messages of another layout after it started: their
        sink is dropped, and they are to be read again without sinks.

    Raises:
        ValueError: When an index does not match its chunk (the caller then scans the bag).
    """
    redo: set[int] = set()
    total = len(plan.chunks)
    k = 0

    def next_in_order() -> None:
        nonlocal k
        chunk, entries = plan.chunks[k]
        _in_order(plan, _chunk_bytes(fd, chunk), entries, redo)
        waiting.difference_update(cid for cid, _arr in entries)
        k += 1
        if progress:
            progress(k, total)

    waiting = {cid for cid in plan.can_sink if plan.msgs[cid].total}
    while k < total and waiting:
        next_in_order()
    sinks = {cid: m.sink for cid, m in plan.msgs.items() if m.sink is not None and cid not in redo}
    rest = plan.chunks[k:]
    counts = [sum(len(arr) for _cid, arr in entries) for _chunk, entries in rest]
    into_sinks = sum(len(arr) for _chunk, entries in rest for cid, arr in entries if cid in sinks)
    if sum(counts) < PAIR_MIN or 2 * into_sinks < sum(counts):
        while k < total:
            next_in_order()
        return redo

    def report(n: int) -> None:
        if progress:
            progress(k + n, total)

    return redo | _in_pair(plan, fd, rest, counts, sinks, redo, report)


def _entries(
    plan: ChunkPlan, entries: list[tuple[int, npt.NDArray[Any]]], redo: set[int]
) -> Iterator[tuple[int, npt.NDArray[Any], npt.NDArray[np.int64]]]:
    """A chunk's index entries of the connections to read, with their log times.

    Raises:
        ValueError: For an index of a connection the bag does not define.
    """
    for cid, arr in entries:
        if cid not in plan.msgs:
            raise ValueError(f"index for unknown connection {cid}")
        if cid not in redo:
            yield cid, arr, _times(arr)


def _in_order(
    plan: ChunkPlan,
    raw: bytes,
    entries: list[tuple[int, npt.NDArray[Any]]],
    redo: set[int],
) -> None:
    """One chunk's messages, after all earlier chunks': into sinks, or collected."""
    for cid, arr, t in _entries(plan, entries, redo):
        m = plan.msgs[cid]
        if cid in plan.can_sink and _to_sink(
            m, plan.store, plan.types[cid], raw, arr["offset"], cid, t
        ):
            continue
        if m.sink is not None:  # messages that do not fit its layout: read it again
            redo.add(cid)
            m.sink = None
            continue
        m.add(_extract(raw, arr["offset"], cid), t)


def _in_pair(
    plan: ChunkPlan,
    fd: int,
    rest: list[tuple[Any, list[tuple[int, npt.NDArray[Any]]]]],
    counts: list[int],
    sinks: dict[int, ColumnSink],
    redo: set[int],
    report: Callable[[int], None],
) -> set[int]:
    """The chunks ``rest`` (after every sink started) read by two threads, split where half
    of their messages are behind (``redo``: connections to skip; ``report(chunks done)``).
    Returns the sinks that met another layout."""
    rows = {cid: s.filled for cid, s in sinks.items()}
    row0: list[dict[int, int]] = []
    for _chunk, entries in rest:
        at: dict[int, int] = {}
        for cid, arr in entries:
            if cid in sinks:
                at[cid] = rows[cid]
                rows[cid] += len(arr)
        row0.append(at)
    half = int(np.searchsorted(np.cumsum(counts), sum(counts) / 2))
    half = min(max(half, 1), len(rest) - 1)
    failed: set[int] = set()
    done = [0, 0]
    later: deque[tuple[int, npt.NDArray[np.int64], _Got]] = deque()

    def run(lo: int, hi: int, side: int) -> None:
        for i in range(lo, hi):
            chunk, entries = rest[i]
            raw = _chunk_bytes(fd, chunk)
            for cid, arr, t in _entries(plan, entries, redo):
                sink = sinks.get(cid)
                if sink is not None:
                    if cid not in failed and not _fill_rows(
                        sink, raw, arr["offset"], cid, t, row0[i][cid]
                    ):
                        failed.add(cid)
                    continue
                got = _extract(raw, arr["offset"], cid)
                if side:
                    later.append((cid, t, got))
                else:
                    plan.msgs[cid].add(got, t)
            done[side] += 1
            if not side:
                report(done[0] + done[1])

    pair(lambda: run(0, half, 0), lambda: run(half, len(rest), 1))
    while later:  # each one let go as it is added (same-size ones are copied into m.buf)
        cid, t, got = later.popleft()
        plan.msgs[cid].add(got, t)
    for cid, sink in sinks.items():
        if cid in failed:
            plan.msgs[cid].sink = None
        else:
            sink.commit(rows[cid] - sink.filled)
    report(len(rest))
    return failed

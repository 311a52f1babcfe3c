"""Reading a rosbag2 sqlite3 database's ``messages`` table by walking its B-tree pages with numpy.

:func:`fast_rows` parses the table leaf pages of a plain database (no ``-wal`` content, no
overflow pages, the rosbag2 column layout) without a Python object per message and returns the
topic ids, timestamps and blob positions; :func:`cubelog.parsers.ros2_split.split_fast` hands
them to each topic's :class:`TopicRows` (fixed-size messages as one lazy ``(n, size)`` cut of
the file, or decoded straight into columns). Any oddity returns None, and the reader falls back
to one ``sqlite3`` scan.
"""

from __future__ import annotations

import contextlib
import mmap
import sqlite3
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import numpy.typing as npt

from cubelog.jit import njit
from cubelog.parsers import cdr
from cubelog.parsers.cdr_columns import ColumnSink
from cubelog.parsers.parallel import pair


@dataclass
class TopicRows:
    msgtype: str
    fmt: str
    times: list[np.ndarray] = field(default_factory=list)
    payloads: list[bytes] = field(default_factory=list)
    qos: str = ""
    arrays: list[np.ndarray] = field(default_factory=list)
    array_times: list[np.ndarray] = field(default_factory=list)
    """Fixed-size messages as ``(n, size)`` arrays (from the page reader), before ``payloads``."""

    lazy: list[tuple[np.ndarray, np.ndarray, int]] = field(default_factory=list)
    """Fixed-size messages not cut out yet: (file bytes, positions, size); see ``arrays``."""

    sink: ColumnSink | None = None
    """The topic decoded by the page reader straight into its columns (all its messages; their
    receive times are the sink's log times, not in ``array_times``)."""

    def count(self) -> int:
        """Number of messages found so far."""
        n = sum(len(t) for t in self.times + self.array_times)
        return n + (self.sink.filled if self.sink is not None else 0)

    def cut(self) -> None:
        """Copy the fixed-size parts found by the page reader out of the file."""
        self.arrays.extend(_gather_rows(raw, pos, size) for raw, pos, size in self.lazy)
        self.lazy = []

    def messages(self) -> Sequence[bytes] | np.ndarray:
        """All messages: one array when every part is one array width, else bytes.

        Parts found by the page reader that :meth:`cut` has not copied yet are copied now.
        """
        self.cut()
        if self.arrays and not self.payloads:
            widths = {a.shape[1] for a in self.arrays}
            if len(widths) == 1:
                return self.arrays[0] if len(self.arrays) == 1 else np.concatenate(self.arrays)
        out: list[bytes] = []
        for a in self.arrays:
            out.extend(cdr.as_payloads(a))
        out.extend(self.payloads)
        return out



_LEAF_BATCH = 4096  # leaf pages parsed at a time (16 MB of a 4 KiB-page file)


def release_pages(mm: mmap.mmap, start: int, stop: int) -> None:
    """Let the kernel drop the mapped file pages in ``[start, stop)`` from this process (they
    are read back from the page cache if touched again): the RSS stays near the columns."""
    page = mmap.PAGESIZE
    a = start // page * page
    b = min(len(mm), -(-stop // page) * page)
    if b > a and hasattr(mmap, "MADV_DONTNEED"):
        with contextlib.suppress(OSError, ValueError):
            mm.madvise(mmap.MADV_DONTNEED, a, b - a)


# Positions in the kernels below are unsigned (uint64): no negative-index wraparound code in
# every load, which halves the time of the page parse.


@njit(cache=True, nogil=True, inline="always")
def _varint(buf: npt.NDArray[np.uint8], p: np.uint64) -> tuple[int, np.uint64]:
    """An SQLite varint at ``p`` -> (value, length); length 0 when it runs past ``buf``."""
    n = np.uint64(len(buf))
    v = np.int64(0)
    for k in range(9):
        q = p + np.uint64(k)
        if q >= n:
            return np.int64(0), np.uint64(0)  # type: ignore[return-value]
        b = np.int64(buf[q])
        if k < 8:
            v = (v << 7) | (b & 0x7F)
            if b < 0x80:
                return v, np.uint64(k + 1)  # type: ignore[return-value]
        else:
            v = (v << 8) | b
    return v, np.uint64(9)  # type: ignore[return-value]


@njit(cache=True, nogil=True, inline="always")
def _int_width(serial: int) -> int:
    """Bytes of an SQLite integer of serial type 1-6, 8 or 9 (-1 for anything else)."""
    if 1 <= serial <= 4:
        return serial
    if serial == 5:
        return 6
    if serial == 6:
        return 8
    if serial == 8 or serial == 9:
        return 0
    return -1


@njit(cache=True, nogil=True, inline="always")
def _be_int(buf: npt.NDArray[np.uint8], p: np.uint64, serial: int) -> int:
    """The big-endian signed integer of a serial type at ``p`` (bounds checked by the caller)."""
    if serial == 8:
        return np.int64(0)  # type: ignore[return-value]
    if serial == 9:
        return np.int64(1)  # type: ignore[return-value]
    w = _int_width(serial)
    v = np.int64(0)
    for k in range(w):
        v = (v << 8) | np.int64(buf[p + np.uint64(k)])
    if w < 8 and buf[p] >= 0x80:
        v -= np.int64(1) << (8 * w)
    return v  # type: ignore[return-value]


@njit(cache=True, nogil=True, inline="always")
def _varint_in(buf: npt.NDArray[np.uint8], p: np.uint64) -> tuple[int, np.uint64]:
    """:func:`_varint` where the caller has checked that 9 bytes follow ``p`` (no checks)."""
    b = np.int64(buf[p])
    if b < 0x80:
        return b, np.uint64(1)  # type: ignore[return-value]
    v = b & 0x7F
    for k in range(1, 8):
        b = np.int64(buf[p + np.uint64(k)])
        v = (v << 7) | (b & 0x7F)
        if b < 0x80:
            return v, np.uint64(k + 1)  # type: ignore[return-value]
    v = (v << 8) | np.int64(buf[p + np.uint64(8)])
    return v, np.uint64(9)  # type: ignore[return-value]


@njit(cache=True, nogil=True, inline="always")
def _be_int_fast(buf: npt.NDArray[np.uint8], p: np.uint64, serial: int) -> int:
    """:func:`_be_int`, the one-byte and eight-byte integers (a rosbag2 topic id and
    timestamp) without the general loop."""
    if serial == 1:
        v = np.int64(buf[p])
        return v - 256 if v >= 128 else v  # type: ignore[return-value]
    if serial == 6:
        u = np.uint64(0)
        for k in range(8):
            u = (u << np.uint64(8)) | np.uint64(buf[p + np.uint64(k)])
        return np.int64(u)  # type: ignore[return-value]
    return _be_int(buf, p, serial)


_CELL_HEAD = 63  # most bytes a cell's two varints and its record's five header varints take


@njit(cache=True, nogil=True)
def _parse_leaves(
    raw: npt.NDArray[np.uint8],
    leaves: npt.NDArray[np.int64],
    page_size: int,
    usable: int,
    row: int,
    tids: npt.NDArray[np.int64],
    times: npt.NDArray[np.int64],
    dpos: npt.NDArray[np.int64],
    dlen: npt.NDArray[np.int64],
) -> int:
    """Parse the cells of table leaf pages of the rosbag2 ``messages`` table.

    Each cell must be a plain record ``(id INTEGER PRIMARY KEY, topic_id, timestamp, data
    BLOB)`` without overflow pages; its topic id, timestamp and blob position and length are
    written at ``row`` onwards.

    Returns:
        The next row, or -1 when a page or cell is not in that plain shape (or more rows come
        than the arrays hold).
    """
    n = np.uint64(len(raw))
    ups = np.uint64(page_size)
    cap = len(tids)
    for li in range(len(leaves)):
        page = leaves[li]
        if page < 1:
            return -1
        base = np.uint64(page - 1) * ups
        hdr = base + np.uint64(100 if page == 1 else 0)
        pend = base + ups
        if hdr + np.uint64(8) > n or pend > n or raw[hdr] != 0x0D:
            return -1
        ncell = (np.uint64(raw[hdr + np.uint64(3)]) << np.uint64(8)) | np.uint64(
            raw[hdr + np.uint64(4)]
        )
        if hdr + np.uint64(8) + np.uint64(2) * ncell > pend:
            return -1
        if row + np.int64(ncell) > cap:
            return -1
        for k in range(ncell):
            at = hdr + np.uint64(8 + 2 * k)
            cell = base + ((np.uint64(raw[at]) << np.uint64(8)) | np.uint64(raw[at + np.uint64(1)]))
            if cell + np.uint64(_CELL_HEAD) <= pend:  # every varint inside the page: unchecked
                plen, l1 = _varint_in(raw, cell)
                _rowid, l2 = _varint_in(raw, cell + l1)
                rec = cell + l1 + l2
                hlen, h1 = _varint_in(raw, rec)
                s_id, a1 = _varint_in(raw, rec + h1)
                s_tid, a2 = _varint_in(raw, rec + h1 + a1)
                s_ts, a3 = _varint_in(raw, rec + h1 + a1 + a2)
                s_data, a4 = _varint_in(raw, rec + h1 + a1 + a2 + a3)
            else:
                plen, l1 = _varint(raw, cell)
                _rowid, l2 = _varint(raw, cell + l1)
                if l1 == 0 or l2 == 0:
                    return -1
                rec = cell + l1 + l2
                hlen, h1 = _varint(raw, rec)
                s_id, a1 = _varint(raw, rec + h1)
                s_tid, a2 = _varint(raw, rec + h1 + a1)
                s_ts, a3 = _varint(raw, rec + h1 + a1 + a2)
                s_data, a4 = _varint(raw, rec + h1 + a1 + a2 + a3)
                if h1 == 0 or a1 == 0 or a2 == 0 or a3 == 0 or a4 == 0:
                    return -1
            if plen < 0 or plen > usable - 35:
                return -1  # overflow pages: let sqlite do it
            end = rec + np.uint64(plen)
            if end > pend:
                return -1
            if np.int64(h1 + a1 + a2 + a3 + a4) != hlen or s_id != 0:
                return -1
            if s_data < 12 or s_data % 2 != 0:
                return -1  # data that is not a blob
            w_tid = _int_width(s_tid)
            w_ts = _int_width(s_ts)
            if w_tid < 0 or w_ts < 0:
                return -1
            body = rec + np.uint64(hlen)
            dp = body + np.uint64(w_tid + w_ts)
            dl = (s_data - 12) // 2
            if dp + np.uint64(dl) != end or end > n:
                return -1
            tids[row] = _be_int_fast(raw, body, s_tid)
            times[row] = _be_int_fast(raw, body + np.uint64(w_tid), s_ts)
            dpos[row] = np.int64(dp)
            dlen[row] = dl
            row += 1
    return row


class NoFastPath(Exception):
    """The database is not in the simple shape the page reader handles (use sqlite3)."""


def _varints(buf: np.ndarray, pos: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Decode SQLite varints at ``pos`` (vectorised). Returns (values, lengths)."""
    n = len(buf)
    if len(pos) and (pos.min() < 0 or pos.max() >= n):
        raise NoFastPath("varint outside the file")
    b = buf[pos]
    val = (b & 0x7F).astype(np.uint64)
    length = np.ones(len(pos), dtype=np.int64)
    cont = np.flatnonzero(b >= 0x80)
    k = 1
    while len(cont):
        at = pos[cont] + k
        if at.max() >= n:
            raise NoFastPath("varint runs past the end of the file")
        bb = buf[at].astype(np.uint64)
        if k < 8:
            val[cont] = (val[cont] << np.uint64(7)) | (bb & np.uint64(0x7F))
            stop = bb < 0x80
        else:
            val[cont] = (val[cont] << np.uint64(8)) | bb
            stop = np.ones(len(cont), dtype=bool)
        length[cont[stop]] = k + 1
        cont = cont[~stop]
        k += 1
    return val.view(np.int64), length


_INT_SIZES = {1: 1, 2: 2, 3: 3, 4: 4, 5: 6, 6: 8}


def _be_ints(buf: np.ndarray, pos: np.ndarray, serial: np.ndarray) -> np.ndarray:
    """Integers of SQLite serial types 1-6, 8, 9 at ``pos`` (big endian, signed)."""
    if not np.isin(serial, [1, 2, 3, 4, 5, 6, 8, 9]).all():
        raise NoFastPath("a column is not an integer")
    out = np.zeros(len(pos), dtype=np.int64)
    out[serial == 9] = 1
    for st_, size in _INT_SIZES.items():
        m = np.flatnonzero(serial == st_)
        if not len(m):
            continue
        p = pos if len(m) == len(pos) else pos[m]
        if p.max() + size > len(buf) or p.min() < 0:
            raise NoFastPath("integer runs past the end of the file")
        b = _gather_rows(buf, p, size)
        if size in (1, 2, 4, 8):
            v = b.view(f">i{size}").reshape(-1).astype(np.int64)
        else:
            pad = np.zeros((len(b), 8), dtype=np.uint8)
            pad[:, 8 - size :] = b
            neg = b[:, 0] >= 0x80
            pad[neg, : 8 - size] = 0xFF  # sign extension
            v = pad.view(">i8").reshape(-1).astype(np.int64)
        out[m] = v
    return out


def _leaf_pages(buf: np.ndarray, root: int, page_size: int, n_pages: int) -> list[int]:
    """Table leaf pages of the B-tree at ``root``, in rowid order."""
    leaves: list[int] = []
    stack = [root]
    seen = 0
    while stack:
        page = stack.pop()
        seen += 1
        if not 1 <= page <= n_pages or seen > n_pages:
            raise NoFastPath("bad page number")
        base = (page - 1) * page_size
        hdr = base + (100 if page == 1 else 0)
        kind = int(buf[hdr])
        if kind == 0x0D:
            leaves.append(page)
            continue
        if kind != 0x05:
            raise NoFastPath(f"page {page} is not a table b-tree page")
        ncell = int(buf[hdr + 3]) << 8 | int(buf[hdr + 4])
        right = int.from_bytes(buf[hdr + 8 : hdr + 12].tobytes(), "big")
        ptr_at = hdr + 12 + 2 * np.arange(ncell, dtype=np.int64)
        if ncell and ptr_at[-1] + 2 > base + page_size:
            raise NoFastPath("cell pointers past the page")
        ptrs = (buf[ptr_at].astype(np.int64) << 8) | buf[ptr_at + 1]
        cells = base + ptrs
        if ncell and (cells.max() + 4 > base + page_size):
            raise NoFastPath("cell past the page")
        kid_b = np.ascontiguousarray(buf[cells[:, None] + np.arange(4, dtype=np.int64)])
        kids = np.append(kid_b.view(">u4").reshape(-1).astype(np.int64), right)
        if kids.min() < 1 or kids.max() > n_pages:
            raise NoFastPath("bad child page number")
        # SQLite b-trees are balanced: when the first child is a leaf, all are (each leaf's
        # type is checked when its cells are read, without touching every page here)
        first_kid = int(kids[0])
        if buf[(first_kid - 1) * page_size + (100 if first_kid == 1 else 0)] == 0x0D:
            leaves.extend(kids.tolist())
            seen += len(kids)
            continue
        # depth first, left to right: push in reverse
        stack.extend(reversed(kids.tolist()))
    return leaves


def fast_rows(
    path: Path, con: sqlite3.Connection
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray] | None:
    """Read the ``messages`` table by parsing the database pages with numpy.

    Returns:
        (topic ids, timestamps, data offsets, data lengths, the file as uint8), in rowid order,
        or None when the file is not in the plain shape this handles (then use sqlite3):
        a ``-wal`` file with content, another column layout, overflow pages, or any oddity.
    """
    wal = path.with_name(path.name + "-wal")
    if wal.exists() and wal.stat().st_size > 0:
        return None
    try:
        cols = [(r[1], r[5]) for r in con.execute("PRAGMA table_info(messages)")]
        if [c for c, _ in cols] != ["id", "topic_id", "timestamp", "data"] or cols[0][1] != 1:
            return None
        row = con.execute(
            "SELECT rootpage FROM sqlite_master WHERE type='table' AND name='messages'"
        ).fetchone()
        root = int(row[0])
        expect = int(con.execute("SELECT count(*) FROM messages").fetchone()[0])
    except (sqlite3.Error, TypeError, ValueError, IndexError):
        return None
    try:
        with path.open("rb") as fh:
            mm = mmap.mmap(fh.fileno(), 0, access=mmap.ACCESS_READ)
        raw = np.frombuffer(mm, dtype=np.uint8)
        if len(raw) < 100:
            return None
        page_size = int(raw[16]) << 8 | int(raw[17])
        if page_size == 1:
            page_size = 65536
        if page_size < 512 or page_size & (page_size - 1):
            return None
        usable = page_size - int(raw[20])
        n_pages = len(raw) // page_size
        leaves = np.array(_leaf_pages(raw, root, page_size, n_pages), dtype=np.int64)
        if len(leaves) == 0:
            return None
        tids = np.empty(expect, dtype=np.int64)
        times = np.empty(expect, dtype=np.int64)
        dpos = np.empty(expect, dtype=np.int64)
        dlen = np.empty(expect, dtype=np.int64)
        row = 0
        # leaf pages in batches; the pages read are let go behind (the file is not held whole)
        for a in range(0, len(leaves), _LEAF_BATCH):
            part = leaves[a : a + _LEAF_BATCH]
            row = _parse_halves(raw, part, page_size, usable, row, tids, times, dpos, dlen)
            if row < 0:
                return None
            release_pages(mm, int(part.min() - 1) * page_size, int(part.max()) * page_size)
        if row != expect:
            return None
    except NoFastPath:
        return None
    except (IndexError, ValueError, OverflowError, MemoryError):
        return None
    return tids, times, dpos, dlen, raw


def _parse_halves(
    raw: npt.NDArray[np.uint8],
    leaves: npt.NDArray[np.int64],
    page_size: int,
    usable: int,
    row: int,
    tids: npt.NDArray[np.int64],
    times: npt.NDArray[np.int64],
    dpos: npt.NDArray[np.int64],
    dlen: npt.NDArray[np.int64],
) -> int:
    """:func:`_parse_leaves` with the two halves of ``leaves`` parsed at once (two threads):
    the second half starts at the row after the cells the first half's pages hold.

    Returns:
        As :func:`_parse_leaves` (the next row, or -1).
    """
    h = len(leaves) // 2
    first = leaves[:h]
    hdr = (first - 1) * page_size + np.where(first == 1, 100, 0)
    if h < 64 or int(first.min()) < 1 or int(hdr.max()) + 8 > len(raw):
        return int(_parse_leaves(raw, leaves, page_size, usable, row, tids, times, dpos, dlen))
    cells = int(((raw[hdr + 3].astype(np.int64) << 8) | raw[hdr + 4]).sum())
    a, b = pair(
        lambda: _parse_leaves(raw, first, page_size, usable, row, tids, times, dpos, dlen),
        lambda: _parse_leaves(
            raw, leaves[h:], page_size, usable, row + cells, tids, times, dpos, dlen
        ),
    )
    if a < 0 or b < 0 or a != row + cells:
        return -1
    return int(b)


def _gather_rows(raw: np.ndarray, pos: np.ndarray, size: int) -> np.ndarray:
    """``(len(pos), size)`` uint8 array of the ``size`` bytes at each position.

    Raises:
        NoFastPath: When a row would run past the end of ``raw``.
    """
    if len(pos) and (pos.min() < 0 or pos.max() + size > len(raw)):
        raise NoFastPath("row outside the file")
    windows = np.lib.stride_tricks.sliding_window_view(raw, size)
    return windows[pos]

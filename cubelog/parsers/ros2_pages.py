"""Reading a rosbag2 sqlite3 database's ``messages`` table by walking its B-tree pages with numpy.

:func:`fast_rows` parses the table leaf pages of a plain database (no ``-wal`` content, no
overflow pages, the rosbag2 column layout) without a Python object per message and returns the
topic ids, timestamps and blob positions; :func:`split_fast` hands them to each topic's
:class:`TopicRows` (fixed-size messages as one lazy ``(n, size)`` cut of the file). Any oddity
returns None, and the reader falls back to one ``sqlite3`` scan.
"""

from __future__ import annotations

import sqlite3
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from cubelog.parsers import cdr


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
        kinds = buf[(kids - 1) * page_size + np.where(kids == 1, 100, 0)]
        if np.all(kinds == 0x0D):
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
        raw = np.asarray(np.memmap(path, dtype=np.uint8, mode="r"))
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
        base = (leaves - 1) * page_size
        hdr = base + np.where(leaves == 1, 100, 0)
        ncell = (raw[hdr + 3].astype(np.int64) << 8) | raw[hdr + 4]
        total = int(ncell.sum())
        if total != expect:
            return None
        if total == 0:
            z = np.zeros(0, np.int64)
            return z, z, z, z, raw
        page_of = np.repeat(np.arange(len(leaves)), ncell)
        first = np.concatenate(([0], np.cumsum(ncell)[:-1]))
        k = np.arange(total, dtype=np.int64) - first[page_of]
        ptr_at = hdr[page_of] + 8 + 2 * k
        ptrs = (raw[ptr_at].astype(np.int64) << 8) | raw[ptr_at + 1]
        cell = base[page_of] + ptrs
        del k, ptr_at, ptrs  # 1 M rows: every int64 temporary is 8 MB
        plen, l1 = _varints(raw, cell)
        _rowid, l2 = _varints(raw, cell + l1)
        if np.any(plen > usable - 35) or np.any(plen < 0):
            return None  # overflow pages: let sqlite do it
        rec = cell + l1 + l2
        end = rec + plen
        if np.any(end > base[page_of] + page_size):
            return None
        del cell, l1, l2, _rowid, page_of
        hlen, h1 = _varints(raw, rec)
        s_id, a1 = _varints(raw, rec + h1)
        s_tid, a2 = _varints(raw, rec + h1 + a1)
        s_ts, a3 = _varints(raw, rec + h1 + a1 + a2)
        s_data, a4 = _varints(raw, rec + h1 + a1 + a2 + a3)
        if np.any(h1 + a1 + a2 + a3 + a4 != hlen) or np.any(s_id != 0):
            return None
        if np.any((s_data < 12) | (s_data % 2 != 0)):
            return None  # data that is not a blob
        sizes = {**_INT_SIZES, 0: 0, 8: 0, 9: 0}
        size_of = np.vectorize(lambda s: sizes.get(int(s), -1), otypes=[np.int64])
        u_tid, inv_tid = np.unique(s_tid, return_inverse=True)
        u_ts, inv_ts = np.unique(s_ts, return_inverse=True)
        w_tid = size_of(u_tid)[inv_tid]
        w_ts = size_of(u_ts)[inv_ts]
        if np.any(w_tid < 0) or np.any(w_ts < 0):
            return None
        body = rec + hlen
        del rec, h1, a1, a2, a3, a4
        tids = _be_ints(raw, body, s_tid)
        times = _be_ints(raw, body + w_tid, s_ts)
        dpos = body + w_tid + w_ts
        dlen = (s_data - 12) // 2
        if np.any(dpos + dlen != end):
            return None
    except NoFastPath:
        return None
    except (IndexError, ValueError, OverflowError, MemoryError):
        return None
    return tids, times, dpos, dlen, raw


def _gather_rows(raw: np.ndarray, pos: np.ndarray, size: int) -> np.ndarray:
    """``(len(pos), size)`` uint8 array of the ``size`` bytes at each position.

    Raises:
        NoFastPath: When a row would run past the end of ``raw``.
    """
    if len(pos) and (pos.min() < 0 or pos.max() + size > len(raw)):
        raise NoFastPath("row outside the file")
    windows = np.lib.stride_tricks.sliding_window_view(raw, size)
    return windows[pos]


def split_fast(
    fast: tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray],
    topics: Mapping[int, TopicRows],
) -> None:
    """Split the page reader's rows per topic, ordered by receive time (stable)."""
    tids, times, dpos, dlen, raw = fast
    if len(tids) == 0:
        return
    order = np.argsort(tids, kind="stable")
    st = tids[order]
    bounds = np.flatnonzero(np.diff(st)) + 1
    starts = np.concatenate(([0], bounds))
    ends = np.concatenate((bounds, [len(st)]))
    mv = raw.data
    for s0, e0 in zip(starts.tolist(), ends.tolist(), strict=True):
        tr = topics.get(int(st[s0]))
        if tr is None:
            continue
        idx = order[s0:e0]
        idx = idx[np.argsort(times[idx], kind="stable")]
        lens = dlen[idx]
        if len(idx) and lens[0] > 0 and np.all(lens == lens[0]):
            tr.lazy.append((raw, dpos[idx], int(lens[0])))
            tr.array_times.append(times[idx])
        else:
            tr.times.append(times[idx])
            tr.payloads.extend(
                bytes(mv[a : a + n]) for a, n in zip(dpos[idx].tolist(), lens.tolist(), strict=True)
            )

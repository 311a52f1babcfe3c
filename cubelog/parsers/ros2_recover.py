"""ROS 2 bag recovery: the rows of a damaged rosbag2 sqlite3 database, read from its pages.

When SQLite cannot read a db3 (cut short, or pages overwritten, so that even its schema or the
b-tree above the rows is unreadable), :func:`recover` reads every page that is a table leaf
and keeps the rows that have the shape of a rosbag2 ``topics``, ``message_definitions`` or
``messages`` row, as ``sqlite3 .recover`` does for any table. A page of plain message rows is
parsed by the page reader's kernel (:func:`cubelog.parsers.ros2_pages._parse_leaves`); other
pages (topics, definitions, messages with overflow pages) by the general cell parser here. A
row whose overflow chain is cut or bad is lost. What is lost is counted by the caller from the
counts of metadata.yaml.
"""

from __future__ import annotations

import mmap
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from cubelog.parsers.ros2_pages import _parse_leaves

__all__ = ["Recovered", "recover"]

_ENCODINGS = ("ros2msg", "ros2idl", "")


@dataclass
class Recovered:
    """Rows found in a damaged db3's pages (by rowid; a rowid seen twice keeps the first)."""

    topics: dict[int, tuple[str, str, str, str]] = field(default_factory=dict)
    """Topic id -> (name, type, serialization format, offered QoS profiles)."""

    definitions: dict[str, tuple[str, str]] = field(default_factory=dict)
    """Message type -> (encoding, definition text)."""

    messages: dict[int, tuple[int, int, bytes]] = field(default_factory=dict)
    """Row id -> (topic id, timestamp, data)."""

    pages: int = 0
    """Whole pages in the file."""

    bad_pages: int = 0
    """Table leaf pages with a cell that could not be parsed (its other cells are kept)."""


def _varint(b: Any, p: int) -> tuple[int, int]:
    """An SQLite varint at ``p``: (value, next position); IndexError past the end."""
    v = 0
    for k in range(8):
        c = b[p + k]
        v = (v << 7) | (c & 0x7F)
        if c < 0x80:
            return v, p + k + 1
    return (v << 8) | b[p + 8], p + 9


_INT_WIDTH = {1: 1, 2: 2, 3: 3, 4: 4, 5: 6, 6: 8}


def _values(rec: bytes) -> list[Any]:
    """The column values of an SQLite record (ValueError/IndexError when it is not one)."""
    hlen, p = _varint(rec, 0)
    if not 1 <= hlen <= len(rec):
        raise ValueError("bad record header")
    serials = []
    while p < hlen:
        s, p = _varint(rec, p)
        serials.append(s)
    if p != hlen:
        raise ValueError("bad record header")
    out: list[Any] = []
    q = hlen
    for s in serials:
        if s == 0:
            out.append(None)
        elif s in _INT_WIDTH:
            w = _INT_WIDTH[s]
            if q + w > len(rec):
                raise ValueError("record too short")
            out.append(int.from_bytes(rec[q : q + w], "big", signed=True))
            q += w
        elif s in (8, 9):
            out.append(s - 8)
        elif s == 7:
            q += 8
            out.append(float("nan"))  # no rosbag2 column of ours is a float
        elif s >= 12:
            n = (s - 12) // 2
            if q + n > len(rec):
                raise ValueError("record too short")
            raw = rec[q : q + n]
            out.append(raw if s % 2 == 0 else raw.decode("utf-8"))
            q += n
        else:
            raise ValueError("reserved serial type")
    if q != len(rec):
        raise ValueError("record length disagrees with its columns")
    return out


def _payload(
    buf: Any, cell: int, page_end: int, usable: int, page_size: int, used: set[int]
) -> tuple[int, bytes]:
    """A table leaf cell's rowid and record, following its overflow chain (whose pages go to
    ``used``: a page already there makes the chain bad, so crafted loops end)."""
    size, p = _varint(buf, cell)
    rowid, p = _varint(buf, p)
    x = usable - 35
    if size <= x:
        local = size
    else:
        m = (usable - 12) * 32 // 255 - 23
        k = m + (size - m) % (usable - 4)
        local = k if k <= x else m
    if p + local > page_end:
        raise ValueError("cell past its page")
    parts = [buf[p : p + local]]
    got = local
    if size > local:
        nxt = int.from_bytes(buf[p + local : p + local + 4], "big")
        while got < size:
            start = (nxt - 1) * page_size
            if nxt < 1 or start + page_size > len(buf) or nxt in used:
                raise ValueError("overflow chain cut or looping")
            used.add(nxt)
            take = min(usable - 4, size - got)
            parts.append(buf[start + 4 : start + 4 + take])
            got += take
            nxt = int.from_bytes(buf[start : start + 4], "big")
    return rowid, b"".join(parts)


def _keep(found: Recovered, rowid: int, vals: list[Any]) -> bool:
    """File one row by its shape; False when it is no rosbag2 row we read."""
    if not vals or vals[0] is not None:
        return False
    if (
        len(vals) == 4
        and type(vals[1]) is int
        and type(vals[2]) is int
        and isinstance(vals[3], bytes)
    ):
        found.messages.setdefault(rowid, (vals[1], vals[2], vals[3]))
        return True
    if len(vals) >= 4 and all(isinstance(v, str) for v in vals[1:4]):
        name, typ = vals[1], vals[2]
        if name.startswith("/") and "/" in typ:  # topics: name, type, format[, qos[, hash]]
            qos = vals[4] if len(vals) > 4 and isinstance(vals[4], str) else ""
            found.topics.setdefault(rowid, (name, typ, vals[3], qos))
            return True
        if "/" in name and typ in _ENCODINGS:  # message_definitions: type, encoding, text
            found.definitions.setdefault(name, (typ, vals[3]))
            return True
    return False


def recover(path: Path) -> Recovered:
    """Read the rosbag2 rows that a damaged db3's table leaf pages still hold.

    Args:
        path: The db3 file.

    Returns:
        What was found (possibly nothing).

    Raises:
        OSError: When the file cannot be read.
    """
    found = Recovered()
    with path.open("rb") as fh:
        if os.fstat(fh.fileno()).st_size < 100:
            return found
        with mmap.mmap(fh.fileno(), 0, access=mmap.ACCESS_READ) as mm:
            _scan(mm, found)
    return found


_MAGIC = b"SQLite format 3\x00"
_PAGE_TYPES = (0x02, 0x05, 0x0A, 0x0D)


def _page_size(raw: Any) -> int:
    """The page size of a file whose header is not to be trusted: the smallest power of two
    (512 B to 64 KiB) at whose multiples b-tree page headers are found about as often as at
    the best one's (a multiple of the true size also lands on page starts, a fraction of it
    mostly lands inside pages)."""
    share: dict[int, float] = {}
    for ps in (512 << k for k in range(8)):
        starts = np.arange(ps, len(raw) - 8, ps, dtype=np.int64)
        if not len(starts):
            continue
        kind_ok = np.isin(raw[starts], _PAGE_TYPES)
        ncell = (raw[starts + 3].astype(np.int64) << 8) | raw[starts + 4]
        share[ps] = float(np.mean(kind_ok & (12 + 2 * ncell <= ps)))
    if not share or max(share.values()) == 0:
        return 4096  # SQLite's default
    best = max(share.values())
    return min(ps for ps, s in share.items() if s >= 0.8 * best)


def _scan(buf: Any, found: Recovered) -> None:
    """:func:`recover` on the file's bytes (an mmap; the rows found are copied out)."""
    raw = np.frombuffer(buf, dtype=np.uint8)
    page_size = int.from_bytes(buf[16:18], "big")
    page_size = 65536 if page_size == 1 else page_size
    usable = page_size - buf[20]
    if buf[:16] != _MAGIC or page_size < 512 or page_size & (page_size - 1) or usable < 480:
        # the header is damaged: its page size and reserved bytes are not trusted
        page_size = _page_size(raw)
        usable = page_size
    found.pages = n_pages = -(-len(buf) // page_size)  # a last page cut short included
    pages = np.arange(1, n_pages + 1, dtype=np.int64)
    heads = (pages - 1) * page_size + np.where(pages == 1, 100, 0)
    pages, heads = pages[heads + 8 <= len(buf)], heads[heads + 8 <= len(buf)]
    leaves = pages[raw[heads] == 0x0D]
    one = np.empty(1, dtype=np.int64)
    used: set[int] = set()  # overflow pages: each belongs to one chain
    for page in leaves.tolist():
        base = (page - 1) * page_size
        end = min(base + page_size, len(buf))  # a cut page: the cells in what is left
        hdr = base + (100 if page == 1 else 0)
        ncell = int.from_bytes(buf[hdr + 3 : hdr + 5], "big")
        if ncell and hdr + 8 + 2 * ncell <= end:
            one[0] = page
            tids = np.empty(ncell, np.int64)
            times, dpos, dlen = np.empty_like(tids), np.empty_like(tids), np.empty_like(tids)
            if _parse_leaves(raw, one, page_size, usable, 0, tids, times, dpos, dlen) == ncell:
                rowids = _rowids(buf, base, hdr, ncell)
                for r, t, ts, p, n in zip(rowids, tids.tolist(), times.tolist(),
                                          dpos.tolist(), dlen.tolist(), strict=True):  # fmt: skip
                    found.messages.setdefault(r, (t, ts, buf[p : p + n]))
                continue
        bad = False
        for k in range(ncell):
            at = hdr + 8 + 2 * k
            try:
                if at + 2 > end:
                    raise ValueError("cell pointers past the page")
                cell = base + int.from_bytes(buf[at : at + 2], "big")
                if cell >= end:
                    raise ValueError("cell pointer past its page")
                rowid, rec = _payload(buf, cell, end, usable, page_size, used)
                _keep(found, rowid, _values(rec))
            except (ValueError, IndexError, UnicodeDecodeError):
                bad = True
        found.bad_pages += bad


def _rowids(buf: Any, base: int, hdr: int, ncell: int) -> list[int]:
    """The rowids of a table leaf page's cells (their second varint)."""
    out = []
    for k in range(ncell):
        at = hdr + 8 + 2 * k
        cell = base + int.from_bytes(buf[at : at + 2], "big")
        _size, p = _varint(buf, cell)
        out.append(_varint(buf, p)[0])
    return out

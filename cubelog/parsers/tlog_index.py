"""Scanning a MAVLink tlog into its record index, and the column layout of the decode pass.

:func:`scan_windows` frames a tlog window by window (:func:`_mavdecode.scan_tlog_window`) into
one index entry per good record (file offset and group = message id and source);
:func:`layout` places the columns of the groups to decode for
:func:`_mavdecode.decode_tlog_window`. Used by :class:`cubelog.parsers.tlog.Reader`.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cache
from typing import Any

import numpy as np
import numpy.typing as npt

from cubelog.parsers import _mavdecode as md
from cubelog.parsers.base import FileWindows, Progress, grow
from cubelog.parsers.tlog_dialect import _dialect


@dataclass
class Scan:
    """The good records of a tlog: file offset and group of each, the groups (message id,
    source, count, first record) and the windows they were framed in."""

    off: npt.NDArray[np.int64]
    gid: npt.NDArray[np.int32]
    gmid: npt.NDArray[np.int32]
    gsrc: npt.NDArray[np.int32]
    gcount: npt.NDArray[np.int64]
    gfirst: npt.NDArray[np.int64]
    windows: list[tuple[int, int, int]]  # (file offset, first record, one past the last)
    bad_frames: int
    bytes_skipped: int
    truncated: bool
    end: int


def scan_windows(fw: FileWindows, progress: Progress | None) -> Scan:
    """Frame a whole tlog window by window (:func:`_mavdecode.scan_tlog_window`)."""
    d = _dialect()
    total = fw.total
    if progress:
        progress(0, total)
    cap = max(1024, total // 48)
    off = np.empty(cap, np.int64)
    gid = np.empty(cap, np.int32)
    gcap = 64
    ghead = np.full(d.crc_extra.shape[0], -1, np.int32)
    gmid = np.empty(gcap, np.int32)
    gsrc = np.empty(gcap, np.int32)
    gnext = np.empty(gcap, np.int32)
    gcount = np.empty(gcap, np.int64)
    gfirst = np.empty(gcap, np.int64)
    stats = np.zeros(7, np.int64)
    stats[5] = 1
    windows: list[tuple[int, int, int]] = []
    base = 0
    k = 0
    while True:
        data = fw.read(base)
        m = int(data.shape[0])
        # a window too short for its tail margin is the last (a file that shrank as it was read)
        final = base + m >= total or m <= md.TLOG_TAIL
        limit = m if final else m - md.TLOG_TAIL
        start = 0
        k_win = k
        while True:
            k = md.scan_tlog_window(
                data, start, limit, base, d.crc_extra, d.max_len, off, gid, k,
                ghead, gmid, gsrc, gnext, gcount, gfirst, stats,
            )  # fmt: skip
            status = int(stats[3])
            start = int(stats[4])
            if status == md.FULL:
                cap *= 2
                off, gid = grow(off, k, cap), grow(gid, k, cap)
            elif status == md.GROUPS_FULL:
                ng = int(stats[6])
                gcap *= 2
                gmid, gsrc, gnext = (
                    grow(gmid, ng, gcap),
                    grow(gsrc, ng, gcap),
                    grow(gnext, ng, gcap),
                )
                gcount, gfirst = grow(gcount, ng, gcap), grow(gfirst, ng, gcap)
            else:
                break
        if k > k_win:
            windows.append((base, k_win, k))
        if status == md.END or final:
            end = base + start
            break
        base += start
        if progress:
            progress(base, total)
    if progress:
        progress(total, total)
    ng = int(stats[6])
    return Scan(
        off[:k],
        gid[:k],
        gmid[:ng],
        gsrc[:ng],
        gcount[:ng],
        gfirst[:ng],
        windows,
        int(stats[0]),
        int(stats[1]),
        bool(stats[2]),
        end,
    )


def scan_buffer(data: npt.NDArray[np.uint8]) -> Scan:
    """Frame a tlog held in memory in one window (the whole buffer)."""
    d = _dialect()
    cap = int(data.shape[0]) // 16 + 1  # the shortest record is 16 bytes
    off = np.empty(cap, np.int64)
    gid = np.empty(cap, np.int32)
    gcap = 64
    ghead = np.full(d.crc_extra.shape[0], -1, np.int32)
    gmid = np.empty(gcap, np.int32)
    gsrc = np.empty(gcap, np.int32)
    gnext = np.empty(gcap, np.int32)
    gcount = np.empty(gcap, np.int64)
    gfirst = np.empty(gcap, np.int64)
    stats = np.zeros(7, np.int64)
    stats[5] = 1
    k = 0
    start = 0
    n = int(data.shape[0])
    while True:
        k = md.scan_tlog_window(
            data, start, n, 0, d.crc_extra, d.max_len, off, gid, k,
            ghead, gmid, gsrc, gnext, gcount, gfirst, stats,
        )  # fmt: skip
        start = int(stats[4])
        if int(stats[3]) != md.GROUPS_FULL:
            break
        ng = int(stats[6])
        gcap *= 2
        gmid, gsrc, gnext = grow(gmid, ng, gcap), grow(gsrc, ng, gcap), grow(gnext, ng, gcap)
        gcount, gfirst = grow(gcount, ng, gcap), grow(gfirst, ng, gcap)
    ng = int(stats[6])
    return Scan(
        off[:k],
        gid[:k],
        gmid[:ng],
        gsrc[:ng],
        gcount[:ng],
        gfirst[:ng],
        [(0, 0, k)] if k else [],
        int(stats[0]),
        int(stats[1]),
        bool(stats[2]),
        start,
    )


@dataclass
class Layout:
    """Where the decode pass puts each group's rows: ops per group, buffer sizes."""

    g_time: npt.NDArray[np.int64]
    g_op0: npt.NDArray[np.int64]
    g_op1: npt.NDArray[np.int64]
    op_src: npt.NDArray[np.int64]
    op_size: npt.NDArray[np.int64]
    op_dst: npt.NDArray[np.int64]
    op_buf: npt.NDArray[np.int8]
    out_bytes: int
    scratch_bytes: int
    rows: int


def layout(
    sc: Scan, decode: dict[int, tuple[bool, bool]]
) -> tuple[Layout, dict[int, dict[str, tuple[int, int, np.dtype[Any]]]]]:
    """Ops and buffer places for the groups to decode: group -> (columns too, whole rows).

    Returns:
        The layout, and by group, name (column, char field, or ``""`` for whole rows) to
        (buffer, byte offset, dtype).
    """
    d = _dialect()
    ng = int(sc.gmid.size)
    g_time = np.full(ng, -1, np.int64)
    g_op0 = np.zeros(ng, np.int64)
    g_op1 = np.zeros(ng, np.int64)
    src: list[int] = []
    size: list[int] = []
    dst: list[int] = []
    buf: list[int] = []
    ends = [0, 0]
    rows = 0
    places: dict[int, dict[str, tuple[int, int, np.dtype[Any]]]] = {}
    for g, (columns, whole) in decode.items():
        n = int(sc.gcount[g])
        mdef = d.defs[int(sc.gmid[g])]
        g_time[g] = rows
        rows += n
        g_op0[g] = len(src)
        fields: list[tuple[str, int, int, np.dtype[Any], int]] = []
        if columns:
            fields += [(c, o, s, dt, 0) for c, o, s, dt in column_fields(int(sc.gmid[g]))]
            fields += [(c, o, s, dt, 1) for c, o, s, dt in char_fields(int(sc.gmid[g]))]
        if whole:
            fields.append(("", 0, mdef.size, mdef.dtype, 1))
        pl: dict[str, tuple[int, int, np.dtype[Any]]] = {}
        for name, o, s, dt, b in fields:
            at = ends[b]
            ends[b] = at + (n * s + 7) // 8 * 8
            src.append(o)
            size.append(s)
            dst.append(at)
            buf.append(b)
            pl[name] = (b, at, dt)
        places[g] = pl
        g_op1[g] = len(src)
    lay = Layout(
        g_time,
        g_op0,
        g_op1,
        np.array(src, np.int64),
        np.array(size, np.int64),
        np.array(dst, np.int64),
        np.array(buf, np.int8),
        ends[0],
        ends[1],
        rows,
    )
    return lay, places


@cache
def column_fields(msgid: int) -> tuple[tuple[str, int, int, np.dtype[Any]], ...]:
    """(column, payload offset, bytes, dtype) of each numeric column of a message."""
    mdef = _dialect().defs[msgid]
    out = []
    for col, fname, i in mdef.columns:
        fdt, foff = mdef.dtype.fields[fname][:2]  # type: ignore[index]
        if i >= 0:
            el = fdt.base
            out.append((col, int(foff) + i * el.itemsize, el.itemsize, el))
        else:
            out.append((col, int(foff), fdt.itemsize, fdt))
    return tuple(out)


@cache
def char_fields(msgid: int) -> tuple[tuple[str, int, int, np.dtype[Any]], ...]:
    """(field, payload offset, bytes, dtype) of each char field of a message."""
    mdef = _dialect().defs[msgid]
    out = []
    for fname in mdef.chars:
        fdt, foff = mdef.dtype.fields[fname][:2]  # type: ignore[index]
        out.append((fname, int(foff), fdt.itemsize, fdt))
    return tuple(out)

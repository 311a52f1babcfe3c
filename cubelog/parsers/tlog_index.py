"""Scanning a MAVLink tlog into its record index, and the column layout of the decode pass.

:func:`scan_windows` frames a tlog window by window (:func:`_mavdecode.scan_tlog_window`) into
one index entry per good record (file offset and group = message id and source);
:func:`layout` places the columns of the groups to decode for
:func:`_mavcolumns.decode_tlog_window`. Used by :class:`cubelog.parsers.tlog.Reader`.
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


class _Framer:
    """The tlog scan kernel's state across calls: the record index, the message groups (grown
    when full) and the kernel's counters."""

    def __init__(self, cap: int) -> None:
        self.d = _dialect()
        self.k = 0
        self.off = np.empty(cap, np.int64)
        self.gid = np.empty(cap, np.int32)
        self.ghead = np.full(self.d.crc_extra.shape[0], -1, np.int32)
        gcap = 64
        self.gmid = np.empty(gcap, np.int32)
        self.gsrc = np.empty(gcap, np.int32)
        self.gnext = np.empty(gcap, np.int32)
        self.gcount = np.empty(gcap, np.int64)
        self.gfirst = np.empty(gcap, np.int64)
        self.stats = np.zeros(7, np.int64)
        self.stats[5] = 1

    def frame(self, data: npt.NDArray[np.uint8], limit: int, base: int) -> tuple[int, int]:
        """Frame ``data`` (at file offset ``base``) up to ``limit``, growing what fills up;
        returns the kernel's status and how far it got."""
        start = 0
        while True:
            self.k = md.scan_tlog_window(
                data, start, limit, base, self.d.crc_extra, self.d.max_len, self.off,
                self.gid, self.k, self.ghead, self.gmid, self.gsrc, self.gnext, self.gcount,
                self.gfirst, self.stats,
            )  # fmt: skip
            status, start = int(self.stats[3]), int(self.stats[4])
            if status == md.FULL:
                cap = 2 * self.off.shape[0]
                self.off, self.gid = grow(self.off, self.k, cap), grow(self.gid, self.k, cap)
            elif status == md.GROUPS_FULL:
                ng, gcap = int(self.stats[6]), 2 * self.gmid.shape[0]
                self.gmid, self.gsrc, self.gnext, self.gcount, self.gfirst = (
                    grow(a, ng, gcap)
                    for a in (self.gmid, self.gsrc, self.gnext, self.gcount, self.gfirst)
                )
            else:
                return status, start

    def result(self, windows: list[tuple[int, int, int]], end: int) -> Scan:
        """The scan so far, ending at file offset ``end``."""
        k, ng = self.k, int(self.stats[6])
        return Scan(
            self.off[:k],
            self.gid[:k],
            self.gmid[:ng],
            self.gsrc[:ng],
            self.gcount[:ng],
            self.gfirst[:ng],
            windows,
            int(self.stats[0]),
            int(self.stats[1]),
            bool(self.stats[2]),
            end,
        )


def scan_windows(fw: FileWindows, progress: Progress | None) -> Scan:
    """Frame a whole tlog window by window (:func:`_mavdecode.scan_tlog_window`)."""
    fr = _Framer(max(1024, fw.total // 48))
    windows: list[tuple[int, int, int]] = []

    def frame(data: npt.NDArray[np.uint8], base: int, limit: int) -> tuple[int, bool]:
        k0 = fr.k
        status, start = fr.frame(data, limit, base)
        if fr.k > k0:
            windows.append((base, k0, fr.k))
        return start, status == md.END

    end = fw.scan(md.TLOG_TAIL, frame, progress)
    return fr.result(windows, end)


def scan_buffer(data: npt.NDArray[np.uint8]) -> Scan:
    """Frame a tlog held in memory in one window (the whole buffer)."""
    fr = _Framer(int(data.shape[0]) // 16 + 1)  # the shortest record is 16 bytes
    _, start = fr.frame(data, int(data.shape[0]), 0)
    return fr.result([(0, 0, fr.k)] if fr.k else [], start)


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

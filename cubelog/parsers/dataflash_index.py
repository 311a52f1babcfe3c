"""Scanning a DataFlash log into its record index, and the column layout of the decode pass.

:func:`scan_windows` finds the records window by window
(:func:`_mavdecode.scan_dataflash_window`): offset in its window, type and definition
generation of each, and the FMT rows; :func:`fmt_defs` reads the definitions; :class:`Group`
and :class:`Ops` place the columns of each message for
:func:`_mavcolumns.decode_dataflash_window`. Used by :class:`cubelog.parsers.dataflash.Reader`.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import numpy.typing as npt

from cubelog.parsers import _mavdecode as md
from cubelog.parsers import _mavframe as mf
from cubelog.parsers.base import FileWindows, Progress, grow
from cubelog.parsers.dataflash_format import (
    FMT_LEN,
    FMT_STRUCT,
    FMT_TYPE,
    FORMAT_CHARS,
    _Fmt,
    _Plan,
    _zstr,
)

# the kinds of scaled integers (``decode_dataflash_window``'s ``op_kind``)
_SCALED_KINDS = {"<i2": 1, "<u2": 2, "<i4": 3, "<u4": 4}


@dataclass
class Scan:
    """The records of a DataFlash log: offset in its window, type and definition generation
    of each, the FMT rows (and the generation each defines), the number of FMT records by
    type, and the windows the records were found in."""

    off: npt.NDArray[np.int32]  # in its window (``windows`` holds the windows' file offsets)
    types: npt.NDArray[np.uint8]
    gens: npt.NDArray[np.int32]
    fmt_rows: npt.NDArray[np.uint8]
    fmt_gens: npt.NDArray[np.int32]
    type_gens: npt.NDArray[np.int32]
    windows: list[tuple[int, int, int]]  # (file offset, first record, one past the last)
    bytes_skipped: int
    truncated: bool
    end: int


def scan_windows(fw: FileWindows, progress: Progress | None) -> Scan:
    """Find every record window by window (:func:`_mavdecode.scan_dataflash_window`)."""
    lengths = np.full(256, -1, np.int32)
    lengths[FMT_TYPE] = FMT_LEN
    gens = np.zeros(256, np.int32)
    stats = np.zeros(6, np.int64)
    stats[5] = 1
    cap = max(1024, fw.total // 48 + 16)
    idx: list[np.ndarray] = [
        np.empty(cap, np.int32),  # offsets in the window (a window is far below 2 GiB)
        np.empty(cap, np.uint8),
        np.empty(cap, np.int32),
    ]
    k = 0
    fmt_rows: list[npt.NDArray[np.uint8]] = []
    fmt_gens: list[npt.NDArray[np.int32]] = []
    windows: list[tuple[int, int, int]] = []

    def frame(data: npt.NDArray[np.uint8], base: int, limit: int) -> tuple[int, bool]:
        nonlocal k
        start = 0
        k_win = k
        while True:
            off, types, gen = idx
            k = md.scan_dataflash_window(
                data, start, limit, lengths, gens, FMT_TYPE, off, types, gen, k, stats
            )
            start = int(stats[4])
            if int(stats[3]) != md.FULL:
                break
            idx[:] = [grow(a, k, 2 * a.shape[0]) for a in idx]
        if k > k_win:
            windows.append((base, k_win, k))
            fi = k_win + np.flatnonzero(types[k_win:k] == FMT_TYPE)
            if fi.size:
                fmt_rows.append(rows(data, off[fi].astype(np.int64), FMT_LEN))
                fmt_gens.append(gen[fi])
        return start, int(stats[3]) == md.END

    end = fw.scan(md.DF_TAIL, frame, progress)
    off, types, gen = idx
    return Scan(
        off[:k],
        types[:k],
        gen[:k],
        np.concatenate(fmt_rows) if fmt_rows else np.zeros((0, FMT_LEN), np.uint8),
        np.concatenate(fmt_gens) if fmt_gens else np.zeros(0, np.int32),
        gens,
        windows,
        int(stats[1]),
        bool(stats[2]),
        end,
    )


def rows(data: npt.NDArray[np.uint8], offs: npt.NDArray[np.int64], width: int) -> np.ndarray:
    """Rows of ``width`` bytes at ``offs``, zero-padded where they would run past the end."""
    out = np.empty((offs.size, width), dtype=np.uint8)
    lens = np.minimum(np.int64(width), np.int64(data.size) - offs)
    mf.gather_rows(data, offs, np.maximum(lens, 0), out)
    return out


def fmt_defs(sc: Scan) -> dict[tuple[int, int], _Fmt]:
    """FMT definitions by (defined type, generation), as the scan kernel numbered them."""
    defs: dict[tuple[int, int], _Fmt] = {}
    for raw, g in zip(sc.fmt_rows, sc.fmt_gens.tolist(), strict=True):
        if g < 0:
            continue
        ftype, flen, name, fmt, cols = FMT_STRUCT.unpack(raw[3:].tobytes())
        columns = tuple(_zstr(cols).split(",")) if _zstr(cols) else ()
        defs[(ftype, g)] = _Fmt(ftype, flen, _zstr(name), _zstr(fmt), columns)
    return defs


@dataclass
class Group:
    """One message (name, format, columns, length) and where its decoded rows go."""

    tname: str
    name: str
    first: int
    count: int
    fmt: _Fmt
    plan: _Plan
    gid: int
    places: dict[str, tuple[int, int, np.dtype[Any]]] = field(default_factory=dict)
    time_at: int = -1


class Ops:
    """The copies of the decode pass, as they are planned (see :mod:`cubelog.parsers._mavcolumns`;
    :func:`cubelog.parsers._mavcolumns.make_op_table` makes the kernels' arrays)."""

    def __init__(self) -> None:
        self.src: list[int] = []
        self.size: list[int] = []
        self.dst: list[int] = []
        self.buf: list[int] = []
        self.kind: list[int] = []
        self.scale: list[float] = []
        self.ends = [0, 0]

    def add(self, src: int, size: int, n: int, buf: int, kind: int = 0, scale: float = 0.0) -> int:
        """One column of ``n`` rows of ``size`` bytes; returns its byte offset in its buffer."""
        at = self.ends[buf]
        self.ends[buf] = at + (n * size + 7) // 8 * 8
        self.src.append(src)
        self.size.append(size)
        self.dst.append(at // 8 if kind else at)
        self.buf.append(buf)
        self.kind.append(kind)
        self.scale.append(scale)
        return at


def plan_ops(grp: Group, columns: bool, whole: bool, ops: Ops) -> None:
    """The ops of one group: its columns (and char fields) and/or its whole rows."""
    n = grp.count
    fields: Mapping[str, Any] = grp.plan.dtype.fields or {}
    if columns:
        for ch, col in zip(grp.fmt.format, grp.fmt.columns, strict=True):
            dt, count, scale = FORMAT_CHARS[ch]
            fdt, foff = fields[col][:2]
            if dt.startswith("S"):
                grp.places[col] = (1, ops.add(int(foff), fdt.itemsize, n, 1), fdt)
            elif count > 1:
                el = fdt.base
                for i in range(count):
                    at = ops.add(int(foff) + i * el.itemsize, el.itemsize, n, 0)
                    grp.places[f"{col}[{i}]"] = (0, at, el)
            elif scale is not None:
                at = ops.add(int(foff), 8, n, 0, _SCALED_KINDS[dt], scale)
                grp.places[col] = (0, at, np.dtype(np.float64))
            else:
                grp.places[col] = (0, ops.add(int(foff), fdt.itemsize, n, 0), fdt)
    if whole:
        grp.places[""] = (1, ops.add(0, grp.fmt.length, n, 1), grp.plan.dtype)

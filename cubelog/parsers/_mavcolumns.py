"""The compiled decode pass of the MAVLink tlog and DataFlash readers: framed records to columns.

After the scan pass (:mod:`cubelog.parsers._mavdecode`) has found every record and the reader has
allocated the columns from the counts, the reader hands each window to
:func:`decode_tlog_window` or :func:`decode_dataflash_window`.

Column copies are described by "ops" (:class:`OpTable`): ``src`` (byte offset in the payload or
record), ``size`` (bytes), ``dst`` (byte offset of the column in its buffer; row ``r`` goes to
``dst + r * size``), ``buf`` (0: the kept column buffer, 1: a scratch buffer for strings and
whole rows that are parsed once and dropped), and for DataFlash ``kind`` and ``scale`` (scaled
integers written as float64).

The decode pass takes each window's times record by record, sorts the records by group, and
then runs each op over all of a group's records at once: one field width per loop, one
unaligned load (:mod:`cubelog.parsers._bytes`) and one store per row. The kernels allocate
nothing (an allocation in a kernel makes its cache load import numba's array module, some
3.5 MB): the caller passes the column views (:class:`Columns`) and the work arrays
(:class:`Work`).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any, NamedTuple

import numpy as np
import numpy.typing as npt

from cubelog.jit import njit
from cubelog.parsers._bytes import load_u16, load_u32, load_u64, load_u64_be
from cubelog.parsers._mavframe import MAGIC_V2

# a timestamp not known yet (records before the first valid stamp of the file)
NO_TIME = np.iinfo(np.int64).min


class OpTable(NamedTuple):
    """The column copies of all groups (see the module docstring); op ``o`` is entry ``o``."""

    src: npt.NDArray[np.int64]
    size: npt.NDArray[np.int64]
    dst: npt.NDArray[np.int64]
    buf: npt.NDArray[np.int8]
    kind: npt.NDArray[np.int64]  # 0: copy; 1 .. 4: int16, uint16, int32, uint32 times scale
    scale: npt.NDArray[np.float64]


def make_op_table(
    src: Any, size: Any, dst: Any, buf: Any, kind: Any = None, scale: Any = None
) -> OpTable:
    """:class:`OpTable` from sequences (``kind`` and ``scale`` default to plain copies).

    Raises:
        ValueError: When a copy into the kept columns does not start at a multiple of 8 (the
            decode stores 2-, 4- and 8-byte words at ``dst / size + row``).
    """
    n = len(src)
    table = OpTable(
        np.asarray(src, np.int64),
        np.asarray(size, np.int64),
        np.asarray(dst, np.int64),
        np.asarray(buf, np.int8),
        np.zeros(n, np.int64) if kind is None else np.asarray(kind, np.int64),
        np.zeros(n, np.float64) if scale is None else np.asarray(scale, np.float64),
    )
    copies = (table.buf == 0) & (table.kind == 0)
    if np.any(table.dst[copies] % 8):
        raise ValueError("a kept column does not start at a multiple of 8 bytes")
    return table


class Columns(NamedTuple):
    """One buffer of kept columns, seen as bytes and as 2-, 4- and 8-byte words and float64."""

    u1: npt.NDArray[np.uint8]
    u2: npt.NDArray[np.uint16]
    u4: npt.NDArray[np.uint32]
    u8: npt.NDArray[np.uint64]
    f8: npt.NDArray[np.float64]


def make_columns(nbytes: int) -> Columns:
    """A new kept-column buffer of ``nbytes`` (a multiple of 8), not initialised."""
    f8 = np.empty(nbytes // 8, np.float64)
    u1 = f8.view(np.uint8)
    return Columns(u1, u1.view(np.uint16), u1.view(np.uint32), u1.view(np.uint64), f8)


class Work(NamedTuple):
    """Work arrays of the decode pass: by group, records in the window (``cnt``) and their first
    slot (``first``); by slot, the record's field base (``pos``) and readable end (``lim``)."""

    cnt: npt.NDArray[np.int64]
    first: npt.NDArray[np.int64]
    pos: npt.NDArray[np.int64]
    lim: npt.NDArray[np.int64]


def make_work(groups: int, windows: Sequence[tuple[int, int, int]]) -> Work:
    """Work arrays for ``groups`` groups and the scan's windows (file offset, first record, one
    past the last): as many slots as the largest window has records."""
    records = max((i1 - i0 for _, i0, i1 in windows), default=0)
    return Work(
        np.zeros(groups, np.int64),
        np.zeros(groups, np.int64),
        np.empty(records, np.int64),
        np.empty(records, np.int64),
    )


@njit(cache=True, error_model="numpy")
def _copy_cut(
    data: npt.NDArray[np.uint8], s: Any, e: Any, buf: npt.NDArray[np.uint8], d: Any, m: Any
) -> None:
    """Copy ``m`` bytes from ``data[s:]`` to ``buf[d:]``; the bytes from ``e`` on read as zero
    (MAVLink v2 trims a payload's trailing zeros; a DataFlash window's end)."""
    for k in range(m):
        buf[d + k] = data[s + k] if s + k < e else 0


@njit(cache=True, error_model="numpy")
def _column(
    data: npt.NDArray[np.uint8], wk: Any, j0: Any, c: Any, src: Any, m: Any, out: Any,
    dst: Any, r0: Any,
) -> None:  # fmt: skip
    """Copy the ``m``-byte field at ``src`` of the ``c`` records in slots ``j0 ..`` of ``wk``
    into rows ``r0 ..`` of the column at byte ``dst`` of ``out`` (:class:`Columns`; ``dst`` a
    multiple of ``m``): one unaligned load and one store per row when ``m`` is 2, 4 or 8."""
    pos, lim = wk.pos, wk.lim  # once: an array taken out of a tuple is counted
    u1, u2, u4, u8 = out.u1, out.u2, out.u4, out.u8
    if m == 4:
        w = (dst >> 2) + r0
        for j in range(c):
            s = pos[j0 + j] + src
            if s + 4 <= lim[j0 + j]:
                u4[w + j] = load_u32(data, s)
            else:
                _copy_cut(data, s, lim[j0 + j], u1, dst + (r0 + j) * 4, 4)
    elif m == 8:
        w = (dst >> 3) + r0
        for j in range(c):
            s = pos[j0 + j] + src
            if s + 8 <= lim[j0 + j]:
                u8[w + j] = load_u64(data, s)
            else:
                _copy_cut(data, s, lim[j0 + j], u1, dst + (r0 + j) * 8, 8)
    elif m == 2:
        w = (dst >> 1) + r0
        for j in range(c):
            s = pos[j0 + j] + src
            if s + 2 <= lim[j0 + j]:
                u2[w + j] = load_u16(data, s)
            else:
                _copy_cut(data, s, lim[j0 + j], u1, dst + (r0 + j) * 2, 2)
    else:
        for j in range(c):
            _copy_cut(data, pos[j0 + j] + src, lim[j0 + j], u1, dst + (r0 + j) * m, m)


@njit(cache=True, error_model="numpy")
def _scaled(
    data: npt.NDArray[np.uint8], wk: Any, j0: Any, c: Any, src: Any, kind: Any, scale: Any,
    out_f8: npt.NDArray[np.float64], dst: Any, r0: Any,
) -> None:  # fmt: skip
    """Rows ``r0 ..`` of float64 column ``dst`` (in elements) of ``out_f8``: the int16, uint16,
    int32 or uint32 (``kind`` 1 .. 4) at ``src`` of each of the ``c`` records in slots ``j0
    ..`` of ``wk``, times ``scale``."""
    w = 2 if kind <= 2 else 4
    pos, lim = wk.pos, wk.lim
    for j in range(c):
        s = pos[j0 + j] + src
        e = lim[j0 + j]
        if s + w <= e:
            if kind == 1:
                v = np.int64(np.int16(load_u16(data, s)))
            elif kind == 2:
                v = np.int64(load_u16(data, s))
            elif kind == 3:
                v = np.int64(np.int32(load_u32(data, s)))
            else:
                v = np.int64(load_u32(data, s))
        else:
            v = _le(data, s, w, e)
            if kind == 1 and v >= 2**15:
                v -= 2**16
            elif kind == 3 and v >= 2**31:
                v -= 2**32
        out_f8[dst + r0 + j] = np.float64(v) * scale


@njit(cache=True, error_model="numpy")
def _decode_groups(
    data: npt.NDArray[np.uint8],
    wk: Any,
    g_row: npt.NDArray[np.int64],
    g_op0: npt.NDArray[np.int64],
    g_op1: npt.NDArray[np.int64],
    ops: Any,
    out: Any,
    scratch: npt.NDArray[np.uint8],
) -> None:
    """Run every op of every group over the group's records of a window, one op at a time.

    The records of group ``g`` are in slots ``wk.first[g] ..`` (``wk.cnt[g]`` of them, in file
    order): ``wk.pos`` is the offset its ops' ``src`` count from, ``wk.lim`` where its bytes
    end. They are its rows ``g_row[g] ..``, which this advances. Going op by op gives each copy
    loop one field width, where going record by record branched on the width at every field.
    """
    cnt, first, pos, lim = wk
    o_src, o_size, o_dst, o_buf, o_kind, o_scale = ops
    f8 = out.f8
    for g in range(cnt.shape[0]):
        c = cnt[g]
        if c == 0:
            continue
        j0 = first[g]
        r0 = g_row[g]
        for o in range(g_op0[g], g_op1[g]):
            src = o_src[o]
            m = o_size[o]
            if o_kind[o] != 0:
                _scaled(data, wk, j0, c, src, o_kind[o], o_scale[o], f8, o_dst[o], r0)
            elif o_buf[o] == 0:
                _column(data, wk, j0, c, src, m, out, o_dst[o], r0)
            else:
                for j in range(c):
                    s = pos[j0 + j] + src
                    _copy_cut(data, s, lim[j0 + j], scratch, o_dst[o] + (r0 + j) * m, m)
        g_row[g] = r0 + c


@njit(cache=True, error_model="numpy")
def _slots(wk: Any) -> None:
    """``wk.first[g]``: the first slot of group ``g``'s records (counted in ``wk.cnt``), and
    ``wk.cnt`` zeroed to count them again as they are placed."""
    cnt, first = wk.cnt, wk.first
    total = 0
    for g in range(cnt.shape[0]):
        first[g] = total
        total += cnt[g]
        cnt[g] = 0


@njit(cache=True, error_model="numpy")
def decode_tlog_window(
    data: npt.NDArray[np.uint8],
    base: int,
    off: npt.NDArray[np.int64],
    gid: npt.NDArray[np.int32],
    i0: int,
    i1: int,
    g_time: npt.NDArray[np.int64],
    g_row: npt.NDArray[np.int64],
    g_op0: npt.NDArray[np.int64],
    g_op1: npt.NDArray[np.int64],
    ops: OpTable,
    out: Columns,
    scratch: npt.NDArray[np.uint8],
    times: npt.NDArray[np.int64],
    tstate: npt.NDArray[np.int64],
    min_us: int,
    max_us: int,
    wk: Work,
) -> None:
    """Decode the records ``i0 .. i1`` (all inside this window) into their groups' columns.

    A record time outside ``[min_us, max_us)`` takes the previous good one (``NO_TIME`` before
    the first good one, for the caller to fill). The times are taken record by record, the
    fields then op by op over each group's records (:func:`_decode_groups`).

    Args:
        data: The window's bytes.
        base: File offset of the window.
        off: File offset of every record.
        gid: Group of every record.
        i0: First record to decode.
        i1: One past the last.
        g_time: By group, where its rows start in ``times`` (-1: the group is not decoded).
        g_row: In/out, rows decoded so far by group.
        g_op0: By group, its first op.
        g_op1: By group, one past its last op.
        ops: The ops; ``src`` counts from the payload's first byte, ``dst`` is a multiple of 8
            for the kept columns.
        out: The kept columns.
        scratch: The scratch columns.
        times: Output, time in ns of each decoded row.
        tstate: In/out: [last good stamp µs (-1 none), records with a bad stamp, first good
            stamp µs (-1 none)].
        wk: Work arrays for the groups and at least ``i1 - i0`` records.
    """
    cnt, first, pos, lim = wk
    for g in range(cnt.shape[0]):
        cnt[g] = 0
    last = tstate[0]
    for i in range(i0, i1):
        ts = np.int64(load_u64_be(data, off[i] - base))
        if ts >= min_us and ts < max_us:
            last = ts
            if tstate[2] < 0:
                tstate[2] = ts
        else:
            tstate[1] += 1
            ts = last
        g = gid[i]
        t0 = g_time[g]
        if t0 < 0:
            continue
        times[t0 + g_row[g] + cnt[g]] = ts * 1000 if ts >= 0 else NO_TIME
        cnt[g] += 1
    tstate[0] = last
    _slots(wk)
    for i in range(i0, i1):
        g = gid[i]
        if g_time[g] < 0:
            continue
        q = off[i] - base + 8
        at = q + (10 if data[q] == MAGIC_V2 else 6)
        j = first[g] + cnt[g]
        pos[j] = at
        lim[j] = at + np.int64(data[q + 1])
        cnt[g] += 1
    _decode_groups(data, wk, g_row, g_op0, g_op1, ops, out, scratch)


@njit(cache=True, inline="always")
def _le(data: npt.NDArray[np.uint8], s: Any, w: Any, n: Any) -> Any:
    """The ``w``-byte little-endian unsigned integer at ``data[s:]`` (as int64; bytes past
    ``n`` read as zero)."""
    v = np.int64(0)
    for b in range(w - 1, -1, -1):
        v = (v << 8) | (np.int64(data[s + b]) if s + b < n else np.int64(0))
    return v


@njit(cache=True, error_model="numpy")
def decode_dataflash_window(
    data: npt.NDArray[np.uint8],
    off: npt.NDArray[np.int32],
    types: npt.NDArray[np.uint8],
    gens: npt.NDArray[np.int32],
    i0: int,
    i1: int,
    type_base: npt.NDArray[np.int64],
    fmt_type: int,
    key_group: npt.NDArray[np.int64],
    g_time: npt.NDArray[np.int64],
    g_tsrc: npt.NDArray[np.int64],
    g_tkind: npt.NDArray[np.int64],
    g_tscale: npt.NDArray[np.int64],
    g_row: npt.NDArray[np.int64],
    g_op0: npt.NDArray[np.int64],
    g_op1: npt.NDArray[np.int64],
    ops: OpTable,
    out: Columns,
    scratch: npt.NDArray[np.uint8],
    times: npt.NDArray[np.int64],
    tstate: npt.NDArray[np.int64],
    max_time_us: int,
    wk: Work,
) -> None:
    """Decode the DataFlash records ``i0 .. i1`` (all inside this window) into their columns.

    Each record's time is its group's time column (``g_tkind``: 0 none, 1 ``Q``/``q``, 2 ``I``,
    3 ``i``; times ``g_tscale`` µs), when it lies in ``[0, max_time_us // scale)``; else the
    previous record's (``NO_TIME`` before the first good one). An op of ``kind`` 0 copies
    bytes; 1 .. 4 read an int16, uint16, int32 or uint32 and write it times ``scale`` as
    float64 into ``out.f8`` (its ``dst`` then counts float64 elements). Bytes past the window
    read as zero (an FMT record shorter than the FMT layout at the end of the file).

    Args:
        data: The window's bytes.
        off: Offset of every record in its window.
        types: Type of every record.
        gens: Definition generation of every record.
        i0: First record to decode.
        i1: One past the last.
        type_base: Where each type's keys start in ``key_group``.
        fmt_type: Type id of FMT.
        key_group: Group of each (type, generation) key (-1: not decoded, no time).
        g_time: By group, where its rows start in ``times`` (-1: columns not decoded).
        g_tsrc: By group, offset of its time field in the record.
        g_tkind: By group, its time field's kind.
        g_tscale: By group, µs per unit of its time field (positive).
        g_row: In/out, rows decoded so far by group.
        g_op0: By group, its first op.
        g_op1: By group, one past its last op.
        ops: The ops; ``src`` counts from the record's first byte.
        out: The kept columns.
        scratch: The scratch columns.
        times: Output, time in µs of each decoded row (``NO_TIME`` when not known yet).
        tstate: In/out: [last good time µs (-1 none), first good time µs (-1 none)].
        max_time_us: Times from here on are not plausible.
        wk: Work arrays for the groups and at least ``i1 - i0`` records.
    """
    n = data.shape[0]
    cnt, first, pos, lim = wk
    for g in range(cnt.shape[0]):
        cnt[g] = 0
    last = tstate[0]
    for i in range(i0, i1):
        t = types[i]
        g = key_group[type_base[t] + (0 if t == fmt_type else gens[i])]
        tv = np.int64(-1)
        if g >= 0:
            kind = g_tkind[g]
            if kind != 0:
                s = np.int64(off[i]) + g_tsrc[g]
                if kind == 1:
                    v = np.int64(load_u64(data, s)) if s + 8 <= n else _le(data, s, 8, n)
                else:
                    v = np.int64(load_u32(data, s)) if s + 4 <= n else _le(data, s, 4, n)
                    if kind == 3 and v >= 2**31:
                        v -= 2**32
                sc = g_tscale[g]
                if v >= 0 and v < max_time_us // sc:
                    tv = v * sc
        if tv >= 0:
            last = tv
            if tstate[1] < 0:
                tstate[1] = tv
        else:
            tv = last
        if g < 0:
            continue
        t0 = g_time[g]
        if t0 < 0:
            continue
        times[t0 + g_row[g] + cnt[g]] = tv if tv >= 0 else NO_TIME
        cnt[g] += 1
    tstate[0] = last
    _slots(wk)
    for i in range(i0, i1):
        t = types[i]
        g = key_group[type_base[t] + (0 if t == fmt_type else gens[i])]
        if g < 0 or g_time[g] < 0:
            continue
        j = first[g] + cnt[g]
        pos[j] = off[i]
        lim[j] = n
        cnt[g] += 1
    _decode_groups(data, wk, g_row, g_op0, g_op1, ops, out, scratch)

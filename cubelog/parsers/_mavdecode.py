"""Compiled windowed framing and column decoding for the MAVLink tlog and DataFlash readers.

A reader goes over its file twice in bounded windows (:class:`cubelog.parsers.base.FileWindows`),
so that neither the whole file nor a per-message-type copy of it is ever held in memory:

1. a scan pass frames the records of each window (for a tlog: magic, length, message id and x25
   CRC with CRC_EXTRA, and resynchronisation; for DataFlash: the record boundaries checked
   against the next header, with the FMT lengths as they are met) and keeps
   one small index entry per record (its file offset, and its group or type);
2. once the number of records of each group is known, the columns are allocated, and a decode
   pass reads the same windows again and copies each record's fields straight into its columns.

A window that does not end at the end of the file is only scanned up to ``limit`` (its length
minus the longest record and look-ahead), so every decision about a record is taken on bytes
that are all inside the window; the next window starts where the scan stopped. The result is
the same as one scan of the whole file.

Column copies are described by "ops": ``op_src`` (byte offset in the payload or record),
``op_size`` (bytes), ``op_dst`` (byte offset of the column in its buffer; row ``r`` goes to
``op_dst + r * op_size``) and ``op_buf`` (0: the kept column buffer, 1: a scratch buffer for
strings and whole rows that are parsed once and dropped).
"""

from __future__ import annotations

from typing import Any

import numpy as np
import numpy.typing as npt

from cubelog.jit import njit
from cubelog.parsers._mavframe import DF_HEAD1, DF_HEAD2, MAGIC_V1, MAGIC_V2, _frame_shape, _x25

# the longest tlog record (8 + 10 + 255 + 2 + 13) plus the look-ahead at the next record's magic
TLOG_TAIL = 8 + 10 + 255 + 2 + 13 + 9 + 8
# the longest DataFlash record (255) plus the look-ahead at the next header, and an FMT row
DF_TAIL = 255 + 2 + 89 + 8

# scan status codes (``stats[3]``)
END = 0
FULL = 1  # the output arrays are full
GROUPS_FULL = 2  # the group table is full (tlog)
LIMIT = 3  # the window is done up to its limit

# a timestamp not known yet (records before the first valid stamp of the file)
NO_TIME = np.iinfo(np.int64).min


@njit(cache=True)
def scan_tlog_window(
    data: npt.NDArray[np.uint8],
    start: int,
    limit: int,
    base: int,
    crc_extra: npt.NDArray[np.int16],
    max_len: npt.NDArray[np.int16],
    out_off: npt.NDArray[np.int64],
    out_gid: npt.NDArray[np.int32],
    k0: int,
    ghead: npt.NDArray[np.int32],
    gmid: npt.NDArray[np.int32],
    gsrc: npt.NDArray[np.int32],
    gnext: npt.NDArray[np.int32],
    gcount: npt.NDArray[np.int64],
    gfirst: npt.NDArray[np.int64],
    stats: npt.NDArray[np.int64],
) -> int:
    """Frame the tlog records of one window.

    A record is an 8-byte big-endian µs timestamp and a MAVLink v1/v2 frame. A frame is good
    when its magic, length (at most the message's full payload), known message id and x25 CRC
    with CRC_EXTRA check. A structurally complete frame with a bad CRC or an unknown id that the
    next record's magic follows is counted in ``stats[0]`` and passed over; any other byte that
    does not start a good record is skipped (``stats[1]``); a record cut by the end of the file
    after a good one sets ``stats[2]``.

    Args:
        data: The window's bytes (``data[0]`` is file byte ``base``).
        start: Offset in the window to start at.
        limit: Scan records starting before this offset (the window's length when it ends at
            the end of the file).
        base: File offset of the window.
        crc_extra: CRC_EXTRA by message id, -1 for unknown ids.
        max_len: Full payload length by message id.
        out_off: Output, file offset of each good record (its timestamp), from ``k0`` on.
        out_gid: Output, the group (message id and source) of each good record.
        k0: Records already in the outputs.
        ghead: In/out, by message id the last group made for it (-1 none).
        gmid: In/out, message id of each group.
        gsrc: In/out, source (``sysid << 8 | compid``) of each group.
        gnext: In/out, the previous group of the same message id (-1 none).
        gcount: In/out, records of each group.
        gfirst: In/out, index of each group's first record.
        stats: In/out: [bad_frames, bytes_skipped, truncated, status, resume offset (in the
            window), synced, groups].

    Returns:
        Number of records in the outputs.
    """
    n = data.shape[0]
    cap = out_off.shape[0]
    gcap = gmid.shape[0]
    k = k0
    p: Any = start
    synced = stats[5] != 0
    ng = stats[6]
    while p < limit:
        if k >= cap:
            stats[3] = FULL
            stats[4] = p
            stats[5] = 1 if synced else 0
            stats[6] = ng
            return k
        if p + 8 >= n:
            if synced:
                stats[2] = 1
            else:
                stats[1] += n - p
            p = n
            break
        st, flen, mid, hlen = _frame_shape(data, p + 8, n)
        if st == 1:
            if synced:
                stats[2] = 1
                p = n
                break
        elif st == 2:
            q = p + 8
            if mid < crc_extra.shape[0] and crc_extra[mid] >= 0:
                plen = np.int64(data[q + 1])
                good = False
                if plen <= max_len[mid]:
                    end = q + hlen + plen
                    crc = _x25(data, q + 1, end, np.int64(crc_extra[mid]))
                    good = crc == (np.int64(data[end]) | (np.int64(data[end + 1]) << 8))
                if good:
                    if hlen == 10:
                        src = (np.int64(data[q + 5]) << 8) | np.int64(data[q + 6])
                    else:
                        src = (np.int64(data[q + 3]) << 8) | np.int64(data[q + 4])
                    g = ghead[mid]
                    while g >= 0 and gsrc[g] != src:
                        g = gnext[g]
                    if g < 0:
                        if ng >= gcap:
                            stats[3] = GROUPS_FULL
                            stats[4] = p
                            stats[5] = 1 if synced else 0
                            stats[6] = ng
                            return k
                        g = ng
                        ng += 1
                        gmid[g] = mid
                        gsrc[g] = src
                        gnext[g] = ghead[mid]
                        ghead[mid] = g
                        gcount[g] = 0
                        gfirst[g] = k
                    gcount[g] += 1
                    out_off[k] = base + p
                    out_gid[k] = g
                    k += 1
                    p = q + flen
                    synced = True
                    continue
            if synced:
                e = q + flen
                if e == n or (e + 8 < n and (data[e + 8] == MAGIC_V1 or data[e + 8] == MAGIC_V2)):
                    stats[0] += 1
                    p = e
                    continue
        synced = False
        stats[1] += 1
        p += 1
    stats[3] = END if p >= n else LIMIT
    stats[4] = p
    stats[5] = 1 if synced else 0
    stats[6] = ng
    return k


@njit(cache=True)
def _copy_ops(
    data: npt.NDArray[np.uint8],
    at: Any,
    avail: Any,
    r: Any,
    o0: Any,
    o1: Any,
    op_src: npt.NDArray[np.int64],
    op_size: npt.NDArray[np.int64],
    op_dst: npt.NDArray[np.int64],
    op_buf: npt.NDArray[np.int8],
    out: npt.NDArray[np.uint8],
    scratch: npt.NDArray[np.uint8],
) -> None:
    """Copy the fields ``o0 .. o1`` of row ``r`` from ``data[at:]`` (``avail`` bytes there;
    the bytes past them read as zero, as MAVLink v2 trims trailing zeros)."""
    for o in range(o0, o1):
        s = op_src[o]
        m = op_size[o]
        d = op_dst[o] + r * m
        buf = out if op_buf[o] == 0 else scratch
        if s + m <= avail:
            for j in range(m):
                buf[d + j] = data[at + s + j]
        else:
            for j in range(m):
                buf[d + j] = data[at + s + j] if s + j < avail else 0


@njit(cache=True)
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
    op_src: npt.NDArray[np.int64],
    op_size: npt.NDArray[np.int64],
    op_dst: npt.NDArray[np.int64],
    op_buf: npt.NDArray[np.int8],
    out: npt.NDArray[np.uint8],
    scratch: npt.NDArray[np.uint8],
    times: npt.NDArray[np.int64],
    tstate: npt.NDArray[np.int64],
    min_us: int,
    max_us: int,
) -> None:
    """Decode the records ``i0 .. i1`` (all inside this window) into their groups' columns.

    A record time outside ``[min_us, max_us)`` takes the previous good one (``NO_TIME`` before
    the first good one, for the caller to fill).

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
        op_src: Payload offset of each op's field.
        op_size: Bytes of each op's field.
        op_dst: Byte offset of each op's column in its buffer.
        op_buf: 0: ``out``, 1: ``scratch``.
        out: The kept columns.
        scratch: The scratch columns.
        times: Output, time in ns of each decoded row.
        tstate: In/out: [last good stamp µs (-1 none), records with a bad stamp, first good
            stamp µs (-1 none)].
    """
    last = tstate[0]
    for i in range(i0, i1):
        p = off[i] - base
        ts = np.int64(0)
        for b in range(8):
            ts = (ts << 8) | np.int64(data[p + b])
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
        r = g_row[g]
        times[t0 + r] = ts * 1000 if ts >= 0 else NO_TIME
        q = p + 8
        hlen = 10 if data[q] == MAGIC_V2 else 6
        _copy_ops(
            data,
            q + hlen,
            np.int64(data[q + 1]),
            r,
            g_op0[g],
            g_op1[g],
            op_src,
            op_size,
            op_dst,
            op_buf,
            out,
            scratch,
        )
        g_row[g] = r + 1
    tstate[0] = last


@njit(cache=True, inline="always")
def _le(data: npt.NDArray[np.uint8], s: Any, w: Any, n: Any) -> Any:
    """The ``w``-byte little-endian unsigned integer at ``data[s:]`` (as int64; bytes past
    ``n`` read as zero)."""
    v = np.int64(0)
    for b in range(w - 1, -1, -1):
        v = (v << 8) | (np.int64(data[s + b]) if s + b < n else np.int64(0))
    return v


@njit(cache=True)
def scan_dataflash_window(
    data: npt.NDArray[np.uint8],
    start: int,
    limit: int,
    base: int,
    lengths: npt.NDArray[np.int32],
    gens: npt.NDArray[np.int32],
    fmt_type: int,
    out_off: npt.NDArray[np.int64],
    out_type: npt.NDArray[np.uint8],
    out_gen: npt.NDArray[np.int32],
    k0: int,
    stats: npt.NDArray[np.int64],
) -> int:
    """Find the DataFlash records of one window.

    A record is ``A3 95 type`` plus ``lengths[type] - 3`` body bytes. The FMT record
    (``fmt_type``) sets ``lengths[body[0]] = body[1]`` and bumps ``gens[body[0]]`` so the caller
    can tell which definition a record belongs to. A record is only accepted when the next
    record's header (or the end of the file) follows it; any other byte is skipped.

    Args:
        data: The window's bytes (``data[0]`` is file byte ``base``).
        start: Offset in the window to start at.
        limit: Scan records starting before this offset.
        base: File offset of the window.
        lengths: In/out, record length by type (-1 unknown).
        gens: In/out, number of FMT records seen by type.
        fmt_type: Type id of FMT (128).
        out_off: Output, record file offsets, from ``k0`` on.
        out_type: Output, record types.
        out_gen: Output, definition generation of each record's type (FMT records: of the type
            they define, or -1).
        k0: Records already in the outputs.
        stats: In/out: [0, bytes_skipped, truncated, status, resume offset (in the window),
            synced].

    Returns:
        Number of records in the outputs.
    """
    n = data.shape[0]
    cap = out_off.shape[0]
    k = k0
    p: Any = start
    synced = stats[5] != 0
    while p < limit:
        if k >= cap:
            stats[3] = FULL
            stats[4] = p
            stats[5] = 1 if synced else 0
            return k
        if data[p] == DF_HEAD1 and (p + 1 >= n or data[p + 1] == DF_HEAD2):
            if p + 3 > n:
                if synced:
                    stats[2] = 1
                    p = n
                    break
            else:
                t = np.int64(data[p + 2])
                ln = np.int64(lengths[t])
                if ln >= 3:
                    e = p + ln
                    if e > n:
                        if synced:
                            stats[2] = 1
                            p = n
                            break
                    else:
                        ok = False
                        if e == n:
                            ok = True
                        elif e + 1 < n:
                            ok = data[e] == DF_HEAD1 and data[e + 1] == DF_HEAD2
                        else:
                            ok = data[e] == DF_HEAD1
                        if ok:
                            g: Any = gens[t]
                            if t == fmt_type:
                                g = -1
                                if ln >= 5:
                                    nt = np.int64(data[p + 3])
                                    nl = np.int64(data[p + 4])
                                    if nl >= 3:
                                        lengths[nt] = nl
                                        gens[nt] += 1
                                        g = gens[nt]
                            out_off[k] = base + p
                            out_type[k] = t
                            out_gen[k] = g
                            k += 1
                            p = e
                            synced = True
                            continue
        synced = False
        stats[1] += 1
        p += 1
    stats[3] = END if p >= n else LIMIT
    stats[4] = p
    stats[5] = 1 if synced else 0
    return k


@njit(cache=True)
def count_keys(
    types: npt.NDArray[np.uint8],
    gens: npt.NDArray[np.int32],
    type_base: npt.NDArray[np.int64],
    fmt_type: int,
    counts: npt.NDArray[np.int64],
    first: npt.NDArray[np.int64],
) -> None:
    """Records and first record of each (type, generation) key, ``type_base[type] + gen``
    (FMT records all count as generation 0)."""
    for i in range(types.shape[0]):
        t = types[i]
        key = type_base[t] + (0 if t == fmt_type else gens[i])
        if counts[key] == 0:
            first[key] = i
        counts[key] += 1


@njit(cache=True)
def decode_dataflash_window(
    data: npt.NDArray[np.uint8],
    base: int,
    off: npt.NDArray[np.int64],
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
    op_src: npt.NDArray[np.int64],
    op_size: npt.NDArray[np.int64],
    op_dst: npt.NDArray[np.int64],
    op_buf: npt.NDArray[np.int8],
    op_kind: npt.NDArray[np.int64],
    op_scale: npt.NDArray[np.float64],
    out: npt.NDArray[np.uint8],
    out_f8: npt.NDArray[np.float64],
    scratch: npt.NDArray[np.uint8],
    times: npt.NDArray[np.int64],
    tstate: npt.NDArray[np.int64],
    max_time_us: int,
) -> None:
    """Decode the DataFlash records ``i0 .. i1`` (all inside this window) into their columns.

    Each record's time is its group's time column (``g_tkind``: 0 none, 1 ``Q``/``q``, 2 ``I``,
    3 ``i``; times ``g_tscale`` µs), when it lies in ``[0, max_time_us // scale)``; else the
    previous record's (``NO_TIME`` before the first good one). ``op_kind`` 0 copies bytes;
    1 .. 4 read an int16, uint16, int32 or uint32 and write it times ``op_scale`` as float64
    into ``out_f8`` (``op_dst`` then counts float64 elements).

    Args:
        data: The window's bytes.
        base: File offset of the window.
        off: File offset of every record.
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
        g_tscale: By group, µs per unit of its time field.
        g_row: In/out, rows decoded so far by group.
        g_op0: By group, its first op.
        g_op1: By group, one past its last op.
        op_src: Record offset of each op's field.
        op_size: Bytes of each op's field (a copy).
        op_dst: Offset of each op's column in its buffer.
        op_buf: 0: ``out``, 1: ``scratch``.
        op_kind: 0: copy, 1 .. 4: scaled integer.
        op_scale: Scale of a scaled op.
        out: The kept columns.
        out_f8: ``out`` as float64.
        scratch: The scratch columns.
        times: Output, time in µs of each decoded row (``NO_TIME`` when not known yet).
        tstate: In/out: [last good time µs (-1 none), first good time µs (-1 none)].
    """
    n = data.shape[0]
    last = tstate[0]
    for i in range(i0, i1):
        t = types[i]
        g = key_group[type_base[t] + (0 if t == fmt_type else gens[i])]
        p = off[i] - base
        tv = np.int64(-1)
        if g >= 0:
            kind = g_tkind[g]
            if kind != 0:
                v = _le(data, p + g_tsrc[g], 8 if kind == 1 else 4, n)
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
        r = g_row[g]
        times[t0 + r] = tv if tv >= 0 else NO_TIME
        for o in range(g_op0[g], g_op1[g]):
            kind = op_kind[o]
            s = p + op_src[o]
            if kind == 0:
                m = op_size[o]
                d = op_dst[o] + r * m
                buf = out if op_buf[o] == 0 else scratch
                if s + m <= n:
                    for j in range(m):
                        buf[d + j] = data[s + j]
                else:  # an FMT record shorter than the FMT layout at the end of the file
                    for j in range(m):
                        buf[d + j] = data[s + j] if s + j < n else 0
                continue
            if kind <= 2:
                v = _le(data, s, 2, n)
                if kind == 1 and v >= 2**15:
                    v -= 2**16
            else:
                v = _le(data, s, 4, n)
                if kind == 3 and v >= 2**31:
                    v -= 2**32
            out_f8[op_dst[o] + r] = np.float64(v) * op_scale[o]
        g_row[g] = r + 1
    tstate[0] = last

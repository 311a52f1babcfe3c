"""Compiled windowed framing (the scan pass) for the MAVLink tlog and DataFlash readers.

A reader goes over its file twice in bounded windows (:class:`cubelog.parsers.base.FileWindows`),
so that neither the whole file nor a per-message-type copy of it is ever held in memory:

1. a scan pass frames the records of each window (for a tlog: magic, length, message id and x25
   CRC with CRC_EXTRA, and resynchronisation; for DataFlash: the record boundaries checked
   against the next header, with the FMT lengths as they are met) and keeps
   one small index entry per record (for a tlog its file offset and group, for DataFlash its
   offset in the window, type and definition generation);
2. once the number of records of each group is known, the columns are allocated, and a decode
   pass (:mod:`cubelog.parsers._mavcolumns`) reads the same windows again and copies each
   record's fields straight into its columns.

A window that does not end at the end of the file is only scanned up to ``limit`` (its length
minus the longest record and look-ahead), so every decision about a record is taken on bytes
that are all inside the window; the next window starts where the scan stopped. The result is
the same as one scan of the whole file.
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
def scan_dataflash_window(
    data: npt.NDArray[np.uint8],
    start: int,
    limit: int,
    lengths: npt.NDArray[np.int32],
    gens: npt.NDArray[np.int32],
    fmt_type: int,
    out_off: npt.NDArray[np.int32],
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
        lengths: In/out, record length by type (-1 unknown).
        gens: In/out, number of FMT records seen by type.
        fmt_type: Type id of FMT (128).
        out_off: Output, record offsets in the window, from ``k0`` on.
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
                            out_off[k] = p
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

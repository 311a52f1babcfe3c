"""Compiled framing kernels shared by the MAVLink tlog and ArduPilot DataFlash modules.

Everything here works on bytes held as one ``uint8`` array. The readers frame and decode their
files window by window with :mod:`cubelog.parsers._mavdecode`; :func:`scan_tlog` frames the
first kilobytes of a file for format detection (and the tests).

- :func:`scan_tlog`: records of an 8-byte big-endian µs timestamp plus a MAVLink v1/v2 frame,
  with magic, length, message id and x25 CRC (with CRC_EXTRA) checks and resynchronisation.
- :func:`gather_rows` / :func:`scatter_rows`: copy variable-position byte rows into (or out of)
  a dense matrix, for bulk decoding and bulk writing.
- :func:`pack_tlog_v2`: write many tlog records of one message id at once (the tlog writer).
"""

from __future__ import annotations

from typing import Any

import numpy as np
import numpy.typing as npt
from numba import njit

MAGIC_V1 = 0xFE
MAGIC_V2 = 0xFD
DF_HEAD1 = 0xA3
DF_HEAD2 = 0x95

# tlog scan status codes (``stats[3]``)
TLOG_END = 0
TLOG_FULL = 1


@njit(cache=True, inline="always")
def _x25_step(crc: int, b: int) -> int:
    tmp = (b ^ (crc & 0xFF)) & 0xFF
    tmp = (tmp ^ (tmp << 4)) & 0xFF
    return ((crc >> 8) ^ (tmp << 8) ^ (tmp << 3) ^ (tmp >> 4)) & 0xFFFF


def _x25_table() -> npt.NDArray[np.int64]:
    """``T[x]`` such that one x25 step is ``(crc >> 8) ^ T[(crc ^ byte) & 0xFF]``."""
    out = np.empty(256, np.int64)
    for x in range(256):
        t = (x ^ (x << 4)) & 0xFF
        out[x] = ((t << 8) ^ (t << 3) ^ (t >> 4)) & 0xFFFF
    return out


_X25_TABLE = _x25_table()


@njit(cache=True)
def _x25(data: npt.NDArray[np.uint8], start: Any, stop: Any, extra: Any) -> Any:
    tab = _X25_TABLE
    crc = np.int64(0xFFFF)
    for i in range(start, stop):
        crc = (crc >> 8) ^ tab[(crc ^ data[i]) & 0xFF]
    return (crc >> 8) ^ tab[(crc ^ extra) & 0xFF]


@njit(cache=True)
def _frame_shape(data: npt.NDArray[np.uint8], q: int, n: int) -> tuple[Any, Any, Any, Any]:
    """Shape of a MAVLink frame starting at ``q``.

    Returns (status, frame length, message id, header length); status 0 = no frame here,
    1 = a frame header whose frame runs past the end of the data, 2 = a complete frame.
    """
    if q >= n:
        return 0, 0, 0, 0
    magic = data[q]
    if magic == MAGIC_V2:
        if q + 10 > n:
            return 1, 0, 0, 10
        plen = np.int64(data[q + 1])
        incompat = np.int64(data[q + 2])
        if incompat & 0xFE:
            return 0, 0, 0, 0
        sig = 13 if incompat & 1 else 0
        mid = np.int64(data[q + 7]) | (np.int64(data[q + 8]) << 8) | (np.int64(data[q + 9]) << 16)
        flen = 10 + plen + 2 + sig
        if q + flen > n:
            return 1, flen, mid, 10
        return 2, flen, mid, 10
    if magic == MAGIC_V1:
        if q + 6 > n:
            return 1, 0, 0, 6
        plen = np.int64(data[q + 1])
        mid = np.int64(data[q + 5])
        flen = 6 + plen + 2
        if q + flen > n:
            return 1, flen, mid, 6
        return 2, flen, mid, 6
    return 0, 0, 0, 0


@njit(cache=True)
def _frame_good(
    data: npt.NDArray[np.uint8],
    q: int,
    flen: Any,
    mid: Any,
    hlen: Any,
    crc_extra: npt.NDArray[np.int16],
    max_len: npt.NDArray[np.int16],
) -> bool:
    if mid >= crc_extra.shape[0] or crc_extra[mid] < 0:
        return False
    plen = np.int64(data[q + 1])
    if plen > max_len[mid]:
        return False
    end = q + hlen + plen
    crc = _x25(data, q + 1, end, np.int64(crc_extra[mid]))
    got = np.int64(data[end]) | (np.int64(data[end + 1]) << 8)
    return crc == got


@njit(cache=True)
def scan_tlog(
    data: npt.NDArray[np.uint8],
    start: int,
    crc_extra: npt.NDArray[np.int16],
    max_len: npt.NDArray[np.int16],
    out_pos: npt.NDArray[np.int64],
    out_plen: npt.NDArray[np.int16],
    out_id: npt.NDArray[np.int32],
    out_src: npt.NDArray[np.int32],
    out_ts: npt.NDArray[np.int64],
    stats: npt.NDArray[np.int64],
) -> int:
    """Frame a tlog: find every record with a good frame.

    Args:
        data: The whole file.
        start: Byte offset to start at (0, or the resume offset after a full output buffer).
        crc_extra: CRC_EXTRA by message id, -1 for unknown ids.
        max_len: Full payload length by message id.
        out_pos: Output, payload start offset of each good frame.
        out_plen: Output, payload length on the wire.
        out_id: Output, message id.
        out_src: Output, ``sysid << 8 | compid``.
        out_ts: Output, the record timestamp (µs).
        stats: In/out: [bad_frames, bytes_skipped, truncated, status, resume offset, synced].

    Returns:
        Number of frames written to the outputs.
    """
    n = data.shape[0]
    cap = out_pos.shape[0]
    k = 0
    p: Any = start
    synced = stats[5] != 0
    while p < n:
        if k >= cap:
            stats[3] = TLOG_FULL
            stats[4] = p
            stats[5] = 1 if synced else 0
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
            if _frame_good(data, q, flen, mid, hlen, crc_extra, max_len):
                ts = np.int64(0)
                for i in range(8):
                    ts = (ts << 8) | np.int64(data[p + i])
                out_pos[k] = q + hlen
                out_plen[k] = data[q + 1]
                out_id[k] = mid
                if hlen == 10:
                    out_src[k] = (np.int64(data[q + 5]) << 8) | np.int64(data[q + 6])
                else:
                    out_src[k] = (np.int64(data[q + 3]) << 8) | np.int64(data[q + 4])
                out_ts[k] = ts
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
    stats[3] = TLOG_END
    stats[4] = p
    stats[5] = 1 if synced else 0
    return k


@njit(cache=True)
def gather_rows(
    data: npt.NDArray[np.uint8],
    starts: npt.NDArray[np.int64],
    lens: npt.NDArray[np.int64],
    out: npt.NDArray[np.uint8],
) -> None:
    """Copy ``data[starts[i]:starts[i] + lens[i]]`` into row ``i`` of ``out``.

    Bytes of a row past ``lens[i]`` are set to zero (MAVLink v2 payload truncation). ``lens[i]``
    is clipped to the row width.
    """
    width = out.shape[1]
    for i in range(starts.shape[0]):
        s = starts[i]
        m = lens[i]
        if m > width:
            m = width
        for j in range(m):
            out[i, j] = data[s + j]
        for j in range(m, width):
            out[i, j] = 0


@njit(cache=True)
def scatter_rows(
    rows: npt.NDArray[np.uint8],
    lens: npt.NDArray[np.int64],
    dest: npt.NDArray[np.int64],
    out: npt.NDArray[np.uint8],
) -> None:
    """Copy the first ``lens[i]`` bytes of row ``i`` of ``rows`` to ``out[dest[i]:]``."""
    for i in range(rows.shape[0]):
        d = dest[i]
        for j in range(lens[i]):
            out[d + j] = rows[i, j]


@njit(cache=True)
def pack_tlog_v2(
    rows: npt.NDArray[np.uint8],
    plen: npt.NDArray[np.int64],
    ts_us: npt.NDArray[np.int64],
    seq: npt.NDArray[np.int64],
    sysid: int,
    compid: int,
    msgid: int,
    crc_extra: int,
    dest: npt.NDArray[np.int64],
    out: npt.NDArray[np.uint8],
) -> None:
    """Write tlog records (8-byte big-endian µs + unsigned MAVLink v2 frame) of one message id.

    Row ``i`` of ``rows`` is the full payload; only its first ``plen[i]`` bytes are sent
    (MAVLink v2 trailing-zero truncation is decided by the caller). The record goes to
    ``out[dest[i]:]``, its length being ``8 + 10 + plen[i] + 2``.
    """
    for i in range(rows.shape[0]):
        d = dest[i]
        t = ts_us[i]
        for j in range(8):
            out[d + j] = (t >> (56 - 8 * j)) & 0xFF
        q = d + 8
        m = plen[i]
        out[q] = MAGIC_V2
        out[q + 1] = m
        out[q + 2] = 0
        out[q + 3] = 0
        out[q + 4] = seq[i] & 0xFF
        out[q + 5] = sysid
        out[q + 6] = compid
        out[q + 7] = msgid & 0xFF
        out[q + 8] = (msgid >> 8) & 0xFF
        out[q + 9] = (msgid >> 16) & 0xFF
        for j in range(m):
            out[q + 10 + j] = rows[i, j]
        crc = 0xFFFF
        for j in range(q + 1, q + 10 + m):
            crc = _x25_step(crc, out[j])
        crc = _x25_step(crc, crc_extra)
        out[q + 10 + m] = crc & 0xFF
        out[q + 11 + m] = (crc >> 8) & 0xFF

"""Compiled framing kernels shared by the MAVLink tlog and ArduPilot DataFlash modules.

Everything here works on bytes held as one ``uint8`` array. The readers frame their files window
by window with :mod:`cubelog.parsers._mavdecode` (which uses the frame helpers here,
:func:`_frame_shape` and :func:`_x25`) and decode them with :mod:`cubelog.parsers._mavcolumns`.

- :func:`gather_rows` / :func:`scatter_rows`: copy variable-position byte rows into (or out of)
  a dense matrix, for bulk decoding and bulk writing.
- :func:`pack_tlog_v2`: write many tlog records of one message id at once (the tlog writer).
"""

from __future__ import annotations

from typing import Any

import numpy as np
import numpy.typing as npt

from cubelog.jit import njit
from cubelog.parsers._bytes import load_u64

MAGIC_V1 = 0xFE
MAGIC_V2 = 0xFD
DF_HEAD1 = 0xA3
DF_HEAD2 = 0x95


def _x25_table() -> npt.NDArray[np.int64]:
    """``T[x]`` such that one x25 step is ``(crc >> 8) ^ T[(crc ^ byte) & 0xFF]``."""
    out = np.empty(256, np.int64)
    for x in range(256):
        t = (x ^ (x << 4)) & 0xFF
        out[x] = ((t << 8) ^ (t << 3) ^ (t >> 4)) & 0xFFFF
    return out


_X25_TABLE = _x25_table()


def _x25_slices() -> npt.NDArray[np.int64]:
    """Slicing-by-8 tables, flat: ``S[k * 256 + x]`` is the CRC of byte ``x`` followed by ``k``
    zero bytes, starting from 0. The CRC is linear, so eight bytes ``b0 .. b7`` from state
    ``c`` give ``XOR_j S[(7 - j) * 256 + d_j]`` with ``d = b ^ c`` (``c`` in the low two bytes):
    eight independent lookups where the byte loop chains eight."""
    t = np.empty((8, 256), np.int64)
    t[0] = _X25_TABLE
    for k in range(1, 8):
        t[k] = (t[k - 1] >> 8) ^ _X25_TABLE[t[k - 1] & 0xFF]
    return t.ravel()


_X25_SLICES = _x25_slices()


@njit(cache=True, error_model="numpy")
def _x25(data: npt.NDArray[np.uint8], start: Any, stop: Any, extra: Any) -> Any:
    """The MAVLink x25 CRC of ``data[start:stop]`` and then the byte ``extra`` (CRC_EXTRA)."""
    tab = _X25_SLICES
    crc = np.int64(0xFFFF)
    i = start
    while i + 8 <= stop:
        v = np.int64(load_u64(data, i)) ^ crc
        crc = (
            tab[1792 + (v & 0xFF)]
            ^ tab[1536 + ((v >> 8) & 0xFF)]
            ^ tab[1280 + ((v >> 16) & 0xFF)]
            ^ tab[1024 + ((v >> 24) & 0xFF)]
            ^ tab[768 + ((v >> 32) & 0xFF)]
            ^ tab[512 + ((v >> 40) & 0xFF)]
            ^ tab[256 + ((v >> 48) & 0xFF)]
            ^ tab[(v >> 56) & 0xFF]
        )
        i += 8
    for j in range(i, stop):
        crc = (crc >> 8) ^ tab[(crc ^ data[j]) & 0xFF]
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
        crc = _x25(out, q + 1, q + 10 + m, crc_extra)
        out[q + 10 + m] = crc & 0xFF
        out[q + 11 + m] = (crc >> 8) & 0xFF

"""What the start of a cut LZ4 frame decompresses to, to the last byte it holds.

A log cut short (a recording killed, a disk full) ends inside its last compressed chunk. The
``lz4`` library decodes a frame block by block and yields nothing of a block it does not hold
whole; a ROS 1 bag's chunk is one frame of a single block of up to 1 MiB (``roslz4`` writes
1 MiB blocks; a chunk is 768 KiB by default), so a cut chunk gave nothing at all. The bytes were
cut, not changed, so every sequence before the cut decodes to the chunk's own bytes: this module
decodes the frame (format: https://github.com/lz4/lz4/blob/dev/doc/lz4_Frame_format.md, blocks:
``lz4_Block_format.md``) sequence by sequence until its bytes run out.

Only for cut data: the checksums are not checked (the ones after the cut are missing), so bytes
that were changed would decode to other bytes without a word. The readers use it where the
frame is known to be cut and check the records that come out of it.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np
import numpy.typing as npt

from cubelog.jit import njit
from cubelog.parsers._bytes import load_u32, readonly

__all__ = ["lz4_frame_prefix"]

_i64: Callable[[Any], int] = np.int64  # type: ignore[assignment]
"""Signed 64-bit in the kernels (numba makes a float of signed and unsigned mixed)."""
MAGIC = 0x184D2204
HEADER_MIN = 7  # magic, FLG, BD, HC
MAX_RATIO = 256  # output bytes per input byte, at most (a match length byte adds 255)


@njit(cache=True, nogil=True)
def _length(src: npt.NDArray[np.uint8], ip: int, end: int, n: int) -> tuple[int, int]:
    """An LZ4 length: the token's 4 bits ``n``, and when they are 15, each byte after them
    added (a byte of 255 means another follows).

    Returns:
        (length, position after it); the length is -1 when the bytes run out first.
    """
    if n != 15:
        return n, ip
    while True:
        if ip >= end:
            return -1, ip
        b = _i64(src[ip])
        ip += 1
        n += b
        if b != 255:
            return n, ip


@njit(cache=True, nogil=True)
def _block(
    src: npt.NDArray[np.uint8], ip: int, end: int, out: npt.NDArray[np.uint8], o: int
) -> int:
    """Decode the sequences of one LZ4 block in ``src[ip:end]`` into ``out`` from ``o``.

    Stops where the bytes run out (inside a length, the literals, the offset), at a match
    offset that points before the output, or when ``out`` is full.

    Returns:
        The output position after the last byte decoded; negated (minus one) when the block is
        inconsistent (an offset before the start), so that the caller stops there.
    """
    cap = len(out)
    while ip < end and o < cap:
        token = _i64(src[ip])
        ip += 1
        lit, ip = _length(src, ip, end, token >> 4)
        if lit < 0:
            return o
        k = min(lit, end - ip, cap - o)
        for j in range(k):
            out[o + j] = src[ip + j]
        o += k
        ip += k
        if k < lit or ip + 2 > end:  # cut (or full) inside the literals, or no offset left
            return o
        off = _i64(src[ip]) | (_i64(src[ip + 1]) << 8)
        ip += 2
        if off == 0 or off > o:
            return -o - 1
        ml, ip = _length(src, ip, end, token & 15)
        if ml < 0:
            return o
        ml += 4
        k = min(ml, cap - o)
        for j in range(k):  # byte by byte: a match may overlap its own output
            out[o + j] = out[o - off + j]
        o += k
    return o


@njit(cache=True, nogil=True)
def _frame(src: npt.NDArray[np.uint8], out: npt.NDArray[np.uint8]) -> int:
    """Decode the LZ4 frame at the start of ``src`` into ``out`` as far as ``src`` holds it.

    Returns:
        Bytes decoded; -1 when ``src`` does not start with a frame header this can read (magic,
        version 01, no dictionary).
    """
    n = len(src)
    if n < HEADER_MIN or load_u32(src, 0) != MAGIC:
        return -1
    flg = _i64(src[4])
    if (flg >> 6) != 1 or flg & 1:  # another version, or a dictionary that is not here
        return -1
    block_checksum = 4 if (flg >> 4) & 1 else 0
    ip = 6 + (8 if (flg >> 3) & 1 else 0) + 1  # FLG, BD, [content size], HC
    o = 0
    while ip + 4 <= n and o < len(out):
        size = _i64(load_u32(src, ip))
        ip += 4
        if size == 0:  # end mark
            break
        stored = size >> 31
        size &= 0x7FFFFFFF
        end = min(ip + size, n)
        if stored:
            k = min(end - ip, len(out) - o)
            for j in range(k):
                out[o + j] = src[ip + j]
            o += k
        else:
            o = _block(src, ip, end, out, o)
            if o < 0:
                return -o - 1
        ip += size + block_checksum
    return o


def lz4_frame_prefix(data: bytes | memoryview, limit: int) -> bytes:
    """The bytes the start of a cut LZ4 frame decompresses to.

    Args:
        data: The frame's bytes, from its magic number to wherever it was cut.
        limit: Most bytes to return (the chunk's uncompressed size).

    Returns:
        What the frame's bytes decode to, at most ``limit`` bytes (the whole content when the
        frame is not cut).

    Raises:
        ValueError: When ``data`` does not start with an LZ4 frame header it can read.
    """
    # a sequence of n input bytes stands for at most ~255 n output bytes: never more memory
    # than the bytes at hand can fill, whatever size the damaged header claims
    out = np.empty(max(min(int(limit), MAX_RATIO * len(data) + 64), 0), dtype=np.uint8)
    got = int(_frame(readonly(data), out))
    if got < 0:
        raise ValueError("not the start of an LZ4 frame")
    return out[:got].tobytes()

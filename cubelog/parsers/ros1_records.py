"""ROS 1 bag (``#ROSBAG V2.0``) records: header fields, opcodes, connections, message lists.

Shared by the indexed reader, the recovery scan and the writer of :mod:`cubelog.parsers.ros1`.
"""

from __future__ import annotations

import struct
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import numpy.typing as npt

from cubelog.jit import njit
from cubelog.parsers import cdr, magic

MAGIC = magic.ROS1

METADATA_TOPIC = "/cubelog/metadata"
_OP_MSG, _OP_BAGHEADER, _OP_IDX, _OP_CHUNK, _OP_CHUNKINFO, _OP_CONN = 2, 3, 4, 5, 6, 7


def _fields(buf: bytes | memoryview) -> dict[str, bytes]:
    """Parse a record header (``u32 len, name=value`` fields).

    Raises:
        ValueError: When the header is malformed.
    """
    out: dict[str, bytes] = {}
    pos, n = 0, len(buf)
    while pos < n:
        if pos + 4 > n:
            raise ValueError("header field size cut")
        (size,) = struct.unpack_from("<I", buf, pos)
        pos += 4
        if pos + size > n:
            raise ValueError("header field too long")
        name, sep, value = bytes(buf[pos : pos + size]).partition(b"=")
        if not sep:
            raise ValueError("header field without '='")
        out[name.decode("latin-1")] = value
        pos += size
    return out


def _u32(h: dict[str, bytes], key: str) -> int:
    v = h[key]
    if len(v) != 4:
        raise ValueError(f"field {key} is not 4 bytes")
    return int(struct.unpack("<I", v)[0])


def _time(h: dict[str, bytes], key: str) -> int:
    v = h[key]
    if len(v) != 8:
        raise ValueError(f"field {key} is not 8 bytes")
    sec, nsec = struct.unpack("<II", v)
    return int(sec) * 1_000_000_000 + int(nsec)


@njit(cache=True, nogil=True)
def _locate(
    buf: npt.NDArray[np.uint8],
    offs: npt.NDArray[np.int64],
    hlen0: int,
    check_at: npt.NDArray[np.int64],
    expect: npt.NDArray[np.uint8],
    dstart: npt.NDArray[np.int64],
    dlen: npt.NDArray[np.int64],
) -> bool:
    """Check that each offset holds a record with a ``hlen0``-byte header whose bytes at
    ``check_at`` equal ``expect``, and write where its data starts and how long it is.

    Returns:
        False at the first record that does not fit (or runs past ``buf``).
    """
    n = len(buf)
    for i in range(len(offs)):
        o = offs[i]
        if o < 0 or o + 8 > n:
            return False
        h = np.int64(0)
        for b in range(4):
            h |= np.int64(buf[o + b]) << (8 * b)
        if h != hlen0 or o + 8 + h > n:
            return False
        for j in range(len(check_at)):
            if buf[o + 4 + check_at[j]] != expect[j]:
                return False
        d = np.int64(0)
        for b in range(4):
            d |= np.int64(buf[o + 4 + h + b]) << (8 * b)
        s = o + 8 + h
        if s + d > n:
            return False
        dstart[i] = s
        dlen[i] = d
    return True


def locate_messages(
    raw: bytes, offs: npt.NDArray[Any], conn_id: int
) -> tuple[npt.NDArray[np.uint8], npt.NDArray[np.int64], npt.NDArray[np.int64]] | None:
    """Where the payloads of the message records at indexed offsets of a chunk are.

    The first record's header is parsed (it must be a message of ``conn_id``); every other
    one must have a header of the same length with the same ``op`` and ``conn`` fields at the
    same place (one compiled pass).

    Args:
        raw: The decompressed chunk.
        offs: Record offsets in it (from the index).
        conn_id: The connection the index is for.

    Returns:
        (the chunk as uint8, payload starts, payload lengths), or None when the records at
        the offsets do not all look like message records of ``conn_id``.
    """
    buf = np.frombuffer(raw, dtype=np.uint8)
    offs = np.ascontiguousarray(offs, dtype=np.int64)
    empty = np.zeros(0, dtype=np.int64)
    if len(offs) == 0:
        return buf, empty, empty
    o0 = int(offs[0])
    if o0 < 0 or o0 + 8 > len(buf):
        return None
    (hlen0,) = struct.unpack_from("<I", raw, o0)
    if o0 + 8 + hlen0 > len(buf):
        return None
    head = bytes(raw[o0 + 4 : o0 + 4 + hlen0])
    try:
        h = _fields(head)
        if h.get("op") != bytes([_OP_MSG]) or _u32(h, "conn") != conn_id:
            return None
    except (ValueError, KeyError):
        return None
    at: list[int] = []
    for key, width in (("op", 1), ("conn", 4)):
        token = f"{key}=".encode()
        k = head.find(token)
        at.extend(range(k, k + len(token) + width))
    check_at = np.array(at, dtype=np.int64)
    expect = np.frombuffer(head, dtype=np.uint8)[check_at].copy()
    dstart = np.empty(len(offs), dtype=np.int64)
    dlen = np.empty(len(offs), dtype=np.int64)
    if not _locate(buf, offs, hlen0, check_at, expect, dstart, dlen):
        return None
    return buf, dstart, dlen


def _decompressor(name: str) -> Callable[[bytes], bytes]:
    from rosbags.rosbag1.reader import decompressors

    try:
        return decompressors[name]
    except KeyError:
        raise ValueError(f"compression {name!r} is not supported") from None


def _normalize_type(typ: str) -> str:
    from rosbags.typesys.msg import normalize_msgtype

    return str(normalize_msgtype(typ))


@dataclass
class _Conn:
    id: int
    topic: str
    msgtype: str
    msgdef: str
    callerid: str = ""


@dataclass
class _Msgs:
    """Messages of one connection: per-chunk times and payloads.

    ``parts`` holds, per chunk in order, either a list of payloads or an ``(n, size)`` uint8
    array of same-size messages; ``times`` holds the matching receive times.
    """

    times: list[np.ndarray] = field(default_factory=list)
    parts: list[list[bytes] | np.ndarray] = field(default_factory=list)
    total: int = 0
    """Messages the index announces (0: unknown)."""
    buf: np.ndarray | None = None
    """Same-size messages copied straight into one preallocated ``(total, size)`` array."""
    filled: int = 0
    sink: Any = None
    """A :class:`cubelog.parsers.cdr_columns.ColumnSink` holding every message, decoded."""

    def add(self, got: list[bytes] | np.ndarray, times: np.ndarray) -> None:
        """Append one chunk's messages and their receive times; same-size arrays go into the
        preallocated buffer, so that the topic is never held twice (parts and their
        concatenation)."""
        self.times.append(times)
        if isinstance(got, np.ndarray) and self.total:
            if self.buf is None and not self.parts:
                self.buf = np.empty((self.total, got.shape[1]), dtype=np.uint8)
            if (
                self.buf is not None
                and got.shape[1] == self.buf.shape[1]
                and self.filled + len(got) <= len(self.buf)
            ):
                self.buf[self.filled : self.filled + len(got)] = got
                self.filled += len(got)
                return
        self.flush()
        self.parts.append(got)

    def flush(self) -> None:
        """Move the buffer's rows into ``parts``."""
        if self.buf is not None:
            self.parts.append(self.buf[: self.filled])
            self.buf = None
            self.filled = 0

    @property
    def payloads(self) -> list[bytes]:
        """Every payload as bytes (slow for arrays; used by the scan and the tests)."""
        out: list[bytes] = []
        for p in self.parts:
            out.extend(cdr.as_payloads(p) if isinstance(p, np.ndarray) else p)
        return out

    def count(self) -> int:
        """Number of messages."""
        return sum(len(p) for p in self.parts)

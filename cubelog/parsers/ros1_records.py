"""ROS 1 bag (``#ROSBAG V2.0``) records: header fields, opcodes, connections, message lists.

Shared by the indexed reader, the recovery scan and the writer of :mod:`cubelog.parsers.ros1`.
"""

from __future__ import annotations

import struct
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from cubelog.parsers import cdr

MAGIC = b"#ROSBAG V2.0\n"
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

    def add(self, got: list[bytes] | np.ndarray) -> None:
        """Append one chunk's messages; same-size arrays go into the preallocated buffer, so
        that the topic is never held twice (parts and their concatenation)."""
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

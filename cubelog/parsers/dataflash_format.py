"""ArduPilot DataFlash (``.bin``) format constants shared by the reader and the writer.

The record header, the FMT record layout, the boot lead time of written logs, the format
characters with their numpy dtypes, counts and scales, and the records of one FMT definition and
its decoding plan (see :mod:`cubelog.parsers.dataflash`).
"""

from __future__ import annotations

import struct
from dataclasses import dataclass
from typing import Any

import numpy as np

HEADER = b"\xa3\x95"
FMT_TYPE = 128
FMT_LEN = 89
FMT_STRUCT = struct.Struct("<BB4s16s64s")
BOOT_LEAD_US = 1_000_000

# format char -> (numpy dtype, count, scale)
FORMAT_CHARS: dict[str, tuple[str, int, float | None]] = {
    "a": ("<i2", 32, None),
    "b": ("i1", 1, None),
    "B": ("u1", 1, None),
    "g": ("<f2", 1, None),
    "h": ("<i2", 1, None),
    "H": ("<u2", 1, None),
    "i": ("<i4", 1, None),
    "I": ("<u4", 1, None),
    "f": ("<f4", 1, None),
    "d": ("<f8", 1, None),
    "n": ("S4", 1, None),
    "N": ("S16", 1, None),
    "Z": ("S64", 1, None),
    "c": ("<i2", 1, 0.01),
    "C": ("<u2", 1, 0.01),
    "e": ("<i4", 1, 0.01),
    "E": ("<u4", 1, 0.01),
    "L": ("<i4", 1, 1e-7),
    "M": ("u1", 1, None),
    "q": ("<i8", 1, None),
    "Q": ("<u8", 1, None),
}


@dataclass(frozen=True)
class _Fmt:
    type: int
    length: int
    name: str
    format: str
    columns: tuple[str, ...]


@dataclass(frozen=True)
class _Plan:
    dtype: np.dtype[Any]
    time_field: str | None
    time_scale: int  # µs per unit of the time column


def _zstr(raw: bytes) -> str:
    return raw.split(b"\0", 1)[0].decode("utf-8", "replace")

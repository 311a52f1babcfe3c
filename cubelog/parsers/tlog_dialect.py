"""The MAVLink dialect a tlog is read and written with: pymavlink's ``ardupilotmega`` (v2).

:func:`dialect` turns pymavlink's generated message classes into decoding plans (one numpy
structured dtype per message id, columns, units, CRC_EXTRA and lengths); shared by the tlog
reader and writer (:mod:`cubelog.parsers.tlog`, :mod:`cubelog.parsers.tlog_write`).
"""

from __future__ import annotations

import os
import re
from dataclasses import dataclass
from functools import lru_cache
from typing import Any

import numpy as np
import numpy.typing as npt

META_PREFIX = "cubelog-meta "
_STRUCT_TO_NP = {
    "Q": "<u8",
    "q": "<i8",
    "I": "<u4",
    "i": "<i4",
    "H": "<u2",
    "h": "<i2",
    "B": "u1",
    "b": "i1",
    "f": "<f4",
    "d": "<f8",
    "c": "S1",
}


def _mavlink() -> Any:
    """pymavlink's ardupilotmega v2 dialect module (``MAVLINK20`` set before import)."""
    os.environ.setdefault("MAVLINK20", "1")
    from pymavlink.dialects.v20 import ardupilotmega

    return ardupilotmega


@dataclass(frozen=True)
class _MsgDef:
    """Decoding plan of one message id."""

    name: str
    size: int
    dtype: np.dtype[Any]
    columns: tuple[tuple[str, str, int], ...]  # (column, wire field, index or -1)
    chars: tuple[str, ...]
    units: dict[str, str]


@dataclass(frozen=True)
class _Dialect:
    crc_extra: npt.NDArray[np.int16]
    max_len: npt.NDArray[np.int16]
    defs: dict[int, _MsgDef]


def _msg_def(cls: Any) -> _MsgDef:
    fmt = cls.unpacker.format
    fmt = fmt.decode() if isinstance(fmt, bytes) else fmt
    tokens = re.findall(r"(\d*)([A-Za-z?])", fmt.lstrip("<"))
    fields: list[tuple[str, Any]] = []
    chars: list[str] = []
    kinds: dict[str, tuple[str, int]] = {}
    for fname, (count_s, code) in zip(cls.ordered_fieldnames, tokens, strict=True):
        count = int(count_s) if count_s else 1
        if code == "s":
            fields.append((fname, f"S{count}"))
            chars.append(fname)
            kinds[fname] = ("s", 1)
        elif code == "c":
            fields.append((fname, "S1"))
            chars.append(fname)
            kinds[fname] = ("s", 1)
        elif count > 1:
            fields.append((fname, (_STRUCT_TO_NP[code], (count,))))
            kinds[fname] = ("a", count)
        else:
            fields.append((fname, _STRUCT_TO_NP[code]))
            kinds[fname] = ("n", 1)
    dtype = np.dtype(fields)
    if dtype.itemsize != cls.unpacker.size:
        raise ValueError(f"{cls.msgname}: dtype size {dtype.itemsize} != {cls.unpacker.size}")
    cols: list[tuple[str, str, int]] = []
    units: dict[str, str] = {}
    field_units = getattr(cls, "fieldunits_by_name", {}) or {}
    for fname in cls.fieldnames:
        kind, count = kinds[fname]
        if kind == "s":
            continue
        unit = field_units.get(fname)
        if kind == "a":
            for i in range(count):
                cols.append((f"{fname}[{i}]", fname, i))
                if unit:
                    units[f"{fname}[{i}]"] = unit
        else:
            cols.append((fname, fname, -1))
            if unit:
                units[fname] = unit
    return _MsgDef(cls.msgname, int(cls.unpacker.size), dtype, tuple(cols), tuple(chars), units)


@lru_cache(maxsize=1)
def _dialect() -> _Dialect:
    mod = _mavlink()
    top = max(mod.mavlink_map) + 1
    crc_extra = np.full(top, -1, dtype=np.int16)
    max_len = np.zeros(top, dtype=np.int16)
    defs: dict[int, _MsgDef] = {}
    for mid, cls in mod.mavlink_map.items():
        crc_extra[mid] = cls.crc_extra
        max_len[mid] = cls.unpacker.size
        defs[mid] = _msg_def(cls)
    return _Dialect(crc_extra, max_len, defs)

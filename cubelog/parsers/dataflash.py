"""ArduPilot DataFlash binary logs (``.bin``): a compiled reader and a vectorised writer.

Format
    A DataFlash log is a sequence of records ``A3 95 type body``. FMT records (type 128) define
    each type: its 4-character name, record length (header included), format characters and
    column names. FMTU records give each type's unit and multiplier ids per column; UNIT and
    MULT records map those ids to unit labels and multipliers.

Reading
    :func:`cubelog.parsers._mavframe.scan_dataflash` finds every record boundary in one compiled
    pass, updating its per-type length table from FMT records as it meets them. A byte that does
    not start a known record that fits is skipped (``damage.bytes_skipped``); after a skip a
    record is only accepted when the next record (or the end of the file) follows it. A file
    that ends inside a record sets ``damage.truncated``. The records of each type are then
    copied into one matrix and viewed with one numpy structured dtype. Values are not scaled,
    except for the fixed-point format characters that define a scale themselves: ``c C e E``
    (× 0.01) and ``L`` (× 1e-7, degrees); those columns are float64. Units are the UNIT labels,
    prefixed by the MULT multiplier as pymavlink does (``µs``, ``mG``); columns scaled by their
    format keep the bare label.

    One :class:`~cubelog.table.Topic` per message name (``IMU``, ``ATT``, ``RCOU``); multi-instance
    messages keep their instance column (``I``) in the one topic. ``time_ns`` is ``TimeUS`` × 1000
    (µs since boot; ``TimeMS`` × 1e6 in very old logs): **boot-relative, not Unix time** — except
    in logs written by cubelog, whose ``CTIM`` record gives the Unix time of ``TimeUS = 0``: their
    times are shifted to Unix time, like cubelog's files in the other formats. Records without a
    time column take the time of the previous record in the file (records before the first timed
    record take the first time). ``meta.start_ns`` is the absolute (Unix) time of the log's first
    timestamp when it is known: from the first GPS record with a 3D fix (``GWk``/``GMS``, GPS
    time minus leap seconds) or from ``CTIM``; otherwise None. ``meta.metadata["dataflash.clock"]``
    holds ``boot_epoch_ns``, ``source`` (``gps``/``cubelog``) and ``time_base``
    (``boot``/``unix``). PARM records fill ``meta.params`` (last value wins), MSG records
    ``meta.text``. Char fields (``n N Z``)
    go to ``static`` when constant and are dropped otherwise; ``a`` arrays (int16[32]) become
    ``name[0]`` .. ``name[31]``.

Writing
    :func:`write` writes one custom message type per cubelog-schema topic (``CIMU``, ``CATT``,
    ``CPOS``, ``CSPT``, ``CTHR``, ``CSRC``, ``CSRM``, ``CWRN``, ``CDTH``, ``CCOM``, ``CTRU``)
    with ``TimeUS`` first and float64 (``d``) fields, proper FMT, UNIT, MULT and FMTU records,
    PARM records for ``meta.params`` and ``CMTA`` chunks for metadata texts;
    :func:`schema_topics` maps a log read back to the schema topics (absolute times).
"""

from __future__ import annotations

import struct
from collections.abc import Collection
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from cubelog.errors import LogFormatError
from cubelog.parsers import _mavframe as mf
from cubelog.parsers.base import (
    BytesReader,
    Damage,
    LogMeta,
    ParsedLog,
    Progress,
    check_times,
)
from cubelog.parsers.dataflash_format import BOOT_LEAD_US as BOOT_LEAD_US
from cubelog.parsers.dataflash_format import FMT_LEN as FMT_LEN
from cubelog.parsers.dataflash_format import FMT_STRUCT as FMT_STRUCT
from cubelog.parsers.dataflash_format import FMT_TYPE as FMT_TYPE
from cubelog.parsers.dataflash_format import FORMAT_CHARS as FORMAT_CHARS
from cubelog.parsers.dataflash_format import HEADER as HEADER
from cubelog.parsers.dataflash_write import _HEAD_FORMATS as _HEAD_FORMATS
from cubelog.parsers.dataflash_write import _UNIT_IDS as _UNIT_IDS
from cubelog.parsers.dataflash_write import MESSAGES as MESSAGES
from cubelog.parsers.dataflash_write import _fmt_len as _fmt_len
from cubelog.parsers.dataflash_write import _fmt_record as _fmt_record
from cubelog.parsers.dataflash_write import _fmtu_record as _fmtu_record
from cubelog.parsers.dataflash_write import _rec as _rec
from cubelog.parsers.dataflash_write import schema_topics, write
from cubelog.table import Topic

FORMAT = "dataflash"
_MAX_TIME_US = 2**53
_MAX_EPOCH_US = 4_102_444_800_000_000  # 2100-01-01
GPS_EPOCH_S = 315_964_800  # 1980-01-06 in Unix seconds

_HEADER_TYPES = frozenset({"FMT", "FMTU", "UNIT", "MULT", "PARM", "MSG", "CTIM", "CMTA"})
# for the export: message types whose repeated stamps are no damage (they borrow their times)
REPEATED_STAMPS_OK = _HEADER_TYPES
MULT_PREFIX = {0.0: "", 1.0: "", 1e-1: "d", 1e-2: "c", 1e-3: "m", 1e-6: "µ", 1e-9: "n"}


def detect(path: Path, head: bytes) -> bool:
    """Whether a file is a DataFlash log: it starts with an FMT record ``A3 95 80``.

    Args:
        path: The file (unused: detection is by content).
        head: The first bytes of the file.

    Returns:
        True for ``A3 95 80`` followed by a record length byte of at least 5.
    """
    return len(head) >= 5 and head[:3] == b"\xa3\x95\x80" and head[4] >= 5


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


def _plan(f: _Fmt) -> _Plan | str:
    """The structured dtype of a format, or why it cannot be decoded."""
    if len(f.columns) != len(f.format):
        return f"{len(f.format)} format chars but {len(f.columns)} columns"
    fields: list[tuple[str, Any]] = [("_hdr", "V3")]
    seen: set[str] = set()
    for ch, col in zip(f.format, f.columns, strict=True):
        spec = FORMAT_CHARS.get(ch)
        if spec is None:
            return f"unknown format char {ch!r}"
        if not col or col in seen or col == "_hdr":
            return f"bad or repeated column name {col!r}"
        seen.add(col)
        dt, count, _ = spec
        fields.append((col, (dt, (count,)) if count > 1 else dt))
    dtype = np.dtype(fields)
    if dtype.itemsize != f.length:
        return f"format {f.format} is {dtype.itemsize} bytes, FMT says {f.length}"
    time_field = None
    scale = 1
    if f.columns and f.columns[0] == "TimeUS" and f.format[0] in "QqIi":
        time_field = "TimeUS"
    elif f.columns and f.columns[0] == "TimeMS" and f.format[0] in "QqIi":
        time_field, scale = "TimeMS", 1000
    return _Plan(dtype, time_field, scale)


def _scan(
    data: npt.NDArray[np.uint8],
) -> tuple[npt.NDArray[np.int64], npt.NDArray[np.uint8], npt.NDArray[np.int32], int, bool, int]:
    """All record offsets, types and definition generations, plus skipped bytes and truncation."""
    n = int(data.shape[0])
    lengths = np.full(256, -1, np.int32)
    lengths[FMT_TYPE] = FMT_LEN
    gens = np.zeros(256, np.int32)
    stats = np.zeros(6, np.int64)
    stats[5] = 1
    offs: list[npt.NDArray[np.int64]] = []
    types: list[npt.NDArray[np.uint8]] = []
    gen_l: list[npt.NDArray[np.int32]] = []
    start = 0
    cap = max(1024, n // 24 + 16)
    while True:
        o = np.empty(cap, np.int64)
        t = np.empty(cap, np.uint8)
        g = np.empty(cap, np.int32)
        k = mf.scan_dataflash(data, start, lengths, gens, FMT_TYPE, o, t, g, stats)
        offs.append(o[:k])
        types.append(t[:k])
        gen_l.append(g[:k])
        if stats[3] == 0:
            break
        start = int(stats[4])
        cap = max(cap, (n - start) // 8 + 16)
    return (
        np.concatenate(offs),
        np.concatenate(types),
        np.concatenate(gen_l),
        int(stats[1]),
        bool(stats[2]),
        int(stats[4]),
    )


def _rows(data: npt.NDArray[np.uint8], offs: npt.NDArray[np.int64], width: int) -> np.ndarray:
    """Rows of ``width`` bytes at ``offs``, zero-padded where they would run past the end."""
    out = np.empty((offs.size, width), dtype=np.uint8)
    lens = np.minimum(np.int64(width), np.int64(data.size) - offs)
    mf.gather_rows(data, offs, np.maximum(lens, 0), out)
    return out


def _leap_seconds(week: int) -> int:
    if week >= 1930:  # 2017-01-01
        return 18
    if week >= 1851:  # 2015-07-01
        return 17
    if week >= 1695:  # 2012-07-01
        return 16
    return 15


class Reader(BytesReader):
    """Reads an ArduPilot DataFlash ``.bin`` log with compiled framing and bulk decoding.

    Args:
        path: The ``.bin`` file.
    """

    EXPECTED = "a DataFlash log"

    def read(
        self, topics: Collection[str] | None = None, progress: Progress | None = None
    ) -> ParsedLog:
        """Parse the whole log.

        Args:
            topics: Only decode these message names; the others are listed in ``undecoded``.
            progress: Called with (bytes done, total bytes).

        Returns:
            The topics, metadata and damage.

        Raises:
            LogFormatError: When the file holds no FMT record (not a DataFlash log).
        """
        if self._data is None:
            self.open()
        data = self._data
        assert data is not None
        total = int(data.size)
        if progress:
            progress(0, total)
        offs, types, gens, skipped, truncated, end = _scan(data)
        if progress:
            progress(total, total)
        fmt_idx = np.flatnonzero(types == FMT_TYPE)
        if fmt_idx.size == 0:
            raise LogFormatError(self.path, "no FMT record found, not a DataFlash log", 0)
        damage = Damage(bytes_skipped=skipped, truncated=truncated)
        if skipped:
            damage.warn(f"{skipped} byte(s) skipped while resynchronising on A3 95 headers")
        if truncated:
            damage.warn(
                f"the file ends inside a record at byte {end} (truncated); "
                "the incomplete last record was dropped"
            )
        try:
            return _decode(self.path, data, offs, types, gens, fmt_idx, topics, damage)
        except (
            ValueError,
            KeyError,
            IndexError,
            TypeError,
            OverflowError,
            MemoryError,
            struct.error,
        ) as exc:
            # a safety net: damaged input must never surface as a raw exception
            raise LogFormatError(self.path, f"cannot decode records: {exc!r}") from None


def _fmt_defs(
    data: npt.NDArray[np.uint8],
    offs: npt.NDArray[np.int64],
    gens: npt.NDArray[np.int32],
    fmt_idx: npt.NDArray[np.int64],
) -> dict[tuple[int, int], _Fmt]:
    """FMT definitions by (defined type, generation), as the scan kernel numbered them."""
    defs: dict[tuple[int, int], _Fmt] = {}
    rows = _rows(data, offs[fmt_idx], FMT_LEN)
    for raw, g in zip(rows, gens[fmt_idx].tolist(), strict=True):
        if g < 0:
            continue
        ftype, flen, name, fmt, cols = FMT_STRUCT.unpack(raw[3:].tobytes())
        columns = tuple(_zstr(cols).split(",")) if _zstr(cols) else ()
        defs[(ftype, g)] = _Fmt(ftype, flen, _zstr(name), _zstr(fmt), columns)
    return defs


def _decode(
    path: Path,
    data: npt.NDArray[np.uint8],
    offs: npt.NDArray[np.int64],
    types: npt.NDArray[np.uint8],
    gens: npt.NDArray[np.int32],
    fmt_idx: npt.NDArray[np.int64],
    wanted: Collection[str] | None,
    damage: Damage,
) -> ParsedLog:
    defs = _fmt_defs(data, offs, gens, fmt_idx)
    # FMT records are all decoded with the standard FMT layout (generation 0)
    defs[(FMT_TYPE, 0)] = _Fmt(
        FMT_TYPE, FMT_LEN, "FMT", "BBnNZ", ("Type", "Length", "Name", "Format", "Columns")
    )
    gens = np.where(types == FMT_TYPE, 0, gens)
    key = types.astype(np.int64) << 32 | gens.astype(np.int64)
    order = np.argsort(key, kind="stable")
    uniq, starts, counts = np.unique(key[order], return_index=True, return_counts=True)
    n_rec = int(offs.size)
    # group record indices by message (name, format, columns)
    groups: dict[tuple[str, str, tuple[str, ...], int], list[npt.NDArray[np.int64]]] = {}
    type_of: dict[tuple[str, str, tuple[str, ...], int], int] = {}
    for u, s, c in zip(uniq.tolist(), starts.tolist(), counts.tolist(), strict=True):
        t, g = u >> 32, u & 0xFFFFFFFF
        f = defs.get((t, g))
        idx = order[s : s + c]
        if f is None:
            damage.bad_frames += int(c)
            damage.warn(f"{c} record(s) of type {t} with no usable FMT definition skipped")
            continue
        k = (f.name, f.format, f.columns, f.length)
        groups.setdefault(k, []).append(idx)
        type_of[k] = t
    # decode every group (structured arrays), and the time column of each
    times_us = np.full(n_rec, -1, np.int64)
    decoded: list[tuple[str, str, int, npt.NDArray[np.int64], np.ndarray, _Fmt]] = []
    used_names: dict[str, int] = {}
    untimed: set[str] = set()
    for k, parts in groups.items():
        name, fmt, columns, length = k
        f = _Fmt(type_of[k], length, name, fmt, columns)
        idx = np.sort(np.concatenate(parts)) if len(parts) > 1 else parts[0]
        plan = _plan(f)
        if isinstance(plan, str):
            damage.bad_frames += int(idx.size)
            damage.warn(f"{name}: {idx.size} record(s) not decoded ({plan})")
            continue
        rec = _rows(data, offs[idx], length).view(plan.dtype).reshape(idx.size)
        if plan.time_field is not None:
            tv = rec[plan.time_field].astype(np.int64)
            # out-of-range stamps (damage) count as missing: they would overflow as ns
            times_us[idx] = np.where(
                (tv >= 0) & (tv < _MAX_TIME_US // plan.time_scale), tv * plan.time_scale, -1
            )
        else:
            untimed.add(name)
        n_same = used_names.get(name, 0)
        used_names[name] = n_same + 1
        tname = name if n_same == 0 else f"{name}~{n_same}"
        if n_same:
            damage.warn(f"{name}: redefined with another format; later records named {tname}")
        decoded.append((tname, name, int(idx[0]), idx, rec, f))
    times_ns = _fill_times(times_us) * 1000
    # a log written by cubelog (CTIM record) is given Unix time, like the other formats' files
    shift = 0
    for _, name, _, _, rec, _ in decoded:
        if name == "CTIM" and "EpochUS" in (rec.dtype.names or ()) and rec.size:
            epoch_us = int(rec["EpochUS"][0])
            if 0 <= epoch_us < _MAX_EPOCH_US:
                shift = epoch_us * 1000
            break
    if shift:
        times_ns += shift
    meta = LogMeta()
    units = _units(decoded)
    wanted_set = set(wanted) if wanted is not None else None
    decoded.sort(key=lambda x: x[2])
    result: dict[str, Topic] = {}
    undecoded: dict[str, tuple[str, int]] = {}
    boot_epoch: tuple[int, str] | None = None
    for tname, name, _, idx, rec, f in decoded:
        t_ns = times_ns[idx]
        fields = rec.dtype.names or ()
        if name == "PARM" and "Name" in fields and "Value" in fields:
            for pn, pv in zip(rec["Name"].tolist(), rec["Value"].tolist(), strict=True):
                meta.params[_zstr(pn)] = float(pv)
        elif name == "MSG" and "Message" in fields:
            for t, m in zip(t_ns.tolist(), rec["Message"].tolist(), strict=True):
                meta.text.append((int(t), "", _zstr(m)))
        elif name == "CMTA" and {"Key", "Seq", "Text"} <= set(fields):
            _metadata(rec, meta)
        elif name.startswith("GPS") and boot_epoch is None and not shift:
            try:
                boot_epoch = _gps_epoch(rec, t_ns)
            except (ValueError, OverflowError):  # damaged GPS fields
                boot_epoch = None
        if wanted_set is not None and tname not in wanted_set and name not in wanted_set:
            undecoded[tname] = (name, int(idx.size))
            continue
        topic = _topic(tname, name, t_ns, rec, f, units)
        quiet = name in _HEADER_TYPES or name in untimed
        # header records and untimed records take borrowed times: sort them silently
        result[tname] = check_times(topic, Damage() if quiet else damage)
    first = int(times_ns[0]) if n_rec else 0
    if shift:
        meta.start_ns = first
        meta.metadata["dataflash.clock"] = {
            "boot_epoch_ns": str(shift),
            "source": "cubelog",
            "time_base": "unix",
        }
    elif boot_epoch is not None:
        meta.start_ns = boot_epoch[0] + first
        meta.metadata["dataflash.clock"] = {
            "boot_epoch_ns": str(boot_epoch[0]),
            "source": boot_epoch[1],
            "time_base": "boot",
        }
    return ParsedLog(str(path), FORMAT, result, meta, damage, undecoded)


def _fill_times(t: npt.NDArray[np.int64]) -> npt.NDArray[np.int64]:
    """Forward-fill -1 entries with the previous valid entry (leading ones with the first)."""
    valid = t >= 0
    if not np.any(valid):
        return np.zeros_like(t)
    pos = np.where(valid, np.arange(t.size), 0)
    np.maximum.accumulate(pos, out=pos)
    out = t[pos]
    first = int(np.argmax(valid))
    out[:first] = t[first]
    return out


def _gps_epoch(rec: np.ndarray, t_ns: npt.NDArray[np.int64]) -> tuple[int, str] | None:
    names = rec.dtype.names or ()
    if not {"GWk", "GMS"} <= set(names):
        return None
    ok = (rec["GWk"] > 0) & (rec["GMS"] > 0)
    if "Status" in names:
        ok &= rec["Status"] >= 3
    if not np.any(ok):
        return None
    i = int(np.argmax(ok))
    week = int(rec["GWk"][i])
    unix_ns = (GPS_EPOCH_S + week * 604_800 - _leap_seconds(week)) * 1_000_000_000
    unix_ns += int(rec["GMS"][i]) * 1_000_000
    return unix_ns - int(t_ns[i]), "gps"


def _metadata(rec: np.ndarray, meta: LogMeta) -> None:
    parts: dict[str, list[tuple[int, bytes]]] = {}
    for k, s, txt in zip(
        rec["Key"].tolist(), rec["Seq"].tolist(), rec["Text"].tolist(), strict=True
    ):
        parts.setdefault(_zstr(k), []).append((int(s), bytes(txt)))
    for key, chunks in parts.items():
        chunks.sort(key=lambda x: x[0])
        body = b"".join(c for _, c in chunks).decode("utf-8", "replace")
        meta.metadata[key] = {"toml": body}


def _units(decoded: list[Any]) -> dict[int, dict[str, str]]:
    """Column units by message type id, from FMTU, UNIT and MULT records."""
    unit_lookup: dict[int, str] = {}
    mult_lookup: dict[int, float] = {}
    fmtu: list[tuple[int, str, str]] = []
    for _, name, _, _, rec, _ in decoded:
        names = set(rec.dtype.names or ())
        if name == "UNIT" and {"Id", "Label"} <= names:
            for i, lab in zip(rec["Id"].tolist(), rec["Label"].tolist(), strict=True):
                unit_lookup[int(i) & 0xFF] = _zstr(lab)
        elif name == "MULT" and {"Id", "Mult"} <= names:
            for i, m in zip(rec["Id"].tolist(), rec["Mult"].tolist(), strict=True):
                mult_lookup[int(i) & 0xFF] = float(f"{m:.7g}")
        elif name == "FMTU" and {"FmtType", "UnitIds"} <= names:
            mids = rec["MultIds"].tolist() if "MultIds" in names else [b""] * rec.size
            for t, u, m in zip(rec["FmtType"].tolist(), rec["UnitIds"].tolist(), mids, strict=True):
                fmtu.append((int(t), _zstr(u), _zstr(m)))
    out: dict[int, dict[str, str]] = {}
    by_type = {f.type: f for _, _, _, _, _, f in decoded}
    for t, uids, mids in fmtu:
        f = by_type.get(t)
        if f is None:
            continue
        units: dict[str, str] = {}
        for i, col in enumerate(f.columns):
            if i >= len(uids) or i >= len(f.format):
                break
            label = unit_lookup.get(ord(uids[i]), "")
            if not label:
                continue
            scaled = FORMAT_CHARS.get(f.format[i], ("", 1, None))[2] is not None
            if not scaled and i < len(mids) and ord(mids[i]) in mult_lookup:
                mult = mult_lookup[ord(mids[i])]
                prefix = MULT_PREFIX.get(mult)
                label = prefix + label if prefix is not None else f"{mult:.4g} {label}"
            units[col] = label
        out[t] = units
    return out


def _topic(
    tname: str,
    name: str,
    t_ns: npt.NDArray[np.int64],
    rec: np.ndarray,
    f: _Fmt,
    units: dict[int, dict[str, str]],
) -> Topic:
    cols: dict[str, np.ndarray] = {}
    static: dict[str, object] = {}
    tunits = units.get(f.type, {})
    out_units: dict[str, str] = {}
    for ch, col in zip(f.format, f.columns, strict=True):
        dt, count, scale = FORMAT_CHARS[ch]
        v = rec[col]
        if dt.startswith("S"):
            if v.size and bool(np.all(v == v[0])):
                static[col] = _zstr(bytes(v[0]))
            continue
        if count > 1:
            for i in range(count):
                cols[f"{col}[{i}]"] = np.ascontiguousarray(v[:, i])
                if col in tunits:
                    out_units[f"{col}[{i}]"] = tunits[col]
            continue
        cols[col] = v.astype(np.float64) * scale if scale is not None else np.ascontiguousarray(v)
        if col in tunits:
            out_units[col] = tunits[col]
    return Topic(tname, name, t_ns, cols, units=out_units, static=static)


__all__ = ["FORMAT", "Reader", "detect", "schema_topics", "write"]

"""ArduPilot DataFlash binary logs (``.bin``): a compiled reader and a vectorised writer.

Format
    A DataFlash log is a sequence of records ``A3 95 type body``. FMT records (type 128) define
    each type: its 4-character name, record length (header included), format characters and
    column names. FMTU records give each type's unit and multiplier ids per column; UNIT and
    MULT records map those ids to unit labels and multipliers.

Reading
    The file is read twice in bounded windows (:mod:`cubelog.parsers._mavdecode`), never held whole
    in memory. A compiled scan (:func:`cubelog.parsers._mavdecode.scan_dataflash_window`) finds
    every record boundary, updating its per-type length table from FMT records as it meets them. A
    byte that does not start a known record that fits is skipped (``damage.bytes_skipped``); after a
    skip a record is only accepted when the next record (or the end of the file) follows it. A file
    that ends inside a record sets ``damage.truncated``. With the columns allocated from the counts
    of each message, a compiled decode pass (:mod:`cubelog.parsers._mavcolumns`) then copies each
    record's fields straight into them. Values are not scaled, except for the fixed-point format
    characters that define a scale themselves: ``c C e E`` (× 0.01) and ``L`` (× 1e-7, degrees);
    those columns are float64. Units are the UNIT labels, prefixed by the MULT multiplier as
    pymavlink does (``µs``, ``mG``); columns scaled by their format keep the bare label.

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
from collections.abc import Callable, Collection, Mapping
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from cubelog.errors import LogFormatError
from cubelog.parsers import _mavcolumns as mc
from cubelog.parsers import _mavdecode as md
from cubelog.parsers.base import (
    Damage,
    FileWindows,
    LogMeta,
    ParsedLog,
    Progress,
    WindowReader,
    check_times,
)
from cubelog.parsers.dataflash_format import BOOT_LEAD_US as BOOT_LEAD_US
from cubelog.parsers.dataflash_format import FMT_LEN as FMT_LEN
from cubelog.parsers.dataflash_format import FMT_STRUCT as FMT_STRUCT
from cubelog.parsers.dataflash_format import FMT_TYPE as FMT_TYPE
from cubelog.parsers.dataflash_format import FORMAT_CHARS as FORMAT_CHARS
from cubelog.parsers.dataflash_format import HEADER as HEADER
from cubelog.parsers.dataflash_format import _Fmt, _Plan, _zstr
from cubelog.parsers.dataflash_index import Group, Ops, Scan, fmt_defs, plan_ops, scan_windows
from cubelog.parsers.dataflash_write import _HEAD_FORMATS as _HEAD_FORMATS
from cubelog.parsers.dataflash_write import _UNIT_IDS as _UNIT_IDS
from cubelog.parsers.dataflash_write import MESSAGES as MESSAGES
from cubelog.parsers.dataflash_write import _fmt_len as _fmt_len
from cubelog.parsers.dataflash_write import _fmt_record as _fmt_record
from cubelog.parsers.dataflash_write import _fmtu_record as _fmtu_record
from cubelog.parsers.dataflash_write import _rec as _rec
from cubelog.parsers.dataflash_write import schema_topics, write
from cubelog.parsers.magic import detect_dataflash as detect
from cubelog.parsers.pagealloc import without_hugepage_advice
from cubelog.table import Topic

FORMAT = "dataflash"
_MAX_TIME_US = 2**53
_MAX_EPOCH_US = 4_102_444_800_000_000  # 2100-01-01
GPS_EPOCH_S = 315_964_800  # 1980-01-06 in Unix seconds

_HEADER_TYPES = frozenset({"FMT", "FMTU", "UNIT", "MULT", "PARM", "MSG", "CTIM", "CMTA"})
# for the export: message types whose repeated stamps are no damage (they borrow their times)
REPEATED_STAMPS_OK = _HEADER_TYPES
# bytes the reader holds of the file at a time
WINDOW = 1 << 21
assert np.iinfo(np.int32).max >= WINDOW  # the scan keeps record offsets in a window as int32
MULT_PREFIX = {0.0: "", 1.0: "", 1e-1: "d", 1e-2: "c", 1e-3: "m", 1e-6: "µ", 1e-9: "n"}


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


def _leap_seconds(week: int) -> int:
    if week >= 1930:  # 2017-01-01
        return 18
    if week >= 1851:  # 2015-07-01
        return 17
    if week >= 1695:  # 2012-07-01
        return 16
    return 15


class Reader(WindowReader):
    """Reads an ArduPilot DataFlash ``.bin`` log in bounded windows with compiled framing and
    decoding.

    Args:
        path: The ``.bin`` file.
    """

    EXPECTED = "a DataFlash log"

    @without_hugepage_advice  # the columns' pages found without compaction stalls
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
        if self._size is None:
            self.open()
        with FileWindows(self.path, WINDOW) as fw:
            sc = scan_windows(fw, progress)
            if sc.fmt_gens.size == 0:
                raise LogFormatError(self.path, "no FMT record found, not a DataFlash log", 0)
            damage = Damage(bytes_skipped=sc.bytes_skipped, truncated=sc.truncated)
            if sc.bytes_skipped:
                damage.warn(
                    f"{sc.bytes_skipped} byte(s) skipped while resynchronising on A3 95 headers"
                )
            if sc.truncated:
                damage.warn(
                    f"the file ends inside a record at byte {sc.end} (truncated); "
                    "the incomplete last record was dropped"
                )
            try:
                return _decode(self.path, fw, sc, topics, damage)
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


# messages whose records fill the metadata (or give the clock): decoded even when not wanted
_META_NAMES = frozenset({"PARM", "MSG", "CMTA", "UNIT", "MULT", "FMTU", "CTIM"})
# the kinds of time field (``decode_dataflash_window``'s ``g_tkind``) and of scaled integers
_TIME_KINDS = {"Q": 1, "q": 1, "I": 2, "i": 3}


def _decode(
    path: Path,
    fw: FileWindows,
    sc: Scan,
    wanted: Collection[str] | None,
    damage: Damage,
) -> ParsedLog:
    defs = fmt_defs(sc)
    # FMT records are all decoded with the standard FMT layout (generation 0)
    defs[(FMT_TYPE, 0)] = _Fmt(
        FMT_TYPE, FMT_LEN, "FMT", "BBnNZ", ("Type", "Length", "Name", "Format", "Columns")
    )
    # one key per (type, generation): type_base[type] + generation
    span = sc.type_gens.astype(np.int64) + 1
    type_base = np.concatenate([[0], np.cumsum(span)[:-1]]).astype(np.int64)
    n_keys = int(span.sum())
    counts = np.zeros(n_keys, np.int64)
    first = np.zeros(n_keys, np.int64)
    md.count_keys(sc.types, sc.gens, type_base, FMT_TYPE, counts, first)
    # group the keys by message (name, format, columns, length)
    groups: dict[tuple[str, str, tuple[str, ...], int], list[int]] = {}
    type_of: dict[tuple[str, str, tuple[str, ...], int], int] = {}
    for key in np.flatnonzero(counts).tolist():
        t = int(np.searchsorted(type_base, key, side="right")) - 1
        g = key - int(type_base[t])
        c = int(counts[key])
        f = defs.get((t, g))
        if f is None:
            damage.bad_frames += c
            damage.warn(f"{c} record(s) of type {t} with no usable FMT definition skipped")
            continue
        k = (f.name, f.format, f.columns, f.length)
        groups.setdefault(k, []).append(key)
        type_of[k] = t
    key_group = np.full(n_keys, -1, np.int64)
    decoded: list[Group] = []
    used_names: dict[str, int] = {}
    untimed: set[str] = set()
    for k, keys in groups.items():
        name, fmt, columns, length = k
        f = _Fmt(type_of[k], length, name, fmt, columns)
        n = int(counts[keys].sum())
        plan = _plan(f)
        if isinstance(plan, str):
            damage.bad_frames += n
            damage.warn(f"{name}: {n} record(s) not decoded ({plan})")
            continue
        if plan.time_field is None:
            untimed.add(name)
        n_same = used_names.get(name, 0)
        used_names[name] = n_same + 1
        tname = name if n_same == 0 else f"{name}~{n_same}"
        if n_same:
            damage.warn(f"{name}: redefined with another format; later records named {tname}")
        key_group[keys] = len(decoded)
        decoded.append(Group(tname, name, int(first[keys].min()), n, f, plan, len(decoded)))
    wanted_set = set(wanted) if wanted is not None else None
    ops = Ops()
    ng = len(decoded)
    g_time = np.full(ng, -1, np.int64)
    g_tsrc = np.zeros(ng, np.int64)
    g_tkind = np.zeros(ng, np.int64)
    g_tscale = np.ones(ng, np.int64)
    g_op0 = np.zeros(ng, np.int64)
    g_op1 = np.zeros(ng, np.int64)
    rows = 0
    for grp in decoded:
        plan = grp.plan
        if plan.time_field is not None:
            tfields: Mapping[str, Any] = plan.dtype.fields or {}
            g_tsrc[grp.gid] = int(tfields[plan.time_field][1])
            g_tkind[grp.gid] = _TIME_KINDS[grp.fmt.format[0]]
            g_tscale[grp.gid] = plan.time_scale
        want = wanted_set is None or grp.tname in wanted_set or grp.name in wanted_set
        whole = grp.name in _META_NAMES or grp.name.startswith("GPS")
        if not want and not whole:
            continue
        grp.time_at = rows
        g_time[grp.gid] = rows
        rows += grp.count
        g_op0[grp.gid] = len(ops.src)
        plan_ops(grp, want, whole, ops)
        g_op1[grp.gid] = len(ops.src)
    cols = mc.make_columns(ops.ends[0])
    out = cols.f8
    scratch = np.empty(ops.ends[1], np.uint8)
    times = np.empty(rows, np.int64)
    g_row = np.zeros(ng, np.int64)
    tstate = np.array([-1, -1], np.int64)
    op_arrays = mc.make_op_table(ops.src, ops.size, ops.dst, ops.buf, ops.kind, ops.scale)
    wk = mc.make_work(ng, sc.windows)
    for base, i0, i1 in sc.windows:
        data = fw.read(base)
        mc.decode_dataflash_window(
            data, sc.off, sc.types, sc.gens, i0, i1, type_base, FMT_TYPE, key_group,
            g_time, g_tsrc, g_tkind, g_tscale, g_row, g_op0, g_op1, op_arrays, cols, scratch,
            times, tstate, _MAX_TIME_US, wk,
        )  # fmt: skip
    # the record index is not needed any more: free it before the topics are built
    sc.off, sc.types, sc.gens = np.empty(0, np.int32), np.empty(0, np.uint8), np.empty(0, np.int32)
    first_us = int(tstate[1])
    if first_us < 0:
        times[:] = 0
    else:
        times[times == mc.NO_TIME] = first_us
    times *= 1000
    bufs = (out.view(np.uint8), scratch)

    def view(grp: Group, key: str) -> np.ndarray:
        b, at, dt = grp.places[key]
        return bufs[b][at : at + grp.count * dt.itemsize].view(dt)

    recs = {grp.gid: view(grp, "") for grp in decoded if "" in grp.places}
    # a log written by cubelog (CTIM record) is given Unix time, like the other formats' files
    shift = 0
    for grp in decoded:
        rec = recs.get(grp.gid)
        if grp.name != "CTIM" or rec is None or not rec.size:
            continue
        if "EpochUS" in (rec.dtype.names or ()):
            epoch_us = int(rec["EpochUS"][0])
            if 0 <= epoch_us < _MAX_EPOCH_US:
                shift = epoch_us * 1000
            break
    if shift:
        times += shift
    meta = LogMeta()
    units = _units([(grp.name, recs.get(grp.gid), grp.fmt) for grp in decoded])
    decoded.sort(key=lambda x: x.first)
    result: dict[str, Topic] = {}
    undecoded: dict[str, tuple[str, int]] = {}
    boot_epoch: tuple[int, str] | None = None
    for grp in decoded:
        name = grp.name
        t_ns = times[grp.time_at : grp.time_at + grp.count] if grp.time_at >= 0 else times[:0]
        rec = recs.get(grp.gid)
        fields = rec.dtype.names or () if rec is not None else ()
        if rec is None:
            pass
        elif name == "PARM" and "Name" in fields and "Value" in fields:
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
        if wanted_set is not None and grp.tname not in wanted_set and name not in wanted_set:
            undecoded[grp.tname] = (name, grp.count)
            continue
        topic = _topic(grp, t_ns, view, units)
        quiet = name in _HEADER_TYPES or name in untimed
        # header records and untimed records take borrowed times: sort them silently
        result[grp.tname] = check_times(topic, Damage() if quiet else damage)
    first_ns = (max(first_us, 0)) * 1000 + shift
    if shift:
        meta.start_ns = first_ns
        meta.metadata["dataflash.clock"] = {
            "boot_epoch_ns": str(shift),
            "source": "cubelog",
            "time_base": "unix",
        }
    elif boot_epoch is not None:
        meta.start_ns = boot_epoch[0] + first_ns
        meta.metadata["dataflash.clock"] = {
            "boot_epoch_ns": str(boot_epoch[0]),
            "source": boot_epoch[1],
            "time_base": "boot",
        }
    return ParsedLog(str(path), FORMAT, result, meta, damage, undecoded)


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


def _units(decoded: list[tuple[str, np.ndarray | None, _Fmt]]) -> dict[int, dict[str, str]]:
    """Column units by message type id, from FMTU, UNIT and MULT records."""
    unit_lookup: dict[int, str] = {}
    mult_lookup: dict[int, float] = {}
    fmtu: list[tuple[int, str, str]] = []
    for name, rec, _ in decoded:
        if rec is None:
            continue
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
    by_type = {f.type: f for _, _, f in decoded}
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
    grp: Group,
    t_ns: npt.NDArray[np.int64],
    view: Callable[[Group, str], np.ndarray],
    units: dict[int, dict[str, str]],
) -> Topic:
    """The topic of a decoded group, from its columns (char fields become ``static`` when
    constant)."""
    f = grp.fmt
    cols: dict[str, np.ndarray] = {}
    static: dict[str, object] = {}
    tunits = units.get(f.type, {})
    out_units: dict[str, str] = {}
    for ch, col in zip(f.format, f.columns, strict=True):
        dt, count, _ = FORMAT_CHARS[ch]
        if dt.startswith("S"):
            v = view(grp, col)
            if v.size and bool(np.all(v == v[0])):
                static[col] = _zstr(bytes(v[0]))
            continue
        if count > 1:
            for i in range(count):
                cols[f"{col}[{i}]"] = view(grp, f"{col}[{i}]")
                if col in tunits:
                    out_units[f"{col}[{i}]"] = tunits[col]
            continue
        cols[col] = view(grp, col)
        if col in tunits:
            out_units[col] = tunits[col]
    return Topic(grp.tname, grp.name, t_ns, cols, units=out_units, static=static)


__all__ = ["FORMAT", "Reader", "detect", "schema_topics", "write"]

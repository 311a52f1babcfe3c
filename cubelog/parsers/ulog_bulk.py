"""ULog data records in bulk: pyulog's result without its per-record Python loop.

pyulog reads a ULog record by record in Python, although nearly all of a log is data records
(``D``) of a few fixed layouts. :func:`plan` walks the record framing
in one compiled pass (:func:`records`, which also tells the reader whether the last record is
cut) and, when the log is one pyulog reads plainly, gives
back the file without its data records: pyulog parses that (formats, subscriptions, info,
parameters, logged strings, dropouts) as it parses the whole file. :func:`fill` then gathers each
subscription's data records at once into pyulog's own record layout and builds pyulog's
``ULog.Data`` from them, and sets the timestamps pyulog gives changed parameters and dropouts
(the latest data timestamp before them). The result is pyulog's, value for value
(``tests/test_ulog.py`` compares both on every ULog in the test data, damaged ones included);
``python benchmarks/bench_parse.py 1000000 ulog`` times both (``speedup_ulog``).

Anything pyulog would read another way (appended data, a removed subscription, an unknown
record type, a subscription given twice, data before the definitions end, a format without a
timestamp) makes :func:`plan` return None: the reader then hands pyulog the whole file.
Used by :class:`cubelog.parsers.ulog.Reader`.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass
from typing import Any

import numpy as np
import numpy.typing as npt

from cubelog.jit import njit
from cubelog.parsers import _mavframe as mf

# the record types pyulog reads (B flag bits, F format, I info, M info multiple, P parameter,
# Q parameter default, A add subscription, D data, L logged string, C tagged string, S sync,
# O dropout); R (remove subscription) and anything else go through pyulog whole
KNOWN = b"BFIMPQADLCSO"
_SECTION_END = b"ALC"  # pyulog's definitions section ends at the first of these
_DEFINITIONS_ONLY = b"BF"  # pyulog reads these only before the section end
# reads of this process by path: "bulk" (data records gathered here), "whole" (pyulog read
# every record: no plan, or the stripped file did not parse as planned)
READS = {"bulk": 0, "whole": 0}


@njit(cache=True)
def walk_records(
    buf: npt.NDArray[np.uint8],
    start: int,
    offs: npt.NDArray[np.int64],
    sizes: npt.NDArray[np.int32],
    types: npt.NDArray[np.uint8],
) -> tuple[int, int]:
    """Follow the record framing (uint16 size, uint8 type, payload) from ``start``.

    Fills the header offset, payload size and type of each whole record while there is room
    (``offs`` of length 0: only count). Returns (number of whole records, offset where the
    walk stopped: the end of the last whole record).
    """
    n = buf.shape[0]
    pos = start
    k = 0
    cap = offs.shape[0]
    while pos + 3 <= n:
        size = int(buf[pos]) | (int(buf[pos + 1]) << 8)
        if pos + 3 + size > n:
            break
        if k < cap:
            offs[k] = pos
            sizes[k] = size
            types[k] = buf[pos + 2]
        k += 1
        pos += 3 + size
    return k, pos


@dataclass
class Records:
    """Every whole record of a ULog after its header: offset of its header, payload size and
    type, and where the walk stopped (the end of the last whole record)."""

    buf: npt.NDArray[np.uint8]
    offs: npt.NDArray[np.int64]
    sizes: npt.NDArray[np.int32]
    types: npt.NDArray[np.uint8]
    end: int

    @property
    def cut_short(self) -> bool:
        """Whether the last record runs past the end of the file."""
        return self.end != self.buf.shape[0]


def records(data: bytes) -> Records:
    """Walk the record framing of a ULog (:func:`walk_records`: a count, then the fill)."""
    buf = np.frombuffer(data, dtype=np.uint8)
    n, _ = walk_records(buf, 16, np.zeros(0, np.int64), np.zeros(0, np.int32), _NO_TYPES)
    offs = np.empty(n, np.int64)
    sizes = np.empty(n, np.int32)
    types = np.empty(n, np.uint8)
    _, end = walk_records(buf, 16, offs, sizes, types)
    return Records(buf, offs, sizes, types, int(end))


_NO_TYPES = np.zeros(0, np.uint8)


@dataclass
class Plan:
    """The records of a ULog pyulog reads plainly, where its definitions section ends, and the
    file without its data records."""

    rec: Records
    section: int  # index of the first record of pyulog's data section
    stripped: bytes  # the header and every record but the data records, in file order


def plan(data: bytes, rec: Records) -> Plan | None:
    """The bulk plan of a ULog, or None when pyulog should read the whole file.

    Args:
        data: The whole file (its 16-byte header checked by the caller).
        rec: Its records (:func:`records`).

    Returns:
        The plan, or None (see the module docstring for when).
    """
    offs, sizes, types = rec.offs, rec.sizes, rec.types
    if types.size == 0:
        return None
    kinds = np.bincount(types, minlength=256)
    known = np.zeros(256, bool)
    known[list(KNOWN)] = True
    if kinds[~known].any() or kinds[ord("D")] == 0:
        return None
    if kinds[ord("B")]:
        first_b = int(np.flatnonzero(types == ord("B"))[0])
        if kinds[ord("B")] > 1 or first_b != 0 or sizes[0] < 40:
            return None
        appended = struct.unpack_from("<3Q", data, int(offs[0]) + 3 + 16)
        if any(appended):
            return None
    ends = np.flatnonzero(np.isin(types, np.frombuffer(_SECTION_END, np.uint8)))
    is_data = types == ord("D")
    if ends.size == 0 or is_data[: ends[0]].any() or (sizes[is_data] < 2).any():
        return None
    section = int(ends[0])
    if np.isin(types[section:], np.frombuffer(_DEFINITIONS_ONLY, np.uint8)).any():
        return None  # pyulog's data loop skips these its own way (or searches a sync)
    adds = offs[types == ord("A")]
    ids = [int.from_bytes(data[o + 4 : o + 6], "little") for o in adds.tolist()]
    if len(set(ids)) != len(ids):
        return None
    keep = np.flatnonzero(~is_data)
    parts = [data[:16]]
    parts.extend(
        data[o : o + 3 + s] for o, s in zip(offs[keep].tolist(), sizes[keep].tolist(), strict=True)
    )
    return Plan(rec, section, b"".join(parts))


def fill(ulog: Any, p: Plan) -> list[str] | None:
    """Give ``ulog`` (pyulog, after parsing ``p.stripped``) the data of the data records.

    Builds one ``ULog.Data`` per subscription with data, as pyulog's own loop does (a record
    shorter than its layout, or longer than pyulog allows, is skipped and marks the file
    corrupt; a record of an id without a subscription too), and sets the timestamps of the
    changed parameters and dropouts.

    Args:
        ulog: The pyulog ``ULog`` that parsed ``p.stripped``.
        p: The plan.

    Returns:
        The lines pyulog would have printed, or None when the parse does not line up with the
        plan (the caller then reads the whole file with pyulog).
    """
    from pyulog import ULog

    buf, types, offs, sizes = p.rec.buf, p.rec.types, p.rec.offs, p.rec.sizes
    is_data = types == ord("D")
    d_off = offs[is_data]
    mid = buf[d_off + 3].astype(np.int32) | (buf[d_off + 4].astype(np.int32) << 8)
    size = sizes[is_data] - 2
    stamp = np.zeros(d_off.size, np.uint64)
    valid = np.zeros(d_off.size, bool)
    printed: list[str] = []
    header = ULog._MessageHeader()
    subs: dict[int, tuple[int, Any]] = {}  # msg id -> (offset of its A record, subscription)
    is_add = types == ord("A")
    for o, s in zip(offs[is_add].tolist(), sizes[is_add].tolist(), strict=True):
        payload = bytes(buf[o + 3 : o + 3 + s])
        try:
            sub = ULog._MessageAddLogged(payload, header, ulog._message_formats)
        except (IndexError, KeyError, ValueError, OverflowError):
            continue  # pyulog marked the file corrupt when it met this record
        except struct.error:
            return None  # pyulog stopped there (the stripped parse did not reach the end)
        if sub.timestamp_idx < 0 or sub.field_data[sub.timestamp_idx].type_str != "uint64_t":
            return None  # pyulog reads 8 bytes at the timestamp: its own loop decides
        subs[sub.msg_id] = (o, sub)
    order = np.argsort(mid, kind="stable")
    bounds = np.searchsorted(mid[order], np.arange(65537))
    data_list = []
    for msg_id in np.unique(mid).tolist():
        idx = order[bounds[msg_id] : bounds[msg_id + 1]]
        early = d_off[idx] < subs[msg_id][0] if msg_id in subs else np.ones(idx.size, bool)
        if early.any():  # pyulog's words, once per id
            printed.append(
                f"Warning: no subscription found for message id {msg_id}. Continuing,"
                " but file is most likely corrupt"
            )
            ulog._file_corrupt = True
            idx = idx[~early]
        if msg_id not in subs:
            continue
        sub = subs[msg_id][1]
        width = sub.dtype.itemsize
        ok = (size[idx] >= width) & (size[idx] <= sub.max_data_size)
        if not ok.all():
            ulog._file_corrupt = True
        idx = idx[ok]
        rows = np.empty((idx.size, width), np.uint8)
        mf.gather_rows(buf, d_off[idx] + 5, np.full(idx.size, width, np.int64), rows)
        t_off = sub.timestamp_offset
        stamp[idx] = rows[:, t_off : t_off + 8].copy().view("<u8").reshape(-1)
        valid[idx] = True
        if idx.size:
            sub.buffer = rows.reshape(-1)
            data_list.append(ULog.Data(sub))
    ulog._data_list.extend(data_list)
    ulog._data_list.sort(key=lambda ds: (ds.name, ds.multi_id))
    if not _stamp_events(ulog, p, d_off, np.where(valid, stamp, np.uint64(0))):
        return None
    return printed


def _stamp_events(
    ulog: Any, p: Plan, d_off: npt.NDArray[np.int64], stamp: npt.NDArray[np.uint64]
) -> bool:
    """Changed parameters and dropouts get pyulog's timestamp: the latest data timestamp before
    them (from the header's start). False when pyulog's lists do not match the records."""
    types, offs = p.rec.types, p.rec.offs
    late = np.arange(types.size) >= p.section
    param_off = offs[(types == ord("P")) & late]
    drop_off = offs[types == ord("O")]
    if len(ulog._changed_parameters) != param_off.size or len(ulog._dropouts) != drop_off.size:
        return False
    latest = np.maximum.accumulate(np.maximum(stamp, np.uint64(ulog._start_timestamp)))

    def before(at: npt.NDArray[np.int64]) -> list[int]:
        k = np.searchsorted(d_off, at) - 1
        start = int(ulog._start_timestamp)
        return [int(latest[i]) if i >= 0 else start for i in k.tolist()]

    ulog._changed_parameters = [
        (t, key, value)
        for t, (_, key, value) in zip(before(param_off), ulog._changed_parameters, strict=True)
    ]
    for t, dropout in zip(before(drop_off), ulog._dropouts, strict=True):
        dropout.timestamp = t
    return True

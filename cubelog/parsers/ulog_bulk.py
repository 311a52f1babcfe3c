"""ULog data records in bulk: pyulog's result without its per-record Python loop.

pyulog reads a ULog record by record in Python, although nearly all of a log is data records
(``D``) of a few fixed layouts. Here the file is read twice in bounded windows
(:class:`~cubelog.parsers.base.FileWindows`), never whole:

1. :func:`survey` walks the record framing in one compiled pass: it counts the data records of
   each message id and copies every other record (formats, subscriptions, info, parameters,
   logged strings, dropouts) into the file without its data records, ``Survey.stripped``.
   pyulog parses that as it would parse the whole file. :meth:`Survey.plain` says whether pyulog
   reads the log plainly.
2. :func:`fill` walks the data records again and copies each field of each record straight
   into its column (one allocation for all columns, every column contiguous and aligned), then
   builds pyulog's ``ULog.Data`` per subscription around those columns and sets the timestamps
   pyulog gives changed parameters and dropouts (the latest data timestamp before them).

So the reader holds the columns, one window and the small records, not the file and a copy of
its rows (unless it falls back to pyulog's own read of the whole file, below). The result is
pyulog's, value for value (``tests/test_ulog.py`` compares both on every ULog in the test data,
damaged ones included); ``python benchmarks/bench_parse.py 1000000 ulog`` times both
(``speedup_ulog``) and measures the peak memory (``rss_ratio_ulog``).

Anything pyulog would read another way (appended data, a removed subscription, an unknown
record type, a subscription given twice, data before the definitions end, a format without a
uint64 timestamp) makes :meth:`Survey.plain` false or :func:`fill` return None: the reader then
hands pyulog the whole file. Used by :class:`cubelog.parsers.ulog.Reader`.
"""

from __future__ import annotations

import struct
from collections.abc import Collection
from dataclasses import dataclass
from typing import Any

import numpy as np
import numpy.typing as npt

from cubelog.jit import njit
from cubelog.parsers.base import FileWindows, Progress, grow

# the record types pyulog reads (B flag bits, F format, I info, M info multiple, P parameter,
# Q parameter default, A add subscription, D data, L logged string, C tagged string, S sync,
# O dropout); R (remove subscription) and anything else go through pyulog whole
KNOWN = b"BFIMPQADLCSO"
WINDOW = 1 << 21  # bytes read at a time
TAIL = 3 + 0xFFFF  # the longest record: a window's look-ahead
KEPT = (1 << 10, 1 << 16)  # the first room for the records kept: (records, bytes); grown 2x
# reads of this process by path: "bulk" (data records gathered here), "whole" (pyulog read
# every record: not plain, or the stripped file did not parse as planned)
READS = {"bulk": 0, "whole": 0}

_D, _A, _L, _C, _B, _F, _P, _O = (ord(c) for c in "DALCBFPO")
# Survey kernel state (int64): records kept, bytes kept, offset of the first A/L/C record
# (pyulog's data section starts there; -1 before), and flags: a data record before it, a data
# record too short for its message id, a B or F record after it
_KEPT, _USED, _SECTION, _EARLY_DATA, _SHORT_DATA, _LATE_DEFS = range(6)


@njit(cache=True)
def _survey_window(
    buf: npt.NDArray[np.uint8],
    base: int,
    pos: int,
    limit: int,
    kinds: npt.NDArray[np.int64],
    counts: npt.NDArray[np.int64],
    offs: npt.NDArray[np.int64],
    sizes: npt.NDArray[np.int32],
    types: npt.NDArray[np.uint8],
    kept: npt.NDArray[np.uint8],
    st: npt.NDArray[np.int64],
) -> tuple[int, bool]:
    """Walk the records of ``buf`` (file offset ``base``) that start in ``[pos, limit)``.

    Counts the records of each type and the data records of each message id; every other
    record goes whole into ``kept`` (its file offset, size and type into ``offs``, ``sizes``,
    ``types``). Returns (where the walk stopped, whether it stopped because ``kept`` or the
    index is full: the caller grows them and goes on from there).
    """
    n = buf.shape[0]
    k = st[_KEPT]
    used = st[_USED]
    full = False
    while pos < limit and pos + 3 <= n:
        size = int(buf[pos]) | (int(buf[pos + 1]) << 8)
        if pos + 3 + size > n:
            break
        t = buf[pos + 2]
        if t == _D:
            if size < 2:
                st[_SHORT_DATA] = 1
            else:
                counts[int(buf[pos + 3]) | (int(buf[pos + 4]) << 8)] += 1
            if st[_SECTION] < 0:
                st[_EARLY_DATA] = 1
        else:
            if k == offs.shape[0] or used + 3 + size > kept.shape[0]:
                full = True
                break
            offs[k] = base + pos
            sizes[k] = size
            types[k] = t
            k += 1
            kept[used : used + 3 + size] = buf[pos : pos + 3 + size]
            used += 3 + size
            if st[_SECTION] < 0:
                if t in (_A, _L, _C):
                    st[_SECTION] = base + pos
            elif t in (_B, _F):
                st[_LATE_DEFS] = 1
        kinds[t] += 1
        pos += 3 + size
    st[_KEPT] = k
    st[_USED] = used
    return pos, full


@dataclass
class Survey:
    """What one walk of a ULog's record framing found (:func:`survey`).

    Attributes:
        size: The file's length in bytes.
        end: Where the walk stopped: the end of the last whole record.
        kinds: Records per type byte (256).
        counts: Data records per message id (65536).
        offs: File offset of each record that is not a data record, in file order.
        sizes: Its payload size.
        types: Its type byte.
        stripped: The 16-byte header and those records, in file order: the file without its
            data records.
        section: File offset of pyulog's data section (its first A, L or C record), or -1.
        early_data: A data record comes before that.
        short_data: A data record is too short for its message id.
        late_definitions: A B or F record comes after it.
    """

    size: int
    end: int
    kinds: npt.NDArray[np.int64]
    counts: npt.NDArray[np.int64]
    offs: npt.NDArray[np.int64]
    sizes: npt.NDArray[np.int32]
    types: npt.NDArray[np.uint8]
    stripped: bytes
    section: int
    early_data: bool
    short_data: bool
    late_definitions: bool

    @property
    def cut_short(self) -> bool:
        """Whether the last record runs past the end of the file."""
        return self.end != self.size

    def plain(self) -> bool:
        """Whether pyulog reads this log plainly: data records (only after the definitions,
        each long enough for its message id), no record type it reads another way, no
        appended data, every subscription given once."""
        kinds = self.kinds
        known = np.zeros(256, bool)
        known[list(KNOWN)] = True
        if kinds[~known].any() or kinds[_D] == 0 or self.section < 0:
            return False
        if self.early_data or self.short_data or self.late_definitions:
            return False  # pyulog's data loop skips B/F its own way (or searches a sync)
        if kinds[_B]:
            if kinds[_B] > 1 or self.types[0] != _B or self.offs[0] != 16 or self.sizes[0] < 40:
                return False
            if any(struct.unpack_from("<3Q", self.stripped, 16 + 3 + 16)):
                return False  # appended data
        ids = [int.from_bytes(self.stripped[p + 4 : p + 6], "little") for p in self.added()]
        return len(set(ids)) == len(ids)

    def added(self) -> list[int]:
        """Where each subscription (A) record starts in :attr:`stripped`."""
        at = np.cumsum(self.sizes.astype(np.int64) + 3) - (self.sizes + 3) + 16
        return at[self.types == _A].tolist()


def survey(fw: FileWindows, progress: Progress | None = None) -> Survey:
    """Walk the record framing of a ULog window by window (:func:`_survey_window`).

    Args:
        fw: The file's windows (its 16-byte header checked by the caller).
        progress: Called with (bytes done, total bytes).
    """
    kinds = np.zeros(256, np.int64)
    counts = np.zeros(65536, np.int64)
    st = np.zeros(6, np.int64)
    st[_SECTION] = -1
    index: list[npt.NDArray[Any]] = [np.empty(KEPT[0], t) for t in (np.int64, np.int32, np.uint8)]
    kept = np.empty(KEPT[1], np.uint8)
    head = bytes(fw.read(0)[:16])

    def frame(data: npt.NDArray[np.uint8], base: int, limit: int) -> tuple[int, bool]:
        nonlocal kept, index
        pos = 16 if base == 0 else 0
        while True:
            offs, sizes, types = index
            pos, full = _survey_window(
                data, base, pos, limit, kinds, counts, offs, sizes, types, kept, st
            )
            if not full:
                return pos, False
            k, used = int(st[_KEPT]), int(st[_USED])
            if k == index[0].shape[0]:
                index = [grow(a, k, 2 * k) for a in index]
            kept = grow(kept, used, 2 * used + TAIL)

    end = fw.scan(TAIL, frame, progress)
    k, used = int(st[_KEPT]), int(st[_USED])
    return Survey(
        size=fw.total,
        end=end,
        kinds=kinds,
        counts=counts,
        offs=index[0][:k].copy(),
        sizes=index[1][:k].copy(),
        types=index[2][:k].copy(),
        stripped=head + kept[:used].tobytes(),
        section=int(st[_SECTION]),
        early_data=bool(st[_EARLY_DATA]),
        short_data=bool(st[_SHORT_DATA]),
        late_definitions=bool(st[_LATE_DEFS]),
    )


# Gather kernel state (int64): changed parameters and dropouts stamped so far, and whether a
# data record was skipped as pyulog skips it (the file is then marked corrupt)
_PARAMS, _DROPS, _CORRUPT = range(3)
# what pyulog prints at the first record it cannot read in the data section, unless a data
# record marked the file corrupt before
_DATA_CORRUPTION = "File corruption detected while reading file data!"


@njit(cache=True)
def _gather_window(
    buf: npt.NDArray[np.uint8],
    base: int,
    pos: int,
    limit: int,
    section: int,
    sub_of: npt.NDArray[np.int32],
    added_at: npt.NDArray[np.int64],
    width: npt.NDArray[np.int64],
    max_size: npt.NDArray[np.int64],
    t_off: npt.NDArray[np.int64],
    cap: npt.NDArray[np.int64],
    fstart: npt.NDArray[np.int64],
    f_src: npt.NDArray[np.int64],
    f_dst: npt.NDArray[np.int64],
    f_size: npt.NDArray[np.int64],
    filled: npt.NDArray[np.int64],
    block: npt.NDArray[np.uint8],
    missing_at: npt.NDArray[np.int64],
    seen: npt.NDArray[np.int64],
    latest: npt.NDArray[np.uint64],
    param_t: npt.NDArray[np.uint64],
    drop_t: npt.NDArray[np.uint64],
    st: npt.NDArray[np.int64],
) -> int:
    """Copy the fields of the data records of ``buf`` that start in ``[pos, limit)`` into
    their columns in ``block``, as pyulog's loop keeps them.

    A data record of a message id without a subscription yet (``sub_of`` -1, or its A record
    at ``added_at`` later) is skipped and its first offset noted in ``missing_at`` (``seen``
    counts every data record per id, for the check against the survey); one shorter
    than its subscription's ``width`` or longer than its ``max_size`` is skipped. Subscription
    ``s`` has the fields ``fstart[s]:fstart[s + 1]``: each copies ``f_size`` bytes from
    ``f_src`` in the record to column ``f_dst`` + row × ``f_size``. ``latest`` is the running
    maximum of the data timestamps (uint64 at ``t_off``); each changed parameter (a P record
    after ``section``) and dropout (O) is given it. Returns where the walk stopped.
    """
    n = buf.shape[0]
    while pos < limit and pos + 3 <= n:
        size = int(buf[pos]) | (int(buf[pos + 1]) << 8)
        if pos + 3 + size > n:
            break
        t = buf[pos + 2]
        at = base + pos
        if t == _D and size >= 2:
            mid = int(buf[pos + 3]) | (int(buf[pos + 4]) << 8)
            seen[mid] += 1
            s = sub_of[mid]
            if s < 0 or added_at[mid] > at:
                if missing_at[mid] < 0:
                    missing_at[mid] = at
                st[_CORRUPT] = 1
            elif filled[s] >= cap[s]:
                pass  # more than the survey counted: the file changed (``seen`` tells the caller)
            elif size - 2 < width[s] or size - 2 > max_size[s]:
                st[_CORRUPT] = 1
            else:
                row = pos + 5
                i = filled[s]
                for j in range(fstart[s], fstart[s + 1]):
                    fs = f_size[j]
                    src = row + f_src[j]
                    dst = f_dst[j] + i * fs
                    for b in range(fs):
                        block[dst + b] = buf[src + b]
                filled[s] = i + 1
                q = row + t_off[s]
                stamp = np.uint64(0)
                for b in range(8):
                    stamp |= np.uint64(buf[q + b]) << np.uint64(8 * b)
                if stamp > latest[0]:
                    latest[0] = stamp
        elif t == _P and at > section:
            if st[_PARAMS] < param_t.shape[0]:
                param_t[st[_PARAMS]] = latest[0]
            st[_PARAMS] += 1
        elif t == _O:
            if st[_DROPS] < drop_t.shape[0]:
                drop_t[st[_DROPS]] = latest[0]
            st[_DROPS] += 1
        pos += 3 + size
    return pos


@dataclass
class _Layout:
    """Where each subscription's fields go: one block, one aligned region per column."""

    subs: list[Any]  # the pyulog subscriptions gathered, by their index in the kernel tables
    names: list[list[str]]  # the fields gathered per subscription, in pyulog's order
    regions: list[list[tuple[int, np.dtype[Any]]]]  # (start in the block, dtype) per field
    fstart: npt.NDArray[np.int64]
    f_src: npt.NDArray[np.int64]
    f_dst: npt.NDArray[np.int64]
    f_size: npt.NDArray[np.int64]
    nbytes: int


def _layout(subs: list[Any], caps: list[int], whole: list[bool]) -> _Layout:
    """Lay the columns out: per subscription (``caps`` rows at most) every field, or only its
    timestamp where not ``whole``; each column's region starts on an 8-byte boundary."""
    names: list[list[str]] = []
    regions: list[list[tuple[int, np.dtype[Any]]]] = []
    fstart, src, dst, fsize = [0], [], [], []
    at = 0
    for sub, cap, every in zip(subs, caps, whole, strict=True):
        fields = sub.dtype.names if every else ("timestamp",)
        names.append(list(fields))
        regs = []
        for name in fields:
            dtype, offset = sub.dtype.fields[name][:2]
            regs.append((at, dtype))
            src.append(offset)
            dst.append(at)
            fsize.append(dtype.itemsize)
            at += -(-cap * dtype.itemsize // 8) * 8
        regions.append(regs)
        fstart.append(len(src))

    def arr(x: list[int]) -> npt.NDArray[np.int64]:
        return np.array(x, np.int64)

    return _Layout(subs, names, regions, arr(fstart), arr(src), arr(dst), arr(fsize), at)


def fill(
    ulog: Any,
    sv: Survey,
    fw: FileWindows,
    said: str,
    wanted: Collection[str] | None = None,
    progress: Progress | None = None,
) -> list[str] | None:
    """Give ``ulog`` (pyulog, after parsing ``sv.stripped``) the data of the data records.

    Builds one ``ULog.Data`` per subscription with data, as pyulog's own loop does (a record
    shorter than its layout, or longer than pyulog allows, is skipped and marks the file
    corrupt; a record of an id without a subscription too), and sets the timestamps of the
    changed parameters and dropouts. Its ``data`` are contiguous columns.

    Args:
        ulog: The pyulog ``ULog`` that parsed ``sv.stripped``.
        sv: The survey of the file.
        fw: The file's windows.
        said: What pyulog printed while it parsed ``sv.stripped``.
        wanted: Gather every field only of the subscriptions named here (``name[multi_id]``
            or message name); the others get their timestamps alone. None: all.
        progress: Called with (bytes done, total bytes).

    Returns:
        The lines pyulog would have printed, or None when the parse does not line up with the
        survey, the file changed since the survey, or pyulog's words would depend on where
        its data records were (the caller then reads the whole file with pyulog).
    """
    from pyulog import ULog

    header = ULog._MessageHeader()
    sub_of = np.full(65536, -1, np.int32)
    added_at = np.zeros(65536, np.int64)
    subs: list[Any] = []
    is_add = sv.types == _A
    for p, at, size in zip(
        sv.added(), sv.offs[is_add].tolist(), sv.sizes[is_add].tolist(), strict=True
    ):
        payload = sv.stripped[p + 3 : p + 3 + size]
        try:
            sub = ULog._MessageAddLogged(payload, header, ulog._message_formats)
        except (IndexError, KeyError, ValueError, OverflowError):
            continue  # pyulog marked the file corrupt when it met this record
        except struct.error:
            return None  # pyulog stopped there (the stripped parse did not reach the end)
        if sub.timestamp_idx < 0 or sub.field_data[sub.timestamp_idx].type_str != "uint64_t":
            return None  # pyulog reads 8 bytes at the timestamp: its own loop decides
        if sub.timestamp_offset + 8 > sub.dtype.itemsize:
            return None
        if not sv.counts[sub.msg_id]:
            continue  # no data records: pyulog keeps no data for it
        sub_of[sub.msg_id] = len(subs)
        added_at[sub.msg_id] = at
        subs.append(sub)
    caps = [int(sv.counts[s.msg_id]) for s in subs]
    whole = [
        wanted is None or f"{s.message_name}[{s.multi_id}]" in wanted or s.message_name in wanted
        for s in subs
    ]
    lay = _layout(subs, caps, whole)
    block = np.empty(lay.nbytes, np.uint8)
    filled = np.zeros(len(subs), np.int64)
    missing_at = np.full(65536, -1, np.int64)
    seen = np.zeros(65536, np.int64)  # data records per message id, as the survey counts them
    latest = np.full(1, ulog._start_timestamp, np.uint64)
    late = sv.offs > sv.section
    param_t = np.zeros(int(((sv.types == _P) & late).sum()), np.uint64)
    drop_t = np.zeros(int((sv.types == _O).sum()), np.uint64)
    st = np.zeros(3, np.int64)

    def per_sub(get: Any) -> npt.NDArray[np.int64]:
        return np.array([get(s) for s in subs], np.int64)

    tables = (
        sub_of,
        added_at,
        per_sub(lambda s: s.dtype.itemsize),
        per_sub(lambda s: s.max_data_size),
        per_sub(lambda s: s.timestamp_offset),
        np.array(caps, np.int64),
        lay.fstart,
        lay.f_src,
        lay.f_dst,
        lay.f_size,
        filled,
        block,
        missing_at,
        seen,
        latest,
        param_t,
        drop_t,
        st,
    )

    def frame(data: npt.NDArray[np.uint8], base: int, limit: int) -> tuple[int, bool]:
        start = 16 if base == 0 else 0
        return _gather_window(data, base, start, limit, sv.section, *tables), False

    end = fw.scan(TAIL, frame, progress)
    if end != sv.end or not np.array_equal(seen, sv.counts):
        return None  # the file changed since the survey: pyulog reads it whole
    if st[_PARAMS] != len(ulog._changed_parameters) or st[_DROPS] != len(ulog._dropouts):
        return None
    if st[_CORRUPT] and _DATA_CORRUPTION in said:
        return None  # pyulog says it only when no data record marked the file corrupt first
    printed = []
    for mid in np.flatnonzero(missing_at >= 0)[np.argsort(missing_at[missing_at >= 0])]:
        printed.append(  # pyulog's words, once per id, in file order
            f"Warning: no subscription found for message id {int(mid)}. Continuing,"
            " but file is most likely corrupt"
        )
        ulog._missing_message_ids.add(int(mid))
    if st[_CORRUPT]:
        ulog._file_corrupt = True
    for k in reversed(range(len(subs))):  # pyulog's order: its subscriptions popped last first
        sub = subs[k]
        rows = int(filled[k])
        if not rows:
            continue
        sub.buffer = b""
        ds = ULog.Data(sub)  # pyulog's record of the subscription, its columns set below
        ds.data = {
            name: block[at : at + rows * dtype.itemsize].view(dtype)
            for name, (at, dtype) in zip(lay.names[k], lay.regions[k], strict=True)
        }
        ulog._data_list.append(ds)
    ulog._data_list.sort(key=lambda ds: (ds.name, ds.multi_id))
    ulog._changed_parameters = [
        (int(t), key, value)
        for t, (_, key, value) in zip(param_t.tolist(), ulog._changed_parameters, strict=True)
    ]
    for t, dropout in zip(drop_t.tolist(), ulog._dropouts, strict=True):
        dropout.timestamp = int(t)
    ulog._last_timestamp = int(latest[0])
    return printed

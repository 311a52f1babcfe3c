"""Bulk decoding of serialised ROS messages (CDR and ROS 1) to columns.

:func:`decode_auto` (what readers call) groups a topic's messages by shape, decodes each group
at once through a :class:`~cubelog.parsers.cdr_layout.Layout` (:func:`decode_array`) and the
rest one by one with rosbags (:func:`decode_each`); :func:`header_time_ns` turns the header
stamps into ``time_ns``. The column naming is that of :mod:`cubelog.parsers.cdr`.
"""

from __future__ import annotations

from collections.abc import MutableMapping, Sequence
from dataclasses import replace
from typing import Any

import numpy as np
import numpy.typing as npt

from cubelog.jit import njit
from cubelog.parsers._bytes import readonly
from cubelog.parsers.cdr_layout import (
    _BASE,
    _NAME,
    _PRIMITIVES,
    MAX_ARRAY_COLUMNS,
    Layout,
    _attr,
    layout_from_message,
)
from cubelog.table import LazyColumns

__all__ = [
    "CLOCK_MISMATCH_NS",
    "decode_array",
    "decode_auto",
    "decode_bulk",
    "decode_each",
    "header_time_ns",
]


@njit(cache=True, nogil=True)
def _rows_match(
    raw: npt.NDArray[np.uint8], idx: npt.NDArray[np.int64], expect: npt.NDArray[np.uint8]
) -> npt.NDArray[np.bool_]:
    """Per row: whether the bytes at ``idx`` equal ``expect`` (compiled; stops at a mismatch)."""
    out = np.ones(raw.shape[0], dtype=np.bool_)
    for i in range(raw.shape[0]):
        for j in range(len(idx)):
            if raw[i, idx[j]] != expect[j]:
                out[i] = False
                break
    return out


def decode_array(
    layout: Layout, raw: npt.NDArray[np.uint8], *, check: bool = True
) -> MutableMapping[str, np.ndarray] | None:
    """Decode messages given as one ``(n, layout.size)`` uint8 array (row = message).

    Args:
        layout: The layout.
        raw: C-contiguous uint8 array, one serialised message per row.
        check: Verify the constant bytes (skip when the caller already did).

    Returns:
        Column name to array (a :class:`cubelog.table.LazyColumns`: each column is copied out
        of the records when first used), or None when a row differs from the template in a
        constant byte (or the width is not ``layout.size``).
    """
    if raw.ndim != 2 or raw.shape[1] != layout.size:
        return None
    n = raw.shape[0]
    if check and len(layout.const_index) and n:
        expect = np.frombuffer(layout.template, dtype=np.uint8)[layout.const_index]
        if not (raw[:, layout.const_index] == expect).all():
            return None
    rec = np.ascontiguousarray(raw).view(layout.dtype).reshape(n)
    return LazyColumns(rec, list(layout.columns))


def decode_bulk(layout: Layout, payloads: Sequence[bytes]) -> dict[str, np.ndarray] | None:
    """Decode payloads that all have the layout's shape, vectorised.

    Args:
        layout: The layout (for example from the topic's first message).
        payloads: Serialised messages.

    Returns:
        Column name to array (one element per payload, dtype of the field), or None when a
        payload has another size or differs from the template in a constant byte (another
        frame id, string or sequence length): the caller then falls back to
        :func:`decode_each`.
    """
    n = len(payloads)
    if n == 0:
        return {name: np.zeros(0, dtype=layout.dtype[name]) for name in layout.columns}
    sizes = np.fromiter(map(len, payloads), dtype=np.int64, count=n)
    if np.any(sizes != layout.size):
        return None
    raw = np.frombuffer(b"".join(payloads), dtype=np.uint8).reshape(n, layout.size)
    cols = decode_array(layout, raw)
    return None if cols is None else dict(cols)


def layout_of_first(typestore: Any, msgtype: str, first: bytes, ros1: bool) -> Layout | None:
    deser = typestore.deserialize_ros1 if ros1 else typestore.deserialize_cdr
    try:
        msg = deser(first, msgtype)
    except Exception as exc:  # rosbags raises many types on bad input
        raise ValueError(f"{msgtype}: a message cannot be deserialised: {exc}") from None
    layout = layout_from_message(typestore, msgtype, msg, ros1=ros1)
    if layout is None or len(first) != layout.size:
        return None
    ci = layout.const_index
    if not np.array_equal(
        np.frombuffer(first, np.uint8)[ci], np.frombuffer(layout.template, np.uint8)[ci]
    ):
        return None
    # the original may have non-zero padding: accept it, padding is never compared
    return replace(layout, template=first)


def _merge(
    n: int,
    groups: list[tuple[npt.NDArray[np.intp], MutableMapping[str, np.ndarray], dict[str, object]]],
) -> tuple[MutableMapping[str, np.ndarray], dict[str, object]]:
    """Columns of message groups (row indices, columns, static) -> columns over all rows."""
    if len(groups) == 1 and len(groups[0][0]) == n:
        return groups[0][1], groups[0][2]
    keys: dict[str, list[np.dtype]] = {}
    for _idx, cols, _st in groups:
        for k, v in cols.items():
            keys.setdefault(k, []).append(v.dtype)
    out: dict[str, np.ndarray] = {}
    for k, dts in keys.items():
        if len(dts) == len(groups) and all(d == dts[0] for d in dts):
            col = np.empty(n, dtype=dts[0])
        else:
            col = np.full(n, np.nan, dtype=np.float64)
        for idx, cols, _st in groups:
            if k in cols:
                col[idx] = cols[k]
        out[k] = col
    static = dict(groups[0][2])
    for _idx, _cols, st in groups[1:]:
        static = {k: v for k, v in static.items() if k in st and st[k] == v}
    return out, static


def decode_auto(
    typestore: Any,
    msgtype: str,
    payloads: Sequence[bytes] | npt.NDArray[np.uint8],
    *,
    ros1: bool = False,
    max_groups: int = 16,
    bad: list[int] | None = None,
) -> tuple[MutableMapping[str, np.ndarray], dict[str, object], bool]:
    """Decode a topic's messages, in bulk wherever possible.

    The messages are split into groups of one shape each (the first undecoded message gives
    a layout; every message with its size and constant bytes joins its group), up to
    ``max_groups`` groups; each group is decoded with :func:`decode_array`, and whatever is
    left with :func:`decode_each`. The groups are merged back in message order: a column
    missing from some messages is NaN there (and float64); a static string that differs
    between groups is dropped.

    Args:
        typestore: A rosbags ``Typestore`` that knows ``msgtype``.
        msgtype: ROS message type name.
        payloads: Serialised messages, or an ``(n, size)`` uint8 array of same-size messages.
        ros1: ROS 1 serialisation instead of CDR.
        max_groups: Most shapes decoded in bulk.
        bad: When given, messages that cannot be deserialised are left out (the columns are
            shorter) and their indices appended here (sorted), instead of raising.

    Returns:
        (columns, static, bulk): ``bulk`` tells whether every message went the vectorised way.

    Raises:
        ValueError: When a message cannot be deserialised and ``bad`` is None.
    """
    n = len(payloads)
    failed: list[int] = []
    if n == 0:
        return {}, {}, True
    arr: npt.NDArray[np.uint8] | None = None
    plist: Sequence[bytes] = ()
    if isinstance(payloads, np.ndarray):
        arr = payloads
        sizes = np.full(n, arr.shape[1], dtype=np.int64)
    else:
        plist = payloads
        sizes = np.fromiter(map(len, plist), dtype=np.int64, count=n)
    remaining = np.arange(n, dtype=np.intp)
    groups: list[
        tuple[npt.NDArray[np.intp], MutableMapping[str, np.ndarray], dict[str, object]]
    ] = []
    attempts = 0
    while len(remaining) and len(groups) < max_groups and attempts < 2 * max_groups:
        attempts += 1
        i0 = int(remaining[0])
        first = arr[i0].tobytes() if arr is not None else bytes(plist[i0])
        try:
            layout = layout_of_first(typestore, msgtype, first, ros1)
        except ValueError:
            if bad is None:
                raise
            failed.append(i0)
            remaining = remaining[1:]
            continue
        if layout is None:
            break
        cand = remaining[sizes[remaining] == layout.size]
        if arr is not None:
            raw = arr if len(cand) == n else arr[cand]
        else:
            raw = np.frombuffer(
                b"".join([plist[i] for i in cand.tolist()]), dtype=np.uint8
            ).reshape(len(cand), layout.size)
        ci = layout.const_index
        if len(ci):
            expect = np.frombuffer(layout.template, dtype=np.uint8)[ci]
            if int(ci.max()) >= raw.shape[1]:  # cannot happen for a layout of this size
                break
            match = _rows_match(
                readonly(np.ascontiguousarray(raw)),
                np.ascontiguousarray(ci, np.int64),
                np.ascontiguousarray(expect),
            )
            if not match.all():
                raw = raw[match]
                cand = cand[match]
        cols = decode_array(layout, np.ascontiguousarray(raw), check=False)
        if cols is None:  # cannot happen: the rows match the template
            break
        groups.append((cand, cols, dict(layout.static)))
        if len(cand) == len(remaining):
            remaining = remaining[:0]
            break
        keep = np.ones(n, dtype=bool)
        keep[cand] = False
        remaining = remaining[keep[remaining]]
        if len(cand) == 1:  # one-off shapes: leave the rest to rosbags
            break
    bulk = len(remaining) == 0
    if len(remaining):
        rest = (
            [arr[i].tobytes() for i in remaining.tolist()]
            if arr is not None
            else [plist[i] for i in remaining.tolist()]
        )
        rest_bad: list[int] | None = [] if bad is not None else None
        cols, static = decode_each(typestore, msgtype, rest, ros1=ros1, bad=rest_bad)
        if rest_bad:
            failed.extend(remaining[rest_bad].tolist())
            keep = np.ones(len(remaining), dtype=bool)
            keep[rest_bad] = False
            remaining = remaining[keep]
        groups.append((remaining, cols, static))
    if failed:
        assert bad is not None
        bad.extend(sorted(failed))
        good = np.setdiff1d(np.arange(n, dtype=np.intp), np.array(failed, dtype=np.intp))
        groups = [(np.searchsorted(good, idx), c, s) for idx, c, s in groups]
        n = len(good)
    if not groups:
        return {}, {}, False
    columns, static = _merge(n, groups)
    return columns, static, bulk


def _flatten(
    typestore: Any,
    msgtype: str,
    msg: Any,
    prefix: str,
    nums: dict[str, Any],
    strs: dict[str, Any],
    dtypes: dict[str, str],
) -> None:
    for fname, (node, detail) in typestore.fielddefs[msgtype][1]:
        path = prefix + fname
        value = getattr(msg, _attr(fname))
        if node == _BASE:
            tname = detail[0]
            if tname in ("string", "wstring"):
                strs[path] = value
            elif tname in _PRIMITIVES:
                nums[path] = value
                dtypes[path] = _PRIMITIVES[tname]
        elif node == _NAME:
            _flatten(typestore, detail, value, path + ".", nums, strs, dtypes)
        else:
            (enode, edetail), _ = detail
            if enode == _BASE:
                tname = edetail[0]
                if tname in ("string", "wstring"):
                    strs[path] = tuple(value)
                elif tname in _PRIMITIVES and len(value) <= MAX_ARRAY_COLUMNS:
                    fmt = _PRIMITIVES[tname]
                    for i, v in enumerate(value):
                        key = f"{path}[{i}]"
                        nums[key] = v
                        dtypes[key] = fmt
            elif enode == _NAME:
                for i, item in enumerate(value):
                    _flatten(typestore, edetail, item, f"{path}[{i}].", nums, strs, dtypes)


def decode_each(
    typestore: Any,
    msgtype: str,
    payloads: Sequence[bytes],
    *,
    ros1: bool = False,
    bad: list[int] | None = None,
) -> tuple[dict[str, np.ndarray], dict[str, object]]:
    """Deserialise messages one by one with rosbags and flatten them to columns.

    Numeric leaves become columns by the naming convention. A column missing from some
    messages (sequences of varying length) is padded with NaN and becomes float64. Strings
    present and equal in every message go to ``static``; other strings are dropped.

    Args:
        typestore: A rosbags ``Typestore`` that knows ``msgtype``.
        msgtype: ROS message type name.
        payloads: Serialised messages.
        ros1: ROS 1 serialisation instead of CDR.
        bad: When given, messages that cannot be deserialised are left out (the columns are
            shorter) and their indices appended here, instead of raising.

    Returns:
        (columns, static).

    Raises:
        ValueError: When a payload cannot be deserialised and ``bad`` is None.
    """
    rows: list[dict[str, Any]] = []
    srows: list[dict[str, Any]] = []
    dtypes: dict[str, str] = {}
    deser = typestore.deserialize_ros1 if ros1 else typestore.deserialize_cdr
    for i, raw in enumerate(payloads):
        try:
            msg = deser(raw, msgtype)
        except Exception as exc:  # rosbags raises many types on bad input
            if bad is None:
                raise ValueError(f"{msgtype}: message {i} cannot be deserialised: {exc}") from None
            bad.append(i)
            continue
        nums: dict[str, Any] = {}
        strs: dict[str, Any] = {}
        _flatten(typestore, msgtype, msg, "", nums, strs, dtypes)
        rows.append(nums)
        srows.append(strs)
    n = len(rows)
    keys: dict[str, None] = {}
    for r in rows:
        for k in r:
            keys.setdefault(k, None)
    columns: dict[str, np.ndarray] = {}
    for k in keys:
        fmt = dtypes[k]
        if all(k in r for r in rows):
            columns[k] = np.array([r[k] for r in rows], dtype=fmt)
        else:
            columns[k] = np.array([r.get(k, np.nan) for r in rows], dtype=np.float64)
    static: dict[str, object] = {}
    if n:
        for k, v in srows[0].items():
            if all(k in s and s[k] == v for s in srows):
                static[k] = list(v) if isinstance(v, tuple) else v
    return columns, static


def header_time_ns(
    columns: MutableMapping[str, np.ndarray], log_time_ns: npt.ArrayLike, *, pop: bool = True
) -> npt.NDArray[np.int64]:
    """Message times: the header stamp where it is non-zero, else the log (receive) time.

    When the header stamps run on another clock than the log time (their median offset is over
    a minute, e.g. simulation time in a bag recorded on wall-clock time), the log time is used
    for every message so that all topics share one clock, and the stamps are kept as the int64
    column ``header.stamp`` (ns).

    Args:
        columns: Decoded columns; ``header.stamp.sec`` and ``header.stamp.nanosec`` are used
            when present (removed from ``columns`` when ``pop``).
        log_time_ns: Log time of each message, ns.
        pop: Remove the stamp columns from ``columns``.

    Returns:
        int64 ns per message.
    """
    log = np.asarray(log_time_ns, dtype=np.int64)
    sec_key, nsec_key = "header.stamp.sec", "header.stamp.nanosec"
    if sec_key not in columns or nsec_key not in columns:
        return log.copy()
    sec = np.asarray(columns[sec_key])
    nsec = np.asarray(columns[nsec_key])
    if pop:
        del columns[sec_key]
        del columns[nsec_key]
    with np.errstate(invalid="ignore"):
        ok = np.isfinite(sec) & np.isfinite(nsec) if sec.dtype.kind == "f" else None
    if ok is not None:
        sec = np.where(ok, sec, 0)
        nsec = np.where(ok, nsec, 0)
    # in place where possible: a long topic's time is built without a row of temporaries
    stamp = sec.astype(np.int64)
    stamp *= 1_000_000_000
    stamp += nsec.astype(np.int64, copy=False)
    del sec, nsec
    nonzero = stamp != 0
    both = nonzero & (log != 0) if len(log) == len(stamp) else np.zeros(0, bool)
    if both.any():
        diff = stamp - log
        if not both.all():
            diff = diff[both]
        offset = np.median(diff.astype(np.float64), overwrite_input=True)
        del diff
        if abs(offset) > CLOCK_MISMATCH_NS:
            columns["header.stamp"] = stamp
            return log.copy()
    np.copyto(stamp, log, where=~nonzero)
    return stamp


CLOCK_MISMATCH_NS = 60_000_000_000
"""Header stamps further than this from the log time (median) are taken as another clock."""

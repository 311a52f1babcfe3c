"""Bulk (vectorised) ROS message serialisation: CDR (ROS 2) and ROS 1, to and from columns.

Most ROS topics in a flight log carry messages of one fixed shape: the same frame id, the same
joint names, the same sequence lengths. Every message of such a topic then has the same size and
its numeric fields sit at the same byte offsets, so a whole topic can be decoded with one
``np.frombuffer`` over the joined payloads with a structured dtype (:func:`decode_bulk`) and
encoded by filling a structured array (:func:`encode_bulk`). A :class:`Layout` describes one
such shape; every layout is checked against rosbags' own serialiser when it is made. Messages
that do not fit one layout are decoded one by one with rosbags (:func:`decode_each`);
:func:`decode_auto` does both (bulk per shape, rosbags for the rest) and is what readers call.

Column naming (shared by every cubelog ROS reader):

- leaf field paths joined by ``.`` (``angular_velocity.x``, ``pose.position.z``);
- elements of fixed arrays and of sequences as ``field[i]`` (``orientation_covariance[8]``,
  ``position[1]``, ``transforms[0].transform.translation.x``);
- numeric columns keep the dtype of the ROS field (float64 stays float64, uint32 stays uint32);
  ``bool`` becomes numpy ``bool``;
- strings (and string arrays) are not columns: when constant over the topic they go to
  ``static`` under their path (``header.frame_id``, ``name``); varying strings are dropped;
- numeric arrays with more than :data:`MAX_ARRAY_COLUMNS` elements (images, point clouds) are
  dropped;
- the header stamp columns ``header.stamp.sec`` / ``header.stamp.nanosec`` (the same names for
  ROS 1 in rosbags) are turned into ``time_ns`` by :func:`header_time_ns`.

CDR (``ros1=False``): a 4-byte encapsulation header ``00 01 00 00`` (little endian), every
primitive aligned to its size relative to the byte after the header, strings as uint32 length
(including the NUL) plus bytes, sequences as uint32 count plus elements. ROS 1 (``ros1=True``):
no header, no alignment, strings without NUL.
"""

from __future__ import annotations

import keyword
import re
from collections.abc import Mapping, MutableMapping, Sequence
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np
import numpy.typing as npt
from numba import njit

from cubelog.table import LazyColumns, Topic

__all__ = [
    "MAX_ARRAY_COLUMNS",
    "Layout",
    "as_payloads",
    "decode_array",
    "decode_auto",
    "decode_bulk",
    "decode_each",
    "default_message",
    "encode_bulk",
    "header_time_ns",
    "layout_for_topic",
    "layout_from_message",
]

MAX_ARRAY_COLUMNS = 1024
"""Numeric arrays/sequences longer than this are not turned into columns (they are dropped)."""

CDR_HEADER = b"\x00\x01\x00\x00"

# rosbags node types (rosbags.interfaces.Nodetype): BASE=1, NAME=2, ARRAY=3, SEQUENCE=4
_BASE, _NAME, _ARRAY, _SEQUENCE = 1, 2, 3, 4

_PRIMITIVES: dict[str, str] = {
    "bool": "?",
    "byte": "u1",
    "char": "u1",
    "octet": "u1",
    "int8": "i1",
    "uint8": "u1",
    "int16": "<i2",
    "uint16": "<u2",
    "int32": "<i4",
    "uint32": "<u4",
    "int64": "<i8",
    "uint64": "<u8",
    "float32": "<f4",
    "float64": "<f8",
}

_INDEX_RE = re.compile(r"\[(\d+)\]")


@dataclass(frozen=True)
class Layout:
    """The fixed byte layout of one shape of serialised message.

    Attributes:
        msgtype: ROS message type, e.g. ``sensor_msgs/msg/Imu``.
        size: Bytes per message, including the 4-byte encapsulation header for CDR.
        dtype: Structured dtype, ``itemsize == size``, one field per numeric leaf column at its
            byte offset (names are the column names).
        columns: Column names, in field order.
        static: Constant strings and string arrays by field path (``header.frame_id``, ``name``).
        ros1: ROS 1 serialisation instead of CDR.
        template: One whole serialised message of this shape.
        const_index: Byte offsets that must equal ``template`` in every message of this shape
            (encapsulation header, string lengths and contents, sequence counts).
    """

    msgtype: str
    size: int
    dtype: np.dtype
    columns: list[str]
    static: dict[str, object]
    ros1: bool
    template: bytes
    const_index: npt.NDArray[np.intp] = field(
        default_factory=lambda: np.zeros(0, dtype=np.intp), repr=False
    )


def _attr(name: str) -> str:
    """The Python attribute rosbags uses for a field (keywords get a trailing ``_``)."""
    return name + "_" if keyword.iskeyword(name) else name


class _Unsupported(Exception):
    """A type that cannot be laid out flat (wstring, unknown primitive)."""


@dataclass
class _Walk:
    ros1: bool
    base: int  # bytes before the aligned data (4 for CDR, 0 for ROS 1)
    pos: int = 0  # relative to base
    names: list[str] = field(default_factory=list)
    formats: list[str] = field(default_factory=list)
    offsets: list[int] = field(default_factory=list)
    values: list[Any] = field(default_factory=list)
    const: list[tuple[int, int]] = field(default_factory=list)
    static: dict[str, object] = field(default_factory=dict)

    def align(self, n: int) -> None:
        if not self.ros1 and n > 1:
            self.pos = (self.pos + n - 1) & ~(n - 1)

    def add_const(self, length: int) -> None:
        self.const.append((self.base + self.pos, self.base + self.pos + length))
        self.pos += length

    def string(self, value: str) -> None:
        self.align(4)
        raw = value.encode()
        self.add_const(4 + len(raw) + (0 if self.ros1 else 1))

    def prims(self, name: str, fmt: str, values: Any, count: int | None) -> None:
        """One primitive (count None) or an array of count primitives."""
        size = np.dtype(fmt).itemsize
        self.align(size)
        if count is None:
            self.names.append(name)
            self.formats.append(fmt)
            self.offsets.append(self.base + self.pos)
            self.values.append(values)
            self.pos += size
            return
        if count <= MAX_ARRAY_COLUMNS:
            arr = np.asarray(values)
            for i in range(count):
                self.names.append(f"{name}[{i}]")
                self.formats.append(fmt)
                self.offsets.append(self.base + self.pos + i * size)
                self.values.append(arr[i])
        self.pos += count * size


def _prim_format(tname: str) -> str:
    fmt = _PRIMITIVES.get(tname)
    if fmt is None:
        raise _Unsupported(tname)
    return fmt


def _walk_message(typestore: Any, msgtype: str, msg: Any, prefix: str, w: _Walk) -> None:
    fields = typestore.fielddefs[msgtype][1]
    for fname, (node, detail) in fields:
        path = prefix + fname
        value = getattr(msg, _attr(fname))
        if node == _BASE:
            tname = detail[0]
            if tname == "string":
                w.string(value)
                w.static[path] = value
            else:
                w.prims(path, _prim_format(tname), value, None)
        elif node == _NAME:
            _walk_message(typestore, detail, value, path + ".", w)
        elif node in (_ARRAY, _SEQUENCE):
            (enode, edetail), length = detail
            if node == _SEQUENCE:
                length = len(value)
                w.align(4)
                w.add_const(4)
            elif len(value) != length:
                raise _Unsupported(f"{path}: array of {len(value)}, expected {length}")
            if enode == _BASE:
                tname = edetail[0]
                if tname == "string":
                    for item in value:
                        w.string(item)
                    w.static[path] = list(value)
                else:
                    if length == 0:
                        continue
                    w.prims(path, _prim_format(tname), value, length)
            elif enode == _NAME:
                for i, item in enumerate(value):
                    _walk_message(typestore, edetail, item, f"{path}[{i}].", w)
            else:
                raise _Unsupported(f"{path}: nested arrays")
        else:
            raise _Unsupported(f"{path}: node type {node}")


def _serialize(typestore: Any, msgtype: str, msg: Any, ros1: bool) -> bytes:
    if ros1:
        return bytes(typestore.serialize_ros1(msg, msgtype))
    return bytes(typestore.serialize_cdr(msg, msgtype))


def layout_from_message(
    typestore: Any, msgtype: str, msg: Any, *, ros1: bool = False
) -> Layout | None:
    """The layout of messages shaped like ``msg`` (same strings, same sequence lengths).

    The layout is checked against rosbags: ``msg`` is serialised with the typestore, its size
    must match the computed one and every numeric field read back through the structured dtype
    must equal the message's value.

    Args:
        typestore: A rosbags ``Typestore`` that knows ``msgtype``.
        msgtype: ROS message type name.
        msg: A rosbags message instance of that type.
        ros1: ROS 1 serialisation instead of CDR.

    Returns:
        The layout, or None when the type cannot be laid out flat (wstring, unknown types) or
        the computed layout disagrees with rosbags.
    """
    w = _Walk(ros1=ros1, base=0 if ros1 else 4)
    try:
        _walk_message(typestore, msgtype, msg, "", w)
        template = _serialize(typestore, msgtype, msg, ros1)
    except (_Unsupported, KeyError, TypeError, ValueError, AttributeError, OverflowError):
        return None
    size = w.base + w.pos
    if not ros1 and size == 4:
        return None
    if len(template) != size:
        return None
    dtype = np.dtype(
        {"names": w.names, "formats": w.formats, "offsets": w.offsets, "itemsize": size}
    )
    rec = np.frombuffer(template, dtype=dtype, count=1)[0]
    for name, fmt, val in zip(w.names, w.formats, w.values, strict=True):
        if np.asarray(val, dtype=fmt).tobytes() != np.asarray(rec[name], dtype=fmt).tobytes():
            return None
    ranges = ([(0, 2)] if not ros1 else []) + w.const
    const_index = (
        np.concatenate([np.arange(a, b, dtype=np.intp) for a, b in ranges])
        if ranges
        else np.zeros(0, dtype=np.intp)
    )
    return Layout(
        msgtype=msgtype,
        size=size,
        dtype=dtype,
        columns=list(w.names),
        static=dict(w.static),
        ros1=ros1,
        template=template,
        const_index=const_index,
    )


def default_message(
    typestore: Any,
    msgtype: str,
    seq_lengths: Mapping[str, int] | None = None,
    strings: Mapping[str, object] | None = None,
    prefix: str = "",
) -> Any:
    """A message of ``msgtype`` with zero numbers, empty strings and the given shapes.

    Args:
        typestore: A rosbags ``Typestore``.
        msgtype: ROS message type name.
        seq_lengths: Sequence length by field path (``effort`` -> 4, ``transforms`` -> 2,
            ``transforms[0].foo`` ...); sequences not listed are empty.
        strings: String (or list of strings) by field path; absent strings are ``""``.
        prefix: Path prefix of this (nested) message, used in recursion.

    Returns:
        A rosbags message instance.

    Raises:
        KeyError: When the type is not in the typestore.
    """
    seq_lengths = seq_lengths or {}
    strings = strings or {}
    fields = typestore.fielddefs[msgtype][1]
    kwargs: dict[str, Any] = {}
    for fname, (node, detail) in fields:
        path = prefix + fname
        if node == _BASE:
            tname = detail[0]
            if tname in ("string", "wstring"):
                kwargs[_attr(fname)] = str(strings.get(path, ""))
            elif tname == "bool":
                kwargs[_attr(fname)] = False
            elif tname.startswith("float"):
                kwargs[_attr(fname)] = 0.0
            else:
                kwargs[_attr(fname)] = 0
        elif node == _NAME:
            kwargs[_attr(fname)] = default_message(
                typestore, detail, seq_lengths, strings, path + "."
            )
        else:
            (enode, edetail), length = detail
            if enode == _BASE and edetail[0] in ("string", "wstring"):
                given = strings.get(path)
                items = [str(s) for s in given] if isinstance(given, list | tuple) else []
                n = length if node == _ARRAY else len(items)
                items = (items + [""] * n)[:n]
                kwargs[_attr(fname)] = items
                continue
            if node == _SEQUENCE:
                length = seq_lengths.get(path, 0)
            if enode == _BASE:
                kwargs[_attr(fname)] = np.zeros(length, dtype=_PRIMITIVES.get(edetail[0], "<f8"))
            else:
                kwargs[_attr(fname)] = [
                    default_message(typestore, edetail, seq_lengths, strings, f"{path}[{i}].")
                    for i in range(length)
                ]
    return typestore.types[msgtype](**kwargs)


def layout_for_topic(typestore: Any, topic: Topic, *, ros1: bool = False) -> Layout:
    """The layout for writing a :class:`~cubelog.table.Topic` as ROS messages.

    Sequence lengths come from the column names (``effort[3]`` makes ``effort`` 4 long; a
    sequence without columns is empty), strings from ``topic.static`` (by field path, e.g.
    ``name`` for JointState names) and ``header.frame_id`` from ``topic.frame_id``.

    Args:
        typestore: A rosbags ``Typestore`` that knows ``topic.type``.
        topic: The topic to write.
        ros1: ROS 1 serialisation instead of CDR.

    Returns:
        The layout; its columns include every column of the topic.

    Raises:
        ValueError: When the type is unknown, cannot be laid out flat, or the topic has
            columns that are not fields of the type.
    """
    if topic.type not in typestore.fielddefs:
        raise ValueError(f"{topic.name}: unknown message type {topic.type}")
    seq: dict[str, int] = {}
    for name in topic.columns:
        for m in _INDEX_RE.finditer(name):
            key = name[: m.start()]
            seq[key] = max(seq.get(key, 0), int(m.group(1)) + 1)
    strings: dict[str, object] = {}
    for key, value in topic.static.items():
        if isinstance(value, str):
            strings[key] = value
        elif isinstance(value, list | tuple) and all(isinstance(v, str) for v in value):
            strings[key] = list(value)
            seq[key] = max(seq.get(key, 0), len(value))
    if topic.frame_id:
        strings["header.frame_id"] = topic.frame_id
    msg = default_message(typestore, topic.type, seq, strings)
    layout = layout_from_message(typestore, topic.type, msg, ros1=ros1)
    if layout is None:
        raise ValueError(f"{topic.name}: type {topic.type} cannot be laid out flat")
    known = set(layout.columns)
    unknown = [c for c in topic.columns if c not in known]
    if unknown:
        raise ValueError(f"{topic.name}: columns {unknown[:5]} are not fields of {topic.type}")
    return layout


def encode_bulk(layout: Layout, topic: Topic) -> npt.NDArray[np.uint8]:
    """Serialise every row of a topic, all at once.

    Fields without a column keep the template's value (zero); the header stamp
    (``header.stamp.sec``/``nanosec``) is set from ``topic.time_ns``.

    Args:
        layout: From :func:`layout_for_topic` for this topic.
        topic: The topic.

    Returns:
        A C-contiguous ``(len(topic), layout.size)`` uint8 array: row ``i`` is message ``i``
        (``arr.tobytes()`` is all messages back to back; see :func:`as_payloads`).
    """
    n = len(topic)
    out = np.empty((n, layout.size), dtype=np.uint8)
    out[:] = np.frombuffer(layout.template, dtype=np.uint8)
    rec = out.view(layout.dtype).reshape(n)
    fields: Mapping[str, Any] = layout.dtype.fields or {}
    for name, col in topic.columns.items():
        rec[name] = col
    if "header.stamp.sec" in fields and "header.stamp.nanosec" in fields:
        t = np.asarray(topic.time_ns, dtype=np.int64)
        sec = t // 1_000_000_000
        rec["header.stamp.sec"] = sec
        rec["header.stamp.nanosec"] = t - sec * 1_000_000_000
    return out


def as_payloads(encoded: npt.NDArray[np.uint8]) -> list[bytes]:
    """Split the output of :func:`encode_bulk` into one ``bytes`` per message."""
    if len(encoded) == 0:
        return []
    raw = encoded.tobytes()
    size = encoded.shape[1]
    return [raw[i : i + size] for i in range(0, len(raw), size)]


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


def _layout_of_first(typestore: Any, msgtype: str, first: bytes, ros1: bool) -> Layout | None:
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
            layout = _layout_of_first(typestore, msgtype, first, ros1)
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
                np.ascontiguousarray(raw),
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
    stamp = sec.astype(np.int64) * 1_000_000_000 + nsec.astype(np.int64)
    nonzero = stamp != 0
    both = nonzero & (log != 0) if len(log) == len(stamp) else np.zeros(0, bool)
    if both.any():
        offset = np.median((stamp[both] - log[both]).astype(np.float64))
        if abs(offset) > CLOCK_MISMATCH_NS:
            columns["header.stamp"] = stamp
            return log.copy()
    return np.where(nonzero, stamp, log).astype(np.int64)


CLOCK_MISMATCH_NS = 60_000_000_000
"""Header stamps further than this from the log time (median) are taken as another clock."""

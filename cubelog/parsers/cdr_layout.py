"""Fixed byte layouts of ROS messages (CDR and ROS 1), and bulk encoding through them.

A :class:`Layout` describes one shape of serialised message: its size, the byte offset of each
numeric leaf (a structured dtype) and the bytes that must be constant (header, string lengths
and contents, sequence counts). Layouts are made from a message (:func:`layout_from_message`) or
from a topic's columns (:func:`layout_for_topic`) and are checked against rosbags' serialiser;
:func:`encode_bulk` fills one structured array for a whole topic. The serialisation rules and
the column naming are those of :mod:`cubelog.parsers.cdr`.
"""

from __future__ import annotations

import keyword
import re
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import numpy.typing as npt

from cubelog.table import Topic

__all__ = [
    "CDR_HEADER",
    "MAX_ARRAY_COLUMNS",
    "Layout",
    "as_payloads",
    "default_message",
    "encode_bulk",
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


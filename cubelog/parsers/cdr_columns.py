"""Fixed-layout ROS messages decoded straight into preallocated columns, batch by batch.

A reader that knows how many messages a topic has (MCAP statistics, a ROS 2 bag's row counts)
makes a :class:`ColumnSink` from the topic's first message and hands it the messages as
``(m, size)`` uint8 batches (one chunk, one group of pages): each batch is checked against the
layout (size and constant bytes, as :func:`cubelog.parsers.cdr.decode_auto` checks them) and its
fields are copied into the columns, so that the raw messages of a topic are never held whole
beside its columns. A batch that does not fit (another shape, more messages than announced)
makes :meth:`ColumnSink.add` return False: the reader then decodes that topic the general way
(:func:`cubelog.parsers.cdr.decode_auto`), and the result is the same. Fields that keep the
first message's value (covariances, most often) are checked and not copied, and their columns
written when first used (see :class:`ColumnSink`).
"""

from __future__ import annotations

import threading
from dataclasses import dataclass
from typing import Any

import numpy as np
import numpy.typing as npt

from cubelog.jit import njit
from cubelog.parsers._bytes import load_u32, load_u64, readonly
from cubelog.parsers.cdr_decode import _rows_match, layout_of_first
from cubelog.parsers.cdr_layout import Layout
from cubelog.parsers.parallel import pair
from cubelog.table import LazyColumns

__all__ = ["ColumnSink", "start_sink"]

_HALVES_MIN = 8192  # messages: fewer are decoded in one pass


FITS = 0
""":func:`_fill` wrote every row."""
OTHER_LAYOUT = 1
""":func:`_fill`: a message runs past the bytes or differs from the template in a constant byte
(nothing of the batch may be used)."""
NOT_CONSTANT = 2
""":func:`_fill`: a field held as constant differs from the template (see :class:`ColumnSink`)."""


@njit(cache=True, nogil=True)
def _fill(
    data: npt.NDArray[np.uint8],
    pos: npt.NDArray[np.int64],
    size: int,
    w_off: npt.NDArray[np.int64],
    w_mask: npt.NDArray[np.uint64],
    w_val: npt.NDArray[np.uint64],
    c_off: npt.NDArray[np.int64],
    c_mask: npt.NDArray[np.uint64],
    c_val: npt.NDArray[np.uint64],
    src_off: npt.NDArray[np.int64],
    fsize: npt.NDArray[np.int64],
    dst_off: npt.NDArray[np.int64],
    out: npt.NDArray[np.uint8],
    out64: npt.NDArray[np.uint64],
    out32: npt.NDArray[np.uint32],
    row0: int,
) -> int:
    """Copy the fields of the messages at ``pos`` in ``data`` into the column buffer.

    The constant bytes are checked 8 at a time: the little-endian word at ``w_off`` under
    ``w_mask`` must equal ``w_val``. The fields held as constant (``c_*``, one word each) are
    checked the same way and not copied; the others (``src_off``, ``fsize``, ``dst_off``) are
    copied. Indices are unsigned (no negative-index wraparound in the compiled loads, so that
    byte loads combine into word loads).

    Returns:
        :data:`FITS`; :data:`OTHER_LAYOUT` when a message runs past ``data`` or differs from the
        template in a constant byte; :data:`NOT_CONSTANT` when a field held as constant differs
        (rows written before either are never used).
    """
    n = len(pos)
    end = np.uint64(len(data))
    usize = np.uint64(size)
    nw = len(w_off)
    nc = len(c_off)
    nf = len(src_off)
    for i in range(n):
        if pos[i] < 0:
            return OTHER_LAYOUT
        p = np.uint64(pos[i])
        if p + usize > end:
            return OTHER_LAYOUT
        for j in range(nw):
            if load_u64(data, p + np.uint64(w_off[j])) & w_mask[j] != w_val[j]:
                return OTHER_LAYOUT
        for j in range(nc):
            if load_u64(data, p + np.uint64(c_off[j])) & c_mask[j] != c_val[j]:
                return NOT_CONSTANT
        r = np.uint64(row0 + i)
        for f in range(nf):
            s = fsize[f]
            src = p + np.uint64(src_off[f])
            if s == 8:  # one unaligned 8-byte load, one aligned store
                out64[np.uint64(dst_off[f] >> 3) + r] = load_u64(data, src)
            elif s == 4:
                out32[np.uint64(dst_off[f] >> 2) + r] = load_u32(data, src)
            else:
                dst = np.uint64(dst_off[f]) + r * np.uint64(s)
                for b in range(s):
                    out[dst + np.uint64(b)] = data[src + np.uint64(b)]
    return FITS


@njit(cache=True, nogil=True)
def _varying(
    data: npt.NDArray[np.uint8],
    pos: npt.NDArray[np.int64],
    size: int,
    c_off: npt.NDArray[np.int64],
    c_mask: npt.NDArray[np.uint64],
    c_val: npt.NDArray[np.uint64],
    differs: npt.NDArray[np.bool_],
) -> None:
    """Set ``differs[j]`` when field word ``j`` differs from the template in any message at
    ``pos`` (messages past the end of ``data`` are left out)."""
    end = len(data)
    left = len(c_off)
    for j in range(len(c_off)):
        if differs[j]:
            left -= 1
    for i in range(len(pos)):
        if left == 0:
            return
        p = pos[i]
        if p < 0 or p + size > end:
            continue
        for j in range(len(c_off)):
            if not differs[j] and load_u64(data, p + c_off[j]) & c_mask[j] != c_val[j]:
                differs[j] = True
                left -= 1


def const_words(
    const_index: npt.NDArray[Any], template: bytes
) -> tuple[npt.NDArray[np.int64], npt.NDArray[np.uint64], npt.NDArray[np.uint64]]:
    """The constant bytes of a layout as 8-byte words to compare under a mask.

    Args:
        const_index: Byte offsets that must equal the template.
        template: One whole message of the layout (at least 8 bytes when there are any).

    Returns:
        (word offsets, masks, expected values): every constant byte is covered by exactly one
        word, no word reaches past the template, and no other byte is compared.
    """
    size = len(template)
    idx = sorted({int(i) for i in const_index})
    if idx and size < 8:
        raise ValueError("template shorter than a word")
    offs: list[int] = []
    masks: list[int] = []
    vals: list[int] = []
    k = 0
    while k < len(idx):
        w = min(idx[k], size - 8)
        mask = val = 0
        while k < len(idx) and idx[k] < w + 8:
            sh = 8 * (idx[k] - w)
            mask |= 0xFF << sh
            val |= template[idx[k]] << sh
            k += 1
        offs.append(w)
        masks.append(mask)
        vals.append(val)
    return (
        np.array(offs, dtype=np.int64),
        np.array(masks, dtype=np.uint64),
        np.array(vals, dtype=np.uint64),
    )


def write_constant(col: npt.NDArray[Any], value: npt.NDArray[np.uint8]) -> None:
    """Give every row of a contiguous column the bytes ``value`` (one element's bytes, copied
    as bytes: a bool byte of 2 stays 2, a -0.0 stays -0.0), as an unsigned integer fill."""
    word = np.dtype(f"<u{len(value)}")
    col.view(word)[...] = value.view(word)[0]


class _SinkColumns(LazyColumns):
    """:class:`~cubelog.table.LazyColumns` over ready columns (nothing left to copy out); a
    column held as constant is written (its value in every row) when first used."""

    def __init__(
        self,
        cols: dict[str, npt.NDArray[Any]],
        rows: int,
        constant: dict[str, npt.NDArray[np.uint8]],
    ) -> None:
        super().__init__(np.empty(0), list(cols))
        self._records = cols  # type: ignore[assignment]  # name -> column, as records[name]
        self.rows = rows
        self._constant = constant

    @property
    def held(self) -> tuple[str, ...]:
        """The columns held as constant and not written yet (written when first used)."""
        return tuple(self._constant)

    @property
    def held_nbytes(self) -> int:
        """The bytes those columns take once written."""
        return sum(int(self._records[k].nbytes) for k in tuple(self._constant))

    def __getitem__(self, key: str) -> np.ndarray:
        value = self._constant.get(key)
        if value is not None:  # written, then no longer held (another thread may write too)
            write_constant(self._records[key], value)
            self._constant.pop(key, None)
        return super().__getitem__(key)

    def __setitem__(self, key: str, value: np.ndarray) -> None:
        self._constant.pop(key, None)
        super().__setitem__(key, value)

    def __delitem__(self, key: str) -> None:
        self._constant.pop(key, None)
        super().__delitem__(key)


@dataclass(frozen=True)
class _Plan:
    """Which fields the kernel copies (the others are held as constant: checked, not copied)."""

    stored: frozenset[int]
    src_off: npt.NDArray[np.int64]
    size: npt.NDArray[np.int64]
    dst_off: npt.NDArray[np.int64]
    c_fields: tuple[int, ...]
    c_off: npt.NDArray[np.int64]
    c_mask: npt.NDArray[np.uint64]
    c_val: npt.NDArray[np.uint64]


class ColumnSink:
    """Columns of one fixed-layout topic, filled batch by batch.

    All columns live in one buffer (widest fields first, so that every column is aligned);
    each column is a contiguous view of it. The log (receive) time of each message is kept
    beside them.

    A field that has had the template's value in every message so far (a covariance, a
    status) is held as constant: the kernel checks it like the constant bytes and does not
    copy it, so its column's pages are never touched while the topic is read (often half of a
    log's decoded bytes). The fields that vary in the first batch are copied from the start;
    one that changes later is written with the template's value in every row and copied from
    then on, and the batch is decoded again. A column still constant at the end is written
    when first used (:class:`_SinkColumns`). The values are the same either way.

    Args:
        layout: The layout of every message (its template is the topic's first message).
        capacity: Most messages the topic has.
    """

    def __init__(self, layout: Layout, capacity: int) -> None:
        self.layout = layout
        self.capacity = capacity
        self.filled = 0
        self.halves = False
        """Large batches given to :meth:`add_at` are decoded in two halves at once."""
        self.ci = np.ascontiguousarray(layout.const_index, dtype=np.int64)
        self.expect = np.ascontiguousarray(
            np.frombuffer(layout.template, dtype=np.uint8)[layout.const_index]
        )
        self.w_off, self.w_mask, self.w_val = const_words(self.ci, layout.template)
        names = list(layout.columns)
        sizes = [layout.dtype[n].itemsize for n in names]
        place = sorted(range(len(names)), key=lambda i: -sizes[i])
        self.buf = np.empty(-(-capacity * sum(sizes) // 8) * 8, dtype=np.uint8)
        self.buf64 = self.buf.view(np.uint64)  # the 8- and 4-byte columns, for the kernels
        self.buf32 = self.buf.view(np.uint32)
        self.log = np.empty(capacity, dtype=np.int64)
        start = np.zeros(len(names), dtype=np.int64)
        at = 0
        for i in place:
            start[i] = at
            at += capacity * sizes[i]
        fields = layout.dtype.fields
        assert fields is not None
        self._names = names
        self._src = [int(fields[n][1]) for n in names]
        self._sizes = sizes
        self._start = [int(x) for x in start]
        self._cols: dict[str, npt.NDArray[Any]] = {
            n: self.buf[start[i] : start[i] + capacity * sizes[i]].view(layout.dtype[n])
            for i, n in enumerate(names)
        }
        template = np.frombuffer(layout.template, dtype=np.uint8)
        self._value = {  # each field's bytes in the template
            i: template[self._src[i] : self._src[i] + sizes[i]].copy() for i in range(len(names))
        }
        # fields held as constant need a word of the message around them (8 bytes or more)
        held = set() if layout.size < 8 else {i for i in range(len(names)) if sizes[i] <= 8}
        self._plan = self._make_plan(frozenset(set(range(len(names))) - held))
        self._probed = False
        self._lock = threading.RLock()

    def _make_plan(self, stored: frozenset[int]) -> _Plan:
        held = tuple(i for i in range(len(self._names)) if i not in stored)
        words = [
            const_words(
                np.arange(self._src[i], self._src[i] + self._sizes[i]), self.layout.template
            )
            for i in held
        ]
        order = sorted(stored)
        return _Plan(
            stored,
            np.array([self._src[i] for i in order], dtype=np.int64),
            np.array([self._sizes[i] for i in order], dtype=np.int64),
            np.array([self._start[i] for i in order], dtype=np.int64),
            held,
            np.array([int(w[0][0]) for w in words], dtype=np.int64),
            np.array([int(w[1][0]) for w in words], dtype=np.uint64),
            np.array([int(w[2][0]) for w in words], dtype=np.uint64),
        )

    def _store(self, data: npt.NDArray[np.uint8], pos: npt.NDArray[np.int64]) -> None:
        """Copy from now on the fields held as constant that differ in the messages at
        ``pos``; when rows may already have been written without them (any batch but the
        first), their columns are first given the template's value in every row."""
        with self._lock:
            plan = self._plan
            if not plan.c_fields:
                return
            differs = np.zeros(len(plan.c_fields), dtype=np.bool_)
            _varying(data, pos, self.layout.size, plan.c_off, plan.c_mask, plan.c_val, differs)
            if not differs.any():
                return  # another thread stored them already (or the batch does not fit)
            new = [i for i, d in zip(plan.c_fields, differs, strict=True) if d]
            if self._probed:
                for i in new:
                    write_constant(self._cols[self._names[i]], self._value[i])
            self._plan = self._make_plan(plan.stored | frozenset(new))

    def _probe(self, data: npt.NDArray[np.uint8], pos: npt.NDArray[np.int64]) -> None:
        """Before anything is written: copy the fields that vary in the first batch."""
        with self._lock:
            if not self._probed:
                self._store(data, pos)
                self._probed = True

    def fits(self, rows: npt.NDArray[np.uint8]) -> bool:
        """Whether a batch has this layout (width, constant bytes) and room is left."""
        if rows.ndim != 2 or rows.shape[1] != self.layout.size:
            return False
        if self.filled + rows.shape[0] > self.capacity:
            return False
        if len(self.ci) and rows.shape[0]:
            return bool(_rows_match(readonly(rows), self.ci, self.expect).all())
        return True

    def add(self, rows: npt.NDArray[np.uint8], log_time: npt.NDArray[np.int64]) -> bool:
        """Decode a ``(m, size)`` batch (and its log times) into the columns (by the same pass
        as :meth:`add_at`, the rows one after another).

        Returns:
            False (and nothing is written) when the batch does not fit the layout.
        """
        rows = np.ascontiguousarray(rows)
        if not self.fits(rows):
            return False
        m = rows.shape[0]
        pos = np.arange(m, dtype=np.int64) * self.layout.size
        if m and not self._fill(rows.reshape(-1), pos, self.filled):
            return False  # not after fits (the same checks): never a half-counted batch
        self.log[self.filled : self.filled + m] = log_time
        self.filled += m
        return True

    def add_at(
        self,
        data: npt.NDArray[np.uint8],
        pos: npt.NDArray[np.int64],
        log_time: npt.NDArray[np.int64],
    ) -> bool:
        """Decode the messages that start at ``pos`` in ``data`` (each ``layout.size`` bytes)
        straight into the columns (one compiled pass, no copy of the messages; its two halves
        at once in two threads when :attr:`halves` is set and the batch is large).

        Args:
            data: The bytes the messages are in.
            pos: Where each message starts.
            log_time: The log time of each.

        Returns:
            False (and nothing is written) when they do not fit the layout or the room left.
        """
        m = len(pos)
        if self.filled + m > self.capacity:
            return False
        pos = np.ascontiguousarray(pos, dtype=np.int64)
        if self.halves and m >= _HALVES_MIN:
            h = m // 2
            a, b = pair(
                lambda: self._fill(data, pos[:h], self.filled),
                lambda: self._fill(data, pos[h:], self.filled + h),
            )
            ok = a and b
        else:
            ok = self._fill(data, pos, self.filled)
        if not ok:
            return False
        self.log[self.filled : self.filled + m] = log_time
        self.filled += m
        return True

    def fill_rows(self, data: npt.NDArray[np.uint8], pos: npt.NDArray[np.int64], row0: int) -> bool:
        """Decode the messages at ``pos`` into rows ``row0 ..`` without counting them (the
        caller writes their log times to :attr:`log` and calls :meth:`commit`): two threads
        may fill disjoint rows at once (the kernel releases the GIL).

        Args:
            data: The bytes the messages are in.
            pos: Where each message starts.
            row0: The first row to write.

        Returns:
            False when they do not fit the layout or the rows (rows written are then unused).
        """
        if row0 < self.filled or row0 + len(pos) > self.capacity:
            return False
        return self._fill(data, np.ascontiguousarray(pos, dtype=np.int64), row0)

    def commit(self, m: int) -> None:
        """Count ``m`` more rows as filled (by :meth:`fill_rows`, their log times written).

        Args:
            m: Rows filled after the last filled one.

        Raises:
            ValueError: When that is more than the capacity.
        """
        if m < 0 or self.filled + m > self.capacity:
            raise ValueError(f"{m} rows do not fit ({self.filled} of {self.capacity} filled)")
        self.filled += m

    def _fill(self, data: npt.NDArray[np.uint8], pos: npt.NDArray[np.int64], row0: int) -> bool:
        data = readonly(data)
        if not self._probed:
            self._probe(data, pos)
        while True:
            plan = self._plan
            code = _fill(
                data,
                pos,
                self.layout.size,
                self.w_off,
                self.w_mask,
                self.w_val,
                plan.c_off,
                plan.c_mask,
                plan.c_val,
                plan.src_off,
                plan.size,
                plan.dst_off,
                self.buf,
                self.buf64,
                self.buf32,
                row0,
            )
            if code != NOT_CONSTANT:
                return bool(code == FITS)
            self._store(data, pos)  # then the batch again, copying what changed

    def columns(self) -> LazyColumns:
        """The filled columns (views of the first ``filled`` rows when fewer came), as the
        same mapping type the general path returns (so that they iterate in the same order:
        columns set or used first, the untouched ones after)."""
        if self.filled == self.capacity:
            cols = dict(self._cols)
        else:
            cols = {k: v[: self.filled] for k, v in self._cols.items()}
        constant = {self._names[i]: self._value[i] for i in self._plan.c_fields}
        return _SinkColumns(cols, self.filled, constant)

    def log_time(self) -> npt.NDArray[np.int64]:
        """The log time of each filled message."""
        return self.log[: self.filled]

    def static(self) -> dict[str, object]:
        """The constant strings of the layout (``header.frame_id``, joint names)."""
        return dict(self.layout.static)


def start_sink(
    typestore: Any, msgtype: str, first: bytes, capacity: int, *, ros1: bool = False
) -> ColumnSink | None:
    """A sink for a topic from its first message, or None when it has no fixed layout.

    Args:
        typestore: rosbags typestore that knows ``msgtype``.
        msgtype: Message type.
        first: The topic's first serialised message.
        capacity: Most messages the topic has.
        ros1: ROS 1 serialisation.

    Returns:
        The sink, or None (the message cannot be deserialised or laid out flat).
    """
    if capacity <= 0:
        return None
    try:
        layout = layout_of_first(typestore, msgtype, first, ros1)
    except ValueError:
        return None
    if layout is None or not layout.columns:
        return None
    if layout.size < 8 and len(layout.const_index):
        return None  # constant bytes are checked as words: a tiny message goes the general way
    return ColumnSink(layout, capacity)

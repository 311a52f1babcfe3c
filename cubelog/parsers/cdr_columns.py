"""Fixed-layout ROS messages decoded straight into preallocated columns, batch by batch.

A reader that knows how many messages a topic has (MCAP statistics, a ROS 2 bag's row counts)
makes a :class:`ColumnSink` from the topic's first message and hands it the messages as
``(m, size)`` uint8 batches (one chunk, one group of pages): each batch is checked against the
layout (size and constant bytes, as :func:`cubelog.parsers.cdr.decode_auto` checks them) and its
fields are copied into the columns, so that the raw messages of a topic are never held whole
beside its columns. A batch that does not fit (another shape, more messages than announced)
makes :meth:`ColumnSink.add` return False: the reader then decodes that topic the general way
(:func:`cubelog.parsers.cdr.decode_auto`), and the result is the same.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import numpy.typing as npt

from cubelog.jit import njit
from cubelog.parsers._bytes import readonly
from cubelog.parsers.cdr_decode import _rows_match, layout_of_first
from cubelog.parsers.cdr_layout import Layout
from cubelog.parsers.parallel import pair
from cubelog.table import LazyColumns

__all__ = ["ColumnSink", "start_sink"]

_HALVES_MIN = 8192  # messages: fewer are decoded in one pass


@njit(cache=True, nogil=True)
def _fill(
    data: npt.NDArray[np.uint8],
    pos: npt.NDArray[np.int64],
    size: int,
    w_off: npt.NDArray[np.int64],
    w_mask: npt.NDArray[np.uint64],
    w_val: npt.NDArray[np.uint64],
    src_off: npt.NDArray[np.int64],
    fsize: npt.NDArray[np.int64],
    dst_off: npt.NDArray[np.int64],
    out: npt.NDArray[np.uint8],
    out64: npt.NDArray[np.uint64],
    out32: npt.NDArray[np.uint32],
    row0: int,
) -> bool:
    """Copy the fields of the messages at ``pos`` in ``data`` into the column buffer.

    The constant bytes are checked 8 at a time: the little-endian word at ``w_off`` under
    ``w_mask`` must equal ``w_val``. Indices are unsigned (no negative-index wraparound in
    the compiled loads, so that byte loads combine into word loads).

    Returns:
        False (nothing written) when a message runs past ``data`` or differs from the template
        in a constant byte.
    """
    n = len(pos)
    end = np.uint64(len(data))
    usize = np.uint64(size)
    nw = len(w_off)
    nf = len(src_off)
    for i in range(n):  # rows written before a mismatch are never used (filled stays)
        if pos[i] < 0:
            return False
        p = np.uint64(pos[i])
        if p + usize > end:
            return False
        for j in range(nw):
            at = p + np.uint64(w_off[j])
            v = np.uint64(0)
            for b in range(8):
                v |= np.uint64(data[at + np.uint64(b)]) << np.uint64(8 * b)
            if v & w_mask[j] != w_val[j]:
                return False
        r = np.uint64(row0 + i)
        for f in range(nf):
            s = fsize[f]
            src = p + np.uint64(src_off[f])
            if s == 8:  # byte loads combined into one 8-byte load, one aligned store
                v = np.uint64(0)
                for b in range(8):
                    v |= np.uint64(data[src + np.uint64(b)]) << np.uint64(8 * b)
                out64[np.uint64(dst_off[f] >> 3) + r] = v
            elif s == 4:
                w = np.uint32(0)
                for b in range(4):
                    w |= np.uint32(data[src + np.uint64(b)]) << np.uint32(8 * b)
                out32[np.uint64(dst_off[f] >> 2) + r] = w
            else:
                dst = np.uint64(dst_off[f]) + r * np.uint64(s)
                for b in range(s):
                    out[dst + np.uint64(b)] = data[src + np.uint64(b)]
    return True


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


class _SinkColumns(LazyColumns):
    """:class:`~cubelog.table.LazyColumns` over ready columns (nothing left to copy out)."""

    def __init__(self, cols: dict[str, npt.NDArray[Any]], rows: int) -> None:
        super().__init__(np.empty(0), list(cols))
        self._records = cols  # type: ignore[assignment]  # name -> column, as records[name]
        self.rows = rows


class ColumnSink:
    """Columns of one fixed-layout topic, filled batch by batch.

    All columns live in one buffer (widest fields first, so that every column is aligned);
    each column is a contiguous view of it. The log (receive) time of each message is kept
    beside them.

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
        self.src_off = np.array([fields[n][1] for n in names], dtype=np.int64)
        self.size = np.array(sizes, dtype=np.int64)
        self.dst_off = start
        self._cols: dict[str, npt.NDArray[Any]] = {
            n: self.buf[start[i] : start[i] + capacity * sizes[i]].view(layout.dtype[n])
            for i, n in enumerate(names)
        }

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
        """Decode a ``(m, size)`` batch (and its log times) into the columns.

        Returns:
            False (and nothing is written) when the batch does not fit the layout.
        """
        rows = np.ascontiguousarray(rows)
        if not self.fits(rows):
            return False
        m = rows.shape[0]
        rec = rows.view(self.layout.dtype).reshape(m)
        a, b = self.filled, self.filled + m
        for name, col in self._cols.items():
            col[a:b] = rec[name]
        self.log[a:b] = log_time
        self.filled = b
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

    def fill_rows(
        self, data: npt.NDArray[np.uint8], pos: npt.NDArray[np.int64], row0: int
    ) -> bool:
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
        return bool(
            _fill(
                readonly(data),
                pos,
                self.layout.size,
                self.w_off,
                self.w_mask,
                self.w_val,
                self.src_off,
                self.size,
                self.dst_off,
                self.buf,
                self.buf64,
                self.buf32,
                row0,
            )
        )

    def columns(self) -> LazyColumns:
        """The filled columns (views of the first ``filled`` rows when fewer came), as the
        same mapping type the general path returns (so that they iterate in the same order:
        columns set or used first, the untouched ones after)."""
        if self.filled == self.capacity:
            cols = dict(self._cols)
        else:
            cols = {k: v[: self.filled] for k, v in self._cols.items()}
        return _SinkColumns(cols, self.filled)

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

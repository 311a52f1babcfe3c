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
from numba import njit

from cubelog.parsers.cdr_decode import _rows_match, layout_of_first
from cubelog.parsers.cdr_layout import Layout
from cubelog.table import LazyColumns

__all__ = ["ColumnSink", "start_sink"]


@njit(cache=True, nogil=True)
def _fill(
    data: npt.NDArray[np.uint8],
    pos: npt.NDArray[np.int64],
    size: int,
    ci: npt.NDArray[np.int64],
    expect: npt.NDArray[np.uint8],
    src_off: npt.NDArray[np.int64],
    fsize: npt.NDArray[np.int64],
    dst_off: npt.NDArray[np.int64],
    out: npt.NDArray[np.uint8],
    out64: npt.NDArray[np.uint64],
    out32: npt.NDArray[np.uint32],
    row0: int,
) -> bool:
    """Copy the fields of the messages at ``pos`` in ``data`` into the column buffer.

    Returns:
        False (nothing written) when a message runs past ``data`` or differs from the template
        in a constant byte.
    """
    n = len(pos)
    end = len(data)
    for i in range(n):  # rows written before a mismatch are never used (filled stays)
        p = pos[i]
        if p < 0 or p + size > end:
            return False
        for j in range(len(ci)):
            if data[p + ci[j]] != expect[j]:
                return False
        r = row0 + i
        for f in range(len(src_off)):
            s = fsize[f]
            src = p + src_off[f]
            if s == 8:  # byte loads combined into one 8-byte load, one aligned store
                v = np.uint64(0)
                for b in range(8):
                    v |= np.uint64(data[src + b]) << np.uint64(8 * b)
                out64[(dst_off[f] >> 3) + r] = v
            elif s == 4:
                w = np.uint32(0)
                for b in range(4):
                    w |= np.uint32(data[src + b]) << np.uint32(8 * b)
                out32[(dst_off[f] >> 2) + r] = w
            else:
                dst = dst_off[f] + r * s
                for b in range(s):
                    out[dst + b] = data[src + b]
    return True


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
        self.ci = np.ascontiguousarray(layout.const_index, dtype=np.int64)
        self.expect = np.ascontiguousarray(
            np.frombuffer(layout.template, dtype=np.uint8)[layout.const_index]
        )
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
            return bool(_rows_match(rows, self.ci, self.expect).all())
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
        straight into the columns (one compiled pass, no copy of the messages).

        Returns:
            False (and nothing is written) when they do not fit the layout or the room left.
        """
        m = len(pos)
        if self.filled + m > self.capacity:
            return False
        ok = _fill(
            data,
            np.ascontiguousarray(pos, dtype=np.int64),
            self.layout.size,
            self.ci,
            self.expect,
            self.src_off,
            self.size,
            self.dst_off,
            self.buf,
            self.buf64,
            self.buf32,
            self.filled,
        )
        if not ok:
            return False
        self.log[self.filled : self.filled + m] = log_time
        self.filled += m
        return True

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
    return ColumnSink(layout, capacity)

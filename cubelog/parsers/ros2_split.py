"""The page reader's rows (:func:`cubelog.parsers.ros2_pages.fast_rows`) split per topic and
fixed-layout topics decoded from the file straight into their columns.

:func:`split_fast` groups the rows by topic id with a compiled counting sort (the stable sort
by topic id), orders each topic by receive time (stable; skipped where the times are already in
order, which the same pass checks), and hands each topic's rows to its :class:`TopicRows`:
variable-size messages as bytes, same-size ones as lazy cuts of the file, and a topic found
whole in a lone storage file whose messages all have its first message's layout decoded
straight into a :class:`~cubelog.parsers.cdr_columns.ColumnSink`, every such topic in one walk
over the file (:func:`_fill_sinks`).
"""

from __future__ import annotations

import mmap
from collections.abc import Mapping
from typing import Any

import numpy as np
import numpy.typing as npt

from cubelog.jit import njit
from cubelog.parsers.cdr_columns import ColumnSink, start_sink
from cubelog.parsers.ros2_pages import TopicRows, release_pages

__all__ = ["split_fast"]

_ROW_BATCH = 65536  # messages decoded into columns at a time (at most)
_SPAN_BATCH = 8 << 20  # file bytes a batch of one topic's messages spans (about)
_FILL_SPAN = 8 << 20  # file bytes whose messages of every topic are decoded at a time (a
# multiple of every page size)
_DENSE_IDS = 1 << 16  # topic ids spanning more than this are split by a sort instead


@njit(cache=True, nogil=True)
def _tally(
    tids: npt.NDArray[np.int64],
    times: npt.NDArray[np.int64],
    dlen: npt.NDArray[np.int64],
    lo: int,
    count: npt.NDArray[np.int64],
    sorted_: npt.NDArray[np.bool_],
    same: npt.NDArray[np.bool_],
) -> None:
    """Per topic id ``lo + k``: its rows (``count``), whether its receive times never go back
    in row order (``sorted_``) and whether all its messages have the first one's size
    (``same``). ``count`` is zero and the flags True on entry."""
    last_t = np.zeros(len(count), dtype=np.int64)
    first_len = np.zeros(len(count), dtype=np.int64)
    for i in range(len(tids)):
        k = tids[i] - lo
        if count[k] == 0:
            first_len[k] = dlen[i]
        else:
            if times[i] < last_t[k]:
                sorted_[k] = False
            if dlen[i] != first_len[k]:
                same[k] = False
        last_t[k] = times[i]
        count[k] += 1


@njit(cache=True, nogil=True)
def _scatter(
    tids: npt.NDArray[np.int64],
    lo: int,
    start: npt.NDArray[np.int64],
    columns: tuple[npt.NDArray[np.int64], npt.NDArray[np.int64], npt.NDArray[np.int64]],
    out: tuple[npt.NDArray[np.int64], npt.NDArray[np.int64], npt.NDArray[np.int64]],
) -> None:
    """Rows grouped by topic id, in row order within a topic (a counting sort: the stable sort
    by topic id): row ``i`` of each of ``columns`` goes to the next free row of its topic's
    range in ``out``, which starts at ``start[tid - lo]``."""
    at = start.copy()
    a, b, c = columns
    oa, ob, oc = out
    for i in range(len(tids)):
        k = tids[i] - lo
        j = at[k]
        oa[j] = a[i]
        ob[j] = b[i]
        oc[j] = c[i]
        at[k] = j + 1


def _groups(
    tids: np.ndarray, times: np.ndarray, dpos: np.ndarray, dlen: np.ndarray
) -> list[tuple[int, np.ndarray, np.ndarray, np.ndarray, bool]]:
    """The rows of each topic id, ordered by receive time (stable), in topic id order.

    Returns:
        (topic id, times, positions, lengths, whether all lengths are equal) per topic id.
    """
    lo, hi = int(tids.min()), int(tids.max())
    if hi - lo >= _DENSE_IDS:  # odd ids: a sort (the same order)
        order = np.argsort(tids, kind="stable")
        st = tids[order]
        bounds = np.flatnonzero(np.diff(st)) + 1
        out = []
        for s0, e0 in zip([0, *bounds.tolist()], [*bounds.tolist(), len(st)], strict=True):
            idx = order[s0:e0]
            idx = idx[np.argsort(times[idx], kind="stable")]
            lens = dlen[idx]
            out.append((int(st[s0]), times[idx], dpos[idx], lens, bool(np.all(lens == lens[0]))))
        return out
    n_ids = hi - lo + 1
    count = np.zeros(n_ids, dtype=np.int64)
    sorted_ = np.ones(n_ids, dtype=np.bool_)
    same = np.ones(n_ids, dtype=np.bool_)
    _tally(tids, times, dlen, lo, count, sorted_, same)
    start = np.zeros(n_ids, dtype=np.int64)
    np.cumsum(count[:-1], out=start[1:])
    if n_ids == 1:  # one topic: the rows as they are
        g_t, g_pos, g_len = times, dpos, dlen
    else:
        g_t, g_pos, g_len = np.empty_like(times), np.empty_like(dpos), np.empty_like(dlen)
        _scatter(tids, lo, start, (times, dpos, dlen), (g_t, g_pos, g_len))
    out = []
    for k in np.flatnonzero(count).tolist():
        a, b = int(start[k]), int(start[k] + count[k])
        t, pos, lens = g_t[a:b], g_pos[a:b], g_len[a:b]
        if not sorted_[k]:  # a stable sort of times already in order is no change: skipped
            idx = np.argsort(t, kind="stable")
            t, pos, lens = t[idx], pos[idx], lens[idx]
        out.append((lo + k, t, pos, lens, bool(same[k])))
    return out


def split_fast(
    fast: list[np.ndarray],
    topics: Mapping[int, TopicRows],
    store: Any = None,
) -> None:
    """Split the page reader's rows per topic, ordered by receive time (stable).

    Args:
        fast: What :func:`fast_rows` found, as a list: it is emptied (and its arrays freed)
            once the rows are split, before fixed-layout topics are decoded into columns.
        topics: The wanted topics by topic id.
        store: A typestore for the topics' types: a fixed-layout topic (one message size, and
            the constant bytes of its first message in every message) found whole in this file
            (under one topic id) is then decoded straight into its columns
            (``TopicRows.sink``).
    """
    tids, times, dpos, dlen, raw = fast
    fast.clear()
    if len(tids) == 0:
        return
    groups = _groups(tids, times, dpos, dlen)
    del tids, times, dpos, dlen
    ids_of: dict[int, int] = {}
    for tid, *_rest in groups:
        tr = topics.get(tid)
        if tr is not None:
            ids_of[id(tr)] = ids_of.get(id(tr), 0) + 1
    mv = raw.data
    to_sink: list[tuple[TopicRows, ColumnSink, np.ndarray, np.ndarray, int]] = []
    for tid, t, pos, lens, same in groups:
        tr = topics.get(tid)
        if tr is None:
            continue
        if len(t) and lens[0] > 0 and same:
            size = int(lens[0])
            whole = not (tr.times or tr.array_times or tr.arrays or tr.lazy)
            if store is not None and whole and ids_of[id(tr)] == 1:
                sink = _start_sink(store, tr, raw, pos, size)
                if sink is not None:
                    to_sink.append((tr, sink, pos, t, size))  # filled below, all at once
                    continue
            tr.lazy.append((raw, pos, size))
            tr.array_times.append(t)
        else:
            tr.times.append(t)
            tr.payloads.extend(
                bytes(mv[a : a + n]) for a, n in zip(pos.tolist(), lens.tolist(), strict=True)
            )
    del groups
    for tr, sink, pos, t, size in _fill_sinks(raw, to_sink):
        if sink is None:  # not one layout: cut out and decoded the general way
            tr.lazy.append((raw, pos, size))
            tr.array_times.append(t)
        else:
            tr.sink = sink


def _start_sink(
    store: Any, tr: TopicRows, raw: np.ndarray, pos: np.ndarray, size: int
) -> ColumnSink | None:
    """A column sink for a topic's same-size messages, from its first one (None when the
    topic is not CDR of a known type, or has no fixed layout)."""
    if tr.fmt not in ("", "cdr") or tr.msgtype not in store.fielddefs:
        return None
    if len(pos) == 0 or int(pos.min()) < 0 or int(pos.max()) + size > len(raw):
        return None
    first = raw[int(pos[0]) : int(pos[0]) + size].tobytes()
    sink = start_sink(store, tr.msgtype, first, len(pos))
    if sink is not None:
        sink.halves = True  # batches of a whole file: two threads
    return sink


def _fill_sinks(
    raw: np.ndarray, jobs: list[tuple[TopicRows, ColumnSink, np.ndarray, np.ndarray, int]]
) -> list[tuple[TopicRows, ColumnSink | None, np.ndarray, np.ndarray, int]]:
    """Decode each topic's messages from the file straight into its sink.

    The file is walked once for all the topics whose messages lie on pages in increasing file
    order (SQLite fills a page from its end, so not the messages themselves), in spans of
    :data:`_FILL_SPAN` bytes (the file pages of a span are let go once its messages are
    decoded); the others (messages reordered by receive time) topic after topic.

    Returns:
        The jobs, each with its filled sink, or None where a message did not fit the layout.
    """
    owner = getattr(raw.base, "obj", raw.base)  # np.frombuffer(mmap) -> memoryview -> mmap
    mm = owner if isinstance(owner, mmap.mmap) else None
    sinks: list[ColumnSink | None] = [sink for _tr, sink, *_r in jobs]
    lo, cuts = _span_cuts([pos for _tr, _s, pos, _t, _z in jobs])
    n_spans = max((len(c) - 1 for c in cuts.values()), default=0)
    for e in range(n_spans):
        for j, c in cuts.items():
            sink, pos, t = sinks[j], jobs[j][2], jobs[j][3]
            a, b = c[e], c[e + 1]
            if sink is not None and b > a and not sink.add_at(raw, pos[a:b], t[a:b]):
                sinks[j] = None
        if mm is not None:
            release_pages(mm, (lo + e) * _FILL_SPAN, (lo + e + 1) * _FILL_SPAN)
    for j, (_tr, sink_, pos, t, size) in enumerate(jobs):
        if j not in cuts and not _fill_one(sink_, raw, mm, pos, t, size):
            sinks[j] = None
    return [(tr, sinks[j], pos, t, size) for j, (tr, _s, pos, t, size) in enumerate(jobs)]


def _span_cuts(positions: list[np.ndarray]) -> tuple[int, dict[int, list[int]]]:
    """Where each topic's messages enter each span of the file, for the topics whose messages
    lie on pages in increasing file order (a page never straddles two spans: spans are whole
    pages).

    Args:
        positions: Each topic's message positions, in the order they are decoded.

    Returns:
        (the first span, {topic's index: its first row in each span from the first on, and its
        row count last}); topics in another order are left out.
    """
    spans = {j: pos // _FILL_SPAN for j, pos in enumerate(positions) if len(pos)}
    spans = {j: k for j, k in spans.items() if bool(np.all(k[1:] >= k[:-1]))}
    if not spans:
        return 0, {}
    lo = min(int(k[0]) for k in spans.values())
    hi = max(int(k[-1]) for k in spans.values()) + 1
    edges = np.arange(lo, hi + 1)
    return lo, {j: np.searchsorted(k, edges).tolist() for j, k in spans.items()}


def _fill_one(
    sink: ColumnSink,
    raw: np.ndarray,
    mm: mmap.mmap | None,
    pos: np.ndarray,
    t: np.ndarray,
    size: int,
) -> bool:
    """One topic's messages into its sink, in batches spanning about :data:`_SPAN_BATCH`
    bytes of the file (let go behind each batch). Returns False when one did not fit."""
    span = max(int(pos.max()) - int(pos.min()), 1)
    step = int(min(_ROW_BATCH, max(1024, len(pos) * _SPAN_BATCH // span)))
    for a in range(0, len(pos), step):
        p = pos[a : a + step]
        if not sink.add_at(raw, p, t[a : a + step]):
            return False
        if mm is not None:
            release_pages(mm, int(p.min()), int(p.max()) + size)
    return True

"""MCAP message decoding: what the reader collects per channel, and the channels to topics.

:class:`State` gathers the channels, schemas and per-channel message blocks while the container
is read (same-size messages straight into one preallocated array per channel);
:func:`finish` decodes each wanted channel in bulk (:func:`cubelog.parsers.cdr.decode_auto`,
JSON with ``json.loads``) and builds the :class:`~cubelog.parsers.base.ParsedLog`. The
decoding rules are those of :mod:`cubelog.parsers.mcap`.
"""

from __future__ import annotations

import json
from collections.abc import Mapping, MutableMapping, Sequence
from dataclasses import dataclass, field, replace
from functools import lru_cache
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from cubelog.parsers import cdr
from cubelog.parsers.base import Damage, LogMeta, ParsedLog, check_times
from cubelog.parsers.cdr_columns import ColumnSink, start_sink
from cubelog.parsers.mcap_container import Block, sink_many
from cubelog.parsers.parallel import pair
from cubelog.parsers.rostypes import normalise_msgtype
from cubelog.table import Topic

FORMAT = "mcap"


@lru_cache(maxsize=16)
def _cached_store(
    key: tuple[tuple[str, tuple[str, str]], ...], ros1: bool
) -> tuple[Any, dict[str, str]]:
    """Typestores by their definitions: one MCAP's schemas are parsed (and compiled) once."""
    from cubelog.parsers.rostypes import typestore_with_failures

    return typestore_with_failures(dict(key), ros1=ros1)


@dataclass
class Channel:
    id: int
    topic: str
    encoding: str
    schema_id: int
    blocks: list[Block] = field(default_factory=list)
    count: int = 0
    expected: int = 0  # message count from the summary statistics (0: unknown)
    buf: npt.NDArray[np.uint8] | None = None  # same-size messages, preallocated
    buf_times: list[npt.NDArray[np.int64]] = field(default_factory=list)
    filled: int = 0
    sink: ColumnSink | None = None  # fixed-layout messages decoded chunk by chunk
    no_sink: bool = False  # the first message has no fixed layout: collect blocks
    redo: bool = False  # a later chunk did not fit the sink: read this channel again

    def flush(self) -> None:
        """Move the preallocated buffer's rows into ``blocks`` (as one block)."""
        if self.buf is not None:
            log = np.concatenate(self.buf_times) if self.buf_times else np.zeros(0, np.int64)
            self.blocks.append(Block(log, fixed=self.buf[: self.filled]))
            self.buf = None
            self.buf_times = []
            self.filled = 0



def _flatten_json(obj: Any, prefix: str, out: dict[str, Any]) -> None:
    if isinstance(obj, dict):
        for k, v in obj.items():
            _flatten_json(v, f"{prefix}{k}.", out)
    elif isinstance(obj, list):
        base = prefix[:-1]
        for i, v in enumerate(obj):
            _flatten_json(v, f"{base}[{i}].", out)
        if obj and all(isinstance(v, str) for v in obj):
            out[base] = tuple(obj)
    else:
        out[prefix[:-1]] = obj


def decode_json(
    payloads: Sequence[bytes], bad: list[int]
) -> tuple[dict[str, np.ndarray], dict[str, object]]:
    """JSON messages -> numeric leaves as columns (NaN where missing), constant strings static.

    Messages that are not JSON objects are left out and their indices appended to ``bad``.
    """
    rows: list[dict[str, Any]] = []
    for i, p in enumerate(payloads):
        row: dict[str, Any] = {}
        try:
            obj = json.loads(p)
            if not isinstance(obj, dict):
                raise ValueError("not an object")
            _flatten_json(obj, "", row)
        except (ValueError, UnicodeDecodeError, RecursionError):
            bad.append(i)
            continue
        rows.append(row)
    keys: dict[str, None] = {}
    for r in rows:
        for k in r:
            keys.setdefault(k, None)
    cols: dict[str, np.ndarray] = {}
    static: dict[str, object] = {}
    for k in keys:
        vals: list[Any] = [r.get(k) for r in rows]
        kinds = {type(v) for v in vals}
        if kinds <= {int, float, bool} and kinds:
            if kinds == {bool}:
                cols[k] = np.array(vals, dtype=bool)
            elif kinds == {int} and all(-(2**63) <= v < 2**63 for v in vals):
                cols[k] = np.array(vals, dtype=np.int64)
            else:
                cols[k] = np.array([float(v) for v in vals], dtype=np.float64)
        elif kinds <= {int, float, bool, type(None)} and kinds - {type(None)}:
            cols[k] = np.array([np.nan if v is None else float(v) for v in vals])
        elif kinds <= {str, tuple} and all(v == vals[0] for v in vals):
            static[k] = list(vals[0]) if isinstance(vals[0], tuple) else vals[0]
    if "header.stamp.nsec" in cols and "header.stamp.nanosec" not in cols:
        cols["header.stamp.nanosec"] = cols.pop("header.stamp.nsec")
    return cols, static


def build_stores(schemas: Mapping[int, Any]) -> dict[bool, tuple[Any, dict[str, str]]]:
    """Typestores (ROS 2 under False, ROS 1 under True) over the file's schemas.

    Args:
        schemas: Schema records by id.

    Returns:
        (typestore, failed definitions) by ``ros1``; a kind without schemas is absent.
    """
    defs2: dict[str, tuple[str, str]] = {}
    defs1: dict[str, tuple[str, str]] = {}
    for schema in schemas.values():
        text = schema.data.decode("utf-8", "replace")
        if schema.encoding in ("ros2msg", "ros2idl"):
            defs2[schema.name] = (schema.encoding, text)
        elif schema.encoding == "ros1msg":
            defs1[schema.name] = (schema.encoding, text)
    stores: dict[bool, tuple[Any, dict[str, str]]] = {}
    if defs2:
        stores[False] = _cached_store(tuple(sorted(defs2.items())), False)
    if defs1:
        stores[True] = _cached_store(tuple(sorted(defs1.items())), True)
    return stores


def finish(path: Path, st: State, meta: LogMeta, damage: Damage) -> ParsedLog:
    """The parsed log from what the reader collected: every wanted channel decoded.

    Args:
        path: The file (for the result).
        st: The collected channels and schemas.
        meta: Metadata read so far (``start_ns`` is set here).
        damage: Where dropped messages and time problems go.

    Returns:
        The parsed log.
    """
    stores = build_stores(st.schemas)

    result = ParsedLog(str(path), FORMAT, {}, meta, damage)
    starts: list[int] = []
    channels = st.ordered_channels()
    sunk = _sink_times(channels)
    for ch in channels:
        ch.flush()
        schema = st.schemas.get(ch.schema_id)
        mtype = normalise_msgtype(schema.name) if schema is not None else ""
        sink, ch.sink = ch.sink, None
        if ch.id in sunk:  # decoded chunk by chunk, its times built already
            done = sunk.pop(ch.id)
            starts.append(done.log_min)
            _add_topic(result, ch, mtype, done.columns, done.static, done.time_ns)
            continue
        if ch.count == 0 or not (ch.blocks or sink is not None):
            result.undecoded[ch.topic] = (mtype, ch.count)
            continue
        if sink is not None:  # decoded chunk by chunk already
            log = sink.log_time()
        else:
            log = np.concatenate([b.log_time for b in ch.blocks])
        starts.append(int(log.min()))
        bad: list[int] = []
        cols: MutableMapping[str, np.ndarray]
        try:
            if sink is not None:
                cols, static = sink.columns(), sink.static()
            else:
                cols, static = decode_channel(ch, schema, stores, bad)
        except Undecodable as exc:
            ch.blocks = []
            result.undecoded[ch.topic] = (mtype, ch.count)
            result.undecoded_spans[ch.topic] = (int(log.min()), int(log.max()))
            damage.warn(
                f"{ch.topic}: {ch.count} message(s) of {mtype or '?'} not decoded: {exc}"
            )
            continue
        ch.blocks = []  # the decoded columns hold what they need: free the raw messages
        if bad:
            damage.bad_frames += len(bad)
            damage.warn(f"{ch.topic}: {len(bad)} message(s) cannot be deserialised; dropped")
            keep = np.ones(len(log), dtype=bool)
            keep[bad] = False
            log = log[keep]
        if len(log) == 0:  # every message was bad
            result.undecoded[ch.topic] = (mtype, ch.count)
            continue
        _add_topic(result, ch, mtype, cols, static, cdr.header_time_ns(cols, log))
    for name, (mtype, count) in st.skipped.items():
        result.undecoded.setdefault(name, (mtype, count))
    if starts:
        meta.start_ns = min(starts)
    return result

def _add_topic(
    result: ParsedLog,
    ch: Channel,
    mtype: str,
    cols: MutableMapping[str, np.ndarray],
    static: dict[str, object],
    time_ns: npt.NDArray[np.int64],
) -> None:
    """Add a decoded channel to ``result`` as a topic (time-checked; a second channel on the
    same topic as ``topic#id``)."""
    frame_id = static.pop("header.frame_id", "")
    topic = Topic(
        ch.topic,
        mtype,
        time_ns,
        cols,
        frame_id if isinstance(frame_id, str) else "",
        {},
        static,
    )
    if ch.topic in result.topics:  # two channels on one topic: keep both
        topic = replace(topic, name=f"{ch.topic}#{ch.id}")
    result.topics[topic.name] = check_times(topic, result.damage)


PAIR_ROWS = 1 << 22
"""Rows of the sink-decoded channels from which their times are built in two threads. The
second thread's temporaries (one topic's times at once) cost some 2 % more peak memory over
the decoded arrays (bench_parse.py's probe of a 1 M-message MCAP); below this many rows the
time saved is under some 20 ms, so smaller logs build them in one thread."""


@dataclass
class SinkTopic:
    """A channel decoded into a column sink, ready to become a topic."""

    columns: MutableMapping[str, np.ndarray]
    static: dict[str, object]
    time_ns: npt.NDArray[np.int64]
    log_min: int  # the earliest log time (for ``meta.start_ns``)


def _sink_times(channels: Sequence[Channel]) -> dict[int, SinkTopic]:
    """The columns, static fields and message times of the channels decoded into column
    sinks (the header stamps where non-zero, :func:`cubelog.parsers.cdr.header_time_ns`):
    from :data:`PAIR_ROWS` rows in all, in two threads at once, each its share of the channels
    (numpy releases the GIL over whole columns). Each sink's log times are let go as soon as
    its times are built (so that a log's times are never held twice).

    Args:
        channels: The channels (those without a filled sink are left out).

    Returns:
        The sink channels by id.
    """
    todo = [ch for ch in channels if ch.sink is not None and ch.count and ch.sink.filled]

    def times(group: Sequence[Channel]) -> dict[int, SinkTopic]:
        out: dict[int, SinkTopic] = {}
        for ch in group:
            sink = ch.sink
            assert sink is not None
            cols = sink.columns()
            log = sink.log_time()
            out[ch.id] = SinkTopic(
                cols, sink.static(), cdr.header_time_ns(cols, log), int(log.min())
            )
            del log
            sink.log = np.zeros(0, dtype=np.int64)  # not a view: the rows are let go
        return out

    rows = sum(ch.count for ch in todo)
    if rows < PAIR_ROWS or len(todo) < 2:
        return times(todo)
    # two groups of about equal rows, the largest channels first
    groups: tuple[list[Channel], list[Channel]] = ([], [])
    load = [0, 0]
    for ch in sorted(todo, key=lambda c: -c.count):
        k = 0 if load[0] <= load[1] else 1
        groups[k].append(ch)
        load[k] += ch.count
    a, b = pair(lambda: times(groups[0]), lambda: times(groups[1]))
    return {**a, **b}


def decode_channel(
    ch: Channel,
    schema: Any,
    stores: Mapping[bool, tuple[Any, dict[str, str]]],
    bad: list[int],
) -> tuple[MutableMapping[str, np.ndarray], dict[str, object]]:
    enc = ch.encoding
    if enc == "json":
        return decode_json(payload_list(ch.blocks), bad)
    if schema is None:
        raise Undecodable("channel has no schema")
    ros1 = enc == "ros1"
    if enc not in ("cdr", "ros1"):
        raise Undecodable(f"message encoding {enc!r} is not supported")
    if ros1 not in stores:
        raise Undecodable(f"schema encoding {schema.encoding!r} does not match {enc}")
    store, failed = stores[ros1]
    msgtype = normalise_msgtype(schema.name)
    if schema.name in failed or msgtype not in store.fielddefs:
        raise Undecodable(failed.get(schema.name, "schema not understood"))
    payloads: Sequence[bytes] | np.ndarray
    widths = {b.fixed.shape[1] if b.fixed is not None else -1 for b in ch.blocks}
    if len(widths) == 1 and -1 not in widths:
        fixed = [b.fixed for b in ch.blocks if b.fixed is not None]
        payloads = fixed[0] if len(fixed) == 1 else np.concatenate(fixed)
    else:
        payloads = payload_list(ch.blocks)
    try:
        cols, static, _bulk = cdr.decode_auto(store, msgtype, payloads, ros1=ros1, bad=bad)
    except ValueError as exc:
        raise Undecodable(str(exc)) from None
    return cols, static



class Undecodable(Exception):
    """A channel whose messages cannot be decoded."""


def payload_list(blocks: Sequence[Block]) -> list[bytes]:
    out: list[bytes] = []
    for b in blocks:
        if b.payloads is not None:
            out.extend(b.payloads)
        elif b.fixed is not None:
            raw = b.fixed.tobytes()
            w = b.fixed.shape[1]
            out.extend(raw[i : i + w] for i in range(0, len(raw), w))
    return out


class State:
    """What the reader has collected so far."""

    def __init__(self, want: set[str] | None) -> None:
        self.want = want
        self.schemas: dict[int, Any] = {}
        self.channels: dict[int, Channel] = {}
        self.first_seen: dict[int, int] = {}
        self.skipped: dict[str, tuple[str, int]] = {}
        self.summary_error = ""
        self.sink_stores: dict[bool, tuple[Any, dict[str, str]]] | None = None

    def enable_sinks(self) -> None:
        """Decode fixed-layout channels chunk by chunk into their columns from now on (the
        schemas and the channels' ``expected`` counts must be known)."""
        self.sink_stores = build_stores(self.schemas)

    def _start_sink(self, ch: Channel, first: bytes) -> ColumnSink | None:
        """A sink for a channel from its first message (None: decode it the general way)."""
        stores = self.sink_stores
        schema = self.schemas.get(ch.schema_id)
        if stores is None or schema is None or ch.encoding not in ("cdr", "ros1"):
            return None
        ros1 = ch.encoding == "ros1"
        if ros1 not in stores:
            return None
        store, failed = stores[ros1]
        msgtype = normalise_msgtype(schema.name)
        if schema.name in failed or msgtype not in store.fielddefs:
            return None
        return start_sink(store, msgtype, first, ch.expected, ros1=ros1)

    def _to_sink(self, ch: Channel, block: Block) -> bool:
        """Decode a block into the channel's sink; False when the channel does not use one."""
        if ch.no_sink or self.sink_stores is None or not ch.expected:
            return False
        rows = block.fixed
        if ch.sink is None and ch.count == len(block.log_time) and not ch.blocks:
            if rows is None or len(rows) == 0:
                ch.no_sink = True
                return False
            ch.sink = self._start_sink(ch, rows[0].tobytes())
            if ch.sink is None:
                ch.no_sink = True
                return False
        if ch.sink is None:
            return False
        if rows is None or not ch.sink.add(rows, block.log_time):
            # another shape later in the file: this channel is read again the general way
            ch.redo = True
            ch.sink = None
        return True

    def add_channel(self, ch: Any) -> None:
        if ch.id not in self.channels:
            self.channels[ch.id] = Channel(ch.id, ch.topic, ch.message_encoding, ch.schema_id)

    def add_records(self, records: Sequence[Any]) -> None:
        from mcap.records import Schema

        for r in records:
            if isinstance(r, Schema):
                self.schemas.setdefault(r.id, r)
            else:
                self.add_channel(r)

    def wanted_id(self, cid: int) -> bool:
        ch = self.channels.get(cid)
        return ch is None or self.want is None or ch.topic in self.want

    def count_only(self, cid: int, n: int) -> None:
        ch = self.channels.get(cid)
        if ch is not None:
            self.first_seen.setdefault(cid, len(self.first_seen))
            ch.count += n

    def counts(self) -> dict[int, int]:
        return {cid: ch.count for cid, ch in self.channels.items()}

    def sink_chunk(
        self, data: bytes, index: Mapping[int, npt.NDArray[np.int64]]
    ) -> tuple[list[tuple[int, int, int]], dict[int, npt.NDArray[np.int64]]]:
        """Decode the chunk's messages of every channel with a column sink straight into it.

        Args:
            data: The decompressed chunk.
            index: Message offsets by channel (from the chunk's message indexes).

        Returns:
            (decoded, rest): (first offset, channel, count) of the channels decoded, and the
            index of the others (to cut out the general way).
        """
        jobs: list[tuple[int, npt.NDArray[np.int64], ColumnSink]] = []
        for cid, offs in index.items():
            ch = self.channels.get(cid)
            sink = ch.sink if ch is not None and not ch.redo else None
            if sink is not None and len(offs):
                jobs.append((cid, offs, sink))
        done: list[tuple[int, int, int]] = []
        for (cid, offs, _sink), ok in zip(jobs, sink_many(data, jobs), strict=True):
            if ok:
                done.append((int(offs.min()), cid, len(offs)))
        taken = {cid for _first, cid, _n in done}
        rest = {cid: offs for cid, offs in index.items() if cid not in taken}
        return done, rest

    def add_parts(
        self, done: Sequence[tuple[int, int, int]], blocks: Mapping[int, Block]
    ) -> None:
        """Register a chunk's channels in the order of their first message: those decoded by
        :meth:`sink_chunk` (counted) and the blocks cut out the general way."""
        order = [(first, cid, n) for first, cid, n in done if cid not in blocks]
        order += [(b.first, cid, -1) for cid, b in blocks.items()]
        for _first, cid, n in sorted(order):
            if n < 0:
                self._add_block(cid, blocks[cid])
            else:
                self.first_seen.setdefault(cid, len(self.first_seen))
                self.channels[cid].count += n

    def add_blocks(self, blocks: Mapping[int, Block]) -> None:
        for cid in sorted(blocks, key=lambda c: blocks[c].first):
            self._add_block(cid, blocks[cid])

    def _add_block(self, cid: int, block: Block) -> None:
        ch = self.channels.get(cid)
        if ch is None:
            return
        self.first_seen.setdefault(cid, len(self.first_seen))
        ch.count += len(block.log_time)
        if self.want is not None and ch.topic not in self.want:
            return
        if ch.redo or self._to_sink(ch, block):
            return
        rows = block.fixed
        if rows is not None and ch.expected:
            # Copy same-size messages straight into one array per channel, so that a
            # topic is never held twice (per-chunk blocks and their concatenation).
            if ch.buf is None and not ch.blocks:
                ch.buf = np.empty((ch.expected, rows.shape[1]), dtype=np.uint8)
            if (
                ch.buf is not None
                and rows.shape[1] == ch.buf.shape[1]
                and ch.filled + len(rows) <= len(ch.buf)
            ):
                ch.buf[ch.filled : ch.filled + len(rows)] = rows
                ch.filled += len(rows)
                ch.buf_times.append(block.log_time)
                return
        ch.flush()
        ch.blocks.append(block)

    def ordered_channels(self) -> list[Channel]:
        seen = sorted(self.first_seen, key=lambda c: self.first_seen[c])
        rest = [c for c in self.channels if c not in self.first_seen]
        out: list[Channel] = []
        for cid in seen + rest:
            ch = self.channels[cid]
            if self.want is not None and ch.topic not in self.want:
                schema = self.schemas.get(ch.schema_id)
                self.skipped[ch.topic] = (schema.name if schema else "", ch.count)
                continue
            out.append(ch)
        return out

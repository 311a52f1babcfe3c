"""ROS 2 bags (rosbag2): reader for sqlite3 and mcap storage, and a writer (sqlite3).

Reading
    A bag is a folder with ``metadata.yaml`` and its storage files, or a lone ``.db3``.
    sqlite3 storage is read directly, not through rosbags: the ``topics`` table and, when
    present, the ``message_definitions`` table with the ``sqlite3`` module; the ``messages``
    table by walking the database's B-tree pages in one compiled pass (:func:`_fast_rows`: no
    Python object per message; the pages read are released behind, the file is never held
    whole), or with one ``sqlite3`` scan when the file is not in that plain shape (overflow
    pages, a pending ``-wal``, damage). In a bag of one storage file, a topic whose messages
    all have the fixed layout of its first one is decoded from the file straight into its
    columns (:mod:`cubelog.parsers.cdr_columns`, :mod:`cubelog.parsers.ros2_split`); the
    others are decoded as below. Messages are ordered per topic by receive timestamp. While a
    bag is read, numpy does not advise huge pages for its arrays
    (:func:`cubelog.parsers.pagealloc.no_hugepage_advice`: their first touch would stall on
    memory compaction). The ``message_definitions`` make the typestore alone when they define
    every type they use, else they are registered on top of the ROS 2 Humble types
    (:func:`cubelog.parsers.rostypes.typestore_for`). This reads
    bags whose ``metadata.yaml`` disagrees with the database (the ``talker`` test bag, which
    rosbags' ``AnyReader`` reads as empty); the disagreement is reported in
    ``damage.warnings``. Every ``.db3`` listed in ``metadata.yaml`` is read (by basename when
    the listed path does not exist, as old rosbag2 wrote the folder name into it); topics
    spread over several files are joined. mcap storage is delegated to
    :class:`cubelog.parsers.mcap.Reader`, file by file.

    Each topic is decoded with :func:`cdr.decode_auto`: messages grouped by shape, each group
    at once through a layout, leftovers one at a time through rosbags; messages rosbags cannot
    deserialise are dropped with a warning. Columns follow the
    cubelog naming convention (see :mod:`cubelog.parsers.cdr`). ``time_ns`` is the header stamp
    where the message has a header with a non-zero stamp, else the bag's receive timestamp;
    ``header.frame_id`` becomes ``Topic.frame_id``. Types unknown to the typestore, and topics
    excluded by ``topics=``, are listed in ``ParsedLog.undecoded``. ``metadata.yaml`` facts go to
    ``meta.metadata["rosbag2"]``; ``custom_data`` keys ``record/key`` to
    ``meta.metadata[record][key]`` (others to ``meta.metadata["rosbag2.custom_data"]``).

Writing
    :func:`write` writes a rosbag2 folder (sqlite3 storage, metadata version 9) with rosbags'
    writer; messages are serialised with :func:`cdr.encode_bulk` (rosbags' serializer for topics
    that cannot be laid out flat), stamped with ``time_ns`` as both header stamp and receive
    time. ``meta.metadata`` goes into ``custom_data`` of ``metadata.yaml`` as ``record/key``
    entries (``cubelog.vehicle/toml``); parameters as ``cubelog.params/<name>``.

The code is split by seam: :mod:`~cubelog.parsers.ros2_bag` (``metadata.yaml`` and the storage
files), :mod:`~cubelog.parsers.ros2_pages` (the B-tree page reader),
:mod:`~cubelog.parsers.ros_decode` (topic decoding, shared with ROS 1) and
:mod:`~cubelog.parsers.ros2_write` (the writer); this module holds detection and the reader and
keeps the public names (``write``, ``decode_topic``, ``serialize_topic``, ``typestore``).
"""

from __future__ import annotations

import gc
import sqlite3
from collections import Counter
from collections.abc import Callable, Collection, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from cubelog.errors import LogFormatError
from cubelog.parsers.base import Damage, LogMeta, ParsedLog, Progress, ReaderBase, check_times
from cubelog.parsers.pagealloc import no_hugepage_advice
from cubelog.parsers.ros2_bag import (
    SQLITE_MAGIC,
    BagInfo,
    _uri,
    bag_info,
    custom_data,
    detect,
    yaml_facts,
)
from cubelog.parsers.ros2_pages import TopicRows
from cubelog.parsers.ros2_pages import fast_rows as _fast_rows
from cubelog.parsers.ros2_recover import recover
from cubelog.parsers.ros2_split import split_fast
from cubelog.parsers.ros2_write import serialize_topic, write
from cubelog.parsers.ros_decode import decode_topic, finish_topic, typestore
from cubelog.table import Topic

FORMAT = "ros2"

__all__ = ["FORMAT", "Reader", "decode_topic", "detect", "serialize_topic", "typestore", "write"]


def _connect(path: Path) -> sqlite3.Connection:
    """Open a db3 read-only; with its write-ahead log when it has one with content."""
    wal = path.with_name(path.name + "-wal")
    if wal.is_file() and wal.stat().st_size > 0:
        try:
            con = sqlite3.connect(path.resolve().as_uri() + "?mode=ro", uri=True)
            con.execute("SELECT count(*) FROM sqlite_master").fetchone()
            return con
        except sqlite3.Error:
            pass
    return sqlite3.connect(_uri(path), uri=True)


# ---------------------------------------------------------------- reader


class Reader(ReaderBase):
    """Reads a ROS 2 bag (folder, or lone ``.db3``).

    Args:
        path: The bag folder, a ``.db3`` file, or an ``.mcap`` file of a bag folder.
    """

    def open(self) -> None:
        """Check that the path exists.

        Raises:
            LogFormatError: For a missing path.
        """
        if not self.path.exists():
            raise LogFormatError(self.path, "no such file or folder")

    def close(self) -> None:
        """Nothing to release (databases are closed after reading)."""

    def read(
        self, topics: Collection[str] | None = None, progress: Progress | None = None
    ) -> ParsedLog:
        """Read and decode the bag.

        Args:
            topics: Decode only these topic names (others go to ``undecoded``).
            progress: Called as ``progress(bytes done, bytes total)`` over the storage files.

        Returns:
            The parsed log.

        Raises:
            LogFormatError: When no storage file can be read at all.
        """
        self.open()
        try:
            with no_hugepage_advice():  # the columns' pages found without compaction stalls
                return self._read(topics, progress)
        except LogFormatError:
            raise
        except MemoryError:
            raise LogFormatError(self.path, "out of memory while reading the bag") from None
        except Exception as exc:  # never let a library error escape on damaged input
            raise LogFormatError(
                self.path, f"cannot read bag: {type(exc).__name__}: {exc}"
            ) from None

    def _read(self, topics: Collection[str] | None, progress: Progress | None) -> ParsedLog:
        damage = Damage()
        bag = bag_info(self.path, damage)
        if not bag.files:
            raise LogFormatError(self.path, "no .db3 or .mcap storage file in the bag")
        meta = LogMeta()
        meta.metadata["rosbag2"] = yaml_facts(bag)
        custom_data(bag.yaml.get("custom_data"), meta)
        if bag.storage == "mcap" or all(f.suffix == ".mcap" for f in bag.files):
            log = self._read_mcap(bag, topics, progress, damage, meta)
        else:
            log = self._read_sqlite(bag, topics, progress, damage, meta)
        return log

    # -- mcap storage

    def _read_mcap(
        self,
        bag: BagInfo,
        topics: Collection[str] | None,
        progress: Progress | None,
        damage: Damage,
        meta: LogMeta,
    ) -> ParsedLog:
        from cubelog.parsers import mcap

        parts: list[ParsedLog] = []
        for f in bag.files:
            with mcap.Reader(f) as r:
                parts.append(r.read(topics=topics, progress=progress))
        out = ParsedLog(str(self.path), FORMAT, {}, meta, damage)
        several = len(parts) > 1
        pieces: dict[str, list[Topic]] = {}
        for f, part in zip(bag.files, parts, strict=True):
            for w in part.damage.warnings:
                if several and w.endswith(_TIME_CHECKS):
                    continue  # counted once below, over the whole topic
                damage.warn(f"{f.name}: {w}" if several else w)
            for name, n in part.damage.time_outliers.items():
                damage.time_outliers[name] = damage.time_outliers.get(name, 0) + n
            damage.bad_frames += part.damage.bad_frames
            damage.bytes_skipped += part.damage.bytes_skipped
            damage.truncated |= part.damage.truncated
            for k, v in part.meta.metadata.items():
                meta.metadata.setdefault(k, {}).update(v)
            meta.params.update(part.meta.params)
            meta.text.extend(part.meta.text)
            for name, (mt, n) in part.undecoded.items():
                prev = out.undecoded.get(name, (mt, 0))
                out.undecoded[name] = (mt, prev[1] + n)
            for name, (a, b) in part.undecoded_spans.items():
                pa, pb = out.undecoded_spans.get(name, (a, b))
                out.undecoded_spans[name] = (min(a, pa), max(b, pb))
            for name, t in part.topics.items():
                pieces.setdefault(name, []).append(t)
        if not several and parts:
            damage.unsorted_topics.extend(parts[0].damage.unsorted_topics)
            damage.zero_timestamps.update(parts[0].damage.zero_timestamps)
            damage.duplicate_timestamps.update(parts[0].damage.duplicate_timestamps)
        for name, got in pieces.items():
            out.topics[name] = _concat(got, damage) if several else got[0]
        starts = [p.meta.start_ns for p in parts if p.meta.start_ns is not None]
        meta.start_ns = min(starts) if starts else None
        return out

    # -- sqlite3 storage

    def _read_sqlite(
        self,
        bag: BagInfo,
        topics: Collection[str] | None,
        progress: Progress | None,
        damage: Damage,
        meta: LogMeta,
    ) -> ParsedLog:
        st = _DbRead(set(topics) if topics is not None else None, damage)
        rows, skipped, defs = st.rows, st.skipped, st.defs
        total = sum(f.stat().st_size for f in bag.files)
        done = 0
        read_any = False
        errors: list[str] = []
        for f in bag.files:
            try:
                self._read_db(f, st, len(bag.files) == 1)
                read_any = True
            except _NotABag as exc:
                errors.append(f"{f.name}: {exc}")
                damage.warn(f"{f.name}: {exc}; skipped")
            done += f.stat().st_size
            if progress:
                progress(done, total)
        if not read_any:
            raise LogFormatError(self.path, "; ".join(errors) or "no readable storage file", 0)
        self._check_yaml(bag, rows, skipped, damage)

        store, failed = typestore(defs)
        result = ParsedLog(str(self.path), FORMAT, {}, meta, damage)
        first_times: list[int] = []
        for name, tr in rows.items():
            n = tr.count()
            if tr.fmt and tr.fmt != "cdr":
                result.undecoded[name] = (tr.msgtype, n)
                damage.warn(f"{name}: serialization format {tr.fmt!r} is not CDR; not decoded")
                continue
            if tr.msgtype not in store.fielddefs:
                result.undecoded[name] = (tr.msgtype, n)
                why = failed.get(tr.msgtype, "not in the ROS 2 Humble types or the bag")
                damage.warn(f"{name}: unknown message type {tr.msgtype} ({why}); not decoded")
                continue
            if tr.sink is not None and not (tr.times or tr.array_times or tr.arrays or tr.lazy):
                sink, tr.sink = tr.sink, None
                times = sink.log_time()
                if len(times):
                    first_times.append(int(times.min()))
                cols, static = sink.columns(), sink.static()
                topic = finish_topic(name, tr.msgtype, times, cols, static, [], damage)
                result.topics[name] = topic
                continue
            parts = tr.array_times + tr.times
            times = np.concatenate(parts) if parts else np.zeros(0, np.int64)
            if len(times):
                first_times.append(int(times.min()))
            msgs = tr.messages()
            tr.payloads, tr.arrays = [], []
            topic = decode_topic(store, name, tr.msgtype, times, msgs, damage)
            result.topics[name] = topic
        result.undecoded.update(skipped)
        if first_times:
            meta.start_ns = min(first_times)
        else:
            start = meta.metadata["rosbag2"].get("starting_time_ns")
            meta.start_ns = int(start) if start and start.lstrip("-").isdigit() else None
        return result

    def _read_db(self, f: Path, st: _DbRead, single: bool = False) -> None:
        try:
            with f.open("rb") as fh:
                magic = fh.read(16) == SQLITE_MAGIC
            if not magic:  # its header overwritten: perhaps its pages are not
                self._read_recovered(f, st, "not an SQLite database")
                return
            con = _connect(f)
        except (OSError, sqlite3.Error) as exc:
            raise _NotABag(f"cannot open ({exc})") from None
        try:
            try:
                tables = {
                    r[0] for r in con.execute("SELECT name FROM sqlite_master WHERE type='table'")
                }
                cols = {r[1] for r in con.execute("PRAGMA table_info(topics)")}
                q = "SELECT id, name, type, serialization_format"
                q += ", offered_qos_profiles" if "offered_qos_profiles" in cols else ", ''"
                topic_rows = con.execute(q + " FROM topics ORDER BY id").fetchall()
            except sqlite3.Error as exc:
                why = f"database unreadable ({exc})"
                self._read_recovered(f, st, why)
                return
            if not {"topics", "messages"} <= tables:
                raise _NotABag("no rosbag2 topics/messages tables")
            if "message_definitions" in tables:
                try:
                    for ttype, enc, text in con.execute(
                        "SELECT topic_type, encoding, encoded_message_definition "
                        "FROM message_definitions"
                    ):
                        if isinstance(ttype, str) and isinstance(text, str) and text.strip():
                            st.defs.setdefault(ttype, (str(enc), text))
                except sqlite3.Error as exc:
                    st.damage.warn(f"{f.name}: message_definitions unreadable ({exc}); ignored")
            read_ids = _topic_slots(topic_rows, lambda tid: self._count(con, tid), st, f)
            if read_ids:
                fast = _fast_rows(f, con)
                if fast is not None:
                    # a lone storage file: fixed-layout topics go straight into columns
                    store = typestore(st.defs)[0] if single else None
                    rows_found = list(fast)
                    del fast
                    split_fast(rows_found, read_ids, store)  # empties rows_found
                    # Cut every topic's rows out now and let the file mapping go: holding the
                    # mapped file while decoding costs more memory than the rows themselves.
                    for tr in read_ids.values():
                        tr.cut()
                else:
                    self._messages(con, read_ids, f, st.damage, st.want is None)
        finally:
            con.close()

    @staticmethod
    def _read_recovered(f: Path, st: _DbRead, why: str) -> None:
        """A db3 SQLite cannot read: its topics, definitions and messages from its pages
        (:mod:`cubelog.parsers.ros2_recover`), with a warning.

        Raises:
            _NotABag: When no topic row is found.
        """
        damage = st.damage
        found = recover(f)
        if not found.topics:
            extra = f"; {len(found.messages)} message rows but no topic" if found.messages else ""
            raise _NotABag(f"{why}{extra}")
        for mtype, (enc, text) in found.definitions.items():
            if text.strip():
                st.defs.setdefault(mtype, (enc, text))
        per_topic = Counter(t for t, _ts, _d in found.messages.values())
        topic_rows = [(tid, *row) for tid, row in sorted(found.topics.items())]
        read_ids = _topic_slots(topic_rows, per_topic.__getitem__, st, f)
        kept = [v for _, v in sorted(found.messages.items()) if v[0] in read_ids]
        orphans = sum(n for t, n in per_topic.items() if t not in found.topics)
        damage.truncated = True
        damage.bad_frames += found.bad_pages + orphans
        lost = f", {found.bad_pages} page(s) with unreadable rows" if found.bad_pages else ""
        wal = f.with_name(f.name + "-wal")
        if wal.is_file() and wal.stat().st_size > 0:
            lost += f"; the rows in {wal.name} are not read"
        if orphans:
            lost += f", {orphans} message row(s) of a topic not found skipped"
        damage.warn(
            f"{f.name}: {why}; {len(found.messages)} message rows of "
            f"{len(found.topics)} topics recovered from its {found.pages} pages{lost}"
        )
        Reader._file_rows(kept, read_ids, f, damage)

    @staticmethod
    def _count(con: sqlite3.Connection, tid: int) -> int:
        try:
            row = con.execute("SELECT COUNT(*) FROM messages WHERE topic_id = ?", (tid,)).fetchone()
            return int(row[0])
        except (sqlite3.Error, TypeError, ValueError, OverflowError):
            return 0

    @staticmethod
    def _rows_in_pieces(
        con: sqlite3.Connection, q: str, damage: Damage, f: Path
    ) -> list[tuple[Any, ...]]:
        """Rows of a damaged table, by rowid ranges, skipping the ranges that fail."""
        try:
            lo, hi = con.execute("SELECT min(id), max(id) FROM messages").fetchone()
            lo, hi = int(lo), int(hi)
        except (sqlite3.Error, TypeError, ValueError):
            return []
        rows: list[tuple[Any, ...]] = []
        step = max(1, (hi - lo + 1) // 64)
        for a in range(lo, hi + 1, step):
            try:
                rows.extend(con.execute(q + " AND id >= ? AND id < ? ORDER BY id", (a, a + step)))
            except (sqlite3.Error, OverflowError):
                damage.bad_frames += 1
        return rows

    @staticmethod
    def _messages(
        con: sqlite3.Connection,
        topics: Mapping[int, TopicRows],
        f: Path,
        damage: Damage,
        all_topics: bool = True,
    ) -> None:
        """All messages of the wanted topics in one scan (rowid order), split per topic."""
        if not topics:
            return
        q = "SELECT topic_id, timestamp, data FROM messages WHERE 1"
        if not all_topics:
            q += " AND topic_id IN (" + ",".join(str(int(t)) for t in topics) + ")"
        gc_was = gc.isenabled()
        gc.disable()  # millions of row tuples: the cyclic GC would rescan them again and again
        try:
            Reader._split_rows(con, q, topics, f, damage, all_topics)
        finally:
            if gc_was:
                gc.enable()

    @staticmethod
    def _split_rows(
        con: sqlite3.Connection,
        q: str,
        topics: Mapping[int, TopicRows],
        f: Path,
        damage: Damage,
        all_topics: bool,
    ) -> None:
        try:
            rows = con.execute(q + " ORDER BY id").fetchall()
        except sqlite3.Error as exc:
            damage.truncated = True
            rows = Reader._rows_in_pieces(con, q, damage, f)
            found = [  # the same topics as the query's, to compare like with like
                v for _, v in sorted(recover(f).messages.items()) if all_topics or v[0] in topics
            ]
            if len(found) > len(rows):
                rows = found
                how = "its rows read from its pages"
            else:
                how = "read in pieces"
            damage.warn(f"{f.name}: the messages table is damaged ({exc}); {how}")
        if all_topics:
            try:
                total = int(con.execute("SELECT count(*) FROM messages").fetchone()[0])
            except (sqlite3.Error, TypeError, ValueError):
                total = len(rows)
            if total > len(rows):
                damage.bad_frames += total - len(rows)
                damage.warn(f"{f.name}: {total - len(rows)} message row(s) unreadable; skipped")
        Reader._file_rows(rows, topics, f, damage)

    @staticmethod
    def _file_rows(
        rows: list[tuple[Any, ...]], topics: Mapping[int, TopicRows], f: Path, damage: Damage
    ) -> None:
        """(topic id, timestamp, data) rows, in rowid order, to their topics (by time)."""
        if not rows:
            return
        tid_t, ts_t, data_t = zip(*rows, strict=True)
        del rows
        try:
            tids = np.fromiter(tid_t, dtype=np.int64, count=len(tid_t))
            times = np.fromiter(ts_t, dtype=np.int64, count=len(ts_t))
        except (TypeError, ValueError, OverflowError):  # a damaged database: check each row
            ok = [
                type(a) is int
                and type(b) is int
                and -(2**63) <= b < 2**63
                and -(2**63) <= a < 2**63
                for a, b in zip(tid_t, ts_t, strict=True)
            ]
            lost = len(ok) - sum(ok)
            damage.bad_frames += lost
            damage.warn(f"{f.name}: {lost} message row(s) with a bad topic id or time; skipped")
            tids = np.array([a if o else -1 for a, o in zip(tid_t, ok, strict=True)], np.int64)
            times = np.array([b if o else 0 for b, o in zip(ts_t, ok, strict=True)], np.int64)
        del tid_t, ts_t
        order = np.argsort(tids, kind="stable")
        st = tids[order]
        bounds = np.flatnonzero(np.diff(st)) + 1
        starts = np.concatenate(([0], bounds))
        ends = np.concatenate((bounds, [len(st)]))
        for s0, e0 in zip(starts.tolist(), ends.tolist(), strict=True):
            tid = int(st[s0])
            tr = topics.get(tid)
            if tr is None:
                continue
            idx = order[s0:e0]
            idx = idx[np.argsort(times[idx], kind="stable")]
            tr.times.append(times[idx])
            tr.payloads.extend([data_t[i] for i in idx.tolist()])

    @staticmethod
    def _check_yaml(
        bag: BagInfo,
        rows: Mapping[str, TopicRows],
        skipped: Mapping[str, tuple[str, int]],
        damage: Damage,
    ) -> None:
        if not bag.yaml:
            return
        problems: list[str] = []
        db_counts = {n: tr.count() for n, tr in rows.items()}
        db_counts.update({n: c for n, (_, c) in skipped.items()})
        for name, count in bag.yaml_counts.items():
            if name not in db_counts:
                problems.append(f"{name} is not in the database")
            elif db_counts[name] != count and name in rows:
                problems.append(f"{name} has {db_counts[name]} messages, not {count}")
        for name, tr in rows.items():
            tm = bag.yaml_topics.get(name)
            if tm is None:
                problems.append(f"{name} is missing from metadata.yaml")
                continue
            if str(tm.get("type", tr.msgtype)) != tr.msgtype:
                problems.append(f"{name} has type {tr.msgtype}, not {tm.get('type')}")
            yqos = tm.get("offered_qos_profiles")
            if isinstance(yqos, str) and tr.qos and yqos.strip() != tr.qos.strip():
                problems.append(f"QoS of {name} differs")
        if problems:
            damage.warn(
                "metadata.yaml disagrees with the database (the database was read): "
                + "; ".join(problems)
            )


@dataclass
class _DbRead:
    """What the storage files of one bag read into: the wanted topics (None: all), their rows,
    the topics skipped (type, messages), the message definitions found, the damage."""

    want: set[str] | None
    damage: Damage
    rows: dict[str, TopicRows] = field(default_factory=dict)
    skipped: dict[str, tuple[str, int]] = field(default_factory=dict)
    defs: dict[str, tuple[str, str]] = field(default_factory=dict)


def _topic_slots(
    topic_rows: Sequence[tuple[Any, ...]], count: Callable[[Any], int], st: _DbRead, f: Path
) -> dict[int, TopicRows]:
    """The topics table's rows ``(id, name, type, format, qos)`` of one db3 to the bag's topics:
    the wanted ones get (or join) their :class:`TopicRows`, the others are counted as skipped
    (``count(id)`` messages); a name seen before with another type is skipped with a warning.

    Returns:
        Topic id -> the rows its messages go to.
    """
    read_ids: dict[int, TopicRows] = {}
    for tid, name, mtype, fmt, qos in topic_rows:
        name, mtype = str(name), str(mtype)
        if st.want is not None and name not in st.want:
            prev = st.skipped.get(name, (mtype, 0))
            st.skipped[name] = (mtype, prev[1] + count(tid))
            continue
        tr = st.rows.setdefault(name, TopicRows(mtype, str(fmt or ""), qos=str(qos or "")))
        if tr.msgtype != mtype:
            st.damage.warn(f"{name}: type {mtype} in {f.name} differs from {tr.msgtype}")
            continue
        if isinstance(tid, int):
            read_ids[tid] = tr
    return read_ids


class _NotABag(Exception):
    """A storage file that is not a readable rosbag2 database."""


_TIME_CHECKS = ("timestamps not in order; sorted", "duplicate timestamp(s)", "stamped 0")


def _concat(parts: list[Topic], damage: Damage) -> Topic:
    """One topic from its pieces in the files of a split bag, time-checked once."""
    a = parts[0]
    keys = [k for k in a.columns if all(k in p.columns for p in parts[1:])]
    t = Topic(
        a.name,
        a.type,
        np.concatenate([p.time_ns for p in parts]),
        {k: np.concatenate([p.columns[k] for p in parts]) for k in keys},
        a.frame_id,
        a.units,
        a.static,
    )
    return check_times(t, damage)

"""ROS 2 bags (rosbag2): reader for sqlite3 and mcap storage, and a writer (sqlite3).

Reading
    A bag is a folder with ``metadata.yaml`` and its storage files, or a lone ``.db3``.
    sqlite3 storage is read directly, not through rosbags: the ``topics`` table and, when
    present, the ``message_definitions`` table with the ``sqlite3`` module; the ``messages``
    table by walking the database's B-tree pages with numpy (:func:`_fast_rows`: no Python
    object per message), or with one ``sqlite3`` scan when the file is not in that plain shape
    (overflow pages, a pending ``-wal``, damage). Messages are ordered per topic by receive
    timestamp. The ``message_definitions`` are registered on top of the
    ROS 2 Humble types (:func:`cubelog.parsers.rostypes.typestore_for`). This reads bags whose
    ``metadata.yaml`` disagrees with the database (the ``talker`` test bag, which rosbags'
    ``AnyReader`` reads as empty); the disagreement is reported in ``damage.warnings``. Every
    ``.db3`` listed in ``metadata.yaml`` is read (by basename when the listed path does not
    exist, as old rosbag2 wrote the folder name into it); topics spread over several files are
    joined. mcap storage is delegated to :class:`cubelog.parsers.mcap.Reader`, file by file.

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
"""

from __future__ import annotations

import gc
import sqlite3
from collections.abc import Collection, Mapping, MutableMapping, Sequence
from dataclasses import dataclass, field
from functools import lru_cache
from pathlib import Path
from typing import Any

import numpy as np

from cubelog.errors import LogFormatError
from cubelog.parsers import cdr, rostypes
from cubelog.parsers.base import Damage, LogMeta, ParsedLog, Progress, ReaderBase, check_times
from cubelog.table import Topic

FORMAT = "ros2"
SQLITE_MAGIC = b"SQLite format 3\x00"
MCAP_MAGIC = b"\x89MCAP0\r\n"

__all__ = ["FORMAT", "Reader", "decode_topic", "detect", "write"]


# ---------------------------------------------------------------- detection


def _is_rosbag_db(path: Path) -> bool:
    try:
        with path.open("rb") as f:
            if f.read(16) != SQLITE_MAGIC:
                return False
        con = sqlite3.connect(_uri(path), uri=True)
        try:
            names = {r[0] for r in con.execute("SELECT name FROM sqlite_master WHERE type='table'")}
        finally:
            con.close()
    except (OSError, sqlite3.Error, ValueError):
        return False
    return {"topics", "messages"} <= names


def _uri(path: Path) -> str:
    return path.resolve().as_uri() + "?mode=ro&immutable=1"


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


def detect(path: Path, head: bytes) -> bool:
    """Whether ``path`` is a ROS 2 bag.

    Args:
        path: A folder (a bag when it holds ``metadata.yaml``, or a rosbag2 ``.db3``/``.mcap``),
            a ``.db3`` file (SQLite with ``topics`` and ``messages`` tables) or an ``.mcap``
            beside a ``metadata.yaml``.
        head: The first bytes of a file (empty for a folder).

    Returns:
        True for a ROS 2 bag.
    """
    p = Path(path)
    try:
        if p.is_dir():
            if (p / "metadata.yaml").is_file():
                return True
            return any(_is_rosbag_db(f) for f in sorted(p.glob("*.db3")))
        if head.startswith(SQLITE_MAGIC):
            return _is_rosbag_db(p)
        if head.startswith(MCAP_MAGIC):
            return (p.parent / "metadata.yaml").is_file()
    except OSError:
        return False
    return False


# ---------------------------------------------------------------- decoding (shared with ros1)


@lru_cache(maxsize=32)
def _store(defs: tuple[tuple[str, str, str], ...], ros1: bool) -> tuple[Any, dict[str, str]]:
    failed: dict[str, str] = {}
    store = rostypes.typestore_for({t: (e, d) for t, e, d in defs}, ros1=ros1, failed=failed)
    return store, failed


def typestore(
    defs: Mapping[str, tuple[str, str]], *, ros1: bool = False
) -> tuple[Any, dict[str, str]]:
    """A (cached) typestore with embedded definitions on top of the stock types.

    Args:
        defs: Message type to (encoding, definition text).
        ros1: Start from ROS 1 Noetic instead of ROS 2 Humble.

    Returns:
        (typestore, failed definitions with reasons). Do not modify the store.
    """
    key = tuple(sorted((k, v[0], v[1]) for k, v in defs.items()))
    return _store(key, ros1)


def decode_topic(
    store: Any,
    name: str,
    msgtype: str,
    log_time_ns: np.ndarray,
    payloads: Sequence[bytes] | np.ndarray,
    damage: Damage,
    *,
    ros1: bool = False,
) -> Topic:
    """Decode all messages of one topic to a :class:`Topic`.

    Bulk decoding with a layout from the first message; per-message decoding when the
    messages differ in shape; undecodable messages are dropped with a warning.

    Args:
        store: rosbags typestore that knows ``msgtype``.
        name: Topic name.
        msgtype: Message type (``pkg/msg/Type``).
        log_time_ns: Receive (bag) time of each message, int64 ns.
        payloads: Serialised messages (CDR, or ROS 1 when ``ros1``).
        damage: Where to record dropped messages and time problems.
        ros1: ROS 1 serialisation.

    Returns:
        The topic (sorted by time, see :func:`check_times`).
    """
    times = np.asarray(log_time_ns, dtype=np.int64)
    bad: list[int] = []
    data: Sequence[bytes] | np.ndarray = payloads
    n = len(payloads)
    if isinstance(payloads, np.ndarray):
        columns, static, _bulk = cdr.decode_auto(store, msgtype, payloads, ros1=ros1, bad=bad)
        return _finish_topic(name, msgtype, times, columns, static, bad, damage)
    try:
        joined = b"".join(payloads)
    except TypeError:  # a damaged database can hold other types than blobs
        keep = [i for i, p in enumerate(payloads) if type(p) is bytes]
        lost = n - len(keep)
        damage.bad_frames += lost
        damage.warn(f"{name}: {lost} message(s) without binary data; dropped")
        payloads = [payloads[i] for i in keep]
        times = times[keep]
        data = payloads
        n = len(payloads)
        joined = b"".join(payloads)
    if n > 1:
        sizes = np.fromiter(map(len, payloads), dtype=np.int64, count=n)
        if sizes[0] > 0 and np.all(sizes == sizes[0]):
            # one message size: hand over one (n, size) array, joined once
            data = np.frombuffer(joined, dtype=np.uint8).reshape(n, int(sizes[0]))
    del joined
    columns, static, _bulk = cdr.decode_auto(store, msgtype, data, ros1=ros1, bad=bad)
    return _finish_topic(name, msgtype, times, columns, static, bad, damage)


def _finish_topic(
    name: str,
    msgtype: str,
    times: np.ndarray,
    cols: MutableMapping[str, np.ndarray],
    static: dict[str, object],
    bad: list[int],
    damage: Damage,
) -> Topic:
    columns = cols  # keep a lazy mapping lazy: columns are copied out when first used
    if bad:
        damage.bad_frames += len(bad)
        damage.warn(f"{name}: {len(bad)} message(s) cannot be deserialised; dropped")
        keep = np.ones(len(times), dtype=bool)
        keep[bad] = False
        times = times[keep]
    time_ns = cdr.header_time_ns(columns, times)
    for k in ("header.seq",):
        columns.pop(k, None)
    frame = static.pop("header.frame_id", "")
    topic = Topic(name, msgtype, time_ns, columns, str(frame) if frame else "", {}, static)
    return check_times(topic, damage)


# ---------------------------------------------------------------- bag metadata


@dataclass
class _BagInfo:
    storage: str = ""
    files: list[Path] = field(default_factory=list)
    yaml: dict[str, Any] = field(default_factory=dict)
    yaml_topics: dict[str, dict[str, Any]] = field(default_factory=dict)
    yaml_counts: dict[str, int] = field(default_factory=dict)


def _load_yaml(path: Path) -> dict[str, Any]:
    from ruamel.yaml import YAML

    data = YAML(typ="safe").load(path.read_text(encoding="utf-8", errors="replace"))
    if not isinstance(data, dict):
        raise ValueError("metadata.yaml is not a mapping")
    info = data.get("rosbag2_bagfile_information", data)
    if not isinstance(info, dict):
        raise ValueError("metadata.yaml has no rosbag2_bagfile_information")
    return info


def _bag_info(path: Path, damage: Damage) -> _BagInfo:
    bag = _BagInfo()
    folder = path if path.is_dir() else path.parent
    meta_path = folder / "metadata.yaml"
    if meta_path.is_file():
        try:
            bag.yaml = _load_yaml(meta_path)
        except Exception as exc:  # ruamel raises many kinds on bad YAML
            damage.warn(f"metadata.yaml cannot be read ({type(exc).__name__}); ignored")
    y = bag.yaml
    bag.storage = str(y.get("storage_identifier", "") or "")
    for item in y.get("topics_with_message_count", []) or []:
        try:
            tm = item["topic_metadata"]
            bag.yaml_topics[str(tm["name"])] = dict(tm)
            bag.yaml_counts[str(tm["name"])] = int(item.get("message_count", 0))
        except (KeyError, TypeError, ValueError):
            continue
    if path.is_file():
        bag.files = [path]
    else:
        listed = [str(p) for p in (y.get("relative_file_paths") or []) if isinstance(p, str)]
        for rel in listed:
            cand = folder / rel
            if not cand.is_file():
                cand = folder / Path(rel).name
            if cand.is_file():
                bag.files.append(cand)
            else:
                damage.warn(f"storage file {rel} listed in metadata.yaml is missing")
        if not bag.files:
            bag.files = sorted(folder.glob("*.db3")) or sorted(folder.glob("*.mcap"))
    if not bag.storage and bag.files:
        bag.storage = "mcap" if bag.files[0].suffix == ".mcap" else "sqlite3"
    return bag


# ---------------------------------------------------------------- reader


@dataclass
class _TopicRows:
    msgtype: str
    fmt: str
    times: list[np.ndarray] = field(default_factory=list)
    payloads: list[bytes] = field(default_factory=list)
    qos: str = ""
    arrays: list[np.ndarray] = field(default_factory=list)
    array_times: list[np.ndarray] = field(default_factory=list)
    """Fixed-size messages as ``(n, size)`` arrays (from the page reader), before ``payloads``."""

    lazy: list[tuple[np.ndarray, np.ndarray, int]] = field(default_factory=list)
    """Fixed-size messages not cut out yet: (file bytes, positions, size); see ``arrays``."""

    def cut(self) -> None:
        """Copy the fixed-size parts found by the page reader out of the file."""
        self.arrays.extend(_gather_rows(raw, pos, size) for raw, pos, size in self.lazy)
        self.lazy = []

    def messages(self) -> Sequence[bytes] | np.ndarray:
        """All messages: one array when every part is one array width, else bytes.

        Parts found by the page reader that :meth:`cut` has not copied yet are copied now.
        """
        self.cut()
        if self.arrays and not self.payloads:
            widths = {a.shape[1] for a in self.arrays}
            if len(widths) == 1:
                return self.arrays[0] if len(self.arrays) == 1 else np.concatenate(self.arrays)
        out: list[bytes] = []
        for a in self.arrays:
            out.extend(cdr.as_payloads(a))
        out.extend(self.payloads)
        return out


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
        bag = _bag_info(self.path, damage)
        if not bag.files:
            raise LogFormatError(self.path, "no .db3 or .mcap storage file in the bag")
        meta = LogMeta()
        meta.metadata["rosbag2"] = _yaml_facts(bag)
        _custom_data(bag.yaml.get("custom_data"), meta)
        if bag.storage == "mcap" or all(f.suffix == ".mcap" for f in bag.files):
            log = self._read_mcap(bag, topics, progress, damage, meta)
        else:
            log = self._read_sqlite(bag, topics, progress, damage, meta)
        return log

    # -- mcap storage

    def _read_mcap(
        self,
        bag: _BagInfo,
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
        bag: _BagInfo,
        topics: Collection[str] | None,
        progress: Progress | None,
        damage: Damage,
        meta: LogMeta,
    ) -> ParsedLog:
        want = set(topics) if topics is not None else None
        rows: dict[str, _TopicRows] = {}
        skipped: dict[str, tuple[str, int]] = {}
        defs: dict[str, tuple[str, str]] = {}
        total = sum(f.stat().st_size for f in bag.files)
        done = 0
        read_any = False
        errors: list[str] = []
        for f in bag.files:
            try:
                self._read_db(f, want, rows, skipped, defs, damage)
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
            n = sum(len(t) for t in tr.times + tr.array_times)
            if tr.fmt and tr.fmt != "cdr":
                result.undecoded[name] = (tr.msgtype, n)
                damage.warn(f"{name}: serialization format {tr.fmt!r} is not CDR; not decoded")
                continue
            if tr.msgtype not in store.fielddefs:
                result.undecoded[name] = (tr.msgtype, n)
                why = failed.get(tr.msgtype, "not in the ROS 2 Humble types or the bag")
                damage.warn(f"{name}: unknown message type {tr.msgtype} ({why}); not decoded")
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

    def _read_db(
        self,
        f: Path,
        want: set[str] | None,
        rows: dict[str, _TopicRows],
        skipped: dict[str, tuple[str, int]],
        defs: dict[str, tuple[str, str]],
        damage: Damage,
    ) -> None:
        try:
            with f.open("rb") as fh:
                if fh.read(16) != SQLITE_MAGIC:
                    raise _NotABag("not an SQLite database")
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
                raise _NotABag(f"database unreadable ({exc})") from None
            if not {"topics", "messages"} <= tables:
                raise _NotABag("no rosbag2 topics/messages tables")
            if "message_definitions" in tables:
                try:
                    for ttype, enc, text in con.execute(
                        "SELECT topic_type, encoding, encoded_message_definition "
                        "FROM message_definitions"
                    ):
                        if isinstance(ttype, str) and isinstance(text, str) and text.strip():
                            defs.setdefault(ttype, (str(enc), text))
                except sqlite3.Error as exc:
                    damage.warn(f"{f.name}: message_definitions unreadable ({exc}); ignored")
            read_ids: dict[int, _TopicRows] = {}
            for tid, name, mtype, fmt, qos in topic_rows:
                name, mtype = str(name), str(mtype)
                if want is not None and name not in want:
                    n = self._count(con, tid)
                    prev = skipped.get(name, (mtype, 0))
                    skipped[name] = (mtype, prev[1] + n)
                    continue
                tr = rows.setdefault(name, _TopicRows(mtype, str(fmt or ""), qos=str(qos or "")))
                if tr.msgtype != mtype:
                    damage.warn(f"{name}: type {mtype} in {f.name} differs from {tr.msgtype}")
                    continue
                if isinstance(tid, int):
                    read_ids[tid] = tr
            if read_ids:
                fast = _fast_rows(f, con)
                if fast is not None:
                    _split_fast(fast, read_ids)
                    del fast
                    # Cut every topic's rows out now and let the file mapping go: holding the
                    # mapped file while decoding costs more memory than the rows themselves.
                    for tr in read_ids.values():
                        tr.cut()
                else:
                    self._messages(con, read_ids, f, damage, want is None)
        finally:
            con.close()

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
        topics: Mapping[int, _TopicRows],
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
        topics: Mapping[int, _TopicRows],
        f: Path,
        damage: Damage,
        all_topics: bool,
    ) -> None:
        try:
            rows = con.execute(q + " ORDER BY id").fetchall()
        except sqlite3.Error as exc:
            damage.truncated = True
            damage.warn(f"{f.name}: the messages table is damaged ({exc}); read in pieces")
            rows = Reader._rows_in_pieces(con, q, damage, f)
        if all_topics:
            try:
                total = int(con.execute("SELECT count(*) FROM messages").fetchone()[0])
            except (sqlite3.Error, TypeError, ValueError):
                total = len(rows)
            if total > len(rows):
                damage.bad_frames += total - len(rows)
                damage.warn(f"{f.name}: {total - len(rows)} message row(s) unreadable; skipped")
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
        bag: _BagInfo,
        rows: Mapping[str, _TopicRows],
        skipped: Mapping[str, tuple[str, int]],
        damage: Damage,
    ) -> None:
        if not bag.yaml:
            return
        problems: list[str] = []
        db_counts = {n: sum(len(t) for t in tr.times + tr.array_times) for n, tr in rows.items()}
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


class _NotABag(Exception):
    """A storage file that is not a readable rosbag2 database."""


def _yaml_facts(bag: _BagInfo) -> dict[str, str]:
    y = bag.yaml
    facts: dict[str, str] = {"storage_identifier": bag.storage}
    for key in ("version", "message_count", "ros_distro", "compression_format", "compression_mode"):
        if key in y and y[key] is not None:
            facts[key] = str(y[key])
    for key, sub, out in (
        ("duration", "nanoseconds", "duration_ns"),
        ("starting_time", "nanoseconds_since_epoch", "starting_time_ns"),
    ):
        v = y.get(key)
        if isinstance(v, dict) and sub in v:
            facts[out] = str(v[sub])
    facts["files"] = ", ".join(f.name for f in bag.files)
    return facts


def _custom_data(custom: object, meta: LogMeta) -> None:
    if not isinstance(custom, dict):
        return
    for key, value in custom.items():
        rec, sep, sub = str(key).rpartition("/")
        if sep and rec and sub:
            if rec == "cubelog.params":
                try:
                    meta.params[sub] = float(value)
                except (TypeError, ValueError):
                    meta.metadata.setdefault(rec, {})[sub] = str(value)
                continue
            meta.metadata.setdefault(rec, {})[sub] = str(value)
        else:
            meta.metadata.setdefault("rosbag2.custom_data", {})[str(key)] = str(value)


# warnings of check_times that a merge of split files counts again over the whole topic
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


# ---------------------------------------------------------------- writer


def serialize_topic(store: Any, topic: Topic, *, ros1: bool = False) -> list[bytes]:
    """Serialise every row of a topic: bulk through a layout, else per message with rosbags.

    Args:
        store: rosbags typestore that knows ``topic.type``.
        topic: The topic (cubelog schema naming; see :mod:`cubelog.parsers.cdr`).
        ros1: ROS 1 serialisation.

    Returns:
        One serialised message per row.

    Raises:
        ValueError: When the type is unknown or a column is not a field of it.
    """
    try:
        layout = cdr.layout_for_topic(store, topic, ros1=ros1)
    except ValueError:
        if topic.type not in store.fielddefs:
            raise
        layout = None
    if layout is not None:
        return cdr.as_payloads(cdr.encode_bulk(layout, topic))
    return _serialize_each(store, topic, ros1)


def _serialize_each(store: Any, topic: Topic, ros1: bool) -> list[bytes]:
    """Slow path: build each message with rosbags (types that cannot be laid out flat)."""
    seq: dict[str, int] = {}
    for name in topic.columns:
        for m in cdr._INDEX_RE.finditer(name):
            key = name[: m.start()]
            seq[key] = max(seq.get(key, 0), int(m.group(1)) + 1)
    strings: dict[str, object] = dict(topic.static)
    if topic.frame_id:
        strings["header.frame_id"] = topic.frame_id
    ser = store.serialize_ros1 if ros1 else store.serialize_cdr
    out = []
    for i in range(len(topic)):
        msg = cdr.default_message(store, topic.type, seq, strings)
        for col, values in topic.columns.items():
            _set_path(msg, col, values[i])
        if hasattr(msg, "header"):
            t = int(topic.time_ns[i])
            msg.header.stamp.sec = t // 1_000_000_000
            msg.header.stamp.nanosec = t % 1_000_000_000
        out.append(bytes(ser(msg, topic.type)))
    return out


def _set_path(msg: Any, path: str, value: Any) -> None:
    parts = path.split(".")
    obj = msg
    for part in parts[:-1]:
        obj = _get_part(obj, part)
    last = parts[-1]
    m = cdr._INDEX_RE.search(last)
    if m:
        arr = getattr(obj, last[: m.start()])
        arr[int(m.group(1))] = value
    else:
        cur = getattr(obj, last)
        setattr(obj, last, type(cur)(value))


def _get_part(obj: Any, part: str) -> Any:
    m = cdr._INDEX_RE.search(part)
    if m:
        return getattr(obj, part[: m.start()])[int(m.group(1))]
    return getattr(obj, part)


def write(path: str | Path, topics: Sequence[Topic], meta: LogMeta | None = None) -> None:
    """Write topics as a rosbag2 folder (sqlite3 storage).

    Args:
        path: The bag folder to create; it must not exist (rosbags refuses to overwrite).
        topics: Topics in the cubelog schema naming (ROS 2 types from the Humble store).
        meta: Metadata and parameters, written to ``custom_data`` (see the module docstring).

    Raises:
        FileExistsError: When ``path`` exists.
        ValueError: For a topic whose type is unknown or whose columns are not its fields.
    """
    from rosbags.rosbag2 import Writer
    from rosbags.typesys import Stores, get_typestore

    meta = meta or LogMeta()
    path = Path(path)
    if path.exists():
        raise FileExistsError(f"{path} exists already")
    store = get_typestore(Stores.ROS2_HUMBLE)
    encoded = [serialize_topic(store, t) for t in topics]
    writer = Writer(path, version=9)
    for rec, kv in meta.metadata.items():
        if rec.startswith("rosbag2"):
            continue
        for key, value in kv.items():
            writer.set_custom_data(f"{rec}/{key}", str(value))
    for pname, pvalue in meta.params.items():
        writer.set_custom_data(f"cubelog.params/{pname}", repr(float(pvalue)))
    with writer:
        conns = [writer.add_connection(t.name, t.type, typestore=store) for t in topics]
        times = [np.asarray(t.time_ns, dtype=np.int64) for t in topics]
        allt = np.concatenate(times) if times else np.zeros(0, np.int64)
        tid = np.concatenate([np.full(len(t), i) for i, t in enumerate(times)]) if times else allt
        idx = np.concatenate([np.arange(len(t)) for t in times]) if times else allt
        order = np.lexsort((tid, allt))
        w = writer.write
        for k in order.tolist():
            i = int(tid[k])
            j = int(idx[k])
            w(conns[i], int(allt[k]), encoded[i][j])
    _quote_custom_data(path / "metadata.yaml")


def _quote_custom_data(path: Path) -> None:
    """Rewrite ``custom_data`` values of a written metadata.yaml in double quotes, so that a
    YAML 1.1 reader does not take ``on``, ``no`` or ``1.0`` for a boolean or a number."""
    from ruamel.yaml import YAML
    from ruamel.yaml.scalarstring import DoubleQuotedScalarString

    yaml = YAML(typ="rt")
    yaml.width = 4096
    doc = yaml.load(path.read_text(encoding="utf-8"))
    info = doc.get("rosbag2_bagfile_information", doc) if isinstance(doc, dict) else None
    custom = info.get("custom_data") if isinstance(info, dict) else None
    if not isinstance(custom, dict) or not custom:
        return
    for key in list(custom):
        custom[key] = DoubleQuotedScalarString(str(custom[key]))
    with path.open("w", encoding="utf-8") as f:
        yaml.dump(doc, f)


# ---------------------------------------------------------------- direct page reading (fast path)


class _NoFastPath(Exception):
    """The database is not in the simple shape the page reader handles (use sqlite3)."""


def _varints(buf: np.ndarray, pos: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Decode SQLite varints at ``pos`` (vectorised). Returns (values, lengths)."""
    n = len(buf)
    if len(pos) and (pos.min() < 0 or pos.max() >= n):
        raise _NoFastPath("varint outside the file")
    b = buf[pos]
    val = (b & 0x7F).astype(np.uint64)
    length = np.ones(len(pos), dtype=np.int64)
    cont = np.flatnonzero(b >= 0x80)
    k = 1
    while len(cont):
        at = pos[cont] + k
        if at.max() >= n:
            raise _NoFastPath("varint runs past the end of the file")
        bb = buf[at].astype(np.uint64)
        if k < 8:
            val[cont] = (val[cont] << np.uint64(7)) | (bb & np.uint64(0x7F))
            stop = bb < 0x80
        else:
            val[cont] = (val[cont] << np.uint64(8)) | bb
            stop = np.ones(len(cont), dtype=bool)
        length[cont[stop]] = k + 1
        cont = cont[~stop]
        k += 1
    return val.view(np.int64), length


_INT_SIZES = {1: 1, 2: 2, 3: 3, 4: 4, 5: 6, 6: 8}


def _be_ints(buf: np.ndarray, pos: np.ndarray, serial: np.ndarray) -> np.ndarray:
    """Integers of SQLite serial types 1-6, 8, 9 at ``pos`` (big endian, signed)."""
    if not np.isin(serial, [1, 2, 3, 4, 5, 6, 8, 9]).all():
        raise _NoFastPath("a column is not an integer")
    out = np.zeros(len(pos), dtype=np.int64)
    out[serial == 9] = 1
    for st_, size in _INT_SIZES.items():
        m = np.flatnonzero(serial == st_)
        if not len(m):
            continue
        p = pos if len(m) == len(pos) else pos[m]
        if p.max() + size > len(buf) or p.min() < 0:
            raise _NoFastPath("integer runs past the end of the file")
        b = _gather_rows(buf, p, size)
        if size in (1, 2, 4, 8):
            v = b.view(f">i{size}").reshape(-1).astype(np.int64)
        else:
            pad = np.zeros((len(b), 8), dtype=np.uint8)
            pad[:, 8 - size :] = b
            neg = b[:, 0] >= 0x80
            pad[neg, : 8 - size] = 0xFF  # sign extension
            v = pad.view(">i8").reshape(-1).astype(np.int64)
        out[m] = v
    return out


def _leaf_pages(buf: np.ndarray, root: int, page_size: int, n_pages: int) -> list[int]:
    """Table leaf pages of the B-tree at ``root``, in rowid order."""
    leaves: list[int] = []
    stack = [root]
    seen = 0
    while stack:
        page = stack.pop()
        seen += 1
        if not 1 <= page <= n_pages or seen > n_pages:
            raise _NoFastPath("bad page number")
        base = (page - 1) * page_size
        hdr = base + (100 if page == 1 else 0)
        kind = int(buf[hdr])
        if kind == 0x0D:
            leaves.append(page)
            continue
        if kind != 0x05:
            raise _NoFastPath(f"page {page} is not a table b-tree page")
        ncell = int(buf[hdr + 3]) << 8 | int(buf[hdr + 4])
        right = int.from_bytes(buf[hdr + 8 : hdr + 12].tobytes(), "big")
        ptr_at = hdr + 12 + 2 * np.arange(ncell, dtype=np.int64)
        if ncell and ptr_at[-1] + 2 > base + page_size:
            raise _NoFastPath("cell pointers past the page")
        ptrs = (buf[ptr_at].astype(np.int64) << 8) | buf[ptr_at + 1]
        cells = base + ptrs
        if ncell and (cells.max() + 4 > base + page_size):
            raise _NoFastPath("cell past the page")
        kid_b = np.ascontiguousarray(buf[cells[:, None] + np.arange(4, dtype=np.int64)])
        kids = np.append(kid_b.view(">u4").reshape(-1).astype(np.int64), right)
        if kids.min() < 1 or kids.max() > n_pages:
            raise _NoFastPath("bad child page number")
        kinds = buf[(kids - 1) * page_size + np.where(kids == 1, 100, 0)]
        if np.all(kinds == 0x0D):
            leaves.extend(kids.tolist())
            seen += len(kids)
            continue
        # depth first, left to right: push in reverse
        stack.extend(reversed(kids.tolist()))
    return leaves


def _fast_rows(
    path: Path, con: sqlite3.Connection
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray] | None:
    """Read the ``messages`` table by parsing the database pages with numpy.

    Returns:
        (topic ids, timestamps, data offsets, data lengths, the file as uint8), in rowid order,
        or None when the file is not in the plain shape this handles (then use sqlite3):
        a ``-wal`` file with content, another column layout, overflow pages, or any oddity.
    """
    wal = path.with_name(path.name + "-wal")
    if wal.exists() and wal.stat().st_size > 0:
        return None
    try:
        cols = [(r[1], r[5]) for r in con.execute("PRAGMA table_info(messages)")]
        if [c for c, _ in cols] != ["id", "topic_id", "timestamp", "data"] or cols[0][1] != 1:
            return None
        row = con.execute(
            "SELECT rootpage FROM sqlite_master WHERE type='table' AND name='messages'"
        ).fetchone()
        root = int(row[0])
        expect = int(con.execute("SELECT count(*) FROM messages").fetchone()[0])
    except (sqlite3.Error, TypeError, ValueError, IndexError):
        return None
    try:
        raw = np.asarray(np.memmap(path, dtype=np.uint8, mode="r"))
        if len(raw) < 100:
            return None
        page_size = int(raw[16]) << 8 | int(raw[17])
        if page_size == 1:
            page_size = 65536
        if page_size < 512 or page_size & (page_size - 1):
            return None
        usable = page_size - int(raw[20])
        n_pages = len(raw) // page_size
        leaves = np.array(_leaf_pages(raw, root, page_size, n_pages), dtype=np.int64)
        if len(leaves) == 0:
            return None
        base = (leaves - 1) * page_size
        hdr = base + np.where(leaves == 1, 100, 0)
        ncell = (raw[hdr + 3].astype(np.int64) << 8) | raw[hdr + 4]
        total = int(ncell.sum())
        if total != expect:
            return None
        if total == 0:
            z = np.zeros(0, np.int64)
            return z, z, z, z, raw
        page_of = np.repeat(np.arange(len(leaves)), ncell)
        first = np.concatenate(([0], np.cumsum(ncell)[:-1]))
        k = np.arange(total, dtype=np.int64) - first[page_of]
        ptr_at = hdr[page_of] + 8 + 2 * k
        ptrs = (raw[ptr_at].astype(np.int64) << 8) | raw[ptr_at + 1]
        cell = base[page_of] + ptrs
        del k, ptr_at, ptrs  # 1 M rows: every int64 temporary is 8 MB
        plen, l1 = _varints(raw, cell)
        _rowid, l2 = _varints(raw, cell + l1)
        if np.any(plen > usable - 35) or np.any(plen < 0):
            return None  # overflow pages: let sqlite do it
        rec = cell + l1 + l2
        end = rec + plen
        if np.any(end > base[page_of] + page_size):
            return None
        del cell, l1, l2, _rowid, page_of
        hlen, h1 = _varints(raw, rec)
        s_id, a1 = _varints(raw, rec + h1)
        s_tid, a2 = _varints(raw, rec + h1 + a1)
        s_ts, a3 = _varints(raw, rec + h1 + a1 + a2)
        s_data, a4 = _varints(raw, rec + h1 + a1 + a2 + a3)
        if np.any(h1 + a1 + a2 + a3 + a4 != hlen) or np.any(s_id != 0):
            return None
        if np.any((s_data < 12) | (s_data % 2 != 0)):
            return None  # data that is not a blob
        sizes = {**_INT_SIZES, 0: 0, 8: 0, 9: 0}
        size_of = np.vectorize(lambda s: sizes.get(int(s), -1), otypes=[np.int64])
        u_tid, inv_tid = np.unique(s_tid, return_inverse=True)
        u_ts, inv_ts = np.unique(s_ts, return_inverse=True)
        w_tid = size_of(u_tid)[inv_tid]
        w_ts = size_of(u_ts)[inv_ts]
        if np.any(w_tid < 0) or np.any(w_ts < 0):
            return None
        body = rec + hlen
        del rec, h1, a1, a2, a3, a4
        tids = _be_ints(raw, body, s_tid)
        times = _be_ints(raw, body + w_tid, s_ts)
        dpos = body + w_tid + w_ts
        dlen = (s_data - 12) // 2
        if np.any(dpos + dlen != end):
            return None
    except _NoFastPath:
        return None
    except (IndexError, ValueError, OverflowError, MemoryError):
        return None
    return tids, times, dpos, dlen, raw


def _gather_rows(raw: np.ndarray, pos: np.ndarray, size: int) -> np.ndarray:
    """``(len(pos), size)`` uint8 array of the ``size`` bytes at each position.

    Raises:
        _NoFastPath: When a row would run past the end of ``raw``.
    """
    if len(pos) and (pos.min() < 0 or pos.max() + size > len(raw)):
        raise _NoFastPath("row outside the file")
    windows = np.lib.stride_tricks.sliding_window_view(raw, size)
    return windows[pos]


def _split_fast(
    fast: tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray],
    topics: Mapping[int, _TopicRows],
) -> None:
    """Split the page reader's rows per topic, ordered by receive time (stable)."""
    tids, times, dpos, dlen, raw = fast
    if len(tids) == 0:
        return
    order = np.argsort(tids, kind="stable")
    st = tids[order]
    bounds = np.flatnonzero(np.diff(st)) + 1
    starts = np.concatenate(([0], bounds))
    ends = np.concatenate((bounds, [len(st)]))
    mv = raw.data
    for s0, e0 in zip(starts.tolist(), ends.tolist(), strict=True):
        tr = topics.get(int(st[s0]))
        if tr is None:
            continue
        idx = order[s0:e0]
        idx = idx[np.argsort(times[idx], kind="stable")]
        lens = dlen[idx]
        if len(idx) and lens[0] > 0 and np.all(lens == lens[0]):
            tr.lazy.append((raw, dpos[idx], int(lens[0])))
            tr.array_times.append(times[idx])
        else:
            tr.times.append(times[idx])
            tr.payloads.extend(
                bytes(mv[a : a + n]) for a, n in zip(dpos[idx].tolist(), lens.tolist(), strict=True)
            )

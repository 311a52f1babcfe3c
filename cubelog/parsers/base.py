"""What every format module returns, and the small protocol it follows.

Each format lives in one module of ``cubelog.parsers`` and provides:

- ``FORMAT``: its short name (``"mcap"``, ``"ros1"``, ``"ros2"``, ``"tlog"``, ``"dataflash"``,
  ``"ulog"``, ``"parquet"``, ``"csv"``).
- ``detect(path: Path, head: bytes) -> bool``: whether the content (never the extension alone)
  is this format. ``head`` is the first 64 bytes (empty for a folder).
- ``class Reader``: ``Reader(path)`` is a context manager with ``open()``, ``close()`` and
  ``read(topics: Collection[str] | None = None, progress: Progress | None = None) -> ParsedLog``.
- optionally ``write(path, topics: Sequence[Topic], meta: LogMeta) -> None``.

Readers raise :class:`cubelog.errors.LogFormatError` (file and byte offset) for input they cannot
read at all; a damaged but partly readable input is returned with its losses in ``damage``.
"""

from __future__ import annotations

import os
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Self

import numpy as np
import numpy.typing as npt

from cubelog.table import Topic

Progress = Callable[[int, int], None]
"""Called as ``progress(done, total)`` in bytes (or messages) while a reader works."""


@dataclass
class Damage:
    """What a reader found wrong and what was lost.

    Attributes:
        warnings: One human sentence each, naming what was lost and where.
        bad_frames: Frames or records skipped for a bad CRC, header or length.
        bytes_skipped: Bytes passed over while resynchronising.
        truncated: The file ends inside a record.
        unsorted_topics: Topics whose timestamps were not monotonic (sorted on read).
        zero_timestamps: Topic name to number of messages stamped 0.
        duplicate_timestamps: Topic name to number of repeated timestamps.
        time_outliers: Topic name to number of samples dropped because their time disagrees
            with their neighbours' (a bit-flipped or garbage stamp far outside the topic's span).
    """

    warnings: list[str] = field(default_factory=list)
    bad_frames: int = 0
    bytes_skipped: int = 0
    truncated: bool = False
    unsorted_topics: list[str] = field(default_factory=list)
    zero_timestamps: dict[str, int] = field(default_factory=dict)
    duplicate_timestamps: dict[str, int] = field(default_factory=dict)
    time_outliers: dict[str, int] = field(default_factory=dict)

    def warn(self, message: str) -> None:
        """Record one warning."""
        self.warnings.append(message)

    @property
    def ok(self) -> bool:
        """No damage found."""
        return not self.warnings and not self.bad_frames and not self.truncated


@dataclass
class LogMeta:
    """Everything in a log that is not a topic.

    Attributes:
        metadata: Named key/value records (MCAP metadata records, bag metadata, ULog info).
            The cubelog synthetic logs store ``cubelog.vehicle`` and ``cubelog.scenario`` here,
            each with a ``toml`` key holding the full TOML text.
        params: Firmware parameters by name (ArduPilot PARM/PARAM_VALUE, PX4 params).
        text: Text messages as (time ns, severity or "", text).
        start_ns: Absolute start of the log, ns since the Unix epoch, when known.
    """

    metadata: dict[str, dict[str, str]] = field(default_factory=dict)
    params: dict[str, float] = field(default_factory=dict)
    text: list[tuple[int, str, str]] = field(default_factory=list)
    start_ns: int | None = None


@dataclass
class ParsedLog:
    """A whole log as topics, metadata and the damage report.

    Attributes:
        path: The file or folder read.
        format: The format module's ``FORMAT``.
        topics: Topic name to table, in the source's order of first appearance.
        meta: Metadata, parameters and text messages.
        damage: What was wrong with the input.
        undecoded: Topic name to (message type, message count) for topics that exist but
            were not decoded (unknown type, or excluded by ``topics=``).
        undecoded_spans: Topic name to (first, last) log time in ns, for undecoded topics whose
            message times are known (an MCAP channel whose schema cannot be parsed).
        source_format: For a cubelog export, the format its topics were read from.
    """

    path: str
    format: str
    topics: dict[str, Topic]
    meta: LogMeta = field(default_factory=LogMeta)
    damage: Damage = field(default_factory=Damage)
    undecoded: dict[str, tuple[str, int]] = field(default_factory=dict)
    undecoded_spans: dict[str, tuple[int, int]] = field(default_factory=dict)
    source_format: str = ""


# A stamp is an outlier when it is this far from both neighbours (and they agree with each other)
OUTLIER_MIN_NS = 1_000_000_000
# ... and at least this many times the topic's median sample interval
OUTLIER_DT_FACTOR = 1000.0
# A first or last stamp is an outlier when its gap to the next one is this many times the span
# of all the others (and more than OUTLIER_MIN_NS)
OUTLIER_END_FACTOR = 10.0
OUTLIER_END_MIN_ROWS = 8


def time_outliers(
    t: npt.NDArray[np.int64],
    d: npt.NDArray[np.int64] | None = None,
    unsorted: bool | None = None,
) -> npt.NDArray[np.bool_] | None:
    """Samples whose time disagrees with their neighbours', in the order they were logged.

    A sample is an outlier when it jumps away from its predecessor and back to its successor by
    more than ``max(OUTLIER_MIN_NS, OUTLIER_DT_FACTOR x median interval)`` each way, while the two
    neighbours agree with each other. This only happens in a topic that is not in order, so a
    sorted topic costs nothing more. A bad first or last stamp has one neighbour only: see
    :func:`drop_end_outliers`, which also asks the log's other topics. Stamps of 0 are left alone
    (they are counted as such).

    Args:
        t: int64 timestamps in logged order.
        d: ``np.diff(t)`` when the caller has it and no stamp is 0.
        unsorted: ``np.any(d < 0)`` when the caller has it (with ``d``).

    Returns:
        A boolean mask of the outliers (as long as ``t``), or None when there are none.
    """
    n_all = len(t)
    if n_all < 3 or (d is not None and unsorted is False):
        return None
    nz: npt.NDArray[np.int64] | None = None
    if d is None:
        if not np.all(t):
            nz = np.flatnonzero(t)
            if len(nz) < 3:
                return None
            t = t[nz]
        d = np.diff(t)
    n = len(t)
    mask: npt.NDArray[np.bool_] | None = None
    if np.any(d < 0):
        ad = np.abs(d)
        pos = d[d > 0]
        k = max(float(OUTLIER_MIN_NS), OUTLIER_DT_FACTOR * float(np.median(pos)) if len(pos) else 0)
        jump = np.minimum(ad[:-1], ad[1:])  # into and out of samples 1 .. n-2
        mid = (jump > k) & (np.sign(d[:-1]) != np.sign(d[1:]))
        mid &= np.abs(t[2:] - t[:-2]) * 4 < jump
        if np.any(mid):
            mask = np.zeros(n, dtype=bool)
            mask[1:-1] = mid
    if mask is None or nz is None:
        return mask
    out = np.zeros(n_all, dtype=bool)
    out[nz[mask]] = True
    return out


def _end_candidates(t: npt.NDArray[np.int64]) -> tuple[bool, bool]:
    """Whether the first / last stamp of a sorted topic stands apart from all the others: its
    gap to its neighbour exceeds ``OUTLIER_MIN_NS``, ``OUTLIER_END_FACTOR`` times the span of
    the others and ``OUTLIER_DT_FACTOR`` times their median interval."""
    n = len(t)
    if n < OUTLIER_END_MIN_ROWS + 2:
        return False, False
    out = []
    for gap, core in ((int(t[1]) - int(t[0]), t[1:]), (int(t[-1]) - int(t[-2]), t[:-1])):
        ok = gap > OUTLIER_MIN_NS and int(core[0]) > 0
        ok = ok and gap > OUTLIER_END_FACTOR * (int(core[-1]) - int(core[0]))
        if ok:
            steps = np.diff(core)
            steps = steps[steps > 0]
            ok = not len(steps) or gap > OUTLIER_DT_FACTOR * float(np.median(steps))
        out.append(ok)
    return out[0], out[1]


def drop_end_outliers(log: ParsedLog) -> None:
    """Drop a first or last stamp that stands apart from the rest of its topic (see
    :func:`_end_candidates`) and lies outside the time span of the log's other topics, by more
    than ``OUTLIER_MIN_NS`` and a tenth of that span. Counted in ``damage.time_outliers``.

    A lone late message inside the log's span (a parameter echoed long after the parameter
    burst) is kept; a bit-flipped stamp years away is not.
    """
    cands: dict[str, tuple[bool, bool]] = {}
    spans: dict[str, tuple[int, int]] = {}
    for name, topic in log.topics.items():
        t = topic.time_ns
        if len(t) == 0:
            continue
        first, last = _end_candidates(t)
        lo = int(t[1]) if first else int(t[0])
        hi = int(t[-2]) if last else int(t[-1])
        if lo == 0:  # boot stamps of 0 say nothing about the clock
            nzt = t[t != 0]
            if len(nzt) == 0:
                continue
            lo = int(nzt[0])
        spans[name] = (lo, hi)
        if first or last:
            cands[name] = (first, last)
    for name, (first, last) in cands.items():
        others = [s for k, s in spans.items() if k != name]
        if not others:
            continue
        lo = min(s[0] for s in others)
        hi = max(s[1] for s in others)
        margin = max(OUTLIER_MIN_NS, (hi - lo) // 10)
        topic = log.topics[name]
        t = topic.time_ns
        keep = np.ones(len(t), dtype=bool)
        if first and not lo - margin <= int(t[0]) <= hi + margin:
            keep[0] = False
        if last and not lo - margin <= int(t[-1]) <= hi + margin:
            keep[-1] = False
        if keep.all():
            continue
        n_bad = int(len(t) - np.count_nonzero(keep))
        log.damage.time_outliers[name] = log.damage.time_outliers.get(name, 0) + n_bad
        log.damage.warn(
            f"{name}: {n_bad} message(s) with a time far outside the log's span (damaged stamp); "
            "dropped"
        )
        log.topics[name] = _take(topic, keep)


def _take(topic: Topic, idx: npt.NDArray[np.int64] | npt.NDArray[np.bool_]) -> Topic:
    return Topic(
        topic.name,
        topic.type,
        topic.time_ns[idx],
        {k: v[idx] for k, v in topic.columns.items()},
        topic.frame_id,
        topic.units,
        topic.static,
    )


def check_times(topic: Topic, damage: Damage, allow_duplicates: bool = False) -> Topic:
    """Drop samples whose time disagrees with their neighbours (:func:`time_outliers`), sort a
    topic by time if needed, and record outliers, zero and duplicate timestamps in ``damage``.

    This is the one place every reader passes each topic through, so the time checks are the
    same for every format.

    Args:
        topic: The topic as read.
        damage: Where to count what was wrong.
        allow_duplicates: Repeated stamps are normal for this topic (MAVLink PARAM_VALUE,
            DataFlash FMT records): not counted.

    Returns:
        The topic without time outliers, sorted (stable) when its timestamps were not monotonic.
    """
    t = topic.time_ns
    if len(t) == 0:
        return topic
    zeros, unsorted, dups = _time_counts(t)
    if zeros:
        damage.zero_timestamps[topic.name] = zeros
        damage.warn(f"{topic.name}: {zeros} message(s) stamped 0")
    if unsorted:  # outliers make a topic unsorted; stamps of 0 are set aside first
        bad = time_outliers(t) if zeros else time_outliers(t, np.diff(t), True)
        if bad is not None:
            n_bad = int(np.count_nonzero(bad))
            damage.time_outliers[topic.name] = n_bad
            damage.warn(
                f"{topic.name}: {n_bad} message(s) with a time far from their neighbours' "
                "(damaged stamp); dropped"
            )
            topic = _take(topic, ~bad)
            _, unsorted, dups = _time_counts(topic.time_ns)
        if unsorted:
            order = np.argsort(topic.time_ns, kind="stable")
            damage.unsorted_topics.append(topic.name)
            damage.warn(f"{topic.name}: timestamps not in order; sorted")
            topic = _take(topic, order)
            _, _, dups = _time_counts(topic.time_ns)
    if dups and not allow_duplicates:
        damage.duplicate_timestamps[topic.name] = dups
        damage.warn(f"{topic.name}: {dups} duplicate timestamp(s)")
    return topic


_TIME_CHUNK = 1 << 16  # stamps compared at a time: the checks' temporaries stay small


def _time_counts(t: npt.NDArray[np.int64]) -> tuple[int, bool, int]:
    """(stamps that are 0, whether a stamp is below its predecessor, stamps equal to their
    predecessor), chunk by chunk."""
    zeros = dups = 0
    unsorted = False
    for a in range(0, len(t), _TIME_CHUNK):
        zeros += int(np.count_nonzero(t[a : a + _TIME_CHUNK] == 0))
        d = np.diff(t[a : a + _TIME_CHUNK + 1])
        unsorted = unsorted or bool(np.any(d < 0))
        dups += int(np.count_nonzero(d == 0))
    return zeros, unsorted, dups


class ReaderBase:
    """What every format's ``Reader`` shares: the path and the context manager.

    ``with Reader(path) as r: log = r.read()`` calls :meth:`open` and :meth:`close`; subclasses
    implement them and ``read``.
    """

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)

    def __enter__(self) -> Self:
        self.open()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def open(self) -> None:
        """Open the input (subclasses check it here)."""

    def close(self) -> None:
        """Release the input."""


class BytesReader(ReaderBase):
    """A reader that frames the whole file in memory: :meth:`open` loads it as a uint8 array
    (``self._data``). Subclasses set ``EXPECTED`` (e.g. "a MAVLink tlog") for the errors."""

    EXPECTED = "a flight log"

    def __init__(self, path: str | Path) -> None:
        super().__init__(path)
        self._data: np.ndarray | None = None

    def open(self) -> None:
        """Read the file into memory.

        Raises:
            LogFormatError: When the file cannot be read or is empty.
        """
        self._data = read_file_array(self.path, self.EXPECTED)

    def close(self) -> None:
        """Release the file contents."""
        self._data = None


def read_file_array(path: Path, expected: str) -> np.ndarray:
    """A whole file as a uint8 array, for readers that frame it in memory.

    Raises:
        LogFormatError: When the file cannot be read, or is empty (``expected`` names the
            format, e.g. "a MAVLink tlog").
    """
    from cubelog.errors import LogFormatError

    try:
        data = np.fromfile(path, dtype=np.uint8)
    except (OSError, ValueError) as exc:
        raise LogFormatError(path, f"cannot read: {exc}") from None
    if data.size == 0:
        raise LogFormatError(path, f"empty file, expected {expected}", 0)
    return data


class WindowReader(ReaderBase):
    """A reader that goes over its file in bounded windows (:class:`FileWindows`) instead of
    holding it in memory. :meth:`open` only checks that the file can be read and is not empty.
    Subclasses set ``EXPECTED`` (e.g. "a MAVLink tlog") for the errors."""

    EXPECTED = "a flight log"

    def __init__(self, path: str | Path) -> None:
        super().__init__(path)
        self._size: int | None = None

    def open(self) -> None:
        """Check the file.

        Raises:
            LogFormatError: When the file cannot be read or is empty.
        """
        from cubelog.errors import LogFormatError

        try:
            with self.path.open("rb") as f:
                size = os.fstat(f.fileno()).st_size
        except (OSError, ValueError) as exc:
            raise LogFormatError(self.path, f"cannot read: {exc}") from None
        if size == 0:
            raise LogFormatError(self.path, f"empty file, expected {self.EXPECTED}", 0)
        self._size = size

    def close(self) -> None:
        """Forget the file's size."""
        self._size = None


class FileWindows:
    """Bounded windows of a file, read into one reused buffer.

    Args:
        path: The file.
        size: Window length in bytes.

    Raises:
        LogFormatError: When the file cannot be opened.
    """

    def __init__(self, path: Path, size: int) -> None:
        from cubelog.errors import LogFormatError

        self.path = path
        try:
            self._f = path.open("rb")
            self.total = os.fstat(self._f.fileno()).st_size
        except (OSError, ValueError) as exc:
            raise LogFormatError(path, f"cannot read: {exc}") from None
        self._buf = np.empty(min(size, max(self.total, 1)), dtype=np.uint8)

    def read(self, offset: int) -> npt.NDArray[np.uint8]:
        """The bytes from ``offset`` on, as many as fit in a window and no further than the
        file's length when it was opened (a view of the buffer, valid until the next call).

        Raises:
            LogFormatError: When the file cannot be read.
        """
        from cubelog.errors import LogFormatError

        try:
            self._f.seek(offset)
            m = self._f.readinto(self._buf[: max(0, min(self._buf.size, self.total - offset))].data)
        except (OSError, ValueError) as exc:
            raise LogFormatError(self.path, f"cannot read: {exc}", offset) from None
        return self._buf[: m or 0]

    def read_all(self) -> bytes:
        """The file's bytes up to its length at open (fewer when it shrank since).

        Raises:
            LogFormatError: When the file cannot be read.
        """
        from cubelog.errors import LogFormatError

        try:
            self._f.seek(0)
            return self._f.read(self.total)
        except (OSError, ValueError) as exc:
            raise LogFormatError(self.path, f"cannot read: {exc}", 0) from None

    def scan(
        self,
        tail: int,
        frame: Callable[[npt.NDArray[np.uint8], int, int], tuple[int, bool]],
        progress: Progress | None,
    ) -> int:
        """Frame the whole file window by window.

        ``frame(data, base, limit)`` frames the records of the window ``data`` (at file offset
        ``base``) that start before ``limit`` and returns how far it got and whether the stream
        ended. The next window starts there: each window but the last keeps ``tail`` bytes of
        look-ahead, so a record near its end is framed in the next one. A window too short for
        that margin is the last (a file that shrank as it was read).

        Returns:
            The file offset where framing ended.
        """
        total = self.total
        if progress:
            progress(0, total)
        base = 0
        while True:
            data = self.read(base)
            m = int(data.shape[0])
            final = base + m >= total or m <= tail
            start, ended = frame(data, base, m if final else m - tail)
            if ended or final:
                break
            base += start
            if progress:
                progress(base, total)
        if progress:
            progress(total, total)
        return base + start

    def close(self) -> None:
        """Close the file."""
        self._f.close()

    def __enter__(self) -> FileWindows:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def grow(a: np.ndarray, used: int, cap: int) -> np.ndarray:
    """A new array of ``cap`` elements whose first ``used`` are those of ``a``."""
    out = np.empty(cap, dtype=a.dtype)
    out[:used] = a[:used]
    return out

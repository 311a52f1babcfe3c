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

from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Self

import numpy as np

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
    """

    warnings: list[str] = field(default_factory=list)
    bad_frames: int = 0
    bytes_skipped: int = 0
    truncated: bool = False
    unsorted_topics: list[str] = field(default_factory=list)
    zero_timestamps: dict[str, int] = field(default_factory=dict)
    duplicate_timestamps: dict[str, int] = field(default_factory=dict)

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
    """

    path: str
    format: str
    topics: dict[str, Topic]
    meta: LogMeta = field(default_factory=LogMeta)
    damage: Damage = field(default_factory=Damage)
    undecoded: dict[str, tuple[str, int]] = field(default_factory=dict)


def check_times(topic: Topic, damage: Damage) -> Topic:
    """Sort a topic by time if needed, and record zero and duplicate timestamps in ``damage``.

    Returns:
        The topic, sorted (stable) when its timestamps were not monotonic.
    """
    t = topic.time_ns
    if len(t) == 0:
        return topic
    zeros = int(np.count_nonzero(t == 0))
    if zeros:
        damage.zero_timestamps[topic.name] = zeros
        damage.warn(f"{topic.name}: {zeros} message(s) stamped 0")
    if len(t) > 1:
        d = np.diff(t)
        if np.any(d < 0):
            order = np.argsort(t, kind="stable")
            damage.unsorted_topics.append(topic.name)
            damage.warn(f"{topic.name}: timestamps not in order; sorted")
            topic = Topic(
                topic.name,
                topic.type,
                t[order],
                {k: v[order] for k, v in topic.columns.items()},
                topic.frame_id,
                topic.units,
                topic.static,
            )
            d = np.diff(topic.time_ns)
        dups = int(np.count_nonzero(d == 0))
        if dups:
            damage.duplicate_timestamps[topic.name] = dups
            damage.warn(f"{topic.name}: {dups} duplicate timestamp(s)")
    return topic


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

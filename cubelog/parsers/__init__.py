"""Readers (and writers) of flight-log formats, and detection of a log's format by content.

One module per format; see :mod:`cubelog.parsers.base` for the protocol each follows.
"""

from __future__ import annotations

import importlib
import os
from collections.abc import Callable, Collection
from pathlib import Path
from types import ModuleType

from cubelog.errors import LogFormatError
from cubelog.parsers.base import Damage, LogMeta, ParsedLog, Progress, drop_end_outliers

__all__ = [
    "FORMAT_MODULES",
    "Damage",
    "LogMeta",
    "ParsedLog",
    "detect_format",
    "format_module",
    "read_log",
]

# ros2 comes first: a .mcap or .db3 file inside a bag folder (beside metadata.yaml) is read
# as the bag.
FORMAT_MODULES: dict[str, str] = {
    "ros2": "cubelog.parsers.ros2",
    "mcap": "cubelog.parsers.mcap",
    "ros1": "cubelog.parsers.ros1",
    "ulog": "cubelog.parsers.ulog",
    "dataflash": "cubelog.parsers.dataflash",
    "tlog": "cubelog.parsers.tlog",
    "parquet": "cubelog.parsers.export",  # also the CSV export (same folder layout)
}

DETECTORS: dict[str, str] = {
    "ros2": "cubelog.parsers.ros2_bag:detect",
    "mcap": "cubelog.parsers.magic:detect_mcap",
    "ros1": "cubelog.parsers.magic:detect_ros1",
    "dataflash": "cubelog.parsers.magic:detect_dataflash",
}
"""Formats whose ``detect`` lives outside the reader module (the same function the reader
exports): :func:`detect_format` rules them out without importing their readers. The others'
``detect`` is their reader module's."""

HEAD_BYTES = 64


def format_module(name: str) -> ModuleType:
    """The module of a format by its short name.

    Raises:
        KeyError: For an unknown format name.
    """
    return importlib.import_module(FORMAT_MODULES[name])


def _detector(name: str) -> Callable[[Path, bytes], bool]:
    module, _, attr = DETECTORS.get(name, f"{FORMAT_MODULES[name]}:detect").partition(":")
    func: Callable[[Path, bytes], bool] = getattr(importlib.import_module(module), attr)
    return func


def _head(path: Path) -> bytes:
    with path.open("rb") as f:
        return f.read(HEAD_BYTES)


def detect_format(path: str | Path) -> str:
    """The format of a file or folder, from its content.

    Raises:
        LogFormatError: For a missing path, an unreadable or empty file, or unknown content.
    """
    p = Path(path)
    if not p.exists():
        raise LogFormatError(p, "no such file or folder")
    if not os.access(p, os.R_OK):
        raise LogFormatError(p, "permission denied")
    head = b""
    if p.is_file():
        try:
            head = _head(p)
        except PermissionError:
            raise LogFormatError(p, "permission denied") from None
        except OSError as exc:
            raise LogFormatError(p, f"cannot read: {exc.strerror}") from None
        if not head:
            raise LogFormatError(p, "empty file, expected a flight log", 0)
    for name in FORMAT_MODULES:
        try:
            detect = _detector(name)
        except ModuleNotFoundError:
            continue
        if detect(p, head):
            return name
    if p.is_dir():
        raise LogFormatError(
            p, "folder is not a ROS 2 bag (no metadata.yaml, .db3 or .mcap inside)"
        )
    raise LogFormatError(
        p,
        "unknown format, expected MCAP, ROS 1 bag, ROS 2 bag, ULog, DataFlash .bin, "
        "MAVLink .tlog, or a cubelog Parquet/CSV export",
        0,
    )


def read_log(
    path: str | Path,
    topics: Collection[str] | None = None,
    progress: Progress | None = None,
    fmt: str | None = None,
) -> ParsedLog:
    """Read a whole log with the reader of its format.

    Args:
        path: File or folder.
        topics: Only decode these topics (all when None).
        progress: Progress callback.
        fmt: Skip detection and use this format.

    Every topic has passed :func:`~cubelog.parsers.base.check_times` in its reader; the log's
    first and last stamps are then checked against the other topics
    (:func:`~cubelog.parsers.base.drop_end_outliers`).

    Raises:
        LogFormatError: When the log cannot be read at all.
    """
    name = fmt or detect_format(path)
    module = format_module(name)
    with module.Reader(Path(path)) as reader:
        result: ParsedLog = reader.read(topics=topics, progress=progress)
    drop_end_outliers(result)
    return result

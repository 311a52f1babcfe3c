"""Detection of the formats that a log's first bytes identify, with no reader imported.

:func:`cubelog.parsers.detect_format` tries the formats in order. Ruling out a format must not
cost its reader's import (numba kernels, rosbags): these are the ``detect`` functions of the
MCAP, ROS 1 and DataFlash readers (each reader module exports its own under the name
``detect``); ROS 2's is :func:`cubelog.parsers.ros2_bag.detect`.
"""

from __future__ import annotations

from pathlib import Path

__all__ = ["MCAP", "ROS1", "ROS1_PREFIX", "detect_dataflash", "detect_mcap", "detect_ros1"]

MCAP = b"\x89MCAP0\r\n"
ROS1 = b"#ROSBAG V2.0\n"
ROS1_PREFIX = b"#ROSBAG "
"""What a ROS 1 bag whose version line was damaged still starts with (the records may be fine)."""
DATAFLASH_FMT = b"\xa3\x95\x80"  # header bytes, then the FMT message id


def detect_mcap(path: Path, head: bytes) -> bool:
    """Whether ``path`` is an MCAP file (by its magic bytes).

    Args:
        path: The file or folder.
        head: Its first bytes (empty for a folder).

    Returns:
        True for a file starting with ``\\x89MCAP0\\r\\n``.
    """
    return Path(path).is_file() and head.startswith(MCAP)


def detect_ros1(path: Path, head: bytes) -> bool:
    """Whether a file is a ROS 1 bag (version 2.0).

    Args:
        path: The file (unused: detection is by content).
        head: Its first bytes.

    Returns:
        True when ``head`` starts with ``#ROSBAG `` (``#ROSBAG V2.0\\n`` in a bag that is not
        damaged there; :class:`cubelog.parsers.ros1.Reader` warns about the rest).
    """
    return head.startswith(ROS1_PREFIX)


def detect_dataflash(path: Path, head: bytes) -> bool:
    """Whether a file is a DataFlash log: it starts with an FMT record ``A3 95 80``.

    Args:
        path: The file (unused: detection is by content).
        head: The first bytes of the file.

    Returns:
        True for ``A3 95 80`` followed by a record length byte of at least 5.
    """
    return len(head) >= 5 and head[:3] == DATAFLASH_FMT and head[4] >= 5

"""PX4 ULog format constants shared by the reader and the writer (:mod:`cubelog.parsers.ulog`)."""

from __future__ import annotations

MAGIC = b"ULog\x01\x12\x35"
SYNC = b"\x2f\x73\x13\x20\x25\x0c\xbb\x12"
MAX_RECORD = 0xFFFF

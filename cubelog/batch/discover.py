"""Find the logs under some paths, and the content hash that identifies each one.

A log is:

- a ROS 2 bag folder (a folder holding ``metadata.yaml``) or a cubelog Parquet/CSV export
  folder: one log, not searched further;
- a file whose content is a known format (MCAP, ROS 1 bag, ULog, DataFlash, MAVLink tlog,
  a lone rosbag2 ``.db3``);
- a file with a log's suffix (:data:`LOG_SUFFIXES`) whatever its content, so that a damaged or
  empty log gets its row (``error``) instead of being passed over;
- any file named on the command line.

Other files (notes, pictures) are ignored and counted. The output folder of the batch itself is
never searched.

Content hash: BLAKE2b (16-byte digest) of the bytes. A file up to :data:`FULL_HASH_BYTES` is
hashed whole. A larger file is hashed by its size, its first and last MiB, and
:data:`SAMPLE_BLOCKS` blocks of 64 KiB at evenly spaced offsets: a change of length or of any
sampled byte changes the hash, a change elsewhere in a huge file does not (modification times are
not used, so a copied file keeps its hash). A folder's hash covers the relative path and the hash
of every file in it, in sorted order.
"""

from __future__ import annotations

import hashlib
import os
from dataclasses import dataclass
from pathlib import Path

LOG_SUFFIXES = frozenset({".mcap", ".bag", ".db3", ".ulg", ".ulog", ".bin", ".tlog"})
FULL_HASH_BYTES = 16 * 1024 * 1024
EDGE_BYTES = 1024 * 1024
SAMPLE_BLOCKS = 64
BLOCK_BYTES = 64 * 1024
CHUNK = 1024 * 1024


@dataclass(frozen=True)
class Found:
    """A log found on disk (not read yet).

    Attributes:
        path: The file or folder.
        content_hash: Hex BLAKE2b digest of the content (see the module docstring).
        size: Bytes (a folder: the sum over its files).
    """

    path: str
    content_hash: str
    size: int


@dataclass
class Discovery:
    """The result of :func:`discover`.

    Attributes:
        logs: The logs, one per content hash, in path order.
        ignored: Files passed over (not a log by suffix or content).
        duplicates: Paths whose content equals an earlier log's (the earlier path is kept).
    """

    logs: list[Found]
    ignored: int
    duplicates: list[str]


def file_hash(path: Path) -> tuple[str, int]:
    """The content hash and size of one file.

    Raises:
        OSError: When the file cannot be read.
    """
    size = path.stat().st_size
    h = hashlib.blake2b(digest_size=16)
    with path.open("rb") as f:
        if size <= FULL_HASH_BYTES:
            while chunk := f.read(CHUNK):
                h.update(chunk)
        else:
            h.update(b"sampled:" + str(size).encode())
            h.update(f.read(EDGE_BYTES))
            span = size - 2 * EDGE_BYTES - BLOCK_BYTES
            for k in range(SAMPLE_BLOCKS):
                f.seek(EDGE_BYTES + span * k // max(1, SAMPLE_BLOCKS - 1))
                h.update(f.read(BLOCK_BYTES))
            f.seek(size - EDGE_BYTES)
            h.update(f.read(EDGE_BYTES))
    return h.hexdigest(), size


def content_hash(path: Path) -> tuple[str, int]:
    """The content hash and size of a log file or folder (see the module docstring).

    Raises:
        OSError: When a file cannot be read.
    """
    if not path.is_dir():
        return file_hash(path)
    h = hashlib.blake2b(digest_size=16)
    total = 0
    h.update(b"folder:")
    for f in sorted(p for p in path.rglob("*") if p.is_file()):
        fh, size = file_hash(f)
        total += size
        h.update(f.relative_to(path).as_posix().encode() + b"\0" + fh.encode() + b"\n")
    return h.hexdigest(), total


def _is_log_folder(path: Path) -> bool:
    if (path / "metadata.yaml").is_file():
        return True
    from cubelog.parsers import format_module

    try:
        return bool(format_module("parquet").detect(path, b""))
    except Exception:
        return False


def _is_log_file(path: Path) -> bool:
    if path.suffix.lower() in LOG_SUFFIXES:
        return True
    from cubelog.errors import LogFormatError
    from cubelog.parsers import detect_format

    try:
        detect_format(path)
    except (LogFormatError, OSError):
        return False
    return True


def _walk(root: Path, skip: Path | None) -> tuple[list[Path], int]:
    found: list[Path] = []
    ignored = 0
    for dirpath, dirnames, filenames in os.walk(root, followlinks=False):
        here = Path(dirpath)
        keep = []
        for d in sorted(dirnames):
            sub = here / d
            if d.startswith(".") or (skip is not None and sub.resolve() == skip):
                continue
            if _is_log_folder(sub):
                found.append(sub)
            else:
                keep.append(d)
        dirnames[:] = keep
        for name in sorted(filenames):
            p = here / name
            if name.startswith(".") or not p.is_file():
                continue
            if _is_log_file(p):
                found.append(p)
            else:
                ignored += 1
    return found, ignored


def discover(paths: list[Path], out_dir: Path | None = None) -> Discovery:
    """Find every log under ``paths`` and hash it.

    Args:
        paths: Files and folders (searched recursively).
        out_dir: The batch's own output folder, never searched.

    Returns:
        The logs (one per content), the count of ignored files and the duplicates.

    Raises:
        FileNotFoundError: For a path that does not exist.
    """
    skip = out_dir.resolve() if out_dir is not None else None
    candidates: list[Path] = []
    ignored = 0
    for p in paths:
        if not p.exists():
            raise FileNotFoundError(f"{p}: no such file or folder")
        if p.is_dir() and not _is_log_folder(p):
            got, n = _walk(p, skip)
            candidates.extend(got)
            ignored += n
        else:
            candidates.append(p)
    logs: list[Found] = []
    seen: dict[str, str] = {}
    dups: list[str] = []
    listed: set[Path] = set()
    for c in candidates:
        key = c.resolve()
        if key in listed:
            continue
        listed.add(key)
        try:
            h, size = content_hash(c)
        except OSError as exc:  # unreadable: a row of its own, keyed by the path
            h = "unreadable:" + hashlib.blake2b(str(key).encode(), digest_size=8).hexdigest()
            size = -1
            del exc
        if h in seen:
            dups.append(str(c))
            continue
        seen[h] = str(c)
        logs.append(Found(str(c), h, size))
    return Discovery(logs, ignored, dups)

"""Fresh pages for one read's arrays without numpy's huge-page advice (scoped, not process-wide).

numpy advises the kernel to back every large array with transparent huge pages. Where the
kernel's THP ``defrag`` mode is ``always``, ``madvise`` or ``defer+madvise``, a fault in such a
region compacts memory on the spot to find a free 2 MB page; on a busy machine (or a VM whose
host hands out memory lazily) that makes the first touch of a large array many times dearer
than zeroing it, and very variable: a ROS 2 bag of 1 M messages decodes to some 250 MB of
columns, whose first touch then took 1-4 s instead of 0.1-0.2 s. :func:`no_hugepage_advice`
turns the advice off while a reader allocates its columns and restores it after (every reader's
``read`` runs inside it: :func:`without_hugepage_advice`), so the library changes nothing
process-wide (:mod:`cubelog.memtune` is the process-wide setting of a command).
While the kernel has plenty of free memory in huge-page blocks (:data:`FREE_HUGE_MIN`), the
advice is kept: a fault then takes a free block without compacting, and a huge page is cheaper
to fault in than 512 small ones (``benchmarks/bench_report.py`` run as it is and with
``NUMPY_MADVISE_HUGEPAGE=0``, the advice off everywhere, compares the two while memory is
free).

Only how pages are found changes, never a value.
"""

from __future__ import annotations

import os
import threading
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from functools import wraps
from pathlib import Path
from typing import ParamSpec, TypeVar

__all__ = [
    "BUDDYINFO",
    "FREE_HUGE_MIN",
    "HPAGE_PMD_SIZE",
    "READ_FREE",
    "STALLING_DEFRAG",
    "THP_DEFRAG",
    "advice_stalls",
    "defrag_mode",
    "free_hugepage_bytes",
    "hugepage_setter",
    "no_hugepage_advice",
    "without_hugepage_advice",
]

THP_DEFRAG = Path("/sys/kernel/mm/transparent_hugepage/defrag")
"""Where Linux says when a huge-page fault may compact memory."""

STALLING_DEFRAG = frozenset({"always", "madvise", "defer+madvise"})
"""``defrag`` settings under which a fault in an ``madvise``-d region compacts on the spot."""

_lock = threading.Lock()
_depth = 0  # nested or concurrent scopes: the advice is restored when the last one ends
_saved = True
_mode: list[str | None] = []  # the kernel's defrag mode, read once


def defrag_mode(path: Path = THP_DEFRAG) -> str | None:
    """The kernel's transparent-huge-page ``defrag`` mode (the bracketed word), or None where
    there is none (not Linux, no THP).

    Args:
        path: The sysfs file (a parameter for tests).

    Returns:
        The mode, e.g. ``"madvise"``, or None.
    """
    try:
        text = path.read_text()
    except OSError:
        return None
    start, end = text.find("["), text.find("]")
    if start < 0 or end <= start:
        return None
    return text[start + 1 : end]


BUDDYINFO = Path("/proc/buddyinfo")
"""Where Linux lists its free memory blocks, by zone and size (order)."""

HPAGE_PMD_SIZE = Path("/sys/kernel/mm/transparent_hugepage/hpage_pmd_size")
"""The size of a transparent huge page."""

FREE_HUGE_MIN = 4 << 30
"""Free memory in huge-page blocks (bytes) from which numpy's advice is kept: a fault then
takes a free block, with no compaction to stall on. A report of a one-hour log peaks near 4 GB
(``benchmarks/bench_report.py``'s ``peak_rss_gb``); the decision is made when a command starts
(and when a read starts), so a job that needs more than what was free can still compact."""


def free_hugepage_bytes(path: Path = BUDDYINFO, hpage: Path = HPAGE_PMD_SIZE) -> int | None:
    """Free memory in blocks of at least a huge page, the blocks a huge-page fault takes
    without compacting (summed over a NUMA node's zones in ``/proc/buddyinfo``; the least of
    the nodes), or None where it is not known (not Linux, an unreadable or unexpected file).
    In a virtual machine this is the guest's view: whether the host has backed those blocks
    yet is not known to it.

    Args:
        path: The buddyinfo file (a parameter for tests).
        hpage: The file with the huge page's size (2 MB when it cannot be read).

    Returns:
        Bytes, or None.
    """
    page = os.sysconf("SC_PAGE_SIZE") if hasattr(os, "sysconf") else 4096
    try:
        size = int(hpage.read_text().split()[0])
    except (OSError, ValueError, IndexError):
        size = 2 << 20
    order = max(0, (size // page).bit_length() - 1)
    try:
        lines = path.read_text().splitlines()
    except OSError:
        return None
    nodes: dict[str, int] = {}
    for line in lines:
        fields = line.split()
        if len(fields) < 5 or fields[2] != "zone":
            return None
        try:
            counts = [int(c) for c in fields[4:]]
        except ValueError:
            return None
        node = fields[1].rstrip(",")
        nodes[node] = nodes.get(node, 0) + sum(
            c * (page << o) for o, c in enumerate(counts) if o >= order
        )
    # a huge-page fault is served from its own NUMA node: the least any node has
    return min(nodes.values()) if nodes else None


READ_FREE = -1
""":func:`advice_stalls`' ``free``: read it from the kernel, only when it decides."""


def advice_stalls(defrag: str | None, free: int | None = READ_FREE) -> bool:
    """Whether numpy's huge-page advice would make faults compact memory: the kernel's
    ``defrag`` mode compacts on such a fault, the user has not chosen
    (``NUMPY_MADVISE_HUGEPAGE``), and fewer than :data:`FREE_HUGE_MIN` bytes are free in
    huge-page blocks (unknown counts as few).

    Args:
        defrag: The kernel's THP ``defrag`` mode (:func:`defrag_mode`).
        free: Free bytes in huge-page blocks, None for unknown (default: read with
            :func:`free_hugepage_bytes` when the other two conditions hold).
    """
    if defrag not in STALLING_DEFRAG or "NUMPY_MADVISE_HUGEPAGE" in os.environ:
        return False
    if free == READ_FREE:
        free = free_hugepage_bytes()
    return free is None or free < FREE_HUGE_MIN


def hugepage_setter() -> Callable[[bool], bool] | None:
    """numpy's switch of the huge-page advice, if this numpy has one.

    Returns:
        ``_set_madvise_hugepage`` (it takes the new setting and returns the previous one), or
        None.
    """
    try:
        from numpy._core import multiarray
    except ImportError:  # numpy < 2 without the numpy._core alias
        from numpy.core import multiarray  # type: ignore[no-redef]
    setter = getattr(multiarray, "_set_madvise_hugepage", None)
    return setter if callable(setter) else None


def _stalls() -> bool:
    if not _mode:
        _mode.append(defrag_mode())
    return advice_stalls(_mode[0])


@contextmanager
def no_hugepage_advice() -> Iterator[None]:
    """Within the block, numpy does not advise huge pages for large arrays (where the kernel
    would compact memory at each such fault, and the user has not set
    ``NUMPY_MADVISE_HUGEPAGE``); the previous setting is restored after it.

    Yields:
        Nothing.
    """
    global _depth, _saved
    setter = hugepage_setter() if _stalls() else None
    if setter is None:
        yield
        return
    with _lock:
        if _depth == 0:
            _saved = bool(setter(False))
        _depth += 1
    try:
        yield
    finally:
        with _lock:
            _depth -= 1
            if _depth == 0:
                setter(_saved)


_P = ParamSpec("_P")
_R = TypeVar("_R")


def without_hugepage_advice(func: Callable[_P, _R]) -> Callable[_P, _R]:
    """Decorator: ``func`` runs inside :func:`no_hugepage_advice` (each reader's ``read``)."""

    @wraps(func)
    def scoped(*args: _P.args, **kwargs: _P.kwargs) -> _R:
        with no_hugepage_advice():
            return func(*args, **kwargs)

    return scoped

"""Process memory settings for the commands (every ``cubelog`` command calls it first).

A 10-minute 1 kHz log decodes to some 300 MB of arrays, a 1-hour log to about 2 GB, and a
replay or a report makes as much again in signals, aligned inputs and temporaries. What that
costs beyond the arithmetic is the kernel handing out fresh pages, and two defaults make it
dearer than it need be:

- numpy advises the kernel to back every large array with huge pages. Where the kernel's
  transparent-huge-page ``defrag`` setting is ``madvise`` (or ``always``, ``defer+madvise``),
  each such fault compacts memory on the spot to find a free 2 MB page, which can cost several
  times the page's own zeroing, and many times more when the page cache fills the memory
  (compare ``python benchmarks/bench_report.py`` with and without ``--no-tune``, and
  ``python benchmarks/bench_replay.py``'s ``replay_10min_lib_untuned_s``).
- glibc gives every allocation above 32 MB its own ``mmap``, and returns it to the kernel when
  freed, so the next array of that size is faulted in again, page by page.

:func:`tune_memory` turns the first off (unless ``NUMPY_MADVISE_HUGEPAGE`` is set by the user)
and keeps large blocks in the heap for reuse. Neither changes a number: only how pages are found.
A command's process calls it once at its start; a library user may call it in their own process
(it is process-wide, so the library never does it on import).
"""

from __future__ import annotations

import ctypes
import os
import platform
import sys
from dataclasses import dataclass

from cubelog.parsers.pagealloc import (
    STALLING_DEFRAG,
    THP_DEFRAG,
    defrag_mode,
    hugepage_setter,
)

__all__ = ["STALLING_DEFRAG", "THP_DEFRAG", "MemoryTuning", "defrag_mode", "tune_memory"]

M_MMAP_MAX = -4
"""glibc's ``mallopt`` parameter: how many blocks may be given their own ``mmap``."""


@dataclass(frozen=True)
class MemoryTuning:
    """What :func:`tune_memory` did.

    Attributes:
        hugepage_advice_off: numpy no longer advises huge pages for large arrays.
        heap_reuse: glibc serves large blocks from its heap (kept for reuse when freed).
    """

    hugepage_advice_off: bool
    heap_reuse: bool


def tune_memory(defrag: str | None = None) -> MemoryTuning:
    """Make fresh pages cheap for this process (see the module's docstring).

    Args:
        defrag: The kernel's THP ``defrag`` mode (default: read from the kernel).

    Returns:
        What was changed.
    """
    mode = defrag_mode() if defrag is None else defrag
    advice_off = False
    if mode in STALLING_DEFRAG and "NUMPY_MADVISE_HUGEPAGE" not in os.environ:
        setter = hugepage_setter()
        if setter is not None:
            setter(False)
            advice_off = True
    return MemoryTuning(advice_off, _heap_reuse())


def _heap_reuse() -> bool:
    """glibc: serve large blocks from the heap, not one ``mmap`` each (False elsewhere)."""
    if sys.platform != "linux" or platform.libc_ver()[0] != "glibc":
        return False
    try:
        libc = ctypes.CDLL(None)
        return bool(libc.mallopt(M_MMAP_MAX, 0))
    except (OSError, AttributeError):
        return False

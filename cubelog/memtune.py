"""Process memory settings for the commands (every ``cubelog`` command calls it first).

A 10-minute 1 kHz log decodes to some 300 MB of arrays, a 1-hour log to about 2 GB, and a
replay or a report makes as much again in signals, aligned inputs and temporaries. What that
costs beyond the arithmetic is the kernel handing out fresh pages, and numpy's default makes it
dearer than it need be: numpy advises the kernel to back every large array with huge pages.
Where the kernel's transparent-huge-page ``defrag`` setting is ``madvise`` (or ``always``,
``defer+madvise``), such a fault that finds no free 2 MB block compacts memory on the spot to
make one, which can cost several times the page's own zeroing, and many times more when the
page cache fills the memory (compare ``python benchmarks/bench_report.py`` with and without
``--no-tune``, and ``python benchmarks/bench_replay.py``'s ``replay_10min_lib_untuned_s``).

:func:`tune_memory` turns that advice off (unless ``NUMPY_MADVISE_HUGEPAGE`` is set by the user)
while few huge-page blocks are free (under :data:`cubelog.parsers.pagealloc.FREE_HUGE_MIN`):
with plenty free, a fault takes one without compacting, and the advice is kept, since a huge
page is cheaper to fault in than 512 small ones. It changes no number, only how pages are
found.

It leaves glibc's allocator as it is: keeping large blocks in the heap for reuse
(``mallopt(M_MMAP_MAX, 0)``, which an earlier version did) made the report's ``collect``
slower with its second thread (every thread's blocks came from the main heap) and the replay
no faster (commit 9a8f249 says by how much, measured with ``benchmarks/bench_report.py``).

A command's process calls it once at its start; a library user may call it in their own process
(it is process-wide, so the library never does it on import).
"""

from __future__ import annotations

from dataclasses import dataclass

from cubelog.parsers.pagealloc import (
    READ_FREE,
    STALLING_DEFRAG,
    THP_DEFRAG,
    advice_stalls,
    defrag_mode,
    hugepage_setter,
)

__all__ = ["STALLING_DEFRAG", "THP_DEFRAG", "MemoryTuning", "defrag_mode", "tune_memory"]


@dataclass(frozen=True)
class MemoryTuning:
    """What :func:`tune_memory` did.

    Attributes:
        hugepage_advice_off: numpy no longer advises huge pages for large arrays.
    """

    hugepage_advice_off: bool


def tune_memory(defrag: str | None = None, free: int | None = READ_FREE) -> MemoryTuning:
    """Make fresh pages cheap for this process (see the module's docstring).

    Args:
        defrag: The kernel's THP ``defrag`` mode (default: read from the kernel).
        free: Free bytes in huge-page blocks, None for unknown (default: read from the kernel,
            :func:`cubelog.parsers.pagealloc.free_hugepage_bytes`).

    Returns:
        What was changed.
    """
    mode = defrag_mode() if defrag is None else defrag
    advice_off = False
    if advice_stalls(mode, free):
        setter = hugepage_setter()
        if setter is not None:
            setter(False)
            advice_off = True
    return MemoryTuning(advice_off)


"""Two halves of a compiled (GIL-releasing) pass at once: the caller's thread and one worker.

The decoders' kernels are compiled with ``nogil=True``; a pass over independent rows (leaf
pages of a database, messages into column rows) is split in two, and :func:`pair` runs the
halves side by side. Results are the same as one pass: each half writes only its own rows.
"""

from __future__ import annotations

import os
import threading
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from typing import TypeVar

__all__ = ["pair"]

T = TypeVar("T")
U = TypeVar("U")

_pool: ThreadPoolExecutor | None = None
_lock = threading.Lock()


def _forget_pool() -> None:
    """In a forked child the parent's worker thread does not exist: start a new one."""
    global _pool, _lock
    _pool = None
    _lock = threading.Lock()


os.register_at_fork(after_in_child=_forget_pool)


def _worker() -> ThreadPoolExecutor:
    global _pool
    with _lock:
        if _pool is None:
            _pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="cubelog-half")
        return _pool


def pair(first: Callable[[], T], second: Callable[[], U]) -> tuple[T, U]:
    """Run ``second`` in the worker thread while ``first`` runs in this one.

    Args:
        first: The first half (runs here).
        second: The second half (runs in the worker).

    Returns:
        Both results.

    Raises:
        Exception: Whatever either half raised (the first half's error when both did).

    Neither half may call :func:`pair` itself: the single worker would wait on itself.
    """
    fut = _worker().submit(second)
    try:
        a = first()
    except BaseException:
        fut.exception()  # wait even when the first half failed: it may share buffers
        raise
    return a, fut.result()

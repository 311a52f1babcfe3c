"""The two-halves helper of the decoders: both halves run, errors come through, and a forked
child (``compare``'s process pool forks) gets a worker of its own instead of hanging."""

from __future__ import annotations

import multiprocessing
import threading

import pytest

from cubelog.parsers.parallel import pair


def test_pair_runs_the_second_half_in_another_thread() -> None:
    here = threading.get_ident()
    a, b = pair(lambda: threading.get_ident(), lambda: threading.get_ident())
    assert a == here
    assert b != here


def test_pair_raises_what_a_half_raised() -> None:
    def boom() -> int:
        raise ValueError("second half")

    with pytest.raises(ValueError, match="second half"):
        pair(lambda: 1, boom)


def test_pair_raises_the_first_halfs_error_when_both_fail_after_both_ended() -> None:
    done = threading.Event()

    def slow_boom() -> int:
        threading.Event().wait(0.05)
        done.set()
        raise ValueError("second half")

    def boom() -> int:
        raise KeyError("first half")

    with pytest.raises(KeyError, match="first half"):
        pair(boom, slow_boom)
    assert done.is_set()  # the second half had ended (it may share the first's buffers)


def _in_child(q: multiprocessing.Queue[int]) -> None:
    q.put(sum(pair(lambda: 20, lambda: 22)))


def test_pair_after_fork_does_not_hang() -> None:
    pair(lambda: 0, lambda: 0)  # the parent's worker thread exists
    ctx = multiprocessing.get_context("fork")
    q: multiprocessing.Queue[int] = ctx.Queue()
    p = ctx.Process(target=_in_child, args=(q,))
    p.start()
    p.join(timeout=30)
    alive = p.is_alive()
    if alive:
        p.kill()
    assert not alive
    assert p.exitcode == 0
    assert q.get(timeout=5) == 42

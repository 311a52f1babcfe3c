"""Map a function over items on a local process pool or a Dask cluster, results as they finish.

One entry point, :func:`run_map`, for every many-task job in cubelog (``cubelog batch``, the
Monte-Carlo ``cubelog bench``):

- ``local``: a :class:`~concurrent.futures.ProcessPoolExecutor` (spawned processes, each
  replaced after ``max_tasks_per_child`` tasks so that a worker's memory stays bounded). When a
  worker process dies, the pool breaks; the unfinished items are resubmitted on a new pool, each
  at most ``retries`` more times.
- ``dask``: ``dask.distributed``. Without a scheduler address, a ``LocalCluster`` of worker
  processes (one thread each) on loopback (127.0.0.1, no dashboard); with one, an existing
  cluster (``tcp://HOST:PORT``). A task lost with its worker is rerun by the scheduler;
  ``retries`` reruns a task that raised.

At most ``2 x workers`` items are in flight at a time (submitted and not finished), so that a
stop (:class:`threading.Event`) takes effect quickly and memory does not grow with the number of
items. The function and the items must be picklable (a top-level function).
"""

from __future__ import annotations

import multiprocessing
import os
import signal
import threading
import time
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass
from typing import Any

from cubelog.errors import ConfigError

ENGINES = ("local", "dask")
LOOPBACK = "127.0.0.1"


@dataclass(frozen=True)
class EngineSpec:
    """Where and how to run the tasks.

    Attributes:
        kind: ``local`` or ``dask``.
        workers: Worker processes (default: the machine's cores; ignored with a scheduler).
        scheduler: Address of an existing Dask scheduler (``tcp://HOST:PORT``), dask only.
        retries: How many times an item is rerun after its worker died (or, on dask, it
            raised).
        max_tasks_per_child: Local pool: tasks a worker process runs before it is replaced.
    """

    kind: str = "local"
    workers: int | None = None
    scheduler: str | None = None
    retries: int = 3
    max_tasks_per_child: int = 200

    def validate(self) -> None:
        """Check the combination of options.

        Raises:
            ConfigError: For an unknown engine, a bad worker count, or a scheduler given to the
                local engine.
        """
        if self.kind not in ENGINES:
            raise ConfigError("--engine", f"unknown engine {self.kind!r} (known: local, dask)")
        if self.workers is not None and self.workers < 1:
            raise ConfigError("--workers", f"must be at least 1, got {self.workers}")
        if self.scheduler is not None and self.kind != "dask":
            raise ConfigError("--scheduler", "needs --engine dask")
        if self.scheduler is not None and "://" not in self.scheduler:
            raise ConfigError(
                "--scheduler", f"expected an address like tcp://HOST:PORT, got {self.scheduler!r}"
            )

    def n_workers(self) -> int:
        """The number of worker processes to start."""
        return self.workers or os.cpu_count() or 1


@dataclass
class Outcome:
    """One finished item.

    Attributes:
        index: The item's position in the input sequence.
        value: The function's return value (None when it failed).
        error: One line saying why the item failed (the function raised, or its worker died
            more often than the retries allow), else None.
    """

    index: int
    value: Any
    error: str | None = None


class EngineError(ConfigError):
    """The engine could not start (no cluster at the address, a broken installation)."""

    def __init__(self, message: str) -> None:
        super().__init__("--engine", message)


def _ignore_sigint() -> None:
    """Worker initializer: Ctrl-C is the parent's to handle (it stops the batch)."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)


def _one_line(exc: BaseException) -> str:
    text = " ".join(str(exc).split())
    return f"{type(exc).__name__}: {text}" if text else type(exc).__name__


def run_map(
    fn: Callable[[Any], Any],
    items: Sequence[Any],
    spec: EngineSpec,
    stop: threading.Event | None = None,
    on_start: Callable[[Any], None] | None = None,
) -> Iterator[Outcome]:
    """Run ``fn(item)`` for every item and yield the outcomes as they finish.

    Args:
        fn: A picklable (top-level) function of one argument.
        items: Its arguments (picklable).
        spec: The engine.
        stop: When set, no new item is submitted, the items in flight are cancelled (their
            workers stopped) and the iterator ends.
        on_start: Called once with the engine handle (the local pool or the Dask client),
            for tests and diagnostics.

    Yields:
        One :class:`Outcome` per item, in the order they finish (fewer when stopped).

    Raises:
        ConfigError: For a bad spec; EngineError when the Dask cluster cannot be reached.
    """
    spec.validate()
    if not items:
        return
    if spec.kind == "dask":
        yield from _run_dask(fn, items, spec, stop, on_start)
    else:
        yield from _run_local(fn, items, spec, stop, on_start)


def _stopped(stop: threading.Event | None) -> bool:
    return stop is not None and stop.is_set()


def _kill_pool(pool: ProcessPoolExecutor) -> None:
    """Cancel what is queued and stop the worker processes now (the items in flight are lost)."""
    procs = list((getattr(pool, "_processes", None) or {}).values())
    pool.shutdown(wait=False, cancel_futures=True)
    for p in procs:
        if p.is_alive():
            p.kill()
    for p in procs:
        p.join(timeout=5)


def _run_local(
    fn: Callable[[Any], Any],
    items: Sequence[Any],
    spec: EngineSpec,
    stop: threading.Event | None,
    on_start: Callable[[Any], None] | None,
) -> Iterator[Outcome]:
    n = min(spec.n_workers(), len(items))
    window = 2 * n
    todo = list(range(len(items)))[::-1]  # a stack: pop() gives the next index
    attempts = [0] * len(items)
    ctx = multiprocessing.get_context("spawn")
    while todo:
        pool = ProcessPoolExecutor(
            max_workers=n,
            mp_context=ctx,
            initializer=_ignore_sigint,
            max_tasks_per_child=spec.max_tasks_per_child,
        )
        if on_start is not None:
            on_start(pool)
        running: dict[Future[Any], int] = {}
        broken = False
        try:
            while (todo or running) and not broken:
                if _stopped(stop):
                    _kill_pool(pool)
                    return
                while todo and len(running) < window:
                    i = todo.pop()
                    attempts[i] += 1
                    try:
                        running[pool.submit(fn, items[i])] = i
                    except BrokenProcessPool:
                        todo.append(i)
                        attempts[i] -= 1
                        broken = True
                        break
                if not running:
                    break
                done, _ = wait(list(running), timeout=0.2, return_when=FIRST_COMPLETED)
                for fut in done:
                    i = running.pop(fut)
                    exc = fut.exception()
                    if isinstance(exc, BrokenProcessPool):
                        broken = True
                        running[fut] = i  # resubmitted below with the others in flight
                        continue
                    if exc is not None:
                        yield Outcome(i, None, _one_line(exc))
                    else:
                        yield Outcome(i, fut.result())
        finally:
            if broken or _stopped(stop):
                _kill_pool(pool)
            else:
                pool.shutdown(wait=True)
        for fut, i in running.items():
            # The pool broke: a worker died. Every unfinished item goes back in the queue.
            if fut.done() and not fut.cancelled() and fut.exception() is None:
                yield Outcome(i, fut.result())
            elif attempts[i] > spec.retries:
                yield Outcome(
                    i,
                    None,
                    f"worker process died while running this item ({attempts[i]} attempts)",
                )
            else:
                todo.append(i)


def _run_dask(
    fn: Callable[[Any], Any],
    items: Sequence[Any],
    spec: EngineSpec,
    stop: threading.Event | None,
    on_start: Callable[[Any], None] | None,
) -> Iterator[Outcome]:
    import logging

    from distributed import Client, LocalCluster, as_completed

    logging.getLogger("distributed").setLevel(logging.ERROR)
    cluster = None
    try:
        if spec.scheduler is None:
            cluster = LocalCluster(
                n_workers=min(spec.n_workers(), len(items)),
                threads_per_worker=1,
                processes=True,
                host=LOOPBACK,
                dashboard_address=None,
                silence_logs=logging.ERROR,
            )
            client = Client(cluster)
        else:
            client = Client(spec.scheduler, timeout=10)
    except (OSError, TimeoutError) as exc:
        if cluster is not None:
            cluster.close()
        where = spec.scheduler or "a LocalCluster"
        raise EngineError(f"cannot start or reach {where}: {_one_line(exc)}") from None
    try:
        if on_start is not None:
            on_start(client)
        n = max(1, len(client.scheduler_info().get("workers", {})) or spec.n_workers())
        window = 2 * n
        todo = list(range(len(items)))[::-1]
        ac = as_completed()
        index: dict[Any, tuple[int, Any]] = {}

        def submit() -> None:
            while todo and len(index) < window:
                i = todo.pop()
                fut = client.submit(fn, items[i], retries=spec.retries, pure=False)
                index[fut.key] = (i, fut)
                ac.add(fut)

        submit()
        while index:
            if _stopped(stop):
                client.cancel([f for _, f in index.values() if not f.done()], force=True)
                return
            if not ac.has_ready():
                time.sleep(0.05)
                continue
            for fut in ac.next_batch(block=False):
                i = index.pop(fut.key)[0]
                if fut.status == "finished":
                    yield Outcome(i, fut.result())
                else:
                    err = fut.exception()
                    yield Outcome(i, None, _one_line(err) if err else f"task {fut.status}")
                fut.release()
            if not _stopped(stop):
                submit()
    finally:
        client.close()
        if cluster is not None:
            cluster.close()


def map_values(fn: Callable[[Any], Any], items: Sequence[Any], spec: EngineSpec) -> Iterator[Any]:
    """:func:`run_map` for jobs where a failed item fails the job: the values as they finish.

    Raises:
        EngineError: When an item failed (its error, one line).
    """
    for outcome in run_map(fn, items, spec):
        if outcome.error is not None:
            raise EngineError(f"item {outcome.index} failed: {outcome.error}")
        yield outcome.value

"""``cubelog batch``: every log under some paths, replayed on a process pool or a Dask cluster,
into one resumable table.

Typical use::

    from pathlib import Path
    from cubelog.batch import EngineSpec, run_batch

    summary = run_batch([Path("fleet/")], Path("fleet-out"), ["batch"], EngineSpec("local", 2))
    print(summary.table)            # fleet-out/flights.parquet (and flights.csv beside it)
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from cubelog.batch.discover import Discovery, discover
from cubelog.batch.engine import EngineSpec, run_map
from cubelog.batch.store import Store
from cubelog.batch.task import LogTask, params_hash, process_log, row_key


@dataclass
class BatchSummary:
    """What a batch did (the ``cubelog batch --json`` object, see :meth:`as_dict`).

    Attributes:
        logs: Logs found (one per content).
        processed: Logs processed in this run.
        skipped: Logs skipped because every row they need is already in the table.
        rows: Rows in the table for the logs and estimators of this run.
        status: Status to its number of rows (``ok``, ``no-estimate``, ``error``).
        interrupted: The run was stopped before it finished (a rerun finishes it).
        remaining: Logs left to do after an interruption.
        ignored: Files under the paths that are not logs.
        duplicates: Paths whose content equals another log's (not processed twice).
        table: The Parquet table; csv: the CSV beside it.
        seconds: Wall time of the run; rate: logs processed per second.
        engine: ``local`` or ``dask``; workers: worker processes asked for.
    """

    logs: int
    processed: int
    skipped: int
    rows: int
    status: dict[str, int]
    interrupted: bool
    remaining: int
    ignored: int
    duplicates: list[str]
    table: str
    csv: str
    seconds: float
    rate: float
    engine: str
    workers: int | None
    estimators: list[str] = field(default_factory=list)
    report: str | None = None
    warnings: list[str] = field(default_factory=list)

    def as_dict(self) -> dict[str, Any]:
        """A JSON-ready dict."""
        import dataclasses

        return dataclasses.asdict(self)


@dataclass
class Plan:
    """The logs of a batch and the tasks still to run."""

    discovery: Discovery
    tasks: list[LogTask]
    skipped: int
    keys: set[str]


def plan_batch(
    paths: list[Path],
    store: Store,
    estimators: list[str],
    mapping: Path | None = None,
    differentiator: str = "causal",
) -> Plan:
    """Find the logs and the estimators each still needs (the rest is in the table).

    Raises:
        FileNotFoundError: For a path that does not exist.
        OSError: When the mapping file cannot be read.
    """
    found = discover(paths, out_dir=store.out)
    mapping_s = None if mapping is None else str(mapping)
    hashes = {e: params_hash(e, mapping_s, differentiator) for e in estimators}
    done = store.done_keys()
    tasks: list[LogTask] = []
    keys: set[str] = set()
    skipped = 0
    for f in found.logs:
        need = []
        for e in estimators:
            k = row_key(f.content_hash, hashes[e])
            keys.add(k)
            if k not in done:
                need.append(e)
        if not need:
            skipped += 1
            continue
        tasks.append(
            LogTask(
                path=f.path,
                content_hash=f.content_hash,
                estimators=tuple(need),
                params_hashes=tuple((e, hashes[e]) for e in need),
                mapping=mapping_s,
                differentiator=differentiator,
            )
        )
    return Plan(found, tasks, skipped, keys)


def run_batch(
    paths: list[Path],
    out: Path,
    estimators: list[str],
    engine: EngineSpec,
    mapping: Path | None = None,
    differentiator: str = "causal",
    progress: Callable[[int, int], None] | None = None,
    stop: threading.Event | None = None,
    on_start: Callable[[Any], None] | None = None,
) -> BatchSummary:
    """Process every log under ``paths`` not yet in ``out``'s table, and consolidate the table.

    Args:
        paths: Files and folders to search for logs.
        out: The output folder (``flights.parquet``, ``flights.csv``).
        estimators: Estimator names (one row per log and estimator).
        engine: Where to run (see :class:`EngineSpec`).
        mapping: A mapping file tried before the built-in presets.
        differentiator: ``causal`` or ``smooth``.
        progress: Called with (logs done, logs to do) as results arrive.
        stop: Set it (from a signal handler) to stop: the logs in flight are dropped, the
            finished ones are kept.
        on_start: Passed to :func:`cubelog.batch.engine.run_map`.

    Returns:
        The summary.

    Raises:
        FileNotFoundError: For a missing path. ConfigError: For a bad engine spec or an engine
            that cannot start.
    """
    t0 = time.perf_counter()
    engine.validate()
    store = Store(out)
    store.consolidate()  # rows of a run that crashed, before deciding what is done
    p = plan_batch(paths, store, estimators, mapping, differentiator)
    total = len(p.tasks)
    done = 0
    if progress is not None:
        progress(0, total)
    try:
        for outcome in run_map(process_log, p.tasks, engine, stop=stop, on_start=on_start):
            task = p.tasks[outcome.index]
            rows = outcome.value
            if outcome.error is not None or not rows:
                rows = _failed_rows(task, outcome.error or "the task returned no rows")
            store.append(rows)
            done += 1
            if progress is not None:
                progress(done, total)
    finally:
        table = store.consolidate()
    mine = table[table["key"].isin(p.keys)]
    counts = {s: int(n) for s, n in mine["status"].value_counts().items()}
    seconds = time.perf_counter() - t0
    interrupted = done < total
    return BatchSummary(
        logs=len(p.discovery.logs),
        processed=done,
        skipped=p.skipped,
        rows=len(mine),
        status=counts,
        interrupted=interrupted,
        remaining=total - done,
        ignored=p.discovery.ignored,
        duplicates=p.discovery.duplicates,
        table=str(store.table_path),
        csv=str(store.csv_path),
        seconds=seconds,
        rate=done / seconds if seconds > 0 else 0.0,
        engine=engine.kind,
        workers=engine.workers,
        estimators=list(estimators),
        warnings=list(store.warnings),
    )


def _failed_rows(task: LogTask, message: str) -> list[dict[str, Any]]:
    """Rows for a log whose task failed outside the task (its worker died every attempt)."""
    from cubelog.batch.task import _blank

    rows = []
    for name, phash in task.params_hashes:
        row = _blank(task, name, phash)
        row.update(status="error", reason=f"{task.path}: {message}", compute_s=None)
        rows.append(row)
    return rows

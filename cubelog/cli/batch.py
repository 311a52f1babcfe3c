"""``cubelog batch``: replay every log under some paths into one table and a fleet report."""

from __future__ import annotations

import os
import sys
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from enum import StrEnum
from pathlib import Path
from typing import Annotated

import typer

from cubelog.cli.app import app, err_console, error_line, fail, out_console
from cubelog.cli.options import (
    Differentiator,
    JsonOpt,
    MappingOpt,
    QuietOpt,
    print_json,
)
from cubelog.errors import CubelogError


class Engine(StrEnum):
    local = "local"
    dask = "dask"


@app.command()
def batch(
    paths: Annotated[
        list[Path], typer.Argument(metavar="PATH...", help="Logs and folders (searched).")
    ],
    estimators: Annotated[
        str | None,
        typer.Option("--estimators", "-e", help="Comma-separated (default: the recommended)."),
    ] = None,
    out: Annotated[
        Path, typer.Option("--out", "-o", help="Folder: flights.parquet/.csv, fleet.html.")
    ] = Path("batch-out"),
    engine: Annotated[Engine, typer.Option(help="local process pool or dask.")] = Engine.local,
    scheduler: Annotated[
        str | None, typer.Option(help="Dask scheduler tcp://HOST:PORT (default: a local one).")
    ] = None,
    workers: Annotated[int | None, typer.Option(help="Worker processes (default: cores).")] = None,
    reports: Annotated[
        bool, typer.Option("--reports", help="Also build each flight's own HTML report.")
    ] = False,
    diff: Annotated[
        Differentiator, typer.Option("--diff", help="Angular acceleration: causal or smooth.")
    ] = Differentiator.causal,
    mapping: MappingOpt = None,
    as_json: JsonOpt = False,
    quiet: QuietOpt = False,
) -> None:
    """Replay every log under PATH... into one table and a fleet report (resumable)."""
    import signal
    import threading

    from cubelog.batch import EngineSpec, run_batch
    from cubelog.batch.engine import run_map
    from cubelog.compare import parse_estimators
    from cubelog.replay.registry import RECOMMENDED
    from cubelog.reports.fleet import build_flight_report, fleet_html, flight_report_path

    spec = EngineSpec(engine.value, workers, scheduler)
    try:
        names = parse_estimators(estimators) if estimators else [RECOMMENDED]
        spec.validate()
    except CubelogError as exc:
        fail(exc.one_line())
    for p in paths:
        if not p.exists():
            fail(f"{p}: no such file or folder")
    if out.exists() and not out.is_dir():
        fail(f"{out}: exists and is not a folder")
    if mapping is not None and not mapping.is_file():
        fail(f"{mapping}: no such mapping file")
    stop = threading.Event()
    previous = signal.signal(signal.SIGINT, lambda *_: stop.set())
    show = not (
        quiet or as_json or not sys.stderr.isatty() or os.environ.get("CUBELOG_NO_PROGRESS")
    )

    @contextmanager
    def bar(label: str) -> Iterator[Callable[[int, int], None] | None]:
        if not show:
            yield None
            return
        from rich.progress import (
            BarColumn,
            MofNCompleteColumn,
            Progress,
            TextColumn,
            TimeElapsedColumn,
            TimeRemainingColumn,
        )

        with Progress(
            TextColumn(label),
            BarColumn(),
            MofNCompleteColumn(),
            TextColumn("{task.fields[rate]}"),
            TimeElapsedColumn(),
            TextColumn("ETA"),
            TimeRemainingColumn(),
            console=err_console,
            transient=True,
        ) as prog:
            task = prog.add_task(label, total=None, rate="")
            import time as _time

            t0 = _time.monotonic()

            def update(done: int, total: int) -> None:
                dt = _time.monotonic() - t0
                rate = f"{done / dt:.2f} logs/s" if done and dt > 0 else ""
                prog.update(task, completed=done, total=total, rate=rate)

            yield update

    try:
        try:
            out.mkdir(parents=True, exist_ok=True)
            with bar("batch") as cb:
                summary = run_batch(paths, out, names, spec, mapping, diff.value, cb, stop)
            for w in summary.warnings:
                sys.stderr.write(f"cubelog: warning: {' '.join(w.split())}\n")
            if summary.interrupted:
                error_line(
                    f"interrupted: {summary.processed} logs done in this run, "
                    f"{summary.remaining} left; rerun the same command to finish them"
                )
                raise typer.Exit(130)
            import pandas as pd

            table = pd.read_parquet(summary.table)
            if reports:
                ok = table[table["status"] == "ok"].drop_duplicates("content_hash")
                items = [
                    (
                        str(r["path"]),
                        str(flight_report_path(out, str(r["content_hash"]))),
                        tuple(names),
                    )
                    for _, r in ok.iterrows()
                    if not flight_report_path(out, str(r["content_hash"])).exists()
                ]
                with bar("reports") as cb:
                    for k, o in enumerate(run_map(build_flight_report, items, spec, stop), 1):
                        if o.error or str(o.value).startswith("error:"):
                            msg = o.error or str(o.value)[len("error: ") :]
                            sys.stderr.write(
                                f"cubelog: warning: report of {items[o.index][0]}: {msg}\n"
                            )
                        if cb:
                            cb(k, len(items))
                if stop.is_set():
                    error_line("interrupted while building the flight reports; rerun to finish")
                    raise typer.Exit(130)
            summary.report = str(fleet_html(table, out / "fleet.html", names))
        except CubelogError as exc:
            fail(exc.one_line())
        except OSError as exc:
            fail(f"{out}: {exc.strerror or exc}")
    finally:
        signal.signal(signal.SIGINT, previous)
    if as_json:
        print_json(summary.as_dict())
        return
    c = out_console
    st = summary.status
    c.print(
        f"{summary.logs} logs: {summary.processed} processed, "
        f"skipped {summary.skipped} already done"
        + (f", {len(summary.duplicates)} duplicates" if summary.duplicates else "")
        + f" ({summary.rate:.2f} logs/s on {summary.engine})",
        highlight=False,
    )
    c.print(
        f"rows            {summary.rows}: {st.get('ok', 0)} ok, "
        f"{st.get('no-estimate', 0)} no-estimate, {st.get('error', 0)} error",
        highlight=False,
    )
    c.print(f"table           {summary.table} (and {summary.csv})", highlight=False)
    c.print(f"fleet report    {summary.report}", highlight=False)

"""``cubelog bench``: the Monte-Carlo benchmark of the estimators over simulated flights."""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Annotated

import typer

from cubelog.cli.app import app, fail, out_console, progress_bar
from cubelog.cli.fmt import num
from cubelog.cli.options import (
    JsonOpt,
    QuietOpt,
    print_json,
)
from cubelog.errors import CubelogError


@app.command()
def bench(
    runs: Annotated[int, typer.Option(help="Monte-Carlo runs.")] = 20,
    seed: Annotated[int, typer.Option(help="Seed of every draw (same seed, same table).")] = 0,
    vary: Annotated[
        str | None,
        typer.Option(
            help="Variations: payload,noise,inertia,thrust-scale,time-offset (the default), "
            "any of the --disturbances names, or all."
        ),
    ] = None,
    disturbances: Annotated[
        str | None,
        typer.Option(
            help="Model errors of the true plant: realistic (all together), none, or some of "
            "inertia-true,thrust-scale,thrust-gains,torque-bias,gyro-bias,lag,servo-offset,"
            "time-offset,time-jitter. With it, --vary defaults to payload,noise."
        ),
    ] = None,
    estimators: Annotated[
        str | None, typer.Option("--estimators", "-e", help="Comma-separated (default all).")
    ] = None,
    duration: Annotated[float, typer.Option(help="Flight time of each run, s.")] = 150.0,
    workers: Annotated[int | None, typer.Option(help="Processes (default: cores).")] = None,
    out: Annotated[Path, typer.Option("--out", "-o", help="Folder for the tables.")] = Path(
        "bench-out"
    ),
    engine: Annotated[
        str, typer.Option(help="Where the runs go: local (process pool) or dask.")
    ] = "local",
    scheduler: Annotated[
        str | None, typer.Option(help="Dask scheduler tcp://HOST:PORT (default: a local one).")
    ] = None,
    as_json: JsonOpt = False,
    quiet: QuietOpt = False,
) -> None:
    """Monte-Carlo benchmark of every estimator over simulated flights with drawn variations."""
    from rich.table import Table

    from cubelog.compare import parse_estimators
    from cubelog.compare.bench import bench as run_bench
    from cubelog.compare.bench import parse_vary, write_tables
    from cubelog.compare.bench_scores import aggregate_scores
    from cubelog.compare.disturbances import parse_disturbances
    from cubelog.replay.registry import ESTIMATORS

    if runs < 1:
        fail(f"--runs must be at least 1, got {runs}")
    if not duration >= 20:
        fail(f"--duration must be at least 20 s (the estimators need time), got {duration}")
    try:
        names = parse_estimators(estimators) if estimators else list(ESTIMATORS)
        dist = parse_disturbances(disturbances)
        if dist and vary is None:
            vary = "payload,noise"
        variations = parse_vary(vary)
        variations = variations + tuple(d for d in dist if d not in variations)
    except CubelogError as exc:
        fail(exc.one_line())
    if out.exists() and not out.is_dir():
        fail(f"{out}: exists and is not a folder")
    import functools

    from cubelog.batch.engine import EngineSpec, map_values

    engine_spec = EngineSpec(engine, workers or min(runs, os.cpu_count() or 1), scheduler)
    try:
        engine_spec.validate()
    except CubelogError as exc:
        fail(exc.one_line())
    runner = functools.partial(map_values, spec=engine_spec)
    try:
        with progress_bar(f"bench ({runs} runs)", quiet or as_json) as cb:
            table, summary = run_bench(
                runs, seed, variations, names, duration, workers, cb, runner=runner
            )
        paths = write_tables(table, summary, out)
        scores = aggregate_scores(table.to_dict("records"))
    except CubelogError as exc:
        fail(exc.one_line())
    except OSError as exc:
        fail(f"{out}: cannot write the tables ({exc.strerror or exc})")
    if as_json:
        print_json(
            {
                "runs": runs,
                "seed": seed,
                "vary": list(variations),
                "disturbances": list(dist),
                "summary": json.loads(summary.to_json(orient="index")),
                "scores": scores,
                "files": [str(p) for p in paths],
            }
        )
        return
    t = Table(
        title=f"bench: {runs} runs, seed {seed}, vary {', '.join(variations)}", title_justify="left"
    )
    for c in (
        "estimator",
        "converged",
        "|error| mm median",
        "p90",
        "conv. s median",
        "p90 ",
        "us/sample",
        "p95 |err| x,y,z mm",
        "cov95",
        "false conv.",
    ):
        t.add_column(c, justify="left" if c == "estimator" else "right")
    for name, row in summary.iterrows():
        sc_ = scores.get(str(name), {})
        t.add_row(
            str(name),
            f"{int(row['converged'])}/{int(row['runs'])}",
            num(row["error_norm_mm_median"]),
            num(row["error_norm_mm_p90"]),
            num(row["convergence_s_median"], ".1f"),
            num(row["convergence_s_p90"], ".1f"),
            num(row["us_per_sample_median"], ".3f"),
            ",".join(num(v, ".2f") for v in sc_.get("p95_error_mm", [None] * 3)),
            num(sc_.get("coverage95"), ".2f"),
            num(sc_.get("false_convergence"), ".2f"),
        )
    out_console.print(t)
    out_console.print(f"tables: {', '.join(str(p) for p in paths)}", highlight=False)

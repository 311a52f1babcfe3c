"""``cubelog report``: an HTML or PDF report of logs and saved results."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from cubelog.cli.app import app, fail, out_console, progress_bar
from cubelog.cli.options import (
    Differentiator,
    DiffOpt,
    MappingOpt,
    ParamsOpt,
    QuietOpt,
    ServoOpt,
    ServoSource,
    SetOpt,
    TruthOpt,
    VehicleOpt,
    check_writable,
    replay_options,
)
from cubelog.errors import CubelogError


@app.command()
def report(
    inputs: Annotated[
        list[Path], typer.Argument(metavar="LOG|RESULT...", help="Logs and saved results.")
    ],
    out: Annotated[Path, typer.Option("--out", "-o", help="OUT.html or OUT.pdf.")],
    estimators: Annotated[
        str, typer.Option("--estimators", "-e", help="Estimators to replay logs with.")
    ] = "esc",
    params_file: ParamsOpt = None,
    set_: SetOpt = None,
    servo: ServoOpt = ServoSource.measured,
    diff: DiffOpt = Differentiator.causal,
    truth: TruthOpt = None,
    vehicle: VehicleOpt = None,
    mapping: MappingOpt = None,
    quiet: QuietOpt = False,
) -> None:
    """Write an HTML or PDF report (chosen by the suffix of --out) of logs and results.

    A log given without saved results is replayed with --estimators and the replay options."""
    from cubelog.compare import parse_estimators
    from cubelog.reports import check_suffix, report_from_paths

    try:
        check_suffix(out)
        names = parse_estimators(estimators)
    except (CubelogError, ValueError) as exc:
        fail(str(exc) if not isinstance(exc, CubelogError) else exc.one_line())
    opts = replay_options(params_file, set_, servo, diff, truth, vehicle)
    check_writable(out)
    for p in inputs:
        if not p.exists():
            fail(f"{p}: no such file or folder")
    try:
        with progress_bar("report", quiet):
            path = report_from_paths(inputs, out, estimators=names, options=opts, mapping=mapping)
    except CubelogError as exc:
        fail(exc.one_line())
    except OSError as exc:
        fail(f"{out}: cannot write the report ({exc.strerror or exc})")
    out_console.print(f"wrote {path}", highlight=False)

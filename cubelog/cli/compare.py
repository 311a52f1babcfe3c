"""``cubelog compare``: the estimators against each other (and the truth) on logs."""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Annotated

import typer

from cubelog.cli.app import app, fail, out_console
from cubelog.cli.fmt import fmt_com_ci, fmt_vec_mm, num
from cubelog.cli.options import (
    Differentiator,
    DiffOpt,
    JsonOpt,
    MappingOpt,
    ParamsOpt,
    QuietOpt,
    ServoOpt,
    ServoSource,
    SetOpt,
    TruthOpt,
    VehicleOpt,
    check_writable,
    load_log,
    print_json,
    replay_options,
)
from cubelog.errors import CubelogError


@app.command()
def compare(
    logs: Annotated[list[Path], typer.Argument(metavar="LOG...", help="One or more logs.")],
    estimators: Annotated[
        str, typer.Option("--estimators", "-e", help="Comma-separated: esc,kf,ekf,batch.")
    ] = "esc",
    params_file: ParamsOpt = None,
    set_: SetOpt = None,
    servo: ServoOpt = ServoSource.measured,
    diff: DiffOpt = Differentiator.causal,
    truth: TruthOpt = None,
    vehicle: VehicleOpt = None,
    out: Annotated[
        Path | None, typer.Option("--out", "-o", help="Save the comparison archive (one log).")
    ] = None,
    mapping: MappingOpt = None,
    as_json: JsonOpt = False,
    quiet: QuietOpt = False,
) -> None:
    """Benchmark CoM estimators against each other (and the truth) on logs."""
    from rich.table import Table

    from cubelog.compare import parse_estimators

    try:
        names = parse_estimators(estimators)
    except CubelogError as exc:
        fail(exc.one_line())
    opts = replay_options(params_file, set_, servo, diff, truth, vehicle)
    if out is not None:
        if len(logs) != 1:
            fail("--out saves the comparison of one log; give one LOG")
        check_writable(out)
    results = {}
    for path in logs:
        log = load_log(path, mapping, quiet or as_json, for_replay=True)
        try:
            results[str(path)] = opts.compare(log, names)
        except CubelogError as exc:
            fail(exc.one_line())  # one line: a missing signal names the damage itself
        if not as_json:  # the reader's warnings once per log (JSON: in each estimator's)
            from cubelog.replay.run import log_warnings

            for w in log_warnings(log):
                sys.stderr.write(f"cubelog: warning: {path}: {' '.join(w.split())}\n")
    if out is not None:
        next(iter(results.values())).save(out)
    if as_json:
        if len(results) == 1:
            print_json(next(iter(results.values())).as_json())
        else:
            print_json({p: c.as_json() for p, c in results.items()})
        return
    for log_name, comp in results.items():
        table = Table(
            title=f"{log_name}"
            + ("" if comp.truth is None else f"  (truth {fmt_vec_mm(comp.truth)})"),
            title_justify="left",
        )
        cols = [
            "estimator",
            "CoM ± 95 % (mm)",
            "error (mm)",
            "|error| mm",
            "conv. s",
            "RMS after conv. mm",
            "peak mm",
            "us/sample",
            "agree mm",
        ]
        for c in cols:
            table.add_column(
                c,
                justify="left" if c in ("estimator", "CoM ± 95 % (mm)", "error (mm)") else "right",
            )
        for name, m in comp.metrics.items():
            err = m["error_mm"]
            table.add_row(
                name + (" *" if name == comp.recommended else ""),
                fmt_com_ci(m["com"], m.get("ci95_mm")),
                "-" if err is None else "[" + ", ".join(num(e) for e in err) + "]",
                num(m["error_norm_mm"]),
                num(m["convergence_s"], ".1f"),
                num(m["rms_after_convergence_mm"]),
                num(m["peak_error_mm"], ".1f"),
                num(m["us_per_sample"], ".3f"),
                num(m.get("agreement_mm")),
            )
        out_console.print(table)
        if comp.recommended is not None:
            out_console.print(
                f"recommended (*): {comp.recommended}: {comp.recommended_reason}", highlight=False
            )
        else:
            out_console.print(f"recommended: none ({comp.recommended_reason})", highlight=False)
        for note in comp.notes:
            out_console.print(f"note: {note}", highlight=False)

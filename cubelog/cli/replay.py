"""``cubelog replay``: rerun an estimator on a log's recorded data, or sweep the ESC."""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Annotated, Any

import typer

from cubelog.cli.app import app, error_line, fail, out_console
from cubelog.cli.fmt import fmt_com_ci, fmt_vec_mm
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
def replay(
    log_path: Annotated[Path, typer.Argument(metavar="LOG", help="Log file or bag folder.")],
    estimator: Annotated[str, typer.Option(help="Estimator: esc, kf, ekf, batch, ident.")] = "esc",
    check: Annotated[
        bool,
        typer.Option(
            "--check",
            help="Replay with the onboard parameters and compare "
            "with the logged onboard estimate (exit 1 if it differs > 1e-6 m).",
        ),
    ] = False,
    sweep: Annotated[
        list[str] | None,
        typer.Option(
            "--sweep", help="NAME=v1,v2,... (repeatable: cartesian product), e.g. g1=1,1.5,2."
        ),
    ] = None,
    params_file: ParamsOpt = None,
    set_: SetOpt = None,
    servo: ServoOpt = ServoSource.measured,
    diff: DiffOpt = Differentiator.causal,
    truth: TruthOpt = None,
    vehicle: VehicleOpt = None,
    out: Annotated[
        Path | None, typer.Option("--out", "-o", help="Save the result archive.")
    ] = None,
    mapping: MappingOpt = None,
    as_json: JsonOpt = False,
    quiet: QuietOpt = False,
) -> None:
    """Rerun the CoM estimator (and the allocation) on a log's recorded data."""
    from cubelog.replay import ESTIMATORS

    if estimator not in ESTIMATORS:
        fail(f"unknown estimator {estimator!r} (known: {', '.join(ESTIMATORS)})")
    opts = replay_options(params_file, set_, servo, diff, truth, vehicle)
    if sweep:
        from cubelog.replay.sweep import parse_sweep

        if estimator != "esc":
            fail(f"--sweep sweeps the ESC's parameters; it does not run --estimator {estimator}")
        if check:
            fail("--sweep and --check do not go together (--check replays one parameter set)")
        try:
            grid = parse_sweep(sweep)
        except CubelogError as exc:
            fail(exc.one_line())
    if out is not None:
        check_writable(out)
    from cubelog.replay.inputs import replay_signals

    needs = replay_signals(opts.servo, check, opts.truth is None)
    log = load_log(log_path, mapping, quiet or as_json, for_replay=True, signals=needs)
    try:
        params, origin = opts.params_for(log)
        inputs = opts.inputs(log, params)
        if sweep:
            _run_sweep(log, inputs, params, grid, opts.truth, as_json, out)
            return
        result = opts.replay(log, estimator, check, (params, origin), inputs)
        if out is not None:
            result.save(out)
    except CubelogError as exc:
        fail(exc.one_line())
    s = result.summary
    if as_json:
        print_json({k: v for k, v in s.items()})
    else:
        c = out_console
        c.print(f"estimator       {s['estimator']} ({origin})", highlight=False)
        c.print(
            f"samples         {s['samples']} over {s['duration_s']:.1f} s, "
            f"dithered {s['dither_s']:.1f} s",
            highlight=False,
        )
        c.print(f"CoM estimate    {fmt_com_ci(s['com'], s.get('ci95_mm'))} mm", highlight=False)
        if all(h is None for h in s.get("ci95_mm") or [None]):
            c.print(f"interval        none: {s.get('interval', '')}", highlight=False)
        else:
            c.print("interval        ± is the 95 % half-width per axis", highlight=False)
        c.print(f"CoM truth       {fmt_vec_mm(s['com_true'])}", highlight=False)
        if s["error_mm"] is not None:
            c.print(
                "error           ["
                + ", ".join("n/a" if e is None else f"{e:+.2f}" for e in s["error_mm"])
                + "] mm",
                highlight=False,
            )
        conv = s["convergence_s"]
        rule = {
            "truth": "within 2 mm of the truth",
            "own interval": "95 % interval within 2 mm, estimate inside its final interval",
        }.get(s["convergence_reference"], "no truth, and this estimator gives no interval")
        c.print(
            f"convergence     {'not converged' if conv is None else f'{conv:.1f} s'} ({rule})",
            highlight=False,
        )
        if check:
            c.print(
                f"check           max |replay - onboard| = {s['check_max_diff_m']:.3g} m",
                highlight=False,
            )
        if "balance" in s:
            from cubelog.replay.balance import balance_line

            c.print(f"vehicle         {s['vehicle']}", highlight=False)
            c.print(f"balance         {balance_line(s['balance'])}", highlight=False)
        for w in s["warnings"]:
            sys.stderr.write(f"cubelog: warning: {' '.join(w.split())}\n")
        if out is not None:
            c.print(f"result          {out}", highlight=False)
    if check and not s["check_max_diff_m"] <= 1e-6:
        error_line(
            f"{log_path}: replay differs from the onboard estimate by "
            f"{s['check_max_diff_m']:.3g} m (> 1e-6 m)"
        )
        raise typer.Exit(1)


def _run_sweep(
    log: Any,
    inputs: Any,
    params: Any,
    grid: dict[str, list[float]],
    truth: Any,
    as_json: bool,
    out: Path | None,
) -> None:
    from cubelog.replay.run import truth_of
    from cubelog.replay.sweep import sweep_rows

    swept = sweep_rows(grid, params, inputs, truth_of(log, truth))
    rows = swept.rows
    if out is not None:
        import pandas as pd

        def _nan(v: float | None) -> float:
            return float("nan") if v is None else v

        pd.DataFrame(
            [
                {
                    **{k: v for k, v in r.items() if k not in ("com", "error_mm")},
                    **{f"com_{a}": _nan(r["com"][i]) for i, a in enumerate("xyz")},
                    **(
                        {f"error_mm_{a}": _nan(r["error_mm"][i]) for i, a in enumerate("xyz")}
                        if r["error_mm"]
                        else {}
                    ),
                }
                for r in rows
            ]
        ).to_parquet(out)
    if as_json:
        print_json(
            {
                "sweep": rows,
                "parameters": list(grid),
                "combinations": len(rows),
                "observable": list(swept.observable),
                "convergence_reference": swept.convergence_reference,
                "warnings": swept.notes,
            }
        )
        return
    from rich.table import Table

    table = Table(title=f"sweep: {len(rows)} combinations", title_justify="left")
    for name in grid:
        table.add_column(name, justify="right")
    table.add_column("CoM estimate (mm)")
    table.add_column("error (mm)")
    table.add_column("conv. s", justify="right")
    for r in rows:
        table.add_row(
            *[f"{r[n]:g}" for n in grid],
            fmt_vec_mm(r["com"]).removesuffix(" mm"),
            "-"
            if r["error_mm"] is None
            else "[" + ", ".join("n/a" if e is None else f"{e:+.2f}" for e in r["error_mm"]) + "]",
            "-" if r["convergence_s"] is None else f"{r['convergence_s']:.1f}",
        )
    out_console.print(table)
    for note in swept.notes:
        sys.stderr.write(f"cubelog: warning: {' '.join(note.split())}\n")

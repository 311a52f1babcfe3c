"""The ``cubelog`` command line: one verb per job.

Only this module turns library errors into one-line messages and exit codes:
0 success, 1 a check that did not pass, 2 bad input (file, format, arguments).
"""

from __future__ import annotations

import json
import os
import sys
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from enum import StrEnum
from pathlib import Path
from typing import Annotated, Any, NoReturn

import typer
from rich.console import Console

from cubelog import __version__
from cubelog.errors import CubelogError

app = typer.Typer(
    name="cubelog",
    help="Flight-log analysis and offline ESC centre-of-mass estimator replay for "
    "fully-actuated multirotors.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)

err_console = Console(stderr=True)
# Tables keep their columns when piped or captured (rich assumes 80 columns there).
out_console = Console(width=None if sys.stdout.isatty() else 160)


def error_line(message: str) -> None:
    """Write ``cubelog: error: message`` as exactly one line on stderr."""
    sys.stderr.write("cubelog: error: " + " ".join(str(message).split()) + "\n")
    sys.stderr.flush()


def fail(message: str, code: int = 2) -> NoReturn:
    """Print one line to stderr and exit."""
    error_line(message)
    raise typer.Exit(code)


@contextmanager
def progress_bar(label: str, quiet: bool) -> Iterator[Callable[[int, int], None] | None]:
    """A rich progress bar on a terminal; nothing when piped or quiet."""
    if quiet or not sys.stderr.isatty() or os.environ.get("CUBELOG_NO_PROGRESS"):
        yield None
        return
    from rich.progress import BarColumn, Progress, TextColumn, TimeRemainingColumn

    with Progress(
        TextColumn(label),
        BarColumn(),
        TextColumn("{task.percentage:>3.0f}%"),
        TimeRemainingColumn(),
        console=err_console,
        transient=True,
    ) as prog:
        task = prog.add_task(label, total=None)

        def update(done: int, total: int) -> None:
            prog.update(task, completed=done, total=total)

        yield update


def _version(value: bool) -> None:
    if value:
        out_console.print(f"cubelog {__version__}", highlight=False)
        raise typer.Exit()


@app.callback()
def _main(
    version: Annotated[
        bool,
        typer.Option("--version", callback=_version, is_eager=True, help="Show the version."),
    ] = False,
) -> None:
    """cubelog: flight logs in, estimates and reports out."""


class Scenarios(StrEnum):
    hover_com = "hover-com"
    transport = "transport"


class SimFormat(StrEnum):
    mcap = "mcap"
    ros1 = "ros1"
    ros2 = "ros2"
    tlog = "tlog"
    bin = "bin"
    ulog = "ulog"
    parquet = "parquet"
    csv = "csv"


class Dialect(StrEnum):
    cubelog = "cubelog"
    px4 = "px4"
    ardupilot = "ardupilot"


SIM_FORMATS = {
    "mcap": "mcap",
    "ros1": "ros1",
    "ros2": "ros2",
    "tlog": "tlog",
    "bin": "dataflash",
    "ulog": "ulog",
    "parquet": "parquet",
    "csv": "csv",
}


class OnOff(StrEnum):
    on = "on"
    off = "off"


def _check_writable(path: Path) -> None:
    """Fail early (before any work) when ``path`` cannot be written."""
    parent = path.parent if str(path.parent) else Path(".")
    if path.is_dir():
        fail(f"{path}: is a folder, expected an output file path")
    if not parent.exists():
        fail(f"{path}: folder {parent} does not exist")
    existed = path.exists()
    try:
        with path.open("ab"):
            pass
    except OSError as exc:
        fail(f"{path}: cannot write the output ({exc.strerror or exc})")
    if not existed:
        path.unlink(missing_ok=True)


def _print_json(obj: Any) -> None:
    sys.stdout.write(json.dumps(obj, indent=None, allow_nan=False) + "\n")


VehicleOpt = Annotated[
    str | None,
    typer.Option(
        "--vehicle",
        help="Vehicle file (TOML, docs/vehicle.md) or name: cube (default), quad-x, quad-plus, "
        "hexa-x, hexa-plus, octa-x, octa-plus.",
    ),
]


@app.command()
def simulate(
    out: Annotated[Path, typer.Option("--out", "-o", help="Output log (.mcap).")],
    scenario: Annotated[
        Scenarios | None, typer.Option(help="Built-in scenario (default hover-com).")
    ] = None,
    esc: Annotated[OnOff, typer.Option(help="Run the onboard ESC estimator.")] = OnOff.on,
    scenario_file: Annotated[
        Path | None, typer.Option("--scenario-file", help="Scenario TOML file.")
    ] = None,
    duration: Annotated[float | None, typer.Option(help="Flight time, s.")] = None,
    seed: Annotated[int | None, typer.Option(help="Random seed.")] = None,
    fmt: Annotated[
        SimFormat, typer.Option("--format", help="Log format to write.")
    ] = SimFormat.mcap,
    vehicle: VehicleOpt = None,
    dialect: Annotated[
        Dialect,
        typer.Option(
            help="cubelog: the log schema; px4 (ulog) / ardupilot (bin, tlog): what the "
            "autopilot would log (its messages, actuator outputs and parameters)."
        ),
    ] = Dialect.cubelog,
    as_json: Annotated[bool, typer.Option("--json", help="Print one JSON object.")] = False,
    quiet: Annotated[bool, typer.Option("--quiet", "-q", help="No progress bar.")] = False,
) -> None:
    """Fly the bundled plant model (or, with --vehicle, a standard multirotor) and write a
    synthetic log."""
    import dataclasses

    from cubelog.sim.logs import write_sim_log
    from cubelog.sim.scenario import builtin, load_scenario
    from cubelog.sim.simulate import simulate as run_sim

    try:
        if scenario_file is not None:
            if scenario is not None:
                fail("give either --scenario or --scenario-file, not both")
            sc = load_scenario(scenario_file)
        else:
            sc = builtin((scenario or Scenarios.hover_com).value, esc.value)
        if duration is not None:
            if not duration > 0:
                fail(f"--duration must be positive, got {duration}")
            sc = dataclasses.replace(sc, duration=duration)
        if seed is not None:
            sc = dataclasses.replace(sc, seed=seed)
        sc.validate()
        _check_writable(out)
        if vehicle is not None and vehicle != "cube":
            from cubelog.sim.multirotor import fly_and_write

            lines, summary = fly_and_write(sc, vehicle, out, SIM_FORMATS[fmt.value])
            if as_json:
                _print_json(summary)
            for line in [] if as_json else lines:
                out_console.print(line, highlight=False)
            return
        with progress_bar("simulating", quiet or as_json) as cb:
            result = run_sim(sc, progress=cb)
        if dialect is Dialect.cubelog:
            write_sim_log(result, out, SIM_FORMATS[fmt.value])
        else:
            from cubelog.sim.dialects import write_dialect_log

            write_dialect_log(result, out, SIM_FORMATS[fmt.value], dialect.value)
    except CubelogError as exc:
        fail(exc.one_line())
    summary = result.summary()
    if as_json:
        _print_json(
            {
                k: summary[k]
                for k in (
                    "scenario",
                    "duration_s",
                    "crashed",
                    "com_true",
                    "com_est_final",
                    "max_abs_roll_rad",
                    "max_abs_pitch_rad",
                    "servo_saturated_s",
                )
            }
        )
        return
    _print_sim_summary(summary, out)


def _mm(v: Any) -> str:
    return "[" + ", ".join(f"{1000 * float(x):+.1f}" for x in v) + "] mm"


def _print_sim_summary(s: dict[str, Any], out: Path) -> None:
    c = out_console
    c.print(f"scenario        {s['scenario']} (ESC {s['esc']})", highlight=False)
    c.print(f"duration        {s['duration_s']:.1f} s", highlight=False)
    c.print(f"CoM estimate    {_mm(s['com_est_final'])}", highlight=False)
    c.print(f"CoM truth       {_mm(s['com_true'])}", highlight=False)
    c.print(f"max |roll|      {s['max_abs_roll_rad']:.4f} rad", highlight=False)
    c.print(f"max |pitch|     {s['max_abs_pitch_rad']:.4f} rad", highlight=False)
    c.print(f"servo saturated {s['servo_saturated_s']:.2f} s", highlight=False)
    crashed = f"yes ({s['crash_reason']})" if s["crashed"] else "no"
    c.print(f"crashed         {crashed}", highlight=False)
    c.print(f"log             {out}", highlight=False)


MappingOpt = Annotated[
    Path | None,
    typer.Option("--mapping", "-m", help="TOML mapping file, tried before the built-in presets."),
]
JsonOpt = Annotated[bool, typer.Option("--json", help="Print one JSON object.")]
QuietOpt = Annotated[bool, typer.Option("--quiet", "-q", help="No progress bar.")]


def load_log(path: Path, mapping: Path | None, quiet: bool, for_replay: bool = False) -> Any:
    """Load a log with a progress bar; errors become one line and exit code 2."""
    from cubelog.log import load
    from cubelog.log.flightlog import load_for_replay

    loader = load_for_replay if for_replay else load
    try:
        with progress_bar(f"reading {path.name}", quiet) as cb:
            return loader(path, mapping=mapping, progress=cb)
    except CubelogError as exc:
        fail(exc.one_line())


def info_dict(log: Any) -> dict[str, Any]:
    """The ``cubelog info --json`` object."""
    from datetime import UTC, datetime

    from cubelog.vehicle.fromlog import describe as describe_vehicle

    sigs = log.available_signals()
    start = log.start_ns
    return {
        "path": log.path,
        "format": log.format,
        "duration_s": round(log.duration_s, 6),
        "start_time": None
        if start is None
        else datetime.fromtimestamp(start * 1e-9, UTC).isoformat().replace("+00:00", "Z"),
        "topics": [s.as_dict() for s in log.topic_stats()],
        "signals": list(sigs),
        "signal_sources": {n: s.source for n, s in sigs.items()},
        "missing_for_replay": log.missing_for_replay(),
        "warnings": list(log.damage.warnings),
        "damage": {
            "bad_frames": log.damage.bad_frames,
            "bytes_skipped": log.damage.bytes_skipped,
            "truncated": log.damage.truncated,
            "time_outliers": dict(log.damage.time_outliers),
        },
        "params": len(log.meta.params),
        "text_messages": len(log.meta.text),
        "vehicle_from_log": describe_vehicle(log.log_vehicle),
    }


@app.command()
def info(
    log_path: Annotated[Path, typer.Argument(metavar="LOG", help="Log file or bag folder.")],
    mapping: MappingOpt = None,
    vehicle: VehicleOpt = None,
    as_json: JsonOpt = False,
    quiet: QuietOpt = False,
) -> None:
    """Show what a log holds: topics, rates, canonical signals, what replay lacks, damage."""
    from rich.markup import escape
    from rich.table import Table

    from cubelog.replay.inputs import missing_for
    from cubelog.vehicle.file import (
        check_vehicle_spec,
        vehicle_for_log,
        vehicle_lines,
        vehicle_summary,
    )

    log = load_log(log_path, mapping, quiet or as_json)
    d = info_dict(log)
    if vehicle is not None:
        try:
            check_vehicle_spec(vehicle)
        except CubelogError as exc:
            fail(exc.one_line())
    try:
        veh: Any = vehicle_for_log(log, vehicle)
        no_vehicle = ""
    except CubelogError as exc:  # an autopilot log of no multirotor: info still shows the log
        veh, no_vehicle = None, exc.one_line()
    d["vehicle"] = None if veh is None else vehicle_summary(veh)
    d["no_vehicle"] = no_vehicle or None
    d["missing_for_replay"] = missing_for(log, veh)
    if as_json:
        _print_json(d)
        return
    c = out_console
    c.print(
        f"[bold]{escape(d['path'])}[/bold]  format {d['format']}, "
        f"{d['duration_s']:.3f} s, start {d['start_time'] or 'unknown (boot time only)'}"
    )
    table = Table(title="topics", title_justify="left")
    for col in ("topic", "type", "count", "rate Hz", "span s"):
        table.add_column(col, justify="right" if col in ("count", "rate Hz") else "left")
    for s in log.topic_stats():
        table.add_row(
            escape(s.name),
            escape(s.type),
            str(s.count),
            f"{s.rate_hz:.1f}",
            f"{s.start_s:.2f}-{s.end_s:.2f}",
        )
    c.print(table)
    sig = Table(title="canonical signals", title_justify="left")
    sig.add_column("signal")
    sig.add_column("from")
    for n, src in d["signal_sources"].items():
        sig.add_row(n, escape(src))
    c.print(sig)
    own = log.log_vehicle.vehicle
    lines = list(d["vehicle_from_log"]) if log.log_vehicle.autopilot else []
    if veh is not None and not (own is not None and veh is own):
        lines += ["replay uses: " + vehicle_lines(veh)[0], *vehicle_lines(veh)[1:]]
    for line in lines:
        c.print(escape(line), highlight=False)
    if d["missing_for_replay"]:
        c.print("replay needs, missing: " + ", ".join(d["missing_for_replay"]))
    else:
        c.print("replay: every input is present")
    for w in d["warnings"]:
        c.print(f"[yellow]warning:[/yellow] {escape(' '.join(w.split()))}")


class ConvertTo(StrEnum):
    mcap = "mcap"
    ros2 = "ros2"
    ros1 = "ros1"
    ulog = "ulog"
    tlog = "tlog"
    bin = "bin"
    parquet = "parquet"
    csv = "csv"


@app.command()
def convert(
    log_path: Annotated[Path, typer.Argument(metavar="LOG", help="Log file or bag folder.")],
    out: Annotated[
        Path,
        typer.Argument(
            metavar="OUT",
            help="Output file (mcap, ros1, ulog, tlog, bin) or folder (ros2, parquet, csv).",
        ),
    ],
    to: Annotated[ConvertTo, typer.Option("--to", help="Output format.")],
    mapping: MappingOpt = None,
    quiet: QuietOpt = False,
) -> None:
    """Convert a log to any format cubelog writes. Topics the target cannot carry are named
    in one warning line; the rest is written."""
    from cubelog.parsers import convert as conv
    from cubelog.parsers.base import ParsedLog

    log = load_log(log_path, mapping, quiet)
    target = to.value
    if target in conv.FOLDER_TARGETS:
        if out.exists() and not out.is_dir():
            fail(f"{out}: exists and is not a folder")
        if target == "ros2" and out.exists():
            fail(f"{out}: exists; a ROS 2 bag is written to a new folder")
    else:
        _check_writable(out)
    parsed = ParsedLog(
        log.path,
        log.format,
        log.topics,
        log.meta,
        log.damage,
        log.undecoded,
        log.undecoded_spans,
        log.source_format,
    )
    try:
        done = conv.convert_log(parsed, out, target)
    except CubelogError as exc:
        fail(exc.one_line())
    except OSError as exc:
        fail(f"{out}: cannot write ({exc.strerror or exc})")
    for w in log.damage.warnings:
        sys.stderr.write(f"cubelog: warning: {' '.join(w.split())}\n")
    if done.dropped:
        sys.stderr.write(f"cubelog: warning: {done.dropped_line()}\n")
    out_console.print(
        f"wrote {out} ({len(done.written)} topics, {target})", highlight=False, soft_wrap=True
    )


class ServoSource(StrEnum):
    measured = "measured"
    model = "model"


class Differentiator(StrEnum):
    causal = "causal"
    smooth = "smooth"


# The options of every verb that replays (replay, compare, report), defined once; one function,
# replay_options(), turns them into the library's ReplayOptions (cubelog/compare/options.py).
ParamsOpt = Annotated[
    Path | None,
    typer.Option("--params", help="Parameter TOML, over the log's onboard parameters."),
]
SetOpt = Annotated[
    list[str] | None,
    typer.Option("--set", help="Override a parameter, applied last (repeatable): esc.g1=2.0."),
]
ServoOpt = Annotated[ServoSource, typer.Option("--servo", help="Servo angles: measured or model.")]
DiffOpt = Annotated[
    Differentiator,
    typer.Option("--diff", help="Angular acceleration: causal (onboard) or smooth (offline)."),
]
TruthOpt = Annotated[
    str | None,
    typer.Option(
        "--truth",
        help="True CoM x,y,z in metres, or 'none' to ignore any truth the log carries.",
    ),
]


def replay_options(
    params_file: Path | None,
    set_: list[str] | None,
    servo: ServoSource,
    diff: Differentiator,
    truth: str | None,
    vehicle: str | None = None,
) -> Any:
    """The shared replay options as the library's ``ReplayOptions``; a bad one is one line
    on stderr and exit 2."""
    from cubelog.compare.options import ReplayOptions, parse_truth
    from cubelog.vehicle.file import check_vehicle_spec

    try:
        if vehicle is not None:
            check_vehicle_spec(vehicle)
        return ReplayOptions(
            params_file,
            tuple(set_ or ()),
            servo.value,
            diff.value,
            parse_truth(truth),
            vehicle,
        )
    except CubelogError as exc:
        fail(exc.one_line())


def _fmt_com_ci(com: Any, ci: Any) -> str:
    """``[+17.51 ±0.62, ...]``: the estimate in mm with its 95 % half-width where it has one."""
    if com is None:
        return "-"
    ci = ci or [None, None, None]
    parts = []
    for c, h in zip(com, ci, strict=True):
        if c is None:
            parts.append("n/a")
        else:
            parts.append(f"{1000 * c:+.2f}" + ("" if h is None else f" ±{h:.2f}"))
    return "[" + ", ".join(parts) + "]"


def _fmt_vec_mm(v: Any) -> str:
    if v is None:
        return "-"
    return "[" + ", ".join("n/a" if x is None else f"{1000 * x:+.2f}" for x in v) + "] mm"


@app.command()
def replay(
    log_path: Annotated[Path, typer.Argument(metavar="LOG", help="Log file or bag folder.")],
    estimator: Annotated[str, typer.Option(help="Estimator: esc, kf, ekf or batch.")] = "esc",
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
        _check_writable(out)
    log = load_log(log_path, mapping, quiet or as_json, for_replay=True)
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
        _print_json({k: v for k, v in s.items()})
    else:
        c = out_console
        c.print(f"estimator       {s['estimator']} ({origin})", highlight=False)
        c.print(
            f"samples         {s['samples']} over {s['duration_s']:.1f} s, "
            f"dithered {s['dither_s']:.1f} s",
            highlight=False,
        )
        c.print(f"CoM estimate    {_fmt_com_ci(s['com'], s.get('ci95_mm'))} mm", highlight=False)
        if all(h is None for h in s.get("ci95_mm") or [None]):
            c.print(f"interval        none: {s.get('interval', '')}", highlight=False)
        else:
            c.print("interval        ± is the 95 % half-width per axis", highlight=False)
        c.print(f"CoM truth       {_fmt_vec_mm(s['com_true'])}", highlight=False)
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
        _print_json(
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
            _fmt_vec_mm(r["com"]).removesuffix(" mm"),
            "-"
            if r["error_mm"] is None
            else "[" + ", ".join("n/a" if e is None else f"{e:+.2f}" for e in r["error_mm"]) + "]",
            "-" if r["convergence_s"] is None else f"{r['convergence_s']:.1f}",
        )
    out_console.print(table)
    for note in swept.notes:
        sys.stderr.write(f"cubelog: warning: {' '.join(note.split())}\n")


def _num(v: Any, fmt: str = ".2f") -> str:
    return "-" if v is None else format(v, fmt)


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
        _check_writable(out)
    results = {}
    for path in logs:
        log = load_log(path, mapping, quiet or as_json, for_replay=True)
        try:
            results[str(path)] = opts.compare(log, names)
        except CubelogError as exc:
            fail(exc.one_line())
    if out is not None:
        next(iter(results.values())).save(out)
    if as_json:
        if len(results) == 1:
            _print_json(next(iter(results.values())).as_json())
        else:
            _print_json({p: c.as_json() for p, c in results.items()})
        return
    for log_name, comp in results.items():
        table = Table(
            title=f"{log_name}"
            + ("" if comp.truth is None else f"  (truth {_fmt_vec_mm(comp.truth)})"),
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
                _fmt_com_ci(m["com"], m.get("ci95_mm")),
                "-" if err is None else "[" + ", ".join(_num(e) for e in err) + "]",
                _num(m["error_norm_mm"]),
                _num(m["convergence_s"], ".1f"),
                _num(m["rms_after_convergence_mm"]),
                _num(m["peak_error_mm"], ".1f"),
                _num(m["us_per_sample"], ".3f"),
                _num(m.get("agreement_mm")),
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
        _print_json(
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
            _num(row["error_norm_mm_median"]),
            _num(row["error_norm_mm_p90"]),
            _num(row["convergence_s_median"], ".1f"),
            _num(row["convergence_s_p90"], ".1f"),
            _num(row["us_per_sample_median"], ".3f"),
            ",".join(_num(v, ".2f") for v in sc_.get("p95_error_mm", [None] * 3)),
            _num(sc_.get("coverage95"), ".2f"),
            _num(sc_.get("false_convergence"), ".2f"),
        )
    out_console.print(t)
    out_console.print(f"tables: {', '.join(str(p) for p in paths)}", highlight=False)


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
    _check_writable(out)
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
        _print_json(summary.as_dict())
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


def main() -> None:
    """Console-script entry point: usage errors too are one line on stderr, exit code 2."""
    try:  # typer >= 0.20 vendors click
        from typer._click import exceptions as cx
    except ImportError:  # pragma: no cover - older typer depends on click
        from click import exceptions as cx  # type: ignore[no-redef]

    exits: tuple[type[BaseException], ...] = (typer.Exit,)
    if hasattr(cx, "Exit"):
        exits = (*exits, cx.Exit)
    try:
        rc = app(prog_name="cubelog", standalone_mode=False)
    except cx.UsageError as exc:
        if type(exc).__name__ == "NoArgsIsHelpError":
            sys.stdout.write(exc.format_message() if exc.ctx is None else exc.ctx.get_help())
            sys.stdout.write("\n")
            sys.exit(0)
        hint = ""
        if exc.ctx is not None:
            hint = f" (see '{exc.ctx.command_path} --help')"
        error_line(exc.format_message() + hint)
        sys.exit(2)
    except exits as exc:
        sys.exit(getattr(exc, "exit_code", 0))
    except cx.ClickException as exc:
        error_line(exc.format_message())
        sys.exit(2)
    except typer.Abort:
        err_console.print("cubelog: interrupted")
        sys.exit(130)
    except KeyboardInterrupt:
        err_console.print("cubelog: interrupted")
        sys.exit(130)
    sys.exit(rc if isinstance(rc, int) else 0)


if __name__ == "__main__":
    main()

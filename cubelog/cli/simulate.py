"""``cubelog simulate``: fly the bundled plant model and write a synthetic log."""

from __future__ import annotations

from enum import StrEnum
from pathlib import Path
from typing import Annotated, Any

import typer

from cubelog.cli.app import app, fail, out_console, progress_bar
from cubelog.cli.options import (
    VehicleOpt,
    check_writable,
    print_json,
)
from cubelog.errors import CubelogError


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


class Dialect(StrEnum):
    cubelog = "cubelog"
    px4 = "px4"
    ardupilot = "ardupilot"


class OnOff(StrEnum):
    on = "on"
    off = "off"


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
        check_writable(out)
        if vehicle is not None and vehicle != "cube":
            from cubelog.sim.multirotor import fly_and_write

            lines, summary = fly_and_write(
                sc, vehicle, out, SIM_FORMATS[fmt.value], dialect.value
            )
            if as_json:
                print_json(summary)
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
        print_json(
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

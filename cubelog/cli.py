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
out_console = Console()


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
    fmt: Annotated[str, typer.Option("--format", help="Log format to write.")] = "mcap",
    as_json: Annotated[bool, typer.Option("--json", help="Print one JSON object.")] = False,
    quiet: Annotated[bool, typer.Option("--quiet", "-q", help="No progress bar.")] = False,
) -> None:
    """Fly the bundled plant model and write a synthetic log."""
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
        with progress_bar("simulating", quiet or as_json) as cb:
            result = run_sim(sc, progress=cb)
        write_sim_log(result, out, fmt)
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

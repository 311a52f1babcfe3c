"""The options shared by several verbs, defined once, and the helpers every verb uses
(loading a log, checking an output path, printing JSON).

One function, :func:`replay_options`, turns the replay options of ``replay``, ``compare`` and
``report`` into the library's ``ReplayOptions`` (cubelog/compare/options.py).
"""

from __future__ import annotations

import json
import sys
from enum import StrEnum
from pathlib import Path
from typing import Annotated, Any

import typer

from cubelog.cli.app import fail, progress_bar
from cubelog.errors import CubelogError


def check_writable(path: Path) -> None:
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


def print_json(obj: Any) -> None:
    sys.stdout.write(json.dumps(obj, indent=None, allow_nan=False) + "\n")


MappingOpt = Annotated[
    Path | None,
    typer.Option("--mapping", "-m", help="TOML mapping file, tried before the built-in presets."),
]
JsonOpt = Annotated[bool, typer.Option("--json", help="Print one JSON object.")]
QuietOpt = Annotated[bool, typer.Option("--quiet", "-q", help="No progress bar.")]


def load_log(
    path: Path,
    mapping: Path | None,
    quiet: bool,
    for_replay: bool = False,
    signals: tuple[str, ...] | None = None,
) -> Any:
    """Load a log with a progress bar; errors become one line and exit code 2.

    Args:
        path: The log.
        mapping: A mapping file tried first.
        quiet: No progress bar.
        for_replay: Read only the topics a replay may need
            (:func:`cubelog.log.flightlog.load_for_replay`).
        signals: With ``for_replay``: the signals to decode at once (the other replay
            signals' topics are decoded when first asked for).
    """
    from cubelog.log.flightlog import load, load_for_replay

    try:
        with progress_bar(f"reading {path.name}", quiet) as cb:
            if for_replay:
                return load_for_replay(path, mapping=mapping, progress=cb, signals=signals)
            return load(path, mapping=mapping, progress=cb)
    except CubelogError as exc:
        fail(exc.one_line())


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
ServoOpt = Annotated[
    ServoSource, typer.Option("--servo", help="Servo angles: measured or model.")
]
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


VehicleOpt = Annotated[
    str | None,
    typer.Option(
        "--vehicle",
        help="Vehicle file (TOML, docs/vehicle.md) or name: cube (default), quad-x, quad-plus, "
        "hexa-x, hexa-plus, octa-x, octa-plus.",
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

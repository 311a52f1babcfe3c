"""``cubelog convert``: a log to any format cubelog writes."""

from __future__ import annotations

import sys
from enum import StrEnum
from pathlib import Path
from typing import Annotated

import typer

from cubelog.cli.app import app, fail, out_console
from cubelog.cli.options import (
    MappingOpt,
    QuietOpt,
    check_writable,
    load_log,
)
from cubelog.errors import CubelogError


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
        check_writable(out)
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

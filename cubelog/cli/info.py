"""``cubelog info``: what a log holds (topics, rates, canonical signals, damage)."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Any

import typer

from cubelog.cli.app import app, fail, out_console
from cubelog.cli.options import (
    JsonOpt,
    MappingOpt,
    QuietOpt,
    VehicleOpt,
    load_log,
    print_json,
)
from cubelog.errors import CubelogError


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
    """Show what a log holds: topics, rates, canonical signals, its vehicle, what replay lacks,
    damage."""
    from rich.markup import escape
    from rich.table import Table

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
    # the rule of replay.inputs.missing_for, without importing the replay package
    d["missing_for_replay"] = log.missing_for_replay(servos=veh is None or bool(veh.servos))
    thrust = None if "thrust_cmd" in d["missing_for_replay"] else log.signal("thrust_cmd")
    # replay refuses a log whose thrust is zero throughout (it never flew): say so here too
    d["never_flew"] = bool(thrust is not None and not (thrust.values > 0.0).any())
    if as_json:
        print_json(d)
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
    if d["never_flew"]:
        c.print("replay: not possible: no thrust anywhere in the log (the vehicle never flew)")
    elif d["missing_for_replay"]:
        c.print("replay needs, missing: " + ", ".join(d["missing_for_replay"]))
    else:
        c.print("replay: every input is present")
    for w in d["warnings"]:
        c.print(f"[yellow]warning:[/yellow] {escape(' '.join(w.split()))}")

"""Autopilot dialects of the simulator's logs: what PX4 or ArduPilot would log for the vehicle.

:func:`write_dialect_log` is the entry point (``cubelog simulate --dialect``); the PX4 ULog
writer is in :mod:`cubelog.sim.dialects.px4`, the ArduPilot DataFlash and tlog writers in
:mod:`cubelog.sim.dialects.ardupilot`.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from cubelog.errors import SimulationError
from cubelog.table import Topic
from cubelog.vehicle.description import Vehicle

DIALECTS: dict[str, tuple[str, ...]] = {"px4": ("ulog",), "ardupilot": ("dataflash", "tlog")}
"""Dialect -> the formats it writes (:mod:`cubelog.parsers` names)."""


def write_dialect_log(
    result: Any,
    path: str | Path,
    fmt: str,
    dialect: str,
    vehicle: Vehicle | None = None,
    canonical: list[Topic] | None = None,
) -> None:
    """Write a simulation as an autopilot would have logged it.

    Args:
        result: The simulation (the cube's ``SimResult``, or a standard multirotor's
            ``MultirotorResult`` for the PX4 dialect).
        path: Output file.
        fmt: ``ulog`` (PX4), ``dataflash`` or ``tlog`` (ArduPilot).
        dialect: ``px4`` or ``ardupilot``.
        vehicle: The vehicle flown (default: the cube of the scenario's parameters).
        canonical: The flight's canonical topics, for a standard multirotor's result (the
            PX4 dialect; see :func:`cubelog.sim.dialects.px4.px4_topics`).

    Raises:
        SimulationError: For a dialect that does not write ``fmt``, or an unwritable file.
    """
    if fmt not in DIALECTS.get(dialect, ()):
        known = ", ".join(f"{d}: {'/'.join(f)}" for d, f in DIALECTS.items())
        raise SimulationError(f"{path}: dialect {dialect!r} writes no {fmt!r} ({known})")
    try:
        if dialect == "px4":
            from cubelog.sim.dialects.px4 import write_ulog

            write_ulog(result, path, vehicle, canonical)
        elif fmt == "dataflash":
            from cubelog.sim.dialects.ardupilot import write_dataflash

            write_dataflash(result, path, vehicle)
        else:
            from cubelog.sim.dialects.ardupilot import write_tlog

            write_tlog(result, path, vehicle)
    except OSError as exc:
        raise SimulationError(f"{path}: cannot write the log ({exc.strerror or exc})") from None

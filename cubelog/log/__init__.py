"""The data model above the parsers: FlightLog, canonical signals and mappings."""

from __future__ import annotations

from cubelog.log.flightlog import FlightLog, Signals, load
from cubelog.log.mapping import CANONICAL, Mapping, Signal, builtin_mapping, load_mapping

__all__ = [
    "CANONICAL",
    "FlightLog",
    "Mapping",
    "Signal",
    "Signals",
    "builtin_mapping",
    "load",
    "load_mapping",
]

"""The log's time base: its range and first timestamp (computed once per log), and where a
replay's own times fall on it."""

from __future__ import annotations

import weakref
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from cubelog.log.flightlog import FlightLog
    from cubelog.replay.run import ReplayResult

_RANGES: dict[int, tuple[weakref.ref[FlightLog], tuple[int, int] | None]] = {}


def log_range(log: FlightLog) -> tuple[int, int] | None:
    """``log.time_range_ns``, computed once per log (it scans every topic's timestamps)."""
    key = id(log)
    hit = _RANGES.get(key)
    if hit is not None and hit[0]() is log:
        return hit[1]
    r = log.time_range_ns
    _RANGES[key] = (weakref.ref(log, lambda _, k=key: _RANGES.pop(k, None)), r)  # type: ignore[misc]
    return r


def log_t0(log: FlightLog) -> int:
    """The log's first timestamp, ns (0 when it has none)."""
    r = log_range(log)
    return r[0] if r else 0


def log_duration(log: FlightLog) -> float:
    """The log's duration, s (``log.duration_s``, cached)."""
    r = log_range(log)
    return 0.0 if r is None else (r[1] - r[0]) * 1e-9


def replay_offset(result: ReplayResult, log: FlightLog | None) -> tuple[int, float]:
    """(t0 ns used for the trace, shift s of the replay's own times onto that base)."""
    t = result.trace.time_ns
    own = int(t[0]) if len(t) else 0
    if log is None:
        return own, 0.0
    t0 = log_t0(log)
    shift = (own - t0) * 1e-9
    if abs(shift) > log_duration(log) + 1.0:  # not this log's replay
        return own, 0.0
    return t0, shift

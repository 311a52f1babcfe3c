"""What the sections share: number formats, the section titles, the axis names, long tables
capped, and the sentence saying why a log cannot be replayed."""

from __future__ import annotations

import datetime as _dt
import math
from collections.abc import Sequence
from typing import Any

MAX_TABLE_ROWS = 500
"""Rows shown of a long table (topics, warnings, saturation intervals); the rest are counted."""

XYZ = ("x", "y", "z")

REPLAY_NEED_WORDS = {
    "gyro": "gyro (body rates)",
    "thrust_cmd": "thrust commands C1",
    "servo_meas": "servo angles (measured or commanded)",
    "dither": "ESC dither (or a desired force with the dither in it)",
}

SECTION_TITLES = {
    "answer": "Answer: the centre of mass",
    "summary": "Flight summary",
    "flight": "Flight data",
    "internals": "ESC internals",
    "com": "CoM estimates",
    "comparison": "Comparison",
    "allocation": "Allocation replay",
    "sweep": "Parameter sweep",
}


# ---------------------------------------------------------------- formatting
def fmt(x: Any, spec: str = ".3g", none: str = "–") -> str:
    """A number formatted with ``spec``; ``none`` for None and NaN."""
    if x is None:
        return none
    try:
        v = float(x)
    except (TypeError, ValueError):
        return str(x)
    if math.isnan(v):
        return none
    return format(v, spec)


def fmt_vec_mm(v: Sequence[Any] | None, spec: str = "+.2f") -> str:
    """``[x, y, z]`` metres as millimetres; ``–`` for missing components."""
    if v is None:
        return "–"
    return "[" + ", ".join(fmt(None if c is None else float(c) * 1000.0, spec) for c in v) + "]"


def fmt_start(start_ns: int | None) -> str:
    """An absolute start as ISO UTC, or words for its absence."""
    if start_ns is None:
        return "unknown (the log has boot time only)"
    t = _dt.datetime.fromtimestamp(start_ns * 1e-9, tz=_dt.UTC)
    return t.isoformat(timespec="milliseconds").replace("+00:00", " UTC")


def capped(rows: list[list[str]], what: str) -> tuple[list[list[str]], str]:
    """At most :data:`MAX_TABLE_ROWS` rows, and the caption counting the rest (or ``""``)."""
    if len(rows) <= MAX_TABLE_ROWS:
        return rows, ""
    return rows[:MAX_TABLE_ROWS], f"{len(rows) - MAX_TABLE_ROWS} more {what} not shown."


def replay_missing_text(missing: Sequence[str]) -> str:
    """The sentence saying why a log cannot be replayed."""
    words = ", ".join(f"{m} ({REPLAY_NEED_WORDS.get(m, m)})" for m in missing)
    return (
        f"Replay not possible because the log lacks the signals the ESC replay needs: {words}. "
        "The CoM estimator sections are left out; give a mapping file that provides these "
        "signals to replay this log."
    )

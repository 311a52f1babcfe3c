"""What the CoM plots start from and how they are scaled: each axis from when it is observable,
to the range of the estimates from then on (not the start-up transient)."""

from __future__ import annotations

from collections.abc import Sequence
from typing import TYPE_CHECKING

import numpy as np
import numpy.typing as npt

if TYPE_CHECKING:
    from cubelog.log.flightlog import FlightLog
    from cubelog.replay.run import ReplayResult

FloatArray = npt.NDArray[np.float64]


def dither_start_ns(replays: Sequence[ReplayResult], log: FlightLog | None) -> int | None:
    """When the dither started: the log's first non-zero ``dither`` sample, else the first
    sample where an ESC replay leaves its initial value (the ESC integrates only while it
    dithers), else None."""
    sig = log.signal("dither") if log is not None else None
    if sig is not None and len(sig):
        nz = np.flatnonzero(np.any(sig.values != 0.0, axis=1))
        if len(nz):
            return int(sig.time_ns[nz[0]])
    for r in replays:
        if r.estimator == "esc" and len(r.trace.com):
            com = r.trace.com
            moved = np.flatnonzero(np.any(com != com[:1], axis=1))
            if len(moved):
                return int(r.trace.time_ns[max(0, moved[0] - 1)])
    return None


def observable_since(r: ReplayResult, dither_ns: int | None = None) -> list[float | None]:
    """Per axis, seconds since the trace's start from which the estimate means something.

    The summary's ``observable_since_s`` when it has it; else, for an observable axis, the
    dither's start ``dither_ns`` (see :func:`dither_start_ns`; the trace's start when unknown);
    None for an axis that is not observable.
    """
    s = r.summary
    obs = s.get("observable") or [True, True, True]
    since = s.get("observable_since_s")
    if since is not None:
        return [None if (v is None or not obs[i]) else float(v) for i, v in enumerate(since)]
    start = 0.0
    if dither_ns is not None and len(r.trace.time_ns):
        start = max(0.0, (dither_ns - int(r.trace.time_ns[0])) * 1e-9)
    return [start if obs[i] else None for i in range(3)]


def ci_trace(r: ReplayResult) -> FloatArray | None:
    """The trace's 95 % half-width per sample and axis (internal ``ci95``, m), or None."""
    ci = r.trace.internals.get("ci95")
    return None if ci is None else np.asarray(ci, dtype=np.float64)


def robust_range(values: list[FloatArray], fixed: list[float]) -> tuple[float, float] | None:
    """The y range that matters: the 1st to 99th percentile of the (post-observable) traces,
    widened to hold the fixed values (truth), with a margin."""
    vals = []
    for v in values:
        finite = np.isfinite(v)
        vals.append(v if finite.all() else v[finite])
    vals = [v for v in vals if len(v)]
    if not vals and not fixed:
        return None
    both = np.concatenate(vals) if vals else np.empty(0)  # a new array: partitioned in place
    lo_hi = [*fixed]
    if len(both):
        p1, p99 = np.percentile(both, [1, 99], overwrite_input=True)  # one partition for both
        lo_hi += [float(p1), float(p99)]
    lo, hi = min(lo_hi), max(lo_hi)
    pad = max(0.08 * (hi - lo), 0.5)
    return lo - pad, hi + pad

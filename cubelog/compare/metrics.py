"""Metrics of CoM estimators, with and without a known truth.

With truth (per estimator):

- ``com``: final estimate (None on axes that are not observable);
- ``error_mm`` per axis and ``error_norm_mm`` (over observable axes);
- ``convergence_s``: as the replay summary's (:func:`cubelog.replay.run.convergence_time`): the
  first time (s since the log's first replayed sample) after which the error stays within 2 mm
  on every observable axis, and not before the axes are declared observable (None when never);
- ``rms_after_convergence_mm``: RMS of the error norm after convergence;
- ``peak_error_mm``: largest error norm from when the estimator declares its axes observable
  (``observable_since_s``; estimates from before that are not estimates yet);
- ``us_per_sample``: compute time per input sample.

Always: ``ci95_mm`` (the final 95 % half-width per axis, None without an interval) and
``observable_since_s``. Without truth, ``convergence_s`` is the estimator's own
(:func:`cubelog.replay.intervals.convergence_without_truth`): null means not converged.

Without truth: ``spread_mm`` (per axis, max - min of the estimate over the last ``window_s``
seconds) and ``agreement_mm`` (distance of each estimator's final estimate from the median of
all estimators' final estimates).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np
import numpy.typing as npt

from cubelog.replay.run import ReplayResult, convergence_time

FloatArray = npt.NDArray[np.float64]

CONVERGED_MM = 2.0
METRIC_KEYS = (
    "com",
    "ci95_mm",
    "error_mm",
    "error_norm_mm",
    "rms_after_convergence_mm",
    "convergence_s",
    "peak_error_mm",
    "us_per_sample",
)


def _none_if_nan(x: float) -> float | None:
    return None if x is None or not math.isfinite(x) else float(x)


def estimator_metrics(
    result: ReplayResult, truth: FloatArray | None, window_s: float = 10.0
) -> dict[str, Any]:
    """The metrics of one replay (see the module docstring)."""
    s = result.summary
    tr = result.trace
    obs = np.array(s.get("observable", [True, True, True]), dtype=bool)
    t = (tr.time_ns - tr.time_ns[0]) * 1e-9
    compute = float(result.details.get("compute_s", float("nan")))
    samples = int(s.get("samples", len(t)) or 1)
    out: dict[str, Any] = {
        "com": s["com"],
        "error_mm": None,
        "error_norm_mm": None,
        "rms_after_convergence_mm": None,
        "convergence_s": None,
        "peak_error_mm": None,
        "us_per_sample": _none_if_nan(compute / samples * 1e6),
        "observable": [bool(x) for x in obs],
        "ci95_mm": s.get("ci95_mm", [None, None, None]),
        "observable_since_s": s.get("observable_since_s", [None, None, None]),
    }
    last = t >= (t[-1] - window_s) if len(t) else np.zeros(0, bool)
    if len(t) and obs.any():
        spread = np.ptp(tr.com[last], axis=0) * 1000.0
        out["spread_mm"] = [float(v) if obs[i] else None for i, v in enumerate(spread)]
    else:
        out["spread_mm"] = [None, None, None]
    if truth is None or not obs.any() or len(t) == 0:
        out["convergence_s"] = s.get("convergence_s")
        return out
    err = (tr.com - truth) * 1000.0
    norm = np.sqrt(np.sum(err[:, obs] ** 2, axis=1))
    final = norm[-1]
    out["error_mm"] = [float(err[-1, i]) if obs[i] else None for i in range(3)]
    out["error_norm_mm"] = float(final)
    # the same rule and the same clock as the replay summary (cubelog.replay.run): seconds since
    # the replay inputs' first sample, within 2 mm on every observable axis, not before the
    # estimator declares its axes observable
    offset = float(s.get("duration_s", t[-1])) - float(t[-1])
    conv = convergence_time(t + offset, tr.com, truth, obs, CONVERGED_MM / 1000.0)
    since_obs = [
        v for v, o in zip(out["observable_since_s"], obs, strict=True) if o and v is not None
    ]
    if conv is not None and since_obs:
        conv = max(conv, max(since_obs))
    if conv is not None:
        out["convergence_s"] = conv
        after = (t + offset) >= conv
        out["rms_after_convergence_mm"] = float(np.sqrt(np.mean(norm[after] ** 2)))
    if since_obs:
        start = int(np.searchsorted(t + offset, max(since_obs)))
    else:
        moved = np.flatnonzero(np.any(np.abs(np.diff(tr.com, axis=0)) > 0, axis=1))
        start = int(moved[0]) if len(moved) else 0
    out["peak_error_mm"] = float(np.max(norm[min(start, len(norm) - 1) :]))
    return out


def agreement(results: Sequence[ReplayResult]) -> dict[str, float | None]:
    """Distance (mm) of each estimator's final estimate from the median of all of them."""
    finals = []
    for r in results:
        com = r.summary["com"]
        finals.append([np.nan if c is None else c for c in com])
    arr = np.array(finals, dtype=np.float64)
    if len(arr) < 2:
        return {r.estimator: None for r in results}
    med = np.full(arr.shape[1], np.nan)
    has = np.isfinite(arr).any(axis=0)  # an axis no estimator observes has no median
    med[has] = np.nanmedian(arr[:, has], axis=0)
    out: dict[str, float | None] = {}
    for r, f in zip(results, arr, strict=True):
        ok = np.isfinite(f) & np.isfinite(med)
        out[r.estimator] = float(np.linalg.norm((f - med)[ok]) * 1000.0) if ok.any() else None
    return out

"""Scores of the bench's runs against the truth the bench knows (issue 9's acceptance figures).

Each bench run replays every estimator WITHOUT the truth (``truth="none"``, as on a real flight)
and :func:`run_scores` scores the replay against the truth the bench itself knows;
:func:`aggregate_scores` turns the per-run table into, per estimator:

- ``p95_error_mm``: the 95th percentile over runs of |final error|, per axis (mm; None for an
  axis never observable);
- ``p95_error_20s_mm``: the same for the estimate 20 s after the dither starts (the trace row at
  the first time >= dither start + 20 s; runs too short for it are left out);
- ``coverage95``: the fraction of (run, observable axis) pairs whose final 95 % interval
  (``ci95_mm`` of the replay summary, per-axis half-width) holds the truth, counting only axes
  with an interval; None when the estimator gives none;
- ``false_convergence``: the fraction of runs where the truth-less replay reports a convergence
  time but the final estimate is more than 2 mm off the truth on some observable axis.

Percentiles use numpy's default (linear) interpolation.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import numpy.typing as npt

FALSE_CONVERGENCE_MM = 2.0
"""An estimate further off than this (mm, on some observable axis) is not converged."""

AFTER_DITHER_S = 20.0
"""``p95_error_20s_mm`` takes the estimate this long after the dither starts, s."""

AXES = "xyz"


def dither_start_ns(summary: dict[str, Any], trace_t0_ns: int, active_ns: Any) -> int | None:
    """Absolute time (ns) at which the dither starts.

    Args:
        summary: The replay summary; its ``dither_start_s`` (s since the trace start) wins.
        trace_t0_ns: Time of the trace's first row, ns.
        active_ns: Timestamps (ns) of the samples where the estimator was active (dithered).

    Returns:
        The start, or None for a log without a dither.
    """
    start = summary.get("dither_start_s")
    if start is not None:
        return int(trace_t0_ns + round(float(start) * 1e9))
    active = np.asarray(active_ns)
    return int(active[0]) if len(active) else None


def run_scores(
    summary: dict[str, Any],
    time_ns: npt.NDArray[np.int64],
    com: npt.NDArray[np.float64],
    truth: npt.NDArray[np.float64],
    start_ns: int | None,
) -> dict[str, Any]:
    """One replay's scores against the truth (flat row columns).

    Args:
        summary: The truth-less replay's summary (``observable``, ``convergence_s``, maybe
            ``ci95_mm``).
        time_ns: The trace's timestamps.
        com: The trace's estimates (M, 3), m.
        truth: The true CoM, m.
        start_ns: When the dither starts (:func:`dither_start_ns`).

    Returns:
        ``observable_<a>``, ``final_error_mm_<a>``, ``error_20s_mm_<a>``, ``ci95_mm_<a>``,
        ``convergence_s_no_truth`` and ``dither_start_s``.
    """
    obs = [bool(x) for x in summary.get("observable", [True, True, True])]
    ci = summary.get("ci95_mm")
    row: dict[str, Any] = {"convergence_s_no_truth": summary.get("convergence_s")}
    row["dither_start_s"] = (
        None if start_ns is None or not len(time_ns) else (start_ns - int(time_ns[0])) * 1e-9
    )
    idx20: int | None = None
    if start_ns is not None and len(time_ns):
        later = np.flatnonzero(time_ns >= start_ns + round(AFTER_DITHER_S * 1e9))
        idx20 = int(later[0]) if len(later) else None
    for i, a in enumerate(AXES):
        row[f"observable_{a}"] = obs[i]
        ok = obs[i] and len(com) > 0
        row[f"final_error_mm_{a}"] = float((com[-1, i] - truth[i]) * 1e3) if ok else None
        row[f"error_20s_mm_{a}"] = (
            float((com[idx20, i] - truth[i]) * 1e3) if ok and idx20 is not None else None
        )
        half = None if ci is None else ci[i]
        row[f"ci95_mm_{a}"] = None if half is None or not obs[i] else float(half)
    return row


def _p95(values: list[float]) -> float | None:
    return float(np.percentile(np.abs(values), 95)) if values else None


def _present(v: Any) -> bool:
    return v is not None and not (isinstance(v, float) and np.isnan(v))


def aggregate_scores(rows: list[dict[str, Any]]) -> dict[str, dict[str, Any]]:
    """Per estimator, the acceptance figures of the module docstring.

    Args:
        rows: Per-run rows with ``estimator`` and the columns of :func:`run_scores`.

    Returns:
        ``{estimator: {p95_error_mm, p95_error_20s_mm, coverage95, coverage_pairs,
        false_convergence, runs}}``.
    """
    by_est: dict[str, list[dict[str, Any]]] = {}
    for r in rows:
        by_est.setdefault(str(r["estimator"]), []).append(r)
    out: dict[str, dict[str, Any]] = {}
    for name, grp in by_est.items():
        p95 = []
        p95_20 = []
        held = pairs = 0
        false_conv = 0
        for a in AXES:
            fin = [r[f"final_error_mm_{a}"] for r in grp if _present(r[f"final_error_mm_{a}"])]
            e20 = [r[f"error_20s_mm_{a}"] for r in grp if _present(r[f"error_20s_mm_{a}"])]
            p95.append(_p95(fin))
            p95_20.append(_p95(e20))
        for r in grp:
            off = False
            for a in AXES:
                err = r[f"final_error_mm_{a}"]
                if not (r[f"observable_{a}"] and _present(err)):
                    continue
                off = off or abs(err) > FALSE_CONVERGENCE_MM
                half = r[f"ci95_mm_{a}"]
                if _present(half):
                    pairs += 1
                    held += int(abs(err) <= half)
            if _present(r["convergence_s_no_truth"]) and off:
                false_conv += 1
        out[name] = {
            "runs": len(grp),
            "p95_error_mm": p95,
            "p95_error_20s_mm": p95_20,
            "coverage95": held / pairs if pairs else None,
            "coverage_pairs": pairs,
            "false_convergence": false_conv / len(grp) if grp else None,
        }
    return out

"""Compare CoM estimators on a log: every estimator on the same aligned inputs, with metrics."""

from __future__ import annotations

import json
import zipfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from cubelog.compare.metrics import agreement, estimator_metrics
from cubelog.errors import ReplayError
from cubelog.log.flightlog import FlightLog
from cubelog.model.params import Params
from cubelog.replay.inputs import build_inputs
from cubelog.replay.protocol import warm
from cubelog.replay.registry import ESTIMATORS, RECOMMENDED, get_estimator
from cubelog.replay.run import ReplayResult, TruthArg, params_for_log, replay, truth_of
from cubelog.vehicle.description import Vehicle
from cubelog.vehicle.file import vehicle_from_log


def parse_estimators(text: str) -> list[str]:
    """``"esc,kf"`` -> ``["esc", "kf"]``.

    Raises:
        ReplayError: For an unknown or empty name.
    """
    names = [n.strip() for n in text.split(",") if n.strip()]
    if not names:
        raise ReplayError("--estimators: give at least one estimator name")
    unknown = [n for n in names if n not in ESTIMATORS]
    if unknown:
        raise ReplayError(
            f"--estimators: unknown estimator {unknown[0]!r} (known: {', '.join(ESTIMATORS)})"
        )
    return names


@dataclass
class Comparison:
    """The comparison of estimators on one log.

    Attributes:
        log: The log's path.
        truth: The true CoM (m) or None.
        metrics: Estimator name to its metrics (see :mod:`cubelog.compare.metrics`).
        results: Estimator name to its replay result (traces).
        notes: What the comparison could not do (no truth, unobservable axes ...).
        recommended: The estimator to trust on this log (see :func:`recommend`), or None.
        recommended_reason: Why, in one sentence.
    """

    log: str
    truth: list[float] | None
    metrics: dict[str, dict[str, Any]]
    results: dict[str, ReplayResult] = field(default_factory=dict)
    notes: list[str] = field(default_factory=list)
    recommended: str | None = None
    recommended_reason: str = ""

    def to_frame(self) -> Any:
        """One row per estimator: com_x..z, error_mm_x..z, the scalar metrics."""
        import pandas as pd

        rows = []
        for name, m in self.metrics.items():
            row: dict[str, Any] = {"estimator": name}
            for key in ("com", "ci95_mm", "error_mm", "spread_mm"):
                vals = m.get(key) or [None, None, None]
                for i, a in enumerate("xyz"):
                    row[f"{key}_{a}"] = np.nan if vals[i] is None else vals[i]
            for key in (
                "error_norm_mm",
                "rms_after_convergence_mm",
                "convergence_s",
                "peak_error_mm",
                "us_per_sample",
                "agreement_mm",
            ):
                v = m.get(key)
                row[key] = np.nan if v is None else v
            rows.append(row)
        return pd.DataFrame(rows).set_index("estimator")

    def as_json(self) -> dict[str, Any]:
        """The ``cubelog compare --json`` object: estimator name to metrics (``recommended``
        true on the recommended one, with its ``recommended_reason``)."""
        out: dict[str, Any] = {}
        for name, m in self.metrics.items():
            out[name] = dict(m)
            out[name]["recommended"] = name == self.recommended
            if name == self.recommended:
                out[name]["recommended_reason"] = self.recommended_reason
        return out

    def save(self, path: str | Path) -> None:
        """One archive: the comparison (``comparison.json``, ``comparison.parquet``) and each
        estimator's replay result (``<name>.cubelog``)."""
        import io

        with zipfile.ZipFile(path, "w") as z:
            z.writestr("cubelog-result.json", json.dumps({"kind": "compare", "version": 1}))
            z.writestr(
                "comparison.json",
                json.dumps(
                    {
                        "log": self.log,
                        "truth": self.truth,
                        "metrics": self.metrics,
                        "notes": self.notes,
                        "recommended": self.recommended,
                        "recommended_reason": self.recommended_reason,
                    },
                    indent=1,
                ),
            )
            buf = io.BytesIO()
            self.to_frame().to_parquet(buf)
            z.writestr("comparison.parquet", buf.getvalue())
            for name, res in self.results.items():
                inner = io.BytesIO()
                res.save(inner)
                z.writestr(f"{name}.cubelog", inner.getvalue())


def compare(
    log: FlightLog,
    estimators: list[str],
    params: Params | None = None,
    truth: TruthArg = None,
    differentiator: str = "causal",
    servo: str = "measured",
    params_origin: str = "given",
    vehicle: Vehicle | None = None,
) -> Comparison:
    """Run each estimator on the same inputs and compute the metrics.

    Args:
        log: The log.
        estimators: Estimator names (see :data:`cubelog.replay.registry.ESTIMATORS`).
        params: Parameters (default: the log's onboard parameters or Table 1).
        truth: The true CoM (m), ``"none"`` to ignore the log's own, or None (the log's).
        differentiator: ``causal`` (onboard) or ``smooth`` (offline).
        servo: ``measured`` or ``model`` servo angles.
        params_origin: Where ``params`` came from (kept in each result's details).
        vehicle: The vehicle (None: the log's own description, else the paper's cube).

    Raises:
        MappingError: When the log lacks a signal the estimators need.
        ReplayError: For an unknown estimator.
    """
    for name in estimators:
        if name not in ESTIMATORS:
            raise ReplayError(f"unknown estimator {name!r} (known: {', '.join(ESTIMATORS)})")
    origin = params_origin
    if vehicle is None:
        vehicle = vehicle_from_log(log)
    if params is None:
        params, origin = params_for_log(log, vehicle=vehicle)
    inputs = build_inputs(log, params, servo=servo, differentiator=differentiator, vehicle=vehicle)
    ref = truth_of(log, truth)
    notes: list[str] = []
    if ref is None:
        why = (
            "the log's truth is ignored (--truth none)"
            if isinstance(truth, str)
            else "the log has no true CoM and none was given (--truth)"
        )
        notes.append(
            f"no truth: {why}; "
            "errors and convergence to the truth are not computed, the estimators "
            "are compared with each other (agreement) and with themselves (spread)"
        )
    results = {}
    metrics = {}
    for name in estimators:  # every estimator warm before any is timed (us_per_sample)
        warm(get_estimator(name), inputs, params)
    for name in estimators:
        res = replay(
            log,
            name,
            params,
            inputs=inputs,
            truth=truth,
            params_origin=origin,
            servo=servo,
            differentiator=differentiator,
        )
        results[name] = res
        metrics[name] = estimator_metrics(res, ref)
        metrics[name]["warnings"] = list(res.summary["warnings"])
    for name, value in agreement(list(results.values())).items():
        metrics[name]["agreement_mm"] = value
    rec, why = recommend(results)
    return Comparison(
        log.path,
        None if ref is None else [float(x) for x in ref],
        metrics,
        results,
        notes,
        rec,
        why,
    )


def recommend(results: dict[str, ReplayResult]) -> tuple[str | None, str]:
    """The estimator to trust, and why.

    :data:`RECOMMENDED` (the identification estimator) when it ran and has an estimate; else the
    estimator with the narrowest widest-axis 95 % interval; else None. The truth is never used:
    the recommendation must be the same on a real flight.
    """
    with_ci = {}
    for name, r in results.items():
        ci = [c for c, o in zip(r.summary["ci95_mm"], r.summary["observable"], strict=True) if o]
        if ci and all(c is not None for c in ci):
            with_ci[name] = max(ci)
    if RECOMMENDED in with_ci:
        return RECOMMENDED, (
            f"{RECOMMENDED} identifies the thrust gains, inertia, torque bias and rotor lag "
            "jointly with the CoM, so it stays right when the model is wrong, and its 95 % "
            f"interval (widest axis ±{with_ci[RECOMMENDED]:.2f} mm here) accounts for coloured "
            "residuals and a model-error term calibrated on simulated flights "
            "(docs/identification.md)"
        )
    if with_ci:
        best = min(with_ci, key=with_ci.__getitem__)
        return best, (
            f"{best} has the narrowest 95 % interval here (widest axis ±{with_ci[best]:.2f} mm); "
            f"{RECOMMENDED}, the usual recommendation, "
            + ("gave no estimate" if RECOMMENDED in results else "was not run")
        )
    return None, "no estimator gives an estimate with an interval on this log"

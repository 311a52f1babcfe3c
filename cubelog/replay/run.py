"""Replay an estimator on a log: parameters, inputs, estimator, fidelity check, summary."""

from __future__ import annotations

import dataclasses
import json
import zipfile
from dataclasses import dataclass, field
from io import BytesIO
from pathlib import Path
from typing import Any, BinaryIO

import numpy as np
import numpy.typing as npt

from cubelog.errors import ConfigError, LogFormatError, ReplayError
from cubelog.log.flightlog import FlightLog, hold
from cubelog.model.params import (
    Params,
    params_from_dict,
    parse_toml,
    read_toml_text,
    update_dataclass,
)
from cubelog.replay.actuators import is_cube
from cubelog.replay.balance import (
    balance_check,
    common_axis_observability,
    params_for_vehicle,
)
from cubelog.replay.inputs import ReplayInputs, build_inputs
from cubelog.replay.intervals import convergence_without_truth, observable_since
from cubelog.replay.protocol import EstimatorOutput, Trace
from cubelog.replay.registry import ESTIMATORS, get_estimator
from cubelog.vehicle.description import Vehicle
from cubelog.vehicle.file import vehicle_from_log

FloatArray = npt.NDArray[np.float64]

CONVERGENCE_TOL_M = 0.002
MIN_DITHER_S = 20.0
"""For an estimator without an interval (the ESC), shorter dithering than this leaves every axis
unobservable; estimators with an interval are gated on it instead."""


def params_for_log(
    log: FlightLog,
    params_file: str | Path | None = None,
    overrides: list[str] | None = None,
    vehicle: Vehicle | None = None,
) -> tuple[Params, str]:
    """The parameters a replay uses, and where they came from.

    Order: the onboard parameters stored in the log (``cubelog.vehicle`` metadata) or Table 1
    defaults, then (when the log has no onboard parameters) the mass and inertia of ``vehicle``
    when it is not the cube (:func:`cubelog.replay.balance.params_for_vehicle`), then a
    parameter TOML file, then
    ``KEY=VALUE`` overrides (``esc.g1=2.0``).

    Raises:
        ConfigError: For a bad file or override.
    """
    origin = "Table 1 defaults"
    params = Params()
    rec = log.meta.metadata.get("cubelog.vehicle")
    if rec and "toml" in rec:
        try:
            params = params_from_dict(
                parse_toml(rec["toml"], "log metadata cubelog.vehicle"),
                "log metadata cubelog.vehicle",
            )
            origin = "onboard parameters from the log"
        except ConfigError as exc:
            raise LogFormatError(log.path, f"bad vehicle metadata: {exc.one_line()}") from None
    if vehicle is None:
        vehicle = vehicle_from_log(log)
    if vehicle is not None and not is_cube(vehicle, params.vehicle) and not rec:
        params, taken = params_for_vehicle(params, vehicle)
        if taken:
            origin += f" + {' and '.join(taken)} of vehicle {vehicle.name}"
    if params_file is not None:
        text = read_toml_text(params_file)
        params = update_dataclass(params, parse_toml(text, str(params_file)), str(params_file))
        origin += f" + {params_file}"
    for ov in overrides or []:
        key, sep, value = ov.partition("=")
        if not sep:
            raise ConfigError("--set", f"expected SECTION.KEY=VALUE, got {ov!r}")
        parts = key.strip().split(".")
        try:
            doc = parse_toml(f"v = {value.strip()}", "--set")["v"]
        except ConfigError:
            doc = value.strip()
        table: dict[str, Any] = {parts[-1]: doc}
        for p in reversed(parts[:-1]):
            table = {p: table}
        params = update_dataclass(params, table, "--set")
        origin += f" + {ov}"
    return params, origin


def convergence_time(
    t_s: FloatArray,
    est: FloatArray,
    ref: FloatArray,
    axes: npt.NDArray[np.bool_],
    tol: float = CONVERGENCE_TOL_M,
) -> float | None:
    """Time after which the estimate stays within ``tol`` of ``ref`` on every observable axis."""
    if not axes.any() or len(t_s) == 0:
        return None
    sel = est if axes.all() else est[:, axes]  # every axis: no copy of the trace
    err = np.max(np.abs(sel - ref[axes]), axis=1)
    out = np.flatnonzero(err > tol)
    if len(out) == 0:
        return float(t_s[0])
    if out[-1] == len(t_s) - 1:
        return None
    return float(t_s[out[-1] + 1])


@dataclass
class ReplayResult:
    """A replay: the summary (the ``--json`` object), the trace, and what went into it."""

    summary: dict[str, Any]
    trace: Trace
    details: dict[str, Any] = field(default_factory=dict)

    @property
    def estimator(self) -> str:
        """Estimator name."""
        return str(self.summary["estimator"])

    def to_frame(self) -> Any:
        """The trace as a pandas DataFrame (time in s since the first sample)."""
        import pandas as pd

        t = (self.trace.time_ns - self.trace.time_ns[0]) * 1e-9
        cols = {f"com_{a}": self.trace.com[:, i] for i, a in enumerate("xyz")}
        for name, v in self.trace.internals.items():
            for i, a in enumerate("xyz"):
                cols[f"{name}_{a}"] = v[:, i]
        return pd.DataFrame(cols, index=pd.Index(t, name="time_s"))

    def save(self, path: str | Path | BinaryIO) -> None:
        """Write one archive: ``summary.json``, ``details.json`` and ``trace.parquet``."""
        import pyarrow as pa
        import pyarrow.parquet as pq

        cols: dict[str, Any] = {"time_ns": pa.array(self.trace.time_ns)}
        for i, a in enumerate("xyz"):
            cols[f"com_{a}"] = pa.array(self.trace.com[:, i])
        for name, v in self.trace.internals.items():
            for i, a in enumerate("xyz"):
                cols[f"{name}_{a}"] = pa.array(v[:, i])
        buf = BytesIO()
        pq.write_table(pa.table(cols), buf, compression="zstd")
        with zipfile.ZipFile(path, "w", compression=zipfile.ZIP_STORED) as z:
            z.writestr("cubelog-result.json", json.dumps({"kind": "replay", "version": 1}))
            z.writestr("summary.json", json.dumps(self.summary, indent=1))
            z.writestr("details.json", json.dumps(self.details, indent=1, default=str))
            z.writestr("trace.parquet", buf.getvalue())

    @classmethod
    def load(cls, path: str | Path) -> ReplayResult:
        """Read an archive written by :meth:`save`.

        Raises:
            LogFormatError: When the file is not a cubelog replay result.
        """
        import pyarrow.parquet as pq

        try:
            with zipfile.ZipFile(path) as z:
                kind = json.loads(z.read("cubelog-result.json"))
                if kind.get("kind") != "replay":
                    raise LogFormatError(path, "not a cubelog replay result")
                summary = json.loads(z.read("summary.json"))
                details = json.loads(z.read("details.json"))
                table = pq.read_table(BytesIO(z.read("trace.parquet")))
        except (zipfile.BadZipFile, KeyError, OSError, json.JSONDecodeError) as exc:
            raise LogFormatError(path, f"not a readable cubelog result ({exc})") from None
        cols = {c: table.column(c).to_numpy() for c in table.column_names}
        com = np.column_stack([cols.pop(f"com_{a}") for a in "xyz"])
        t = cols.pop("time_ns").astype(np.int64)
        names = sorted({c.rsplit("_", 1)[0] for c in cols})
        internals = {n: np.column_stack([cols[f"{n}_{a}"] for a in "xyz"]) for n in names}
        return cls(summary, Trace(t, com, internals), details)


NO_TRUTH = "none"
"""Pass as ``truth`` to ignore any truth the log carries (what the tool says on a real flight)."""

TruthArg = tuple[float, float, float] | str | None
"""A true CoM (m), :data:`NO_TRUTH`, or None (the log's own ``com_true`` when it has one)."""


def truth_of(log: FlightLog, truth: TruthArg) -> FloatArray | None:
    """The true CoM: ``truth`` when given, else the log's last ``com_true`` sample, else None.

    ``truth == NO_TRUTH`` ignores the log's ``com_true`` and returns None.

    Raises:
        ReplayError: For a string other than :data:`NO_TRUTH`.
    """
    if isinstance(truth, str):
        if truth != NO_TRUTH:
            raise ReplayError(f"truth: expected x,y,z in metres or {NO_TRUTH!r}, got {truth!r}")
        return None
    if truth is not None:
        return np.asarray(truth, dtype=np.float64)
    sig = log.signal("com_true")
    if sig is None or len(sig) == 0:
        return None
    return np.asarray(sig.values[-1], dtype=np.float64)


def autopilot_assumptions(log: FlightLog, vehicle: Vehicle | None) -> list[str]:
    """What the vehicle built from the log's autopilot parameters assumed or lacks (an assumed
    arm length scales the CoM estimate with it; a missing mass or thrust curve changes the
    scale), as warnings for every replay that uses it, not only ``cubelog info``."""
    lv = getattr(log, "log_vehicle", None)
    if lv is None or vehicle is None or lv.vehicle is not vehicle:
        return []
    return [f"vehicle {vehicle.name!r}: assumed: {n}" for n in lv.notes] + [
        f"vehicle {vehicle.name!r}: missing: {m}" for m in lv.missing
    ]


LOG_WARNINGS_SHOWN = 5
"""The reader's warnings a replay repeats (the rest are counted; ``cubelog info`` lists all)."""

LOG_WARNING = "log: "
"""The prefix of a replay warning that repeats one of the reader's (:func:`log_warnings`)."""


def log_warnings(log: FlightLog) -> list[str]:
    """What the reader found wrong with the log (damage, data dropped), as replay warnings, so
    that an estimate from a damaged log says so wherever it is shown or saved."""
    found = list(log.damage.warnings)
    out = [LOG_WARNING + w for w in found[:LOG_WARNINGS_SHOWN]]
    if len(found) > LOG_WARNINGS_SHOWN:
        out.append(f"{LOG_WARNING}{len(found) - LOG_WARNINGS_SHOWN} more warning(s) (cubelog info)")
    return out


def own_warnings(summary: dict[str, Any]) -> list[str]:
    """A replay summary's warnings without the reader's (for a report or a fleet table that
    shows the log's warnings once, beside every estimator's)."""
    return [w for w in summary.get("warnings") or [] if not w.startswith(LOG_WARNING)]


def replay(
    log: FlightLog,
    estimator: str = "esc",
    params: Params | None = None,
    servo: str = "measured",
    differentiator: str = "causal",
    check: bool = False,
    truth: TruthArg = None,
    inputs: ReplayInputs | None = None,
    params_origin: str = "",
    vehicle: Vehicle | None = None,
) -> ReplayResult:
    """Replay an estimator on a log.

    Args:
        log: The log.
        estimator: A name from :data:`cubelog.replay.registry.ESTIMATORS`.
        params: Parameters (default: the log's onboard parameters or Table 1).
        servo: ``measured`` or ``model`` servo angles.
        differentiator: ``causal`` (onboard) or ``smooth`` (offline).
        check: Compare with the logged onboard estimate (``check_max_diff_m``).
        truth: The true CoM, when the log does not carry it; :data:`NO_TRUTH` ignores the
            log's own truth.
        inputs: Prepared inputs (to share between estimators).
        params_origin: Where ``params`` came from (for the details).
        vehicle: The vehicle (None: the paper's cube, or the one ``inputs`` was built for).
            On a vehicle whose thrusts are all parallel the CoM along them is reported
            unobservable with the reason and the thrust-ratio caveat; a vehicle other than the
            cube gets the balance check (summary ``balance``).

    Raises:
        MappingError: When the log lacks a needed signal.
        ReplayError: For an unknown estimator or a log that cannot be replayed.
    """
    if estimator not in ESTIMATORS:
        raise ReplayError(f"unknown estimator {estimator!r} (known: {', '.join(ESTIMATORS)})")
    if vehicle is None and inputs is None:
        vehicle = vehicle_from_log(log)
    if params is None:
        params, params_origin = params_for_log(log, vehicle=vehicle)
    if inputs is None:
        inputs = build_inputs(
            log, params, servo=servo, differentiator=differentiator, vehicle=vehicle
        )
    veh = inputs.vehicle if inputs.vehicle is not None else vehicle
    out: EstimatorOutput = get_estimator(estimator).run(inputs, params)
    warnings = (
        log_warnings(log)
        + list(inputs.warnings)
        + list(out.warnings)
        + autopilot_assumptions(log, veh)
    )
    obs = np.array(out.observable, dtype=bool)
    other = veh is not None and not is_cube(veh, params.vehicle)
    if other:
        assert veh is not None
        geometric, axis_warnings = common_axis_observability(veh)
        obs &= np.array(geometric, dtype=bool)
        # the geometric reason replaces the estimator's (which would ask for more excitation)
        blocked = tuple(
            f"{a} of the CoM is not observable"
            for a, g in zip("xyz", geometric, strict=True)
            if not g
        )
        warnings = [w for w in warnings if not (blocked and w.startswith(blocked))]
        warnings.extend(axis_warnings)
    dither_s = float(np.count_nonzero(inputs.active) * inputs.dt)
    has_interval = "ci95" in out.trace.internals
    if not has_interval and dither_s < MIN_DITHER_S and obs.any():
        warnings.append(
            f"the estimator ran (dithered) for only {dither_s:.1f} s, less than "
            f"{MIN_DITHER_S:g} s: no axis is observable yet, no estimate is reported"
        )
        obs[:] = False
    t_s = (out.trace.time_ns - inputs.time_ns[0]) * 1e-9
    final = out.trace.com[-1]
    com: list[float | None] = [float(final[i]) if obs[i] else None for i in range(3)]
    ci_trace = out.trace.internals.get("ci95")
    ci95_mm: list[float | None] = [None, None, None]
    since: list[float | None] = [None, None, None]
    if ci_trace is not None:
        ci95_mm = [round(float(ci_trace[-1, i]) * 1000.0, 6) if obs[i] else None for i in range(3)]
        since = [s_ if obs[i] else None for i, s_ in enumerate(observable_since(t_s, ci_trace))]
    else:
        d_start = _dither_start_s(inputs)
        since = [d_start if obs[i] else None for i in range(3)]
    ref = truth_of(log, truth)
    err = None
    if ref is not None:
        err = [
            None if c is None else round((c - r) * 1000.0, 6) for c, r in zip(com, ref, strict=True)
        ]
        conv = convergence_time(t_s, out.trace.com, ref, obs)
        conv_ref = "truth"
    else:
        conv = convergence_without_truth(t_s, out.trace.com, ci_trace, obs)
        conv_ref = "own interval" if ci_trace is not None else "none (no interval)"
    since_obs = [v for v, o in zip(since, obs, strict=True) if o and v is not None]
    if conv is not None and since_obs:  # not before the estimator declares its axes observable
        conv = max(conv, max(since_obs))
    if conv is None:
        warnings.append(
            "not converged"
            + (
                ""
                if ref is not None or ci_trace is not None
                else f": {estimator} gives no interval ({out.interval_note})"
            )
        )
    summary: dict[str, Any] = {
        "estimator": estimator,
        "com": com,
        "ci95_mm": ci95_mm,
        "interval": "95 % half-width per axis, mm" if ci_trace is not None else out.interval_note,
        "com_true": None if ref is None else [float(x) for x in ref],
        "error_mm": err,
        "convergence_s": conv,
        "convergence_reference": conv_ref,
        "observable_since_s": since,
        "dither_start_s": _dither_start_s(inputs),
        "samples": len(inputs),
        "duration_s": float(t_s[-1]) if len(t_s) else 0.0,
        "dither_s": dither_s,
        "observable": [bool(x) for x in obs],
        "warnings": warnings,
        "notes": list(out.notes),
    }
    if other:
        assert veh is not None
        summary["vehicle"] = veh.name
        summary["balance"] = balance_check(inputs.thrust, veh, com, ci95_mm)
    if out.details:
        summary["nuisance"] = out.details
    if check:
        summary["check_max_diff_m"] = check_against_onboard(log, out.trace)
    details = {
        "log": log.path,
        "format": log.format,
        "params": params_origin or "given",
        "params_values": dataclasses.asdict(params),
        "sources": inputs.sources,
        "align_error_ns": inputs.align_error_ns,
        "servo": servo,
        "differentiator": differentiator,
        "compute_s": out.seconds,
    }
    summary["align_error_ns"] = inputs.align_error_ns
    return ReplayResult(summary, out.trace, details)


def _dither_start_s(inputs: ReplayInputs) -> float | None:
    """When the estimator starts (the first dithered sample), s since the first input sample."""
    on = np.flatnonzero(inputs.active)
    return float(on[0] * inputs.dt) if len(on) else None


def check_against_onboard(log: FlightLog, trace: Trace) -> float:
    """Largest difference between a trace and the logged onboard estimate, m.

    Raises:
        ReplayError: When the log has no onboard estimate.
    """
    est = log.signal("com_est")
    if est is None:
        raise ReplayError(
            f"{log.path}: --check needs the onboard CoM estimate (com_est), "
            "which the log does not have"
        )
    idx = np.clip(np.searchsorted(trace.time_ns, est.time_ns), 0, len(trace.time_ns) - 1)
    ok = trace.time_ns[idx] == est.time_ns  # estimates stamped on the trace's own samples
    if not ok.any():
        vals, _ = hold(trace.time_ns, trace.com, est.time_ns)
        return float(np.max(np.abs(vals - est.values)))
    return float(np.max(np.abs(trace.com[idx[ok]] - est.values[ok])))

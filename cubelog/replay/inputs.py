"""Replay inputs: the estimator's inputs aligned on the gyro clock, from canonical signals.

Every stream is aligned onto the gyro timestamps by zero-order hold (the value the onboard loop
had at that instant); the largest hold age per stream is reported as its alignment error. The
inputs are:

- gyro (from ``gyro``);
- thrust commands C1 (``thrust_cmd``);
- servo angles C2: measured (``servo_meas``, default), or the commands passed through the servo
  model (first-order lag with rate limit and hard stop, ``servo="model"``);
- the dither: the logged dither (``dither``) when present, else reconstructed from the logged
  force command (``wrench_des``): the force's components are fitted, over the window where the
  estimator ran, with a1 sin(w1 t + phi1) on x and y and a2 sin(w2 t + phi2) on z;
- the estimator is active where the dither is (from its first to its last non-zero sample).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import numpy.typing as npt

from cubelog.errors import MappingError, ReplayError
from cubelog.log.flightlog import FlightLog, hold
from cubelog.model.params import EscParams, Params, VehicleParams

FloatArray = npt.NDArray[np.float64]


@dataclass
class ReplayInputs:
    """Aligned replay inputs (N samples on the gyro clock).

    Attributes:
        time_ns: Gyro timestamps.
        dt: The sample period the estimator assumes (median gyro period), s.
        gyro, thrust, servo, dither: (N, 3), (N, 4), (N, 2), (N, 3).
        active: (N,) where the estimator integrates.
        sources: Signal name to provenance (topic, fields, conversion, alignment).
        align_error_ns: Signal name to the largest hold age, ns.
        warnings: What could not be done as asked.
        dw_ext: Angular acceleration from the offline differentiator, or None (causal).
        accel: (N, 3) specific force (accelerometer), m/s^2, body FRD, or None.
    """

    time_ns: npt.NDArray[np.int64]
    dt: float
    gyro: FloatArray
    thrust: FloatArray
    servo: FloatArray
    dither: FloatArray
    active: npt.NDArray[np.bool_]
    sources: dict[str, str] = field(default_factory=dict)
    align_error_ns: dict[str, int] = field(default_factory=dict)
    warnings: list[str] = field(default_factory=list)
    dw_ext: FloatArray | None = None
    accel: FloatArray | None = None

    def __len__(self) -> int:
        return len(self.time_ns)

    @property
    def time_s(self) -> FloatArray:
        """Seconds since the first sample."""
        return (self.time_ns - self.time_ns[0]).astype(np.float64) * 1e-9

    def slice(self, start: int, stop: int) -> ReplayInputs:
        """Samples ``start:stop``."""
        sl = slice(start, stop)
        return ReplayInputs(
            self.time_ns[sl],
            self.dt,
            self.gyro[sl],
            self.thrust[sl],
            self.servo[sl],
            self.dither[sl],
            self.active[sl],
            dict(self.sources),
            dict(self.align_error_ns),
            list(self.warnings),
            None if self.dw_ext is None else self.dw_ext[sl],
            None if self.accel is None else self.accel[sl],
        )


def servo_model(t_ns: npt.NDArray[np.int64], cmd: FloatArray, vehicle: VehicleParams) -> FloatArray:
    """Servo angles from commands through the plant's servo model (lag, rate limit, hard stop)."""
    out = np.empty_like(cmd)
    th = cmd[0].copy()
    dts = np.diff(t_ns, prepend=t_ns[0]).astype(np.float64) * 1e-9
    for k in range(len(cmd)):  # short loop over samples of 2 values; numba would not pay off here
        rate = np.clip((cmd[k] - th) / vehicle.servo_tau, -vehicle.servo_rate, vehicle.servo_rate)
        th = np.clip(th + rate * dts[k], -vehicle.servo_limit, vehicle.servo_limit)
        out[k] = th
    return out


def reconstruct_dither(
    t_s: FloatArray, force: FloatArray, esc: EscParams
) -> tuple[FloatArray, str]:
    """The dither as flown, fitted to the force command (see the module docstring)."""
    d = np.zeros((len(t_s), 3))
    notes = []
    for axes, w, a in (((0, 1), esc.w1, esc.a1), ((2,), esc.w2, esc.a2)):
        basis = np.column_stack([np.sin(w * t_s), np.cos(w * t_s)])
        for ax in axes:
            f = force[:, ax] - np.convolve(force[:, ax], np.ones(201) / 201, mode="same")
            coef, *_ = np.linalg.lstsq(basis, f, rcond=None)
            amp = float(np.hypot(*coef))
            if amp < 0.1 * a:
                notes.append(f"axis {'xyz'[ax]}: no dither at {w:g} rad/s found in the force")
                continue
            phase = float(np.arctan2(coef[1], coef[0]))
            d[:, ax] = a * np.sin(w * t_s + phase)
    return d, "; ".join(notes)


def build_inputs(
    log: FlightLog,
    params: Params,
    servo: str = "measured",
    differentiator: str = "causal",
) -> ReplayInputs:
    """Align the replay inputs of a log.

    Args:
        log: The log.
        params: Parameters (the vehicle's servo model, the ESC's dither).
        servo: ``"measured"`` (falls back to the model on the commands) or ``"model"``.
        differentiator: ``"causal"`` (the onboard one, for fidelity) or ``"smooth"`` (offline
            Savitzky-Golay derivative, zero phase).

    Raises:
        MappingError: When a needed signal is missing, naming it and the sources tried.
        ReplayError: When the log is too short.
    """
    missing = log.missing_for_replay()
    if missing:
        tried = []
        for m in missing:
            tried.extend(log.tried(m))
        raise MappingError(
            ", ".join(missing),
            "needed by the replay but not in the log; a mapping file (--mapping) with "
            "[[signals." + missing[0] + "]] naming the topic and fields would provide it",
            tried[:6],
            log.path,
        )
    gyro = log.signal("gyro", required=True)
    assert gyro is not None
    t = gyro.time_ns
    if len(t) < 10:
        raise ReplayError(f"{log.path}: only {len(t)} gyro samples, too few to replay")
    order_ok = np.all(np.diff(t) > 0)
    if not order_ok:
        keep = np.concatenate([[True], np.diff(t) > 0])
        t = t[keep]
        gyro_v = gyro.values[keep]
    else:
        gyro_v = gyro.values
    dt_ns = int(np.median(np.diff(t)))
    inputs_sources = {"gyro": gyro.source}
    align: dict[str, int] = {}
    warnings: list[str] = []

    def aligned(name: str) -> FloatArray:
        sig = log.signal(name, required=True)
        assert sig is not None
        vals, age = hold(sig.time_ns, sig.values, t)
        align[name] = int(np.max(np.abs(age)))
        inputs_sources[name] = sig.source
        return np.ascontiguousarray(vals)

    thrust = aligned("thrust_cmd")
    if servo == "measured" and log.signal("servo_meas") is not None:
        servo_v = aligned("servo_meas")
    else:
        if servo == "measured":
            warnings.append("no measured servo angles: using the servo model on the commands")
        cmd = aligned("servo_cmd")
        servo_v = servo_model(t, cmd, params.vehicle)
        inputs_sources["servo"] = "servo model on servo_cmd"
    if log.signal("dither") is not None:
        dither = aligned("dither")
    else:
        force = aligned("wrench_des")[:, 3:6]
        dither, note = reconstruct_dither((t - t[0]) * 1e-9, force, params.esc)
        inputs_sources["dither"] = "reconstructed from wrench_des force"
        if note:
            warnings.append(note)
    accel = aligned("accel") if log.signal("accel") is not None else None
    nz = np.flatnonzero(np.any(dither != 0.0, axis=1))
    active = np.zeros(len(t), dtype=np.bool_)
    if len(nz):
        active[nz[0] : nz[-1] + 1] = True
    dw_ext = None
    if differentiator == "smooth":
        from scipy.signal import savgol_filter

        win = max(5, round(0.05 / (dt_ns * 1e-9)) | 1)
        dw_ext = np.ascontiguousarray(
            savgol_filter(gyro_v, win, 3, deriv=1, delta=dt_ns * 1e-9, axis=0)
        )
    elif differentiator != "causal":
        raise ReplayError(f"unknown differentiator {differentiator!r}, expected causal or smooth")
    return ReplayInputs(
        t,
        dt_ns * 1e-9,
        np.ascontiguousarray(gyro_v),
        thrust,
        servo_v,
        dither,
        active,
        inputs_sources,
        align,
        warnings,
        dw_ext,
        accel,
    )

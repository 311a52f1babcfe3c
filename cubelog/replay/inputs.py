"""Replay inputs: the estimator's inputs aligned on the gyro clock, from canonical signals.

Every stream is aligned onto the gyro timestamps by zero-order hold (the value the onboard loop
had at that instant); the largest hold age per stream is reported as its alignment error. The
inputs are:

- gyro (from ``gyro``);
- thrust commands C1 (``thrust_cmd``);
- servo angles C2: measured (``servo_meas``, default), or the commands passed through the servo
  model (first-order lag with rate limit and hard stop, ``servo="model"``);
- the dither: the logged dither (``dither``) when present, else reconstructed from the logged
  force command (``wrench_des``): each force component is fitted at its known frequency (w1 on
  x and y, w2 on z) over sliding windows a few periods long; the start and stop of the dither
  are found from the fitted amplitude and placed to the sample, and the dither is rebuilt as
  a1 sin(w1 (t - t0)), a2 sin(w2 (t - t0)) from its start t0 (see :func:`reconstruct_dither`);
- the estimator is active where the dither is (from its first to its last non-zero sample).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import numpy.typing as npt

from cubelog.errors import MappingError, ReplayError
from cubelog.log.flightlog import FlightLog, hold
from cubelog.model.params import EscParams, Params, VehicleParams
from cubelog.model.plant import servo_response
from cubelog.replay.filters import savgol
from cubelog.vehicle.description import Vehicle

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
        vehicle: The vehicle the actuator columns belong to (None: the paper's cube of the
            parameters); ``thrust`` is then (N, n_thrusters) and ``servo`` (N, n_servos).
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
    vehicle: Vehicle | None = None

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
            self.vehicle,
        )


def servo_model(t_ns: npt.NDArray[np.int64], cmd: FloatArray, vehicle: VehicleParams) -> FloatArray:
    """Servo angles from commands through the plant's servo model (lag, rate limit, hard stop:
    :func:`cubelog.model.plant.servo_response`)."""
    dts = np.diff(t_ns, prepend=t_ns[0]).astype(np.float64) * 1e-9
    c = np.ascontiguousarray(cmd, dtype=np.float64)
    out = servo_response(
        c.reshape(len(c), -1),
        dts,
        float(vehicle.servo_tau),
        float(vehicle.servo_rate),
        float(vehicle.servo_limit),
    )
    return out.reshape(c.shape)  # type: ignore[no-any-return]


PHASE_MODE = "zero"
DITHER_WINDOW_PERIODS = 4
"""Length of the sliding windows of the dither fit, in periods of the fitted frequency."""


def _box(x: FloatArray, n: int) -> FloatArray:
    """Centred moving average over ``n`` samples (edges averaged over what exists)."""
    c = np.concatenate([[0.0], np.cumsum(x)])
    k = np.arange(len(x))
    lo = np.clip(k - n // 2, 0, len(x))
    hi = np.clip(k - n // 2 + n, 0, len(x))
    return (c[hi] - c[lo]) / np.maximum(hi - lo, 1)


def _window_sums(v: FloatArray, lo: npt.NDArray[np.int64], hi: npt.NDArray[np.int64]) -> FloatArray:
    c = np.concatenate([[0.0], np.cumsum(v)])
    return c[hi] - c[lo]  # type: ignore[no-any-return]


def _fit_axis(t_s: FloatArray, f: FloatArray, w: float, a: float) -> tuple[float, int, int] | None:
    """First and end sample of the dither ``a sin(w t + phase)`` in one force component, or None.

    The force is high-passed by subtracting a moving average exactly one period long (its gain
    at ``w`` is zero, so the dither passes whole); the sine and cosine at ``w`` are fitted over
    sliding windows of :data:`DITHER_WINDOW_PERIODS` periods (half a period apart). The windows
    whose amplitude exceeds a/2 give the span, the fit over its inside the
    amplitude and phase of what the force holds at ``w`` (the dither plus the controller's
    response to it). The fitted sine is then removed before the moving average, so the
    high-passed force has sharp edges, and the start and stop are placed to the sample by
    maximising the fit's gain sum(2 r m - m^2) near the span's ends (``r`` the high-passed
    force, ``m`` the fitted sine).
    """
    n = len(t_s)
    dt = float(np.median(np.diff(t_s))) if n > 1 else 0.0
    if not dt > 0:
        return None
    per = max(2, round(2.0 * np.pi / w / dt))
    win = DITHER_WINDOW_PERIODS * per
    if n < 2 * win:
        return None
    r = f - _box(f, per)
    s, c = np.sin(w * t_s), np.cos(w * t_s)
    lo = np.arange(0, n - win + 1, max(1, per // 2), dtype=np.int64)
    hi = lo + win
    ss, cc, sc = (_window_sums(v, lo, hi) for v in (s * s, c * c, s * c))
    rs, rc = _window_sums(r * s, lo, hi), _window_sums(r * c, lo, hi)
    det = ss * cc - sc * sc
    ok = det > 1e-12 * win * win
    safe = np.where(ok, det, 1.0)
    amp = np.hypot(
        np.where(ok, (rs * cc - rc * sc) / safe, 0.0), np.where(ok, (rc * ss - rs * sc) / safe, 0.0)
    )
    on = amp > 0.5 * a
    if not on.any():
        return None
    edges = np.diff(np.concatenate([[0], on.astype(np.int8), [0]]))
    starts, stops = np.flatnonzero(edges == 1), np.flatnonzero(edges == -1)
    k = int(np.argmax(stops - starts))
    span_lo, span_hi = int(lo[starts[k]]), int(hi[stops[k] - 1])
    if span_hi - span_lo < 2 * win:
        return None
    inner = slice(span_lo + win // 2, span_hi - win // 2)
    basis = np.column_stack([s[inner], c[inner]])
    coef, *_ = np.linalg.lstsq(basis, r[inner], rcond=None)
    m = coef[0] * s + coef[1] * c
    i0, i1 = span_lo, span_hi
    for _ in range(2):  # the trend without the dither, then the edges to the sample
        m_on = np.zeros(n)
        m_on[i0:i1] = m[i0:i1]
        r = f - _box(f - m_on, per)
        gain = np.concatenate([[0.0], np.cumsum(2.0 * r * m - m * m)])
        a0, a1 = max(0, span_lo - win), min(n, span_lo + win)
        b0, b1 = max(0, span_hi - win), min(n, span_hi + win)
        i0 = a0 + int(np.argmin(gain[a0 : a1 + 1]))
        i1 = b0 + int(np.argmax(gain[b0 : b1 + 1]))
    if i1 - i0 < win:
        return None
    return float(np.arctan2(coef[1], coef[0])), i0, i1


def reconstruct_dither(
    t_s: FloatArray, force: FloatArray, esc: EscParams
) -> tuple[FloatArray, str]:
    """The dither as flown, found in the force command (see the module docstring).

    Each force component is searched at its known frequency (``w1`` on x and y, ``w2`` on z)
    with :func:`_fit_axis`. The dither runs from the median start to the median stop found (one
    switch onboard), each axis with the known amplitude and the phase fitted to its force. That
    phase is the one of everything the force holds at the dither's frequency, the dither and the
    controller's response to it (in hover-com 5 degrees off the logged dither on x and y, 66 on z):
    demodulating with it scales the ESC's gradient by the cosine of the difference but leaves its
    fixed point, so the replayed estimate converges to the same CoM, more slowly on z
    (``tests/test_replay.py::test_dither_reconstructed_without_the_topic``).

    Args:
        t_s: Sample times, s.
        force: (N, 3) force command, N, body FRD.
        esc: The ESC parameters (amplitudes ``a1``, ``a2``, frequencies ``w1``, ``w2``).

    Returns:
        The (N, 3) dither and a note naming the axes where none was found ("" when all were).
    """
    d = np.zeros((len(t_s), 3))
    notes = []
    spans: list[tuple[float, int, int]] = []
    groups = (((0, 1), esc.w1, esc.a1), ((2,), esc.w2, esc.a2))
    found: list[int] = []
    for axes, w, a in groups:
        for ax in axes:
            span = _fit_axis(t_s, force[:, ax], w, a) if a > 0 and w > 0 else None
            if span is None:
                notes.append(f"axis {'xyz'[ax]}: no dither at {w:g} rad/s found in the force")
                continue
            spans.append(span)
            found.append(ax)
    if spans:
        i0 = int(np.median([sp[1] for sp in spans]))
        i1 = int(np.median([sp[2] for sp in spans]))
        for axes, w, a in groups:
            for ax in axes:
                if ax in found:
                    phase = spans[found.index(ax)][0]
                    d[i0:i1, ax] = a * np.sin(w * t_s[i0:i1] + phase)
    return d, "; ".join(notes)


def replay_signals(
    servo: str = "measured", check: bool = False, truth_from_log: bool = True
) -> tuple[str, ...]:
    """The canonical signals a replay with these options reads from a log that has them
    (what :func:`cubelog.log.flightlog.load_for_replay` decodes first; the stand-ins, servo
    commands for measured angles and the force command for the dither, are decoded only when
    the log lacks the signal they stand in for).

    Args:
        servo: ``"measured"`` or ``"model"`` (the model runs on the servo commands).
        check: The replay is compared with the logged onboard estimate (``com_est``).
        truth_from_log: The true CoM comes from the log (``com_true``; no ``--truth``).

    Returns:
        Signal names.
    """
    names = ["gyro", "accel", "thrust_cmd", "servo_meas", "dither"]
    if servo == "model":
        names.append("servo_cmd")
    if truth_from_log:
        names.append("com_true")
    if check:
        names.append("com_est")
    return tuple(names)


def missing_for(log: FlightLog, vehicle: Vehicle | None = None) -> list[str]:
    """The signals a replay of ``log`` on ``vehicle`` needs and the log lacks (a vehicle
    without servos needs no servo angles)."""
    return log.missing_for_replay(servos=vehicle is None or bool(vehicle.servos))


def build_inputs(
    log: FlightLog,
    params: Params,
    servo: str = "measured",
    differentiator: str = "causal",
    vehicle: Vehicle | None = None,
) -> ReplayInputs:
    """Align the replay inputs of a log.

    Args:
        log: The log.
        params: Parameters (the vehicle's servo model, the ESC's dither).
        servo: ``"measured"`` (falls back to the model on the commands) or ``"model"``.
        differentiator: ``"causal"`` (the onboard one, for fidelity) or ``"smooth"`` (offline
            Savitzky-Golay derivative, zero phase).
        vehicle: The vehicle (None: the paper's cube). A vehicle without servos needs no servo
            signal; one whose thrust scale is unknown gets it from the hover
            (:func:`hover_thrust_scale`).

    Raises:
        MappingError: When a needed signal is missing, naming it and the sources tried.
        ReplayError: When the log is too short, or its actuator columns do not fit the vehicle.
    """
    generic = vehicle is not None and vehicle.structure != "cube"
    missing = missing_for(log, vehicle)
    if missing:
        tried = []
        for m in missing:
            tried.extend(log.tried(m))
        damaged = log.damage.warnings
        why = f" (the log is damaged: {damaged[0]})" if damaged else ""
        raise MappingError(
            ", ".join(missing),
            f"needed by the replay but not in the log{why}; a mapping file (--mapping) with "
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
    if not np.any(thrust > 0.0):
        raise ReplayError(
            f"{log.path}: no thrust anywhere in the log ({inputs_sources['thrust_cmd']}): the "
            "vehicle never flew (motors at rest or disarmed), so no CoM estimate is possible"
        )
    if vehicle is not None and thrust.shape[1] != vehicle.n_thrusters:
        raise ReplayError(
            f"{log.path}: the log has {thrust.shape[1]} thrust columns but vehicle "
            f"{vehicle.name!r} has {vehicle.n_thrusters} thrusters (give the right --vehicle)"
        )
    if vehicle is not None and not vehicle.thrust_scale_known:
        thrust, note = hover_thrust_scale(thrust, params.vehicle.mass, params.vehicle.g)
        warnings.append(note)
        inputs_sources["thrust_cmd"] += f"; {note}"
    if vehicle is not None and not vehicle.servos:
        servo_v = np.zeros((len(t), 0))
        inputs_sources["servo"] = f"none (vehicle {vehicle.name!r} has no servos)"
    elif generic:
        assert vehicle is not None
        name = "servo_meas" if log.signal("servo_meas") is not None else "servo_cmd"
        servo_v = aligned(name)
        if name == "servo_cmd":
            warnings.append("no measured servo angles: using the servo commands as the angles")
        if servo_v.shape[1] != len(vehicle.servos):
            raise ReplayError(
                f"{log.path}: the log has {servo_v.shape[1]} servo columns but vehicle "
                f"{vehicle.name!r} has {len(vehicle.servos)} servos"
            )
        inputs_sources["servo"] = inputs_sources[name]
    elif servo == "measured" and log.signal("servo_meas") is not None:
        servo_v = aligned("servo_meas")
    else:
        if servo == "measured":
            warnings.append("no measured servo angles: using the servo model on the commands")
        cmd = aligned("servo_cmd")
        servo_v = servo_model(t, cmd, params.vehicle)
        inputs_sources["servo"] = "servo model on servo_cmd"
    if generic:
        dither = np.zeros((len(t), 3))
        inputs_sources["dither"] = "none (only the ESC uses it, and it needs the cube)"
    elif log.signal("dither") is not None:
        dither = aligned("dither")
    elif log.signal("wrench_des") is None:
        dither = np.zeros((len(t), 3))
        inputs_sources["dither"] = "none (the log has neither the dither nor the force command)"
        warnings.append(
            "no dither and no force command in the log: the ESC has nothing to demodulate and "
            "reports no axis; ident, kf, ekf and batch do not need the dither"
        )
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
        win = max(5, round(0.05 / (dt_ns * 1e-9)) | 1)
        dw_ext = savgol(gyro_v, win, 3, deriv=1, delta=dt_ns * 1e-9)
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
        vehicle,
    )


HOVER_FRACTION = 0.5
"""Samples whose total thrust is at least this fraction of the median total count as hover."""


def hover_thrust_scale(thrust: FloatArray, mass: float, g: float) -> tuple[FloatArray, str]:
    """Thrusts in newtons from relative thrusts, by the hover: mean total thrust = m g.

    A CoM offset depends only on thrust *ratios*, but the torque balance also holds J dw and
    the specific force, which need the scale. Over the samples whose total thrust is at least
    :data:`HOVER_FRACTION` of its median (airborne), the mean total is set to the weight (the
    mean vertical acceleration of a flight that ends where it started is near zero).

    Args:
        thrust: (n, N) relative thrusts (any unit).
        mass: kg (NaN: unknown; then the thrusts stay relative).
        g: m/s^2.

    Returns:
        The scaled thrusts and a note saying what was done.
    """
    total = thrust.sum(axis=1)
    med = float(np.median(total)) if len(total) else 0.0
    air = total >= HOVER_FRACTION * med
    if not (mass > 0) or not med > 0 or not air.any():
        return thrust, (
            "the thrust scale is unknown (no thrust curve in N) and "
            + ("the mass is unknown" if not mass > 0 else "the log has no hover")
            + ": only thrust ratios are used; the inertia and accelerometer terms are off by "
            "that unknown scale"
        )
    scale = mass * g / float(np.mean(total[air]))
    return np.ascontiguousarray(thrust * scale), (
        f"the thrust scale is unknown (no thrust curve in N): identified from the hover "
        f"(mean total thrust = m g = {mass * g:.4g} N over {int(np.count_nonzero(air))} "
        f"airborne samples): 1 unit = {scale:.4g} N"
    )

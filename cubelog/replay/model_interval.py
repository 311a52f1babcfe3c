"""95 % intervals for the estimators that take the model as exact (KF, EKF, batch).

These estimators fit y = J_hat dw - T_geom = F x p (the EKF also fits diag J and a torque
bias). Their white-noise covariance is far too small, for two reasons this module measures:

1. **Coloured residuals.** The statistical part is the HAC sandwich covariance of that fit
   (:mod:`cubelog.replay.intervals`), on the identification estimator's regressors: averaged to
   about 100 Hz, zero-phase low-passed at 8 Hz, the rotor lag found from the data
   (:class:`cubelog.replay.ident.Preparer`), at the fit's own optimum.
2. **What the model leaves out.** A constant torque, an inertia error, one thruster's gain
   error, a wrong rotor lag: each moves the fixed-model estimate by the fit's sensitivity times
   its size. The sizes are the documented 1-sigma sizes of :data:`UNMODELLED`; each effect is
   added in quadrature, except those the estimator identifies itself (the EKF's J and bias).

The trace of the interval follows the growing window, block by block, like the identification
estimator's; trace rows before the first block have no interval (NaN).
"""

from __future__ import annotations

from collections.abc import Collection

import numpy as np
import numpy.typing as npt

from cubelog.model.params import Params
from cubelog.replay.ident_data import Preparer, cross_rows
from cubelog.replay.inputs import ReplayInputs
from cubelog.replay.intervals import (
    BLOCK_S,
    OBSERVABLE_CI95_M,
    UNMODELLED,
    cumulative_hac_meat,
    t_quantile95,
)

FloatArray = npt.NDArray[np.float64]

MIN_AIRBORNE_S = 2.0
"""Least airborne data (after trimming the filter edges) for an interval, s."""
LAG_S = 0.02
"""Rotor lag assumed for the interval when the log cannot tell (s)."""


def _lag_from_data(prep: Preparer) -> float:
    """The rotor lag the accelerometer prefers (a coarse grid), else :data:`LAG_S`."""
    if prep.accel is None:
        return LAG_S
    best, best_cost = LAG_S, np.inf
    for lag in (0.0, 0.01, 0.02, 0.03, 0.04, 0.06):
        reg = prep.regressors(lag)
        assert reg.accel is not None
        f = reg.force.sum(axis=1) / prep.params.vehicle.mass
        res = reg.accel - f
        res = res - res.mean(axis=0)
        cost = float(np.sum(res[:, 2] ** 2))
        if cost < best_cost:
            best, best_cost = lag, cost
    return best


def fixed_model_ci(
    inputs: ReplayInputs,
    params: Params,
    trace_time_ns: npt.NDArray[np.int64],
    identified: Collection[str] = (),
) -> tuple[FloatArray, str]:
    """The 95 % half-width (m) of a fixed-model CoM fit at every trace row, and a note.

    Args:
        inputs: Replay inputs.
        params: Parameters (geometry, J_hat).
        trace_time_ns: The estimator's trace times.
        identified: Effects the estimator estimates itself (``"torque_bias"``, ``"inertia"``),
            left out of the budget.

    Returns:
        (M, 3) half-widths (NaN before the first block, inf where the fit is singular) and a
        note of what went into them.
    """
    nan = np.full((len(trace_time_ns), 3), np.nan)
    prep = Preparer(inputs, params)
    if prep.rows.stop - prep.rows.start < MIN_AIRBORNE_S * prep.fs:
        return nan, f"no interval: less than {MIN_AIRBORNE_S:g} s of airborne data"
    lag = _lag_from_data(prep)
    reg = prep.regressors(0.0)  # these estimators take the commands as the thrust
    j_hat = np.asarray(params.esc.j_hat, dtype=np.float64)
    f = reg.force.sum(axis=1)
    tg = reg.moment.sum(axis=1)
    y = j_hat * reg.dgyro - tg
    h = cross_rows(f)  # y = F x p = [F]x p
    n = len(y)
    block = reg.block
    nb = (n + block - 1) // block
    pad = nb * block - n

    def blocks(x: FloatArray) -> FloatArray:
        if pad:
            x = np.concatenate([x, np.zeros((pad, *x.shape[1:]))])
        return x.reshape(nb, block, *x.shape[1:])

    # weights from a first unweighted fit
    a0 = np.einsum("kli,klj->ij", h, h)
    p0 = np.linalg.lstsq(a0, np.einsum("kli,kl->i", h, y), rcond=None)[0]
    r0 = y - np.einsum("kij,j->ki", h, p0)
    sd = np.maximum(1.482602218505602 * np.median(np.abs(r0 - np.median(r0, 0)), axis=0), 1e-12)
    w = 1.0 / sd**2
    hb, yb = blocks(h), blocks(y)
    a_b = np.einsum("bkli,l,bklj->bij", hb, w, hb, optimize=True)
    rhs_b = np.einsum("bkli,l,bkl->bi", hb, w, yb, optimize=True)
    cum_a = np.cumsum(a_b, axis=0)
    cum_a = cum_a + np.eye(3) * 1e-12 * np.trace(cum_a[-1])
    p = np.linalg.solve(cum_a[-1], rhs_b.sum(axis=0))
    g = rhs_b - np.einsum("bij,j->bi", a_b, p)
    a_inv = np.linalg.inv(cum_a)
    cov = a_inv @ cumulative_hac_meat(g) @ a_inv

    # sensitivities of p to the unmodelled effects: dp = A^-1 sum H' W dy
    effects: list[tuple[FloatArray, float]] = []
    if "torque_bias" not in identified:
        for j in range(3):
            dy = np.zeros((n, 3))
            dy[:, j] = 1.0
            effects.append((dy, UNMODELLED.torque_bias))
    if "inertia" not in identified:
        for j in range(3):
            dy = np.zeros((n, 3))
            dy[:, j] = reg.dgyro[:, j] * j_hat[j]
            effects.append((dy, UNMODELLED.inertia_rel))
    # a gain error of thruster i: the torque about the CoM it misses (parallel thrusts: the
    # motors' ratios are taken as commanded, see Preparer.parallel and replay's caveat)
    for i in range(0 if prep.parallel else reg.force.shape[1]):
        dy = reg.moment[:, i] - np.cross(p, reg.force[:, i])
        effects.append((dy, UNMODELLED.thrust_gain_rel))
    # the rotor lag they ignore, and the uncertainty of the lag found in the data
    reg2 = prep.regressors(lag + UNMODELLED.lag_s)
    dy_lag = (reg2.moment.sum(axis=1) - tg) - np.cross(p, reg2.force.sum(axis=1) - f)
    effects.append((dy_lag, 1.0))
    for dy, size in effects:
        s_b = np.einsum("bkli,l,bkl->bi", hb, w, blocks(dy), optimize=True)
        dp = np.einsum("bij,bj->bi", a_inv, np.cumsum(s_b, axis=0)) * size
        cov = cov + np.einsum("bi,bj->bij", dp, dp)
    q = np.array([t_quantile95(b) for b in range(nb)])
    ci_b = np.sqrt(np.clip(np.einsum("bii->bi", cov), 0.0, None)) * q[:, None]
    ci_b[0] = np.inf
    ends = reg.time_ns[np.minimum(np.arange(1, nb + 1) * block, n) - 1]
    idx = np.searchsorted(ends, trace_time_ns, side="right") - 1
    out = np.where(idx[:, None] >= 0, ci_b[np.maximum(idx, 0)], np.nan)
    left = [k for k in ("torque_bias", "inertia") if k not in identified]
    note = (
        f"95 % interval: HAC over {nb} blocks of {BLOCK_S:g} s plus the unmodelled "
        + ", ".join([*left, "lag"] if prep.parallel else [*left, "thrust gains", "lag"])
        + f" at their documented sizes (rotor lag {1000 * lag:g} ms)"
    )
    return np.asarray(out, dtype=np.float64), note


def interval_gate(
    inputs: ReplayInputs,
    params: Params,
    trace_time_ns: npt.NDArray[np.int64],
    exc: FloatArray,
    min_excitation: float,
    identified: Collection[str] = (),
) -> tuple[FloatArray, tuple[bool, bool, bool], list[str], str]:
    """The interval trace of a fixed-model fit and the observability it gives.

    An axis is observable when its excitation is at least ``min_excitation`` (N) and its
    final 95 % half-width at most :data:`OBSERVABLE_CI95_M`.

    Returns:
        (ci95 trace (M, 3) m, observable flags, a warning per unobservable axis, the note).
    """
    ci, note = fixed_model_ci(inputs, params, trace_time_ns, identified)
    flags: list[bool] = []
    warnings = []
    for i, a in enumerate("xyz"):
        c = float(ci[-1, i])
        ok = bool(exc[i] >= min_excitation and np.isfinite(c) and c <= OBSERVABLE_CI95_M)
        flags.append(ok)
        if not ok:
            warnings.append(
                f"{a} of the CoM is not observable: excitation {exc[i]:.3g} N (needs >= "
                f"{min_excitation:g}), 95 % interval ±{1000 * c:.3g} mm (needs <= "
                f"{1000 * OBSERVABLE_CI95_M:g} mm)"
            )
    return ci, (flags[0], flags[1], flags[2]), warnings, note

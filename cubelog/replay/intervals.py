"""95 % intervals, observability and convergence without truth, shared by every estimator.

The residuals of a CoM fit are coloured: the low-pass filters, the closed loop and any model
error make neighbouring samples move together, so a white-noise covariance is far too small (at
20 s the KF's sigma_z was 0.21 mm against a 1.87 mm error). The intervals here come from the
*scores* of the fit summed over blocks of ``block_s`` seconds (much longer than the filters'
correlation time), with a Newey-West (Bartlett) kernel over neighbouring blocks: a HAC sandwich
covariance A^-1 S A^-1. The quantile is Student's t with (blocks - 1) degrees of freedom, so a
short log gets a wider interval, not an over-confident one.

What a fit does not estimate it cannot see in its residuals. :data:`UNMODELLED` lists the
documented sizes of the model errors a real vehicle has (1 sigma); an estimator that does not
identify one of them adds its effect on the CoM (the fit's sensitivity times that size) to its
covariance, in quadrature. The sizes are those of ``cubelog bench --disturbances realistic``.

Convergence without truth (:func:`convergence_without_truth`): the first time after which, on
every observable axis, the interval stays within the tolerance and the estimate stays inside its
final interval. An estimator without an interval never converges by this rule.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from cubelog.replay.filters import t_quantile

FloatArray = npt.NDArray[np.float64]

BLOCK_S = 3.0
"""Length of the score blocks, s: longer than a period of the slower dither (2.1 s at 3 rad/s),
so that a block's scores do not cancel within a dither period."""
HAC_LAGS = 2
"""Neighbouring blocks in the Bartlett kernel (covers correlations up to about 9 s)."""
OBSERVABLE_CI95_M = 0.005
"""An axis is observable once its 95 % half-width is at most this, m."""
CONVERGED_CI95_M = 0.002
"""Convergence tolerance without truth: the 95 % half-width, m (as CONVERGENCE_TOL_M)."""


@dataclass(frozen=True)
class Unmodelled:
    """Documented 1-sigma sizes of the model errors of a real vehicle (see module docstring).

    Attributes:
        torque_bias: Constant body torque (canted rotor, cable), N m per axis.
        inertia_rel: Relative error of each diagonal inertia entry.
        thrust_gain_rel: Relative error of each thruster's gain (command to thrust).
        lag_s: Error of the rotor lag and IMU-to-actuator delay together, s.
        ident_com: What the identification estimator cannot see in its residuals, m per axis
            (docs/identification.md: chosen on the bench's seed 1, where the HAC part alone is
            several times narrower than the errors, and checked on seed 2). On a typical
            flight it is most of the interval.
    """

    torque_bias: float = 0.01
    inertia_rel: float = 0.15
    thrust_gain_rel: float = 0.03
    lag_s: float = 0.006
    ident_com: float = 0.00025


UNMODELLED = Unmodelled()


def t_quantile95(dof: int) -> float:
    """Two-sided 95 % quantile of Student's t with ``dof`` degrees of freedom."""
    return t_quantile(0.975, max(int(dof), 1))


def block_sums(x: FloatArray, block: int) -> FloatArray:
    """Sums of ``x`` ((N, ...)) over consecutive blocks of ``block`` rows (the tail is a block)."""
    n = x.shape[0]
    starts = np.arange(0, n, block)
    return np.asarray(np.add.reduceat(x, starts, axis=0), dtype=np.float64)


def hac_meat(g: FloatArray, lags: int = HAC_LAGS) -> FloatArray:
    """S = sum over blocks of G G' plus Bartlett-weighted neighbours, for block scores g (B, n)."""
    s = g.T @ g
    for lag in range(1, min(lags, len(g) - 1) + 1):
        w = 1.0 - lag / (lags + 1.0)
        c = g[lag:].T @ g[:-lag]
        s = s + w * (c + c.T)
    return np.asarray(s, dtype=np.float64)


def cumulative_hac_meat(g: FloatArray, lags: int = HAC_LAGS) -> FloatArray:
    """:func:`hac_meat` of ``g[:b + 1]`` for every b: (B, n, n)."""
    outer = np.einsum("bi,bj->bij", g, g)
    s = np.cumsum(outer, axis=0)
    for lag in range(1, lags + 1):
        if lag >= len(g):
            break
        w = 1.0 - lag / (lags + 1.0)
        c = np.einsum("bi,bj->bij", g[lag:], g[:-lag])
        c = c + np.transpose(c, (0, 2, 1))
        s[lag:] += w * np.cumsum(c, axis=0)
    return np.asarray(s, dtype=np.float64)


def sandwich(a_inv: FloatArray, meat: FloatArray) -> FloatArray:
    """A^-1 S A^-1 (broadcast over leading axes)."""
    return np.asarray(a_inv @ meat @ a_inv, dtype=np.float64)


def half_width(cov: FloatArray, dof: int) -> FloatArray:
    """95 % half-widths sqrt(diag cov) * t(dof), for (..., n, n) covariances."""
    d = np.clip(np.einsum("...ii->...i", cov), 0.0, None)
    return np.asarray(np.sqrt(d) * t_quantile95(dof), dtype=np.float64)


def observable_since(
    t_s: FloatArray, ci95: FloatArray, limit: float = OBSERVABLE_CI95_M
) -> list[float | None]:
    """Per axis, when the estimator first declares it observable: the first time its 95 %
    half-width is at most ``limit`` (None when never)."""
    out: list[float | None] = []
    for i in range(ci95.shape[1]):
        ok = np.flatnonzero(ci95[:, i] <= limit)
        out.append(float(t_s[ok[0]]) if len(ok) else None)
    return out


def convergence_without_truth(
    t_s: FloatArray,
    com: FloatArray,
    ci95: FloatArray | None,
    axes: npt.NDArray[np.bool_],
    tol: float = CONVERGED_CI95_M,
) -> float | None:
    """The time after which the interval stays within ``tol`` and the estimate inside its final
    interval, on every observable axis; None when that never holds (or there is no interval)."""
    if ci95 is None or not axes.any() or len(t_s) == 0:
        return None
    final = com[-1, axes]
    final_ci = ci95[-1, axes]
    if not np.all(np.isfinite(final_ci)) or np.any(final_ci > tol):
        return None
    ok = np.all(ci95[:, axes] <= tol, axis=1) & np.all(
        np.abs(com[:, axes] - final) <= final_ci, axis=1
    )
    bad = np.flatnonzero(~ok)
    if len(bad) == 0:
        return float(t_s[0])
    if bad[-1] == len(t_s) - 1:
        return None
    return float(t_s[bad[-1] + 1])


def fill_ci(n: int) -> FloatArray:
    """An (n, 3) interval trace of NaN (no interval yet)."""
    return np.full((n, 3), math.nan)

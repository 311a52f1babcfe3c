"""The identification estimator's weighted least squares: per-block normal equations, the fit
with its priors and robust residual statistics, and the HAC sandwich covariance of a fit
(:mod:`cubelog.replay.intervals`), with the prior's part in its meat."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from cubelog.replay.ident_data import P_COM
from cubelog.replay.ident_kernel import blocked_normal_equations
from cubelog.replay.intervals import block_sums, hac_meat, sandwich

FloatArray = npt.NDArray[np.float64]


@dataclass
class Fit:
    """A weighted least-squares fit with its per-block normal equations."""

    theta: FloatArray
    a_blocks: FloatArray  # (B, p, p) data information per block
    b_blocks: FloatArray  # (B, p) right-hand side per block
    prior_prec: FloatArray  # (p, p)
    prior_rhs: FloatArray  # (p,)
    cost: float  # weighted SSR
    resid_sd: FloatArray  # (m,) robust residual std per equation (m = 3, or 6 for both balances)
    colour: FloatArray  # (m,) long-run over white variance of the residual (>= 1)
    cost_rows: FloatArray  # (m,) weighted SSR per equation


def blocked(
    phi: FloatArray, y: FloatArray, w: FloatArray, block: int
) -> tuple[FloatArray, FloatArray, float]:
    """Per-block A = sum Phi' W Phi, b = sum Phi' W y, and y' W y, for (n, m, p) Phi, (n, m) y,
    (m,) w (compiled: :func:`blocked_normal_equations`)."""
    n, _, p = phi.shape
    nb = (n + block - 1) // block
    a = np.empty((nb, p, p))
    b = np.empty((nb, p))
    yy = blocked_normal_equations(
        np.ascontiguousarray(phi),
        np.ascontiguousarray(y),
        np.ascontiguousarray(w, float),
        block,
        a,
        b,
    )
    return a, b, float(yy)


def fit_weighted(
    phi: FloatArray,
    y: FloatArray,
    w: FloatArray,
    block: int,
    prior_mean: FloatArray,
    prior_sd: FloatArray,
    robust: bool = True,
) -> Fit:
    a_b, b_b, yy = blocked(phi, y, w, block)
    prec = np.diag(1.0 / prior_sd**2)
    rhs0 = prec @ prior_mean
    a, b = a_b.sum(axis=0), b_b.sum(axis=0)
    theta = np.linalg.solve(a + prec, b + rhs0)
    cost = float(max(yy - 2.0 * theta @ b + theta @ a @ theta, 0.0))
    m = y.shape[1]
    sd = np.ones(m)
    colour = np.ones(m)
    cost_rows = np.full(m, cost / m)
    if robust:
        res = y - np.einsum("kli,i->kl", phi, theta)
        med = np.median(res, axis=0)
        sd = 1.482602218505602 * np.median(np.abs(res - med), axis=0)
        g = block_sums(res, block)
        ss = np.sum(res**2, axis=0)
        colour = np.maximum(np.diag(hac_meat(g)) / np.maximum(ss, 1e-300), 1.0)
        cost_rows = ss * w
    return Fit(
        np.asarray(theta), a_b, b_b, prec, rhs0, cost, np.maximum(sd, 1e-12), colour, cost_rows
    )


def solve(fit: Fit, phi: FloatArray, y: FloatArray, w: FloatArray, block: int) -> FloatArray:
    a_b, b_b, _ = blocked(phi, y, w, block)
    return np.asarray(
        np.linalg.solve(a_b.sum(axis=0) + fit.prior_prec, b_b.sum(axis=0) + fit.prior_rhs)
    )


def scores(fit: Fit, theta: FloatArray) -> FloatArray:
    """Block scores g_b = b_b - A_b theta (B, p)."""
    return np.asarray(fit.b_blocks - np.einsum("bij,j->bi", fit.a_blocks, theta))


def hac_cov(fit: Fit) -> FloatArray:
    """The HAC sandwich (A + P)^-1 (S + P) (A + P)^-1 of a fit with prior precision P.

    S is the data's block-score meat. P in the meat is the prior's part: where the data say
    little, the estimate is pulled toward the prior mean, and its error is then the prior's
    (the regularisation bias (A + P)^-1 P (theta - mu), of covariance (A + P)^-1 P (A + P)^-1
    over the prior), which the data's scores cannot show.
    """
    a_inv = np.linalg.inv(fit.a_blocks.sum(axis=0) + fit.prior_prec)
    return sandwich(a_inv, hac_meat(scores(fit, fit.theta)) + fit.prior_prec)


def hac_inflation(fit: Fit, hac: FloatArray) -> float:
    """How much larger the HAC variance ``hac`` (:func:`hac_cov`) of the CoM is than the
    weighted fit's own inverse information (>= 1; the weights already carry the residuals'
    colour)."""
    white = np.linalg.inv(fit.a_blocks.sum(axis=0) + fit.prior_prec)  # weights: 1 / variance
    ratio = np.diag(hac)[P_COM] / np.maximum(np.diag(white)[P_COM], 1e-300)
    return float(max(1.0, np.median(ratio)))

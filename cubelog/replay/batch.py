"""Batch least squares of the CoM over the whole log (``batch``): the offline optimum.

Stack y_k = [F_k]x p_c for every sample, with y = J_hat dw - T_geom, and solve the 3x3 normal
equations. The angular acceleration is zero phase: ``inputs.dw_ext`` when the inputs were built
with the smoothing differentiator, else a Savitzky-Golay derivative of the gyro (cubic, 0.05 s
window, as :func:`cubelog.replay.inputs.build_inputs`); T_geom and F pass the matching
Savitzky-Golay smoother so that all terms see the same zero-phase filter.

Weights: a first unweighted fit gives the residual's robust std per axis (R); then
``huber_iterations`` rounds of iteratively reweighted least squares with Huber weights
(k = 1.345 sigma) downweight outliers. A weak prior (``sigma0`` around ``params.esc.p0``)
regularises the axes that the data do not determine; its weight is reported.

The trace is the growing-window weighted LS solution (the same final weights, the same prior)
at every traced sample; its last row is the batch solution over the whole log.
"""

from __future__ import annotations

import math
import time

import numpy as np
import numpy.typing as npt

from cubelog.model.params import Params
from cubelog.replay.actuators import actuator_terms
from cubelog.replay.filters import savgol
from cubelog.replay.inputs import ReplayInputs
from cubelog.replay.kf import (
    DEFAULT_MIN_EXCITATION_N,
    DEFAULT_SIGMA0,
    cross_matrices,
    excitation,
    mean_information,
    robust_std,
    solve_symmetric,
)
from cubelog.replay.model_interval import interval_gate
from cubelog.replay.protocol import EstimatorOutput, Trace

FloatArray = npt.NDArray[np.float64]

HUBER_K = 1.345


def savgol_window(dt: float, seconds: float = 0.05) -> int:
    """The odd Savitzky-Golay window of ``seconds`` at sample period ``dt`` (at least 5)."""
    return int(max(5, round(seconds / dt) | 1))


def batch_measurements(inputs: ReplayInputs, params: Params) -> tuple[FloatArray, FloatArray, str]:
    """Zero-phase y = J_hat dw - T_geom and F for the batch fit.

    Args:
        inputs: Replay inputs.
        params: Parameters.

    Returns:
        (force (N, 3), y (N, 3), a description of the differentiator).
    """
    tg, fo = actuator_terms(inputs.thrust, inputs.servo, params, inputs.vehicle)
    win = savgol_window(inputs.dt)
    n = len(inputs)
    if win >= n:  # short input: the largest odd window that fits
        win = n - 1 if (n - 1) % 2 == 1 else n - 2
    order = min(3, win - 1)
    if inputs.dw_ext is not None:
        dw = inputs.dw_ext
        how = "inputs.dw_ext (offline differentiator)"
    else:
        dw = savgol(inputs.gyro, win, order, deriv=1, delta=inputs.dt)
        how = f"Savitzky-Golay derivative (order {order}, {win} samples)"
    tgs = savgol(tg, win, order)
    fos = savgol(fo, win, order)
    y = np.asarray(params.esc.j_hat, dtype=np.float64) * dw - tgs
    return fos, np.ascontiguousarray(y), how


def huber_weights(res: FloatArray, sd: FloatArray, k: float = HUBER_K) -> FloatArray:
    """Huber weights min(1, k sd / |res|) per sample and axis ((N, 3))."""
    a = np.abs(res) / (k * sd)
    return np.asarray(np.where(a > 1.0, 1.0 / np.maximum(a, 1e-300), 1.0))


def information_terms(
    force: FloatArray, w: FloatArray, y: FloatArray
) -> tuple[FloatArray, FloatArray]:
    """Per-sample H' W H (N, 3, 3) and H' W y (N, 3) for H = [F]x, W = diag(w_k), in closed form.

    Args:
        force: (N, 3) F, N.
        w: (N, 3) weights per sample and measurement row, 1/(N m)^2.
        y: (N, 3) measurements, N m.

    Returns:
        The information and the right-hand side contributions of every sample.
    """
    f0, f1, f2 = force[:, 0], force[:, 1], force[:, 2]
    w0, w1, w2 = w[:, 0], w[:, 1], w[:, 2]
    a = np.empty((force.shape[0], 3, 3))
    a[:, 0, 0] = w1 * f2 * f2 + w2 * f1 * f1
    a[:, 1, 1] = w0 * f2 * f2 + w2 * f0 * f0
    a[:, 2, 2] = w0 * f1 * f1 + w1 * f0 * f0
    a[:, 0, 1] = a[:, 1, 0] = -w2 * f0 * f1
    a[:, 0, 2] = a[:, 2, 0] = -w1 * f0 * f2
    a[:, 1, 2] = a[:, 2, 1] = -w0 * f1 * f2
    b = np.empty((force.shape[0], 3))
    b[:, 0] = w1 * f2 * y[:, 1] - w2 * f1 * y[:, 2]
    b[:, 1] = -w0 * f2 * y[:, 0] + w2 * f0 * y[:, 2]
    b[:, 2] = w0 * f1 * y[:, 0] - w1 * f0 * y[:, 1]
    return a, b


class BatchEstimator:
    """Weighted (Huber) least squares of the CoM over the whole log.

    Args:
        huber_iterations: IRLS rounds after the first weighted fit (0: plain weighted LS).
        sigma0: Prior std around ``params.esc.p0``, m (a weak regulariser).
        min_excitation: Observability threshold, as :class:`KfEstimator`.
    """

    name = "batch"

    def __init__(
        self,
        huber_iterations: int = 3,
        sigma0: float = DEFAULT_SIGMA0,
        min_excitation: float = DEFAULT_MIN_EXCITATION_N,
    ) -> None:
        self.huber_iterations = huber_iterations
        self.sigma0 = sigma0
        self.min_excitation = min_excitation

    def run(self, inputs: ReplayInputs, params: Params, stride: int = 1) -> EstimatorOutput:
        """Solve the batch problem and build the growing-window trace.

        Args:
            inputs: Replay inputs.
            params: Parameters.
            stride: Trace every ``stride``-th sample.

        Returns:
            The trace (com: growing-window solution, last row = the batch solution; internals
            ``sigma`` (m, from the information matrix) and ``residual`` (N m, of the final
            solution)) and the observability from the information matrix.
        """

        t0 = time.perf_counter()
        fo, y, how = batch_measurements(inputs, params)
        h = cross_matrices(fo)
        ones = np.ones_like(y)
        ca, cb = information_terms(fo, ones, y)
        p = solve_symmetric(ca.sum(axis=0), cb.sum(axis=0))
        res = y - np.einsum("kij,j->ki", h, p)
        sd = np.maximum(robust_std(res), 1e-9)
        w = ones / sd**2
        prior = np.eye(3) / self.sigma0**2
        p0 = np.asarray(params.esc.p0, dtype=np.float64)
        for it in range(self.huber_iterations + 1):
            ca, cb = information_terms(fo, w, y)
            a_w, b_w = ca.sum(axis=0), cb.sum(axis=0)
            p = np.asarray(np.linalg.solve(a_w + prior, b_w + prior @ p0), dtype=np.float64)
            if it < self.huber_iterations:
                res = y - np.einsum("kij,j->ki", h, p)
                w = huber_weights(res, sd) / sd**2
        cov = np.linalg.inv(a_w + prior)
        # growing-window solution with the final weights
        idx = np.arange(0, len(inputs), stride)
        cum_a = np.cumsum(ca, axis=0)[idx] + prior
        cum_b = np.cumsum(cb, axis=0)[idx] + prior @ p0
        com = np.asarray(np.linalg.solve(cum_a, cum_b[:, :, None])[:, :, 0], dtype=np.float64)
        com[-1] = p if idx[-1] == len(inputs) - 1 else com[-1]
        sig = np.sqrt(np.einsum("kii->ki", np.linalg.inv(cum_a)))
        resid = y[idx] - np.einsum("kij,j->ki", h[idx], p)
        ev = np.linalg.eigvalsh(a_w)
        exc = excitation(mean_information(fo))
        sigma = np.sqrt(np.diag(cov))
        ci, obs, obs_notes, ci_note = interval_gate(
            inputs, params, inputs.time_ns[idx], exc, self.min_excitation
        )
        cond = float(ev[-1] / ev[0]) if ev[0] > 0 else math.inf
        notes = [
            f"batch: {len(inputs)} samples, dw from {how}; R = diag("
            + ", ".join(f"{v:.3g}" for v in sd)
            + f")^2 (N m)^2 from the residual; {self.huber_iterations} Huber IRLS rounds; "
            "information eigenvalues ["
            + ", ".join(f"{v:.3g}" for v in ev)
            + f"] 1/m^2, condition {cond:.3g}; prior weight {1 / self.sigma0**2:.3g} 1/m^2; "
            "sigma [" + ", ".join(f"{1000 * v:.3g}" for v in sigma) + "] mm (white-noise "
            "assumption, not the interval); excitation ["
            + ", ".join(f"{v:.3g}" for v in exc)
            + "] N; "
            "trace = growing-window solution, last row = batch solution"
        ]
        notes.append(ci_note)
        trace = Trace(inputs.time_ns[idx], com, {"ci95": ci, "sigma": sig, "residual": resid})
        return EstimatorOutput(
            self.name, trace, obs, time.perf_counter() - t0, notes, warnings=obs_notes
        )

"""The augmented Kalman filter (``ekf``): CoM, diag(J) and a constant torque bias.

The approach of the paper's refs. 14-15 (Wuest et al. 2019, online estimation of geometric and
inertia parameters): the rigid-body torque balance with the inertia and a torque bias estimated
alongside the CoM,

    diag(J) dw = T_geom + F x p_c + b,

rearranged into the residual form the filter uses: the measurement is z = T_geom and the model
h(x) = diag(J) dw - F x p_c - b with state x = [p_c (3), diag(J) (3), b (3)], each a random walk.
Given the regressors (dw, F), h is linear in x (H = [-[F]x, diag(dw), -I]), so the EKF
linearisation is exact and the filter is a linear Kalman filter with a time-varying H; filterpy's
``ExtendedKalmanFilter`` (reference backend) and the compiled :func:`cubelog.replay.kf_kernel.
lkf_run` (default) compute the same thing.

Decimation: dw, T_geom and F get the ESC's 30 Hz low-pass (as in ``kf``), then a second,
identical cascade of two first-order low-passes at ``cutoff_hz`` (default 5 Hz) on all three
terms (the same LTI filter on every term leaves the equation intact), then every ``decimate``-th
sample (default 10: 100 Hz from a 1 kHz log). This cuts the differentiated gyro noise (its
spectrum grows with frequency) where there is no signal, which matters here because dw is a
regressor of J (noise in a regressor biases its coefficient toward 0), and it keeps filterpy's
reference at 15 k steps for a 150 s log.
"""

from __future__ import annotations

import math
import time

import numpy as np
import numpy.typing as npt

from cubelog.model.params import Params
from cubelog.replay.filters import lag
from cubelog.replay.inputs import ReplayInputs
from cubelog.replay.kf import (
    DEFAULT_MIN_EXCITATION_N,
    DEFAULT_Q_DENSITY,
    DEFAULT_SIGMA0,
    excitation,
    kf_measurements,
    residual_noise,
)
from cubelog.replay.kf_kernel import augmented_h, lkf_run
from cubelog.replay.model_interval import interval_gate
from cubelog.replay.protocol import EstimatorOutput, Trace

FloatArray = npt.NDArray[np.float64]

N_STATE = 9


def lowpass2(x: FloatArray, cutoff_hz: float, dt: float) -> FloatArray:
    """Two cascaded first-order low-passes (N, 3) along time, started at the first value.

    Args:
        x: (N, 3) signal.
        cutoff_hz: Corner of each stage, Hz.
        dt: Sample period, s.

    Returns:
        The filtered signal (N, 3).
    """
    a = 1.0 - math.exp(-2.0 * math.pi * cutoff_hz * dt)
    return lag(x, a, passes=2)  # each pass starts at steady state at its first value


def augmented_regressors(dw: FloatArray, force: FloatArray) -> FloatArray:
    """H (N, 3, 9) of the augmented state for every sample (see :func:`augmented_h`)."""
    n = dw.shape[0]
    h = np.empty((n, 3, N_STATE))
    for k in range(n):
        augmented_h(dw[k], force[k], h[k])
    return h


def ekf_filterpy(
    x0: FloatArray,
    p0: FloatArray,
    q: FloatArray,
    r: FloatArray,
    dw: FloatArray,
    force: FloatArray,
    z: FloatArray,
    stride: int = 1,
) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray, FloatArray]:
    """The augmented filter with filterpy's ``ExtendedKalmanFilter`` (reference).

    Args:
        x0: (9,) initial state [p_c, diag(J), b].
        p0: (9, 9) initial covariance.
        q: (9,) process noise variance per step.
        r: (3,) measurement noise variance, (N m)^2.
        dw: (N, 3) angular acceleration regressor, rad/s^2.
        force: (N, 3) force regressor, N.
        z: (N, 3) measurement T_geom, N m.
        stride: Trace every ``stride``-th sample.

    Returns:
        state (M, 9), sigma (M, 9), innovation (M, 3), final x (9,), final P (9, 9).
    """
    from filterpy.kalman import ExtendedKalmanFilter

    n = z.shape[0]
    m = (n + stride - 1) // stride
    xs, sig, inn = np.empty((m, N_STATE)), np.empty((m, N_STATE)), np.empty((m, 3))
    ekf = ExtendedKalmanFilter(dim_x=N_STATE, dim_z=3)
    ekf.x = np.array(x0, dtype=np.float64).reshape(N_STATE, 1)
    ekf.P = np.array(p0, dtype=np.float64)
    ekf.F = np.eye(N_STATE)
    ekf.Q = np.diag(np.asarray(q, dtype=np.float64))
    ekf.R = np.diag(np.asarray(r, dtype=np.float64))
    hs = augmented_regressors(dw, force)

    def jac(_x: FloatArray, k: int) -> FloatArray:
        return hs[k]

    def hx(x: FloatArray, k: int) -> FloatArray:
        return np.asarray(hs[k] @ x)

    j = 0
    for k in range(n):
        ekf.predict()
        ekf.update(z[k].reshape(3, 1), jac, hx, args=(k,), hx_args=(k,))
        if k % stride == 0:
            xs[j] = ekf.x[:, 0]
            sig[j] = np.sqrt(np.diag(ekf.P))
            inn[j] = ekf.y[:, 0]
            j += 1
    return xs, sig, inn, np.asarray(ekf.x[:, 0], dtype=np.float64), np.asarray(ekf.P)


def ekf_numba(
    x0: FloatArray,
    p0: FloatArray,
    q: FloatArray,
    r: FloatArray,
    dw: FloatArray,
    force: FloatArray,
    z: FloatArray,
    stride: int = 1,
) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray, FloatArray]:
    """The augmented filter, compiled (:func:`lkf_run`). Args and Returns: as
    :func:`ekf_filterpy`."""
    n = z.shape[0]
    m = (n + stride - 1) // stride
    xs, sig, inn = np.empty((m, N_STATE)), np.empty((m, N_STATE)), np.empty((m, 3))
    x = np.array(x0, dtype=np.float64)
    p = np.array(p0, dtype=np.float64)
    lkf_run(
        x,
        p,
        np.ascontiguousarray(q, dtype=np.float64),
        np.ascontiguousarray(r, dtype=np.float64),
        np.ascontiguousarray(dw),
        np.ascontiguousarray(force),
        np.ascontiguousarray(z),
        stride,
        xs,
        sig,
        inn,
    )
    return xs, sig, inn, x, p


class EkfEstimator:
    """CoM, diag(J) and torque bias in one Kalman filter (refs. 14-15's approach).

    Args:
        backend: ``"numba"`` (default) or ``"filterpy"`` (``ExtendedKalmanFilter``, reference).
        cutoff_hz: Corner of the extra low-pass before decimation, Hz.
        decimate: Keep every ``decimate``-th sample (1: all).
        q_density: Process noise density of p_c, m/sqrt(s).
        q_inertia: Process noise density of diag(J), kg m^2/sqrt(s).
        q_bias: Process noise density of b, N m/sqrt(s).
        sigma0: Prior std of p_c around ``params.esc.p0``, m.
        inertia_rel_sigma0: Prior std of diag(J) relative to ``params.esc.j_hat``.
        bias_sigma0: Prior std of b around 0, N m.
        r: Measurement noise variances (3,), (N m)^2; None: the robust std of the residual of
            the CoM-only least-squares fit on the decimated data (an upper bound: the augmented
            model fits at least as well).
        min_excitation: Observability threshold (as :class:`KfEstimator`); the
            excitation is that of the full 9-state information matrix, so that it accounts for
            what b and J can explain.

    Raises:
        ValueError: For an unknown backend or a decimation < 1.
    """

    name = "ekf"

    def __init__(
        self,
        backend: str = "numba",
        cutoff_hz: float = 5.0,
        decimate: int = 10,
        q_density: float = DEFAULT_Q_DENSITY,
        q_inertia: float = 1e-6,
        q_bias: float = 1e-5,
        sigma0: float = DEFAULT_SIGMA0,
        inertia_rel_sigma0: float = 0.3,
        bias_sigma0: float = 0.05,
        r: tuple[float, float, float] | None = None,
        min_excitation: float = DEFAULT_MIN_EXCITATION_N,
    ) -> None:
        if backend not in ("numba", "filterpy"):
            raise ValueError(f"unknown backend {backend!r}, expected numba or filterpy")
        if decimate < 1:
            raise ValueError(f"decimate must be >= 1, got {decimate}")
        self.backend = backend
        self.cutoff_hz = cutoff_hz
        self.decimate = decimate
        self.q_density = q_density
        self.q_inertia = q_inertia
        self.q_bias = q_bias
        self.sigma0 = sigma0
        self.inertia_rel_sigma0 = inertia_rel_sigma0
        self.bias_sigma0 = bias_sigma0
        self.r = r
        self.min_excitation = min_excitation

    def prepare(
        self, inputs: ReplayInputs, params: Params
    ) -> tuple[npt.NDArray[np.intp], FloatArray, FloatArray, FloatArray]:
        """The decimated regressors and measurement.

        Args:
            inputs: Replay inputs.
            params: Parameters.

        Returns:
            (indices of the kept samples, dw, F, T_geom), each (M, 3) but the indices (M,).
        """
        meas = kf_measurements(inputs, params)
        dw = lowpass2(meas.dw, self.cutoff_hz, inputs.dt)
        tg = lowpass2(meas.tgeom, self.cutoff_hz, inputs.dt)
        fo = lowpass2(meas.force, self.cutoff_hz, inputs.dt)
        idx = np.arange(0, len(inputs), self.decimate)
        return (
            idx,
            np.ascontiguousarray(dw[idx]),
            np.ascontiguousarray(fo[idx]),
            np.ascontiguousarray(tg[idx]),
        )

    def run(self, inputs: ReplayInputs, params: Params, stride: int = 1) -> EstimatorOutput:
        """Run the augmented filter.

        Args:
            inputs: Replay inputs.
            params: Parameters (``esc.p0``, ``esc.j_hat`` are the prior means).
            stride: Trace every ``stride``-th filter step (a step is ``decimate`` samples).

        Returns:
            The trace (com; internals ``inertia`` (diag J, kg m^2), ``bias`` (N m), ``sigma``
            (sqrt(diag P) of p_c, m) and ``innovation`` (N m)) and the CoM observability.
        """

        t0 = time.perf_counter()
        idx, dw, fo, tg = self.prepare(inputs, params)
        dt_step = inputs.dt * self.decimate
        jhat = np.asarray(params.esc.j_hat, dtype=np.float64)
        if self.r is None:
            y = jhat * dw - tg
            r, _ = residual_noise(fo, y)
            src = "from the data (robust std of the CoM-only LS residual)"
        else:
            r = np.asarray(self.r, dtype=np.float64)
            src = "given"
        x0 = np.concatenate([np.asarray(params.esc.p0, dtype=np.float64), jhat, np.zeros(3)])
        sd0 = np.concatenate(
            [np.full(3, self.sigma0), self.inertia_rel_sigma0 * jhat, np.full(3, self.bias_sigma0)]
        )
        p0 = np.diag(sd0**2)
        dens = np.repeat([self.q_density, self.q_inertia, self.q_bias], 3)
        q = dens**2 * dt_step
        run = ekf_numba if self.backend == "numba" else ekf_filterpy
        xs, sig, inn, x_fin, _p_fin = run(x0, p0, q, r, dw, fo, tg, stride)
        h = augmented_regressors(dw, fo)
        a_mean = np.einsum("kli,klj->ij", h, h, optimize=True) / max(len(idx), 1)
        exc = excitation(a_mean, axes=3)
        t_trace = inputs.time_ns[idx][::stride]
        ci, obs, obs_notes, ci_note = interval_gate(
            inputs, params, t_trace, exc, self.min_excitation, ("torque_bias", "inertia")
        )
        notes = [
            ci_note,
            f"ekf ({self.backend}): state [p_c, diag(J), b]; all samples low-passed twice at "
            f"{self.cutoff_hz:g} Hz and decimated by {self.decimate} ({len(idx)} steps); R = diag("
            + ", ".join(f"{math.sqrt(v):.3g}" for v in r)
            + f")^2 (N m)^2 {src}; final diag(J) = ["
            + ", ".join(f"{v:.4g}" for v in x_fin[3:6])
            + "] kg m^2, b = ["
            + ", ".join(f"{v:.3g}" for v in x_fin[6:9])
            + "] N m; CoM excitation ["
            + ", ".join(f"{v:.3g}" for v in exc)
            + "] N (with J and b free)",
        ]
        trace = Trace(
            t_trace,
            np.ascontiguousarray(xs[:, :3]),
            {
                "ci95": ci,
                "inertia": np.ascontiguousarray(xs[:, 3:6]),
                "bias": np.ascontiguousarray(xs[:, 6:9]),
                "sigma": np.ascontiguousarray(sig[:, :3]),
                "innovation": inn,
            },
        )
        return EstimatorOutput(
            self.name, trace, obs, time.perf_counter() - t0, notes, warnings=obs_notes
        )

"""The linear Kalman filter of the CoM (``kf``), the baseline the ESC is compared against.

Measurement (see ``docs/estimators.md``): with T_geom, F the torque about the body origin and the
net force of the actuator commands (:func:`cubelog.model.esc.geometry_terms_all`), the rigid body
gives J dw = T_geom + F x p_c (the gyroscopic term w x J w is neglected, as in the ESC). So

    y = J_hat dw_f - T_geom_f = [F_f]x p_c + v,

where ``_f`` is the ESC's causal 30 Hz first-order low-pass (applied to the differentiated gyro,
or to ``inputs.dw_ext``, and to T_geom and F alike, so that all terms keep the same phase). The
state p_c is a random walk; H(t) = [F_f(t)]x is set per sample. Every sample is used, not only
the dithered window: before the dither the hover thrust already makes x and y observable; z needs
lateral force variation, which the dither (d1 on x and y) provides.

Two backends compute the same filter: ``numba`` (default, :func:`cubelog.replay.kf_kernel.kf_run`,
hand unrolled) and ``filterpy`` (:class:`filterpy.kalman.KalmanFilter`, the reference).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from cubelog.model.params import Params
from cubelog.replay.actuators import actuator_terms
from cubelog.replay.inputs import ReplayInputs
from cubelog.replay.kf_kernel import kf_run, lowpass_measurements
from cubelog.replay.model_interval import interval_gate
from cubelog.replay.protocol import EstimatorOutput, Trace

FloatArray = npt.NDArray[np.float64]

DEFAULT_Q_DENSITY = 1e-5
"""Default process noise density of p_c, m/sqrt(s): a CoM that moves only when cargo moves (over
a 150 s log the random walk allows 0.12 mm of drift)."""
DEFAULT_SIGMA0 = 0.05
"""Default prior standard deviation of p_c around ``params.esc.p0``, m (inside the cube)."""
DEFAULT_MIN_EXCITATION_N = 0.05
"""An axis is observable only if the force seen by it (RMS, after removing what the other axes
explain) is at least this, N. Hover without dither gives about 0.01 N laterally, the dither
about 0.4 N."""
MAD_TO_STD = 1.482602218505602


@dataclass
class KfMeasurements:
    """The low-passed measurement terms (all (N, 3)).

    Attributes:
        dw: Angular acceleration (causal differentiator or external), low-passed, rad/s^2.
        tgeom: T_geom, low-passed, N m.
        force: F, low-passed, N.
        y: J_hat dw - T_geom, N m.
    """

    dw: FloatArray
    tgeom: FloatArray
    force: FloatArray
    y: FloatArray


def kf_measurements(inputs: ReplayInputs, params: Params) -> KfMeasurements:
    """The measurement terms of the Kalman filters, low-passed as the ESC does.

    Args:
        inputs: Replay inputs (``dw_ext`` replaces the causal differentiator when given).
        params: Parameters (``esc.j_hat``, ``esc.diff_cutoff_hz``, the vehicle geometry).

    Returns:
        The low-passed angular acceleration, T_geom, F and y = J_hat dw - T_geom.
    """
    tg, fo = actuator_terms(inputs.thrust, inputs.servo, params, inputs.vehicle)
    n = len(inputs)
    alpha = 1.0 - math.exp(-2.0 * math.pi * params.esc.diff_cutoff_hz * inputs.dt)
    dw, tgf, ff = np.empty((n, 3)), np.empty((n, 3)), np.empty((n, 3))
    ext = inputs.dw_ext is not None
    dwe = inputs.dw_ext if inputs.dw_ext is not None else np.zeros((n, 3))
    lowpass_measurements(inputs.gyro, tg, fo, dwe, ext, alpha, inputs.dt, dw, tgf, ff)
    y = np.asarray(params.esc.j_hat, dtype=np.float64) * dw - tgf
    return KfMeasurements(dw, tgf, ff, y)


def cross_matrices(force: FloatArray) -> FloatArray:
    """[F]x for every row of ``force`` ((N, 3) -> (N, 3, 3)), so that [F]x p = F x p."""
    n = force.shape[0]
    h = np.zeros((n, 3, 3))
    h[:, 0, 1] = -force[:, 2]
    h[:, 0, 2] = force[:, 1]
    h[:, 1, 0] = force[:, 2]
    h[:, 1, 2] = -force[:, 0]
    h[:, 2, 0] = -force[:, 1]
    h[:, 2, 1] = force[:, 0]
    return h


def mean_information(force: FloatArray) -> FloatArray:
    """M = mean over the samples of [F]x' [F]x (3, 3), N^2 (0 for no samples)."""
    if force.shape[0] == 0:
        return np.zeros((3, 3))
    h = cross_matrices(force)
    return np.asarray(np.einsum("kli,klj->ij", h, h, optimize=True) / force.shape[0])


def robust_std(x: FloatArray) -> FloatArray:
    """Per-column robust standard deviation, 1.4826 * median(|x - median(x)|)."""
    med = np.median(x, axis=0)
    return np.asarray(MAD_TO_STD * np.median(np.abs(x - med), axis=0), dtype=np.float64)


def normal_equations(
    h: FloatArray, y: FloatArray, r: FloatArray | None = None
) -> tuple[FloatArray, FloatArray]:
    """Accumulate A = sum H' R^-1 H and b = sum H' R^-1 y over the samples.

    Args:
        h: (N, 3, n) regressors.
        y: (N, 3) measurements.
        r: (3,) measurement variances (None: 1).

    Returns:
        A (n, n) and b (n,).
    """
    w = np.ones(3) if r is None else 1.0 / np.asarray(r, dtype=np.float64)
    a = np.einsum("kli,l,klj->ij", h, w, h, optimize=True)
    b = np.einsum("kli,l,kl->i", h, w, y, optimize=True)
    return a, b


def solve_symmetric(a: FloatArray, b: FloatArray, rcond: float = 1e-12) -> FloatArray:
    """Solve A x = b for symmetric positive semi-definite A (pseudo-inverse on tiny eigenvalues).

    Args:
        a: (n, n) matrix.
        b: (n,) right-hand side.
        rcond: Eigenvalues below ``rcond * max eigenvalue`` are treated as zero.

    Returns:
        The minimum-norm solution.
    """
    ev, vec = np.linalg.eigh(a)
    keep = ev > rcond * max(float(ev[-1]), 0.0)
    inv = np.where(keep, 1.0 / np.where(keep, ev, 1.0), 0.0)
    return np.asarray(vec @ (inv * (vec.T @ b)), dtype=np.float64)


def excitation(a_mean: FloatArray, axes: int = 3) -> FloatArray:
    """Per-axis excitation sqrt(1 / (M^-1)_ii) of a mean information matrix M = mean H'H.

    For H = [F]x this is the RMS force seen by the axis after removing what the other axes
    explain (z: the lateral force variation; x, y: about the vertical thrust). 0 when the
    matrix is singular on that axis.

    Args:
        a_mean: (n, n) mean unweighted information matrix.
        axes: How many leading axes to report.

    Returns:
        (axes,) excitation in the regressor's units (N for the CoM axes).
    """
    ev, vec = np.linalg.eigh(a_mean)
    top = max(float(ev[-1]), 0.0)
    if top <= 0.0:
        return np.zeros(axes)
    keep = ev > 1e-12 * top
    out = np.zeros(axes)
    for i in range(axes):
        if np.any(~keep & (np.abs(vec[i]) > 1e-6)):
            continue  # the axis has a component along a null direction
        inv_ii = float(np.sum(vec[i, keep] ** 2 / ev[keep]))
        out[i] = math.sqrt(1.0 / inv_ii) if inv_ii > 0.0 else 0.0
    return out


def residual_noise(force: FloatArray, y: FloatArray) -> tuple[FloatArray, FloatArray]:
    """The measurement noise from the data: robust std of y - [F]x p_ls, p_ls the LS fit.

    Args:
        force: (N, 3) low-passed F.
        y: (N, 3) measurements.

    Returns:
        (r (3,) variances, (N m)^2, floored at 1e-12; p_ls (3,)).
    """
    h = cross_matrices(force)
    a, b = normal_equations(h, y)
    p_ls = solve_symmetric(a, b)
    res = y - np.einsum("kij,j->ki", h, p_ls)
    sd = robust_std(res)
    return np.maximum(sd**2, 1e-12), p_ls


def kf_numba(
    x0: FloatArray,
    p0: FloatArray,
    q: FloatArray,
    r: FloatArray,
    force: FloatArray,
    y: FloatArray,
    stride: int = 1,
) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray, FloatArray]:
    """The CoM Kalman filter, compiled fast path.

    Args:
        x0: (3,) initial estimate, m.
        p0: (3, 3) initial covariance, m^2.
        q: (3,) process noise variance per step, m^2.
        r: (3,) measurement noise variance, (N m)^2.
        force: (N, 3) F (H = [F]x).
        y: (N, 3) measurements.
        stride: Trace every ``stride``-th sample.

    Returns:
        com, sigma, innovation ((M, 3) each), final x (3,), final P (3, 3).
    """
    n = force.shape[0]
    m = (n + stride - 1) // stride
    com, sig, inn = np.empty((m, 3)), np.empty((m, 3)), np.empty((m, 3))
    x = np.array(x0, dtype=np.float64)
    p = np.array(p0, dtype=np.float64)
    kf_run(
        x,
        p,
        np.ascontiguousarray(q, dtype=np.float64),
        np.ascontiguousarray(r, dtype=np.float64),
        np.ascontiguousarray(force),
        np.ascontiguousarray(y),
        stride,
        com,
        sig,
        inn,
    )
    return com, sig, inn, x, p


def kf_filterpy(
    x0: FloatArray,
    p0: FloatArray,
    q: FloatArray,
    r: FloatArray,
    force: FloatArray,
    y: FloatArray,
    stride: int = 1,
) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray, FloatArray]:
    """The CoM Kalman filter with filterpy's ``KalmanFilter`` (reference, ~30 k steps/s).

    Args and Returns: as :func:`kf_numba`.
    """
    from filterpy.kalman import KalmanFilter

    n = force.shape[0]
    m = (n + stride - 1) // stride
    com, sig, inn = np.empty((m, 3)), np.empty((m, 3)), np.empty((m, 3))
    kf = KalmanFilter(dim_x=3, dim_z=3)
    kf.x = np.array(x0, dtype=np.float64).reshape(3, 1)
    kf.P = np.array(p0, dtype=np.float64)
    kf.F = np.eye(3)
    kf.Q = np.diag(np.asarray(q, dtype=np.float64))
    kf.R = np.diag(np.asarray(r, dtype=np.float64))
    hs = cross_matrices(force)
    j = 0
    for k in range(n):
        kf.predict()
        kf.update(y[k].reshape(3, 1), H=hs[k])
        if k % stride == 0:
            com[j] = kf.x[:, 0]
            sig[j] = np.sqrt(np.diag(kf.P))
            inn[j] = kf.y[:, 0]
            j += 1
    return com, sig, inn, np.asarray(kf.x[:, 0], dtype=np.float64), np.asarray(kf.P)


class KfEstimator:
    """The linear CoM Kalman filter (state p_c, random walk, H = [F]x).

    Args:
        backend: ``"numba"`` (default, compiled) or ``"filterpy"`` (reference).
        q_density: Process noise density of p_c, m/sqrt(s) (Q = q_density^2 dt I per step).
        r: Measurement noise variances (3,), (N m)^2; None derives them from the data: the robust
            std of y - [F]x p_ls over the whole log, p_ls the least-squares fit.
        sigma0: Prior standard deviation around ``params.esc.p0``, m.
        min_excitation: Least excitation for an observable axis, N (the final 95 % interval
            must also be within 5 mm: :func:`cubelog.replay.model_interval.interval_gate`).

    Raises:
        ValueError: For an unknown backend.
    """

    name = "kf"

    def __init__(
        self,
        backend: str = "numba",
        q_density: float = DEFAULT_Q_DENSITY,
        r: tuple[float, float, float] | None = None,
        sigma0: float = DEFAULT_SIGMA0,
        min_excitation: float = DEFAULT_MIN_EXCITATION_N,
    ) -> None:
        if backend not in ("numba", "filterpy"):
            raise ValueError(f"unknown backend {backend!r}, expected numba or filterpy")
        self.backend = backend
        self.q_density = q_density
        self.r = r
        self.sigma0 = sigma0
        self.min_excitation = min_excitation

    def run(self, inputs: ReplayInputs, params: Params, stride: int = 1) -> EstimatorOutput:
        """Run the filter over every sample of the inputs.

        Args:
            inputs: Replay inputs.
            params: Parameters (``esc.p0`` the prior mean, ``esc.j_hat``, the geometry).
            stride: Trace every ``stride``-th sample.

        Returns:
            The trace (internals ``sigma`` = sqrt(diag P), m, and ``innovation``, N m) and the
            observability from the excitation and the final sigma.
        """

        t0 = time.perf_counter()
        meas = kf_measurements(inputs, params)
        notes: list[str] = []
        if self.r is None:
            r, _ = residual_noise(meas.force, meas.y)
            src = "from the data (robust std of the LS residual)"
        else:
            r = np.asarray(self.r, dtype=np.float64)
            src = "given"
        q = np.full(3, self.q_density**2 * inputs.dt)
        x0 = np.asarray(params.esc.p0, dtype=np.float64)
        p0 = np.eye(3) * self.sigma0**2
        run = kf_numba if self.backend == "numba" else kf_filterpy
        com, sig, inn, _, _p_fin = run(x0, p0, q, r, meas.force, meas.y, stride)
        exc = excitation(mean_information(meas.force))
        t_trace = inputs.time_ns[::stride]
        ci, obs, obs_notes, ci_note = interval_gate(
            inputs, params, t_trace, exc, self.min_excitation
        )
        notes.append(ci_note)
        notes.append(
            f"kf ({self.backend}): all {len(inputs)} samples; R = diag("
            + ", ".join(f"{math.sqrt(v):.3g}" for v in r)
            + f")^2 (N m)^2 {src}; q = {self.q_density:g} m/sqrt(s); sigma0 = {self.sigma0:g} m; "
            "excitation [" + ", ".join(f"{v:.3g}" for v in exc) + "] N"
        )
        trace = Trace(t_trace, com, {"ci95": ci, "sigma": sig, "innovation": inn})
        return EstimatorOutput(
            self.name, trace, obs, time.perf_counter() - t0, notes, warnings=obs_notes
        )

"""The ESC centre-of-mass estimator of paper Sec. III-B, as one compiled step.

The same :func:`esc_step` runs inside the simulator (onboard, closing the loop through the
allocation) and inside replay (:func:`esc_run`, open loop on logged data), so a replay with the
onboard parameters reproduces the onboard estimate to the last bit.

Per sample, with dt the fixed sample period:

1. T_bar = M_tau(p_hat, C2) C1 (Eq. 14), the nominal torque of the actuator commands, computed
   as T_geom - p_hat x F (:func:`geometry_terms`), which is the same and lets replay precompute
   everything that does not depend on the estimate.
2. The J_hat s block: Omega_dot = (Omega_k - Omega_k-1) / dt, low-passed (first order, corner
   ``diff_cutoff_hz``); T_bar passes the same low-pass so that both keep the same phase.
3. Delta T = J_hat Omega_dot - T_bar.
4. K (Eq. 15): k = [dT_y, -dT_x, dT_x] (or k3 = -dT_y with ``k3_sign = -1``).
5. Band-pass H2 (at w2, Q2) on k1, k2 and H1 (at w1, Q1) on k3: the RBJ biquad, i.e. the bilinear
   transform of H(s) = (w/Q) s / (s^2 + (w/Q) s + w^2) prewarped at w.
6. Demodulation: gamma = [k~1 d2, k~2 d2, k~3 d1], d1 = a1 sin(w1 t), d2 = a2 sin(w2 t).
7. Low-pass L(s) = wL / (s + wL) (exact discretisation): v.
8. Integrators: p_hat += g v dt, with g2 on x, y and g1 on z, while the estimator is active.
"""

from __future__ import annotations

import math

import numpy as np
import numpy.typing as npt
from numba import njit

from cubelog.model.geometry import m_tau
from cubelog.model.params import EscParams

FloatArray = npt.NDArray[np.float64]

# Layout of the state vector.
S_PHAT = 0  # 3: p_hat
S_PREV = 3  # 3: previous gyro
S_DW = 6  # 3: filtered angular acceleration
S_TBAR = 9  # 3: filtered T_bar
S_BPF = 12  # 6: biquad states (2 per channel)
S_V = 18  # 3: low-passed gradient V
S_INIT = 21  # 1: 0 before the first sample
S_GAMMA = 22  # 3: last Gamma
S_DT = 25  # 3: last Delta T
STATE_SIZE = 28

# Layout of the coefficient vector.
C_ALPHA = 0  # differentiator low-pass gain
C_JHAT = 1  # 3
C_B0 = 4  # 3: biquad b0 per channel (b1 = 0, b2 = -b0)
C_A1 = 7  # 3
C_A2 = 10  # 3
C_BETA = 13  # 3: low-pass gain per channel
C_GAIN = 16  # 3: integrator gain per channel
C_K3 = 19  # k3 sign
C_DT = 20  # dt
C_EXTDW = 21  # 1: angular acceleration comes from outside (offline differentiator)
COEF_SIZE = 22


def coefficients(esc: EscParams, dt: float, external_dw: bool = False) -> FloatArray:
    """The coefficients of :func:`esc_step` for parameters ``esc`` and sample period ``dt``."""
    c = np.zeros(COEF_SIZE)
    c[C_ALPHA] = 1.0 - math.exp(-2.0 * math.pi * esc.diff_cutoff_hz * dt)
    c[C_JHAT : C_JHAT + 3] = esc.j_hat
    # Channels 0, 1 (x, y) use H2 (w2, Q2), channel 2 (z) uses H1 (w1, Q1).
    for ch, (w, q) in enumerate(((esc.w2, esc.q2), (esc.w2, esc.q2), (esc.w1, esc.q1))):
        w0 = w * dt
        alpha = math.sin(w0) / (2.0 * q)
        a0 = 1.0 + alpha
        c[C_B0 + ch] = alpha / a0
        c[C_A1 + ch] = -2.0 * math.cos(w0) / a0
        c[C_A2 + ch] = (1.0 - alpha) / a0
    for ch, wl in enumerate((esc.wl2, esc.wl2, esc.wl1)):
        c[C_BETA + ch] = 1.0 - math.exp(-wl * dt)
    c[C_GAIN : C_GAIN + 3] = (esc.g2, esc.g2, esc.g1)
    c[C_K3] = 1.0 if esc.k3_sign >= 0 else -1.0
    c[C_DT] = dt
    c[C_EXTDW] = 1.0 if external_dw else 0.0
    return c


def initial_state(p0: tuple[float, float, float] | FloatArray) -> FloatArray:
    """A fresh estimator state starting from the estimate ``p0``."""
    s = np.zeros(STATE_SIZE)
    s[S_PHAT : S_PHAT + 3] = p0
    return s


@njit(cache=True)
def geometry_terms(
    c1: FloatArray, th1: float, th2: float, geo: FloatArray, tgeom: FloatArray, force: FloatArray
) -> None:
    """T_geom (torque about the body origin) and F of actuator values, into ``tgeom``, ``force``.

    T_bar(p_hat) = M_tau(p_hat, C2) C1 = T_geom - p_hat x F, so the estimator needs only these
    two vectors per sample, whatever its estimate.
    """
    m = m_tau(np.zeros(3), th1, th2, geo)
    for i in range(3):
        acc = 0.0
        for j in range(4):
            acc += m[i, j] * c1[j]
        tgeom[i] = acc
    fa1 = c1[0] + c1[2]
    fa2 = c1[1] + c1[3]
    force[0] = -fa2 * np.sin(th2)
    force[1] = fa1 * np.sin(th1)
    force[2] = -fa1 * np.cos(th1) - fa2 * np.cos(th2)


@njit(cache=True)
def geometry_terms_all(
    c1: FloatArray, c2: FloatArray, geo: FloatArray
) -> tuple[FloatArray, FloatArray]:
    """:func:`geometry_terms` for N samples: (T_geom (N, 3), F (N, 3))."""
    n = c1.shape[0]
    tg = np.empty((n, 3))
    fo = np.empty((n, 3))
    for k in range(n):
        geometry_terms(c1[k], c2[k, 0], c2[k, 1], geo, tg[k], fo[k])
    return tg, fo


@njit(cache=True)
def esc_step(
    s: FloatArray,
    c: FloatArray,
    gyro: FloatArray,
    tgeom: FloatArray,
    force: FloatArray,
    d: FloatArray,
    active: bool,
    dw_ext: FloatArray,
) -> None:
    """Advance the estimator state ``s`` by one sample (in place, no allocation).

    Args:
        s: State vector (see ``S_*``), updated in place; ``s[0:3]`` is p_hat.
        c: Coefficients from :func:`coefficients`.
        gyro: Body rates, rad/s (3).
        tgeom, force: :func:`geometry_terms` of the thrust commands and the servo angles the
            allocation used.
        d: Dither [d1, d1, d2], N (3).
        active: Whether the integrators run (dithering); the filters always run.
        dw_ext: Angular acceleration from an offline differentiator, used instead of the causal
            one when ``c[C_EXTDW]`` is set (else ignored).
    """
    px = s[S_PHAT]
    py = s[S_PHAT + 1]
    pz = s[S_PHAT + 2]
    # T_bar = T_geom - p_hat x F
    tb0 = tgeom[0] - (py * force[2] - pz * force[1])
    tb1 = tgeom[1] - (pz * force[0] - px * force[2])
    tb2 = tgeom[2] - (px * force[1] - py * force[0])
    dt = c[C_DT]
    alpha = c[C_ALPHA]
    if s[S_INIT] == 0.0:
        s[S_PREV] = gyro[0]
        s[S_PREV + 1] = gyro[1]
        s[S_PREV + 2] = gyro[2]
        s[S_TBAR] = tb0
        s[S_TBAR + 1] = tb1
        s[S_TBAR + 2] = tb2
        s[S_INIT] = 1.0
    ext = c[C_EXTDW] != 0.0
    for i in range(3):
        raw = dw_ext[i] if ext else (gyro[i] - s[S_PREV + i]) / dt
        s[S_PREV + i] = gyro[i]
        s[S_DW + i] += alpha * (raw - s[S_DW + i])
    s[S_TBAR] += alpha * (tb0 - s[S_TBAR])
    s[S_TBAR + 1] += alpha * (tb1 - s[S_TBAR + 1])
    s[S_TBAR + 2] += alpha * (tb2 - s[S_TBAR + 2])
    d0 = c[C_JHAT] * s[S_DW] - s[S_TBAR]
    d1 = c[C_JHAT + 1] * s[S_DW + 1] - s[S_TBAR + 1]
    d2 = c[C_JHAT + 2] * s[S_DW + 2] - s[S_TBAR + 2]
    s[S_DT] = d0
    s[S_DT + 1] = d1
    s[S_DT + 2] = d2
    for ch in range(3):
        if ch == 0:
            x = d1
            dm = d[2]
        elif ch == 1:
            x = -d0
            dm = d[2]
        else:
            x = d0 if c[C_K3] > 0.0 else -d1
            dm = d[0]
        # Direct form II transposed biquad with b1 = 0, b2 = -b0.
        b0 = c[C_B0 + ch]
        y = b0 * x + s[S_BPF + 2 * ch]
        s[S_BPF + 2 * ch] = -c[C_A1 + ch] * y + s[S_BPF + 2 * ch + 1]
        s[S_BPF + 2 * ch + 1] = -b0 * x - c[C_A2 + ch] * y
        gamma = y * dm
        s[S_GAMMA + ch] = gamma
        s[S_V + ch] += c[C_BETA + ch] * (gamma - s[S_V + ch])
        if active:
            s[S_PHAT + ch] += c[C_GAIN + ch] * s[S_V + ch] * dt


@njit(cache=True)
def esc_run(
    s: FloatArray,
    c: FloatArray,
    gyro: FloatArray,
    tgeom: FloatArray,
    force: FloatArray,
    d: FloatArray,
    active: npt.NDArray[np.bool_],
    dw_ext: FloatArray,
    phat_out: FloatArray,
    gamma_out: FloatArray,
    v_out: FloatArray,
    dt_out: FloatArray,
    stride: int,
) -> None:
    """Run :func:`esc_step` over N samples, writing every ``stride``-th sample of the trace into
    the ``*_out`` (ceil(N / stride), 3) arrays (``dw_ext`` is (N, 3), or (1, 3) when unused)."""
    n = gyro.shape[0]
    ext = dw_ext.shape[0] == n
    j = 0
    for k in range(n):
        esc_step(s, c, gyro[k], tgeom[k], force[k], d[k], active[k], dw_ext[k if ext else 0])
        if k % stride == 0:
            for i in range(3):
                phat_out[j, i] = s[S_PHAT + i]
                gamma_out[j, i] = s[S_GAMMA + i]
                v_out[j, i] = s[S_V + i]
                dt_out[j, i] = s[S_DT + i]
            j += 1

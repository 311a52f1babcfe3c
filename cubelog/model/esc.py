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
8. Integrators (forward Euler): p_hat += (g dt) v, with g2 on x, y and g1 on z, while the
   estimator is active.
"""

from __future__ import annotations

import math

import numpy as np
import numpy.typing as npt

from cubelog.jit import njit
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


@njit(cache=True, inline="always")
def geometry_terms(
    c1: FloatArray, th1: float, th2: float, geo: FloatArray, tgeom: FloatArray, force: FloatArray
) -> None:
    """T_geom (torque about the body origin) and F of actuator values, into ``tgeom``, ``force``.

    T_bar(p_hat) = M_tau(p_hat, C2) C1 = T_geom - p_hat x F, so the estimator needs only these
    two vectors per sample, whatever its estimate. T_geom is Eq. (6) with p_c = 0.
    """
    geometry_terms_sc(c1, np.sin(th1), np.cos(th1), np.sin(th2), np.cos(th2), geo, tgeom, force)


@njit(cache=True, inline="always")
def geometry_terms_sc(
    c1: FloatArray,
    s1: float,
    c1_: float,
    s2: float,
    c2_: float,
    geo: FloatArray,
    tgeom: FloatArray,
    force: FloatArray,
) -> None:
    """:func:`geometry_terms` of the servo angles' sines and cosines (``s1 = sin th1``,
    ``c1_ = cos th1``, ``s2``, ``c2_``), for a caller that has them already."""
    r = geo[0]
    l = geo[1]
    xi = geo[2]
    f1 = c1[0]
    f2 = c1[1]
    f3 = c1[2]
    f4 = c1[3]
    tgeom[0] = -l * s1 * f1 + (r * c2_ + xi * s2) * f2 - l * s1 * f3 + (-r * c2_ + xi * s2) * f4
    tgeom[1] = (r * c1_ + xi * s1) * f1 + l * s2 * f2 + (-r * c1_ + xi * s1) * f3 + l * s2 * f4
    tgeom[2] = (
        (r * s1 - xi * c1_) * f1
        + (-r * s2 + xi * c2_) * f2
        + (-r * s1 - xi * c1_) * f3
        + (r * s2 + xi * c2_) * f4
    )
    fa1 = f1 + f3
    fa2 = f2 + f4
    force[0] = -fa2 * s2
    force[1] = fa1 * s1
    force[2] = -fa1 * c1_ - fa2 * c2_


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


@njit(cache=True, inline="always")
def _lowpass(state: float, x: float, gain: float) -> float:
    """One step of a first-order low-pass: state + gain (x - state)."""
    return state + gain * (x - state)


@njit(cache=True, inline="always")
def _cross(
    a0: float, a1: float, a2: float, b0: float, b1: float, b2: float
) -> tuple[float, float, float]:
    """a x b of two 3-vectors given by components."""
    return a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0


@njit(cache=True, inline="always")
def _bandpass(
    x: float, b0: float, a1: float, a2: float, za: float, zb: float
) -> tuple[float, float, float]:
    """One step of the RBJ band-pass biquad, DF-II transposed with b1 = 0, b2 = -b0:
    (output, new za, new zb)."""
    y = b0 * x + za
    return y, -a1 * y + zb, -b0 * x - a2 * y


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
    """Advance the estimator over N samples (the onboard loop calls it with N = 1).

    The state lives in local scalar variables during the loop (no allocation, no aliasing), and
    is written back to ``s`` at the end. The per-channel steps are small helpers (:func:`_lowpass`,
    :func:`_cross`, :func:`_bandpass`) that numba inlines: the same operations in the same order,
    so the same bits, at the same speed (``benchmarks/bench_replay.py``, ESC kernel). The three
    channels stay three scalar calls rather than a loop over (3,) arrays, so that the state stays
    in local variables as above.

    Args:
        s: State vector (see ``S_*``), updated in place; ``s[0:3]`` is p_hat.
        c: Coefficients from :func:`coefficients`.
        gyro: Body rates, rad/s, (N, 3).
        tgeom, force: :func:`geometry_terms` of the thrust commands and the servo angles the
            allocation used, (N, 3).
        d: Dither [d1, d1, d2], N, (N, 3).
        active: (N,) whether the integrators run (dithering); the filters always run.
        dw_ext: Angular acceleration from an offline differentiator, (N, 3), used instead of the
            causal one when ``c[C_EXTDW]`` is set (else ignored; may be (1, 3)).
        phat_out: (ceil(N / stride), 3) trace of p_hat, every ``stride``-th sample.
        gamma_out, v_out, dt_out: Traces of Gamma, V and Delta T like ``phat_out``, or (0, 3)
            arrays to skip them.
    """
    n = gyro.shape[0]
    internals = gamma_out.shape[0] > 0
    px, py, pz = s[S_PHAT], s[S_PHAT + 1], s[S_PHAT + 2]
    g0p, g1p, g2p = s[S_PREV], s[S_PREV + 1], s[S_PREV + 2]
    w0, w1, w2 = s[S_DW], s[S_DW + 1], s[S_DW + 2]
    tf0, tf1, tf2 = s[S_TBAR], s[S_TBAR + 1], s[S_TBAR + 2]
    za0, zb0 = s[S_BPF], s[S_BPF + 1]
    za1, zb1 = s[S_BPF + 2], s[S_BPF + 3]
    za2, zb2 = s[S_BPF + 4], s[S_BPF + 5]
    v0, v1, v2 = s[S_V], s[S_V + 1], s[S_V + 2]
    gm0, gm1, gm2 = s[S_GAMMA], s[S_GAMMA + 1], s[S_GAMMA + 2]
    d0, d1, d2 = s[S_DT], s[S_DT + 1], s[S_DT + 2]
    init = s[S_INIT]
    dt = c[C_DT]
    alpha = c[C_ALPHA]
    jx, jy, jz = c[C_JHAT], c[C_JHAT + 1], c[C_JHAT + 2]
    bb0, bb1, bb2 = c[C_B0], c[C_B0 + 1], c[C_B0 + 2]
    aa0, aa1, aa2 = c[C_A1], c[C_A1 + 1], c[C_A1 + 2]
    ab0, ab1, ab2 = c[C_A2], c[C_A2 + 1], c[C_A2 + 2]
    be0, be1, be2 = c[C_BETA], c[C_BETA + 1], c[C_BETA + 2]
    inv_dt = 1.0 / dt
    k0g, k1g, k2g = c[C_GAIN] * dt, c[C_GAIN + 1] * dt, c[C_GAIN + 2] * dt
    k3pos = c[C_K3] > 0.0
    ext = c[C_EXTDW] != 0.0
    j = 0
    for k in range(n):
        f0 = force[k, 0]
        f1 = force[k, 1]
        f2 = force[k, 2]
        # T_bar = T_geom - p_hat x F
        c0, c1, c2 = _cross(px, py, pz, f0, f1, f2)
        tb0 = tgeom[k, 0] - c0
        tb1 = tgeom[k, 1] - c1
        tb2 = tgeom[k, 2] - c2
        gx = gyro[k, 0]
        gy = gyro[k, 1]
        gz = gyro[k, 2]
        if init == 0.0:
            g0p, g1p, g2p = gx, gy, gz
            tf0, tf1, tf2 = tb0, tb1, tb2
            init = 1.0
        if ext:
            r0, r1, r2 = dw_ext[k, 0], dw_ext[k, 1], dw_ext[k, 2]
        else:
            r0 = (gx - g0p) * inv_dt
            r1 = (gy - g1p) * inv_dt
            r2 = (gz - g2p) * inv_dt
        g0p, g1p, g2p = gx, gy, gz
        w0 = _lowpass(w0, r0, alpha)
        w1 = _lowpass(w1, r1, alpha)
        w2 = _lowpass(w2, r2, alpha)
        tf0 = _lowpass(tf0, tb0, alpha)
        tf1 = _lowpass(tf1, tb1, alpha)
        tf2 = _lowpass(tf2, tb2, alpha)
        d0 = jx * w0 - tf0
        d1 = jy * w1 - tf1
        d2 = jz * w2 - tf2
        # K (Eq. 15), band-pass, demodulation, low-pass.
        y0, za0, zb0 = _bandpass(d1, bb0, aa0, ab0, za0, zb0)
        y1, za1, zb1 = _bandpass(-d0, bb1, aa1, ab1, za1, zb1)
        y2, za2, zb2 = _bandpass(d0 if k3pos else -d1, bb2, aa2, ab2, za2, zb2)
        gm0 = y0 * d[k, 2]
        gm1 = y1 * d[k, 2]
        gm2 = y2 * d[k, 0]
        v0 = _lowpass(v0, gm0, be0)
        v1 = _lowpass(v1, gm1, be1)
        v2 = _lowpass(v2, gm2, be2)
        if active[k]:
            px += k0g * v0
            py += k1g * v1
            pz += k2g * v2
        if k % stride == 0:
            phat_out[j, 0] = px
            phat_out[j, 1] = py
            phat_out[j, 2] = pz
            if internals:
                gamma_out[j, 0] = gm0
                gamma_out[j, 1] = gm1
                gamma_out[j, 2] = gm2
                v_out[j, 0] = v0
                v_out[j, 1] = v1
                v_out[j, 2] = v2
                dt_out[j, 0] = d0
                dt_out[j, 1] = d1
                dt_out[j, 2] = d2
            j += 1
    s[S_PHAT], s[S_PHAT + 1], s[S_PHAT + 2] = px, py, pz
    s[S_PREV], s[S_PREV + 1], s[S_PREV + 2] = g0p, g1p, g2p
    s[S_DW], s[S_DW + 1], s[S_DW + 2] = w0, w1, w2
    s[S_TBAR], s[S_TBAR + 1], s[S_TBAR + 2] = tf0, tf1, tf2
    s[S_BPF], s[S_BPF + 1] = za0, zb0
    s[S_BPF + 2], s[S_BPF + 3] = za1, zb1
    s[S_BPF + 4], s[S_BPF + 5] = za2, zb2
    s[S_V], s[S_V + 1], s[S_V + 2] = v0, v1, v2
    s[S_GAMMA], s[S_GAMMA + 1], s[S_GAMMA + 2] = gm0, gm1, gm2
    s[S_DT], s[S_DT + 1], s[S_DT + 2] = d0, d1, d2
    s[S_INIT] = init

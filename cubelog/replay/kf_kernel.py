"""Compiled kernels of the Kalman-filter CoM estimators (numba, plain arrays in and out).

- :func:`lowpass_measurements`: the ESC's causal differentiator and its 30 Hz first-order
  low-pass, applied to the gyro (or to an external angular acceleration), to T_geom and to F, so
  that every term of the measurement keeps the same phase.
- :func:`kf_run`: the 3-state linear Kalman filter of the CoM (random walk, H = [F]x), hand
  unrolled on scalars (no array temporaries, no allocation per step). It computes what filterpy's
  ``KalmanFilter`` computes (predict with F = I, update with the Joseph form), to round-off.
- :func:`lkf_run`: a general linear Kalman filter with a 3-row measurement (explicit 3x3
  inverse of S, loops over the state), used by the augmented filter of :mod:`cubelog.replay.ekf`:
  state [p_c, diag(J), b], H = [-[F]x, diag(dw), -I], measurement T_geom.
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt

from cubelog.jit import njit

FloatArray = npt.NDArray[np.float64]


@njit(cache=True, inline="always")
def _lowpass(state: float, x: float, gain: float) -> float:
    """One step of a first-order low-pass: state + gain (x - state).

    The same as :func:`cubelog.model.esc._lowpass`, kept here: numba's cache does not notice an
    edit to a function a cached kernel calls from another module.
    """
    return state + gain * (x - state)


@njit(cache=True)
def lowpass_measurements(
    gyro: FloatArray,
    tgeom: FloatArray,
    force: FloatArray,
    dw_ext: FloatArray,
    use_ext: bool,
    alpha: float,
    dt: float,
    dw_out: FloatArray,
    tgeom_out: FloatArray,
    force_out: FloatArray,
) -> None:
    """Low-passed angular acceleration, T_geom and F, as in the ESC (:mod:`cubelog.model.esc`).

    raw_k = (w_k - w_{k-1}) / dt (or ``dw_ext[k]``); every signal passes
    s += alpha (raw - s). The differentiator starts at 0 with w_{-1} = w_0; T_geom and F start
    at their first value.

    Args:
        gyro: (N, 3) body rates, rad/s.
        tgeom: (N, 3) torque of the actuators about the body origin, N m.
        force: (N, 3) net actuator force, N.
        dw_ext: (N, 3) external angular acceleration, rad/s^2 (read only when ``use_ext``).
        use_ext: Use ``dw_ext`` instead of differencing the gyro.
        alpha: Low-pass gain, 1 - exp(-2 pi f_c dt).
        dt: Sample period, s.
        dw_out, tgeom_out, force_out: (N, 3) outputs.
    """
    n = gyro.shape[0]
    if n == 0:
        return
    p0 = gyro[0, 0]
    p1 = gyro[0, 1]
    p2 = gyro[0, 2]
    d0 = 0.0
    d1 = 0.0
    d2 = 0.0
    t0 = tgeom[0, 0]
    t1 = tgeom[0, 1]
    t2 = tgeom[0, 2]
    f0 = force[0, 0]
    f1 = force[0, 1]
    f2 = force[0, 2]
    for k in range(n):
        if use_ext:
            r0 = dw_ext[k, 0]
            r1 = dw_ext[k, 1]
            r2 = dw_ext[k, 2]
        else:
            r0 = (gyro[k, 0] - p0) / dt
            r1 = (gyro[k, 1] - p1) / dt
            r2 = (gyro[k, 2] - p2) / dt
        p0 = gyro[k, 0]
        p1 = gyro[k, 1]
        p2 = gyro[k, 2]
        d0 = _lowpass(d0, r0, alpha)
        d1 = _lowpass(d1, r1, alpha)
        d2 = _lowpass(d2, r2, alpha)
        t0 = _lowpass(t0, tgeom[k, 0], alpha)
        t1 = _lowpass(t1, tgeom[k, 1], alpha)
        t2 = _lowpass(t2, tgeom[k, 2], alpha)
        f0 = _lowpass(f0, force[k, 0], alpha)
        f1 = _lowpass(f1, force[k, 1], alpha)
        f2 = _lowpass(f2, force[k, 2], alpha)
        dw_out[k, 0] = d0
        dw_out[k, 1] = d1
        dw_out[k, 2] = d2
        tgeom_out[k, 0] = t0
        tgeom_out[k, 1] = t1
        tgeom_out[k, 2] = t2
        force_out[k, 0] = f0
        force_out[k, 1] = f1
        force_out[k, 2] = f2


@njit(cache=True)
def kf_run(
    x: FloatArray,
    p: FloatArray,
    q: FloatArray,
    r: FloatArray,
    force: FloatArray,
    y: FloatArray,
    stride: int,
    com_out: FloatArray,
    sigma_out: FloatArray,
    innov_out: FloatArray,
) -> None:
    """The 3-state CoM Kalman filter over N samples, hand unrolled.

    Why unrolled, not helpers: every line computes a different entry of a 3x3 product with the
    skew matrix [F]x, using the symmetry of P and S to skip the mirrored half (6 of 9 entries of
    P, S and S^-1). A helper that numba inlines would take and return 9-tuples per product, and
    the symmetric ones would need their own variants, so it would not make the kernel shorter;
    a helper on (3, 3) arrays would allocate or store through memory at every sample, which the
    kernel avoids by design. :func:`lkf_run` is the general (array) form of the same filter.

    Per sample: predict P += diag(q) (random walk, x unchanged); H = [F]x (so H p = F x p);
    e = y - H x; S = H P H' + diag(r); K = P H' S^-1; x += K e;
    P = (I - K H) P (I - K H)' + K diag(r) K' (Joseph form, as filterpy). P is kept symmetric.

    Args:
        x: (3,) initial estimate, m; updated in place to the final one.
        p: (3, 3) initial covariance, m^2; updated in place to the final one.
        q: (3,) process noise variance per step, m^2.
        r: (3,) measurement noise variance, (N m)^2.
        force: (N, 3) H's force F, N.
        y: (N, 3) measurements J_hat dw - T_geom, N m.
        stride: Write every ``stride``-th sample into the outputs.
        com_out, sigma_out, innov_out: (ceil(N / stride), 3): posterior estimate, sqrt(diag P)
            and innovation e (before the update).
    """
    n = force.shape[0]
    x0 = x[0]
    x1 = x[1]
    x2 = x[2]
    p00 = p[0, 0]
    p01 = 0.5 * (p[0, 1] + p[1, 0])
    p02 = 0.5 * (p[0, 2] + p[2, 0])
    p11 = p[1, 1]
    p12 = 0.5 * (p[1, 2] + p[2, 1])
    p22 = p[2, 2]
    q0 = q[0]
    q1 = q[1]
    q2 = q[2]
    r0 = r[0]
    r1 = r[1]
    r2 = r[2]
    j = 0
    for k in range(n):
        f0 = force[k, 0]
        f1 = force[k, 1]
        f2 = force[k, 2]
        # predict
        p00 += q0
        p11 += q1
        p22 += q2
        # H rows: h0 = (0, -f2, f1), h1 = (f2, 0, -f0), h2 = (-f1, f0, 0)
        e0 = y[k, 0] - (-f2 * x1 + f1 * x2)
        e1 = y[k, 1] - (f2 * x0 - f0 * x2)
        e2 = y[k, 2] - (-f1 * x0 + f0 * x1)
        # M = P H'
        m00 = -p01 * f2 + p02 * f1
        m01 = p00 * f2 - p02 * f0
        m02 = -p00 * f1 + p01 * f0
        m10 = -p11 * f2 + p12 * f1
        m11 = p01 * f2 - p12 * f0
        m12 = -p01 * f1 + p11 * f0
        m20 = -p12 * f2 + p22 * f1
        m21 = p02 * f2 - p22 * f0
        m22 = -p02 * f1 + p12 * f0
        # S = H M + R (symmetric)
        s00 = -f2 * m10 + f1 * m20 + r0
        s01 = -f2 * m11 + f1 * m21
        s02 = -f2 * m12 + f1 * m22
        s11 = f2 * m01 - f0 * m21 + r1
        s12 = f2 * m02 - f0 * m22
        s22 = -f1 * m02 + f0 * m12 + r2
        # S^-1 by the adjugate
        c00 = s11 * s22 - s12 * s12
        c01 = s02 * s12 - s01 * s22
        c02 = s01 * s12 - s02 * s11
        c11 = s00 * s22 - s02 * s02
        c12 = s01 * s02 - s00 * s12
        c22 = s00 * s11 - s01 * s01
        inv_det = 1.0 / (s00 * c00 + s01 * c01 + s02 * c02)
        c00 *= inv_det
        c01 *= inv_det
        c02 *= inv_det
        c11 *= inv_det
        c12 *= inv_det
        c22 *= inv_det
        # K = M S^-1
        k00 = m00 * c00 + m01 * c01 + m02 * c02
        k01 = m00 * c01 + m01 * c11 + m02 * c12
        k02 = m00 * c02 + m01 * c12 + m02 * c22
        k10 = m10 * c00 + m11 * c01 + m12 * c02
        k11 = m10 * c01 + m11 * c11 + m12 * c12
        k12 = m10 * c02 + m11 * c12 + m12 * c22
        k20 = m20 * c00 + m21 * c01 + m22 * c02
        k21 = m20 * c01 + m21 * c11 + m22 * c12
        k22 = m20 * c02 + m21 * c12 + m22 * c22
        x0 += k00 * e0 + k01 * e1 + k02 * e2
        x1 += k10 * e0 + k11 * e1 + k12 * e2
        x2 += k20 * e0 + k21 * e1 + k22 * e2
        # A = I - K H; K H column j = K * H[:, j]; H columns: (0, f2, -f1), (-f2, 0, f0),
        # (f1, -f0, 0)
        a00 = 1.0 - (k01 * f2 - k02 * f1)
        a01 = -(-k00 * f2 + k02 * f0)
        a02 = -(k00 * f1 - k01 * f0)
        a10 = -(k11 * f2 - k12 * f1)
        a11 = 1.0 - (-k10 * f2 + k12 * f0)
        a12 = -(k10 * f1 - k11 * f0)
        a20 = -(k21 * f2 - k22 * f1)
        a21 = -(-k20 * f2 + k22 * f0)
        a22 = 1.0 - (k20 * f1 - k21 * f0)
        # B = A P
        b00 = a00 * p00 + a01 * p01 + a02 * p02
        b01 = a00 * p01 + a01 * p11 + a02 * p12
        b02 = a00 * p02 + a01 * p12 + a02 * p22
        b10 = a10 * p00 + a11 * p01 + a12 * p02
        b11 = a10 * p01 + a11 * p11 + a12 * p12
        b12 = a10 * p02 + a11 * p12 + a12 * p22
        b20 = a20 * p00 + a21 * p01 + a22 * p02
        b21 = a20 * p01 + a21 * p11 + a22 * p12
        b22 = a20 * p02 + a21 * p12 + a22 * p22
        # P = B A' + K R K'
        p00 = b00 * a00 + b01 * a01 + b02 * a02 + (k00 * k00 * r0 + k01 * k01 * r1 + k02 * k02 * r2)
        p01 = b00 * a10 + b01 * a11 + b02 * a12 + (k00 * k10 * r0 + k01 * k11 * r1 + k02 * k12 * r2)
        p02 = b00 * a20 + b01 * a21 + b02 * a22 + (k00 * k20 * r0 + k01 * k21 * r1 + k02 * k22 * r2)
        p11 = b10 * a10 + b11 * a11 + b12 * a12 + (k10 * k10 * r0 + k11 * k11 * r1 + k12 * k12 * r2)
        p12 = b10 * a20 + b11 * a21 + b12 * a22 + (k10 * k20 * r0 + k11 * k21 * r1 + k12 * k22 * r2)
        p22 = b20 * a20 + b21 * a21 + b22 * a22 + (k20 * k20 * r0 + k21 * k21 * r1 + k22 * k22 * r2)
        if k % stride == 0:
            com_out[j, 0] = x0
            com_out[j, 1] = x1
            com_out[j, 2] = x2
            sigma_out[j, 0] = np.sqrt(p00)
            sigma_out[j, 1] = np.sqrt(p11)
            sigma_out[j, 2] = np.sqrt(p22)
            innov_out[j, 0] = e0
            innov_out[j, 1] = e1
            innov_out[j, 2] = e2
            j += 1
    x[0] = x0
    x[1] = x1
    x[2] = x2
    p[0, 0] = p00
    p[0, 1] = p01
    p[1, 0] = p01
    p[0, 2] = p02
    p[2, 0] = p02
    p[1, 1] = p11
    p[1, 2] = p12
    p[2, 1] = p12
    p[2, 2] = p22


@njit(cache=True)
def augmented_h(dw: FloatArray, force: FloatArray, h: FloatArray) -> None:
    """H (3, 9) of the augmented state [p_c, diag(J), b] for one sample, into ``h``.

    h(x) = diag(J) dw - F x p_c - b, so H = [-[F]x, diag(dw), -I].

    Args:
        dw: (3,) angular acceleration, rad/s^2.
        force: (3,) net actuator force, N.
        h: (3, 9) output.
    """
    f0 = force[0]
    f1 = force[1]
    f2 = force[2]
    for i in range(3):
        for c in range(9):
            h[i, c] = 0.0
    # -[F]x
    h[0, 1] = f2
    h[0, 2] = -f1
    h[1, 0] = -f2
    h[1, 2] = f0
    h[2, 0] = f1
    h[2, 1] = -f0
    for i in range(3):
        h[i, 3 + i] = dw[i]
        h[i, 6 + i] = -1.0


@njit(cache=True)
def lkf_run(
    x: FloatArray,
    p: FloatArray,
    q: FloatArray,
    r: FloatArray,
    dw: FloatArray,
    force: FloatArray,
    z: FloatArray,
    stride: int,
    x_out: FloatArray,
    sigma_out: FloatArray,
    innov_out: FloatArray,
) -> None:
    """The augmented linear Kalman filter (n states, 3 measurements) over N samples.

    Per sample: P += diag(q); H from :func:`augmented_h`; e = z - H x; S = H P H' + diag(r);
    K = P H' S^-1 (adjugate inverse); x += K e; P = (I - K H) P (I - K H)' + K diag(r) K'.
    Scratch arrays are allocated once, before the loop.

    Args:
        x: (n,) initial state; updated in place.
        p: (n, n) initial covariance; updated in place.
        q: (n,) process noise variance per step.
        r: (3,) measurement noise variance, (N m)^2.
        dw: (N, 3) angular acceleration regressor, rad/s^2.
        force: (N, 3) force regressor, N.
        z: (N, 3) measurement (T_geom), N m.
        stride: Write every ``stride``-th sample into the outputs.
        x_out, sigma_out: (ceil(N / stride), n) posterior state and sqrt(diag P).
        innov_out: (ceil(N / stride), 3) innovation before the update.
    """
    n = x.shape[0]
    ns = z.shape[0]
    h = np.zeros((3, n))
    pht = np.zeros((n, 3))
    kg = np.zeros((n, 3))
    a = np.zeros((n, n))
    b = np.zeros((n, n))
    s = np.zeros((3, 3))
    si = np.zeros((3, 3))
    e = np.zeros(3)
    j = 0
    for k in range(ns):
        for i in range(n):
            p[i, i] += q[i]
        augmented_h(dw[k], force[k], h)
        for i in range(3):
            acc = 0.0
            for c in range(n):
                acc += h[i, c] * x[c]
            e[i] = z[k, i] - acc
        for i in range(n):
            for m in range(3):
                acc = 0.0
                for c in range(n):
                    acc += p[i, c] * h[m, c]
                pht[i, m] = acc
        for i in range(3):
            for m in range(3):
                acc = 0.0
                for c in range(n):
                    acc += h[i, c] * pht[c, m]
                s[i, m] = acc
            s[i, i] += r[i]
        c00 = s[1, 1] * s[2, 2] - s[1, 2] * s[2, 1]
        c01 = s[0, 2] * s[2, 1] - s[0, 1] * s[2, 2]
        c02 = s[0, 1] * s[1, 2] - s[0, 2] * s[1, 1]
        c10 = s[1, 2] * s[2, 0] - s[1, 0] * s[2, 2]
        c11 = s[0, 0] * s[2, 2] - s[0, 2] * s[2, 0]
        c12 = s[0, 2] * s[1, 0] - s[0, 0] * s[1, 2]
        c20 = s[1, 0] * s[2, 1] - s[1, 1] * s[2, 0]
        c21 = s[0, 1] * s[2, 0] - s[0, 0] * s[2, 1]
        c22 = s[0, 0] * s[1, 1] - s[0, 1] * s[1, 0]
        inv_det = 1.0 / (s[0, 0] * c00 + s[0, 1] * c10 + s[0, 2] * c20)
        si[0, 0] = c00 * inv_det
        si[0, 1] = c01 * inv_det
        si[0, 2] = c02 * inv_det
        si[1, 0] = c10 * inv_det
        si[1, 1] = c11 * inv_det
        si[1, 2] = c12 * inv_det
        si[2, 0] = c20 * inv_det
        si[2, 1] = c21 * inv_det
        si[2, 2] = c22 * inv_det
        for i in range(n):
            for m in range(3):
                kg[i, m] = pht[i, 0] * si[0, m] + pht[i, 1] * si[1, m] + pht[i, 2] * si[2, m]
            x[i] += kg[i, 0] * e[0] + kg[i, 1] * e[1] + kg[i, 2] * e[2]
        # A = I - K H
        for i in range(n):
            for c in range(n):
                a[i, c] = -(kg[i, 0] * h[0, c] + kg[i, 1] * h[1, c] + kg[i, 2] * h[2, c])
            a[i, i] += 1.0
        # B = A P
        for i in range(n):
            for c in range(n):
                acc = 0.0
                for m in range(n):
                    acc += a[i, m] * p[m, c]
                b[i, c] = acc
        # P = B A' + K R K' (upper triangle, mirrored)
        for i in range(n):
            for c in range(i, n):
                acc = 0.0
                for m in range(n):
                    acc += b[i, m] * a[c, m]
                acc += kg[i, 0] * kg[c, 0] * r[0] + kg[i, 1] * kg[c, 1] * r[1]
                acc += kg[i, 2] * kg[c, 2] * r[2]
                p[i, c] = acc
                p[c, i] = acc
        if k % stride == 0:
            for i in range(n):
                x_out[j, i] = x[i]
                sigma_out[j, i] = np.sqrt(p[i, i])
            for i in range(3):
                innov_out[j, i] = e[i]
            j += 1

"""Compiled pass of the identification estimator: lagged per-thruster force and moment regressors.

One pass over the 1 kHz actuator data: each thrust command goes through the rotor lag
(first order, exact discretisation ``alpha = 1 - exp(-dt / tau)``), is multiplied by its
thruster's direction u_i(theta) and moment M_i(theta) = r_i x u_i + s_i xi u_i (the per-thruster
columns of :func:`cubelog.model.esc.geometry_terms`, written out), and the products are averaged
over blocks of ``dec`` samples (the decimation to the identification rate). The Python side
(:mod:`cubelog.replay.ident`) filters, differentiates and solves.
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt

from cubelog.jit import njit

FloatArray = npt.NDArray[np.float64]


@njit(cache=True)
def thruster_regressors(
    thrust: FloatArray,
    servo: FloatArray,
    geo: FloatArray,
    alpha: float,
    dec: int,
    force_out: FloatArray,
    moment_out: FloatArray,
    dforce_out: FloatArray,
    dmoment_out: FloatArray,
) -> None:
    """Block means of u_i F_i and M_i F_i for the lagged thrust F_i, and of their derivatives
    with respect to each servo angle (for a servo zero offset).

    Args:
        thrust: (N, 4) thrust commands, N.
        servo: (N, 2) servo angles, rad.
        geo: ``[r, l, xi]``.
        alpha: Rotor-lag filter gain per sample (1: no lag).
        dec: Samples per block.
        force_out: (N // dec, 4, 3) output, N.
        moment_out: (N // dec, 4, 3) output, N m (about the body origin).
        dforce_out: (N // dec, 2, 3) output: d/d theta_j of sum_i u_i F_i, N/rad.
        dmoment_out: (N // dec, 2, 3) output: d/d theta_j of sum_i M_i F_i, N m/rad.
    """
    r = geo[0]
    l = geo[1]
    xi = geo[2]
    nd = force_out.shape[0]
    f = np.empty(4)
    for i in range(4):
        f[i] = thrust[0, i]
    inv = 1.0 / dec
    for b in range(nd):
        acc_f = np.zeros((4, 3))
        acc_m = np.zeros((4, 3))
        acc_df = np.zeros((2, 3))
        acc_dm = np.zeros((2, 3))
        for k in range(b * dec, (b + 1) * dec):
            for i in range(4):
                f[i] += alpha * (thrust[k, i] - f[i])
            s1 = np.sin(servo[k, 0])
            c1 = np.cos(servo[k, 0])
            s2 = np.sin(servo[k, 1])
            c2 = np.cos(servo[k, 1])
            # directions: thrusters 1, 3 [0, s1, -c1]; thrusters 2, 4 [-s2, 0, -c2]
            for i in (0, 2):
                acc_f[i, 1] += s1 * f[i]
                acc_f[i, 2] -= c1 * f[i]
            for i in (1, 3):
                acc_f[i, 0] -= s2 * f[i]
                acc_f[i, 2] -= c2 * f[i]
            acc_m[0, 0] += -l * s1 * f[0]
            acc_m[0, 1] += (r * c1 + xi * s1) * f[0]
            acc_m[0, 2] += (r * s1 - xi * c1) * f[0]
            acc_m[1, 0] += (r * c2 + xi * s2) * f[1]
            acc_m[1, 1] += l * s2 * f[1]
            acc_m[1, 2] += (-r * s2 + xi * c2) * f[1]
            acc_m[2, 0] += -l * s1 * f[2]
            acc_m[2, 1] += (-r * c1 + xi * s1) * f[2]
            acc_m[2, 2] += (-r * s1 - xi * c1) * f[2]
            acc_m[3, 0] += (-r * c2 + xi * s2) * f[3]
            acc_m[3, 1] += l * s2 * f[3]
            acc_m[3, 2] += (r * s2 + xi * c2) * f[3]
            f13 = f[0] + f[2]
            f24 = f[1] + f[3]
            acc_df[0, 1] += c1 * f13
            acc_df[0, 2] += s1 * f13
            acc_df[1, 0] -= c2 * f24
            acc_df[1, 2] += s2 * f24
            acc_dm[0, 0] += -l * c1 * f13
            acc_dm[0, 1] += (-r * s1 + xi * c1) * f[0] + (r * s1 + xi * c1) * f[2]
            acc_dm[0, 2] += (r * c1 + xi * s1) * f[0] + (-r * c1 + xi * s1) * f[2]
            acc_dm[1, 0] += (-r * s2 + xi * c2) * f[1] + (r * s2 + xi * c2) * f[3]
            acc_dm[1, 1] += l * c2 * f24
            acc_dm[1, 2] += (-r * c2 - xi * s2) * f[1] + (r * c2 - xi * s2) * f[3]
        for i in range(4):
            for j in range(3):
                force_out[b, i, j] = acc_f[i, j] * inv
                moment_out[b, i, j] = acc_m[i, j] * inv
        for i in range(2):
            for j in range(3):
                dforce_out[b, i, j] = acc_df[i, j] * inv
                dmoment_out[b, i, j] = acc_dm[i, j] * inv


@njit(cache=True)
def blocked_normal_equations(
    phi: FloatArray, y: FloatArray, w: FloatArray, block: int, a_out: FloatArray, b_out: FloatArray
) -> float:
    """Per-block A = sum Phi' W Phi, b = sum Phi' W y, and the total y' W y.

    Args:
        phi: (n, m, p) regressors (m equations per row: 3, or 6 for both balances).
        y: (n, m) measurements.
        w: (m,) weights per equation.
        block: Rows per block.
        a_out: (ceil(n / block), p, p) output.
        b_out: (ceil(n / block), p) output.

    Returns:
        sum over rows of y' W y (for the weighted residual sum of squares).
    """
    n = phi.shape[0]
    m = phi.shape[1]
    p = phi.shape[2]
    a_out[:] = 0.0
    b_out[:] = 0.0
    yy = 0.0
    for k in range(n):
        bk = k // block
        for l in range(m):
            wl = w[l]
            yl = y[k, l]
            yy += wl * yl * yl
            for i in range(p):
                pi = phi[k, l, i]
                if pi == 0.0:
                    continue
                wpi = wl * pi
                b_out[bk, i] += wpi * yl
                for j in range(i, p):
                    a_out[bk, i, j] += wpi * phi[k, l, j]
    for bk in range(a_out.shape[0]):
        for i in range(p):
            for j in range(i + 1, p):
                a_out[bk, j, i] = a_out[bk, i, j]
    return yy


@njit(cache=True)
def _biquad_pass(x: FloatArray, c: FloatArray, zi: FloatArray, out: FloatArray) -> None:
    """One direct-form-II-transposed biquad pass over ``x`` (1-D), started at steady state for
    ``x[0]`` (``zi`` is the steady state for a unit input)."""
    b0, b1, b2, a1, a2 = c[0], c[1], c[2], c[3], c[4]
    z1 = zi[0] * x[0]
    z2 = zi[1] * x[0]
    for k in range(x.shape[0]):
        xk = x[k]
        yk = b0 * xk + z1
        z1 = b1 * xk - a1 * yk + z2
        z2 = b2 * xk - a2 * yk
        out[k] = yk


@njit(cache=True)
def filtfilt_rows(x: FloatArray, c: FloatArray, zi: FloatArray, padlen: int) -> FloatArray:
    """Zero-phase (forward-backward) biquad filter of each row of ``x`` ((channels, n)), with
    odd extension by ``padlen`` samples at both ends, as ``scipy.signal.sosfiltfilt``."""
    ch, n = x.shape
    m = n + 2 * padlen
    ext = np.empty(m)
    fwd = np.empty(m)
    bwd = np.empty(m)
    out = np.empty((ch, n))
    for r in range(ch):
        for k in range(padlen):
            ext[k] = 2.0 * x[r, 0] - x[r, padlen - k]
            ext[m - 1 - k] = 2.0 * x[r, n - 1] - x[r, n - 1 - padlen + k]
        for k in range(n):
            ext[padlen + k] = x[r, k]
        _biquad_pass(ext, c, zi, fwd)
        for k in range(m):
            ext[k] = fwd[m - 1 - k]
        _biquad_pass(ext, c, zi, bwd)
        for k in range(n):
            out[r, k] = bwd[m - 1 - padlen - k]
    return out


@njit(cache=True, inline="always")
def _torque_columns(
    phi: FloatArray,
    k: int,
    r0: int,
    f0: float,
    f1: float,
    f2: float,
    dgyro: FloatArray,
    dmoment: FloatArray,
) -> None:
    """The torque balance's regressors of row ``k`` into equations ``r0 .. r0 + 2`` of ``phi``:
    p x F (F = (f0, f1, f2)), J diag, products, the torque bias and the servo offsets."""
    ns = dmoment.shape[1]
    phi[k, r0, 1] = f2
    phi[k, r0, 2] = -f1
    phi[k, r0 + 1, 0] = -f2
    phi[k, r0 + 1, 2] = f0
    phi[k, r0 + 2, 0] = f1
    phi[k, r0 + 2, 1] = -f0
    dw0, dw1, dw2 = dgyro[k, 0], dgyro[k, 1], dgyro[k, 2]
    phi[k, r0, 3] = dw0
    phi[k, r0 + 1, 4] = dw1
    phi[k, r0 + 2, 5] = dw2
    phi[k, r0, 6] = dw1
    phi[k, r0, 7] = dw2
    phi[k, r0 + 1, 6] = dw0
    phi[k, r0 + 1, 8] = dw2
    phi[k, r0 + 2, 7] = dw0
    phi[k, r0 + 2, 8] = dw1
    for j in range(3):
        phi[k, r0 + j, 9 + j] = -1.0
        for i in range(ns):
            phi[k, r0 + j, 12 + i] = -dmoment[k, i, j]


@njit(cache=True)
def torque_rows(
    force: FloatArray,
    moment: FloatArray,
    dforce: FloatArray,
    dmoment: FloatArray,
    gyro: FloatArray,
    dgyro: FloatArray,
    q: FloatArray,
    j_hat: FloatArray,
    phi: FloatArray,
    y: FloatArray,
) -> None:
    """The torque-balance regressors of :func:`cubelog.replay.ident.torque_design`, compiled.

    ``phi`` (n, 3, 12 + S) is filled in full, ``y`` (n, 3) too; ``q`` = the N thrust gains,
    then the S servo offsets (N = ``force.shape[1]``, S = ``dforce.shape[1]``; the cube: 4, 2).
    """
    n = force.shape[0]
    nt = force.shape[1]
    ns = dforce.shape[1]
    phi[:] = 0.0
    f = np.empty(3)
    mv = np.empty(3)
    for k in range(n):
        for j in range(3):
            a = 0.0
            b = 0.0
            for i in range(nt):
                a += force[k, i, j] * q[i]
                b += moment[k, i, j] * q[i]
            for i in range(ns):
                a += dforce[k, i, j] * q[nt + i]
                b += dmoment[k, i, j] * q[nt + i]
            f[j] = a
            mv[j] = b
        _torque_columns(phi, k, 0, f[0], f[1], f[2], dgyro, dmoment)
        w0, w1, w2 = gyro[k, 0], gyro[k, 1], gyro[k, 2]
        h0, h1, h2 = w0 * j_hat[0], w1 * j_hat[1], w2 * j_hat[2]
        y[k, 0] = mv[0] - (w1 * h2 - w2 * h1)
        y[k, 1] = mv[1] - (w2 * h0 - w0 * h2)
        y[k, 2] = mv[2] - (w0 * h1 - w1 * h0)


@njit(cache=True)
def joint_rows(
    force: FloatArray,
    moment: FloatArray,
    dforce: FloatArray,
    dmoment: FloatArray,
    gyro: FloatArray,
    dgyro: FloatArray,
    accel: FloatArray,
    gains: FloatArray,
    com: FloatArray,
    j_hat: FloatArray,
    mass: float,
    imu: FloatArray,
    parallel: bool,
    phi: FloatArray,
    y: FloatArray,
) -> None:
    """Both balances' regressors of :func:`cubelog.replay.ident_data.joint_design`, compiled.

    ``phi`` (n, 6, 12 + S + G + 3) and ``y`` (n, 6) are filled in full (G = 1 when
    ``parallel``, else N).
    """
    n = force.shape[0]
    nt = force.shape[1]
    ns = dforce.shape[1]
    n2 = 12 + ns
    ng = 1 if parallel else nt
    phi[:] = 0.0
    f0 = np.empty(3)
    lev = np.empty((3, 3))
    for k in range(n):
        for j in range(3):
            a = 0.0
            for i in range(nt):
                a += force[k, i, j] * gains[i]
            f0[j] = a
        # force balance: m (f - A r_imu) = sum s_i f_i + m b_a + dF d - m A p
        w0, w1, w2 = gyro[k, 0], gyro[k, 1], gyro[k, 2]
        d0, d1, d2 = dgyro[k, 0], dgyro[k, 1], dgyro[k, 2]
        ww = w0 * w0 + w1 * w1 + w2 * w2
        lev[0, 0] = w0 * w0 - ww
        lev[0, 1] = -d2 + w0 * w1
        lev[0, 2] = d1 + w0 * w2
        lev[1, 0] = d2 + w1 * w0
        lev[1, 1] = w1 * w1 - ww
        lev[1, 2] = -d0 + w1 * w2
        lev[2, 0] = -d1 + w2 * w0
        lev[2, 1] = d0 + w2 * w1
        lev[2, 2] = w2 * w2 - ww
        for j in range(3):
            ar = 0.0
            for l in range(3):
                phi[k, j, l] = -mass * lev[j, l]
                ar += lev[j, l] * imu[l]
            y[k, j] = mass * (accel[k, j] - ar)
            for s in range(ns):
                phi[k, j, 12 + s] = dforce[k, s, j]
            for i in range(nt):
                c = n2 if parallel else n2 + i
                phi[k, j, c] += force[k, i, j]
            phi[k, j, n2 + ng + j] = mass
        # torque balance: -w x (J_hat w) + p0 x F0 = p x F0 + J dw - b - dM d - sum s_i m_i,
        # m_i = M_i + f_i x p0 (the moment about p0)
        _torque_columns(phi, k, 3, f0[0], f0[1], f0[2], dgyro, dmoment)
        for i in range(nt):
            c = n2 if parallel else n2 + i
            fx, fy, fz = force[k, i, 0], force[k, i, 1], force[k, i, 2]
            phi[k, 3, c] -= moment[k, i, 0] + (fy * com[2] - fz * com[1])
            phi[k, 4, c] -= moment[k, i, 1] + (fz * com[0] - fx * com[2])
            phi[k, 5, c] -= moment[k, i, 2] + (fx * com[1] - fy * com[0])
        h0, h1, h2 = w0 * j_hat[0], w1 * j_hat[1], w2 * j_hat[2]
        y[k, 3] = -(w1 * h2 - w2 * h1) + (com[1] * f0[2] - com[2] * f0[1])
        y[k, 4] = -(w2 * h0 - w0 * h2) + (com[2] * f0[0] - com[0] * f0[2])
        y[k, 5] = -(w0 * h1 - w1 * h0) + (com[0] * f0[1] - com[1] * f0[0])


def warm_kernels() -> None:
    """Load the compiled kernels (from numba's cache) before timing, on tiny arrays."""
    z = np.zeros((1, 4, 3))
    z2 = np.zeros((1, 2, 3))
    thruster_regressors(np.ones((2, 4)), np.zeros((2, 2)), np.ones(3), 1.0, 2, z, z, z2, z2)
    blocked_normal_equations(
        np.zeros((1, 3, 2)), np.zeros((1, 3)), np.ones(3), 1, np.zeros((1, 2, 2)), np.zeros((1, 2))
    )
    filtfilt_rows(np.zeros((1, 8)), np.zeros(5), np.zeros(2), 2)
    torque_rows(
        z,
        z,
        z2,
        z2,
        np.zeros((1, 3)),
        np.zeros((1, 3)),
        np.ones(6),
        np.ones(3),
        np.zeros((1, 3, 14)),
        np.zeros((1, 3)),
    )
    joint_rows(
        z,
        z,
        z2,
        z2,
        np.zeros((1, 3)),
        np.zeros((1, 3)),
        np.zeros((1, 3)),
        np.ones(4),
        np.zeros(3),
        np.ones(3),
        1.0,
        np.zeros(3),
        False,
        np.zeros((1, 6, 21)),
        np.zeros((1, 6)),
    )

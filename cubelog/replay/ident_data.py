"""The identification estimator's data: regressors at the identification rate, and the two
steps' designs (see :mod:`cubelog.replay.ident` for the model).

:class:`Preparer` averages the 1 kHz inputs to about 100 Hz, filters them with one zero-phase
low-pass, differentiates the gyro, finds the airborne rows, and builds the lag-dependent
per-thruster force and moment regressors on demand (compiled: :mod:`cubelog.replay.ident_kernel`),
for a rotor lag, a window of rows and an IMU delay. :func:`gains_design` and
:func:`torque_design` turn them into the two steps' least-squares problems (the force balance
for the gains, the torque balance for the CoM), :func:`joint_design` into one problem over both
balances (the final estimate).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from cubelog.model.geometry import geo_array
from cubelog.model.params import Params
from cubelog.replay.actuators import is_cube, thruster_regressors_vehicle
from cubelog.replay.filters import butter2_lowpass
from cubelog.replay.ident_kernel import (
    filtfilt_rows,
    joint_rows,
    thruster_regressors,
    torque_rows,
)
from cubelog.replay.inputs import ReplayInputs
from cubelog.replay.intervals import BLOCK_S

FloatArray = npt.NDArray[np.float64]

IDENT_RATE_HZ = 100.0
"""Rate the regressors are averaged to."""
LOWPASS_HZ = 8.0
"""Corner of the zero-phase Butterworth low-pass of the fixed-model intervals
(:mod:`cubelog.replay.model_interval`)."""
IDENT_LOWPASS_HZ = 2.0
"""Corner of the identification estimator's low-pass. Above it the gyro's noise, once
differentiated, is an error in the J dw regressor (at 8 Hz it attenuated J on the bench's
noisier gyros, and the joint fit then moved the gains to make up for it), and the loop's
reaction to that noise is correlated with the inputs; below it is where the dither and the
manoeuvres put their information. Chosen on the bench's seed 1 (docs/identification.md); a
faster dither is filtered too, and is better left so than followed by the corner."""
EDGE_S = 1.0
"""Trimmed at each end of the airborne part (the filters' edge transients), s."""
WARMUP_S = 2.0
"""Margin before and after a window of rows, for the lag and low-pass filters to settle, s."""

# Parameter layout of the torque balance (step 2; the joint fit's first 12 + S parameters).
P_COM, P_J, P_JP, P_B = slice(0, 3), slice(3, 6), slice(6, 9), slice(9, 12)
P_SERVO = slice(12, 14)
N2 = 14
# Any vehicle (N thrusters, S servos): the torque balance has 12 + S parameters (the servo
# offsets from 12); the joint problem adds the N thrust gains (one scale for parallel thrusters)
# and three accelerometer biases after them.


def p_servo(n_servos: int) -> slice:
    """The servo offsets' slice of step 2 for ``n_servos`` servos."""
    return slice(12, 12 + n_servos)


@dataclass
class Regressors:
    """The identification data at the identification rate over the usable rows.

    Attributes:
        time_ns: (n,) time of each row (the end of its averaging block).
        force: (n, N, 3) filtered u_i F_i, N (N thrusters; the cube: 4).
        moment: (n, N, 3) filtered M_i F_i, N m.
        dforce, dmoment: (n, S, 3) their derivatives by each servo angle (per radian; S
            servos, the cube: 2).
        gyro: (n, 3) filtered gyro, rad/s.
        dgyro: (n, 3) its derivative, rad/s^2.
        accel: (n, 3) filtered specific force, m/s^2, or None.
        block: Rows per score block (``BLOCK_S``).
    """

    time_ns: npt.NDArray[np.int64]
    force: FloatArray
    moment: FloatArray
    dforce: FloatArray
    dmoment: FloatArray
    gyro: FloatArray
    dgyro: FloatArray
    accel: FloatArray | None
    block: int

    def kernel_arrays(
        self,
    ) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray, FloatArray, FloatArray]:
        """force, moment, dforce, dmoment, gyro and dgyro, contiguous, for the kernels."""
        return (
            self.force,
            self.moment,
            self.dforce,
            self.dmoment,
            np.ascontiguousarray(self.gyro),
            np.ascontiguousarray(self.dgyro),
        )


def _lowpass(x: FloatArray, fs: float, corner_hz: float) -> FloatArray:
    """The zero-phase 2nd-order Butterworth low-pass of each column of ``x`` ((n, channels)),
    as ``scipy.signal.sosfiltfilt`` computes it (compiled: :func:`filtfilt_rows`)."""
    c, zi = butter2_lowpass(min(corner_hz, 0.3 * fs), fs)
    padlen = min(3 * 6, x.shape[0] - 1)
    out = filtfilt_rows(np.ascontiguousarray(x.T, dtype=np.float64), c, zi, padlen)
    return np.ascontiguousarray(out.T)


class Preparer:
    """Averages and filters the inputs once; builds the lag-dependent regressors on demand."""

    def __init__(self, inputs: ReplayInputs, params: Params, corner_hz: float = LOWPASS_HZ) -> None:
        self.inputs = inputs
        self.params = params
        self.geo = geo_array(params.vehicle)
        self.vehicle = None if is_cube(inputs.vehicle, params.vehicle) else inputs.vehicle
        self.nt = inputs.thrust.shape[1]
        self.ns = inputs.servo.shape[1]
        # Parallel thrusts (a standard multirotor): the accelerometer sees only their sum, and a
        # pattern of per-motor gains moves it exactly as the accelerometer's lever arm to the
        # CoM does (both follow the angular acceleration), so step 1 identifies one thrust
        # scale; the motors' ratios are taken as commanded (replay's thrust-ratio caveat).
        self.parallel = self.vehicle is not None and self.vehicle.common_axis() is not None
        self.dec = max(1, round(1.0 / (IDENT_RATE_HZ * inputs.dt)))
        self.fs = 1.0 / (self.dec * inputs.dt)
        self.corner_hz = min(corner_hz, 0.3 * self.fs)
        n = len(inputs) // self.dec
        self.n = n
        cut = n * self.dec
        self.time_ns = np.ascontiguousarray(inputs.time_ns[self.dec - 1 : cut : self.dec])

        def mean(x: FloatArray) -> FloatArray:
            return np.asarray(x[:cut].reshape(n, self.dec, -1).mean(axis=1), dtype=np.float64)

        self.gyro = (
            _lowpass(mean(inputs.gyro), self.fs, self.corner_hz) if n > 8 else mean(inputs.gyro)
        )
        self.dgyro = np.gradient(self.gyro, self.dec * inputs.dt, axis=0) if n > 2 else self.gyro
        acc = inputs.accel
        self.accel = None if acc is None or n <= 8 else _lowpass(mean(acc), self.fs, self.corner_hz)
        self.rows = self._usable_rows()
        self._cache: dict[tuple[float, int, int], tuple[FloatArray, ...]] = {}

    def _usable_rows(self) -> slice:
        """The airborne rows (total thrust at least half the weight), less the filter edges."""
        if self.n < 16:
            return slice(0, 0)
        total = (
            self.inputs.thrust[: self.n * self.dec]
            .reshape(self.n, self.dec, self.nt)
            .sum(axis=(1, 2))
        )
        total = total / self.dec
        weight = self.params.vehicle.mass * self.params.vehicle.g
        up = np.flatnonzero(total >= 0.5 * weight)
        if len(up) == 0:
            return slice(0, 0)
        edge = round(EDGE_S * self.fs)
        lo, hi = int(up[0]) + edge, int(up[-1]) + 1 - edge
        return slice(lo, max(lo, hi))

    def window(self, seconds: float) -> slice:
        """At most ``seconds`` of the usable rows, from the middle of the flight."""
        r = self.rows
        want = round(seconds * self.fs)
        if r.stop - r.start <= want:
            return r
        mid = (r.start + r.stop) // 2
        return slice(mid - want // 2, mid - want // 2 + want)

    def imu(self, delay_s: float, r: slice) -> tuple[FloatArray, FloatArray, FloatArray | None]:
        """Filtered gyro, its derivative and the accelerometer over rows ``r``, for IMU stamps
        that are late by ``delay_s`` against the actuators (the sample stamped t + delay
        was taken at t), linearly interpolated."""
        if delay_s == 0.0:
            acc = None if self.accel is None else self.accel[r]
            return self.gyro[r], self.dgyro[r], acc
        x = np.arange(r.start, r.stop) + delay_s * self.fs
        idx = np.arange(self.n)

        def at(v: FloatArray) -> FloatArray:
            return np.column_stack([np.interp(x, idx, v[:, j]) for j in range(v.shape[1])])

        acc = None if self.accel is None else at(self.accel)
        return at(self.gyro), at(self.dgyro), acc

    def _actuators(
        self, lag_s: float, r: slice
    ) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
        """The filtered actuator regressors over rows ``r`` (computed with a filter margin)."""
        margin = round(WARMUP_S * self.fs)
        lo, hi = max(0, r.start - margin), min(self.n, r.stop + margin)
        nw = hi - lo
        alpha = 1.0 if lag_s <= 0.0 else 1.0 - math.exp(-self.inputs.dt / lag_s)
        raw = slice(lo * self.dec, hi * self.dec)
        nt, ns = self.nt, self.ns
        if self.vehicle is None:  # the cube: the compiled kernel
            fo = np.empty((nw, 4, 3))
            mo = np.empty((nw, 4, 3))
            dfo = np.empty((nw, 2, 3))
            dmo = np.empty((nw, 2, 3))
            thruster_regressors(
                np.ascontiguousarray(self.inputs.thrust[raw]),
                np.ascontiguousarray(self.inputs.servo[raw]),
                self.geo,
                alpha,
                self.dec,
                fo,
                mo,
                dfo,
                dmo,
            )
        else:
            fo, mo, dfo, dmo = thruster_regressors_vehicle(
                self.inputs.thrust[raw], self.inputs.servo[raw], self.vehicle, alpha, self.dec
            )
        a, b = 3 * nt, 3 * ns
        both = _lowpass(
            np.concatenate(
                [fo.reshape(nw, a), mo.reshape(nw, a), dfo.reshape(nw, b), dmo.reshape(nw, b)], 1
            ),
            self.fs,
            self.corner_hz,
        )
        k = slice(r.start - lo, r.stop - lo)
        nk = r.stop - r.start
        return (
            np.ascontiguousarray(both[k, :a].reshape(nk, nt, 3)),
            np.ascontiguousarray(both[k, a : 2 * a].reshape(nk, nt, 3)),
            np.ascontiguousarray(both[k, 2 * a : 2 * a + b].reshape(nk, ns, 3)),
            np.ascontiguousarray(both[k, 2 * a + b : 2 * a + 2 * b].reshape(nk, ns, 3)),
        )

    def regressors(
        self, lag_s: float, rows: slice | None = None, delay_s: float = 0.0
    ) -> Regressors:
        """The regressors for a rotor lag of ``lag_s`` seconds, over ``rows`` (default: all
        usable rows; a window computes only what it needs, with a filter margin)."""
        r = self.rows if rows is None else rows
        key = (lag_s, r.start, r.stop)
        if key not in self._cache:
            if len(self._cache) > 24:
                self._cache.clear()
            self._cache[key] = self._actuators(lag_s, r)
        fo, mo, dfo, dmo = self._cache[key]
        gyro, dgyro, acc = self.imu(delay_s, r)
        return Regressors(
            self.time_ns[r],
            fo,
            mo,
            dfo,
            dmo,
            gyro,
            dgyro,
            acc,
            max(1, round(BLOCK_S * self.fs)),
        )


def cross_rows(v: FloatArray) -> FloatArray:
    """[v]x for every row: (n, 3) -> (n, 3, 3)."""
    h = np.zeros((v.shape[0], 3, 3))
    h[:, 0, 1], h[:, 0, 2] = -v[:, 2], v[:, 1]
    h[:, 1, 0], h[:, 1, 2] = v[:, 2], -v[:, 0]
    h[:, 2, 0], h[:, 2, 1] = -v[:, 1], v[:, 0]
    return h


def gains_design(reg: Regressors, mass: float, lever: FloatArray) -> tuple[FloatArray, FloatArray]:
    """Step 1: Phi (n, 3, N + 3 + S; the cube: 9) and y (n, 3) of
    m (f - a_lever) = sum s_i u_i F_i + m b_a + dF d.

    d are the servos' zero offsets (true tilt = logged angle + d), to first order.

    The accelerometer sits at ``lever`` from the CoM (body, m): it measures the extra
    acceleration dw x r + w x (w x r) = ([dw]x + [w]x [w]x) r, removed from f.
    """
    assert reg.accel is not None
    n, nt = reg.force.shape[0], reg.force.shape[1]
    ns = reg.dforce.shape[1]
    phi = np.zeros((n, 3, nt + 3 + ns))
    phi[:, :, :nt] = np.transpose(reg.force, (0, 2, 1))
    for j in range(3):
        phi[:, j, nt + j] = mass
    phi[:, :, nt + 3 :] = np.transpose(reg.dforce, (0, 2, 1))
    w = cross_rows(reg.gyro)
    a_lever = np.einsum("kij,j->ki", cross_rows(reg.dgyro) + w @ w, lever)
    return phi, mass * (reg.accel - a_lever)


def joint_design(
    reg: Regressors,
    gains: FloatArray,
    com: FloatArray,
    j_hat: FloatArray,
    mass: float,
    imu: FloatArray,
    parallel: bool,
) -> tuple[FloatArray, FloatArray]:
    """Both balances as one least-squares problem: Phi (n, 6, 12 + S + G + 3) and y (n, 6).

    Rows 0-2 are the force balance seen by the accelerometer at ``imu`` (body, m):
    m (f - A r_imu) = sum s_i u_i F_i + m b_a + dF d - m A p, with A = [dw]x + [w]x [w]x, the
    accelerometer's lever-arm acceleration about the CoM p. Rows 3-5 are the torque balance
    (:func:`torque_design`) with the gains moved into the regressors. Its p x F is bilinear
    in the CoM and the gains; one Gauss-Newton step at (p0, s0) makes it linear:
    p x F(s) = p x F(s0) + p0 x F(s) - p0 x F(s0), so a gain's regressor is its thruster's
    moment about p0, (r_i - p0) x u_i F_i. That keeps the torque balance blind, as it is, to a
    common scale of the gains, J and b, which only the accelerometer (the mass) fixes.

    Parameters: step 2's layout (CoM, J diag, products, torque bias, the S servo offsets),
    then G thrust gains (N; one common scale when ``parallel``), then the accelerometer's
    bias (3). The CoM enters both balances: the accelerometer's lever arm and a differential
    thrust gain both follow the angular acceleration, so estimating them one after the other
    leaves the gain's error in the CoM.

    Args:
        reg: The regressors (with an accelerometer).
        gains: (N,) the gains s0 p x F is linearised at.
        com: (3,) the CoM p0 it is linearised at, m.
        j_hat: Model inertia diagonal (the gyroscopic term), kg m^2.
        mass: Vehicle mass, kg.
        imu: Accelerometer position in the body frame, m.
        parallel: One common thrust scale instead of N gains (see :class:`Preparer`).
    """
    assert reg.accel is not None
    n, nt = reg.force.shape[0], reg.force.shape[1]
    ns = reg.dforce.shape[1]
    ng = 1 if parallel else nt
    phi = np.empty((n, 6, 12 + ns + ng + 3))
    y = np.empty((n, 6))
    joint_rows(
        *reg.kernel_arrays(),
        np.ascontiguousarray(reg.accel),
        np.ascontiguousarray(gains, dtype=np.float64),
        np.ascontiguousarray(com, dtype=np.float64),
        np.ascontiguousarray(j_hat, dtype=np.float64),
        float(mass),
        np.ascontiguousarray(imu, dtype=np.float64),
        parallel,
        phi,
        y,
    )
    return phi, y


def torque_design(
    reg: Regressors, q: FloatArray, j_hat: FloatArray
) -> tuple[FloatArray, FloatArray]:
    """Phi (n, 3, 12 + S; the cube: 14) and y (n, 3) of the torque balance (module
    docstring).

    ``q`` holds the N thrust gains and the S servo offsets (applied to
    first order to the moment and the force).
    """
    n = reg.force.shape[0]
    phi = np.empty((n, 3, 12 + reg.dforce.shape[1]))
    y = np.empty((n, 3))
    torque_rows(
        *reg.kernel_arrays(),
        np.ascontiguousarray(q, dtype=np.float64),
        np.ascontiguousarray(j_hat, dtype=np.float64),
        phi,
        y,
    )
    return phi, y

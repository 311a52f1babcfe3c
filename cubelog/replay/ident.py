"""Identification estimator (``ident``): the CoM jointly with the nuisance parameters.

A real vehicle never matches its model: its inertia differs from J_hat, its thrusters from
their commands, a canted rotor adds a torque, the rotors and the IMU lag the commands. Each of
these biases an estimator that takes the model as exact by about a millimetre. This estimator
identifies what the data can separate from two balances over the whole flight (an offline
smoother; the trace is its growing-window solution):

- **The force balance**, seen by the accelerometer: m (f - a_lever) = sum_i s_i u_i(theta) F_i
  + m b_a, with f the specific force, F_i the thrust command through the rotor lag, s_i each
  thruster's gain, b_a the accelerometer bias and a_lever = ([dw]x + [w]x [w]x)(r_imu - p) the
  lever-arm acceleration of an accelerometer at r_imu from the CoM p. The known mass ties the
  gains to newtons; a uniform gain error (or a wrong mass) scales every torque term alike and
  leaves the CoM unchanged.
- **The torque balance** about the body origin: sum_i s_i M_i(theta) F_i - w x (J_hat w) =
  p x F + J dw - b, with F = sum_i s_i u_i F_i, J = diag(J) plus its products (an off-centre
  payload adds them) and b a constant unmodelled torque.

Two linear least-squares steps (the gains from the force balance with the lever arm at the
current CoM, then the CoM, J and b from the torque balance with those gains) find the rotor lag,
the IMU delay, the weights and a starting point. The final estimate is one fit of both balances
together (:func:`cubelog.replay.ident_data.joint_design`), because the CoM is in both:
thrusters 1/3 and 2/4 share a direction, and a differential gain between them moves the
accelerometer as a CoM offset does through the lever arm (both follow the angular acceleration)
and the torque balance as a CoM offset does through p x F. One step after the other converges
to the joint answer only slowly: three rounds of it leave much of the gains' error in the CoM
(``python benchmarks/ident_variants.py``, row ``two_steps_8hz``). p x F is bilinear in p and the
gains; each joint fit is one Gauss-Newton step at the previous estimate, ``joint_rounds`` of them
from the two steps' (the gyroscopic term keeps J_hat's diagonal, and F leaves out the servo
offsets' first-order force, both second order).

Every regressor is averaged to about 100 Hz and passes the same zero-phase low-pass
(2nd-order Butterworth, forward-backward) before the gyro is differentiated, so every term sees
the same filter. Its corner is 2 Hz (``IDENT_LOWPASS_HZ``, chosen on the bench): above it the
differentiated gyro noise is an error in the J dw regressor, which attenuates J and, in the
joint fit, the gains with it. The
rotor lag and how late the IMU's stamps are against the actuators' (a pure delay) are found by a
coordinate search on the residual (lag grid, delay grid at that lag, lag grid again), each with a
parabolic refinement, on the middle two minutes of the flight. A servo's zero offset (true tilt
= logged angle + d) enters both balances, to first order, through the regressors' derivatives by
the servo angle.

Intervals (:mod:`cubelog.replay.intervals`): HAC sandwich covariances from block scores (the
joint fit's covariance carries the gains'; without an accelerometer the gains stay at 1 and
their documented spread is propagated), plus the lag's uncertainty (from the residual's
curvature), plus a model-error term of ``UNMODELLED.ident_com`` per axis for what the
identification cannot see in its residuals: what is left of the gyro noise in J dw, the
accelerometer's unknown position, unmodelled couplings and aerodynamics. Priors: the torque
bias N(0, (10 mN m)^2) per axis (the documented size of the unmodelled torque), J around J_hat
within 30 %, products within 10 g m^2, the gains within 3 %, the servo offsets within 10 mrad,
the CoM within 0.1 m of ``esc.p0``: all weak against a dithered flight, and what keeps x and y
honest in a flight with no excitation.

The data are closed-loop. Least squares ignores that; on the bundled simulator and on an
independent one (``shared/notes/identification.md``) nothing unmodelled correlates with the
inputs below the low-pass corner, and the bench's coverage figure measures the effect
(``cubelog bench --disturbances realistic``). An instrumental-variable variant was tried and is
not used (docs/identification.md).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from typing import Any

import numpy as np
import numpy.typing as npt

from cubelog.model.params import Params
from cubelog.replay.ident_data import (
    IDENT_LOWPASS_HZ,
    P_B,
    P_COM,
    P_J,
    P_JP,
    Preparer,
    Regressors,
    gains_design,
    joint_design,
    p_servo,
    torque_design,
)
from cubelog.replay.ident_fit import Fit, fit_weighted, hac_cov, hac_inflation, scores, solve
from cubelog.replay.ident_kernel import (
    warm_kernels,
)
from cubelog.replay.inputs import ReplayInputs
from cubelog.replay.intervals import (
    BLOCK_S,
    OBSERVABLE_CI95_M,
    UNMODELLED,
    cumulative_hac_meat,
    half_width,
    t_quantile95,
)
from cubelog.replay.protocol import EstimatorOutput, Trace

FloatArray = npt.NDArray[np.float64]

LAG_GRID_S = (0.0, 0.01, 0.02, 0.03, 0.04, 0.05, 0.06, 0.08)
"""Rotor-lag candidates, s."""
DELAY_GRID_S = (0.0, 0.0025, 0.005, 0.0075, 0.01, 0.015, 0.02)
"""Candidates for how late the IMU's stamps are against the actuators', s."""
MIN_FLIGHT_S = 5.0
MIN_EXCITATION_N = 0.1
"""Least std of the force variation (vertical for x, y and the nuisances; lateral for z), N."""
SERVO_OFFSET_SD = 0.01
"""Prior std of a servo's zero offset, rad."""
LAG_WINDOW_S = 120.0
"""The rotor lag is searched on at most this much of the flight (its middle), s."""
JOINT_ROUNDS = 2
"""Gauss-Newton rounds of the joint fit (p x F linearised at the previous round)."""


@dataclass
class IdentResult:
    """Everything one evaluation gives: the two steps (``step1`` the force balance, None without
    an accelerometer or in hover; ``step2`` the torque balance), or the joint fit (``joint``:
    ``step2`` holds it, its equations the force balance then the torque balance, its parameters
    the torque balance's then the gains and the accelerometer bias; ``step1`` is None)."""

    reg: Regressors
    step1: Fit | None
    step2: Fit
    gains: FloatArray  # the N thrust gains, then the S servo offsets (the cube: 4 + 2)
    cov_gains: FloatArray  # (N + S, N + S)
    joint: bool = False  # step2 is the joint fit of both balances (its equations: force, torque)


IMU_POSITION = (0.0, 0.0, 0.0)
"""Where the accelerometer sits in the body frame, m (the body origin, as cubelog's logs)."""


class IdentEstimator:
    """The identification estimator (module docstring).

    Args:
        lag_grid: Rotor-lag candidates, s (a single value fixes the lag).
        corner_hz: Corner of the zero-phase low-pass, Hz.
        joint_rounds: Gauss-Newton rounds of the joint fit (0: the two steps' estimate).
    """

    name = "ident"

    def __init__(
        self,
        lag_grid: tuple[float, ...] = LAG_GRID_S,
        corner_hz: float = IDENT_LOWPASS_HZ,
        joint_rounds: int = JOINT_ROUNDS,
    ) -> None:
        self.lag_grid = lag_grid
        self.corner_hz = corner_hz
        self.joint_rounds = joint_rounds
        self._hover_only = False

    def _priors(self, params: Params, ns: int = 2) -> tuple[FloatArray, FloatArray]:
        j_hat = np.asarray(params.esc.j_hat, dtype=np.float64)
        mean = np.concatenate(
            [np.asarray(params.esc.p0, float), j_hat, np.zeros(3), np.zeros(3), np.zeros(ns)]
        )
        sd = np.concatenate(
            [
                np.full(3, 0.1),
                0.3 * j_hat,
                np.full(3, 0.01),
                np.full(3, UNMODELLED.torque_bias),
                np.full(ns, SERVO_OFFSET_SD),
            ]
        )
        return mean, sd

    def _evaluate(
        self,
        prep: Preparer,
        lag: float,
        w1: FloatArray | None,
        w2: FloatArray | None,
        com: FloatArray,
        rows: slice | None = None,
        delay: float = 0.0,
    ) -> IdentResult:
        params = prep.params
        reg = prep.regressors(lag, rows, delay)
        j_hat = np.asarray(params.esc.j_hat, dtype=np.float64)
        step1 = None
        nt, ns = prep.nt, prep.ns  # thrusters, servos (the cube: 4, 2)
        p_sv = p_servo(ns)
        q = np.concatenate([np.ones(nt), np.zeros(ns)])
        cov_q = np.diag(np.concatenate([np.full(nt, UNMODELLED.thrust_gain_rel**2), np.zeros(ns)]))
        mean, sd = self._priors(params, ns)
        if self._hover_only:
            # no exogenous vertical force variation: what the data say about J, b and the gains
            # is the closed loop's reaction, not the vehicle; they stay at their priors, whose
            # uncertainty run() adds to the interval
            sd[P_J] = sd[P_JP] = sd[P_B] = 1e-9
        if reg.accel is not None and not self._hover_only:
            lever = np.asarray(IMU_POSITION, dtype=np.float64) - com
            phi1, y1 = gains_design(reg, params.vehicle.mass, lever)
            m1 = np.concatenate([np.ones(nt), np.zeros(3 + ns)])
            sd1 = np.concatenate(
                [
                    np.full(nt, UNMODELLED.thrust_gain_rel),
                    np.full(3, 0.5),
                    np.full(ns, SERVO_OFFSET_SD),
                ]
            )
            if prep.parallel:  # one thrust scale: see Preparer.parallel
                phi1 = np.concatenate(
                    [phi1[:, :, :nt].sum(axis=2, keepdims=True), phi1[:, :, nt:]], 2
                )
                m1, sd1 = m1[nt - 1 :], sd1[nt - 1 :]
            step1 = fit_weighted(phi1, y1, np.ones(3) if w1 is None else w1, reg.block, m1, sd1)
            if prep.parallel:
                q = np.full(nt, step1.theta[0])
                cov_q = np.full((nt, nt), hac_cov(step1)[0, 0])
            else:
                pick = np.r_[0:nt, nt + 3 : nt + 3 + ns]
                q = step1.theta[pick]
                cov_q = hac_cov(step1)[np.ix_(pick, pick)]
            sd[p_sv] = 1e-9  # known from step 1
        elif self._hover_only:
            sd[p_sv] = 1e-9
        phi2, y2 = torque_design(reg, q, j_hat)
        step2 = fit_weighted(phi2, y2, np.ones(3) if w2 is None else w2, reg.block, mean, sd)
        return IdentResult(reg, step1, step2, q, cov_q)

    def _joint(
        self,
        prep: Preparer,
        reg: Regressors,
        w1: FloatArray,
        w2: FloatArray,
        gains0: FloatArray,
        com0: FloatArray,
    ) -> IdentResult:
        """Both balances in one fit (:func:`joint_design`), linearised at ``gains0`` (N,) and
        ``com0`` (3,), with the two steps' weights ``w1`` (force) and ``w2`` (torque)."""
        params = prep.params
        nt, ns = prep.nt, prep.ns
        p_sv = p_servo(ns)
        mean, sd = self._priors(params, ns)
        n2 = len(mean)
        ng = 1 if prep.parallel else nt
        mean = np.concatenate([mean, np.ones(ng), np.zeros(3)])
        sd = np.concatenate([sd, np.full(ng, UNMODELLED.thrust_gain_rel), np.full(3, 0.5)])
        g0 = np.full(nt, float(np.mean(gains0))) if prep.parallel else gains0
        phi, y = joint_design(
            reg,
            np.ascontiguousarray(g0, dtype=np.float64),
            np.asarray(com0, dtype=np.float64),
            np.asarray(params.esc.j_hat, dtype=np.float64),
            params.vehicle.mass,
            np.asarray(IMU_POSITION, dtype=np.float64),
            prep.parallel,
        )
        fit = fit_weighted(phi, y, np.concatenate([w1, w2]), reg.block, mean, sd)
        cov = hac_cov(fit)
        gsl = slice(n2, n2 + ng)
        if prep.parallel:
            gains = np.full(nt, fit.theta[n2])
            cov_g = np.full((nt, nt), cov[n2, n2])
        else:
            gains, cov_g = fit.theta[gsl], cov[gsl, gsl]
        cov_q = np.zeros((nt + ns, nt + ns))
        cov_q[:nt, :nt] = cov_g
        cov_q[nt:, nt:] = cov[p_sv, p_sv]
        return IdentResult(reg, None, fit, np.concatenate([gains, fit.theta[p_sv]]), cov_q, True)

    def run(self, inputs: ReplayInputs, params: Params, stride: int = 1) -> EstimatorOutput:
        """Identify the CoM and the nuisance parameters over the log.

        Args:
            inputs: Replay inputs (``accel`` used when present).
            params: Parameters (geometry, mass, J_hat, ``esc.p0``).
            stride: Unused: the trace has one row per block (``BLOCK_S``) of flight.

        Returns:
            The growing-window trace (internals ``ci95``, m, and ``torque_bias``, N m), the
            observability from the final interval, and the nuisance estimates in ``details``.
        """

        warm_kernels()
        t0 = time.perf_counter()
        prep = Preparer(inputs, params, self.corner_hz)
        n_rows = prep.rows.stop - prep.rows.start
        if n_rows < MIN_FLIGHT_S * prep.fs:
            why = (
                f"ident: only {n_rows / prep.fs:.1f} s of airborne data (needs "
                f"{MIN_FLIGHT_S:g} s): no axis is observable"
            )
            empty = Trace(
                inputs.time_ns[-1:], np.full((1, 3), np.nan), {"ci95": np.full((1, 3), np.nan)}
            )
            return EstimatorOutput(
                self.name, empty, (False, False, False), time.perf_counter() - t0, warnings=[why]
            )
        warnings: list[str] = []
        if prep.accel is None:
            warnings.append(
                "ident: no accelerometer: the thrust gains are not identified; the interval "
                f"includes a {100 * UNMODELLED.thrust_gain_rel:g} % (1 sigma) gain spread"
            )
        # weights from a first pass at the middle of the grid
        # 1. the lag on unit weights (each step's cost relative to its best), 2. weights from
        # the residuals there, 3. the weighted costs around it for the parabola and lag_var
        grid = np.asarray(self.lag_grid, dtype=np.float64)
        win = prep.window(LAG_WINDOW_S)
        f_win = prep.regressors(0.0, win).force.sum(axis=1)
        exc = np.std(f_win - f_win.mean(axis=0), axis=0)
        exc_vertical, exc_lateral = float(exc[2]), float(np.hypot(exc[0], exc[1]))
        self._hover_only = exc_vertical < MIN_EXCITATION_N
        frac = (win.stop - win.start) / (prep.rows.stop - prep.rows.start)
        p0 = np.asarray(params.esc.p0, dtype=np.float64)

        def unit_costs(evs: list[IdentResult]) -> FloatArray:
            """Each step's unit-weight cost relative to its best, summed."""
            c2 = np.array([e.step2.cost for e in evs])
            cost = c2 / max(float(c2.min()), 1e-300)
            if evs[0].step1 is not None:
                c1 = np.array([e.step1.cost for e in evs if e.step1 is not None])
                cost = cost + c1 / max(float(c1.min()), 1e-300)
            return cost

        # coordinate search: the rotor lag, then the IMU delay at it, then the lag again
        evals0 = [self._evaluate(prep, float(lag), None, None, p0, win) for lag in grid]
        k0 = int(np.argmin(unit_costs(evals0)))
        dgrid = np.asarray(DELAY_GRID_S, dtype=np.float64)
        delay = 0.0
        for _ in range(2):  # two rounds: the lag and the delay trade off against each other
            evd = [
                self._evaluate(prep, float(grid[k0]), None, None, p0, win, float(d)) for d in dgrid
            ]
            delay = _vertex(dgrid, unit_costs(evd))
            evals0 = [self._evaluate(prep, float(lag), None, None, p0, win, delay) for lag in grid]
            k0 = int(np.argmin(unit_costs(evals0)))

        def weights(e: IdentResult) -> tuple[FloatArray | None, FloatArray]:
            """1 / (residual variance x its colour): the data's effective information, so that
            the priors keep their weight where coloured residuals carry little of it."""
            return (
                None if e.step1 is None else 1.0 / (e.step1.resid_sd**2 * e.step1.colour),
                1.0 / (e.step2.resid_sd**2 * e.step2.colour),
            )

        # the lever arm depends on the CoM, the weights on the residuals: two fixed-point
        # rounds at the chosen lag (on the window), then the weighted costs around it
        w1, w2 = weights(evals0[k0])
        com = evals0[k0].step2.theta[P_COM]
        for _ in range(2):
            it = self._evaluate(prep, float(grid[k0]), w1, w2, com, win, delay)
            com = it.step2.theta[P_COM]
            w1, w2 = weights(it)
        if len(grid) >= 3:
            lo = min(max(k0 - 1, 0), len(grid) - 3)
            near = grid[lo : lo + 3]
        else:
            near = grid
        evals = [self._evaluate(prep, float(lag), w1, w2, com, win, delay) for lag in near]
        costs = np.array([_total_cost(e) for e in evals])
        lag, _, lag_var, dp_dlag = self._refine_lag(
            prep, near, evals, costs, w1, w2, com, win, delay
        )
        lag_var *= frac  # the variance of the lag from the window, for the whole flight
        # the whole flight at that lag: one more fixed-point round, then the fit
        it = self._evaluate(prep, lag, w1, w2, com, None, delay)
        com = it.step2.theta[P_COM]
        w1, w2 = weights(it)
        best = self._evaluate(prep, lag, w1, w2, com, None, delay)
        if best.step1 is not None and w1 is not None:
            # the two steps gave the lag, the delay, the weights and the starting point; the
            # joint fit separates the gains from the CoM (module docstring), Gauss-Newton on
            # p x F from the two steps' estimate
            for _ in range(self.joint_rounds):
                gains, com = best.gains[: prep.nt], best.step2.theta[P_COM]
                best = self._joint(prep, best.reg, w1, w2, gains, com)
        cov_stat = hac_cov(best.step2)
        inflation = hac_inflation(best.step2, cov_stat)
        # propagate the gains' and the lag's uncertainty to the CoM
        j_hat = np.asarray(params.esc.j_hat, dtype=np.float64)
        nt, ns = prep.nt, prep.ns
        n2 = len(best.step2.theta)  # step 2's parameters (the cube: N2), or the joint fit's
        # the joint fit's covariance carries the gains' uncertainty; the torque balance alone
        # takes the gains (at 1 without an accelerometer) with their covariance, propagated
        jac = np.zeros((n2, nt + ns))
        for i in range(0 if best.joint else nt + ns):
            g = best.gains.copy()
            g[i] += 0.01 if i < nt else 0.001
            phi2, y2 = torque_design(best.reg, g, j_hat)
            th = solve(best.step2, phi2, y2, w2, best.reg.block)
            jac[:, i] = (th - best.step2.theta) / (g[i] - best.gains[i])
        cov_gain_term = jac @ best.cov_gains @ jac.T
        dp_dlag = np.concatenate([dp_dlag, np.zeros(n2 - len(dp_dlag))])
        lag_term = np.outer(dp_dlag, dp_dlag) * lag_var * inflation
        # what the identification cannot see in its residuals (module docstring)
        floor = np.zeros((n2, n2))
        floor[P_COM, P_COM] = np.eye(3) * UNMODELLED.ident_com**2
        cov_gain_term = cov_gain_term + floor
        cov = cov_stat + cov_gain_term + lag_term
        if self._hover_only:
            phi2, y2 = torque_design(best.reg, best.gains, j_hat)
            for j in range(3):
                for dy, size in (
                    (np.eye(3)[j][None, :] * np.ones((len(y2), 1)), UNMODELLED.torque_bias),
                    (
                        np.outer(best.reg.dgyro[:, j], np.eye(3)[j]),
                        UNMODELLED.inertia_rel * j_hat[j],
                    ),
                ):
                    th = solve(best.step2, phi2, y2 + size * dy, w2, best.reg.block)
                    d = th - best.step2.theta
                    cov = cov + np.outer(d, d)
                    cov_gain_term = cov_gain_term + np.outer(d, d)
            warnings.append(
                f"ident: no vertical force variation ({exc_vertical:.3g} N, needs "
                f"{MIN_EXCITATION_N:g}): x and y from the hover torque balance, with the "
                "torque bias, inertia and thrust gains at their documented sizes in the interval"
            )
        nb = best.step2.a_blocks.shape[0]
        ci_final = half_width(cov[P_COM, P_COM], nb - 1)
        # growing-window trace, one row per block
        com, ci = _trace(best, cov_gain_term, lag_term)
        t_rows = best.reg.time_ns[
            np.minimum(np.arange(1, nb + 1) * best.reg.block, len(best.reg.time_ns)) - 1
        ]
        com[-1] = best.step2.theta[P_COM]
        ci[-1] = ci_final
        obs = tuple(bool(np.isfinite(c) and c <= OBSERVABLE_CI95_M) for c in ci_final)
        if exc_lateral < MIN_EXCITATION_N:
            obs = (obs[0], obs[1], False)
            ci_final[2] = np.inf
        for i, a in enumerate("xyz"):
            if not obs[i]:
                warnings.append(
                    f"{a} of the CoM is not observable: its 95 % interval is "
                    f"±{1000 * ci_final[i]:.3g} mm (needs <= {1000 * OBSERVABLE_CI95_M:g} mm); "
                    + (
                        "z needs lateral force variation (x/y dither or motion)"
                        if i == 2
                        else "x and y need vertical force variation (z dither or motion)"
                    )
                )
        th = best.step2.theta
        tb_trace = np.repeat(th[P_B][None, :], len(t_rows), axis=0)
        details: dict[str, Any] = {
            "thrust_gains": [float(v) for v in best.gains[:nt]],
            "thrust_gains_sd": [
                float(math.sqrt(max(best.cov_gains[i, i], 0.0))) for i in range(nt)
            ],
            "inertia_diag": [float(v) for v in th[P_J]],
            "inertia_products": [float(v) for v in th[P_JP]],
            "torque_bias": [float(v) for v in th[P_B]],
            "servo_offset": [
                float(v) for v in (th[p_servo(ns)] if best.step1 is None else best.gains[nt:])
            ],
            "lag_s": float(lag),
            "lag_sd_s": float(math.sqrt(lag_var)),
            "imu_delay_s": delay,
            "accel_bias": [float(v) for v in th[-3:]]
            if best.joint
            else None
            if best.step1 is None
            else [float(v) for v in best.step1.theta[nt : nt + 3]],
            "hac_inflation": float(inflation),
            "blocks": int(nb),
        }
        notes = [
            f"ident: {len(best.reg.time_ns)} rows at {prep.fs:.0f} Hz "
            f"({nb} blocks of {BLOCK_S:g} s), "
            f"low-pass {prep.corner_hz:.3g} Hz zero phase; lag {1000 * lag:.1f} ms "
            f"(grid {', '.join(f'{1000 * v:g}' for v in self.lag_grid)} ms); gains ["
            + ", ".join(f"{v:.4f}" for v in best.gains[:nt])
            + "]; J diag ["
            + ", ".join(f"{v:.4g}" for v in th[P_J])
            + "] kg m^2; torque bias ["
            + ", ".join(f"{1000 * v:.3g}" for v in th[P_B])
            + "] mN m; HAC inflation "
            f"{inflation:.3g} over the weighted fit's own (its weights already carry the colour)"
        ]
        trace = Trace(t_rows, com, {"ci95": ci, "torque_bias": tb_trace})
        return EstimatorOutput(
            self.name,
            trace,
            (obs[0], obs[1], obs[2]),
            time.perf_counter() - t0,
            notes,
            warnings=warnings,
            details=details,
        )

    def _refine_lag(
        self,
        prep: Preparer,
        grid: FloatArray,
        evals: list[IdentResult],
        costs: FloatArray,
        w1: FloatArray | None,
        w2: FloatArray,
        com: FloatArray,
        rows: slice,
        delay: float,
    ) -> tuple[float, IdentResult, float, FloatArray]:
        """The best lag (parabola through three neighbouring candidates), its variance and
        dp/dlag."""
        k = int(np.argmin(costs))
        if len(grid) < 3:
            n2 = len(evals[k].step2.theta)
            return float(grid[k]), evals[k], UNMODELLED.lag_s**2, np.zeros(n2)
        c2, c1, _ = np.polyfit(grid, costs, 2)
        lag = float(grid[k])
        if c2 > 0:
            vertex = -c1 / (2 * c2)
            if grid[0] <= vertex <= grid[-1]:
                lag = float(vertex)
        best = self._evaluate(prep, lag, w1, w2, com, rows, delay)
        if _total_cost(best) > costs[k]:
            lag, best = float(grid[k]), evals[k]
        # the cost is chi^2 in white units: var(lag) = 2 / cost'' (the caller inflates it for
        # the residuals' colour)
        lag_var = 1.0 / c2 if c2 > 0 else UNMODELLED.lag_s**2
        lag_var = min(lag_var, 4 * UNMODELLED.lag_s**2)
        dp = (evals[2].step2.theta - evals[0].step2.theta) / (grid[2] - grid[0])
        return lag, best, float(lag_var), np.asarray(dp)


def _vertex(grid: FloatArray, costs: FloatArray) -> float:
    """The minimum of the parabola through the best grid point and its neighbours (the best
    grid point itself at an edge or without curvature)."""
    k = int(np.argmin(costs))
    if k == 0 or k == len(grid) - 1:
        return float(grid[k])
    c2, c1, _ = np.polyfit(grid[k - 1 : k + 2], costs[k - 1 : k + 2], 2)
    if c2 <= 0:
        return float(grid[k])
    return float(np.clip(-c1 / (2 * c2), grid[k - 1], grid[k + 1]))


def _total_cost(e: IdentResult) -> float:
    return e.step2.cost + (0.0 if e.step1 is None else e.step1.cost)


def _trace(
    best: IdentResult, gain_term: FloatArray, lag_term: FloatArray
) -> tuple[FloatArray, FloatArray]:
    """Growing-window CoM and 95 % half-width after each block."""
    fit = best.step2
    nb = fit.a_blocks.shape[0]
    cum_a = np.cumsum(fit.a_blocks, axis=0) + fit.prior_prec
    cum_b = np.cumsum(fit.b_blocks, axis=0) + fit.prior_rhs
    theta = np.linalg.solve(cum_a, cum_b[:, :, None])[:, :, 0]
    a_inv = np.linalg.inv(cum_a)
    meat = cumulative_hac_meat(scores(fit, fit.theta)) + fit.prior_prec[None]
    cov = np.asarray(a_inv @ meat @ a_inv)
    scale = nb / np.arange(1, nb + 1)
    cov = cov + gain_term[None] * scale[:, None, None] + lag_term[None] * scale[:, None, None]
    ci = np.empty((nb, 3))
    for b in range(nb):
        ci[b] = np.sqrt(np.clip(np.diag(cov[b])[P_COM], 0.0, None)) * t_quantile95(b)
    ci[0] = np.inf
    return np.asarray(theta[:, P_COM]), ci

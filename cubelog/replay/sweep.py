"""Parameter sweeps of the ESC: every combination runs in one compiled, parallel batch.

The inputs are prepared once (aligned streams, T_geom and F per sample); the kernel runs each
combination's estimator over them in a ``prange`` loop and keeps a decimated trace, from which
the final estimate and the convergence time are taken. :func:`sweep_rows` applies the same
observability check as a single replay: an axis the flight's dither does not make observable
(or a flight that dithered for less than :data:`~cubelog.replay.run.MIN_DITHER_S`) gives null
in every row, with a note that says why.

The dither parameters (:data:`DITHER`) are not sweepable: an open-loop replay feeds the
estimator the dither the flight was flown with, so changing them would change nothing real.
"""

from __future__ import annotations

import dataclasses
import itertools
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import numpy.typing as npt

from cubelog.errors import ConfigError
from cubelog.jit import njit, prange
from cubelog.model.esc import COEF_SIZE, STATE_SIZE, coefficients, esc_run, initial_state
from cubelog.model.params import EscParams, Params
from cubelog.replay.inputs import ReplayInputs

FloatArray = npt.NDArray[np.float64]

DITHER = ("a1", "a2", "w1", "w2")
"""The dither's amplitudes and frequencies: fixed by the flight, so not sweepable in a replay."""

SWEEPABLE = (
    "g1",
    "g2",
    "q1",
    "q2",
    "wl1",
    "wl2",
    "diff_cutoff_hz",
    "k3_sign",
    "j_hat_scale",
)


def parse_sweep(specs: list[str]) -> dict[str, list[float]]:
    """``["g1=1,2,3", "q1=10,20"]`` -> ``{"g1": [1, 2, 3], "q1": [10, 20]}``.

    Raises:
        ConfigError: For a malformed spec or an unknown parameter.
    """
    out: dict[str, list[float]] = {}
    for spec in specs:
        name, sep, values = spec.partition("=")
        name = name.strip().removeprefix("esc.")
        if not sep or not values.strip():
            raise ConfigError("--sweep", f"expected NAME=v1,v2,..., got {spec!r}")
        if name in DITHER:
            raise ConfigError(
                "--sweep",
                f"{name} is a dither parameter: an open-loop replay cannot change the dither "
                "the flight was flown with (fly each value in closed loop instead: cubelog "
                "simulate --scenario-file with [esc_params] " + name + ")",
            )
        if name not in SWEEPABLE:
            raise ConfigError(
                "--sweep", f"unknown parameter {name!r} (sweepable: {', '.join(SWEEPABLE)})"
            )
        try:
            vals = [float(v) for v in values.split(",") if v.strip()]
        except ValueError:
            raise ConfigError(
                "--sweep", f"values of {name} must be numbers, got {values!r}"
            ) from None
        if not vals:
            raise ConfigError("--sweep", f"no values for {name}")
        out[name] = vals
    return out


def combinations(grid: dict[str, list[float]]) -> list[dict[str, float]]:
    """The cartesian product of a sweep grid."""
    names = list(grid)
    return [dict(zip(names, combo, strict=True)) for combo in itertools.product(*grid.values())]


def esc_with(esc: EscParams, combo: dict[str, float]) -> EscParams:
    """ESC parameters with one combination applied (``j_hat_scale`` scales J_hat)."""
    changes: dict[str, object] = {k: v for k, v in combo.items() if k != "j_hat_scale"}
    if "j_hat_scale" in combo:
        changes["j_hat"] = tuple(combo["j_hat_scale"] * j for j in esc.j_hat)
    return dataclasses.replace(esc, **changes)  # type: ignore[arg-type]


@njit(cache=True, parallel=True)
def _sweep_kernel(
    coefs: FloatArray,
    states: FloatArray,
    gyro: FloatArray,
    tgeom: FloatArray,
    force: FloatArray,
    d: FloatArray,
    active: npt.NDArray[np.bool_],
    dw_ext: FloatArray,
    stride: int,
    out: FloatArray,
) -> None:
    none3 = np.empty((0, 3))
    for j in prange(coefs.shape[0]):
        esc_run(
            states[j],
            coefs[j],
            gyro,
            tgeom,
            force,
            d,
            active,
            dw_ext,
            out[j],
            none3,
            none3,
            none3,
            stride,
        )


@dataclass
class SweepOutput:
    """Decimated CoM traces of every combination (``traces[j]`` is (M, 3) at ``time_ns``) and
    the final estimates after the last sample (``final[j]``)."""

    combos: list[dict[str, float]]
    time_ns: npt.NDArray[np.int64]
    traces: FloatArray
    final: FloatArray


def run_sweep(
    combos: list[dict[str, float]],
    params: Params,
    dt: float,
    gyro: FloatArray,
    tgeom: FloatArray,
    force: FloatArray,
    dither: FloatArray,
    active: npt.NDArray[np.bool_],
    time_ns: npt.NDArray[np.int64],
    dw_ext: FloatArray | None = None,
    stride: int = 10,
) -> SweepOutput:
    """Run every combination over the same prepared inputs in one parallel batch."""
    k = len(combos)
    coefs = np.empty((k, COEF_SIZE))
    states = np.empty((k, STATE_SIZE))
    for j, combo in enumerate(combos):
        esc = esc_with(params.esc, combo)
        coefs[j] = coefficients(esc, dt, dw_ext is not None)
        states[j] = initial_state(esc.p0)
    m = (len(gyro) + stride - 1) // stride
    out = np.empty((k, m, 3))
    dw = dw_ext if dw_ext is not None else np.zeros((1, 3))
    _sweep_kernel(coefs, states, gyro, tgeom, force, dither, active, dw, stride, out)
    return SweepOutput(combos, time_ns[::stride], out, states[:, :3].copy())


@dataclass
class SweepRows:
    """A sweep's results, one row per combination.

    Attributes:
        rows: Each combination's values and ``com`` (m), ``error_mm`` (or None without a
            truth) and ``convergence_s``; an unobservable axis is None in ``com`` and
            ``error_mm``.
        observable: Which axes the flight makes observable (the same check as a replay).
        notes: Why an axis is null (no dither on it, too short a dither).
        convergence_reference: ``truth`` or ``final estimate``.
    """

    rows: list[dict[str, Any]]
    observable: tuple[bool, bool, bool]
    notes: list[str] = field(default_factory=list)
    convergence_reference: str = "final estimate"


def sweep_rows(
    grid: dict[str, list[float]],
    params: Params,
    inputs: ReplayInputs,
    truth: FloatArray | None,
) -> SweepRows:
    """Run a sweep grid over prepared inputs and score each combination.

    Args:
        grid: Parameter name to values (see :func:`parse_sweep`).
        params: The parameters the combinations change.
        inputs: The replay inputs (see :func:`cubelog.replay.inputs.build_inputs`).
        truth: The true CoM (m), or None: the ESC gives no interval, so without a truth no
            convergence time is reported (as a single replay).

    Returns:
        The rows, with the observability of each axis and the notes.
    """
    from cubelog.model.esc import geometry_terms_all
    from cubelog.model.geometry import geo_array
    from cubelog.replay.protocol import observability
    from cubelog.replay.run import MIN_DITHER_S, convergence_time

    combos = combinations(grid)
    tg, fo = geometry_terms_all(inputs.thrust, inputs.servo, geo_array(params.vehicle))
    res = run_sweep(
        combos,
        params,
        inputs.dt,
        inputs.gyro,
        tg,
        fo,
        inputs.dither,
        inputs.active,
        inputs.time_ns,
        inputs.dw_ext,
    )
    obs_t, notes = observability(inputs)
    obs = np.array(obs_t, dtype=bool)
    dither_s = float(np.count_nonzero(inputs.active) * inputs.dt)
    if dither_s < MIN_DITHER_S and obs.any():
        notes.append(
            f"the estimator ran (dithered) for only {dither_s:.1f} s, less than "
            f"{MIN_DITHER_S:g} s: no axis is observable yet, no estimate is reported"
        )
        obs[:] = False
    t_s = (res.time_ns - inputs.time_ns[0]) * 1e-9
    rows: list[dict[str, Any]] = []
    for combo, tr, final in zip(combos, res.traces, res.final, strict=True):
        com = [float(final[i]) if obs[i] else None for i in range(3)]
        err = None
        if truth is not None:
            err = [None if c is None else float((c - truth[i]) * 1000.0) for i, c in enumerate(com)]
        conv = None if truth is None else convergence_time(t_s, tr, truth, obs)
        rows.append({**combo, "com": com, "error_mm": err, "convergence_s": conv})
    return SweepRows(
        rows,
        (bool(obs[0]), bool(obs[1]), bool(obs[2])),
        notes,
        "truth" if truth is not None else "none (no truth, and the ESC gives no interval)",
    )

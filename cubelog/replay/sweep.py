"""Parameter sweeps of the ESC: every combination runs in one compiled, parallel batch.

The inputs are prepared once (aligned streams, T_geom and F per sample); the kernel runs each
combination's estimator over them in a ``prange`` loop and keeps a decimated trace, from which
the final estimate and the convergence time are taken.
"""

from __future__ import annotations

import dataclasses
import itertools
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt
from numba import njit, prange

from cubelog.errors import ConfigError
from cubelog.model.esc import COEF_SIZE, STATE_SIZE, coefficients, esc_run, initial_state
from cubelog.model.params import EscParams, Params

FloatArray = npt.NDArray[np.float64]

SWEEPABLE = (
    "a1",
    "a2",
    "w1",
    "w2",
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

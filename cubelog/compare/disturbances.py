"""The bench's plant disturbances: model errors of the true plant, with their default distributions.

Each name is a ``cubelog bench`` variation (``--vary`` or ``--disturbances``). The controller,
the onboard ESC and the replayed estimators keep the nominal model; only the simulated plant
changes (:class:`cubelog.model.params.PlantErrors`). Default distributions, per run:

- ``inertia-true``: the bare vehicle's true diag(J) x U(0.8, 1.3) per axis, and products of
  inertia Jxy, Jxz, Jyz U(-0.002, 0.002) kg m^2 each (the payload adds its own on top);
- ``thrust-gains``: each thruster's gain N(1, 0.03), clipped to [0.94, 1.06];
- ``torque-bias``: a constant body torque U(-0.02, 0.02) N m per axis;
- ``gyro-bias``: an extra gyro bias N(0, 0.003) rad/s per axis (on top of ``sensors.gyro_bias``);
- ``lag``: true rotor lag U(0.01, 0.03) s against the model's 0.02 s (scale U(0.5, 1.5)), true
  servo lag the model's x U(0.7, 1.3);
- ``servo-offset``: each servo's zero offset U(-0.01, 0.01) rad;
- ``time-jitter``: IMU timestamp jitter with std U(0, 0.3) ms (each stamp clipped to +-0.45 ms
  at 1 kHz so the stamps stay in order);

and, already in :mod:`cubelog.compare.bench`, ``thrust-scale`` (uniform gain U(0.95, 1.05)) and
``time-offset`` (IMU stamps late by U(0, 10) ms). ``realistic`` draws all of these together.

Every value is drawn, whether its disturbance is selected or not, from a generator of its own
spawned from the run's seed sequence, so a run's draws do not depend on the selection and the
other variations' draws are the same as without disturbances.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np
import numpy.typing as npt

from cubelog.errors import ConfigError
from cubelog.model.params import PlantErrors

PLANT_DISTURBANCES = (
    "inertia-true",
    "thrust-gains",
    "torque-bias",
    "gyro-bias",
    "lag",
    "servo-offset",
    "time-jitter",
)
"""The plant-error variations this module draws."""

REALISTIC = (
    "inertia-true",
    "thrust-scale",
    "thrust-gains",
    "torque-bias",
    "gyro-bias",
    "lag",
    "servo-offset",
    "time-offset",
    "time-jitter",
)
"""What ``--disturbances realistic`` selects: every model error of the true plant."""


def parse_disturbances(text: str | None) -> tuple[str, ...]:
    """``realistic``, ``none`` or ``NAME,NAME`` -> the disturbance names.

    Raises:
        ConfigError: For an unknown name.
    """
    if text is None or text.strip() in ("", "none"):
        return ()
    if text.strip() == "realistic":
        return REALISTIC
    names = tuple(v.strip() for v in text.split(",") if v.strip())
    for v in names:
        if v not in REALISTIC:
            raise ConfigError(
                "--disturbances",
                f"unknown disturbance {v!r} (known: realistic, none, {', '.join(REALISTIC)})",
            )
    return names


def draw_plant_errors(seq: np.random.SeedSequence, selected: tuple[str, ...]) -> PlantErrors:
    """One run's plant errors: every value drawn from ``seq``, the unselected ones left neutral.

    Args:
        seq: The run's own seed sequence (its values depend on nothing else).
        selected: Variation names; those not in :data:`PLANT_DISTURBANCES` are ignored.

    Returns:
        The plant errors of the run.
    """
    rng = np.random.default_rng(seq)
    inertia_scale = rng.uniform(0.8, 1.3, 3)
    products = rng.uniform(-0.002, 0.002, 3)
    gains = np.clip(rng.normal(1.0, 0.03, 4), 0.94, 1.06)
    torque = rng.uniform(-0.02, 0.02, 3)
    gyro = rng.normal(0.0, 0.003, 3)
    rotor_scale = rng.uniform(0.5, 1.5)  # x the model's 0.02 s: U(0.01, 0.03) s
    servo_scale = rng.uniform(0.7, 1.3)
    offset = rng.uniform(-0.01, 0.01, 2)
    jitter_ms = rng.uniform(0.0, 0.3)
    e = PlantErrors()
    if "inertia-true" in selected:
        e = _with(e, inertia_scale=_t(inertia_scale), inertia_products=_t(products))
    if "thrust-gains" in selected:
        e = _with(e, thrust_gains=_t(gains))
    if "torque-bias" in selected:
        e = _with(e, torque_bias=_t(torque))
    if "gyro-bias" in selected:
        e = _with(e, gyro_bias=_t(gyro))
    if "lag" in selected:
        e = _with(e, rotor_tau_scale=float(rotor_scale), servo_tau_scale=float(servo_scale))
    if "servo-offset" in selected:
        e = _with(e, servo_offset=_t(offset))
    if "time-jitter" in selected:
        e = _with(e, imu_time_jitter=float(jitter_ms) * 1e-3)
    return e


def _t(a: npt.NDArray[np.float64]) -> tuple[float, ...]:
    return tuple(float(x) for x in a)


def _with(e: PlantErrors, **changes: Any) -> PlantErrors:
    return dataclasses.replace(e, **changes)


def flat_plant_errors(e: PlantErrors) -> dict[str, float]:
    """The plant errors as flat table columns (``pe_<field>`` and ``pe_<field>_<i>``)."""
    out: dict[str, float] = {}
    for f in dataclasses.fields(e):
        v = getattr(e, f.name)
        if isinstance(v, tuple):
            for i, x in enumerate(v):
                out[f"pe_{f.name}_{i}"] = float(x)
        else:
            out[f"pe_{f.name}"] = float(v)
    return out

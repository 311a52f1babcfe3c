"""What a replay says about a vehicle other than the cube: observability and the balance check.

- A vehicle whose thrust all points along one body axis (a standard quad, hexa or octa:
  :meth:`Vehicle.common_axis`) produces force only along it, so the torque balance
  T = T_geom + F x p_c holds no information on the CoM component along that axis: it is reported
  unobservable with that reason, never as a number (:func:`common_axis_observability`).
- On such a vehicle a thruster that gives more (or less) thrust than its command says moves the
  torque balance exactly as a CoM offset towards (away from) it does: :data:`THRUST_RATIO_CAVEAT`.
- The balance check (:func:`balance_check`): how far the CoM sits from the centre across the
  thrust axis, and which motor works hardest (mean thrust per motor relative to the mean).
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import numpy.typing as npt

from cubelog.model.params import Params
from cubelog.vehicle.description import Vehicle

FloatArray = npt.NDArray[np.float64]

THRUST_RATIO_CAVEAT = (
    "caveat: the x/y estimates and their intervals take the motors' thrust ratios as "
    "commanded: on a vehicle whose thrusts are all parallel, motor-to-motor thrust differences "
    "(a weaker motor or propeller, a bent arm, a wrong thrust curve) look exactly like a CoM "
    "offset towards the stronger motors, and nothing in this log separates them (the "
    "accelerometer sees only the total thrust); a per-motor thrust calibration, or a second "
    "flight with a known payload shift, does"
)
AIRBORNE_FRACTION = 0.5
"""Samples whose total thrust is at least this fraction of its median count for the balance."""


def params_for_vehicle(params: Params, vehicle: Vehicle) -> tuple[Params, list[str]]:
    """Parameters whose mass and J_hat are the vehicle's (where it knows them).

    The estimators read the mass (``vehicle.mass``) and the inertia they assume
    (``esc.j_hat``) from the parameters; for a vehicle other than the cube those come from
    its description.

    Returns:
        The parameters and the names of what was taken from the vehicle.
    """
    import dataclasses

    taken: list[str] = []
    vp, esc = params.vehicle, params.esc
    if math.isfinite(vehicle.mass):
        vp = dataclasses.replace(vp, mass=vehicle.mass, bare_mass=vehicle.mass)
        taken.append("mass")
    j = vehicle.inertia
    diag = (float(j[0][0]), float(j[1][1]), float(j[2][2]))
    if all(math.isfinite(d) and d > 0 for d in diag):
        esc = dataclasses.replace(esc, j_hat=diag)
        vp = dataclasses.replace(vp, inertia=diag)
        taken.append("inertia")
    return dataclasses.replace(params, vehicle=vp, esc=esc), taken


def common_axis_observability(vehicle: Vehicle) -> tuple[list[bool], list[str]]:
    """Which CoM axes the vehicle's geometry can ever make observable, and why not.

    Returns:
        (per body axis: True unless it is the vehicle's common thrust axis; the warnings, with
        :data:`THRUST_RATIO_CAVEAT` last, when there is a common axis).
    """
    axis = vehicle.common_axis()
    if axis is None:
        return [True, True, True], []
    ok = [bool(abs(float(axis[i])) < 1.0 - 1e-9) for i in range(3)]
    along = "xyz"[int(np.argmax(np.abs(axis)))] if not all(ok) else None
    what = (
        f"body {along}"
        if along is not None
        else "[" + ", ".join(f"{v:.3g}" for v in axis) + "] (body)"
    )
    warnings = [
        (f"{along} of the CoM is" if along else "the CoM component along the thrust axis is")
        + f" not observable: every thrust of vehicle {vehicle.name!r} points along {what}, so "
        "the torque balance holds no information on the CoM along that axis; only the "
        "components across it are estimated",
        THRUST_RATIO_CAVEAT,
    ]
    return ok, warnings


def balance_check(
    thrust: FloatArray,
    vehicle: Vehicle,
    com: list[float | None],
    ci95_mm: list[float | None],
) -> dict[str, Any]:
    """How far the CoM sits from the centre and which motor works hardest.

    Args:
        thrust: (n, N) thrusts, N.
        vehicle: The vehicle.
        com: The replay's CoM estimate per axis (None: not observable), m.
        ci95_mm: Its 95 % half-widths, mm (None: none).

    Returns:
        ``com_offset_mm`` (distance from the centre across the thrust axis, or over the
        observable axes; None when x or y is not observable), ``com_offset_ci95_mm``,
        ``mean_relative_thrust`` (mean thrust of each motor over the airborne samples divided by
        the mean over motors), ``hardest_motor`` (its name) and ``hardest_motor_excess_pct``.
    """
    total = thrust.sum(axis=1)
    med = float(np.median(total)) if len(total) else 0.0
    air = total >= AIRBORNE_FRACTION * med if med > 0 else np.ones(len(total), dtype=bool)
    mean = thrust[air].mean(axis=0) if air.any() else np.full(thrust.shape[1], np.nan)
    rel = mean / float(np.mean(mean)) if np.all(np.isfinite(mean)) and np.mean(mean) > 0 else mean
    k = int(np.nanargmax(rel)) if np.any(np.isfinite(rel)) else 0
    offset = ci = None
    x, y = com[0], com[1]
    if x is not None and y is not None:
        offset = 1000.0 * math.hypot(x, y)
        cx, cy = ci95_mm[0], ci95_mm[1]
        if cx is not None and cy is not None:
            ci = (
                math.hypot(cx, cy)
                if offset == 0.0
                else math.hypot(1000.0 * x * cx, 1000.0 * y * cy) / offset
            )
    return {
        "com_offset_mm": None if offset is None else round(offset, 6),
        "com_offset_ci95_mm": None if ci is None else round(ci, 6),
        "mean_relative_thrust": [round(float(v), 6) for v in rel],
        "hardest_motor": vehicle.thrusters[k].name,
        "hardest_motor_excess_pct": round(100.0 * (float(rel[k]) - 1.0), 4),
        "airborne_samples": int(np.count_nonzero(air)),
    }


def balance_line(b: dict[str, Any]) -> str:
    """The balance check as one printed line."""
    off = b["com_offset_mm"]
    where = (
        "CoM offset from the centre unknown (x or y not observable)"
        if off is None
        else f"CoM {off:.2f}"
        + ("" if b["com_offset_ci95_mm"] is None else f" ±{b['com_offset_ci95_mm']:.2f}")
        + " mm from the centre"
    )
    rel = ", ".join(f"{v:.3f}" for v in b["mean_relative_thrust"])
    return (
        f"{where}; motor {b['hardest_motor']} works hardest "
        f"({b['hardest_motor_excess_pct']:+.2f} % over the mean); relative thrust [{rel}]"
    )

"""What a log says about its vehicle (:class:`LogVehicle`), and whether thrusters have the
paper's structure: the records the autopilot builders (:mod:`cubelog.vehicle.px4`,
:mod:`cubelog.vehicle.ardupilot`) return and :mod:`cubelog.vehicle.fromlog` dispatches to."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from cubelog.vehicle.description import Structure, Thruster, Vehicle


@dataclass(frozen=True)
class LogVehicle:
    """What a log says about its vehicle.

    Attributes:
        autopilot: ``"px4"``, ``"ardupilot"`` or ``""`` (no autopilot parameters).
        vehicle: The vehicle built from the parameters, or None.
        reason: Why there is no vehicle (one line), when ``vehicle`` is None.
        missing: One line per number the log lacks: the parameter and the vehicle-file key.
        notes: What was assumed (one line each).
    """

    autopilot: str
    vehicle: Vehicle | None = None
    reason: str = ""
    missing: tuple[str, ...] = ()
    notes: tuple[str, ...] = field(default=())

    @property
    def multirotor(self) -> bool:
        """Whether the log describes a multirotor cubelog can model."""
        return self.vehicle is not None


def structure_of(thrusters: tuple[Thruster, ...], n_servos: int) -> Structure:
    """``"cube"`` when the thrusters have the paper's structure (four thrusters, 1 and 3 tilted
    about body x by servo 0, 2 and 4 about body y by servo 1, Eq. 6), else ``"generic"``."""
    if len(thrusters) != 4 or n_servos != 2 or [t.servo for t in thrusters] != [0, 1, 0, 1]:
        return "generic"
    for t, ref in zip(thrusters, ((1, 0, 0), (0, 1, 0), (1, 0, 0), (0, 1, 0)), strict=True):
        if t.tilt_axis is None or abs(float(np.dot(t.tilt_axis, ref)) - 1.0) > 1e-6:
            return "generic"
    return "cube"

"""Standard multirotor frames (quad, hexa, octa in x and + layouts) as :class:`Vehicle` records.

A frame is a list of arms, each an angle (degrees clockwise from the nose, seen from above) and a
spin direction. Spin follows :mod:`cubelog.vehicle.description`: the reaction torque is
``spin * km * F * u`` with ``u = (0, 0, -1)``, so a rotor turning counter-clockwise seen from above
(whose reaction turns the body clockwise, +yaw in FRD) has ``spin = -1``, a clockwise one +1.

The motor order of :data:`FRAMES` is PX4's (its airframe reference for the generic frames).
Other orders (ArduPilot numbers its motors differently) are built with :func:`multirotor` from
their own arm tables.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

from cubelog.vehicle.description import ThrustCurve, Thruster, Vehicle

CCW = -1.0
"""Spin of a rotor turning counter-clockwise seen from above."""
CW = 1.0
"""Spin of a rotor turning clockwise seen from above."""

FRAMES: dict[str, tuple[tuple[float, float], ...]] = {
    # PX4 quadrotor x: 1 front right CCW, 2 rear left CCW, 3 front left CW, 4 rear right CW.
    "quad-x": ((45.0, CCW), (225.0, CCW), (315.0, CW), (135.0, CW)),
    # PX4 quadrotor +: 1 right CCW, 2 left CCW, 3 front CW, 4 rear CW.
    "quad-plus": ((90.0, CCW), (270.0, CCW), (0.0, CW), (180.0, CW)),
    # PX4 hexarotor x: 1 right CW, 2 left CCW, 3 front left CW, 4 rear right CCW,
    # 5 front right CCW, 6 rear left CW.
    "hexa-x": (
        (90.0, CW),
        (270.0, CCW),
        (330.0, CW),
        (150.0, CCW),
        (30.0, CCW),
        (210.0, CW),
    ),
    # PX4 hexarotor +: 1 front CW, 2 rear CCW, 3 rear left CW, 4 front right CCW,
    # 5 front left CCW, 6 rear right CW.
    "hexa-plus": (
        (0.0, CW),
        (180.0, CCW),
        (240.0, CW),
        (60.0, CCW),
        (300.0, CCW),
        (120.0, CW),
    ),
    # PX4 octorotor x (legacy mixer table; the same order as ArduPilot's AP_MotorsMatrix):
    # 1 front right CW, 2 rear left CW, 3 right front CCW, 4 rear right CCW, 5 front left CCW,
    # 6 left rear CCW, 7 left front CW, 8 right rear CW.
    "octa-x": (
        (22.5, CW),
        (202.5, CW),
        (67.5, CCW),
        (157.5, CCW),
        (337.5, CCW),
        (247.5, CCW),
        (292.5, CW),
        (112.5, CW),
    ),
    # PX4 octorotor + (src/lib/mixer/MultirotorMixer/geometries/octa_plus.toml): 1 front CW,
    # 2 rear CW, 3 front right CCW, 4 rear right CCW, 5 front left CCW, 6 rear left CCW,
    # 7 left CW, 8 right CW.
    "octa-plus": (
        (0.0, CW),
        (180.0, CW),
        (45.0, CCW),
        (135.0, CCW),
        (315.0, CCW),
        (225.0, CCW),
        (270.0, CW),
        (90.0, CW),
    ),
}


def multirotor(
    name: str,
    arms: Sequence[tuple[float, float]],
    arm_length: float,
    *,
    km: float = 0.016,
    curve: ThrustCurve | None = None,
    height: float = 0.0,
    mass: float = math.nan,
    inertia: tuple[float, float, float] = (math.nan, math.nan, math.nan),
    tau: float = 0.0,
    source: str = "standard frame",
) -> Vehicle:
    """A flat multirotor with fixed rotors all thrusting along body -z.

    Args:
        name: The vehicle's label.
        arms: (angle in degrees clockwise from the nose, spin) per motor, in output order.
        arm_length: Distance of each rotor from the body origin, m.
        km: Yaw moment per newton of thrust, m.
        curve: Command -> thrust curve of every motor (default: thrust in N).
        height: z of the rotor plane in the body frame, m (FRD: negative is above the origin).
        mass: kg.
        inertia: Diagonal inertia, kg m^2.
        tau: Rotor lag time constant, s.
        source: What to record as the source of the geometry.
    """
    c = curve or ThrustCurve()
    thrusters = tuple(
        Thruster(
            name=str(i + 1),
            position=(
                arm_length * math.cos(math.radians(angle)),
                arm_length * math.sin(math.radians(angle)),
                height,
            ),
            km=km,
            spin=spin,
            curve=c,
            tau=tau,
        )
        for i, (angle, spin) in enumerate(arms)
    )
    jx, jy, jz = inertia
    return Vehicle(
        name=name,
        thrusters=thrusters,
        mass=mass,
        inertia=((jx, 0.0, 0.0), (0.0, jy, 0.0), (0.0, 0.0, jz)),
        structure="generic",
        sources={"thrusters": source},
    )


def standard(name: str, arm_length: float = 0.25, **kwargs: Any) -> Vehicle:
    """A frame of :data:`FRAMES` by name (``"quad-x"``, ``"hexa-plus"``, ...).

    Args:
        name: A key of :data:`FRAMES`.
        arm_length: m.
        kwargs: Passed to :func:`multirotor`.

    Raises:
        KeyError: For an unknown frame name.
    """
    return multirotor(name, FRAMES[name], arm_length, source=f"standard frame {name}", **kwargs)

"""Vehicle descriptions: any multirotor as thrusters, tilt servos, curves, mass and inertia."""

from __future__ import annotations

from cubelog.vehicle.description import Servo, ThrustCurve, Thruster, Vehicle, cube

__all__ = ["Servo", "ThrustCurve", "Thruster", "Vehicle", "cube"]

"""A vehicle description for any multirotor: thrusters, tilt servos, curves, mass and inertia.

A :class:`Vehicle` is N :class:`Thruster` records plus S :class:`Servo` records, the mass and
the inertia. Each thruster has a position and a thrust axis in the body frame (FRD), optionally a
tilt axis driven by one servo, a yaw-moment coefficient and spin direction, and a thrust curve
(command -> N). Each servo has a curve (command -> rad). The paper's cube is one instance
(:func:`cube`); a standard quad-x, a hexa or a tilt-rotor is another.

Conventions (SI, body FRD):

- ``axis`` is the unit direction of the thrust *force on the vehicle* at zero tilt; a rotor that
  lifts points along ``(0, 0, -1)``.
- A tilt servo at angle ``a`` rotates the thrust direction about ``tilt_axis`` by ``a``
  (right-hand rule): ``u = R(tilt_axis, a) @ axis``.
- The rotor's reaction torque is ``spin * km * F * u``: ``km`` (m) is the yaw moment per newton of
  thrust, ``spin`` is +1 or -1. For the cube, ``km`` is the paper's xi and ``spin`` its s_i.
- The torque about a CoM ``p_c`` is ``sum_i ((r_i - p_c) x u_i + spin_i km_i u_i) F_i`` (Eq. 1).

``sources`` records where each number came from (``"cube default"``, ``"vehicle file"``,
``"log parameter CA_ROTOR0_PX"``, ...), keyed by a dotted field path such as
``"thrusters[0].position"``; ``cubelog info`` prints it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Literal

import numpy as np
import numpy.typing as npt

from cubelog.model.params import VehicleParams

FloatArray = npt.NDArray[np.float64]
Vec3 = tuple[float, float, float]
Mat3 = tuple[Vec3, Vec3, Vec3]

CommandUnit = Literal["newton", "normalized", "pwm"]
ServoUnit = Literal["rad", "normalized", "pwm"]
Structure = Literal["cube", "generic"]


@dataclass(frozen=True)
class ThrustCurve:
    """A thruster's command -> thrust curve.

    The command ``c`` is first normalised, ``x = (c - cmd_min) / (cmd_max - cmd_min)``, then mapped
    onto the spinning range, ``u = (x - spin_min) / (spin_max - spin_min)`` clipped to [0, 1], and
    the relative thrust is ``(1 - expo) u + expo u^2`` (PX4 ``THR_MDL_FAC``, ArduPilot
    ``MOT_THST_EXPO``), times ``max_thrust``. With ``unit="newton"`` the command already is the
    thrust in N and the curve is the identity.

    Attributes:
        unit: What the command is: thrust in N, a normalised [0, 1] value, or a PWM pulse (us).
        cmd_min, cmd_max: The command range (PWM: e.g. 1000 and 2000 us; normalised: 0 and 1).
        spin_min, spin_max: Fractions of the command range at zero and at full thrust
            (ArduPilot ``MOT_SPIN_MIN``/``MOT_SPIN_MAX``; PX4: 0 and 1).
        expo: Curvature of the thrust model, 0 (linear) to 1 (quadratic).
        max_thrust: Thrust at full command, N; NaN when the log does not say (then only thrust
            *ratios* are known, see :attr:`Vehicle.thrust_scale_known`).
    """

    unit: CommandUnit = "newton"
    cmd_min: float = 0.0
    cmd_max: float = 1.0
    spin_min: float = 0.0
    spin_max: float = 1.0
    expo: float = 0.0
    max_thrust: float = math.nan

    def thrust(self, command: npt.ArrayLike) -> FloatArray:
        """Thrust (N, or relative thrust when ``max_thrust`` is NaN) for commands (any shape)."""
        c = np.asarray(command, dtype=np.float64)
        if self.unit == "newton":
            return c.copy()
        rel = self.relative(c)
        return rel if math.isnan(self.max_thrust) else rel * self.max_thrust

    def relative(self, command: npt.ArrayLike) -> FloatArray:
        """Relative thrust in [0, 1] for commands (``unit`` other than ``"newton"``)."""
        c = np.asarray(command, dtype=np.float64)
        x = (c - self.cmd_min) / (self.cmd_max - self.cmd_min)
        u = np.clip((x - self.spin_min) / (self.spin_max - self.spin_min), 0.0, 1.0)
        return (1.0 - self.expo) * u + self.expo * u * u

    def command(self, thrust: npt.ArrayLike) -> FloatArray:
        """The command that gives ``thrust`` (N; relative when ``max_thrust`` is NaN): the inverse
        of :meth:`thrust` on its range, used by the autopilot-dialect writers."""
        t = np.asarray(thrust, dtype=np.float64)
        if self.unit == "newton":
            return t.copy()
        rel = t if math.isnan(self.max_thrust) else t / self.max_thrust
        rel = np.clip(rel, 0.0, 1.0)
        if self.expo > 0.0:
            a, b = self.expo, 1.0 - self.expo
            u = (-b + np.sqrt(b * b + 4.0 * a * rel)) / (2.0 * a)
        else:
            u = rel
        x = self.spin_min + u * (self.spin_max - self.spin_min)
        return self.cmd_min + x * (self.cmd_max - self.cmd_min)


@dataclass(frozen=True)
class Servo:
    """A tilt servo's command -> angle curve (linear between two points).

    Attributes:
        name: A label (``"th1"``, ``"SERVO5"``, ``"CA_SV_TL0"``).
        unit: What the command is: radians, a normalised [-1, 1] value, or a PWM pulse (us).
        cmd_min, cmd_max: Commands at the two ends.
        angle_min, angle_max: Angles at those commands, rad.
        tau: First-order lag time constant, s (0: none known).
        output: Column of the log's servo-output topic that drives it (an autopilot's output
            channel, 0-based); None: its own index.
    """

    name: str
    unit: ServoUnit = "rad"
    cmd_min: float = -1.0
    cmd_max: float = 1.0
    angle_min: float = -1.0
    angle_max: float = 1.0
    tau: float = 0.0
    output: int | None = None

    def angle(self, command: npt.ArrayLike) -> FloatArray:
        """Servo angle, rad, for commands (any shape)."""
        c = np.asarray(command, dtype=np.float64)
        if self.unit == "rad":
            return c.copy()
        k = (self.angle_max - self.angle_min) / (self.cmd_max - self.cmd_min)
        return self.angle_min + (c - self.cmd_min) * k

    def command(self, angle: npt.ArrayLike) -> FloatArray:
        """The command for an angle (inverse of :meth:`angle`)."""
        a = np.asarray(angle, dtype=np.float64)
        if self.unit == "rad":
            return a.copy()
        k = (self.cmd_max - self.cmd_min) / (self.angle_max - self.angle_min)
        return self.cmd_min + (a - self.angle_min) * k


@dataclass(frozen=True)
class Thruster:
    """One thruster (a rotor, or a coaxial pair acting as one).

    Attributes:
        name: A label (``"1"``, ``"motor 3"``).
        position: Point of thrust in the body frame, m (FRD, from the body origin).
        axis: Unit thrust direction on the vehicle at zero tilt (lift: ``(0, 0, -1)``).
        km: Yaw reaction moment per newton of thrust, m.
        spin: +1 or -1: the reaction torque is ``spin * km * F * u``.
        curve: Command -> thrust.
        servo: Index into :attr:`Vehicle.servos` of the servo that tilts it, or None (fixed).
        tilt_axis: Unit axis the servo rotates the thrust about (body frame); None when fixed.
        tau: Rotor first-order lag time constant, s (0: none known).
        output: Column of the log's motor-output topic that drives it (an autopilot's output
            channel, 0-based: ArduPilot's ``SERVOn_FUNCTION``, PX4's ``PWM_MAIN_FUNCn``);
            None: its own index.
    """

    name: str
    position: Vec3
    axis: Vec3 = (0.0, 0.0, -1.0)
    km: float = 0.0
    spin: float = 1.0
    curve: ThrustCurve = field(default_factory=ThrustCurve)
    servo: int | None = None
    tilt_axis: Vec3 | None = None
    tau: float = 0.0
    output: int | None = None


@dataclass(frozen=True)
class Vehicle:
    """A multirotor: thrusters, servos, mass and inertia, and where each number came from.

    Attributes:
        name: A label (``"cube"``, ``"quad-x"``, the autopilot's frame name).
        thrusters: The N thrusters, in the order of the log's thrust columns.
        servos: The S tilt servos, in the order of the log's servo columns.
        mass: kg (NaN when unknown).
        inertia: 3x3 inertia about the CoM, kg m^2, body FRD (NaN entries when unknown).
        structure: ``"cube"`` when the vehicle has the paper's structure (four thrusters on two
            tilt axes, Eq. 6), which the ESC and the two-step allocation replay need;
            ``"generic"`` otherwise.
        sources: Where each number came from, keyed by a dotted field path.
    """

    name: str
    thrusters: tuple[Thruster, ...]
    servos: tuple[Servo, ...] = ()
    mass: float = math.nan
    inertia: Mat3 = ((math.nan, 0.0, 0.0), (0.0, math.nan, 0.0), (0.0, 0.0, math.nan))
    structure: Structure = "generic"
    sources: dict[str, str] = field(default_factory=dict, compare=False)

    @property
    def n_thrusters(self) -> int:
        """N."""
        return len(self.thrusters)

    @property
    def thrust_scale_known(self) -> bool:
        """Whether every thruster's curve gives newtons (else only thrust ratios are known)."""
        return all(
            t.curve.unit == "newton" or not math.isnan(t.curve.max_thrust) for t in self.thrusters
        )

    def positions(self) -> FloatArray:
        """(N, 3) thruster positions, m."""
        return np.array([t.position for t in self.thrusters], dtype=np.float64)

    def directions(self, servo_angles: npt.ArrayLike | None = None) -> FloatArray:
        """Unit thrust directions for servo angles.

        Args:
            servo_angles: (n, S) angles, rad, or None (all servos at zero).

        Returns:
            (n, N, 3) directions ((1, N, 3) when ``servo_angles`` is None).
        """
        ang = (
            np.zeros((1, len(self.servos)))
            if servo_angles is None
            else np.atleast_2d(np.asarray(servo_angles, dtype=np.float64))
        )
        n = ang.shape[0]
        out = np.empty((n, self.n_thrusters, 3))
        for i, t in enumerate(self.thrusters):
            axis = np.asarray(t.axis, dtype=np.float64)
            if t.servo is None or t.tilt_axis is None:
                out[:, i, :] = axis
                continue
            k = np.asarray(t.tilt_axis, dtype=np.float64)
            a = ang[:, t.servo][:, None]
            # Rodrigues: u = v cos a + (k x v) sin a + k (k . v)(1 - cos a)
            out[:, i, :] = (
                axis * np.cos(a)
                + np.cross(k, axis) * np.sin(a)
                + k * (k @ axis) * (1.0 - np.cos(a))
            )
        return out

    def force_torque(
        self,
        thrust: npt.ArrayLike,
        servo_angles: npt.ArrayLike | None = None,
        com: npt.ArrayLike = (0.0, 0.0, 0.0),
    ) -> tuple[FloatArray, FloatArray]:
        """Body force and torque about ``com`` (Eq. 1 generalised), vectorised over samples.

        Args:
            thrust: (n, N) thrusts, N.
            servo_angles: (n, S) servo angles, rad (None: fixed thrusters / all at zero).
            com: CoM in the body frame, m.

        Returns:
            Force (n, 3), N, and torque (n, 3), N m, body FRD.
        """
        f = np.atleast_2d(np.asarray(thrust, dtype=np.float64))
        u = self.directions(servo_angles)
        lever = self.positions() - np.asarray(com, dtype=np.float64)
        moment = np.cross(lever[None, :, :], u) + (
            np.array([t.spin * t.km for t in self.thrusters])[None, :, None] * u
        )
        force = np.einsum("nij,ni->nj", u, f)
        torque = np.einsum("nij,ni->nj", moment, f)
        return force, torque

    def common_axis(self) -> FloatArray | None:
        """The body axis along which every thrust points, when the vehicle has one.

        A vehicle whose thrusters are all fixed and parallel (a standard quad, hexa or octa)
        can only produce force along that axis, so the CoM component along it is not observable
        from the torque balance. Returns None for a vehicle with tilting or canted thrusters.
        """
        if any(t.servo is not None for t in self.thrusters):
            return None
        axes = np.array([t.axis for t in self.thrusters], dtype=np.float64)
        axes /= np.linalg.norm(axes, axis=1, keepdims=True)
        if np.all(np.abs(axes @ axes[0]) > 1.0 - 1e-9):
            return axes[0]
        return None


def cube(vehicle: VehicleParams | None = None) -> Vehicle:
    """The paper's cube (Eqs. 1-6) as a :class:`Vehicle`.

    Thrusters 1 and 3 tilt about body x with servo th1, 2 and 4 about body y with th2; positions
    ``[r, 0, l]``, ``[0, -r, -l]``, ``[-r, 0, l]``, ``[0, r, -l]``; spins +1, -1, +1, -1;
    ``km`` is xi.
    Commands are thrusts in N and servo angles in rad.

    Args:
        vehicle: The hardware parameters (default: Table 1).
    """
    vp = vehicle or VehicleParams()
    r, l, xi = vp.r, vp.l, vp.xi
    layout = (
        ("1", (r, 0.0, l), 1.0, 0, (1.0, 0.0, 0.0)),
        ("2", (0.0, -r, -l), -1.0, 1, (0.0, 1.0, 0.0)),
        ("3", (-r, 0.0, l), 1.0, 0, (1.0, 0.0, 0.0)),
        ("4", (0.0, r, -l), -1.0, 1, (0.0, 1.0, 0.0)),
    )
    thrusters = tuple(
        Thruster(
            name=name,
            position=pos,
            km=xi,
            spin=spin,
            servo=servo,
            tilt_axis=tilt,
            tau=vp.rotor_tau,
        )
        for name, pos, spin, servo, tilt in layout
    )
    servos = (
        Servo("th1", angle_min=-vp.servo_limit, angle_max=vp.servo_limit, tau=vp.servo_tau),
        Servo("th2", angle_min=-vp.servo_limit, angle_max=vp.servo_limit, tau=vp.servo_tau),
    )
    jx, jy, jz = vp.inertia
    return Vehicle(
        name="cube",
        thrusters=thrusters,
        servos=servos,
        mass=vp.mass,
        inertia=((jx, 0.0, 0.0), (0.0, jy, 0.0), (0.0, 0.0, jz)),
        structure="cube",
        sources={"*": "cube default (Table 1, cubelog/model/params.py)"},
    )

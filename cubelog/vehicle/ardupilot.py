"""A :class:`Vehicle` from ArduPilot's parameters (DataFlash ``PARM``, MAVLink ``PARAM_VALUE``).

- ``FRAME_CLASS`` / ``FRAME_TYPE`` name a motor matrix of ``libraries/AP_Motors/
  AP_MotorsMatrix.cpp``; the quad (``+``, ``X``, ``H``), hexa and octa (``+``, ``X``) tables are
  in :data:`MATRICES` (angle in degrees clockwise from the nose, spin; in output order). The arm
  length is not a parameter: it is assumed (:data:`ASSUMED_ARM_M`) and named as missing.
- ``SERVOn_FUNCTION`` = 33..40 (82..85) puts motor 1..8 (9..12) on output ``n``: the thrust column
  of motor k is ``RCOU.Cn`` / ``SERVO_OUTPUT_RAW.servon_raw``.
- ``MOT_PWM_MIN``/``MOT_PWM_MAX`` (us; 0: the motor channel's ``SERVOn_MIN``/``MAX``),
  ``MOT_SPIN_MIN``/``MOT_SPIN_MAX`` (fractions of that range where thrust starts / is full) and
  ``MOT_THST_EXPO`` give the curve of ``AP_MotorsMulticopter``: ``thrust = (1 - expo) u +
  expo u^2`` with ``u`` the throttle between spin min and max. ArduPilot logs no thrust in
  newtons: only thrust *ratios* are known, which is all a CoM offset needs.
  ``MOT_THST_HOVER`` (the learnt hover throttle) is shown; with the mass it would give the scale.
- A QuadPlane uses ``Q_FRAME_CLASS``/``Q_FRAME_TYPE`` and ``Q_M_*`` the same way.

ArduPilot's fully-actuated frames (``FRAME_CLASS`` 15, 16, 17) are defined by Lua scripts: no
standard parameter gives their geometry. A log of such a frame with four motors and two script
outputs (``SERVOn_FUNCTION`` 94.., ``Script1``..) is read as the default cube (Table 1), with a
note naming what is assumed.
"""

from __future__ import annotations

import math
from collections.abc import Mapping

from cubelog.model.params import VehicleParams
from cubelog.vehicle.description import Servo, ThrustCurve, Thruster, Vehicle, cube
from cubelog.vehicle.frames import CCW, CW, multirotor
from cubelog.vehicle.record import LogVehicle

FRAME_CLASSES: dict[int, str] = {
    0: "undefined",
    1: "quad",
    2: "hexa",
    3: "octa",
    4: "octaquad",
    5: "Y6",
    6: "heli",
    7: "tri",
    8: "singlecopter",
    9: "coaxcopter",
    10: "bicopter",
    11: "heli dual",
    12: "dodecahexa",
    13: "heli quad",
    14: "deca",
    15: "scripting matrix",
    16: "6DoF scripting",
    17: "dynamic scripting matrix",
}
"""``FRAME_CLASS`` values (AP_Motors_Class.h ``motor_frame_class``)."""

FRAME_TYPES = {0: "plus", 1: "x", 3: "h"}
SCRIPTED_CLASSES = frozenset({15, 16, 17})

# AP_MotorsMatrix.cpp, setup_quad/hexa/octa_matrix: (angle deg, yaw factor) per motor 1..N.
# Yaw factor CCW is a counter-clockwise rotor (spin -1 in cubelog), CW +1.
MATRICES: dict[tuple[int, int], tuple[tuple[float, float], ...]] = {
    (1, 0): ((90, CCW), (-90, CCW), (0, CW), (180, CW)),
    (1, 1): ((45, CCW), (-135, CCW), (-45, CW), (135, CW)),
    (1, 3): ((45, CW), (-135, CW), (-45, CCW), (135, CCW)),
    (2, 0): ((0, CW), (180, CCW), (-120, CW), (60, CCW), (-60, CCW), (120, CW)),
    (2, 1): ((90, CW), (-90, CCW), (-30, CW), (150, CCW), (30, CCW), (-150, CW)),
    (3, 0): (
        (0, CW),
        (180, CW),
        (45, CCW),
        (135, CCW),
        (-45, CCW),
        (-135, CCW),
        (-90, CW),
        (90, CW),
    ),
    (3, 1): (
        (22.5, CW),
        (-157.5, CW),
        (67.5, CCW),
        (157.5, CCW),
        (-22.5, CCW),
        (-112.5, CCW),
        (-67.5, CW),
        (112.5, CW),
    ),
}
ASSUMED_ARM_M = 0.25
ASSUMED_KM_M = 0.016


def motor_function(k: int) -> int:
    """``SERVOn_FUNCTION`` value of motor ``k`` (1-based): 33..40, then 82..85."""
    return 32 + k if k <= 8 else 73 + k


SCRIPT_FUNCTIONS = range(94, 110)
"""``SERVOn_FUNCTION`` Script1..Script16 (outputs a Lua script drives)."""


def _channels(params: Mapping[str, float], functions: range | list[int]) -> dict[int, int]:
    """Function -> 0-based output channel for the given functions, from SERVOn_FUNCTION."""
    out: dict[int, int] = {}
    for n in range(1, 33):
        f = params.get(f"SERVO{n}_FUNCTION")
        if f is not None and int(f) in functions and int(f) not in out:
            out[int(f)] = n - 1
    return out


def _curve(
    params: Mapping[str, float], m: str, ch: int, notes: list[str], max_thrust: float
) -> ThrustCurve:
    lo = params.get(f"{m}PWM_MIN", 0.0)
    hi = params.get(f"{m}PWM_MAX", 0.0)
    if not (lo > 0 and hi > lo):
        lo = params.get(f"SERVO{ch + 1}_MIN", 1100.0)
        hi = params.get(f"SERVO{ch + 1}_MAX", 1900.0)
        notes.append(
            f"{m}PWM_MIN/MAX unset: motor on output {ch + 1} uses SERVO{ch + 1}_MIN/MAX "
            f"{lo:g}..{hi:g} us"
        )
    return ThrustCurve(
        "pwm",
        float(lo),
        float(hi),
        float(params.get(f"{m}SPIN_MIN", 0.15)),
        float(params.get(f"{m}SPIN_MAX", 0.95)),
        float(params.get(f"{m}THST_EXPO", 0.65)),
        max_thrust,
    )


def _sources(m: str, sources: dict[str, str]) -> None:
    sources["thrusters[*].output"] = "SERVOn_FUNCTION (33.. = motor 1..)"
    sources["thrusters[*].curve"] = (
        f"{m}PWM_MIN/MAX (us), {m}SPIN_MIN/MAX, {m}THST_EXPO (AP_MotorsMulticopter thrust curve)"
    )


def from_params(params: Mapping[str, float]) -> LogVehicle:
    """The vehicle ArduPilot's parameters describe.

    Args:
        params: The log's parameters.

    Returns:
        The vehicle with its sources, or why there is none.
    """
    if "FRAME_CONFIG" in params and "FRAME_CLASS" not in params:
        return LogVehicle(
            "ardupilot",
            reason=f"not a multirotor: ArduSub (FRAME_CONFIG {int(params['FRAME_CONFIG'])}); "
            "no CoM estimate is possible from a thrust balance in water",
        )
    prefix = "Q_" if "FRAME_CLASS" not in params and "Q_FRAME_CLASS" in params else ""
    m = "Q_M_" if prefix else "MOT_"
    if f"{prefix}FRAME_CLASS" not in params:
        motors = _channels(params, [motor_function(k) for k in range(1, 13)])
        if not motors:
            return LogVehicle(
                "ardupilot",
                reason="not a multirotor: no FRAME_CLASS and no SERVOn_FUNCTION drives a motor "
                "(33..40): a plane or rover; no CoM estimate is possible",
            )
        return LogVehicle(
            "ardupilot",
            reason="no FRAME_CLASS: give a vehicle file (thrusters[i].position, ...)",
        )
    fc = int(params[f"{prefix}FRAME_CLASS"])
    ft = int(params.get(f"{prefix}FRAME_TYPE", 1))
    cls_name = FRAME_CLASSES.get(fc, f"class {fc}")
    if fc in SCRIPTED_CLASSES:
        return _scripted(params, fc, cls_name, m)
    table = MATRICES.get((fc, ft))
    if table is None:
        return LogVehicle(
            "ardupilot",
            reason=f"{prefix}FRAME_CLASS {fc} ({cls_name}) / {prefix}FRAME_TYPE {ft}: not a "
            "standard quad, hexa or octa layout cubelog knows; give a vehicle file",
        )
    notes: list[str] = []
    sources: dict[str, str] = {}
    n = len(table)
    chans = _channels(params, [motor_function(k) for k in range(1, n + 1)])
    base = multirotor(
        "ardupilot", [((a % 360.0), s) for a, s in table], ASSUMED_ARM_M, km=ASSUMED_KM_M
    )
    thrusters = []
    for k, t in enumerate(base.thrusters, start=1):
        ch = chans.get(motor_function(k))
        if ch is None:
            notes.append(f"no SERVOn_FUNCTION = {motor_function(k)}: motor {k} on output {k}")
            ch = k - 1
        thrusters.append(
            Thruster(
                name=str(k),
                position=t.position,
                km=t.km,
                spin=t.spin,
                curve=_curve(params, m, ch, notes, math.nan),
                output=ch,
            )
        )
    sources["thrusters[*].position/spin"] = (
        f"{prefix}FRAME_CLASS {fc} ({cls_name}), {prefix}FRAME_TYPE {ft} "
        f"({FRAME_TYPES.get(ft, ft)}): AP_MotorsMatrix motor order"
    )
    _sources(m, sources)
    notes.append(
        f"arm length {ASSUMED_ARM_M} m and km {ASSUMED_KM_M} m assumed: the CoM estimate scales "
        "with the arm length"
    )
    hover = params.get(f"{m}THST_HOVER")
    missing = [
        "ArduPilot has no arm-length parameter: thrusters[i].position",
        "ArduPilot logs no thrust in N: thrusters[i].curve.max_thrust (relative thrust used: the "
        "CoM follows from thrust ratios"
        + (f"; {m}THST_HOVER {hover:.3f} with the mass would give the scale)" if hover else ")"),
        "ArduPilot logs no vehicle mass or inertia: vehicle-file keys mass and inertia",
    ]
    vehicle = Vehicle(
        name=f"ArduPilot {cls_name}-{FRAME_TYPES.get(ft, ft)}",
        thrusters=tuple(thrusters),
        sources=sources,
    )
    return LogVehicle("ardupilot", vehicle, missing=tuple(missing), notes=tuple(notes))


def _scripted(params: Mapping[str, float], fc: int, cls_name: str, m: str) -> LogVehicle:
    """A scripted frame: the default cube when the outputs fit it (4 motors, 2 script servos)."""
    motors = _channels(params, [motor_function(k) for k in range(1, 13)])
    scripts = _channels(params, SCRIPT_FUNCTIONS)
    if len(motors) != 4 or len(scripts) != 2:
        return LogVehicle(
            "ardupilot",
            reason=f"FRAME_CLASS {fc} ({cls_name}): its geometry is defined by a Lua script, "
            f"not by parameters, and its {len(motors)} motors and {len(scripts)} script outputs "
            "do not fit the cube; give a vehicle file",
        )
    vp = VehicleParams()
    base = cube(vp)
    notes: list[str] = []
    thrusters = tuple(
        Thruster(
            name=t.name,
            position=t.position,
            axis=t.axis,
            km=t.km,
            spin=t.spin,
            curve=_curve(params, m, motors[motor_function(k)], notes, vp.thrust_max),
            servo=t.servo,
            tilt_axis=t.tilt_axis,
            tau=t.tau,
            output=motors[motor_function(k)],
        )
        for k, t in enumerate(base.thrusters, start=1)
    )
    servos = []
    for (_func, ch), s in zip(sorted(scripts.items()), base.servos, strict=True):
        servos.append(
            Servo(
                s.name,
                unit="pwm",
                cmd_min=params.get(f"SERVO{ch + 1}_MIN", 1100.0),
                cmd_max=params.get(f"SERVO{ch + 1}_MAX", 1900.0),
                angle_min=-vp.servo_limit,
                angle_max=vp.servo_limit,
                tau=s.tau,
                output=ch,
            )
        )
    sources = {
        "*": "cube default (Table 1, cubelog/model/params.py)",
        "servos[*]": "SERVOn_FUNCTION 94.. (Script1..) outputs, SERVOn_MIN/MAX",
    }
    _sources(m, sources)
    note = (
        f"FRAME_CLASS {fc} ({cls_name}) has no geometry parameters (scripted): 4 motors + 2 "
        f"script servos read as the default cube (Table 1), max thrust {vp.thrust_max:g} N, "
        f"servo +-{vp.servo_limit:g} rad over SERVOn_MIN..MAX"
    )
    vehicle = Vehicle(
        name="cube (ArduPilot scripted frame)",
        thrusters=thrusters,
        servos=tuple(servos),
        mass=base.mass,
        inertia=base.inertia,
        structure="cube",
        sources=sources,
    )
    return LogVehicle("ardupilot", vehicle, notes=(note,))

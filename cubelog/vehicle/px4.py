"""A :class:`Vehicle` from PX4's parameters (ULog, or any log that carries them).

PX4 >= 1.13 logs its control-allocation geometry (``src/modules/control_allocator/
ActuatorEffectiveness/ActuatorEffectivenessRotors.cpp`` and ``ActuatorEffectivenessTilts.cpp``):

- ``CA_ROTOR_COUNT``; per rotor ``CA_ROTORn_PX/PY/PZ`` (m, body FRD), ``CA_ROTORn_AX/AY/AZ`` (thrust
  axis; absent for a plain multirotor, whose axis is fixed upwards ``(0, 0, -1)``),
  ``CA_ROTORn_CT`` (N: PX4 models the thrust as ``CT * u`` with ``u`` the ``actuator_motors``
  control in [0, 1]) and ``CA_ROTORn_KM`` (m; PX4's moment is ``CT (r x a) - CT KM a``, so
  ``KM > 0`` is a counter-clockwise rotor; in cubelog's convention ``spin * km = -KM``);
- ``CA_ROTORn_TILT``: the 1-based tilt servo of the rotor (0: none); per tilt servo
  ``CA_SV_TLj_MINA/MAXA`` (deg, at servo control -1 and +1) and ``CA_SV_TLj_TD`` (the tilt
  direction, deg from the nose: PX4 tilts the thrust axis by the angle towards that direction,
  ``tiltedAxis``), so cubelog's tilt axis is ``(sin TD, -cos TD, 0)``;
- ``THR_MDL_FAC``: PX4 applies it between ``actuator_motors`` (thrust, linear) and the PWM of
  ``actuator_outputs`` (``FunctionMotors``), so it is the expo of the PWM curve only;
- ``PWM_MAIN_FUNCn`` (101 + i: motor i+1, 201 + j: servo j+1) and ``PWM_MAIN_MINn/MAXn`` give the
  PWM channel and range of each motor; older PX4 used ``PWM_MIN``/``PWM_MAX`` for all channels.

Older PX4 logs have no ``CA_*``: the frame then comes from ``SYS_AUTOSTART`` (the airframe
number's range, PX4's airframe reference) and ``MAV_TYPE``, with a standard motor order
(:data:`cubelog.vehicle.frames.FRAMES`) and an assumed arm length.
"""

from __future__ import annotations

import math
from collections.abc import Collection, Mapping

from cubelog.vehicle.description import Servo, ThrustCurve, Thruster, Vehicle
from cubelog.vehicle.frames import FRAMES
from cubelog.vehicle.record import LogVehicle, structure_of

CA_AIRFRAMES: dict[int, str] = {
    0: "multirotor",
    1: "fixed wing",
    2: "standard VTOL",
    3: "tiltrotor VTOL",
    4: "tailsitter VTOL",
    5: "rover (Ackermann)",
    6: "rover (differential)",
    7: "motors (6DOF)",
    8: "multirotor with tilt",
    9: "custom",
    10: "helicopter (tail ESC)",
    11: "helicopter (tail servo)",
    12: "helicopter (coaxial)",
}
"""PX4's ``CA_AIRFRAME`` values (control_allocator module.yaml)."""

MULTIROTOR_AIRFRAMES = frozenset({0, 7, 8, 9})
"""``CA_AIRFRAME`` values whose rotors alone hold the vehicle up (VTOLs fly as multirotors only
part of the time: they are read too, with a note)."""

MAV_TYPES: dict[int, str] = {
    1: "fixed wing",
    2: "quadrotor",
    3: "coaxial helicopter",
    4: "helicopter",
    10: "ground rover",
    11: "surface boat",
    12: "submarine",
    13: "hexarotor",
    14: "octorotor",
    15: "tricopter",
    19: "VTOL tailsitter (duo)",
    20: "VTOL tailsitter (quad)",
    21: "VTOL tiltrotor",
    22: "VTOL (fixed rotors)",
}
"""MAVLink ``MAV_TYPE`` values PX4 sets (``MAV_TYPE`` parameter)."""

# SYS_AUTOSTART ranges of PX4's airframe numbering -> standard frame (None: not a multirotor)
AUTOSTART_RANGES: tuple[tuple[int, int, str | None, str], ...] = (
    (1000, 1999, None, "simulation (HIL/SIH) airframe"),
    (2000, 2999, None, "fixed wing"),
    (3000, 3999, None, "flying wing"),
    (4000, 4999, "quad-x", "quadrotor x"),
    (5000, 5999, "quad-plus", "quadrotor +"),
    (6000, 6999, "hexa-x", "hexarotor x"),
    (7000, 7999, "hexa-plus", "hexarotor +"),
    (8000, 8999, "octa-x", "octorotor x"),
    (9000, 9999, "octa-plus", "octorotor +"),
    (10000, 10999, "quad-x", "quadrotor wide (x motor order)"),
    (11000, 11999, None, "hexarotor coaxial"),
    (12000, 12999, None, "octorotor coaxial"),
    (13000, 13999, None, "VTOL"),
    (14000, 14999, None, "tricopter"),
    (15000, 16999, None, "helicopter"),
    (50000, 59999, None, "rover"),
    (60000, 69999, None, "boat"),
)

MAV_TYPE_FRAMES = {2: "quad-x", 13: "hexa-x", 14: "octa-x"}
ASSUMED_ARM_M = 0.25
ASSUMED_KM_M = 0.05
"""PX4's default ``CA_ROTORn_KM`` (m)."""


def _has_topic(topics: Collection[str], name: str) -> bool:
    return any(t.split("[")[0] == name for t in topics)


def _pwm_channels(
    params: Mapping[str, float], n: int, notes: list[str], sources: dict[str, str]
) -> list[tuple[int, float, float]]:
    """(0-based output channel, PWM min, PWM max) of each of ``n`` motors."""
    funcs = {
        int(params[f"PWM_MAIN_FUNC{k}"]): k for k in range(1, 17) if f"PWM_MAIN_FUNC{k}" in params
    }
    out: list[tuple[int, float, float]] = []
    if any(101 + i in funcs for i in range(n)):
        sources["thrusters[*].output"] = "PWM_MAIN_FUNCn = 101 + motor index"
        sources["thrusters[*].curve.cmd_min/cmd_max"] = "PWM_MAIN_MINn/MAXn (us)"
        for i in range(n):
            k = funcs.get(101 + i)
            if k is None:
                notes.append(f"motor {i + 1} has no PWM_MAIN_FUNCn = {101 + i}: output {i} assumed")
                k = i + 1
            out.append(
                (
                    k - 1,
                    params.get(f"PWM_MAIN_MIN{k}", 1000.0),
                    params.get(f"PWM_MAIN_MAX{k}", 2000.0),
                )
            )
        return out
    lo, hi = params.get("PWM_MIN"), params.get("PWM_MAX")
    if lo is None or hi is None:
        notes.append("no PWM_MIN/PWM_MAX: a PWM range of 1000..2000 us assumed")
        lo, hi = 1000.0, 2000.0
    else:
        sources["thrusters[*].curve.cmd_min/cmd_max"] = "PWM_MIN/PWM_MAX (us)"
    sources["thrusters[*].output"] = "motor i on output i (PX4 before PWM_MAIN_FUNCn)"
    return [(i, lo, hi) for i in range(n)]


def _curves(
    params: Mapping[str, float],
    n: int,
    motors_topic: bool,
    ct: list[float],
    notes: list[str],
    sources: dict[str, str],
) -> list[tuple[int, ThrustCurve]]:
    """(output column, curve) per motor for the topic the presets read."""
    if motors_topic:
        sources["thrusters[*].curve"] = (
            "actuator_motors.control in [0, 1] is the thrust fraction (THR_MDL_FAC acts after it)"
        )
        return [(i, ThrustCurve("normalized", 0.0, 1.0, 0.0, 1.0, 0.0, ct[i])) for i in range(n)]
    expo = params.get("THR_MDL_FAC")
    if expo is None:
        notes.append("no THR_MDL_FAC (older PX4): thrust taken as linear in PWM")
        expo = 0.0
    else:
        sources["thrusters[*].curve.expo"] = "THR_MDL_FAC"
    chans = _pwm_channels(params, n, notes, sources)
    return [
        (ch, ThrustCurve("pwm", lo, hi, 0.0, 1.0, float(expo), ct[i]))
        for i, (ch, lo, hi) in enumerate(chans)
    ]


def _not_multirotor(params: Mapping[str, float], what: str) -> LogVehicle:
    mt = params.get("MAV_TYPE")
    mav = "" if mt is None else f", MAV_TYPE {int(mt)} ({MAV_TYPES.get(int(mt), 'other')})"
    return LogVehicle(
        "px4",
        reason=f"not a multirotor: {what}{mav}; no CoM estimate is possible from its thrust "
        "balance",
    )


def from_params(params: Mapping[str, float], topics: Collection[str] = ()) -> LogVehicle:
    """The vehicle PX4's parameters describe.

    Args:
        params: The log's parameters.
        topics: The log's topic names (``actuator_motors[0]`` present: curves for it; else for
            ``actuator_outputs``, PWM).

    Returns:
        The vehicle with its sources, or why there is none.
    """
    if "CA_ROTOR_COUNT" in params:
        return _from_ca(params, topics)
    return _from_frame(params, topics)


def _from_ca(params: Mapping[str, float], topics: Collection[str]) -> LogVehicle:
    notes: list[str] = []
    missing: list[str] = []
    sources: dict[str, str] = {}
    af = int(params.get("CA_AIRFRAME", 0))
    af_name = CA_AIRFRAMES.get(af, f"type {af}")
    if af not in MULTIROTOR_AIRFRAMES and af not in (2, 3, 4):
        return _not_multirotor(params, f"CA_AIRFRAME {af} ({af_name})")
    n = int(params["CA_ROTOR_COUNT"])
    if n < 3:
        return _not_multirotor(params, f"CA_AIRFRAME {af} ({af_name}) with {n} rotor(s)")
    if af in (2, 3, 4):
        notes.append(f"CA_AIRFRAME {af} ({af_name}): the rotors hold it up in hover only")
    sources["thrusters[*].position"] = "CA_ROTORn_PX/PY/PZ"
    has_axis = "CA_ROTOR0_AX" in params
    sources["thrusters[*].axis"] = (
        "CA_ROTORn_AX/AY/AZ" if has_axis else "PX4 multirotor: axis fixed upwards (0, 0, -1)"
    )
    sources["thrusters[*].km/spin"] = "CA_ROTORn_KM (spin * km = -KM)"
    ct = [params.get(f"CA_ROTOR{i}_CT", math.nan) for i in range(n)]
    sources["thrusters[*].curve.max_thrust"] = "CA_ROTORn_CT (N at full command)"
    n_tilt = int(params.get("CA_SV_TL_COUNT", 0))
    servos: list[Servo] = []
    tilt_axes: list[tuple[float, float, float]] = []
    for j in range(n_tilt):
        lo = params.get(f"CA_SV_TL{j}_MINA", 0.0)
        hi = params.get(f"CA_SV_TL{j}_MAXA", 90.0)
        td = math.radians(params.get(f"CA_SV_TL{j}_TD", 0.0))
        servos.append(
            Servo(
                f"CA_SV_TL{j}",
                unit="normalized",
                cmd_min=-1.0,
                cmd_max=1.0,
                angle_min=math.radians(lo),
                angle_max=math.radians(hi),
                output=j,
            )
        )
        tilt_axes.append((round(math.sin(td), 12), round(-math.cos(td), 12), 0.0))
    if servos:
        sources["servos[*]"] = (
            "CA_SV_TLj_MINA/MAXA (deg at control -1/+1), CA_SV_TLj_TD (tilt direction), "
            "actuator_servos.control[j]"
        )
        sources["thrusters[*].servo"] = "CA_ROTORn_TILT (1-based tilt servo)"
    curves = _curves(params, n, _has_topic(topics, "actuator_motors"), ct, notes, sources)
    thrusters = []
    for i in range(n):
        pos = tuple(params.get(f"CA_ROTOR{i}_P{a}", 0.0) for a in "XYZ")
        axis = (
            tuple(params.get(f"CA_ROTOR{i}_A{a}", 0.0) for a in "XYZ")
            if has_axis
            else (0.0, 0.0, -1.0)
        )
        km_px4 = params.get(f"CA_ROTOR{i}_KM", 0.0)
        tilt = int(params.get(f"CA_ROTOR{i}_TILT", 0)) - 1
        servo = tilt if 0 <= tilt < n_tilt else None
        out, curve = curves[i]
        thrusters.append(
            Thruster(
                name=str(i + 1),
                position=(float(pos[0]), float(pos[1]), float(pos[2])),
                axis=(0.0, 0.0, -1.0)
                if servo is not None
                else (float(axis[0]), float(axis[1]), float(axis[2])),
                km=abs(km_px4),
                spin=-1.0 if km_px4 > 0 else 1.0,
                curve=curve,
                servo=servo,
                tilt_axis=None if servo is None else tilt_axes[servo],
                output=out,
            )
        )
    if any(math.isnan(c) for c in ct):
        missing.append(
            "CA_ROTORn_CT not logged: thrusters[i].curve.max_thrust (relative thrust used)"
        )
    missing += _mass_missing()
    vehicle = Vehicle(
        name=f"PX4 {af_name}",
        thrusters=tuple(thrusters),
        servos=tuple(servos),
        structure=structure_of(tuple(thrusters), len(servos)),
        sources=sources,
    )
    return LogVehicle("px4", vehicle, missing=tuple(missing), notes=tuple(notes))


def _mass_missing() -> list[str]:
    return [
        "PX4 logs no vehicle mass or inertia: vehicle-file keys mass and inertia",
    ]


def _from_frame(params: Mapping[str, float], topics: Collection[str]) -> LogVehicle:
    """Older PX4: a standard frame named by SYS_AUTOSTART / MAV_TYPE."""
    from cubelog.vehicle.frames import multirotor

    notes: list[str] = []
    sources: dict[str, str] = {}
    auto = params.get("SYS_AUTOSTART")
    mt = params.get("MAV_TYPE")
    frame: str | None = None
    label = ""
    if auto is not None and auto > 0:
        for lo, hi, name, what in AUTOSTART_RANGES:
            if lo <= auto <= hi:
                if name is None:
                    return _not_multirotor(params, f"SYS_AUTOSTART {int(auto)} ({what})")
                frame, label = name, f"SYS_AUTOSTART {int(auto)} ({what})"
                break
    if frame is None and mt is not None:
        frame = MAV_TYPE_FRAMES.get(int(mt))
        if frame is None:
            what = MAV_TYPES.get(int(mt), "other")
            return _not_multirotor(params, f"MAV_TYPE {int(mt)} ({what})")
        label = f"MAV_TYPE {int(mt)} ({MAV_TYPES[int(mt)]})"
    if frame is None:
        return LogVehicle(
            "px4",
            reason="no CA_ROTOR_COUNT, SYS_AUTOSTART or MAV_TYPE: give a vehicle file "
            "(thrusters[i].position, ...)",
        )
    n = len(FRAMES[frame])
    ct = [math.nan] * n
    curves = _curves(params, n, _has_topic(topics, "actuator_motors"), ct, notes, sources)
    base = multirotor(frame, FRAMES[frame], ASSUMED_ARM_M, km=ASSUMED_KM_M)
    thrusters = tuple(
        Thruster(
            name=t.name,
            position=t.position,
            axis=t.axis,
            km=t.km,
            spin=t.spin,
            curve=curves[i][1],
            output=curves[i][0],
        )
        for i, t in enumerate(base.thrusters)
    )
    sources["thrusters[*].position/spin"] = (
        f"standard frame {frame} from {label} (PX4 motor order, cubelog.vehicle.frames)"
    )
    notes.append(
        f"arm length {ASSUMED_ARM_M} m and KM {ASSUMED_KM_M} m assumed (no CA_ROTORn_*): the "
        "CoM estimate scales with the arm length"
    )
    missing = [
        "CA_ROTORn_PX/PY/PZ not logged (PX4 < 1.13): thrusters[i].position",
        "CA_ROTORn_CT not logged: thrusters[i].curve.max_thrust (relative thrust used: the CoM "
        "follows from thrust ratios)",
        *_mass_missing(),
    ]
    vehicle = Vehicle(name=f"PX4 {frame}", thrusters=thrusters, sources=sources)
    return LogVehicle("px4", vehicle, missing=tuple(missing), notes=tuple(notes))

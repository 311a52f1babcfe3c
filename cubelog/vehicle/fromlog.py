"""The vehicle an autopilot log describes: built from its parameters, with what is missing.

:func:`vehicle_from_log` reads the firmware parameters every parser puts in
:attr:`cubelog.parsers.base.LogMeta.params` (PX4 ULog parameters, ArduPilot ``PARM`` records and
MAVLink ``PARAM_VALUE``) and hands them to :mod:`cubelog.vehicle.px4` or
:mod:`cubelog.vehicle.ardupilot`. The result says where each number came from
(:attr:`Vehicle.sources`), names each missing number with the vehicle-file key that would give it,
or says in one line why the log describes no multirotor. :func:`describe` formats it for
``cubelog info``.
"""

from __future__ import annotations

import math
from collections.abc import Collection, Mapping

from cubelog.vehicle.record import LogVehicle


def autopilot_of(params: Mapping[str, float], info: Mapping[str, str]) -> str:
    """``"px4"``, ``"ardupilot"`` or ``""`` from the parameter names and the ULog info."""
    if info.get("sys_name") == "PX4" or any(k.startswith(("CA_", "SYS_AUTOSTART")) for k in params):
        return "px4"
    ardu = ("FRAME_CLASS", "Q_FRAME_CLASS", "FRAME_CONFIG", "SERVO1_FUNCTION", "MOT_PWM_MIN")
    if any(k in params for k in ardu):
        return "ardupilot"
    return ""


def vehicle_from_log(
    params: Mapping[str, float],
    info: Mapping[str, str] | None = None,
    topics: Collection[str] = (),
    metadata: Mapping[str, Mapping[str, str]] | None = None,
) -> LogVehicle:
    """The vehicle a log's parameters describe.

    Args:
        params: The firmware parameters (``LogMeta.params``).
        info: ULog info records (``LogMeta.metadata["ulog.info"]``), if any.
        topics: Names of the log's topics (decoded or not): they decide which output topic the
            thrust curves are for (PX4 ``actuator_motors`` or ``actuator_outputs``).
        metadata: The log's metadata records: a cubelog log's ``cubelog.vehicle`` record gives
            the cube of its parameters.

    Returns:
        The vehicle, or the reason there is none.
    """
    info = info or {}
    rec = (metadata or {}).get("cubelog.vehicle")
    if rec is not None and "toml" in rec:
        return _cubelog_vehicle(rec["toml"])
    kind = autopilot_of(params, info)
    if kind == "px4":
        from cubelog.vehicle.px4 import from_params as px4_from_params

        return px4_from_params(params, topics)
    if kind == "ardupilot":
        from cubelog.vehicle.ardupilot import from_params as ardupilot_from_params

        return ardupilot_from_params(params)
    return LogVehicle(
        "",
        reason="the log has no autopilot parameters (PX4 or ArduPilot) and no cubelog.vehicle "
        "metadata",
    )


def _cubelog_vehicle(text: str) -> LogVehicle:
    """The cube of a cubelog log's ``cubelog.vehicle`` parameters."""
    import dataclasses

    from cubelog.errors import ConfigError
    from cubelog.model.params import params_from_dict, parse_toml
    from cubelog.vehicle.description import cube

    where = "log metadata cubelog.vehicle"
    try:
        params = params_from_dict(parse_toml(text, where), where)
    except ConfigError as exc:
        return LogVehicle("cubelog", reason=f"bad cubelog.vehicle metadata: {exc.one_line()}")
    v = cube(params.vehicle)
    v = dataclasses.replace(v, sources={"*": f"{where} (the cube's parameters)"})
    return LogVehicle(
        "cubelog", v, notes=("cubelog log schema: thrusts are logged in N, servo angles in rad",)
    )


def _num(x: float) -> str:
    return "unknown" if math.isnan(x) else f"{x:.4g}"


def describe(lv: LogVehicle) -> list[str]:
    """Lines for ``cubelog info``: the vehicle, where each number came from, what is missing.

    Args:
        lv: What :func:`vehicle_from_log` returned.

    Returns:
        Plain-text lines.
    """
    who = {"px4": "PX4", "ardupilot": "ArduPilot", "cubelog": "cubelog"}.get(lv.autopilot, "")
    v = lv.vehicle
    if v is None:
        head = f"vehicle: none ({who}): " if who else "vehicle: none: "
        return [head + lv.reason]
    lines = [
        f"vehicle: {v.name} from {who} parameters, {v.n_thrusters} thrusters, "
        f"{len(v.servos)} servos, structure {v.structure}"
    ]
    for i, t in enumerate(v.thrusters):
        c = t.curve
        pos = ", ".join(f"{x:+.3f}" for x in t.position)
        axis = ", ".join(f"{x:+.2f}" for x in t.axis)
        tilt = "" if t.servo is None else f", tilts with servo {t.servo}"
        out = i if t.output is None else t.output
        curve = (
            "command in N"
            if c.unit == "newton"
            else f"{c.unit} {c.cmd_min:g}..{c.cmd_max:g}, spin {c.spin_min:g}..{c.spin_max:g}, "
            f"expo {c.expo:g}, max {_num(c.max_thrust)} N"
        )
        lines.append(
            f"  thruster {t.name}: at ({pos}) m, axis ({axis}), spin {t.spin:+.0f}, "
            f"km {_num(t.km)} m{tilt}; output {out}: {curve}"
        )
    for j, s in enumerate(v.servos):
        out = j if s.output is None else s.output
        rng = f"{s.angle_min:+.4f}..{s.angle_max:+.4f} rad"
        curve = (
            f"command in rad, range {rng}"
            if s.unit == "rad"
            else f"{s.unit} {s.cmd_min:g}..{s.cmd_max:g} -> {rng}"
        )
        lines.append(f"  servo {s.name}: output {out}: {curve}")
    lines.append(f"  mass {_num(v.mass)} kg")
    for key, src in v.sources.items():
        lines.append(f"  source {key}: {src}")
    lines += [f"  assumed: {n}" for n in lv.notes]
    lines += [f"  missing: {m}" for m in lv.missing]
    return lines

"""The flight data section: IMU, attitude against its setpoint, position against its setpoint,
and the actuators (servo angles with their limits and saturation shaded, thrusts, or the raw
outputs)."""

from __future__ import annotations

from collections.abc import Sequence
from typing import TYPE_CHECKING

import numpy as np
import numpy.typing as npt

from cubelog.reports.data import ReportParts
from cubelog.reports.sections.formatting import SECTION_TITLES
from cubelog.reports.sections.timebase import log_t0
from cubelog.reports.spec import PALETTE, Heading, Line, Marker, Panel, Section, Text, TimeFigure

if TYPE_CHECKING:
    from cubelog.log.flightlog import FlightLog
    from cubelog.model.params import Params
    from cubelog.replay.allocation import AllocationReplay

FloatArray = npt.NDArray[np.float64]


def _lines(
    name: str,
    t: FloatArray,
    values: FloatArray,
    labels: Sequence[str],
    dash: bool = False,
    scale: float = 1.0,
) -> list[Line]:
    return [
        Line.of(
            f"{name} {lab}" if name else lab, t, values[:, i], PALETTE[i % 10], dash, scale=scale
        )
        for i, lab in enumerate(labels)
    ]


def _saturated_from_commands(
    t: FloatArray, servo: FloatArray, limit: float
) -> list[tuple[float, float]]:
    from cubelog.replay.allocation import intervals

    mask = np.any(np.abs(servo) >= limit - 1e-9, axis=1)
    return intervals(t, mask)


FLIGHT_HEADINGS = {
    "imu": "IMU",
    "attitude": "Attitude",
    "position": "Position",
    "actuators": "Actuators",
}


def flight_section(data: ReportParts, params: Params) -> Section | None:
    """The flight data section (None without a log)."""
    if data.log is None:
        return None
    sec = Section("flight", SECTION_TITLES["flight"])
    for key, fig in flight_figures(data.log, params, data.allocation).items():
        sec.blocks.append(Heading(FLIGHT_HEADINGS[key]))
        sec.blocks.append(fig)
    if not sec.blocks:
        sec.blocks.append(Text("The log has none of the signals drawn here."))
    return sec


def flight_figures(
    log: FlightLog, params: Params, allocation: AllocationReplay | None = None
) -> dict[str, TimeFigure]:
    """The flight-data figures a log supports: ``imu``, ``attitude``, ``position`` and
    ``actuators`` (servo angles with their limits and saturation shaded, thrusts)."""
    from cubelog.model.rotation import euler_from_quats

    t0 = log_t0(log)
    figs: dict[str, TimeFigure] = {}

    seconds: dict[int, tuple[npt.NDArray[np.int64], FloatArray]] = {}

    def sig(name: str) -> tuple[FloatArray, FloatArray] | None:
        s = log.signal(name)
        if s is None or len(s) == 0 or s.values.ndim != 2 or s.values.shape[1] == 0:
            return None
        # signals of one topic share its time array: convert it once
        hit = seconds.get(id(s.time_ns))
        if hit is None or hit[0] is not s.time_ns:
            hit = (s.time_ns, (s.time_ns - t0).astype(np.float64) * 1e-9)
            seconds[id(s.time_ns)] = hit
        return hit[1], s.values

    gyro, accel = sig("gyro"), sig("accel")
    if gyro or accel:
        panels = []
        if gyro:
            panels.append(Panel("gyro", "rad/s", _lines("", *gyro, ["ω_x", "ω_y", "ω_z"])))
        if accel:
            panels.append(Panel("accelerometer", "m/s²", _lines("", *accel, ["f_x", "f_y", "f_z"])))
        figs["imu"] = TimeFigure("IMU: body rates and specific force (FRD)", panels)
    att, att_sp = sig("attitude"), sig("attitude_sp")
    if att:
        e = euler_from_quats(att[1])
        esp = euler_from_quats(att_sp[1]) if att_sp else None
        panels = []
        for i, ang in enumerate(("roll", "pitch", "yaw")):
            lines = [Line.of(ang, att[0], e[:, i], PALETTE[0])]
            if esp is not None and att_sp is not None:
                lines.append(Line.of(f"{ang} setpoint", att_sp[0], esp[:, i], PALETTE[1], True))
            panels.append(Panel(ang, "rad", lines))
        figs["attitude"] = TimeFigure(
            "Attitude (ZYX Euler angles) against its setpoint",
            panels,
            caption="" if esp is not None else "The log has no attitude setpoint.",
        )
    pos, pos_sp = sig("position"), sig("position_sp")
    if pos:
        panels = []
        for i, ax in enumerate(("north (x)", "east (y)", "down (z)")):
            lines = [Line.of(ax.split()[0], pos[0], pos[1][:, i], PALETTE[0])]
            if pos_sp:
                lines.append(Line.of("setpoint", pos_sp[0], pos_sp[1][:, i], PALETTE[1], True))
            panels.append(Panel(f"position {ax}", "m", lines))
        figs["position"] = TimeFigure(
            "Position (world NED) against its setpoint",
            panels,
            caption="" if pos_sp else "The log has no position setpoint.",
        )
    raw = sig("actuator_raw")
    sv_cmd, sv_meas, thrust = sig("servo_cmd"), sig("servo_meas"), sig("thrust_cmd")
    if raw and not (sv_cmd or sv_meas or thrust):
        width = raw[1].shape[1]
        lines = [
            Line.of(f"output {i + 1}", raw[0], raw[1][:, i], PALETTE[i % len(PALETTE)])
            for i in range(min(width, 8))
        ]
        src = log.signal("actuator_raw")
        figs["actuators"] = TimeFigure(
            "Actuator outputs (raw, as logged)",
            [Panel("actuator outputs", "source units", lines)],
            caption="Raw outputs (PWM µs or normalised), not thrusts in N: the log has no "
            "thrust or servo commands in SI units" + (f"; from {src.topic}" if src else "") + ".",
        )
    if sv_cmd or sv_meas or thrust:
        panels = []
        limit = float(params.vehicle.servo_limit)
        if sv_cmd or sv_meas:
            svl: list[Line] = []
            for i in range(2):
                if sv_cmd:
                    svl.append(
                        Line.of(f"θ{i + 1} command", sv_cmd[0], sv_cmd[1][:, i], PALETTE[i], True)
                    )
                if sv_meas:
                    svl.append(
                        Line.of(f"θ{i + 1} measured", sv_meas[0], sv_meas[1][:, i], PALETTE[i])
                    )
            shaded: list[tuple[float, float]] = []
            how = ""
            alloc = allocation
            wd = log.signal("wrench_des")
            if alloc is not None:
                shift = (int(wd.time_ns[0]) - t0) * 1e-9 if wd is not None and len(wd) else 0.0
                shaded = [(a + shift, b + shift) for a, b in alloc.servo_saturated]
                how = "servo saturated (allocation replay)"
            elif sv_cmd:
                shaded = _saturated_from_commands(sv_cmd[0], sv_cmd[1], limit)
                how = "servo command at the limit"
            panels.append(
                Panel(
                    "servo angles",
                    "rad",
                    svl,
                    hlines=[
                        Marker(limit, f"+{limit:g} rad limit", "#000000"),
                        Marker(-limit, f"−{limit:g} rad limit", "#000000"),
                    ],
                    shaded=shaded,
                    shaded_label=how,
                )
            )
        if thrust:
            panels.append(
                Panel(
                    "thrust commands",
                    "N",
                    _lines("", *thrust, ["F1", "F2", "F3", "F4"]),
                    hlines=[Marker(float(params.vehicle.thrust_max), "thrust max", "#000000")],
                )
            )
        n_sat = len(panels[0].shaded) if panels and panels[0].shaded else 0
        cap = f"±{limit:g} rad servo limit drawn; "
        cap += f"{n_sat} saturation interval(s) shaded." if n_sat else "no servo saturation found."
        figs["actuators"] = TimeFigure("Servo angles and thrusts", panels, caption=cap)
    return figs

"""Turn :class:`ReportData` into a :class:`Document`: the sections, tables and figures."""

from __future__ import annotations

import datetime as _dt
import math
import weakref
from collections.abc import Iterable, Sequence
from typing import TYPE_CHECKING, Any

import numpy as np
import numpy.typing as npt

from cubelog import __version__
from cubelog.errors import CubelogError
from cubelog.log.mapping import CANONICAL
from cubelog.reports.com_plot import ci_trace, dither_start_ns, observable_since, robust_range
from cubelog.reports.data import SWEEP_RESULT_COLUMNS, ReportData
from cubelog.reports.spec import (
    PALETTE,
    Band,
    Block,
    BoxFigure,
    Document,
    Heading,
    HeatFigure,
    Line,
    Marker,
    Panel,
    Section,
    Table,
    Text,
    TimeFigure,
    envelope,
)

if TYPE_CHECKING:
    import pandas as pd

    from cubelog.log.flightlog import FlightLog
    from cubelog.model.params import Params
    from cubelog.replay.allocation import AllocationReplay
    from cubelog.replay.run import ReplayResult

FloatArray = npt.NDArray[np.float64]

MAX_TABLE_ROWS = 500
"""Rows shown of a long table (topics, warnings, saturation intervals); the rest are counted."""

XYZ = ("x", "y", "z")
INTERNAL_LABELS = {"gamma": "Γ", "v": "V", "delta_t": "ΔT"}
PREFERRED_INTERNALS = {"esc": ("gamma", "v")}
"""Internals drawn per estimator (others: all of them). The ESC's Γ and V are the paper's Fig. 4
middle column."""

REPLAY_NEED_WORDS = {
    "gyro": "gyro (body rates)",
    "thrust_cmd": "thrust commands C1",
    "servo_meas": "servo angles (measured or commanded)",
    "dither": "ESC dither (or a desired force with the dither in it)",
}

SECTION_TITLES = {
    "answer": "Answer: the centre of mass",
    "summary": "Flight summary",
    "flight": "Flight data",
    "internals": "ESC internals",
    "com": "CoM estimates",
    "comparison": "Comparison",
    "allocation": "Allocation replay",
    "sweep": "Parameter sweep",
}


# ---------------------------------------------------------------- formatting
def fmt(x: Any, spec: str = ".3g", none: str = "–") -> str:
    """A number formatted with ``spec``; ``none`` for None and NaN."""
    if x is None:
        return none
    try:
        v = float(x)
    except (TypeError, ValueError):
        return str(x)
    if math.isnan(v):
        return none
    return format(v, spec)


def fmt_vec_mm(v: Sequence[Any] | None, spec: str = "+.2f") -> str:
    """``[x, y, z]`` metres as millimetres; ``–`` for missing components."""
    if v is None:
        return "–"
    return "[" + ", ".join(fmt(None if c is None else float(c) * 1000.0, spec) for c in v) + "]"


def fmt_start(start_ns: int | None) -> str:
    """An absolute start as ISO UTC, or words for its absence."""
    if start_ns is None:
        return "unknown (the log has boot time only)"
    t = _dt.datetime.fromtimestamp(start_ns * 1e-9, tz=_dt.UTC)
    return t.isoformat(timespec="milliseconds").replace("+00:00", " UTC")


def _capped(rows: list[list[str]], what: str) -> tuple[list[list[str]], str]:
    if len(rows) <= MAX_TABLE_ROWS:
        return rows, ""
    return rows[:MAX_TABLE_ROWS], f"{len(rows) - MAX_TABLE_ROWS} more {what} not shown."


# ---------------------------------------------------------------- time base
_RANGES: dict[int, tuple[weakref.ref[FlightLog], tuple[int, int] | None]] = {}


def log_range(log: FlightLog) -> tuple[int, int] | None:
    """``log.time_range_ns``, computed once per log (it scans every topic's timestamps)."""
    key = id(log)
    hit = _RANGES.get(key)
    if hit is not None and hit[0]() is log:
        return hit[1]
    r = log.time_range_ns
    _RANGES[key] = (weakref.ref(log, lambda _, k=key: _RANGES.pop(k, None)), r)  # type: ignore[misc]
    return r


def log_t0(log: FlightLog) -> int:
    """The log's first timestamp, ns (0 when it has none)."""
    r = log_range(log)
    return r[0] if r else 0


def log_duration(log: FlightLog) -> float:
    """The log's duration, s (``log.duration_s``, cached)."""
    r = log_range(log)
    return 0.0 if r is None else (r[1] - r[0]) * 1e-9


def _replay_offset(result: ReplayResult, log: FlightLog | None) -> tuple[int, float]:
    """(t0 ns used for the trace, shift s of the replay's own times onto that base)."""
    t = result.trace.time_ns
    own = int(t[0]) if len(t) else 0
    if log is None:
        return own, 0.0
    t0 = log_t0(log)
    shift = (own - t0) * 1e-9
    if abs(shift) > log_duration(log) + 1.0:  # not this log's replay
        return own, 0.0
    return t0, shift


def replay_missing_text(missing: Sequence[str]) -> str:
    """The sentence saying why a log cannot be replayed."""
    words = ", ".join(f"{m} ({REPLAY_NEED_WORDS.get(m, m)})" for m in missing)
    return (
        f"Replay not possible because the log lacks the signals the ESC replay needs: {words}. "
        "The CoM estimator sections are left out; give a mapping file that provides these "
        "signals to replay this log."
    )


# ---------------------------------------------------------------- sections
def _summary(data: ReportData) -> Section:
    sec = Section("summary", SECTION_TITLES["summary"])
    b = sec.blocks
    for note in data.notes:
        b.append(Text(note, "note"))
    log = data.log
    if log is None:
        rows = [["replays", ", ".join(r.estimator for r in data.replays) or "–"]]
        for name in ("comparison", "bench", "sweep"):
            df = getattr(data, name)
            rows.append([f"{name} table", "–" if df is None else f"{len(df)} rows"])
        b.append(Text("No flight log was given; the report shows saved results only."))
        b.append(Table(["item", "value"], rows, title="Inputs"))
        for r in data.replays:
            src = r.details.get("log")
            if src:
                b.append(Text(f"{r.estimator} replay of {src} ({r.details.get('format', '?')})"))
        return sec
    stats = log.topic_stats()
    missing = [] if data.replays else log.missing_for_replay()  # a vehicle may need fewer
    signals = log.available_signals()
    rows = [
        ["file", str(log.path)],
        ["format", log.format],
        ["duration", f"{log_duration(log):.3f} s"],
        ["start", fmt_start(log.start_ns)],
        ["topics", f"{len(stats)} ({sum(s.count for s in stats)} messages)"],
        ["signals", ", ".join(signals) or "none"],
        [
            "replay",
            "possible" if not missing else "not possible (missing: " + ", ".join(missing) + ")",
        ],
    ]
    scen = log.meta.metadata.get("cubelog.scenario")
    if scen:
        keys = ("name", "seed", "esc", "crashed")
        rows.append(["scenario", ", ".join(f"{k}={scen[k]}" for k in keys if k in scen)])
    b.append(Table(["item", "value"], rows, title="Log"))
    if missing:
        b.append(Text(replay_missing_text(missing), "warn"))
    trows = [
        [
            s.name,
            s.type,
            str(s.count),
            fmt(s.rate_hz, ".1f"),
            fmt(s.start_s, ".2f"),
            fmt(s.end_s, ".2f"),
        ]
        for s in stats
    ]
    trows, more = _capped(trows, "topics")
    b.append(
        Table(
            ["topic", "type", "count", "rate (Hz)", "start (s)", "end (s)"],
            trows,
            title="Topics",
            caption=more,
        )
    )
    d = log.damage
    if d.ok and not d.warnings:
        b.append(Text("The reader found no damage."))
    else:
        drows = [
            ["bad frames", str(d.bad_frames)],
            ["bytes skipped", str(d.bytes_skipped)],
            ["truncated", "yes" if d.truncated else "no"],
            ["unsorted topics", ", ".join(d.unsorted_topics) or "–"],
        ]
        b.append(Table(["damage", "value"], drows, title="Damage"))
    if d.warnings:
        wrows, more = _capped([[w] for w in d.warnings], "warnings")
        b.append(Table(["warning"], wrows, title=f"Warnings ({len(d.warnings)})", caption=more))
    srcs = [[n, CANONICAL[n][1], s.source] for n, s in signals.items()]
    if srcs:
        b.append(Table(["signal", "unit", "source"], srcs, title="Signal sources"))
    return sec


def _lines(
    name: str,
    t: FloatArray,
    values: FloatArray,
    labels: Sequence[str],
    dash: bool = False,
    scale: float = 1.0,
) -> list[Line]:
    return [
        Line.of(f"{name} {lab}" if name else lab, t, values[:, i] * scale, PALETTE[i % 10], dash)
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


def _flight(data: ReportData, params: Params) -> Section | None:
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

    def sig(name: str) -> tuple[FloatArray, FloatArray] | None:
        s = log.signal(name)
        if s is None or len(s) == 0 or s.values.ndim != 2 or s.values.shape[1] == 0:
            return None
        return (s.time_ns - t0).astype(np.float64) * 1e-9, s.values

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


def _colors(replays: Sequence[ReplayResult]) -> dict[int, str]:
    return {i: PALETTE[i % len(PALETTE)] for i in range(len(replays))}


def _internals(data: ReportData) -> Section | None:
    figs: list[Block] = []
    for r in data.replays:
        internals = r.trace.internals
        if not internals:
            continue
        names = [
            n for n in PREFERRED_INTERNALS.get(r.estimator, tuple(internals)) if n in internals
        ]
        if not names:
            names = list(internals)
        t0, _ = _replay_offset(r, data.log)
        t = (r.trace.time_ns - t0) * 1e-9
        panels = []
        for ch in range(3):
            for n in names:
                v = internals[n]
                if v.ndim != 2 or v.shape[1] <= ch:
                    continue
                lab = INTERNAL_LABELS.get(n, n)
                panels.append(
                    Panel(
                        f"{lab} channel {XYZ[ch]}",
                        f"{lab}_{XYZ[ch]}",
                        [Line.of(f"{lab}_{XYZ[ch]}", t, v[:, ch], PALETTE[ch])],
                    )
                )
        if not panels:
            continue
        what = " and ".join(INTERNAL_LABELS.get(n, n) for n in names)
        cap = (
            "Γ is the demodulated gradient signal and V its low-passed value that the "
            "integrators take (the paper's Fig. 4, middle column)."
            if r.estimator == "esc"
            else ""
        )
        figs.append(
            TimeFigure(f"{r.estimator}: {what} per channel", panels, ncols=len(names), caption=cap)
        )
    if not figs:
        return None
    title = SECTION_TITLES["internals"]
    if not any(r.estimator == "esc" for r in data.replays):
        title = "Estimator internals"
    return Section("internals", title, figs)


def _summary_rows(replays: Sequence[ReplayResult]) -> list[list[str]]:
    rows = []
    for r in replays:
        s = r.summary
        err = s.get("error_mm")
        norm = None
        if err and all(e is not None for e in err):
            norm = float(np.linalg.norm(np.asarray(err, dtype=float)))
        rows.append(
            [
                r.estimator,
                fmt_vec_mm(s.get("com")),
                fmt_vec_mm(s.get("com_true")),
                "–" if not err else "[" + ", ".join(fmt(e, "+.2f") for e in err) + "]",
                fmt(norm, ".2f"),
                fmt(s.get("convergence_s"), ".1f"),
                fmt(s.get("dither_s"), ".1f"),
                str(s.get("samples", "–")),
            ]
        )
    return rows


def com_figure(replays: Sequence[ReplayResult], log: FlightLog | None = None) -> TimeFigure:
    """The CoM estimate of each replay per axis (mm), with the truth when known, each
    estimator's 95 % interval when its trace has one (``ci95``), and its convergence time in
    the legend (the paper's Fig. 4, right). Each axis is drawn from when it is observable
    (:func:`~cubelog.reports.com_plot.observable_since`) and scaled to what matters there
    (:func:`~cubelog.reports.com_plot.robust_range`)."""
    colors = _colors(replays)
    truth = next((r.summary.get("com_true") for r in replays if r.summary.get("com_true")), None)
    onboard = log.signal("com_est") if log is not None else None
    dither_ns = dither_start_ns(replays, log)
    panels = []
    for ax in range(3):
        lines: list[Line] = []
        bands: list[Band] = []
        vlines: list[Marker] = []
        scale: list[FloatArray] = []
        for i, r in enumerate(replays):
            t0, shift = _replay_offset(r, log)
            t = (r.trace.time_ns - t0) * 1e-9
            since = observable_since(r, dither_ns)[ax]
            if since is None:
                continue
            keep = (r.trace.time_ns - r.trace.time_ns[0]) * 1e-9 >= since
            y = r.trace.com[:, ax] * 1000.0
            lines.append(Line.of(f"{r.estimator} {XYZ[ax]}", t[keep], y[keep], colors[i]))
            scale.append(y[keep])
            ci = ci_trace(r)
            if ci is not None and len(ci) == len(y):
                half = ci[keep, ax] * 1000.0
                tb, lo = envelope(t[keep], y[keep] - half)
                _, hi = envelope(t[keep], y[keep] + half)
                bands.append(Band(f"{r.estimator} 95 %", tb, lo, hi, colors[i]))
                scale.extend([y[keep] - half, y[keep] + half])
            conv = r.summary.get("convergence_s")
            if conv is not None:
                label = f"{r.estimator} converged {float(conv):.1f} s" if ax == 0 else "_nolegend_"
                vlines.append(Marker(float(conv) + shift, label, colors[i], legend=True))
        if onboard is not None and len(onboard) and log is not None and lines:
            t = (onboard.time_ns - log_t0(log)) * 1e-9
            first = min(float(ln.t[0]) for ln in lines if len(ln.t))
            keep_o = t >= first
            lines.append(
                Line.of(
                    f"onboard {XYZ[ax]}",
                    t[keep_o],
                    onboard.values[keep_o, ax] * 1000.0,
                    "#7f7f7f",
                    True,
                )
            )
        hl = []
        fixed: list[float] = []
        if truth is not None:
            hl.append(Marker(float(truth[ax]) * 1000.0, f"truth {XYZ[ax]}", "#000000"))
            fixed.append(float(truth[ax]) * 1000.0)
        title = f"CoM {XYZ[ax]}" + ("" if lines else " (not observable)")
        panels.append(
            Panel(
                title,
                "mm",
                lines,
                hlines=hl,
                vlines=vlines,
                bands=bands,
                ylim=robust_range(scale, fixed),
            )
        )
    if truth is not None:
        title = "CoM estimates against the truth (body FRD)"
        cap = "Dashed black: the true CoM; "
    else:
        title = "CoM estimates (body FRD; no truth known)"
        cap = ""
    cap += (
        "dashed grey: the onboard estimate logged; shaded: 95 % intervals where the estimator "
        "gives them; vertical lines: convergence (in the legend). Each axis is drawn from when "
        "it is observable and scaled to the estimates from then on."
    )
    return TimeFigure(title, panels, caption=cap[0].upper() + cap[1:])


def _com(data: ReportData) -> Section | None:
    log = data.log
    if not data.replays:
        if log is None:
            return None
        missing = log.missing_for_replay()
        sec = Section("com", SECTION_TITLES["com"])
        if missing:
            sec.blocks.append(Text(replay_missing_text(missing), "warn"))
        else:
            sec.blocks.append(Text("No replay was run for this report."))
        return sec
    sec = Section("com", SECTION_TITLES["com"])
    sec.blocks.append(
        Table(
            [
                "estimator",
                "CoM (mm)",
                "truth (mm)",
                "error (mm)",
                "|error| (mm)",
                "converged (s)",
                "dithered (s)",
                "samples",
            ],
            _summary_rows(data.replays),
            title="Replay results",
            caption="Convergence: the time after which the estimate stays within 2 mm of the "
            "reference on every observable axis.",
        )
    )
    for r in data.replays:
        for w in r.summary.get("warnings") or []:
            sec.blocks.append(Text(f"{r.estimator}: {w}", "warn"))
    sec.blocks.append(com_figure(data.replays, log))
    return sec


COMPARISON_UNITS = {
    "com": "m",
    "error_mm": "mm",
    "spread_mm": "mm",
    "error_norm_mm": "mm",
    "rms_after_convergence_mm": "mm",
    "convergence_s": "s",
    "peak_error_mm": "mm",
    "us_per_sample": "µs",
    "agreement_mm": "mm",
}


COMPARISON_COLUMNS = (
    # (column base, header, scale, format)
    ("com", "{a} (mm)", 1000.0, "+.2f"),
    ("error_mm", "err {a} (mm)", 1.0, "+.2f"),
    ("error_norm_mm", "|err| (mm)", 1.0, ".2f"),
    ("convergence_s", "conv. (s)", 1.0, ".1f"),
    ("rms_after_convergence_mm", "RMS (mm)", 1.0, ".2f"),
    ("peak_error_mm", "peak (mm)", 1.0, ".1f"),
    ("agreement_mm", "agree (mm)", 1.0, ".2f"),
    ("us_per_sample", "µs/sample", 1.0, ".3f"),
)
"""The comparison table's columns: units in the headers, one number format per unit."""


def _comparison_rows(df: pd.DataFrame) -> tuple[list[str], list[list[str]]]:
    """The comparison table, one row per estimator: the columns of :data:`COMPARISON_COLUMNS`
    that hold at least one value (CoM in mm, errors in mm, times in s), consistent decimals."""
    frame = df
    if "estimator" in frame.columns:
        frame = frame.set_index("estimator")
    cols: list[tuple[str, str, float, str]] = []
    for base, header, scale, spec in COMPARISON_COLUMNS:
        if "{a}" in header:
            cols += [(f"{base}_{a}", header.format(a=a), scale, spec) for a in XYZ]
        else:
            cols.append((base, header, scale, spec))
    present = [c for c in cols if c[0] in frame.columns and frame[c[0]].astype(float).notna().any()]
    rows = []
    for name, rec in frame.iterrows():
        cells = [str(name)]
        for col, _, scale, spec in present:
            v = rec[col]
            ok = v is not None and np.isfinite(float(v))
            cells.append(format(float(v) * scale, spec) if ok else "–")
        rows.append(cells)
    return ["estimator", *[c[1] for c in present]], rows


def _comparison(data: ReportData) -> Section | None:
    blocks: list[Block] = []
    if data.comparison is not None:
        cols, rows = _comparison_rows(data.comparison)
        blocks.append(
            Table(
                cols,
                rows,
                title="Estimators compared",
                caption="x, y, z: the final CoM estimate; err: estimate − truth; conv.: the "
                "time from which the error stays within 2 mm; RMS: the error's RMS after "
                "convergence; peak: the largest error; agree: the distance to the "
                "estimators' median (all of them); µs/sample: compute time, every "
                "estimator warmed first.",
            )
        )
    elif len(data.replays) >= 2:
        blocks.append(
            Table(
                [
                    "estimator",
                    "CoM (mm)",
                    "truth (mm)",
                    "error (mm)",
                    "|error| (mm)",
                    "converged (s)",
                    "dithered (s)",
                    "samples",
                ],
                _summary_rows(data.replays),
                title="Estimators compared (from the replays)",
            )
        )
    bench = data.bench
    if bench is not None and len(bench):
        import pandas as pd

        groups = [str(g) for g in pd.unique(bench["estimator"].astype(str))]
        panels: list[tuple[str, str, dict[str, FloatArray]]] = []
        for col, title, unit in (
            ("error_norm_mm", "final error norm", "mm"),
            ("convergence_s", "convergence time", "s"),
        ):
            if col not in bench.columns:
                continue
            vals: dict[str, FloatArray] = {
                g: np.asarray(
                    bench.loc[bench["estimator"].astype(str) == g, col].astype(float).dropna(),
                    dtype=np.float64,
                )
                for g in groups
            }
            panels.append((title, f"{col.replace('_', ' ')} ({unit})", vals))
        rows = []
        for g in groups:
            sub = bench[bench["estimator"].astype(str) == g]
            err = sub["error_norm_mm"].astype(float) if "error_norm_mm" in sub else None
            conv = sub["convergence_s"].astype(float) if "convergence_s" in sub else None
            rows.append(
                [
                    g,
                    str(sub["run"].nunique()),
                    fmt(None if err is None else err.median(), ".3g"),
                    fmt(None if err is None else err.quantile(0.9), ".3g"),
                    fmt(None if conv is None else conv.median(), ".3g"),
                    str(0 if conv is None else int(conv.isna().sum())),
                ]
            )
        blocks.append(
            Table(
                [
                    "estimator",
                    "runs",
                    "median |error| (mm)",
                    "p90 |error| (mm)",
                    "median convergence (s)",
                    "not converged",
                ],
                rows,
                title="Monte-Carlo runs",
            )
        )
        if panels:
            blocks.append(
                BoxFigure(
                    "Monte-Carlo: error and convergence time per estimator",
                    panels,
                    caption="Runs that did not converge are left out of the convergence box.",
                )
            )
    if not blocks:
        return None
    return Section("comparison", SECTION_TITLES["comparison"], blocks)


def _allocation(data: ReportData) -> Section | None:
    a: AllocationReplay | None = data.allocation
    if a is None:
        if data.log is None:
            return None
        return Section(
            "allocation",
            SECTION_TITLES["allocation"],
            [
                Text(
                    "Allocation replay not possible: the log lacks the desired wrench "
                    "(wrench_des) or the actuator commands (thrust_cmd, servo_cmd).",
                    "warn",
                )
            ],
        )
    rows = [
        ["samples", str(a.samples)],
        ["thrust max |difference|", f"{a.thrust_max_diff:.3g} N"],
        ["thrust RMS difference", f"{a.thrust_rms_diff:.3g} N"],
        ["servo max |difference|", f"{a.servo_max_diff:.3g} rad"],
        ["servo RMS difference", f"{a.servo_rms_diff:.3g} rad"],
        [
            "servo saturated",
            f"{len(a.servo_saturated)} interval(s), "
            f"{sum(b - c for c, b in a.servo_saturated):.2f} s",
        ],
        [
            "thrust saturated",
            f"{len(a.thrust_saturated)} interval(s), "
            f"{sum(b - c for c, b in a.thrust_saturated):.2f} s",
        ],
    ]
    blocks: list[Block] = [
        Text(
            "The sequential allocation rerun on the logged desired wrench, compared with the "
            "logged actuator commands (residual = rerun − logged)."
        ),
        Table(["residual", "value"], rows, title="Allocation residuals"),
    ]
    ivs = [
        ["servo", fmt(s, ".3f"), fmt(e, ".3f"), fmt(e - s, ".3f")] for s, e in a.servo_saturated
    ] + [["thrust", fmt(s, ".3f"), fmt(e, ".3f"), fmt(e - s, ".3f")] for s, e in a.thrust_saturated]
    if ivs:
        ivs, more = _capped(ivs, "intervals")
        blocks.append(
            Table(
                ["saturated", "from (s)", "to (s)", "length (s)"],
                ivs,
                title="Saturation intervals (time since the wrench's first sample)",
                caption=more,
            )
        )
    return Section("allocation", SECTION_TITLES["allocation"], blocks)


def sweep_parameters(df: pd.DataFrame) -> list[str]:
    """The swept parameter columns of a sweep table (numeric, not a result column)."""
    import pandas as pd

    return [
        str(c)
        for c in df.columns
        if str(c) not in SWEEP_RESULT_COLUMNS
        and str(c) != "error_norm_mm"
        and pd.api.types.is_numeric_dtype(df[c])
    ]


def _grid(df: pd.DataFrame, params: list[str], metric: str) -> HeatFigure | None:
    if not params or metric not in df.columns:
        return None
    label = {"error_norm_mm": "|error| (mm)", "convergence_s": "convergence time (s)"}[metric]
    px = params[0]
    cap = ""
    if len(params) == 1:
        g = df.groupby(px)[metric].min().sort_index()
        return HeatFigure(
            f"{label} over {px}",
            px,
            g.index.to_numpy(float),
            None,
            np.zeros(0),
            g.to_numpy(float)[None, :],
            label,
        )
    py = params[1]
    if len(params) > 2:
        cap = "Best (minimum) over " + ", ".join(params[2:]) + " at each cell."
    piv = df.pivot_table(index=py, columns=px, values=metric, aggfunc="min", dropna=False)
    piv = piv.sort_index().sort_index(axis=1)
    return HeatFigure(
        f"{label} over {px} and {py}",
        px,
        piv.columns.to_numpy(float),
        py,
        piv.index.to_numpy(float),
        piv.to_numpy(float),
        label,
        cap,
    )


def _sweep(data: ReportData) -> Section | None:
    df = data.sweep
    if df is None or not len(df):
        return None
    df = df.copy()
    params = sweep_parameters(df)
    if "error_norm_mm" not in df.columns and all(f"error_mm_{a}" in df for a in XYZ):
        df["error_norm_mm"] = np.sqrt(sum(df[f"error_mm_{a}"].astype(float) ** 2 for a in XYZ))
    blocks: list[Block] = [Text(f"{len(df)} combinations of " + (", ".join(params) or "?") + ".")]
    for metric in ("error_norm_mm", "convergence_s"):
        h = _grid(df, params, metric)
        if h is not None:
            blocks.append(h)
    cols = [c for c in [*params, "error_norm_mm", "convergence_s"] if c in df.columns]
    rows = [[fmt(v, ".4g") for v in rec] for rec in df[cols].itertuples(index=False)]
    rows, more = _capped(rows, "combinations")
    blocks.append(Table(cols, rows, title="Combinations", caption=more))
    return Section("sweep", SECTION_TITLES["sweep"], blocks)


def build_document(data: ReportData) -> Document:
    """The report's sections for ``data``, in order (empty sections are left out)."""
    from cubelog.model.params import Params
    from cubelog.replay.run import params_for_log
    from cubelog.reports.answer import answer_section

    params = data.params
    if params is None:
        params = Params()
        if data.log is not None:
            try:
                params = params_for_log(data.log)[0]
            except CubelogError:  # the flight data is still worth drawing
                params = Params()
    sections = [
        s
        for s in (
            answer_section(data),
            _summary(data),
            _flight(data, params),
            _internals(data),
            _com(data),
            _comparison(data),
            _allocation(data),
            _sweep(data),
        )
        if s is not None
    ]
    if data.title:
        title = data.title
    elif data.log is not None:
        title = f"Flight report: {_basename(data.log.path)}"
    elif data.replays:
        title = "Replay report: " + ", ".join(r.estimator for r in data.replays)
    else:
        title = "cubelog report"
    now = _dt.datetime.now(tz=_dt.UTC).strftime("%Y-%m-%d %H:%M UTC")
    parts = []
    if data.log is not None:
        parts.append(f"{data.log.format}, {log_duration(data.log):.1f} s")
    if data.replays:
        parts.append("estimators: " + ", ".join(r.estimator for r in data.replays))
    subtitle = "; ".join(parts)
    return Document(title, subtitle, sections, f"cubelog {__version__}, {now}")


def _basename(path: str) -> str:
    from pathlib import PurePath

    return PurePath(path).name or path


def iter_figures(doc: Document) -> Iterable[tuple[Section, Block]]:
    """Every (section, figure) of a document."""
    for s in doc.sections:
        for b in s.figures:
            yield s, b

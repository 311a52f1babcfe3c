"""The CoM estimates section: the replay results table, their warnings, and the figure of every
estimate per axis with its interval, the truth and the convergence times."""

from __future__ import annotations

from collections.abc import Sequence
from typing import TYPE_CHECKING

import numpy as np
import numpy.typing as npt

from cubelog.reports.com_plot import ci_trace, dither_start_ns, observable_since, robust_range
from cubelog.reports.data import ReportParts
from cubelog.reports.sections.formatting import (
    SECTION_TITLES,
    XYZ,
    fmt,
    fmt_vec_mm,
    replay_missing_text,
)
from cubelog.reports.sections.timebase import log_t0, replay_offset
from cubelog.reports.spec import (
    PALETTE,
    Band,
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
    from cubelog.log.flightlog import FlightLog
    from cubelog.replay.run import ReplayResult

FloatArray = npt.NDArray[np.float64]

REPLAY_COLUMNS = (
    "estimator",
    "CoM (mm)",
    "truth (mm)",
    "error (mm)",
    "|error| (mm)",
    "converged (s)",
    "dithered (s)",
    "samples",
)
"""The columns of :func:`replay_rows`."""


def replay_colors(replays: Sequence[ReplayResult]) -> dict[int, str]:
    return {i: PALETTE[i % len(PALETTE)] for i in range(len(replays))}


def replay_rows(replays: Sequence[ReplayResult]) -> list[list[str]]:
    """One row per replay: CoM, truth, error, its norm, convergence, dither time, samples."""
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


def _from(rel: FloatArray, since: float, ordered: bool) -> slice | npt.NDArray[np.bool_]:
    """The samples with ``rel >= since``: a slice when ``rel`` is ``ordered`` (sorted; no copy
    of each series), else the mask."""
    if ordered:
        return slice(int(np.searchsorted(rel, since, side="left")), None)
    return rel >= since


def com_figure(replays: Sequence[ReplayResult], log: FlightLog | None = None) -> TimeFigure:
    """The CoM estimate of each replay per axis (mm), with the truth when known, each
    estimator's 95 % interval when its trace has one (``ci95``), and its convergence time in
    the legend (the paper's Fig. 4, right). Each axis is drawn from when it is observable
    (:func:`~cubelog.reports.com_plot.observable_since`) and scaled to what matters there
    (:func:`~cubelog.reports.com_plot.robust_range`)."""
    colors = replay_colors(replays)
    truth = next((r.summary.get("com_true") for r in replays if r.summary.get("com_true")), None)
    onboard = log.signal("com_est") if log is not None else None
    dither_ns = dither_start_ns(replays, log)
    # What does not depend on the axis, once per replay: the times on the log's base, the
    # seconds since the trace's start, the shift of the convergence line.
    per_replay = []
    for r in replays:
        t0, shift = replay_offset(r, log)
        t = (r.trace.time_ns - t0) * 1e-9
        rel = (r.trace.time_ns - r.trace.time_ns[0]) * 1e-9
        ordered = len(rel) < 2 or bool(np.all(rel[1:] >= rel[:-1]))
        per_replay.append((t, rel, ordered, shift, observable_since(r, dither_ns), ci_trace(r)))
    onboard_t = None
    if onboard is not None and len(onboard) and log is not None:
        onboard_t = (onboard.time_ns - log_t0(log)) * 1e-9
    panels = []
    for ax in range(3):
        lines: list[Line] = []
        bands: list[Band] = []
        vlines: list[Marker] = []
        scale: list[FloatArray] = []
        for i, r in enumerate(replays):
            t, rel, ordered, shift, since_ax, ci = per_replay[i]
            since = since_ax[ax]
            if since is None:
                continue
            keep = _from(rel, since, ordered)
            tk = t[keep]
            y = r.trace.com[keep, ax] * 1000.0
            lines.append(Line.of(f"{r.estimator} {XYZ[ax]}", tk, y, colors[i]))
            scale.append(y)
            if ci is not None and len(ci) == len(r.trace.com):
                half = ci[keep, ax] * 1000.0
                lo_k, hi_k = y - half, y + half
                tb, lo = envelope(tk, lo_k)
                _, hi = envelope(tk, hi_k)
                bands.append(Band(f"{r.estimator} 95 %", tb, lo, hi, colors[i]))
                scale.extend([lo_k, hi_k])
            conv = r.summary.get("convergence_s")
            if conv is not None:
                label = f"{r.estimator} converged {float(conv):.1f} s" if ax == 0 else "_nolegend_"
                vlines.append(Marker(float(conv) + shift, label, colors[i], legend=True))
        if onboard is not None and onboard_t is not None and lines:
            first = min(float(ln.t[0]) for ln in lines if len(ln.t))
            keep_o = onboard_t >= first
            lines.append(
                Line.of(
                    f"onboard {XYZ[ax]}",
                    onboard_t[keep_o],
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


def com_section(data: ReportParts) -> Section | None:
    """The CoM estimates section (None without replays and without a log)."""
    from cubelog.replay.run import own_warnings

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
            list(REPLAY_COLUMNS),
            replay_rows(data.replays),
            title="Replay results",
            caption="Convergence: the time after which the estimate stays within 2 mm of the "
            "reference on every observable axis.",
        )
    )
    for r in data.replays:  # the log's own warnings are in the summary section, once
        for w in own_warnings(r.summary):
            sec.blocks.append(Text(f"{r.estimator}: {w}", "warn"))
    sec.blocks.append(com_figure(data.replays, log))
    return sec

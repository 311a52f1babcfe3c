"""The estimator internals section: per replay, its internal signals per channel (the ESC's Γ
and V, the paper's Fig. 4 middle column)."""

from __future__ import annotations

from cubelog.reports.data import ReportParts
from cubelog.reports.sections.formatting import SECTION_TITLES, XYZ
from cubelog.reports.sections.timebase import replay_offset
from cubelog.reports.spec import PALETTE, Block, Line, Panel, Section, TimeFigure

INTERNAL_LABELS = {"gamma": "Γ", "v": "V", "delta_t": "ΔT"}
PREFERRED_INTERNALS = {"esc": ("gamma", "v")}
"""Internals drawn per estimator (others: all of them). The ESC's Γ and V are the paper's Fig. 4
middle column."""


def internals_section(data: ReportParts) -> Section | None:
    """The internals section (None when no replay has internals)."""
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
        t0, _ = replay_offset(r, data.log)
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

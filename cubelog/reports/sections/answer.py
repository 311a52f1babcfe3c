"""The report's first section: the answer, per estimator (the CoM with its interval, whether and
when it converged, its warnings) and which estimator is recommended and why."""

from __future__ import annotations

from typing import Any

from cubelog.reports.data import ReportParts
from cubelog.reports.sections.formatting import SECTION_TITLES, fmt_vec_mm
from cubelog.reports.spec import Section, Table, Text


def _pm(v: Any, ci: Any) -> str:
    """``+17.54 ± 0.12`` (mm) from metres and a half-width in mm; ``–`` for no value."""
    if v is None:
        return "–"
    out = f"{1000.0 * float(v):+.2f}"
    return out if ci is None else f"{out} ± {float(ci):.2f}"


def answer_section(data: ReportParts) -> Section | None:
    """The first page: per estimator, the CoM with its interval, whether and when it converged,
    its warnings, and which estimator is recommended and why."""
    from cubelog.replay.registry import RECOMMENDED
    from cubelog.replay.run import own_warnings

    if not data.replays:
        return None
    sec = Section("answer", SECTION_TITLES["answer"])
    b = sec.blocks
    names = [r.estimator for r in data.replays]
    reason = data.recommended_reason
    if RECOMMENDED in names:
        b.append(
            Text(
                f"Recommended estimate: {RECOMMENDED}" + (f" ({reason})" if reason else "") + ".",
                "note",
            )
        )
    else:
        b.append(
            Text(
                f"The recommended estimator, {RECOMMENDED}, was not run for this report"
                + (f" ({reason})" if reason else "")
                + f"; shown: {', '.join(names)}.",
                "note",
            )
        )
    truth = next(
        (r.summary.get("com_true") for r in data.replays if r.summary.get("com_true")), None
    )
    rows = []
    for r in data.replays:
        s = r.summary
        com = s.get("com") or [None, None, None]
        ci = s.get("ci95_mm")
        cells = [r.estimator + (" (recommended)" if r.estimator == RECOMMENDED else "")]
        cells += [_pm(com[i], None if ci is None else ci[i]) for i in range(3)]
        has_ci = ci is not None and any(c is not None for c in ci)
        cells.append("95 %" if has_ci else "no interval")
        conv = s.get("convergence_s")
        cells.append("not converged" if conv is None else f"yes, at {float(conv):.1f} s")
        if truth is not None:
            err = s.get("error_mm")
            cells.append(
                "–" if not err else ", ".join("–" if e is None else f"{e:+.2f}" for e in err)
            )
        cells.append(str(len(own_warnings(s))))
        rows.append(cells)
    cols = ["estimator", "x (mm)", "y (mm)", "z (mm)", "95 % interval", "converged"]
    if truth is not None:
        cols.append("error x, y, z (mm)")
    cols.append("warnings")
    conv_rule = (
        "the estimate stays within 2 mm of the truth on every observable axis from then on"
        if truth is not None
        else "from then on its 95 % interval stays within 2 mm and the estimate inside its final "
        "interval on every observable axis (without an interval, never)"
    )
    b.append(
        Table(
            cols,
            rows,
            title="CoM estimate per estimator (body FRD)",
            caption="Estimate ± the half-width of its 95 % interval when the estimator gives one. "
            f"Converged: {conv_rule}. An axis that is not observable shows –."
            + ("" if truth is None else f" Truth: {fmt_vec_mm(truth)}."),
        )
    )
    for r in data.replays:  # the log's own warnings are in the summary section, once
        for w in own_warnings(r.summary):
            b.append(Text(f"{r.estimator}: {w}", "warn"))
    return sec

""":class:`ReportData`: the parts of a report with what a user does with them, writing the report
(:meth:`ReportData.build`) and showing it in a notebook (``_repr_html_``). It sits above the
renderers, so that :mod:`cubelog.reports.data` knows none of them."""

from __future__ import annotations

import html
from dataclasses import dataclass
from pathlib import Path

from cubelog.reports.build import build_report
from cubelog.reports.data import ReportParts
from cubelog.reports.notebook import log_html, replay_html


@dataclass
class ReportData(ReportParts):
    """Everything a report shows (see :class:`~cubelog.reports.data.ReportParts` for the
    parts; every part is optional), and how to write it or show it in a notebook."""

    def build(self, out: str | Path) -> Path:
        """Write the report (``.html`` or ``.pdf``, see :func:`cubelog.reports.build_report`)."""
        return build_report(self, out)

    def _repr_html_(self) -> str:
        """What the report will show, for notebooks."""
        parts = ["<div><b>ReportData</b>"]
        if self.log is not None:
            parts.append(log_html(self.log))
        parts.extend(replay_html(r) for r in self.replays)
        for name in ("comparison", "bench", "sweep"):
            df = getattr(self, name)
            if df is not None:
                parts.append(f"<p>{name}: {len(df)} rows × {len(df.columns)} columns</p>")
        if self.allocation is not None:
            parts.append(f"<p>allocation replay: {self.allocation.samples} samples</p>")
        parts.extend(f"<p><i>{html.escape(n)}</i></p>" for n in self.notes)
        parts.append("</div>")
        return "".join(parts)

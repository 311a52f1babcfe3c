"""Reports of a flight and its replays: one self-contained HTML file or a PDF, and the small
HTML summaries and plots that notebooks show.

Typical use::

    from cubelog.log import load
    from cubelog.reports import build_report, collect

    data = collect(load("flight.mcap"))          # replays esc (when possible) and allocation
    build_report(data, "flight.html")            # or "flight.pdf"

or, from files (what ``cubelog report LOG|RESULT... -o OUT`` does)::

    from cubelog.reports import report_from_paths
    report_from_paths(["flight.mcap", "sweep.parquet"], "report.pdf")
"""

from __future__ import annotations

from cubelog.reports.build import build_report, check_suffix
from cubelog.reports.data import ReportError, ReportParts, table_kind
from cubelog.reports.gather import collect, load_inputs, report_from_paths
from cubelog.reports.notebook import log_html, plot_log, plot_replay, replay_html
from cubelog.reports.report import ReportData
from cubelog.reports.spec import envelope

__all__ = [
    "ReportData",
    "ReportError",
    "ReportParts",
    "build_report",
    "check_suffix",
    "collect",
    "envelope",
    "load_inputs",
    "log_html",
    "plot_log",
    "plot_replay",
    "replay_html",
    "report_from_paths",
    "table_kind",
]

"""Turn report data into a :class:`Document`: the sections (one module each in
:mod:`cubelog.reports.sections`) in order, the title and the subtitle.

The names the sections export that callers use (``com_figure``, ``flight_figures``, ``fmt``
...) are re-exported here, where they used to live.
"""

from __future__ import annotations

import datetime as _dt
from collections.abc import Iterable
from concurrent.futures import Future, ThreadPoolExecutor

from cubelog.errors import CubelogError
from cubelog.reports.data import ReportParts
from cubelog.reports.sections.allocation import allocation_section
from cubelog.reports.sections.answer import answer_section
from cubelog.reports.sections.com import com_figure, com_section
from cubelog.reports.sections.comparison import (
    COMPARISON_COLUMNS,
    COMPARISON_UNITS,
    comparison_section,
)
from cubelog.reports.sections.flight import FLIGHT_HEADINGS, flight_figures, flight_section
from cubelog.reports.sections.formatting import (
    MAX_TABLE_ROWS,
    REPLAY_NEED_WORDS,
    SECTION_TITLES,
    XYZ,
    fmt,
    fmt_start,
    fmt_vec_mm,
    replay_missing_text,
)
from cubelog.reports.sections.internals import (
    INTERNAL_LABELS,
    PREFERRED_INTERNALS,
    internals_section,
)
from cubelog.reports.sections.summary import summary_section
from cubelog.reports.sections.sweep import sweep_parameters, sweep_section
from cubelog.reports.sections.timebase import log_duration, log_range, log_t0
from cubelog.reports.spec import Block, Document, Section
from cubelog.version import __version__

__all__ = [
    "COMPARISON_COLUMNS",
    "COMPARISON_UNITS",
    "FLIGHT_HEADINGS",
    "INTERNAL_LABELS",
    "MAX_TABLE_ROWS",
    "PREFERRED_INTERNALS",
    "REPLAY_NEED_WORDS",
    "SECTION_TITLES",
    "XYZ",
    "build_document",
    "com_figure",
    "flight_figures",
    "fmt",
    "fmt_start",
    "fmt_vec_mm",
    "iter_figures",
    "log_duration",
    "log_range",
    "log_t0",
    "replay_missing_text",
    "sweep_parameters",
]


def build_document(data: ReportParts) -> Document:
    """The report's sections for ``data``, in order (empty sections are left out)."""
    from cubelog.model.params import Params
    from cubelog.replay.run import params_for_log

    params = data.params
    if params is None:
        params = Params()
        if data.log is not None:
            try:
                params = params_for_log(data.log)[0]
            except CubelogError:  # the flight data is still worth drawing
                params = Params()
    flight: Future[Section | None] | None = None
    pool = None
    if data.log is not None:
        # The flight figures (most of the work: every full-rate trace downsampled, in compiled
        # passes that release the GIL) are drawn in a second thread while the other sections
        # are made. Every signal is built here first (what the summary does first anyway, in
        # the same order): the sections then only read the log's cache.
        data.log.available_signals()
        pool = ThreadPoolExecutor(1, thread_name_prefix="cubelog-flight")
        flight = pool.submit(flight_section, data, params)
    try:
        first = [answer_section(data), summary_section(data)]
        rest = [
            internals_section(data),
            com_section(data),
            comparison_section(data),
            allocation_section(data),
            sweep_section(data),
        ]
        middle = [flight.result() if flight is not None else flight_section(data, params)]
    finally:
        if pool is not None:
            pool.shutdown(wait=True)
    sections = [s for s in (*first, *middle, *rest) if s is not None]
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

"""``build_report``: one entry point for both report formats, chosen by the output's suffix."""

from __future__ import annotations

from pathlib import Path

from cubelog.reports.data import ReportError, ReportParts

FORMATS = {".html": "html", ".htm": "html", ".pdf": "pdf"}


def check_suffix(out: str | Path) -> str:
    """The report format for an output path (``html`` or ``pdf``).

    Raises:
        ReportError: (a ``ValueError`` too) for any other suffix, naming it.
    """
    suffix = Path(out).suffix.lower()
    if suffix not in FORMATS:
        shown = f"suffix {Path(out).suffix!r}" if suffix else "no suffix"
        raise ReportError(f"{out}: unknown report format ({shown}); use .html or .pdf")
    return FORMATS[suffix]


def build_report(data: ReportParts, out: str | Path) -> Path:
    """Write a report of ``data``: HTML for ``.html``, PDF for ``.pdf``.

    The HTML report is one self-contained file (plotly's JavaScript inlined, interactive zoom,
    pan and hover, no network access); the PDF has the same sections and figures as vector
    graphics, a contents page and page numbers.

    Args:
        data: What to show (see :class:`~cubelog.reports.data.ReportParts`;
            :func:`~cubelog.reports.gather.collect` fills it from a log).
        out: Output path; its suffix picks the format.

    Returns:
        The path written.

    Raises:
        ReportError: For an unknown suffix, nothing to report, or an output that cannot be
            written.
    """
    from cubelog.reports.content import build_document

    path = Path(out)
    kind = check_suffix(path)
    if data.empty:
        raise ReportError(f"{path}: nothing to report (no log and no results given)")
    doc = build_document(data)
    try:
        if kind == "html":
            from cubelog.reports.html import write_html

            return write_html(doc, path)
        from cubelog.reports.pdf import write_pdf

        return write_pdf(doc, path)
    except OSError as exc:
        raise ReportError(f"{path}: cannot write the report ({exc.strerror or exc})") from None

"""The PDF report: the same sections and figures as the HTML one, drawn by matplotlib as vector
graphics into :class:`~matplotlib.backends.backend_pdf.PdfPages`.

Page 1 is the title and the contents (with page numbers); every section starts on a new page
whose title is real text (TrueType, so ``pdftotext`` and search find it); text and tables flow
over as many pages as they need; each figure has a page of its own; every page is numbered.
"""

from __future__ import annotations

import textwrap
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from cubelog.reports.spec import (
    PALETTE,
    BoxFigure,
    Document,
    Heading,
    HeatFigure,
    Panel,
    Section,
    Table,
    Text,
    TimeFigure,
    merge_intervals,
)

if TYPE_CHECKING:
    from matplotlib.axes import Axes
    from matplotlib.figure import Figure

PAGE_W, PAGE_H = 8.27, 11.69  # A4 portrait, inches
MARGIN_X = 0.6
TOP = 0.65  # first content line, inches from the top
BOTTOM = 0.75  # last content line, inches from the bottom
BODY_PT = 9.0
TABLE_PT = 7.0
MONO_CHAR_IN = 0.6 * TABLE_PT / 72.0
TEXT_CHARS = 98
COL_GAP = 2  # characters between table columns

RC: dict[str, Any] = {
    "pdf.fonttype": 42,  # TrueType: real, extractable text
    "font.family": "DejaVu Sans",
    "font.size": 8,
    "axes.titlesize": 8.5,
    "axes.labelsize": 7.5,
    "xtick.labelsize": 7,
    "ytick.labelsize": 7,
    "legend.fontsize": 6.5,
    "axes.grid": True,
    "grid.alpha": 0.3,
    "lines.linewidth": 0.8,
}

Draw = Callable[["Figure"], None]


@dataclass
class _Page:
    """One page: what to draw, and the contents entries that point at it."""

    ops: list[Draw] = field(default_factory=list)
    entries: list[tuple[int, str]] = field(default_factory=list)  # (level, text)
    section: str = ""


class _Flow:
    """Lays out text and tables from the top of a page down, starting new pages as needed."""

    def __init__(self, pages: list[_Page], section: str) -> None:
        self.pages = pages
        self.section = section
        self.y = TOP
        self.page: _Page | None = None

    def _ensure(self, height: float) -> _Page:
        if self.page is None or self.y + height > PAGE_H - BOTTOM:
            self.page = _Page(section=self.section)
            self.pages.append(self.page)
            self.y = TOP
        return self.page

    def text(
        self,
        s: str,
        size: float = BODY_PT,
        weight: str = "normal",
        color: str = "#000000",
        level: int | None = None,
        gap: float = 0.06,
        family: str = "DejaVu Sans",
        wrap: int = TEXT_CHARS,
    ) -> None:
        lines = textwrap.wrap(s, wrap) or [""]
        lh = size * 1.45 / 72.0
        for i, line in enumerate(lines):
            page = self._ensure(lh)
            y = self.y
            page.ops.append(_text_op(MARGIN_X, y, line, size, weight, color, family))
            if level is not None and i == 0:
                page.entries.append((level, s))
            self.y += lh
        self.y += gap

    def table(self, t: Table) -> None:
        if t.title:
            self.text(t.title, size=BODY_PT, weight="bold", gap=0.02)
        widths = _col_widths(t.columns, t.rows)
        lh = TABLE_PT * 1.35 / 72.0

        def row_lines(cells: list[str]) -> list[list[str]]:
            wrapped = [
                textwrap.wrap(str(c), w, break_long_words=True) or [""]
                for c, w in zip(cells, widths, strict=False)
            ]
            n = max(len(w) for w in wrapped) if wrapped else 1
            return [[w[k] if k < len(w) else "" for w in wrapped] for k in range(n)]

        header = row_lines(t.columns)

        def put_header() -> None:
            for hl in header:
                page = self._ensure(lh)
                page.ops.append(_row_op(self.y, hl, widths, "normal"))
                self.y += lh
            page = self._ensure(0)
            page.ops.append(_rule_op(self.y - lh * 0.25, sum(widths) + COL_GAP * len(widths)))

        put_header()
        for r in t.rows:
            lines = row_lines(r)
            if self.y + lh * len(lines) > PAGE_H - BOTTOM:
                self.page = None
                self._ensure(lh)
                put_header()
            for ln in lines:
                page = self._ensure(lh)
                page.ops.append(_row_op(self.y, ln, widths, "normal"))
                self.y += lh
        if t.caption:
            self.text(t.caption, size=7.5, color="#555555", gap=0.02)
        self.y += 0.12

    def figure(self, spec: TimeFigure | BoxFigure | HeatFigure, heading: str | None) -> None:
        """A figure with its heading, title and caption, on this page when it fits."""
        cap = textwrap.wrap(spec.caption, TEXT_CHARS + 10) if spec.caption else []
        h_in = _figure_height(spec)
        head_h = 0.3 if heading else 0.0
        need = head_h + 0.5 + h_in + 0.5 + 0.16 * len(cap)
        if self.page is None or self.y + need > PAGE_H - BOTTOM:
            self.page = None
        if heading:
            self.text(heading, size=11.5, weight="bold", level=1, gap=0.04)
        self.text(spec.title, size=10, weight="bold", color="#333333", gap=0.22)
        page = self._ensure(h_in)
        page.ops.append(_figure_op(spec, self.y, h_in))
        self.y += h_in + 0.45
        for line in cap:
            page.ops.append(
                _text_op(MARGIN_X, self.y, line, 7.5, "normal", "#555555", "DejaVu Sans")
            )
            self.y += 0.16
        self.y += 0.2


def _text_op(x: float, y: float, s: str, size: float, weight: str, color: str, family: str) -> Draw:
    def op(fig: Figure) -> None:
        fig.text(
            x / PAGE_W,
            1 - y / PAGE_H,
            s,
            fontsize=size,
            fontweight=weight,
            color=color,
            family=family,
            va="top",
            ha="left",
        )

    return op


def _row_op(y: float, cells: list[str], widths: list[int], weight: str) -> Draw:
    def op(fig: Figure) -> None:
        x = MARGIN_X
        for c, w in zip(cells, widths, strict=False):
            fig.text(
                x / PAGE_W,
                1 - y / PAGE_H,
                c,
                fontsize=TABLE_PT,
                family="DejaVu Sans Mono",
                fontweight=weight,
                va="top",
                ha="left",
            )
            x += (w + COL_GAP) * MONO_CHAR_IN

    return op


def _rule_op(y: float, chars: int) -> Draw:
    def op(fig: Figure) -> None:
        x0 = MARGIN_X / PAGE_W
        x1 = min(MARGIN_X + chars * MONO_CHAR_IN, PAGE_W - MARGIN_X) / PAGE_W
        fig.add_artist(_line2d([x0, x1], [1 - y / PAGE_H] * 2, fig))

    return op


def _line2d(x: list[float], y: list[float], fig: Figure) -> Any:
    from matplotlib.lines import Line2D

    return Line2D(x, y, transform=fig.transFigure, color="#999999", linewidth=0.5)


def _col_widths(columns: list[str], rows: list[list[str]]) -> list[int]:
    avail = int((PAGE_W - 2 * MARGIN_X) / MONO_CHAR_IN) - COL_GAP * len(columns)
    nat = [len(str(c)) for c in columns]
    for r in rows:
        for i, c in enumerate(r[: len(nat)]):
            nat[i] = max(nat[i], len(str(c)))
    widths = [max(3, min(n, 80)) for n in nat]
    while sum(widths) > avail:
        i = int(np.argmax(widths))
        if widths[i] <= 8:
            break
        widths[i] -= 1
    return widths


# ---------------------------------------------------------------- figures
def draw_panel(ax: Axes, p: Panel, legend: bool = True) -> None:
    """Draw one time-series panel into ``ax`` (also used by the notebook plots)."""
    for a, b in merge_intervals(p.shaded):
        ax.axvspan(a, b, color="#f59e0b", alpha=0.25, lw=0)
    if p.shaded and p.shaded_label:
        ax.plot([], [], color="#f59e0b", alpha=0.5, lw=6, label=p.shaded_label)
    for ln in p.lines:
        ax.plot(
            ln.t,
            ln.y,
            color=ln.color,
            ls="--" if ln.dash else "-",
            lw=ln.width * 0.7,
            label=ln.name,
        )
    for m in p.hlines:
        ax.axhline(m.value, color=m.color, ls="--" if m.dash else "-", lw=0.7)
        ax.annotate(
            m.label,
            (1.0, m.value),
            xycoords=("axes fraction", "data"),
            ha="right",
            va="bottom",
            fontsize=6,
            color=m.color,
        )
    for band in p.bands:
        ax.fill_between(
            band.t, band.lo, band.hi, color=band.color, alpha=0.18, lw=0, label=band.name
        )
    for m in p.vlines:
        ls = "--" if m.dash else "-"
        if m.legend:
            ax.axvline(m.value, color=m.color, ls=ls, lw=0.7, label=m.label)
            continue
        ax.axvline(m.value, color=m.color, ls=ls, lw=0.7)
        ax.annotate(
            m.label,
            (m.value, 1.0),
            xycoords=("data", "axes fraction"),
            ha="left",
            va="top",
            fontsize=6,
            color=m.color,
            rotation=90,
        )
    if p.ylim is not None:
        ax.set_ylim(*p.ylim)
    ax.set_title(p.title, loc="left")
    ax.set_ylabel(p.ylabel)
    if legend and (p.lines or p.shaded_label):
        ax.legend(loc="best", ncols=min(4, max(1, len(p.lines))), frameon=True, framealpha=0.8)


def draw_time_figure(
    fig: Figure, spec: TimeFigure, rect: tuple[float, float, float, float]
) -> None:
    """Draw a :class:`TimeFigure` into the figure region ``rect`` (left, bottom, right, top)."""
    cols = max(spec.ncols, 1)
    rows = spec.nrows
    gs = fig.add_gridspec(
        rows,
        cols,
        left=rect[0],
        bottom=rect[1],
        right=rect[2],
        top=rect[3],
        hspace=0.45,
        wspace=0.28,
    )
    first: Axes | None = None
    for k, p in enumerate(spec.panels):
        ax = fig.add_subplot(gs[k // cols, k % cols], sharex=first)
        first = first or ax
        draw_panel(ax, p)
        if k // cols == rows - 1 or k + cols >= len(spec.panels):
            ax.set_xlabel(spec.xlabel)


def _draw_box(fig: Figure, spec: BoxFigure, rect: tuple[float, float, float, float]) -> None:
    n = max(len(spec.panels), 1)
    gs = fig.add_gridspec(
        1, n, left=rect[0], bottom=rect[1], right=rect[2], top=rect[3], wspace=0.3
    )
    for k, (title, ylabel, groups) in enumerate(spec.panels):
        ax = fig.add_subplot(gs[0, k])
        names = list(groups)
        data = [np.asarray(groups[g], dtype=float) for g in names]
        ok = [i for i, d in enumerate(data) if len(d)]
        if ok:
            bp = ax.boxplot(
                [data[i] for i in ok], tick_labels=[names[i] for i in ok], patch_artist=True
            )
            for j, patch in enumerate(bp["boxes"]):
                patch.set_facecolor(PALETTE[ok[j] % len(PALETTE)])
                patch.set_alpha(0.5)
        ax.set_title(title, loc="left")
        ax.set_ylabel(ylabel)


def _draw_heat(fig: Figure, spec: HeatFigure, rect: tuple[float, float, float, float]) -> None:
    ax = fig.add_axes((rect[0], rect[1], rect[2] - rect[0] - 0.1, rect[3] - rect[1]))
    if spec.y_name is None:
        ax.plot(spec.x, spec.z[0], "o-")
        ax.set_xlabel(spec.x_name)
        ax.set_ylabel(spec.zlabel)
        return
    z = np.ma.masked_invalid(np.asarray(spec.z, dtype=float))
    im = ax.imshow(z, origin="lower", aspect="auto", cmap="viridis")
    ax.set_xticks(range(len(spec.x)), [f"{v:g}" for v in spec.x])
    ax.set_yticks(range(len(spec.y)), [f"{v:g}" for v in spec.y])
    ax.set_xlabel(spec.x_name)
    ax.set_ylabel(spec.y_name)
    ax.grid(False)
    if z.size <= 400:
        for i in range(z.shape[0]):
            for j in range(z.shape[1]):
                if not np.ma.is_masked(z[i, j]):
                    ax.text(
                        j, i, f"{z[i, j]:.3g}", ha="center", va="center", fontsize=6, color="white"
                    )
    cax = fig.add_axes((rect[2] - 0.07, rect[1], 0.02, rect[3] - rect[1]))
    fig.colorbar(im, cax=cax, label=spec.zlabel)


def _figure_height(spec: TimeFigure | BoxFigure | HeatFigure) -> float:
    """Height of a figure's axes on the page, inches."""
    if isinstance(spec, TimeFigure):
        return min(PAGE_H - TOP - BOTTOM - 2.1, 2.3 * spec.nrows + 0.4)
    return 4.6


def _figure_op(spec: TimeFigure | BoxFigure | HeatFigure, y: float, h_in: float) -> Draw:
    top = 1 - (y + 0.05) / PAGE_H
    rect = (0.1, top - h_in / PAGE_H, 0.96, top)

    def draw(fig: Figure) -> None:
        if isinstance(spec, TimeFigure):
            draw_time_figure(fig, spec, rect)
        elif isinstance(spec, BoxFigure):
            _draw_box(fig, spec, rect)
        else:
            _draw_heat(fig, spec, rect)

    return draw


# ---------------------------------------------------------------- document
def _layout(flow: _Flow, s: Section) -> None:
    """Lay one section out through ``flow``."""
    flow.text(s.title, size=15, weight="bold", level=0, gap=0.14)
    heading: str | None = None
    for b in s.blocks:
        if isinstance(b, Heading):
            heading = b.text
            continue
        if isinstance(b, TimeFigure | BoxFigure | HeatFigure):
            flow.figure(b, heading)
            heading = None
            continue
        if heading is not None:
            flow.text(heading, size=11.5, weight="bold", level=1, gap=0.06)
            heading = None
        if isinstance(b, Text):
            color = {"warn": "#9a3412", "note": "#1f5fa8"}.get(b.kind, "#000000")
            flow.text(b.text, color=color, gap=0.1)
        elif isinstance(b, Table):
            flow.table(b)


def paginate(doc: Document, skip: str = "") -> list[_Page]:
    """Lay the document out on pages (the contents page not included; nor the section whose
    id is ``skip``, which the first page holds)."""
    pages: list[_Page] = []
    for s in doc.sections:
        if s.id != skip:
            _layout(_Flow(pages, s.id), s)
    return pages


def _first_page(doc: Document, pages: list[_Page]) -> tuple[_Page, bool]:
    """The first page: the title, then the answer section when the document starts with one
    and it fits (the report leads with the answer), then the contents. Returns the page and
    whether the answer is on it (else the caller lays it out as ordinary pages)."""
    page = _Page(section="contents")
    y = 1.0
    page.ops.append(_text_op(MARGIN_X, y, doc.title, 18, "bold", "#000000", "DejaVu Sans"))
    y += 0.4
    if doc.subtitle:
        page.ops.append(_text_op(MARGIN_X, y, doc.subtitle, 10, "normal", "#444444", "DejaVu Sans"))
        y += 0.25
    page.ops.append(_text_op(MARGIN_X, y, doc.generator, 8, "normal", "#666666", "DejaVu Sans"))
    y += 0.5
    answer = doc.sections[0] if doc.sections and doc.sections[0].id == "answer" else None
    on_page = False
    if answer is not None:
        trial = _Page(section="contents", ops=list(page.ops))
        flow = _Flow([trial], answer.id)
        flow.page, flow.y = trial, y
        _layout(flow, answer)
        if len(flow.pages) == 1 and flow.y < PAGE_H - BOTTOM - 2.5:  # room for the contents
            page, y, on_page = trial, flow.y + 0.3, True
    page.ops.append(_text_op(MARGIN_X, y, "Contents", 14, "bold", "#000000", "DejaVu Sans"))
    y += 0.35
    n = 0
    entries: list[tuple[int, int, str]] = []  # (page number, level, text)
    if on_page and answer is not None:
        entries.append((1, 0, answer.title))
    for i, p in enumerate(pages):
        entries.extend((i + 2, level, text) for level, text in p.entries)
    for number, level, text in entries:
        if y > PAGE_H - BOTTOM - 0.2:
            break
        if level == 0:
            n += 1
            label = f"{n}  {text}"
        else:
            label = "      " + text
        size = 10.5 if level == 0 else 9
        weight = "bold" if level == 0 else "normal"
        page.ops.append(_text_op(MARGIN_X, y, label, size, weight, "#000000", "DejaVu Sans"))
        page.ops.append(_right_text_op(PAGE_W - MARGIN_X, y, str(number), size, weight))
        y += 0.24 if level == 0 else 0.2
    page.entries = []
    return page, on_page


def _right_text_op(x: float, y: float, s: str, size: float, weight: str) -> Draw:
    def op(fig: Figure) -> None:
        fig.text(
            x / PAGE_W, 1 - y / PAGE_H, s, fontsize=size, fontweight=weight, va="top", ha="right"
        )

    return op


def write_pdf(doc: Document, out: Path) -> Path:
    """Write the report as a PDF to ``out``.

    Returns:
        ``out``.
    """
    import matplotlib as mpl
    from matplotlib.backends.backend_pdf import PdfPages
    from matplotlib.figure import Figure

    with mpl.rc_context(RC):  # type: ignore[arg-type]
        # The first page leads with the answer (the CoM per estimator), then the contents.
        body = paginate(doc, skip="answer")
        first, on_page = _first_page(doc, body)
        if not on_page and doc.sections and doc.sections[0].id == "answer":
            body = paginate(doc)
            first, _ = _first_page(doc, body)
        pages = [first, *body]
        total = len(pages)
        meta = {
            "Title": doc.title,
            "Creator": doc.generator or "cubelog",
            "Subject": "cubelog flight report",
        }
        with PdfPages(out, metadata=meta) as pdf:
            for i, page in enumerate(pages):
                fig = Figure(figsize=(PAGE_W, PAGE_H))
                for op in page.ops:
                    op(fig)
                fig.text(
                    0.5,
                    0.4 / PAGE_H,
                    f"page {i + 1} of {total}",
                    ha="center",
                    va="bottom",
                    fontsize=8,
                    color="#444444",
                )
                fig.text(
                    MARGIN_X / PAGE_W,
                    0.4 / PAGE_H,
                    doc.title,
                    ha="left",
                    va="bottom",
                    fontsize=7,
                    color="#888888",
                )
                pdf.savefig(fig)
    return out

"""The HTML report: one self-contained file (plotly's JavaScript and the CSS inlined, no network).

Every string the report takes from a log or a result file goes through jinja2's autoescaping
(tables, headings, captions) or :func:`html.escape` (text inside plotly figures, which plotly.js
renders as its own markup); plotly's JSON encoder escapes ``<``, ``>`` and ``/`` in the data.
"""

from __future__ import annotations

import html
from pathlib import Path
from typing import Any

import numpy as np

from cubelog.reports.spec import (
    PALETTE,
    BoxFigure,
    Document,
    Heading,
    HeatFigure,
    Marker,
    Table,
    Text,
    TimeFigure,
    merge_intervals,
)

ROW_HEIGHT_PX = 210
PLOTLY_CONFIG: dict[str, Any] = {
    "responsive": True,
    "displaylogo": False,
    "scrollZoom": True,
    "modeBarButtonsToRemove": ["sendDataToCloud"],
}

CSS = """
:root { --fg: #1b1f24; --muted: #5b636e; --line: #d8dde3; --accent: #1f5fa8; --warn: #9a3412;
        --warnbg: #fff4e5; --notebg: #eef4fb; }
* { box-sizing: border-box; }
body { margin: 0; font: 14px/1.45 system-ui, -apple-system, "Segoe UI", Roboto, sans-serif;
       color: var(--fg); background: #fafbfc; }
header { padding: 18px 28px; background: #fff; border-bottom: 1px solid var(--line); }
header h1 { margin: 0 0 4px; font-size: 22px; }
header .sub { color: var(--muted); }
.layout { display: flex; align-items: flex-start; }
nav { position: sticky; top: 0; flex: 0 0 210px; padding: 16px 12px 16px 24px;
      max-height: 100vh; overflow: auto; }
nav h2 { font-size: 13px; text-transform: uppercase; letter-spacing: .05em; color: var(--muted);
         margin: 0 0 8px; }
nav ol { margin: 0; padding-left: 18px; }
nav li { margin: 3px 0; }
nav ul { margin: 2px 0 6px; padding-left: 14px; list-style: none; font-size: 12.5px; }
nav a { color: var(--accent); text-decoration: none; }
nav a:hover { text-decoration: underline; }
main { flex: 1 1 auto; min-width: 0; padding: 8px 28px 40px 12px; }
section { background: #fff; border: 1px solid var(--line); border-radius: 8px;
          padding: 6px 20px 16px; margin: 16px 0; }
section > h2 { font-size: 19px; border-bottom: 1px solid var(--line); padding-bottom: 6px; }
h3 { font-size: 16px; margin: 18px 0 6px; }
h4 { font-size: 14px; margin: 14px 0 4px; }
table { border-collapse: collapse; margin: 6px 0 4px; font-size: 13px; max-width: 100%; }
.tablewrap { overflow-x: auto; max-height: 480px; overflow-y: auto; }
th, td { border-bottom: 1px solid var(--line); padding: 3px 10px 3px 0; text-align: left;
         vertical-align: top; }
th { position: sticky; top: 0; background: #fff; font-weight: 600; }
td.num { text-align: right; font-variant-numeric: tabular-nums; }
td code, td { word-break: break-word; }
.caption { color: var(--muted); font-size: 12.5px; margin: 2px 0 10px; }
.warn { background: var(--warnbg); color: var(--warn); border-left: 4px solid #f59e0b;
        padding: 8px 12px; border-radius: 4px; }
.note { background: var(--notebg); border-left: 4px solid var(--accent); padding: 8px 12px;
        border-radius: 4px; }
.figure { margin: 8px 0 14px; }
.plot { width: 100%; }
footer { color: var(--muted); font-size: 12px; padding: 0 28px 24px; }
@media print { nav { display: none; } section { break-inside: avoid-page; } }
"""

TEMPLATE = """<!DOCTYPE html>
<html lang="en">
<head>
<meta charset="utf-8">
<meta name="viewport" content="width=device-width, initial-scale=1">
<meta name="generator" content="{{ doc.generator }}">
<title>{{ doc.title }}</title>
<style>{{ css }}</style>
<script>{{ plotlyjs }}</script>
</head>
<body>
<header>
<h1>{{ doc.title }}</h1>
<div class="sub">{{ doc.subtitle }}</div>
</header>
<div class="layout">
<nav aria-label="Contents">
<h2>Contents</h2>
<ol>
{%- for s in doc.sections %}
<li><a href="#{{ s.id }}">{{ s.title }}</a>
{%- set heads = s.blocks | selectattr("kind_", "equalto", "heading") | list %}
{%- if heads %}<ul>
{%- for h in heads %}<li><a href="#{{ h.anchor }}">{{ h.text }}</a></li>{% endfor %}
</ul>{% endif %}</li>
{%- endfor %}
</ol>
</nav>
<main>
{%- for s in doc.sections %}
<section id="{{ s.id }}">
<h2>{{ s.title }}</h2>
{%- for b in s.blocks %}
{%- if b.kind_ == "heading" %}
<h3 id="{{ b.anchor }}">{{ b.text }}</h3>
{%- elif b.kind_ == "text" %}
<p class="{{ b.css }}">{{ b.text }}</p>
{%- elif b.kind_ == "table" %}
{%- if b.title %}<h4>{{ b.title }}</h4>{% endif %}
<div class="tablewrap"><table>
<thead><tr>{% for c in b.columns %}<th scope="col">{{ c }}</th>{% endfor %}</tr></thead>
<tbody>
{%- for row in b.rows %}
<tr>{% for cell in row %}<td{% if b.numeric[loop.index0] %} class="num"{% endif %}>
{{- cell }}</td>{% endfor %}</tr>
{%- endfor %}
</tbody></table></div>
{%- if b.caption %}<p class="caption">{{ b.caption }}</p>{% endif %}
{%- elif b.kind_ == "figure" %}
<div class="figure">
<h4>{{ b.title }}</h4>
{{ b.html }}
{%- if b.caption %}<p class="caption">{{ b.caption }}</p>{% endif %}
</div>
{%- endif %}
{%- endfor %}
</section>
{%- endfor %}
</main>
</div>
<footer>Made by {{ doc.generator }}. Long traces are drawn as the minimum and maximum of up to
{{ buckets }} time buckets each, so peaks are kept. Drag to zoom, double-click to reset, hover for
values.</footer>
</body>
</html>
"""


def _e(s: str) -> str:
    """Escape text that plotly.js will render (it interprets a subset of HTML)."""
    return html.escape(str(s), quote=False)


def _rgba(color: str | None, alpha: float) -> str:
    """``#rrggbb`` and an opacity as a CSS ``rgba()`` (grey for None)."""
    c = (color or "#7f7f7f").lstrip("#")
    r, g, b = (int(c[i : i + 2], 16) for i in (0, 2, 4))
    return f"rgba({r},{g},{b},{alpha})"


def _arr(a: Any) -> Any:
    """float32 arrays: plotly serialises them as compact base64."""
    return np.asarray(a, dtype=np.float32)


def _axis_ref(fig: Any, row: int, col: int) -> tuple[str, str]:
    sub = fig.get_subplot(row, col)
    return sub.xaxis.plotly_name, sub.yaxis.plotly_name


def _add_marker(fig: Any, m: Marker, row: int, col: int, horizontal: bool) -> None:
    kw = {
        "line": {"color": m.color, "width": 1, "dash": "dash" if m.dash else "solid"},
        "row": row,
        "col": col,
    }
    if horizontal:
        fig.add_hline(
            y=m.value,
            annotation_text=_e(m.label),
            annotation_position="top right",
            annotation_font_size=10,
            **kw,
        )
    else:
        fig.add_vline(
            x=m.value,
            annotation_text=_e(m.label),
            annotation_position="top left",
            annotation_font_size=10,
            **kw,
        )


def time_figure(spec: TimeFigure) -> Any:
    """A plotly figure of a :class:`TimeFigure`."""
    import plotly.graph_objects as go
    from plotly.subplots import make_subplots

    rows, cols = spec.nrows, max(spec.ncols, 1)
    fig = make_subplots(
        rows=rows,
        cols=cols,
        shared_xaxes="all",
        vertical_spacing=min(0.08, 0.35 / max(rows, 1)),
        horizontal_spacing=0.08,
        subplot_titles=[_e(p.title) for p in spec.panels],
    )
    seen: set[str] = set()
    for k, p in enumerate(spec.panels):
        row, col = k // cols + 1, k % cols + 1
        for ln in p.lines:
            name = _e(ln.name)
            fig.add_trace(
                go.Scatter(
                    x=_arr(ln.t),
                    y=_arr(ln.y),
                    name=name,
                    mode="lines",
                    legendgroup=name,
                    showlegend=name not in seen,
                    line={
                        "color": ln.color,
                        "width": ln.width,
                        "dash": "dash" if ln.dash else "solid",
                    },
                    hovertemplate="%{x:.3f} s<br>%{y:.5g}<extra>" + name + "</extra>",
                ),
                row=row,
                col=col,
            )
            seen.add(name)
        for m in p.hlines:
            _add_marker(fig, m, row, col, True)
        for band in p.bands:
            bname = _e(band.name)
            fill = _rgba(band.color, 0.18)
            fig.add_trace(
                go.Scatter(
                    x=np.concatenate([_arr(band.t), _arr(band.t)[::-1]]),
                    y=np.concatenate([_arr(band.hi), _arr(band.lo)[::-1]]),
                    fill="toself",
                    fillcolor=fill,
                    line={"width": 0},
                    name=bname,
                    legendgroup=bname,
                    showlegend=bname not in seen,
                    hoverinfo="skip",
                ),
                row=row,
                col=col,
            )
            seen.add(bname)
        for m in p.vlines:
            if m.legend:
                fig.add_vline(
                    x=m.value,
                    line={"color": m.color, "width": 1, "dash": "dash" if m.dash else "solid"},
                    row=row,
                    col=col,
                )
                label = _e(m.label)
                if label not in seen and not label.startswith("_"):
                    fig.add_trace(
                        go.Scatter(
                            x=[None],
                            y=[None],
                            mode="lines",
                            name=label,
                            line={"color": m.color, "dash": "dash" if m.dash else "solid"},
                        ),
                        row=row,
                        col=col,
                    )
                    seen.add(label)
                continue
            _add_marker(fig, m, row, col, False)
        if p.ylim is not None:
            fig.update_yaxes(range=list(p.ylim), row=row, col=col)
        if p.shaded:
            xref, yref = _axis_ref(fig, row, col)
            for a, b in merge_intervals(p.shaded):
                fig.add_shape(
                    type="rect",
                    x0=a,
                    x1=b,
                    y0=0,
                    y1=1,
                    xref=xref.replace("axis", ""),
                    yref=yref.replace("axis", "") + " domain",
                    fillcolor="#f59e0b",
                    opacity=0.25,
                    line_width=0,
                    layer="below",
                )
            if p.shaded_label:
                fig.add_trace(
                    go.Scatter(
                        x=[None],
                        y=[None],
                        mode="markers",
                        name=_e(p.shaded_label),
                        marker={"color": "#f59e0b", "symbol": "square", "size": 10, "opacity": 0.5},
                    ),
                    row=row,
                    col=col,
                )
        fig.update_yaxes(title_text=_e(p.ylabel), row=row, col=col)
    for c in range(1, cols + 1):
        fig.update_xaxes(title_text=_e(spec.xlabel), row=rows, col=c)
    height = ROW_HEIGHT_PX * rows + 130
    bottom = 100
    plot_h = height - bottom - 40
    fig.update_layout(
        template="plotly_white",
        height=height,
        margin={"l": 60, "r": 20, "t": 40, "b": bottom},
        hovermode="closest",
        legend={"orientation": "h", "y": -52 / plot_h, "yanchor": "top", "x": 0},
    )
    return fig


def box_figure(spec: BoxFigure) -> Any:
    """A plotly figure of a :class:`BoxFigure`."""
    import plotly.graph_objects as go
    from plotly.subplots import make_subplots

    n = max(len(spec.panels), 1)
    fig = make_subplots(rows=1, cols=n, subplot_titles=[_e(t) for t, _, _ in spec.panels])
    for k, (_, ylabel, groups) in enumerate(spec.panels):
        for i, (g, vals) in enumerate(groups.items()):
            fig.add_trace(
                go.Box(
                    y=_arr(vals),
                    name=_e(g),
                    marker_color=PALETTE[i % len(PALETTE)],
                    boxpoints="outliers",
                    showlegend=False,
                ),
                row=1,
                col=k + 1,
            )
        fig.update_yaxes(title_text=_e(ylabel), row=1, col=k + 1)
    fig.update_layout(
        template="plotly_white", height=420, margin={"l": 60, "r": 20, "t": 40, "b": 40}
    )
    return fig


def heat_figure(spec: HeatFigure) -> Any:
    """A plotly figure of a :class:`HeatFigure` (a curve when only one parameter was swept)."""
    import plotly.graph_objects as go

    if spec.y_name is None:
        fig = go.Figure(
            go.Scatter(
                x=_arr(spec.x), y=_arr(spec.z[0]), mode="lines+markers", name=_e(spec.zlabel)
            )
        )
        fig.update_layout(xaxis_title=_e(spec.x_name), yaxis_title=_e(spec.zlabel))
    else:
        z = np.asarray(spec.z, dtype=np.float64)
        text = [[("–" if np.isnan(v) else f"{v:.3g}") for v in row] for row in z]
        fig = go.Figure(
            go.Heatmap(
                x=[f"{v:g}" for v in spec.x],
                y=[f"{v:g}" for v in spec.y],
                z=z.tolist(),
                text=text,
                texttemplate="%{text}",
                colorscale="Viridis",
                colorbar={"title": {"text": _e(spec.zlabel)}},
                hovertemplate=_e(spec.x_name)
                + "=%{x}<br>"
                + _e(spec.y_name)
                + "=%{y}<br>%{z:.4g}<extra></extra>",
            )
        )
        fig.update_layout(
            xaxis_title=_e(spec.x_name),
            yaxis_title=_e(spec.y_name),
            xaxis_type="category",
            yaxis_type="category",
        )
    fig.update_layout(
        template="plotly_white", height=420, margin={"l": 60, "r": 20, "t": 30, "b": 50}
    )
    return fig


def figure_html(spec: TimeFigure | BoxFigure | HeatFigure, div_id: str) -> str:
    """The ``<div>`` and ``<script>`` of one figure (plotly.js not included)."""
    if isinstance(spec, TimeFigure):
        fig = time_figure(spec)
    elif isinstance(spec, BoxFigure):
        fig = box_figure(spec)
    else:
        fig = heat_figure(spec)
    return plotly_div(fig, div_id)


def plotly_div(fig: Any, div_id: str) -> str:
    """A plotly figure as a ``<div>`` for a self-contained page (plotly.js inlined once by the
    page, not by each figure)."""
    import plotly.io as pio

    out: str = pio.to_html(
        fig,
        include_plotlyjs=False,
        full_html=False,
        div_id=div_id,
        config=PLOTLY_CONFIG,
        default_width="100%",
        default_height=f"{fig.layout.height}px",
    )
    return out


def _numeric(cell: str) -> bool:
    s = cell.strip().replace("−", "-")
    if not s or s == "–":
        return False
    try:
        float(s.split()[0])
    except ValueError:
        return False
    return True


def render_html(doc: Document) -> str:
    """The whole report as one HTML string."""
    import jinja2
    from markupsafe import Markup
    from plotly.offline import get_plotlyjs

    from cubelog.reports.spec import MAX_BUCKETS

    n_fig = 0
    sections: list[dict[str, Any]] = []
    for s in doc.sections:
        blocks: list[dict[str, Any]] = []
        n_head = 0
        for b in s.blocks:
            if isinstance(b, Heading):
                n_head += 1
                blocks.append({"kind_": "heading", "text": b.text, "anchor": f"{s.id}-{n_head}"})
            elif isinstance(b, Text):
                css = {"warn": "warn", "note": "note"}.get(b.kind, "")
                blocks.append({"kind_": "text", "text": b.text, "css": css})
            elif isinstance(b, Table):
                numeric = [
                    bool(b.rows)
                    and all(_numeric(r[i]) or r[i] == "–" for r in b.rows if i < len(r))
                    and any(_numeric(r[i]) for r in b.rows if i < len(r))
                    for i in range(len(b.columns))
                ]
                blocks.append(
                    {
                        "kind_": "table",
                        "title": b.title,
                        "columns": b.columns,
                        "rows": b.rows,
                        "caption": b.caption,
                        "numeric": numeric,
                    }
                )
            else:
                n_fig += 1
                blocks.append(
                    {
                        "kind_": "figure",
                        "title": b.title,
                        "caption": b.caption,
                        "html": Markup(figure_html(b, f"fig{n_fig}")),
                    }
                )
        sections.append({"id": s.id, "title": s.title, "blocks": blocks})
    env = jinja2.Environment(autoescape=True, undefined=jinja2.StrictUndefined)
    tmpl = env.from_string(TEMPLATE)
    view = {
        "title": doc.title,
        "subtitle": doc.subtitle,
        "generator": doc.generator,
        "sections": sections,
    }
    return tmpl.render(
        doc=view, css=Markup(CSS), plotlyjs=Markup(get_plotlyjs()), buckets=MAX_BUCKETS
    )


def write_html(doc: Document, out: Path) -> Path:
    """Write the report to ``out`` (UTF-8)."""
    out.write_text(render_html(doc), encoding="utf-8")
    return out

"""The fleet report ``DIR/fleet.html`` of a ``cubelog batch`` table, and per-flight reports.

One self-contained HTML file (plotly's JavaScript and the flight reports' CSS inlined, no
network), with:

- the CoM estimate of each axis over flight start time, with the 95 % interval as error bars
  (when the estimator reports one), one point per flight, outliers drawn as red crosses;
- the distribution of each axis per vehicle (box plots);
- the flights flagged as outliers, and the rule that flags them;
- every flight, with a link to its own report when one was built (``cubelog batch --reports``);
- the logs that gave no estimate or an error, with the reason.

Outlier rule (robust, per vehicle, estimator and axis): a flight is an outlier on an axis when
its modified z-score ``0.6745 |x - median| / MAD`` exceeds :data:`OUTLIER_Z` (Iglewicz and
Hoaglin), computed over that vehicle's flights with an estimate, when it has at least
:data:`MIN_FLIGHTS_FOR_OUTLIERS` of them and a MAD above zero.
"""

from __future__ import annotations

import html
from pathlib import Path
from typing import Any

import numpy as np

OUTLIER_Z = 3.5
MIN_FLIGHTS_FOR_OUTLIERS = 5
REPORTS_DIR = "reports"
AXES = "xyz"


def flight_report_path(out: Path, content_hash: str) -> Path:
    """Where the report of one flight goes: ``DIR/reports/<content hash>.html``."""
    return out / REPORTS_DIR / f"{content_hash.replace(':', '_')}.html"


def build_flight_report(item: tuple[str, str, tuple[str, ...]]) -> str:
    """Build one flight's HTML report (a batch engine task).

    Args:
        item: (log path, output path, estimators).

    Returns:
        The output path, or ``error: <one line>`` when the report could not be built.
    """
    from cubelog.errors import CubelogError
    from cubelog.reports.gather import report_from_paths

    path, out, names = item
    Path(out).parent.mkdir(parents=True, exist_ok=True)
    try:
        return str(report_from_paths([Path(path)], out, estimators=names))
    except (CubelogError, ValueError, OSError) as exc:
        return "error: " + " ".join(str(exc).split())


def outliers(table: Any) -> Any:
    """Flag outliers (see the module docstring).

    Args:
        table: The batch table (a DataFrame).

    Returns:
        A boolean DataFrame with columns ``outlier_x``, ``outlier_y``, ``outlier_z`` and
        ``mz_x`` .. ``mz_z`` (the modified z-scores), aligned with ``table``.
    """
    import pandas as pd

    flags = pd.DataFrame(index=table.index)
    for a in AXES:
        flags[f"outlier_{a}"] = False
        flags[f"mz_{a}"] = np.nan
    ok = table[table["status"] == "ok"]
    for _, grp in ok.groupby(["vehicle", "estimator"], sort=False):
        for a in AXES:
            vals = pd.to_numeric(grp[f"com_{a}_mm"], errors="coerce").dropna()
            if len(vals) < MIN_FLIGHTS_FOR_OUTLIERS:
                continue
            med = float(vals.median())
            mad = float((vals - med).abs().median())
            if not mad > 0:
                continue
            mz = 0.6745 * (vals - med).abs() / mad
            flags.loc[mz.index, f"mz_{a}"] = mz
            flags.loc[mz.index, f"outlier_{a}"] = mz > OUTLIER_Z
    return flags


def _fmt(v: Any, spec: str = ".2f") -> str:
    if v is None or (isinstance(v, float) and not np.isfinite(v)):
        return "–"
    try:
        import pandas as pd

        if pd.isna(v):
            return "–"
    except (TypeError, ValueError):
        pass
    return format(float(v), spec)


def _time_figure(ok: Any, flags: Any, estimator: str, use_time: bool) -> Any:
    import plotly.graph_objects as go
    from plotly.subplots import make_subplots

    from cubelog.reports.spec import PALETTE

    fig = make_subplots(rows=3, cols=1, shared_xaxes=True, vertical_spacing=0.04)
    sel = ok[ok["estimator"] == estimator]
    for k, (vehicle, grp) in enumerate(sel.groupby("vehicle", sort=True)):
        color = PALETTE[k % len(PALETTE)]
        if use_time:
            x = [np.datetime64(int(t), "ns") for t in grp["start_ns"]]
        else:
            x = list(grp["flight_no"])
        for i, a in enumerate(AXES):
            y = grp[f"com_{a}_mm"].astype("float64").to_numpy()
            ci = grp[f"ci95_{a}_mm"].astype("float64").to_numpy()
            out = flags.loc[grp.index, f"outlier_{a}"].to_numpy(dtype=bool)
            keep = np.isfinite(y)
            err = None
            if np.isfinite(ci[keep]).any():
                err = {
                    "type": "data",
                    "array": np.where(np.isfinite(ci), ci, 0.0)[keep].tolist(),
                    "visible": True,
                    "thickness": 1,
                    "color": color,  # one colour: error bars cannot follow a per-point array
                }
            text = [
                html.escape(f"{Path(p).name} ({vehicle})") for p in grp["path"].to_numpy()[keep]
            ]
            fig.add_trace(
                go.Scatter(
                    x=[xv for xv, kk in zip(x, keep, strict=True) if kk],
                    y=y[keep].tolist(),
                    error_y=err,
                    mode="markers",
                    name=html.escape(str(vehicle)),
                    legendgroup=str(vehicle),
                    showlegend=i == 0,
                    text=text,
                    hovertemplate="%{text}<br>%{x}<br>" + a + " %{y:.2f} mm<extra></extra>",
                    marker={
                        "color": [("#c62828" if o else color) for o in out[keep]],
                        "symbol": ["x" if o else "circle" for o in out[keep]],
                        "size": [10 if o else 6 for o in out[keep]],
                    },
                ),
                row=i + 1,
                col=1,
            )
            fig.update_yaxes(title_text=f"CoM {a} (mm)", row=i + 1, col=1)
    fig.update_xaxes(title_text="flight start (UTC)" if use_time else "flight", row=3, col=1)
    fig.update_layout(
        template="plotly_white",
        height=640,
        margin={"l": 60, "r": 20, "t": 20, "b": 50},
        legend={"orientation": "h", "y": 1.04},
    )
    return fig


def _box_figure(ok: Any) -> Any:
    import plotly.graph_objects as go
    from plotly.subplots import make_subplots

    from cubelog.reports.spec import PALETTE

    fig = make_subplots(rows=1, cols=3, subplot_titles=[f"{a} (mm)" for a in AXES])
    for k, (est, grp) in enumerate(ok.groupby("estimator", sort=False)):
        for i, a in enumerate(AXES):
            y = grp[f"com_{a}_mm"].astype("float64")
            keep = y.notna()
            fig.add_trace(
                go.Box(
                    x=[html.escape(str(v)) for v in grp["vehicle"][keep]],
                    y=y[keep].tolist(),
                    name=html.escape(str(est)),
                    legendgroup=str(est),
                    showlegend=i == 0,
                    boxpoints=False,
                    marker={"color": PALETTE[k % len(PALETTE)]},
                    offsetgroup=str(est),
                ),
                row=1,
                col=i + 1,
            )
    fig.update_layout(
        template="plotly_white",
        height=380,
        boxmode="group",
        margin={"l": 50, "r": 20, "t": 40, "b": 50},
    )
    return fig


TEMPLATE = """<!DOCTYPE html>
<html lang="en">
<head>
<meta charset="utf-8">
<meta name="viewport" content="width=device-width, initial-scale=1">
<meta name="generator" content="{{ generator }}">
<title>{{ title }}</title>
<style>{{ css }}</style>
<script>{{ plotlyjs }}</script>
</head>
<body>
<header><h1>{{ title }}</h1><div class="sub">{{ subtitle }}</div></header>
<main style="padding: 8px 28px 40px">
<section id="summary"><h2>Summary</h2>
<table><thead><tr><th>status</th><th>rows</th></tr></thead><tbody>
{%- for s, n in counts %}<tr><td>{{ s }}</td><td class="num">{{ n }}</td></tr>{% endfor %}
</tbody></table>
<p class="caption">One row per log and estimator. Estimators: {{ estimators }}.</p>
</section>
<section id="trend"><h2>CoM over flight start time</h2>
{%- if trend %}<div class="figure">{{ trend }}</div>
<p class="caption">{{ trend_caption }}</p>
{%- else %}<p class="note">No flight gave an estimate.</p>{% endif %}
</section>
<section id="vehicles"><h2>Distributions per vehicle</h2>
{%- if boxes %}<div class="figure">{{ boxes }}</div>{% else %}
<p class="note">No flight gave an estimate.</p>{% endif %}
</section>
<section id="outliers"><h2>Outliers</h2>
<p class="note">{{ rule }}</p>
{%- if outlier_rows %}
<div class="tablewrap"><table><thead><tr>{% for c in outlier_cols %}<th>{{ c }}</th>{% endfor %}
</tr></thead><tbody>
{%- for r in outlier_rows %}<tr>{% for c in r %}<td>{{ c }}</td>{% endfor %}</tr>{% endfor %}
</tbody></table></div>
{%- else %}<p>No flight is flagged.</p>{% endif %}
</section>
<section id="flights"><h2>Flights</h2>
<div class="tablewrap"><table><thead><tr>{% for c in flight_cols %}<th>{{ c }}</th>{% endfor %}
</tr></thead><tbody>
{%- for r in flight_rows %}<tr class="flight">
<td>{% if r.link %}<a href="{{ r.link }}">{{ r.name }}</a>{% else %}{{ r.name }}{% endif %}</td>
{%- for c in r.cells %}<td>{{ c }}</td>{% endfor %}</tr>{% endfor %}
</tbody></table></div>
<p class="caption">{{ flights_caption }}</p>
</section>
{%- if problem_rows %}
<section id="problems"><h2>No estimate or error</h2>
<div class="tablewrap"><table><thead><tr><th>log</th><th>estimator</th><th>status</th>
<th>reason</th></tr></thead><tbody>
{%- for r in problem_rows %}<tr>{% for c in r %}<td>{{ c }}</td>{% endfor %}</tr>{% endfor %}
</tbody></table></div>
</section>
{%- endif %}
</main>
<footer>Made by {{ generator }} from {{ table }}.</footer>
</body>
</html>
"""


def fleet_html(table: Any, out: Path, estimators: list[str] | None = None) -> Path:
    """Write ``out`` (``DIR/fleet.html``) from a batch table.

    Args:
        table: The batch table (``flights.parquet`` as a DataFrame).
        out: The HTML file; flight reports are looked for in ``out.parent/reports``.
        estimators: The estimators in the order to show (the first is drawn over time);
            default: those in the table.

    Returns:
        The path written.

    Raises:
        OSError: When the file cannot be written.
    """
    import jinja2
    from markupsafe import Markup
    from plotly.offline import get_plotlyjs

    from cubelog.reports.html import CSS, plotly_div
    from cubelog.version import __version__

    table = table.reset_index(drop=True)
    names = estimators or list(dict.fromkeys(table["estimator"].astype(str)))
    table = table[table["estimator"].isin(names)].reset_index(drop=True)
    flags = outliers(table)
    ok = table[table["status"] == "ok"].copy()
    first = names[0] if names else ""
    order = table.drop_duplicates("content_hash").reset_index(drop=True)
    number = {h: i + 1 for i, h in enumerate(order["content_hash"])}
    ok["flight_no"] = ok["content_hash"].map(number)
    use_time = bool(len(ok)) and bool(ok["start_ns"].notna().all())

    def fig_html(fig: Any, div_id: str) -> Markup:
        return Markup(plotly_div(fig, div_id))

    trend = boxes = None
    n_first = int((ok["estimator"] == first).sum())
    if n_first:
        trend = fig_html(_time_figure(ok, flags, first, use_time), "fleet-trend")
    if len(ok):
        boxes = fig_html(_box_figure(ok), "fleet-boxes")
    has_ci = bool(len(ok)) and bool(ok[[f"ci95_{a}_mm" for a in AXES]].notna().any().any())
    trend_caption = (
        f"Estimator {first}: one point per flight ({n_first} flights), colour per vehicle"
        + (
            ", error bars the 95 % interval"
            if has_ci
            else "; the estimator reports no interval, so there are no error bars"
        )
        + ". Red crosses: outliers on that axis."
        + ("" if use_time else " Some logs have no absolute start time: flights are numbered.")
    )
    rule = (
        "Outlier rule, per vehicle, estimator and axis: modified z-score "
        f"0.6745·|x − median| / MAD above {OUTLIER_Z:g} (Iglewicz and Hoaglin), over the "
        f"vehicle's flights with an estimate; only for a vehicle with at least "
        f"{MIN_FLIGHTS_FOR_OUTLIERS} such flights and a MAD above zero."
    )
    outlier_rows = []
    for idx in table.index:
        axes = [a for a in AXES if flags.at[idx, f"outlier_{a}"]]
        if not axes:
            continue
        r = table.loc[idx]
        outlier_rows.append(
            [
                Path(str(r["path"])).name,
                str(r["vehicle"]),
                str(r["estimator"]),
                ", ".join(axes),
                ", ".join(_fmt(r[f"com_{a}_mm"]) for a in axes),
                ", ".join(_fmt(flags.at[idx, f"mz_{a}"], ".1f") for a in axes),
            ]
        )
    flight_rows = []
    base = out.parent
    for _, r in table.iterrows():
        rep = flight_report_path(base, str(r["content_hash"]))
        link = rep.relative_to(base).as_posix() if rep.exists() else None
        ci = [r[f"ci95_{a}_mm"] for a in AXES]
        flight_rows.append(
            {
                "name": Path(str(r["path"])).name,
                "link": link,
                "cells": [
                    str(r["vehicle"]),
                    "–" if r["start_time"] is None or _isna(r["start_time"]) else r["start_time"],
                    str(r["estimator"]),
                    str(r["status"]),
                    ", ".join(_fmt(r[f"com_{a}_mm"]) for a in AXES),
                    ", ".join(_fmt(c) for c in ci),
                    _fmt(r["convergence_s"], ".1f"),
                    str(int(r["n_warnings"])) if not _isna(r["n_warnings"]) else "0",
                ],
            }
        )
    problem_rows = [
        [Path(str(r["path"])).name, str(r["estimator"]), str(r["status"]), str(r["reason"])]
        for _, r in table[table["status"] != "ok"].iterrows()
    ]
    counts = [(s, int(n)) for s, n in table["status"].value_counts().items()]
    env = jinja2.Environment(autoescape=True, undefined=jinja2.StrictUndefined)
    text = env.from_string(TEMPLATE).render(
        title="Fleet report",
        subtitle=f"{len(order)} logs, {len(table)} rows, {table['vehicle'].nunique()} vehicles",
        generator=f"cubelog {__version__}",
        css=Markup(CSS),
        plotlyjs=Markup(get_plotlyjs()),
        counts=counts,
        estimators=", ".join(names),
        trend=trend,
        trend_caption=trend_caption,
        boxes=boxes,
        rule=rule,
        outlier_cols=["log", "vehicle", "estimator", "axes", "CoM (mm)", "modified z"],
        outlier_rows=outlier_rows,
        flight_cols=[
            "log",
            "vehicle",
            "start (UTC)",
            "estimator",
            "status",
            "CoM x, y, z (mm)",
            "95 % ± (mm)",
            "conv. s",
            "warnings",
        ],
        flight_rows=flight_rows,
        flights_caption="The log's name links to its own report when it was built "
        "(cubelog batch --reports).",
        problem_rows=problem_rows,
        table=str(base / "flights.parquet"),
    )
    out.write_text(text, encoding="utf-8")
    return out


def _isna(v: Any) -> bool:
    import pandas as pd

    try:
        return bool(pd.isna(v))
    except (TypeError, ValueError):
        return False

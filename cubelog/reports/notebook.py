"""What notebooks show of cubelog's objects: small HTML summaries (for ``_repr_html_``) and
matplotlib plots (for ``.plot()``).

``FlightLog._repr_html_`` and ``ReplayResult._repr_html_`` delegate to :func:`log_html` and
:func:`replay_html`; their ``.plot()`` methods to :func:`plot_log` and :func:`plot_replay`.
Every string taken from a log is HTML-escaped.
"""

from __future__ import annotations

import html
from collections.abc import Iterable, Sequence
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from matplotlib.axes import Axes
    from matplotlib.figure import Figure

    from cubelog.log.flightlog import FlightLog
    from cubelog.replay.run import ReplayResult
    from cubelog.reports.spec import Panel

MAX_TOPICS_SHOWN = 40

_STYLE = (
    "<style>.cubelog-repr table{border-collapse:collapse;font-size:12px}"
    ".cubelog-repr th,.cubelog-repr td{text-align:left;padding:1px 10px 1px 0;"
    "border-bottom:1px solid #e3e3e3;vertical-align:top}"
    ".cubelog-repr .warn{color:#9a3412}</style>"
)


def _e(x: Any) -> str:
    return html.escape(str(x))


def _kv_table(rows: Iterable[tuple[str, Any]]) -> str:
    cells = "".join(f"<tr><th>{_e(k)}</th><td>{_e(v)}</td></tr>" for k, v in rows)
    return f"<table>{cells}</table>"


def log_html(log: FlightLog) -> str:
    """A small HTML summary of a log: file, format, duration, start, topics (count and rate),
    signals found, whether replay is possible and the reader's warnings."""
    from cubelog.reports.sections.formatting import fmt_start, replay_missing_text

    stats = log.topic_stats()
    missing = log.missing_for_replay()
    rows: list[tuple[str, Any]] = [
        ("format", log.format),
        ("duration", f"{log.duration_s:.2f} s"),
        ("start", fmt_start(log.start_ns)),
        ("topics", f"{len(stats)} ({sum(s.count for s in stats)} messages)"),
        ("signals", ", ".join(log.available_signals()) or "none"),
        ("replay", "possible" if not missing else "not possible: missing " + ", ".join(missing)),
    ]
    trs = "".join(
        f"<tr><td>{_e(s.name)}</td><td>{_e(s.type)}</td><td>{s.count}</td>"
        f"<td>{s.rate_hz:.1f}</td></tr>"
        for s in stats[:MAX_TOPICS_SHOWN]
    )
    more = len(stats) - MAX_TOPICS_SHOWN
    if more > 0:
        trs += f"<tr><td colspan=4>… {more} more</td></tr>"
    topics = (
        f"<details><summary>{len(stats)} topics</summary><table><tr><th>topic</th><th>type</th>"
        f"<th>count</th><th>rate (Hz)</th></tr>{trs}</table></details>"
    )
    warn = ""
    if missing:
        warn += f"<p class='warn'>{_e(replay_missing_text(missing))}</p>"
    w = log.damage.warnings
    if w:
        items = "".join(f"<li>{_e(x)}</li>" for x in w[:10])
        extra = f"<li>… {len(w) - 10} more</li>" if len(w) > 10 else ""
        warn += (
            f"<details><summary class='warn'>{len(w)} reader warning(s)</summary>"
            f"<ul>{items}{extra}</ul></details>"
        )
    return (
        f"{_STYLE}<div class='cubelog-repr'><b>FlightLog</b> <code>{_e(log.path)}</code>"
        f"{_kv_table(rows)}{topics}{warn}</div>"
    )


def _mm(v: Sequence[Any] | None) -> str:
    from cubelog.reports.sections.formatting import fmt_vec_mm

    return fmt_vec_mm(v) + " mm" if v is not None else "–"


def replay_html(result: ReplayResult) -> str:
    """A small HTML summary of a replay: estimator, CoM estimate, truth, error, convergence,
    samples and warnings."""
    from cubelog.reports.sections.formatting import fmt

    s = result.summary
    err = s.get("error_mm")
    rows: list[tuple[str, Any]] = [
        ("CoM estimate", _mm(s.get("com"))),
        ("truth", _mm(s.get("com_true"))),
        (
            "error",
            "–" if not err else "[" + ", ".join(fmt(e, "+.2f") for e in err) + "] mm",
        ),
        (
            "converged after",
            "not converged"
            if s.get("convergence_s") is None
            else f"{float(s['convergence_s']):.1f} s (reference: "
            f"{s.get('convergence_reference', 'truth')})",
        ),
        (
            "samples",
            f"{s.get('samples', '–')} over {fmt(s.get('duration_s'), '.1f')} s, "
            f"dithered {fmt(s.get('dither_s'), '.1f')} s",
        ),
    ]
    src = result.details.get("log")
    if src:
        rows.append(("log", src))
    warn = "".join(f"<p class='warn'>{_e(w)}</p>" for w in s.get("warnings") or [])
    return (
        f"{_STYLE}<div class='cubelog-repr'><b>ReplayResult</b> "
        f"<code>{_e(result.estimator)}</code>{_kv_table(rows)}{warn}</div>"
    )


def _new_figure(nrows: int, height: float) -> tuple[Figure, list[Axes]]:
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(
        nrows, 1, sharex=True, figsize=(9, height), squeeze=False, layout="constrained"
    )
    return fig, list(axes[:, 0])


def _merge(panels: Sequence[Panel], title: str, ylabel: str) -> Panel:
    """Panels of one unit drawn on one axes, each line in its own colour."""
    from cubelog.reports.spec import PALETTE, Panel

    merged = Panel(title, ylabel)
    k = 0
    for p in panels:
        solid = [ln for ln in p.lines if not ln.dash]
        for ln in solid:
            ln.color = PALETTE[k % len(PALETTE)]
            k += 1
        for ln in p.lines:
            if ln.dash and solid:  # a setpoint: the colour of its signal
                ln.color = solid[0].color
                if ln.name == "setpoint":
                    ln.name = f"{solid[0].name} setpoint"
            merged.lines.append(ln)
    return merged


def _params(log: FlightLog) -> Any:
    from cubelog.errors import CubelogError
    from cubelog.model.params import Params
    from cubelog.replay.run import params_for_log

    try:
        return params_for_log(log)[0]
    except CubelogError:
        return Params()


def plot_log(log: FlightLog, ax: Axes | None = None) -> Figure:
    """Plot a log with matplotlib.

    Without ``ax``: a new figure of the attitude (roll, pitch, yaw), position, servo angles
    (with the servo limit and saturation) and thrusts, whichever the log has (the gyro when it
    has none of them). With ``ax``: the attitude (else the gyro) into that axes.

    Returns:
        The figure drawn into.
    """
    from cubelog.reports.pdf import draw_panel
    from cubelog.reports.sections.flight import flight_figures

    figs = flight_figures(log, _params(log))
    panels: list[Panel] = []
    if "attitude" in figs:
        panels.append(_merge(figs["attitude"].panels, "attitude", "rad"))
    if ax is not None:
        if not panels and "imu" in figs:
            panels.append(figs["imu"].panels[0])
        if panels:
            draw_panel(ax, panels[0])
        ax.set_xlabel("time (s)")
        return ax.figure  # type: ignore[return-value]
    if "position" in figs:
        panels.append(_merge(figs["position"].panels, "position (NED)", "m"))
    if "actuators" in figs:
        panels.extend(figs["actuators"].panels)
    if not panels and "imu" in figs:
        panels.extend(figs["imu"].panels)
    fig, axes = _new_figure(max(len(panels), 1), 2.0 * max(len(panels), 1) + 0.6)
    for a, p in zip(axes, panels, strict=False):
        draw_panel(a, p)
    axes[-1].set_xlabel("time (s)")
    fig.suptitle(str(log.path), fontsize=9)
    return fig


def plot_replays(results: Sequence[ReplayResult], title: str = "") -> Figure:
    """Plot several replays' CoM estimates (mm) on x, y and z: their 95 % intervals when the
    traces have them, the truth when known, the convergence times in the legend, each axis
    from when it is observable (the report's figure, see
    :func:`cubelog.reports.sections.com.com_figure`).

    Returns:
        The new figure.
    """
    from cubelog.reports.pdf import draw_panel
    from cubelog.reports.sections.com import com_figure

    spec = com_figure(list(results))
    fig, axes = _new_figure(3, 7.0)
    for a, p in zip(axes, spec.panels, strict=True):
        draw_panel(a, p)
    axes[-1].set_xlabel(spec.xlabel)
    fig.suptitle(title or spec.title, fontsize=10)
    return fig


def plot_replay(result: ReplayResult, ax: Axes | None = None) -> Figure:
    """Plot a replay's CoM estimate (mm), against the truth when known, with its convergence
    marked.

    Without ``ax``: a new figure with x, y and z on three axes; with ``ax``: the three
    components into that axes.

    Returns:
        The figure drawn into.
    """
    from cubelog.reports.pdf import draw_panel
    from cubelog.reports.sections.com import com_figure

    spec = com_figure([result])
    for p in spec.panels:
        for ln in p.lines:
            ln.name = ln.name.replace(f"{result.estimator} ", "")
    if ax is not None:
        merged = _merge(spec.panels, f"{result.estimator}: CoM estimate", "mm")
        for p in spec.panels:
            merged.hlines.extend(p.hlines)
        merged.vlines = spec.panels[0].vlines
        draw_panel(ax, merged)
        ax.set_xlabel(spec.xlabel)
        return ax.figure  # type: ignore[return-value]
    fig, axes = _new_figure(3, 6.5)
    for a, p in zip(axes, spec.panels, strict=True):
        draw_panel(a, p)
    axes[-1].set_xlabel(spec.xlabel)
    what = "against the truth" if result.summary.get("com_true") else "(no truth known)"
    fig.suptitle(f"{result.estimator}: CoM estimate {what}", fontsize=10)
    return fig

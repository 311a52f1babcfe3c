"""The report's content as plain data: sections of text, tables and figure specifications.

Both renderers (:mod:`cubelog.reports.html` with plotly, :mod:`cubelog.reports.pdf` with
matplotlib) draw the same specifications, so the two reports always hold the same sections and
figures. Time series are downsampled here, once, with min/max envelopes (:func:`envelope`).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import numpy.typing as npt

FloatArray = npt.NDArray[np.float64]

MAX_BUCKETS = 2000
"""Buckets per displayed trace: a longer trace is drawn as the min and max of each bucket."""

PALETTE = (
    "#1f77b4",
    "#d62728",
    "#2ca02c",
    "#ff7f0e",
    "#9467bd",
    "#8c564b",
    "#e377c2",
    "#17becf",
    "#bcbd22",
    "#7f7f7f",
)
"""Colours, in order: x/y/z (or 1..4) components take the first ones."""


def envelope(
    t: npt.ArrayLike, y: npt.ArrayLike, buckets: int = MAX_BUCKETS, scale: float | None = None
) -> tuple[FloatArray, FloatArray]:
    """Downsample a trace for display so that its peaks survive.

    A trace of at most ``2 * buckets`` samples is returned unchanged. A longer one is cut into
    ``buckets`` equal runs of samples; each run contributes its minimum and its maximum, at their
    own times and in time order, so the drawn line covers the whole min/max envelope. NaN samples
    are ignored (a run of only NaN yields NaN, which breaks the line there).

    Args:
        t: Sample times (1-D, sorted).
        y: Values (1-D, as long as ``t``).
        buckets: Number of runs.
        scale: Draw ``y * scale`` (the same numbers as scaling ``y`` first, without a scaled
            copy of the whole trace).

    Returns:
        (times, values), float64, at most ``2 * buckets`` long.
    """
    tt = np.asarray(t, dtype=np.float64).ravel()
    yy = np.asarray(y, dtype=np.float64)
    n = yy.size
    if len(tt) != n:
        raise ValueError(f"envelope: {len(tt)} times for {n} values")
    if buckets < 1 or n <= 2 * buckets:
        return tt, yy.ravel() if scale is None else yy.ravel() * scale
    from cubelog.reports.downsample import envelope_index

    flat = yy if yy.ndim == 1 else yy.ravel()  # a strided column as it is: no copy
    k = -(-n // buckets)
    idx = envelope_index(flat, k, 1.0 if scale is None else scale, scale is not None)
    return tt[idx], flat[idx] if scale is None else flat[idx] * scale


MAX_INTERVALS = 300
"""Shaded intervals drawn per panel; more are merged across their smallest gaps."""


def merge_intervals(
    intervals: list[tuple[float, float]], max_n: int = MAX_INTERVALS
) -> list[tuple[float, float]]:
    """At most ``max_n`` intervals covering ``intervals``: the closest neighbours are joined
    first (a display simplification; the tables list every interval)."""
    ivs = sorted((float(a), float(b)) for a, b in intervals)
    if len(ivs) <= max_n:
        return ivs
    starts = np.array([a for a, _ in ivs])
    ends = np.array([b for _, b in ivs])
    gaps = starts[1:] - ends[:-1]
    # Keep the max_n - 1 largest gaps as breaks.
    keep = np.sort(np.argsort(gaps)[len(gaps) - (max_n - 1) :])
    out = []
    first = 0
    for k in keep:
        out.append((float(starts[first]), float(ends[k])))
        first = int(k) + 1
    out.append((float(starts[first]), float(ends[-1])))
    return out


@dataclass
class Line:
    """One trace of a time-series panel (already downsampled).

    Attributes:
        name: Legend entry.
        t: Times, s.
        y: Values.
        color: A colour (``#rrggbb``), or None for the renderer's choice.
        dash: Draw dashed (setpoints, references).
        width: Line width in points.
    """

    name: str
    t: FloatArray
    y: FloatArray
    color: str | None = None
    dash: bool = False
    width: float = 1.2

    @classmethod
    def of(
        cls,
        name: str,
        t: npt.ArrayLike,
        y: npt.ArrayLike,
        color: str | None = None,
        dash: bool = False,
        buckets: int = MAX_BUCKETS,
        scale: float | None = None,
    ) -> Line:
        """A line from full-rate samples (times ``scale`` when given), downsampled with
        :func:`envelope`."""
        tt, yy = envelope(t, y, buckets, scale)
        return cls(name, tt, yy, color, dash)


@dataclass
class Marker:
    """A horizontal or vertical reference line (a limit, a truth, a convergence time).

    ``legend``: the label goes to the legend instead of beside the line (for lines that may
    fall close together, such as the convergence times of several estimators).
    """

    value: float
    label: str
    color: str = "#555555"
    dash: bool = True
    legend: bool = False


@dataclass
class Band:
    """A shaded band between two traces (an estimate's 95 % interval), already downsampled."""

    name: str
    t: FloatArray
    lo: FloatArray
    hi: FloatArray
    color: str | None = None


@dataclass
class Panel:
    """One axes of a time-series figure.

    Attributes:
        title: Panel title.
        ylabel: Y axis label with its unit.
        lines: The traces.
        hlines: Horizontal reference lines (limits, truths).
        vlines: Vertical reference lines (convergence times).
        shaded: Time intervals (s) to shade, for example servo saturation.
        shaded_label: Legend words for the shaded intervals.
        bands: Shaded bands between two traces (intervals).
        ylim: The y range to show (None: the renderer's, from every line).
    """

    title: str
    ylabel: str
    lines: list[Line] = field(default_factory=list)
    hlines: list[Marker] = field(default_factory=list)
    vlines: list[Marker] = field(default_factory=list)
    shaded: list[tuple[float, float]] = field(default_factory=list)
    shaded_label: str = ""
    bands: list[Band] = field(default_factory=list)
    ylim: tuple[float, float] | None = None


@dataclass
class TimeFigure:
    """Panels over a shared time axis, laid out in ``ncols`` columns (row-major)."""

    title: str
    panels: list[Panel]
    ncols: int = 1
    xlabel: str = "time (s)"
    caption: str = ""

    @property
    def nrows(self) -> int:
        """Rows of panels."""
        return -(-len(self.panels) // max(self.ncols, 1))


@dataclass
class BoxFigure:
    """Box plots: one panel per metric, one box per group (estimator).

    Attributes:
        title: Figure title.
        panels: (panel title, y label, group name -> values) per panel.
        caption: Words under the figure.
    """

    title: str
    panels: list[tuple[str, str, dict[str, FloatArray]]]
    caption: str = ""


@dataclass
class HeatFigure:
    """A metric over a grid of two swept parameters (or a curve over one).

    Attributes:
        title: Figure title.
        x_name: Parameter on the x axis.
        x: Its values.
        y_name: Parameter on the y axis (None: a curve over ``x``).
        y: Its values (empty for a curve).
        z: (len(y), len(x)) metric values (a curve: (1, len(x))).
        zlabel: Metric name with its unit.
        caption: Words under the figure.
    """

    title: str
    x_name: str
    x: FloatArray
    y_name: str | None
    y: FloatArray
    z: FloatArray
    zlabel: str
    caption: str = ""


@dataclass
class Table:
    """A table of already formatted cells."""

    columns: list[str]
    rows: list[list[str]]
    title: str = ""
    caption: str = ""


@dataclass
class Text:
    """A paragraph. ``kind`` is ``p`` (plain), ``note`` or ``warn`` (highlighted)."""

    text: str
    kind: str = "p"


@dataclass
class Heading:
    """A sub-heading inside a section."""

    text: str


Figure = TimeFigure | BoxFigure | HeatFigure
Block = Text | Heading | Table | TimeFigure | BoxFigure | HeatFigure


@dataclass
class Section:
    """A report section: an anchor id, a title and its blocks in order."""

    id: str
    title: str
    blocks: list[Block] = field(default_factory=list)

    @property
    def figures(self) -> list[Figure]:
        """The section's figures."""
        return [b for b in self.blocks if isinstance(b, TimeFigure | BoxFigure | HeatFigure)]


@dataclass
class Document:
    """The whole report: title, a subtitle line and the sections."""

    title: str
    subtitle: str
    sections: list[Section]
    generator: str = ""

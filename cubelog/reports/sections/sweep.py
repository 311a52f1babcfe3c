"""The parameter sweep section: the error and convergence time over the swept parameters (a
heat map over two, a curve over one) and the table of combinations."""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from cubelog.reports.data import SWEEP_RESULT_COLUMNS, ReportParts
from cubelog.reports.sections.formatting import SECTION_TITLES, XYZ, capped, fmt
from cubelog.reports.spec import Block, HeatFigure, Section, Table, Text

if TYPE_CHECKING:
    import pandas as pd


def sweep_parameters(df: pd.DataFrame) -> list[str]:
    """The swept parameter columns of a sweep table (numeric, not a result column)."""
    import pandas as pd

    return [
        str(c)
        for c in df.columns
        if str(c) not in SWEEP_RESULT_COLUMNS
        and str(c) != "error_norm_mm"
        and pd.api.types.is_numeric_dtype(df[c])
    ]


def _grid(df: pd.DataFrame, params: list[str], metric: str) -> HeatFigure | None:
    if not params or metric not in df.columns:
        return None
    label = {"error_norm_mm": "|error| (mm)", "convergence_s": "convergence time (s)"}[metric]
    px = params[0]
    cap = ""
    if len(params) == 1:
        g = df.groupby(px)[metric].min().sort_index()
        return HeatFigure(
            f"{label} over {px}",
            px,
            g.index.to_numpy(float),
            None,
            np.zeros(0),
            g.to_numpy(float)[None, :],
            label,
        )
    py = params[1]
    if len(params) > 2:
        cap = "Best (minimum) over " + ", ".join(params[2:]) + " at each cell."
    piv = df.pivot_table(index=py, columns=px, values=metric, aggfunc="min", dropna=False)
    piv = piv.sort_index().sort_index(axis=1)
    return HeatFigure(
        f"{label} over {px} and {py}",
        px,
        piv.columns.to_numpy(float),
        py,
        piv.index.to_numpy(float),
        piv.to_numpy(float),
        label,
        cap,
    )


def sweep_section(data: ReportParts) -> Section | None:
    """The sweep section (None without a sweep table)."""
    df = data.sweep
    if df is None or not len(df):
        return None
    df = df.copy()
    params = sweep_parameters(df)
    if "error_norm_mm" not in df.columns and all(f"error_mm_{a}" in df for a in XYZ):
        df["error_norm_mm"] = np.sqrt(sum(df[f"error_mm_{a}"].astype(float) ** 2 for a in XYZ))
    blocks: list[Block] = [Text(f"{len(df)} combinations of " + (", ".join(params) or "?") + ".")]
    for metric in ("error_norm_mm", "convergence_s"):
        h = _grid(df, params, metric)
        if h is not None:
            blocks.append(h)
    cols = [c for c in [*params, "error_norm_mm", "convergence_s"] if c in df.columns]
    rows = [[fmt(v, ".4g") for v in rec] for rec in df[cols].itertuples(index=False)]
    rows, more = capped(rows, "combinations")
    blocks.append(Table(cols, rows, title="Combinations", caption=more))
    return Section("sweep", SECTION_TITLES["sweep"], blocks)

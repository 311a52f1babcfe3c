"""The comparison section: the estimators compared (the comparison table, else the replays side
by side) and the Monte-Carlo runs (a table and box plots)."""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np
import numpy.typing as npt

from cubelog.reports.data import ReportParts
from cubelog.reports.sections.com import REPLAY_COLUMNS, replay_rows
from cubelog.reports.sections.formatting import SECTION_TITLES, XYZ, fmt
from cubelog.reports.spec import Block, BoxFigure, Section, Table

if TYPE_CHECKING:
    import pandas as pd

FloatArray = npt.NDArray[np.float64]


COMPARISON_UNITS = {
    "com": "m",
    "error_mm": "mm",
    "spread_mm": "mm",
    "error_norm_mm": "mm",
    "rms_after_convergence_mm": "mm",
    "convergence_s": "s",
    "peak_error_mm": "mm",
    "us_per_sample": "µs",
    "agreement_mm": "mm",
}


COMPARISON_COLUMNS = (
    # (column base, header, scale, format)
    ("com", "{a} (mm)", 1000.0, "+.2f"),
    ("error_mm", "err {a} (mm)", 1.0, "+.2f"),
    ("error_norm_mm", "|err| (mm)", 1.0, ".2f"),
    ("convergence_s", "conv. (s)", 1.0, ".1f"),
    ("rms_after_convergence_mm", "RMS (mm)", 1.0, ".2f"),
    ("peak_error_mm", "peak (mm)", 1.0, ".1f"),
    ("agreement_mm", "agree (mm)", 1.0, ".2f"),
    ("us_per_sample", "µs/sample", 1.0, ".3f"),
)
"""The comparison table's columns: units in the headers, one number format per unit."""


def comparison_rows(df: pd.DataFrame) -> tuple[list[str], list[list[str]]]:
    """The comparison table, one row per estimator: the columns of :data:`COMPARISON_COLUMNS`
    that hold at least one value (CoM in mm, errors in mm, times in s), consistent decimals."""
    frame = df
    if "estimator" in frame.columns:
        frame = frame.set_index("estimator")
    cols: list[tuple[str, str, float, str]] = []
    for base, header, scale, spec in COMPARISON_COLUMNS:
        if "{a}" in header:
            cols += [(f"{base}_{a}", header.format(a=a), scale, spec) for a in XYZ]
        else:
            cols.append((base, header, scale, spec))
    present = [
        c for c in cols if c[0] in frame.columns and frame[c[0]].astype(float).notna().any()
    ]
    rows = []
    for name, rec in frame.iterrows():
        cells = [str(name)]
        for col, _, scale, spec in present:
            v = rec[col]
            ok = v is not None and np.isfinite(float(v))
            cells.append(format(float(v) * scale, spec) if ok else "–")
        rows.append(cells)
    return ["estimator", *[c[1] for c in present]], rows


def comparison_section(data: ReportParts) -> Section | None:
    """The comparison section (None without a comparison, two replays or a bench table)."""
    blocks: list[Block] = []
    if data.comparison is not None:
        cols, rows = comparison_rows(data.comparison)
        blocks.append(
            Table(
                cols,
                rows,
                title="Estimators compared",
                caption="x, y, z: the final CoM estimate; err: estimate − truth; conv.: the "
                "time from which the error stays within 2 mm; RMS: the error's RMS after "
                "convergence; peak: the largest error; agree: the distance to the "
                "estimators' median (all of them); µs/sample: compute time, every "
                "estimator warmed first.",
            )
        )
    elif len(data.replays) >= 2:
        blocks.append(
            Table(
                list(REPLAY_COLUMNS),
                replay_rows(data.replays),
                title="Estimators compared (from the replays)",
            )
        )
    bench = data.bench
    if bench is not None and len(bench):
        import pandas as pd

        groups = [str(g) for g in pd.unique(bench["estimator"].astype(str))]
        panels: list[tuple[str, str, dict[str, FloatArray]]] = []
        for col, title, unit in (
            ("error_norm_mm", "final error norm", "mm"),
            ("convergence_s", "convergence time", "s"),
        ):
            if col not in bench.columns:
                continue
            vals: dict[str, FloatArray] = {
                g: np.asarray(
                    bench.loc[bench["estimator"].astype(str) == g, col].astype(float).dropna(),
                    dtype=np.float64,
                )
                for g in groups
            }
            panels.append((title, f"{col.replace('_', ' ')} ({unit})", vals))
        rows = []
        for g in groups:
            sub = bench[bench["estimator"].astype(str) == g]
            err = sub["error_norm_mm"].astype(float) if "error_norm_mm" in sub else None
            conv = sub["convergence_s"].astype(float) if "convergence_s" in sub else None
            rows.append(
                [
                    g,
                    str(sub["run"].nunique()),
                    fmt(None if err is None else err.median(), ".3g"),
                    fmt(None if err is None else err.quantile(0.9), ".3g"),
                    fmt(None if conv is None else conv.median(), ".3g"),
                    str(0 if conv is None else int(conv.isna().sum())),
                ]
            )
        blocks.append(
            Table(
                [
                    "estimator",
                    "runs",
                    "median |error| (mm)",
                    "p90 |error| (mm)",
                    "median convergence (s)",
                    "not converged",
                ],
                rows,
                title="Monte-Carlo runs",
            )
        )
        if panels:
            blocks.append(
                BoxFigure(
                    "Monte-Carlo: error and convergence time per estimator",
                    panels,
                    caption="Runs that did not converge are left out of the convergence box.",
                )
            )
    if not blocks:
        return None
    return Section("comparison", SECTION_TITLES["comparison"], blocks)

"""What a report is made of (:class:`ReportParts`), its error type, and how a result table is
told apart (:func:`table_kind`). Nothing here knows how a report is gathered or drawn:
:mod:`cubelog.reports.gather` fills it, :mod:`cubelog.reports.content` and the renderers draw it."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

from cubelog.errors import CubelogError

if TYPE_CHECKING:
    import pandas as pd

    from cubelog.log.flightlog import FlightLog
    from cubelog.model.params import Params
    from cubelog.replay.allocation import AllocationReplay
    from cubelog.replay.run import ReplayResult


class ReportError(CubelogError, ValueError):
    """A report cannot be made as asked (an unknown output suffix, an unusable input)."""


SWEEP_RESULT_COLUMNS = frozenset(
    {"com_x", "com_y", "com_z", "error_mm_x", "error_mm_y", "error_mm_z", "convergence_s"}
)
"""The columns every sweep table has besides its swept parameters."""


@dataclass
class ReportParts:
    """Everything a report shows; every part is optional. (:class:`cubelog.reports.ReportData`
    adds writing the report and showing it in a notebook.)

    Attributes:
        log: The flight log (flight summary and flight data sections).
        replays: Estimator replays (ESC internals, CoM estimates), any estimator.
        comparison: Comparison table indexed by estimator (``com_x..z``, ``error_mm_x..z``,
            ``error_norm_mm``, ``rms_after_convergence_mm``, ``convergence_s``,
            ``peak_error_mm``, ``us_per_sample``; any may be missing or NaN).
        bench: Monte-Carlo results, one row per (run, estimator), with at least ``run``,
            ``estimator``, ``error_norm_mm`` and ``convergence_s``.
        sweep: A parameter sweep (``cubelog replay --sweep ... --out f.parquet``): the swept
            parameter columns plus ``com_x..z``, ``error_mm_x..z`` and ``convergence_s``.
        allocation: The allocation replay of the log.
        params: Vehicle parameters for the limits drawn (default: the log's onboard
            parameters, else Table 1).
        notes: Sentences shown at the top of the report (what was skipped and why).
        title: Report title (default: from the log or the results).
        recommended_reason: Why the comparison recommends its estimator (its
            ``recommended_reason``), when known.
    """

    log: FlightLog | None = None
    replays: list[ReplayResult] = field(default_factory=list)
    comparison: pd.DataFrame | None = None
    bench: pd.DataFrame | None = None
    sweep: pd.DataFrame | None = None
    allocation: AllocationReplay | None = None
    params: Params | None = None
    notes: list[str] = field(default_factory=list)
    title: str | None = None
    recommended_reason: str | None = None

    @property
    def empty(self) -> bool:
        """Nothing to report."""
        return (
            self.log is None
            and not self.replays
            and self.comparison is None
            and self.bench is None
            and self.sweep is None
            and self.allocation is None
        )


def table_kind(df: pd.DataFrame) -> str:
    """What a result table is: ``bench`` (one row per run and estimator), ``sweep`` (swept
    parameters with their results) or ``comparison`` (one row per estimator)."""
    cols = set(map(str, df.columns))
    if {"run", "estimator"} <= cols:
        return "bench"
    if SWEEP_RESULT_COLUMNS & cols and cols - SWEEP_RESULT_COLUMNS - {"error_norm_mm"}:
        numeric = [
            c
            for c in df.columns
            if str(c) not in SWEEP_RESULT_COLUMNS and _is_numeric(df[c]) and str(c) != "estimator"
        ]
        if numeric and "estimator" not in cols and df.index.name != "estimator":
            return "sweep"
    return "comparison"


def _is_numeric(col: Any) -> bool:
    import pandas as pd

    return bool(pd.api.types.is_numeric_dtype(col))

"""What a report is made of, and how to gather it from a log or from saved results."""

from __future__ import annotations

import zipfile
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

from cubelog.errors import CubelogError

if TYPE_CHECKING:
    import pandas as pd

    from cubelog.compare.options import ReplayOptions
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
class ReportData:
    """Everything a report shows; every part is optional.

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

    def build(self, out: str | Path) -> Path:
        """Write the report (``.html`` or ``.pdf``, see :func:`cubelog.reports.build_report`)."""
        from cubelog.reports.build import build_report

        return build_report(self, out)

    def _repr_html_(self) -> str:
        """What the report will show, for notebooks."""
        import html

        from cubelog.reports.notebook import log_html, replay_html

        parts = ["<div><b>ReportData</b>"]
        if self.log is not None:
            parts.append(log_html(self.log))
        parts.extend(replay_html(r) for r in self.replays)
        for name in ("comparison", "bench", "sweep"):
            df = getattr(self, name)
            if df is not None:
                parts.append(f"<p>{name}: {len(df)} rows × {len(df.columns)} columns</p>")
        if self.allocation is not None:
            parts.append(f"<p>allocation replay: {self.allocation.samples} samples</p>")
        parts.extend(f"<p><i>{html.escape(n)}</i></p>" for n in self.notes)
        parts.append("</div>")
        return "".join(parts)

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


def collect(
    log: FlightLog,
    estimators: Sequence[str] = ("esc",),
    allocation: bool = True,
    data: ReportData | None = None,
    options: ReplayOptions | None = None,
) -> ReportData:
    """Replay a log for a report: each estimator (when the log has what replay needs) and the
    allocation. What cannot run is said in ``notes`` instead of raising.

    Args:
        log: The log.
        estimators: Estimators to replay (names of ``cubelog.replay.ESTIMATORS``).
        allocation: Also rerun the allocation.
        data: Add to this instead of a new :class:`ReportData`.
        options: The replay options (``--params/--set/--servo/--diff/--truth``; default: the
            log's onboard parameters, measured servo angles, the causal differentiator, the
            log's own truth).

    Returns:
        The report data with ``log``, ``replays``, ``allocation`` and ``params`` set.
    """
    from cubelog.compare.options import ReplayOptions
    from cubelog.model.params import Params
    from cubelog.replay.allocation import replay_allocation
    from cubelog.replay.inputs import missing_for

    opts = options if options is not None else ReplayOptions()
    out = data if data is not None else ReportData()
    out.log = log
    try:
        params, origin = opts.params_for(log)
    except CubelogError as exc:
        if options is not None and (options.params_file or options.overrides):
            raise  # the user's own parameters are wrong: say so, do not report on defaults
        params, origin = Params(), "Table 1 defaults"
        out.notes.append(
            f"The log's vehicle parameters are unusable ({exc.one_line()}); "
            "Table 1 defaults are used."
        )
    if out.params is None:
        out.params = params
    missing = missing_for(log, opts.vehicle_for(log))
    if not missing and estimators:
        try:
            inputs = opts.inputs(log, params)
        except CubelogError as exc:
            out.notes.append(f"Replay not possible: {exc.one_line()}")
        else:
            for name in estimators:
                try:
                    out.replays.append(opts.replay(log, name, False, (params, origin), inputs))
                except CubelogError as exc:
                    out.notes.append(f"Replay of {name} failed: {exc.one_line()}")
    if allocation:
        try:
            out.allocation = replay_allocation(log, params, opts.vehicle_for(log))
        except CubelogError as exc:
            out.notes.append(f"Allocation replay failed: {exc.one_line()}")
    return out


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


def _archive_kind(path: Path) -> str | None:
    """The ``kind`` of a cubelog result archive (``replay``, ``compare``), or None."""
    import json

    if not zipfile.is_zipfile(path):
        return None
    try:
        with zipfile.ZipFile(path) as z:
            if "cubelog-result.json" not in z.namelist():
                return None
            kind = json.loads(z.read("cubelog-result.json")).get("kind")
    except (OSError, zipfile.BadZipFile, ValueError, AttributeError):
        return None
    return str(kind) if kind else None


def _load_comparison_archive(path: Path, data: ReportData) -> None:
    """A ``Comparison.save`` archive: its table and each estimator's replay result."""
    import io
    import json

    import pandas as pd

    from cubelog.replay.run import ReplayResult

    try:
        with zipfile.ZipFile(path) as z:
            names = z.namelist()
            if "comparison.json" in names:
                meta = json.loads(z.read("comparison.json"))
                reason = meta.get("recommended_reason") if isinstance(meta, dict) else None
                if reason:
                    data.recommended_reason = str(reason)
            if "comparison.parquet" in names:
                if data.comparison is not None:
                    raise ReportError(f"{path}: a second comparison table; give one")
                data.comparison = pd.read_parquet(io.BytesIO(z.read("comparison.parquet")))
            for name in names:
                if name.endswith(".cubelog"):
                    inner = io.BytesIO(z.read(name))
                    data.replays.append(ReplayResult.load(inner))  # type: ignore[arg-type]
    except (OSError, zipfile.BadZipFile, ValueError) as exc:
        raise ReportError(f"{path}: not a readable comparison archive ({exc})") from None


def load_inputs(
    paths: Sequence[str | Path],
    estimators: Sequence[str] = ("esc",),
    options: ReplayOptions | None = None,
    mapping: str | Path | None = None,
) -> ReportData:
    """Gather report data from files.

    Each path is one of: a saved replay result (:meth:`ReplayResult.save` archive), a saved
    comparison (``Comparison.save`` archive: its table and every estimator's replay), a
    ``.parquet`` table (a sweep, a Monte-Carlo bench or a comparison, told apart by their
    columns, see :func:`table_kind`), or a log of any supported format. At most one log may be
    given; it is read with ``mapping``, replayed with ``estimators`` and ``options`` when it has
    the signals replay needs, and its allocation is rerun (see :func:`collect`).

    Raises:
        ReportError: For no paths, a missing file or more than one log.
        LogFormatError: For a file that is neither a result nor a readable log.
    """
    from cubelog.log.flightlog import load
    from cubelog.replay.run import ReplayResult

    if not paths:
        raise ReportError("a report needs at least one log or result file")
    data = ReportData()
    logs: list[Path] = []
    for raw in paths:
        path = Path(raw)
        if not path.exists():
            raise ReportError(f"{path}: no such file or folder")
        kind = _archive_kind(path) if path.is_file() else None
        if kind == "replay":
            data.replays.append(ReplayResult.load(path))
        elif kind == "compare":
            _load_comparison_archive(path, data)
        elif kind is not None:
            raise ReportError(f"{path}: a cubelog {kind!r} result, which reports do not show")
        elif path.is_file() and path.suffix.lower() == ".parquet":
            import pandas as pd

            try:
                df = pd.read_parquet(path)
            except (OSError, ValueError) as exc:
                raise ReportError(f"{path}: not a readable parquet table ({exc})") from None
            table = table_kind(df)
            if getattr(data, table) is not None:
                raise ReportError(f"{path}: a second {table} table; give one of each")
            setattr(data, table, df)
        else:
            logs.append(path)
    if len(logs) > 1:
        raise ReportError("a report covers one log; got " + ", ".join(str(p) for p in logs))
    if logs:
        log = load(logs[0], mapping=mapping)
        collect(log, estimators if not data.replays else (), data=data, options=options)
    return data


def report_from_paths(
    paths: Sequence[str | Path],
    out: str | Path,
    estimators: Sequence[str] = ("esc",),
    options: ReplayOptions | None = None,
    mapping: str | Path | None = None,
) -> Path:
    """Make a report from files: the function behind ``cubelog report LOG|RESULT... -o OUT``.

    Logs are replayed (``esc`` by default, when the log has what replay needs) and their
    allocation rerun; saved replay results (``.zip`` archives) and ``.parquet`` tables (sweep,
    bench, comparison) are shown as they are. When replay results are given with a log, the log
    is not replayed again.

    Args:
        paths: Logs and result files (see :func:`load_inputs`).
        out: The report file; ``.html`` or ``.pdf``.
        estimators: Estimators to replay the log with.
        options: The replay options (see :class:`cubelog.compare.options.ReplayOptions`).
        mapping: A mapping file to read the log with.

    Returns:
        The path written.

    Raises:
        ReportError: For an unknown output suffix or unusable inputs.
        LogFormatError: For a log that cannot be read.
    """
    from cubelog.reports.build import build_report, check_suffix

    check_suffix(out)
    return build_report(load_inputs(paths, estimators, options, mapping), out)

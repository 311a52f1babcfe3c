"""Gathering report data: replaying a log for its report (:func:`collect`), reading logs and
saved results from files (:func:`load_inputs`), and both plus writing the report
(:func:`report_from_paths`, what ``cubelog report`` does)."""

from __future__ import annotations

import time
import zipfile
from collections.abc import Callable, Sequence
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import TYPE_CHECKING

from cubelog.errors import CubelogError
from cubelog.reports.build import build_report, check_suffix
from cubelog.reports.data import ReportError, table_kind
from cubelog.reports.report import ReportData

if TYPE_CHECKING:
    from cubelog.compare.options import ReplayOptions
    from cubelog.log.flightlog import FlightLog
    from cubelog.model.params import Params
    from cubelog.replay.allocation import AllocationReplay
    from cubelog.vehicle.description import Vehicle


def collect(
    log: FlightLog,
    estimators: Sequence[str] = ("esc",),
    allocation: bool = True,
    data: ReportData | None = None,
    options: ReplayOptions | None = None,
    *,
    timings: dict[str, float] | None = None,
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
        timings: When given, receives the seconds each step took: ``signals_s`` (the
            canonical signals replay reads, built from the topics), ``inputs_s``,
            ``replay_<estimator>_s`` and ``allocation_s`` (for ``benchmarks/bench_report.py``).
            When the estimators replay, the allocation reruns meanwhile in a second thread
            (its kernel releases the GIL): ``allocation_s`` is then its own time, overlapping
            the others.

    Returns:
        The report data with ``log``, ``replays``, ``allocation`` and ``params`` set.
    """
    from cubelog.compare.options import ReplayOptions
    from cubelog.log.flightlog import REPLAY_SIGNALS
    from cubelog.model.params import Params
    from cubelog.replay.allocation import ALLOCATION_SIGNALS, replay_allocation
    from cubelog.replay.inputs import missing_for

    clock = _Clock(timings)
    if timings is not None:
        for name in REPLAY_SIGNALS:  # cached on the log: what follows reads them from there
            log.signal(name)
        clock.lap("signals_s")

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
    try:
        vehicle = opts.vehicle_for(log)
    except CubelogError as exc:  # e.g. an autopilot log of no multirotor
        out.notes.append(f"Replay not possible: {exc.one_line()}")
        return out
    missing = missing_for(log, vehicle)
    replays = not missing and bool(estimators)
    pool = job = None
    if allocation and replays:
        # the allocation reruns in a second thread while the estimators replay; its signals
        # are built here first, so that the thread only reads the log's cache
        for sig in ALLOCATION_SIGNALS:
            log.signal(sig)
        pool = ThreadPoolExecutor(1, thread_name_prefix="cubelog-allocation")
        job = pool.submit(_timed, replay_allocation, log, params, vehicle)
    try:
        if replays:
            try:
                inputs = opts.inputs(log, params)
            except CubelogError as exc:
                out.notes.append(f"Replay not possible: {exc.one_line()}")
            else:
                clock.lap("inputs_s")
                for name in estimators:
                    try:
                        out.replays.append(opts.replay(log, name, False, (params, origin), inputs))
                    except CubelogError as exc:
                        out.notes.append(f"Replay of {name} failed: {exc.one_line()}")
                    clock.lap(f"replay_{name}_s")
                del inputs
        if allocation:
            try:
                if job is None:
                    out.allocation = replay_allocation(log, params, vehicle)
                    clock.lap("allocation_s")
                else:
                    out.allocation, seconds = job.result()
                    clock.lap("allocation_wait_s")
                    if timings is not None:
                        timings["allocation_s"] = seconds
            except CubelogError as exc:
                out.notes.append(f"Allocation replay failed: {exc.one_line()}")
    finally:
        if pool is not None:
            pool.shutdown(wait=True)
    return out


def _timed(
    fn: Callable[[FlightLog, Params, Vehicle | None], AllocationReplay | None],
    log: FlightLog,
    params: Params,
    vehicle: Vehicle | None,
) -> tuple[AllocationReplay | None, float]:
    """``fn(log, params, vehicle)`` and the seconds it took."""
    t0 = time.perf_counter()
    result = fn(log, params, vehicle)
    return result, time.perf_counter() - t0


class _Clock:
    """Seconds between laps, into a dict (nothing when there is none)."""

    def __init__(self, into: dict[str, float] | None) -> None:
        self.into = into
        self.t = time.perf_counter()

    def lap(self, name: str) -> None:
        """Record the time since the last lap as ``name``."""
        now = time.perf_counter()
        if self.into is not None:
            self.into[name] = self.into.get(name, 0.0) + now - self.t
        self.t = now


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
    check_suffix(out)
    return build_report(load_inputs(paths, estimators, options, mapping), out)

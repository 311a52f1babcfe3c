"""The notebook-facing API: ``cubelog.load``, ``simulate``, ``replay``, ``compare``, ``report``.

The objects returned are the library's own (:class:`~cubelog.log.FlightLog`,
:class:`~cubelog.replay.ReplayResult`, :class:`~cubelog.compare.Comparison`) with what a notebook
wants on top: ``_repr_html_`` (a summary table), ``.plot()`` (matplotlib) and ``.to_frame()``
(pandas). This module sits above every layer; the layers themselves know nothing of notebooks.
"""

from __future__ import annotations

import dataclasses
import html
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from cubelog.compare.compare import Comparison
from cubelog.log.flightlog import FlightLog
from cubelog.log.flightlog import load as _load
from cubelog.replay.run import ReplayResult


def _rewrap(obj: Any, cls: type) -> Any:
    return cls(**{f.name: getattr(obj, f.name) for f in dataclasses.fields(obj)})


class Log(FlightLog):
    """A :class:`FlightLog` for notebooks."""

    def _repr_html_(self) -> str:
        from cubelog.reports.notebook import log_html

        return log_html(self)

    def plot(self, ax: Any = None) -> Any:
        """Attitude, position, servo angles and thrusts (matplotlib figure)."""
        from cubelog.reports.notebook import plot_log

        return plot_log(self, ax)

    def to_frame(self, signals: Sequence[str] | None = None) -> Any:
        """Canonical signals on the gyro clock as a DataFrame (see :meth:`FlightLog.signals`)."""
        return self.signals(signals).to_frame()


class Replay(ReplayResult):
    """A :class:`ReplayResult` for notebooks."""

    def _repr_html_(self) -> str:
        from cubelog.reports.notebook import replay_html

        return replay_html(self)

    def plot(self, ax: Any = None) -> Any:
        """The CoM estimate against the truth, convergence marked (matplotlib figure)."""
        from cubelog.reports.notebook import plot_replay

        return plot_replay(self, ax)


class Compared(Comparison):
    """A :class:`Comparison` for notebooks."""

    def _repr_html_(self) -> str:
        notes = "".join(f"<p><em>{html.escape(n)}</em></p>" for n in self.notes)
        return (
            f"<h4>{html.escape(self.log)}</h4>"
            + self.to_frame().to_html(float_format=lambda v: f"{v:.3g}", na_rep="–")
            + notes
        )

    def plot(self, ax: Any = None) -> Any:
        """Every estimator's CoM estimate (mm) over time per axis: with its 95 % interval when
        it gives one, the truth when known, convergence times in the legend, each axis from
        when it is observable (matplotlib figure; ``ax`` is not used: three axes are drawn)."""
        from cubelog.reports.notebook import plot_replays

        return plot_replays(list(self.results.values()), title=f"{Path(self.log).name}")


@dataclass
class Report:
    """A written report."""

    path: Path

    def _repr_html_(self) -> str:
        p = html.escape(str(self.path))
        return f'<p>report written: <a href="{p}" target="_blank">{p}</a></p>'

    def to_frame(self) -> Any:
        """Path and size as a one-row DataFrame."""
        import pandas as pd

        return pd.DataFrame([{"path": str(self.path), "bytes": self.path.stat().st_size}])

    def plot(self, ax: Any = None) -> Any:
        """Not a plot of its own: a report holds many; open :attr:`path`."""
        raise TypeError(f"a report is a file ({self.path}); open it, or plot the log or replay")


def estimators() -> list[str]:
    """The names of the registered estimators (for ``replay`` and ``compare``)."""
    from cubelog.replay.registry import ESTIMATORS

    return list(ESTIMATORS)


def load(path: str | Path, mapping: str | Path | None = None) -> Log:
    """Read a log of any supported format (see :func:`cubelog.log.load`)."""
    return _rewrap(_load(path, mapping=mapping), Log)  # type: ignore[no-any-return]


def simulate(
    scenario: str = "hover-com",
    esc: str = "on",
    out: str | Path | None = None,
    duration: float | None = None,
    seed: int | None = None,
    fmt: str = "mcap",
) -> Any:
    """Fly a built-in scenario; with ``out``, write the log and return it loaded, else return
    the :class:`cubelog.sim.simulate.SimResult`."""
    from cubelog.sim.logs import write_sim_log
    from cubelog.sim.scenario import builtin
    from cubelog.sim.simulate import simulate as run

    sc = builtin(scenario, esc)
    if duration is not None:
        sc = dataclasses.replace(sc, duration=duration)
    if seed is not None:
        sc = dataclasses.replace(sc, seed=seed)
    result = run(sc)
    if out is None:
        return result
    write_sim_log(result, out, fmt)
    return load(out)


def _as_log(log: FlightLog | str | Path) -> FlightLog:
    return log if isinstance(log, FlightLog) else _load(log)


def replay(log: FlightLog | str | Path, estimator: str = "esc", **kwargs: Any) -> Replay:
    """Replay an estimator (see :func:`cubelog.replay.replay` for the keyword arguments)."""
    from cubelog.replay.run import replay as run

    return _rewrap(run(_as_log(log), estimator, **kwargs), Replay)  # type: ignore[no-any-return]


def compare(
    log: FlightLog | str | Path,
    estimators: Sequence[str] = ("esc", "kf"),
    truth: tuple[float, float, float] | str | None = None,
    **kwargs: Any,
) -> Compared:
    """Compare estimators on one log (see :func:`cubelog.compare.compare` for the keyword
    arguments: ``params``, ``differentiator``, ``servo``); ``truth="none"`` ignores the log's
    own truth."""
    from cubelog.compare.compare import compare as run

    result = run(_as_log(log), list(estimators), truth=truth, **kwargs)
    return _rewrap(result, Compared)  # type: ignore[no-any-return]


def report(*items: FlightLog | ReplayResult | Comparison | str | Path, out: str | Path) -> Report:
    """Write an HTML or PDF report (by the suffix of ``out``) of logs, replays, comparisons,
    or files (as ``cubelog report``)."""
    from cubelog.reports import ReportData, build_report, collect, report_from_paths

    if all(isinstance(i, str | Path) for i in items):
        return Report(Path(report_from_paths([Path(str(i)) for i in items], out)))
    data = ReportData()
    for item in items:
        if isinstance(item, FlightLog):
            if not any(isinstance(i, ReplayResult | Comparison) for i in items):
                collect(item, data=data)
            else:
                data.log = item
        elif isinstance(item, Comparison):
            data.comparison = item.to_frame()
            reason = getattr(item, "recommended_reason", None)
            if reason:
                data.recommended_reason = str(reason)
            data.replays.extend(item.results.values())
        elif isinstance(item, ReplayResult):
            data.replays.append(item)
        else:
            raise TypeError(
                f"cannot report {type(item).__name__}; give logs, replays or "
                "comparisons, or only file paths"
            )
    return Report(Path(build_report(data, out)))

"""One batch task: read one log, replay the estimators on it, and return its table rows.

The task runs in a worker process (local pool or Dask). It reads the log by path, holds its
arrays only while it runs, and returns plain rows (dicts of numbers and strings), so that a
worker's memory is one log's working set whatever the size of the fleet. It never raises for a
bad log: a damaged, unsupported or empty log gives rows with status ``error``, a log that cannot
give an estimate rows with status ``no-estimate`` and the reason.
"""

from __future__ import annotations

import hashlib
import json
import time
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from cubelog.version import __version__

TABLE_VERSION = 1
STATUSES = ("ok", "no-estimate", "error")

COLUMNS = (
    "key",
    "path",
    "content_hash",
    "params_hash",
    "estimator",
    "status",
    "reason",
    "format",
    "vehicle",
    "start_time",
    "start_ns",
    "duration_s",
    "com_x_mm",
    "com_y_mm",
    "com_z_mm",
    "ci95_x_mm",
    "ci95_y_mm",
    "ci95_z_mm",
    "com_true_x_mm",
    "com_true_y_mm",
    "com_true_z_mm",
    "error_x_mm",
    "error_y_mm",
    "error_z_mm",
    "convergence_s",
    "convergence_reference",
    "dither_s",
    "samples",
    "warnings",
    "n_warnings",
    "compute_s",
    "cubelog_version",
)
"""The table's columns, in order (one row per log and estimator)."""


@dataclass(frozen=True)
class LogTask:
    """What a worker needs to process one log.

    Attributes:
        path: The log file or folder (read by the worker: a shared file system is the user's).
        content_hash: Its content hash (see :mod:`cubelog.batch.discover`).
        estimators: The estimators to run (those not done yet for this log).
        params_hashes: Estimator name to the hash of its parameters (row key).
        mapping: A mapping file tried before the built-in presets, or None.
        differentiator: ``causal`` or ``smooth``.
    """

    path: str
    content_hash: str
    estimators: tuple[str, ...]
    params_hashes: tuple[tuple[str, str], ...]
    mapping: str | None = None
    differentiator: str = "causal"


def params_hash(estimator: str, mapping: str | None, differentiator: str) -> str:
    """The hash of everything besides the log that decides an estimator's row.

    It covers the estimator, the mapping file's bytes, the differentiator, the table layout
    version and the cubelog version (a new version may estimate differently).

    Raises:
        OSError: When the mapping file cannot be read.
    """
    mapping_digest = None
    if mapping is not None:
        mapping_digest = hashlib.blake2b(Path(mapping).read_bytes(), digest_size=16).hexdigest()
    doc = {
        "estimator": estimator,
        "mapping": mapping_digest,
        "differentiator": differentiator,
        "table": TABLE_VERSION,
        "cubelog": __version__,
    }
    text = json.dumps(doc, sort_keys=True).encode()
    return hashlib.blake2b(text, digest_size=8).hexdigest()


def row_key(content_hash: str, phash: str) -> str:
    """The key of one row: the log's content hash and the parameters' hash."""
    return f"{content_hash}:{phash}"


def vehicle_of(meta: Any, path: str) -> str:
    """The vehicle a log belongs to.

    The ``name`` (or ``vehicle``) key of the log's ``cubelog.vehicle`` metadata record when it
    has one, else the name of the folder the log sits in (fleets are laid out one folder per
    vehicle; a ROS 2 bag folder counts as the log itself, its parent is the vehicle).
    """
    rec = meta.metadata.get("cubelog.vehicle", {}) if meta is not None else {}
    for k in ("name", "vehicle"):
        if rec.get(k):
            return str(rec[k])
    parent = Path(path).resolve().parent
    return parent.name or "-"


def _blank(task: LogTask, estimator: str, phash: str) -> dict[str, Any]:
    row: dict[str, Any] = dict.fromkeys(COLUMNS)
    row.update(
        key=row_key(task.content_hash, phash),
        path=task.path,
        content_hash=task.content_hash,
        params_hash=phash,
        estimator=estimator,
        warnings="",
        n_warnings=0,
        cubelog_version=__version__,
        vehicle=Path(task.path).resolve().parent.name or "-",
    )
    return row


def _iso(start_ns: int | None) -> str | None:
    from datetime import UTC, datetime

    if start_ns is None:
        return None
    return datetime.fromtimestamp(start_ns * 1e-9, UTC).isoformat().replace("+00:00", "Z")


def _mm(v: Any, i: int) -> float | None:
    if v is None or v[i] is None:
        return None
    return float(v[i])


def _no_estimate_reason(warnings: list[str]) -> str:
    why = [w for w in warnings if "observable" in w or "no estimate" in w]
    return " ".join((why[-1] if why else "no axis of the CoM is observable").split())


def process_log(task: LogTask) -> list[dict[str, Any]]:
    """Read one log and replay the estimators on it.

    Args:
        task: The log and what to run.

    Returns:
        One row per estimator (see :data:`COLUMNS`). Never raises for a bad log.
    """
    t0 = time.perf_counter()
    hashes = dict(task.params_hashes)
    rows = {name: _blank(task, name, hashes[name]) for name in task.estimators}
    try:
        with warnings.catch_warnings():  # numpy's all-NaN notes on unobservable axes
            warnings.simplefilter("ignore", RuntimeWarning)
            _fill(task, rows)
    except Exception as exc:  # a bug must cost one log's rows, not the batch
        for row in rows.values():
            row.update(status="error", reason=f"internal error: {type(exc).__name__}: {exc}")
    dt = time.perf_counter() - t0
    for row in rows.values():
        row["compute_s"] = dt
        row["reason"] = None if row["reason"] is None else " ".join(str(row["reason"]).split())
    return list(rows.values())


def _fill(task: LogTask, rows: dict[str, dict[str, Any]]) -> None:
    from cubelog.compare.compare import compare
    from cubelog.errors import CubelogError, MappingError, ReplayError
    from cubelog.log.flightlog import load_for_replay
    from cubelog.replay.run import own_warnings

    def all_rows(**kw: Any) -> None:
        for row in rows.values():
            row.update(**kw)

    try:
        log = load_for_replay(task.path, mapping=task.mapping)
    except CubelogError as exc:
        all_rows(status="error", reason=exc.one_line())
        return
    damage = list(log.damage.warnings)
    all_rows(
        format=log.format,
        vehicle=vehicle_of(log.meta, task.path),
        start_ns=log.start_ns,
        start_time=_iso(log.start_ns),
        duration_s=float(log.duration_s),
    )
    if not log.topics or all(len(t.time_ns) == 0 for t in log.topics.values()):
        all_rows(
            status="error",
            reason=f"{task.path}: empty log: no messages",
            warnings="\n".join(damage),
            n_warnings=len(damage),
        )
        return
    try:
        comp = compare(log, list(task.estimators), differentiator=task.differentiator)
    except (MappingError, ReplayError) as exc:
        all_rows(
            status="no-estimate",
            reason=exc.one_line(),
            warnings="\n".join(damage),
            n_warnings=len(damage),
        )
        return
    except CubelogError as exc:
        all_rows(status="error", reason=exc.one_line())
        return
    del log
    for name, row in rows.items():
        s = comp.results[name].summary
        warns = list(dict.fromkeys(damage + own_warnings(s)))
        com = s.get("com")
        com_mm = None if com is None else [None if c is None else 1000.0 * c for c in com]
        truth = s.get("com_true")
        ci = s.get("ci95_mm")
        err = s.get("error_mm")
        ok = com_mm is not None and any(c is not None for c in com_mm)
        row.update(
            status="ok" if ok else "no-estimate",
            reason=None if ok else _no_estimate_reason(warns),
            convergence_s=s.get("convergence_s"),
            convergence_reference=s.get("convergence_reference"),
            dither_s=s.get("dither_s"),
            samples=s.get("samples"),
            warnings="\n".join(warns),
            n_warnings=len(warns),
        )
        for i, a in enumerate("xyz"):
            row[f"com_{a}_mm"] = _mm(com_mm, i)
            row[f"ci95_{a}_mm"] = _mm(ci, i)
            row[f"com_true_{a}_mm"] = None if truth is None else 1000.0 * float(truth[i])
            row[f"error_{a}_mm"] = _mm(err, i)

"""cubelog's own export: a folder of one Parquet (or CSV) file per topic plus a JSON manifest.

Layout of ``OUT/``::

    cubelog-export.json     format marker, source format, metadata, and per topic: file, name,
                            type, frame_id, units, static fields, and whether repeated stamps
                            are normal for it in the source format (``repeated_stamps_ok``)
    topics/0000.parquet     one table per topic: column ``time_ns`` (int64) then the fields
    ...

The same layout with ``.csv`` files is the CSV export: pyarrow's CSV writer, floats in their
shortest round-trip form (``1`` for 1.0, ``1e-05``), and the manifest's ``dtypes`` per topic
name each column's numpy type, so a float column of whole values reads back as floats (and a
float32 one as float32). Both read back to the same topics. CSV exports written before the
``dtypes`` (floats as Python's ``repr``) read as they did.
"""

from __future__ import annotations

import json
from collections.abc import Collection, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from cubelog.errors import LogFormatError
from cubelog.parsers.base import LogMeta, ParsedLog, Progress, ReaderBase, check_times
from cubelog.table import Topic

FORMAT = "parquet"
MANIFEST = "cubelog-export.json"
MARKER = "cubelog-export"


def detect(path: Path, head: bytes) -> bool:
    """A folder holding ``cubelog-export.json`` (or that file itself)."""
    if path.is_dir():
        return (path / MANIFEST).is_file()
    return path.name == MANIFEST


def _repeated_ok(source_format: str) -> frozenset[str]:
    """Message types whose repeated stamps the source format's reader does not count."""
    from cubelog.parsers import FORMAT_MODULES, format_module

    if source_format not in FORMAT_MODULES or source_format == FORMAT:
        return frozenset()
    return frozenset(getattr(format_module(source_format), "REPEATED_STAMPS_OK", frozenset()))


def _manifest_for(
    topics: Sequence[Topic], meta: LogMeta, kind: str, source_format: str
) -> dict[str, Any]:
    repeated_ok = _repeated_ok(source_format)
    return {
        "format": MARKER,
        "version": 1,
        "table_format": kind,
        "source_format": source_format,
        "start_ns": meta.start_ns,
        "metadata": meta.metadata,
        "params": meta.params,
        "text": [list(t) for t in meta.text],
        "topics": [
            {
                "file": f"topics/{i:04d}.{kind}",
                "name": t.name,
                "type": t.type,
                "frame_id": t.frame_id,
                "units": dict(t.units),
                "static": {k: v for k, v in t.static.items()},
                "count": len(t),
                "repeated_stamps_ok": t.type in repeated_ok,
                **(
                    {"dtypes": {k: np.asarray(v).dtype.str for k, v in t.columns.items()}}
                    if kind == "csv"
                    else {}
                ),
            }
            for i, t in enumerate(topics)
        ],
    }


def write(
    path: Path,
    topics: Sequence[Topic],
    meta: LogMeta,
    *,
    kind: str = "parquet",
    source_format: str = "",
) -> None:
    """Write topics as a cubelog export folder (``kind`` is ``parquet`` or ``csv``).

    Raises:
        OSError: When the folder cannot be written.
    """
    import pyarrow as pa
    import pyarrow.csv as pacsv
    import pyarrow.parquet as pq

    path = Path(path)
    (path / "topics").mkdir(parents=True, exist_ok=True)
    manifest = _manifest_for(topics, meta, kind, source_format)
    for entry, t in zip(manifest["topics"], topics, strict=True):
        arrays = {"time_ns": pa.array(np.asarray(t.time_ns, dtype=np.int64))}
        for k, v in t.columns.items():
            arrays[k] = pa.array(np.asarray(v))
        table = pa.table(arrays)
        target = path / entry["file"]
        if kind == "parquet":
            pq.write_table(table, target, compression="zstd")
        else:
            pacsv.write_csv(table, target)
    (path / MANIFEST).write_text(json.dumps(manifest, indent=1, default=str) + "\n", "utf-8")


def write_csv(path: Path, topics: Sequence[Topic], meta: LogMeta, source_format: str = "") -> None:
    """Write topics as a CSV export folder."""
    write(path, topics, meta, kind="csv", source_format=source_format)


def _whole_ns(t: np.ndarray) -> np.ndarray | None:
    """A time column as int64 ns, or None when it holds other than whole numbers in range (a
    damaged or hand-edited table: an empty cell reads as NaN, a flipped type bit as floats)."""
    if t.dtype.kind in "iu":
        if t.dtype.kind == "u" and t.size and int(t.max()) >= 2**63:
            return None
        return t.astype(np.int64)
    if t.dtype.kind != "f":
        return None
    with np.errstate(invalid="ignore"):
        ok = np.isfinite(t) & (np.abs(t) < 2.0**63) & (t == np.round(t))
    return t.astype(np.int64) if bool(np.all(ok)) else None


def _float_dtypes(dtypes: Any) -> dict[str, np.dtype[Any]]:
    """The float columns a manifest's ``dtypes`` names, with their numpy types (what cannot be
    understood is left to pyarrow's inference)."""
    out: dict[str, np.dtype[Any]] = {}
    if not isinstance(dtypes, dict):
        return out
    for name, code in dtypes.items():
        try:
            dt = np.dtype(str(code))
        except TypeError:
            continue
        if dt.kind == "f" and dt.itemsize in (2, 4, 8):
            out[str(name)] = dt
    return out


def _read_csv(pacsv: Any, f: Path, dtypes: dict[str, np.dtype[Any]]) -> Any:
    """A CSV table with ``nan``/``inf`` read as floats (pyarrow's default reads ``nan`` as a
    null, and an all-NaN column as type null, which comes back as objects), and the float
    columns of ``dtypes`` (the manifest's) as floats however their values are written."""
    import pyarrow as pa

    # float16 is parsed as float32 (its decimal is exact in it) and cast back by the reader
    types = {c: pa.float64() if dt.itemsize == 8 else pa.float32() for c, dt in dtypes.items()}
    opts = pacsv.ConvertOptions(null_values=[], strings_can_be_null=False, column_types=types)
    return pacsv.read_csv(f, convert_options=opts)


class Reader(ReaderBase):
    """Reader of a cubelog export folder (Parquet or CSV)."""

    def __init__(self, path: Path) -> None:
        super().__init__(path)
        if self.path.name == MANIFEST:
            self.path = self.path.parent
        self._manifest: dict[str, Any] | None = None

    def open(self) -> None:
        """Read and check the manifest.

        Raises:
            LogFormatError: For a missing or malformed manifest.
        """
        mpath = self.path / MANIFEST
        try:
            manifest = json.loads(mpath.read_text("utf-8"))
        except (OSError, UnicodeDecodeError) as exc:
            raise LogFormatError(mpath, f"cannot read the export manifest: {exc}") from None
        except json.JSONDecodeError as exc:
            raise LogFormatError(mpath, f"malformed JSON: {exc.msg}", exc.pos) from None
        if not isinstance(manifest, dict) or manifest.get("format") != MARKER:
            raise LogFormatError(mpath, "not a cubelog export manifest")
        self._manifest = manifest

    def close(self) -> None:
        """Nothing to release."""
        self._manifest = None

    def read(
        self, topics: Collection[str] | None = None, progress: Progress | None = None
    ) -> ParsedLog:
        """Read every topic table (or only ``topics``).

        Raises:
            LogFormatError: When a table is missing or unreadable.
        """
        import pyarrow.csv as pacsv
        import pyarrow.parquet as pq

        if self._manifest is None:
            self.open()
        m = self._manifest
        assert m is not None
        mpath = self.path / MANIFEST
        try:
            meta = LogMeta(
                metadata={
                    str(k): {str(a): str(b) for a, b in dict(v).items()}
                    for k, v in dict(m.get("metadata") or {}).items()
                },
                params={str(k): float(v) for k, v in dict(m.get("params") or {}).items()},
                text=[(int(a), str(b), str(c)) for a, b, c in list(m.get("text") or [])],
                start_ns=None if m.get("start_ns") is None else int(m["start_ns"]),
            )
            entries = list(m.get("topics") or [])
        except (TypeError, ValueError, AttributeError) as exc:
            raise LogFormatError(
                mpath, f"malformed manifest ({type(exc).__name__}: {exc})"
            ) from None
        result = ParsedLog(str(self.path), str(m.get("table_format", "parquet")), {}, meta)
        result.source_format = str(m.get("source_format") or "")
        root = self.path.resolve()
        for i, e in enumerate(entries):
            try:
                name, file = str(e["name"]), str(e["file"])
                typ = str(e.get("type", ""))
            except (KeyError, TypeError, AttributeError):
                result.damage.warn(f"{mpath.name}: topic entry {i} is malformed; skipped")
                continue
            if topics is not None and name not in topics:
                count = e.get("count", 0)
                result.undecoded[name] = (typ, count if isinstance(count, int) else 0)
                continue
            f = (self.path / file).resolve()
            if root not in f.parents:
                result.damage.warn(f"{name}: table {file!r} is outside the export; skipped")
                continue
            try:  # pyarrow raises many types, also lazily (a damaged column name on access)
                floats = _float_dtypes(e.get("dtypes"))
                csv = f.suffix != ".parquet"
                table = _read_csv(pacsv, f, floats) if csv else pq.read_table(f)
                names = list(table.column_names)
                if "time_ns" not in names:
                    result.damage.warn(f"{name}: table {f.name} has no time_ns column; skipped")
                    continue
                time_ns = _whole_ns(table.column("time_ns").to_numpy())
                if time_ns is None:
                    result.damage.warn(
                        f"{name}: table {f.name} has a time_ns column of other than whole "
                        "nanoseconds (empty, fractional or not finite); skipped"
                    )
                    continue
                cols = {c: table.column(c).to_numpy() for c in names if c != "time_ns"}
                for c, dt in floats.items():
                    if c in cols and cols[c].dtype != dt:  # float16 read as float32
                        cols[c] = cols[c].astype(dt)
                topic = Topic(
                    name,
                    typ,
                    time_ns,
                    cols,
                    str(e.get("frame_id", "")),
                    dict(e.get("units") or {}),
                    dict(e.get("static") or {}),
                )
            except Exception as exc:
                result.damage.warn(
                    f"{name}: table {f.name} unreadable ({type(exc).__name__}: {exc}); skipped"
                )
                continue
            allow = bool(e.get("repeated_stamps_ok", False))
            result.topics[topic.name] = check_times(topic, result.damage, allow)
            if progress is not None:
                progress(i + 1, len(entries))
        return result

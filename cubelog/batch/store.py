"""The batch's table on disk: part files while it runs, ``flights.parquet`` and ``.csv`` after.

Each finished log's rows are written at once as one small Parquet file in ``DIR/.parts/``
(written to a temporary name, then renamed: a part is whole or absent). The table
(``flights.parquet`` and ``flights.csv``) is the union of the previous table and the parts,
one row per key (content hash + parameter hash; the latest wins), sorted by vehicle, start time
and path. It is consolidated at the end of a run, when a run is interrupted, and at the start of
the next run (after a crash). An interrupted run so loses at most the logs in flight.
"""

from __future__ import annotations

import os
import uuid
from pathlib import Path
from typing import Any

from cubelog.batch.task import COLUMNS

TABLE = "flights.parquet"
CSV = "flights.csv"
PARTS = ".parts"


class Store:
    """The table folder ``DIR``.

    Args:
        out: The folder (created when missing).
    """

    def __init__(self, out: Path) -> None:
        self.out = out
        self.parts = out / PARTS
        self.parts.mkdir(parents=True, exist_ok=True)
        self.warnings: list[str] = []

    @property
    def table_path(self) -> Path:
        """``DIR/flights.parquet``."""
        return self.out / TABLE

    @property
    def csv_path(self) -> Path:
        """``DIR/flights.csv``."""
        return self.out / CSV

    def append(self, rows: list[dict[str, Any]]) -> Path:
        """Write one log's rows as a part file (atomically).

        Returns:
            The part file.
        """
        import pandas as pd

        frame = _frame(pd.DataFrame(rows, columns=list(COLUMNS)))
        name = f"{rows[0]['content_hash'].replace(':', '_')}-{uuid.uuid4().hex[:8]}.parquet"
        tmp = self.parts / f".{name}.tmp"
        frame.to_parquet(tmp, index=False)
        final = self.parts / name
        os.replace(tmp, final)
        return final

    def read(self) -> Any:
        """The table: the consolidated table and every part, one row per key (a DataFrame)."""
        import pandas as pd

        frames = []
        if self.table_path.exists():
            try:
                frames.append(pd.read_parquet(self.table_path))
            except Exception as exc:  # damaged: set aside, its logs are redone
                moved = self.table_path.with_name(TABLE + ".damaged")
                os.replace(self.table_path, moved)
                self.warnings.append(
                    f"{self.table_path}: unreadable ({type(exc).__name__}), moved to "
                    f"{moved.name}; its logs are processed again"
                )
        for p in sorted(self.parts.glob("*.parquet"), key=lambda q: q.stat().st_mtime_ns):
            try:
                frames.append(pd.read_parquet(p))
            except Exception:  # a part cut short by a crash: its log is redone
                continue
        if not frames:
            return _frame(pd.DataFrame(columns=list(COLUMNS)))
        table = (
            pd.concat(
                [f.reindex(columns=list(COLUMNS)) for f in frames if len(f)], ignore_index=True
            )
            if any(len(f) for f in frames)
            else pd.DataFrame(columns=list(COLUMNS))
        )
        table = table.drop_duplicates("key", keep="last")
        return _sort(_frame(table))

    def done_keys(self) -> set[str]:
        """Keys of the rows already in the table (or its parts)."""
        return set(self.read()["key"].astype(str))

    def consolidate(self) -> Any:
        """Write ``flights.parquet`` and ``flights.csv`` from the table and the parts, then
        remove the parts.

        Returns:
            The table (a DataFrame).
        """
        table = self.read()
        tmp = self.out / f".{TABLE}.tmp"
        table.to_parquet(tmp, index=False)
        os.replace(tmp, self.table_path)
        tmp_csv = self.out / f".{CSV}.tmp"
        table.to_csv(tmp_csv, index=False)
        os.replace(tmp_csv, self.csv_path)
        for p in self.parts.glob("*.parquet"):
            p.unlink(missing_ok=True)
        for p in self.parts.glob(".*.tmp"):
            p.unlink(missing_ok=True)
        return table


def _frame(df: Any) -> Any:
    """Fixed column types (Parquet needs one type per column, also when all are missing)."""
    import pandas as pd

    floats = [c for c in COLUMNS if c.endswith(("_mm", "_s")) or c == "duration_s"]
    for c in floats:
        df[c] = pd.to_numeric(df[c], errors="coerce").astype("float64")
    for c in ("start_ns", "samples", "n_warnings"):
        df[c] = pd.to_numeric(df[c], errors="coerce").astype("Int64")
    for c in COLUMNS:
        if c not in floats and c not in ("start_ns", "samples", "n_warnings"):
            df[c] = df[c].astype("string")
    return df


def _sort(df: Any) -> Any:
    return df.sort_values(
        ["vehicle", "start_ns", "path", "estimator"], kind="stable", na_position="last"
    ).reset_index(drop=True)

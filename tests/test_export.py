"""cubelog's Parquet/CSV export: round trip, and damaged exports never escape as tracebacks."""

from __future__ import annotations

import contextlib
import shutil
import time
from pathlib import Path

import numpy as np
import pytest
from helpers import FUZZ_EXAMPLES
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from cubelog.errors import LogFormatError
from cubelog.parsers import export, read_log
from cubelog.parsers.base import LogMeta
from cubelog.table import Topic


def _topics() -> list[Topic]:
    t = 1_700_000_000_000_000_000 + np.arange(50, dtype=np.int64) * 1_000_000
    return [
        Topic(
            "/imu",
            "sensor_msgs/msg/Imu",
            t,
            {"angular_velocity.x": np.sin(t * 1e-9)},
            "base_link_frd",
            {"angular_velocity.x": "rad/s"},
        ),
        Topic("RAW", "RAW", t[:10], {"v": np.arange(10)}),
    ]


@pytest.fixture(scope="module")
def exported(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("export") / "pq"
    export.write(out, _topics(), LogMeta(metadata={"m": {"k": "v"}}, params={"P": 1.0}, start_ns=5))
    return out


@pytest.mark.parametrize("kind", ["parquet", "csv"])
def test_round_trip(tmp_path: Path, kind: str) -> None:
    out = tmp_path / kind
    export.write(out, _topics(), LogMeta(params={"P": 2.0}), kind=kind)
    log = read_log(out)
    assert log.meta.params == {"P": 2.0}
    for t in _topics():
        b = log.topics[t.name]
        np.testing.assert_array_equal(b.time_ns, t.time_ns)
        for k, v in t.columns.items():
            np.testing.assert_array_equal(b.columns[k], v)
    assert log.topics["/imu"].frame_id == "base_link_frd"


def test_csv_keeps_each_columns_type_and_bits(tmp_path: Path) -> None:
    """A float column of whole values, float32 and float16 columns, extremes, NaN and
    infinities, and an integer column read back from CSV with their dtypes and exact values.
    A CSV export written before the manifest named the dtypes (floats as Python's repr) reads
    as it did."""
    t = 1_700_000_000_000_000_000 + np.arange(8, dtype=np.int64)
    cols = {
        "whole": np.arange(8, dtype=np.float64),
        "f32": (np.arange(8) / 3.0).astype(np.float32),
        "f16": np.array([0, 1, 2, 3, 0.1, -65504, np.nan, 6e-8], dtype=np.float16),
        "f16_whole": np.arange(8, dtype=np.float16),  # DataFlash's 'g' format
        "odd": np.array(
            [5e-324, -0.0, 1e22, np.nan, np.inf, -np.inf, 1 / 3, 1.7976931348623157e308]
        ),
        "count": np.arange(8, dtype=np.int64) * 3,
    }
    out = tmp_path / "csv"
    export.write(out, [Topic("/x", "X", t, cols)], LogMeta(), kind="csv")
    got = read_log(out).topics["/x"].columns
    for k, v in cols.items():
        assert got[k].dtype == v.dtype, k
        assert np.array_equal(got[k], v, equal_nan=True), k
    manifest = out / export.MANIFEST
    text = manifest.read_text("utf-8")
    assert '"dtypes"' in text
    old = tmp_path / "old"  # the earlier layout: repr text, no dtypes
    shutil.copytree(out, old)
    (old / export.MANIFEST).write_text(text.replace('"dtypes"', '"dtypes_unknown"'), "utf-8")
    rows = [
        "time_ns,whole,count",
        *(
            f"{int(a)},{float(b)!r},{int(c)}"
            for a, b, c in zip(t, cols["whole"], cols["count"], strict=True)
        ),
    ]
    (old / "topics" / "0000.csv").write_text("\n".join(rows) + "\n")
    back = read_log(old).topics["/x"].columns
    assert back["whole"].dtype == np.float64 and np.array_equal(back["whole"], cols["whole"])
    assert np.array_equal(back["count"], cols["count"])


def test_time_column_of_other_than_whole_nanoseconds_is_skipped(tmp_path: Path) -> None:
    """An empty time cell (pyarrow reads NaN) or a fractional one: the table is skipped with a
    warning naming it, not read as garbage integers; the other tables are read."""
    out = tmp_path / "csv"
    export.write(out, _topics(), LogMeta(), kind="csv")
    victim = out / "topics" / "0001.csv"  # the second topic, RAW
    lines = victim.read_text().splitlines()
    head = [h.strip('"') for h in lines[0].split(",")]
    at = head.index("time_ns")
    for bad in ("", "1.5"):
        row = lines[3].split(",")
        row[at] = bad
        victim.write_text("\n".join([*lines[:3], ",".join(row), *lines[4:]]) + "\n")
        log = read_log(out)
        assert "RAW" not in log.topics and "/imu" in log.topics
        assert any("RAW" in w and "time_ns" in w for w in log.damage.warnings)


@settings(max_examples=FUZZ_EXAMPLES, deadline=None, suppress_health_check=list(HealthCheck))
@given(data=st.data())
def test_fuzz_export(
    exported: Path, tmp_path_factory: pytest.TempPathFactory, data: st.DataObject
) -> None:
    """Truncation, bit flips and spliced bytes in the manifest or a table: a LogFormatError or a
    log with warnings, never another exception, never a hang."""
    work = tmp_path_factory.mktemp("fz")
    target_dir = work / "pq"
    shutil.copytree(exported, target_dir)
    files = sorted(p for p in target_dir.rglob("*") if p.is_file())
    victim = data.draw(st.sampled_from(files))
    blob = bytearray(victim.read_bytes())
    op = data.draw(st.sampled_from(["truncate", "flip", "splice"]))
    if op == "truncate":
        blob = blob[: data.draw(st.integers(0, len(blob)))]
    elif op == "flip" and blob:
        for _ in range(data.draw(st.integers(1, 8))):
            i = data.draw(st.integers(0, len(blob) - 1))
            blob[i] ^= 1 << data.draw(st.integers(0, 7))
    elif blob:
        a = data.draw(st.integers(0, len(blob) - 1))
        b = data.draw(st.integers(a, len(blob)))
        blob[a:a] = blob[a:b]
    victim.write_bytes(bytes(blob))
    t0 = time.perf_counter()
    with contextlib.suppress(LogFormatError):
        read_log(target_dir)
    assert time.perf_counter() - t0 < 10
    shutil.rmtree(work)

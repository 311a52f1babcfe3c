"""DataFlash reader and writer: real logs, truncation, round trips, pymavlink cross-checks, fuzz."""

from __future__ import annotations

import os
import tempfile
from collections import Counter
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

os.environ["MAVLINK20"] = "1"

from helpers import BYTE_OPS, FUZZ_EXAMPLES, apply_ops, read_survives, schema_topics

from cubelog import schema
from cubelog.errors import LogFormatError
from cubelog.parsers import dataflash, detect_format, read_log
from cubelog.parsers.base import FileWindows, LogMeta
from cubelog.parsers.dataflash_index import scan_windows

SHARED = Path(__file__).resolve().parents[1].parent / "shared"
REAL = SHARED / "data" / "real" / "dataflash"
SMALL = REAL / "small.BIN"
TEST = REAL / "test.BIN"
CUT = REAL / "backend_log_80k.bin"

EXPECTED = {
    "small.BIN": (
        7510,
        39,
        {
            "IMU": 594,
            "ATT": 237,
            "RATE": 237,
            "RCOU": 237,
            "MOTB": 237,
            "RCIN": 237,
            "RCI2": 237,
            "CTRL": 237,
            "VIBE": 237,
            "BARO": 474,
            "MAG": 474,
            "XKF1": 237,
            "XKQ": 237,
            "PARM": 876,
            "FMT": 152,
            "FMTU": 152,
            "UNIT": 34,
            "MULT": 14,
            "MODE": 1,
            "ARM": 1,
            "EV": 2,
            "MSG": 9,
        },
    ),
    "test.BIN": (
        1731,
        47,
        {
            "IMU": 45,
            "IMU2": 45,
            "ATT": 24,
            "AHR2": 23,
            "RCOU": 23,
            "RCIN": 23,
            "AETR": 23,
            "VIBE": 23,
            "PIDR": 24,
            "NKF1": 24,
            "NKF9": 24,
            "BARO": 8,
            "MAG3": 8,
            "GPS": 5,
            "PARM": 809,
            "FMT": 132,
            "MSG": 6,
        },
    ),
    "backend_log_80k.bin": (
        1817,
        58,
        {
            "IMU": 20,
            "ATT": 5,
            "RATE": 5,
            "RCOU": 4,
            "RCO2": 4,
            "MOTB": 4,
            "CTRL": 4,
            "VIBE": 8,
            "ISBH": 1,
            "ISBD": 18,
            "PARM": 1077,
            "FMT": 184,
            "FMTU": 214,
            "UNIT": 37,
            "MULT": 15,
            "VER": 1,
            "XKY0": 8,
        },
    ),
}


@pytest.mark.parametrize("name", sorted(EXPECTED))
def test_real_counts(name: str) -> None:
    total, n_types, some = EXPECTED[name]
    path = REAL / name
    assert detect_format(path) == "dataflash"
    log = read_log(path)
    counts = {k: len(v) for k, v in log.topics.items()}
    assert sum(counts.values()) == total
    assert len(counts) == n_types
    for k, v in some.items():
        assert counts[k] == v, k
    assert log.damage.bytes_skipped == 0 and log.damage.bad_frames == 0
    assert log.meta.params and log.meta.text


def test_truncated_80k() -> None:
    log = read_log(CUT)
    assert log.damage.truncated
    assert any("truncated" in w for w in log.damage.warnings)
    imu = log.topics["IMU"]
    assert set(np.unique(imu.columns["I"]).tolist()) == {0, 1}
    assert imu.units["GyrX"] == "rad/s" and imu.units["TimeUS"] == "µs"
    # 'a' arrays (int16[32]) become 32 columns
    isbd = log.topics["ISBD"]
    assert "x[0]" in isbd.columns and "x[31]" in isbd.columns
    # GPS week/ms gives an absolute start (2025, ArduCopter 4.6.2)
    assert log.meta.start_ns is not None
    assert 1.7e18 < log.meta.start_ns < 1.8e18


def test_topic_filter_and_untimed() -> None:
    with dataflash.Reader(SMALL) as r:
        log = r.read(topics=["IMU", "ATT"])
    assert set(log.topics) == {"IMU", "ATT"}
    assert log.undecoded["RCOU"] == ("RCOU", 237)
    assert log.meta.params  # PARM still read
    full = read_log(SMALL)
    fmt = full.topics["FMT"]  # no TimeUS: times borrowed from neighbouring records
    assert np.all(fmt.time_ns >= full.topics["PARM"].time_ns.min())
    assert fmt.time_ns.max() <= full.topics["IMU"].time_ns.max()


def test_values_match_pymavlink() -> None:
    """Every IMU/ATT/GPS value of small.BIN and test.BIN equals pymavlink DFReader's."""
    from pymavlink import DFReader

    for path, types in ((SMALL, ["IMU", "ATT", "RCOU"]), (TEST, ["IMU2", "GPS", "ATT"])):
        log = read_log(path)
        r = DFReader.DFReader_binary(str(path))
        rows: dict[str, list[list[float]]] = {t: [] for t in types}
        while True:
            m = r.recv_match(type=types)
            if m is None:
                break
            d = m.to_dict()
            rows[m.get_type()].append([d[c] for c in m.get_fieldnames()])
        for t in types:
            topic = log.topics[t]
            cols = r.formats[r.name_to_id[t]].columns
            mine = np.column_stack([topic.columns[c] for c in cols])
            np.testing.assert_allclose(
                mine, np.array(rows[t], dtype=np.float64), rtol=1e-12, err_msg=f"{path.name} {t}"
            )
            np.testing.assert_array_equal(topic.time_ns, topic.columns["TimeUS"] * 1000)


def test_scaled_and_units() -> None:
    log = read_log(TEST)
    gps = log.topics["GPS"]
    assert gps.columns["Lat"].dtype == np.float64
    assert np.all(np.abs(gps.columns["Lat"]) <= 90)
    small = read_log(SMALL)
    assert small.topics["MAG"].units  # FMTU/UNIT/MULT present
    assert "Mode" in small.topics["MODE"].columns
    assert small.meta.start_ns is None  # no GPS fix in small.BIN


def test_damaged_resync(tmp_path: Path) -> None:
    data = bytearray(SMALL.read_bytes())
    ref = read_log(SMALL)
    n_ref = sum(len(t) for t in ref.topics.values())
    pos = len(data) // 2
    junk = b"\xa3\x95\x07garbage\xa3" * 5
    data[pos:pos] = junk
    data[1000] ^= 0xFF
    p = tmp_path / "bad.bin"
    p.write_bytes(bytes(data))
    log = read_log(p)
    n = sum(len(t) for t in log.topics.values())
    assert log.damage.bytes_skipped >= len(junk)
    assert n_ref - 3 <= n <= n_ref
    assert len(log.topics["IMU"]) >= 592


def test_not_dataflash(tmp_path: Path) -> None:
    p = tmp_path / "x.bin"
    p.write_bytes(b"\xa3\x95\x10" + b"\x00" * 100)
    with pytest.raises(LogFormatError), dataflash.Reader(p) as r:
        r.read()
    assert not dataflash.detect(p, b"ULog\x01\x12\x35")


# ---------------------------------------------------------------------------------------------
# writer


META = LogMeta(
    metadata={
        "cubelog.vehicle": {"toml": "[vehicle]\nmass = 1.5\nname = 'cube ü'\n" * 20},
        "cubelog.scenario": {"toml": "x = 1\n"},
    },
    params={"MASS": 1.5, "A_VERY_LONG_PARAMETER_NAME": 2.25},
)


def test_write_roundtrip(tmp_path: Path) -> None:
    topics = schema_topics(3000)
    p = tmp_path / "out.bin"
    dataflash.write(p, topics, META)
    assert detect_format(p) == "dataflash"
    log = read_log(p)
    assert log.damage.ok, log.damage.warnings
    back = dataflash.schema_topics(log)
    assert list(back) == [s.name for s in schema.TOPICS]
    for t in topics:
        b = back[t.name]
        np.testing.assert_array_equal(b.time_ns, t.time_ns // 1000 * 1000)
        for f, v in t.columns.items():
            np.testing.assert_array_equal(b.columns[f], v, err_msg=f)  # float64: exact
    # cubelog-written: Unix times (CTIM), not boot-relative
    np.testing.assert_array_equal(log.topics["CIMU"].time_ns, topics[0].time_ns // 1000 * 1000)
    assert log.meta.metadata["dataflash.clock"]["time_base"] == "unix"
    assert log.topics["CIMU"].units["GyrX"] == "rad/s"
    assert log.topics["CIMU"].units["AccZ"] == "m/s^2"
    assert log.topics["CWRN"].units["TX"] == "N m"
    assert log.topics["CIMU"].units["TimeUS"] == "µs"
    assert log.meta.metadata["cubelog.vehicle"] == META.metadata["cubelog.vehicle"]
    assert log.meta.params == {"MASS": 1.5, "A_VERY_LONG_PARA": 2.25}
    assert log.meta.start_ns == min(int(t.time_ns[0]) for t in topics) // 1000 * 1000
    # records are interleaved in time order in the file
    with FileWindows(p, dataflash.WINDOW) as fw:
        offs = scan_windows(fw, None).off
    assert offs.size == sum(len(x) for x in log.topics.values())


def test_redefined_type(tmp_path: Path) -> None:
    """A type redefined by a later FMT is decoded with the new definition."""
    import struct

    topics = schema_topics(50)
    p = tmp_path / "redef.bin"
    dataflash.write(p, topics, LogMeta())
    extra = b"\xa3\x95\x80" + struct.pack(
        "<BB4s16s64s", 200, 3 + 8 + 4, b"CIMU", b"Qf", b"TimeUS,V"
    )
    last_us = int(max(int(t.time_ns[-1]) for t in topics) // 1000)
    for i in range(3):
        extra += b"\xa3\x95\xc8" + struct.pack("<Qf", last_us + i, 0.5 * i)
    p.write_bytes(p.read_bytes() + extra)
    log = read_log(p)
    assert len(log.topics["CIMU"]) == 50
    assert list(log.topics["CIMU~1"].columns) == ["TimeUS", "V"]
    np.testing.assert_array_equal(log.topics["CIMU~1"].columns["V"], [0.0, 0.5, 1.0])
    assert any("redefined" in w for w in log.damage.warnings)


def test_many_tiny_records(tmp_path: Path) -> None:
    """More records than the first output buffer holds: the scan resumes where it stopped."""
    import struct

    fmt = b"\xa3\x95\x80" + struct.pack(
        "<BB4s16s64s", 128, 89, b"FMT", b"BBnNZ", b"Type,Length,Name,Format,Columns"
    )
    fmt += b"\xa3\x95\x80" + struct.pack("<BB4s16s64s", 7, 11, b"TINY", b"Q", b"TimeUS")
    n = 20_000
    rec = np.zeros(n, dtype=[("h", "u1", (3,)), ("TimeUS", "<u8")])
    rec["h"] = (0xA3, 0x95, 7)
    rec["TimeUS"] = np.arange(n) * 10 + 5
    p = tmp_path / "tiny.bin"
    p.write_bytes(fmt + rec.tobytes())
    seen: list[tuple[int, int]] = []
    with dataflash.Reader(p) as r:
        log = r.read(progress=lambda a, b: seen.append((a, b)))
    assert len(log.topics["TINY"]) == n
    np.testing.assert_array_equal(log.topics["TINY"].time_ns, rec["TimeUS"] * 1000)
    assert log.damage.ok
    assert seen[-1][0] == seen[-1][1] == p.stat().st_size


def test_write_crosscheck_pymavlink(tmp_path: Path) -> None:
    """pymavlink's DFReader reads the written file: same counts, values, units."""
    from pymavlink import DFReader

    topics = schema_topics(500, seed=5)
    p = tmp_path / "out.bin"
    dataflash.write(p, topics, META)
    r = DFReader.DFReader_binary(str(p))
    counts: Counter[str] = Counter()
    vals: dict[str, list[list[float]]] = {}
    last_t = -1.0
    while True:
        m = r.recv_match()
        if m is None:
            break
        counts[m.get_type()] += 1
        if m.get_type().startswith("C") and m.get_type() not in ("CTIM", "CMTA"):
            vals.setdefault(m.get_type(), []).append([getattr(m, c) for c in m.get_fieldnames()])
            assert m.TimeUS >= last_t  # interleaved in time order
            last_t = m.TimeUS
    for t in topics:
        name = dataflash.MESSAGES[t.name][0]
        assert counts[name] == len(t)
        got = np.array(vals[name])
        t_us = t.time_ns // 1000
        boot_us = min(int(x.time_ns[0]) for x in topics) // 1000 - dataflash.BOOT_LEAD_US
        np.testing.assert_array_equal(got[:, 0], t_us - boot_us)
        for j, f in enumerate(schema.BY_NAME[t.name].fields, start=1):
            np.testing.assert_array_equal(got[:, j], t.columns[f])
    assert counts["PARM"] == 2
    assert r.params["MASS"] == pytest.approx(1.5)
    fmt = r.formats[r.name_to_id["CIMU"]]
    assert fmt.get_unit("GyrX") == "rad/s"


# ---------------------------------------------------------------------------------------------
# fuzz

_FUZZ_SRC = {
    "small": SMALL.read_bytes()[:8192] if SMALL.exists() else b"",
    "old": TEST.read_bytes()[:8192] if TEST.exists() else b"",
}
_FUZZ_DIR = Path(tempfile.mkdtemp(prefix="cubelog-fuzz-df-"))

_ops = BYTE_OPS


def _mutate(data: bytes, ops: list[tuple[str, int, int]]) -> bytes:
    return apply_ops(data, ops, lambda a, c: (b"\xa3\x95" + bytes([a & 0xFF, c])) * (c // 4 + 1))


@settings(
    max_examples=FUZZ_EXAMPLES,
    deadline=None,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large],
)
@given(src=st.sampled_from(["small", "old"]), ops=_ops)
def test_fuzz(src: str, ops: list[tuple[str, int, int]]) -> None:
    data = _mutate(_FUZZ_SRC[src], ops)
    log = read_survives(dataflash.Reader, _FUZZ_DIR / "f.bin", data)
    if log is None:
        return
    for t in log.topics.values():
        assert np.all(t.time_ns[1:] >= t.time_ns[:-1])

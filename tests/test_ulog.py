"""PX4 ULog: the real sample logs, the writer (checked with pyulog itself) and fuzzing."""

from __future__ import annotations

import io
import os
import re
import struct
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest
from helpers import FUZZ_EXAMPLES, mutations, read_survives
from hypothesis import HealthCheck, given, settings
from pyulog import ULog

from cubelog import schema
from cubelog.errors import LogFormatError
from cubelog.parsers import detect_format, read_log, ulog, ulog_bulk
from cubelog.parsers.base import FileWindows, LogMeta, ParsedLog
from cubelog.table import Topic

SHARED = Path(__file__).resolve().parents[2] / "shared"
REAL = SHARED / "data" / "real"
SOURCES = REAL / "SOURCES.md"


def _inventory() -> dict[str, dict[str, int]]:
    """ULog topic counts per file, from the appendix of SOURCES.md."""
    out: dict[str, dict[str, int]] = {}
    current: dict[str, int] | None = None
    for line in SOURCES.read_text().splitlines():
        m = re.match(r"^ULog (\S+):", line)
        if m:
            current = out.setdefault(m.group(1), {})
            continue
        m = re.match(r"^   (\S+\[\d+\]): (\d+)$", line)
        if m and current is not None:
            current[m.group(1)] = int(m.group(2))
        elif not line.startswith("   "):
            current = None
    return out


INVENTORY = _inventory()


def test_inventory_parsed() -> None:
    assert set(INVENTORY) == {"ulog/sample.ulg", "ulog/sample_log_small.ulg", "ulog/test_ulog.ulg"}
    assert INVENTORY["ulog/sample.ulg"]["sensor_combined[0]"] == 17070


@pytest.mark.parametrize("rel", sorted(INVENTORY))
def test_real_files_topics_and_counts(rel: str) -> None:
    path = REAL / rel
    assert detect_format(path) == "ulog"
    log = read_log(path)
    assert log.format == "ulog"
    counts = {name: len(t) for name, t in log.topics.items()}
    assert counts == INVENTORY[rel]
    for t in log.topics.values():
        assert "timestamp" not in t.columns
        assert t.time_ns.dtype == np.int64
        assert t.type == t.name.rsplit("[", 1)[0]
    assert log.meta.params
    assert log.meta.metadata["ulog.info"]["sys_name"] == "PX4"
    assert log.meta.start_ns is None  # boot-relative times


def test_sample_details() -> None:
    log = read_log(REAL / "ulog/sample.ulg")
    assert len(log.meta.params) == 493
    assert len(log.meta.text) == 4
    assert log.meta.metadata["ulog.info"]["ver_hw"] == "AUAV_X21"
    assert log.damage.zero_timestamps["ekf2_innovations[0]"] == 3271
    assert log.damage.zero_timestamps["sensor_preflight[0]"] == 17072
    assert any("4 logging dropout" in w for w in log.damage.warnings)
    sc = log.topics["sensor_combined[0]"]
    assert "gyro_rad[0]" in sc.columns and "accelerometer_m_s2[2]" in sc.columns
    rate = (len(sc) - 1) / ((sc.time_ns[-1] - sc.time_ns[0]) * 1e-9)
    assert 240 < rate < 256
    raw = ULog(str(REAL / "ulog/sample.ulg")).get_dataset("sensor_combined")
    np.testing.assert_array_equal(sc.time_ns, raw.data["timestamp"].astype(np.int64) * 1000)
    np.testing.assert_array_equal(sc.columns["gyro_rad[1]"], raw.data["gyro_rad[1]"])


def test_small_far_mission_message() -> None:
    log = read_log(REAL / "ulog/sample_log_small.ulg")
    mission = log.topics["mission[0]"]
    assert len(mission) == 1 and abs(mission.time_ns[0] * 1e-9 - 1194.37) < 0.01
    sc = log.topics["sensor_combined[0]"]
    span = (sc.time_ns[-1] - sc.time_ns[0]) * 1e-9
    assert 6.0 < span < 7.0
    assert log.damage.zero_timestamps == {"test_motor[0]": 1}
    assert {"actuator_outputs[0]", "actuator_outputs[1]"} <= set(log.topics)


def test_topic_filter() -> None:
    path = REAL / "ulog/test_ulog.ulg"
    with ulog.Reader(path) as r:
        log = r.read(topics=["sensor_combined", "actuator_outputs[1]"])
    assert set(log.topics) == {"sensor_combined[0]", "actuator_outputs[1]"}
    assert log.undecoded["vehicle_attitude[0]"] == ("vehicle_attitude", 131)


def test_not_ulog(tmp_path: Path) -> None:
    p = tmp_path / "x.ulg"
    p.write_bytes(b"hello world, not a ulog at all")
    with pytest.raises(LogFormatError):
        ulog.Reader(p).read()
    p.write_bytes(ulog.MAGIC)
    with pytest.raises(LogFormatError):
        ulog.Reader(p).read()


# ---------------------------------------------------------------- writer


def schema_topics(rng: np.random.Generator, n: int = 200) -> list[Topic]:
    """Random topics in the cubelog schema, µs-aligned times."""
    out = []
    t0 = 1_700_000_000_000_000_000
    for spec in schema.TOPICS:
        m = int(rng.integers(1, n))
        t = t0 + np.cumsum(rng.integers(1, 5000, m)) * 1000
        cols = {f: rng.normal(size=m) * 10.0 ** rng.integers(-6, 6) for f in spec.fields}
        static = (
            {"name": list(schema.JOINT_NAMES[spec.name])} if spec.name in schema.JOINT_NAMES else {}
        )
        units = {f: u for f, (u, _) in spec.fields.items()}
        out.append(
            Topic(spec.name, spec.type, t.astype(np.int64), cols, spec.frame_id, units, static)
        )
    return out


def test_topic_names() -> None:
    assert ulog.ulog_topic_name("/imu") == "cubelog_imu"
    assert ulog.ulog_topic_name("/actuators/thrust_command") == "cubelog_thrust_command"
    names = {ulog.ulog_topic_name(s.name) for s in schema.TOPICS}
    assert len(names) == len(schema.TOPICS)


def test_writer_round_trip(tmp_path: Path) -> None:
    rng = np.random.default_rng(1)
    topics = schema_topics(rng)
    meta = LogMeta(
        metadata={
            "cubelog.vehicle": {"toml": "[vehicle]\nmass = 2.5\n" + "# pad\n" * 20000},
            "cubelog.scenario": {"toml": "[scenario]\nname = 'hover'\n"},
        },
        params={"MC_ROLL_P": 6.5, "SYS_AUTOSTART": 4001.0, "TINY": 1e-12},
        text=[(int(topics[0].time_ns[3]), "WARNING", "hello ulog")],
    )
    path = tmp_path / "out.ulg"
    ulog.write(path, topics, meta)
    assert detect_format(path) == "ulog"

    # pyulog itself parses the file without complaint
    out = io.StringIO()
    import contextlib

    with contextlib.redirect_stdout(out):
        raw = ULog(str(path))
    assert out.getvalue() == ""
    assert not raw.file_corruption
    assert raw.msg_info_dict["sys_name"] == "cubelog"
    assert raw.initial_parameters["SYS_AUTOSTART"] == 4001
    assert raw.initial_parameters["MC_ROLL_P"] == 6.5
    assert raw.logged_messages[0].message == "hello ulog"
    imu = raw.get_dataset("cubelog_imu")
    src = topics[0]
    assert len(imu.data["timestamp"]) == len(src)
    np.testing.assert_array_equal(imu.data["timestamp"].astype(np.int64) * 1000, src.time_ns)
    np.testing.assert_array_equal(imu.data["angular_velocity_x"], src.columns["angular_velocity.x"])
    thrust = raw.get_dataset("cubelog_thrust_command")
    assert "effort[3]" in thrust.data

    log = read_log(path)
    assert log.damage.ok, log.damage.warnings
    assert log.meta.params == pytest.approx(meta.params)
    assert log.meta.metadata["cubelog.vehicle"] == meta.metadata["cubelog.vehicle"]
    assert log.meta.metadata["cubelog.scenario"] == meta.metadata["cubelog.scenario"]
    assert log.meta.text == [(meta.text[0][0], "WARNING", "hello ulog")]
    assert log.meta.start_ns == min(int(t.time_ns[0]) for t in topics)
    back = ulog.schema_topics(log)
    assert set(back) == {t.name for t in topics}
    for t in topics:
        b = back[t.name]
        assert b.type == t.type and b.frame_id == t.frame_id
        assert dict(b.static) == dict(t.static) and dict(b.units) == dict(t.units)
        np.testing.assert_array_equal(b.time_ns, t.time_ns)
        assert set(b.columns) == set(t.columns)
        for k, v in t.columns.items():
            assert b.columns[k].dtype == np.float64
            np.testing.assert_array_equal(b.columns[k], v)


def test_writer_integer_columns_and_interleave(tmp_path: Path) -> None:
    a = Topic(
        "/a", "x", np.array([5_000, 1_000_000, 2_000_000]), {"v": np.array([1, -2, 3], np.int64)}
    )
    b = Topic(
        "/b/c",
        "y",
        np.array([0, 1_500_000]),
        {"flag": np.array([True, False]), "k[0]": np.array([1.5, 2.5])},
    )
    path = tmp_path / "i.ulg"
    ulog.write(path, [a, b], LogMeta())
    log = read_log(path)
    ta, tb = log.topics["cubelog_a[0]"], log.topics["cubelog_c[0]"]
    assert ta.columns["v"].dtype == np.int64
    np.testing.assert_array_equal(ta.columns["v"], [1, -2, 3])
    np.testing.assert_array_equal(tb.columns["k[0]"], [1.5, 2.5])
    np.testing.assert_array_equal(tb.time_ns, [0, 1_500_000])
    # records in time order in the file: pyulog's last timestamp is the max
    raw = ULog(str(path))
    assert raw.last_timestamp == 2000


# ---------------------------------------------------------------- fuzz


def _small_file() -> bytes:
    rng = np.random.default_rng(7)
    topics = [
        Topic(
            t.name,
            t.type,
            t.time_ns[:6],
            {k: v[:6] for k, v in t.columns.items()},
            t.frame_id,
            t.units,
            t.static,
        )
        for t in schema_topics(rng, 8)[:4]
    ]
    meta = LogMeta(
        metadata={"cubelog.vehicle": {"toml": "mass = 1"}},
        params={"A": 1.0},
        text=[(1, "INFO", "x")],
    )
    buf = Path("/dev/null")
    del buf
    import tempfile

    with tempfile.TemporaryDirectory() as d:
        p = Path(d) / "s.ulg"
        ulog.write(p, topics, meta)
        return p.read_bytes()


SMALL = _small_file()
REAL_HEAD = (REAL / "ulog/sample_log_small.ulg").read_bytes()[:6000]


MUTATED = mutations([SMALL, REAL_HEAD], 300, ("flip", "cut", "splice", "zero"))


@settings(max_examples=FUZZ_EXAMPLES, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(data=MUTATED)
def test_fuzz_only_logformaterror(tmp_path_factory: pytest.TempPathFactory, data: bytes) -> None:
    read_survives(ulog.Reader, tmp_path_factory.getbasetemp() / "fuzz.ulg", data)


def _records(data: bytes) -> list[tuple[int, int, int]]:
    """(offset, payload size, type) of every whole record after the header: the framing
    walked in Python, apart from the reader's kernel."""
    out, pos = [], 16
    while pos + 3 <= len(data):
        size, kind = struct.unpack_from("<HB", data, pos)
        if pos + 3 + size > len(data):
            break
        out.append((pos, size, kind))
        pos += 3 + size
    return out


def _plain(path: Path) -> bool:
    with FileWindows(path, ulog_bulk.WINDOW) as fw:
        return ulog_bulk.survey(fw).plain()


def _same_read(path: Path, topics: list[str] | None = None) -> None:
    """The bulk reader and pyulog's own record loop give the same log, or the same error; the
    bulk reader's columns are contiguous and aligned."""
    out = []
    for bulk in (True, False):
        try:
            out.append(ulog.Reader(path, bulk=bulk).read(topics))
        except LogFormatError as exc:
            out.append(str(exc))
    fast, slow = out
    if isinstance(fast, str) or isinstance(slow, str):
        assert fast == slow
        return
    assert fast.topics.keys() == slow.topics.keys()
    for name, a in fast.topics.items():
        b = slow.topics[name]
        assert np.array_equal(a.time_ns, b.time_ns), name
        assert a.columns.keys() == b.columns.keys(), name
        for col in a.columns:
            x, y = np.asarray(a.columns[col]), np.asarray(b.columns[col])
            assert x.dtype == y.dtype and np.array_equal(x, y, equal_nan=x.dtype.kind == "f")
            assert x.flags.c_contiguous and x.ctypes.data % x.dtype.itemsize == 0, (name, col)
    assert fast.meta == slow.meta  # info, parameters (changed ones with their times), text
    assert fast.damage.warnings == slow.damage.warnings  # pyulog's words in its order
    assert fast.damage.truncated == slow.damage.truncated
    assert fast.damage.bad_frames == slow.damage.bad_frames
    assert fast.undecoded == slow.undecoded


@pytest.mark.parametrize("name", ["sample.ulg", "sample_log_small.ulg", "test_ulog.ulg"])
def test_bulk_data_records_equal_pyulogs_own_read(name: str) -> None:
    path = REAL / "ulog" / name
    before = dict(ulog_bulk.READS)
    _same_read(path)
    assert ulog_bulk.READS["bulk"] == before["bulk"] + 1  # the bulk path was taken (and kept)


@pytest.mark.parametrize("name", ["sample.ulg", "test_ulog.ulg"])
def test_bulk_read_across_small_windows_and_of_a_topic_subset(
    monkeypatch: pytest.MonkeyPatch, name: str
) -> None:
    """Windows a little longer than the longest record: records cut by window edges on both
    walks, the kept records' buffers grown. A subset of the topics: only those gathered."""
    path = REAL / "ulog" / name
    monkeypatch.setattr(ulog_bulk, "WINDOW", ulog_bulk.TAIL + 4099)
    monkeypatch.setattr(ulog_bulk, "KEPT", (4, 100))
    with FileWindows(path, ulog_bulk.WINDOW) as fw:
        windows = -(-fw.total // (ulog_bulk.WINDOW - ulog_bulk.TAIL))
        sv = ulog_bulk.survey(fw)
    assert windows > 5 and sv.types.size > 64 and len(sv.stripped) > 6400 and sv.plain()
    names = sorted(read_log(path).topics)
    before = dict(ulog_bulk.READS)
    _same_read(path)
    laid: list[list[str]] = []
    layout = ulog_bulk._layout

    def recorded(subs: list[object], caps: list[int], whole: list[bool]) -> ulog_bulk._Layout:
        lay = layout(subs, caps, whole)  # type: ignore[arg-type]
        laid.extend(lay.names)
        return lay

    monkeypatch.setattr(ulog_bulk, "_layout", recorded)
    wanted = [names[0], names[-1].split("[")[0]]
    _same_read(path, wanted)
    assert ulog_bulk.READS["bulk"] == before["bulk"] + 2
    gathered = [f for f in laid if f != ["timestamp"]]  # the others: their timestamps alone
    picked = [n for n in names if n == wanted[0] or n.split("[")[0] == wanted[1]]
    assert len(gathered) == len(picked) < len(names) <= len(laid)


@settings(
    max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture]
)
@given(data=mutations([(REAL / "ulog/sample_log_small.ulg").read_bytes()], 3000))
def test_bulk_equals_pyulog_on_damaged_logs(tmp_path: Path, data: bytes) -> None:
    path = tmp_path / "d.ulg"
    path.write_bytes(data)
    _same_read(path)


def test_logs_pyulog_reads_another_way_go_through_pyulog_whole(tmp_path: Path) -> None:
    """A removed subscription (R), appended data (flag bits), or a subscription given twice:
    no bulk plan, and the read is pyulog's."""

    src = REAL / "ulog/sample_log_small.ulg"
    data = src.read_bytes()
    assert _plain(src)
    recs = _records(data)
    a_rec, a_size, _ = next(r for r in recs if r[2] == ord("A"))
    record = data[a_rec : a_rec + 3 + a_size]
    removed = data + struct.pack("<HB", 2, ord("R")) + record[4:6]
    twice = data + record
    cases = {"removed": removed, "twice": twice}
    if recs[0][2] == ord("B"):  # appended data announced in the flag bits
        at = recs[0][0] + 3 + 16
        cases["appended"] = data[:at] + struct.pack("<Q", len(data)) + data[at + 8 :]
    for case, blob in cases.items():
        path = tmp_path / f"{case}.ulg"
        path.write_bytes(blob)
        assert not _plain(path), case
        _same_read(path)


def test_records_pyulog_stops_or_skips_at_read_as_pyulog_does(tmp_path: Path) -> None:
    """A record too short for its fields stops pyulog's loop (a 2-byte subscription, an empty
    logged string); a format record among the data makes it skip its own way: the bulk reader
    gives pyulog's result (it hands the file to pyulog whole)."""

    data = (REAL / "ulog/sample_log_small.ulg").read_bytes()
    is_data = [r[0] for r in _records(data) if r[2] == ord("D")]
    middle = is_data[len(is_data) // 2]
    cases = {
        "short-subscription": struct.pack("<HB", 2, ord("A")) + b"\x00\x07",
        "empty-string": struct.pack("<HB", 0, ord("L")),
        "format-among-data": struct.pack("<HB", 0, ord("F")),
    }
    for case, record in cases.items():
        path = tmp_path / f"{case}.ulg"
        path.write_bytes(data[:middle] + record + data[middle:])
        _same_read(path)
        fast = ulog.Reader(path).read()
        assert sum(len(t.time_ns) for t in fast.topics.values()) > 0, case


def _insert(data: bytes, at: list[int], records: list[bytes]) -> bytes:
    """``data`` with each record put at its offset (offsets ascending)."""
    out, last = [], 0
    for pos, rec in zip(at, records, strict=True):
        out += [data[last:pos], rec]
        last = pos
    return b"".join([*out, data[last:]])


def test_pyulogs_corruption_words_whatever_came_first(tmp_path: Path) -> None:
    """pyulog says "File corruption detected while reading file data!" at an unreadable
    record only when no data record marked the file corrupt before: the bulk read words its
    warnings as pyulog's own read does, in either order."""
    data = (REAL / "ulog/sample_log_small.ulg").read_bytes()
    recs = _records(data)
    ds = [r for r in recs if r[2] == ord("D")]
    a, b = ds[len(ds) // 3][0], ds[2 * len(ds) // 3][0]
    missing = struct.pack("<HBH", 10, ord("D"), 0xFFFE) + bytes(8)  # an id never subscribed
    pos, size, _ = ds[10]
    short = struct.pack("<HB", size - 1, ord("D")) + data[pos + 3 : pos + 2 + size]
    bad_info = struct.pack("<HB", 4, ord("I")) + bytes([3]) + b"abc"  # a key without a type
    cases = {
        "missing-then-bad-info": [missing, bad_info],
        "bad-info-then-missing": [bad_info, missing],
        "short-then-bad-info": [short, bad_info],
    }
    for case, records in cases.items():
        path = tmp_path / f"{case}.ulg"
        path.write_bytes(_insert(data, [a, b], records))
        _same_read(path)
        assert any("corrupt" in w for w in ulog.Reader(path).read().damage.warnings), case


def test_two_subscriptions_of_one_topic_keep_pyulogs_pick(tmp_path: Path) -> None:
    """A second subscription of the same name and multi id (another message id, the same
    first timestamp, other values): the topic is the one pyulog's own read keeps."""
    data = (REAL / "ulog/sample_log_small.ulg").read_bytes()
    recs = _records(data)

    def rows_of(a_rec: int) -> list[tuple[int, int, int]]:
        mid = data[a_rec + 4 : a_rec + 6]
        return [r for r in recs if r[2] == ord("D") and data[r[0] + 3 : r[0] + 5] == mid]

    pos, size, _ = next(r for r in recs if r[2] == ord("A") and len(rows_of(r[0])) > 5)
    mid = struct.unpack_from("<H", data, pos + 4)[0]
    rows = rows_of(pos)
    sub = bytearray(data[pos : pos + 3 + size])
    struct.pack_into("<H", sub, 4, 900)
    at, copies = [pos + 3 + size], [bytes(sub)]
    for q, z, _ in rows:
        rec = bytearray(data[q : q + 3 + z])
        struct.pack_into("<H", rec, 3, 900)
        rec[-1] ^= 0xFF
        at.append(q + 3 + z)
        copies.append(bytes(rec))
    path = tmp_path / "twice.ulg"
    path.write_bytes(_insert(data, at, copies))
    assert mid != 900 and _plain(path)
    _same_read(path)


@pytest.mark.parametrize("bulk", [True, False])
def test_a_log_growing_between_the_walks_reads_as_surveyed(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, bulk: bool
) -> None:
    """A logger appends while the reader works: the read is the file as it was when read
    began, with no corruption reported (pyulog's own read too)."""
    data = (REAL / "ulog/sample.ulg").read_bytes()
    end = _records(data)[-1]
    data = data[: end[0] + 3 + end[1]]
    more = b"".join(data[p : p + 3 + s] for p, s, k in _records(data)[-400:] if k == ord("D"))
    path, ref = tmp_path / "growing.ulg", tmp_path / "as-surveyed.ulg"
    path.write_bytes(data)
    ref.write_bytes(data)
    _change_after_survey(monkeypatch, lambda: path.open("ab").write(more))
    got = ulog.Reader(path, bulk=bulk).read()
    monkeypatch.undo()
    want = ulog.Reader(ref, bulk=bulk).read()
    assert got.damage.warnings == want.damage.warnings and got.damage.bad_frames == 0
    _same_topics(got, want)


def test_a_log_cut_between_the_walks_reads_as_the_cut_file(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The file is cut inside a record after the survey: the read is that of the cut file,
    reported truncated."""
    data = (REAL / "ulog/sample.ulg").read_bytes()
    recs = _records(data)
    last = max(i for i, r in enumerate(recs) if r[2] == ord("D"))
    assert not {r[2] for r in recs[last:]} & {ord("P"), ord("O")}  # no later event to miss
    at = recs[last][0] + 5  # inside the last data record
    path, ref = tmp_path / "cut-later.ulg", tmp_path / "cut.ulg"
    path.write_bytes(data)
    ref.write_bytes(data[:at])
    _change_after_survey(monkeypatch, lambda: os.truncate(path, at))
    got = ulog.Reader(path).read()
    monkeypatch.undo()
    want = ulog.Reader(ref).read()
    assert got.damage.truncated and want.damage.truncated
    assert got.damage.warnings == want.damage.warnings
    _same_topics(got, want)


def _change_after_survey(monkeypatch: pytest.MonkeyPatch, change: Callable[[], object]) -> None:
    survey = ulog_bulk.survey

    def survey_then_change(fw: FileWindows, progress: object = None) -> ulog_bulk.Survey:
        sv = survey(fw)
        change()
        return sv

    monkeypatch.setattr(ulog_bulk, "survey", survey_then_change)


def _same_topics(got: ParsedLog, want: ParsedLog) -> None:
    assert got.topics.keys() == want.topics.keys()
    for name, t in got.topics.items():
        assert np.array_equal(t.time_ns, want.topics[name].time_ns), name

"""Damaged real logs, one class per test, each with a sample made here from a real log (or from a
file a real writer wrote): `cubelog info --json` gives the counts and durations of the undamaged
part, with a warning, never a silent wrong number."""

from __future__ import annotations

import json
import struct
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from helpers import run_cli, schema_topics

from cubelog import schema
from cubelog.log import load
from cubelog.parsers import detect_format, format_module
from cubelog.table import Topic

FLIP_NS = 1 << 45  # a bit flip in a ns stamp: about 9.8 hours away


def info(path: Path) -> dict[str, Any]:
    r = run_cli("info", "--json", path)
    assert r.returncode == 0, r.stderr
    assert "Traceback" not in r.stderr
    d: dict[str, Any] = json.loads(r.stdout)
    return d


def counts(d: dict[str, Any]) -> dict[str, int]:
    return {t["name"]: t["count"] for t in d["topics"]}


# ------------------------------------------------------------------ tlog with console text


def test_tlog_after_console_text(real_dir: Path, tmp_path: Path) -> None:
    clean = real_dir / "tlog/vtol.tlog"
    text = b"".join(
        b"2018-08-08 14:06:%02d APM: link 1 OK, MAVProxy console\r\n" % i for i in range(300)
    )
    assert 8_000 < len(text) < 65_536
    bad = tmp_path / "console.tlog"
    bad.write_bytes(text + clean.read_bytes())
    assert detect_format(bad) == "tlog"
    ref, got = info(clean), info(bad)
    assert counts(got) == counts(ref)
    assert got["duration_s"] == ref["duration_s"]
    assert any(f"first {len(text)} byte(s) are not MAVLink" in w for w in got["warnings"])
    from pymavlink import mavutil

    m = mavutil.mavlink_connection(str(bad), dialect="ardupilotmega")
    n = 0
    while (msg := m.recv_match()) is not None:
        n += msg.get_type() != "BAD_DATA"
    m.close()
    assert n == sum(counts(got).values())


def test_text_beyond_the_prefix_bound_is_not_a_tlog(real_dir: Path, tmp_path: Path) -> None:
    bad = tmp_path / "long-console.tlog"
    bad.write_bytes(b"x" * 70_000 + (real_dir / "tlog/vtol.tlog").read_bytes()[:20_000])
    r = run_cli("info", bad)
    assert r.returncode == 2 and "unknown format" in r.stderr


# ------------------------------------------------------------------ ROS 1


def _first_op(data: bytes, op: int, start: int) -> int:
    return data.find(b"\x04\x00\x00\x00op=" + bytes([op]), start)


def test_ros1_damaged_record_loses_only_itself(real_dir: Path, tmp_path: Path) -> None:
    clean = real_dir / "ros1/tilt_laser.bag"  # uncompressed chunks
    data = bytearray(clean.read_bytes())
    chunk = _first_op(data, 5, 13)
    i = _first_op(data, 2, chunk + 200)  # a message record well inside the first chunk
    data[i - 30 : i + 8] = b"\xff" * 38  # its header is garbage now
    bad = tmp_path / "record.bag"
    bad.write_bytes(bytes(data))
    ref, got = counts(info(clean)), info(bad)
    lost = {k: ref[k] - v for k, v in counts(got).items() if v != ref[k]}
    assert sum(lost.values()) == 1, lost  # one message, not the rest of the chunk
    assert any("damaged record at byte" in w for w in got["warnings"])
    assert got["damage"]["bad_frames"] >= 1


def test_ros1_corrupt_index_keeps_every_message(real_dir: Path, tmp_path: Path) -> None:
    clean = real_dir / "ros1/tilt_laser.bag"
    data = bytearray(clean.read_bytes())
    i = _first_op(data, 4, 13)  # the first index data record
    data[i + 60 : i + 100] = b"\x07" * 40
    bad = tmp_path / "index.bag"
    bad.write_bytes(bytes(data))
    ref, got = info(clean), info(bad)
    assert counts(got) == counts(ref)
    assert got["duration_s"] == ref["duration_s"]
    assert any("index cannot be used" in w for w in got["warnings"])


# ------------------------------------------------------------------ bit-flipped timestamps


def _flip_tlog(data: bytearray) -> str:
    """Flip bit 38 (µs: 3 days) of the record time of a mid-file ATTITUDE frame."""
    from cubelog.parsers import tlog

    fr = tlog.scan(np.frombuffer(bytes(data), np.uint8).copy())
    att = np.flatnonzero(fr.mid == 30)
    k = int(att[len(att) // 2])
    v2 = data[int(fr.pos[k]) - 10] == 0xFD
    rec = int(fr.pos[k]) - (10 if v2 else 6) - 8
    (t,) = struct.unpack_from(">Q", data, rec)
    struct.pack_into(">Q", data, rec, t ^ (1 << 38))
    return "ATTITUDE"


def _flip_dataflash(data: bytearray) -> str:
    """Flip bit 38 of TimeUS of a mid-file ATT record (types and lengths from the FMT records)."""
    lens: dict[int, tuple[str, int]] = {}
    pos = data.find(b"\xa3\x95\x80")
    while pos >= 0:
        tid, ln = data[pos + 3], data[pos + 4]
        lens[tid] = (data[pos + 5 : pos + 9].rstrip(b"\0").decode(), ln)
        pos = data.find(b"\xa3\x95\x80", pos + 1)
    att = next(t for t, (n, _) in lens.items() if n == "ATT")
    hits = []
    pos = 0
    while (pos := data.find(b"\xa3\x95" + bytes([att]), pos + 1)) >= 0:
        end = pos + lens[att][1]
        if data[end : end + 2] == b"\xa3\x95":
            hits.append(pos)
    rec = hits[len(hits) // 2]
    (t,) = struct.unpack_from("<Q", data, rec + 3)
    struct.pack_into("<Q", data, rec + 3, t ^ (1 << 38))
    return "ATT"


def _flip_ulog(data: bytearray) -> str:
    """Flip bit 38 of the timestamp of a mid-file data record of the busiest subscription."""
    pos, n = 16, len(data)
    subs: dict[int, str] = {}
    recs: dict[int, list[int]] = {}
    while pos + 3 <= n:
        (size,) = struct.unpack_from("<H", data, pos)
        typ = data[pos + 2]
        if typ == ord("A"):
            mid = struct.unpack_from("<H", data, pos + 4)[0]
            subs[mid] = data[pos + 6 : pos + 3 + size].decode()
        elif typ == ord("D"):
            recs.setdefault(struct.unpack_from("<H", data, pos + 3)[0], []).append(pos)
        pos += 3 + size
    mid = max(recs, key=lambda k: len(recs[k]))
    rec = recs[mid][len(recs[mid]) // 2]
    (t,) = struct.unpack_from("<Q", data, rec + 5)
    struct.pack_into("<Q", data, rec + 5, t ^ (1 << 38))
    return f"{subs[mid]}[0]"


@pytest.mark.parametrize(
    ("name", "flip"),
    [
        ("tlog/vtol.tlog", _flip_tlog),
        ("dataflash/small.BIN", _flip_dataflash),
        ("ulog/sample_log_small.ulg", _flip_ulog),
    ],
)
def test_bit_flipped_stamp_in_a_real_log(
    real_dir: Path, tmp_path: Path, name: str, flip: Any
) -> None:
    clean = real_dir / name
    data = bytearray(clean.read_bytes())
    topic = flip(data)
    bad = tmp_path / Path(name).name
    bad.write_bytes(bytes(data))
    ref, got = info(clean), info(bad)
    assert got["duration_s"] == pytest.approx(ref["duration_s"], rel=1e-3)
    c_ref, c_got = counts(ref), counts(got)
    assert c_got[topic] == c_ref[topic] - 1
    assert {k: v for k, v in c_got.items() if k != topic} == {
        k: v for k, v in c_ref.items() if k != topic
    }
    rate = {t["name"]: t["rate_hz"] for t in got["topics"]}[topic]
    rate_ref = {t["name"]: t["rate_hz"] for t in ref["topics"]}[topic]
    assert rate == pytest.approx(rate_ref, rel=0.02)
    assert any(w.startswith(f"{topic}: 1 message(s) with a time far") for w in got["warnings"])
    assert got["damage"]["time_outliers"] == {topic: 1}
    assert ref["damage"]["time_outliers"] == {}


WRITERS = {
    "mcap": ".mcap",
    "ros1": ".bag",
    "ros2": "",
    "ulog": ".ulg",
    "tlog": ".tlog",
    "dataflash": ".bin",
    "parquet": "",
}


@pytest.mark.parametrize("fmt", list(WRITERS))
@pytest.mark.parametrize("where", ["middle", "last"])
def test_bit_flipped_stamp_in_every_format(tmp_path: Path, fmt: str, where: str) -> None:
    """One shared check: the same damaged stamp is caught whatever the format."""
    topics = schema_topics(400, seed=3)
    write = format_module(fmt).write
    clean = tmp_path / f"clean{WRITERS[fmt]}"
    write(clean, topics, read_log_meta())
    imu = topics[0]
    assert imu.name == schema.IMU.name
    t = imu.time_ns.copy()
    k = len(t) // 2 if where == "middle" else len(t) - 1
    t[k] ^= FLIP_NS
    topics[0] = Topic(imu.name, imu.type, t, imu.columns, imu.frame_id)
    bad = tmp_path / f"bad{WRITERS[fmt]}"
    write(bad, topics, read_log_meta())
    ref, got = load(clean), load(bad)
    assert got.duration_s == pytest.approx(ref.duration_s, abs=2e-3)
    g_ref, g_got = ref.signal("gyro"), got.signal("gyro")
    assert g_ref is not None and g_got is not None
    assert len(g_got) == len(g_ref) - 1
    assert sum(got.damage.time_outliers.values()) == 1
    assert any("time far" in w for w in got.damage.warnings)
    assert ref.damage.time_outliers == {}


# ------------------------------------------------------------------ MCAP


@pytest.mark.parametrize("name", ["cdr_test_0.mcap", "topics_and_services.mcap"])
def test_mcap_summary_crc_mismatch_is_warned(real_dir: Path, tmp_path: Path, name: str) -> None:
    clean = real_dir / "mcap" / name
    data = bytearray(clean.read_bytes())
    _len, start, _offset_start, crc = struct.unpack_from("<QQQI", data, len(data) - 37 + 1)
    assert crc != 0  # written by libmcap with a summary CRC
    data[start + 20] ^= 0x01  # one bit in the summary section
    bad = tmp_path / name
    bad.write_bytes(bytes(data))
    ref, got = info(clean), info(bad)
    assert counts(got) == counts(ref)
    assert any("fails its CRC" in w for w in got["warnings"])
    assert not any("CRC" in w for w in ref["warnings"])


def test_mcap_undecodable_channels_keep_their_span(real_dir: Path) -> None:
    d = info(real_dir / "mcap/topics_and_services.mcap")
    assert d["duration_s"] == pytest.approx(1.51, abs=0.01)
    srv = {t["name"]: t for t in d["topics"]}["/add_two_ints/_service_event"]
    assert srv["count"] == 6 and srv["rate_hz"] > 0


# ------------------------------------------------------------------ ULog


@pytest.mark.parametrize("cut", ["header", "definitions"])
def test_ulog_cut_after_header(real_dir: Path, tmp_path: Path, cut: str) -> None:
    data = (real_dir / "ulog/sample_log_small.ulg").read_bytes()
    end = 16
    if cut == "definitions":  # every record up to the first subscription (A) record
        while data[end + 2] != ord("A"):
            end += 3 + struct.unpack_from("<H", data, end)[0]
    bad = tmp_path / "cut.ulg"
    bad.write_bytes(data[:end])
    d = info(bad)
    assert d["topics"] == [] and d["duration_s"] == 0
    assert d["damage"]["truncated"] is True
    assert any("no logged data" in w for w in d["warnings"])


# ------------------------------------------------------------------ attitude quaternions


@pytest.mark.parametrize("rows", ["some", "all"])
def test_non_unit_quaternions_are_rejected(tmp_path: Path, rows: str) -> None:
    from cubelog.parsers import mcap

    topics = schema_topics(400, seed=5)
    att = next(i for i, t in enumerate(topics) if t.name == schema.ATTITUDE.name)
    a = topics[att]
    cols = {k: np.array(v, copy=True) for k, v in a.columns.items()}
    sel = slice(10, 20) if rows == "some" else slice(None)
    for k in cols:
        cols[k][sel] = 0.0
    topics[att] = Topic(a.name, a.type, a.time_ns, cols, a.frame_id)
    path = tmp_path / "zeroq.mcap"
    mcap.write(path, topics, read_log_meta())
    d = info(path)
    warn = [w for w in d["warnings"] if w.startswith("attitude from /attitude: ")]
    assert len(warn) == 1 and "quaternion(s) are not unit" in warn[0]
    if rows == "some":
        assert "10 of 80" in warn[0]
        sig = load(path).signal("attitude")
        assert sig is not None and len(sig) == 70
        norms = np.linalg.norm(sig.values, axis=1)
        np.testing.assert_allclose(norms, 1.0, atol=1e-9)
    else:  # no sample of /attitude is used: the next valid source stands in (a pose)
        sig = load(path).signal("attitude")
        assert sig is None or sig.topic != schema.ATTITUDE.name
        if sig is not None:
            np.testing.assert_allclose(np.linalg.norm(sig.values, axis=1), 1.0, atol=1e-9)


def read_log_meta() -> Any:
    from cubelog.parsers.base import LogMeta

    return LogMeta()


def test_real_bag_with_garbage_orientation(real_dir: Path) -> None:
    # PlotJuggler's test bag fills orientation with counters (x=-0.7, y=112, z=113, w=114)
    d = info(real_dir / "ros2/rosbag2_test")
    assert "attitude" not in d["signals"]
    assert any("/imu: 1565 of 1565 quaternion(s) are not unit" in w for w in d["warnings"])


# ------------------------------------------------------------------ split rosbag2 MCAP


def test_split_rosbag2_mcap_warns_once_per_file_and_class(tmp_path: Path) -> None:
    from cubelog.parsers import mcap

    topics = schema_topics(900, seed=7)
    bag = tmp_path / "split"
    bag.mkdir()
    files = []
    edges = np.linspace(topics[0].time_ns[0], topics[0].time_ns[-1] + 1, 4).astype(np.int64)
    for i in range(3):
        part = []
        for t in topics:
            sel = (t.time_ns >= edges[i]) & (t.time_ns < edges[i + 1])
            if i == 2:
                sel = t.time_ns >= edges[i]
            tt = t.time_ns[sel].copy()
            if t.name == schema.IMU.name and len(tt) > 20:
                tt[5:10] = tt[4]  # repeated stamps in every file
            part.append(
                Topic(t.name, t.type, tt, {k: v[sel] for k, v in t.columns.items()}, t.frame_id)
            )
        name = f"split_{i}.mcap"
        mcap.write(bag / name, part, read_log_meta())
        files.append(name)
    (bag / "metadata.yaml").write_text(
        "rosbag2_bagfile_information:\n  version: 5\n  storage_identifier: mcap\n"
        "  relative_file_paths:\n" + "".join(f"    - {f}\n" for f in files)
    )
    d = info(bag)
    assert counts(d)[schema.IMU.name] == 900
    imu_warn = [w for w in d["warnings"] if "duplicate" in w]
    assert len(imu_warn) == 1 and f"{schema.IMU.name}: 15 duplicate" in imu_warn[0]
    assert len(d["warnings"]) <= 3


# ------------------------------------------------------------------ older ArduCopter names


def test_older_arducopter_names(tmp_path: Path) -> None:
    from cubelog.parsers import dataflash as df

    fmts = [
        (128, "FMT", "BBnNZ", "Type,Length,Name,Format,Columns"),
        (60, "RCOU", "QHHHHHHHH", "TimeUS,Ch1,Ch2,Ch3,Ch4,Ch5,Ch6,Ch7,Ch8"),
        (61, "EKF1", "Qcccffffffcc", "TimeUS,Roll,Pitch,Yaw,VN,VE,VD,PN,PE,PD,GX,GY"),
    ]
    out = b"".join(df._fmt_record(t, n, f, c) for t, n, f, c in fmts)
    for i in range(50):
        us = 1_000_000 + 20_000 * i
        out += df._rec(60, struct.pack("<Q8H", us, *[1100 + i + 10 * c for c in range(8)]))
        out += df._rec(
            61,
            struct.pack("<Qhhhffffffhh", us, 0, 0, 0, 0.1, 0.2, 0.3, 1.0 * i, 2.0, -3.0, 0, 0),
        )
    path = tmp_path / "old.bin"
    path.write_bytes(out)
    log = load(path)
    raw = log.signal("actuator_raw")
    pos = log.signal("position")
    vel = log.signal("velocity")
    assert raw is not None and raw.source.startswith("RCOU [Ch1")
    assert pos is not None and pos.source.startswith("EKF1 [PN, PE, PD]")
    assert vel is not None and vel.source.startswith("EKF1 [VN, VE, VD]")
    np.testing.assert_allclose(pos.values[:, 0], np.arange(50.0))
    np.testing.assert_allclose(pos.values[:, 2], -3.0)


@pytest.mark.parametrize("at", [1 << 16, (1 << 16) + 1, 3 * (1 << 16) - 1, 199_999])
@pytest.mark.parametrize("kind", ["repeat", "descent", "zero"])
def test_time_checks_of_a_long_topic_see_every_stamp(at: int, kind: str) -> None:
    """A repeat, a stamp below its predecessor or a 0 at or around the edges of the checks'
    chunks is counted as a whole-array reference counts it, and check_times reports it."""
    from cubelog.parsers.base import Damage, _time_counts, check_times

    t = np.arange(1, 200_001, dtype=np.int64) * 1000
    t[at] = {"repeat": t[at - 1], "descent": t[at - 1] - 1, "zero": 0}[kind]
    d = np.diff(t)
    want = (int(np.count_nonzero(t == 0)), bool(np.any(d < 0)), int(np.count_nonzero(d == 0)))
    assert _time_counts(t) == want
    assert want != (0, False, 0)
    damage = Damage()
    out = check_times(Topic("x", "T", t.copy(), {"v": np.arange(t.size, dtype=float)}), damage)
    assert damage.zero_timestamps == ({"x": 1} if kind == "zero" else {})
    assert np.all(np.diff(out.time_ns) >= 0)
    assert damage.duplicate_timestamps == ({"x": 1} if kind == "repeat" else {})

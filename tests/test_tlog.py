"""MAVLink tlog reader and writer: real logs, damage, round trips, pymavlink cross-checks, fuzz."""

from __future__ import annotations

import os
import struct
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
from cubelog.parsers import detect_format, read_log, tlog
from cubelog.parsers.base import LogMeta
from cubelog.table import Topic

SHARED = Path(__file__).resolve().parents[1].parent / "shared"
REAL = SHARED / "data" / "real" / "tlog"
SMALL = REAL / "small.tlog"
VTOL = REAL / "vtol.tlog"
DAMAGED = REAL / "2023-04-18 11-03-34.tlog"

# SOURCES.md, appendix: message type -> count (a selection per file) and totals
EXPECTED = {
    "vtol.tlog": (
        23894,
        41,
        0,
        {
            "ATTITUDE": 888,
            "RAW_IMU": 795,
            "SCALED_IMU2": 796,
            "AHRS": 810,
            "AHRS2": 889,
            "AHRS3": 888,
            "SERVO_OUTPUT_RAW": 797,
            "RC_CHANNELS": 798,
            "RC_CHANNELS_RAW": 798,
            "VIBRATION": 812,
            "GPS_RAW_INT": 799,
            "GLOBAL_POSITION_INT": 807,
            "VFR_HUD": 878,
            "EKF_STATUS_REPORT": 812,
            "PARAM_VALUE": 1147,
            "MISSION_ITEM": 260,
            "STATUSTEXT": 10,
            "HEARTBEAT": 199,
            "SIMSTATE": 889,
        },
    ),
    "small.tlog": (
        35912,
        46,
        4,
        {
            "ATTITUDE": 5245,
            "AHRS2": 5245,
            "RAW_IMU": 528,
            "SCALED_IMU2": 528,
            "SERVO_OUTPUT_RAW": 528,
            "RC_CHANNELS": 528,
            "MANUAL_CONTROL": 1450,
            "NAMED_VALUE_FLOAT": 4224,
            "VFR_HUD": 3060,
            "GPS_INPUT": 1011,
            "BATTERY_STATUS": 792,
            "VIBRATION": 792,
            "PARAM_VALUE": 888,
            "HEARTBEAT": 1056,
            "STATUSTEXT": 4,
            "COMMAND_ACK": 9,
            "SYSTEM_TIME": 794,
        },
    ),
    "2023-04-18 11-03-34.tlog": (
        50136,
        44,
        1967,
        {
            "ATTITUDE": 6210,
            "AHRS2": 6210,
            "RAW_IMU": 627,
            "SCALED_IMU2": 627,
            "SERVO_OUTPUT_RAW": 627,
            "MANUAL_CONTROL": 7463,
            "PARAM_VALUE": 4443,
            "DISTANCE_SENSOR": 919,
            "HEARTBEAT": 1257,
            "NAMED_VALUE_FLOAT": 5016,
            "STATUSTEXT": 28,
        },
    ),
}


def _by_type(log: object) -> Counter[str]:
    c: Counter[str] = Counter()
    for t in log.topics.values():  # type: ignore[attr-defined]
        c[t.type] += len(t)
    return c


@pytest.mark.parametrize("name", sorted(EXPECTED))
def test_real_counts(name: str) -> None:
    total, n_types, bad, some = EXPECTED[name]
    path = REAL / name
    assert detect_format(path) == "tlog"
    log = read_log(path)
    counts = _by_type(log)
    assert sum(counts.values()) == total
    assert len(counts) == n_types
    assert log.damage.bad_frames == bad
    assert log.damage.bytes_skipped == 0
    assert not log.damage.truncated
    for k, v in some.items():
        assert counts[k] == v, k
    assert log.meta.start_ns is not None and log.meta.start_ns > 1.5e18
    assert log.meta.params and log.meta.text


def test_real_columns_match_pymavlink() -> None:
    """Field values and timestamps of vtol.tlog equal pymavlink's per-message decode."""
    from pymavlink import mavutil

    log = read_log(VTOL)
    conn = mavutil.mavlink_connection(str(VTOL))
    ref: dict[str, list[tuple[float, float, float]]] = {"RAW_IMU": [], "ATTITUDE": []}
    stamps: list[float] = []
    servo: list[int] = []
    while True:
        m = conn.recv_match(type=["RAW_IMU", "ATTITUDE", "SERVO_OUTPUT_RAW"])
        if m is None:
            break
        if m.get_type() == "RAW_IMU":
            ref["RAW_IMU"].append((m.xacc, m.ygyro, m.time_usec))
            stamps.append(m._timestamp)
        elif m.get_type() == "ATTITUDE":
            ref["ATTITUDE"].append((m.roll, m.yawspeed, m.time_boot_ms))
        else:
            servo.append(m.servo3_raw)
    raw = log.topics["RAW_IMU"]
    np.testing.assert_array_equal(
        np.column_stack([raw.columns["xacc"], raw.columns["ygyro"], raw.columns["time_usec"]]),
        np.array(ref["RAW_IMU"]),
    )
    np.testing.assert_allclose(raw.time_ns / 1e9, stamps, rtol=0, atol=2e-6)
    att = log.topics["ATTITUDE"]
    np.testing.assert_array_equal(att.columns["roll"], np.float32([r[0] for r in ref["ATTITUDE"]]))
    np.testing.assert_array_equal(att.columns["time_boot_ms"], [r[2] for r in ref["ATTITUDE"]])
    np.testing.assert_array_equal(log.topics["SERVO_OUTPUT_RAW"].columns["servo3_raw"], servo)
    assert att.units["roll"] == "rad"


def _assert_equals_pymavlink(path: Path) -> int:
    """Every column and the count of every topic of a tlog equal pymavlink's decode of each
    message (``recv_match``), source by source; returns the number of values compared."""
    from pymavlink import mavutil

    log = read_log(path)
    conn = mavutil.mavlink_connection(str(path), dialect="ardupilotmega")
    ref: dict[tuple[str, int, int], list[object]] = {}
    try:
        while (m := conn.recv_match()) is not None:
            if m.get_type() != "BAD_DATA":
                ref.setdefault((m.get_type(), m.get_srcSystem(), m.get_srcComponent()), []).append(
                    m
                )
    finally:
        conn.close()
    # the plain name is the most frequent source (ties: the lower source), as the reader names
    plain = {}
    for key, _msgs in sorted(ref.items(), key=lambda kv: (-len(kv[1]), kv[0][1] << 8 | kv[0][2])):
        plain.setdefault(key[0], key)
    compared = 0
    keys = set()
    for name, top in log.topics.items():
        if "@" in name:
            mtype, src = name.split("@")
            sys_id, comp_id = (int(x) for x in src.split("."))
            key = (mtype, sys_id, comp_id)
        else:
            key = plain[top.type]
        keys.add(key)
        msgs = ref[key]
        assert len(top.time_ns) == len(msgs), name
        np.testing.assert_allclose(
            top.time_ns / 1e9, [m._timestamp for m in msgs], rtol=0, atol=2e-6, err_msg=name
        )
        first = msgs[0]
        fields = set()
        for f in first.fieldnames:
            v = getattr(first, f)
            if isinstance(v, list):
                fields |= {f"{f}[{i}]" for i in range(len(v))}
            elif not isinstance(v, (str, bytes)):
                fields.add(f)
        assert set(top.columns) == fields, name
        for col, values in top.columns.items():
            if col.endswith("]"):
                field, i = col[:-1].split("[")
                want = [getattr(m, field)[int(i)] for m in msgs]
            else:
                want = [getattr(m, col) for m in msgs]
            np.testing.assert_array_equal(values, np.array(want, dtype=values.dtype), err_msg=name)
            compared += len(want)
    undecoded = {(v[0],) for v in log.undecoded.values()} if log.undecoded else set()
    missing = {k for k in set(ref) - keys if (k[0],) not in undecoded}
    assert not missing, f"pymavlink has messages the log has no topic for: {sorted(missing)}"
    return compared


@pytest.mark.parametrize("path", [SMALL, VTOL, DAMAGED], ids=lambda p: p.name)
def test_every_column_of_a_real_tlog_equals_pymavlink(path: Path) -> None:
    """All three real logs, every topic and column (small.tlog and the 2023 log are MAVLink v2
    with payloads cut of their trailing zeros; vtol.tlog is v1)."""
    assert _assert_equals_pymavlink(path) > 100_000


def test_cut_v1_and_signed_frames_equal_pymavlink(tmp_path: Path) -> None:
    """For four message types, v2 payloads cut at every length (a cut ends in a nonzero byte,
    as a sender trims only zeros), each unsigned and signed, and v1 frames, all in one file:
    cubelog's columns and times equal pymavlink's."""
    from pymavlink.dialects.v20 import ardupilotmega as mav2
    from pymavlink.generator.mavcrc import x25crc

    rng = np.random.default_rng(3)
    packer = mav2.MAVLink(None, srcSystem=1, srcComponent=1)

    def ints(n: int, lo: int, hi: int) -> list[int]:
        return [int(x) for x in rng.integers(lo, hi, n)]

    def fl(n: int) -> list[float]:
        return [float(x) for x in rng.uniform(-3, 3, n)]

    def frame(msg: object, payload: bytes, v1: bool, signed: bool, seq: int) -> bytes:
        mid = msg.get_msgId()  # type: ignore[attr-defined]  # not .id: RAW_IMU has that field
        if v1:
            head = bytes([0xFE, len(payload), seq & 255, 1, 1, mid])
        else:
            head = bytes([0xFD, len(payload), int(signed), 0, seq & 255, 1, 1])
            head += struct.pack("<I", mid)[:3]
        crc = x25crc(head[1:] + payload)
        crc.accumulate(bytes([msg.crc_extra]))  # type: ignore[attr-defined]
        return head + payload + struct.pack("<H", crc.crc) + (rng.bytes(13) if signed else b"")

    def make(kind: int) -> object:
        if kind == 0:
            return mav2.MAVLink_raw_imu_message(
                ints(1, 1, 2**62)[0], *ints(9, -30000, 30000), 1, 20
            )
        if kind == 1:
            return mav2.MAVLink_attitude_message(ints(1, 0, 2**31)[0], *fl(6))
        if kind == 2:
            return mav2.MAVLink_system_time_message(ints(1, 1, 2**62)[0], ints(1, 0, 2**31)[0])
        return mav2.MAVLink_servo_output_raw_message(ints(1, 0, 2**31)[0], 0, *ints(16, 0, 65535))

    out = bytearray()
    ts = 1_700_000_000_000_000
    n = 0
    for kind in range(4):
        size = make(kind).unpacker.size  # type: ignore[attr-defined]
        for cut in range(1, size + 1):
            for signed in (False, True):
                msg = make(kind)
                raw = msg.pack(packer)  # type: ignore[attr-defined]
                payload = bytearray(bytes(raw[10 : 10 + raw[1]]).ljust(size, b"\0")[:cut])
                payload[-1] = payload[-1] or 7
                out += struct.pack(">Q", ts) + frame(msg, bytes(payload), False, signed, n)
                ts += 1000
                n += 1
        for _ in range(3):  # v1: the whole payload
            msg = make(kind)
            raw = msg.pack(packer)  # type: ignore[attr-defined]
            payload = bytes(raw[10 : 10 + raw[1]]).ljust(size, b"\0")
            out += struct.pack(">Q", ts) + frame(msg, payload, True, False, n)
            ts += 1000
            n += 1
    path = tmp_path / "cuts.tlog"
    path.write_bytes(bytes(out))
    assert _assert_equals_pymavlink(path) > 2000
    log = read_log(path)
    assert sum(len(t) for t in log.topics.values()) == n
    assert log.damage.bad_frames == 0 and log.damage.bytes_skipped == 0


def test_sources_and_meta() -> None:
    log = read_log(SMALL)
    # several sources of HEARTBEAT: the most frequent keeps the plain name
    hb = {k: len(v) for k, v in log.topics.items() if v.type == "HEARTBEAT"}
    assert sum(hb.values()) == 1056 and len(hb) == 4
    assert hb["HEARTBEAT"] == max(hb.values())
    assert all("@" in k for k in hb if k != "HEARTBEAT")
    assert "HEARTBEAT@1.1" in hb
    # char[] fields: dropped when varying, static when constant
    nvf = log.topics["NAMED_VALUE_FLOAT"]
    assert "name" not in nvf.columns and "value" in nvf.columns
    assert "SYSID_THISMAV" in log.meta.params
    assert all(isinstance(sev, str) for _, sev, _ in log.meta.text)
    # v2 payloads truncated of trailing zeros are zero-padded: decoded values still sane
    att = log.topics["ATTITUDE"]
    assert np.all(np.abs(att.columns["roll"]) < 3.2)


def test_topic_filter() -> None:
    with tlog.Reader(VTOL) as r:
        log = r.read(topics=["RAW_IMU"])
    assert list(log.topics) == ["RAW_IMU"]
    assert log.undecoded["ATTITUDE"] == ("ATTITUDE", 888)
    assert log.meta.params  # PARAM_VALUE still fills meta.params


def test_damaged_resync(tmp_path: Path) -> None:
    data = SMALL.read_bytes()[:200_000]
    full = read_log(SMALL)
    ref = tlog.scan(np.frombuffer(data, np.uint8).copy())
    n_ref = ref.pos.size
    bad = bytearray(data)
    garbage = bytes(range(37)) * 3
    cut = 100_000
    bad[cut:cut] = garbage  # garbage inside the file
    bad = bad[:-7]  # cut inside the last record
    p = tmp_path / "bad.tlog"
    p.write_bytes(bytes(bad))
    with tlog.Reader(p) as r:
        log = r.read()
    n = sum(len(t) for t in log.topics.values())
    assert log.damage.truncated
    assert log.damage.bytes_skipped >= len(garbage)
    # at most the record hit by the garbage and the cut last record are lost
    assert n_ref - 2 <= n <= n_ref
    assert full.meta.start_ns == log.meta.start_ns


def test_detect_first_frame_bad(tmp_path: Path) -> None:
    """A tlog whose first frame has a bad CRC is still detected and read."""
    data = bytearray(SMALL.read_bytes()[:20_000])
    ref = tlog.scan(np.frombuffer(bytes(data), np.uint8).copy())
    plen = data[9]
    data[8 + 10 + plen] ^= 0xFF  # first CRC byte
    p = tmp_path / "first_bad.tlog"
    p.write_bytes(bytes(data))
    assert tlog.detect(p, bytes(data[:64]))
    log = read_log(p)
    assert log.damage.bad_frames == ref.bad_frames + 1 and log.damage.bytes_skipped == 0
    assert sum(len(t) for t in log.topics.values()) == ref.pos.size - 1


def test_not_a_tlog(tmp_path: Path) -> None:
    p = tmp_path / "x.tlog"
    p.write_bytes(b"\x00" * 1000)
    assert not tlog.detect(p, p.read_bytes()[:64])
    with pytest.raises(LogFormatError), tlog.Reader(p) as r:
        r.read()
    assert not tlog.detect(SHARED / "data/real/dataflash/small.BIN", b"\xa3\x95\x80" + b"\0" * 61)


# ---------------------------------------------------------------------------------------------
# writer


META = LogMeta(
    metadata={
        "cubelog.vehicle": {"toml": "[vehicle]\nmass = 1.5\nname = 'cube ü'\n" * 20},
        "cubelog.scenario": {"toml": "x = 1\n"},
    },
    params={"MASS": 1.5, "A_VERY_LONG_PARAMETER_NAME": 2.0},
)


def test_write_roundtrip(tmp_path: Path) -> None:
    topics = schema_topics(2000)
    p = tmp_path / "out.tlog"
    tlog.write(p, topics, META)
    assert detect_format(p) == "tlog"
    log = read_log(p)
    assert log.damage.ok, log.damage.warnings
    back = tlog.schema_topics(log)
    assert list(back) == [s.name for s in schema.TOPICS]
    for t in topics:
        b = back[t.name]
        np.testing.assert_array_equal(b.time_ns, t.time_ns // 1000 * 1000)
        for f, v in t.columns.items():
            np.testing.assert_array_equal(b.columns[f], v.astype(np.float32), err_msg=f)
        assert b.units == {k: u for k, (u, _) in schema.BY_NAME[t.name].fields.items()}
    assert log.meta.metadata == META.metadata
    assert log.meta.params["MASS"] == 1.5
    assert log.meta.params["A_VERY_LONG_PARA"] == 2.0
    assert log.meta.start_ns == min(int(t.time_ns[0]) for t in topics) // 1000 * 1000
    imu = log.topics["HIGHRES_IMU"]
    np.testing.assert_array_equal(imu.columns["time_usec"], topics[0].time_ns // 1000)
    assert np.all(imu.columns["fields_updated"] == 0x3F)


def test_write_shared_stamps(tmp_path: Path) -> None:
    """Topics stamped at the same instants (one control step) demultiplex and are no damage."""
    t = 1_760_000_000_000_000_000 + np.arange(100, dtype=np.int64) * 1_000_000
    rng = np.random.default_rng(2)
    topics = [
        Topic(s.name, s.type, t, {f: rng.normal(size=100) for f in s.fields}) for s in schema.TOPICS
    ]
    p = tmp_path / "shared.tlog"
    tlog.write(p, topics)
    log = read_log(p)
    assert log.damage.ok, log.damage.warnings
    back = tlog.schema_topics(log)
    for x in topics:
        np.testing.assert_array_equal(back[x.name].time_ns, t)
        for f, v in x.columns.items():
            np.testing.assert_array_equal(back[x.name].columns[f], v.astype(np.float32))


def test_write_crosscheck_pymavlink(tmp_path: Path) -> None:
    """pymavlink's own tlog reader sees the same messages, values and timestamps."""
    from pymavlink import mavutil

    topics = schema_topics(300, seed=3)
    p = tmp_path / "out.tlog"
    tlog.write(p, topics, META)
    conn = mavutil.mavlink_connection(str(p))
    counts: Counter[str] = Counter()
    gyro: list[tuple[float, float]] = []
    thrust: list[float] = []
    bad = 0
    while True:
        m = conn.recv_match()
        if m is None:
            break
        if m.get_type() == "BAD_DATA":
            bad += 1
            continue
        counts[m.get_type()] += 1
        if m.get_type() == "HIGHRES_IMU":
            gyro.append((m.xgyro, m._timestamp))
        elif m.get_type() == "ACTUATOR_OUTPUT_STATUS" and m.active == 0x0F:
            thrust.append(m.actuator[2])
    assert bad == 0
    assert counts["HIGHRES_IMU"] == 300
    assert counts["ATTITUDE_QUATERNION"] == 60 and counts["ATT_POS_MOCAP"] == 60
    assert counts["ACTUATOR_OUTPUT_STATUS"] == 120
    assert counts["DEBUG_FLOAT_ARRAY"] == 360
    assert counts["PARAM_VALUE"] == 2
    imu = topics[0]
    np.testing.assert_array_equal(
        [g for g, _ in gyro], imu.columns["angular_velocity.x"].astype(np.float32)
    )
    np.testing.assert_allclose([s for _, s in gyro], imu.time_ns / 1e9, rtol=0, atol=2e-6)
    np.testing.assert_array_equal(thrust, topics[4].columns["effort[2]"].astype(np.float32))


def test_write_engines_identical(tmp_path: Path) -> None:
    """The compiled packer writes exactly the bytes pymavlink's pack() writes."""
    topics = schema_topics(400, seed=7)
    a, b = tmp_path / "a.tlog", tmp_path / "b.tlog"
    tlog.write(a, topics, META, engine="numpy")
    tlog.write(b, topics, META, engine="pymavlink")
    assert a.read_bytes() == b.read_bytes()
    with pytest.raises(ValueError):
        tlog.write(a, topics, META, engine="nope")


def test_write_skips_unknown_topic(tmp_path: Path) -> None:
    t = Topic("/other", "x", np.array([1, 2], np.int64), {"a": np.zeros(2)})
    with pytest.warns(UserWarning):
        tlog.write(tmp_path / "o.tlog", [t, *schema_topics(5)], LogMeta())
    with pytest.raises(ValueError):
        tlog.write(
            tmp_path / "o.tlog", [Topic("/imu", "x", np.array([1], np.int64), {"a": np.zeros(1)})]
        )


# ---------------------------------------------------------------------------------------------
# fuzz

_FUZZ_SRC = {
    "v2": SMALL.read_bytes()[:8192] if SMALL.exists() else b"",
    "v1": VTOL.read_bytes()[:8192] if VTOL.exists() else b"",
}
_FUZZ_DIR = Path(tempfile.mkdtemp(prefix="cubelog-fuzz-tlog-"))

_ops = BYTE_OPS


def _mutate(data: bytes, ops: list[tuple[str, int, int]]) -> bytes:
    return apply_ops(
        data,
        ops,
        lambda a, c: struct.pack("<Q", a * 2654435761 % 2**64)[: c % 8 + 1] * (c // 8 + 1),
    )


@settings(
    max_examples=FUZZ_EXAMPLES,
    deadline=None,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large],
)
@given(src=st.sampled_from(["v1", "v2"]), ops=_ops)
def test_fuzz(src: str, ops: list[tuple[str, int, int]]) -> None:
    data = _mutate(_FUZZ_SRC[src], ops)
    log = read_survives(tlog.Reader, _FUZZ_DIR / "f.tlog", data)
    if log is None:
        return
    for t in log.topics.values():
        assert np.all(np.diff(t.time_ns) >= 0)


def test_mapping_snippet(tmp_path: Path) -> None:
    """The mapping entries in docs/formats-mavlink.md find every signal in both writers' files."""
    from cubelog.log.flightlog import FlightLog
    from cubelog.log.mapping import load_mapping
    from cubelog.parsers import dataflash

    doc = (Path(__file__).resolve().parents[1] / "docs" / "formats-mavlink.md").read_text()
    block = doc.split("```toml\n", 1)[1].split("```", 1)[0]
    (tmp_path / "m.toml").write_text(block)
    mapping = load_mapping(tmp_path / "m.toml")
    topics = schema_topics(200, seed=11)
    tlog.write(tmp_path / "a.tlog", topics, META)
    dataflash.write(tmp_path / "a.bin", topics, META)
    fa = FlightLog.from_parsed(read_log(tmp_path / "a.tlog"), mapping)
    fb = FlightLog.from_parsed(read_log(tmp_path / "a.bin"), mapping)
    names = [
        "gyro",
        "accel",
        "attitude",
        "position",
        "position_sp",
        "attitude_sp",
        "thrust_cmd",
        "servo_cmd",
        "servo_meas",
        "wrench_des",
        "dither",
        "com_est",
        "com_true",
    ]
    for name in names:
        a, b = fa.signal(name), fb.signal(name)
        assert a is not None and b is not None, name
        assert a.topic != b.topic
        np.testing.assert_array_equal(a.time_ns, b.time_ns)
        np.testing.assert_allclose(a.values, b.values, rtol=1e-6, atol=1e-6, err_msg=name)
    gyro = fb.signal("gyro")
    assert gyro is not None
    np.testing.assert_array_equal(gyro.values[:, 0], topics[0].columns["angular_velocity.x"])

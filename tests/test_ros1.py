"""ROS 1 bags: the real sample bags, recovery, the writer (checked with rosbags) and fuzzing."""

from __future__ import annotations

import tempfile
from pathlib import Path

import numpy as np
import pytest
from helpers import FUZZ_EXAMPLES, mutations, read_survives
from hypothesis import HealthCheck, given, settings
from test_ros2 import assert_same, inventory, schema_topics

from cubelog.errors import LogFormatError
from cubelog.parsers import detect_format, read_log, ros1
from cubelog.parsers.base import Damage, LogMeta

SHARED = Path(__file__).resolve().parents[2] / "shared"
REAL = SHARED / "data" / "real"

INVENTORY = inventory("ROS")


def test_inventory_parsed() -> None:
    assert set(INVENTORY) == {
        "ros1/ardrone_imu.bag",
        "ros1/test2.bag",
        "ros1/tf_example.bag",
        "ros1/tilt_laser.bag",
    }


@pytest.mark.parametrize("rel", sorted(INVENTORY))
def test_real_bags_topics_and_counts(rel: str) -> None:
    path = REAL / rel
    assert detect_format(path) == "ros1"
    log = read_log(path)
    assert log.format == "ros1"
    got = {n: (t.type, len(t)) for n, t in log.topics.items()}
    assert got == INVENTORY[rel]
    assert not log.undecoded
    assert not log.damage.bad_frames and not log.damage.truncated
    for t in log.topics.values():
        assert "header.seq" not in t.columns
        assert "header.stamp.sec" not in t.columns


@pytest.mark.parametrize(
    ("rel", "topic"),
    [("ros1/test2.bag", "/imu/data"), ("ros1/ardrone_imu.bag", "/ardrone/imu")],
)
def test_values_match_rosbags(rel: str, topic: str) -> None:
    from rosbags.highlevel import AnyReader
    from rosbags.typesys import Stores, get_typestore

    path = REAL / rel
    imu = read_log(path).topics[topic]
    ax, stamps = [], []
    with AnyReader([path], default_typestore=get_typestore(Stores.ROS1_NOETIC)) as r:
        conns = [c for c in r.connections if c.topic == topic]
        for c, _t, raw in r.messages(connections=conns):
            m = r.deserialize(raw, c.msgtype)
            ax.append(m.linear_acceleration.x)
            stamps.append(m.header.stamp.sec * 10**9 + m.header.stamp.nanosec)
            frame = m.header.frame_id
    order = np.argsort(stamps, kind="stable")
    np.testing.assert_array_equal(imu.columns["linear_acceleration.x"], np.array(ax)[order])
    np.testing.assert_array_equal(imu.time_ns, np.array(stamps)[order])
    assert imu.frame_id == frame


def test_custom_types_and_lz4() -> None:
    log = read_log(REAL / "ros1/tilt_laser.bag")
    assert log.topics["/info_gps"].type == "xsens_mtig/msg/GPSInfoStatus2"
    assert log.topics["/info_gps"].columns
    assert log.topics["/tf"].type == "tf/msg/tfMessage"
    tf = read_log(REAL / "ros1/tf_example.bag")
    assert len(tf.topics["/tf"]) == 517


@pytest.mark.parametrize("rel", sorted(INVENTORY))
def test_scan_matches_index(rel: str) -> None:
    data = (REAL / rel).read_bytes()
    damage = Damage()
    conns, msgs = ros1._scan(data, damage)
    assert damage.ok, damage.warnings
    count = {c.topic: 0 for c in conns}
    for c in conns:
        count[c.topic] += len(msgs.get(c.id, ros1._Msgs()).payloads)
    assert count == {k: n for k, (_, n) in INVENTORY[rel].items()}


def test_truncated_bag_recovers(tmp_path: Path) -> None:
    data = (REAL / "ros1/tilt_laser.bag").read_bytes()
    p = tmp_path / "cut.bag"
    p.write_bytes(data[: len(data) * 2 // 3])
    log = read_log(p)
    assert log.damage.truncated
    assert any("scanned" in w for w in log.damage.warnings)
    n = sum(len(t) for t in log.topics.values())
    assert 1000 < n < 4093


def test_not_a_bag(tmp_path: Path) -> None:
    p = tmp_path / "x.bag"
    p.write_bytes(b"#ROSBAG V1.2\nrest")
    with pytest.raises(LogFormatError):
        read_log(p, fmt="ros1")
    p.write_bytes(ros1.MAGIC + b"\x00" * 5)
    with pytest.raises(LogFormatError):
        read_log(p)


# ---------------------------------------------------------------- writer


def test_writer_round_trip(tmp_path: Path) -> None:
    from rosbags.highlevel import AnyReader
    from rosbags.typesys import Stores, get_typestore

    topics = schema_topics(np.random.default_rng(11))
    meta = LogMeta(
        metadata={"cubelog.vehicle": {"toml": "[vehicle]\nmass = 2.5\n"}},
        params={"KP": 0.125},
        text=[(123, "INFO", "hello")],
    )
    path = tmp_path / "out.bag"
    ros1.write(path, topics, meta)
    ros1.write(path, topics, meta)  # an existing file is replaced
    assert detect_format(path) == "ros1"
    store = get_typestore(Stores.ROS1_NOETIC)
    n = 0
    with AnyReader([path], default_typestore=store) as r:
        for c in r.connections:
            assert c.digest == store.generate_msgdef(c.msgtype, ros_version=1)[1]
        imu_md5 = [c.digest for c in r.connections if c.msgtype == "sensor_msgs/msg/Imu"]
        assert imu_md5 == ["6a62c6daae103f4ff57a132d6f95cec2"]  # the real ROS 1 md5sum
        for c, ts, raw in r.messages():
            m = r.deserialize(raw, c.msgtype)
            if c.topic != ros1.METADATA_TOPIC:
                assert m.header.stamp.sec * 10**9 + m.header.stamp.nanosec == ts
            n += 1
    assert n == sum(len(t) for t in topics) + 1
    log = read_log(path)
    assert log.damage.ok, log.damage.warnings
    assert ros1.METADATA_TOPIC not in log.topics
    assert log.meta.metadata["cubelog.vehicle"] == meta.metadata["cubelog.vehicle"]
    assert log.meta.params == meta.params
    assert log.meta.text == meta.text
    assert_same(log.topics, topics)


# ---------------------------------------------------------------- fuzz


def _small_bag() -> bytes:
    topics = schema_topics(np.random.default_rng(4), 6)[:5]
    with tempfile.TemporaryDirectory() as d:
        ros1.write(Path(d) / "s.bag", topics, LogMeta(params={"a": 1.0}))
        return (Path(d) / "s.bag").read_bytes()


SMALL = _small_bag()
LZ4 = (REAL / "ros1/tf_example.bag").read_bytes()


MUTATED = mutations([SMALL, LZ4], 2000)


@settings(max_examples=FUZZ_EXAMPLES, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(data=MUTATED)
def test_fuzz_only_logformaterror(tmp_path_factory: pytest.TempPathFactory, data: bytes) -> None:
    read_survives(ros1.Reader, tmp_path_factory.getbasetemp() / "fuzz.bag", data)

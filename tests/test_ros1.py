"""ROS 1 bags: the real sample bags, recovery, the writer (checked with rosbags) and fuzzing."""

from __future__ import annotations

import struct
import tempfile
from pathlib import Path

import numpy as np
import pytest
from helpers import FUZZ_EXAMPLES, assert_prefix_of, mutations, read_survives
from hypothesis import HealthCheck, given, settings
from test_ros2 import assert_same, inventory, schema_topics

from cubelog.errors import LogFormatError
from cubelog.parsers import detect_format, read_log, ros1
from cubelog.parsers.base import Damage, LogMeta
from cubelog.table import Topic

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


def test_a_real_lz4_bag_cut_inside_its_chunk_keeps_the_messages_before_the_cut(
    tmp_path: Path,
) -> None:
    """tf_example.bag (roslz4) is one chunk, one lz4 block: cut inside it, the bag was refused
    (the lz4 library gives nothing of a block it does not hold whole). The bytes before the
    cut still decode, and each message that comes back is the intact bag's, times and values;
    more is kept when more is left."""
    whole_path = REAL / "ros1/tf_example.bag"
    data = whole_path.read_bytes()
    whole = read_log(whole_path)
    counts = []
    for frac in (0.3, 0.5):
        p = tmp_path / f"cut{frac}.bag"
        p.write_bytes(data[: int(len(data) * frac)])
        log = read_log(p)
        assert log.damage.truncated
        assert any("last chunk is cut" in w for w in log.damage.warnings), log.damage.warnings
        assert_prefix_of(log, whole)
        counts.append(len(log.topics["/tf"]))
    assert counts == [93, 228] and len(whole.topics["/tf"]) == 517, counts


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


def _rosbags_bag(path: Path, topics: list[Topic], meta: LogMeta) -> bytes:
    """The same bag through rosbags' own writer, one ``Writer.write`` per message (how
    cubelog wrote ROS 1 bags before its bulk writer)."""
    import json

    from rosbags.rosbag1 import Writer
    from rosbags.typesys import Stores, get_typestore

    from cubelog.parsers.ros2_write import serialize_topic

    store = get_typestore(Stores.ROS1_NOETIC)
    encoded = [serialize_topic(store, t, ros1=True) for t in topics]
    doc = {
        "metadata": {k: dict(v) for k, v in meta.metadata.items() if not k.startswith("rosbag")},
        "params": {k: float(v) for k, v in meta.params.items()},
        "text": [list(t) for t in meta.text],
    }
    string = store.types["std_msgs/msg/String"](data=json.dumps(doc))
    meta_raw = bytes(store.serialize_ros1(string, "std_msgs/msg/String"))
    times = [np.asarray(t.time_ns, dtype=np.int64) for t in topics]
    allt = np.concatenate(times) if times else np.zeros(0, np.int64)
    with Writer(path) as w:
        mconn = w.add_connection(ros1.METADATA_TOPIC, "std_msgs/msg/String", typestore=store)
        w.write(mconn, max(int(allt.min()) if len(allt) else 0, 0), meta_raw)
        conns = [w.add_connection(t.name, t.type, typestore=store) for t in topics]
        tid = np.concatenate([np.full(len(t), i) for i, t in enumerate(times)]) if times else allt
        idx = np.concatenate([np.arange(len(t)) for t in times]) if times else allt
        for k in np.lexsort((tid, allt)).tolist():
            w.write(conns[int(tid[k])], int(allt[k]), encoded[int(tid[k])][int(idx[k])])
    return path.read_bytes()


def _bag_cases() -> dict[str, tuple[list[Topic], LogMeta]]:
    rng = np.random.default_rng(21)
    big = schema_topics(rng, 6000)  # several 1 MiB chunks
    tied = schema_topics(np.random.default_rng(3), 50)
    for t in tied:  # every topic on one clock: ties broken by topic, then row
        t.time_ns[:] = 1_700_000_000_000_000_000 + np.arange(len(t)) // 3 * 1000
    text = Topic("/notes", "std_msgs/msg/String", tied[0].time_ns[:5], {}, static={"data": "x"})
    sizes = np.random.default_rng(5).integers(0, 3000, 900)  # records of varied sizes, among
    t_var = 1_700_000_000_000_000_000 + np.arange(900, dtype=np.int64) * 7919  # big's chunks
    varied = [
        Topic(
            f"/say{k}", "std_msgs/msg/String", t_var[k : k + 1], {}, static={"data": "y" * int(s)}
        )
        for k, s in enumerate(sizes[:40])
    ]
    huge = LogMeta(params={f"P{i}": float(i) for i in range(60_000)})  # 1.1 MB of JSON
    return {
        "chunks": (big, LogMeta(params={"KP": 0.5}, text=[(1, "INFO", "hi")])),
        "ties and a per-message type": ([*tied, text], LogMeta()),
        "messages of varied sizes, one-message topics": ([*big[:2], *varied], LogMeta()),
        "metadata past the threshold": (big[:3], huge),
        "empty topics": ([Topic(t.name, t.type, t.time_ns[:0], {}) for t in tied[:2]], LogMeta()),
        "no topics": ([], LogMeta(metadata={"m": {"k": "v"}})),
    }


@pytest.mark.parametrize("case", list(_bag_cases()))
def test_writer_writes_rosbags_bytes(tmp_path: Path, case: str) -> None:
    """The bulk writer's bag is rosbags' writer's, byte for byte: records, chunk boundaries
    at 1 MiB, index records and offsets, chunk infos and the bag header."""
    topics, meta = _bag_cases()[case]
    ros1.write(tmp_path / "ours.bag", topics, meta)
    ours = (tmp_path / "ours.bag").read_bytes()
    assert ours == _rosbags_bag(tmp_path / "theirs.bag", topics, meta)
    if case == "chunks":
        assert ours.count(b"op=\x05") >= 3  # it did split into chunks


def test_writer_refuses_a_topic_twice(tmp_path: Path) -> None:
    t = schema_topics(np.random.default_rng(2), 5)[0]
    with pytest.raises(ValueError, match="twice"):
        ros1.write(tmp_path / "x.bag", [t, t])


def test_writer_refuses_times_a_bag_cannot_hold(tmp_path: Path) -> None:
    t = schema_topics(np.random.default_rng(2), 5)[0]
    for bad in (-1, 2**32 * 10**9):
        t.time_ns[0] = bad
        with pytest.raises(ValueError, match="32-bit seconds"):
            ros1.write(tmp_path / "x.bag", [t])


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


# ---------------------------------------------------------------- two threads


def _threads_bag(path: Path, n: int) -> None:
    """An LZ4 bag written with rosbags: two IMU topics whose frame_id grows mid-bag (one in
    each half of the chunks), one whose frame_id stays, one on two connections (same-size
    messages collected, not decoded into columns chunk by chunk), and a String topic of
    varying length."""
    from rosbags.rosbag1 import Writer
    from rosbags.typesys import Stores, get_typestore

    store = get_typestore(Stores.ROS1_NOETIC)
    t = store.types
    Imu, Header, Time = (
        t["sensor_msgs/msg/Imu"],
        t["std_msgs/msg/Header"],
        t["builtin_interfaces/msg/Time"],
    )
    Q, V, S = (
        t["geometry_msgs/msg/Quaternion"],
        t["geometry_msgs/msg/Vector3"],
        t["std_msgs/msg/String"],
    )
    z = np.zeros(9)
    w = Writer(path)
    w.set_compression(Writer.CompressionFormat.LZ4)
    with w:
        a = w.add_connection("/imu_a", "sensor_msgs/msg/Imu", typestore=store)
        b = w.add_connection("/imu_b", "sensor_msgs/msg/Imu", typestore=store)
        c = w.add_connection("/imu_c", "sensor_msgs/msg/Imu", typestore=store)
        d = [
            w.add_connection("/imu_d", "sensor_msgs/msg/Imu", typestore=store, callerid=who)
            for who in ("/one", "/two")
        ]
        s = w.add_connection("/log", "std_msgs/msg/String", typestore=store)
        for i in range(n):
            ns = 1_000_000_000 + i * 1_000_000
            for conn, grow in ((a, 3 * n // 4), (b, n // 5), (c, n), (d[i % 2], n)):
                frame = "base" if i < grow else "base_link"
                msg = Imu(
                    Header(i, Time(ns // 10**9, ns % 10**9), frame),
                    Q(0, 0, 0, 1),
                    z,
                    V(float(i), 1.0, 2.0),
                    z,
                    V(3.0, 4.0, float(-i)),
                    z,
                )
                w.write(conn, ns, store.serialize_ros1(msg, "sensor_msgs/msg/Imu"))
            if i % 3 == 0:
                w.write(s, ns, store.serialize_ros1(S("x" * (i % 41)), "std_msgs/msg/String"))


def test_two_threads_read_as_one(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    import cubelog.parsers.ros1_chunks as chunks

    n = 9_000
    path = tmp_path / "threads.bag"
    _threads_bag(path, n)
    calls: list[set[int]] = []
    real = chunks._in_pair

    def spy(*args: object) -> set[int]:
        calls.append(real(*args))  # type: ignore[arg-type]
        return calls[-1]

    monkeypatch.setattr(chunks, "_in_pair", spy)
    two = read_log(path)
    assert len(calls) == 1, "the chunks after the first were not read by two threads"
    assert len(calls[0]) == 2  # /imu_a and /imu_b left their sinks; /imu_c kept its own
    monkeypatch.setattr(chunks, "PAIR_MIN", 10**9)
    one = read_log(path)
    assert len(calls) == 1
    assert two.damage.warnings == one.damage.warnings
    assert set(two.topics) == set(one.topics) == {"/imu_a", "/imu_b", "/imu_c", "/imu_d", "/log"}
    for name, topic in one.topics.items():
        other = two.topics[name]
        np.testing.assert_array_equal(other.time_ns, topic.time_ns)
        assert list(other.columns) == list(topic.columns)
        for k in topic.columns:
            np.testing.assert_array_equal(
                np.asarray(other.columns[k]), np.asarray(topic.columns[k])
            )
    for name in (
        "/imu_a",
        "/imu_b",
        "/imu_c",
        "/imu_d",
    ):  # the values written, whichever thread read them
        imu = two.topics[name]
        np.testing.assert_array_equal(imu.columns["angular_velocity.x"], np.arange(n, dtype=float))
        np.testing.assert_array_equal(
            imu.columns["linear_acceleration.z"], -np.arange(n, dtype=float)
        )
        np.testing.assert_array_equal(imu.time_ns, 1_000_000_000 + np.arange(n) * 1_000_000)
    assert len(two.topics["/log"]) == len(range(0, n, 3))


def _records(data: bytes) -> list[tuple[int, int, dict[str, bytes]]]:
    """(start, length, header fields) of each top-level record of a bag."""
    from cubelog.parsers.ros1_records import _fields

    out, pos = [], len(ros1.MAGIC)
    while pos + 4 <= len(data):
        (hlen,) = struct.unpack_from("<I", data, pos)
        (dlen,) = struct.unpack_from("<I", data, pos + 4 + hlen)
        out.append((pos, 8 + hlen + dlen, _fields(data[pos + 4 : pos + 4 + hlen])))
        pos += 8 + hlen + dlen
    return out


def test_two_index_records_of_one_connection_in_a_chunk_scan_the_bag(tmp_path: Path) -> None:
    n = 3000
    path = tmp_path / "threads.bag"
    _threads_bag(path, n)
    data = bytearray(path.read_bytes())
    recs = _records(bytes(data))
    chunks = [i for i, r in enumerate(recs) if r[2]["op"] == bytes([5])]
    pairs = []  # (chunk, to, from): two IMU connections with index records of one length
    for i in chunks:
        index = {
            struct.unpack("<I", f["conn"])[0]: (at, size)
            for at, size, f in recs[i + 1 : i + 7]
            if f["op"] == bytes([4])
        }
        pairs += [
            (index[x], index[y], y)
            for x in (0, 1, 2)
            for y in (0, 1, 2)
            if x != y and index[x][1] == index[y][1]
        ]
    (to, size), (at, _size), copied = pairs[0]
    data[to : to + size] = data[at : at + size]  # the first's record becomes a copy of the other's
    path.write_bytes(bytes(data))
    log = read_log(path)
    assert any(
        f"two index records of connection {copied} in one chunk" in w for w in log.damage.warnings
    )
    for name in ("/imu_a", "/imu_b", "/imu_c", "/imu_d"):  # read from the chunks themselves
        imu = log.topics[name]
        np.testing.assert_array_equal(imu.columns["angular_velocity.x"], np.arange(n, dtype=float))


@pytest.mark.parametrize("name", ["tf_example.bag", "test2.bag"])
def test_a_damaged_version_line_still_reads_every_message(name: str, tmp_path: Path) -> None:
    """The bag's first bytes overwritten after '#ROSBAG' (its version line and bag header
    record): detected as a bag still, every record after them scanned, with a warning."""
    whole = read_log(REAL / "ros1" / name)
    data = bytearray((REAL / "ros1" / name).read_bytes())
    data[8:72] = bytes(64)
    bag = tmp_path / name
    bag.write_bytes(bytes(data))
    assert detect_format(bag) == "ros1"
    log = read_log(bag)
    assert any("version line is damaged" in w for w in log.damage.warnings)
    assert {n: len(t) for n, t in log.topics.items()} == {
        n: len(t) for n, t in whole.topics.items()
    }
    for n, t in log.topics.items():
        np.testing.assert_array_equal(t.time_ns, whole.topics[n].time_ns)


def test_another_bag_version_is_named(tmp_path: Path) -> None:
    """The format before 2.0 is refused by name; a flipped minor digit of 2.0 is damage."""
    bag = tmp_path / "old.bag"
    bag.write_bytes(b"#ROSBAG V1.2\n" + bytes(200))
    with pytest.raises(LogFormatError, match=r"version 1\.2"):
        read_log(bag)
    flipped = tmp_path / "flipped.bag"
    flipped.write_bytes(b"#ROSBAG V2.1\n" + (REAL / "ros1" / "tf_example.bag").read_bytes()[13:])
    log = read_log(flipped)
    assert any("version line is damaged" in w for w in log.damage.warnings)
    assert sum(len(t) for t in log.topics.values()) == 518


@pytest.mark.parametrize("name", ["ardrone_imu.bag", "tilt_laser.bag"])
def test_the_compiled_chunk_scan_reads_what_the_record_walk_reads(
    name: str, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A damaged bag is scanned record by record; the messages inside a chunk go through one
    compiled pass. Cut, zeroed and bit-flipped copies give the same topics, values and
    warnings as with every record walked in Python (the pass turned off)."""
    from cubelog.parsers import ros1_recover

    data = (REAL / "ros1" / name).read_bytes()
    rng = np.random.default_rng(4)
    damaged = []
    for k in range(3):
        b = bytearray(data)
        if k == 0:
            b = b[: len(b) * 2 // 3]
        elif k == 1:
            b[len(b) // 2 : len(b) // 2 + 4096] = bytes(4096)
        else:
            for j in rng.integers(13, len(b), 40).tolist():
                b[j] ^= 0x5A
        p = tmp_path / f"d{k}.bag"
        p.write_bytes(bytes(b))
        damaged.append(p)
    fast = [read_log(p) for p in damaged]
    monkeypatch.setattr(ros1_recover, "_message_run", lambda _b, start, *_a: (0, start))
    slow = [read_log(p) for p in damaged]
    scanned = 0
    for a, b in zip(fast, slow, strict=True):
        assert a.damage.warnings == b.damage.warnings
        scanned += any("scanned the records" in w for w in a.damage.warnings)
        assert a.topics.keys() == b.topics.keys()
        for n, t in a.topics.items():
            np.testing.assert_array_equal(t.time_ns, b.topics[n].time_ns)
            for c, col in t.columns.items():
                np.testing.assert_array_equal(col, b.topics[n].columns[c])
    assert scanned >= 1

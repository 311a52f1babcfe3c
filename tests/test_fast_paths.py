"""The column-sink fast paths (MCAP chunks and ROS 2 pages decoded straight into columns) give
exactly what the general path (per-topic ``cdr.decode_auto``, rosbags for odd shapes) gives:
on the real logs, and on files written by the ``mcap_ros2`` and ``rosbags`` writers, including
topics whose messages change shape in the middle of the file."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pytest

from cubelog.parsers import read_log
from cubelog.parsers.base import ParsedLog

REAL = Path(__file__).resolve().parent.parent / "../shared/data/real"


def _general_mcap(monkeypatch: pytest.MonkeyPatch) -> None:
    from cubelog.parsers import mcap_decode

    monkeypatch.setattr(mcap_decode.State, "enable_sinks", lambda self: None)


def _general_ros2(monkeypatch: pytest.MonkeyPatch) -> None:
    from cubelog.parsers import ros2_split

    monkeypatch.setattr(ros2_split, "_start_sink", lambda *a: None)


def _general_ros1(monkeypatch: pytest.MonkeyPatch) -> None:
    from cubelog.parsers import ros1_chunks

    monkeypatch.setattr(ros1_chunks, "start_sink", lambda *a, **k: None)


def _assert_same(fast: ParsedLog, slow: ParsedLog) -> None:
    assert list(fast.topics) == list(slow.topics)
    for name, a in fast.topics.items():
        b = slow.topics[name]
        assert a.type == b.type and a.frame_id == b.frame_id, name
        assert a.static == b.static, name
        assert np.array_equal(a.time_ns, b.time_ns), name
        assert list(a.columns) == list(b.columns), name
        for k in a.columns:
            x, y = np.asarray(a.columns[k]), np.asarray(b.columns[k])
            assert x.dtype == y.dtype, (name, k)
            assert np.array_equal(x, y, equal_nan=x.dtype.kind == "f"), (name, k)
    assert fast.undecoded == slow.undecoded
    assert fast.damage.warnings == slow.damage.warnings
    assert fast.damage.bad_frames == slow.damage.bad_frames
    assert fast.meta.start_ns == slow.meta.start_ns


def _both(
    path: Path, general: object, monkeypatch: pytest.MonkeyPatch
) -> tuple[ParsedLog, ParsedLog, int]:
    """(fast read, general read, messages the fast read put straight into columns)."""
    from cubelog.parsers.cdr_columns import ColumnSink

    sunk = [0]
    add_at = ColumnSink.add_at

    def counting(self: ColumnSink, data: np.ndarray, pos: np.ndarray, t: np.ndarray) -> bool:
        ok = add_at(self, data, pos, t)
        sunk[0] += len(pos) if ok else 0
        return ok

    add = ColumnSink.add

    def counting_rows(self: ColumnSink, rows: np.ndarray, t: np.ndarray) -> bool:
        ok = add(self, rows, t)
        sunk[0] += len(rows) if ok else 0
        return ok

    commit = ColumnSink.commit

    def counting_commits(self: ColumnSink, rows: int) -> None:  # rows filled in two threads
        commit(self, rows)
        sunk[0] += rows

    with monkeypatch.context() as m:
        m.setattr(ColumnSink, "add_at", counting)
        m.setattr(ColumnSink, "add", counting_rows)
        m.setattr(ColumnSink, "commit", counting_commits)
        fast = read_log(path)
    with monkeypatch.context() as m:
        general(m)  # type: ignore[operator]
        slow = read_log(path)
    return fast, slow, sunk[0]


REAL_FILES = sorted(
    [p for p in (REAL / "mcap").glob("*.mcap")]
    + [p for p in (REAL / "ros2").iterdir()]
    + [p for p in (REAL / "ros1").glob("*.bag")]
)


NO_FIXED_LAYOUT = {"topics_and_services.mcap", "talker"}
"""Real logs with no fixed-layout topic (strings only): nothing goes the fast way."""


@pytest.mark.parametrize("path", REAL_FILES, ids=lambda p: p.name)
def test_real_logs_fast_equals_general(path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    general = {".mcap": _general_mcap, ".bag": _general_ros1}.get(path.suffix, _general_ros2)
    fast, slow, sunk = _both(path, general, monkeypatch)
    assert fast.topics  # something was decoded
    # the fast path ran (else this compares the general path with itself)
    assert (sunk == 0) == (path.name in NO_FIXED_LAYOUT), sunk
    _assert_same(fast, slow)


IMU_DEF = (
    "std_msgs/Header header\nfloat64[3] v\nuint32 n\n"
    "================================================================================\n"
    "MSG: std_msgs/Header\nbuiltin_interfaces/Time stamp\nstring frame_id\n"
    "================================================================================\n"
    "MSG: builtin_interfaces/Time\nint32 sec\nuint32 nanosec\n"
)


def _vec_msg(i: int, t: int, topic: str, switch_at: int | None) -> dict[str, object]:
    """Message ``i`` of ``/fixed`` or ``/changes`` (another frame id from ``switch_at`` on)."""
    frame = "base" if topic == "/fixed" or switch_at is None or i < switch_at else "b2"
    return {
        "header": {"stamp": {"sec": t // 10**9, "nanosec": t % 10**9}, "frame_id": frame},
        "v": [float(i), -float(i), 0.5 * i],
        "n": i,
    }


def _library_mcap(path: Path, n: int, switch_at: int | None) -> None:
    """An MCAP written by mcap_ros2's writer: ``/fixed`` keeps one shape, ``/changes`` gets
    another frame id (another constant string) from message ``switch_at`` on."""
    from mcap_ros2.writer import Writer

    with path.open("wb") as f:
        w = Writer(f, chunk_size=4096)
        schema = w.register_msgdef("cubetest/msg/Vec", IMU_DEF)
        for i in range(n):
            t = 1_700_000_000_000_000_000 + i * 1_000_000
            for topic in ("/fixed", "/changes"):
                msg = _vec_msg(i, t, topic, switch_at)
                w.write_message(topic, schema, msg, log_time=t, publish_time=t, sequence=i)
        w.finish()


@pytest.mark.parametrize("switch_at", [None, 1, 700, 1499])
def test_library_mcap_fast_equals_general(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, switch_at: int | None
) -> None:
    p = tmp_path / "lib.mcap"
    _library_mcap(p, 1500, switch_at)
    fast, slow, sunk = _both(p, _general_mcap, monkeypatch)
    _assert_same(fast, slow)
    assert sunk >= 1500  # /fixed (and /changes before its switch) went the fast way
    fixed = fast.topics["/fixed"]
    assert np.array_equal(fixed.columns["v[1]"], -np.arange(1500.0))
    assert np.array_equal(fixed.columns["n"], np.arange(1500, dtype=np.uint32))
    assert fixed.frame_id == "base"
    changes = fast.topics["/changes"]
    assert len(changes) == 1500
    assert np.array_equal(changes.columns["v[0]"], np.arange(1500.0))
    if switch_at not in (None, 1):  # two frame ids: none is constant
        assert changes.frame_id == ""


@pytest.mark.parametrize("ros1", [False, True], ids=["ros2", "ros1"])
@pytest.mark.parametrize("switch_at", [None, 300])
def test_library_bag_fast_equals_general(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, switch_at: int | None, ros1: bool
) -> None:
    """A bag written by rosbags' writer (ROS 2 sqlite3 storage, or ROS 1 with small chunks),
    one topic changing frame id."""
    from rosbags.rosbag1 import Writer as Writer1
    from rosbags.rosbag2 import Writer as Writer2
    from rosbags.typesys import Stores, get_typestore

    store = get_typestore(Stores.ROS1_NOETIC if ros1 else Stores.ROS2_HUMBLE)
    imu_t = store.types["sensor_msgs/msg/Imu"]
    hdr_t = store.types["std_msgs/msg/Header"]
    time_t = store.types["builtin_interfaces/msg/Time"]
    quat_t = store.types["geometry_msgs/msg/Quaternion"]
    vec_t = store.types["geometry_msgs/msg/Vector3"]
    p = tmp_path / ("imu.bag" if ros1 else "bag")
    n = 800
    w: Any = Writer1(p) if ros1 else Writer2(p, version=9)
    if ros1:
        w.chunk_threshold = 8192  # many chunks (the attribute rosbags reads)
    with w:
        conn = w.add_connection("/imu", "sensor_msgs/msg/Imu", typestore=store)
        for i in range(n):
            t = 1_700_000_000_000_000_000 + i * 2_000_000
            frame = "imu" if switch_at is None or i < switch_at else "imu_2"
            header = (
                hdr_t(i, time_t(t // 10**9, t % 10**9), frame)
                if ros1
                else hdr_t(time_t(t // 10**9, t % 10**9), frame)
            )
            msg = imu_t(
                header,
                quat_t(0.0, 0.0, float(i), 1.0),
                np.zeros(9),
                vec_t(float(i), 2.0 * i, 3.0),
                np.zeros(9),
                vec_t(-float(i), 0.0, 9.81),
                np.full(9, 0.5),
            )
            ser = store.serialize_ros1 if ros1 else store.serialize_cdr
            w.write(conn, t, ser(msg, "sensor_msgs/msg/Imu"))
    fast, slow, sunk = _both(p, _general_ros1 if ros1 else _general_ros2, monkeypatch)
    _assert_same(fast, slow)
    if switch_at is None:
        assert sunk == n  # all the fast way
    elif not ros1:
        assert sunk == 0  # one batch: none of it
    imu = fast.topics["/imu"]
    assert np.array_equal(imu.columns["angular_velocity.y"], 2.0 * np.arange(n))
    assert np.array_equal(imu.columns["linear_acceleration_covariance[4]"], np.full(n, 0.5))
    assert imu.frame_id == ("imu" if switch_at is None else "")


# ------------------------------------------------- tlog and DataFlash: windowed decoding

MAV_FILES = sorted((REAL / "tlog").glob("*.tlog")) + sorted((REAL / "dataflash").iterdir())


def _damaged(data: bytes, seed: int) -> bytes:
    """``data`` with bit flips, inserted garbage and deleted runs (the same for a seed)."""
    rng = np.random.default_rng(seed)
    b = bytearray(data)
    for _ in range(30):
        i = int(rng.integers(len(b)))
        op = int(rng.integers(3))
        if op == 0:
            b[i] ^= 1 << int(rng.integers(8))
        elif op == 1:
            b[i:i] = rng.integers(0, 256, int(rng.integers(1, 300)), dtype=np.uint8).tobytes()
        else:
            del b[i : i + int(rng.integers(1, 300))]
    return bytes(b[: len(b) - int(rng.integers(0, 40))])


@pytest.mark.parametrize("path", MAV_FILES, ids=lambda p: p.name)
@pytest.mark.parametrize("damage", [None, 1, 2])
def test_mavlink_windows_equal_whole_file(
    path: Path, damage: int | None, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Framing and decoding a tlog or DataFlash log in windows of a few hundred bytes (every
    record near a window's edge, resumed scans) gives exactly what one window holding the whole
    file gives: columns, times, metadata, damage; on the real logs and damaged copies, with and
    without a topic filter."""
    from cubelog.parsers import dataflash, tlog

    module = tlog if path.suffix == ".tlog" else dataflash
    if damage is not None:
        bad = tmp_path / f"bad{path.suffix}"
        bad.write_bytes(_damaged(path.read_bytes(), damage))
        path = bad
    size = path.stat().st_size
    wanted = ["ATTITUDE", "RAW_IMU", "STATUSTEXT"] if module is tlog else ["IMU", "ATT", "MSG"]
    for topics in (None, wanted):
        monkeypatch.setattr(module, "WINDOW", size + 1)
        with module.Reader(path) as r:
            whole = r.read(topics=topics)
        for window in (module_tail(module) + 64, 4099):
            monkeypatch.setattr(module, "WINDOW", window)
            with module.Reader(path) as r:
                parts = r.read(topics=topics)
            _assert_same(parts, whole)
            assert parts.meta == whole.meta
            assert parts.damage == whole.damage


def module_tail(module: Any) -> int:
    """The bytes a window keeps for its last record and look-ahead."""
    from cubelog.parsers import _mavdecode

    return _mavdecode.TLOG_TAIL if module.FORMAT == "tlog" else _mavdecode.DF_TAIL


def _imu_bag(path: Path, n: int, switch_at: int | None, ros1: bool) -> None:
    """An IMU bag written by rosbags' writer (ROS 1 with small chunks, or ROS 2 sqlite3); the
    frame id (and so the message size) changes from message ``switch_at`` on."""
    from rosbags.rosbag1 import Writer as Writer1
    from rosbags.rosbag2 import Writer as Writer2
    from rosbags.typesys import Stores, get_typestore

    store = get_typestore(Stores.ROS1_NOETIC if ros1 else Stores.ROS2_HUMBLE)
    imu_t = store.types["sensor_msgs/msg/Imu"]
    hdr_t = store.types["std_msgs/msg/Header"]
    time_t = store.types["builtin_interfaces/msg/Time"]
    quat_t = store.types["geometry_msgs/msg/Quaternion"]
    vec_t = store.types["geometry_msgs/msg/Vector3"]
    w: Any = Writer1(path) if ros1 else Writer2(path, version=9)
    if ros1:
        w.chunk_threshold = 8192
    ser = store.serialize_ros1 if ros1 else store.serialize_cdr
    with w:
        conn = w.add_connection("/imu", "sensor_msgs/msg/Imu", typestore=store)
        for i in range(n):
            t = 1_700_000_000_000_000_000 + i * 2_000_000
            frame = "imu" if switch_at is None or i < switch_at else "imu_2"
            stamp = time_t(t // 10**9, t % 10**9)
            header = hdr_t(i, stamp, frame) if ros1 else hdr_t(stamp, frame)
            msg = imu_t(
                header,
                quat_t(0.0, 0.0, float(i), 1.0),
                np.zeros(9),
                vec_t(float(i), 2.0 * i, 3.0),
                np.zeros(9),
                vec_t(-float(i), 0.0, 9.81),
                np.full(9, 0.5),
            )
            w.write(conn, t, ser(msg, "sensor_msgs/msg/Imu"))


def test_ros1_shape_change_in_the_last_chunk(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A connection decoded into columns chunk by chunk whose last chunk mixes two message
    sizes is read again the general way: every message is kept."""
    p = tmp_path / "imu.bag"
    n = 800
    _imu_bag(p, n, n - 3, ros1=True)
    fast, slow, _sunk = _both(p, _general_ros1, monkeypatch)
    _assert_same(fast, slow)
    assert len(fast.topics["/imu"]) == n
    assert np.array_equal(fast.topics["/imu"].columns["angular_velocity.y"], 2.0 * np.arange(n))


def test_large_ros2_bag_two_threads_equal_general(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A bag big enough that its pages are parsed, and its messages decoded, in two halves
    at once gives what one pass and the general path give."""
    import sqlite3

    from cubelog.parsers import cdr_columns, ros2_pages

    p = tmp_path / "bag"
    n = 30_000
    _imu_bag(p, n, None, ros1=False)
    halves = [0]
    pair = ros2_pages.pair

    def counting(a: Any, b: Any) -> Any:
        halves[0] += 1
        return pair(a, b)

    monkeypatch.setattr(ros2_pages, "pair", counting)
    monkeypatch.setattr(cdr_columns, "pair", counting)
    fast, slow, sunk = _both(p, _general_ros2, monkeypatch)
    assert halves[0] >= 2  # the page parse and the column fill both went in halves
    assert sunk == n
    _assert_same(fast, slow)
    # the page reader's rows in two halves equal one pass over all the leaf pages
    db = next(p.glob("*.db3"))
    con = sqlite3.connect(db.resolve().as_uri() + "?mode=ro&immutable=1", uri=True)
    try:
        got = ros2_pages.fast_rows(db, con)
        assert got is not None
        tids, times, dpos, dlen, raw = got
        root = int(
            con.execute("SELECT rootpage FROM sqlite_master WHERE name='messages'").fetchone()[0]
        )
    finally:
        con.close()
    page_size = int(raw[16]) << 8 | int(raw[17])
    leaves = np.array(ros2_pages._leaf_pages(raw, root, page_size, len(raw) // page_size))
    assert len(leaves) >= 128
    one = [np.empty(n, dtype=np.int64) for _ in range(4)]
    row = ros2_pages._parse_leaves(raw, leaves, page_size, page_size - int(raw[20]), 0, *one)
    assert row == n
    for a, b in zip((tids, times, dpos, dlen), one, strict=True):
        assert np.array_equal(a, b)


def test_sink_checks_exactly_the_constant_bytes() -> None:
    """A message differing from the first in any constant byte (CDR header, string lengths and
    contents, joint names) is refused by the sink; one differing elsewhere is decoded."""
    from rosbags.typesys import Stores, get_typestore

    from cubelog.parsers.cdr_columns import start_sink

    store = get_typestore(Stores.ROS2_HUMBLE)
    js = store.types["sensor_msgs/msg/JointState"]
    hdr = store.types["std_msgs/msg/Header"]
    stamp = store.types["builtin_interfaces/msg/Time"](5, 6)
    msg = js(hdr(stamp, "base"), ["a", "bb", "ccc"], np.arange(3.0), np.ones(3), np.zeros(3))
    first = bytes(store.serialize_cdr(msg, "sensor_msgs/msg/JointState"))
    sink = start_sink(store, "sensor_msgs/msg/JointState", first, 4 * len(first))
    assert sink is not None
    const = set(sink.layout.const_index.tolist())
    assert const and len(const) < len(first)
    for k in range(len(first)):
        changed = bytearray(first)
        changed[k] ^= 0x5A
        data = np.frombuffer(bytes(changed), dtype=np.uint8)
        before = sink.filled
        ok = sink.add_at(data, np.zeros(1, dtype=np.int64), np.zeros(1, dtype=np.int64))
        assert ok == (k not in const), k
        assert sink.filled == before + (0 if k in const else 1)
        if sink.filled == sink.capacity:
            break


# ------------------------------------------------- MCAP: a chunk's channels in two halves


def _big_library_mcap(path: Path, n: int, switch_at: int | None, compression: str = "zstd") -> None:
    """An MCAP by mcap_ros2's writer with chunks of thousands of messages (so that their
    decoding is split in two threads): ``/fixed`` and ``/changes`` as in
    :func:`_library_mcap`, plus ``/ints`` (another layout)."""
    from mcap.writer import CompressionType
    from mcap_ros2.writer import Writer

    comp = {"zstd": CompressionType.ZSTD, "none": CompressionType.NONE}[compression]
    with path.open("wb") as f:
        w = Writer(f, chunk_size=1 << 20, compression=comp, enable_crcs=compression == "zstd")
        schema = w.register_msgdef("cubetest/msg/Vec", IMU_DEF)
        ints = w.register_msgdef("cubetest/msg/Ints", "int64 a\nuint8 b\nfloat32 c\n")
        for i in range(n):
            t = 1_700_000_000_000_000_000 + i * 1_000_000
            for topic in ("/fixed", "/changes"):
                msg = _vec_msg(i, t, topic, switch_at)
                w.write_message(topic, schema, msg, log_time=t, publish_time=t, sequence=i)
            w.write_message(
                "/ints", ints, {"a": -i, "b": i % 256, "c": i / 4}, log_time=t, publish_time=t
            )
        w.finish()


def _one_pass(monkeypatch: pytest.MonkeyPatch) -> None:
    """Every chunk's sink channels decoded, and their times built, in one thread (the path of
    small chunks and logs)."""
    from cubelog.parsers import mcap_container, mcap_decode

    monkeypatch.setattr(mcap_container, "PAIR_MIN", 1 << 62)
    monkeypatch.setattr(mcap_decode, "PAIR_ROWS", 1 << 62)


def _counting_pairs(monkeypatch: pytest.MonkeyPatch) -> list[int]:
    """Count the two-thread passes: [chunk decodes, topic-time builds]."""
    from cubelog.parsers import mcap_container, mcap_decode

    calls = [0, 0]
    pair = mcap_container.pair

    def counting(k: int) -> Any:
        def run(a: Any, b: Any) -> Any:
            calls[k] += 1
            return pair(a, b)

        return run

    monkeypatch.setattr(mcap_container, "pair", counting(0))
    monkeypatch.setattr(mcap_decode, "pair", counting(1))
    monkeypatch.setattr(mcap_decode, "PAIR_ROWS", 1000)  # the times too, on this small log
    return calls


@pytest.mark.parametrize("switch_at", [None, 9000, 19_999])
def test_large_library_mcap_two_threads_equal_general(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, switch_at: int | None
) -> None:
    """Chunks of some 13,000 messages: their channels are decoded in two halves at once, and
    that equals the general path and one pass, also when a topic changes shape mid-file."""
    from cubelog.parsers import mcap_container

    p = tmp_path / "big.mcap"
    n = 20_000
    _big_library_mcap(p, n, switch_at)
    calls = _counting_pairs(monkeypatch)
    fast, slow, sunk = _both(p, _general_mcap, monkeypatch)
    assert calls[0] >= 2  # the chunks went in two halves (> PAIR_MIN messages each)
    assert calls[1] == 1  # and the sink topics' times were built in two threads
    assert sunk >= 2 * n  # /fixed and /ints (and /changes up to its switch) the fast way
    _assert_same(fast, slow)
    with monkeypatch.context() as m:
        _one_pass(m)
        single = read_log(p)
    _assert_same(fast, single)
    assert mcap_container.PAIR_MIN < 1 << 62  # the context is undone
    fixed = fast.topics["/fixed"]
    assert np.array_equal(fixed.columns["v[1]"], -np.arange(float(n)))
    assert np.array_equal(fast.topics["/ints"].columns["a"], -np.arange(n, dtype=np.int64))
    assert np.array_equal(fast.topics["/ints"].columns["c"], np.arange(n, dtype=np.float32) / 4)


@pytest.mark.parametrize("where", [0.3, 0.7])
def test_damaged_chunk_half_two_threads_equal_one_pass(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, where: float
) -> None:
    """A message record damaged in the first or the second half of a chunk: the threaded
    read gives what one pass gives (the damaged chunk's channel the general way, the other
    channels and chunks kept), and says the same about the damage."""
    p = tmp_path / "big.mcap"
    n = 20_000
    _big_library_mcap(p, n, None, compression="none")
    raw = bytearray(p.read_bytes())
    # the record of the /fixed message at `where` of the second chunk: its length made absurd
    from mcap.reader import make_reader

    from cubelog.parsers.mcap_container import parse_message_indexes

    with p.open("rb") as f:
        summary = make_reader(f).get_summary()
    assert summary is not None
    cid = next(c.id for c in summary.channels.values() if c.topic == "/fixed")
    chunk = sorted(summary.chunk_indexes, key=lambda c: c.chunk_start_offset)[1]
    end = chunk.chunk_start_offset + chunk.chunk_length
    offs = np.sort(parse_message_indexes(bytes(raw[end : end + chunk.message_index_length]))[cid])
    assert len(offs) > 2000
    records = chunk.chunk_start_offset + 9 + 32 + 8  # uncompressed: compression name ""
    at = records + int(offs[int(where * len(offs))])
    assert raw[at] == 0x05 and int.from_bytes(raw[at + 9 : at + 11], "little") == cid
    raw[at + 1 : at + 9] = (1 << 40).to_bytes(8, "little")
    p.write_bytes(bytes(raw))
    calls = _counting_pairs(monkeypatch)
    threaded = read_log(p)
    assert calls[0] >= 1
    with monkeypatch.context() as m:
        _one_pass(m)
        single = read_log(p)
    _assert_same(threaded, single)
    assert threaded.damage.warnings  # the damage is told
    assert len(threaded.topics["/ints"]) >= n // 2  # what the other chunks hold is kept


def _mixed_bag(path: Path, n: int) -> None:
    """A rosbag2 bag (rosbags' writer) of three interleaved topics: ``/imu`` (fixed layout, its
    receive times out of row order in places), ``/imu_b`` (fixed size, its frame id changes to
    another of the same length two thirds in: one size, not one layout) and ``/chatter``
    (strings of varying length)."""
    from rosbags.rosbag2 import Writer
    from rosbags.typesys import Stores, get_typestore

    store = get_typestore(Stores.ROS2_HUMBLE)
    imu_t = store.types["sensor_msgs/msg/Imu"]
    hdr_t = store.types["std_msgs/msg/Header"]
    time_t = store.types["builtin_interfaces/msg/Time"]
    quat_t = store.types["geometry_msgs/msg/Quaternion"]
    vec_t = store.types["geometry_msgs/msg/Vector3"]
    str_t = store.types["std_msgs/msg/String"]
    rng = np.random.default_rng(3)
    with Writer(path, version=9) as w:
        imu = w.add_connection("/imu", "sensor_msgs/msg/Imu", typestore=store)
        imu_b = w.add_connection("/imu_b", "sensor_msgs/msg/Imu", typestore=store)
        chat = w.add_connection("/chatter", "std_msgs/msg/String", typestore=store)
        for i in range(n):
            t = 1_700_000_000_000_000_000 + i * 2_000_000
            late = 7_000_000 if i % 97 == 5 else 0  # /imu: received before the previous few
            for conn, frame in ((imu, "imu"), (imu_b, "ia" if i < 2 * n // 3 else "ib")):
                stamp = time_t(t // 10**9, t % 10**9) if conn is imu_b else time_t(0, 0)
                msg = imu_t(
                    hdr_t(stamp, frame),
                    quat_t(0.0, 0.0, float(i), 1.0),
                    rng.normal(size=9),
                    vec_t(float(i), 2.0 * i, 3.0),
                    np.zeros(9),
                    vec_t(-float(i), 0.0, 9.81),
                    np.full(9, 0.5),
                )
                at = t + 1000 - (late if conn is imu else 0)
                w.write(conn, at, store.serialize_cdr(msg, "sensor_msgs/msg/Imu"))
            if i % 3 == 0:
                text = "x" * int(rng.integers(0, 40))
                w.write(chat, t + 2000, store.serialize_cdr(str_t(text), "std_msgs/msg/String"))


def test_ros2_spans_unsorted_and_mixed_topics_equal_general(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The page reader's per-topic split (a counting sort, the time sort skipped where the
    receive times are in order) and the fill of every sink in one walk over the file, span by
    span, give what the general path and the sqlite3 scan give: a topic with receive times out
    of row order, one whose constant bytes change after many spans were decoded into columns,
    and one of varying size."""
    import sqlite3

    from cubelog.parsers import cdr_columns, ros2, ros2_pages, ros2_split

    p = tmp_path / "bag"
    n = 3000
    _mixed_bag(p, n)
    monkeypatch.setattr(ros2_split, "_FILL_SPAN", 1 << 16)  # many spans in a small file
    calls: dict[int, int] = {}
    add_at = cdr_columns.ColumnSink.add_at

    def counting(self: Any, data: np.ndarray, pos: np.ndarray, t: np.ndarray) -> bool:
        calls[id(self)] = calls.get(id(self), 0) + 1
        return bool(add_at(self, data, pos, t))

    monkeypatch.setattr(cdr_columns.ColumnSink, "add_at", counting)
    fast, slow, sunk = _both(p, _general_ros2, monkeypatch)
    _assert_same(fast, slow)
    assert sorted(calls.values())[-1] >= 8  # /imu_b was decoded in many spans
    assert sunk >= n  # /imu (and /imu_b before its change) went straight into columns
    imu = fast.topics["/imu"]
    order = np.argsort(imu.time_ns, kind="stable")
    assert "/imu" in fast.damage.unsorted_topics or np.array_equal(order, np.arange(n))
    assert len(imu) == n and len(fast.topics["/imu_b"]) == n
    assert fast.topics["/imu_b"].frame_id == ""  # two frame ids: no constant one
    assert len(fast.topics["/chatter"]) == len(range(0, n, 3))
    with monkeypatch.context() as m:
        m.setattr(ros2, "_fast_rows", lambda path, con: None)
        scan = read_log(p)
    _assert_same(fast, scan)
    # the counting split equals the sort it replaces, on the rows of this file
    db = next(p.glob("*.db3"))
    con = sqlite3.connect(db.resolve().as_uri() + "?mode=ro&immutable=1", uri=True)
    try:
        got = ros2_pages.fast_rows(db, con)
    finally:
        con.close()
    assert got is not None
    tids, times, dpos, dlen, _raw = got
    assert not np.all(np.diff(times[tids == tids[0]]) >= 0)  # rows out of time order
    dense = ros2_split._groups(tids, times, dpos, dlen)
    monkeypatch.setattr(ros2_split, "_DENSE_IDS", 1)
    sort = ros2_split._groups(tids, times, dpos, dlen)
    assert [g[0] for g in dense] == [g[0] for g in sort] == sorted(set(tids.tolist()))
    for a, b in zip(dense, sort, strict=True):
        assert a[4] == b[4]
        for x, y in zip(a[1:4], b[1:4], strict=True):
            assert np.array_equal(x, y)


def _imu_fields(i: int, n: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Message ``i``'s three covariances: one entry changes late (0.25 up to message 0.8 n,
    then ``i``), one turns into -0.0 (equal to 0.0 as a number, not as bytes) from 0.5 n, one
    is 0.5 in every message, the rest stay 0."""
    c_orient = np.zeros(9)
    c_orient[0] = float(i) if i >= 0.8 * n else 0.25  # not 0: fresh pages are zeros
    c_gyro = np.zeros(9)
    if i >= 0.5 * n:
        c_gyro[4] = -0.0
    return c_orient, c_gyro, np.full(9, 0.5)


def _held_imu_log(path: Path, n: int, fmt: str) -> None:
    """An IMU topic with constant, late-changing and varying fields, by the format's own
    writer: rosbags (ROS 1 with small chunks, ROS 2), mcap_ros2 (chunks of ~12,700 messages,
    decoded in two halves)."""
    from rosbags.rosbag1 import Writer as Writer1
    from rosbags.rosbag2 import Writer as Writer2
    from rosbags.typesys import Stores, get_typestore

    store = get_typestore(Stores.ROS1_NOETIC if fmt == "ros1" else Stores.ROS2_HUMBLE)
    types = store.types
    imu_t, hdr_t, time_t = (
        types[k]
        for k in ("sensor_msgs/msg/Imu", "std_msgs/msg/Header", "builtin_interfaces/msg/Time")
    )
    quat_t, vec_t = types["geometry_msgs/msg/Quaternion"], types["geometry_msgs/msg/Vector3"]

    def message(i: int, t: int) -> Any:
        stamp = time_t(t // 10**9, t % 10**9)
        header = hdr_t(i, stamp, "imu") if fmt == "ros1" else hdr_t(stamp, "imu")
        c_orient, c_gyro, c_acc = _imu_fields(i, n)
        return imu_t(
            header,
            quat_t(0.0, 0.0, 0.0, 1.0),
            c_orient,
            vec_t(float(i), 2.0 * i, 3.0),
            c_gyro,
            vec_t(-float(i), 0.0, 9.81),
            c_acc,
        )

    times = [1_700_000_000_000_000_000 + i * 2_000_000 for i in range(n)]
    if fmt == "mcap":
        from mcap_ros2.writer import Writer

        msgdef = store.generate_msgdef("sensor_msgs/msg/Imu", ros_version=2)[0]
        with path.open("wb") as f:
            w = Writer(f, chunk_size=4 << 20)
            schema = w.register_msgdef("sensor_msgs/msg/Imu", msgdef)
            for i, t in enumerate(times):
                m = message(i, t)
                d = {
                    "header": {
                        "stamp": {"sec": t // 10**9, "nanosec": t % 10**9},
                        "frame_id": "imu",
                    },
                    "orientation": {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0},
                    "orientation_covariance": m.orientation_covariance.tolist(),
                    "angular_velocity": {"x": float(i), "y": 2.0 * i, "z": 3.0},
                    "angular_velocity_covariance": m.angular_velocity_covariance.tolist(),
                    "linear_acceleration": {"x": -float(i), "y": 0.0, "z": 9.81},
                    "linear_acceleration_covariance": m.linear_acceleration_covariance.tolist(),
                }
                w.write_message("/imu", schema, d, log_time=t, publish_time=t)
            w.finish()
        return
    w: Any = Writer1(path) if fmt == "ros1" else Writer2(path, version=9)
    if fmt == "ros1":
        w.chunk_threshold = 64 * 1024
    ser = store.serialize_ros1 if fmt == "ros1" else store.serialize_cdr
    with w:
        conn = w.add_connection("/imu", "sensor_msgs/msg/Imu", typestore=store)
        for i, t in enumerate(times):
            w.write(conn, t, ser(message(i, t), "sensor_msgs/msg/Imu"))


@pytest.mark.parametrize("fmt", ["mcap", "ros2", "ros1"])
def test_fields_held_as_constant_equal_general(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, fmt: str
) -> None:
    """The sinks hold a field that has had the first message's value so far as constant (not
    copied), copy one that changes (late in the file, in another chunk or half than the first
    batch; or only in its bytes: -0.0), and write a column still constant when it is first
    used: every column equals the general path's, bit for bit."""
    general = {"mcap": _general_mcap, "ros2": _general_ros2, "ros1": _general_ros1}[fmt]
    n = 40_000
    p = tmp_path / {"mcap": "imu.mcap", "ros2": "imu", "ros1": "imu.bag"}[fmt]
    _held_imu_log(p, n, fmt)
    if fmt == "mcap":
        calls = _counting_pairs(monkeypatch)
    fast, slow, sunk = _both(p, general, monkeypatch)
    assert sunk == n
    if fmt == "mcap":
        assert calls[0] >= 2  # chunks decoded in two halves
    cols = fast.topics["/imu"].columns
    held = set(getattr(cols, "_constant", {}))
    assert {"angular_velocity_covariance[0]", "linear_acceleration_covariance[0]"} <= held
    assert not held & {"orientation_covariance[0]", "angular_velocity_covariance[4]"}
    assert "angular_velocity.x" not in held
    _assert_same(fast, slow)
    got = cols["orientation_covariance[0]"]
    want = np.where(np.arange(n) >= 0.8 * n, np.arange(n, dtype=np.float64), 0.25)
    assert np.array_equal(got, want)
    signs = np.signbit(cols["angular_velocity_covariance[4]"])
    assert np.array_equal(signs, np.arange(n) >= 0.5 * n)
    assert np.array_equal(cols["linear_acceleration_covariance[8]"], np.full(n, 0.5))


def test_a_field_held_as_constant_keeps_its_bytes() -> None:
    """A column written from the constant it was held as has the template's bytes, not its
    value converted back: a bool byte of 2 (an odd writer, damage) stays 2, as the copying
    path keeps it, in the rows filled before and after another field changes."""
    from rosbags.typesys import Stores, get_typestore

    from cubelog.parsers.cdr_columns import start_sink

    store = get_typestore(Stores.ROS2_HUMBLE)
    roi = store.types["sensor_msgs/msg/RegionOfInterest"]
    n = 500
    msgs = [
        bytearray(store.serialize_cdr(roi(1, 2, 3, 4 + (i >= 300), True), roi.__msgtype__))
        for i in range(n)
    ]
    size = len(msgs[0])
    for m in msgs:
        m[size - 1] = 2  # do_rectify, the last byte
    data = np.frombuffer(b"".join(msgs), dtype=np.uint8)
    sink = start_sink(store, roi.__msgtype__, bytes(msgs[0]), n)
    assert sink is not None
    pos = np.arange(n, dtype=np.int64) * size
    assert sink.add_at(data, pos[:100], np.arange(100))
    assert sink.add_at(data, pos[100:], np.arange(100, n))  # width changes at 300: stored
    cols = sink.columns()
    assert "do_rectify" in getattr(cols, "held", ())
    assert np.array_equal(cols["width"], 4 + (np.arange(n) >= 300))
    assert np.array_equal(np.asarray(cols["do_rectify"]).view(np.uint8), np.full(n, 2))

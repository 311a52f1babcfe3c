"""ROS 2 bags: the real sample bags, the writer (checked with rosbags) and fuzzing the db3."""

from __future__ import annotations

import re
import shutil
import sqlite3
import tempfile
from pathlib import Path

import numpy as np
import pytest
from helpers import FUZZ_EXAMPLES, mutations, read_survives
from hypothesis import HealthCheck, given, settings

from cubelog import schema
from cubelog.errors import LogFormatError
from cubelog.parsers import detect_format, read_log, ros2
from cubelog.parsers.base import LogMeta
from cubelog.table import Topic

SHARED = Path(__file__).resolve().parents[2] / "shared"
REAL = SHARED / "data" / "real"
SOURCES = REAL / "SOURCES.md"


def inventory(prefix: str) -> dict[str, dict[str, tuple[str, int]]]:
    """``topic -> (type, count)`` per file, from the appendix of SOURCES.md."""
    out: dict[str, dict[str, tuple[str, int]]] = {}
    current: dict[str, tuple[str, int]] | None = None
    for line in SOURCES.read_text().splitlines():
        m = re.match(rf"^{prefix} (\S+?)(:| \(raw sqlite\):)", line)
        if m:
            current = out.setdefault(m.group(1), {})
            continue
        m = re.match(r"^   (/\S+) \[(\S+)\] (\d+)$", line)
        if m and current is not None:
            current[m.group(1)] = (m.group(2), int(m.group(3)))
        elif not line.startswith("   "):
            current = None
    return out


INVENTORY = inventory("ROS2")


def test_inventory_parsed() -> None:
    assert set(INVENTORY) == {"ros2/rosbag2_test", "ros2/tf_example", "ros2/talker"}
    assert INVENTORY["ros2/talker"]["/topic"] == ("std_msgs/msg/String", 10)


@pytest.mark.parametrize("rel", sorted(INVENTORY))
def test_real_bags_topics_and_counts(rel: str) -> None:
    path = REAL / rel
    assert detect_format(path) == "ros2"
    log = read_log(path)
    assert log.format == "ros2"
    got = {n: (t.type, len(t)) for n, t in log.topics.items()}
    assert got == INVENTORY[rel]
    assert not log.undecoded
    assert log.meta.start_ns is not None and log.meta.start_ns > 1.5e18


def test_talker_yields_20_and_warns() -> None:
    log = read_log(REAL / "ros2/talker")
    assert sum(len(t) for t in log.topics.values()) == 20
    assert any("metadata.yaml disagrees" in w for w in log.damage.warnings)
    rosout = log.topics["/rosout"]
    assert rosout.static["name"] == "minimal_publisher"
    # rosbags itself yields nothing on this bag (why we read the db3 directly)
    from rosbags.highlevel import AnyReader
    from rosbags.typesys import Stores, get_typestore

    with AnyReader(
        [REAL / "ros2/talker"], default_typestore=get_typestore(Stores.ROS2_HUMBLE)
    ) as r:
        assert sum(1 for _ in r.messages()) == 0


def test_lone_db3(tmp_path: Path) -> None:
    p = tmp_path / "talker.db3"
    shutil.copy(REAL / "ros2/talker/talker.db3", p)
    assert detect_format(p) == "ros2"
    log = read_log(p)
    assert sum(len(t) for t in log.topics.values()) == 20
    assert log.damage.ok
    other = tmp_path / "other.db3"
    con = sqlite3.connect(other)
    con.execute("CREATE TABLE x(a)")
    con.commit()
    con.close()
    assert not ros2.detect(other, other.read_bytes()[:64])


def test_values_match_rosbags() -> None:
    from rosbags.highlevel import AnyReader
    from rosbags.typesys import Stores, get_typestore

    path = REAL / "ros2/rosbag2_test"
    log = read_log(path)
    imu = log.topics["/imu"]
    assert imu.frame_id == "hello_world"
    wx, stamps = [], []
    with AnyReader([path], default_typestore=get_typestore(Stores.ROS2_HUMBLE)) as r:
        conns = [c for c in r.connections if c.topic == "/imu"]
        for c, _t, raw in r.messages(connections=conns):
            m = r.deserialize(raw, c.msgtype)
            wx.append(m.angular_velocity.x)
            stamps.append(m.header.stamp.sec * 10**9 + m.header.stamp.nanosec)
    order = np.argsort(stamps, kind="stable")
    np.testing.assert_array_equal(imu.columns["angular_velocity.x"], np.array(wx)[order])
    np.testing.assert_array_equal(imu.time_ns, np.array(stamps)[order])
    bat = log.topics["/battery"]
    assert bat.static["location"] == "noth_pole"
    tf = read_log(REAL / "ros2/tf_example").topics["/tf"]
    assert "transforms[0].transform.translation.x" in tf.columns


@pytest.mark.parametrize("rel", sorted(INVENTORY))
def test_page_reader_matches_sqlite(rel: str, monkeypatch: pytest.MonkeyPatch) -> None:
    """The direct page reader and the sqlite3 scan give the same topics."""
    db = next((REAL / rel).glob("*.db3"))
    con = sqlite3.connect(ros2._uri(db), uri=True)
    assert ros2._fast_rows(db, con) is not None  # the real bags take the fast path
    con.close()
    fast = read_log(REAL / rel)
    monkeypatch.setattr(ros2, "_fast_rows", lambda path, con: None)
    slow = read_log(REAL / rel)
    assert set(fast.topics) == set(slow.topics)
    for name, t in fast.topics.items():
        s = slow.topics[name]
        np.testing.assert_array_equal(t.time_ns, s.time_ns)
        assert set(t.columns) == set(s.columns)
        for k, v in t.columns.items():
            np.testing.assert_array_equal(v, s.columns[k])
        assert t.static == s.static and t.frame_id == s.frame_id


def test_unknown_type_is_undecoded(tmp_path: Path) -> None:
    bag = tmp_path / "bag"
    shutil.copytree(REAL / "ros2/rosbag2_test", bag)
    db = bag / "rosbag2_test_0.db3"
    db.chmod(0o644)
    con = sqlite3.connect(db)
    con.execute("UPDATE topics SET type = 'foo_msgs/msg/Bar' WHERE name = '/battery'")
    con.commit()
    con.close()
    log = read_log(bag)
    assert log.undecoded["/battery"] == ("foo_msgs/msg/Bar", 1565)
    assert any("unknown message type foo_msgs/msg/Bar" in w for w in log.damage.warnings)
    assert len(log.topics["/imu"]) == 1565


def test_topic_filter() -> None:
    with ros2.Reader(REAL / "ros2/rosbag2_test") as r:
        log = r.read(topics=["/imu"])
    assert set(log.topics) == {"/imu"}
    assert log.undecoded["/pose"] == ("geometry_msgs/msg/PoseStamped", 1565)


# ---------------------------------------------------------------- writer


def schema_topics(rng: np.random.Generator, n: int = 200) -> list[Topic]:
    """Random topics in the cubelog schema."""
    out = []
    t0 = 1_700_000_000_000_000_000
    for spec in schema.TOPICS:
        m = int(rng.integers(1, n))
        t = t0 + np.cumsum(rng.integers(1, 5_000_000, m))
        cols = {f: rng.normal(size=m) * 10.0 ** rng.integers(-6, 6) for f in spec.fields}
        static = (
            {"name": list(schema.JOINT_NAMES[spec.name])} if spec.name in schema.JOINT_NAMES else {}
        )
        out.append(Topic(spec.name, spec.type, t.astype(np.int64), cols, spec.frame_id, {}, static))
    return out


def assert_same(back: dict[str, Topic], topics: list[Topic]) -> None:
    for t in topics:
        b = back[t.name]
        assert b.type == t.type and b.frame_id == t.frame_id
        np.testing.assert_array_equal(b.time_ns, t.time_ns)
        for k, v in t.columns.items():
            assert b.columns[k].dtype == np.float64
            np.testing.assert_array_equal(b.columns[k], v)
        for k, v in t.static.items():
            assert b.static[k] == v


def test_writer_round_trip(tmp_path: Path) -> None:
    from rosbags.highlevel import AnyReader
    from rosbags.typesys import Stores, get_typestore

    rng = np.random.default_rng(5)
    topics = schema_topics(rng)
    meta = LogMeta(
        metadata={"cubelog.vehicle": {"toml": "[vehicle]\nmass = 2.5\n"}},
        params={"KP": 0.125},
    )
    path = tmp_path / "bag"
    ros2.write(path, topics, meta)
    with pytest.raises(FileExistsError):
        ros2.write(path, topics, meta)
    assert detect_format(path) == "ros2"
    # rosbags reads the bag and deserialises every message
    n = 0
    with AnyReader([path], default_typestore=get_typestore(Stores.ROS2_HUMBLE)) as r:
        for c, ts, raw in r.messages():
            m = r.deserialize(raw, c.msgtype)
            assert m.header.stamp.sec * 10**9 + m.header.stamp.nanosec == ts
            n += 1
    assert n == sum(len(t) for t in topics)
    log = read_log(path)
    assert log.damage.ok, log.damage.warnings
    assert log.meta.metadata["cubelog.vehicle"] == meta.metadata["cubelog.vehicle"]
    assert log.meta.params == meta.params
    assert_same(log.topics, topics)
    imu = log.topics["/imu"]
    assert np.all(imu.columns["orientation.w"] == 0)  # fields not given are zero


def _bag_contents(path: Path) -> tuple[list[object], bytes]:
    """Every row of every table and the schema SQL of a bag's db3, and its metadata.yaml."""
    (db,) = path.glob("*.db3")
    con = sqlite3.connect(db)
    rows: list[object] = list(con.execute("SELECT type, name, sql FROM sqlite_master ORDER BY 2"))
    for (table,) in con.execute("SELECT name FROM sqlite_master WHERE type = 'table' ORDER BY 1"):
        rows += [table, *con.execute(f"SELECT * FROM {table} ORDER BY rowid")]
    con.close()
    return rows, (path / "metadata.yaml").read_bytes()


def test_bulk_insert_writes_the_per_message_bag(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """All messages go to SQLite in one executemany: the same rows in the same order (ids,
    topic ids, times, bytes), the same tables and the same metadata.yaml (counts, start,
    duration) as rosbags' per-message Writer.write."""
    from cubelog.parsers import ros2_write

    rng = np.random.default_rng(11)
    topics = schema_topics(rng, n=400)
    empty = topics[2]  # a topic without messages: a connection, no rows
    cols = {k: v[:0] for k, v in empty.columns.items()}
    topics[2] = Topic(empty.name, empty.type, empty.time_ns[:0], cols, empty.frame_id)
    meta = LogMeta(metadata={"cubelog.scenario": {"toml": "x = 1\n"}}, params={"KP": 0.5})
    taken: list[bool] = []
    bulk_cursor = ros2_write._bulk_cursor

    def spy(writer: object) -> object:
        cursor = bulk_cursor(writer)
        taken.append(cursor is not None)
        return cursor

    monkeypatch.setattr(ros2_write, "_bulk_cursor", spy)
    ros2.write(tmp_path / "bulk" / "bag", topics, meta)  # one name: the db3's is in the metadata
    assert taken == [True]  # this rosbags is the one the bulk path knows
    monkeypatch.setattr(ros2_write, "_bulk_cursor", lambda _writer: None)
    ros2.write(tmp_path / "each" / "bag", topics, meta)
    bulk, each = _bag_contents(tmp_path / "bulk" / "bag"), _bag_contents(tmp_path / "each" / "bag")
    assert sum(isinstance(r, tuple) and len(r) == 4 for r in bulk[0]) == sum(map(len, topics))
    assert bulk == each


def test_multi_file_bag(tmp_path: Path) -> None:
    rng = np.random.default_rng(9)
    topics = schema_topics(rng, 50)[:3]
    half = [
        [
            Topic(
                t.name, t.type, t.time_ns[sl], {k: v[sl] for k, v in t.columns.items()}, t.frame_id
            )
            for t in topics
        ]
        for sl in (slice(0, 20), slice(20, None))
    ]
    ros2.write(tmp_path / "a", half[0])
    ros2.write(tmp_path / "b", half[1])
    bag = tmp_path / "bag"
    bag.mkdir()
    shutil.copy(tmp_path / "a" / "a.db3", bag / "bag_0.db3")
    shutil.copy(tmp_path / "b" / "b.db3", bag / "bag_1.db3")
    text = (tmp_path / "a" / "metadata.yaml").read_text()
    text = re.sub(
        r"relative_file_paths:\n(  - .*\n)+",
        "relative_file_paths:\n  - bag_0.db3\n  - bag_1.db3\n",
        text,
    )
    (bag / "metadata.yaml").write_text(text)
    log = read_log(bag)
    for t in topics:
        assert len(log.topics[t.name]) == len(t)
        np.testing.assert_array_equal(log.topics[t.name].time_ns, t.time_ns)


def test_mcap_storage_delegates(tmp_path: Path) -> None:
    pytest.importorskip("cubelog.parsers.mcap")
    from rosbags.rosbag2 import StoragePlugin, Writer
    from rosbags.typesys import Stores, get_typestore

    store = get_typestore(Stores.ROS2_HUMBLE)
    topics = schema_topics(np.random.default_rng(2), 30)[:2]
    path = tmp_path / "mbag"
    with Writer(path, version=9, storage_plugin=StoragePlugin.MCAP) as w:
        for t in topics:
            c = w.add_connection(t.name, t.type, typestore=store)
            for raw, ts in zip(ros2.serialize_topic(store, t), t.time_ns.tolist(), strict=True):
                w.write(c, ts, raw)
    mcaps = list(path.glob("*.mcap"))
    assert mcaps and detect_format(mcaps[0]) == "ros2"
    log = read_log(path)
    assert log.format == "ros2"
    assert_same(log.topics, topics)


# ---------------------------------------------------------------- fuzz


def _small_db3() -> bytes:
    topics = schema_topics(np.random.default_rng(4), 6)[:5]
    with tempfile.TemporaryDirectory() as d:
        ros2.write(Path(d) / "s", topics)
        return (Path(d) / "s" / "s.db3").read_bytes()


SMALL = _small_db3()
TALKER = (REAL / "ros2/talker/talker.db3").read_bytes()


MUTATED = mutations([SMALL, TALKER], 4096)


@settings(max_examples=FUZZ_EXAMPLES, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(data=MUTATED)
def test_fuzz_db3_only_logformaterror(
    tmp_path_factory: pytest.TempPathFactory, data: bytes
) -> None:
    read_survives(ros2.Reader, tmp_path_factory.getbasetemp() / "fuzz.db3", data)


# ---------------------------------------------------------------- recovery from pages


def _sqlite_rows(db: Path) -> tuple[dict[int, tuple[int, int, bytes]], dict[int, tuple[str, str]]]:
    con = sqlite3.connect(db)
    msgs = {r[0]: (r[1], r[2], r[3]) for r in con.execute("SELECT * FROM messages")}
    topics = {r[0]: (r[1], r[2]) for r in con.execute("SELECT id, name, type FROM topics")}
    con.close()
    return msgs, topics


def _written_bag(folder: Path) -> Path:
    rng = np.random.default_rng(2)
    path = folder / "bag"
    ros2.write(path, schema_topics(rng, n=3000))
    return path


@pytest.mark.parametrize("rel", [*sorted(INVENTORY), "written"])
def test_page_recovery_finds_every_row_sqlite_reads(rel: str, tmp_path: Path) -> None:
    """On an intact db3 the page scan (an independent reading of SQLite's file format, with
    overflow chains) finds exactly SQLite's message and topic rows."""
    from cubelog.parsers.ros2_recover import recover

    bag = _written_bag(tmp_path) if rel == "written" else REAL / rel
    (db,) = bag.glob("*.db3")
    msgs, topics = _sqlite_rows(db)
    found = recover(db)
    assert found.messages == msgs
    assert {k: v[:2] for k, v in found.topics.items()} == topics
    assert found.bad_pages == 0


def _damaged_copy(
    bag: Path, out: Path, cut: float | None = None, zero_at: float | None = None
) -> Path:
    shutil.copytree(bag, out)
    (db,) = out.glob("*.db3")
    data = bytearray(db.read_bytes())
    if cut is not None:
        data = data[: int(len(data) * cut)] if cut < 1 else data[:-1]
    if zero_at is not None:
        at = int(len(data) * zero_at)
        data[at : at + 4096] = bytes(4096)
    db.chmod(0o644)
    db.write_bytes(bytes(data))
    return out


def _subset_of(part: dict[str, Topic], whole: dict[str, Topic]) -> int:
    """Every message of ``part`` is one of ``whole`` (same time, same values); their number."""
    n = 0
    for name, t in part.items():
        w = whole[name]
        rows = np.searchsorted(w.time_ns, t.time_ns)
        assert np.all(rows < len(w)) and np.array_equal(w.time_ns[rows], t.time_ns), name
        for k, col in t.columns.items():
            np.testing.assert_array_equal(col, w.columns[k][rows], err_msg=f"{name} {k}")
        n += len(t)
    return n


@pytest.mark.parametrize("cut", [0.5, 0.9])
@pytest.mark.parametrize("rel", ["ros2/rosbag2_test", "written"])
def test_a_cut_db3_yields_the_rows_left_with_a_warning(
    rel: str, cut: float, tmp_path: Path
) -> None:
    """SQLite refuses a db3 cut short (even its schema); the reader recovers the rows of the
    pages left, says so, and every value it returns is the intact file's."""
    bag = _written_bag(tmp_path) if rel == "written" else REAL / rel
    whole = read_log(bag)
    cut_bag = _damaged_copy(bag, tmp_path / "cut", cut=cut)
    (db,) = cut_bag.glob("*.db3")
    with pytest.raises(sqlite3.DatabaseError):
        sqlite3.connect(db).execute("SELECT count(*) FROM messages").fetchone()
    log = read_log(cut_bag)
    assert any("recovered from its" in w for w in log.damage.warnings), log.damage.warnings
    assert any("metadata.yaml disagrees" in w for w in log.damage.warnings)
    n = _subset_of(log.topics, whole.topics)
    total = sum(len(t) for t in whole.topics.values())
    assert n >= (cut - 0.1) * total, (n, total)  # the rows of the pages left, nearly all
    assert n < total


def test_a_zeroed_page_loses_only_its_rows(tmp_path: Path) -> None:
    """A page overwritten inside the messages table: SQLite reads the schema but not the
    table; the rows of the other pages come back (every value the intact file's)."""
    bag = _written_bag(tmp_path)
    whole = read_log(bag)
    damaged = _damaged_copy(bag, tmp_path / "zeroed", zero_at=0.4)
    log = read_log(damaged)
    assert any("read from its pages" in w for w in log.damage.warnings), log.damage.warnings
    for name in ("/imu", "/truth/com"):  # a read of some topics gets the same rows of them
        some = read_log(damaged, topics=[name]).topics[name]
        np.testing.assert_array_equal(some.time_ns, log.topics[name].time_ns)
    n = _subset_of(log.topics, whole.topics)
    total = sum(len(t) for t in whole.topics.values())
    (db,) = bag.glob("*.db3")
    per_page = total / (db.stat().st_size / 4096)
    assert 0 < total - n <= 2.5 * per_page, (n, total, per_page)  # the 4 KiB spans two pages


def test_an_overwritten_header_still_yields_every_row(tmp_path: Path) -> None:
    """The db3's first bytes (SQLite's magic, its page size) overwritten: SQLite refuses the
    file; its pages still hold every row, and they come back with a warning."""
    bag = REAL / "ros2/rosbag2_test"
    whole = read_log(bag)
    damaged = _damaged_copy(bag, tmp_path / "hdr")
    (db,) = damaged.glob("*.db3")
    data = bytearray(db.read_bytes())
    data[8:72] = bytes(64)
    db.write_bytes(bytes(data))
    log = read_log(damaged)
    assert any("not an SQLite database" in w and "recovered" in w for w in log.damage.warnings)
    assert _subset_of(log.topics, whole.topics) == sum(len(t) for t in whole.topics.values())


def test_a_db3_without_rows_is_still_refused(tmp_path: Path) -> None:
    """A file in a bag folder that is not a database at all: one error, as before."""
    bag = _damaged_copy(REAL / "ros2/talker", tmp_path / "junk")
    (db,) = bag.glob("*.db3")
    db.write_bytes(bytes(range(256)) * 64)
    with pytest.raises(LogFormatError, match="not an SQLite database"):
        read_log(bag)

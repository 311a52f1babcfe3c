"""MCAP writer and reader: against the mcap library, mcap_ros2, the real files, and damage."""

from __future__ import annotations

import contextlib
import json
import struct
import subprocess
import sys
import tempfile
import time
import zlib
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from helpers import FUZZ_EXAMPLES, assert_prefix_of
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from mcap.reader import NonSeekingReader, make_reader
from mcap.records import Chunk, ChunkIndex, Footer, MessageIndex
from mcap.stream_reader import StreamReader, breakup_chunk
from mcap.writer import CompressionType, IndexType, Writer
from mcap_ros2.decoder import DecoderFactory
from rosbags.typesys import Stores, get_typestore

from cubelog import schema
from cubelog.errors import LogFormatError
from cubelog.parsers import detect_format, read_log
from cubelog.parsers import mcap as cmcap
from cubelog.parsers.base import LogMeta
from cubelog.table import Topic

SHARED = Path(__file__).resolve().parents[2] / "shared"
REAL = SHARED / "data" / "real" / "mcap"
T0 = 1_700_000_000_000_000_000
META = {"cubelog.vehicle": {"toml": "mass = 1.5\n"}, "cubelog.scenario": {"toml": "x = 'ü'"}}


def schema_topics(n: int, seed: int = 0) -> list[Topic]:
    """Every topic of the cubelog schema, n messages each, random values, interleaved times."""
    rng = np.random.default_rng(seed)
    out = []
    for i, spec in enumerate(schema.TOPICS):
        step = 1_000_000 * (1 + i % 3)
        t = T0 + np.arange(n, dtype=np.int64) * step + int(rng.integers(0, 500_000))
        cols = {f: rng.standard_normal(n) for f in spec.fields}
        static: dict[str, object] = {}
        if spec.name in schema.JOINT_NAMES:
            static["name"] = list(schema.JOINT_NAMES[spec.name])
        out.append(Topic(spec.name, spec.type, t, cols, spec.frame_id, {}, static))
    return out


def _get(obj: Any, path: str) -> Any:
    for part in path.split("."):
        if part.endswith("]"):
            name, idx = part[:-1].split("[")
            obj = getattr(obj, name)[int(idx)]
        else:
            obj = getattr(obj, part)
    return obj


@pytest.fixture(scope="module")
def written(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, list[Topic]]:
    topics = schema_topics(400)
    path = tmp_path_factory.mktemp("mcap") / "schema.mcap"
    cmcap.write(path, topics, LogMeta(metadata=META), chunk_size=32 * 1024)
    return path, topics


# --------------------------------------------------------------------------------------------
# writer


def test_written_file_reads_back_with_mcap_ros2(written: tuple[Path, list[Topic]]) -> None:
    path, topics = written
    by_name = {t.name: t for t in topics}
    seen: dict[str, int] = {t.name: 0 for t in topics}
    last = 0
    with path.open("rb") as f:
        reader = make_reader(f, validate_crcs=True, decoder_factories=[DecoderFactory()])
        assert reader.get_header().profile == "ros2"
        summary = reader.get_summary()
        assert summary is not None
        assert summary.statistics.message_count == 400 * len(topics)
        assert len(summary.chunk_indexes) > 5
        assert {s.encoding for s in summary.schemas.values()} == {"ros2msg"}
        assert {c.message_encoding for c in summary.channels.values()} == {"cdr"}
        assert {m.name: m.metadata for m in reader.iter_metadata()} == META
        for _schema, channel, message, decoded in reader.iter_decoded_messages(
            log_time_order=False
        ):
            topic = by_name[channel.topic]
            i = seen[channel.topic]
            seen[channel.topic] += 1
            assert message.log_time >= last  # interleaved in log-time order
            last = message.log_time
            assert message.log_time == message.publish_time == topic.time_ns[i]
            stamp = decoded.header.stamp
            assert stamp.sec * 10**9 + stamp.nanosec == topic.time_ns[i]
            assert decoded.header.frame_id == topic.frame_id
            for name, col in topic.columns.items():
                assert _get(decoded, name) == col[i], (channel.topic, name)
            if topic.type == "sensor_msgs/msg/JointState":
                assert list(decoded.name) == topic.static["name"]
                used = {c.split("[")[0] for c in topic.columns}
                for seq in {"position", "velocity", "effort"} - used:
                    assert len(getattr(decoded, seq)) == 0
    assert seen == {t.name: 400 for t in topics}


def test_rows_out_of_time_order_are_written_in_time_order(tmp_path: Path) -> None:
    """Rows whose times are not sorted go to the file in log-time order, each message with its
    own row's time and values and its row number as sequence (read by the mcap library)."""
    rng = np.random.default_rng(7)
    topics = []
    for i, t in enumerate(schema_topics(300, seed=7)):
        perm = rng.permutation(len(t)) if i < 3 else np.arange(len(t))
        cols = {k: np.asarray(v)[perm] for k, v in t.columns.items()}
        topics.append(Topic(t.name, t.type, t.time_ns[perm], cols, t.frame_id, {}, t.static))
    path = tmp_path / "shuffled.mcap"
    cmcap.write(path, topics, LogMeta(), chunk_size=8 * 1024)
    by_name = {t.name: t for t in topics}
    seen: dict[str, list[int]] = {t.name: [] for t in topics}
    last = 0
    with path.open("rb") as f:
        reader = make_reader(f, validate_crcs=True, decoder_factories=[DecoderFactory()])
        for _schema, channel, message, decoded in reader.iter_decoded_messages(
            log_time_order=False
        ):
            topic = by_name[channel.topic]
            i = message.sequence
            seen[channel.topic].append(i)
            assert message.log_time >= last
            last = message.log_time
            assert message.log_time == topic.time_ns[i]
            for name, col in topic.columns.items():
                assert _get(decoded, name) == col[i], (channel.topic, name)
    for t in topics:
        assert sorted(seen[t.name]) == list(range(len(t)))
    assert seen[topics[0].name] != list(range(len(topics[0])))  # the shuffle took


def test_written_file_is_deterministic(tmp_path: Path) -> None:
    topics = schema_topics(150, seed=3)
    a, b = tmp_path / "a.mcap", tmp_path / "b.mcap"
    cmcap.write(a, topics, LogMeta(metadata=META))
    time.sleep(0.01)
    cmcap.write(b, schema_topics(150, seed=3), LogMeta(metadata=dict(META)))
    assert a.read_bytes() == b.read_bytes()
    for comp in ("lz4", "none"):
        c = tmp_path / f"{comp}.mcap"
        cmcap.write(c, topics, LogMeta(), compression=comp)
        log = read_log(c)
        np.testing.assert_array_equal(log.topics["/imu"].time_ns, topics[0].time_ns)
    with pytest.raises(ValueError, match="compression"):
        cmcap.write(tmp_path / "x.mcap", topics, LogMeta(), compression="gzip")


def test_chunks_compressed_in_a_worker_write_the_same_bytes(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Chunks of PAIR_CHUNK and more are compressed (and CRC'd) in two worker threads while
    the next ones are laid out: the file is byte for byte the one written in one thread, and
    the mcap library reads every chunk of it with its CRC checked."""
    import threading

    from cubelog.parsers import mcap_write

    topics = schema_topics(8000, seed=5)
    where: list[str] = []
    pack = mcap_write._pack

    def spy(compress: Any, data: bytes) -> tuple[bytes, int]:
        where.append(threading.current_thread().name)
        return pack(compress, data)

    monkeypatch.setattr(mcap_write, "_pack", spy)
    two, one = tmp_path / "two.mcap", tmp_path / "one.mcap"
    cmcap.write(two, topics, LogMeta(metadata=META), chunk_size=mcap_write.PAIR_CHUNK)
    assert len(where) >= 4 and all(w.startswith("cubelog-mcap") for w in where), where
    assert len(set(where)) <= 2, where
    monkeypatch.setattr(mcap_write, "PAIR_CHUNK", 1 << 40)
    where.clear()
    cmcap.write(one, topics, LogMeta(metadata=META), chunk_size=512 * 1024)
    assert where and set(where) == {threading.current_thread().name}
    assert two.read_bytes() == one.read_bytes()
    with two.open("rb") as f:
        chunks = [
            r
            for r in StreamReader(f, emit_chunks=True, validate_crcs=True).records
            if isinstance(r, Chunk)
        ]
    assert len(chunks) == len(where)
    # each chunk's CRC checked by the mcap library (zlib), not by the crc32 that wrote it
    n = sum(len(breakup_chunk(c, validate_crc=True)) for c in chunks)
    assert n == sum(len(t) for t in topics)
    log = read_log(two)
    assert log.damage.ok, log.damage.warnings
    np.testing.assert_array_equal(log.topics["/imu"].time_ns, topics[0].time_ns)


def test_written_file_integrity(written: tuple[Path, list[Topic]]) -> None:
    """CRCs, chunk indexes and message indexes point where they should."""
    path, _ = written
    raw = path.read_bytes()
    # every record, CRCs checked (chunks and data section)
    with path.open("rb") as f:
        records = list(StreamReader(f, emit_chunks=True, validate_crcs=True).records)
    chunks = [r for r in records if isinstance(r, Chunk)]
    footer = next(r for r in records if isinstance(r, Footer))
    # summary CRC covers the summary section and the start of the footer
    foot_at = len(raw) - 8 - (1 + 8 + 20)
    crc = zlib.crc32(raw[footer.summary_start : foot_at + 1 + 8 + 16])
    assert crc == footer.summary_crc
    # each message index entry points at a message of its channel with its log time
    index_of: dict[int, list[MessageIndex]] = {}
    k = -1
    for r in records:
        if isinstance(r, Chunk):
            k += 1
        elif isinstance(r, MessageIndex):
            index_of.setdefault(k, []).append(r)
    total = 0
    for k, chunk in enumerate(chunks):
        data = (
            chunk.data
            if chunk.compression == ""
            else __import__("zstandard").decompress(chunk.data, chunk.uncompressed_size)
        )
        for mi in index_of[k]:
            for log_time, offset in mi.records:
                op, _length, cid, _seq, lt = struct.unpack_from("<BQHIQ", data, offset)
                assert (op, cid, lt) == (0x05, mi.channel_id, log_time)
                total += 1
    assert total == sum(len(breakup_chunk(c)) for c in chunks)
    # chunk indexes in the summary point at the chunks
    with path.open("rb") as f:
        summary = make_reader(f).get_summary()
    assert summary is not None
    for ci in summary.chunk_indexes:
        assert isinstance(ci, ChunkIndex)
        assert raw[ci.chunk_start_offset] == 0x06
        (length,) = struct.unpack_from("<Q", raw, ci.chunk_start_offset + 1)
        assert 9 + length == ci.chunk_length
        mi_start = ci.chunk_start_offset + ci.chunk_length
        assert min(ci.message_index_offsets.values()) == mi_start
    # a non-seeking read gets everything too
    with path.open("rb") as f:
        n = sum(1 for _ in NonSeekingReader(f, validate_crcs=True).iter_messages())
    assert n == summary.statistics.message_count


# --------------------------------------------------------------------------------------------
# reader on written files


def test_reader_round_trip(written: tuple[Path, list[Topic]]) -> None:
    path, topics = written
    assert cmcap.detect(path, path.read_bytes()[:64])
    assert detect_format(path) == "mcap"
    log = read_log(path)
    assert log.format == "mcap"
    assert log.damage.ok, log.damage.warnings
    assert log.meta.metadata == META
    assert log.meta.start_ns == min(int(t.time_ns[0]) for t in topics)
    assert list(log.topics) == [t.name for t in sorted(topics, key=lambda t: t.time_ns[0])]
    for topic in topics:
        got = log.topics[topic.name]
        assert got.type == topic.type and got.frame_id == topic.frame_id
        np.testing.assert_array_equal(got.time_ns, topic.time_ns)
        for name, col in topic.columns.items():
            assert got.columns[name].dtype == np.float64
            np.testing.assert_array_equal(got.columns[name], col, err_msg=name)
        if topic.type == "sensor_msgs/msg/JointState":
            assert got.static["name"] == topic.static["name"]
        assert "header.stamp.sec" not in got.columns


def test_reader_topics_filter_and_progress(written: tuple[Path, list[Topic]]) -> None:
    path, topics = written
    calls: list[tuple[int, int]] = []
    with cmcap.Reader(path) as reader:
        log = reader.read(
            topics=["/imu", "/esc/dither"], progress=lambda d, t: calls.append((d, t))
        )
    assert set(log.topics) == {"/imu", "/esc/dither"}
    assert log.undecoded["/truth/com"] == ("geometry_msgs/msg/PointStamped", 400)
    assert len(log.undecoded) == len(topics) - 2
    assert calls and calls[-1][0] <= calls[-1][1]


def test_reader_linear_and_unchunked_files(tmp_path: Path) -> None:
    """Files without a summary/index, and with top-level messages, via the library Writer."""
    ts = get_typestore(Stores.ROS2_HUMBLE)
    text = ts.generate_msgdef("geometry_msgs/msg/Vector3Stamped", ros_version=2)[0]
    msgtype = "geometry_msgs/msg/Vector3Stamped"
    configs = [
        (True, IndexType.NONE, False),  # chunks, no summary: linear read
        (False, IndexType.NONE, False),  # top-level messages
        (True, IndexType.ALL, True),  # the library's own message indexes
        (True, IndexType.CHUNK, True),  # chunk index but no message index: chunks walked
    ]
    for k, (chunking, index, summary) in enumerate(configs):
        path = tmp_path / f"lib_{k}.mcap"
        with path.open("wb") as f:
            w = Writer(
                f,
                chunk_size=400,
                use_chunking=chunking,
                index_types=index,
                use_summary_offsets=summary,
                use_statistics=summary,
                repeat_channels=summary,
                repeat_schemas=summary,
                compression=CompressionType.LZ4,
            )
            w.start(profile="ros2")
            sid = w.register_schema(msgtype, "ros2msg", text.encode())
            cid = w.register_channel("/v", "cdr", sid)
            w.add_metadata("m", {"k": "v"})
            for i in range(50):
                msg = ts.types[msgtype](
                    header=ts.types["std_msgs/msg/Header"](
                        stamp=ts.types["builtin_interfaces/msg/Time"](sec=0, nanosec=0),
                        frame_id="f",
                    ),
                    vector=ts.types["geometry_msgs/msg/Vector3"](x=float(i), y=2.0, z=3.0),
                )
                w.add_message(cid, 1000 + i, bytes(ts.serialize_cdr(msg, msgtype)), 1000 + i)
            w.finish()
        log = read_log(path)
        assert log.damage.ok, log.damage.warnings
        v = log.topics["/v"]
        np.testing.assert_array_equal(v.columns["vector.x"], np.arange(50.0))
        np.testing.assert_array_equal(v.time_ns, 1000 + np.arange(50))  # zero stamps: log time
        assert v.frame_id == "f" and log.meta.metadata == {"m": {"k": "v"}}


def test_reader_json_and_ros1_channels(tmp_path: Path) -> None:
    ts1 = get_typestore(Stores.ROS1_NOETIC)
    path = tmp_path / "mixed.mcap"
    msgtype = "geometry_msgs/msg/PointStamped"
    with path.open("wb") as f:
        w = Writer(f)
        w.start()
        js = w.register_schema("Thing", "jsonschema", b"{}")
        cj = w.register_channel("/json", "json", js)
        r1 = w.register_schema(
            "geometry_msgs/PointStamped",
            "ros1msg",
            ts1.generate_msgdef(msgtype)[0].encode(),
        )
        cr = w.register_channel("/ros1", "ros1", r1)
        for i in range(20):
            obj = {"a": {"b": i, "c": [1.5, i * 0.5]}, "name": "const", "flag": i % 2 == 0}
            w.add_message(cj, 10 + i, json.dumps(obj).encode(), 10 + i)
            msg = ts1.types[msgtype](
                header=ts1.types["std_msgs/msg/Header"](
                    seq=i,
                    stamp=ts1.types["builtin_interfaces/msg/Time"](sec=1, nanosec=i),
                    frame_id="map",
                ),
                point=ts1.types["geometry_msgs/msg/Point"](x=i * 1.0, y=0.0, z=-1.0),
            )
            w.add_message(cr, 10 + i, bytes(ts1.serialize_ros1(msg, msgtype)), 10 + i)
        w.finish()
    log = read_log(path)
    j = log.topics["/json"]
    np.testing.assert_array_equal(j.columns["a.b"], np.arange(20))
    np.testing.assert_array_equal(j.columns["a.c[1]"], np.arange(20) * 0.5)
    assert j.static["name"] == "const" and j.columns["flag"].dtype == bool
    r = log.topics["/ros1"]
    np.testing.assert_array_equal(r.columns["point.x"], np.arange(20.0))
    np.testing.assert_array_equal(r.columns["header.seq"], np.arange(20))
    np.testing.assert_array_equal(r.time_ns, 10**9 + np.arange(20))
    assert r.frame_id == "map"


def test_not_mcap(tmp_path: Path) -> None:
    p = tmp_path / "x.mcap"
    p.write_bytes(b"not an mcap file at all")
    assert not cmcap.detect(p, p.read_bytes())
    assert not cmcap.detect(tmp_path, b"")
    with pytest.raises(LogFormatError):
        cmcap.Reader(p).read()


# --------------------------------------------------------------------------------------------
# real files

EXPECTED = {
    "nav2_turtlebot.mcap": {"/odom": 2639, "/tf": 5422, "/tf_static": 1, "/amcl_pose": 135},
    "cdr_test_0.mcap": {"/test_topic": 3, "/array_topic": 4},
    "topics_and_services.mcap": {"/parameter_events": 7},
}


@pytest.mark.parametrize("name", sorted(EXPECTED))
def test_real_files(name: str) -> None:
    log = read_log(REAL / name)
    counts = {k: len(v) for k, v in log.topics.items()}
    assert counts == EXPECTED[name]
    for topic in log.topics.values():
        assert np.all(np.diff(topic.time_ns) >= 0)
    if name == "nav2_turtlebot.mcap":
        odom = log.topics["/odom"]
        assert odom.frame_id == "odom" and odom.type == "nav_msgs/msg/Odometry"
        assert odom.columns["pose.pose.position.x"].dtype == np.float64
        assert "twist.covariance[35]" in odom.columns
        span = (odom.time_ns[-1] - odom.time_ns[0]) / 1e9
        assert 90 < span < 98
        assert log.topics["/amcl_pose"].frame_id == "map"
    if name == "cdr_test_0.mcap":
        basic = log.topics["/test_topic"]
        assert basic.columns["float64_value"].dtype == np.float64
        assert basic.columns["int64_value"].dtype == np.int64
        assert basic.columns["bool_value"].dtype == bool
        assert log.damage.ok
    if name == "topics_and_services.mcap":
        assert log.undecoded == {
            "/add_two_ints/_service_event": ("example_interfaces/srv/AddTwoInts_Event", 6),
            "/rosout": ("rcl_interfaces/msg/Log", 0),
            "/events/write_split": ("rosbag2_interfaces/msg/WriteSplitEvent", 0),
            "/add_two_ints2/_service_event": ("example_interfaces/srv/AddTwoInts_Event", 0),
        }
        assert any("_service_event" in w for w in log.damage.warnings)
        assert "rosbag2" in log.meta.metadata


def test_compressed_and_plain_chunks_share_one_compiled_kernel(tmp_path: Path) -> None:
    """A chunk is bytes (read-only) or a decompression buffer (writable) depending on how the
    file stored it; numba compiles a kernel per writability, so a user's first file of the
    other kind would compile again. The decoders pass message bytes read-only: a zstd, an lz4
    and an uncompressed file and a real ROS 2 recording leave one specialization per kernel
    (in a new process, whose dispatchers no other test has called)."""
    topics = schema_topics(20_000, seed=3)
    paths = [REAL / "nav2_turtlebot.mcap"]
    for comp in ("zstd", "lz4", "none"):
        paths.append(tmp_path / f"{comp}.mcap")
        cmcap.write(paths[-1], topics, LogMeta(), compression=comp)
    code = (
        "import sys\n"
        "from cubelog.parsers import read_log, mcap_container, cdr_decode, cdr_columns\n"
        "for p in sys.argv[1:]:\n"
        "    read_log(p)\n"
        "for f in (mcap_container._message_heads, mcap_container._gather_rows,\n"
        "          cdr_decode._rows_match, cdr_columns._fill, cdr_columns._varying):\n"
        "    print(f.__name__, len(f.signatures))\n"
    )
    proc = subprocess.run(
        [sys.executable, "-c", code, *map(str, paths)],
        capture_output=True,
        text=True,
        check=False,
        timeout=600,
    )
    assert proc.returncode == 0, proc.stderr[-2000:]
    counts = dict(line.split() for line in proc.stdout.splitlines())
    assert set(counts) == {"_message_heads", "_gather_rows", "_rows_match", "_fill", "_varying"}
    assert {int(c) for c in counts.values()} == {1}, counts


def test_real_file_values_match_mcap_ros2() -> None:
    log = read_log(REAL / "nav2_turtlebot.mcap")
    odom = log.topics["/odom"]
    xs, tf_x = [], []
    with (REAL / "nav2_turtlebot.mcap").open("rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        for _s, ch, _m, dec in reader.iter_decoded_messages(topics=["/odom", "/tf"]):
            if ch.topic == "/odom":
                xs.append(dec.twist.twist.angular.z)
            else:
                tf_x.append(dec.transforms[0].transform.translation.x)
    np.testing.assert_array_equal(odom.columns["twist.twist.angular.z"], xs)
    tf = log.topics["/tf"]
    np.testing.assert_array_equal(
        np.sort(tf.columns["transforms[0].transform.translation.x"]), np.sort(tf_x)
    )


# --------------------------------------------------------------------------------------------
# damage


def test_truncated_file_keeps_complete_messages(
    written: tuple[Path, list[Topic]], tmp_path: Path
) -> None:
    path, _topics = written
    raw = path.read_bytes()
    with path.open("rb") as f:
        summary = make_reader(f).get_summary()
    assert summary is not None
    chunks = sorted(summary.chunk_indexes, key=lambda c: c.chunk_start_offset)
    full = read_log(path)
    rng = np.random.default_rng(0)
    cuts = [int(c) for c in rng.integers(chunks[0].chunk_start_offset, len(raw) - 1, 6)]
    cuts += [chunks[3].chunk_start_offset + chunks[3].chunk_length]  # on a record boundary
    for cut in cuts:
        p = tmp_path / "cut.mcap"
        p.write_bytes(raw[:cut])
        log = read_log(p)
        assert log.damage.truncated
        assert any("truncated" in w or "footer" in w for w in log.damage.warnings)
        expect: dict[str, int] = {}
        for ci in chunks:
            if ci.chunk_start_offset + ci.chunk_length <= cut:
                with path.open("rb") as f:
                    f.seek(ci.chunk_start_offset + 9)
                    from mcap.data_stream import ReadDataStream

                    for rec in breakup_chunk(Chunk.read(ReadDataStream(f))):
                        name = summary.channels[rec.channel_id].topic
                        expect[name] = expect.get(name, 0) + 1
        got = {k: len(v) for k, v in log.topics.items()}
        assert got == expect, cut
        for name, topic in log.topics.items():
            n = len(topic)
            np.testing.assert_array_equal(topic.time_ns, full.topics[name].time_ns[:n])
            for col, values in topic.columns.items():
                np.testing.assert_array_equal(values, full.topics[name].columns[col][:n])


def test_absurd_lengths_do_not_allocate(written: tuple[Path, list[Topic]], tmp_path: Path) -> None:
    path, _ = written
    raw = bytearray(path.read_bytes())
    # the first chunk's record length and its uncompressed size set to 2**63
    at = raw.index(b"\x06", 8 + 9)
    while raw[at] != 0x06:
        at += 1
    raw[at + 1 : at + 9] = struct.pack("<Q", 2**63)
    p = tmp_path / "absurd.mcap"
    p.write_bytes(bytes(raw))
    t = time.perf_counter()
    with contextlib.suppress(LogFormatError):
        read_log(p)
    assert time.perf_counter() - t < 10


def _small_mcap() -> bytes:
    topics = [*schema_topics(12, seed=5)[:3], schema_topics(12, seed=5)[4]]
    buf = Path(tempfile.mkdtemp()) / "small.mcap"
    cmcap.write(buf, topics, LogMeta(metadata={"a": {"b": "c"}}), chunk_size=600)
    return buf.read_bytes()


BASES = [_small_mcap(), (REAL / "cdr_test_0.mcap").read_bytes()]


@st.composite
def mutated(draw: st.DrawFn) -> bytes:
    """A base file with 1-3 mutations; the magic is mostly left alone (positions from 8)."""
    data = bytearray(BASES[draw(st.integers(0, len(BASES) - 1))])
    lo = draw(st.sampled_from([8, 8, 8, 0]))
    for _ in range(draw(st.integers(1, 3))):
        kind = draw(st.sampled_from(["truncate", "flip", "splice", "bigint", "insert"]))
        n = len(data)
        if n < lo + 2:
            break
        if kind == "truncate":
            del data[draw(st.integers(lo, n - 1)) :]
        elif kind == "flip":
            for _ in range(draw(st.integers(1, 8))):
                i = draw(st.integers(lo, n - 1))
                data[i] ^= 1 << draw(st.integers(0, 7))
        elif kind == "splice":  # a piece of the file copied over or into another place
            a = draw(st.integers(lo, n - 1))
            b = draw(st.integers(a, min(n, a + 2000)))
            c = draw(st.integers(lo, n - 1))
            if draw(st.booleans()):
                data[c:c] = data[a:b]
            else:
                data[c : c + (b - a)] = data[a:b]
        elif kind == "bigint":
            i = draw(st.integers(lo, max(lo, n - 8)))
            data[i : i + 8] = struct.pack("<Q", draw(st.sampled_from([2**63, 2**40, 2**32 - 1])))
        else:
            i = draw(st.integers(lo, n))
            data[i:i] = draw(st.binary(min_size=1, max_size=64))
    return bytes(data)


FUZZ_DIR = Path(tempfile.mkdtemp(prefix="cubelog_mcap_fuzz_"))


@settings(
    max_examples=FUZZ_EXAMPLES,
    deadline=None,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large],
)
@given(mutated())
def test_fuzz_only_log_format_error(data: bytes) -> None:
    p = FUZZ_DIR / "fuzz.mcap"
    p.write_bytes(data)
    t = time.perf_counter()
    try:
        with cmcap.Reader(p) as reader:
            log = reader.read()
        for topic in log.topics.values():
            assert all(len(c) == len(topic) for c in topic.columns.values())
    except LogFormatError:
        pass
    assert time.perf_counter() - t < 10


def test_truncated_uncompressed_chunk_keeps_its_complete_messages(tmp_path: Path) -> None:
    topics = schema_topics(200, seed=9)
    path = tmp_path / "plain.mcap"
    cmcap.write(path, topics, LogMeta(), compression="none", chunk_size=1 << 30)
    raw = path.read_bytes()
    full = read_log(path)
    with path.open("rb") as f:
        summary = make_reader(f).get_summary()
    assert summary is not None and len(summary.chunk_indexes) == 1
    data_at = summary.chunk_indexes[0].chunk_start_offset + 9 + 40
    # end of each message record in the file, in file order
    ends, names = [], []
    pos = data_at
    while raw[pos] == 0x05:
        (length,) = struct.unpack_from("<Q", raw, pos + 1)
        (cid,) = struct.unpack_from("<H", raw, pos + 9)
        pos += 9 + length
        ends.append(pos)
        names.append(summary.channels[cid].topic)
    for cut in (data_at + 5, ends[10] + 3, ends[len(ends) // 2] - 1, ends[-1] - 20):
        p = tmp_path / "cut.mcap"
        p.write_bytes(raw[:cut])
        log = read_log(p)
        assert log.damage.truncated
        expect: dict[str, int] = {}
        for end, name in zip(ends, names, strict=True):
            if end <= cut:
                expect[name] = expect.get(name, 0) + 1
        assert {k: len(v) for k, v in log.topics.items()} == expect
        for name, topic in log.topics.items():
            np.testing.assert_array_equal(topic.time_ns, full.topics[name].time_ns[: len(topic)])
            np.testing.assert_array_equal(
                topic.columns[next(iter(topic.columns))],
                full.topics[name].columns[next(iter(topic.columns))][: len(topic)],
            )


@pytest.mark.parametrize("compression", ["zstd", "lz4"])
def test_a_cut_compressed_chunk_keeps_the_messages_its_bytes_hold(
    tmp_path: Path, compression: str
) -> None:
    """A file cut inside a compressed chunk: the start of the chunk still decompresses (the
    bytes were cut, not changed), and its complete messages come back, each the intact file's.
    The more of the chunk is left, the more messages."""
    topics = schema_topics(3000, seed=4)
    path = tmp_path / "one-chunk.mcap"
    cmcap.write(path, topics, LogMeta(), compression=compression, chunk_size=1 << 30)
    raw = path.read_bytes()
    full = read_log(path)
    with path.open("rb") as f:
        summary = make_reader(f).get_summary()
    assert summary is not None and len(summary.chunk_indexes) == 1
    chunk = summary.chunk_indexes[0]
    counts = []
    for frac in (0.3, 0.7):
        p = tmp_path / "cut.mcap"
        p.write_bytes(raw[: chunk.chunk_start_offset + int(chunk.chunk_length * frac)])
        log = read_log(p)
        assert log.damage.truncated
        assert any("recovered from it" in w for w in log.damage.warnings), log.damage.warnings
        counts.append(assert_prefix_of(log, full))
    total = sum(len(t) for t in full.topics.values())
    assert 0 < counts[0] < counts[1] < total, (counts, total)


def test_the_compiled_chunk_walk_gives_the_record_by_record_blocks(tmp_path: Path) -> None:
    """The front-to-back read finds a chunk's records in one compiled pass and cuts the
    messages out per channel; it gives the messages (times, bytes, order) and the schema and
    channel records of the record-by-record walk, on a real recording and a written file,
    and for a chunk cut short."""
    from cubelog.parsers import mcap_container as mc

    written = tmp_path / "w.mcap"
    cmcap.write(written, schema_topics(500, seed=2), LogMeta(), chunk_size=64 * 1024)
    n_chunks = 0
    for path in (REAL / "nav2_turtlebot.mcap", written):
        with path.open("rb") as f:
            chunks = [r for r in StreamReader(f, emit_chunks=True).records if isinstance(r, Chunk)]
        for c in chunks:
            data = mc.decompress(c.compression, c.data, c.uncompressed_size)
            for cut, partial in ((len(data), False), (len(data) * 2 // 3, True)):
                got, got_other = mc.split_walk(data[:cut], partial=partial)
                ref, ref_other = mc._split_walk_each(data[:cut], partial)
                assert [(type(r), r.id) for r in got_other] == [(type(r), r.id) for r in ref_other]
                assert got.keys() == ref.keys()
                for cid, b in got.items():
                    r = ref[cid]
                    np.testing.assert_array_equal(b.log_time, r.log_time)
                    assert b.first == r.first
                    rows = [bytes(x) for x in b.fixed] if b.fixed is not None else b.payloads
                    assert rows == r.payloads
            n_chunks += 1
    assert n_chunks > 5


def test_the_front_to_back_reader_yields_the_librarys_records_but_message_indexes() -> None:
    """The linear read reads past Message Index records unparsed through a subclass of the
    library's StreamReader: every other record is the stock reader's, in order."""
    from cubelog.parsers.mcap_recover import SKIPPED, _without_message_indexes

    path = REAL / "nav2_turtlebot.mcap"
    skipping = _without_message_indexes(StreamReader)
    assert skipping is not StreamReader  # this mcap version has the expected record loop
    with path.open("rb") as f:
        stock = list(StreamReader(f, emit_chunks=True).records)
    with path.open("rb") as f:
        ours = list(skipping(f, emit_chunks=True).records)
    assert sum(isinstance(r, MessageIndex) for r in stock) > 0
    assert len(ours) == len(stock)
    for a, b in zip(stock, ours, strict=True):
        assert b is SKIPPED if isinstance(a, MessageIndex) else a == b

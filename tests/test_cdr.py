"""The bulk ROS serialisation codec against rosbags' own serialisers, and the typestore builder."""

from __future__ import annotations

import re
from typing import Any

import numpy as np
import pytest
from rosbags.typesys import Stores, get_typestore

from cubelog import schema
from cubelog.parsers import cdr
from cubelog.parsers.rostypes import typestore_for, typestore_with_failures
from cubelog.table import Topic

EXTRA_TYPES = (
    "nav_msgs/msg/Odometry",
    "sensor_msgs/msg/Imu",
    "geometry_msgs/msg/TwistStamped",
    "sensor_msgs/msg/NavSatFix",
)
TYPES = sorted({t.type for t in schema.TOPICS} | set(EXTRA_TYPES))
STORES = {False: get_typestore(Stores.ROS2_HUMBLE), True: get_typestore(Stores.ROS1_NOETIC)}
T0 = 1_700_000_000_123_456_789


def _set_path(msg: Any, path: str, value: Any) -> None:
    """Set ``a.b[2].c`` on a rosbags message."""
    parts = path.split(".")
    obj = msg
    for i, part in enumerate(parts):
        m = re.fullmatch(r"(\w+)\[(\d+)\]", part)
        last = i == len(parts) - 1
        if m:
            seq = getattr(obj, m.group(1))
            if last:
                seq[int(m.group(2))] = value
            else:
                obj = seq[int(m.group(2))]
        elif last:
            setattr(obj, part, value)
        else:
            obj = getattr(obj, part)


def _random_topic(ts: Any, msgtype: str, n: int, seed: int, ros1: bool) -> Topic:
    """A topic of ``msgtype`` with random values in every numeric field but the stamp."""
    rng = np.random.default_rng(seed)
    seq = {"name": 3, "position": 3, "velocity": 2, "effort": 4}
    strings = {"name": ["j1", "joint_two", "j3"]}
    msg = cdr.default_message(ts, msgtype, seq, strings)
    layout = cdr.layout_from_message(ts, msgtype, msg, ros1=ros1)
    assert layout is not None, msgtype
    cols: dict[str, np.ndarray] = {}
    for name in layout.columns:
        if name.startswith("header.stamp."):
            continue
        dt = layout.dtype[name]
        if dt.kind == "f":
            cols[name] = rng.standard_normal(n).astype(dt)
        elif dt.kind == "b":
            cols[name] = rng.integers(0, 2, n).astype(bool)
        else:
            info = np.iinfo(dt)
            cols[name] = rng.integers(info.min, info.max, n, dtype=dt, endpoint=True)
    times = T0 + np.cumsum(rng.integers(1, 10**9, n))
    static = {"name": strings["name"]} if msgtype == "sensor_msgs/msg/JointState" else {}
    return Topic("/x", msgtype, times.astype(np.int64), cols, "frame_ab", {}, static)


def _messages(ts: Any, topic: Topic, ros1: bool) -> list[Any]:
    """The rosbags messages equal to each row of a topic."""
    seq = {"name": 3, "position": 3, "velocity": 2, "effort": 4}
    out = []
    for i in range(len(topic)):
        msg = cdr.default_message(
            ts,
            topic.type,
            seq,
            {"name": list(topic.static.get("name", [])), "header.frame_id": topic.frame_id},
        )
        for name, col in topic.columns.items():
            _set_path(msg, name, col[i].item())
        if hasattr(msg, "header"):
            t = int(topic.time_ns[i])
            msg.header.stamp.sec = t // 10**9
            msg.header.stamp.nanosec = t % 10**9
        out.append(msg)
    return out


@pytest.mark.parametrize("ros1", [False, True], ids=["cdr", "ros1"])
@pytest.mark.parametrize("msgtype", TYPES)
def test_encode_matches_rosbags_bytes(msgtype: str, ros1: bool) -> None:
    ts = STORES[ros1]
    topic = _random_topic(ts, msgtype, 50, seed=len(msgtype), ros1=ros1)
    layout = cdr.layout_for_topic(ts, topic, ros1=ros1)
    encoded = cdr.encode_bulk(layout, topic)
    assert encoded.shape == (50, layout.size)
    payloads = cdr.as_payloads(encoded)
    serialize = ts.serialize_ros1 if ros1 else ts.serialize_cdr
    for raw, msg in zip(payloads, _messages(ts, topic, ros1), strict=True):
        assert raw == bytes(serialize(msg, msgtype))
    if not ros1:
        assert payloads[0][:4] == cdr.CDR_HEADER


@pytest.mark.parametrize("ros1", [False, True], ids=["cdr", "ros1"])
@pytest.mark.parametrize("msgtype", TYPES)
def test_decode_bulk_matches_rosbags(msgtype: str, ros1: bool) -> None:
    ts = STORES[ros1]
    topic = _random_topic(ts, msgtype, 40, seed=7, ros1=ros1)
    serialize = ts.serialize_ros1 if ros1 else ts.serialize_cdr
    payloads = [bytes(serialize(m, msgtype)) for m in _messages(ts, topic, ros1)]
    deser = ts.deserialize_ros1 if ros1 else ts.deserialize_cdr
    layout = cdr.layout_from_message(ts, msgtype, deser(payloads[0], msgtype), ros1=ros1)
    assert layout is not None and layout.size == len(payloads[0])
    cols = cdr.decode_bulk(layout, payloads)
    assert cols is not None
    for name, col in topic.columns.items():
        assert cols[name].dtype == col.dtype, name
        np.testing.assert_array_equal(cols[name], col, err_msg=name)
    # the per-message path gives the same columns and the same strings
    each, static = cdr.decode_each(ts, msgtype, payloads, ros1=ros1)
    assert set(each) == set(cols)
    for name in cols:
        np.testing.assert_array_equal(each[name], cols[name], err_msg=name)
    assert static == layout.static
    if "header.frame_id" in static:
        assert static["header.frame_id"] == "frame_ab"
    t = cdr.header_time_ns(cols, np.zeros(len(topic), dtype=np.int64))
    if "header.stamp.sec" in layout.columns:
        np.testing.assert_array_equal(t, topic.time_ns)
        assert "header.stamp.sec" not in cols


def test_decode_bulk_refuses_other_shapes() -> None:
    ts = STORES[False]
    msgtype = "geometry_msgs/msg/PointStamped"
    topic = _random_topic(ts, msgtype, 5, seed=1, ros1=False)
    msgs = _messages(ts, topic, False)
    payloads = [bytes(ts.serialize_cdr(m, msgtype)) for m in msgs]
    layout = cdr.layout_from_message(ts, msgtype, msgs[0])
    assert layout is not None
    assert cdr.decode_bulk(layout, payloads) is not None
    msgs[3].header.frame_id = "frame_xy"  # same length, other content
    other = [bytes(ts.serialize_cdr(m, msgtype)) for m in msgs]
    assert cdr.decode_bulk(layout, other) is None
    msgs[3].header.frame_id = "longer_frame"
    other = [bytes(ts.serialize_cdr(m, msgtype)) for m in msgs]
    assert cdr.decode_bulk(layout, other) is None
    # decode_auto splits the shapes and still gives every value in order
    cols, static, bulk = cdr.decode_auto(ts, msgtype, other)
    assert bulk
    np.testing.assert_array_equal(cols["point.x"], topic.columns["point.x"])
    assert "header.frame_id" not in static


def test_decode_each_pads_variable_sequences() -> None:
    ts = STORES[False]
    msgtype = "sensor_msgs/msg/JointState"
    payloads = []
    for k in (1, 3, 2):
        msg = cdr.default_message(ts, msgtype, {"position": k}, {"header.frame_id": "b"})
        msg.position[:] = np.arange(k) + 1.0
        msg.header.stamp.sec = 5
        payloads.append(bytes(ts.serialize_cdr(msg, msgtype)))
    cols, static = cdr.decode_each(ts, msgtype, payloads)
    np.testing.assert_array_equal(cols["position[0]"], [1.0, 1.0, 1.0])
    np.testing.assert_array_equal(cols["position[2]"], [np.nan, 3.0, np.nan])
    assert static["header.frame_id"] == "b"
    auto, static2, _ = cdr.decode_auto(ts, msgtype, payloads)
    for k in cols:
        np.testing.assert_array_equal(auto[k], cols[k])
    assert static2["header.frame_id"] == "b"


def test_header_time_falls_back_to_log_time() -> None:
    cols = {
        "header.stamp.sec": np.array([0, 2, 0], dtype=np.int32),
        "header.stamp.nanosec": np.array([0, 5, 7], dtype=np.uint32),
        "x": np.zeros(3),
    }
    t = cdr.header_time_ns(cols, np.array([10, 20, 30]))
    np.testing.assert_array_equal(t, [10, 2_000_000_005, 7])
    assert set(cols) == {"x"}


def test_layout_for_topic_rejects_unknown_columns() -> None:
    ts = STORES[False]
    t = np.arange(3, dtype=np.int64)
    with pytest.raises(ValueError, match="not fields"):
        cdr.layout_for_topic(ts, Topic("/p", "geometry_msgs/msg/PointStamped", t, {"q": t * 1.0}))
    with pytest.raises(ValueError, match="unknown message type"):
        cdr.layout_for_topic(ts, Topic("/p", "nope_msgs/msg/Nope", t, {}))


def test_empty_joint_state_sequences_are_written_empty() -> None:
    ts = STORES[False]
    t = np.arange(1, 4, dtype=np.int64)
    topic = Topic(
        "/j",
        "sensor_msgs/msg/JointState",
        t,
        {f"effort[{i}]": np.full(3, i + 0.5) for i in range(4)},
        "base",
        {},
        {"name": ["a", "b", "c", "d"]},
    )
    payloads = cdr.as_payloads(cdr.encode_bulk(cdr.layout_for_topic(ts, topic), topic))
    msg = ts.deserialize_cdr(payloads[2], "sensor_msgs/msg/JointState")
    assert list(msg.name) == ["a", "b", "c", "d"]
    assert len(msg.position) == 0 and len(msg.velocity) == 0
    np.testing.assert_array_equal(msg.effort, [0.5, 1.5, 2.5, 3.5])
    assert msg.header.frame_id == "base" and msg.header.stamp.nanosec == 3


# --------------------------------------------------------------------------------------------
# rostypes

CUSTOM = """std_msgs/Header header
Inner inner
float64[2] vals
================================================================================
MSG: custom_msgs/Inner
int32 a
string label
"""


def test_typestore_from_concatenated_ros2msg() -> None:
    ts = typestore_for({"custom_msgs/msg/Outer": ("ros2msg", CUSTOM)})
    assert "custom_msgs/msg/Outer" in ts.fielddefs
    assert "custom_msgs/msg/Inner" in ts.fielddefs
    msg = cdr.default_message(ts, "custom_msgs/msg/Outer", {}, {"inner.label": "hi"})
    msg.inner.a = 7
    raw = bytes(ts.serialize_cdr(msg, "custom_msgs/msg/Outer"))
    cols, static, bulk = cdr.decode_auto(ts, "custom_msgs/msg/Outer", [raw, raw])
    assert bulk and list(cols["inner.a"]) == [7, 7] and static["inner.label"] == "hi"


def test_typestore_reports_broken_definitions() -> None:
    defs = {
        "custom_msgs/msg/Outer": ("ros2msg", CUSTOM),
        "example_interfaces/srv/AddTwoInts_Event": ("ros2msg", "int64 a\n---\nint64 sum\n"),
        "bad_msgs/msg/Idl": ("ros2idl", "module bad { this is not idl"),
        "odd_msgs/msg/Enc": ("protobuf", "syntax = 'proto3';"),
    }
    failed: dict[str, str] = {}
    ts = typestore_for(defs, failed=failed)
    assert "custom_msgs/msg/Outer" in ts.fielddefs
    assert set(failed) == {
        "example_interfaces/srv/AddTwoInts_Event",
        "bad_msgs/msg/Idl",
        "odd_msgs/msg/Enc",
    }


def test_typestore_ros1_and_idl() -> None:
    ros1_text = "Header header\nfloat32 temperature\n"
    ts, failed = typestore_with_failures(
        {"xsens_mtig/Thermistor": ("ros1msg", ros1_text)}, ros1=True
    )
    assert not failed
    assert "xsens_mtig/msg/Thermistor" in ts.fielddefs
    assert ts.fielddefs["std_msgs/msg/Header"][1][0][0] == "seq"
    idl = (
        "module idl_msgs { module msg {\n"
        "  struct Point2 {\n    double x;\n    double y;\n  };\n"
        "}; };\n"
    )
    ts2, failed2 = typestore_with_failures({"idl_msgs/msg/Point2": ("ros2idl", idl)})
    assert not failed2 and "idl_msgs/msg/Point2" in ts2.fielddefs

"""Typestores from the definitions a log embeds: alone when they are complete, on top of the
stock ROS types otherwise, and the same decoded columns either way on the real logs."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from test_fast_paths import _assert_same

from cubelog.parsers import read_log, ros_decode, rostypes
from cubelog.parsers.mcap_decode import _cached_store
from cubelog.parsers.rostypes import typestore_with_failures

REAL = Path(__file__).resolve().parent.parent / "../shared/data/real"
LOGS = sorted(
    [*(REAL / "mcap").glob("*.mcap"), *(REAL / "ros1").glob("*.bag"), *(REAL / "ros2").iterdir()]
)

VECTOR3 = "float64 x\nfloat64 y\nfloat64 z\n"
POINT = (
    "std_msgs/Header header\ngeometry_msgs/Point point\n"
    "================================================================================\n"
    "MSG: std_msgs/Header\nbuiltin_interfaces/Time stamp\nstring frame_id\n"
    "================================================================================\n"
    "MSG: builtin_interfaces/Time\nint32 sec\nuint32 nanosec\n"
    "================================================================================\n"
    "MSG: geometry_msgs/Point\nfloat64 x\nfloat64 y\nfloat64 z\n"
)


@pytest.mark.parametrize("path", LOGS, ids=lambda p: f"{p.parent.name}/{p.name}")
def test_embedded_store_decodes_as_the_stock_one(
    path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Every real MCAP, ROS 1 and ROS 2 log reads to the same columns, types, warnings and
    undecoded topics whether its embedded definitions are used alone or on the stock types."""
    used: list[bool] = []
    own = rostypes._embedded_store

    def spy(defs: object) -> object:
        store = own(defs)  # type: ignore[arg-type]
        used.append(store is not None)
        return store

    def uncached() -> None:  # the readers keep the typestores they built
        _cached_store.cache_clear()
        ros_decode._store.cache_clear()

    uncached()
    monkeypatch.setattr(rostypes, "_embedded_store", spy)
    embedded = read_log(path)
    monkeypatch.setattr(rostypes, "_embedded_store", lambda defs: None)
    uncached()
    stock = read_log(path)
    uncached()
    _assert_same(embedded, stock)
    assert used == OWN.get(path.name, used)  # the embedded-only store was used where it can be


# Logs whose definitions are complete (MCAP schemas and ROS 1 connection headers carry every
# dependency); topics_and_services.mcap has service types, the talker bag's stored definitions
# are incomplete (ParameterEvent without its Parameter), rosbag2_test stores none.
OWN = {
    "cdr_test_0.mcap": [True],
    "nav2_turtlebot.mcap": [True],
    "topics_and_services.mcap": [False],
    "ardrone_imu.bag": [True],
    "tilt_laser.bag": [True],
    "tf_example.bag": [True],
    "talker": [False],
    "tf_example": [True],
    "rosbag2_test": [],
}


def test_complete_definitions_make_a_store_of_their_own() -> None:
    store, failed = typestore_with_failures({"geometry_msgs/msg/PointStamped": ("ros2msg", POINT)})
    assert not failed
    assert "geometry_msgs/msg/PointStamped" in store.fielddefs
    assert "sensor_msgs/msg/Imu" not in store.fielddefs  # no stock store behind it


def test_the_files_definition_wins_over_a_stock_one() -> None:
    """A log written with another definition of a stock type decodes with the file's."""
    f32 = "float32 x\nfloat32 y\nfloat32 z\n"
    store, failed = typestore_with_failures({"geometry_msgs/msg/Vector3": ("ros2msg", f32)})
    assert not failed
    fields = dict(store.fielddefs["geometry_msgs/msg/Vector3"][1])
    assert fields["x"][1][0] == "float32"
    raw = b"\x00\x01\x00\x00" + np.array([1.5, -2.0, 3.25], "<f4").tobytes()
    msg = store.deserialize_cdr(raw, "geometry_msgs/msg/Vector3")
    assert (msg.x, msg.y, msg.z) == (1.5, -2.0, 3.25)


@pytest.mark.parametrize(
    "defs",
    [
        {"geometry_msgs/msg/PointStamped": ("ros2msg", POINT.split("=")[0])},  # deps missing
        {"geometry_msgs/msg/Vector3": ("ros2msg", VECTOR3), "bad/msg/T": ("ros2msg", "int9 q")},
        {  # two definitions of one type disagree
            "geometry_msgs/msg/PointStamped": ("ros2msg", POINT),
            "geometry_msgs/msg/Point": ("ros2msg", "float32 x\nfloat32 y\nfloat32 z\n"),
        },
    ],
    ids=["dependencies-missing", "one-does-not-parse", "disagreeing"],
)
def test_incomplete_definitions_go_on_the_stock_types(defs: dict[str, tuple[str, str]]) -> None:
    assert rostypes._embedded_store(defs) is None
    store, _ = typestore_with_failures(defs)
    assert "sensor_msgs/msg/Imu" in store.fielddefs
    assert "geometry_msgs/msg/Point" in store.fielddefs


def test_stub_definitions_in_an_incomplete_set_keep_the_stock_types() -> None:
    """The talker bag's case: each definition stored as its first line only, so the set is
    incomplete (ParameterEvent without Parameter): the stock types decode, not the stubs."""
    defs = {
        "rcl_interfaces/msg/Log": ("ros2msg", "uint8 level"),
        "rcl_interfaces/msg/ParameterEvent": ("ros2msg", "Parameter[] new_parameters"),
        "std_msgs/msg/String": ("ros2msg", "string data"),
    }
    assert rostypes._embedded_store(defs) is None
    store, _ = typestore_with_failures(defs)
    fields = [name for name, _ in store.fielddefs["rcl_interfaces/msg/Log"][1]]
    assert fields[:3] == ["stamp", "level", "name"]


def test_a_type_the_file_disagrees_on_keeps_the_stock_definition() -> None:
    defs = {
        "geometry_msgs/msg/PointStamped": ("ros2msg", POINT),
        "geometry_msgs/msg/Point": ("ros2msg", "float32 x\nfloat32 y\nfloat32 z\n"),
    }
    store, _ = typestore_with_failures(defs)
    fields = dict(store.fielddefs["geometry_msgs/msg/Point"][1])
    assert fields["x"][1][0] == "float64"

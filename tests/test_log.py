"""The data model: canonical signals through mappings, frames, and the info command."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from helpers import run_cli

from cubelog.errors import ConfigError, MappingError
from cubelog.log import load, load_mapping
from cubelog.log.mapping import convert_values


def test_synthetic_log_signals(hover_mcap: Path, hover_result) -> None:  # type: ignore[no-untyped-def]
    from cubelog.sim import kernel as K

    log = load(hover_mcap)
    assert log.missing_for_replay() == []
    gyro = log.signal("gyro")
    assert gyro is not None and gyro.topic == "/imu"
    np.testing.assert_array_equal(gyro.values, hover_result.col(K.O_GYRO, 3))
    att = log.signal("attitude")
    assert att is not None
    np.testing.assert_allclose(att.values[0], hover_result.out[0, K.O_ATT_Q : K.O_ATT_Q + 4])
    sig = log.signals(["gyro", "servo_meas", "com_true"])
    assert sig.time_ns.shape[0] == 150_000
    assert "servo_meas" in sig and sig["servo_meas"].shape == (150_000, 2)
    frame = sig.to_frame()
    assert list(frame.columns)[:3] == ["gyro[0]", "gyro[1]", "gyro[2]"]


def test_ros_frames_are_converted() -> None:
    v = np.array([[1.0, 2.0, 3.0]])
    np.testing.assert_array_equal(convert_values(v, "flu_to_frd"), [[1.0, -2.0, -3.0]])
    np.testing.assert_array_equal(convert_values(v, "enu_to_ned"), [[2.0, 1.0, -3.0]])
    # ROS identity orientation (level, facing east in ENU) is level facing... in NED: yaw 90 deg
    from cubelog.model.rotation import euler_from_quats

    q = convert_values(np.array([[0.0, 0.0, 0.0, 1.0]]), "quat_ros")
    np.testing.assert_allclose(euler_from_quats(q), [[0.0, 0.0, np.pi / 2]], atol=1e-12)


def test_user_mapping_comes_first(tmp_path: Path, hover_mcap: Path) -> None:
    m = tmp_path / "m.toml"
    m.write_text(
        'name = "mine"\n[[signals.gyro]]\ntopic = "/imu"\n'
        'fields = ["linear_acceleration.x", "linear_acceleration.y", "linear_acceleration.z"]\n'
        "scale = 2.0\n"
    )
    log = load(hover_mcap, mapping=m)
    g = log.signal("gyro")
    acc = log.signal("accel")
    assert g is not None and acc is not None
    np.testing.assert_allclose(g.values, 2.0 * acc.values)
    assert "x2" in g.source


@pytest.mark.parametrize(
    ("text", "needle"),
    [
        ("[[signals.gyroscope]]\ntopic='/imu'\nfields=['a','b','c']\n", "unknown signal"),
        ("[[signals.gyro]]\ntopic='/imu'\nfields=['a','b']\n", "needs 3 fields"),
        (
            "[[signals.gyro]]\ntopic='/imu'\nfields=['a','b','c']\nconvert='up'\n",
            "unknown conversion",
        ),
        ("[[signals.gyro]]\nfields=['a','b','c']\n", "exactly one of topic or type"),
    ],
)
def test_bad_mapping_files(tmp_path: Path, text: str, needle: str) -> None:
    m = tmp_path / "bad.toml"
    m.write_text(text)
    with pytest.raises(ConfigError) as err:
        load_mapping(m)
    assert needle in str(err.value) and str(m) in str(err.value)


def test_required_signal_error_lists_candidates(real_dir: Path) -> None:
    log = load(real_dir / "ros1" / "test2.bag")
    with pytest.raises(MappingError) as err:
        log.signal("thrust_cmd", required=True)
    assert "/actuators/thrust_command" in str(err.value)


def test_info_json_keys(hover_mcap: Path) -> None:
    r = run_cli("info", str(hover_mcap), "--json")
    assert r.returncode == 0, r.stderr
    d = json.loads(r.stdout)
    for k in ("format", "duration_s", "topics", "signals", "missing_for_replay", "warnings"):
        assert k in d
    assert d["format"] == "mcap" and d["missing_for_replay"] == []
    imu = next(t for t in d["topics"] if t["name"] == "/imu")
    assert imu == {
        "name": "/imu",
        "type": "sensor_msgs/msg/Imu",
        "count": 150_000,
        "rate_hz": 1000.0,
    }
    assert {"gyro", "thrust_cmd", "com_true"} <= set(d["signals"])


@pytest.mark.parametrize(
    ("rel", "topic", "count", "rate"),
    [
        ("ulog/sample.ulg", "sensor_combined[0]", 17070, 248),
        ("ulog/sample_log_small.ulg", "vehicle_attitude[0]", 1298, 200),
        ("tlog/vtol.tlog", "RAW_IMU", 795, None),
        ("dataflash/small.BIN", "IMU", 594, None),
        ("ros1/ardrone_imu.bag", "/ardrone/imu", 4308, 47),
        ("ros2/rosbag2_test", "/imu", 1565, 25),
        ("mcap/nav2_turtlebot.mcap", "/odom", 2639, 27),
    ],
)
def test_info_on_real_logs(
    real_dir: Path, rel: str, topic: str, count: int, rate: float | None
) -> None:
    r = run_cli("info", str(real_dir / rel), "--json")
    assert r.returncode == 0, r.stderr
    d = json.loads(r.stdout)
    t = next(x for x in d["topics"] if x["name"] == topic)
    assert t["count"] == count
    if rate is not None:
        assert t["rate_hz"] == pytest.approx(rate, rel=0.05)
    assert "gyro" in d["signals"] or rel.startswith("mcap/")


def test_info_durations_ignore_stray_stamps(real_dir: Path) -> None:
    d = json.loads(run_cli("info", str(real_dir / "ulog/sample_log_small.ulg"), "--json").stdout)
    assert d["duration_s"] < 30
    d = json.loads(run_cli("info", str(real_dir / "ulog/sample.ulg"), "--json").stdout)
    assert d["duration_s"] == pytest.approx(69, abs=1.5)
    d = json.loads(run_cli("info", str(real_dir / "mcap/nav2_turtlebot.mcap"), "--json").stdout)
    assert d["duration_s"] == pytest.approx(97.36, abs=0.1)


@pytest.mark.parametrize("kind", ["empty", "missing", "dir", "unknown"])
def test_info_bad_input(tmp_path: Path, kind: str) -> None:
    p = tmp_path / "x.bin"
    if kind == "empty":
        p.write_bytes(b"")
    elif kind == "dir":
        p = tmp_path / "folder"
        p.mkdir()
    elif kind == "unknown":
        p.write_bytes(b"hello world, not a log" * 10)
    r = run_cli("info", str(p))
    assert r.returncode == 2
    assert str(p) in r.stderr and "Traceback" not in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1


def test_convert_parquet_csv_round_trip(tmp_path: Path, hover_mcap: Path) -> None:
    ref = load(hover_mcap)
    for kind in ("parquet", "csv"):
        out = tmp_path / kind
        r = run_cli("convert", str(hover_mcap), "--to", kind, str(out))
        assert r.returncode == 0, r.stderr
        back = load(out)
        assert set(back.topics) == set(ref.topics)
        for name in ("/imu", "/actuators/thrust_command"):
            np.testing.assert_array_equal(back.topics[name].time_ns, ref.topics[name].time_ns)
        a = back.signal("gyro")
        b = ref.signal("gyro")
        assert a is not None and b is not None
        np.testing.assert_array_equal(a.values, b.values)

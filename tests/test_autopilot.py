"""Autopilot logs: the vehicle built from PX4 / ArduPilot parameters, the presets that turn their
actuator outputs into canonical SI signals through its curves, and the dialect writers."""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import numpy as np
import pytest
from helpers import run_cli

from cubelog.errors import ConfigError
from cubelog.log import load
from cubelog.log.flightlog import load_for_replay
from cubelog.log.mapping import parse_mapping, resolve
from cubelog.parsers import read_log
from cubelog.vehicle.ardupilot import MATRICES
from cubelog.vehicle.description import cube
from cubelog.vehicle.frames import FRAMES, standard
from cubelog.vehicle.fromlog import describe, vehicle_from_log
from cubelog.vehicle.px4 import from_params as px4_from_params

REAL = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "real"
REAL_ULOG_DF = sorted(
    [*(REAL / "ulog").glob("*.ulg"), *(REAL / "dataflash").iterdir()] if REAL.is_dir() else []
)


# ---------------------------------------------------------------- frames and conventions


def test_px4_and_ardupilot_standard_orders_agree() -> None:
    """PX4's generic frames (geometries/*.toml, airframes) and ArduPilot's AP_MotorsMatrix
    number the quad/hexa/octa x and + motors the same way; both tables are typed in separately
    (octa-x had motors 3 and 5 swapped before)."""
    names = {
        (1, 0): "quad-plus",
        (1, 1): "quad-x",
        (2, 0): "hexa-plus",
        (2, 1): "hexa-x",
        (3, 0): "octa-plus",
        (3, 1): "octa-x",
    }
    for key, name in names.items():
        ap = [(a % 360.0, s) for a, s in MATRICES[key]]
        assert ap == [(float(a), s) for a, s in FRAMES[name]], name


def test_px4_km_sign_matches_frame_spins() -> None:
    """PX4's quad-x airframe (4001): rotor 0 front right KM +0.05 (CCW) ... spin * km = -KM."""
    p = {"CA_AIRFRAME": 0.0, "CA_ROTOR_COUNT": 4.0}
    for i, (px, py, km) in enumerate(
        ((0.15, 0.25, 0.05), (-0.15, -0.19, 0.05), (0.15, -0.19, -0.05), (-0.15, 0.19, -0.05))
    ):
        p |= {f"CA_ROTOR{i}_PX": px, f"CA_ROTOR{i}_PY": py, f"CA_ROTOR{i}_KM": km}
        p[f"CA_ROTOR{i}_CT"] = 6.5
    v = px4_from_params(p, ["actuator_motors[0]"]).vehicle
    assert v is not None
    ref = standard("quad-x")
    for t, r in zip(v.thrusters, ref.thrusters, strict=True):
        assert t.spin == r.spin
        assert math.copysign(1, t.position[0]) == math.copysign(1, r.position[0])
        assert math.copysign(1, t.position[1]) == math.copysign(1, r.position[1])
        assert t.spin * t.km == pytest.approx(-p[f"CA_ROTOR{int(t.name) - 1}_KM"])
    assert v.thrusters[0].curve.max_thrust == 6.5
    # positive yaw command (FRD: nose right) is made by the CCW rotors (spin -1)
    _, torque = v.force_torque([[1.0, 1.0, 0.0, 0.0]])
    assert torque[0, 2] > 0


# ---------------------------------------------------------------- real logs


@pytest.mark.parametrize("path", REAL_ULOG_DF, ids=lambda p: p.name)
def test_info_prints_the_vehicle_or_why_not(path: Path) -> None:
    r = run_cli("info", str(path), "-q")
    assert r.returncode == 0, r.stderr
    lines = [ln for ln in r.stdout.splitlines() if ln.startswith("vehicle:")]
    assert len(lines) == 1
    log = read_log(path)
    lv = vehicle_from_log(log.meta.params, log.meta.metadata.get("ulog.info"), list(log.topics))
    assert lines[0] == describe(lv)[0]
    if lv.vehicle is None:
        assert "multirotor" in lv.reason or "vehicle file" in lv.reason
    else:
        assert lv.vehicle.sources and all("missing: " not in ln for ln in describe(lv)[:1])
        for m in lv.missing:  # each missing number names the vehicle-file key
            assert "thrusters[i]." in m or "mass" in m


def test_sample_ulg_quad_from_sys_autostart(real_dir: Path) -> None:
    log = load(real_dir / "ulog/sample.ulg")
    lv = log.log_vehicle
    v = lv.vehicle
    assert lv.autopilot == "px4" and v is not None and v.n_thrusters == 4
    assert "SYS_AUTOSTART 10020" in v.sources["thrusters[*].position/spin"]
    assert v.thrusters[0].curve.unit == "pwm"
    assert (v.thrusters[0].curve.cmd_min, v.thrusters[0].curve.cmd_max) == (1075.0, 1950.0)
    assert any("thrusters[i].position" in m for m in lv.missing)
    assert v.common_axis() is not None  # thrust along one axis: z is not observable
    # canonical signals: 4 motor thrusts (relative: no CT), gyro and accel
    thr = log.signal("thrust_cmd")
    raw = log.topics["actuator_outputs[0]"]
    assert thr is not None and thr.values.shape == (len(raw), 4)
    expect = v.thrusters[2].curve.thrust(np.asarray(raw.columns["output[2]"]))
    np.testing.assert_array_equal(thr.values[:, 2], expect)
    # this log's motors sit at 900 us (below PWM_MIN: disarmed) all along: no thrust
    assert np.all(np.asarray(raw.columns["output[0]"]) == 900.0)
    assert np.all(thr.values == 0.0)
    gyro, acc = log.signal("gyro"), log.signal("accel")
    assert gyro is not None and acc is not None
    assert abs(float(np.median(acc.values[:, 2])) + 9.8) < 0.5


def test_fixed_wing_says_why_in_one_line(real_dir: Path) -> None:
    log = load(real_dir / "ulog/test_ulog.ulg")
    lines = describe(log.log_vehicle)
    assert len(lines) == 1
    assert "not a multirotor" in lines[0] and "fixed wing" in lines[0]
    assert "no CoM estimate is possible" in lines[0]
    assert log.signal("thrust_cmd") is None  # actuator_motors exists, but there is no vehicle
    import json

    d = json.loads(run_cli("info", str(real_dir / "ulog/test_ulog.ulg"), "--json").stdout)
    assert d["vehicle_from_log"] == lines and d["vehicle"] is None
    assert "not a multirotor" in d["no_vehicle"]


def test_ardupilot_quad_from_frame_class(real_dir: Path) -> None:
    log = load(real_dir / "dataflash/backend_log_80k.bin")
    v = log.vehicle
    assert v is not None and v.name == "ArduPilot quad-x"
    c = v.thrusters[0].curve
    assert (c.cmd_min, c.cmd_max) == (1120.0, 1920.0)
    assert c.spin_min == pytest.approx(0.08) and c.expo == pytest.approx(0.6)
    assert math.isnan(c.max_thrust) and not v.thrust_scale_known
    assert [t.output for t in v.thrusters] == [0, 1, 2, 3]  # SERVO1..4_FUNCTION = 33..36
    thr = log.signal("thrust_cmd")
    rcou = log.topics["RCOU"]
    assert thr is not None
    np.testing.assert_allclose(thr.values[:, 1], c.thrust(np.asarray(rcou.columns["C2"])))


def test_ardupilot_motor_channels_follow_servo_functions() -> None:
    p = {"FRAME_CLASS": 1.0, "FRAME_TYPE": 1.0, "MOT_PWM_MIN": 1000.0, "MOT_PWM_MAX": 2000.0}
    p |= {"SERVO1_FUNCTION": 35.0, "SERVO2_FUNCTION": 36.0}  # motors 3, 4 on outputs 1, 2
    p |= {"SERVO3_FUNCTION": 33.0, "SERVO4_FUNCTION": 34.0}
    v = vehicle_from_log(p).vehicle
    assert v is not None
    assert [t.output for t in v.thrusters] == [2, 3, 0, 1]


# ---------------------------------------------------------------- mapping step


def test_through_sources_need_a_vehicle_and_its_unit() -> None:
    from cubelog.table import Topic

    m = parse_mapping(
        {
            "signals": {
                "thrust_cmd": [
                    {
                        "topic": "OUT",
                        "fields": ["c0", "c1", "c2", "c3", "c4"],
                        "through": "thrust_curve",
                        "unit": "pwm",
                    }
                ]
            }
        },
        "test",
    )
    cols = {f"c{i}": np.array([1500.0, 2000.0]) for i in range(4)}
    topics = {"OUT": Topic("OUT", "OUT", np.array([1, 2], np.int64), cols)}
    assert resolve(m, "thrust_cmd", topics)[0] is None  # no vehicle
    assert resolve(m, "thrust_cmd", topics, vehicle=cube())[0] is None  # curves in N, not PWM
    v = vehicle_from_log({"FRAME_CLASS": 1.0, "FRAME_TYPE": 1.0}).vehicle
    sig, _ = resolve(m, "thrust_cmd", topics, vehicle=v)
    assert sig is not None and sig.values.shape == (2, 4)  # c4 absent: not needed
    with pytest.raises(ConfigError, match="unit"):
        parse_mapping(
            {
                "signals": {
                    "thrust_cmd": [{"topic": "X", "fields": ["a"], "through": "thrust_curve"}]
                }
            },
            "test",
        )


# ---------------------------------------------------------------- dialect writers


@pytest.fixture(scope="module")
def dialect_logs(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """The hover-com flight (all of it) as MCAP, PX4 ULog, ArduPilot DataFlash and tlog."""
    from cubelog.sim.dialects import write_dialect_log
    from cubelog.sim.logs import write_sim_log
    from cubelog.sim.scenario import builtin
    from cubelog.sim.simulate import simulate

    d = tmp_path_factory.mktemp("dialect")
    r = simulate(dataclasses.replace(builtin("hover-com"), seed=1))
    out = {k: d / f"hover.{k}" for k in ("mcap", "ulg", "bin", "tlog")}
    write_sim_log(r, out["mcap"])
    write_dialect_log(r, out["ulg"], "ulog", "px4")
    write_dialect_log(r, out["bin"], "dataflash", "ardupilot")
    write_dialect_log(r, out["tlog"], "tlog", "ardupilot")
    return out


# max |difference| to the MCAP per signal: float32 for ULog and DataFlash floats; the PWM
# step (1 us: at most 16 N * (0.35 + 1.3) / 800 us / 2 for the thrust, 0.6 rad / 1000 us / 2 for
# the servo); MAVLink RAW_IMU in mrad/s and milli-g
QUANT = {
    "ulg": {"thrust_cmd": 16 * 6e-8, "servo_cmd": 0.3 * 6e-8, "gyro": 1e-6, "accel": 1e-5},
    "bin": {"thrust_cmd": 0.0165, "servo_cmd": 0.00030001, "gyro": 1e-6, "accel": 1e-5},
    "tlog": {"thrust_cmd": 0.0165, "servo_cmd": 0.00030001, "gyro": 0.0005, "accel": 0.0049034},
}


@pytest.mark.parametrize("kind", ["ulg", "bin", "tlog"])
def test_dialect_reads_back_within_quantisation(kind: str, dialect_logs: dict[str, Path]) -> None:
    ref = load(dialect_logs["mcap"])
    assert ref.log_vehicle.autopilot == "cubelog"  # the cube of the log's cubelog.vehicle record
    assert ref.vehicle is not None and ref.vehicle.positions() == pytest.approx(cube().positions())
    log = load(dialect_logs[kind])
    v = log.vehicle
    assert v is not None and v.positions() == pytest.approx(ref.vehicle.positions())
    assert v is not None and v.structure == "cube"
    if kind != "ulg":
        assert any("default cube" in n for n in log.log_vehicle.notes)
    for name, tol in QUANT[kind].items():
        a, b = ref.signal(name), log.signal(name)
        assert a is not None and b is not None, name
        assert b.values.shape == a.values.shape, name
        err = np.max(np.abs(b.values - a.values))
        assert err <= tol, (name, err)
        assert err > 0 or kind == "ulg"  # the outputs really are quantised


def test_px4_dialect_is_px4_native(dialect_logs: dict[str, Path]) -> None:
    pyulog = pytest.importorskip("pyulog")
    u = pyulog.ULog(str(dialect_logs["ulg"]))
    names = {d.name for d in u.data_list}
    assert {"actuator_motors", "actuator_servos", "actuator_outputs", "sensor_combined"} <= names
    assert u.msg_info_dict["sys_name"] == "PX4"
    p = u.initial_parameters
    assert p["CA_ROTOR_COUNT"] == 4 and p["CA_SV_TL_COUNT"] == 2 and p["CA_AIRFRAME"] == 8
    assert p["CA_SV_TL0_TD"] == 90 and p["CA_SV_TL1_TD"] == 180  # tilt about body x, then y
    motors = next(d for d in u.data_list if d.name == "actuator_motors")
    assert motors.data["control[0]"].dtype == np.float32
    assert 0.0 < float(np.median(motors.data["control[0]"])) < 1.0


def test_ardupilot_dialect_reads_with_pymavlink(dialect_logs: dict[str, Path]) -> None:
    """pymavlink, an independent reader, decodes the first 20000 records of each file."""
    from pymavlink import DFReader, mavutil

    df = DFReader.DFReader_binary(str(dialect_logs["bin"]))
    counts: dict[str, int] = {}
    for _ in range(20000):
        m = df.recv_msg()
        assert m is not None
        counts[m.get_type()] = counts.get(m.get_type(), 0) + 1
        if m.get_type() == "RCOU":
            assert 1000 <= m.C1 <= 2000 and 1000 <= m.C5 <= 2000
    assert {"IMU", "RATE", "ATT", "RCOU", "MOTB"} <= set(counts)
    assert df.params["FRAME_CLASS"] == 17 and df.params["SERVO5_FUNCTION"] == 94
    conn = mavutil.mavlink_connection(str(dialect_logs["tlog"]), dialect="ardupilotmega")
    kinds: dict[str, int] = {}
    for _ in range(20000):
        msg = conn.recv_match()
        assert msg is not None
        kinds[msg.get_type()] = kinds.get(msg.get_type(), 0) + 1
    assert "BAD_DATA" not in kinds
    assert {"SERVO_OUTPUT_RAW", "RAW_IMU", "ATTITUDE", "HEARTBEAT"} <= set(kinds)
    assert conn.params["MOT_THST_EXPO"] == pytest.approx(0.65)


@pytest.fixture(scope="module")
def mcap_estimates(dialect_logs: dict[str, Path]) -> dict[tuple[str, str], np.ndarray]:
    """The MCAP's final KF and ident estimates, with the servo model and on its measured servo
    angles (the reference of every dialect)."""
    from cubelog.replay.run import replay

    ref = load_for_replay(dialect_logs["mcap"])
    out = {}
    for est in ("kf", "ident"):
        out[(est, "model")] = replay(ref, est, servo="model").trace.com[-1]
        out[(est, "measured")] = replay(ref, est).trace.com[-1]
    return out


@pytest.mark.parametrize("kind", ["ulg", "bin"])
def test_dialect_replays_like_the_mcap(
    kind: str, dialect_logs: dict[str, Path], mcap_estimates: dict[tuple[str, str], np.ndarray]
) -> None:
    """KF and ident on the autopilot log, with no mapping and no vehicle file, within 0.2 mm of
    the MCAP replay with the same servo input (the commanded angle through the servo model:
    autopilots log no measured servo angle), and of the MCAP's default replay (measured angles)."""
    from cubelog.replay.run import replay

    log = load_for_replay(dialect_logs[kind])
    for est in ("kf", "ident"):
        a = mcap_estimates[(est, "model")]
        b = replay(log, est, servo="model").trace.com[-1]
        assert np.all(np.isfinite(b))
        assert np.max(np.abs(a - b)) < 0.2e-3, (est, a, b)
        # also against the MCAP's default replay, on the measured servo angles
        c = mcap_estimates[(est, "measured")]
        assert np.max(np.abs(c - b)) < 0.2e-3, (est, c, b)


def test_simulate_cli_dialect(tmp_path: Path) -> None:
    out = tmp_path / "f.ulg"
    r = run_cli(
        "simulate",
        "--out",
        str(out),
        "--format",
        "ulog",
        "--dialect",
        "px4",
        "--duration",
        "2",
        "-q",
    )
    assert r.returncode == 0, r.stderr
    info = run_cli("info", str(out), "-q")
    assert "vehicle: PX4 multirotor with tilt" in info.stdout
    assert "replay: every input is present" in info.stdout
    bad = run_cli(
        "simulate",
        "--out",
        str(tmp_path / "f.mcap"),
        "--dialect",
        "ardupilot",
        "--duration",
        "1",
        "-q",
    )
    assert bad.returncode == 2
    assert bad.stderr.count("\n") == 1 and "writes no 'mcap'" in bad.stderr


# ---------------------------------------------------------------- ROS 2 px4_msgs

PX4_MSGS = {
    "px4_msgs/msg/SensorCombined": """uint64 timestamp
float32[3] gyro_rad
uint32 gyro_integral_dt
int32 accelerometer_timestamp_relative
float32[3] accelerometer_m_s2
uint32 accelerometer_integral_dt
uint8 accelerometer_clipping
uint8 gyro_clipping
uint8 accel_calibration_count
uint8 gyro_calibration_count
""",
    "px4_msgs/msg/ActuatorMotors": """uint64 timestamp
uint64 timestamp_sample
uint16 reversible_flags
float32[12] control
""",
    "px4_msgs/msg/ActuatorServos": """uint64 timestamp
uint64 timestamp_sample
float32[8] control
""",
}
"""px4_msgs definitions (PX4-Autopilot msg/*.msg, without comments)."""


def _px4_msgs_from_ulog(path: Path) -> dict[str, tuple[str, np.ndarray, dict[str, np.ndarray]]]:
    log = read_log(path)
    out = {}
    for topic, typ in (
        ("sensor_combined", "px4_msgs/msg/SensorCombined"),
        ("actuator_motors", "px4_msgs/msg/ActuatorMotors"),
        ("actuator_servos", "px4_msgs/msg/ActuatorServos"),
    ):
        t = log.topics[f"{topic}[0]"]
        out[f"/fmu/out/{topic}"] = (typ, np.asarray(t.time_ns), dict(t.columns))
    return out


def _msg(cls: type, typ: str, cols: dict[str, np.ndarray], k: int, t_us: int) -> object:
    def arr(name: str, n: int) -> np.ndarray:
        return np.array([cols[f"{name}[{i}]"][k] for i in range(n)], dtype=np.float32)

    if typ.endswith("SensorCombined"):
        return cls(
            t_us, arr("gyro_rad", 3), 1000, 0, arr("accelerometer_m_s2", 3), 1000, 0, 0, 0, 0
        )
    if typ.endswith("ActuatorMotors"):
        return cls(t_us, t_us, 0, arr("control", 12))
    return cls(t_us, t_us, arr("control", 8))


@pytest.mark.parametrize("container", ["ros2", "mcap"])
def test_px4_msgs_bags(container: str, dialect_logs: dict[str, Path], tmp_path: Path) -> None:
    """The same PX4 topics as px4_msgs in a rosbag2 (rosbags) and an MCAP (mcap-ros2-support):
    the same canonical signals as the ULog once the vehicle is given (a bag has no parameters)."""
    from rosbags.typesys import Stores, get_types_from_msg, get_typestore

    store = get_typestore(Stores.ROS2_HUMBLE)
    for typ, text in PX4_MSGS.items():
        store.register(get_types_from_msg(text, typ))
    msgs = _px4_msgs_from_ulog(dialect_logs["ulg"])
    n = 2000
    if container == "ros2":
        from rosbags.rosbag2 import Writer

        path = tmp_path / "bag"
        with Writer(path, version=9) as w:
            for topic, (typ, t_ns, cols) in msgs.items():
                c = w.add_connection(topic, typ, typestore=store)
                cls = store.types[typ]
                for k in range(n):
                    m = _msg(cls, typ, cols, k, int(t_ns[k] // 1000))
                    w.write(c, int(t_ns[k]), store.serialize_cdr(m, typ))
    else:
        from mcap_ros2.writer import Writer as McapWriter

        path = tmp_path / "px4.mcap"
        with path.open("wb") as f:
            w2 = McapWriter(f)
            for topic, (typ, t_ns, cols) in msgs.items():
                schema = w2.register_msgdef(typ, PX4_MSGS[typ])
                for k in range(n):
                    d = _msg(store.types[typ], typ, cols, k, int(t_ns[k] // 1000))
                    body = {f.name: getattr(d, f.name) for f in dataclasses.fields(d)}
                    body = {
                        kk: (vv.tolist() if isinstance(vv, np.ndarray) else vv)
                        for kk, vv in body.items()
                    }
                    w2.write_message(
                        topic, schema, body, log_time=int(t_ns[k]), publish_time=int(t_ns[k])
                    )
            w2.finish()
    bag = load(path)
    ulog = load(dialect_logs["ulg"])
    for name in ("gyro", "accel"):
        a, b = ulog.signal(name), bag.signal(name)
        assert a is not None and b is not None
        np.testing.assert_array_equal(b.values, a.values[:n])
    assert bag.signal("thrust_cmd") is None  # no parameters, no vehicle: said, not guessed
    bag.use_vehicle(ulog.vehicle, "from the flight's ULog parameters")
    for name in ("thrust_cmd", "servo_cmd"):
        a, b = ulog.signal(name), bag.signal(name)
        assert a is not None and b is not None
        np.testing.assert_array_equal(b.values, a.values[:n])

"""The simulator flies the paper's experiments and writes standard, replayable MCAP logs."""

from __future__ import annotations

import dataclasses
import hashlib
import json
from pathlib import Path

import numpy as np
import pytest
from helpers import run_cli

from cubelog import schema as S
from cubelog.model.esc import coefficients, esc_run, geometry_terms_all, initial_state
from cubelog.model.geometry import geo_array
from cubelog.sim import kernel as K
from cubelog.sim.scenario import builtin
from cubelog.sim.simulate import mass_properties, simulate


def test_experiment1_true_com_matches_paper() -> None:
    mp = mass_properties(builtin("hover-com"))
    np.testing.assert_allclose(mp.com, [0.0175, 0.0085, -0.0430], atol=1e-12)
    assert mp.mass == pytest.approx(2.405)


def test_hover_com_converges(hover_result) -> None:  # type: ignore[no-untyped-def]
    s = hover_result.summary()
    assert not s["crashed"]
    err = np.abs(np.subtract(s["com_est_final"], s["com_true"]))
    assert np.all(err <= 0.002), err


def test_hover_com_cli_json(tmp_path: Path) -> None:
    out = tmp_path / "h.mcap"
    r = run_cli("simulate", "--scenario", "hover-com", "--seed", "1", "--out", str(out), "--json")
    assert r.returncode == 0, r.stderr
    s = json.loads(r.stdout)
    assert set(s) == {
        "scenario",
        "duration_s",
        "crashed",
        "com_true",
        "com_est_final",
        "max_abs_roll_rad",
        "max_abs_pitch_rad",
        "servo_saturated_s",
    }
    assert s["crashed"] is False
    assert max(abs(a - b) for a, b in zip(s["com_est_final"], s["com_true"], strict=True)) <= 0.002
    assert out.stat().st_size > 1_000_000


def test_transport_without_estimate_fails() -> None:
    s = simulate(dataclasses.replace(builtin("transport", "off"), seed=1)).summary()
    assert s["servo_saturated_s"] > 0
    assert s["crashed"] or max(s["max_abs_roll_rad"], s["max_abs_pitch_rad"]) > 0.05


def test_transport_with_estimate_holds_attitude() -> None:
    s = simulate(dataclasses.replace(builtin("transport", "on"), seed=1)).summary()
    assert not s["crashed"]
    assert max(s["max_abs_roll_rad"], s["max_abs_pitch_rad"]) <= 0.05


def test_same_seed_same_bytes(tmp_path: Path) -> None:
    digests = []
    for name in ("a.mcap", "b.mcap"):
        out = tmp_path / name
        r = run_cli(
            "simulate",
            "--scenario",
            "hover-com",
            "--seed",
            "3",
            "--duration",
            "20",
            "--out",
            str(out),
            "--quiet",
        )
        assert r.returncode == 0, r.stderr
        digests.append(hashlib.sha256(out.read_bytes()).hexdigest())
    assert digests[0] == digests[1]


def test_onboard_estimate_replays_bit_exactly(hover_result) -> None:  # type: ignore[no-untyped-def]
    """The ESC step on the logged inputs reproduces the onboard estimate to the last bit."""
    r = hover_result
    sc = r.scenario
    n = r.steps
    geo = geo_array(sc.params.vehicle)
    tg, fo = geometry_terms_all(
        np.ascontiguousarray(r.col(K.O_C1, 4)), np.ascontiguousarray(r.col(K.O_SERVO_MEAS, 2)), geo
    )
    active = r.time_s >= sc.esc_start
    out = [np.empty((n, 3)) for _ in range(4)]
    esc_run(
        initial_state(sc.params.esc.p0),
        coefficients(sc.params.esc, r.dt_ns * 1e-9),
        np.ascontiguousarray(r.col(K.O_GYRO, 3)),
        tg,
        fo,
        np.ascontiguousarray(r.col(K.O_DITHER, 3)),
        active,
        np.zeros((1, 3)),
        *out,
        1,
    )
    assert np.max(np.abs(out[0] - r.col(K.O_PHAT, 3))) == 0.0


def test_log_opens_with_standard_ros2_decoder(hover_mcap: Path) -> None:
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory

    with hover_mcap.open("rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        summary = reader.get_summary()
        assert summary is not None
        assert reader.get_header().profile == "ros2"
        channels = {c.topic: c for c in summary.channels.values()}
        schemas = {s.id: s for s in summary.schemas.values()}
        for spec in S.TOPICS:
            assert spec.name in channels, spec.name
            ch = channels[spec.name]
            assert ch.message_encoding == "cdr"
            assert schemas[ch.schema_id].name == spec.type
            assert schemas[ch.schema_id].encoding == "ros2msg"
        meta = {m.name: m.metadata for m in reader.iter_metadata()}
        assert "cubelog.vehicle" in meta and "cubelog.scenario" in meta
        assert "esc" in meta["cubelog.scenario"]["toml"]
        seen: dict[str, object] = {}
        for _schema, channel, _message, ros in reader.iter_decoded_messages(
            topics=[S.IMU.name, S.THRUST_CMD.name, S.COM_EST.name, S.WRENCH_DES.name]
        ):
            seen.setdefault(channel.topic, ros)
            if len(seen) == 4:
                break
    imu = seen[S.IMU.name]
    assert imu.header.frame_id == S.BODY_FRAME  # type: ignore[attr-defined]
    assert abs(imu.linear_acceleration.z + 9.81) < 0.5  # type: ignore[attr-defined]
    thrust = seen[S.THRUST_CMD.name]
    assert list(thrust.name) == list(S.THRUST_JOINTS)  # type: ignore[attr-defined]
    assert sum(thrust.effort) == pytest.approx(2.405 * 9.81, rel=0.05)  # type: ignore[attr-defined]


def test_log_records_estimator_inputs_at_control_rate(hover_mcap: Path, hover_result) -> None:  # type: ignore[no-untyped-def]
    from mcap.reader import make_reader

    with hover_mcap.open("rb") as f:
        summary = make_reader(f).get_summary()
    assert summary is not None and summary.statistics is not None
    counts = summary.statistics.channel_message_counts
    by_topic = {c.topic: counts[c.id] for c in summary.channels.values()}
    n = hover_result.steps
    for spec in (S.IMU, S.THRUST_CMD, S.SERVO_CMD, S.WRENCH_DES, S.DITHER, S.COM_EST):
        assert by_topic[spec.name] == n
    assert by_topic[S.SERVO_MEAS.name] == n // 5
    assert by_topic[S.MOCAP_POSE.name] == n // 10


@pytest.mark.parametrize(
    ("args", "needle"),
    [
        (["--scenario", "loiter"], "Invalid value for '--scenario'"),
        (["--duration", "-5"], "--duration must be positive"),
        (["--scenario-file", "MALFORMED"], "malformed TOML"),
        (["--out", "/proc/forbidden/x.mcap"], "does not exist"),
    ],
)
def test_bad_input_one_line_exit_2(tmp_path: Path, args: list[str], needle: str) -> None:
    bad = tmp_path / "bad.toml"
    bad.write_text("duration = [1,\n")
    args = [str(bad) if a == "MALFORMED" else a for a in args]
    if "--out" not in args:
        args += ["--out", str(tmp_path / "x.mcap")]
    r = run_cli("simulate", *args)
    assert r.returncode == 2
    assert needle in r.stderr
    assert "Traceback" not in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1


@pytest.mark.parametrize("target", ["/proc/cubelog-test.mcap", "/dev/null/x.mcap", "DIR"])
def test_unwritable_output(tmp_path: Path, target: str) -> None:
    out = str(tmp_path) if target == "DIR" else target
    r = run_cli("simulate", "--duration", "1", "--out", out)
    assert r.returncode == 2, r.stderr
    assert out in r.stderr and "Traceback" not in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1


@pytest.mark.parametrize(
    ("table", "needle"),
    [
        ("[sensors]\nservo_quantum = 0.0\n", "sensors.servo_quantum must be positive"),
        ("[vehicle]\nservo_tau = 0.0\n", "vehicle.servo_tau must be positive"),
        ("[vehicle]\nrotor_tau = -0.01\n", "vehicle.rotor_tau must be positive"),
    ],
)
def test_zero_divisor_parameters_refused(tmp_path: Path, table: str, needle: str) -> None:
    """Values the compiled loop divides by are refused in one line, before any flight."""
    scenario = tmp_path / "s.toml"
    scenario.write_text('base = "hover-com"\nduration = 1.0\n' + table)
    out = tmp_path / "x.mcap"
    r = run_cli("simulate", "--scenario-file", str(scenario), "--out", str(out))
    assert r.returncode == 2, r.stderr
    assert needle in r.stderr and "Traceback" not in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1
    assert not out.exists()

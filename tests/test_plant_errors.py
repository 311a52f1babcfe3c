"""The true plant's model errors (scenario [plant_errors]): each changes the plant as documented,
the neutral defaults change nothing, the log records the truth, and the bench draws and scores
them."""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
from pathlib import Path

import numpy as np
import pytest
from helpers import run_cli

from cubelog import schema as S
from cubelog.compare.bench import draw_runs, parse_vary
from cubelog.compare.bench_scores import aggregate_scores, run_scores
from cubelog.compare.disturbances import REALISTIC, parse_disturbances
from cubelog.errors import ConfigError
from cubelog.log.flightlog import load
from cubelog.model.geometry import geo_array
from cubelog.model.params import PlantErrors
from cubelog.model.plant import X_OMEGA, X_SERVO, X_SIZE, X_THRUST, plant_constants, plant_step
from cubelog.sim import kernel as K
from cubelog.sim.logs import sim_meta, sim_topics, write_sim_log
from cubelog.sim.scenario import Scenario, builtin, load_scenario
from cubelog.sim.simulate import SimResult, mass_properties, simulate


def hover(duration: float = 8.0, **errors: object) -> Scenario:
    """Experiment 1's hover without the ESC (the nominal CoM is flown), short."""
    sc = dataclasses.replace(builtin("hover-com", esc="off"), duration=duration, seed=3)
    return dataclasses.replace(sc, plant_errors=PlantErrors(**errors))  # type: ignore[arg-type]


def tail_mean(res: SimResult, col: int, width: int, seconds: float = 2.0) -> np.ndarray:  # type: ignore[type-arg]
    n = int(seconds * res.scenario.rates.control)
    return np.asarray(res.col(col, width)[-n:].mean(axis=0))


@pytest.fixture(scope="module")
def nominal() -> SimResult:
    return simulate(hover())


def test_neutral_plant_errors_table_writes_the_same_log(tmp_path: Path) -> None:
    """A [plant_errors] table at its defaults gives the byte-identical log of no table at all:
    no plant_truth record, no plant_errors in the scenario record."""
    neutral = "\n".join(
        [
            "[plant_errors]",
            "inertia_scale = [1.0, 1.0, 1.0]",
            "inertia_products = [0.0, 0.0, 0.0]",
            "thrust_gains = [1.0, 1.0, 1.0, 1.0]",
            "torque_bias = [0.0, 0.0, 0.0]",
            "gyro_bias = [0.0, 0.0, 0.0]",
            "rotor_tau_scale = 1.0",
            "servo_tau_scale = 1.0",
            "servo_offset = [0.0, 0.0]",
            "imu_time_jitter = 0.0",
        ]
    )
    head = 'base = "hover-com"\nduration = 3.0\nseed = 5\n'
    digests = []
    for i, body in enumerate((head, head + neutral + "\n")):
        toml = tmp_path / f"s{i}.toml"
        toml.write_text(body)
        sc = load_scenario(toml)
        assert sc.plant_errors.neutral
        res = simulate(sc)
        meta = sim_meta(res)
        assert "cubelog.plant_truth" not in meta.metadata
        assert "plant_errors" not in meta.metadata["cubelog.scenario"]["toml"]
        out = tmp_path / f"s{i}.mcap"
        write_sim_log(res, out)
        digests.append(hashlib.sha256(out.read_bytes()).hexdigest())
    assert digests[0] == digests[1]


def test_uniform_thrust_gains_equal_thrust_scale() -> None:
    """Four equal per-thruster gains are the uniform vehicle.thrust_scale, bit for bit."""
    sc = hover(3.0)
    by_scale = dataclasses.replace(
        sc,
        params=dataclasses.replace(
            sc.params, vehicle=dataclasses.replace(sc.params.vehicle, thrust_scale=0.95)
        ),
    )
    by_gains = dataclasses.replace(sc, plant_errors=PlantErrors(thrust_gains=(0.95,) * 4))
    a, b = simulate(by_scale), simulate(by_gains)
    np.testing.assert_array_equal(a.out, b.out)
    assert not np.array_equal(a.out, simulate(sc).out)


def test_torque_bias_shifts_the_torque_command(nominal: SimResult) -> None:
    """The attitude loop's steady torque command moves by -bias, the vehicle stays level (the
    flight starts trimmed, the integrators holding the bias)."""
    bias = (0.02, -0.015, 0.01)
    res = simulate(hover(torque_bias=bias))
    shift = tail_mean(res, K.O_TDES, 3) - tail_mean(nominal, K.O_TDES, 3)
    np.testing.assert_allclose(shift, -np.array(bias), atol=1e-3)
    assert np.max(np.abs(res.col(K.O_EULER, 2))) < 3e-3


def test_thrust_gain_changes_the_hover_thrust_split(nominal: SimResult) -> None:
    """A thruster that gives 6 % less needs 1/0.94 of its command for the same true thrust;
    the others keep theirs."""
    gains = (0.94, 1.0, 1.0, 1.0)
    res = simulate(hover(12.0, thrust_gains=gains))
    base = tail_mean(simulate(hover(12.0)), K.O_C1, 4)
    c1 = tail_mean(res, K.O_C1, 4)
    np.testing.assert_allclose(c1 * np.array(gains), base, rtol=5e-3)
    assert c1[0] > base[0] * 1.05


def test_gyro_bias_appears_in_the_logged_gyro(nominal: SimResult) -> None:
    extra = (0.003, -0.002, 0.001)
    res = simulate(hover(gyro_bias=extra))
    imu = {t.name: t for t in sim_topics(res)}[S.IMU.name]
    n = 4000
    mean = np.array([imu.columns[f"angular_velocity.{a}"][-n:].mean() for a in "xyz"])
    total = np.add(res.scenario.params.sensors.gyro_bias, extra)
    np.testing.assert_allclose(mean, total, atol=3e-4)
    base = {t.name: t for t in sim_topics(nominal)}[S.IMU.name]
    base_mean = np.array([base.columns[f"angular_velocity.{a}"][-n:].mean() for a in "xyz"])
    np.testing.assert_allclose(mean - base_mean, extra, atol=3e-4)


def test_imu_time_jitter_std_and_order(nominal: SimResult) -> None:
    """The logged IMU stamps scatter with the given std around the (offset) sample times, stay
    in order, and the flight itself is unchanged."""
    sc = dataclasses.replace(hover(imu_time_jitter=1e-4), imu_time_offset=0.004)
    res = simulate(sc)
    np.testing.assert_array_equal(res.out, nominal.out)
    imu = {t.name: t for t in sim_topics(res)}[S.IMU.name]
    err = (imu.time_ns - res.time_ns) * 1e-9
    assert np.mean(err) == pytest.approx(0.004, abs=5e-6)
    assert np.std(err) == pytest.approx(1e-4, rel=0.05)
    assert np.all(np.diff(imu.time_ns) > 0)


def test_servo_offset_shifts_the_measured_tilt() -> None:
    """The true tilt is the encoder angle plus the offset, so in hover the logged (encoder)
    angle settles at the nominal tilt minus the offset (slowly: the position integrator)."""
    off = (0.01, -0.008)
    res = simulate(hover(20.0, servo_offset=off))
    base = simulate(hover(20.0))
    shift = tail_mean(res, K.O_SERVO_MEAS, 2) - tail_mean(base, K.O_SERVO_MEAS, 2)
    np.testing.assert_allclose(shift, -np.array(off), atol=1e-3)


def test_rotor_and_servo_lag_scales() -> None:
    """A step of the commands reaches 1 - 1/e after the TRUE time constants."""
    sc = hover(rotor_tau_scale=1.5, servo_tau_scale=0.7)
    v = sc.params.vehicle
    mp = mass_properties(sc)
    h = 1e-4
    k = plant_constants(v, mp.mass, h, sc.plant_errors)
    geo = geo_array(v)
    x = np.zeros(X_SIZE)
    x[6] = 1.0
    c1 = np.full(4, 5.0)
    c2 = np.full(2, 0.01)
    inv = np.linalg.inv(mp.inertia)
    tau_r, tau_s = 1.5 * v.rotor_tau, 0.7 * v.servo_tau
    t = 0.0
    rotor_at = servo_at = None
    while t < 0.1:
        plant_step(x, c1, c2, h, k, mp.inertia, inv, mp.com, geo)
        t += h
        if rotor_at is None and x[X_THRUST] >= 5.0 * (1 - math.exp(-1)):
            rotor_at = t
        if servo_at is None and x[X_SERVO] >= 0.01 * (1 - math.exp(-1)):
            servo_at = t
    assert rotor_at == pytest.approx(tau_r, abs=2 * h)
    assert servo_at == pytest.approx(tau_s, abs=2 * h)


def test_true_inertia_and_torque_drive_the_rigid_body() -> None:
    """The scaled diag and the products replace the bare vehicle's inertia (the payload's share
    stays), and the plant's angular acceleration is J_true^-1 times the torque bias."""
    scale, prod, bias = (1.3, 0.8, 1.1), (0.002, -0.001, 0.0015), (0.01, 0.02, -0.01)
    sc = hover(inertia_scale=scale, inertia_products=prod, torque_bias=bias)
    mp, mp0 = mass_properties(sc), mass_properties(hover())
    model = np.array(sc.params.vehicle.inertia)
    delta = np.diag(model * (np.array(scale) - 1.0))
    delta[0, 1] = delta[1, 0] = prod[0]
    delta[0, 2] = delta[2, 0] = prod[1]
    delta[1, 2] = delta[2, 1] = prod[2]
    np.testing.assert_allclose(mp.inertia - mp0.inertia, delta, atol=1e-15)
    v = sc.params.vehicle
    k = plant_constants(v, mp.mass, 1e-4, sc.plant_errors)
    x = np.zeros(X_SIZE)
    x[6] = 1.0
    zero4, zero2 = np.zeros(4), np.zeros(2)
    plant_step(
        x, zero4, zero2, 1e-4, k, mp.inertia, np.linalg.inv(mp.inertia), mp.com, geo_array(v)
    )
    np.testing.assert_allclose(mp.inertia @ (x[X_OMEGA : X_OMEGA + 3] / 1e-4), bias, rtol=1e-9)


def test_log_records_the_plant_truth(tmp_path: Path) -> None:
    errors = PlantErrors(
        thrust_gains=(0.94, 1.0, 1.02, 1.0),
        torque_bias=(0.02, 0.0, 0.0),
        gyro_bias=(0.001, 0.0, 0.0),
        servo_offset=(0.005, 0.0),
    )
    sc = dataclasses.replace(hover(3.0), plant_errors=errors)
    res = simulate(sc)
    out = tmp_path / "t.mcap"
    write_sim_log(res, out)
    log = load(out)
    truth = json.loads(log.meta.metadata["cubelog.plant_truth"]["json"])
    assert truth["thrust_gains"] == [0.94, 1.0, 1.02, 1.0]
    assert truth["torque_bias_n_m"] == [0.02, 0.0, 0.0]
    assert truth["gyro_bias_rad_s"][0] == pytest.approx(sc.params.sensors.gyro_bias[0] + 0.001)
    np.testing.assert_allclose(truth["inertia_kg_m2"], res.mass.inertia)
    np.testing.assert_allclose(truth["com_m"], res.mass.com)
    # The onboard parameters stay nominal.
    assert "plant_errors" not in log.meta.metadata["cubelog.vehicle"]["toml"]
    assert "[plant_errors]" in log.meta.metadata["cubelog.scenario"]["toml"]


@pytest.mark.parametrize(
    ("body", "needle"),
    [
        ("thrust_gains = [1.0, 1.0]", "plant_errors.thrust_gains"),
        ("thrust_gains = [1.0, 1.0, 0.0, 1.0]", "plant_errors.thrust_gains"),
        ("inertia_scale = [1.0, -1.0, 1.0]", "plant_errors.inertia_scale"),
        ("inertia_products = [0.05, 0.0, 0.0]", "positive definite"),
        ('rotor_tau_scale = "slow"', "plant_errors.rotor_tau_scale"),
        ("servo_offset = [0.5, 0.0]", "plant_errors.servo_offset"),
        ("imu_time_jitter = -0.001", "plant_errors.imu_time_jitter"),
        ("wind = 3.0", "plant_errors.wind"),
    ],
)
def test_bad_plant_errors_one_line(tmp_path: Path, body: str, needle: str) -> None:
    toml = tmp_path / "bad.toml"
    toml.write_text(f'base = "hover-com"\nduration = 2.0\n[plant_errors]\n{body}\n')
    with pytest.raises(ConfigError):
        load_scenario(toml)
    r = run_cli("simulate", "--scenario-file", str(toml), "--out", str(tmp_path / "x.mcap"))
    assert r.returncode == 2 and needle in r.stderr and "Traceback" not in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1


def test_bench_disturbance_draws() -> None:
    """Reproducible, inside the documented ranges, independent of which others are drawn, and
    neutral unless selected (the default bench flies the nominal plant)."""
    real = draw_runs(6, 11, parse_vary("payload,noise") + parse_disturbances("realistic"))
    assert real == draw_runs(6, 11, parse_vary("payload,noise") + REALISTIC)
    for s in real:
        e = s.plant_errors
        assert all(0.8 <= v <= 1.3 for v in e.inertia_scale)
        assert all(abs(v) <= 0.002 for v in e.inertia_products)
        assert all(0.94 <= v <= 1.06 for v in e.thrust_gains)
        assert all(abs(v) <= 0.02 for v in e.torque_bias)
        assert 0.5 <= e.rotor_tau_scale <= 1.5 and 0.7 <= e.servo_tau_scale <= 1.3
        assert all(abs(v) <= 0.01 for v in e.servo_offset)
        assert 0 <= e.imu_time_jitter <= 3e-4
        assert 0.95 <= s.thrust_scale <= 1.05 and 0 <= s.time_offset_ms <= 10
    assert len({s.plant_errors.torque_bias for s in real}) == 6
    only = draw_runs(6, 11, ("torque-bias",))
    for a, b in zip(only, real, strict=True):
        assert a.plant_errors == PlantErrors(torque_bias=b.plant_errors.torque_bias)
    assert all(s.plant_errors.neutral for s in draw_runs(4, 11, parse_vary(None)))
    with pytest.raises(ConfigError):
        parse_disturbances("torque-bias,wind")


def test_run_scores_take_the_estimate_20s_after_the_dither() -> None:
    t = np.arange(0, 40_000, 10, dtype=np.int64) * 1_000_000  # 0 .. 400 s at 100 Hz
    com = np.zeros((len(t), 3))
    truth = np.array([0.01, 0.0, 0.0])
    start = int(t[0]) + 5_000_000_000
    at20 = np.searchsorted(t, start + 20_000_000_000)
    com[:, 0] = 0.01 + np.arange(len(t)) * 1e-6  # error grows 1 um per row
    summary = {
        "observable": [True, True, False],
        "convergence_s": 30.0,
        "ci95_mm": [1.0, None, None],
    }
    row = run_scores(summary, t, com, truth, start)
    assert row["error_20s_mm_x"] == pytest.approx(at20 * 1e-3)
    assert row["final_error_mm_x"] == pytest.approx((len(t) - 1) * 1e-3)
    assert row["error_20s_mm_z"] is None and row["ci95_mm_y"] is None
    assert row["dither_start_s"] == pytest.approx(5.0)


def _rows(
    name: str, errs_x: list[float], ci: list[float | None], conv: list[float | None]
) -> list[dict[str, object]]:
    rows = []
    for ex, c, cv in zip(errs_x, ci, conv, strict=True):
        rows.append(
            {
                "estimator": name,
                "convergence_s_no_truth": cv,
                "observable_x": True,
                "observable_y": True,
                "observable_z": False,
                "final_error_mm_x": ex,
                "final_error_mm_y": 0.1,
                "final_error_mm_z": None,
                "error_20s_mm_x": 2 * ex,
                "error_20s_mm_y": 0.2,
                "error_20s_mm_z": None,
                "ci95_mm_x": c,
                "ci95_mm_y": c,
                "ci95_mm_z": None,
            }
        )
    return rows


def test_aggregate_scores_on_a_known_table() -> None:
    errs = [float(v) * (-1) ** v for v in range(101)]  # |error| 0..100 mm on x
    rows = _rows("a", errs, [10.0] * 101, [None] * 100 + [12.0])
    rows += _rows("b", [0.5, -1.5, 3.0, 0.2], [None] * 4, [20.0, None, 20.0, None])
    rows += _rows("c", [0.5, -1.5, 3.0, 0.2], [1.0] * 4, [20.0, None, 20.0, None])
    s = aggregate_scores(rows)
    assert s["a"]["p95_error_mm"][0] == pytest.approx(95.0)
    assert s["a"]["p95_error_20s_mm"][0] == pytest.approx(190.0)
    assert s["a"]["p95_error_mm"][1] == pytest.approx(0.1) and s["a"]["p95_error_mm"][2] is None
    # x holds the truth for |error| <= 10 (11 runs), y always (101): 112 of 202 pairs.
    assert s["a"]["coverage95"] == pytest.approx(112 / 202)
    assert s["a"]["false_convergence"] == pytest.approx(1 / 101)  # the last run: 100 mm off
    assert s["b"]["coverage95"] is None and s["b"]["coverage_pairs"] == 0
    assert s["b"]["false_convergence"] == pytest.approx(0.25)  # run 2: converged, 3 mm off
    assert s["c"]["coverage95"] == pytest.approx(6 / 8)  # x: 0.5, 0.2 held; y: all four


def test_plant_errors_toml_round_trip(tmp_path: Path) -> None:
    """A scenario's plant errors survive its own TOML (the log's scenario record), and the
    documented example file gives them."""
    sc = dataclasses.replace(
        builtin("transport", "on"),
        plant_errors=PlantErrors(
            inertia_scale=(1.3, 0.9, 1.1),
            thrust_gains=(0.94, 1.0, 1.01, 1.0),
            servo_offset=(0.004, -0.002),
            imu_time_jitter=2e-4,
        ),
    )
    path = tmp_path / "s.toml"
    path.write_text(sc.to_toml())
    assert load_scenario(path) == sc
    example = load_scenario(Path(__file__).resolve().parents[1] / "docs/scenario-example.toml")
    assert example.plant_errors.thrust_gains == (0.94, 1.0, 1.0, 1.0)
    assert example.plant_errors.torque_bias == (0.02, 0.0, 0.0)


def test_bench_cli_disturbances(tmp_path: Path) -> None:
    """``--disturbances`` draws the plant errors into the table and ``--json`` carries the
    scores per estimator; a bad name is one line."""
    r = run_cli(
        "bench",
        "--runs",
        "2",
        "--seed",
        "1",
        "--duration",
        "25",
        "-e",
        "kf",
        "--disturbances",
        "torque-bias,thrust-gains",
        "--json",
        "--out",
        str(tmp_path),
    )
    assert r.returncode == 0, r.stderr
    d = json.loads(r.stdout)
    assert d["vary"] == ["payload", "noise", "torque-bias", "thrust-gains"]
    s = d["scores"]["kf"]
    assert s["runs"] == 2 and len(s["p95_error_mm"]) == 3 and len(s["p95_error_20s_mm"]) == 3
    assert set(s) >= {"coverage95", "false_convergence"}
    import pandas as pd

    t = pd.read_csv(tmp_path / "runs.csv")
    assert (t["pe_torque_bias_0"] != 0).all() and (t["pe_thrust_gains_0"] != 1).all()
    assert (t["pe_inertia_scale_0"] == 1).all() and (t["thrust_scale"] == 1).all()
    bad = run_cli("bench", "--runs", "1", "--disturbances", "wind", "--out", str(tmp_path))
    assert bad.returncode == 2 and "wind" in bad.stderr and "Traceback" not in bad.stderr
    assert len(bad.stderr.strip().splitlines()) == 1

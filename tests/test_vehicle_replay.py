"""The estimators on any vehicle: the general path equals the cube's compiled one on the cube; a
simulated quad-x flight (MCAP, with a known CoM offset) replays to x and y within 1 mm with z
reported unobservable and the thrust-ratio caveat printed; a hexa's six thrust columns run the
same estimators; the ESC and the allocation replay say when a vehicle lacks the paper's structure.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest
from helpers import run_cli

from cubelog.errors import MappingError, ReplayError
from cubelog.log.flightlog import load_for_replay
from cubelog.replay.actuators import actuator_terms
from cubelog.replay.allocation import replay_allocation
from cubelog.replay.ident import IdentEstimator
from cubelog.replay.ident_data import Preparer
from cubelog.replay.inputs import ReplayInputs, build_inputs
from cubelog.replay.kf import KfEstimator
from cubelog.replay.run import params_for_log, replay
from cubelog.vehicle import cube
from cubelog.vehicle.file import resolve_vehicle, vehicle_from_log

# A known CoM offset: 0.1 kg at [60, -40, -50] mm on the 1.5 kg quad-x: [3.75, -2.5, -3.125] mm.
SCENARIO = """
base = "hover-com"
name = "quad-com"
duration = 40.0
seed = 3

[payload]
mass = 0.1
position = [0.06, -0.04, -0.05]
"""
TRUTH = np.array([0.1 * 0.06, -0.1 * 0.04, -0.1 * 0.05]) / 1.6


@pytest.fixture(scope="module")
def quad_mcap(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A quad-x flight written by ``cubelog simulate --vehicle quad-x`` as MCAP."""
    d = tmp_path_factory.mktemp("quad")
    sc = d / "quad.toml"
    sc.write_text(SCENARIO, encoding="utf-8")
    out = d / "quad.mcap"
    proc = run_cli("simulate", "--scenario-file", str(sc), "--vehicle", "quad-x", "-o", str(out))
    assert proc.returncode == 0, proc.stderr
    assert "vehicle quad-x" in proc.stdout and "crashed         no" in proc.stdout
    return out


def test_the_general_path_equals_the_cube_kernels_on_the_cube(hover_mcap: Path) -> None:
    log = load_for_replay(hover_mcap)
    params, _ = params_for_log(log)
    inputs = build_inputs(log, params)
    generic = dataclasses.replace(cube(params.vehicle), structure="generic")
    gen_inputs = dataclasses.replace(inputs, vehicle=generic)
    tg0, f0 = actuator_terms(inputs.thrust, inputs.servo, params)
    tg1, f1 = actuator_terms(gen_inputs.thrust, gen_inputs.servo, params, generic)
    assert np.max(np.abs(tg1 - tg0)) < 1e-12 and np.max(np.abs(f1 - f0)) < 1e-12
    p0, p1 = Preparer(inputs, params), Preparer(gen_inputs, params)
    assert p0.vehicle is None and p1.vehicle is generic
    for lag in (0.0, 0.02):
        r0, r1 = p0.regressors(lag), p1.regressors(lag)
        for name in ("force", "moment", "dforce", "dmoment"):
            assert np.max(np.abs(getattr(r1, name) - getattr(r0, name))) < 1e-12, name
    kf0 = KfEstimator().run(inputs, params)
    kf1 = KfEstimator().run(gen_inputs, params)
    assert np.max(np.abs(kf1.trace.com - kf0.trace.com)) < 1e-9
    assert kf1.observable == kf0.observable


def test_quad_x_flight_replays_x_and_y_within_1_mm(quad_mcap: Path) -> None:
    for est in ("ident", "kf"):
        proc = run_cli("replay", str(quad_mcap), "--estimator", est, "--json", "-q")
        assert proc.returncode == 0, proc.stderr
        s = json.loads(proc.stdout)
        assert s["vehicle"] == "quad-x"
        np.testing.assert_allclose(s["com_true"], TRUTH, atol=1e-12)
        err = np.array(s["com"][:2]) - TRUTH[:2]
        assert np.all(np.abs(err) < 1e-3), (est, err)
        assert all(c is not None and 0 < c < 5.0 for c in s["ci95_mm"][:2])
        assert s["com"][2] is None and s["ci95_mm"][2] is None and not s["observable"][2]
        assert s["observable"][:2] == [True, True]
        reasons = [
            w for w in s["warnings"] if w.startswith("z of the CoM is not observable: every")
        ]
        assert len(reasons) == 1 and "points along body z" in reasons[0]
        assert sum(w.startswith("caveat:") for w in s["warnings"]) == 1
        b = s["balance"]
        # the payload sits front-left (+x, -y): motor 3 of PX4's quad-x works hardest
        assert b["hardest_motor"] == "3" and b["hardest_motor_excess_pct"] > 0
        assert b["com_offset_mm"] == pytest.approx(1000 * np.hypot(*TRUTH[:2]), abs=1.0)
        assert len(b["mean_relative_thrust"]) == 4
    text = run_cli("replay", str(quad_mcap), "--estimator", "ident", "-q")
    assert text.returncode == 0
    assert "balance         CoM" in text.stdout and "motor 3 works hardest" in text.stdout
    caveats = [ln for ln in text.stderr.splitlines() if "caveat:" in ln]
    assert len(caveats) == 1 and "look exactly like a CoM offset" in caveats[0]
    assert "n/a]" in text.stdout  # z printed as not available, not as a number


def test_quad_x_as_px4_would_log_it_replays_x_and_y_within_1_mm(tmp_path: Path) -> None:
    """The same quad-x flight written as a PX4 ULog (its own topics, normalised motor outputs,
    CA_* parameters): the vehicle comes from the log's parameters, no mapping, no vehicle file;
    x and y within 1 mm, z unobservable, the thrust-ratio caveat printed."""
    sc = tmp_path / "quad.toml"
    sc.write_text(SCENARIO, encoding="utf-8")
    out = tmp_path / "quad.ulg"
    proc = run_cli(
        "simulate", "--scenario-file", str(sc), "--vehicle", "quad-x", "--format", "ulog",
        "--dialect", "px4", "-o", str(out),
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr
    info = json.loads(run_cli("info", str(out), "--json").stdout)
    assert info["vehicle_from_log"][0].startswith("vehicle: PX4 multirotor from PX4 parameters")
    assert info["missing_for_replay"] == []
    truth = ",".join(f"{v:.9f}" for v in TRUTH)
    for est in ("ident", "kf"):
        proc = run_cli("replay", str(out), "--estimator", est, "--truth", truth, "--json", "-q")
        assert proc.returncode == 0, proc.stderr
        s = json.loads(proc.stdout)
        err = np.array(s["com"][:2]) - TRUTH[:2]
        assert np.all(np.abs(err) < 1e-3), (est, err)
        assert all(c is not None and 0 < c < 5.0 for c in s["ci95_mm"][:2])
        assert s["com"][2] is None and not s["observable"][2]
        assert sum(w.startswith("caveat:") for w in s["warnings"]) == 1


def test_esc_and_allocation_say_the_quad_lacks_the_papers_structure(quad_mcap: Path) -> None:
    proc = run_cli("replay", str(quad_mcap), "--estimator", "esc", "--json", "-q")
    assert proc.returncode == 0, proc.stderr
    s = json.loads(proc.stdout)
    assert s["com"] == [None, None, None]
    notes = [w for w in s["warnings"] if "needs the paper's structure" in w]
    assert len(notes) == 1 and "'quad-x'" in notes[0]
    log = load_for_replay(quad_mcap)
    params, _ = params_for_log(log)
    with pytest.raises(ReplayError, match="allocation replay needs the paper's structure"):
        replay_allocation(log, params, vehicle_from_log(log))


def test_info_shows_the_vehicle_of_the_log(quad_mcap: Path) -> None:
    proc = run_cli("info", str(quad_mcap), "--json", "-q")
    assert proc.returncode == 0, proc.stderr
    d = json.loads(proc.stdout)
    assert d["vehicle"]["name"] == "quad-x" and len(d["vehicle"]["thrusters"]) == 4
    assert d["vehicle"]["common_thrust_axis"] == [0.0, 0.0, -1.0]
    assert d["missing_for_replay"] == []  # a quad needs no servo angles
    text = run_cli("info", str(quad_mcap), "--vehicle", "cube", "-q")
    assert "vehicle cube (cube): 4 thrusters, 2 servos" in text.stdout


def test_a_hexa_runs_the_estimators_on_its_six_thrusters() -> None:
    from cubelog.sim import multirotor_kernel as K
    from cubelog.sim.multirotor import simulate_multirotor
    from cubelog.sim.scenario import Payload, builtin

    hexa = resolve_vehicle("hexa-x")
    sc = dataclasses.replace(
        builtin("hover-com"), duration=30.0, seed=5, payload=Payload(0.1, (-0.05, 0.07, -0.04))
    )
    res = simulate_multirotor(sc, hexa)
    assert not res.crashed
    out = res.out
    inputs = ReplayInputs(
        res.time_ns,
        res.dt_ns * 1e-9,
        np.ascontiguousarray(out[:, K.O_GYRO : K.O_GYRO + 3]),
        np.ascontiguousarray(out[:, K.O_CMD : K.O_CMD + 6]),
        np.zeros((res.steps, 0)),
        np.zeros((res.steps, 3)),
        np.zeros(res.steps, dtype=bool),
        accel=np.ascontiguousarray(out[:, K.O_ACCEL : K.O_ACCEL + 3]),
        vehicle=hexa,
    )
    from cubelog.model.params import Params
    from cubelog.replay.balance import params_for_vehicle

    params, taken = params_for_vehicle(
        Params(), dataclasses.replace(hexa, mass=res.mass, inertia=tuple(map(tuple, res.inertia)))
    )
    assert taken == ["mass", "inertia"]
    for est in (KfEstimator(), IdentEstimator()):
        o = est.run(inputs, params)
        assert o.observable[:2] == (True, True), o.warnings
        assert np.all(np.abs(o.trace.com[-1, :2] - res.com[:2]) < 1e-3), (est.name, o.trace.com[-1])


def test_replay_api_reads_the_vehicle_from_the_log(quad_mcap: Path) -> None:
    log = load_for_replay(quad_mcap)
    r = replay(log, "kf")
    assert r.summary["vehicle"] == "quad-x" and r.summary["com"][2] is None
    # as the cube, the quad's log lacks the servo angles: one error naming the signal
    with pytest.raises(MappingError, match="servo_meas"):
        build_inputs(log, params_for_log(log)[0])


def test_an_unknown_thrust_scale_comes_from_the_hover(quad_mcap: Path, tmp_path: Path) -> None:
    from cubelog.replay.inputs import hover_thrust_scale

    rng = np.random.default_rng(0)
    rel = 0.3 * (4.0 + 0.2 * rng.standard_normal((5000, 4)))  # N / (1 / 0.3)
    scaled, note = hover_thrust_scale(rel, 1.6, 9.81)
    assert np.mean(scaled.sum(axis=1)) == pytest.approx(1.6 * 9.81)
    assert "identified from the hover" in note
    same, note = hover_thrust_scale(rel, float("nan"), 9.81)
    assert same is rel and "only thrust ratios are used" in note
    # a quad-x whose thrust curve has no scale: the replay says what it did, x and y still hold
    veh = tmp_path / "ratios.toml"
    veh.write_text(
        'base = "quad-x"\n[thruster_defaults.curve]\nunit = "normalized"\nmax_thrust = nan\n',
        encoding="utf-8",
    )
    proc = run_cli("replay", str(quad_mcap), "--estimator", "kf", "--vehicle", str(veh), "--json")
    assert proc.returncode == 0, proc.stderr
    s = json.loads(proc.stdout)
    assert any("identified from the hover" in w for w in s["warnings"])
    assert np.all(np.abs(np.array(s["com"][:2]) - TRUTH[:2]) < 1e-3)


def test_compare_and_report_take_the_vehicle(quad_mcap: Path, tmp_path: Path) -> None:
    proc = run_cli("compare", str(quad_mcap), "-e", "esc,kf", "--vehicle", "quad-x", "--json", "-q")
    assert proc.returncode == 0, proc.stderr
    assert "Warning" not in proc.stderr  # no numpy warning for the axis nobody observes
    c = json.loads(proc.stdout)
    assert c["esc"]["com"] == [None, None, None]
    assert any("paper's structure" in w for w in c["esc"]["warnings"])
    assert np.all(np.abs(np.array(c["kf"]["com"][:2]) - TRUTH[:2]) < 1e-3)
    out = tmp_path / "quad.html"
    proc = run_cli(
        "report", str(quad_mcap), "-o", str(out), "-e", "kf", "--vehicle", "quad-x", "-q"
    )
    assert proc.returncode == 0, proc.stderr
    html = out.read_text(encoding="utf-8")
    assert "caveat: the x/y estimates" in html
    assert "allocation replay needs the paper&#39;s structure" in html or (
        "allocation replay needs the paper's structure" in html
    )

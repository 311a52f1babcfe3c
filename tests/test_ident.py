"""The identification estimator under the model errors of a real vehicle, its intervals, and
convergence without truth (issue 9)."""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from cubelog.compare.compare import compare
from cubelog.log.flightlog import FlightLog
from cubelog.model.params import PlantErrors
from cubelog.parsers.base import ParsedLog
from cubelog.replay.inputs import build_inputs
from cubelog.replay.intervals import convergence_without_truth, hac_meat, observable_since
from cubelog.replay.run import params_for_log, replay
from cubelog.sim.logs import sim_meta, sim_topics
from cubelog.sim.scenario import Scenario, builtin, load_scenario
from cubelog.sim.simulate import simulate

REPO = Path(__file__).resolve().parents[1]

# The single disturbances at their stated sizes, and the other model errors of a real
# vehicle at the edge of their documented distributions (docs/model.md).
SINGLE: dict[str, dict[str, Any]] = {
    "inertia +30 %": {"plant_errors": {"inertia_scale": (1.3, 1.3, 1.3)}},
    "torque 0.02 N m": {"plant_errors": {"torque_bias": (0.02, -0.02, 0.0)}},
    "thruster 1 -6 %": {"plant_errors": {"thrust_gains": (0.94, 1.0, 1.0, 1.0)}},
    "thrust -5 %": {"thrust_scale": 0.95},
    "gyro bias": {"plant_errors": {"gyro_bias": (0.005, -0.005, 0.003)}},
    "rotor lag x1.5": {"plant_errors": {"rotor_tau_scale": 1.5, "servo_tau_scale": 1.3}},
    "servo offset": {"plant_errors": {"servo_offset": (0.01, -0.01)}},
    "imu 10 ms late + jitter": {"imu_time_offset": 0.01, "plant_errors": {"imu_time_jitter": 3e-4}},
}


def _with(base: Scenario, change: dict[str, Any]) -> Scenario:
    sc = base
    if "plant_errors" in change:
        sc = dataclasses.replace(sc, plant_errors=PlantErrors(**change["plant_errors"]))
    if "thrust_scale" in change:
        p = sc.params
        v = dataclasses.replace(p.vehicle, thrust_scale=change["thrust_scale"])
        sc = dataclasses.replace(sc, params=dataclasses.replace(p, vehicle=v))
    if "imu_time_offset" in change:
        sc = dataclasses.replace(sc, imu_time_offset=change["imu_time_offset"])
    return sc


def _fly(sc: Scenario, drop: tuple[str, ...] = ()) -> tuple[FlightLog, np.ndarray]:
    """Fly a scenario into an in-memory log; ``drop`` removes fields whose names start so."""
    res = simulate(sc)
    assert not res.crashed
    topics = {}
    for t in sim_topics(res):
        cols = {k: v for k, v in t.columns.items() if not k.startswith(drop)}
        topics[t.name] = dataclasses.replace(t, columns=cols) if drop else t
    log = FlightLog.from_parsed(ParsedLog("sim", "memory", topics, sim_meta(res)))
    return log, np.asarray(res.mass.com)


def _base(name: str, seconds: float) -> Scenario:
    if name == "hover-com":
        return dataclasses.replace(builtin("hover-com"), duration=seconds, seed=5)
    sc = load_scenario(REPO / "docs/scenarios/transport-moving.toml")
    return dataclasses.replace(sc, duration=seconds, seed=5)


@pytest.mark.parametrize("scenario", ["hover-com", "transport-moving"])
def test_each_disturbance_alone_within_1mm(scenario: str) -> None:
    """The recommended estimator is within 1 mm on every axis under each model error alone, and
    its interval holds the truth; the KF (model taken as exact) is not, on the worst of them."""
    base = _base(scenario, 60.0)
    kf_worst = 0.0
    for name, change in SINGLE.items():
        log, truth = _fly(_with(base, change))
        s = replay(log, "ident", truth="none").summary
        assert s["observable"] == [True, True, True], (name, s["warnings"])
        err = np.abs(np.array(s["com"]) - truth) * 1000.0
        assert np.all(err <= 1.0), (scenario, name, err)
        ci = np.array(s["ci95_mm"])
        assert np.all(ci < 2.0), (scenario, name, ci)
        if name.startswith(("torque", "thruster")):
            kf = replay(log, "kf", truth="none").summary
            kf_worst = max(kf_worst, float(np.max(np.abs(np.array(kf["com"]) - truth))) * 1000)
    assert kf_worst > 0.8, kf_worst  # the errors are big enough to matter for a fixed model


def test_nuisance_parameters_identified() -> None:
    """The gains, the torque bias and the lag come out near the truth the plant was given."""
    pe = {"thrust_gains": (0.94, 1.0, 1.0, 1.0), "torque_bias": (0.02, 0.0, -0.01)}
    log, truth = _fly(_with(_base("hover-com", 90.0), {"plant_errors": pe}))
    s = replay(log, "ident", truth="none").summary
    nu = s["nuisance"]
    g = np.array(nu["thrust_gains"])
    ratio = g / g.mean()
    want = np.array(pe["thrust_gains"]) / np.mean(pe["thrust_gains"])
    assert np.all(np.abs(ratio - want) <= 0.015), ratio
    assert abs(nu["torque_bias"][0] - 0.02) <= 0.004 and abs(nu["torque_bias"][2] + 0.01) <= 0.004
    assert 0.012 <= nu["lag_s"] <= 0.03, nu["lag_s"]
    assert np.all(np.abs(np.array(s["com"]) - truth) * 1000 <= np.array(s["ci95_mm"]) + 0.3)


def test_without_accelerometer_wider_but_honest() -> None:
    """No accelerometer: the gains cannot be identified; the interval grows and says why."""
    sc = _with(_base("hover-com", 60.0), {"plant_errors": {"thrust_gains": (0.97, 1, 1, 1)}})
    with_acc, truth = _fly(sc)
    without, _ = _fly(sc, drop=("linear_acceleration",))
    assert without.signal("accel") is None
    a = replay(with_acc, "ident", truth="none").summary
    b = replay(without, "ident", truth="none").summary
    assert any("no accelerometer" in w for w in b["warnings"])
    for i, axis in enumerate("xyz"):
        if b["ci95_mm"][i] is None:  # wider than the 5 mm gate: unobservable, and says so
            assert b["com"][i] is None
            assert any(w.startswith(f"{axis} of the CoM is not observable") for w in b["warnings"])
            continue
        assert b["ci95_mm"][i] > a["ci95_mm"][i], (a["ci95_mm"], b["ci95_mm"])
        assert abs(b["com"][i] - truth[i]) * 1000.0 <= b["ci95_mm"][i]
    assert b["ci95_mm"].count(None) < 3  # z (from the lateral dither) survives


def test_without_dither_z_unobservable() -> None:
    """A hover flown without the dither: x and y with an interval, z unobservable with why."""
    log, truth = _fly(dataclasses.replace(builtin("hover-com", esc="off"), duration=40.0, seed=6))
    s = replay(log, "ident", truth="none").summary
    assert s["observable"] == [True, True, False]
    assert s["com"][2] is None and s["ci95_mm"][2] is None
    assert any(w.startswith("z of the CoM is not observable") for w in s["warnings"])
    assert any("no vertical force variation" in w for w in s["warnings"])
    for i in (0, 1):
        assert abs(s["com"][i] - truth[i]) * 1000 <= s["ci95_mm"][i] < 5.0


def test_truth_none_esc_not_converged_on_short_hover() -> None:
    """30 s of hover-com with the truth ignored: the ESC has no interval, so no convergence
    time (it used to report 29 s while 15 mm off); ident converges by its own interval."""
    log, truth = _fly(dataclasses.replace(builtin("hover-com"), duration=30.0, seed=1))
    esc = replay(log, "esc", truth="none").summary
    assert esc["convergence_s"] is None and esc["com_true"] is None and esc["error_mm"] is None
    assert any(w.startswith("not converged") for w in esc["warnings"])
    idt = replay(log, "ident", truth="none").summary
    assert idt["convergence_s"] is not None and idt["convergence_reference"] == "own interval"
    assert idt["convergence_s"] >= max(idt["observable_since_s"])
    err = np.abs(np.array(idt["com"]) - truth) * 1000
    assert np.all(err <= 2.0), err
    with_truth = replay(log, "esc").summary
    assert with_truth["com_true"] is not None  # the log's own truth is used unless told not to


def test_compare_recommends_ident_and_says_why() -> None:
    log, _ = _fly(dataclasses.replace(builtin("hover-com"), duration=40.0, seed=2))
    params, _ = params_for_log(log)
    cmp = compare(log, ["esc", "kf", "ident"], params, truth="none")
    assert cmp.recommended == "ident"
    assert "thrust gains" in cmp.recommended_reason
    js = cmp.as_json()
    assert js["ident"]["recommended"] is True and js["kf"]["recommended"] is False
    assert js["esc"]["ci95_mm"] == [None, None, None]
    assert all(v is not None for v in js["ident"]["ci95_mm"])
    inputs = build_inputs(log, params)
    assert inputs.accel is not None and inputs.accel.shape == (len(inputs), 3)


def test_convergence_without_truth_rule() -> None:
    """The rule on a synthetic trace: converged once the interval is within 2 mm and the
    estimate stays inside the final interval; never with a final interval wider than that."""
    t = np.arange(10.0)
    com = np.zeros((10, 3))
    com[:4, 0] = 0.01  # far off until t = 4
    ci = np.full((10, 3), 0.001)
    ci[:2] = 0.003
    axes = np.array([True, True, True])
    assert convergence_without_truth(t, com, ci, axes) == 4.0
    assert convergence_without_truth(t, com, None, axes) is None
    wide = ci.copy()
    wide[-1, 1] = 0.0025
    assert convergence_without_truth(t, com, wide, axes) is None
    assert observable_since(t, ci, 0.002) == [2.0, 2.0, 2.0]
    late = ci.copy()
    late[:, 2] = 0.003
    assert observable_since(t, late, 0.002)[2] is None


def test_hac_meat_counts_correlated_blocks() -> None:
    """Positively correlated block scores give a larger variance than independent ones."""
    rng = np.random.default_rng(0)
    white = rng.standard_normal((4000, 1))
    smooth = np.convolve(white[:, 0], np.ones(3), mode="same")[:, None]
    assert hac_meat(smooth)[0, 0] > 1.8 * (smooth.T @ smooth)[0, 0]
    assert abs(hac_meat(white)[0, 0] / (white.T @ white)[0, 0] - 1.0) < 0.1


def test_log_without_dither_topics_still_replays() -> None:
    """A log with neither the dither nor the force command: ident still estimates (here from a
    dithered flight whose dither topics were left out), the ESC says why it cannot."""
    sc = dataclasses.replace(builtin("hover-com"), duration=40.0, seed=3)
    res = simulate(sc)
    gone = ("/esc/dither", "/control/wrench_desired")
    topics = {t.name: t for t in sim_topics(res) if t.name not in gone}
    log = FlightLog.from_parsed(ParsedLog("sim", "memory", topics, sim_meta(res)))
    assert log.signal("dither") is None and log.signal("wrench_des") is None
    assert log.missing_for_replay() == []
    s = replay(log, "ident", truth="none").summary
    err = np.abs(np.array(s["com"]) - np.asarray(res.mass.com)) * 1000.0
    assert np.all(err <= np.array(s["ci95_mm"])), (err, s["ci95_mm"])
    esc = replay(log, "esc", truth="none").summary
    assert esc["observable"] == [False, False, False]
    assert any("no dither and no force command" in w for w in esc["warnings"])

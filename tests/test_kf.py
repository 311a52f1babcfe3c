"""The Kalman-filter family of CoM estimators (kf, ekf, batch) on a simulated hover-com log."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from helpers import run_cli
from hypothesis import given, settings
from hypothesis import strategies as st

from cubelog.replay import ESTIMATORS, build_inputs, params_for_log, replay
from cubelog.replay.batch import BatchEstimator
from cubelog.replay.ekf import EkfEstimator, ekf_filterpy, ekf_numba
from cubelog.replay.kf import KfEstimator, kf_filterpy, kf_measurements, kf_numba, residual_noise

TRUTH = np.array([0.0175, 0.0085, -0.0430])
REPO = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def hover(hover_mcap: Path) -> dict[str, Any]:
    """The hover-com MCAP (conftest, seed 1, 150 s) read back, its parameters and inputs."""
    from cubelog.log import load

    log = load(hover_mcap)
    params, _ = params_for_log(log)
    inputs = build_inputs(log, params)
    return {"log": log, "params": params, "inputs": inputs, "path": hover_mcap}


def strict_convergence(t_s: np.ndarray, com: np.ndarray, p0: np.ndarray) -> float | None:
    """First time after which every axis stays within 2 mm and 10 % of its initial error."""
    tol = np.minimum(0.002, 0.1 * np.abs(p0 - TRUTH))
    bad = np.flatnonzero(np.any(np.abs(com - TRUTH) > tol, axis=1))
    if len(bad) == 0:
        return float(t_s[0])
    if bad[-1] == len(t_s) - 1:
        return None
    return float(t_s[bad[-1] + 1])


def test_registry() -> None:
    assert {"esc", "kf", "ekf", "batch"} <= set(ESTIMATORS)


def test_kf_accurate_and_faster_than_esc(hover: dict[str, Any]) -> None:
    log, params, inputs = hover["log"], hover["params"], hover["inputs"]
    p0 = np.asarray(params.esc.p0)
    res = {}
    for name in ("kf", "esc"):
        r = replay(log, name, params, inputs=inputs)
        t_s = (r.trace.time_ns - inputs.time_ns[0]) * 1e-9
        res[name] = (r, strict_convergence(t_s, r.trace.com, p0))
    kf, kf_conv = res["kf"]
    _, esc_conv = res["esc"]
    assert kf.summary["observable"] == [True, True, True]
    err = np.abs(np.array(kf.summary["error_mm"], dtype=float))
    assert np.all(err <= 1.0), err  # measured [0.004, 0.008, 0.18] mm
    assert kf_conv is not None and esc_conv is not None
    assert kf_conv < esc_conv, (kf_conv, esc_conv)  # measured 11.7 s vs ESC 81 s
    assert kf_conv < 30.0
    assert set(kf.trace.internals) == {"ci95", "sigma", "innovation"}
    assert kf.trace.com.shape == (len(inputs), 3)


def test_kf_fast_path_equals_filterpy(hover: dict[str, Any]) -> None:
    inputs, params = hover["inputs"], hover["params"]
    meas = kf_measurements(inputs, params)
    r, _ = residual_noise(meas.force, meas.y)
    n = 20000  # filterpy runs about 30 k steps/s: a prefix (it includes the dither start)
    x0 = np.asarray(params.esc.p0, dtype=np.float64)
    p0 = np.eye(3) * 0.05**2
    q = np.full(3, 1e-10 * inputs.dt)
    # Values only: the speed is measured (warm, alike) by benchmarks/bench_estimators.py.
    fast = kf_numba(x0, p0, q, r, meas.force[:n], meas.y[:n])
    ref = kf_filterpy(x0, p0, q, r, meas.force[:n], meas.y[:n])
    for a, b in zip(fast, ref, strict=True):
        assert np.max(np.abs(a - b)) <= 1e-9
    # the estimator's backends agree too (same data-derived R)
    sl = inputs.slice(0, 3000)
    o1 = KfEstimator(backend="numba").run(sl, params, stride=7)
    o2 = KfEstimator(backend="filterpy").run(sl, params, stride=7)
    assert np.max(np.abs(o1.trace.com - o2.trace.com)) <= 1e-9
    assert o1.observable == o2.observable


def _no_dither_hover(seconds: float) -> tuple[Any, Any]:
    """A hover flown with the ESC off (no dither), as replay inputs and parameters."""
    import dataclasses

    from cubelog.log.flightlog import FlightLog
    from cubelog.parsers.base import ParsedLog
    from cubelog.replay.inputs import build_inputs
    from cubelog.replay.run import params_for_log
    from cubelog.sim.logs import sim_meta, sim_topics
    from cubelog.sim.scenario import builtin
    from cubelog.sim.simulate import simulate

    res = simulate(dataclasses.replace(builtin("hover-com", esc="off"), duration=seconds, seed=4))
    topics = {t.name: t for t in sim_topics(res)}
    log = FlightLog.from_parsed(ParsedLog("no-dither", "memory", topics, sim_meta(res)))
    params, _ = params_for_log(log)
    return build_inputs(log, params), params


def test_kf_hover_without_dither_z_unobservable(hover: dict[str, Any]) -> None:
    inputs, params = _no_dither_hover(25.0)
    out = KfEstimator().run(inputs, params)
    assert out.observable == (True, True, False)
    assert any("z of the CoM is not observable" in n for n in out.warnings)
    err = np.abs(out.trace.com[-1] - TRUTH)
    assert err[0] <= 1e-4 and err[1] <= 1e-4  # x, y from the hover torque balance alone
    # the interval holds the unknown torque bias: wider than that error, but honest
    ci = out.trace.internals["ci95"][-1]
    assert 0.0005 < ci[0] < 0.005 and 0.0005 < ci[1] < 0.005, ci
    assert BatchEstimator().run(inputs, params).observable == (True, True, False)
    # with a free torque bias, x and y need vertical force variation (the z dither) as well
    assert EkfEstimator().run(inputs, params).observable == (False,) * 3
    # 3 s of hover (the 5 s before the dither, less the filter edges) pins nothing to 5 mm
    first = int(np.flatnonzero(hover["inputs"].active)[0])
    short = KfEstimator().run(hover["inputs"].slice(0, first), hover["params"])
    assert short.observable == (False, False, False)


@settings(max_examples=25, deadline=None)
@given(
    n=st.integers(1, 40),
    seed=st.integers(0, 2**31 - 1),
    stride=st.integers(1, 5),
    log_r=st.floats(-8.0, -2.0),
    log_q=st.floats(-14.0, -6.0),
)
def test_kf_kernel_equals_filterpy_random(
    n: int, seed: int, stride: int, log_r: float, log_q: float
) -> None:
    rng = np.random.default_rng(seed)
    force = rng.normal(0.0, 1.0, (n, 3)) + np.array([0.0, 0.0, -23.6])
    p_true = rng.normal(0.0, 0.03, 3)
    y = np.cross(force, p_true) + rng.normal(0.0, 10 ** (log_r / 2), (n, 3))
    x0 = rng.normal(0.0, 0.01, 3)
    a0 = rng.normal(0.0, 0.02, (3, 3))
    p0 = a0 @ a0.T + 1e-4 * np.eye(3)
    q = np.full(3, 10**log_q)
    r = 10**log_r * rng.uniform(0.5, 2.0, 3)
    fast = kf_numba(x0, p0, q, r, force, y, stride)
    ref = kf_filterpy(x0, p0, q, r, force, y, stride)
    # Two correct filters round apart in proportion to the innovation covariance's condition
    # number: H = [F]x has rank 2, so with a small R one eigenvalue of S = H P H' + R is R
    # itself (cond(S) ~ 1e7 at R = 1e-8; hypothesis found 1.1e-9 apart there, 2.7e-8 relative)
    fx, fy, fz = force[0]
    h = np.array([[0.0, -fz, fy], [fz, 0.0, -fx], [-fy, fx, 0.0]])
    cond = float(np.linalg.cond(h @ p0 @ h.T + np.diag(r)))
    rel = max(1e-9, 1e3 * np.finfo(np.float64).eps * cond)
    for a, b in zip(fast, ref, strict=True):  # com, sigma, innovation, final x, final P
        assert np.max(np.abs(a - b)) <= rel * max(1.0, float(np.max(np.abs(b))))


def test_kf_rejects_unknown_backend() -> None:
    with pytest.raises(ValueError, match="backend"):
        KfEstimator(backend="cuda")


def test_ekf(hover: dict[str, Any]) -> None:
    log, params, inputs = hover["log"], hover["params"], hover["inputs"]
    r = replay(log, "ekf", params, inputs=inputs)
    err = np.abs(np.array(r.summary["error_mm"], dtype=float))
    assert np.all(err <= 0.5), err  # measured [0.13, 0.25, 0.02] mm
    assert r.summary["observable"] == [True, True, True]
    t_s = (r.trace.time_ns - inputs.time_ns[0]) * 1e-9
    conv = strict_convergence(t_s, r.trace.com, np.asarray(params.esc.p0))
    assert conv is not None and conv < 60.0  # measured 46.8 s
    # diag(J) moves from J_hat toward the true inertia about the CoM (payload included)
    from cubelog.sim.scenario import builtin
    from cubelog.sim.simulate import mass_properties

    j_true = np.diag(mass_properties(builtin("hover-com")).inertia)
    j_est = r.trace.internals["inertia"][-1]
    j_hat = np.asarray(params.esc.j_hat)
    assert np.all(np.abs(j_est - j_true) < np.abs(j_hat - j_true)), (j_est, j_true)


def test_ekf_fast_path_equals_filterpy(hover: dict[str, Any]) -> None:
    inputs, params = hover["inputs"], hover["params"]
    est = EkfEstimator()
    _, dw, fo, tg = est.prepare(inputs.slice(0, 15000), params)
    x0 = np.concatenate([np.zeros(3), np.asarray(params.esc.j_hat), np.zeros(3)])
    p0 = np.diag(np.r_[np.full(3, 0.05), 0.3 * np.asarray(params.esc.j_hat), np.full(3, 0.05)])
    p0 = p0**2
    q = np.full(9, 1e-12)
    r = np.array([3e-3, 2e-3, 4e-4]) ** 2
    a = ekf_numba(x0, p0, q, r, dw, fo, tg, 3)
    b = ekf_filterpy(x0, p0, q, r, dw, fo, tg, 3)
    assert np.max(np.abs(a[0][:, :3] - b[0][:, :3])) <= 1e-9
    assert np.max(np.abs(a[0] - b[0])) <= 1e-9


def test_batch(hover: dict[str, Any]) -> None:
    log, params, inputs = hover["log"], hover["params"], hover["inputs"]
    r = replay(log, "batch", params, inputs=inputs)
    err = np.abs(np.array(r.summary["error_mm"], dtype=float))
    assert np.all(err <= 0.5), err  # measured [0.0001, 0.00003, 0.27] mm
    assert r.summary["observable"] == [True, True, True]
    out = BatchEstimator().run(inputs, params, stride=1000)
    assert out.trace.com.shape == (150, 3)
    assert np.max(np.abs(out.trace.com[-1] - r.trace.com[-1])) < 1e-5
    # the growing-window solution before the dither: z is still the prior's
    assert abs(out.trace.com[2, 2] - TRUTH[2]) > 0.005


def test_batch_smooth_inputs(hover: dict[str, Any]) -> None:
    log, params = hover["log"], hover["params"]
    inputs = build_inputs(log, params, differentiator="smooth")
    out = BatchEstimator().run(inputs, params, stride=500)
    assert "inputs.dw_ext" in out.notes[0]
    assert np.all(np.abs(out.trace.com[-1] - TRUTH) <= 5e-4)


def test_kf_short_unobservable_input(hover: dict[str, Any]) -> None:
    inputs, params = hover["inputs"], hover["params"]
    sl = inputs.slice(0, 50)
    for est in (KfEstimator(), EkfEstimator(), BatchEstimator()):
        out = est.run(sl, params)
        assert out.observable[2] is False  # no lateral force variation in 50 ms of hover
        assert len(out.trace.com) >= 1


def test_batch_on_the_shortest_log_replay_takes(hover: dict[str, Any]) -> None:
    """10 to 12 samples (build_inputs refuses fewer): the Savitzky-Golay window shrinks to fit
    the log; the fit says unobservable rather than failing."""
    inputs, params = hover["inputs"], hover["params"]
    for n in (10, 11, 12):
        out = BatchEstimator().run(inputs.slice(0, n), params)
        assert not any(out.observable) and len(out.trace.com) >= 1


def test_cli_replay_kf_json(hover: dict[str, Any]) -> None:
    proc = run_cli("replay", hover["path"], "--estimator", "kf", "--json", cwd=REPO)
    assert proc.returncode == 0, proc.stderr
    s = json.loads(proc.stdout.strip().splitlines()[-1])
    assert s["estimator"] == "kf"
    assert all(abs(e) <= 1.0 for e in s["error_mm"])
    assert s["observable"] == [True, True, True]

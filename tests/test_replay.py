"""Replay: the ESC on recorded data, its fidelity check, sweeps, results and helpful errors."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from helpers import run_cli

from cubelog.errors import MappingError
from cubelog.log import load
from cubelog.replay import ReplayResult, replay
from cubelog.replay.sweep import parse_sweep


def test_hover_com_replay_json_and_check(hover_mcap: Path) -> None:
    r = run_cli("replay", str(hover_mcap), "--estimator", "esc", "--json", "--check")
    assert r.returncode == 0, r.stderr
    s = json.loads(r.stdout)
    for key in (
        "estimator",
        "com",
        "com_true",
        "error_mm",
        "convergence_s",
        "samples",
        "check_max_diff_m",
    ):
        assert key in s
    assert s["estimator"] == "esc"
    assert all(abs(e) <= 2.0 for e in s["error_mm"])
    assert s["check_max_diff_m"] <= 1e-6
    assert s["samples"] == 150_000
    assert 20.0 < s["convergence_s"] < 150.0
    assert not any(w.startswith("log: ") for w in s["warnings"])  # an intact log: no damage


def test_check_fails_when_parameters_differ(hover_mcap: Path) -> None:
    r = run_cli("replay", str(hover_mcap), "--check", "--set", "esc_params.g1=2.0")
    assert r.returncode == 2, r.stderr
    assert "esc_params" in r.stderr and "unknown key" in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1
    r = run_cli("replay", str(hover_mcap), "--check", "--set", "esc.g1=2.0")
    assert r.returncode == 1
    assert "differs from the onboard estimate" in r.stderr


def test_replay_api_matches_onboard(hover_mcap: Path) -> None:
    log = load(hover_mcap)
    res = replay(log, check=True)
    assert res.summary["check_max_diff_m"] == 0.0
    est = log.signal("com_est")
    assert est is not None
    np.testing.assert_array_equal(res.trace.com[-1], est.values[-1])


def test_sweep_runs_as_one_batch(hover_mcap: Path) -> None:
    r = run_cli(
        "replay",
        str(hover_mcap),
        "--json",
        "--sweep",
        "g1=1,1.5,2",
        "--sweep",
        "g2=0.3,0.5,0.8",
        "--sweep",
        "q1=10,20,30",
    )
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout)
    assert out["combinations"] == 27
    rows = out["sweep"]
    base = next(x for x in rows if (x["g1"], x["g2"], x["q1"]) == (1.5, 0.5, 20.0))
    single = json.loads(run_cli("replay", str(hover_mcap), "--json").stdout)
    np.testing.assert_allclose(base["com"], single["com"], atol=1e-12)
    assert len({tuple(x["com"]) for x in rows}) == 27


def test_result_round_trip(tmp_path: Path, hover_mcap: Path) -> None:
    out = tmp_path / "r.cubelog"
    r = run_cli("replay", str(hover_mcap), "--out", str(out), "--quiet")
    assert r.returncode == 0, r.stderr
    res = ReplayResult.load(out)
    assert res.estimator == "esc"
    assert res.trace.com.shape == (150_000, 3)
    assert set(res.trace.internals) == {"gamma", "v", "delta_t"}
    assert res.to_frame().shape[0] == 150_000


def test_missing_signals_name_the_mapping(real_dir: Path) -> None:
    log = load(real_dir / "ros1" / "test2.bag")
    with pytest.raises(MappingError) as err:
        replay(log)
    msg = str(err.value)
    assert "thrust_cmd" in msg and "--mapping" in msg
    r = run_cli("replay", str(real_dir / "ros1" / "test2.bag"))
    assert r.returncode == 2 and "thrust_cmd" in r.stderr and "Traceback" not in r.stderr


def test_a_replay_of_a_damaged_log_says_so(tmp_path: Path) -> None:
    """A cut log still replays; the reader's warning goes with the result (its JSON, its saved
    file); when the damage took the signals the replay needs, the error names it."""
    whole = tmp_path / "whole.mcap"
    r = run_cli("simulate", "--duration", "30", "--out", str(whole), "--quiet")
    assert r.returncode == 0, r.stderr
    raw = whole.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(raw[: len(raw) * 3 // 4])
    r = run_cli("replay", str(cut), "--json", "--out", str(tmp_path / "cut.cubelog"))
    assert r.returncode == 0, r.stderr
    s = json.loads(r.stdout)
    assert any(w.startswith("log: file is truncated") for w in s["warnings"]), s["warnings"]
    saved = ReplayResult.load(tmp_path / "cut.cubelog")
    assert saved.summary["warnings"] == s["warnings"]
    r = run_cli("compare", str(cut), "--estimators", "esc,kf")
    assert r.returncode == 0, r.stderr
    assert r.stderr.count("log: file is truncated") == 1  # once for the log, not per estimator
    head = tmp_path / "head.mcap"
    head.write_bytes(raw[:4096])  # inside the first chunk: nothing complete is left
    r = run_cli("replay", str(head))
    assert r.returncode == 2 and "the log is damaged: file is truncated" in r.stderr, r.stderr


def test_short_log_is_not_observable(tmp_path: Path) -> None:
    out = tmp_path / "short.mcap"
    r = run_cli("simulate", "--duration", "12", "--out", str(out), "--quiet")
    assert r.returncode == 0, r.stderr
    s = json.loads(run_cli("replay", str(out), "--json").stdout)
    assert s["com"] == [None, None, None]
    assert any("not observable" in w or "no axis is observable" in w for w in s["warnings"])


def test_no_dither_on_an_axis_is_reported(hover_result, tmp_path: Path) -> None:  # type: ignore[no-untyped-def]
    from cubelog.sim import kernel as K
    from cubelog.sim.logs import write_sim_log

    r = dataclasses.replace(hover_result, out=hover_result.out.copy())
    r.out[:, K.O_DITHER + 2] = 0.0  # pretend d2 was never applied
    path = tmp_path / "nod2.mcap"
    write_sim_log(r, path)
    res = replay(load(path))
    assert res.summary["com"][0] is None and res.summary["com"][1] is None
    assert res.summary["com"][2] is not None
    assert any("x and y of the CoM are not observable" in w for w in res.summary["warnings"])


@pytest.mark.parametrize(
    ("spec", "needle"),
    [("g1", "expected NAME=v1,v2"), ("zz=1,2", "unknown parameter"), ("g1=a,b", "must be numbers")],
)
def test_bad_sweep_spec(spec: str, needle: str) -> None:
    from cubelog.errors import ConfigError

    with pytest.raises(ConfigError) as err:
        parse_sweep([spec])
    assert needle in str(err.value)


def test_unknown_estimator_and_bad_truth(hover_mcap: Path) -> None:
    r = run_cli("replay", str(hover_mcap), "--estimator", "magic")
    assert r.returncode == 2 and "unknown estimator" in r.stderr
    r = run_cli("replay", str(hover_mcap), "--truth", "1,2")
    assert r.returncode == 2 and "--truth" in r.stderr


def _without_dither_topic(path: Path) -> tuple[Any, Any]:
    from cubelog.log.flightlog import FlightLog
    from cubelog.parsers import read_log

    parsed = read_log(path)
    full = FlightLog.from_parsed(parsed)
    parsed.topics = {k: v for k, v in parsed.topics.items() if k != "/esc/dither"}
    return full, FlightLog.from_parsed(parsed)


@pytest.mark.parametrize("scenario", ["hover-com", "transport"])
def test_dither_reconstructed_without_the_topic(
    scenario: str, hover_mcap: Path, tmp_path: Path
) -> None:
    """A log without /esc/dither: the dither is found in the force command, and the replayed
    ESC lands within 1 mm per axis of the replay with the topic (half the 2 mm band that replay
    calls converged; the reconstructed phase includes the controller's response, which slows
    the ESC on z but keeps its fixed point). The KF and batch estimators match within 0.1 mm."""
    from cubelog.replay.inputs import build_inputs
    from cubelog.replay.run import params_for_log

    path = hover_mcap
    if scenario == "transport":  # its dither stops at 150 s, 47 s before the log ends
        path = tmp_path / "t-on.mcap"
        r = run_cli("simulate", "--scenario", "transport", "--esc", "on", "--out", str(path))
        assert r.returncode == 0, r.stderr
    full, bare = _without_dither_topic(path)
    assert full.signal("dither") is not None and bare.signal("dither") is None
    params, _ = params_for_log(full)
    a, b = build_inputs(full, params), build_inputs(bare, params)
    assert b.sources["dither"] == "reconstructed from wrench_des force"
    assert not b.warnings
    on_a, on_b = np.flatnonzero(a.active), np.flatnonzero(b.active)
    assert len(on_b), "no dither found"
    assert abs(on_b[0] - on_a[0]) * a.dt < 0.25  # start within a fifth of the 1.26 s period
    assert abs(on_b[-1] - on_a[-1]) * a.dt < 0.1  # stop
    # the rebuilt dither has the known amplitudes
    np.testing.assert_allclose(
        np.abs(b.dither).max(axis=0), np.abs(a.dither).max(axis=0), rtol=1e-3
    )
    with_topic = replay(full, "esc")
    without = replay(bare, "esc")
    assert without.summary["observable"] == [True, True, True]
    diff_mm = 1000 * np.abs(np.subtract(without.summary["com"], with_topic.summary["com"]))
    assert np.all(diff_mm < 1.0), diff_mm
    assert all(abs(e) < 1.5 for e in without.summary["error_mm"]), without.summary
    for name in ("kf", "batch"):
        ca, cb = replay(full, name).summary["com"], replay(bare, name).summary["com"]
        assert np.all(1000 * np.abs(np.subtract(ca, cb)) < 0.1), (name, ca, cb)


def test_force_without_dither_gives_no_dither(hover_mcap: Path) -> None:
    """An ESC-off flight has nothing at the dither frequencies: no dither, a warning per axis."""
    from cubelog.model.params import EscParams
    from cubelog.replay.inputs import reconstruct_dither

    t = np.arange(0, 60, 0.001)
    rng = np.random.default_rng(0)
    force = np.column_stack([np.sin(0.4 * t), np.cos(0.3 * t), -25 + 0.1 * np.sin(t)])
    force += rng.normal(scale=0.02, size=force.shape)
    d, note = reconstruct_dither(t, force, EscParams())
    assert not d.any()
    assert note.count("no dither") == 3
    # the same force with a 0.3/0.7 N dither from 10 s to 50 s: found, to the samples
    e = EscParams()
    on = (t >= 10) & (t < 50)
    force[on, 0] += e.a1 * np.sin(e.w1 * (t[on] - 10))
    force[on, 1] += e.a1 * np.sin(e.w1 * (t[on] - 10))
    force[on, 2] += e.a2 * np.sin(e.w2 * (t[on] - 10))
    d, note = reconstruct_dither(t, force, e)
    assert note == ""
    nz = np.flatnonzero(d.any(axis=1))
    # a sine starts at 0: the first tens of ms carry little of it
    assert abs(t[nz[0]] - 10) < 0.05 and abs(t[nz[-1]] - 50) < 0.05
    ref = np.zeros_like(d)
    ref[on] = np.column_stack(
        [e.a1 * np.sin(e.w1 * (t[on] - 10))] * 2 + [e.a2 * np.sin(e.w2 * (t[on] - 10))]
    )
    inside = (t > 10.1) & (t < 49.9)
    assert np.max(np.abs(d - ref)[inside]) < 0.02  # phase right to about 1 degree
    assert np.max(np.abs(d - ref)) < 0.1  # the edges: a few tens of ms off


def test_servo_model_lags_rate_limits_and_stops_like_the_plant() -> None:
    """The servo model replay uses on commanded angles: the plant's lag, rate limit and hard
    stops, step by step (a plain Python reference), on uneven time steps."""
    from cubelog.model.params import Params
    from cubelog.replay.inputs import servo_model

    v = Params().vehicle
    rng = np.random.default_rng(5)
    n = 3000
    t_ns = np.cumsum(rng.integers(500_000, 1_500_000, n)).astype(np.int64)
    cmd = np.zeros((n, 2))
    cmd[200:, 0] = 2.0 * v.servo_limit  # a step past the stop
    cmd[:, 1] = 0.05 * np.sin(np.arange(n) * 0.01) + 0.01 * rng.normal(size=n)
    out = servo_model(t_ns, cmd, v)

    want = np.empty_like(cmd)
    th = cmd[0].copy()
    dts = np.diff(t_ns, prepend=t_ns[0]) * 1e-9
    for k in range(n):
        for j in range(2):
            rate = min(max((cmd[k, j] - th[j]) / v.servo_tau, -v.servo_rate), v.servo_rate)
            th[j] = min(max(th[j] + rate * dts[k], -v.servo_limit), v.servo_limit)
        want[k] = th
    assert np.array_equal(out, want)
    steps = np.abs(np.diff(out[:, 0])) / dts[1:]
    assert v.servo_rate * (1 - 1e-9) <= steps.max() <= v.servo_rate * (1 + 1e-12)  # it binds
    assert out[:, 0].max() == v.servo_limit and out[-1, 0] == v.servo_limit

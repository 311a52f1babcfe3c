"""Replay: the ESC on recorded data, its fidelity check, sweeps, results and helpful errors."""

from __future__ import annotations

import dataclasses
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from cubelog.errors import MappingError
from cubelog.log import load
from cubelog.replay import ReplayResult, replay
from cubelog.replay.sweep import parse_sweep


def run_cli(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "cubelog.cli", *args], capture_output=True, text=True, timeout=600
    )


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

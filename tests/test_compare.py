"""cubelog compare and cubelog bench: estimators side by side, with and without truth."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from helpers import run_cli

from cubelog.compare.bench import draw_runs, parse_vary
from cubelog.errors import ConfigError

METRICS = (
    "com",
    "error_mm",
    "error_norm_mm",
    "rms_after_convergence_mm",
    "convergence_s",
    "peak_error_mm",
    "us_per_sample",
)


def test_compare_on_hover_com(hover_mcap: Path, tmp_path: Path) -> None:
    out = tmp_path / "cmp.cubelog"
    r = run_cli(
        "compare", str(hover_mcap), "--estimators", "esc,kf,ekf,batch", "--json", "--out", str(out)
    )
    assert r.returncode == 0, r.stderr
    d = json.loads(r.stdout)
    assert set(d) == {"esc", "kf", "ekf", "batch"}
    for m in d.values():
        assert set(METRICS) <= set(m)
    # The paper's baseline claim, measured: the KF is within 1 mm and converges sooner.
    assert all(abs(e) <= 1.0 for e in d["kf"]["error_mm"])
    assert all(abs(e) <= 2.0 for e in d["esc"]["error_mm"])
    assert d["kf"]["convergence_s"] < d["esc"]["convergence_s"]
    assert out.stat().st_size > 0


def test_compare_without_truth_says_so(hover_result, tmp_path: Path) -> None:  # type: ignore[no-untyped-def]
    import dataclasses

    from cubelog.sim.logs import sim_meta, sim_topics

    topics = [t for t in sim_topics(hover_result) if t.name != "/truth/com"]
    from cubelog.parsers import mcap

    path = tmp_path / "notruth.mcap"
    mcap.write(path, topics, sim_meta(dataclasses.replace(hover_result)))
    r = run_cli("compare", str(path), "-e", "esc,kf")
    assert r.returncode == 0, r.stderr
    assert "no truth" in r.stdout
    d = json.loads(run_cli("compare", str(path), "-e", "esc,kf", "--json").stdout)
    assert d["esc"]["error_mm"] is None and d["kf"]["error_norm_mm"] is None
    assert d["esc"]["agreement_mm"] is not None and d["esc"]["agreement_mm"] < 2.0
    r = run_cli("compare", str(path), "-e", "esc", "--truth", "0.0175,0.0085,-0.043", "--json")
    assert abs(json.loads(r.stdout)["esc"]["error_norm_mm"]) < 2.0


@pytest.mark.parametrize(
    ("args", "needle"),
    [
        (["-e", "esc,magic"], "unknown estimator 'magic'"),
        (["--truth", "a,b,c"], "--truth"),
        (["--truth", "1,2"], "--truth"),
    ],
)
def test_compare_bad_input(hover_mcap: Path, args: list[str], needle: str) -> None:
    r = run_cli("compare", str(hover_mcap), *args)
    assert r.returncode == 2 and needle in r.stderr and "Traceback" not in r.stderr


def test_compare_log_missing_signals(real_dir: Path) -> None:
    r = run_cli("compare", str(real_dir / "ulog" / "sample.ulg"), "-e", "esc,kf")
    # the PX4 quad's thrusts come from actuator_outputs through its vehicle, and its motors
    # never spun (900 us all along, disarmed on the ground): one line saying so
    assert r.returncode == 2 and "never flew" in r.stderr and len(r.stderr.splitlines()) == 1
    info = run_cli("info", str(real_dir / "ulog" / "sample.ulg"), "--json")
    assert json.loads(info.stdout)["never_flew"] is True  # info says it too


def test_bench_draws_are_reproducible() -> None:
    a = draw_runs(5, 7, parse_vary(None))
    b = draw_runs(5, 7, parse_vary(None))
    assert a == b and draw_runs(5, 8, parse_vary(None)) != a
    for s in a:
        assert 0.1 <= s.payload_mass <= 0.4 and 0.5 <= s.noise_scale <= 10
        assert all(0.7 <= j <= 1.3 for j in s.j_hat_scale)
        assert 0.95 <= s.thrust_scale <= 1.05 and 0 <= s.time_offset_ms <= 10
    only = draw_runs(3, 7, parse_vary("noise"))
    assert all(s.payload_mass == 0.2 and s.thrust_scale == 1.0 for s in only)
    with pytest.raises(ConfigError):
        parse_vary("payload,wind")


def test_bench_small_run_same_seed_same_table(tmp_path: Path) -> None:
    outs = []
    for name in ("a", "b"):
        out = tmp_path / name
        r = run_cli(
            "bench",
            "--runs",
            "2",
            "--seed",
            "3",
            "--duration",
            "20",
            "-e",
            "esc,kf",
            "--out",
            str(out),
            "--quiet",
        )
        assert r.returncode == 0, r.stderr
        outs.append(out)
    ta = pd.read_csv(outs[0] / "runs.csv").drop(columns=["sim_s", "us_per_sample"])
    tb = pd.read_csv(outs[1] / "runs.csv").drop(columns=["sim_s", "us_per_sample"])
    pd.testing.assert_frame_equal(ta, tb)
    assert len(ta) == 4 and set(ta["estimator"]) == {"esc", "kf"}
    summary = pd.read_csv(outs[0] / "summary.csv", index_col=0)
    assert {"error_norm_mm_median", "error_norm_mm_p90", "convergence_s_median"} <= set(summary)


def test_estimation_while_moving(tmp_path: Path) -> None:
    """No hover period: every estimator runs while the vehicle shuttles; the KF and batch LS
    still find the CoM within 1 mm in 60 s."""
    repo = Path(__file__).resolve().parents[1]
    log = tmp_path / "moving.mcap"
    r = run_cli(
        "simulate",
        "--scenario-file",
        str(repo / "docs/scenarios/transport-moving.toml"),
        "--duration",
        "60",
        "--out",
        str(log),
        "--quiet",
        "--json",
    )
    assert r.returncode == 0, r.stderr
    sim = json.loads(r.stdout)
    assert sim["crashed"] is False
    d = json.loads(run_cli("compare", str(log), "-e", "esc,kf,ekf,batch", "--json").stdout)
    assert set(d) == {"esc", "kf", "ekf", "batch"}
    for name in ("kf", "batch"):
        assert d[name]["error_norm_mm"] < 1.0, (name, d[name])
        # within 2 mm after a few seconds, but converged only once declared observable, i.e.
        # once its 95 % interval (which holds the unmodelled errors) is within 5 mm
        assert max(d[name]["observable_since_s"]) <= d[name]["convergence_s"] < 30.0
    # The ESC needs about 75 s to converge (docs/model.md): after 60 s of moving it has not,
    # but it reproduces the onboard ESC exactly and has covered most of the initial error.
    esc = d["esc"]
    assert esc["com"] == pytest.approx(sim["com_est_final"], abs=1e-9)
    initial_mm = 1000.0 * float(np.linalg.norm(sim["com_true"]))  # from p0 = 0
    assert esc["error_norm_mm"] < 0.25 * initial_mm, (esc, initial_mm)

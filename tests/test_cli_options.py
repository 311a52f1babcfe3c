"""The options every replaying verb shares (--params/--set/--mapping/--servo/--diff/--truth), and
the sweeps: dither parameters refused, the same observability check as a single replay."""

from __future__ import annotations

import json
import re
from pathlib import Path

import pytest
from helpers import run_cli

SHARED = ("--params", "--set", "--mapping", "--servo", "--diff", "--truth")


@pytest.mark.parametrize("verb", ["replay", "compare", "report"])
def test_every_replaying_verb_takes_the_same_options(verb: str) -> None:
    r = run_cli(verb, "--help")
    assert r.returncode == 0, r.stderr
    text = re.sub(r"\x1b\[[0-9;]*m", "", r.stdout)
    for opt in SHARED:
        assert re.search(rf"(?<![\w-]){re.escape(opt)}(?![\w-])", text), (verb, opt)


@pytest.fixture(scope="module")
def params_toml(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("params") / "gains.toml"
    path.write_text("[esc]\ng1 = 2.0\n", encoding="utf-8")
    return path


def test_params_file_reaches_replay_and_compare_alike(hover_mcap: Path, params_toml: Path) -> None:
    base = json.loads(run_cli("replay", str(hover_mcap), "--json").stdout)
    rep = run_cli("replay", str(hover_mcap), "--params", str(params_toml), "--json")
    assert rep.returncode == 0, rep.stderr
    cmp = run_cli("compare", str(hover_mcap), "-e", "esc", "--params", str(params_toml), "--json")
    assert cmp.returncode == 0, cmp.stderr
    via_set = run_cli("compare", str(hover_mcap), "-e", "esc", "--set", "esc.g1=2.0", "--json")
    assert via_set.returncode == 0, via_set.stderr
    r_com = json.loads(rep.stdout)["com"]
    assert r_com != base["com"]  # the gain changed the estimate
    assert json.loads(cmp.stdout)["esc"]["com"] == r_com
    assert json.loads(via_set.stdout)["esc"]["com"] == r_com


def test_servo_model_reaches_compare(hover_mcap: Path) -> None:
    rep = json.loads(run_cli("replay", str(hover_mcap), "--servo", "model", "--json").stdout)
    cmp = run_cli("compare", str(hover_mcap), "-e", "esc", "--servo", "model", "--json")
    assert cmp.returncode == 0, cmp.stderr
    assert json.loads(cmp.stdout)["esc"]["com"] == rep["com"]


def test_truth_none_ignores_the_logs_truth(hover_mcap: Path) -> None:
    with_truth = json.loads(run_cli("replay", str(hover_mcap), "--json").stdout)
    assert with_truth["com_true"] is not None
    r = json.loads(run_cli("replay", str(hover_mcap), "--truth", "none", "--json").stdout)
    assert r["com_true"] is None and r["error_mm"] is None
    # the ESC has no interval, so without truth it cannot say it converged
    assert r["convergence_reference"] == "none (no interval)" and r["convergence_s"] is None
    assert r["com"] == with_truth["com"]
    c = run_cli("compare", str(hover_mcap), "-e", "esc,kf", "--truth", "none")
    assert c.returncode == 0, c.stderr
    assert "--truth none" in c.stdout
    d = json.loads(
        run_cli("compare", str(hover_mcap), "-e", "esc,kf", "--truth", "none", "--json").stdout
    )
    assert d["esc"]["error_mm"] is None and d["kf"]["error_norm_mm"] is None


@pytest.mark.parametrize("verb", ["replay", "compare"])
@pytest.mark.parametrize(
    ("args", "needle"),
    [
        (["--truth", "nowhere"], "--truth"),
        (["--set", "esc.g1"], "--set"),
        (["--params", "/no/such/params.toml"], "params.toml"),
    ],
)
def test_bad_shared_options_are_one_line(
    hover_mcap: Path, verb: str, args: list[str], needle: str
) -> None:
    r = run_cli(verb, str(hover_mcap), *args)
    assert r.returncode == 2, r.stderr
    assert needle in r.stderr and "Traceback" not in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1


@pytest.mark.parametrize("name", ["a1", "a2", "w1", "w2", "esc.w2"])
def test_sweep_over_dither_is_refused(hover_mcap: Path, name: str) -> None:
    r = run_cli("replay", str(hover_mcap), "--sweep", f"{name}=1,2")
    assert r.returncode == 2
    assert "cannot change the dither the flight was flown with" in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1


def test_sweep_applies_the_observability_check(tmp_path: Path) -> None:
    """A flight that dithered 10 s (< 20 s): the replay reports no axis, and so does the sweep."""
    log = tmp_path / "short.mcap"
    r = run_cli("simulate", "--duration", "15", "--seed", "3", "--out", str(log), "--quiet")
    assert r.returncode == 0, r.stderr
    one = json.loads(run_cli("replay", str(log), "--json").stdout)
    assert one["observable"] == [False, False, False] and one["com"] == [None, None, None]
    r = run_cli("replay", str(log), "--sweep", "g1=1,2", "--sweep", "q1=10,20", "--json")
    assert r.returncode == 0, r.stderr
    sw = json.loads(r.stdout)
    assert sw["combinations"] == 4
    assert sw["observable"] == one["observable"]
    for row in sw["sweep"]:
        assert row["com"] == [None, None, None] and row["convergence_s"] is None
        assert row["error_mm"] == [None, None, None]
    assert any("no axis is observable" in w for w in sw["warnings"])
    table = run_cli("replay", str(log), "--sweep", "g1=1,2")
    assert table.returncode == 0 and "no axis is observable" in table.stderr


def test_sweep_rows_match_single_replays(hover_mcap: Path) -> None:
    """On an observable flight each sweep row's final estimate is the replay with that gain."""
    sw = json.loads(run_cli("replay", str(hover_mcap), "--sweep", "g1=1,2", "--json").stdout)
    assert sw["observable"] == [True, True, True]
    for row in sw["sweep"]:
        one = json.loads(
            run_cli("replay", str(hover_mcap), "--set", f"esc.g1={row['g1']}", "--json").stdout
        )
        assert row["com"] == pytest.approx(one["com"], abs=1e-12)
        assert row["error_mm"] == pytest.approx(one["error_mm"], abs=1e-6)

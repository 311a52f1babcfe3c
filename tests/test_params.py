"""Parameters and scenarios load from and dump to TOML; bad files get precise errors."""

from __future__ import annotations

from pathlib import Path

import pytest

from cubelog.errors import ConfigError
from cubelog.model.params import Params, dump_params, load_params
from cubelog.sim.scenario import builtin, load_scenario

REPO = Path(__file__).resolve().parents[1]


def test_table1_defaults() -> None:
    p = Params()
    assert (p.vehicle.mass, p.vehicle.r, p.vehicle.l, p.vehicle.xi) == (2.405, 0.109, 0.015, 0.01)
    e = p.esc
    assert (e.a1, e.a2, e.w1, e.w2, e.g1, e.g2, e.q1, e.q2, e.wl1, e.wl2) == (
        0.3,
        0.7,
        5.0,
        3.0,
        1.5,
        0.5,
        20.0,
        20.0,
        0.5,
        0.5,
    )
    c = p.controller
    assert (c.att_p, c.att_d, c.pos_p, c.pos_i, c.pos_d) == (2.0, 0.45, 2.0, 0.5, 0.7)


def test_params_round_trip(tmp_path: Path) -> None:
    p = Params()
    path = tmp_path / "p.toml"
    dump_params(p, path)
    assert load_params(path) == p


def test_partial_params_file(tmp_path: Path) -> None:
    path = tmp_path / "p.toml"
    path.write_text("[esc]\ng1 = 2.5\nj_hat = [0.04, 0.04, 0.06]\n")
    p = load_params(path)
    assert p.esc.g1 == 2.5 and p.esc.j_hat == (0.04, 0.04, 0.06)
    assert p.esc.g2 == 0.5


@pytest.mark.parametrize(
    ("text", "needle"),
    [
        ("[esc]\ng9 = 1\n", "[esc.g9]: unknown key"),
        ("[esc]\ng1 = 'fast'\n", "[esc.g1]: expected a number"),
        ("[esc]\nj_hat = [1, 2]\n", "[esc.j_hat]: expected a list of 3 numbers"),
        ("[esc\n", "malformed TOML"),
    ],
)
def test_bad_params_file(tmp_path: Path, text: str, needle: str) -> None:
    path = tmp_path / "bad.toml"
    path.write_text(text)
    with pytest.raises(ConfigError) as err:
        load_params(path)
    assert needle in str(err.value)
    assert str(path) in str(err.value)


def test_example_scenario_file_loads() -> None:
    sc = load_scenario(REPO / "docs" / "scenario-example.toml")
    assert sc.payload.mass > 0 and len(sc.waypoints) >= 2
    assert sc.params.esc.g1 > 0


def test_scenario_toml_round_trip(tmp_path: Path) -> None:
    sc = builtin("transport", "on")
    path = tmp_path / "s.toml"
    path.write_text(sc.to_toml())
    assert load_scenario(path) == sc


@pytest.mark.parametrize(
    ("text", "key"),
    [
        ("duration = -1\n", "duration"),
        ("esc = 'maybe'\n", "esc"),
        ("[rates]\nmocap = 7\n", "rates.mocap"),
        ("[payload]\nmass = 'heavy'\n", "payload.mass"),
        ("[[waypoints]]\ntime = 1\nposition = [0, 0]\n", "waypoints[0].position"),
    ],
)
def test_bad_scenario_file(tmp_path: Path, text: str, key: str) -> None:
    path = tmp_path / "bad.toml"
    path.write_text(text)
    with pytest.raises(ConfigError) as err:
        load_scenario(path)
    assert f"[{key}]" in str(err.value)

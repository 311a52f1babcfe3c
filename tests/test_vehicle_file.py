"""Vehicle files: every field read and written, named vehicles, one-line errors naming the key."""

from __future__ import annotations

import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from cubelog.errors import ConfigError
from cubelog.model.params import parse_toml
from cubelog.vehicle import cube
from cubelog.vehicle.file import (
    NAMED,
    dumps_vehicle,
    load_vehicle,
    parse_vehicle,
    resolve_vehicle,
)
from cubelog.vehicle.frames import FRAMES

BIN = Path(sys.executable).parent

TILT = """
name = "tilt"
mass = 1.9
inertia = [[0.025, 0.001, 0.0], [0.001, 0.026, 0.0], [0.0, 0.0, 0.045]]

[thruster_defaults]
km = 0.016
tau = 0.025

[thruster_defaults.curve]
unit = "pwm"
cmd_min = 1000.0
cmd_max = 2000.0
spin_min = 0.1
expo = 0.4
max_thrust = 8.0

[[servos]]
name = "front"
unit = "pwm"
cmd_min = 1000.0
cmd_max = 2000.0
angle_min = -0.5
angle_max = 0.5
tau = 0.03

[[thrusters]]
name = "a"
position = [0.2, 0.0, -0.02]
axis = [0.0, 0.0, -2.0]
spin = -1
servo = 0
tilt_axis = [0, 1, 0]

[[thrusters]]
name = "b"
position = [-0.2, 0.0, -0.02]
spin = 1
km = 0.02
"""


def test_every_named_vehicle_writes_a_file_that_reads_back_equal() -> None:
    assert set(NAMED) == {"cube", *FRAMES}
    for name in NAMED:
        v = resolve_vehicle(name)
        text = dumps_vehicle(v)
        back = parse_vehicle(parse_toml(text, "x.toml"), "x.toml")
        assert dumps_vehicle(back) == text
        np.testing.assert_array_equal(back.positions(), v.positions())
        assert back.structure == v.structure and back.n_thrusters == v.n_thrusters
    assert resolve_vehicle("cube").structure == "cube"
    assert resolve_vehicle("hexa-x").n_thrusters == 6


def test_a_tilting_vehicle_file_gives_every_field(tmp_path: Path) -> None:
    path = tmp_path / "tilt.toml"
    path.write_text(TILT, encoding="utf-8")
    v = load_vehicle(path)
    a, b = v.thrusters
    assert v.name == "tilt" and v.mass == 1.9 and v.inertia[0][1] == 0.001
    assert a.axis == (0.0, 0.0, -1.0)  # normalised
    assert (a.servo, a.tilt_axis, a.spin, a.km, a.tau) == (0, (0.0, 1.0, 0.0), -1.0, 0.016, 0.025)
    assert (b.servo, b.km, b.spin) == (None, 0.02, 1.0)
    assert a.curve.unit == "pwm" and a.curve.spin_min == 0.1 and a.curve.expo == 0.4
    # the curve: PWM 1000 is below the spinning range, 2000 full thrust
    np.testing.assert_allclose(a.curve.thrust([1000.0, 2000.0]), [0.0, 8.0])
    u = (1550.0 - 1000.0) / 1000.0
    u = (u - 0.1) / 0.9
    assert a.curve.thrust(1550.0) == pytest.approx(8.0 * (0.6 * u + 0.4 * u * u))
    assert v.servos[0].angle(1750.0) == pytest.approx(0.25)
    # the wrench of the loaded vehicle, by hand: a tilted 0.3 rad about +y
    force, torque = v.force_torque([[3.0, 2.0]], [[0.3]])
    ua = np.array([-math.sin(0.3), 0.0, -math.cos(0.3)])
    ub = np.array([0.0, 0.0, -1.0])
    want_f = 3.0 * ua + 2.0 * ub
    want_t = 3.0 * (np.cross([0.2, 0.0, -0.02], ua) - 0.016 * ua) + 2.0 * (
        np.cross([-0.2, 0.0, -0.02], ub) + 0.02 * ub
    )
    np.testing.assert_allclose(force[0], want_f, atol=1e-12)
    np.testing.assert_allclose(torque[0], want_t, atol=1e-12)
    assert v.common_axis() is None
    assert "file" in v.sources and str(path) in v.sources["file"]
    # and it writes back what it read
    again = parse_vehicle(parse_toml(dumps_vehicle(v), "y"), "y")
    assert again == v


def test_a_base_vehicle_is_overridden_thruster_by_thruster(tmp_path: Path) -> None:
    path = tmp_path / "q.toml"
    path.write_text(
        'base = "quad-x"\narm_length = 0.3\nmass = 1.8\n'
        "[[thrusters]]\n[[thrusters]]\n[[thrusters]]\nkm = 0.02\n[[thrusters]]\n",
        encoding="utf-8",
    )
    q = load_vehicle(path)
    ref = resolve_vehicle("quad-x")
    assert q.mass == 1.8 and [t.km for t in q.thrusters] == [0.016, 0.016, 0.02, 0.016]
    np.testing.assert_allclose(q.positions(), ref.positions() * 0.3 / 0.25)
    assert [t.spin for t in q.thrusters] == [t.spin for t in ref.thrusters]
    np.testing.assert_allclose(q.common_axis(), [0.0, 0.0, -1.0])


@pytest.mark.parametrize(
    ("text", "key", "words"),
    [
        ("name = 'x'\ncolour = 1\n", "colour", "unknown key"),
        ("[[thrusters]]\nname = 'a'\n", "thrusters[0].position", "needs a position"),
        ("[[thrusters]]\nposition = [0, 0]\n", "thrusters[0].position", "three numbers"),
        ("[[thrusters]]\nposition = [0, 0, 0]\nservo = 2\n", "thrusters[0].servo", "servo"),
        ("[[thrusters]]\nposition = [0, 0, 0]\nspin = 2\n", "thrusters[0].spin", "1 or -1"),
        (
            "[[thrusters]]\nposition = [0, 0, 0]\ncurve = { unit = 'rpm' }\n",
            "thrusters[0].curve.unit",
            "newton",
        ),
        ("base = 'tricopter'\n", "base", "expected one of"),
        ("base = 'quad-x'\nmass = -1\n", "mass", "positive"),
        ("base = 'quad-x'\nstructure = 'cube'\n", "structure", "paper's layout"),
        ("mass = 1.0\n", "thrusters", "needs [[thrusters]]"),
    ],
)
def test_a_bad_vehicle_file_is_one_line_naming_file_and_key(
    tmp_path: Path, text: str, key: str, words: str
) -> None:
    path = tmp_path / "bad.toml"
    path.write_text(text, encoding="utf-8")
    with pytest.raises(ConfigError) as exc:
        load_vehicle(path)
    line = exc.value.one_line()
    assert str(path) in line and f"[{key}]" in line and words in line
    assert "\n" not in line


def test_cli_vehicle_option_errors_are_one_line(tmp_path: Path, hover_mcap: Path) -> None:
    bad = tmp_path / "bad.toml"
    bad.write_text("[[thrusters]]\nposition = [0, 0, 0]\nkm = 'big'\n", encoding="utf-8")
    cases = ((str(bad), "[thrusters[0].km]: expected a number"), ("tricopter", "unknown vehicle"))
    for spec, words in cases:
        proc = subprocess.run(
            [str(BIN / "cubelog"), "replay", str(hover_mcap), "--vehicle", spec, "-q"],
            capture_output=True,
            text=True,
            check=False,
        )
        assert proc.returncode == 2, proc.stderr
        assert words in proc.stderr and "Traceback" not in proc.stderr
        assert len(proc.stderr.strip().splitlines()) == 1


def test_the_cube_is_the_default_instance() -> None:
    v = cube()
    assert dumps_vehicle(resolve_vehicle("cube")) == dumps_vehicle(v)
    assert v.structure == "cube" and v.n_thrusters == 4 and len(v.servos) == 2

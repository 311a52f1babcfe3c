"""`cubelog convert`: every format to every other writable one and back, with the same values;
topics a target cannot carry are named in one line; real logs convert without a traceback."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest
from helpers import ROUNDTRIP_SIGNALS, run_cli

from cubelog.log import load
from cubelog.log.flightlog import FlightLog
from cubelog.parsers import read_log
from cubelog.parsers.convert import TARGETS, convert_log

EXT = {
    "mcap": ".mcap",
    "ros1": ".bag",
    "ros2": "",
    "ulog": ".ulg",
    "tlog": ".tlog",
    "bin": ".bin",
    "parquet": "",
    "csv": "",
}
SIM_NAME = {"bin": "dataflash"}
SIGNALS = ROUNDTRIP_SIGNALS
PAIRS = [(a, b) for a in TARGETS for b in TARGETS if a != b]


@pytest.fixture(scope="module")
def sources(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """A short simulated flight written by cubelog in every writable format."""
    from cubelog.sim.logs import write_sim_log
    from cubelog.sim.scenario import builtin
    from cubelog.sim.simulate import simulate

    res = simulate(dataclasses.replace(builtin("hover-com"), seed=4, duration=3.0))
    base = tmp_path_factory.mktemp("convert-src")
    out = {}
    for fmt, ext in EXT.items():
        path = base / f"src-{fmt}{ext}"
        write_sim_log(res, path, SIM_NAME.get(fmt, fmt))
        out[fmt] = path
    return out


def _same_signals(a: FlightLog, b: FlightLog, tol: float, what: str) -> None:
    for name in SIGNALS:
        sa, sb = a.signal(name), b.signal(name)
        assert sa is not None and sb is not None, f"{what}: {name} missing"
        np.testing.assert_array_equal(sb.time_ns, sa.time_ns, err_msg=f"{what} {name} time")
        np.testing.assert_allclose(
            sb.values, sa.values, rtol=tol, atol=tol * 10, err_msg=f"{what} {name}"
        )


@pytest.mark.parametrize(("src", "dst"), PAIRS, ids=[f"{a}-{b}" for a, b in PAIRS])
def test_convert_there_and_back(
    sources: dict[str, Path], tmp_path: Path, src: str, dst: str
) -> None:
    ref = load(sources[src])
    there = tmp_path / f"there{EXT[dst]}"
    parsed = read_log(sources[src])
    done = convert_log(parsed, there, dst)
    if dst in ("parquet", "csv"):  # the export carries every topic as read
        assert done.written == list(parsed.topics) and not done.dropped
    else:
        assert len(done.written) == len(SIGNALS)  # the 11 schema topics
    tol = 1e-6 if "tlog" in (src, dst) else 0.0  # MAVLink carries float32
    mid = load(there)
    assert mid.damage.warnings == [], f"{src}->{dst}: {mid.damage.warnings}"
    _same_signals(ref, mid, tol, f"{src}->{dst}")
    back = tmp_path / f"back{EXT[src]}"
    convert_log(read_log(there), back, src)
    again = load(back)
    assert again.damage.warnings == [], f"{src}->{dst}->{src}: {again.damage.warnings}"
    _same_signals(ref, again, tol, f"{src}->{dst}->{src}")
    # parameters travel with the data (each format keeps at least float32 of each value)
    assert set(again.meta.params) == set(ref.meta.params)
    for k, v in ref.meta.params.items():
        assert again.meta.params[k] == pytest.approx(v, rel=1e-6)


def test_cli_names_what_cannot_be_carried(real_dir: Path, tmp_path: Path) -> None:
    # tilt_laser.bag holds xsens_mtig custom messages and the ROS 1 tf/tfMessage: no ROS 2 type
    out = tmp_path / "tilt.mcap"
    r = run_cli("convert", str(real_dir / "ros1/tilt_laser.bag"), str(out), "--to", "mcap", "-q")
    assert r.returncode == 0, r.stderr
    assert "Traceback" not in r.stderr
    lines = [x for x in r.stderr.splitlines() if "not carried to mcap" in x]
    assert len(lines) == 1
    for name in ("/info_gps", "/temperature", "/tf"):
        assert name in lines[0]
    back = read_log(out)
    assert back.topics["/imu_data"].count == 356
    assert "/info_gps" not in back.topics


@pytest.mark.parametrize(
    ("log", "to"),
    [
        ("tlog/vtol.tlog", "mcap"),
        ("dataflash/small.BIN", "mcap"),
        ("ulog/sample.ulg", "ros2"),
        ("tlog/vtol.tlog", "bin"),
    ],
)
def test_cli_nothing_to_carry_is_one_line(
    real_dir: Path, tmp_path: Path, log: str, to: str
) -> None:
    r = run_cli("convert", str(real_dir / log), str(tmp_path / f"out.{to}"), "--to", to, "-q")
    assert r.returncode == 2
    assert "Traceback" not in r.stderr
    errors = [x for x in r.stderr.splitlines() if x.startswith("cubelog: error:")]
    assert len(errors) == 1 and f"nothing can be converted to {to}" in errors[0]


@pytest.mark.parametrize("log", ["tlog/vtol.tlog", "ulog/sample.ulg", "dataflash/small.BIN"])
def test_real_log_to_ulog_keeps_every_topic(real_dir: Path, tmp_path: Path, log: str) -> None:
    """Field names such as ``type`` (MAVLink HEARTBEAT) used to clash with the record header."""
    src = read_log(real_dir / log)
    out = tmp_path / "out.ulg"
    r = run_cli("convert", str(real_dir / log), str(out), "--to", "ulog", "-q")
    assert r.returncode == 0, r.stderr
    import pyulog

    ul = pyulog.ULog(str(out))
    assert len(ul.data_list) == sum(1 for t in src.topics.values() if len(t))
    back = read_log(out)
    assert sorted(len(t) for t in back.topics.values() if len(t)) == sorted(
        len(t) for t in src.topics.values() if len(t)
    )

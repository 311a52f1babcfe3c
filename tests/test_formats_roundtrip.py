"""The same simulated flight written in every format reads back to the same canonical signals
and gives the same replay result (to each format's precision)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from helpers import ROUNDTRIP_SIGNALS, run_cli

from cubelog.log import load
from cubelog.replay import replay

FORMATS = {
    # format: (extension, signal tolerance (absolute), replay tolerance m)
    "mcap": (".mcap", 0.0, 0.0),
    "ros1": (".bag", 0.0, 0.0),
    "ros2": ("", 0.0, 0.0),
    "ulog": (".ulg", 0.0, 0.0),
    "bin": (".bin", 0.0, 0.0),
    "parquet": ("", 0.0, 0.0),
    "csv": ("", 0.0, 0.0),
    "tlog": (".tlog", 1e-6, 1e-6),  # MAVLink carries float32
}

SIGNALS = ROUNDTRIP_SIGNALS


@pytest.fixture(scope="module")
def written(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    base = tmp_path_factory.mktemp("formats")
    out = {}
    for fmt, (ext, _, _) in FORMATS.items():
        path = base / f"s40-{fmt}{ext}"
        r = run_cli(
            "simulate", "--duration", "40", "--seed", "5", "--format", fmt, "--out", path, "--quiet"
        )
        assert r.returncode == 0, f"{fmt}: {r.stderr}"
        out[fmt] = path
    return out


@pytest.mark.parametrize("fmt", [f for f in FORMATS if f != "mcap"])
def test_signals_round_trip(written: dict[str, Path], fmt: str) -> None:
    ref = load(written["mcap"])
    log = load(written[fmt])
    assert log.missing_for_replay() == []
    tol = FORMATS[fmt][1]
    for name in SIGNALS:
        a = ref.signal(name)
        b = log.signal(name)
        assert a is not None and b is not None, f"{fmt}: {name} missing"
        np.testing.assert_array_equal(b.time_ns, a.time_ns, err_msg=f"{fmt} {name} time")
        np.testing.assert_allclose(
            b.values, a.values, rtol=tol, atol=tol * 10, err_msg=f"{fmt} {name}"
        )


@pytest.mark.parametrize("fmt", list(FORMATS))
def test_replay_same_in_every_format(written: dict[str, Path], fmt: str) -> None:
    ref = replay(load(written["mcap"]), check=True)
    res = replay(load(written[fmt]), check=True)
    tol = FORMATS[fmt][2]
    np.testing.assert_allclose(res.trace.com, ref.trace.com, atol=max(tol, 1e-15), rtol=0)
    assert res.summary["check_max_diff_m"] <= 1e-6


def test_cli_replay_on_converted_formats(written: dict[str, Path]) -> None:
    coms = {}
    for fmt in ("mcap", "ros2", "bin"):
        r = run_cli("replay", written[fmt], "--json", "--check")
        assert r.returncode == 0, r.stderr
        coms[fmt] = json.loads(r.stdout)["com"]
    assert coms["mcap"] == coms["ros2"] == coms["bin"]

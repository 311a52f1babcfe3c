"""The estimators side by side on other simulated logs: a short hover (seed 3) and the transport."""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from cubelog.replay import build_inputs, params_for_log, replay


def _flown(name: str, tmp: Path, **changes: Any) -> dict[str, Any]:
    from cubelog.log import load
    from cubelog.sim.logs import write_sim_log
    from cubelog.sim.scenario import builtin
    from cubelog.sim.simulate import mass_properties, simulate

    sc = dataclasses.replace(builtin(name), **changes)
    path = tmp / f"{name}.mcap"
    write_sim_log(simulate(sc), path)
    log = load(path)
    params, _ = params_for_log(log)
    return {
        "log": log,
        "params": params,
        "inputs": build_inputs(log, params),
        "truth": mass_properties(sc).com,
    }


@pytest.fixture(scope="module")
def short_hover(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    """hover-com for 60 s (55 s of dither), seed 3."""
    return _flown("hover-com", tmp_path_factory.mktemp("cmp"), duration=60.0, seed=3)


@pytest.fixture(scope="module")
def transport(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    """The transport scenario (145 s of estimation, then 3 m moves), seed 2."""
    return _flown("transport", tmp_path_factory.mktemp("cmp"), seed=2)


def _summaries(case: dict[str, Any]) -> dict[str, dict[str, Any]]:
    return {
        name: replay(case["log"], name, case["params"], inputs=case["inputs"]).summary
        for name in ("esc", "kf", "ekf", "batch")
    }


def test_short_hover(short_hover: dict[str, Any]) -> None:
    s = _summaries(short_hover)
    for name, tol_mm in (("kf", 1.0), ("batch", 1.0), ("ekf", 2.0)):
        err = np.abs(np.array(s[name]["error_mm"], dtype=float))
        assert np.all(err <= tol_mm), (name, err)
        assert s[name]["convergence_s"] is not None
    # in 55 s of dither the ESC has not settled (it needs ~74 s); the KF has
    esc_conv = s["esc"]["convergence_s"]
    assert esc_conv is None or s["kf"]["convergence_s"] < esc_conv
    assert s["kf"]["convergence_s"] < 30.0


def test_transport(transport: dict[str, Any]) -> None:
    assert np.allclose(transport["truth"], [-0.0073, 0.0260, -0.0570], atol=1e-4)
    s = _summaries(transport)
    for name, tol_mm in (("kf", 0.5), ("batch", 0.5), ("ekf", 1.0), ("esc", 1.0)):
        err = np.abs(np.array(s[name]["error_mm"], dtype=float))
        assert np.all(err <= tol_mm), (name, err)
    assert s["kf"]["convergence_s"] < s["esc"]["convergence_s"]

"""Shared test fixtures: paths to the real logs in ../shared and a simulated log per session."""

from __future__ import annotations

import os
from pathlib import Path

import pytest
from hypothesis import settings

REPO = Path(__file__).resolve().parents[1]
SHARED = REPO.parent / "shared"
REAL = SHARED / "data" / "real"

os.environ.setdefault("CUBELOG_NO_PROGRESS", "1")

# CI runs the property and fuzz tests on a fixed set of examples (the same FUZZ_EXAMPLES
# mutations per format every run, helpers.py), so that a result is reproducible; locally every
# run draws new ones.
settings.register_profile("ci", derandomize=True)
if os.environ.get("CI"):
    settings.load_profile("ci")


@pytest.fixture(scope="session")
def real_dir() -> Path:
    """The folder of real logs (skips when ../shared is not there)."""
    if not REAL.is_dir():
        pytest.skip("../shared/data/real is not available")
    return REAL


@pytest.fixture(scope="session")
def hover_result():  # type: ignore[no-untyped-def]
    """The default hover-com scenario flown once (seed 1)."""
    import dataclasses

    from cubelog.sim.scenario import builtin
    from cubelog.sim.simulate import simulate

    return simulate(dataclasses.replace(builtin("hover-com"), seed=1))


@pytest.fixture(scope="session")
def hover_mcap(tmp_path_factory: pytest.TempPathFactory, hover_result) -> Path:  # type: ignore[no-untyped-def]
    """The hover-com simulation written as MCAP."""
    from cubelog.sim.logs import write_sim_log

    path = tmp_path_factory.mktemp("sim") / "hover.mcap"
    write_sim_log(hover_result, path)
    return path

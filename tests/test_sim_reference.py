"""The simulator's signals are pinned: a given scenario and seed fly the same log as before.

``tests/data/sim_reference.npz`` was written by this module (``python tests/test_sim_reference.py
--write``) from the simulator as it was before the kernel was reworked for speed (commit
"tests: pin the simulated signals"). It holds, for three short scenarios that between them reach
every branch of the loop (ESC on and off, dither window, payload, translation with yaw, physics
substeps, every plant error, IMU stamp jitter, a crash), every 7th row of the kernel's per-step
output in full, and SHA-256 digests of the whole output and of every logged topic (stamps,
columns, units, static fields). The rows say where a difference is; the digests check every bit.
"""

from __future__ import annotations

import dataclasses
import hashlib
import sys
from pathlib import Path

import numpy as np
import pytest

from cubelog.model.params import PlantErrors
from cubelog.sim.logs import sim_topics
from cubelog.sim.scenario import Payload, Rates, Scenario, Waypoint, builtin
from cubelog.sim.simulate import SimResult, simulate

REFERENCE = Path(__file__).parent / "data" / "sim_reference.npz"
ROW_STRIDE = 7


def scenarios() -> dict[str, Scenario]:
    """The pinned scenarios (short, so the test is quick)."""
    hover = dataclasses.replace(builtin("hover-com"), duration=1.5, esc_start=0.2, seed=11)
    errors = PlantErrors(
        inertia_scale=(1.1, 0.9, 1.05),
        inertia_products=(0.002, -0.001, 0.0015),
        thrust_gains=(1.02, 0.97, 1.01, 0.99),
        torque_bias=(0.01, -0.02, 0.005),
        gyro_bias=(0.001, -0.002, 0.0005),
        rotor_tau_scale=1.3,
        servo_tau_scale=0.8,
        servo_offset=(0.01, -0.015),
        imu_time_jitter=2e-4,
    )
    moving = Scenario(
        name="moving",
        duration=1.2,
        seed=5,
        esc="on",
        esc_start=0.1,
        esc_stop=0.9,
        translation_start=0.2,
        payload=Payload(0.5, (-0.05, 0.10, -0.15)),
        waypoints=(
            Waypoint(0.0, (0.0, 0.0, -1.5)),
            Waypoint(0.2, (0.0, 0.0, -1.5)),
            Waypoint(1.0, (0.3, -0.2, -1.7), 0.4),
        ),
        rates=Rates(control=500, physics_substeps=4, attitude=250, mocap=100, servo=100),
        imu_time_offset=0.003,
        plant_errors=errors,
    )
    crash = dataclasses.replace(
        builtin("transport", "off"),
        duration=2.0,
        seed=2,
        crash_angle=0.004,
        waypoints=(Waypoint(0.0, (0.0, 0.0, -1.5)), Waypoint(0.5, (0.0, 1.0, -1.5))),
        plant_errors=PlantErrors(torque_bias=(0.05, 0.0, 0.0)),
    )
    return {"hover": hover, "moving": moving, "crash": crash}


def _digest(*arrays: np.ndarray) -> str:
    h = hashlib.sha256()
    for a in arrays:
        a = np.ascontiguousarray(a)
        h.update(str((a.dtype.str, a.shape)).encode())
        h.update(a.tobytes())
    return h.hexdigest()


def topic_digests(result: SimResult) -> dict[str, str]:
    """One digest per logged topic: type, frame, stamps, columns (name, unit, bytes), static."""
    out = {}
    for topic in sim_topics(result):
        h = hashlib.sha256(f"{topic.type}|{topic.frame_id}|".encode())
        h.update(_digest(topic.time_ns).encode())
        for name in sorted(topic.columns):
            h.update(f"{name}|{topic.units.get(name)}|".encode())
            h.update(_digest(topic.columns[name]).encode())
        h.update(repr(sorted(topic.static.items())).encode())
        out[topic.name] = h.hexdigest()
    return out


def fly(name: str) -> SimResult:
    """Fly one pinned scenario."""
    return simulate(scenarios()[name])


def write_reference() -> None:
    """Write the reference file from the current simulator."""
    data: dict[str, np.ndarray] = {}
    for name in scenarios():
        r = fly(name)
        data[f"{name}/rows"] = r.out[::ROW_STRIDE].copy()
        data[f"{name}/meta"] = np.array([r.steps, r.crash_reason], dtype=np.int64)
        data[f"{name}/out_sha256"] = np.array(_digest(r.out))
        digests = topic_digests(r)
        data[f"{name}/topics"] = np.array(sorted(digests))
        data[f"{name}/topic_sha256"] = np.array([digests[t] for t in sorted(digests)])
    REFERENCE.parent.mkdir(exist_ok=True)
    np.savez_compressed(REFERENCE, **data)  # type: ignore[arg-type]


@pytest.fixture(scope="module")
def reference() -> dict[str, np.ndarray]:
    with np.load(REFERENCE) as z:
        return {k: z[k] for k in z.files}


@pytest.mark.parametrize("name", ["hover", "moving", "crash"])
def test_simulated_signals_unchanged(name: str, reference: dict[str, np.ndarray]) -> None:
    r = fly(name)
    steps, reason = (int(v) for v in reference[f"{name}/meta"])
    assert (r.steps, r.crash_reason) == (steps, reason)
    if name == "crash":
        assert r.crashed and steps < r.scenario.n_steps
    else:
        assert not r.crashed and steps == r.scenario.n_steps
    rows = r.out[::ROW_STRIDE]
    ref = reference[f"{name}/rows"]
    assert rows.shape == ref.shape
    bad = np.argwhere(rows != ref)
    assert bad.size == 0, f"{len(bad)} values differ, first at (row, column) {bad[0] * [7, 1]}"
    assert _digest(r.out) == str(reference[f"{name}/out_sha256"])
    digests = topic_digests(r)
    expected = dict(
        zip(
            reference[f"{name}/topics"].tolist(),
            reference[f"{name}/topic_sha256"].tolist(),
            strict=True,
        )
    )
    assert sorted(digests) == sorted(expected)
    changed = [t for t in expected if digests[t] != expected[t]]
    assert not changed, f"logged topics differ: {changed}"


if __name__ == "__main__":
    if sys.argv[1:] != ["--write"]:
        sys.exit("usage: python tests/test_sim_reference.py --write")
    write_reference()

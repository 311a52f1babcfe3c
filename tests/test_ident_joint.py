"""The identification estimator's joint fit of both balances (cubelog/replay/ident_data.py).

- The compiled design equals the same equations written out in numpy, on a real flight's
  regressors (the bundled simulator's hover-com under the bench's model errors).
- Bench flights on which the estimator's earlier forms (the gains first, then the CoM; the joint
  fit at 8 Hz) were 1.6-2.4 mm off, in the ways docs/identification.md describes, are now within
  1 mm on every axis, with 95 % intervals under 1.5 mm and J within 25 % (the intervals'
  coverage is measured over 100 flights by `cubelog bench`, docs/identification.md).
"""

from __future__ import annotations

import numpy as np
import pytest

from cubelog.compare.bench import draw_runs, fly, parse_vary
from cubelog.compare.disturbances import REALISTIC
from cubelog.replay.ident import IdentEstimator
from cubelog.replay.ident_data import Preparer, Regressors, cross_rows, joint_design, torque_design

VARY = parse_vary("payload,noise," + ",".join(REALISTIC))


def numpy_joint(
    reg: Regressors,
    gains: np.ndarray,
    com: np.ndarray,
    j_hat: np.ndarray,
    mass: float,
    imu: np.ndarray,
    parallel: bool,
) -> tuple[np.ndarray, np.ndarray]:
    """joint_design's equations, written out in numpy (its docstring)."""
    assert reg.accel is not None
    n, nt = reg.force.shape[:2]
    ns = reg.dforce.shape[1]
    n2, ng = 12 + ns, 1 if parallel else nt
    phi = np.zeros((n, 6, n2 + ng + 3))
    y = np.zeros((n, 6))
    w = cross_rows(reg.gyro)
    lever = cross_rows(reg.dgyro) + w @ w
    force = np.transpose(reg.force, (0, 2, 1))  # (n, 3, N)
    moment = np.transpose(reg.moment, (0, 2, 1))
    phi[:, :3, 0:3] = -mass * lever
    phi[:, :3, 12:n2] = np.transpose(reg.dforce, (0, 2, 1))
    phi[:, :3, n2 : n2 + ng] = force.sum(axis=2, keepdims=True) if parallel else force
    for j in range(3):
        phi[:, j, n2 + ng + j] = mass
    y[:, :3] = mass * (reg.accel - lever @ imu)
    phi2, y2 = torque_design(reg, np.concatenate([gains, np.zeros(ns)]), j_hat)
    phi[:, 3:, :n2] = phi2
    # the moment of each thruster about com: M_i - com x f_i
    about = moment - np.cross(com[None, :, None], force, axisa=1, axisb=1, axisc=1)
    phi[:, 3:, n2 : n2 + ng] = -(about.sum(axis=2, keepdims=True) if parallel else about)
    f0 = force @ gains
    y[:, 3:] = y2 - moment @ gains + np.cross(com, f0)
    return phi, y


@pytest.mark.parametrize("parallel", [False, True])
def test_compiled_joint_design_equals_the_equations(parallel: bool) -> None:
    spec = draw_runs(2, 1, VARY)[1]
    f = fly(spec, 20.0)
    prep = Preparer(f.inputs, f.params, 2.0)
    reg = prep.regressors(0.02, None, 0.003)
    gains = np.array([1.01, 0.98, 1.02, 0.99])
    com = np.array([0.01, -0.02, 0.03])
    j_hat = np.asarray(f.params.esc.j_hat, dtype=np.float64)
    imu = np.array([0.01, 0.02, -0.03])
    ref = numpy_joint(reg, gains, com, j_hat, 3.0, imu, parallel)
    got = joint_design(reg, gains, com, j_hat, 3.0, imu, parallel)
    for a, b in zip(got, ref, strict=True):
        assert a.shape == b.shape
        np.testing.assert_allclose(a, b, rtol=1e-12, atol=1e-12 * float(np.max(np.abs(b))))


@pytest.mark.parametrize("run", [11, 13, 44])
def test_bench_flights_the_earlier_fits_missed_are_within_1_mm(run: int) -> None:
    # seed 1 of `cubelog bench --disturbances realistic` (benchmarks/ident_variants.py): with
    # the gains first and the CoM after (8 Hz), run 11 (thruster 2 +5.5 %, 3 -3.7 %) was 2.2 mm
    # off in x and run 13 1.6 mm in z; with the joint fit at 8 Hz, runs 13 and 44 (gyro noise
    # x9.2 and x5.4: J attenuated to a third) were 2.2 and 2.4 mm off in y
    spec = draw_runs(100, 1, VARY)[run]
    f = fly(spec, 150.0)
    out = IdentEstimator().run(f.inputs, f.params)
    err = np.abs(out.trace.com[-1] - f.truth)
    ci = out.trace.internals["ci95"][-1]
    assert np.all(err < 1e-3), err
    assert np.all(ci < 1.5e-3), ci  # within 1 mm without an interval blown up to say so
    j_true = np.diag(f.inertia)
    assert np.all(np.abs(np.asarray(out.details["inertia_diag"]) / j_true - 1.0) < 0.25)

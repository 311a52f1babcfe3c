"""The identification estimator's joint fit of both balances (cubelog/replay/ident_data.py).

- Data made from the rigid-body equations written out here (the torque about the CoM, the
  accelerometer's lever arm) give back every parameter through the joint design and
  Gauss-Newton: this catches a wrong sign anywhere in the design.
- The compiled design equals the force rows and gain columns written out in numpy, on a real
  flight's regressors (the torque columns come from the shared torque kernel, which the
  previous point checks).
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


@pytest.mark.parametrize("products", [False, True])
def test_joint_design_gives_back_the_parameters_of_rigid_body_data(products: bool) -> None:
    rng = np.random.default_rng(0)
    n, nt, ns, mass = 3000, 4, 2, 3.0
    force = rng.normal(size=(n, nt, 3))
    force[:, :, 2] -= 7.0
    moment = rng.normal(scale=0.1, size=(n, nt, 3))
    dforce = rng.normal(size=(n, ns, 3))
    dmoment = rng.normal(scale=0.1, size=(n, ns, 3))
    gyro = rng.normal(scale=0.5, size=(n, 3))
    p = np.array([0.0175, 0.0085, -0.043])
    s = np.array([0.95, 1.04, 0.97, 1.0])
    jd = np.array([0.04, 0.043, 0.065])
    jp = np.array([0.002, -0.001, 0.0005]) if products else np.zeros(3)
    j = np.diag(jd)
    j[0, 1] = j[1, 0] = jp[0]
    j[0, 2] = j[2, 0] = jp[1]
    j[1, 2] = j[2, 1] = jp[2]
    b = np.array([0.015, -0.01, 0.005])
    ba = np.array([0.02, -0.03, 0.05])
    r_imu = np.array([0.03, -0.02, 0.05])
    f_total = np.einsum("kij,i->kj", force, s)
    m_total = np.einsum("kij,i->kj", moment, s)
    # J dw = sum s_i M_i - p x F + b - w x (J_hat w): the torque about the CoM
    tau = m_total - np.cross(p, f_total) + b - np.cross(gyro, gyro * jd)
    dgyro = np.linalg.solve(j, tau.T).T
    r = r_imu - p
    accel = f_total / mass + ba + np.cross(dgyro, r) + np.cross(gyro, np.cross(gyro, r))
    reg = Regressors(np.zeros(n, np.int64), force, moment, dforce, dmoment, gyro, dgyro, accel, 100)
    truth = np.concatenate([p, jd, jp, b, np.zeros(ns), s, ba])
    gains, com = np.ones(nt), np.zeros(3)
    for _ in range(4):  # Gauss-Newton on p x F from the nominal gains and the origin
        phi, y = joint_design(reg, gains, com, jd, mass, r_imu, False)
        theta = np.linalg.lstsq(phi.reshape(-1, phi.shape[2]), y.reshape(-1), rcond=None)[0]
        gains, com = theta[14:18], theta[0:3]
    np.testing.assert_allclose(theta, truth, atol=1e-9)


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
    # seed 1 of `cubelog bench --disturbances realistic`, the seed the 2 Hz corner and the
    # model-error term were chosen on: with benchmarks/ident_variants.py's
    # estimator("two_steps_8hz") run 11 was 2.2 mm off in x and run 13 1.6 mm in z; with
    # estimator("joint_8hz") runs 13 and 44 (their gyro noise 9.2 and 5.4 times the default)
    # were 2.2 and 2.4 mm off in y
    spec = draw_runs(100, 1, VARY)[run]
    f = fly(spec, 150.0)
    out = IdentEstimator().run(f.inputs, f.params)
    err = np.abs(out.trace.com[-1] - f.truth)
    ci = out.trace.internals["ci95"][-1]
    assert np.all(err < 1e-3), err
    assert np.all(ci < 1.5e-3), ci  # within 1 mm without an interval blown up to say so
    j_true = np.diag(f.inertia)
    assert np.all(np.abs(np.asarray(out.details["inertia_diag"]) / j_true - 1.0) < 0.25)

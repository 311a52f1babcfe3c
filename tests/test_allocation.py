"""Sequential allocation: feasible wrenches are produced exactly once the servos settle."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import assume, example, given, settings
from hypothesis import strategies as st

from cubelog.model.allocation import (
    NOT_SETTLED,
    SERVO1_SAT,
    SERVO2_SAT,
    THRUST_HIGH,
    THRUST_LOW,
    allocate,
    allocate_settled,
    limits_array,
)
from cubelog.model.geometry import geo_array, net_force, torque
from cubelog.model.params import VehicleParams

V = VehicleParams()
GEO = geo_array(V)
LIM = limits_array(V)


@settings(max_examples=300, deadline=None)
@given(
    tau=st.tuples(st.floats(-0.5, 0.5), st.floats(-0.5, 0.5), st.floats(-0.02, 0.02)),
    fxy=st.lists(st.floats(-3.0, 3.0), min_size=2, max_size=2),
    fz=st.floats(-35.0, -15.0),
    pc=st.lists(st.floats(-0.03, 0.03), min_size=3, max_size=3),
)
# found by hypothesis: the servos settle slowly here (100 rounds left 4e-6 N m)
@example(
    tau=(0.43359375, -0.4375, 0.010315769290735119),
    fxy=[1.3828125, -0.3125],
    fz=-21.8125,
    pc=[0.0078125, 0.0, 0.0],
)
def test_feasible_wrench_is_produced_exactly(
    tau: tuple[float, float, float], fxy: list[float], fz: float, pc: list[float]
) -> None:
    """Yaw authority is small (xi = 0.01 m), so yaw torques are drawn within +-0.02 N m;
    wrenches the allocation reports as saturated are not feasible and are skipped."""
    t_des = np.array(tau)
    f_des = np.array([fxy[0], fxy[1], fz])
    p = np.array(pc)
    c1, c2, flags = allocate_settled(t_des, f_des, p, V)
    assume(flags == 0)
    np.testing.assert_allclose(torque(c1, c2[0], c2[1], p, GEO), t_des, atol=1e-9)
    np.testing.assert_allclose(net_force(c1, c2[0], c2[1]), f_des, atol=1e-9)


def test_servos_that_never_settle_are_reported() -> None:
    """Found by hypothesis: near the servo limit the fixed-point rounds cycle between a
    saturated and an unsaturated round; it used to end on the unsaturated one and report 0
    (no saturation) for a wrench it did not produce (0.08 N m off in yaw)."""
    t_des, f_des = np.array([-0.4375, -0.375, 0.0]), np.array([1.0, -2.0, -15.0])
    c1, c2, flags = allocate_settled(t_des, f_des, np.zeros(3), V)
    assert flags & NOT_SETTLED and flags & SERVO1_SAT
    assert np.max(np.abs(torque(c1, c2[0], c2[1], np.zeros(3), GEO) - t_des)) > 1e-3


def test_servo_saturation_is_reported() -> None:
    _, c2, flags = allocate(
        np.zeros(3), np.array([0.0, 12.0, -23.6]), np.zeros(3), 0.0, 0.0, GEO, LIM
    )
    assert flags & SERVO1_SAT and not flags & SERVO2_SAT
    assert c2[0] == pytest.approx(V.servo_limit)
    _, c2, flags = allocate(
        np.zeros(3), np.array([-12.0, 0.0, -23.6]), np.zeros(3), 0.0, 0.0, GEO, LIM
    )
    assert flags & SERVO2_SAT
    assert c2[1] == pytest.approx(V.servo_limit)


def test_thrust_saturation_is_reported() -> None:
    c1, _, flags = allocate(
        np.array([3.0, 0.0, 0.0]), np.array([0.0, 0.0, -23.6]), np.zeros(3), 0.0, 0.0, GEO, LIM
    )
    assert flags & THRUST_HIGH and flags & THRUST_LOW
    assert c1.max() == V.thrust_max and c1.min() == V.thrust_min


def test_measured_servo_angles_are_used() -> None:
    """Step 1 uses the servo angles in force: M changes with them."""
    t = np.array([0.05, -0.02, 0.01])
    f = np.array([0.5, 1.0, -23.6])
    a, _, _ = allocate(t, f, np.zeros(3), 0.0, 0.0, GEO, LIM)
    b, _, _ = allocate(t, f, np.zeros(3), 0.1, -0.05, GEO, LIM)
    assert np.max(np.abs(a - b)) > 1e-3
    np.testing.assert_allclose(torque(b, 0.1, -0.05, np.zeros(3), GEO), t, atol=1e-12)

"""The vehicle description: the cube instance reproduces the paper's wrench (Eqs. 3 and 6)."""

from __future__ import annotations

import math

import numpy as np

from cubelog.model.geometry import geo_array, net_force, torque
from cubelog.model.params import VehicleParams
from cubelog.vehicle import ThrustCurve, Thruster, Vehicle, cube


def test_cube_wrench_equals_the_papers_equations() -> None:
    vp = VehicleParams()
    veh = cube(vp)
    rng = np.random.default_rng(3)
    thrust = rng.uniform(2.0, 12.0, (50, 4))
    servo = rng.uniform(-0.3, 0.3, (50, 2))
    pc = np.array([0.0175, 0.0085, -0.043])
    force, tq = veh.force_torque(thrust, servo, pc)
    geo = geo_array(vp)
    for k in range(50):
        np.testing.assert_allclose(
            force[k], net_force(thrust[k], servo[k, 0], servo[k, 1]), atol=1e-12
        )
        np.testing.assert_allclose(
            tq[k], torque(thrust[k], servo[k, 0], servo[k, 1], pc, geo), atol=1e-12
        )
    assert veh.structure == "cube" and veh.common_axis() is None and veh.thrust_scale_known


def test_parallel_fixed_thrusters_have_a_common_axis() -> None:
    pwm = ThrustCurve(
        unit="pwm", cmd_min=1000, cmd_max=2000, spin_min=0.15, spin_max=0.95, expo=0.65
    )
    quad = Vehicle(
        "quad",
        tuple(
            Thruster(str(i), (0.1 * c, 0.1 * s, 0.0), curve=pwm)
            for i, (c, s) in enumerate([(1, 1), (-1, -1), (1, -1), (-1, 1)])
        ),
    )
    axis = quad.common_axis()
    assert axis is not None and np.allclose(axis, [0, 0, -1])
    assert not quad.thrust_scale_known
    # the curve's inverse is exact on its range, and relative thrust is 0 below spin_min
    cmd = pwm.command(np.linspace(0.0, 1.0, 11))
    np.testing.assert_allclose(pwm.thrust(cmd), np.linspace(0.0, 1.0, 11), atol=1e-12)
    assert pwm.thrust(1100.0) == 0.0 and math.isclose(float(pwm.thrust(1950.0)), 1.0)


def test_standard_frames_balance_yaw_and_sit_on_their_arms() -> None:
    from cubelog.vehicle.frames import FRAMES, standard

    for name in FRAMES:
        veh = standard(name, arm_length=0.2, km=0.02)
        n = veh.n_thrusters
        # equal thrust: no torque at all (arms balanced, spins alternate), force straight up
        force, tq = veh.force_torque(np.full((1, n), 5.0))
        np.testing.assert_allclose(tq, 0.0, atol=1e-12)
        np.testing.assert_allclose(force, [[0.0, 0.0, -5.0 * n]], atol=1e-12)
        np.testing.assert_allclose(np.linalg.norm(veh.positions()[:, :2], axis=1), 0.2)
    quad = standard("quad-x")
    # motor 1 is front right: more thrust on it rolls left (-x torque) and pitches nose up (+y)
    _, tq = quad.force_torque(np.array([[6.0, 5.0, 5.0, 5.0]]))
    assert tq[0, 0] < 0 and tq[0, 1] > 0

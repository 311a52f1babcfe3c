"""Geometry: Eq. (6) as printed equals the cross-product form of Eq. (1); Eq. (3) net force."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from cubelog.model.geometry import (
    geo_array,
    m_tau,
    mapping_matrix,
    net_force,
    thruster_directions,
    torque,
    torque_cross_product,
)
from cubelog.model.params import VehicleParams

GEO = geo_array(VehicleParams())


def eq6_as_printed(
    pc: np.ndarray, th1: float, th2: float, r: float, l: float, xi: float
) -> np.ndarray:
    """Eq. (6) of the paper, typed in element by element."""
    xc, yc, zc = pc
    s1, c1, s2, c2 = np.sin(th1), np.cos(th1), np.sin(th2), np.cos(th2)
    return np.array(
        [
            [
                -(l - zc) * s1 + yc * c1,
                (r + yc) * c2 + xi * s2,
                -(l - zc) * s1 + yc * c1,
                -(r - yc) * c2 + xi * s2,
            ],
            [
                (r - xc) * c1 + xi * s1,
                (l + zc) * s2 - xc * c2,
                -(r + xc) * c1 + xi * s1,
                (l + zc) * s2 - xc * c2,
            ],
            [
                (r - xc) * s1 - xi * c1,
                -(r + yc) * s2 + xi * c2,
                -(r + xc) * s1 - xi * c1,
                (r - yc) * s2 + xi * c2,
            ],
        ]
    )


angles = st.floats(-0.6, 0.6)
coms = st.lists(st.floats(-0.1, 0.1), min_size=3, max_size=3)
thrusts = st.lists(st.floats(0.0, 15.0), min_size=4, max_size=4)


@settings(max_examples=300, deadline=None)
@given(th1=angles, th2=angles, pc=coms, c1=thrusts)
def test_eq6_matches_cross_product_form(
    th1: float, th2: float, pc: list[float], c1: list[float]
) -> None:
    p = np.array(pc)
    f = np.array(c1)
    printed = eq6_as_printed(p, th1, th2, 0.109, 0.015, 0.01)
    np.testing.assert_allclose(m_tau(p, th1, th2, GEO), printed, atol=1e-15)
    np.testing.assert_allclose(printed @ f, torque_cross_product(f, th1, th2, p, GEO), atol=1e-12)
    np.testing.assert_allclose(torque(f, th1, th2, p, GEO), printed @ f, atol=1e-12)


@settings(max_examples=200, deadline=None)
@given(th1=angles, th2=angles, c1=thrusts)
def test_net_force_is_sum_of_thrust_vectors(th1: float, th2: float, c1: list[float]) -> None:
    f = np.array(c1)
    dirs = thruster_directions(th1, th2)
    np.testing.assert_allclose(net_force(f, th1, th2), (dirs * f[:, None]).sum(0), atol=1e-12)


def test_mapping_matrix_last_row_is_fz() -> None:
    m = mapping_matrix(np.zeros(3), 0.1, -0.2, GEO)
    np.testing.assert_allclose(m[3], [-np.cos(0.1), -np.cos(-0.2), -np.cos(0.1), -np.cos(-0.2)])


@pytest.mark.parametrize("seed", range(5))
def test_torque_shift_is_force_cross_com(seed: int) -> None:
    """T(p_c) = T(0) - p_c x F: the identity the ESC and KF rest on."""
    rng = np.random.default_rng(seed)
    f = rng.uniform(2, 8, 4)
    th1, th2 = rng.uniform(-0.3, 0.3, 2)
    pc = rng.uniform(-0.05, 0.05, 3)
    force = net_force(f, th1, th2)
    np.testing.assert_allclose(
        torque(f, th1, th2, pc, GEO),
        torque(f, th1, th2, np.zeros(3), GEO) - np.cross(pc, force),
        atol=1e-12,
    )

"""What the actuators do, for any vehicle: the estimators' regressors from a vehicle description.

Every CoM estimator needs, per sample, the torque of the actuators about the body origin
(T_geom) and their net force F; the identification needs them per thruster, through the rotor
lag, with their derivatives by each servo angle. For the paper's cube (the default) these come
from the compiled cube kernels (:func:`cubelog.model.esc.geometry_terms_all`,
:func:`cubelog.replay.ident_kernel.thruster_regressors`), unchanged. For any other
:class:`~cubelog.vehicle.description.Vehicle` (N thrusters, S servos, or none) they come from
:meth:`Vehicle.force_torque` and :meth:`Vehicle.directions`, vectorised over the samples:

- u_i(theta) = R(k_i, theta_s(i)) a_i, M_i = r_i x u_i + spin_i km_i u_i (about the origin);
- d u_i / d theta_j = k_i x u_i for the thrusters servo j tilts (0 for the others), so
  d M_i / d theta_j = r_i x (k_i x u_i) + spin_i km_i (k_i x u_i).
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt

from cubelog.model.esc import geometry_terms_all
from cubelog.model.geometry import geo_array
from cubelog.model.params import Params, VehicleParams
from cubelog.replay.filters import lag
from cubelog.vehicle.description import Vehicle, cube

FloatArray = npt.NDArray[np.float64]


def is_cube(vehicle: Vehicle | None, hardware: VehicleParams) -> bool:
    """Whether the compiled cube kernels compute this vehicle exactly: None (the default), or a
    vehicle with the paper's structure and the geometry of ``hardware`` (r, l, xi)."""
    if vehicle is None:
        return True
    if vehicle.structure != "cube":
        return False
    ref = cube(hardware)
    return bool(
        np.array_equal(vehicle.positions(), ref.positions())
        and all(t.km == r.km for t, r in zip(vehicle.thrusters, ref.thrusters, strict=True))
    )


def structure_note(
    vehicle: Vehicle, what: str, outcome: str = "no estimate (use ident, kf, ekf or batch)"
) -> str:
    """The one line a part that needs the paper's structure gives for another vehicle."""
    return (
        f"{what} needs the paper's structure (four thrusters on two tilt axes, Eq. 6); vehicle "
        f"{vehicle.name!r} ({vehicle.n_thrusters} thrusters, {len(vehicle.servos)} servos) does "
        f"not have it: {outcome}"
    )


def actuator_terms(
    thrust: FloatArray, servo: FloatArray, params: Params, vehicle: Vehicle | None = None
) -> tuple[FloatArray, FloatArray]:
    """T_geom (torque about the body origin) and F (net force) of every sample.

    Args:
        thrust: (n, N) thrusts, N.
        servo: (n, S) servo angles, rad.
        params: Parameters (the cube's geometry).
        vehicle: The vehicle (None: the cube of ``params``).

    Returns:
        (T_geom (n, 3) N m, F (n, 3) N), C-contiguous.
    """
    if is_cube(vehicle, params.vehicle):
        return geometry_terms_all(thrust, servo, geo_array(params.vehicle))
    assert vehicle is not None
    force, torque = vehicle.force_torque(thrust, servo if servo.shape[1] else None)
    if force.shape[0] != thrust.shape[0]:  # no servos: one direction set broadcast
        force = np.broadcast_to(force, (thrust.shape[0], 3))
    return np.ascontiguousarray(torque), np.ascontiguousarray(force)


def lagged(thrust: FloatArray, alpha: float) -> FloatArray:
    """First-order lag of each column, f += alpha (c - f), started at the first command
    (as :func:`cubelog.replay.ident_kernel.thruster_regressors` does)."""
    if alpha >= 1.0 or thrust.shape[0] == 0:
        return np.asarray(thrust, dtype=np.float64)
    return lag(thrust, alpha)


def thruster_regressors_vehicle(
    thrust: FloatArray, servo: FloatArray, vehicle: Vehicle, alpha: float, dec: int
) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
    """Block means of u_i F_i, M_i F_i and their derivatives by each servo angle, any vehicle.

    The general counterpart of :func:`cubelog.replay.ident_kernel.thruster_regressors`
    (same definitions, vectorised over the samples).

    Args:
        thrust: (n, N) thrust commands, N.
        servo: (n, S) servo angles, rad.
        vehicle: The vehicle.
        alpha: Rotor-lag filter gain per sample (1: no lag).
        dec: Samples per block.

    Returns:
        force (nd, N, 3), moment (nd, N, 3), dforce (nd, S, 3), dmoment (nd, S, 3) with
        nd = n // dec.
    """
    nd = thrust.shape[0] // dec
    cut = nd * dec
    f = lagged(np.asarray(thrust[:cut], dtype=np.float64), alpha)
    n_s = len(vehicle.servos)
    u = vehicle.directions(servo[:cut] if n_s else None)
    u = np.broadcast_to(u, (cut, vehicle.n_thrusters, 3))
    pos = vehicle.positions()
    c = np.array([t.spin * t.km for t in vehicle.thrusters])
    uf = u * f[:, :, None]
    mom = np.cross(pos[None, :, :], uf) + c[None, :, None] * uf

    def block(x: FloatArray) -> FloatArray:
        return np.ascontiguousarray(x.reshape(nd, dec, *x.shape[1:]).mean(axis=1))

    dfo = np.zeros((cut, n_s, 3))
    dmo = np.zeros((cut, n_s, 3))
    for i, t in enumerate(vehicle.thrusters):
        if t.servo is None or t.tilt_axis is None:
            continue
        du = np.cross(np.asarray(t.tilt_axis, dtype=np.float64)[None, :], uf[:, i, :])
        dfo[:, t.servo, :] += du
        dmo[:, t.servo, :] += np.cross(pos[i][None, :], du) + c[i] * du
    return block(uf), block(mom), block(dfo), block(dmo)

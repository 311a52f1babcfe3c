"""Allocation replay: rerun the sequential allocation on the logged desired wrench and compare
it with the logged actuator commands; the wrench the logged actuators produce for a given CoM;
intervals of servo or thrust saturation."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import numpy.typing as npt
from numba import njit

from cubelog.errors import ReplayError
from cubelog.log.flightlog import FlightLog, hold
from cubelog.model.allocation import SERVO_SAT, THRUST_SAT, allocate, limits_array
from cubelog.model.esc import geometry_terms_all
from cubelog.model.geometry import geo_array
from cubelog.model.params import Params
from cubelog.replay.actuators import is_cube, structure_note
from cubelog.vehicle.description import Vehicle

FloatArray = npt.NDArray[np.float64]


@njit(cache=True)
def _allocate_all(
    wrench: FloatArray, phat: FloatArray, servo: FloatArray, geo: FloatArray, lim: FloatArray
) -> tuple[FloatArray, FloatArray, npt.NDArray[np.int64]]:
    n = wrench.shape[0]
    c1 = np.empty((n, 4))
    c2 = np.empty((n, 2))
    flags = np.empty(n, dtype=np.int64)
    # One set of input buffers for every step (allocate reads them and keeps nothing), not
    # three new arrays per sample.
    tq = np.empty(3)
    fd = np.empty(3)
    ph = np.empty(3)
    for k in range(n):
        for i in range(3):
            tq[i] = wrench[k, i]
            fd[i] = wrench[k, 3 + i]
            ph[i] = phat[k, i]
        a, b, f = allocate(
            tq,
            fd,
            ph,
            servo[k, 0],
            servo[k, 1],
            geo,
            lim,
        )
        c1[k] = a
        c2[k] = b
        flags[k] = f
    return c1, c2, flags


def produced_wrench(
    thrust: FloatArray, servo: FloatArray, com: FloatArray, params: Params
) -> FloatArray:
    """(N, 6) [torque about ``com``, force] that thrusts and servo angles produce (Eqs. 3, 6)."""
    tg, fo = geometry_terms_all(
        np.ascontiguousarray(thrust), np.ascontiguousarray(servo), geo_array(params.vehicle)
    )
    return np.column_stack([tg - np.cross(np.broadcast_to(com, fo.shape), fo), fo])


def intervals(t_s: FloatArray, mask: npt.NDArray[np.bool_]) -> list[tuple[float, float]]:
    """Contiguous [start, end] times where ``mask`` holds."""
    if not mask.any():
        return []
    edges = np.diff(mask.astype(np.int8), prepend=0, append=0)
    starts = np.flatnonzero(edges == 1)
    ends = np.flatnonzero(edges == -1) - 1
    return [(float(t_s[a]), float(t_s[b])) for a, b in zip(starts, ends, strict=True)]


@dataclass
class AllocationReplay:
    """Differences between the rerun allocation and the logged commands, and saturation."""

    samples: int
    thrust_max_diff: float
    thrust_rms_diff: float
    servo_max_diff: float
    servo_rms_diff: float
    servo_saturated: list[tuple[float, float]] = field(default_factory=list)
    thrust_saturated: list[tuple[float, float]] = field(default_factory=list)

    def as_dict(self) -> dict[str, object]:
        """JSON-friendly."""
        return {
            "samples": self.samples,
            "thrust_max_diff_n": self.thrust_max_diff,
            "thrust_rms_diff_n": self.thrust_rms_diff,
            "servo_max_diff_rad": self.servo_max_diff,
            "servo_rms_diff_rad": self.servo_rms_diff,
            "servo_saturated_intervals_s": self.servo_saturated,
            "thrust_saturated_intervals_s": self.thrust_saturated,
        }


def replay_allocation(
    log: FlightLog, params: Params, vehicle: Vehicle | None = None
) -> AllocationReplay | None:
    """Rerun the allocation on a log's desired wrench (None when the log lacks the inputs).

    The CoM estimate the allocation used is the logged onboard estimate (``com_est``), else the
    parameters' initial estimate; the servo angles are the measured ones held on the wrench clock.

    Raises:
        ReplayError: For a vehicle without the paper's structure (the two-step allocation of
            Eqs. 7-11 is the cube's), in one line saying so.
    """
    if not is_cube(vehicle, params.vehicle):
        assert vehicle is not None
        raise ReplayError(structure_note(vehicle, "the allocation replay", "not replayed"))
    w = log.signal("wrench_des")
    c1 = log.signal("thrust_cmd")
    sv = log.signal("servo_meas") or log.signal("servo_cmd")
    c2 = log.signal("servo_cmd")
    if w is None or c1 is None or sv is None or c2 is None:
        return None
    t = w.time_ns
    servo, _ = hold(sv.time_ns, sv.values, t)
    est = log.signal("com_est")
    phat = (
        hold(est.time_ns, est.values, t)[0]
        if est is not None
        else np.tile(params.esc.p0, (len(t), 1))
    )
    # The allocation at step k uses the estimate of step k-1 (updated after allocating).
    phat = np.vstack([np.asarray(params.esc.p0, float)[None, :], phat[:-1]])
    a1, a2, flags = _allocate_all(
        np.ascontiguousarray(w.values),
        np.ascontiguousarray(phat),
        np.ascontiguousarray(servo),
        geo_array(params.vehicle),
        limits_array(params.vehicle),
    )
    l1 = hold(c1.time_ns, c1.values, t)[0]
    l2 = hold(c2.time_ns, c2.values, t)[0]
    d1 = a1 - l1
    d2 = a2 - l2
    ts = (t - t[0]) * 1e-9
    return AllocationReplay(
        len(t),
        float(np.max(np.abs(d1))),
        float(np.sqrt(np.mean(d1**2))),
        float(np.max(np.abs(d2))),
        float(np.sqrt(np.mean(d2**2))),
        intervals(ts, (flags & SERVO_SAT) != 0),
        intervals(ts, (flags & THRUST_SAT) != 0),
    )

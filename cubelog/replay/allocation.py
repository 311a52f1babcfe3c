"""Allocation replay: rerun the sequential allocation on the logged desired wrench and compare
it with the logged actuator commands; the wrench the logged actuators produce for a given CoM;
intervals of servo or thrust saturation."""

from __future__ import annotations

import itertools
from dataclasses import dataclass, field

import numpy as np
import numpy.typing as npt

from cubelog.errors import ReplayError
from cubelog.jit import njit
from cubelog.log.flightlog import FlightLog, _same_clock, hold
from cubelog.model.allocation import SERVO_SAT, THRUST_SAT, allocate_sc, limits_array
from cubelog.model.esc import geometry_terms_all
from cubelog.model.geometry import geo_array
from cubelog.model.params import Params
from cubelog.replay.actuators import is_cube, structure_note
from cubelog.vehicle.description import Vehicle

FloatArray = npt.NDArray[np.float64]


@njit(cache=True, nogil=True)
def _allocate_into(
    wrench: FloatArray,
    phat: FloatArray,
    servo: FloatArray,
    geo: FloatArray,
    lim: FloatArray,
    c1: FloatArray,
    c2: FloatArray,
    flags: npt.NDArray[np.int64],
) -> None:
    """:func:`allocate` on every row, into ``c1`` (N, 4), ``c2`` (N, 2) and ``flags`` (N)."""
    # allocate's arithmetic without its three new arrays per sample: one scratch matrix for
    # every step, the thrusts written straight into their row.
    m = np.empty((4, 4))
    limits = (lim[0], lim[1], lim[2])
    for k in range(wrench.shape[0]):
        th1 = servo[k, 0]
        th2 = servo[k, 1]
        a, b, f = allocate_sc(
            (wrench[k, 0], wrench[k, 1], wrench[k, 2]),
            (wrench[k, 3], wrench[k, 4], wrench[k, 5]),
            (phat[k, 0], phat[k, 1], phat[k, 2]),
            (np.sin(th1), np.cos(th1), np.sin(th2), np.cos(th2)),
            geo,
            limits,
            m,
            c1[k],
        )
        c2[k, 0] = a
        c2[k, 1] = b
        flags[k] = f


PARALLEL_MIN_ROWS = 200_000
"""Rows from which the allocation rerun is split over the CPUs (each row stands alone)."""


def _allocate_all(
    wrench: FloatArray, phat: FloatArray, servo: FloatArray, geo: FloatArray, lim: FloatArray
) -> tuple[FloatArray, FloatArray, npt.NDArray[np.int64]]:
    """:func:`allocate` on every row of the desired wrench: (C1 (N, 4), C2 (N, 2), flags (N)).

    A long log is cut into one block of rows per CPU, allocated in threads (the kernel releases
    the GIL; every row depends only on its own inputs, so the numbers are the same)."""
    n = wrench.shape[0]
    c1 = np.empty((n, 4))
    c2 = np.empty((n, 2))
    flags = np.empty(n, dtype=np.int64)
    workers = min(_cpus(), max(1, n // PARALLEL_MIN_ROWS))
    if workers < 2:
        _allocate_into(wrench, phat, servo, geo, lim, c1, c2, flags)
        return c1, c2, flags
    from concurrent.futures import ThreadPoolExecutor

    edges = [n * i // workers for i in range(workers + 1)]
    with ThreadPoolExecutor(workers) as pool:
        jobs = [
            pool.submit(
                _allocate_into,
                wrench[a:b],
                phat[a:b],
                servo[a:b],
                geo,
                lim,
                c1[a:b],
                c2[a:b],
                flags[a:b],
            )
            for a, b in itertools.pairwise(edges)
        ]
        for job in jobs:
            job.result()
    return c1, c2, flags


def _cpus() -> int:
    """CPUs this process may run on."""
    import os

    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not Linux
        return os.cpu_count() or 1


def _on_clock(t_src: npt.NDArray[np.int64], v: FloatArray, t: npt.NDArray[np.int64]) -> FloatArray:
    """``v`` held on ``t`` (:func:`hold`): ``v`` itself, not a copy, when ``t`` is its own
    clock (read only here)."""
    if _same_clock(t_src, t):
        return v
    return hold(t_src, v, t)[0]


def _max_and_rms(d: FloatArray) -> tuple[float, float]:
    """``max(|d|)`` and ``sqrt(mean(d**2))`` (the same numbers), with one scratch array."""
    scratch = np.abs(d)
    peak = float(np.max(scratch))
    np.square(d, out=scratch)
    return peak, float(np.sqrt(np.mean(scratch)))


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


ALLOCATION_SIGNALS = ("wrench_des", "thrust_cmd", "servo_meas", "servo_cmd", "com_est")
"""The signals :func:`replay_allocation` reads."""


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
    # The allocation at step k uses the estimate of step k-1 (updated after allocating); the
    # parameters' initial estimate at the first step (and at every step without a logged one).
    p0 = np.asarray(params.esc.p0, float)
    phat = np.empty((len(t), 3))
    phat[:1] = p0
    phat[1:] = _on_clock(est.time_ns, est.values, t)[:-1] if est is not None else p0
    a1, a2, flags = _allocate_all(
        np.ascontiguousarray(w.values),
        phat,
        np.ascontiguousarray(servo),
        geo_array(params.vehicle),
        limits_array(params.vehicle),
    )
    del phat, servo
    a1 -= _on_clock(c1.time_ns, c1.values, t)  # the differences, in place
    a2 -= _on_clock(c2.time_ns, c2.values, t)
    thrust_max, thrust_rms = _max_and_rms(a1)
    servo_max, servo_rms = _max_and_rms(a2)
    del a1, a2
    ts = (t - t[0]) * 1e-9
    return AllocationReplay(
        len(t),
        thrust_max,
        thrust_rms,
        servo_max,
        servo_rms,
        intervals(ts, (flags & SERVO_SAT) != 0),
        intervals(ts, (flags & THRUST_SAT) != 0),
    )

"""The estimator protocol: what every CoM estimator takes and returns.

Every estimator takes :class:`ReplayInputs` and returns an :class:`EstimatorOutput`: a trace
(time, p_hat(t) and its internals) and a summary. Replay, compare and reports treat every
estimator alike through :data:`cubelog.replay.registry.ESTIMATORS`. This module imports no
estimator; the estimators import it.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np
import numpy.typing as npt

from cubelog.model.params import Params
from cubelog.replay.inputs import ReplayInputs

FloatArray = npt.NDArray[np.float64]


@dataclass
class Trace:
    """An estimator's output over time.

    Attributes:
        time_ns: Timestamps of the trace rows.
        com: (M, 3) CoM estimate, m, body FRD.
        internals: Named (M, 3) internal signals (for the ESC: ``gamma``, ``v``, ``delta_t``).
    """

    time_ns: npt.NDArray[np.int64]
    com: FloatArray
    internals: dict[str, FloatArray] = field(default_factory=dict)


@dataclass
class EstimatorOutput:
    """What an estimator returns: trace, observability and timing.

    ``warnings`` are what a user must see (an axis that is not observable); ``notes`` are
    diagnostics (noise levels used, excitation), kept in the result but not printed as warnings.
    The trace's ``ci95`` internal, when present, is the 95 % half-width per axis over time (m);
    an estimator without one says why in ``interval_note``. ``details`` holds named estimates
    of nuisance parameters (JSON-friendly).
    """

    name: str
    trace: Trace
    observable: tuple[bool, bool, bool]
    seconds: float
    notes: list[str] = field(default_factory=list)
    warnings: list[str] = field(default_factory=list)
    details: dict[str, Any] = field(default_factory=dict)
    interval_note: str = ""


class Estimator(Protocol):
    """The estimator protocol.

    Before an estimator is timed (``compare``'s ``us_per_sample``), :func:`warm` runs it once on
    the first :data:`WARM_SAMPLES` samples, so that every estimator is timed warm alike (numba
    kernels loaded from their cache, lazy imports done); the ESC also warms itself in ``run``.
    """

    name: str

    def run(self, inputs: ReplayInputs, params: Params, stride: int = 1) -> EstimatorOutput:
        """Estimate the CoM over the inputs (trace every ``stride``-th sample)."""
        ...


WARM_SAMPLES = 200
"""Samples of the warm-up run before an estimator is timed."""


def warm(estimator: Estimator, inputs: ReplayInputs, params: Params) -> None:
    """Run ``estimator`` once on the first :data:`WARM_SAMPLES` samples of ``inputs`` (its
    result is dropped), so that its timed run does not pay for loading kernels or imports.

    Args:
        estimator: Any estimator of :data:`ESTIMATORS`.
        inputs: The inputs it will be timed on.
        params: The parameters it will run with.
    """
    estimator.run(inputs.slice(0, min(len(inputs), WARM_SAMPLES)), params)


def observability(inputs: ReplayInputs) -> tuple[tuple[bool, bool, bool], list[str]]:
    """Which axes the dither makes observable: x and y need d2 (on z), z needs d1 (on x, y)."""
    on = np.flatnonzero(inputs.active)
    if len(on) and on[-1] - on[0] + 1 == len(on):  # one span (as build_inputs makes it): a view
        d = inputs.dither[on[0] : on[-1] + 1]
    else:
        d = inputs.dither[on]
    has_d1 = bool(len(d)) and bool(np.any(d[:, 0] != 0.0) or np.any(d[:, 1] != 0.0))
    has_d2 = bool(len(d)) and bool(np.any(d[:, 2] != 0.0))
    notes = []
    if not has_d2:
        notes.append("no dither on z (d2): x and y of the CoM are not observable")
    if not has_d1:
        notes.append("no dither on x/y (d1): z of the CoM is not observable")
    return (has_d2, has_d2, has_d1), notes

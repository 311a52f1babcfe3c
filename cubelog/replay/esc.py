"""The ESC estimator of Sec. III-B, replayed on recorded data (kernel: cubelog.model.esc)."""

from __future__ import annotations

import time

import numpy as np
import numpy.typing as npt

from cubelog.model.esc import coefficients, esc_run, geometry_terms_all, initial_state
from cubelog.model.geometry import geo_array
from cubelog.model.params import EscParams, Params
from cubelog.replay.actuators import is_cube, structure_note
from cubelog.replay.inputs import ReplayInputs
from cubelog.replay.protocol import EstimatorOutput, Trace, observability

FloatArray = npt.NDArray[np.float64]


def _warm(geo: FloatArray) -> None:
    """Load the compiled kernels (from numba's cache) before timing."""
    one = np.zeros((2, 3))
    tg, fo = geometry_terms_all(np.ones((2, 4)), np.zeros((2, 2)), geo)
    esc_run(
        initial_state((0.0, 0.0, 0.0)),
        coefficients(EscParams(), 0.001),
        one,
        tg,
        fo,
        one,
        np.zeros(2, dtype=np.bool_),
        np.zeros((1, 3)),
        np.empty((2, 3)),
        np.empty((2, 3)),
        np.empty((2, 3)),
        np.empty((2, 3)),
        1,
    )


ESC_NO_INTERVAL = (
    "the ESC gives no interval: replayed open loop, it settles where the recorded motion puts "
    "it, and under model error that is biased by more than its own drift and gradient noise "
    "show (docs/identification.md)"
)


class EscEstimator:
    """The ESC estimator of Sec. III-B (compiled kernel, see :mod:`cubelog.model.esc`)."""

    name = "esc"

    def run(self, inputs: ReplayInputs, params: Params, stride: int = 1) -> EstimatorOutput:
        """Run the ESC on the inputs (on a vehicle without the paper's structure: no estimate,
        one warning saying so)."""
        if not is_cube(inputs.vehicle, params.vehicle):
            assert inputs.vehicle is not None
            empty = Trace(inputs.time_ns[-1:], np.full((1, 3), np.nan))
            return EstimatorOutput(
                self.name,
                empty,
                (False, False, False),
                0.0,
                warnings=[structure_note(inputs.vehicle, "the ESC")],
                interval_note=ESC_NO_INTERVAL,
            )
        geo = geo_array(params.vehicle)
        _warm(geo)
        t0 = time.perf_counter()
        tg, fo = geometry_terms_all(inputs.thrust, inputs.servo, geo)
        n = len(inputs)
        m = (n + stride - 1) // stride
        phat, gamma, v, dtq = (np.empty((m, 3)) for _ in range(4))
        ext = inputs.dw_ext is not None
        dw = inputs.dw_ext if inputs.dw_ext is not None else np.zeros((1, 3))
        esc_run(
            initial_state(params.esc.p0),
            coefficients(params.esc, inputs.dt, ext),
            inputs.gyro,
            tg,
            fo,
            inputs.dither,
            inputs.active,
            dw,
            phat,
            gamma,
            v,
            dtq,
            stride,
        )
        obs, notes = observability(inputs)
        trace = Trace(inputs.time_ns[::stride], phat, {"gamma": gamma, "v": v, "delta_t": dtq})
        return EstimatorOutput(
            self.name,
            trace,
            obs,
            time.perf_counter() - t0,
            warnings=notes,
            interval_note=ESC_NO_INTERVAL,
        )

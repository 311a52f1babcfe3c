"""The compiled pass behind :func:`cubelog.reports.spec.envelope`: which samples of a long
trace its display keeps (each bucket's minimum and maximum), in one read of the trace."""

from __future__ import annotations

import numpy as np
import numpy.typing as npt

from cubelog.jit import njit

FloatArray = npt.NDArray[np.float64]


@njit(cache=True, nogil=True)
def envelope_index(y: FloatArray, k: int, scale: float, scaled: bool) -> npt.NDArray[np.int64]:
    """Per run of ``k`` samples of ``y`` (times ``scale`` when ``scaled``; the last run holds
    the rest), the index of its minimum and of its maximum, the earlier first.

    The indices are those of ``argmin``/``argmax`` with each NaN taken as ``+inf`` for the
    minimum and ``-inf`` for the maximum (the first of equal values wins; a run of only NaN
    gives its first sample twice), read straight from ``y`` (any stride: no copy of a column).

    Args:
        y: The trace (1-D, float64).
        k: Samples per run (>= 1).
        scale: Factor the trace is drawn at (the values compared are ``y * scale``, as a
            scaled copy of the trace would hold them).
        scaled: Whether to apply ``scale``.

    Returns:
        int64 indices, two per run, in time order.
    """
    n = y.shape[0]
    full = n // k
    runs = full + (1 if n > full * k else 0)
    idx = np.empty(2 * runs, dtype=np.int64)
    for r in range(runs):
        s = r * k
        e = min(s + k, n)
        v = y[s] * scale if scaled else y[s]
        lo = np.inf if np.isnan(v) else v
        hi = -np.inf if np.isnan(v) else v
        i_lo = s
        i_hi = s
        for j in range(s + 1, e):
            v = y[j] * scale if scaled else y[j]
            if np.isnan(v):  # as +inf for the minimum, -inf for the maximum: never better
                continue
            if v < lo:
                lo = v
                i_lo = j
            if v > hi:
                hi = v
                i_hi = j
        idx[2 * r] = min(i_lo, i_hi)
        idx[2 * r + 1] = max(i_lo, i_hi)
    return idx

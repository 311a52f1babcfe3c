"""The digital filters the estimators use, without importing ``scipy.signal``.

``import scipy.signal`` (and ``scipy.stats``, which it imports) parses the docstring of every
array-API function at import: 2.3 s of a ``cubelog compare`` on a slow 2-core machine, for a
handful of small filters (``python -X importtime -m cubelog.cli compare LOG -e esc,kf``). These
are the same filters:

- :func:`butter2_lowpass`: the 2nd-order Butterworth low-pass (bilinear transform with
  prewarping), as ``scipy.signal.butter(2, fc, fs=fs, output="sos")`` and ``sosfilt_zi``
  compute it, to a few units in the 14th digit (the closed form and scipy's pole-zero route are
  both within 7e-14 of the exact coefficients over 300 random corners, checked with mpmath);
- :func:`lag`: the first-order lag y += a (x - y) started at steady state, compiled; it is the
  same arithmetic as ``scipy.signal.lfilter([a], [1, a - 1], x, axis=0, zi=(1 - a) * x[:1])``
  and gives the same bits;
- :func:`savgol`: the Savitzky-Golay smoother and derivative with ``mode="interp"``, as
  ``scipy.signal.savgol_filter`` (the edges are its own polynomial fits, the same numpy calls;
  the interior is its convolution, summed in another order: equal to 1e-15 relative);
- :func:`t_quantile`: Student's t quantile from ``scipy.special.stdtrit``, the function
  ``scipy.stats.t.ppf`` calls (the same bits, at a fifth of the import).

``tests/test_filters.py`` compares each with scipy's.
"""

from __future__ import annotations

import math

import numpy as np
import numpy.typing as npt

from cubelog.jit import njit

FloatArray = npt.NDArray[np.float64]


def butter2_lowpass(fc: float, fs: float) -> tuple[FloatArray, FloatArray]:
    """The 2nd-order Butterworth low-pass with corner ``fc`` at sample rate ``fs`` (Hz).

    Returns:
        ``c`` = [b0, b1, b2, a1, a2] (a0 = 1) and ``zi`` (2,), the direct-form-II-transposed
        state at steady state for a unit input (``scipy.signal.sosfilt_zi``).

    Raises:
        ValueError: Unless 0 < fc < fs / 2.
    """
    if not 0.0 < fc < 0.5 * fs:
        raise ValueError(f"low-pass corner {fc} Hz must lie in (0, {0.5 * fs}) Hz")
    k = math.tan(math.pi * fc / fs)
    k2 = k * k
    s2k = math.sqrt(2.0) * k
    norm = 1.0 / (1.0 + s2k + k2)
    b0 = k2 * norm
    b1 = 2.0 * b0
    a1 = 2.0 * (k2 - 1.0) * norm
    a2 = (1.0 - s2k + k2) * norm
    gain = (b0 + b1 + b0) / (1.0 + a1 + a2)
    z2 = b0 - a2 * gain
    c = np.array([b0, b1, b0, a1, a2], dtype=np.float64)
    return c, np.array([b1 - a1 * gain + z2, z2], dtype=np.float64)


@njit(cache=True)
def _lag_columns(x: FloatArray, a: float, passes: int) -> FloatArray:
    """``passes`` first-order lags of each column of ``x`` ((n, m)), each started at steady
    state for its first value, in ``scipy.signal.lfilter``'s arithmetic order."""
    n, m = x.shape
    out = x.copy()
    c = 1.0 - a
    for _ in range(passes):
        for j in range(m):
            z = c * out[0, j]
            for k in range(n):
                y = z + a * out[k, j]
                z = y * c
                out[k, j] = y
    return out


def lag(x: FloatArray, a: float, passes: int = 1) -> FloatArray:
    """First-order lag y_k = y_{k-1} + a (x_k - y_{k-1}) of each column of ``x`` ((n, m)),
    started at steady state (y_{-1} = x_0), applied ``passes`` times in cascade.

    Equal to ``scipy.signal.lfilter([a], [1, a - 1], x, axis=0, zi=(1 - a) * x[:1])`` (per
    pass), bit for bit.
    """
    arr = np.ascontiguousarray(x, dtype=np.float64)
    if arr.ndim != 2:
        raise ValueError(f"lag: expected an (n, m) array, got shape {arr.shape}")
    if arr.shape[0] == 0:
        return arr.copy()
    return np.asarray(_lag_columns(arr, float(a), int(passes)))


def _savgol_coeffs(window: int, order: int, deriv: int, delta: float) -> FloatArray:
    """The convolution weights of ``scipy.signal.savgol_coeffs`` (``use="conv"``): zeros for a
    derivative above the polynomial's order, as scipy gives."""
    if deriv > order:
        return np.zeros(window)
    half = window // 2
    pos = np.arange(-half, window - half, dtype=np.float64)[::-1]
    a = pos ** np.arange(order + 1).reshape(-1, 1)
    rhs = np.zeros(order + 1)
    rhs[deriv] = math.factorial(deriv) / delta**deriv
    coeffs, *_ = np.linalg.lstsq(a, rhs, rcond=None)
    return np.asarray(coeffs, dtype=np.float64)


@njit(cache=True)
def _convolve_columns(x: FloatArray, w: FloatArray, out: FloatArray) -> None:
    """out[k] = sum_i w[i] x[k + half - i] for each column, at every k whose window fits."""
    n, m = x.shape
    win = w.shape[0]
    half = win // 2
    for k in range(half, n - half):
        for j in range(m):
            s = 0.0
            for i in range(win):
                s += w[i] * x[k + half - i, j]
            out[k, j] = s


def _polyder(p: FloatArray, m: int) -> FloatArray:
    """The ``m``-th derivative of the polynomials in the columns of ``p`` (highest power first)."""
    if m == 0:
        return p
    n = len(p)
    if n <= m:
        return np.zeros_like(p[:1, ...])
    dp = p[:-m].copy()
    for k in range(m):
        dp *= np.arange(n - k - 1, m - k - 1, -1).reshape((n - m,) + (1,) * (p.ndim - 1))
    return dp


def savgol(
    x: FloatArray, window: int, order: int, deriv: int = 0, delta: float = 1.0
) -> FloatArray:
    """Savitzky-Golay filter of each column of ``x`` ((n, m)) along its rows.

    ``scipy.signal.savgol_filter(x, window, order, deriv=deriv, delta=delta, axis=0)`` (its
    default ``mode="interp"``: the first and last ``window // 2`` rows come from a polynomial
    fitted to the first and last ``window`` rows).

    Raises:
        ValueError: For an even window, ``order >= window`` or a window longer than ``x``.
    """
    arr = np.ascontiguousarray(x, dtype=np.float64)
    if arr.ndim != 2:
        raise ValueError(f"savgol: expected an (n, m) array, got shape {arr.shape}")
    if window % 2 != 1 or window < 1:
        raise ValueError(f"savgol: the window must be a positive odd number, got {window}")
    if order >= window:
        raise ValueError(f"savgol: order {order} must be less than the window {window}")
    n = arr.shape[0]
    if window > n:
        raise ValueError(f"savgol: window {window} is longer than the {n} samples")
    out = np.zeros_like(arr)
    _convolve_columns(arr, _savgol_coeffs(window, order, deriv, delta), out)
    half = window // 2
    steps = np.arange(window, dtype=np.float64)
    for lo, hi, first in ((0, window, 0), (n - window, n, window - half)):
        coeffs = _polyder(np.polyfit(steps, arr[lo:hi], order), deriv)
        at = np.arange(first, first + half).reshape(-1, 1)
        rows = slice(lo + first, lo + first + half)
        out[rows] = np.polyval(coeffs, at) / delta**deriv
    return out


def t_quantile(p: float, dof: int) -> float:
    """The ``p`` quantile of Student's t with ``dof`` degrees of freedom (``scipy.stats.t.ppf``)."""
    from scipy.special import stdtrit

    return float(stdtrit(float(dof), p))

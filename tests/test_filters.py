"""cubelog's own filters (``cubelog.replay.filters``) against scipy's, which they replace so that
no replay, compare or report imports ``scipy.signal``."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from scipy.signal import butter, lfilter, savgol_filter, sosfilt_zi, sosfiltfilt
from scipy.stats import t as student_t

from cubelog.replay import filters
from cubelog.replay.ident_data import _lowpass


@pytest.fixture(scope="module")
def walk() -> np.ndarray:
    """Three random-walk columns with a step, as a gyro or a thrust looks to a filter."""
    rng = np.random.default_rng(7)
    x = rng.normal(size=(3000, 3)).cumsum(axis=0)
    x[1500:] += 40.0
    return x


@pytest.mark.parametrize("a", [1e-4, 0.02, 0.5, 0.999])
@pytest.mark.parametrize("passes", [1, 2])
def test_lag_is_lfilter_bit_for_bit(walk: np.ndarray, a: float, passes: int) -> None:
    ref = walk
    for _ in range(passes):
        ref, _z = lfilter([a], [1.0, -(1.0 - a)], ref, axis=0, zi=(1.0 - a) * ref[:1])
    got = filters.lag(walk, a, passes)
    assert np.array_equal(got, ref)
    assert np.array_equal(filters.lag(walk[:0], a), walk[:0])


@pytest.mark.parametrize(
    ("window", "order", "deriv", "delta"),
    [
        (51, 3, 1, 1e-3),
        (51, 3, 0, 1e-3),
        (5, 3, 1, 0.01),
        (7, 2, 0, 1.0),
        (2999, 3, 1, 1e-3),
        (3000 - 1, 3, 0, 1.0),
        (1, 0, 1, 1e-3),  # the batch estimator's window for a 2- or 3-sample log
        (5, 1, 2, 1.0),  # a derivative above the order: zeros, as scipy
    ],
)
def test_savgol_is_scipys(
    walk: np.ndarray, window: int, order: int, deriv: int, delta: float
) -> None:
    ref = savgol_filter(walk, window, order, deriv=deriv, delta=delta, axis=0)
    got = filters.savgol(walk, window, order, deriv, delta)
    half = window // 2
    # the edges are the same polynomial fits, the interior the same sums in another order
    if half:
        assert np.array_equal(got[:half], ref[:half]) and np.array_equal(got[-half:], ref[-half:])
    np.testing.assert_allclose(got, ref, rtol=0, atol=1e-12 * np.max(np.abs(ref)))


@pytest.mark.parametrize(("window", "order"), [(6, 3), (5, 5), (3001, 3), (0, 0)])
def test_savgol_refuses_what_it_cannot_fit(walk: np.ndarray, window: int, order: int) -> None:
    with pytest.raises(ValueError, match="savgol"):
        filters.savgol(walk, window, order)


@pytest.mark.parametrize("fs", [25.0, 100.0, 1000.0, 1234.5])
@pytest.mark.parametrize("ratio", [0.003, 0.05, 0.3, 0.45])
def test_butter2_is_scipys_design(fs: float, ratio: float) -> None:
    sos = butter(2, ratio * fs, fs=fs, output="sos")
    c, zi = filters.butter2_lowpass(ratio * fs, fs)
    ref = np.array([sos[0, 0], sos[0, 1], sos[0, 2], sos[0, 4], sos[0, 5]])
    np.testing.assert_allclose(c, ref, rtol=1e-12, atol=0)
    np.testing.assert_allclose(zi, sosfilt_zi(sos)[0], rtol=1e-11, atol=1e-15)


def test_the_identification_low_pass_is_sosfiltfilt(walk: np.ndarray) -> None:
    fs, fc = 100.0, 4.0
    ref = sosfiltfilt(butter(2, fc, fs=fs, output="sos"), walk, axis=0, padlen=18)
    np.testing.assert_allclose(_lowpass(walk, fs, fc), ref, rtol=0, atol=1e-10)


@pytest.mark.parametrize("fc", [0.0, -1.0, 50.0, 80.0])
def test_butter2_refuses_a_corner_outside_nyquist(fc: float) -> None:
    with pytest.raises(ValueError, match="corner"):
        filters.butter2_lowpass(fc, 100.0)


@pytest.mark.parametrize("dof", [1, 2, 3, 7, 30, 301, 10**5])
def test_t_quantile_is_scipy_stats(dof: int) -> None:
    for p in (0.975, 0.5, 0.01):
        assert filters.t_quantile(p, dof) == student_t.ppf(p, dof)


def test_no_estimator_imports_scipy_signal_or_stats(hover_mcap: Path) -> None:
    """Every registered estimator (what a compare runs) on 30 s of the demo log with the smooth
    differentiator too, in a new interpreter: neither package is imported (``import
    scipy.signal`` was 2.3 s of a compare on a slow machine)."""
    code = (
        "import sys\n"
        "from cubelog.log import load\n"
        "from cubelog.replay import ESTIMATORS, build_inputs, params_for_log\n"
        "log = load(sys.argv[1])\n"
        "params, _ = params_for_log(log)\n"
        "for diff in ('causal', 'smooth'):\n"
        "    inputs = build_inputs(log, params, differentiator=diff).slice(0, 30_000)\n"
        "    for name in ESTIMATORS:\n"
        "        assert ESTIMATORS[name]().run(inputs, params).trace.com is not None\n"
        "print(sorted(m for m in sys.modules if m.startswith(('scipy.signal', 'scipy.stats'))))\n"
    )
    out = subprocess.run(
        [sys.executable, "-c", code, str(hover_mcap)], capture_output=True, text=True, check=True
    )
    assert out.stdout.strip() == "[]", out.stdout

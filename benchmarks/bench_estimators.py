"""Speed of the Kalman-filter CoM estimators on a real replay input, with filterpy in the same run.

The input: the hover-com scenario (150 s at 1 kHz, seed 1) simulated, written as MCAP, read back
with ``cubelog.log.load`` and turned into replay inputs with ``build_inputs`` (or ``--log PATH``).

Both paths of each comparison are timed alike: one warm-up call first (it imports filterpy and
loads numba's compiled kernel from its cache), then the best of ``--repeat`` calls (default 3)
on the same samples.

- filterpy KF: ``KalmanFilter`` predict + update with H set per step, timed on a prefix
  (``--prefix``, default 20 000 samples: the whole log would take about 5 s per call);
- numba KF: :func:`cubelog.replay.kf_kernel.kf_run` on the same prefix (the speedup, and the
  difference to filterpy: max abs over com, sigma and innovation), and on the whole log
  (steps/s);
- EKF: the 9-state augmented filter on the decimated measurement (every 10th sample), numba and
  filterpy's ``ExtendedKalmanFilter`` on the whole decimated log;
- batch: the whole :class:`BatchEstimator` run (samples/s);
- end to end: each registered estimator's ``run`` (measurement preparation included);
- a 10-minute 1 kHz log (``--long-s``, hover-com simulated in memory, not timed): each
  registered estimator's ``run`` on it, warm, best of 2 (``ident_10min_s`` beside the others).

Prints a table, then one JSON line last with ``kf_speedup_vs_filterpy``, ``kf_steps_per_s`` and
``kf_max_abs_diff_vs_filterpy``.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np


def best_of(fn: Callable[[], Any], repeat: int) -> tuple[float, Any]:
    """Smallest wall time of ``repeat`` calls of ``fn`` and the last result."""
    best = float("inf")
    out = None
    for _ in range(repeat):
        t0 = time.perf_counter()
        out = fn()
        best = min(best, time.perf_counter() - t0)
    return best, out


def load_inputs(log_path: str | None) -> tuple[Any, Any, str]:
    """Replay inputs and parameters of ``log_path`` or of a fresh hover-com simulation."""
    from cubelog.log import load
    from cubelog.replay import build_inputs, params_for_log

    if log_path is None:
        from cubelog.sim.logs import write_sim_log
        from cubelog.sim.scenario import builtin
        from cubelog.sim.simulate import simulate

        with tempfile.TemporaryDirectory(prefix="cubelog-bench-est-") as tmp:
            path = str(Path(tmp) / "hover.mcap")
            write_sim_log(simulate(dataclasses.replace(builtin("hover-com"), seed=1)), path)
            log = load(path)
            params, _ = params_for_log(log)
            inputs = build_inputs(log, params)
        return inputs, params, "hover-com simulated (seed 1), MCAP read back"
    log = load(log_path)
    params, _ = params_for_log(log)
    return build_inputs(log, params), params, log_path


def time_estimators(inputs: Any, params: Any) -> dict[str, float]:
    """Each registered estimator's ``run`` on ``inputs``: warmed on a slice, best of 2, s."""
    from cubelog.replay.protocol import warm
    from cubelog.replay.registry import ESTIMATORS, get_estimator

    out = {}
    for name in ESTIMATORS:
        est = get_estimator(name)
        warm(est, inputs, params)
        out[name], _ = best_of(lambda est=est: est.run(inputs, params), 2)
    return out


def long_log(seconds: float) -> tuple[Any, Any]:
    """Replay inputs of a hover-com flight of ``seconds`` at 1 kHz, simulated in memory."""
    from cubelog.log.flightlog import FlightLog
    from cubelog.parsers.base import ParsedLog
    from cubelog.replay import build_inputs, params_for_log
    from cubelog.sim.logs import sim_meta, sim_topics
    from cubelog.sim.scenario import builtin
    from cubelog.sim.simulate import simulate

    res = simulate(dataclasses.replace(builtin("hover-com"), seed=3, duration=seconds))
    topics = {t.name: t for t in sim_topics(res)}
    log = FlightLog.from_parsed(ParsedLog("long", "memory", topics, sim_meta(res)))
    params, _ = params_for_log(log)
    return build_inputs(log, params), params


def main() -> None:
    """Run the benchmark and print the table and the JSON line."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--log", help="a log to replay instead of a fresh hover-com simulation")
    ap.add_argument("--prefix", type=int, default=20000, help="samples for filterpy's KF")
    ap.add_argument("--repeat", type=int, default=3, help="timed calls per path (best kept)")
    ap.add_argument("--long-s", type=float, default=600.0, help="length of the long log, s")
    args = ap.parse_args()

    from cubelog.replay.ekf import EkfEstimator, ekf_filterpy, ekf_numba
    from cubelog.replay.kf import (
        DEFAULT_Q_DENSITY,
        DEFAULT_SIGMA0,
        kf_filterpy,
        kf_measurements,
        kf_numba,
        residual_noise,
    )

    inputs, params, what = load_inputs(args.log)
    n = len(inputs)
    meas = kf_measurements(inputs, params)
    r, _ = residual_noise(meas.force, meas.y)
    x0 = np.asarray(params.esc.p0, dtype=np.float64)
    p0 = np.eye(3) * DEFAULT_SIGMA0**2
    q = np.full(3, DEFAULT_Q_DENSITY**2 * inputs.dt)
    npre = min(args.prefix, n)
    f_pre, y_pre = meas.force[:npre], meas.y[:npre]

    rep = max(1, args.repeat)
    # warm-up of both paths alike: filterpy's import, numba's kernel from its cache
    kf_numba(x0, p0, q, r, f_pre[:10], y_pre[:10])
    kf_filterpy(x0, p0, q, r, f_pre[:10], y_pre[:10])
    t_fp, ref = best_of(lambda: kf_filterpy(x0, p0, q, r, f_pre, y_pre), rep)
    t_nb_pre, fast_pre = best_of(lambda: kf_numba(x0, p0, q, r, f_pre, y_pre), rep)
    t_nb, _ = best_of(lambda: kf_numba(x0, p0, q, r, meas.force, meas.y), rep)
    diff = max(float(np.max(np.abs(a - b))) for a, b in zip(fast_pre, ref, strict=True))
    fp_rate = npre / t_fp
    nb_rate = n / t_nb
    speedup = t_fp / t_nb_pre  # same prefix, both warm, best of rep

    ekf = EkfEstimator()
    _, dw, fo, tg = ekf.prepare(inputs, params)
    m = len(dw)
    jhat = np.asarray(params.esc.j_hat, dtype=np.float64)
    ex0 = np.concatenate([x0, jhat, np.zeros(3)])
    ep0 = np.diag(np.r_[np.full(3, DEFAULT_SIGMA0), 0.3 * jhat, np.full(3, 0.05)] ** 2)
    eq = np.repeat([DEFAULT_Q_DENSITY, 1e-6, 1e-5], 3) ** 2 * inputs.dt * ekf.decimate
    er, _ = residual_noise(fo, jhat * dw - tg)
    ekf_numba(ex0, ep0, eq, er, dw[:10], fo[:10], tg[:10])
    ekf_filterpy(ex0, ep0, eq, er, dw[:10], fo[:10], tg[:10])
    t_efp, eref = best_of(lambda: ekf_filterpy(ex0, ep0, eq, er, dw, fo, tg), rep)
    t_enb, efast = best_of(lambda: ekf_numba(ex0, ep0, eq, er, dw, fo, tg), rep)
    ediff = max(float(np.max(np.abs(a - b))) for a, b in zip(efast, eref, strict=True))

    runs = time_estimators(inputs, params)
    long_inputs, long_params = long_log(args.long_s)
    long_runs = time_estimators(long_inputs, long_params)

    print(f"input: {what}: {n} samples at {1 / inputs.dt:g} Hz")
    print(f"{'path':<44} {'steps/s':>14} {'max abs diff':>14}")
    rows = [
        (f"filterpy KalmanFilter (prefix {npre}, best of {rep})", fp_rate, "reference"),
        (f"numba kf_run (prefix {npre}, best of {rep})", npre / t_nb_pre, f"{diff:.3g}"),
        (f"numba kf_run (whole log, best of {rep})", nb_rate, ""),
        (f"filterpy ExtendedKalmanFilter, 9 states ({m})", m / t_efp, "reference"),
        (f"numba lkf_run, 9 states ({m})", m / t_enb, f"{ediff:.3g}"),
    ]
    for label, rate, d in rows:
        print(f"{label:<44} {rate:>14,.0f} {d:>14}")
    for name, t in runs.items():
        print(f"{'estimator ' + name + '.run (end to end)':<44} {n / t:>14,.0f} {t:>12.3f} s")
    for name, t in long_runs.items():
        label = f"estimator {name}.run, {args.long_s:g} s log"
        print(f"{label:<44} {len(long_inputs) / t:>14,.0f} {t:>12.3f} s")
    print(f"kf speedup vs filterpy: {speedup:,.0f}x (both warm, same {npre}-sample prefix)")
    print(f"ekf speedup vs filterpy: {t_efp / t_enb:,.0f}x (both warm, whole decimated log)")
    print(
        json.dumps(
            {
                "kf_speedup_vs_filterpy": round(speedup, 1),
                "kf_steps_per_s": round(nb_rate),
                "kf_max_abs_diff_vs_filterpy": diff,
                "filterpy_kf_steps_per_s": round(fp_rate),
                "filterpy_prefix_samples": npre,
                "ekf_steps_per_s": round(m / t_enb),
                "ekf_filterpy_steps_per_s": round(m / t_efp),
                "ekf_max_abs_diff_vs_filterpy": ediff,
                "ekf_speedup_vs_filterpy": round(t_efp / t_enb, 1),
                "batch_samples_per_s": round(n / runs["batch"]),
                "ident_10min_s": round(long_runs["ident"], 3),
                "long_log_s": args.long_s,
                "long_log_run_s": {k: round(v, 3) for k, v in long_runs.items()},
                "samples": n,
            }
        )
    )


if __name__ == "__main__":
    main()

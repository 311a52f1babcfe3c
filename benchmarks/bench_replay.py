"""Replay speed: the ESC kernel rate, a per-sample Python baseline, and `cubelog replay` end to end.

Prints a table, then one JSON line last with ``esc_samples_per_s``, ``speedup_vs_python`` and
``replay_10min_s``.

- kernel: :func:`cubelog.model.esc.esc_run` over the inputs of a 10-minute 1 kHz synthetic log
  (600k samples), warm, one core.
- baseline: the same estimator written as a per-sample Python loop (the kernel's ``py_func``,
  i.e. the identical code interpreted) on a 20k-sample slice, in the same run.
- end to end: ``cubelog replay LOG`` on that log (an MCAP of ~4 M messages) in a fresh process
  with a warm compile cache, as a user runs it.
- sweep: ``cubelog replay LOG --sweep`` of 27 combinations against one replay, on hover-com.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np


def main() -> None:
    from cubelog.log import load
    from cubelog.model.esc import coefficients, esc_run, geometry_terms_all, initial_state
    from cubelog.model.geometry import geo_array
    from cubelog.replay import build_inputs, params_for_log

    with tempfile.TemporaryDirectory() as tmp:
        log_path = Path(tmp) / "h600.mcap"
        subprocess.run(
            [
                sys.executable,
                "-m",
                "cubelog.cli",
                "simulate",
                "--scenario",
                "hover-com",
                "--duration",
                "600",
                "--out",
                str(log_path),
                "--quiet",
            ],
            check=True,
            capture_output=True,
        )
        log = load(log_path)
        params, _ = params_for_log(log)
        inp = build_inputs(log, params)
        geo = geo_array(params.vehicle)
        tg, fo = geometry_terms_all(inp.thrust, inp.servo, geo)
        n = len(inp)
        coef = coefficients(params.esc, inp.dt)
        outs = [np.empty((n, 3)) for _ in range(4)]
        none = np.zeros((1, 3))

        def kernel() -> float:
            t0 = time.perf_counter()
            esc_run(
                initial_state(params.esc.p0),
                coef,
                inp.gyro,
                tg,
                fo,
                inp.dither,
                inp.active,
                none,
                *outs,
                1,
            )
            return time.perf_counter() - t0

        kernel()
        best = min(kernel() for _ in range(5))
        rate = n / best

        m = 20_000
        sl = slice(0, m)
        t0 = time.perf_counter()
        esc_run.py_func(
            initial_state(params.esc.p0),
            coef,
            inp.gyro[sl],
            tg[sl],
            fo[sl],
            inp.dither[sl],
            inp.active[sl],
            none,
            *[o[sl] for o in outs],
            1,
        )
        py_rate = m / (time.perf_counter() - t0)

        cmd = [sys.executable, "-m", "cubelog.cli", "replay", str(log_path), "--quiet"]
        subprocess.run(cmd, check=True, capture_output=True)  # warm the caches
        times = []
        for _ in range(2):
            t0 = time.perf_counter()
            subprocess.run(cmd, check=True, capture_output=True)
            times.append(time.perf_counter() - t0)
        e2e = min(times)
        size_mb = os.path.getsize(log_path) / 1e6

        # A 27-combination sweep against a single replay, both end to end, on the default log.
        h = Path(tmp) / "hover.mcap"
        subprocess.run(
            [sys.executable, "-m", "cubelog.cli", "simulate", "--out", str(h), "--quiet"],
            check=True,
            capture_output=True,
        )
        single_cmd = [sys.executable, "-m", "cubelog.cli", "replay", str(h), "--quiet"]
        sweep_cmd = [
            *single_cmd,
            "--sweep",
            "g1=1,1.5,2",
            "--sweep",
            "g2=0.3,0.5,0.8",
            "--sweep",
            "q1=10,20,30",
        ]
        subprocess.run(sweep_cmd, check=True, capture_output=True)  # warm
        t0 = time.perf_counter()
        subprocess.run(single_cmd, check=True, capture_output=True)
        single_s = time.perf_counter() - t0
        t0 = time.perf_counter()
        subprocess.run(sweep_cmd, check=True, capture_output=True)
        sweep_s = time.perf_counter() - t0

    print(f"{'path':<52}{'samples/s':>14}")
    print(f"{'ESC kernel (numba, 600k samples, best of 5)':<52}{rate:>14,.0f}")
    print(f"{'per-sample Python (same code, 20k samples)':<52}{py_rate:>14,.0f}")
    print(f"speedup: {rate / py_rate:,.0f}x")
    print(f"cubelog replay, 10-minute 1 kHz MCAP ({size_mb:.0f} MB), end to end: {e2e:.2f} s")
    print(
        f"hover-com: single replay {single_s:.2f} s, 27-combination sweep {sweep_s:.2f} s "
        f"({sweep_s / single_s:.2f}x)"
    )
    print(
        json.dumps(
            {
                "esc_samples_per_s": round(rate),
                "python_samples_per_s": round(py_rate),
                "speedup_vs_python": round(rate / py_rate, 1),
                "replay_10min_s": round(e2e, 2),
                "sweep27_over_single": round(sweep_s / single_s, 2),
            }
        )
    )


if __name__ == "__main__":
    main()

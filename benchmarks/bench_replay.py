"""Replay speed: the ESC kernel rate, a per-sample Python baseline, and `cubelog replay` end to end.

Prints a table, then one JSON line last with ``esc_samples_per_s``, ``speedup_vs_python``,
``servo_samples_per_s``, ``servo_python_samples_per_s``, ``replay_10min_s``, ``replay_demo_s``,
``info_demo_s`` and ``first_run_extra_s``, among others: ``replay_10min_startup_s``,
``replay_10min_kernels_s``, ``replay_10min_decode_s`` and ``replay_10min_rest_s`` are the
split's phases as printed (wall times inside the process); ``replay_10min_lib_s`` is that
process's wall time as the parent sees it (the phases plus the interpreter's own start-up and
exit, which no phase covers) and ``replay_10min_not_decode_s`` that less the decode. (Before
f448763, ``replay_10min_rest_s`` was what ``replay_10min_not_decode_s`` is now.)

- kernel: :func:`cubelog.model.esc.esc_run` over the inputs of a 10-minute 1 kHz synthetic log
  (600k samples), warm, one core.
- baseline: the same estimator written as a per-sample Python loop (the kernel's ``py_func``,
  i.e. the identical code interpreted) on a 20k-sample slice, in the same run.
- servo model: :func:`cubelog.model.plant.servo_response` (what ``--servo model`` and every
  autopilot log use) over that log's servo signal as commands, best of 3, against the same code
  interpreted (``servo_step`` too) on the first 20k samples; both give the same numbers.
- end to end: ``cubelog replay LOG`` on that log (an MCAP of ~4 M messages) in a fresh process
  with a warm compile cache, as a user runs it.
- split: the same replay through the library calls the command makes (its memory tuning first,
  :mod:`cubelog.memtune`), in a fresh process, timed per phase (best of 2): ``startup``
  (the memory tuning and the imports, timed from the script's first line: the interpreter's
  own start-up is before it), ``kernels`` (numba's first kernel: its target set-up, the ESC's cached
  kernels), ``decode`` (``load_for_replay`` of the topics a replay reads, MCAP decoding),
  ``rest`` (parameters, aligned inputs, the ESC, the summary), so that the end-to-end figure can
  be read as decode against the rest; and the same process without the memory tuning
  (``replay_10min_lib_untuned_s`` against ``replay_10min_lib_s``): what the tuning is worth on
  this machine (it depends on the kernel's huge-page ``defrag`` setting and on how full the
  page cache is).
- sweep: ``cubelog replay LOG --sweep`` of 27 combinations against one replay, on hover-com.
- demo: ``cubelog replay`` of the 150 s hover-com log in a new process, warm compile cache (best
  of 3), beside ``cubelog info`` of the same log, ``python -c "import numba"`` (the floor any
  command that runs a kernel pays) and the same replay with numba's own cache loads
  (``CUBELOG_NUMBA_FULL_LOAD=1``: its registry refresh before the first kernel, which
  :func:`cubelog.jit.light_cache_loads` skips; ``replay_demo_full_load_s``), measured alike in
  the same run.
- first run: simulate + replay + compare (the ``make demo`` commands) with an empty numba cache
  (``NUMBA_CACHE_DIR`` pointed at a new folder, as a fresh install has), against the same three
  commands run again with that cache warm. ``first_run_extra_s`` is the difference after the
  install step that builds the cache (``python -m cubelog.precompile``, run by ``make venv``;
  its own time is ``precompile_s``), ``first_run_extra_no_precompile_s`` the difference without.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np


def _timed(cmd: list[str], env: dict[str, str] | None = None) -> float:
    """Wall time of one command in a new process (it must succeed)."""
    t0 = time.perf_counter()
    subprocess.run(cmd, check=True, capture_output=True, env=env)
    return time.perf_counter() - t0


def _best(cmd: list[str], n: int = 3, env: dict[str, str] | None = None) -> float:
    """Best of ``n`` warm runs (after one run that warms the caches)."""
    _timed(cmd, env)
    return min(_timed(cmd, env) for _ in range(n))


SPLIT = r"""
import json, sys, time
t0 = time.perf_counter()
if sys.argv[2] == "tune":
    from cubelog.memtune import tune_memory
    tune_memory()  # what every cubelog command does first
import cubelog.jit  # numba, after its BLAS probe shortcut (as every kernel module does)
from cubelog.compare.options import ReplayOptions
from cubelog.log.flightlog import load_for_replay
from cubelog.model.geometry import geo_array
from cubelog.model.params import Params
from cubelog.replay.esc import _warm
from cubelog.replay.inputs import replay_signals
t1 = time.perf_counter()
_warm(geo_array(Params().vehicle))
t2 = time.perf_counter()
log = load_for_replay(sys.argv[1], signals=replay_signals())
t3 = time.perf_counter()
opts = ReplayOptions()
params, origin = opts.params_for(log)
result = opts.replay(log, "esc", False, (params, origin), opts.inputs(log, params))
json.dumps(result.summary)
t4 = time.perf_counter()
print(json.dumps({"startup": t1 - t0, "kernels": t2 - t1, "decode": t3 - t2, "rest": t4 - t3}))
"""


def _split(log: Path, n: int = 2, tune: bool = True) -> dict[str, float]:
    """Per-phase wall times of a replay in a new process (see :data:`SPLIT`), best of ``n``;
    with the command's memory tuning (:mod:`cubelog.memtune`) or without it."""
    runs = []
    for _ in range(n):
        t0 = time.perf_counter()
        proc = subprocess.run(
            [sys.executable, "-c", SPLIT, str(log), "tune" if tune else "plain"],
            check=True,
            capture_output=True,
            text=True,
        )
        wall = time.perf_counter() - t0
        runs.append({**json.loads(proc.stdout), "total": wall})
    return min(runs, key=lambda r: r["total"])


def _first_run(tmp: Path, precompile: bool) -> tuple[float, list[float], list[float]]:
    """The ``make demo`` simulate, replay and compare with an empty compile cache (after
    ``python -m cubelog.precompile``, the install step of ``make venv``, when ``precompile``),
    then again warm. Returns the precompile time (0 without it), the first and the warm times."""
    cache = tmp / f"numba-cache-{int(precompile)}"
    shutil.rmtree(cache, ignore_errors=True)
    env = {**os.environ, "NUMBA_CACHE_DIR": str(cache)}
    log = tmp / "first.mcap"
    cli = [sys.executable, "-m", "cubelog.cli"]
    cmds = [
        [*cli, "simulate", "--scenario", "hover-com", "--seed", "1", "--out", str(log), "-q"],
        [*cli, "replay", str(log), "--check", "-q"],
        [*cli, "compare", str(log), "--estimators", "esc,kf,ekf,batch", "-q"],
    ]
    pre = _timed([sys.executable, "-m", "cubelog.precompile"], env) if precompile else 0.0
    first = [_timed(c, env) for c in cmds]
    warm = [_timed(c, env) for c in cmds]
    return pre, first, warm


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

        # The servo model (`--servo model`, and every autopilot log: no measured servo angle):
        # the compiled loop against the same code interpreted, servo_step interpreted too.
        from cubelog.model import plant

        v = params.vehicle
        cmd = np.ascontiguousarray(inp.servo, dtype=np.float64).reshape(n, -1)
        dts = np.full(n, float(inp.dt))
        lag = (float(v.servo_tau), float(v.servo_rate), float(v.servo_limit))
        plant.servo_response(cmd[:10], dts[:10], *lag)  # warm
        servo_s = []
        for _ in range(3):
            t0 = time.perf_counter()
            servo_out = plant.servo_response(cmd, dts, *lag)
            servo_s.append(time.perf_counter() - t0)
        servo_rate = n / min(servo_s)
        compiled_step, plant.servo_step = plant.servo_step, plant.servo_step.py_func
        try:
            t0 = time.perf_counter()
            servo_py = plant.servo_response.py_func(cmd[:m], dts[:m], *lag)
            servo_py_rate = m / (time.perf_counter() - t0)
        finally:
            plant.servo_step = compiled_step
        assert np.array_equal(servo_py, servo_out[:m], equal_nan=True)  # the same numbers

        cmd = [sys.executable, "-m", "cubelog.cli", "replay", str(log_path), "--quiet"]
        subprocess.run(cmd, check=True, capture_output=True)  # warm the caches
        times = []
        for _ in range(2):
            t0 = time.perf_counter()
            subprocess.run(cmd, check=True, capture_output=True)
            times.append(time.perf_counter() - t0)
        e2e = min(times)
        size_mb = os.path.getsize(log_path) / 1e6
        split = _split(log_path)
        untuned = _split(log_path, tune=False)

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

        replay_demo = _best(single_cmd)
        full_load = {**os.environ, "CUBELOG_NUMBA_FULL_LOAD": "1"}
        replay_demo_full = _best(single_cmd, env=full_load)
        info_demo = _best([sys.executable, "-m", "cubelog.cli", "info", str(h), "--quiet"])
        numba_floor = _best([sys.executable, "-c", "import numba"])
        _, cold, warm_c = _first_run(Path(tmp), precompile=False)
        pre_s, first, warm = _first_run(Path(tmp), precompile=True)
        extra_cold = sum(cold) - sum(warm_c)
        extra = sum(first) - sum(warm)

    print(f"{'path':<52}{'samples/s':>14}")
    print(f"{'ESC kernel (numba, 600k samples, best of 5)':<52}{rate:>14,.0f}")
    print(f"{'per-sample Python (same code, 20k samples)':<52}{py_rate:>14,.0f}")
    print(f"speedup: {rate / py_rate:,.0f}x")
    print(
        f"servo model (cubelog.model.plant.servo_response, {n:,} samples): compiled "
        f"{servo_rate:,.0f} samples/s, the same code interpreted ({m:,} samples) "
        f"{servo_py_rate:,.0f} samples/s ({servo_rate / servo_py_rate:,.0f}x)"
    )
    print(f"cubelog replay, 10-minute 1 kHz MCAP ({size_mb:.0f} MB), end to end: {e2e:.2f} s")
    print(
        "  split (library calls, new process): "
        + ", ".join(f"{k} {v:.2f} s" for k, v in split.items() if k != "total")
        + f"; process {split['total']:.2f} s"
    )
    print(
        "  the same library calls without the memory tuning every command does first "
        f"(cubelog.memtune): process {untuned['total']:.2f} s (decode {untuned['decode']:.2f} s)"
    )
    print(
        f"hover-com: single replay {single_s:.2f} s, 27-combination sweep {sweep_s:.2f} s "
        f"({sweep_s / single_s:.2f}x)"
    )
    print(
        f"hover-com (150 s), new process, warm cache: replay {replay_demo:.2f} s, "
        f"info {info_demo:.2f} s, python -c 'import numba' {numba_floor:.2f} s; "
        f"replay with numba's own cache loads (CUBELOG_NUMBA_FULL_LOAD=1) {replay_demo_full:.2f} s"
    )
    print(
        "first run, empty compile cache (simulate, replay, compare): "
        + ", ".join(f"{c:.2f}" for c in cold)
        + " s; warm: "
        + ", ".join(f"{w:.2f}" for w in warm_c)
        + f" s; extra {extra_cold:.2f} s"
    )
    print(
        f"first run after install (python -m cubelog.precompile, {pre_s:.1f} s): "
        + ", ".join(f"{c:.2f}" for c in first)
        + " s; warm: "
        + ", ".join(f"{w:.2f}" for w in warm)
        + f" s; extra {extra:.2f} s"
    )
    print(
        json.dumps(
            {
                "esc_samples_per_s": round(rate),
                "python_samples_per_s": round(py_rate),
                "speedup_vs_python": round(rate / py_rate, 1),
                "servo_samples_per_s": round(servo_rate),
                "servo_python_samples_per_s": round(servo_py_rate),
                "replay_10min_s": round(e2e, 2),
                "replay_10min_decode_s": round(split["decode"], 2),
                "replay_10min_startup_s": round(split["startup"], 2),
                "replay_10min_kernels_s": round(split["kernels"], 2),
                "replay_10min_rest_s": round(split["rest"], 2),  # the printed split's "rest"
                "replay_10min_not_decode_s": round(
                    split["total"] - split["decode"], 2
                ),  # startup, kernels, inputs, ESC, summary, interpreter exit
                "replay_10min_lib_s": round(split["total"], 2),
                "replay_10min_lib_untuned_s": round(untuned["total"], 2),
                "sweep27_over_single": round(sweep_s / single_s, 2),
                "replay_demo_s": round(replay_demo, 2),
                "replay_demo_full_load_s": round(replay_demo_full, 2),
                "info_demo_s": round(info_demo, 2),
                "import_numba_s": round(numba_floor, 2),
                "first_run_extra_s": round(extra, 2),
                "first_run_extra_no_precompile_s": round(extra_cold, 2),
                "precompile_s": round(pre_s, 2),
            }
        )
    )


if __name__ == "__main__":
    main()

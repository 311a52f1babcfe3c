"""Simulation speed: simulated seconds per wall second, with a pure-Python baseline in the same run.

Prints a table, then one JSON line ``{"realtime_factor": X, ...}`` last.

- compiled: the numba kernel flying hover-com (warm: compiled once before timing).
- baseline: the same kernel with ``NUMBA_DISABLE_JIT=1`` (per-sample Python), on a short slice.
- end to end: ``cubelog simulate`` of the default hover-com (physics and MCAP writing), as a user
  runs it, in a fresh process with a warm compile cache; and, in this process, how that time
  splits between the simulation, the topics (``sim_topics``, ``sim_meta``) and the MCAP writer.

``realtime_factor`` is wall time, best of three; ``realtime_factor_cpu`` is the same run's CPU
time (``time.process_time``), which a machine shared with other work disturbs less.
"""

from __future__ import annotations

import dataclasses
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path


def compiled_rate(duration: float, repeats: int = 3) -> tuple[float, float]:
    """(simulated s per wall s, simulated s per CPU s), each the best of ``repeats`` runs."""
    from cubelog.sim.scenario import builtin
    from cubelog.sim.simulate import simulate

    sc = dataclasses.replace(builtin("hover-com"), duration=1.0)
    simulate(sc)  # compile / load the cache
    sc = dataclasses.replace(builtin("hover-com"), duration=duration)
    wall = cpu = float("inf")
    for _ in range(repeats):
        t0, c0 = time.perf_counter(), time.process_time()
        simulate(sc)
        wall = min(wall, time.perf_counter() - t0)
        cpu = min(cpu, time.process_time() - c0)
    return duration / wall, duration / cpu


def split_end_to_end(out: Path) -> dict[str, float]:
    """Wall seconds of the default hover-com's simulation, topics and MCAP writing, in-process."""
    from cubelog.parsers import format_module
    from cubelog.sim.logs import sim_meta, sim_topics
    from cubelog.sim.scenario import builtin
    from cubelog.sim.simulate import simulate

    t0 = time.perf_counter()
    result = simulate(builtin("hover-com"))
    t1 = time.perf_counter()
    topics, meta = sim_topics(result), sim_meta(result)
    t2 = time.perf_counter()
    format_module("mcap").write(out, topics, meta)
    t3 = time.perf_counter()
    return {"simulate_s": t1 - t0, "topics_s": t2 - t1, "mcap_write_s": t3 - t2}


def python_rate(duration: float) -> float:
    code = (
        "import dataclasses, time\n"
        "from cubelog.sim.scenario import builtin\n"
        "from cubelog.sim.simulate import simulate\n"
        f"sc = dataclasses.replace(builtin('hover-com'), duration={duration})\n"
        "t0 = time.perf_counter(); simulate(sc); print(time.perf_counter() - t0)\n"
    )
    env = dict(os.environ, NUMBA_DISABLE_JIT="1")
    out = subprocess.run(
        [sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True
    )
    return duration / float(out.stdout.strip().splitlines()[-1])


def end_to_end() -> float:
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "h.mcap"
        cmd = [
            sys.executable,
            "-m",
            "cubelog.cli",
            "simulate",
            "--scenario",
            "hover-com",
            "--out",
            str(out),
            "--quiet",
        ]
        subprocess.run(cmd, check=True, capture_output=True)  # warm the compile cache
        t0 = time.perf_counter()
        subprocess.run(cmd, check=True, capture_output=True)
        return time.perf_counter() - t0


def main() -> None:
    rate, rate_cpu = compiled_rate(150.0)
    base = python_rate(0.5)
    e2e = end_to_end()
    with tempfile.TemporaryDirectory() as tmp:
        split = split_end_to_end(Path(tmp) / "h.mcap")
    print(f"{'path':<40}{'sim s / wall s':>16}{'sim s / CPU s':>16}")
    print(f"{'compiled kernel (numba), 150 s':<40}{rate:>16.1f}{rate_cpu:>16.1f}")
    print(f"{'per-sample Python (NUMBA_DISABLE_JIT)':<40}{base:>16.3f}")
    print(f"speedup of the compiled kernel: {rate / base:.0f}x")
    print(f"default hover-com end to end (simulate + write MCAP, new process): {e2e:.2f} s")
    print(
        "  in-process split: simulate {simulate_s:.2f} s, topics {topics_s:.2f} s, "
        "MCAP writer {mcap_write_s:.2f} s".format(**split)
    )
    print(
        json.dumps(
            {
                "realtime_factor": round(rate, 1),
                "realtime_factor_cpu": round(rate_cpu, 1),
                "python_realtime_factor": round(base, 4),
                "speedup_vs_python": round(rate / base, 1),
                "hover_com_end_to_end_s": round(e2e, 2),
                **{f"end_to_end_{k}": round(v, 3) for k, v in split.items()},
            }
        )
    )


if __name__ == "__main__":
    main()

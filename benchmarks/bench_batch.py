"""Fleet batch throughput and memory: `cubelog batch` with 2 workers against a loop of single-log
replays, in the same run.

Usage: ``python benchmarks/bench_batch.py [--flights 200] [--duration 60] [--workers 2]
[--engine local|dask]``. Prints a table, then one JSON line last.

- flights: ``--flights`` simulated hover-com flights of ``--duration`` s (MCAP, four vehicle
  folders, a day apart), written to a temporary folder first (not timed);
- loop: :func:`cubelog.batch.task.process_log` (read the log, replay the recommended
  estimator, make its row) on every flight, one after the other, in this process, warm (one
  flight replayed before the clock starts);
- batch: :func:`cubelog.batch.run_batch` over the folder on ``--workers`` workers, from the
  start of the call (pool start, discovery, hashing, table writes included) to its return;
- working set: the peak RSS of a fresh process that imports cubelog and replays one flight;
- CPU-time ratio: the loop's CPU seconds over the workers' CPU seconds per worker, i.e. the
  throughput ratio if each worker had a core to itself (printed beside the load average, since a
  machine shared with other jobs caps the wall-time ratio whatever the engine does);
- peak RSS per worker: the largest peak RSS of any worker process (``getrusage`` of the
  finished children on the local engine; sampled every 50 ms with psutil on dask).

Targets (issue 11): batch throughput >= 1.6x the loop; peak RSS per worker <= 2x the working
set.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import resource
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

WORKING_SET = """
import resource, sys
from cubelog.batch.task import LogTask, params_hash, process_log
from cubelog.replay.registry import RECOMMENDED
path = sys.argv[1]
ph = params_hash(RECOMMENDED, None, "causal")
rows = process_log(LogTask(path, "x", (RECOMMENDED,), ((RECOMMENDED, ph),)))
assert rows[0]["status"] == "ok", rows[0]["reason"]
print(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024)
"""


def simulate_fleet(root: Path, flights: int, duration: float) -> list[Path]:
    """Write ``flights`` simulated flights into four vehicle folders."""
    from cubelog.sim.logs import write_sim_log
    from cubelog.sim.scenario import builtin
    from cubelog.sim.simulate import simulate

    base = builtin("hover-com")
    paths = []
    for i in range(flights):
        sc = dataclasses.replace(
            base,
            seed=1000 + i,
            duration=duration,
            start_time_ns=base.start_time_ns + i * 86_400 * 10**9,
        )
        folder = root / f"vehicle-{i % 4}"
        folder.mkdir(exist_ok=True)
        path = folder / f"flight-{i:04d}.mcap"
        write_sim_log(simulate(sc), path)
        paths.append(path)
    return paths


def _sample_rss(stop: threading.Event, peaks: dict[int, int]) -> None:
    import psutil

    me = psutil.Process()
    while not stop.is_set():
        for p in me.children(recursive=True):
            try:
                rss = p.memory_info().rss
            except psutil.Error:
                continue
            peaks[p.pid] = max(peaks.get(p.pid, 0), rss)
        time.sleep(0.05)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--flights", type=int, default=200)
    ap.add_argument("--duration", type=float, default=60.0)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--engine", choices=("local", "dask"), default="local")
    args = ap.parse_args()

    from cubelog.batch import EngineSpec, run_batch
    from cubelog.batch.task import LogTask, params_hash, process_log
    from cubelog.replay.registry import RECOMMENDED

    with tempfile.TemporaryDirectory(prefix="bench-batch-") as tmp:
        root = Path(tmp) / "fleet"
        root.mkdir()
        t0 = time.perf_counter()
        paths = simulate_fleet(root, args.flights, args.duration)
        sim_s = time.perf_counter() - t0
        size = sum(p.stat().st_size for p in paths)

        # batch first: the children's peak RSS is then the workers' alone
        peaks: dict[int, int] = {}
        stop = threading.Event()
        sampler = threading.Thread(target=_sample_rss, args=(stop, peaks), daemon=True)
        sampler.start()
        load_before_batch = os.getloadavg()[0]
        t0 = time.perf_counter()
        summary = run_batch(
            [root], Path(tmp) / "out", [RECOMMENDED], EngineSpec(args.engine, args.workers)
        )
        batch_s = time.perf_counter() - t0
        load_batch = (load_before_batch + os.getloadavg()[0]) / 2
        stop.set()
        sampler.join()
        assert summary.processed == args.flights, summary
        assert summary.status.get("ok", 0) == args.flights, summary.status
        ch = resource.getrusage(resource.RUSAGE_CHILDREN)
        children_peak = ch.ru_maxrss * 1024
        workers_cpu_s = ch.ru_utime + ch.ru_stime
        import pandas as pd

        task_s = float(pd.read_parquet(summary.table)["compute_s"].mean())
        sampled_peak = max(peaks.values()) if peaks else 0
        worker_peak = children_peak if args.engine == "local" else sampled_peak

        ws = subprocess.run(
            [sys.executable, "-c", WORKING_SET, str(paths[0])],
            capture_output=True,
            text=True,
            check=True,
        )
        working_set = int(ws.stdout.strip().splitlines()[-1])

        ph = params_hash(RECOMMENDED, None, "causal")

        def task(p: Path) -> Any:
            return LogTask(str(p), "x", (RECOMMENDED,), ((RECOMMENDED, ph),))

        process_log(task(paths[0]))  # warm: imports and compiled kernels loaded
        me0 = resource.getrusage(resource.RUSAGE_SELF)
        load_before_loop = os.getloadavg()[0]
        t0 = time.perf_counter()
        for p in paths:
            rows = process_log(task(p))
            assert rows[0]["status"] == "ok", rows[0]["reason"]
        loop_s = time.perf_counter() - t0
        load_loop = (load_before_loop + os.getloadavg()[0]) / 2
        me1 = resource.getrusage(resource.RUSAGE_SELF)
        loop_cpu_s = me1.ru_utime + me1.ru_stime - me0.ru_utime - me0.ru_stime

    loop_rate = args.flights / loop_s
    batch_rate = args.flights / batch_s
    ratio = batch_rate / loop_rate
    mem_ratio = worker_peak / working_set
    # Throughput if every worker had a core of its own (CPU seconds, not wall time): shows the
    # engine's own cost when the machine is shared and wall times are not the engine's.
    cpu_ratio = loop_cpu_s / (workers_cpu_s / args.workers)
    mib = 1024 * 1024
    print(
        f"flights            {args.flights} x {args.duration:g} s "
        f"({size / mib:.0f} MiB MCAP, simulated in {sim_s:.0f} s, not timed)"
    )
    print(f"loop (1 process)   {loop_s:8.1f} s  {loop_rate:6.2f} flights/s")
    print(
        f"batch ({args.engine}, {args.workers} w) {batch_s:8.1f} s  {batch_rate:6.2f} flights/s"
        f"  = {ratio:.2f}x the loop (target >= 1.6x)"
    )
    print(
        f"CPU                loop {loop_cpu_s:.1f} s ({loop_s / args.flights:.3f} s wall/flight);"
        f" workers {workers_cpu_s:.1f} s ({task_s:.3f} s wall/flight in a worker)"
    )
    print(
        f"load average       {load_loop:.1f} during the loop, {load_batch:.1f} during the batch "
        f"({os.cpu_count()} cores); CPU-time ratio {cpu_ratio:.2f}x (a core per worker)"
    )
    print(f"working set        {working_set / mib:8.0f} MiB (fresh process, one replay)")
    print(
        f"peak RSS / worker  {worker_peak / mib:8.0f} MiB  = {mem_ratio:.2f}x the working set "
        f"(target <= 2x; sampled {sampled_peak / mib:.0f} MiB)"
    )
    print(
        json.dumps(
            {
                "flights": args.flights,
                "duration_s": args.duration,
                "engine": args.engine,
                "workers": args.workers,
                "loop_s": round(loop_s, 3),
                "loop_cpu_s": round(loop_cpu_s, 3),
                "workers_cpu_s": round(workers_cpu_s, 3),
                "worker_task_wall_s": round(task_s, 4),
                "cpu_time_ratio": round(cpu_ratio, 3),
                "load_avg_loop": round(load_loop, 2),
                "load_avg_batch": round(load_batch, 2),
                "batch_s": round(batch_s, 3),
                "loop_flights_per_s": round(loop_rate, 4),
                "batch_flights_per_s": round(batch_rate, 4),
                "throughput_ratio": round(ratio, 3),
                "working_set_mib": round(working_set / mib, 1),
                "peak_rss_per_worker_mib": round(worker_peak / mib, 1),
                "memory_ratio": round(mem_ratio, 3),
                "throughput_target_met": ratio >= 1.6,
                "memory_target_met": mem_ratio <= 2.0,
            }
        )
    )


if __name__ == "__main__":
    main()

"""Benchmark: cubelog's ULog reader (data records in bulk) against pyulog's own read.

Run: ``python benchmarks/parse_ulog.py [n_messages] [workdir]``; prints the result as JSON.
A synthetic log of the cubelog schema (``_mavlink_bench.synthetic_topics``) written by cubelog's
ULog writer; both readers warmed on the file once, then each read 3 times (median): cubelog's
``ulog.Reader(path).read()`` (the whole read: pyulog on the file without its data records, the
data records gathered in bulk, the topics built) and ``pyulog.ULog(path)`` (pyulog's own
per-record loop, which builds its data arrays but no topics).
"""

from __future__ import annotations

import json
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

from _mavlink_bench import synthetic_topics


def run(n_messages: int, workdir: Path) -> dict[str, Any]:
    """Write the log and time both readers on it."""
    from pyulog import ULog

    from cubelog.parsers import ulog

    workdir.mkdir(parents=True, exist_ok=True)
    path = workdir / f"bench_{n_messages}.ulg"
    t = time.perf_counter()
    ulog.write(path, synthetic_topics(n_messages))
    write_s = time.perf_counter() - t

    def ours() -> Any:
        with ulog.Reader(path) as r:
            return r.read()

    def theirs() -> Any:
        return ULog(str(path))

    ours()
    theirs()  # both warm: numba's kernels loaded, the file in the page cache
    runs, cpu, lib_runs = [], [], []
    for _ in range(3):
        t, c = time.perf_counter(), time.process_time()
        log = ours()
        runs.append(time.perf_counter() - t)
        cpu.append(time.process_time() - c)
        t = time.perf_counter()
        lib = theirs()
        lib_runs.append(time.perf_counter() - t)
    n = sum(len(x) for x in log.topics.values())
    n_lib = sum(len(d.data["timestamp"]) for d in lib.data_list)
    assert n == n_lib, (n, n_lib)
    ours_s, lib_s = float(np.median(runs)), float(np.median(lib_runs))
    return {
        "format": "ulog",
        "messages": n,
        "cubelog_msgs_per_s": round(n / ours_s),
        "library_msgs_per_s": round(n / lib_s),
        "speedup": round(lib_s / ours_s, 1),
        "array_bytes": sum(int(c.nbytes) for x in log.topics.values() for c in x.columns.values()),
        "write_s": round(write_s, 3),
        "file_bytes": path.stat().st_size,
        "cubelog_runs_s": [round(x, 3) for x in runs],
        "cubelog_cpu_s": [round(x, 3) for x in cpu],
        "library_runs_s": [round(x, 3) for x in lib_runs],
        "library": "pyulog.ULog(path)",
    }


if __name__ == "__main__":
    n_arg = int(sys.argv[1]) if len(sys.argv) > 1 else 1_000_000
    wd = Path(sys.argv[2]) if len(sys.argv) > 2 else Path(tempfile.mkdtemp(prefix="cubelog-bench-"))
    print(json.dumps(run(n_arg, wd), indent=2))

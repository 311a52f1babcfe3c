"""Benchmark: cubelog's tlog reader against pymavlink's per-message ``recv_match()`` loop.

Writes a synthetic cubelog-schema tlog of at least ``n_messages`` messages with
:func:`cubelog.parsers.tlog.write` (80 % HIGHRES_IMU, the rest the other schema topics), then
reads it with :class:`cubelog.parsers.tlog.Reader` and with
``mavutil.mavlink_connection(path).recv_match()`` over all messages, in the same run.

Run as a script: ``python benchmarks/parse_tlog.py [n_messages] [workdir]``; prints a JSON dict.
"""

from __future__ import annotations

import json
import os
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

os.environ.setdefault("MAVLINK20", "1")

from cubelog import schema
from cubelog.parsers import tlog
from cubelog.table import Topic

LIBRARY_BUDGET_S = 60.0


def synthetic_topics(n_messages: int, seed: int = 0) -> list[Topic]:
    """Cubelog-schema topics with about ``n_messages`` messages, 80 % of them ``/imu``.

    Args:
        n_messages: Total number of messages wanted (at least this many are made).
        seed: Random seed.

    Returns:
        One topic per schema topic, 1 kHz IMU, absolute times from 2025.
    """
    rng = np.random.default_rng(seed)
    n_imu = max(1, int(np.ceil(n_messages * 0.8)))
    n_other = max(1, int(np.ceil((n_messages - n_imu) / (len(schema.TOPICS) - 1))))
    t0 = 1_750_000_000_000_000_000
    out = []
    for k, spec in enumerate(schema.TOPICS):
        m = n_imu if spec.name == schema.IMU.name else n_other
        step = 1_000_000 if spec.name == schema.IMU.name else n_imu * 1_000_000 // n_other
        t = t0 + np.arange(m, dtype=np.int64) * step + k * 1000
        cols = {f: rng.normal(size=m) for f in spec.fields}
        out.append(Topic(spec.name, spec.type, t, cols, spec.frame_id))
    return out


def run(n_messages: int, workdir: Path) -> dict[str, Any]:
    """Write a synthetic tlog and time both readers on it.

    Args:
        n_messages: Messages in the file (at least).
        workdir: Folder for the file.

    Returns:
        ``format``, ``messages``, ``cubelog_msgs_per_s`` (median of 3 reads),
        ``library_msgs_per_s``, ``speedup``,
        ``array_bytes``, plus ``write_s``, ``file_bytes`` and, when pymavlink ran out of its
        time budget, ``library_messages_timed`` (the prefix it was timed on).
    """
    from pymavlink import mavutil

    workdir.mkdir(parents=True, exist_ok=True)
    path = workdir / f"bench_{n_messages}.tlog"
    topics = synthetic_topics(n_messages)
    # warm up (numba compile / cache load) on a small file
    small = workdir / "warmup.tlog"
    tlog.write(small, synthetic_topics(200))
    with tlog.Reader(small) as r:
        r.read()
    t = time.perf_counter()
    tlog.write(path, topics)
    write_s = time.perf_counter() - t
    runs = []
    for _ in range(3):
        t = time.perf_counter()
        with tlog.Reader(path) as r:
            log = r.read()
        runs.append(time.perf_counter() - t)
    ours_s = float(np.median(runs))
    n = sum(len(x) for x in log.topics.values())
    array_bytes = sum(int(c.nbytes) for x in log.topics.values() for c in x.columns.values())

    t = time.perf_counter()
    conn = mavutil.mavlink_connection(str(path))
    k = 0
    budget_hit = False
    while True:
        m = conn.recv_match()
        if m is None:
            break
        k += 1
        if (k & 0x3FFF) == 0 and time.perf_counter() - t > LIBRARY_BUDGET_S:
            budget_hit = True
            break
    lib_s = time.perf_counter() - t
    conn.close()
    ours = n / ours_s
    lib = k / lib_s
    result: dict[str, Any] = {
        "format": "tlog",
        "messages": n,
        "cubelog_msgs_per_s": round(ours),
        "library_msgs_per_s": round(lib),
        "speedup": round(ours / lib, 1),
        "array_bytes": array_bytes,
        "write_s": round(write_s, 3),
        "write_msgs_per_s": round(n / write_s),
        "file_bytes": path.stat().st_size,
        "cubelog_runs_s": [round(x, 3) for x in runs],
        "library": "pymavlink mavutil.mavlink_connection(path).recv_match()",
    }
    if budget_hit:
        result["library_messages_timed"] = k
        result["note"] = f"pymavlink timed on the first {k} messages ({LIBRARY_BUDGET_S:.0f} s)"
    return result


if __name__ == "__main__":
    n_arg = int(sys.argv[1]) if len(sys.argv) > 1 else 1_000_000
    wd = Path(sys.argv[2]) if len(sys.argv) > 2 else Path(tempfile.mkdtemp(prefix="cubelog-bench-"))
    print(json.dumps(run(n_arg, wd), indent=2))

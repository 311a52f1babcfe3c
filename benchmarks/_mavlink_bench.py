"""Benchmark of cubelog's tlog or DataFlash reader against pymavlink's per-message
``recv_match()`` loop (shared by ``parse_tlog.py`` and ``parse_dataflash.py``).

Writes a synthetic cubelog-schema log of at least ``n_messages`` messages with the format's
writer (80 % IMU records: HIGHRES_IMU or CIMU, the rest the other schema topics), then reads it
with cubelog's ``Reader`` and with pymavlink over all messages (tlog:
``mavutil.mavlink_connection(path).recv_match()``; DataFlash:
``DFReader.DFReader_binary(path).recv_match()``, open time included), in the same run.
"""

from __future__ import annotations

import os
import time
from pathlib import Path
from typing import Any

import numpy as np

os.environ.setdefault("MAVLINK20", "1")

from cubelog import schema
from cubelog.parsers import dataflash, tlog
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


def run(n_messages: int, workdir: Path, fmt: str = "tlog") -> dict[str, Any]:
    """Write a synthetic tlog (``fmt="tlog"``) or DataFlash log (``"dataflash"``) and time both
    readers on it.

    Args:
        n_messages: Messages in the file (at least).
        workdir: Folder for the file.

    Returns:
        ``format``, ``messages``, ``cubelog_msgs_per_s`` (median of 3 reads),
        ``cubelog_cpu_msgs_per_s`` (the same over the process's CPU time of those reads),
        ``library_msgs_per_s``, ``speedup``,
        ``array_bytes``, plus ``write_s``, ``file_bytes`` and, when pymavlink ran out of its
        time budget, ``library_messages_timed`` (the prefix it was timed on).
    """
    from pymavlink import DFReader, mavutil

    module = tlog if fmt == "tlog" else dataflash
    ext = ".tlog" if fmt == "tlog" else ".bin"
    workdir.mkdir(parents=True, exist_ok=True)
    path = workdir / f"bench_{n_messages}{ext}"
    topics = synthetic_topics(n_messages)
    # warm up (numba compile / cache load) on a small file
    small = workdir / f"warmup{ext}"
    module.write(small, synthetic_topics(200))
    with module.Reader(small) as r:
        r.read()
    t = time.perf_counter()
    module.write(path, topics)
    write_s = time.perf_counter() - t
    runs = []
    cpu = []
    for _ in range(3):
        t = time.perf_counter()
        c = time.process_time()
        with module.Reader(path) as r:
            log = r.read()
        runs.append(time.perf_counter() - t)
        cpu.append(time.process_time() - c)
    ours_s = float(np.median(runs))
    n = sum(len(x) for x in log.topics.values())
    array_bytes = sum(int(c.nbytes) for x in log.topics.values() for c in x.columns.values())

    warm: Any = (  # warm up: pymavlink's first messages of each type
        mavutil.mavlink_connection(str(path))
        if fmt == "tlog"
        else DFReader.DFReader_binary(str(path))
    )
    for _ in range(2000):
        if warm.recv_match() is None:
            break
    if fmt == "tlog":
        warm.close()
    del warm
    t = time.perf_counter()
    conn: Any = (
        mavutil.mavlink_connection(str(path))
        if fmt == "tlog"
        else DFReader.DFReader_binary(str(path))
    )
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
    if fmt == "tlog":
        conn.close()
    ours = n / ours_s
    lib = k / lib_s
    result: dict[str, Any] = {
        "format": fmt,
        "messages": n,
        "cubelog_msgs_per_s": round(ours),
        "library_msgs_per_s": round(lib),
        "speedup": round(ours / lib, 1),
        "array_bytes": array_bytes,
        "write_s": round(write_s, 3),
        "write_msgs_per_s": round(n / write_s),
        "file_bytes": path.stat().st_size,
        "cubelog_runs_s": [round(x, 3) for x in runs],
        # the process's CPU time of the same reads: less sensitive to a loaded machine
        "cubelog_cpu_s": [round(x, 3) for x in cpu],
        "cubelog_cpu_msgs_per_s": round(n / float(np.median(cpu))),
        "library": "pymavlink mavutil.mavlink_connection(path).recv_match()"
        if fmt == "tlog"
        else "pymavlink DFReader.DFReader_binary(path).recv_match()",
    }
    if budget_hit:
        result["library_messages_timed"] = k
        result["note"] = f"pymavlink timed on the first {k} messages ({LIBRARY_BUDGET_S:.0f} s)"
    return result

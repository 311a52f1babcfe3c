"""Benchmark: cubelog's MCAP reader against the mcap + mcap_ros2 per-message path.

Writes a synthetic MCAP in the cubelog schema (half ``/imu``, the rest mostly JointState), then
reads it with ``cubelog.parsers.mcap.Reader`` and with
``mcap.reader.make_reader(f, decoder_factories=[mcap_ros2.decoder.DecoderFactory()])`` +
``iter_decoded_messages`` on the same file. The library path is timed on a prefix of the file
when it would take longer than ``library_budget_s`` (its rate is then a prefix rate, and the
result says so).

Run as a script: ``python benchmarks/parse_mcap.py [n_messages]`` prints the result as JSON.
"""

from __future__ import annotations

import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from cubelog import schema
from cubelog.parsers import mcap as cmcap
from cubelog.parsers.base import LogMeta
from cubelog.table import Topic

T0 = 1_700_000_000_000_000_000
SHARES = (
    (schema.IMU, 0.5),
    (schema.THRUST_CMD, 0.2),
    (schema.SERVO_CMD, 0.1),
    (schema.SERVO_MEAS, 0.1),
    (schema.DITHER, 0.05),
    (schema.ATTITUDE, 0.05),
)


def synthetic_topics(n_messages: int, seed: int = 0) -> list[Topic]:
    """At least ``n_messages`` messages over the schema topics in :data:`SHARES`.

    Args:
        n_messages: Total messages wanted (rounded up per topic).
        seed: Random seed for the values.

    Returns:
        The topics.
    """
    rng = np.random.default_rng(seed)
    topics = []
    for spec, share in SHARES:
        n = int(np.ceil(n_messages * share))
        period = int(1e9 * 0.5 / max(n_messages * share, 1) * 1000)  # all topics span ~ equal
        t = T0 + np.arange(n, dtype=np.int64) * max(period, 1)
        cols = {f: rng.standard_normal(n) for f in spec.fields}
        static: dict[str, object] = {}
        if spec.name in schema.JOINT_NAMES:
            static["name"] = list(schema.JOINT_NAMES[spec.name])
        topics.append(Topic(spec.name, spec.type, t, cols, spec.frame_id, {}, static))
    return topics


def run(n_messages: int, workdir: Path, library_budget_s: float = 30.0) -> dict[str, object]:
    """Write the synthetic file, time both readers, and return the rates.

    Args:
        n_messages: Messages in the file (at least).
        workdir: Folder for the file.
        library_budget_s: Stop timing the library path after about this long.

    Returns:
        ``format``, ``messages``, ``cubelog_msgs_per_s``, ``library_msgs_per_s``, ``speedup``,
        ``array_bytes`` (sum of ``nbytes`` of the decoded columns and times),
        ``cubelog_every_column_msgs_per_s`` (the read and the first use of every column: a
        column that kept one value is written at its first use), plus
        ``write_s``, ``cubelog_read_s``, ``library_messages_timed`` and ``library_prefix``
        (True when the library rate comes from a prefix of the file).
    """
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory

    workdir.mkdir(parents=True, exist_ok=True)
    path = workdir / f"bench_{n_messages}.mcap"
    topics = synthetic_topics(n_messages)
    total = sum(len(t) for t in topics)
    t = time.perf_counter()
    cmcap.write(path, topics, LogMeta())
    write_s = time.perf_counter() - t
    del topics

    best = every = float("inf")
    array_bytes = 0
    decoded = 0
    for _ in range(2):
        t = time.perf_counter()
        with cmcap.Reader(path) as reader:
            log = reader.read()
        best = min(best, time.perf_counter() - t)
        for tp in log.topics.values():  # every column used: constant ones written now
            for _col in tp.columns.values():
                pass
        every = min(every, time.perf_counter() - t)
        decoded = sum(len(tp) for tp in log.topics.values())
        array_bytes = sum(
            tp.time_ns.nbytes + sum(c.nbytes for c in tp.columns.values())
            for tp in log.topics.values()
        )
        del log
    if decoded != total:
        raise RuntimeError(f"cubelog decoded {decoded} of {total} messages")

    with path.open("rb") as f:  # warm up: mcap_ros2 builds its decoders at first use
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        for k, _item in enumerate(reader.iter_decoded_messages(log_time_order=False)):
            if k >= 2000:
                break
    count = 0
    t = time.perf_counter()
    with path.open("rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        for _item in reader.iter_decoded_messages(log_time_order=False):
            count += 1
            if count % 2000 == 0 and time.perf_counter() - t > library_budget_s:
                break
    lib_s = time.perf_counter() - t
    cube_rate = total / best
    lib_rate = count / lib_s
    return {
        "format": "mcap",
        "messages": total,
        "cubelog_msgs_per_s": round(cube_rate),
        "cubelog_every_column_msgs_per_s": round(total / every),
        "library_msgs_per_s": round(lib_rate),
        "speedup": round(cube_rate / lib_rate, 2),
        "array_bytes": int(array_bytes),
        "write_s": round(write_s, 3),
        "write_msgs_per_s": round(total / write_s),
        "cubelog_read_s": round(best, 3),
        "library_messages_timed": count,
        "library_prefix": count < total,
    }


if __name__ == "__main__":
    n = int(sys.argv[1]) if len(sys.argv) > 1 else 1_000_000
    with tempfile.TemporaryDirectory() as tmp:
        print(json.dumps(run(n, Path(tmp)), indent=2))

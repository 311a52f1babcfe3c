"""Benchmark of cubelog's ROS 1 or ROS 2 bag reader against rosbags' per-message path, on one file
(shared by ``parse_ros1.py`` and ``parse_ros2.py``).

Writes a synthetic bag (ROS 1 uncompressed chunks, or rosbag2 sqlite3) of ``n_messages``
messages in the cubelog schema (about 70 %
``sensor_msgs/msg/Imu`` on ``/imu``, 30 % ``sensor_msgs/msg/JointState`` on
``/actuators/thrust_command``), then times cubelog's ``Reader.read()`` (best of two whole
reads) and rosbags' ``AnyReader`` iteration with ``typestore.deserialize_ros1``/
``deserialize_cdr`` on the same file, in the same run.

Run: ``python benchmarks/parse_ros1.py`` or ``parse_ros2.py [n_messages] [workdir]``; prints
the result as JSON.
"""

from __future__ import annotations

import shutil
import time
from pathlib import Path
from typing import Any

import numpy as np

from cubelog import schema
from cubelog.table import Topic

LIBRARY_BUDGET_S = 60.0
"""The library path stops after this long; its rate is then measured on the prefix read."""


def synthetic_topics(n_messages: int, seed: int = 0) -> list[Topic]:
    """Cubelog-schema topics with ``n_messages`` messages in total (70 % IMU, 30 % thrust).

    Args:
        n_messages: Total number of messages.
        seed: Random seed.

    Returns:
        The IMU and the thrust-command topics.
    """
    rng = np.random.default_rng(seed)
    n_imu = int(n_messages * 0.7)
    n_cmd = n_messages - n_imu
    t0 = 1_700_000_000_000_000_000
    imu_t = t0 + np.arange(n_imu, dtype=np.int64) * 1_000_000
    cmd_t = t0 + np.arange(n_cmd, dtype=np.int64) * 2_333_333
    imu = Topic(
        schema.IMU.name,
        schema.IMU.type,
        imu_t,
        {f: rng.normal(size=n_imu) for f in schema.IMU.fields},
        schema.IMU.frame_id,
    )
    cmd = Topic(
        schema.THRUST_CMD.name,
        schema.THRUST_CMD.type,
        cmd_t,
        {f: rng.normal(size=n_cmd) for f in schema.THRUST_CMD.fields},
        schema.THRUST_CMD.frame_id,
        static={"name": list(schema.THRUST_JOINTS)},
    )
    return [imu, cmd]


def library_rate(path: Path, ros1: bool) -> tuple[int, float, bool]:
    """Iterate the bag with rosbags' AnyReader and deserialise every message.

    Returns:
        (messages deserialised, seconds, whether it stopped early at the time budget).
    """
    from rosbags.highlevel import AnyReader
    from rosbags.typesys import Stores, get_typestore

    store = get_typestore(Stores.ROS1_NOETIC if ros1 else Stores.ROS2_HUMBLE)
    with AnyReader([path], default_typestore=store) as reader:  # warm up: the deserialisers
        for k, (conn, _ts, raw) in enumerate(reader.messages()):  # are generated at first use
            reader.deserialize(raw, conn.msgtype)
            if k >= 2000:
                break
    count = 0
    stopped = False
    t = time.perf_counter()
    with AnyReader([path], default_typestore=store) as reader:
        deser = reader.deserialize
        for conn, _ts, raw in reader.messages():
            deser(raw, conn.msgtype)
            count += 1
            if count % 10000 == 0 and time.perf_counter() - t > LIBRARY_BUDGET_S:
                stopped = True
                break
    return count, time.perf_counter() - t, stopped


def run(n_messages: int, workdir: Path, ros1: bool = False) -> dict[str, Any]:
    """Write a synthetic ROS 1 or ROS 2 bag and time both readers on it.

    Args:
        n_messages: Messages to write (at least this many).
        workdir: Folder for the bag (created; the bag is replaced).
        ros1: A ROS 1 bag instead of a ROS 2 one.

    Returns:
        ``format``, ``messages``, ``cubelog_msgs_per_s``, ``library_msgs_per_s``, ``speedup``,
        ``array_bytes`` (sum of ``nbytes`` of the decoded columns),
        ``cubelog_every_column_msgs_per_s`` (the read and the first use of every column: a
        column that kept one value is written at its first use), plus the write time and,
        when the library path hit its time budget, ``library_messages`` (the prefix timed).
    """
    from cubelog.parsers import ros1 as ros1_format
    from cubelog.parsers import ros2 as ros2_format

    fmt = ros1_format if ros1 else ros2_format
    workdir.mkdir(parents=True, exist_ok=True)
    path = workdir / ("bench_ros1.bag" if ros1 else "bench_ros2")
    if path.is_dir():
        shutil.rmtree(path)
    elif path.exists():
        path.unlink()
    topics = synthetic_topics(n_messages)
    t = time.perf_counter()
    fmt.write(path, topics)
    write_s = time.perf_counter() - t

    # Best of two whole reads, as parse_mcap.py does: the first also loads the compiled
    # kernels and builds the typestore (the library path below is warmed up likewise).
    cub_s = every_s = float("inf")
    n = array_bytes = 0
    for _ in range(2):
        t = time.perf_counter()
        with fmt.Reader(path) as r:
            log = r.read()
        cub_s = min(cub_s, time.perf_counter() - t)
        for x in log.topics.values():  # every column used: constant ones written now
            for _col in x.columns.values():
                pass
        every_s = min(every_s, time.perf_counter() - t)
        n = sum(len(x) for x in log.topics.values())
        assert n == n_messages, (n, n_messages)
        array_bytes = sum(c.nbytes for x in log.topics.values() for c in x.columns.values())
        del log

    lib_n, lib_s, stopped = library_rate(path, ros1=ros1)
    out: dict[str, Any] = {
        "format": "ros1" if ros1 else "ros2",
        "messages": n,
        "cubelog_msgs_per_s": n / cub_s,
        "cubelog_every_column_msgs_per_s": n / every_s,
        "library_msgs_per_s": lib_n / lib_s,
        "speedup": (n / cub_s) / (lib_n / lib_s),
        "array_bytes": int(array_bytes),
        "cubelog_s": cub_s,
        "library_s": lib_s,
        "write_s": write_s,
        "library_path": "rosbags AnyReader.messages() + deserialize "
        + ("(ROS 1)" if ros1 else "(CDR)"),
    }
    if stopped:
        out["library_messages"] = lib_n
        out["library_note"] = f"library path timed on the first {lib_n} messages (budget)"
    return out

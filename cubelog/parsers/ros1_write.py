"""ROS 1 bag writer (``rosbags.rosbag1.Writer``, ROS 1 Noetic types), see :mod:`~.ros1`."""

from __future__ import annotations

import json
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from cubelog.parsers.base import LogMeta
from cubelog.parsers.ros1_records import METADATA_TOPIC
from cubelog.parsers.ros2_write import serialize_topic
from cubelog.table import Topic


def write(path: str | Path, topics: Sequence[Topic], meta: LogMeta | None = None) -> None:
    """Write topics as a ROS 1 bag (uncompressed chunks, ROS 1 Noetic types).

    Args:
        path: The ``.bag`` file to write; an existing file is replaced.
        topics: Topics in the cubelog schema naming; ROS 2 type names (``sensor_msgs/msg/Imu``)
            are looked up in the Noetic store.
        meta: Metadata, parameters and text, written as JSON on ``/cubelog/metadata``.

    Raises:
        IsADirectoryError: When ``path`` is a folder.
        ValueError: For a topic whose type is unknown or whose columns are not its fields.
    """
    from rosbags.rosbag1 import Writer
    from rosbags.typesys import Stores, get_typestore

    meta = meta or LogMeta()
    path = Path(path)
    if path.is_dir():
        raise IsADirectoryError(f"{path} is a folder")
    store = get_typestore(Stores.ROS1_NOETIC)
    encoded = [serialize_topic(store, t, ros1=True) for t in topics]
    if path.exists():
        path.unlink()  # like the other file writers: replace an existing file
    doc = {
        "metadata": {k: dict(v) for k, v in meta.metadata.items() if not k.startswith("rosbag")},
        "params": {k: float(v) for k, v in meta.params.items()},
        "text": [list(t) for t in meta.text],
    }
    String = store.types["std_msgs/msg/String"]
    meta_raw = bytes(store.serialize_ros1(String(data=json.dumps(doc)), "std_msgs/msg/String"))
    times = [np.asarray(t.time_ns, dtype=np.int64) for t in topics]
    allt = np.concatenate(times) if times else np.zeros(0, np.int64)
    t0 = int(allt.min()) if len(allt) else 0
    with Writer(path) as writer:
        mconn = writer.add_connection(METADATA_TOPIC, "std_msgs/msg/String", typestore=store)
        writer.write(mconn, max(t0, 0), meta_raw)
        conns = [writer.add_connection(t.name, t.type, typestore=store) for t in topics]
        tid = np.concatenate([np.full(len(t), i) for i, t in enumerate(times)]) if times else allt
        idx = np.concatenate([np.arange(len(t)) for t in times]) if times else allt
        order = np.lexsort((tid, allt))
        w = writer.write
        for i, j, t in zip(
            tid[order].tolist(), idx[order].tolist(), allt[order].tolist(), strict=True
        ):
            w(conns[i], t, encoded[i][j])

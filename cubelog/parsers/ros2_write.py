"""ROS 2 bag writer (sqlite3 storage, rosbags' writer, messages inserted in bulk) and per-topic
serialisation.

:func:`serialize_topic` serialises every row of a topic (bulk through a
:class:`cubelog.parsers.cdr.Layout`, per message with rosbags for types that cannot be laid out
flat); it is shared with the ROS 1 writer and the converters. :func:`write` writes a rosbag2
folder (see :mod:`cubelog.parsers.ros2` for what goes where).
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from cubelog.parsers import cdr
from cubelog.parsers.base import LogMeta
from cubelog.table import Topic

__all__ = ["message_order", "serialize_topic", "serialize_topic_packed", "write"]


def serialize_topic(store: Any, topic: Topic, *, ros1: bool = False) -> list[bytes]:
    """Serialise every row of a topic: bulk through a layout, else per message with rosbags.

    Args:
        store: rosbags typestore that knows ``topic.type``.
        topic: The topic (cubelog schema naming; see :mod:`cubelog.parsers.cdr`).
        ros1: ROS 1 serialisation.

    Returns:
        One serialised message per row.

    Raises:
        ValueError: When the type is unknown or a column is not a field of it.
    """
    layout = _layout(store, topic, ros1)
    if layout is not None:
        return cdr.as_payloads(cdr.encode_bulk(layout, topic))
    return _serialize_each(store, topic, ros1)


def serialize_topic_packed(
    store: Any, topic: Topic, *, ros1: bool = False
) -> tuple[npt.NDArray[np.uint8], npt.NDArray[np.int64]]:
    """:func:`serialize_topic`'s messages back to back, and where each starts (``n + 1``
    offsets), without a ``bytes`` object per message when the type lays out flat.

    Raises:
        ValueError: As :func:`serialize_topic`.
    """
    layout = _layout(store, topic, ros1)
    if layout is not None:
        packed = cdr.encode_bulk(layout, topic).reshape(-1)
        return packed, np.arange(len(topic) + 1, dtype=np.int64) * layout.size
    raw = _serialize_each(store, topic, ros1)
    offsets = np.zeros(len(raw) + 1, dtype=np.int64)
    np.cumsum(np.fromiter(map(len, raw), dtype=np.int64, count=len(raw)), out=offsets[1:])
    return np.frombuffer(b"".join(raw), dtype=np.uint8), offsets


def message_order(topics: Sequence[Topic]) -> tuple[npt.NDArray[np.int64], ...]:
    """Every message of ``topics`` in time order, ties in topic order, then row order (how
    the ROS writers interleave them).

    Returns:
        Per message in that order: its topic index, its row in the topic, its time (ns) and
        its position in the topics' rows laid end to end.
    """
    times = [np.asarray(t.time_ns, dtype=np.int64) for t in topics]
    allt = np.concatenate(times) if times else np.zeros(0, np.int64)
    tid = np.concatenate([np.full(len(t), i) for i, t in enumerate(times)]) if times else allt
    idx = np.concatenate([np.arange(len(t)) for t in times]) if times else allt
    order = np.lexsort((tid, allt))
    return tid[order], idx[order], allt[order], order


def _layout(store: Any, topic: Topic, ros1: bool) -> cdr.Layout | None:
    """The topic's flat layout, or None for a type that has none (per-message path)."""
    try:
        return cdr.layout_for_topic(store, topic, ros1=ros1)
    except ValueError:
        if topic.type not in store.fielddefs:
            raise
        return None


def _serialize_each(store: Any, topic: Topic, ros1: bool) -> list[bytes]:
    """Slow path: build each message with rosbags (types that cannot be laid out flat)."""
    seq: dict[str, int] = {}
    for name in topic.columns:
        for m in cdr._INDEX_RE.finditer(name):
            key = name[: m.start()]
            seq[key] = max(seq.get(key, 0), int(m.group(1)) + 1)
    strings: dict[str, object] = dict(topic.static)
    if topic.frame_id:
        strings["header.frame_id"] = topic.frame_id
    ser = store.serialize_ros1 if ros1 else store.serialize_cdr
    out = []
    for i in range(len(topic)):
        msg = cdr.default_message(store, topic.type, seq, strings)
        for col, values in topic.columns.items():
            _set_path(msg, col, values[i])
        if hasattr(msg, "header"):
            t = int(topic.time_ns[i])
            msg.header.stamp.sec = t // 1_000_000_000
            msg.header.stamp.nanosec = t % 1_000_000_000
        out.append(bytes(ser(msg, topic.type)))
    return out


def _set_path(msg: Any, path: str, value: Any) -> None:
    parts = path.split(".")
    obj = msg
    for part in parts[:-1]:
        obj = _get_part(obj, part)
    last = parts[-1]
    m = cdr._INDEX_RE.search(last)
    if m:
        arr = getattr(obj, last[: m.start()])
        arr[int(m.group(1))] = value
    else:
        cur = getattr(obj, last)
        setattr(obj, last, type(cur)(value))


def _get_part(obj: Any, part: str) -> Any:
    m = cdr._INDEX_RE.search(part)
    if m:
        return getattr(obj, part[: m.start()])[int(m.group(1))]
    return getattr(obj, part)


def write(path: str | Path, topics: Sequence[Topic], meta: LogMeta | None = None) -> None:
    """Write topics as a rosbag2 folder (sqlite3 storage).

    Args:
        path: The bag folder to create; it must not exist (rosbags refuses to overwrite).
        topics: Topics in the cubelog schema naming (ROS 2 types from the Humble store).
        meta: Metadata and parameters, written to ``custom_data`` (see the module docstring).

    Raises:
        FileExistsError: When ``path`` exists.
        ValueError: For a topic whose type is unknown or whose columns are not its fields.
    """
    from rosbags.rosbag2 import Writer
    from rosbags.typesys import Stores, get_typestore

    meta = meta or LogMeta()
    path = Path(path)
    if path.exists():
        raise FileExistsError(f"{path} exists already")
    store = get_typestore(Stores.ROS2_HUMBLE)
    encoded = [serialize_topic(store, t) for t in topics]
    writer = Writer(path, version=9)
    for rec, kv in meta.metadata.items():
        if rec.startswith("rosbag2"):
            continue
        for key, value in kv.items():
            writer.set_custom_data(f"{rec}/{key}", str(value))
    for pname, pvalue in meta.params.items():
        writer.set_custom_data(f"cubelog.params/{pname}", repr(float(pvalue)))
    with writer:
        conns = [writer.add_connection(t.name, t.type, typestore=store) for t in topics]
        tid, idx, allt, _ = message_order(topics)
        cursor = _bulk_cursor(writer)
        if cursor is None:  # another rosbags: its own per-message path
            w = writer.write
            for i, j, t in zip(tid.tolist(), idx.tolist(), allt.tolist(), strict=True):
                w(conns[i], t, encoded[i][j])
        else:
            ids = [c.id for c in conns]
            cursor.executemany(
                _INSERT,
                (
                    (ids[i], t, encoded[i][j])
                    for i, j, t in zip(tid.tolist(), idx.tolist(), allt.tolist(), strict=True)
                ),
            )
            for c, t in zip(conns, topics, strict=True):
                writer.counts[c.id] += len(t)
            if len(allt):
                writer.min_timestamp = min(writer.min_timestamp, int(allt.min()))
                writer.max_timestamp = max(writer.max_timestamp, int(allt.max()))
    _quote_custom_data(path / "metadata.yaml")


_INSERT = "INSERT INTO messages (topic_id, timestamp, data) VALUES(?, ?, ?)"
"""The row rosbags' sqlite3 storage inserts per message (``Sqlite3Writer.write``)."""


def _bulk_cursor(writer: Any) -> Any:
    """The sqlite3 cursor of an open rosbags writer when all its messages can go in one
    ``executemany``, else None.

    rosbags' ``Writer.write`` checks the connection (a scan of its connections with dataclass
    comparisons), has the storage insert one row, and counts the message and its time, one
    Python call chain per message. The bulk path inserts the same rows (same
    order, same statement) and does the same counting, through the writer's ``storage.cursor``,
    ``counts``, ``min_timestamp`` and ``max_timestamp``. It is taken only where their shape is
    the one read here (an uncompressed sqlite3 storage of rosbags 0.11);
    ``tests/test_ros2.py`` compares its bag with the per-message path's.
    """
    from importlib.metadata import version

    from rosbags.rosbag2.enums import CompressionMode
    from rosbags.rosbag2.storage_sqlite3 import Sqlite3Writer

    storage = getattr(writer, "storage", None)
    if (
        not version("rosbags").startswith("0.11.")
        or type(storage) is not Sqlite3Writer
        or getattr(writer, "compression_mode", None) != CompressionMode.NONE
        or not isinstance(getattr(writer, "counts", None), dict)
        or not isinstance(getattr(writer, "min_timestamp", None), int)
        or not isinstance(getattr(writer, "max_timestamp", None), int)
    ):
        return None
    return getattr(storage, "cursor", None)


def _quote_custom_data(path: Path) -> None:
    """Rewrite ``custom_data`` values of a written metadata.yaml in double quotes, so that a
    YAML 1.1 reader does not take ``on``, ``no`` or ``1.0`` for a boolean or a number."""
    from ruamel.yaml import YAML
    from ruamel.yaml.scalarstring import DoubleQuotedScalarString

    yaml = YAML(typ="rt")
    yaml.width = 4096
    doc = yaml.load(path.read_text(encoding="utf-8"))
    info = doc.get("rosbag2_bagfile_information", doc) if isinstance(doc, dict) else None
    custom = info.get("custom_data") if isinstance(info, dict) else None
    if not isinstance(custom, dict) or not custom:
        return
    for key in list(custom):
        custom[key] = DoubleQuotedScalarString(str(custom[key]))
    with path.open("w", encoding="utf-8") as f:
        yaml.dump(doc, f)

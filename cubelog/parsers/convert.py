"""Convert a read log to any format cubelog writes, carrying what the target can hold.

What each target carries:

- ``parquet``, ``csv`` (the cubelog export): every topic as read, with the metadata.
- ``ulog``: every topic (one ULog format per topic); a log written by cubelog in tlog, DataFlash
  or ULog form is first turned back into its cubelog-schema topics.
- ``mcap``, ``ros2``, ``ros1``: topics whose type is a ROS message type the writer knows
  (ROS 2 Humble / ROS 1 Noetic), with columns that are its fields. MAVLink, DataFlash and ULog
  messages have no ROS type: a log written by cubelog in those formats gives its
  cubelog-schema topics back; other topics are dropped and named.
- ``tlog``, ``bin`` (DataFlash): the cubelog-schema topics only (docs/log-schema.md).

:func:`convert_log` writes what can be carried and returns the topics it dropped with the reason,
so that a caller can print them in one line.
"""

from __future__ import annotations

import warnings
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from cubelog import schema
from cubelog.errors import LogFormatError
from cubelog.parsers import FORMAT_MODULES, format_module
from cubelog.parsers.base import ParsedLog
from cubelog.table import Topic

# target name -> (format module name, writer keyword arguments)
TARGETS: dict[str, tuple[str, dict[str, str]]] = {
    "mcap": ("mcap", {}),
    "ros2": ("ros2", {}),
    "ros1": ("ros1", {}),
    "ulog": ("ulog", {}),
    "tlog": ("tlog", {}),
    "bin": ("dataflash", {}),
    "parquet": ("parquet", {"kind": "parquet"}),
    "csv": ("parquet", {"kind": "csv"}),
}
FOLDER_TARGETS = frozenset({"ros2", "parquet", "csv"})


@dataclass
class Conversion:
    """What a conversion wrote and what it could not carry.

    Attributes:
        target: The target format name (a key of ``TARGETS``).
        written: Names of the topics written.
        dropped: Topic name to the reason it was not written.
    """

    target: str
    written: list[str] = field(default_factory=list)
    dropped: dict[str, str] = field(default_factory=dict)

    def dropped_line(self) -> str:
        """One sentence naming the dropped topics, grouped by reason (empty when none)."""
        if not self.dropped:
            return ""
        by_reason: dict[str, list[str]] = {}
        for name, why in self.dropped.items():
            by_reason.setdefault(why, []).append(name)
        parts = []
        for why, names in by_reason.items():
            shown = ", ".join(names[:8]) + (f" and {len(names) - 8} more" if len(names) > 8 else "")
            parts.append(f"{len(names)} topic(s) ({shown}): {why}")
        return f"not carried to {self.target}: " + "; ".join(parts)


def source_format(log: ParsedLog) -> str:
    """The format the topics were first read from (an export remembers its source)."""
    return log.source_format or log.format


def schema_view(log: ParsedLog) -> dict[str, Topic]:
    """The cubelog-schema topics of a log: those a tlog/DataFlash/ULog writer of cubelog encoded
    (decoded back by the format's ``schema_topics``), or, in a ROS-based log, the schema topics
    present as they are.

    Returns:
        Schema topic name to topic (empty when the log holds none).
    """
    fmt = source_format(log)
    getter: Callable[[ParsedLog], dict[str, Topic]] | None = None
    if fmt in FORMAT_MODULES:
        getter = getattr(format_module(fmt), "schema_topics", None)
    if getter is not None:
        try:
            got = getter(log)
        except (KeyError, ValueError, TypeError, IndexError):
            got = {}
        if got:
            return got
    return {
        n: t
        for n, t in log.topics.items()
        if n in schema.BY_NAME
        and t.type == schema.BY_NAME[n].type
        and all(f in t.columns for f in schema.BY_NAME[n].fields)
    }


def _ros_problem(store: Any, topic: Topic, ros1: bool, flat_only: bool) -> str:
    """Why a topic cannot be written as ROS messages (empty when it can).

    ``flat_only``: the writer needs a flat layout (the MCAP writer); the bag writers also build
    messages one at a time, which is tried on the first row.
    """
    from cubelog.parsers import cdr
    from cubelog.parsers.ros2_write import serialize_topic

    if topic.type not in store.fielddefs:
        return "no ROS message type for it"
    try:
        cdr.layout_for_topic(store, topic, ros1=ros1)
        return ""
    except ValueError as exc:
        if flat_only:
            return f"cannot be laid out as {topic.type} ({exc})"
    first = Topic(
        topic.name,
        topic.type,
        topic.time_ns[:1],
        {k: v[:1] for k, v in topic.columns.items()},
        topic.frame_id,
        topic.units,
        topic.static,
    )
    try:
        serialize_topic(store, first, ros1=ros1)
    except Exception as exc:  # rosbags raises several kinds for a value it cannot serialise
        return f"cannot be serialised as {topic.type} ({type(exc).__name__}: {exc})"
    return ""


def plan(log: ParsedLog, target: str) -> tuple[list[Topic], dict[str, str]]:
    """The topics to write to ``target`` and the ones that cannot go (with the reason).

    Raises:
        KeyError: For an unknown target.
    """
    module_name, _ = TARGETS[target]
    raw = list(log.topics.values())
    if module_name == "parquet":
        return raw, {}
    fmt = source_format(log)
    encoded = fmt in FORMAT_MODULES and hasattr(format_module(fmt), "schema_topics")
    view = schema_view(log) if encoded else {}
    dropped: dict[str, str] = {}
    if view and any(n not in view for n in log.topics):
        why = f"{fmt} records; the cubelog-schema topics decoded from them are written instead"
        for n in log.topics:
            if n not in view:
                dropped[n] = why
        candidates = list(view.values())
    else:
        candidates = raw
    if module_name == "ulog":
        return candidates, dropped
    keep: list[Topic] = []
    if module_name in ("tlog", "dataflash"):
        for t in candidates:
            spec = schema.BY_NAME.get(t.name)
            fits = spec is not None and t.frame_id == spec.frame_id
            if spec is None or not fits or not all(f in t.columns for f in spec.fields):
                dropped[t.name] = (
                    f"the {target} writer carries only cubelog-schema topics (name, fields and "
                    "frame of docs/log-schema.md)"
                )
            else:
                keep.append(t)
        return keep, dropped
    from rosbags.typesys import Stores, get_typestore

    ros1 = module_name == "ros1"
    store = get_typestore(Stores.ROS1_NOETIC if ros1 else Stores.ROS2_HUMBLE)
    for t in candidates:
        why = _ros_problem(store, t, ros1, flat_only=module_name == "mcap")
        if why:
            dropped[t.name] = why
        else:
            keep.append(t)
    return keep, dropped


def convert_log(log: ParsedLog, out: str | Path, target: str) -> Conversion:
    """Write ``log`` as format ``target`` at ``out``, with what that format can carry.

    Args:
        log: A log as read (``cubelog.parsers.read_log``).
        out: Output file (mcap, ros1, ulog, tlog, bin) or folder (ros2, parquet, csv).
        target: A key of ``TARGETS``.

    Returns:
        What was written and what was dropped.

    Raises:
        LogFormatError: When nothing in the log can be carried, or the writer refuses the data.
        OSError: When the output cannot be written.
    """
    out = Path(out)
    module_name, kwargs = TARGETS[target]
    topics, dropped = plan(log, target)
    result = Conversion(target, [t.name for t in topics], dropped)
    if not topics:
        why = result.dropped_line() if log.topics else "the log has no readable message"
        raise LogFormatError(log.path, f"nothing can be converted to {target}; {why}")
    meta = log.meta
    writer = format_module(module_name).write
    if module_name == "parquet":
        kwargs = {**kwargs, "source_format": source_format(log)}
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # skipped topics are reported in ``dropped``
            writer(out, topics, meta, **kwargs)
    except ValueError as exc:
        raise LogFormatError(out, f"cannot write {target}: {exc}") from None
    return result


__all__ = ["FOLDER_TARGETS", "TARGETS", "Conversion", "convert_log", "plan", "schema_view"]

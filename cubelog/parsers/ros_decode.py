"""Decoding one ROS topic's serialised messages to a :class:`~cubelog.table.Topic` (ROS 1 and 2).

Shared by the ROS 2 and ROS 1 bag readers: a cached typestore over the bag's embedded
definitions (:func:`typestore`), and :func:`decode_topic` (bulk through
:func:`cubelog.parsers.cdr.decode_auto`, per message where shapes differ; undecodable messages
dropped with a warning; header stamp to ``time_ns``).
"""

from __future__ import annotations

from collections.abc import Mapping, MutableMapping, Sequence
from functools import lru_cache
from typing import Any

import numpy as np

from cubelog.parsers import cdr, rostypes
from cubelog.parsers.base import Damage, check_times
from cubelog.table import Topic

__all__ = ["decode_topic", "typestore"]


@lru_cache(maxsize=32)
def _store(defs: tuple[tuple[str, str, str], ...], ros1: bool) -> tuple[Any, dict[str, str]]:
    failed: dict[str, str] = {}
    store = rostypes.typestore_for({t: (e, d) for t, e, d in defs}, ros1=ros1, failed=failed)
    return store, failed


def typestore(
    defs: Mapping[str, tuple[str, str]], *, ros1: bool = False
) -> tuple[Any, dict[str, str]]:
    """A (cached) typestore of the embedded definitions (:func:`rostypes.typestore_for`).

    Args:
        defs: Message type to (encoding, definition text).
        ros1: Start from ROS 1 Noetic instead of ROS 2 Humble.

    Returns:
        (typestore, failed definitions with reasons). Do not modify the store.
    """
    key = tuple(sorted((k, v[0], v[1]) for k, v in defs.items()))
    return _store(key, ros1)


def decode_topic(
    store: Any,
    name: str,
    msgtype: str,
    log_time_ns: np.ndarray,
    payloads: Sequence[bytes] | np.ndarray,
    damage: Damage,
    *,
    ros1: bool = False,
) -> Topic:
    """Decode all messages of one topic to a :class:`Topic`.

    Bulk decoding with a layout from the first message; per-message decoding when the
    messages differ in shape; undecodable messages are dropped with a warning.

    Args:
        store: rosbags typestore that knows ``msgtype``.
        name: Topic name.
        msgtype: Message type (``pkg/msg/Type``).
        log_time_ns: Receive (bag) time of each message, int64 ns.
        payloads: Serialised messages (CDR, or ROS 1 when ``ros1``).
        damage: Where to record dropped messages and time problems.
        ros1: ROS 1 serialisation.

    Returns:
        The topic (sorted by time, see :func:`check_times`).
    """
    times = np.asarray(log_time_ns, dtype=np.int64)
    bad: list[int] = []
    data: Sequence[bytes] | np.ndarray = payloads
    n = len(payloads)
    if isinstance(payloads, np.ndarray):
        columns, static, _bulk = cdr.decode_auto(store, msgtype, payloads, ros1=ros1, bad=bad)
        return finish_topic(name, msgtype, times, columns, static, bad, damage)
    try:
        joined = b"".join(payloads)
    except TypeError:  # a damaged database can hold other types than blobs
        keep = [i for i, p in enumerate(payloads) if type(p) is bytes]
        lost = n - len(keep)
        damage.bad_frames += lost
        damage.warn(f"{name}: {lost} message(s) without binary data; dropped")
        payloads = [payloads[i] for i in keep]
        times = times[keep]
        data = payloads
        n = len(payloads)
        joined = b"".join(payloads)
    if n > 1:
        sizes = np.fromiter(map(len, payloads), dtype=np.int64, count=n)
        if sizes[0] > 0 and np.all(sizes == sizes[0]):
            # one message size: hand over one (n, size) array, joined once
            data = np.frombuffer(joined, dtype=np.uint8).reshape(n, int(sizes[0]))
    del joined
    columns, static, _bulk = cdr.decode_auto(store, msgtype, data, ros1=ros1, bad=bad)
    return finish_topic(name, msgtype, times, columns, static, bad, damage)


def finish_topic(
    name: str,
    msgtype: str,
    times: np.ndarray,
    cols: MutableMapping[str, np.ndarray],
    static: dict[str, object],
    bad: list[int],
    damage: Damage,
) -> Topic:
    columns = cols  # keep a lazy mapping lazy: columns are copied out when first used
    if bad:
        damage.bad_frames += len(bad)
        damage.warn(f"{name}: {len(bad)} message(s) cannot be deserialised; dropped")
        keep = np.ones(len(times), dtype=bool)
        keep[bad] = False
        times = times[keep]
    time_ns = cdr.header_time_ns(columns, times)
    for k in ("header.seq",):
        columns.pop(k, None)
    frame = static.pop("header.frame_id", "")
    topic = Topic(name, msgtype, time_ns, columns, str(frame) if frame else "", {}, static)
    return check_times(topic, damage)


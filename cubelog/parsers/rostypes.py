"""rosbags typestores built from the message definitions embedded in a log.

MCAP schemas, rosbag2 ``message_definitions`` and ROS 1 connection headers carry the definition
text of each type (``ros2msg``/``ros1msg``: the type, then its dependencies after
``====...`` / ``MSG: pkg/Type`` separators; ``ros2idl``: IDL modules). This module parses them into
a typestore. When the embedded definitions define every type they use, and agree with each
other, the store holds them alone (the file's own definitions, and no stock store to import and
build); otherwise they go on top of the stock ROS 2 Humble (or ROS 1 Noetic) types.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

__all__ = ["normalise_msgtype", "parse_definition", "typestore_for", "typestore_with_failures"]

_ENCODINGS = ("ros2msg", "ros1msg", "ros2idl", "msg", "idl")


def normalise_msgtype(msgtype: str) -> str:
    """``pkg/Type`` -> ``pkg/msg/Type`` (rosbags' names); other names unchanged."""
    parts = msgtype.split("/")
    if len(parts) == 2:
        return f"{parts[0]}/msg/{parts[1]}"
    return msgtype


def parse_definition(msgtype: str, encoding: str, text: str) -> dict[str, Any]:
    """Parse one embedded definition into rosbags' type dictionary.

    Args:
        msgtype: The type the definition is for (``sensor_msgs/msg/Imu`` or ``sensor_msgs/Imu``).
        encoding: ``ros2msg``, ``ros1msg`` or ``ros2idl``.
        text: The definition text.

    Returns:
        Type name to rosbags field definitions (the type and every dependency it carries).

    Raises:
        ValueError: For an unknown encoding or text rosbags cannot parse.
    """
    from rosbags.typesys import get_types_from_idl, get_types_from_msg

    try:
        if encoding in ("ros2idl", "idl"):
            return dict(get_types_from_idl(text))
        if encoding in ("ros2msg", "ros1msg", "msg"):
            return dict(get_types_from_msg(text, normalise_msgtype(msgtype)))
    except Exception as exc:  # rosbags raises its own TypesysError and plain errors
        raise ValueError(f"{msgtype}: cannot parse {encoding} definition: {exc}") from None
    raise ValueError(f"{msgtype}: unknown definition encoding {encoding!r}")


def _used_names(ftype: Any) -> list[str]:
    """The type names a rosbags field type refers to (nested through arrays and sequences)."""
    kind, arg = ftype
    if kind.name == "NAME":
        return [arg]
    if kind.name in ("ARRAY", "SEQUENCE"):
        return _used_names(arg[0])
    return []


def _embedded_store(defs: Mapping[str, tuple[str, str]]) -> Any | None:
    """A typestore of the embedded definitions alone, or None when they are not enough.

    None when a definition does not parse, two definitions disagree on a type, a type is used
    but not defined, or registering fails: the caller then builds on the stock store.
    """
    from rosbags.typesys import Stores, get_typestore

    parsed: dict[str, Any] = {}
    for msgtype, (encoding, text) in defs.items():
        try:
            types = parse_definition(msgtype, encoding, text)
        except ValueError:
            return None
        for name, value in types.items():
            if parsed.setdefault(name, value) != value:
                return None
    if not all(normalise_msgtype(t) in parsed for t in defs):
        return None
    store = get_typestore(Stores.EMPTY)
    known = store.fielddefs
    for name, value in parsed.items():
        if name in known and known[name] != value:
            return None
    new = {k: v for k, v in parsed.items() if k not in known}
    defined = set(new) | set(known)
    for _consts, fields in new.values():
        for _fname, ftype in fields:
            if not all(n in defined for n in _used_names(ftype)):
                return None
    try:
        store.register(new)
    except Exception:  # rosbags raises its own TypesysError and plain errors
        return None
    return store


def typestore_with_failures(
    defs: Mapping[str, tuple[str, str]], *, ros1: bool = False
) -> tuple[Any, dict[str, str]]:
    """A typestore with every embedded definition that parses (and the stock types, unless
    the embedded definitions are complete on their own: then the store holds only them).

    Otherwise, types already in the stock store are kept as they are (the embedded copy is
    ignored when it conflicts or does not parse). Other definitions that do not parse or do not
    register are skipped and reported. The two cases differ on purpose: a set of definitions
    that defines every type it uses is what ROS tools embed, while an incomplete set is where
    stub copies are found (the ROS 2 talker bag in the test data stores only the first line of
    each definition: ``rcl_interfaces/msg/Log`` as ``uint8 level``), and the stock definition
    decodes those messages where the stub does not.

    Args:
        defs: Message type to (encoding, definition text).
        ros1: Start from ROS 1 Noetic instead of ROS 2 Humble.

    Returns:
        (typestore, failed): ``failed`` maps each skipped type to the reason.
    """
    from rosbags.typesys import Stores, get_typestore

    if defs:
        own = _embedded_store(defs)
        if own is not None:
            return own, {}
    store = get_typestore(Stores.ROS1_NOETIC if ros1 else Stores.ROS2_HUMBLE)
    failed: dict[str, str] = {}
    for msgtype, (encoding, text) in defs.items():
        try:
            types = parse_definition(msgtype, encoding, text)
        except ValueError as exc:
            if normalise_msgtype(msgtype) not in store.fielddefs:
                failed[msgtype] = str(exc)
            # else: a stock type with an unreadable embedded copy: the stock definition is used
            continue
        new = {k: v for k, v in types.items() if k not in store.fielddefs}
        if not new:
            continue
        try:
            store.register(new)
        except Exception:  # one bad type must not sink the others: register one by one
            for name, value in new.items():
                try:
                    store.register({name: value})
                except Exception as exc:
                    if name == normalise_msgtype(msgtype) or msgtype not in failed:
                        failed.setdefault(msgtype, f"{name}: {exc}")
    for msgtype in defs:
        name = normalise_msgtype(msgtype)
        if name not in store.fielddefs and msgtype not in failed:
            failed[msgtype] = f"{name} is not defined by its definition text"
    return store, failed


def typestore_for(
    defs: Mapping[str, tuple[str, str]],
    *,
    ros1: bool = False,
    failed: dict[str, str] | None = None,
) -> Any:
    """A rosbags typestore: the stock types plus every embedded definition that parses.

    Args:
        defs: Message type to (encoding, definition text); encodings ``ros2msg``,
            ``ros1msg``, ``ros2idl``.
        ros1: Start from ``Stores.ROS1_NOETIC`` instead of ``Stores.ROS2_HUMBLE``.
        failed: When given, filled with type -> reason for each definition that was skipped.

    Returns:
        The typestore.
    """
    store, bad = typestore_with_failures(defs, ros1=ros1)
    if failed is not None:
        failed.update(bad)
    return store

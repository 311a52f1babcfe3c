"""rosbag2 folder metadata: the storage files and ``metadata.yaml`` facts of a ROS 2 bag.

:func:`bag_info` finds the storage files (every ``.db3`` listed in ``metadata.yaml``, by
basename when the listed path does not exist) and the per-topic types, QoS and counts;
:func:`yaml_facts` and :func:`custom_data` turn ``metadata.yaml`` into ``LogMeta`` entries (see
:mod:`cubelog.parsers.ros2`); :func:`detect` tells a bag (the ROS 2 reader's ``detect``, here so
that format detection does not import the reader).
"""

from __future__ import annotations

import sqlite3
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from cubelog.parsers.base import Damage, LogMeta
from cubelog.parsers.magic import MCAP as MCAP_MAGIC

SQLITE_MAGIC = b"SQLite format 3\x00"


@dataclass
class BagInfo:
    storage: str = ""
    files: list[Path] = field(default_factory=list)
    yaml: dict[str, Any] = field(default_factory=dict)
    yaml_topics: dict[str, dict[str, Any]] = field(default_factory=dict)
    yaml_counts: dict[str, int] = field(default_factory=dict)


def load_yaml(path: Path) -> dict[str, Any]:
    from ruamel.yaml import YAML

    data = YAML(typ="safe").load(path.read_text(encoding="utf-8", errors="replace"))
    if not isinstance(data, dict):
        raise ValueError("metadata.yaml is not a mapping")
    info = data.get("rosbag2_bagfile_information", data)
    if not isinstance(info, dict):
        raise ValueError("metadata.yaml has no rosbag2_bagfile_information")
    return info


def bag_info(path: Path, damage: Damage) -> BagInfo:
    bag = BagInfo()
    folder = path if path.is_dir() else path.parent
    meta_path = folder / "metadata.yaml"
    if meta_path.is_file():
        try:
            bag.yaml = load_yaml(meta_path)
        except Exception as exc:  # ruamel raises many kinds on bad YAML
            damage.warn(f"metadata.yaml cannot be read ({type(exc).__name__}); ignored")
    y = bag.yaml
    bag.storage = str(y.get("storage_identifier", "") or "")
    for item in y.get("topics_with_message_count", []) or []:
        try:
            tm = item["topic_metadata"]
            bag.yaml_topics[str(tm["name"])] = dict(tm)
            bag.yaml_counts[str(tm["name"])] = int(item.get("message_count", 0))
        except (KeyError, TypeError, ValueError):
            continue
    if path.is_file():
        bag.files = [path]
    else:
        listed = [str(p) for p in (y.get("relative_file_paths") or []) if isinstance(p, str)]
        for rel in listed:
            cand = folder / rel
            if not cand.is_file():
                cand = folder / Path(rel).name
            if cand.is_file():
                bag.files.append(cand)
            else:
                damage.warn(f"storage file {rel} listed in metadata.yaml is missing")
        if not bag.files:
            bag.files = sorted(folder.glob("*.db3")) or sorted(folder.glob("*.mcap"))
    if not bag.storage and bag.files:
        bag.storage = "mcap" if bag.files[0].suffix == ".mcap" else "sqlite3"
    return bag


def yaml_facts(bag: BagInfo) -> dict[str, str]:
    y = bag.yaml
    facts: dict[str, str] = {"storage_identifier": bag.storage}
    for key in ("version", "message_count", "ros_distro", "compression_format", "compression_mode"):
        if key in y and y[key] is not None:
            facts[key] = str(y[key])
    for key, sub, out in (
        ("duration", "nanoseconds", "duration_ns"),
        ("starting_time", "nanoseconds_since_epoch", "starting_time_ns"),
    ):
        v = y.get(key)
        if isinstance(v, dict) and sub in v:
            facts[out] = str(v[sub])
    facts["files"] = ", ".join(f.name for f in bag.files)
    return facts


def custom_data(custom: object, meta: LogMeta) -> None:
    if not isinstance(custom, dict):
        return
    for key, value in custom.items():
        rec, sep, sub = str(key).rpartition("/")
        if sep and rec and sub:
            if rec == "cubelog.params":
                try:
                    meta.params[sub] = float(value)
                except (TypeError, ValueError):
                    meta.metadata.setdefault(rec, {})[sub] = str(value)
                continue
            meta.metadata.setdefault(rec, {})[sub] = str(value)
        else:
            meta.metadata.setdefault("rosbag2.custom_data", {})[str(key)] = str(value)


# ---------------------------------------------------------------- detection


def _is_rosbag_db(path: Path) -> bool:
    try:
        with path.open("rb") as f:
            if f.read(16) != SQLITE_MAGIC:
                return False
        con = sqlite3.connect(_uri(path), uri=True)
        try:
            names = {r[0] for r in con.execute("SELECT name FROM sqlite_master WHERE type='table'")}
        finally:
            con.close()
    except (OSError, sqlite3.Error, ValueError):
        return False
    return {"topics", "messages"} <= names


def _uri(path: Path) -> str:
    return path.resolve().as_uri() + "?mode=ro&immutable=1"


def detect(path: Path, head: bytes) -> bool:
    """Whether ``path`` is a ROS 2 bag.

    Args:
        path: A folder (a bag when it holds ``metadata.yaml``, or a rosbag2 ``.db3``/``.mcap``),
            a ``.db3`` file (SQLite with ``topics`` and ``messages`` tables) or an ``.mcap``
            beside a ``metadata.yaml``.
        head: The first bytes of a file (empty for a folder).

    Returns:
        True for a ROS 2 bag.
    """
    p = Path(path)
    try:
        if p.is_dir():
            if (p / "metadata.yaml").is_file():
                return True
            return any(_is_rosbag_db(f) for f in sorted(p.glob("*.db3")))
        if head.startswith(SQLITE_MAGIC):
            return _is_rosbag_db(p)
        if head.startswith(MCAP_MAGIC):
            return (p.parent / "metadata.yaml").is_file()
    except OSError:
        return False
    return False

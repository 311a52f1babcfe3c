"""Columnar topic tables: the type that parsers produce and writers consume.

A :class:`Topic` is one stream of one message type: int64 nanosecond timestamps and one numeric
column per leaf field. Field names are the source's own (``angular_velocity.x`` for ROS messages,
``GyrX`` for DataFlash); conversion to canonical signals happens in ``cubelog.log``.
"""

from __future__ import annotations

from collections.abc import Iterator, Mapping, MutableMapping
from dataclasses import dataclass, field

import numpy as np
import numpy.typing as npt


class LazyColumns(MutableMapping[str, np.ndarray]):
    """Columns of a structured record array, each copied out only when first used.

    Bulk decoders return this so that a reader never pays for fields nobody reads (a ROS Imu
    message has 37 numeric fields; replay needs 3). Behaves as a dict of 1-D arrays.
    """

    def __init__(self, records: np.ndarray, names: list[str]) -> None:
        self._records = records
        self._lazy: dict[str, None] = dict.fromkeys(names)
        self._done: dict[str, np.ndarray] = {}
        self.rows = len(records)

    def __getitem__(self, key: str) -> np.ndarray:
        if key in self._done:
            return self._done[key]
        if key in self._lazy:
            col = np.ascontiguousarray(self._records[key])
            self._done[key] = col
            del self._lazy[key]
            if not self._lazy:
                self._records = np.empty(0)
            return col
        raise KeyError(key)

    def __setitem__(self, key: str, value: np.ndarray) -> None:
        self._lazy.pop(key, None)
        self._done[key] = value

    def __delitem__(self, key: str) -> None:
        if key in self._done:
            del self._done[key]
        elif key in self._lazy:
            del self._lazy[key]
        else:
            raise KeyError(key)

    def __iter__(self) -> Iterator[str]:
        yield from list(self._done)
        yield from list(self._lazy)

    def __len__(self) -> int:
        return len(self._done) + len(self._lazy)

    def __contains__(self, key: object) -> bool:
        return key in self._done or key in self._lazy


@dataclass(frozen=True)
class Topic:
    """One topic (or message type) as columns.

    Attributes:
        name: Topic name (``/imu``) or message name (``RAW_IMU``, ``IMU[0]``).
        type: Message type name, e.g. ``sensor_msgs/msg/Imu``; for MAVLink, DataFlash and ULog
            the message name.
        time_ns: int64 timestamps in ns, one per message, sorted: since the Unix epoch where the
            source has absolute time, else since boot (see ``LogMeta.start_ns``).
        columns: Leaf field name to 1-D array, each as long as ``time_ns``.
        frame_id: The ROS header frame id (or ``""``), when the source has one.
        units: Field name to unit string, where the source declares units.
        static: Non-numeric fields that are the same in every message (for example the joint
            names of a ``sensor_msgs/msg/JointState``), by field name.
    """

    name: str
    type: str
    time_ns: npt.NDArray[np.int64]
    columns: Mapping[str, np.ndarray]
    frame_id: str = ""
    units: Mapping[str, str] = field(default_factory=dict)
    static: Mapping[str, object] = field(default_factory=dict)

    def __post_init__(self) -> None:
        n = len(self.time_ns)
        if isinstance(self.columns, LazyColumns):
            lazy_rows = self.columns.rows
            if lazy_rows != n:
                raise ValueError(f"topic {self.name}: columns have {lazy_rows} rows, time has {n}")
            return
        for key, col in self.columns.items():
            if len(col) != n:
                raise ValueError(
                    f"topic {self.name}: column {key} has {len(col)} rows, time has {n}"
                )

    def __len__(self) -> int:
        return len(self.time_ns)

    @property
    def count(self) -> int:
        """Number of messages."""
        return len(self.time_ns)

    def column(self, name: str) -> np.ndarray:
        """One column by name.

        Raises:
            KeyError: When the topic has no such field.
        """
        return self.columns[name]

    def stack(self, names: list[str]) -> npt.NDArray[np.float64]:
        """Several columns as one (N, k) float64 array."""
        return np.column_stack([np.asarray(self.columns[n], dtype=np.float64) for n in names])

"""Columnar topic tables: the type that parsers produce and writers consume.

A :class:`Topic` is one stream of one message type: int64 nanosecond timestamps and one numeric
column per leaf field. Field names are the source's own (``angular_velocity.x`` for ROS messages,
``GyrX`` for DataFlash); conversion to canonical signals happens in ``cubelog.log``.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field

import numpy as np
import numpy.typing as npt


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

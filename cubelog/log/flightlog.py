"""FlightLog: a log's topics and metadata, with canonical signals through a mapping."""

from __future__ import annotations

import fnmatch
from collections.abc import Callable, Collection
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from cubelog.errors import MappingError
from cubelog.log.mapping import (
    CANONICAL,
    Mapping,
    Signal,
    Source,
    builtin_mapping,
    load_mapping,
    resolve,
)
from cubelog.parsers import read_log
from cubelog.parsers.base import Damage, LogMeta, ParsedLog
from cubelog.table import Topic
from cubelog.vehicle.description import Vehicle
from cubelog.vehicle.fromlog import LogVehicle, vehicle_from_log

FloatArray = npt.NDArray[np.float64]

# What the ESC replay needs, with the alternatives that can stand in for each.
REPLAY_NEEDS: dict[str, tuple[str, ...]] = {
    "gyro": ("gyro",),
    "thrust_cmd": ("thrust_cmd",),
    "servo_meas": ("servo_meas", "servo_cmd"),
}
"""What every replay needs. The dither (or the force command it is reconstructed from) only the
ESC needs: without it the ESC reports no axis, the other estimators run."""


@dataclass(frozen=True)
class TopicStats:
    """Counts, rate and time span of one topic."""

    name: str
    type: str
    count: int
    rate_hz: float
    start_s: float
    end_s: float

    def as_dict(self) -> dict[str, Any]:
        """JSON-friendly form (the ``cubelog info --json`` topic entry)."""
        return {
            "name": self.name,
            "type": self.type,
            "count": self.count,
            "rate_hz": round(self.rate_hz, 3),
        }


def _span(t: npt.NDArray[np.int64]) -> tuple[int, int] | None:
    """First and last non-zero timestamp (None when every stamp is 0)."""
    lo = t.min() if len(t) else 0
    if lo > 0:  # every stamp counts: no masked copy
        return int(lo), int(t.max())
    valid = t[t > 0]
    if len(valid) == 0:
        return None
    return int(valid.min()), int(valid.max())


@dataclass
class FlightLog:
    """A log in cubelog's data model.

    Attributes:
        path: The file or folder.
        format: Format name (``mcap``, ``ros1``, ``ros2``, ``tlog``, ``dataflash``, ``ulog``, ...).
        topics: Topic tables by name.
        meta: Metadata, firmware parameters, text messages, absolute start.
        damage: What the reader found wrong.
        undecoded: Topics present but not decoded: name -> (type, count).
        undecoded_spans: Their (first, last) log time in ns, where known.
        source_format: For a cubelog export, the format it was made from.
        mapping: The mapping in force (user mapping first, then the built-in presets).
        log_vehicle: The vehicle the log's autopilot parameters describe (or why there is
            none); its curves turn autopilot outputs into thrusts and servo angles.

    A log from :func:`load_for_replay` may hold topics it has not decoded yet (``_pending``:
    name -> type): :meth:`signal` decodes those a signal's sources name (``_more`` reads them)
    before resolving it, so a signal is the one the fuller read would give.
    """

    path: str
    format: str
    topics: dict[str, Topic]
    meta: LogMeta = field(default_factory=LogMeta)
    damage: Damage = field(default_factory=Damage)
    undecoded: dict[str, tuple[str, int]] = field(default_factory=dict)
    mapping: Mapping = field(default_factory=builtin_mapping)
    undecoded_spans: dict[str, tuple[int, int]] = field(default_factory=dict)
    source_format: str = ""
    log_vehicle: LogVehicle = field(default_factory=lambda: LogVehicle(""))
    _signals: dict[str, Signal | None] = field(default_factory=dict, repr=False)
    _tried: dict[str, list[str]] = field(default_factory=dict, repr=False)
    _pending: dict[str, str] = field(default_factory=dict, repr=False)
    _more: Callable[[set[str]], ParsedLog] | None = field(default=None, repr=False)

    @classmethod
    def from_parsed(cls, parsed: ParsedLog, mapping: Mapping | None = None) -> FlightLog:
        """Wrap a reader's result."""
        m = builtin_mapping() if mapping is None else mapping.then(builtin_mapping())
        lv = vehicle_from_log(
            parsed.meta.params,
            parsed.meta.metadata.get("ulog.info"),
            [*parsed.topics, *parsed.undecoded],
            parsed.meta.metadata,
        )
        return cls(
            parsed.path,
            parsed.format,
            parsed.topics,
            parsed.meta,
            parsed.damage,
            parsed.undecoded,
            m,
            parsed.undecoded_spans,
            parsed.source_format,
            lv,
        )

    @property
    def vehicle(self) -> Vehicle | None:
        """The vehicle whose curves convert autopilot outputs (None: the log describes none)."""
        return self.log_vehicle.vehicle

    def use_vehicle(self, vehicle: Vehicle | None, note: str = "given") -> None:
        """Convert autopilot outputs through ``vehicle`` (a vehicle file's, or for a log without
        parameters, such as a ``px4_msgs`` bag) instead of the one built from the log.

        Args:
            vehicle: The vehicle (None: none).
            note: Where it came from, shown by ``cubelog info``.
        """
        kind = self.log_vehicle.autopilot
        self.log_vehicle = (
            LogVehicle(kind, vehicle, notes=(f"vehicle {note}",))
            if vehicle is not None
            else LogVehicle(kind, reason=f"no vehicle ({note})")
        )
        self._signals.clear()
        self._tried.clear()

    # ------------------------------------------------------------ time
    @property
    def time_range_ns(self) -> tuple[int, int] | None:
        """First and last timestamp over topics that advance in time (stamps of 0, topics whose
        stamps never change, and lone far-away messages, as in some PX4 logs, do not stretch it)."""
        spans = [s for t in self.topics.values() if (s := _span(t.time_ns)) and s[1] > s[0]]
        # channels that could not be decoded still have log times
        undecoded = [s for s in self.undecoded_spans.values() if s[0] > 0]
        spans += [s for s in undecoded if s[1] > s[0]]
        if not spans:
            spans = [s for t in self.topics.values() if (s := _span(t.time_ns))] + undecoded
        if not spans:
            return None
        return min(s[0] for s in spans), max(s[1] for s in spans)

    @property
    def duration_s(self) -> float:
        """Duration of the log, s."""
        r = self.time_range_ns
        return 0.0 if r is None else (r[1] - r[0]) * 1e-9

    @property
    def start_ns(self) -> int | None:
        """Absolute start, ns since the epoch (None where the log has only boot time)."""
        if self.meta.start_ns is not None:
            return self.meta.start_ns
        return None

    def topic_stats(self) -> list[TopicStats]:
        """Per topic: count, rate and span (relative to the log's start)."""
        r = self.time_range_ns
        t0 = r[0] if r else 0
        out = []
        for t in self.topics.values():
            s = _span(t.time_ns)
            rate = 0.0
            if s and len(t) >= 2 and s[1] > s[0]:
                rate = (len(t) - 1) / ((s[1] - s[0]) * 1e-9)
            start = (s[0] - t0) * 1e-9 if s else 0.0
            end = (s[1] - t0) * 1e-9 if s else 0.0
            out.append(TopicStats(t.name, t.type, len(t), rate, start, end))
        for name, (typ, count) in self.undecoded.items():
            us = self.undecoded_spans.get(name)
            if us is None or count < 1:
                out.append(TopicStats(name, typ, count, 0.0, 0.0, 0.0))
                continue
            rate = (count - 1) / ((us[1] - us[0]) * 1e-9) if us[1] > us[0] else 0.0
            out.append(TopicStats(name, typ, count, rate, (us[0] - t0) * 1e-9, (us[1] - t0) * 1e-9))
        return out

    # ------------------------------------------------------------ signals
    def signal(self, name: str, required: bool = False) -> Signal | None:
        """One canonical signal, from the first source the log satisfies.

        Raises:
            MappingError: For an unknown name, or when ``required`` and no source fits.
        """
        if name not in CANONICAL:
            raise MappingError(
                name, f"unknown signal (known: {', '.join(CANONICAL)})", path=self.path
            )
        if name not in self._signals:
            self._decode_pending(name)
            notes: list[str] = []
            sig, tried = resolve(self.mapping, name, self.topics, notes, self.vehicle)
            for note in notes:
                self.damage.warn(note)
            self._signals[name] = sig
            self._tried[name] = tried
        sig = self._signals[name]
        if sig is None and required:
            raise MappingError(
                name,
                "not found in the log; give a mapping file (--mapping) that provides it",
                self._tried.get(name),
                self.path,
            )
        return sig

    def _decode_pending(self, name: str) -> None:
        """Decode the pending topics any source of signal ``name`` may read (by name, glob or
        type, as :func:`cubelog.log.mapping.resolve` looks), and add them to :attr:`topics`.

        Raises:
            LogFormatError: When the log cannot be read again.
        """
        if not self._pending or self._more is None:
            return
        want = {
            topic
            for topic, typ in self._pending.items()
            if any(_may_read(src, topic, typ) for src in self.mapping.signals.get(name, []))
        }
        if not want:
            return
        parsed = self._more(want)
        for topic in want:
            del self._pending[topic]
        for topic, table in parsed.topics.items():
            self.topics[topic] = table
            self.undecoded.pop(topic, None)
            self.undecoded_spans.pop(topic, None)
        seen = set(self.damage.warnings)
        self.damage.warnings.extend(w for w in parsed.damage.warnings if w not in seen)
        for topic, n in parsed.damage.time_outliers.items():
            self.damage.time_outliers.setdefault(topic, n)

    def tried(self, name: str) -> list[str]:
        """The sources tried for a signal that was not found."""
        self.signal(name)
        return list(self._tried.get(name, []))

    def available_signals(self) -> dict[str, Signal]:
        """Every canonical signal the log provides."""
        return {n: s for n in CANONICAL if (s := self.signal(n)) is not None}

    def missing_for_replay(self, servos: bool = True) -> list[str]:
        """Canonical signals a replay needs that the log lacks (none means replay works).

        Args:
            servos: Whether the vehicle has servos; one without needs no servo angles.
        """
        missing = []
        for need, alternatives in REPLAY_NEEDS.items():
            if need == "servo_meas" and not servos:
                continue
            if not any(self.signal(a) is not None for a in alternatives):
                missing.append(need)
        return missing

    def signals(self, names: Collection[str] | None = None, base: str = "gyro") -> Signals:
        """Canonical signals on a common time base: the timestamps of signal ``base`` (the gyro
        clock by default). Values are linearly interpolated; outside a signal's span they are NaN.

        Raises:
            MappingError: When the base signal is missing.
        """
        base_sig = self.signal(base, required=True)
        assert base_sig is not None
        t = base_sig.time_ns
        wanted = list(names) if names is not None else list(CANONICAL)
        values: dict[str, FloatArray] = {}
        sources: dict[str, str] = {}
        for n in wanted:
            s = self.signal(n)
            if s is None:
                continue
            values[n] = interpolate(s.time_ns, s.values, t)
            sources[n] = f"{s.source}"
        return Signals(t, values, sources)


@dataclass(frozen=True)
class Signals:
    """Canonical signals on one time base.

    Attributes:
        time_ns: int64 timestamps.
        values: Signal name to (N, width) float64.
        sources: Signal name to provenance.
    """

    time_ns: npt.NDArray[np.int64]
    values: dict[str, FloatArray]
    sources: dict[str, str]

    def __getitem__(self, name: str) -> FloatArray:
        return self.values[name]

    def __contains__(self, name: object) -> bool:
        return name in self.values

    def to_frame(self) -> Any:
        """A pandas DataFrame indexed by time (s, relative), columns ``signal[i]``."""
        import pandas as pd

        t0 = self.time_ns[0] if len(self.time_ns) else 0
        cols: dict[str, FloatArray] = {}
        for n, v in self.values.items():
            for i in range(v.shape[1]):
                cols[f"{n}[{i}]"] = v[:, i]
        idx = pd.Index((self.time_ns - t0) * 1e-9, name="time_s")
        return pd.DataFrame(cols, index=idx, copy=False)


def interpolate(
    t_src: npt.NDArray[np.int64], v: FloatArray, t: npt.NDArray[np.int64]
) -> FloatArray:
    """Linear interpolation of (N, k) values onto ``t``; NaN outside [t_src[0], t_src[-1]]."""
    out = np.empty((len(t), v.shape[1]))
    if len(t_src) == 0:
        out[:] = np.nan
        return out
    x0 = t_src[0]
    xs = (t_src - x0).astype(np.float64)
    xt = (t - x0).astype(np.float64)
    for i in range(v.shape[1]):
        out[:, i] = np.interp(xt, xs, v[:, i], left=np.nan, right=np.nan)
    return out


def _same_clock(t_src: npt.NDArray[np.int64], t: npt.NDArray[np.int64]) -> bool:
    """Whether ``t`` is ``t_src`` and strictly increasing (then holding is the identity)."""
    if len(t_src) != len(t) or len(t) == 0:
        return False
    if t_src is not t and not np.array_equal(t_src, t):
        return False
    return bool(np.all(t[1:] > t[:-1]))


def hold(
    t_src: npt.NDArray[np.int64], v: FloatArray, t: npt.NDArray[np.int64]
) -> tuple[FloatArray, npt.NDArray[np.int64]]:
    """Zero-order hold: the last sample at or before each ``t`` (first sample before it).

    Returns:
        (values (len(t), k), age in ns of the held sample at each t; negative before the first).
        On the signal's own clock the values are ``v`` itself (no copy: a signal's arrays are
        not written to).
    """
    if _same_clock(t_src, t):  # each sample itself, without the search
        return v, np.zeros(len(t), dtype=np.result_type(t, t_src))
    idx = np.searchsorted(t_src, t, side="right") - 1
    idx0 = np.clip(idx, 0, len(t_src) - 1)
    return v[idx0], t - t_src[idx0]


REPLAY_SIGNALS = (
    "gyro",
    "accel",
    "thrust_cmd",
    "servo_meas",
    "servo_cmd",
    "dither",
    "wrench_des",
    "com_est",
    "com_true",
)


def _may_read(src: Source, topic: str, typ: str) -> bool:
    """Whether mapping source ``src`` may read ``topic`` of type ``typ`` (the candidates of
    :func:`cubelog.log.mapping.resolve_source`: the exact name, a glob, else the type)."""
    if src.topic is None:
        return bool(src.type == typ)
    if src.topic == topic:
        return True
    return any(c in src.topic for c in "*?") and fnmatch.fnmatchcase(topic, src.topic)


def topics_for(mapping: Mapping, signals: Collection[str]) -> set[str]:
    """Topic names that the name-based sources of ``signals`` read (type-based sources are
    covered by the caller's fallback to a full read)."""
    names: set[str] = set()
    for sig in signals:
        for src in mapping.signals.get(sig, []):
            if src.topic is None:
                continue
            names.add(src.topic)
    return names


def load_for_replay(
    path: str | Path,
    mapping: str | Path | Mapping | None = None,
    progress: Callable[[int, int], None] | None = None,
    signals: Collection[str] | None = None,
) -> FlightLog:
    """Load only the topics replay may need (the full log when those do not suffice).

    Args:
        path: File or folder.
        mapping: A mapping file or object tried before the built-in presets.
        progress: Progress callback (of the first read).
        signals: The signals to decode now (default: every one of :data:`REPLAY_SIGNALS`).
            The topics of the other replay signals are decoded when one of them is first
            asked for (:meth:`FlightLog.signal`), so a command that does not use them (a
            replay without ``--check`` needs no onboard estimate) does not decode them, and
            one that does gets the same signal.

    Raises:
        LogFormatError, ConfigError: As :func:`load`.
    """
    m = load_mapping(mapping) if isinstance(mapping, str | Path) else mapping
    full = builtin_mapping() if m is None else m.then(builtin_mapping())
    names = topics_for(full, REPLAY_SIGNALS)
    if names:
        first = names if signals is None else topics_for(full, signals)
        parsed = read_log(path, topics=first, progress=progress)
        log = FlightLog.from_parsed(parsed, m)
        rest = names - first
        log._pending = {n: typ for n, (typ, _count) in parsed.undecoded.items() if n in rest}
        if log._pending:
            log._more = lambda want: read_log(path, topics=want)
        if not log.missing_for_replay():
            return log
    return FlightLog.from_parsed(read_log(path, progress=progress), m)


def load(
    path: str | Path,
    mapping: str | Path | Mapping | None = None,
    topics: Collection[str] | None = None,
    progress: Callable[[int, int], None] | None = None,
) -> FlightLog:
    """Read a log of any supported format (detected from its content).

    Args:
        path: File or folder (a ROS 2 bag folder, or a cubelog export folder).
        mapping: A mapping file or object tried before the built-in presets.
        topics: Only decode these topics.
        progress: Progress callback.

    Raises:
        LogFormatError: When the log cannot be read.
        ConfigError: When the mapping file is bad.
    """
    m = load_mapping(mapping) if isinstance(mapping, str | Path) else mapping
    return FlightLog.from_parsed(read_log(path, topics=topics, progress=progress), m)

"""Declarative mappings from a log's topics and fields to cubelog's canonical signals.

A mapping is TOML. Each canonical signal has an ordered list of candidate sources; the first one
the log can satisfy wins, and the signal records where it came from::

    name = "my-vehicle"

    [[signals.gyro]]                  # first choice
    topic = "/imu/data"               # exact topic name (or: type = "sensor_msgs/msg/Imu")
    fields = ["angular_velocity.x", "angular_velocity.y", "angular_velocity.z"]
    convert = "flu_to_frd"            # frame conversion, see CONVERSIONS
    scale = 1.0                       # a number or one per field, applied before convert

    [[signals.gyro]]                  # fallback
    topic = "IMU"
    fields = ["GyrX", "GyrY", "GyrZ"]
    where = { I = 0 }                 # keep rows where column I == 0 (instances)

A user's mapping (``--mapping FILE``) is tried before the built-in presets, signal by signal.
"""

from __future__ import annotations

import fnmatch
import functools
import math
from collections.abc import Iterable
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from cubelog.errors import ConfigError
from cubelog.model.params import parse_toml, read_toml_text
from cubelog.table import Topic
from cubelog.vehicle.description import Vehicle

FloatArray = npt.NDArray[np.float64]

# Canonical signals: name -> (width, unit, meaning).
CANONICAL: dict[str, tuple[int, str, str]] = {
    "gyro": (3, "rad/s", "body rates, FRD"),
    "accel": (3, "m/s^2", "specific force, FRD"),
    "attitude": (4, "1", "attitude quaternion (w, x, y, z), body FRD to world NED"),
    "position": (3, "m", "position, world NED"),
    "velocity": (3, "m/s", "velocity, world NED"),
    "thrust_cmd": (4, "N", "thrust commands C1"),
    "servo_cmd": (2, "rad", "servo angle commands C2"),
    "servo_meas": (2, "rad", "measured servo angles"),
    "wrench_des": (6, "N m, N", "desired wrench [tau_x, tau_y, tau_z, F_x, F_y, F_z], FRD"),
    "dither": (3, "N", "ESC dither d = [d1, d1, d2], FRD"),
    "com_est": (3, "m", "onboard CoM estimate, FRD"),
    "com_true": (3, "m", "true CoM (synthetic logs only), FRD"),
    "position_sp": (3, "m", "position setpoint, world NED"),
    "attitude_sp": (4, "1", "attitude setpoint quaternion (w, x, y, z)"),
    "actuator_raw": (0, "source units", "raw actuator outputs (PWM us or normalised), not SI"),
}

# Frame conversions a source may declare.
CONVERSIONS = {
    "none": "values as logged",
    "flu_to_frd": "body vector FLU -> FRD: (x, -y, -z)",
    "enu_to_ned": "world vector ENU -> NED: (y, x, -z)",
    "quat_xyzw": "quaternion logged as (x, y, z, w), already body FRD -> world NED",
    "quat_wxyz": "quaternion logged as (w, x, y, z), already body FRD -> world NED",
    "quat_ros": "ROS quaternion (x, y, z, w) of body FLU -> world ENU, to body FRD -> world NED",
    "euler_zyx": "roll, pitch, yaw (after scale: rad) -> quaternion (w, x, y, z)",
}


# Conversion steps through the vehicle's actuator model (after scale, offset and convert).
THROUGH = {
    "none": "values as converted",
    "thrust_curve": "per thruster: the column of its output (Thruster.output), through its thrust "
    "curve (command -> N, or relative thrust when the scale is unknown)",
    "servo_curve": "per servo: the column of its output (Servo.output), through its servo curve "
    "(command -> rad)",
}
THROUGH_UNITS = frozenset({"newton", "normalized", "pwm", "rad"})


@dataclass(frozen=True)
class Source:
    """One candidate source of a signal (see the module docstring for the keys).

    ``through`` names a conversion step through the vehicle's actuator model (``THROUGH``): the
    source then lists an autopilot's output columns (any number), each thruster or servo takes
    the column of its ``output``, and ``unit`` (``pwm``, ``normalized``) must be the unit of the
    vehicle's curve; without a vehicle, or with another unit, the source is passed over.
    """

    fields: tuple[str, ...]
    topic: str | None = None
    type: str | None = None
    scale: tuple[float, ...] = ()
    offset: tuple[float, ...] = ()
    convert: str = "none"
    where: tuple[tuple[str, float], ...] = ()
    frame_id: str | None = None
    origin: str = ""
    through: str = "none"
    unit: str = ""

    def describe(self) -> str:
        """Human words for where the values come from."""
        where = "".join(f" where {k}={v:g}" for k, v in self.where)
        conv = "" if self.convert == "none" else f", {self.convert}"
        sc = ""
        if self.scale and any(s != 1.0 for s in self.scale):
            sc = f", x{self.scale[0]:g}" if len(set(self.scale)) == 1 else f", x{list(self.scale)}"
        sel = self.topic if self.topic is not None else f"<{self.type}>"
        flds = ", ".join(self.fields)
        if self.through != "none":
            flds = f"{self.fields[0]}..{self.fields[-1]}"
            conv += f", {self.unit} through the vehicle's {self.through.replace('_', ' ')}"
        return f"{sel} [{flds}]{where}{sc}{conv}"


@dataclass(frozen=True)
class Signal:
    """A canonical signal: SI units, body FRD / world NED, with its provenance.

    Attributes:
        name: Canonical name (a key of ``CANONICAL``).
        time_ns: int64 timestamps.
        values: (N, width) float64.
        topic: The topic it came from.
        source: The source description (topic, fields, conversion).
    """

    name: str
    time_ns: npt.NDArray[np.int64]
    values: FloatArray
    topic: str
    source: str
    rejected: int = 0

    def __len__(self) -> int:
        return len(self.time_ns)


# Quaternion signals, and how far from unit norm a logged quaternion may be and still be used
QUATERNION_SIGNALS = frozenset({"attitude", "attitude_sp"})
QUAT_NORM_TOL = 0.01


def unit_quaternions(vals: FloatArray) -> npt.NDArray[np.bool_]:
    """Rows of (N, 4) quaternions whose norm is within ``QUAT_NORM_TOL`` of 1 (NaN rows fail)."""
    norm = np.sqrt(np.einsum("ij,ij->i", vals, vals))
    return np.abs(norm - 1.0) <= QUAT_NORM_TOL


@dataclass
class Mapping:
    """Ordered candidate sources per canonical signal."""

    name: str = "mapping"
    signals: dict[str, list[Source]] = field(default_factory=dict)

    def then(self, other: Mapping) -> Mapping:
        """This mapping's sources first, then ``other``'s, signal by signal."""
        merged: dict[str, list[Source]] = {k: list(v) for k, v in self.signals.items()}
        for k, v in other.signals.items():
            merged.setdefault(k, []).extend(v)
        return Mapping(f"{self.name}+{other.name}", merged)


def _floats(source: str, key: str, value: Any, n: int) -> tuple[float, ...]:
    if isinstance(value, int | float) and not isinstance(value, bool):
        return (float(value),) * n
    if (
        isinstance(value, list)
        and len(value) == n
        and all(isinstance(v, int | float) and not isinstance(v, bool) for v in value)
    ):
        return tuple(float(v) for v in value)
    raise ConfigError(source, f"expected a number or a list of {n} numbers", key)


def parse_mapping(table: dict[str, Any], source: str) -> Mapping:
    """A mapping from a parsed TOML document.

    Raises:
        ConfigError: For unknown signals, keys or conversions, or values of the wrong kind.
    """
    unknown_top = set(table) - {"name", "signals", "description"}
    if unknown_top:
        raise ConfigError(
            source, "unknown key (known: name, description, signals)", sorted(unknown_top)[0]
        )
    sigs = table.get("signals", {})
    if not isinstance(sigs, dict):
        raise ConfigError(source, "expected tables [[signals.NAME]]", "signals")
    out: dict[str, list[Source]] = {}
    for name, entries in sigs.items():
        if name not in CANONICAL:
            raise ConfigError(
                source, f"unknown signal (known: {', '.join(CANONICAL)})", f"signals.{name}"
            )
        if isinstance(entries, dict):
            entries = [entries]
        if not isinstance(entries, list):
            raise ConfigError(source, "expected an array of tables", f"signals.{name}")
        width = CANONICAL[name][0]
        lst = []
        for i, e in enumerate(entries):
            key = f"signals.{name}[{i}]"
            if not isinstance(e, dict):
                raise ConfigError(source, "expected a table", key)
            extra = set(e) - {
                "topic",
                "type",
                "fields",
                "scale",
                "offset",
                "convert",
                "where",
                "frame_id",
                "unit",
                "through",
            }
            if extra:
                raise ConfigError(source, f"unknown key {sorted(extra)[0]!r}", key)
            flds = e.get("fields")
            if not isinstance(flds, list) or not flds or not all(isinstance(f, str) for f in flds):
                raise ConfigError(source, "fields must be a list of field names", key + ".fields")
            conv = e.get("convert", "none")
            if conv not in CONVERSIONS:
                raise ConfigError(
                    source,
                    f"unknown conversion {conv!r} (known: {', '.join(CONVERSIONS)})",
                    key + ".convert",
                )
            through = e.get("through", "none")
            if through not in THROUGH:
                raise ConfigError(
                    source,
                    f"unknown step {through!r} (known: {', '.join(THROUGH)})",
                    key + ".through",
                )
            unit = e.get("unit", "")
            if through != "none" and unit not in THROUGH_UNITS:
                raise ConfigError(
                    source,
                    f"a source through the vehicle needs unit = one of {sorted(THROUGH_UNITS)}",
                    key + ".unit",
                )
            need = 3 if conv == "euler_zyx" else width
            if through != "none":
                need = 0
            if need and len(flds) != need:
                raise ConfigError(
                    source, f"signal {name} needs {need} fields, got {len(flds)}", key + ".fields"
                )
            if ("topic" in e) == ("type" in e):
                raise ConfigError(source, "give exactly one of topic or type", key)
            where = e.get("where", {})
            if not isinstance(where, dict):
                raise ConfigError(source, "where must be a table", key + ".where")
            lst.append(
                Source(
                    fields=tuple(flds),
                    topic=e.get("topic"),
                    type=e.get("type"),
                    scale=_floats(source, key + ".scale", e.get("scale", 1.0), len(flds)),
                    offset=_floats(source, key + ".offset", e.get("offset", 0.0), len(flds)),
                    convert=conv,
                    where=tuple((str(k), float(v)) for k, v in where.items()),
                    frame_id=e.get("frame_id"),
                    origin=source,
                    through=through,
                    unit=str(unit),
                )
            )
        out[name] = lst
    name_v = table.get("name", Path(source).stem)
    return Mapping(str(name_v), out)


def load_mapping(path: str | Path) -> Mapping:
    """Load a TOML mapping file.

    Raises:
        ConfigError: For a missing or malformed file.
    """
    return parse_mapping(parse_toml(read_toml_text(path), str(path)), str(path))


PRESETS = ("cubelog", "ardupilot", "px4", "ros")


def builtin_mapping() -> Mapping:
    """The built-in presets in order: cubelog schema (every format), ArduPilot, PX4, generic ROS.

    The presets are parsed once per process; each call returns a new mapping (its own
    ``signals`` lists; the sources are frozen)."""
    cached = _builtin_presets()
    return Mapping(cached.name, {k: list(v) for k, v in cached.signals.items()})


@functools.cache
def _builtin_presets() -> Mapping:
    result = Mapping("builtin")
    for name in PRESETS:
        text = resources.files("cubelog.log").joinpath(f"presets/{name}.toml").read_text("utf-8")
        result = result.then(parse_mapping(parse_toml(text, f"preset {name}"), f"preset {name}"))
    result.name = "builtin"
    return result


# ---------------------------------------------------------------- resolving sources


def _quat_mul(a: FloatArray, b: FloatArray) -> FloatArray:
    aw, ax, ay, az = a.T
    bw, bx, by, bz = b.T
    return np.column_stack(
        [
            aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
        ]
    )


_Q_NED_ENU = np.array([[0.0, math.sqrt(0.5), math.sqrt(0.5), 0.0]])
_Q_FLU_FRD = np.array([[0.0, 1.0, 0.0, 0.0]])


def convert_values(values: FloatArray, conv: str) -> FloatArray:
    """Apply a frame conversion (see ``CONVERSIONS``) to (N, k) values."""
    if conv == "none":
        return values
    if conv == "flu_to_frd":
        return values * np.array([1.0, -1.0, -1.0])
    if conv == "enu_to_ned":
        return np.column_stack([values[:, 1], values[:, 0], -values[:, 2]])
    if conv == "quat_xyzw":
        return values[:, [3, 0, 1, 2]]
    if conv == "quat_wxyz":
        return values
    if conv == "quat_ros":
        q = values[:, [3, 0, 1, 2]]
        return _quat_mul(
            _quat_mul(np.repeat(_Q_NED_ENU, len(q), 0), q), np.repeat(_Q_FLU_FRD, len(q), 0)
        )
    if conv == "euler_zyx":
        r, p, y = values[:, 0] / 2, values[:, 1] / 2, values[:, 2] / 2
        cr, sr, cp, sp, cy, sy = np.cos(r), np.sin(r), np.cos(p), np.sin(p), np.cos(y), np.sin(y)
        return np.column_stack(
            [
                cr * cp * cy + sr * sp * sy,
                sr * cp * cy - cr * sp * sy,
                cr * sp * cy + sr * cp * sy,
                cr * cp * sy - sr * sp * cy,
            ]
        )
    raise ValueError(conv)


def _candidates(src: Source, topics: dict[str, Topic]) -> Iterable[Topic]:
    """Topics a source may read: the exact name, else a glob match (``IMU*``), else by type."""
    if src.topic is not None:
        if src.topic in topics:
            yield topics[src.topic]
        elif any(c in src.topic for c in "*?"):
            for name in sorted(topics):
                if fnmatch.fnmatchcase(name, src.topic):
                    yield topics[name]
    else:
        for name in sorted(topics):
            if topics[name].type == src.type:
                yield topics[name]


def through_vehicle(
    values: FloatArray, present: list[bool], src: Source, vehicle: Vehicle | None
) -> FloatArray | None:
    """The ``through`` step of a source: output columns -> thrust (N) or servo angle (rad).

    Args:
        values: (n, k) output columns as listed by the source.
        present: Which of the k columns the topic has.
        src: The source (its ``through`` and ``unit``).
        vehicle: The vehicle whose curves convert the outputs.

    Returns:
        (n, N thrusters) or (n, S servos) values; None when the vehicle is missing, has no such
        actuators, a curve has another unit, or an output column is absent.
    """
    if vehicle is None:
        return None
    thrust = src.through == "thrust_curve"
    items: tuple[Any, ...] = vehicle.thrusters if thrust else vehicle.servos
    if not items:
        return None
    cols = []
    for i, item in enumerate(items):
        k = i if item.output is None else item.output
        if k >= len(present) or not present[k]:
            return None
        unit = item.curve.unit if thrust else item.unit
        if unit != src.unit:
            return None
        cols.append(item.curve.thrust(values[:, k]) if thrust else item.angle(values[:, k]))
    return np.column_stack(cols)


def _columns(
    topic: Topic, src: Source, mask: npt.NDArray[np.bool_] | None, present: list[bool]
) -> FloatArray:
    """(rows, fields) float64 of the source's fields times its scale plus its offset, written
    in place (a scale of 1 is skipped: the same numbers; the offset is always added, which
    turns -0.0 into 0.0 as ``x * scale + offset`` does); a field the topic lacks is NaN."""
    n = len(topic) if mask is None else int(np.count_nonzero(mask))
    vals = np.empty((n, len(src.fields)))
    scale = np.asarray(src.scale, dtype=np.float64)
    scaled = bool(np.any(scale != 1.0))
    if scaled:
        scale = np.broadcast_to(scale, (len(src.fields),))
    offset = np.broadcast_to(np.asarray(src.offset, dtype=np.float64), (len(src.fields),))
    for j, (f, ok) in enumerate(zip(src.fields, present, strict=True)):
        out = vals[:, j]
        if not ok:
            out[:] = np.nan
        else:
            col = np.asarray(topic.columns[f], dtype=np.float64)
            out[:] = col if mask is None else col[mask]
        # one column at a time while it is in cache: the same operations as on the whole
        if scaled:
            out *= scale[j]
        out += offset[j]
    return vals


def resolve_source(
    src: Source,
    name: str,
    topics: dict[str, Topic],
    notes: list[str] | None = None,
    vehicle: Vehicle | None = None,
) -> Signal | None:
    """Build signal ``name`` from ``src`` if the log has what it names, else None.

    Quaternion signals drop samples that are not unit quaternions (``QUAT_NORM_TOL``); a topic
    with none left is passed over. Either way one sentence goes to ``notes``. A source with a
    ``through`` step needs ``vehicle`` (:func:`through_vehicle`).
    """
    if src.through != "none" and vehicle is None:
        return None
    for topic in _candidates(src, topics):
        if src.frame_id is not None and topic.frame_id != src.frame_id:
            continue
        present = [f in topic.columns for f in src.fields]
        if src.through != "none":
            if not any(present):
                continue
        elif not all(present):
            continue
        if not all(k in topic.columns for k, _ in src.where):
            continue
        mask: npt.NDArray[np.bool_] | None = None  # None: every row
        if src.where:
            mask = np.ones(len(topic), dtype=bool)
            for k, v in src.where:
                mask &= np.asarray(topic.columns[k]) == v
            if not mask.any():
                continue
            if mask.all():
                mask = None
        elif len(topic) == 0:
            continue
        vals = _columns(topic, src, mask, present)
        vals = convert_values(vals, src.convert)
        if src.through != "none":
            converted = through_vehicle(vals, present, src, vehicle)
            if converted is None:
                continue
            vals = converted
        t = np.asarray(topic.time_ns) if mask is None else np.asarray(topic.time_ns)[mask]
        rejected = 0
        if name in QUATERNION_SIGNALS and vals.shape[1] == 4:
            good = unit_quaternions(vals)
            rejected = int(len(good) - np.count_nonzero(good))
            if rejected:
                if notes is not None:
                    notes.append(
                        f"{name} from {topic.name}: {rejected} of {len(good)} quaternion(s) are "
                        f"not unit (norm off by more than {QUAT_NORM_TOL:g}, e.g. all zero); "
                        "dropped"
                    )
                if rejected == len(good):
                    continue
                t, vals = t[good], vals[good]
        return Signal(name, t, np.ascontiguousarray(vals), topic.name, src.describe(), rejected)
    return None


def resolve(
    mapping: Mapping,
    name: str,
    topics: dict[str, Topic],
    notes: list[str] | None = None,
    vehicle: Vehicle | None = None,
) -> tuple[Signal | None, list[str]]:
    """The first source of ``name`` in ``mapping`` that the topics satisfy.

    Args:
        mapping: Sources in order.
        name: Canonical signal.
        topics: The log's topics.
        notes: Receives one sentence per source whose samples were dropped (bad quaternions).
        vehicle: The vehicle whose curves the ``through`` sources use.

    Returns:
        (the signal or None, descriptions of the sources tried).
    """
    tried: list[str] = []
    for src in mapping.signals.get(name, []):
        sig = resolve_source(src, name, topics, notes, vehicle)
        if sig is not None:
            return sig, tried
        tried.append(src.describe())
    return None, tried

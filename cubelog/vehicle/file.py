"""Vehicle files: a TOML description of any multirotor, and the named vehicles.

A vehicle file gives every field of :class:`cubelog.vehicle.description.Vehicle` (see
``docs/vehicle.md`` for the keys and a worked example). It may start from a named vehicle with
``base = "quad-x"`` and override any field; ``[thruster_defaults]`` (and ``[servo_defaults]``)
apply to every thruster (servo) before its own ``[[thrusters]]`` entry. With a base, a
``[[thrusters]]`` array of the base's length overrides the base's thrusters one by one (give
only what differs); an array of another length replaces them (then each entry needs a
``position``).

Named vehicles (:data:`NAMED`): ``cube`` (the paper's vehicle, the default) and the frames of
:data:`cubelog.vehicle.frames.FRAMES`. :func:`resolve_vehicle` takes a file path or a name (the
``--vehicle`` option); :func:`vehicle_for_log` picks the vehicle a replay uses.
"""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path
from typing import Any

from cubelog.errors import ConfigError
from cubelog.model.params import VehicleParams, parse_toml, read_toml_text
from cubelog.vehicle.description import Servo, ThrustCurve, Thruster, Vehicle, cube
from cubelog.vehicle.frames import FRAMES, standard

NAMED = ("cube", *FRAMES)
"""Vehicle names ``--vehicle`` accepts besides a file."""

LOG_METADATA_KEY = "cubelog.vehicle_description"
"""The log metadata record holding a vehicle file's TOML (``{"toml": ...}``), written by the
simulator for a vehicle other than the cube."""

_CURVE_UNITS = ("newton", "normalized", "pwm")
_SERVO_UNITS = ("rad", "normalized", "pwm")
_TOP_KEYS = (
    "name",
    "base",
    "mass",
    "inertia",
    "structure",
    "thrusters",
    "servos",
    "thruster_defaults",
    "servo_defaults",
    "arm_length",
)


def named_vehicle(name: str, vehicle: VehicleParams | None = None) -> Vehicle:
    """A named vehicle: ``cube`` or a frame of :data:`FRAMES` (quad-x with its defaults).

    Args:
        name: One of :data:`NAMED`.
        vehicle: The cube's hardware parameters (only for ``cube``).

    Raises:
        ConfigError: For an unknown name.
    """
    if name == "cube":
        return cube(vehicle)
    if name in FRAMES:
        return standard_vehicle(name)
    raise ConfigError(
        "--vehicle",
        f"unknown vehicle {name!r}: expected a vehicle file or one of {', '.join(NAMED)}",
    )


STANDARD_MASS = 1.5
"""Mass of the named standard frames, kg (a 500-size quadrotor; give your own in a file)."""
STANDARD_INERTIA = (0.02, 0.02, 0.04)
"""Diagonal inertia of the named standard frames, kg m^2."""
STANDARD_THRUST_MAX = 10.0
"""Largest thrust of each rotor of the named standard frames, N."""


def standard_vehicle(name: str, arm_length: float = 0.25) -> Vehicle:
    """A frame of :data:`FRAMES` with the documented mass, inertia and rotor lag.

    Thrust commands are newtons (the canonical log schema), rotor lag 20 ms, km 0.016 m.
    """
    v = standard(
        name,
        arm_length,
        mass=STANDARD_MASS,
        inertia=STANDARD_INERTIA,
        tau=0.02,
        curve=ThrustCurve(max_thrust=STANDARD_THRUST_MAX),
    )
    sources = {"*": f"named vehicle {name} (cubelog/vehicle/file.py defaults)"}
    return dataclasses.replace(v, sources=sources)


def _num(source: str, key: str, v: Any) -> float:
    if isinstance(v, bool) or not isinstance(v, int | float):
        raise ConfigError(source, f"expected a number, got {v!r}", key)
    return float(v)


def _vec3(source: str, key: str, v: Any) -> tuple[float, float, float]:
    if not isinstance(v, list) or len(v) != 3:
        raise ConfigError(source, f"expected a list of three numbers, got {v!r}", key)
    x, y, z = (_num(source, key, a) for a in v)
    return x, y, z


def _unit_vec3(source: str, key: str, v: Any) -> tuple[float, float, float]:
    x, y, z = _vec3(source, key, v)
    n = math.sqrt(x * x + y * y + z * z)
    if not n > 0:
        raise ConfigError(source, "expected a non-zero direction", key)
    return x / n, y / n, z / n


def _check_keys(source: str, prefix: str, table: dict[str, Any], known: tuple[str, ...]) -> None:
    for k in table:
        if k not in known:
            raise ConfigError(
                source, f"unknown key {k!r} (known: {', '.join(known)})", f"{prefix}{k}"
            )


def _table(source: str, key: str, v: Any) -> dict[str, Any]:
    if not isinstance(v, dict):
        raise ConfigError(source, f"expected a table, got {v!r}", key)
    return v


def parse_curve(source: str, key: str, table: dict[str, Any], base: ThrustCurve) -> ThrustCurve:
    """A thrust curve from a TOML table over ``base``.

    Raises:
        ConfigError: For an unknown key or a bad value.
    """
    known = tuple(f.name for f in dataclasses.fields(ThrustCurve))
    _check_keys(source, key + ".", table, known)
    changes: dict[str, Any] = {}
    for k, v in table.items():
        if k == "unit":
            if v not in _CURVE_UNITS:
                raise ConfigError(
                    source, f"expected one of {', '.join(_CURVE_UNITS)}, got {v!r}", f"{key}.unit"
                )
            changes[k] = v
        else:
            changes[k] = _num(source, f"{key}.{k}", v)
    c = dataclasses.replace(base, **changes)
    if c.unit != "newton":
        if not c.cmd_max != c.cmd_min:
            raise ConfigError(source, "cmd_max must differ from cmd_min", f"{key}.cmd_max")
        if not c.spin_max > c.spin_min:
            raise ConfigError(source, "spin_max must be above spin_min", f"{key}.spin_max")
    if not 0.0 <= c.expo <= 1.0:
        raise ConfigError(source, f"expo must be within [0, 1], got {c.expo}", f"{key}.expo")
    if c.max_thrust <= 0.0:
        raise ConfigError(
            source, "max_thrust must be positive (or nan: unknown)", f"{key}.max_thrust"
        )
    return c


def _parse_servo(source: str, key: str, table: dict[str, Any], base: Servo) -> Servo:
    known = tuple(f.name for f in dataclasses.fields(Servo))
    _check_keys(source, key + ".", table, known)
    changes: dict[str, Any] = {}
    for k, v in table.items():
        if k == "name":
            changes[k] = str(v)
        elif k == "output":
            changes[k] = _output(source, f"{key}.{k}", v)
        elif k == "unit":
            if v not in _SERVO_UNITS:
                raise ConfigError(
                    source, f"expected one of {', '.join(_SERVO_UNITS)}, got {v!r}", f"{key}.unit"
                )
            changes[k] = v
        else:
            changes[k] = _num(source, f"{key}.{k}", v)
    s = dataclasses.replace(base, **changes)
    if s.unit != "rad" and not s.cmd_max != s.cmd_min:
        raise ConfigError(source, "cmd_max must differ from cmd_min", f"{key}.cmd_max")
    return s


def _parse_thruster(
    source: str, key: str, table: dict[str, Any], base: Thruster, n_servos: int
) -> Thruster:
    known = tuple(f.name for f in dataclasses.fields(Thruster))
    _check_keys(source, key + ".", table, known)
    changes: dict[str, Any] = {}
    for k, v in table.items():
        kk = f"{key}.{k}"
        if k == "name":
            changes[k] = str(v)
        elif k == "position":
            changes[k] = _vec3(source, kk, v)
        elif k in ("axis", "tilt_axis"):
            changes[k] = _unit_vec3(source, kk, v)
        elif k == "spin":
            s = _num(source, kk, v)
            if s not in (1.0, -1.0):
                raise ConfigError(source, f"expected 1 or -1, got {v!r}", kk)
            changes[k] = s
        elif k == "servo":
            if isinstance(v, bool) or not isinstance(v, int) or not 0 <= v < n_servos:
                raise ConfigError(
                    source,
                    f"expected the index of a [[servos]] entry (0 to {n_servos - 1}), got {v!r}"
                    if n_servos
                    else f"no [[servos]] are given, so no thruster can name servo {v!r}",
                    kk,
                )
            changes[k] = v
        elif k == "curve":
            changes[k] = parse_curve(source, kk, _table(source, kk, v), base.curve)
        elif k == "output":
            changes[k] = _output(source, kk, v)
        else:
            changes[k] = _num(source, kk, v)
    t = dataclasses.replace(base, **changes)
    if (t.servo is None) != (t.tilt_axis is None):
        raise ConfigError(
            source, "a tilting thruster needs both servo and tilt_axis", f"{key}.tilt_axis"
        )
    if t.km < 0:
        raise ConfigError(source, "km must not be negative (spin gives the sign)", f"{key}.km")
    return t


def _output(source: str, key: str, v: Any) -> int:
    """An output column index (``output = 4``: the log's fifth actuator output drives it)."""
    if isinstance(v, bool) or not isinstance(v, int) or v < 0:
        raise ConfigError(source, f"expected a column index (0, 1, ...), got {v!r}", key)
    return v


def _inertia(source: str, v: Any) -> tuple[tuple[float, float, float], ...]:
    if isinstance(v, list) and len(v) == 3 and all(isinstance(r, list) for r in v):
        rows = tuple(_vec3(source, f"inertia[{i}]", r) for i, r in enumerate(v))
    else:
        jx, jy, jz = _vec3(source, "inertia", v)
        rows = ((jx, 0.0, 0.0), (0.0, jy, 0.0), (0.0, 0.0, jz))
    for i in range(3):
        for j in range(3):
            if rows[i][j] != rows[j][i] and not (math.isnan(rows[i][j]) and math.isnan(rows[j][i])):
                raise ConfigError(source, "the inertia matrix must be symmetric", "inertia")
    return rows


def parse_vehicle(table: dict[str, Any], source: str, base: Vehicle | None = None) -> Vehicle:
    """A vehicle from a parsed TOML table (see the module docstring).

    Args:
        table: The parsed TOML.
        source: The file name, for messages.
        base: The vehicle to start from (default: ``base = NAME`` in the table, else none).

    Raises:
        ConfigError: Naming the file, the key and what was expected.
    """
    _check_keys(source, "", table, _TOP_KEYS)
    if "base" in table:
        b = table["base"]
        if b not in NAMED:
            raise ConfigError(source, f"expected one of {', '.join(NAMED)}, got {b!r}", "base")
        if "arm_length" in table and b in FRAMES:
            arm = _num(source, "arm_length", table["arm_length"])
            base = standard_vehicle(b, arm)
        else:
            base = named_vehicle(b)
    elif "arm_length" in table:
        raise ConfigError(source, "arm_length needs base = a standard frame", "arm_length")
    servo_base = Servo("servo")
    sdef = table.get("servo_defaults", {})
    if sdef:
        servo_base = _parse_servo(
            source, "servo_defaults", _table(source, "servo_defaults", sdef), servo_base
        )
    servos: tuple[Servo, ...] = () if base is None else base.servos
    if "servos" in table:
        raw = table["servos"]
        if not isinstance(raw, list) or not all(isinstance(s, dict) for s in raw):
            raise ConfigError(source, "expected an array of tables [[servos]]", "servos")
        same = len(raw) == len(servos)
        servos = tuple(
            _parse_servo(
                source,
                f"servos[{i}]",
                s,
                servos[i] if same else dataclasses.replace(servo_base, name=str(i + 1)),
            )
            for i, s in enumerate(raw)
        )
    elif sdef:
        servos = tuple(_parse_servo(source, "servo_defaults", sdef, s) for s in servos)
    n_servos = len(servos)
    tdef_raw = table.get("thruster_defaults", {})
    tdef = _table(source, "thruster_defaults", tdef_raw)
    if "position" in tdef or "name" in tdef:
        raise ConfigError(
            source, "position and name are per thruster, not defaults", "thruster_defaults"
        )
    thrusters: tuple[Thruster, ...] = () if base is None else base.thrusters
    if tdef:
        thrusters = tuple(
            _parse_thruster(source, "thruster_defaults", tdef, t, n_servos) for t in thrusters
        )
    if "thrusters" in table:
        raw = table["thrusters"]
        if not isinstance(raw, list) or not all(isinstance(t, dict) for t in raw) or not raw:
            raise ConfigError(source, "expected an array of tables [[thrusters]]", "thrusters")
        same = len(raw) == len(thrusters)
        new = []
        for i, t in enumerate(raw):
            key = f"thrusters[{i}]"
            if same:
                new.append(_parse_thruster(source, key, t, thrusters[i], n_servos))
                continue
            if "position" not in t:
                raise ConfigError(source, "a new thruster needs a position", key + ".position")
            start = Thruster(name=str(i + 1), position=(0.0, 0.0, 0.0))
            if tdef:
                start = _parse_thruster(source, "thruster_defaults", tdef, start, n_servos)
            new.append(_parse_thruster(source, key, t, start, n_servos))
        thrusters = tuple(new)
    if not thrusters:
        raise ConfigError(source, "a vehicle needs [[thrusters]] (or base = NAME)", "thrusters")
    for i, t in enumerate(thrusters):
        if t.servo is not None and t.servo >= n_servos:
            raise ConfigError(
                source,
                f"servo {t.servo} does not exist ({n_servos} servos)",
                f"thrusters[{i}].servo",
            )
    name = str(table.get("name", base.name if base is not None else Path(source).stem))
    mass = base.mass if base is not None else math.nan
    if "mass" in table:
        mass = _num(source, "mass", table["mass"])
        if mass <= 0:
            raise ConfigError(
                source, f"mass must be positive (or nan: unknown), got {mass}", "mass"
            )
    inertia = base.inertia if base is not None else Vehicle(name, thrusters).inertia
    if "inertia" in table:
        inertia = _inertia(source, table["inertia"])  # type: ignore[assignment]
    structure = "generic" if base is None else base.structure
    if "structure" in table:
        st = table["structure"]
        if st not in ("cube", "generic"):
            raise ConfigError(source, f"expected cube or generic, got {st!r}", "structure")
        structure = st
    if structure == "cube" and not _is_cube_layout(thrusters, servos):
        raise ConfigError(
            source,
            "structure = cube needs the paper's layout: four thrusters, 1 and 3 tilted by "
            "servo 0 about x, 2 and 4 by servo 1 about y (set structure = generic)",
            "structure",
        )
    sources = {} if base is None else dict(base.sources)
    changed = [k for k in table if k not in ("base", "name")]
    if changed:
        sources["file"] = f"{source} ({', '.join(changed)})"
    return Vehicle(
        name=name,
        thrusters=thrusters,
        servos=servos,
        mass=mass,
        inertia=inertia,
        structure=structure,
        sources=sources,
    )


def _is_cube_layout(thrusters: tuple[Thruster, ...], servos: tuple[Servo, ...]) -> bool:
    """Whether the thrusters have the paper's structure (Eq. 6): what the cube kernels assume."""
    ref = cube()
    if len(thrusters) != 4 or len(servos) != 2:
        return False
    for t, r in zip(thrusters, ref.thrusters, strict=True):
        if t.servo != r.servo or t.tilt_axis != r.tilt_axis or t.axis != r.axis:
            return False
        if t.spin != r.spin or t.curve.unit != "newton":
            return False
    return True


def load_vehicle(path: str | Path) -> Vehicle:
    """Load a vehicle TOML file.

    Raises:
        ConfigError: For a missing or malformed file, an unknown key or a bad value.
    """
    return parse_vehicle(parse_toml(read_toml_text(path), str(path)), str(path))


def _toml_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return repr(v)
    if isinstance(v, float):
        return repr(float(v))
    if isinstance(v, str):
        return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(v, list | tuple):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    if isinstance(v, dict):
        return "{ " + ", ".join(f"{k} = {_toml_value(x)}" for k, x in v.items()) + " }"
    raise TypeError(f"cannot write {type(v).__name__} to TOML")


def dumps_vehicle(vehicle: Vehicle) -> str:
    """A vehicle as vehicle-file TOML (every field written; :func:`parse_vehicle` reads it back
    equal)."""
    lines = [
        f"name = {_toml_value(vehicle.name)}",
        f"structure = {_toml_value(vehicle.structure)}",
        f"mass = {_toml_value(float(vehicle.mass))}",
        f"inertia = {_toml_value([list(r) for r in vehicle.inertia])}",
        "",
    ]
    for s in vehicle.servos:
        lines.append("[[servos]]")
        for f in dataclasses.fields(Servo):
            if getattr(s, f.name) is not None:
                lines.append(f"{f.name} = {_toml_value(getattr(s, f.name))}")
        lines.append("")
    for t in vehicle.thrusters:
        lines.append("[[thrusters]]")
        for f in dataclasses.fields(Thruster):
            v = getattr(t, f.name)
            if v is None:
                continue
            if f.name == "curve":
                v = dataclasses.asdict(v)
            lines.append(f"{f.name} = {_toml_value(v)}")
        lines.append("")
    return "\n".join(lines).rstrip() + "\n"


def dump_vehicle(vehicle: Vehicle, path: str | Path) -> None:
    """Write :func:`dumps_vehicle` to ``path``."""
    Path(path).write_text(dumps_vehicle(vehicle), encoding="utf-8")


def resolve_vehicle(spec: str | Path, vehicle: VehicleParams | None = None) -> Vehicle:
    """The vehicle ``--vehicle`` names: a name of :data:`NAMED` or a vehicle file.

    Args:
        spec: A name or a path.
        vehicle: The cube's hardware parameters (for ``cube``).

    Raises:
        ConfigError: For an unknown name, or a bad file.
    """
    s = str(spec)
    if s in NAMED:
        return named_vehicle(s, vehicle)
    if Path(s).exists() or s.endswith(".toml"):
        return load_vehicle(s)
    return named_vehicle(s)


def vehicle_from_log(log: Any) -> Vehicle | None:
    """The vehicle a log describes, or None (then the paper's cube is assumed).

    Order: the vehicle description the log carries (:data:`LOG_METADATA_KEY`, written by the
    simulator); else the vehicle built from its autopilot's parameters (PX4 ``CA_*``,
    ArduPilot ``FRAME_*``/``MOT_*``, :mod:`cubelog.vehicle.fromlog`).

    Raises:
        ConfigError: For a bad description in the log, or an autopilot log whose parameters
            describe no multirotor (a fixed wing, a rover): one line saying why no CoM estimate
            is possible.
    """
    rec = getattr(getattr(log, "meta", None), "metadata", {}).get(LOG_METADATA_KEY)
    if rec and "toml" in rec:
        src = f"{getattr(log, 'path', 'log')} metadata {LOG_METADATA_KEY}"
        return parse_vehicle(parse_toml(rec["toml"], src), src)
    lv = getattr(log, "log_vehicle", None)
    if lv is not None and lv.autopilot in AUTOPILOTS:
        if lv.vehicle is None:
            raise ConfigError(getattr(log, "path", "log"), lv.reason)
        return lv.vehicle  # type: ignore[no-any-return]
    return None


AUTOPILOTS = ("px4", "ardupilot")
"""Autopilots whose parameters describe the vehicle (:mod:`cubelog.vehicle.fromlog`)."""


def replay_vehicle(log: Any, spec: str | Path | None = None) -> Vehicle | None:
    """The vehicle a replay passes on: ``spec`` (``--vehicle``) when given, else the log's own
    description; None for the paper's cube (``--vehicle cube`` or nothing), so that the cube
    keeps its exact path with the log's onboard hardware parameters.

    Raises:
        ConfigError: For a bad ``spec`` or a bad description in the log.
    """
    if spec is None:
        return vehicle_from_log(log)
    if str(spec) == "cube":
        return None
    return resolve_vehicle(spec)


def vehicle_for_log(
    log: Any, spec: str | Path | None = None, vehicle: VehicleParams | None = None
) -> Vehicle:
    """The vehicle a replay of ``log`` uses.

    Order: ``spec`` (``--vehicle``) when given; else the vehicle description the log carries
    (:data:`LOG_METADATA_KEY`, written by the simulator); else the cube with ``vehicle``'s
    hardware parameters (the log's onboard parameters or Table 1). The autopilot presets can
    place the vehicle they build from a log's parameters in the same metadata record.

    Args:
        log: A :class:`cubelog.log.flightlog.FlightLog` (anything with ``meta.metadata``).
        spec: A vehicle name or file, or None.
        vehicle: The cube's hardware parameters.

    Raises:
        ConfigError: For a bad ``spec`` or a bad description in the log.
    """
    if spec is not None:
        return resolve_vehicle(spec, vehicle)
    own = vehicle_from_log(log)
    return own if own is not None else cube(vehicle)


def check_vehicle_spec(spec: str | Path) -> None:
    """Fail early on a bad ``--vehicle`` (an unknown name, a bad file).

    Raises:
        ConfigError: Naming the file, the key and what was expected.
    """
    resolve_vehicle(spec)


def vehicle_summary(vehicle: Vehicle) -> dict[str, Any]:
    """The vehicle as ``cubelog info`` shows it (JSON friendly), with where each number came
    from."""
    axis = vehicle.common_axis()

    def fin(v: float) -> float | None:
        return float(v) if math.isfinite(v) else None

    return {
        "name": vehicle.name,
        "structure": vehicle.structure,
        "mass_kg": fin(vehicle.mass),
        "inertia_diag_kg_m2": [fin(vehicle.inertia[i][i]) for i in range(3)],
        "thrust_scale_known": vehicle.thrust_scale_known,
        "common_thrust_axis": None if axis is None else [float(a) for a in axis],
        "thrusters": [
            {
                "name": t.name,
                "position_m": list(t.position),
                "axis": list(t.axis),
                "km_m": t.km,
                "spin": t.spin,
                "servo": t.servo,
                "tilt_axis": None if t.tilt_axis is None else list(t.tilt_axis),
                "curve": t.curve.unit,
                "max_thrust_n": fin(t.curve.max_thrust),
            }
            for t in vehicle.thrusters
        ],
        "servos": [
            {"name": s.name, "unit": s.unit, "angle_range_rad": [s.angle_min, s.angle_max]}
            for s in vehicle.servos
        ],
        "sources": dict(vehicle.sources),
    }


def vehicle_lines(vehicle: Vehicle) -> list[str]:
    """:func:`vehicle_summary` as text lines."""
    d = vehicle_summary(vehicle)
    mass = "unknown" if d["mass_kg"] is None else f"{d['mass_kg']:g} kg"
    inertia = ", ".join("?" if v is None else f"{v:g}" for v in d["inertia_diag_kg_m2"])
    lines = [
        f"vehicle {d['name']} ({d['structure']}): {len(d['thrusters'])} thrusters, "
        f"{len(d['servos'])} servos, mass {mass}, inertia diag [{inertia}] kg m^2, thrust "
        + ("in N" if d["thrust_scale_known"] else "scale unknown (ratios only)")
    ]
    for t in d["thrusters"]:
        pos = ", ".join(f"{v:+.4f}" for v in t["position_m"])
        tilt = "" if t["servo"] is None else f", tilted by servo {t['servo']}"
        lines.append(
            f"  thruster {t['name']}: at [{pos}] m, spin {t['spin']:+g}, km {t['km_m']:g} m, "
            f"curve {t['curve']}{tilt}"
        )
    for key, src in d["sources"].items():
        lines.append(f"  source {key}: {src}")
    return lines

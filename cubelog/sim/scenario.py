"""Scenarios: what to fly. Built-in ``hover-com`` (Experiment 1) and ``transport`` (Experiment 2),
and TOML scenario files for everything else (see ``docs/scenario-example.toml``).

A scenario file may start from a built-in with ``base = "transport"`` and override any field; its
``[vehicle]``, ``[esc]``, ``[controller]`` and ``[sensors]`` tables override model parameters;
its ``[plant_errors]`` table makes the true plant differ from that model
(:class:`cubelog.model.params.PlantErrors`).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from itertools import pairwise
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from cubelog.errors import ConfigError
from cubelog.model.params import (
    Params,
    PlantErrors,
    dumps_toml,
    parse_toml,
    read_toml_text,
    to_dict,
    update_dataclass,
)

Vec3 = tuple[float, float, float]


@dataclass(frozen=True)
class Waypoint:
    """Reach ``position`` (world NED, m) with ``yaw`` (rad) at ``time`` (s), minimum jerk."""

    time: float
    position: Vec3
    yaw: float = 0.0


@dataclass(frozen=True)
class Payload:
    """A point-mass payload: mass (kg) and position in the body frame (m)."""

    mass: float = 0.0
    position: Vec3 = (0.0, 0.0, 0.0)


@dataclass(frozen=True)
class Rates:
    """Rates in Hz. Every rate must divide ``control`` (the onboard loop and IMU rate)."""

    control: int = 1000
    physics_substeps: int = 1
    attitude: int = 250
    mocap: int = 100
    servo: int = 200
    setpoint: int = 50
    truth: int = 10


@dataclass(frozen=True)
class Scenario:
    """One simulated flight.

    Attributes:
        name: Scenario name, written into the log.
        duration: Flight time, s.
        seed: Seed of every random draw (sensor noise).
        esc: Whether the onboard ESC estimator runs ("on") or the nominal CoM is flown ("off").
        esc_start, esc_stop: Dithering and estimation window, s (stop None: until the end).
        translation_start: Start of the translation phase, s (None: a hover scenario). The
            summary's max roll/pitch is taken over [translation_start, end], else after 10 s.
        payload: The payload.
        waypoints: Position setpoints; held after the last one.
        rates: Sensor and loop rates.
        start_time_ns: Absolute time of t = 0 in the log (ns since the Unix epoch).
        crash_angle: Roll or pitch beyond which the flight counts as crashed, rad.
        ground_z: World z of the ground (NED, m); reaching it is a crash.
        imu_time_offset: The IMU's timestamps in the log are late by this much (s) against the
            actuator streams, as with an unsynchronised IMU (the onboard loop is unaffected).
        params: Model parameters (what the controller, the onboard ESC and the log's
            ``cubelog.vehicle`` record assume).
        plant_errors: How the true plant differs from ``params`` (default: not at all).
    """

    name: str = "custom"
    duration: float = 60.0
    seed: int = 0
    esc: str = "on"
    esc_start: float = 5.0
    esc_stop: float | None = None
    translation_start: float | None = None
    payload: Payload = field(default_factory=Payload)
    waypoints: tuple[Waypoint, ...] = (Waypoint(0.0, (0.0, 0.0, -1.5)),)
    rates: Rates = field(default_factory=Rates)
    start_time_ns: int = 1_700_000_000_000_000_000
    crash_angle: float = 0.8
    ground_z: float = 0.0
    imu_time_offset: float = 0.0
    params: Params = field(default_factory=Params)
    plant_errors: PlantErrors = field(default_factory=PlantErrors)

    def validate(self, source: str = "<scenario>") -> None:
        """Check values that the types cannot.

        Raises:
            ConfigError: With the key and what was expected.
        """
        if not self.duration > 0:
            raise ConfigError(source, f"duration must be positive, got {self.duration}", "duration")
        if self.esc not in ("on", "off"):
            raise ConfigError(source, f"esc must be 'on' or 'off', got {self.esc!r}", "esc")
        if self.payload.mass < 0:
            raise ConfigError(source, "payload mass must not be negative", "payload.mass")
        r = self.rates
        if r.control <= 0 or r.physics_substeps <= 0:
            raise ConfigError(source, "rates must be positive", "rates")
        for key in ("attitude", "mocap", "servo", "setpoint", "truth"):
            v = getattr(r, key)
            if v <= 0 or r.control % v:
                raise ConfigError(
                    source,
                    f"rate {v} Hz must be positive and divide the control rate {r.control} Hz",
                    f"rates.{key}",
                )
        if r.control * r.physics_substeps < 1000:
            raise ConfigError(source, "physics must run at >= 1 kHz", "rates.physics_substeps")
        if not self.waypoints:
            raise ConfigError(source, "at least one waypoint is needed", "waypoints")
        times = [w.time for w in self.waypoints]
        if any(b <= a for a, b in pairwise(times)):
            raise ConfigError(source, "waypoint times must increase", "waypoints")
        if self.params.vehicle.mass <= 0 or self.params.vehicle.bare_mass <= 0:
            raise ConfigError(source, "masses must be positive", "vehicle.mass")
        # The compiled loop divides by these (with numpy's error model: a zero would give inf).
        p = self.params
        for key, value in (
            ("vehicle.rotor_tau", p.vehicle.rotor_tau),
            ("vehicle.servo_tau", p.vehicle.servo_tau),
            ("sensors.servo_quantum", p.sensors.servo_quantum),
        ):
            if not value > 0:
                raise ConfigError(source, f"{key} must be positive, got {value}", key)
        if not p.controller.max_tilt_cmd >= 0:
            raise ConfigError(
                source, "controller.max_tilt_cmd must not be negative", "controller.max_tilt_cmd"
            )
        self.plant_errors.validate(source)
        if not np.all(np.linalg.eigvalsh(true_bare_inertia(self)) > 0):
            raise ConfigError(
                source,
                "the true inertia (vehicle.inertia scaled, with the products) is not positive "
                "definite",
                "plant_errors.inertia_products",
            )

    @property
    def n_steps(self) -> int:
        """Number of control steps."""
        return round(self.duration * self.rates.control)

    def to_dict(self) -> dict[str, Any]:
        """The scenario as nested dicts (TOML/JSON friendly)."""
        d = to_dict(self)
        d["waypoints"] = [to_dict(w) for w in self.waypoints]
        if d["esc_stop"] is None:
            del d["esc_stop"]
        if d["translation_start"] is None:
            del d["translation_start"]
        if self.plant_errors.neutral:
            del d["plant_errors"]  # a nominal plant writes the same file as before the key
        return d

    def to_toml(self) -> str:
        """The scenario as TOML text (waypoints as an array of tables)."""
        d = self.to_dict()
        waypoints = d.pop("waypoints")
        text = dumps_toml(d)
        for w in waypoints:
            text += "\n[[waypoints]]\n" + dumps_toml(w)
        return text


def true_bare_inertia(scenario: Scenario) -> npt.NDArray[np.float64]:
    """The bare vehicle's true inertia tensor about its CoM, kg m^2 (model x plant errors)."""
    e = scenario.plant_errors
    diag = np.array(scenario.params.vehicle.inertia, float) * np.array(e.inertia_scale, float)
    j = np.diag(diag)
    jxy, jxz, jyz = e.inertia_products
    j[0, 1] = j[1, 0] = jxy
    j[0, 2] = j[2, 0] = jxz
    j[1, 2] = j[2, 1] = jyz
    return j


HOVER_HOLD = (Waypoint(0.0, (0.0, 0.0, -1.5)),)

# Experiment 2's unknown payload (assumed): 0.5 kg high on the top surface, off-centre.
TRANSPORT_PAYLOAD = Payload(0.5, (-0.05, 0.10, -0.15))


def _shuttle(
    t0: float, y: float = 3.0, move: float = 5.0, hold: float = 4.0, n: int = 2
) -> tuple[Waypoint, ...]:
    pts = [Waypoint(0.0, (0.0, 0.0, -1.5)), Waypoint(t0, (0.0, 0.0, -1.5))]
    t = t0
    for _ in range(n):
        t += move
        pts.append(Waypoint(t, (0.0, y, -1.5)))
        t += hold
        pts.append(Waypoint(t, (0.0, y, -1.5)))
        t += move
        pts.append(Waypoint(t, (0.0, 0.0, -1.5)))
        t += hold
        pts.append(Waypoint(t, (0.0, 0.0, -1.5)))
    return tuple(pts)


def builtin(name: str, esc: str = "on") -> Scenario:
    """A built-in scenario.

    Raises:
        ConfigError: For an unknown name.
    """
    if name == "hover-com":
        return Scenario(
            name="hover-com",
            duration=150.0,
            esc=esc,
            esc_start=5.0,
            payload=Payload(0.2, (0.184, 0.0, -0.121)),
            waypoints=HOVER_HOLD,
        )
    if name == "transport":
        if esc == "on":
            est_end = 150.0
            return Scenario(
                name="transport",
                duration=est_end + 47.0,
                esc="on",
                esc_start=5.0,
                esc_stop=est_end,
                translation_start=est_end + 2.0,
                payload=TRANSPORT_PAYLOAD,
                waypoints=_shuttle(est_end + 2.0),
            )
        return Scenario(
            name="transport",
            duration=60.0,
            esc="off",
            translation_start=15.0,
            payload=TRANSPORT_PAYLOAD,
            waypoints=_shuttle(15.0),
        )
    raise ConfigError(
        "<command line>", f"unknown scenario {name!r}, expected hover-com or transport"
    )


BUILTINS = ("hover-com", "transport")


def _scenario_from_table(base: Scenario, table: dict[str, Any], source: str) -> Scenario:
    table = dict(table)
    table.pop("base", None)
    changes: dict[str, Any] = {}
    params = base.params
    for section in ("vehicle", "esc_params", "controller", "sensors"):
        key = "esc" if section == "esc_params" else section
        sub = table.pop(section, None)
        if sub is not None:
            if not isinstance(sub, dict):
                raise ConfigError(source, "expected a table", section)
            params = dataclasses.replace(
                params, **{key: update_dataclass(getattr(params, key), sub, source, section + ".")}
            )
    if "waypoints" in table:
        raw = table.pop("waypoints")
        if not isinstance(raw, list) or not all(isinstance(w, dict) for w in raw):
            raise ConfigError(source, "expected an array of tables [[waypoints]]", "waypoints")
        wps = []
        for i, w in enumerate(raw):
            wps.append(
                update_dataclass(Waypoint(0.0, (0.0, 0.0, -1.5)), w, source, f"waypoints[{i}].")
            )
        changes["waypoints"] = tuple(wps)
    for key in ("esc_stop", "translation_start"):
        if key in table:
            v = table.pop(key)
            if isinstance(v, bool) or not isinstance(v, int | float):
                raise ConfigError(source, "expected a number", key)
            changes[key] = float(v)
    scenario = dataclasses.replace(base, **changes)
    scenario = update_dataclass(dataclasses.replace(scenario, params=params), table, source)
    return scenario  # type: ignore[no-any-return]


def load_scenario(path: str | Path) -> Scenario:
    """Load a scenario TOML file.

    Raises:
        ConfigError: For a missing or malformed file, an unknown key or a bad value.
    """
    source = str(path)
    table = parse_toml(read_toml_text(path), source)
    base_name = table.get("base")
    if base_name is not None:
        if not isinstance(base_name, str) or base_name.split(":")[0] not in BUILTINS:
            raise ConfigError(source, f"base must be one of {', '.join(BUILTINS)}", "base")
        name, _, esc = base_name.partition(":")
        base = builtin(name, esc or str(table.get("esc", "on")))
    else:
        base = Scenario()
    scenario = _scenario_from_table(base, table, source)
    scenario.validate(source)
    return scenario

"""Vehicle, estimator, controller and sensor parameters, with the paper's Table 1 as defaults.

Every value the paper does not give is an assumption, marked ``assumed`` in its field's comment
and listed in ``docs/model.md``. Parameters load from and dump to TOML (:func:`load_params`,
:func:`dump_params`); a TOML file may give any subset, the rest keep their defaults.
"""

from __future__ import annotations

import dataclasses
import math
import tomllib
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any

from cubelog.errors import ConfigError

Vec3 = tuple[float, float, float]


@dataclass(frozen=True)
class VehicleParams:
    """Hardware parameters (Table 1 where given).

    Attributes:
        mass: m, kg. Table 1 (2.405 kg): the mass of the vehicle as flown in Experiment 1, which the
            controllers assume. The plant's true mass is ``bare_mass`` plus the scenario's payload.
        bare_mass: kg, assumed: Table 1's m less Experiment 1's 0.2 kg weight.
        r: Arm length, m (Table 1).
        l: Servo motor dimension (vertical thruster offset), m (Table 1).
        xi: Yaw reaction torque per unit thrust, m (Table 1, xi = 0.01).
        inertia: diag(J) of the bare vehicle about its CoM, kg m^2, assumed (the paper gives none;
            a 2.4 kg cube with 0.109 m arms is near diag(0.03, 0.03, 0.05)).
        bare_com: CoM of the bare vehicle in the body frame, m, assumed. The default is the value
            for which Experiment 1's weight gives the paper's true CoM [0.0175, 0.0085, -0.0430].
        thrust_min, thrust_max: Thrust bounds of each thruster, N, assumed (coaxial pair).
        rotor_tau: Rotor first-order lag time constant, s, assumed.
        servo_tau: Servo first-order lag time constant, s, assumed (Dynamixel 2XC-430).
        servo_rate: Servo rate limit, rad/s, assumed (2XC-430 no-load speed is about 6 rad/s).
        servo_limit: Hard servo angle limit, rad (the paper: +-0.3 rad).
        thrust_scale: True thrust per unit of command (1: the thrusters produce what is
            commanded); the Monte-Carlo bench varies it to model a thrust calibration error.
        g: Gravity, m/s^2.
    """

    mass: float = 2.405
    bare_mass: float = 2.205
    r: float = 0.109
    l: float = 0.015
    xi: float = 0.01
    inertia: Vec3 = (0.03, 0.03, 0.05)
    bare_com: Vec3 = (0.0023979591836734695, 0.009270975056689341, -0.0359251700680272)
    thrust_min: float = 0.3
    thrust_max: float = 16.0
    rotor_tau: float = 0.02
    servo_tau: float = 0.04
    servo_rate: float = 6.0
    servo_limit: float = 0.3
    thrust_scale: float = 1.0
    g: float = 9.81


@dataclass(frozen=True)
class EscParams:
    """The ESC CoM estimator of Sec. III-B (Table 1 where given).

    Attributes:
        a1, a2: Dither amplitudes, N (Table 1). d = [d1, d1, d2], d_i = a_i sin(w_i t).
        w1, w2: Dither frequencies, rad/s (Table 1).
        g1, g2: Integrator gains (Table 1); x, y use g2 and z uses g1.
        q1, q2: Band-pass Q factors (Table 1).
        wl1, wl2: Low-pass corner frequencies, rad/s (Table 1). x, y use wl2, z uses wl1.
        diff_cutoff_hz: Corner of the first-order low-pass in the onboard causal differentiator
            (J_hat s block), Hz, assumed. The same filter is applied to T_bar to keep phase.
        j_hat: Inertia the estimator assumes, kg m^2 (assumed: the bare vehicle's).
        p0: Initial estimate, m (the nominal CoM: the geometric centre).
        k3_sign: +1 for k3 = delta tau_x (the first option of Eq. 15), -1 for k3 = -delta tau_y.
    """

    a1: float = 0.3
    a2: float = 0.7
    w1: float = 5.0
    w2: float = 3.0
    g1: float = 1.5
    g2: float = 0.5
    q1: float = 20.0
    q2: float = 20.0
    wl1: float = 0.5
    wl2: float = 0.5
    diff_cutoff_hz: float = 30.0
    j_hat: Vec3 = (0.03, 0.03, 0.05)
    p0: Vec3 = (0.0, 0.0, 0.0)
    k3_sign: float = 1.0


@dataclass(frozen=True)
class ControllerParams:
    """High-level controllers (Table 1 where given).

    Attributes:
        att_p, att_d: Roll/pitch P (N m/rad) and D (N m s/rad), Table 1.
        att_i: Roll/pitch integral gain, N m/(rad s), assumed: without it the payload's hover
            torque leaves about 12 deg of pitch (see docs/model.md).
        yaw_p, yaw_d, yaw_i: Yaw hold gains, assumed.
        pos_p, pos_i, pos_d: X/Y position gains, Table 1, as acceleration per metre (1/s^2 etc.);
            the force command is the nominal mass times the commanded acceleration.
        z_p, z_i, z_d: Altitude gains, assumed.
        int_limit_att: Clamp of each attitude integrator state, rad s, assumed.
        int_limit_pos: Clamp of each position integrator state, m s, assumed.
        max_tilt_cmd: Largest horizontal acceleration command, m/s^2, assumed.
    """

    att_p: float = 2.0
    att_d: float = 0.45
    att_i: float = 2.0
    yaw_p: float = 1.0
    yaw_d: float = 0.2
    yaw_i: float = 0.5
    pos_p: float = 2.0
    pos_i: float = 0.5
    pos_d: float = 0.7
    z_p: float = 4.0
    z_i: float = 1.0
    z_d: float = 3.0
    int_limit_att: float = 0.5
    int_limit_pos: float = 2.0
    max_tilt_cmd: float = 3.0


@dataclass(frozen=True)
class SensorParams:
    """Sensors (all assumed; the paper gives none).

    Attributes:
        gyro_noise: Gyro white noise std per sample, rad/s.
        gyro_bias: Constant gyro bias, rad/s.
        accel_noise: Accelerometer white noise std per sample, m/s^2.
        accel_bias: Constant accelerometer bias, m/s^2.
        att_noise: Attitude estimate noise std per axis, rad.
        pos_noise: Mocap position noise std, m.
        servo_quantum: Servo angle feedback resolution, rad (2XC-430: 4096 steps per turn).
    """

    gyro_noise: float = 0.002
    gyro_bias: Vec3 = (0.001, -0.0005, 0.0002)
    accel_noise: float = 0.02
    accel_bias: Vec3 = (0.02, -0.01, 0.03)
    att_noise: float = 0.0005
    pos_noise: float = 0.0005
    servo_quantum: float = 2.0 * math.pi / 4096.0


Vec4 = tuple[float, float, float, float]


@dataclass(frozen=True)
class PlantErrors:
    """How the TRUE plant differs from the model the controller and the onboard ESC assume.

    Only the simulated vehicle changes: the controller, the allocation and the onboard ESC keep
    the nominal parameters (those the log's ``cubelog.vehicle`` record holds), as a real vehicle
    never matches its model. Every default is neutral (the plant is the model) and leaves the
    simulation bit-identical. A scenario file gives them as a ``[plant_errors]`` table.

    Attributes:
        inertia_scale: The bare vehicle's true diag(J) is ``vehicle.inertia`` times this, per
            axis (the payload then adds its own share, products included).
        inertia_products: True products of inertia of the bare vehicle, kg m^2, as the tensor
            entries (J[0, 1], J[0, 2], J[1, 2]) = (Jxy, Jxz, Jyz) (a point mass m at (x, y, z)
            adds -m x y to Jxy). The model has none.
        thrust_gains: True thrust per unit of command of each thruster, multiplied with
            ``vehicle.thrust_scale`` (the uniform gain): thruster i gives
            ``thrust_scale * thrust_gains[i]`` times its lagged command.
        torque_bias: A constant unmodelled body torque, N m, body FRD (e.g. a canted rotor).
        gyro_bias: Extra constant gyro bias, rad/s, added to ``sensors.gyro_bias``; the logged
            gyro and the one the attitude controller and the onboard ESC use both carry it.
        rotor_tau_scale: The true rotor lag is ``vehicle.rotor_tau`` times this.
        servo_tau_scale: The true servo lag is ``vehicle.servo_tau`` times this.
        servo_offset: Servo zero offset, rad, per servo: the servo loop and its encoder (the
            logged measured angle) work on the encoder angle, the true tilt of the thrusters is
            the encoder angle plus this offset.
        imu_time_jitter: Standard deviation of a random error of each logged IMU timestamp, s
            (drawn per sample from the scenario's seed, clipped to +-0.45 control periods so
            the stamps stay in order). The onboard loop is unaffected; the constant part is
            ``Scenario.imu_time_offset``.
    """

    inertia_scale: Vec3 = (1.0, 1.0, 1.0)
    inertia_products: Vec3 = (0.0, 0.0, 0.0)
    thrust_gains: Vec4 = (1.0, 1.0, 1.0, 1.0)
    torque_bias: Vec3 = (0.0, 0.0, 0.0)
    gyro_bias: Vec3 = (0.0, 0.0, 0.0)
    rotor_tau_scale: float = 1.0
    servo_tau_scale: float = 1.0
    servo_offset: tuple[float, float] = (0.0, 0.0)
    imu_time_jitter: float = 0.0

    @property
    def neutral(self) -> bool:
        """Whether the true plant is the model (every value at its default)."""
        return self == PlantErrors()

    def validate(self, source: str = "<scenario>") -> None:
        """Check values that the types cannot.

        Raises:
            ConfigError: With the key and what was expected.
        """
        pre = "plant_errors."
        if not all(s > 0 for s in self.inertia_scale):
            raise ConfigError(source, "inertia scales must be positive", pre + "inertia_scale")
        if not all(0 < g <= 2 for g in self.thrust_gains):
            raise ConfigError(source, "thrust gains must be in (0, 2]", pre + "thrust_gains")
        for key in ("rotor_tau_scale", "servo_tau_scale"):
            if not getattr(self, key) > 0:
                raise ConfigError(source, f"{key} must be positive", pre + key)
        if not all(abs(o) < 0.3 for o in self.servo_offset):
            raise ConfigError(source, "servo offsets must be below 0.3 rad", pre + "servo_offset")
        if not 0 <= self.imu_time_jitter <= 0.1:
            raise ConfigError(
                source, "imu_time_jitter must be in [0, 0.1] s", pre + "imu_time_jitter"
            )


@dataclass(frozen=True)
class Params:
    """All model parameters."""

    vehicle: VehicleParams = field(default_factory=VehicleParams)
    esc: EscParams = field(default_factory=EscParams)
    controller: ControllerParams = field(default_factory=ControllerParams)
    sensors: SensorParams = field(default_factory=SensorParams)


def _coerce(source: str, key: str, default: Any, value: Any) -> Any:
    if isinstance(default, tuple):
        if not isinstance(value, list | tuple) or len(value) != len(default):
            raise ConfigError(source, f"expected a list of {len(default)} numbers", key)
        return tuple(_coerce(source, key, d, v) for d, v in zip(default, value, strict=True))
    if isinstance(default, bool):
        if not isinstance(value, bool):
            raise ConfigError(source, "expected true or false", key)
        return value
    if isinstance(default, float | int):
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise ConfigError(source, f"expected a number, got {value!r}", key)
        if not math.isfinite(float(value)):
            raise ConfigError(source, "expected a finite number", key)
        return float(value) if isinstance(default, float) else int(value)
    if isinstance(default, str):
        if not isinstance(value, str):
            raise ConfigError(source, "expected a string", key)
        return value
    raise ConfigError(source, "unsupported value", key)


def update_dataclass(obj: Any, table: dict[str, Any], source: str, prefix: str = "") -> Any:
    """A copy of dataclass ``obj`` with the values of a TOML table applied.

    Raises:
        ConfigError: For an unknown key or a value of the wrong kind.
    """
    known = {f.name: f for f in fields(obj)}
    changes: dict[str, Any] = {}
    for key, value in table.items():
        dotted = f"{prefix}{key}"
        if key not in known:
            raise ConfigError(source, f"unknown key (known: {', '.join(sorted(known))})", dotted)
        current = getattr(obj, key)
        if dataclasses.is_dataclass(current):
            if not isinstance(value, dict):
                raise ConfigError(source, "expected a table", dotted)
            changes[key] = update_dataclass(current, value, source, dotted + ".")
        else:
            changes[key] = _coerce(source, dotted, current, value)
    return dataclasses.replace(obj, **changes)


def params_from_dict(table: dict[str, Any], source: str = "<dict>") -> Params:
    """Params from a nested dict (a parsed TOML document)."""
    return update_dataclass(Params(), table, source)  # type: ignore[no-any-return]


def load_params(path: str | Path) -> Params:
    """Load parameters from a TOML file; keys not given keep their defaults.

    Raises:
        ConfigError: When the file is missing, is not TOML, or holds an unknown key or bad value.
    """
    text = read_toml_text(path)
    return params_from_dict(parse_toml(text, str(path)), str(path))


def read_toml_text(path: str | Path) -> str:
    """The text of a TOML file, with file errors turned into :class:`ConfigError`."""
    try:
        return Path(path).read_text(encoding="utf-8")
    except FileNotFoundError:
        raise ConfigError(path, "no such file") from None
    except IsADirectoryError:
        raise ConfigError(path, "is a folder, expected a TOML file") from None
    except PermissionError:
        raise ConfigError(path, "permission denied") from None
    except UnicodeDecodeError as exc:
        raise ConfigError(path, f"not UTF-8 text (byte {exc.start})") from None


def parse_toml(text: str, source: str) -> dict[str, Any]:
    """Parse TOML, turning syntax errors into :class:`ConfigError`."""
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(source, f"malformed TOML: {exc}") from None


def to_dict(obj: Any) -> dict[str, Any]:
    """A dataclass as nested dicts with tuples as lists (TOML/JSON friendly)."""

    def conv(v: Any) -> Any:
        if dataclasses.is_dataclass(v) and not isinstance(v, type):
            return {f.name: conv(getattr(v, f.name)) for f in fields(v)}
        if isinstance(v, tuple | list):
            return [conv(x) for x in v]
        return v

    result = conv(obj)
    assert isinstance(result, dict)
    return result


def dumps_toml(table: dict[str, Any]) -> str:
    """Write nested dicts of numbers, strings, bools and lists as TOML (deterministic)."""
    lines: list[str] = []

    def value(v: Any) -> str:
        if isinstance(v, bool):
            return "true" if v else "false"
        if isinstance(v, int):
            return repr(int(v))
        if isinstance(v, float):  # numpy's float64 is a float whose repr is not TOML
            return repr(float(v))
        if isinstance(v, str):
            return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
        if isinstance(v, list):
            return "[" + ", ".join(value(x) for x in v) + "]"
        raise TypeError(f"cannot write {type(v).__name__} to TOML")

    def table_out(prefix: str, t: dict[str, Any]) -> None:
        scalars = {k: v for k, v in t.items() if not isinstance(v, dict)}
        subs = {k: v for k, v in t.items() if isinstance(v, dict)}
        if prefix and scalars:
            lines.append(f"[{prefix}]")
        for k, v in scalars.items():
            lines.append(f"{k} = {value(v)}")
        if scalars:
            lines.append("")
        for k, v in subs.items():
            table_out(f"{prefix}.{k}" if prefix else k, v)

    table_out("", table)
    return "\n".join(lines).rstrip() + "\n"


def dump_params(params: Params, path: str | Path | None = None) -> str:
    """Params as TOML text; written to ``path`` when given."""
    text = dumps_toml(to_dict(params))
    if path is not None:
        Path(path).write_text(text, encoding="utf-8")
    return text

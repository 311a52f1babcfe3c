"""The options every replaying command shares, and the library calls they turn into.

``cubelog replay``, ``compare`` and ``report`` (when it replays a log) take the same
``--params/--set/--mapping/--servo/--diff/--truth/--vehicle``; the CLI turns them into one
:class:`ReplayOptions` and calls :meth:`ReplayOptions.replay` or :meth:`ReplayOptions.compare`
(the reports call :meth:`ReplayOptions.params_for` and pass the rest to ``replay``).
``--mapping`` is applied when the log is read, so it is not part of these options.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

from cubelog.compare.compare import Comparison, compare
from cubelog.errors import ConfigError
from cubelog.log.flightlog import FlightLog
from cubelog.model.params import Params
from cubelog.replay.inputs import ReplayInputs
from cubelog.replay.run import NO_TRUTH, ReplayResult, TruthArg, params_for_log, replay
from cubelog.vehicle.description import Vehicle
from cubelog.vehicle.file import AUTOPILOTS, replay_vehicle

SERVO_SOURCES = ("measured", "model")
DIFFERENTIATORS = ("causal", "smooth")


def parse_truth(text: str | None) -> TruthArg:
    """``"0.0175,0.0085,-0.043"`` -> a tuple (m); ``"none"`` -> :data:`NO_TRUTH`; None -> None.

    Raises:
        ConfigError: For anything but three finite numbers or ``none``.
    """
    if text is None:
        return None
    if text.strip().lower() == NO_TRUTH:
        return NO_TRUTH
    parts = [p.strip() for p in text.split(",")]
    try:
        vals = [float(p) for p in parts]
    except ValueError:
        raise ConfigError(
            "--truth", f"expected x,y,z in metres or {NO_TRUTH!r}, got {text!r}"
        ) from None
    if len(vals) != 3 or not all(v == v and abs(v) != float("inf") for v in vals):
        raise ConfigError(
            "--truth",
            f"expected three finite numbers x,y,z in metres or {NO_TRUTH!r}, got {text!r}",
        )
    return vals[0], vals[1], vals[2]


@dataclass(frozen=True)
class ReplayOptions:
    """What a replay runs with, as a user gives it.

    Attributes:
        params_file: A parameter TOML applied over the log's onboard parameters (``--params``).
        overrides: ``SECTION.KEY=VALUE`` overrides applied last (``--set``).
        servo: ``measured`` or ``model`` servo angles (``--servo``).
        differentiator: ``causal`` (onboard) or ``smooth`` (offline) (``--diff``).
        truth: The true CoM (m), :data:`NO_TRUTH` to ignore the log's own, or None
            (``--truth``).
        vehicle: A vehicle name or file (``--vehicle``); None: the log's own description,
            else the paper's cube.
    """

    params_file: Path | None = None
    overrides: tuple[str, ...] = field(default_factory=tuple)
    servo: str = "measured"
    differentiator: str = "causal"
    truth: TruthArg = None
    vehicle: str | None = None

    def __post_init__(self) -> None:
        if self.servo not in SERVO_SOURCES:
            raise ConfigError("--servo", f"expected measured or model, got {self.servo!r}")
        if self.differentiator not in DIFFERENTIATORS:
            raise ConfigError("--diff", f"expected causal or smooth, got {self.differentiator!r}")

    def params_for(self, log: FlightLog) -> tuple[Params, str]:
        """The parameters for ``log`` and where they came from (see :func:`params_for_log`).

        Raises:
            ConfigError: For a bad parameter file or override.
            LogFormatError: For unusable onboard parameters in the log.
        """
        return params_for_log(log, self.params_file, list(self.overrides), self.vehicle_for(log))

    def vehicle_for(self, log: FlightLog) -> Vehicle | None:
        """The vehicle for ``log`` (None: the paper's cube; see
        :func:`cubelog.vehicle.file.replay_vehicle`).

        Raises:
            ConfigError: For an unknown vehicle name or a bad vehicle file.
        """
        vehicle = replay_vehicle(log, self.vehicle)
        if (
            self.vehicle is not None
            and log.log_vehicle.autopilot in AUTOPILOTS
            and log.log_vehicle.vehicle != vehicle
        ):
            # the autopilot's outputs go through the given vehicle's curves (once: switching
            # drops the log's cached signals, and params, inputs and reports all ask)
            log.use_vehicle(vehicle, f"from --vehicle {self.vehicle}")
        return vehicle

    def inputs(self, log: FlightLog, params: Params) -> ReplayInputs:
        """The replay inputs of ``log`` with these options and the vehicle.

        Raises:
            CubelogError: What :func:`cubelog.replay.inputs.build_inputs` raises.
        """
        from cubelog.replay.inputs import build_inputs

        return build_inputs(
            log,
            params,
            servo=self.servo,
            differentiator=self.differentiator,
            vehicle=self.vehicle_for(log),
        )

    def replay(
        self,
        log: FlightLog,
        estimator: str = "esc",
        check: bool = False,
        params: tuple[Params, str] | None = None,
        inputs: ReplayInputs | None = None,
    ) -> ReplayResult:
        """:func:`cubelog.replay.run.replay` with these options.

        Args:
            log: The log.
            estimator: The estimator's name.
            check: Compare with the logged onboard estimate.
            params: Parameters and their origin already resolved (default: :meth:`params_for`).
            inputs: Inputs already prepared with these options and parameters.

        Raises:
            CubelogError: What the replay raises (a missing signal, a bad parameter ...).
        """
        p, origin = params if params is not None else self.params_for(log)
        return replay(
            log,
            estimator,
            p,
            self.servo,
            self.differentiator,
            check,
            self.truth,
            inputs,
            origin,
            self.vehicle_for(log),
        )

    def compare(self, log: FlightLog, estimators: list[str]) -> Comparison:
        """:func:`cubelog.compare.compare` with these options.

        Raises:
            CubelogError: What the comparison raises.
        """
        params, origin = self.params_for(log)
        return compare(
            log,
            estimators,
            params=params,
            truth=self.truth,
            differentiator=self.differentiator,
            servo=self.servo,
            params_origin=origin,
            vehicle=self.vehicle_for(log),
        )

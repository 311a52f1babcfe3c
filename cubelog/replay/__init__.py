"""Replay: rerun the allocation and the CoM estimators on recorded data."""

from __future__ import annotations

from cubelog.replay.inputs import ReplayInputs, build_inputs
from cubelog.replay.protocol import Estimator, EstimatorOutput, Trace
from cubelog.replay.registry import ESTIMATORS
from cubelog.replay.run import ReplayResult, params_for_log, replay

__all__ = [
    "ESTIMATORS",
    "Estimator",
    "EstimatorOutput",
    "ReplayInputs",
    "ReplayResult",
    "Trace",
    "build_inputs",
    "params_for_log",
    "replay",
]

"""The estimator registry: every CoM estimator by name, and the recommended one.

Nothing in replay/ below this module imports it; adding an estimator is one module plus one
line here.
"""

from __future__ import annotations

from typing import Any

from cubelog.replay.batch import BatchEstimator
from cubelog.replay.ekf import EkfEstimator
from cubelog.replay.esc import EscEstimator
from cubelog.replay.ident import IdentEstimator
from cubelog.replay.kf import KfEstimator
from cubelog.replay.protocol import Estimator

ESTIMATORS: dict[str, Any] = {
    "esc": EscEstimator,
    "kf": KfEstimator,
    "ekf": EkfEstimator,
    "batch": BatchEstimator,
    "ident": IdentEstimator,
}


RECOMMENDED = "ident"
"""The estimator that ``compare``, ``batch`` and the reports recommend (docs/identification.md)."""


def get_estimator(name: str) -> Estimator:
    """An estimator by name.

    Raises:
        KeyError: For an unknown name.
    """
    return ESTIMATORS[name]()  # type: ignore[no-any-return]

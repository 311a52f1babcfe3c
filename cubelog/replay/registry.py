"""The estimator registry: every CoM estimator by name, and the recommended one.

Nothing in replay/ below this module imports it; adding an estimator is one module plus one
line here.
"""

from __future__ import annotations

import importlib
from collections.abc import Iterator, Mapping
from typing import Any

from cubelog.replay.protocol import Estimator


class _LazyRegistry(Mapping[str, Any]):
    """Estimator classes by name; an estimator's module is imported when it is first looked up,
    so that ``cubelog replay`` (the ESC) does not import the KF, EKF, batch and ident modules and
    their kernels. Iterating gives the names without importing anything."""

    def __init__(self, paths: dict[str, str]) -> None:
        self._paths = paths
        self._loaded: dict[str, Any] = {}

    def __getitem__(self, name: str) -> Any:
        if name not in self._loaded:
            module, _, cls = self._paths[name].partition(":")  # KeyError for an unknown name
            self._loaded[name] = getattr(importlib.import_module(module), cls)
        return self._loaded[name]

    def __iter__(self) -> Iterator[str]:
        return iter(self._paths)

    def __len__(self) -> int:
        return len(self._paths)

    def __contains__(self, name: object) -> bool:
        return name in self._paths


# name -> "module:class"; adding an estimator is one module plus one line here.
ESTIMATORS: Mapping[str, Any] = _LazyRegistry(
    {
        "esc": "cubelog.replay.esc:EscEstimator",
        "kf": "cubelog.replay.kf:KfEstimator",
        "ekf": "cubelog.replay.ekf:EkfEstimator",
        "batch": "cubelog.replay.batch:BatchEstimator",
        "ident": "cubelog.replay.ident:IdentEstimator",
    }
)


RECOMMENDED = "ident"
"""The estimator that ``compare``, ``batch`` and the reports recommend (docs/identification.md)."""


def get_estimator(name: str) -> Estimator:
    """An estimator by name.

    Raises:
        KeyError: For an unknown name.
    """
    return ESTIMATORS[name]()  # type: ignore[no-any-return]

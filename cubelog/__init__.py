"""cubelog: flight-log analysis and offline estimator replay for fully-actuated multirotors.

Notebook API (imported on first use, so that ``import cubelog`` stays light)::

    import cubelog
    log = cubelog.load("flight.mcap")
    esc = cubelog.replay(log, "esc")
    cmp = cubelog.compare(log, ["esc", "kf"])
    cubelog.report(log, out="flight.html")
"""

from __future__ import annotations

from typing import Any

__version__ = "0.1.0"

_API = ("load", "simulate", "replay", "compare", "report")
__all__ = ["__version__", *_API]


def __getattr__(name: str) -> Any:
    if name in _API:
        from cubelog import api

        return getattr(api, name)
    raise AttributeError(f"module 'cubelog' has no attribute {name!r}")

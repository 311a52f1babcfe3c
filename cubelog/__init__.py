"""cubelog: flight-log analysis and offline estimator replay for fully-actuated multirotors."""

from __future__ import annotations

__version__ = "0.1.0"

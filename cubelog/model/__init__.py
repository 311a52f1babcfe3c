"""The paper's vehicle as code: parameters, geometry (Eqs. 1-6), allocation (Eqs. 9-11), plant.

``model`` is used by ``sim``, ``replay`` and ``compare`` alike and imports none of them.
"""

from __future__ import annotations

from cubelog.model.params import (
    ControllerParams,
    EscParams,
    Params,
    SensorParams,
    VehicleParams,
)

__all__ = ["ControllerParams", "EscParams", "Params", "SensorParams", "VehicleParams"]

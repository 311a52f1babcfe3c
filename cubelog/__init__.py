"""cubelog: flight-log analysis and offline estimator replay for fully-actuated multirotors.

Notebook API (imported on first use, so that ``import cubelog`` stays light)::

    import cubelog
    log = cubelog.load("flight.mcap")
    esc = cubelog.replay(log, "esc")
    cmp = cubelog.compare(log, ["esc", "kf"])
    cubelog.report(log, out="flight.html")

``cubelog.replay`` and ``cubelog.compare`` are these functions whatever was imported first,
although subpackages of the same names exist: importing a subpackage makes Python set the
package attribute of its name to the subpackage (``setattr(cubelog, "replay", module)``), which
would shadow the function. The package's module type refuses exactly that assignment (the
design of scientific-python/lazy-loader's ``_ShadowGuardModule``), and ``cubelog.replay``
stays the function. The two functions whose names are subpackages also hand out the
subpackage's members (``cubelog.replay.run``, ``cubelog.compare.metrics``), so that
``import cubelog.replay.run as r`` and ``from cubelog.replay import ...`` work as well.
"""

from __future__ import annotations

import sys
import types
from typing import TYPE_CHECKING, Any

from cubelog.version import __version__

_API = ("load", "simulate", "replay", "compare", "report", "estimators")
__all__ = ["__version__", "compare", "estimators", "load", "replay", "report", "simulate"]

if TYPE_CHECKING:
    from cubelog.api import compare, estimators, load, replay, report, simulate


class _ApiFirstModule(types.ModuleType):
    """The ``cubelog`` package: an API function wins over the subpackage of the same name."""

    def __setattr__(self, name: str, value: Any) -> None:
        if name in _API and value is sys.modules.get(f"{self.__name__}.{name}"):
            return  # the import system binding the subpackage: keep the function
        super().__setattr__(name, value)


class _ApiFunction:
    """An API function that is also the way to its subpackage's members (module docstring)."""

    def __init__(self, func: Any, package: str) -> None:
        import functools

        functools.update_wrapper(self, func)
        self._package = package

    def __call__(self, *args: Any, **kwargs: Any) -> Any:
        return self.__wrapped__(*args, **kwargs)  # type: ignore[attr-defined]

    def __getattr__(self, attr: str) -> Any:
        import importlib

        if attr.startswith("__"):
            raise AttributeError(attr)
        pkg = importlib.import_module(self._package)
        try:
            return getattr(pkg, attr)
        except AttributeError:
            return importlib.import_module(f"{self._package}.{attr}")

    def __repr__(self) -> str:
        return f"<cubelog API function {self._package} (subpackage members reachable)>"


def __getattr__(name: str) -> Any:
    if name in _API:
        from cubelog import api

        func = getattr(api, name)
        if name in ("replay", "compare"):
            func = _ApiFunction(func, f"{__name__}.{name}")
        globals()[name] = func
        return func
    raise AttributeError(f"module 'cubelog' has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted({*globals(), *_API})


sys.modules[__name__].__class__ = _ApiFirstModule

"""numba for cubelog's kernels: every kernel module takes ``njit`` (and ``prange``) from here,
so that numba's BLAS probe skips importing ``scipy.linalg``, in a command and in a notebook alike:
0.2-0.3 s and ~13 MB off the first kernel a process runs.

The first time numba compiles or loads a cached kernel it imports its array implementations,
and one of them checks that a BLAS is there with ``import scipy.linalg.cython_blas``. Python
runs ``scipy/linalg/__init__.py`` first, which imports most of ``scipy.linalg`` and scipy's
array-API layer (0.3 s warm, more on a busy machine), although the probe needs only the one
extension module. :func:`preload_cython_blas`, run when this module is imported, loads that
extension module by itself and registers it under its own name, so the probe finds it;
``import scipy.linalg`` later runs the package as always and reuses the module (it is the same
file, loaded once). numba calls BLAS and LAPACK through scipy's capsules; those imports are
untouched.

Anything unexpected (no scipy, another layout) leaves everything as it was. A leaf module:
every layer may import it.
"""

from __future__ import annotations

import importlib.abc
import importlib.machinery
import importlib.util
import sys
from collections.abc import Sequence
from pathlib import Path
from types import ModuleType

MODULE = "scipy.linalg.cython_blas"
PACKAGE = "scipy.linalg"


class _LinkOnImport(importlib.abc.MetaPathFinder):
    """When ``scipy.linalg`` is imported after the preload, set its ``cython_blas`` attribute
    to the preloaded module (as importing the submodule through the package does)."""

    def find_spec(
        self, fullname: str, path: Sequence[str] | None, target: ModuleType | None = None
    ) -> importlib.machinery.ModuleSpec | None:
        if fullname != PACKAGE:
            return None
        sys.meta_path.remove(self)
        spec = importlib.machinery.PathFinder.find_spec(fullname, path)
        if spec is None or spec.loader is None or not hasattr(spec.loader, "exec_module"):
            return spec
        run = spec.loader.exec_module

        def exec_module(module: ModuleType) -> None:
            run(module)
            if not hasattr(module, "cython_blas") and MODULE in sys.modules:
                module.cython_blas = sys.modules[MODULE]  # type: ignore[attr-defined]

        spec.loader.exec_module = exec_module  # type: ignore[method-assign]
        return spec


def preload_cython_blas() -> bool:
    """Load ``scipy.linalg.cython_blas`` without running ``scipy.linalg``'s package.

    Returns:
        Whether it was loaded now (False: already imported, or not possible here; nothing
        changed then).
    """
    if MODULE in sys.modules or "scipy.linalg" in sys.modules:
        return False
    try:
        spec = importlib.util.find_spec("scipy")
        if spec is None or spec.origin is None:
            return False
        folder = Path(spec.origin).parent / "linalg"
        files = [
            folder / f"cython_blas{suffix}"
            for suffix in importlib.machinery.EXTENSION_SUFFIXES
            if (folder / f"cython_blas{suffix}").is_file()
        ]
        if not files:
            return False
        import scipy  # noqa: F401  (the extension imports scipy's own helpers)

        loader = importlib.machinery.ExtensionFileLoader(MODULE, str(files[0]))
        mspec = importlib.util.spec_from_file_location(MODULE, files[0], loader=loader)
        if mspec is None:
            return False
        module = importlib.util.module_from_spec(mspec)
        loader.exec_module(module)
    except Exception:  # never let the shortcut break a command: numba imports as usual
        sys.modules.pop(MODULE, None)
        return False
    if not hasattr(module, "__pyx_capi__"):
        return False
    sys.modules[MODULE] = module
    sys.meta_path.insert(0, _LinkOnImport())
    return True


preload_cython_blas()

from numba import njit, prange  # noqa: E402  (after the preload, on purpose)

__all__ = ["njit", "prange", "preload_cython_blas"]

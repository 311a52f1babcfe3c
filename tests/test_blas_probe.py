"""cubelog.jit's shortcut for numba's BLAS probe: scipy.linalg is not imported to run a kernel,
and BLAS, LAPACK and scipy.linalg work as without it.

The preload is what a process uses when numba refreshes its target before a cache load (the
light cache loads of ``tests/test_jit_light.py`` off, ``CUBELOG_NUMBA_FULL_LOAD=1``): these
tests run that way."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from helpers import python_json

PROBE = r"""
import json, sys
import numpy as np
import numba
if sys.argv[1] == "plain":  # numba's own first kernel, before any cubelog kernel module
    numba.njit(lambda x: x + 1.0)(1.0)
import cubelog.jit  # what every cubelog kernel module imports first
pre = "scipy.linalg.cython_blas" in sys.modules and "scipy.linalg" not in sys.modules
from cubelog.model.esc import geometry_terms_all
from cubelog.model.geometry import geo_array
from cubelog.model.params import Params

tg, fo = geometry_terms_all(np.ones((3, 4)), np.zeros((3, 2)), geo_array(Params().vehicle))
out = {"pre": pre, "scipy_linalg_after_kernel": "scipy.linalg" in sys.modules}

sys.path.insert(0, sys.argv[2])
from blas_kernel import solve_dot  # compiled by the "pre" run, loaded from the cache by "plain"

a = np.array([[4.0, 1.0, 0.5], [1.0, 3.0, 0.2], [0.5, 0.2, 2.0]])
x, d = solve_dot(a, np.array([1.0, 2.0, 3.0]))
import scipy.linalg
out["solve"] = x.tolist()
out["dot"] = d.tolist()
out["scipy_solve"] = scipy.linalg.solve(a, np.array([1.0, 2.0, 3.0])).tolist()
out["same_module"] = scipy.linalg.cython_blas is sys.modules["scipy.linalg.cython_blas"]
out["tg"] = tg.tolist()
print(json.dumps(out))
"""


FULL_LOAD = {**os.environ, "CUBELOG_NUMBA_FULL_LOAD": "1"}


BLAS_KERNEL = """
import numba
import numpy as np

@numba.njit(cache=True)
def solve_dot(a, b):  # BLAS (dot) and LAPACK (solve) through scipy's capsules
    return np.linalg.solve(a, b), np.dot(a, b)
"""


def _run(mode: str, folder: Path) -> dict:  # type: ignore[type-arg]
    env = {**FULL_LOAD, "NUMBA_CACHE_DIR": str(folder / "numba-cache")}
    return python_json(PROBE, mode, str(folder), env=env)  # type: ignore[no-any-return]


def test_a_kernel_runs_without_importing_scipy_linalg_and_linalg_still_works(
    tmp_path: Path,
) -> None:
    """With the preload, a BLAS and LAPACK kernel compiles (numba's BLAS probe, LAPACK typing)
    and gives scipy's and numpy's numbers, and what numba's own path gives (which loads the
    same kernel from the cache)."""
    (tmp_path / "blas_kernel.py").write_text(BLAS_KERNEL)
    pre = _run("pre", tmp_path)
    assert list((tmp_path / "numba-cache").rglob("blas_kernel.solve_dot-*.nbi"))  # compiled
    plain = _run("plain", tmp_path)
    a = np.array([[4.0, 1.0, 0.5], [1.0, 3.0, 0.2], [0.5, 0.2, 2.0]])
    assert np.allclose(pre["solve"], pre["scipy_solve"])  # LAPACK, against scipy's own
    assert np.allclose(pre["dot"], a @ np.array([1.0, 2.0, 3.0]))  # BLAS, against numpy
    assert pre["pre"] is True and plain["pre"] is False
    assert plain["scipy_linalg_after_kernel"] is True  # what numba's probe costs without it
    assert pre["scipy_linalg_after_kernel"] is False
    for key in ("solve", "dot", "scipy_solve", "tg"):
        assert pre[key] == plain[key], key
    assert pre["same_module"] and plain["same_module"]


def test_preload_does_nothing_once_scipy_linalg_is_imported() -> None:
    code = (
        "import scipy.linalg, sys\n"
        "n = len(sys.meta_path)\n"
        "from cubelog.jit import preload_cython_blas\n"
        "print(preload_cython_blas(), len(sys.meta_path) == n)\n"
    )
    proc = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, check=True, env=FULL_LOAD
    )
    assert proc.stdout.split() == ["False", "True"]


FALLBACK = r"""
import importlib.machinery, importlib.util, json, sys
import numpy as np
case = sys.argv[1]
find, suffixes = importlib.util.find_spec, list(importlib.machinery.EXTENSION_SUFFIXES)
exec_module = importlib.machinery.ExtensionFileLoader.exec_module
if case == "no-scipy":  # scipy not found
    importlib.util.find_spec = lambda name, *a: None if name == "scipy" else find(name, *a)
elif case == "other-layout":  # no cython_blas extension where it is expected
    importlib.machinery.EXTENSION_SUFFIXES[:] = [".not-an-extension"]
elif case == "load-fails":  # the extension does not load
    def broken(self, module):
        if module.__name__ == "scipy.linalg.cython_blas":
            raise ImportError("broken on purpose")
        exec_module(self, module)
    importlib.machinery.ExtensionFileLoader.exec_module = broken
n = len(sys.meta_path)
import cubelog.jit
after = {"preloaded": "scipy.linalg.cython_blas" in sys.modules, "hooked": len(sys.meta_path) != n}
importlib.util.find_spec = find  # as it was, for numba's own imports
importlib.machinery.EXTENSION_SUFFIXES[:] = suffixes
importlib.machinery.ExtensionFileLoader.exec_module = exec_module
sys.path.insert(0, sys.argv[2])
import lapack_kernel  # compiled by the first case, loaded from numba's cache by the others

a = np.array([[4.0, 1.0], [1.0, 3.0]])
after["solve"] = lapack_kernel.solve(a, np.array([1.0, 2.0])).tolist()
print(json.dumps(after))
"""

LAPACK_KERNEL = """
import numpy as np
from cubelog.jit import njit

@njit(cache=True)
def solve(a, b):
    return np.linalg.solve(a, b)
"""


@pytest.fixture(scope="module")
def lapack_kernel(tmp_path_factory: pytest.TempPathFactory) -> str:
    """A folder with a cached LAPACK kernel module (one compile for the cases below)."""
    folder = tmp_path_factory.mktemp("lapack")
    (folder / "lapack_kernel.py").write_text(LAPACK_KERNEL)
    return str(folder)


@pytest.mark.parametrize("case", ["no-scipy", "other-layout", "load-fails"])
def test_when_the_shortcut_cannot_apply_nothing_changes(case: str, lapack_kernel: str) -> None:
    """No scipy, another layout, or an extension that fails to load: the preload leaves the
    import system as it was, and numba's kernels (BLAS, LAPACK) work as without it: the first
    case compiles the kernel (numba's BLAS probe and LAPACK typing), the others load it."""
    proc = subprocess.run(
        [sys.executable, "-c", FALLBACK, case, lapack_kernel],
        capture_output=True,
        text=True,
        check=True,
        env=FULL_LOAD,
    )
    out = json.loads(proc.stdout)
    assert out["preloaded"] is False and out["hooked"] is False
    assert np.allclose(out["solve"], np.linalg.solve([[4.0, 1.0], [1.0, 3.0]], [1.0, 2.0]))

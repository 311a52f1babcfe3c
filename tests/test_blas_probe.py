"""cubelog.jit's shortcut for numba's BLAS probe: scipy.linalg is not imported to run a kernel,
and BLAS, LAPACK and scipy.linalg work as without it."""

from __future__ import annotations

import json
import subprocess
import sys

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

@numba.njit
def solve_dot(a, b):  # BLAS (dot) and LAPACK (solve) through scipy's capsules
    return np.linalg.solve(a, b), np.dot(a, b)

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


def _run(mode: str) -> dict:  # type: ignore[type-arg]
    proc = subprocess.run(
        [sys.executable, "-c", PROBE, mode], capture_output=True, text=True, check=True
    )
    return json.loads(proc.stdout)  # type: ignore[no-any-return]


def test_a_kernel_runs_without_importing_scipy_linalg_and_linalg_still_works() -> None:
    plain, pre = _run("plain"), _run("pre")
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
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert proc.stdout.split() == ["False", "True"]

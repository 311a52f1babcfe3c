"""cubelog.jit's light cache loads: a cached kernel loads without numba importing and registering
its lowering implementations, gives the same results as numba's own load, and anything numba
has to compile still compiles (with the refresh)."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
from helpers import python_json

FULL = {**os.environ, "CUBELOG_NUMBA_FULL_LOAD": "1"}
LIGHT = {k: v for k, v in os.environ.items() if k != "CUBELOG_NUMBA_FULL_LOAD"}

PROBE = r"""
import json, sys
import numpy as np
import cubelog.jit
from numba.core.caching import Cache
from cubelog.model.esc import geometry_terms_all
from cubelog.model.geometry import geo_array
from cubelog.model.params import Params

out = {"light": getattr(Cache.load_overload, "_cubelog_light", False)}
rng = np.random.default_rng(3)
tg, fo = geometry_terms_all(rng.normal(size=(50, 4)), rng.normal(size=(50, 2)) * 0.1,
                            geo_array(Params().vehicle))
out["hits"] = sum(geometry_terms_all.stats.cache_hits.values())
out["registries_loaded"] = "numba.np.arraymath" in sys.modules
out["scipy_linalg"] = "scipy.linalg" in sys.modules
out["tg"] = np.asarray(tg).tolist()
out["fo"] = np.asarray(fo).tolist()

if sys.argv[1] == "compile":
    @cubelog.jit.njit
    def solve_dot(a, b):  # compiled here, after the light load: numba refreshes for the compile
        return np.linalg.solve(a, b), np.dot(a, b)

    a = np.array([[4.0, 1.0, 0.5], [1.0, 3.0, 0.2], [0.5, 0.2, 2.0]])
    x, d = solve_dot(a, np.array([1.0, 2.0, 3.0]))
    out["solve"], out["dot"] = x.tolist(), d.tolist()
print(json.dumps(out))
"""


def _probe(env: dict[str, str], compile: bool = False) -> dict:  # type: ignore[type-arg]
    return python_json(PROBE, "compile" if compile else "load", env=env)  # type: ignore[no-any-return]


def test_a_cached_kernel_loads_light_and_gives_numbas_own_results() -> None:
    full = _probe(FULL)  # numba's own load (it also builds the cache if it is not there)
    light = _probe(LIGHT, compile=True)  # and a compile after the light load
    assert full["light"] is False and light["light"] is True
    assert light["hits"] >= 1  # it did come from the cache
    assert full["registries_loaded"] is True  # what numba's own load imports first
    assert light["registries_loaded"] is False and light["scipy_linalg"] is False
    for key in ("tg", "fo"):
        assert light[key] == full[key], key
    a = np.array([[4.0, 1.0, 0.5], [1.0, 3.0, 0.2], [0.5, 0.2, 2.0]])
    assert np.allclose(light["solve"], np.linalg.solve(a, [1.0, 2.0, 3.0]), rtol=1e-13)
    assert np.allclose(light["dot"], a @ [1.0, 2.0, 3.0], rtol=1e-13)


KERNEL = """
import numpy as np
from cubelog.jit import njit

@njit(cache=True)
def wsum(x, w):
    s = 0.0
    for i in range(x.shape[0]):
        s += x[i] * w[i % w.shape[0]]
    return s, np.cumsum(x)[-1]
"""

RUN_KERNEL = r"""
import json, sys
sys.path.insert(0, sys.argv[1])
import numpy as np
import kern
s, c = kern.wsum(np.arange(1000.0), np.array([0.5, -1.0, 2.0]))
from cubelog.jit import LOADS
print(json.dumps({"s": s, "c": c, "hits": sum(kern.wsum.stats.cache_hits.values()),
                  "misses": sum(kern.wsum.stats.cache_misses.values()), **LOADS}))
"""


def test_a_miss_compiles_and_caches_and_the_next_process_loads_it_light(tmp_path: Path) -> None:
    (tmp_path / "kern.py").write_text(KERNEL)

    first, second = (python_json(RUN_KERNEL, str(tmp_path), env=LIGHT) for _ in range(2))
    x = np.arange(1000.0)
    want = float(np.sum(x * np.resize([0.5, -1.0, 2.0], 1000)))
    assert first["misses"] == 1 and first["hits"] == 0
    assert first["full"] == 1 and first["light"] == 0  # the miss went numba's own way
    assert second["hits"] == 1 and second["misses"] == 0
    assert second["light"] == 1 and second["full"] == 0
    assert first["s"] == second["s"] and first["c"] == second["c"] == float(x.sum())
    assert abs(first["s"] - want) < 1e-9 * abs(want)


REPLAY = r"""
import json, sys
import numpy as np
import cubelog
from cubelog.jit import LOADS
log = cubelog.load(sys.argv[1])
esc = cubelog.replay(log, "esc")
from cubelog.compare.options import ReplayOptions
from cubelog.replay.sweep import sweep_rows
opts = ReplayOptions()
params, _ = opts.params_for(log)
grid = {"g1": [1.0, 1.5], "q1": [10.0, 20.0]}  # the sweep kernel runs in prange
rows = sweep_rows(grid, params, opts.inputs(log, params), None).rows
print(json.dumps({"summary": esc.summary, "com": esc.trace.com[-1].tolist(), "sweep": rows,
                  **LOADS}, default=str))
"""


def test_a_replay_and_a_sweep_say_the_same_with_numbas_own_loads(hover_mcap: Path) -> None:
    full = python_json(REPLAY, str(hover_mcap), env=FULL)  # first: builds what the cache lacks
    light = python_json(REPLAY, str(hover_mcap), env=LIGHT)
    assert light["light"] > 0 and light["full"] == 0  # every kernel came the light way
    assert full["light"] == 0 and len(full["sweep"]) == 4 and full["summary"]["com"]
    for key in ("summary", "com", "sweep"):
        assert light[key] == full[key], key


ALL_KERNELS = r"""
import importlib, json, pkgutil, sys
import cubelog, cubelog.jit
from numba.core.registry import CPUDispatcher
loaded, failed = 0, []
for info in pkgutil.walk_packages(cubelog.__path__, "cubelog."):
    if ".cli" in info.name or info.name.endswith("__main__"):
        continue
    module = importlib.import_module(info.name)
    for name, obj in vars(module).items():
        if not isinstance(obj, CPUDispatcher) or obj.__module__ != module.__name__:
            continue
        index = obj._cache._cache_file._load_index() if hasattr(obj._cache, "_cache_file") else {}
        for key in index:
            try:
                obj.compile(key[0])
                loaded += 1
            except Exception as exc:
                failed.append(f"{module.__name__}.{name}{key[0]}: {exc!r}"[:200])
print(json.dumps({"loaded": loaded, "failed": failed, **cubelog.jit.LOADS}))
"""


def test_every_cached_cubelog_kernel_loads_the_light_way() -> None:
    """Every signature in the compile cache (precompile's and the suite's) loads through the
    shortcut in a new process: none falls back to numba's own load, none fails or aborts."""
    out = python_json(ALL_KERNELS, env=LIGHT)
    assert out["loaded"] >= 20 and not out["failed"]
    assert out["light"] == out["loaded"] and out["full"] == 0


SIMULATE = r"""
import dataclasses, json, sys
from cubelog.sim.scenario import builtin
from cubelog.sim.simulate import simulate
r = simulate(dataclasses.replace(builtin("hover-com"), seed=1, duration=2.0))
import cubelog.jit
mods = ("numba.np.arraymath", "scipy.linalg.cython_blas", "scipy.linalg")
flown = r.steps * r.dt_ns * 1e-9
print(json.dumps({"mods": [m in sys.modules for m in mods], "s": flown, **cubelog.jit.LOADS}))
"""


def test_the_simulator_loads_without_scipy_linalg() -> None:
    """The simulator's cached kernel uses numba's array functions: unpickling it imports their
    module, whose BLAS probe finds the preloaded ``cython_blas`` instead of running
    ``scipy.linalg``'s package (0.2-0.4 s of every ``cubelog simulate`` on a slow machine)."""
    for env in (LIGHT, FULL):
        out = python_json(SIMULATE, env=env)
        assert out["mods"] == [True, True, False], out
        assert out["s"] > 1.9


LEFT_ALONE = r"""
import json, sys
import numba
case = sys.argv[1]
from numba.core import caching
if case == "version":
    numba.__version__ = "0.1.0"
elif case == "shape":  # a numba whose load_overload does something else
    def load_overload(self, sig, target_context):
        return self._load_overload(sig, target_context)
    caching.Cache.load_overload = load_overload
before = caching.Cache.load_overload
import cubelog.jit
same = caching.Cache.load_overload is before
print(json.dumps([same, "scipy.linalg.cython_blas" in sys.modules]))
"""


def test_another_numba_is_left_as_it_is_and_gets_the_blas_preload() -> None:
    for case in ("version", "shape"):
        assert python_json(LEFT_ALONE, case, env=LIGHT) == [True, True], case


RUNTIME = r"""
import json, sys
from pathlib import Path
sys.path.insert(0, sys.argv[1])
import numpy as np
import cubelog.jit as jit
jit._cache_folder = lambda: Path(sys.argv[1]) / "runtime"  # the runtime's cache: this test's
if sys.argv[2] == "other-numba":  # an rtsys.initialize of another shape
    jit._INIT_NAMES = ()
import kern
s, c = kern.wsum(np.arange(1000.0), np.array([0.5, -1.0, 2.0]))  # np.cumsum allocates (NRT)

@jit.njit
def ramp(n):  # compiled after the runtime was set up (numba refreshes, links the runtime)
    out = np.zeros(n)
    for i in range(n):
        out[i] = 2.0 * i
    return out[1:]

from numba.core.runtime import rtsys
print(json.dumps({"s": s, "c": c, "ramp": float(ramp(100).sum()), "init": rtsys._init,
                  **jit.RUNTIME, **{f"load_{k}": v for k, v in jit.LOADS.items()}}))
"""


def test_the_runtime_is_compiled_once_then_read_from_the_cache(tmp_path: Path) -> None:
    """numba's runtime library: compiled and stored by the first cache lookup (a miss here), read
    from the cache by the next process; a damaged file or another numba compiles it as numba
    does. Kernels that allocate, and a compile after a cached runtime, work the same each time."""
    from cubelog.jit import _runtime_parts

    (tmp_path / "kern.py").write_text(KERNEL)
    (tmp_path / "runtime").mkdir()

    def run(case: str = "") -> dict:  # type: ignore[type-arg]
        return python_json(RUNTIME, str(tmp_path), case, env=LIGHT)  # type: ignore[no-any-return]

    miss = run()  # the runtime is compiled and stored, then the kernel misses and compiles
    assert miss["load_full"] == 1 and miss["compiled"] == 1 and miss["cached"] == 0
    files = list((tmp_path / "runtime").glob("cubelog-nrt-*.nbc"))
    assert len(files) == 1 and _runtime_parts(files[0].read_bytes()) is not None
    cached = run()  # the kernel loads light, the runtime from its file
    assert cached["load_light"] == 1 and cached["cached"] == 1 and cached["compiled"] == 0

    blob = bytearray(files[0].read_bytes())
    blob[len(blob) // 2] ^= 0xFF
    files[0].write_bytes(bytes(blob))
    assert _runtime_parts(bytes(blob)) is None
    damaged = run()
    assert damaged["compiled"] == 1 and damaged["cached"] == 0
    assert _runtime_parts(files[0].read_bytes()) is not None  # written again, intact
    other = run("other-numba")
    assert other["cached"] == other["compiled"] == 0 and other["load_light"] == 1

    want_c = float(np.arange(1000.0).sum())
    for out in (miss, cached, damaged, other):
        assert out["init"] is True
        assert out["s"] == miss["s"] and out["c"] == want_c
        assert out["ramp"] == float(2.0 * np.arange(1, 100).sum())

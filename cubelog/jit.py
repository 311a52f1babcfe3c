"""numba for cubelog's kernels: every kernel module takes ``njit`` (and ``prange``) from here, so
that two of numba's fixed costs stay out of every process, in a command and in a notebook alike.

- :func:`light_cache_loads`: a kernel loaded from numba's cache no longer makes numba import
  and register every lowering implementation it has first (a compile needs them, a cached
  kernel's machine code does not): ``benchmarks/bench_replay.py`` prints the demo replay with
  and without it (``replay_demo_s``, ``replay_demo_full_load_s``).
- :func:`init_runtime` (part of the light loads): numba's runtime library is compiled once and
  its machine code read from the cache after, instead of LLVM compiling it in every process
  (``benchmarks/bench_parse.py`` prints the cold read's memory with it and without it:
  ``rss_ratio_<format>``, ``rss_ratio_runtime_compiled_<format>``).
- :func:`preload_cython_blas`: when numba does refresh (it compiles, or the shortcut is not
  available), one of its array implementations checks that a BLAS is there with ``import
  scipy.linalg.cython_blas``. Python runs ``scipy/linalg/__init__.py`` first, which imports
  most of ``scipy.linalg`` and scipy's array-API layer (0.3 s warm, more on a busy machine),
  although the probe needs only the one extension module. The preload loads that extension
  module by itself and registers it under its own name, so the probe finds it; ``import
  scipy.linalg`` later runs the package as always and reuses the module (it is the same file,
  loaded once). numba calls BLAS and LAPACK through scipy's capsules; those imports are
  untouched.

Anything unexpected (no scipy, another numba, another layout) leaves everything as it was. A
leaf module: every layer may import it.
"""

from __future__ import annotations

import importlib.abc
import importlib.machinery
import importlib.util
import sys
from collections.abc import Sequence
from pathlib import Path
from types import ModuleType
from typing import Any

MODULE = "scipy.linalg.cython_blas"
PACKAGE = "scipy.linalg"
PROBING_MODULE = "numba.np.arraymath"
"""numba's module whose import probes for BLAS (``_check_blas``)."""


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


class _PreloadBeforeProbe(importlib.abc.MetaPathFinder):
    """Preload ``cython_blas`` when numba's array implementations are first imported after the
    light loads are installed: their import runs the BLAS probe. A cached kernel that used one
    of numba's array functions (the simulator's) imports that module as it is unpickled, on the
    light path as on numba's own."""

    armed = True

    def find_spec(
        self, fullname: str, path: Sequence[str] | None, target: ModuleType | None = None
    ) -> importlib.machinery.ModuleSpec | None:
        # disarmed, not removed: removing itself from sys.meta_path while the import system
        # walks that list would skip the finder after it
        if self.armed and fullname == PROBING_MODULE:
            self.armed = False
            preload_cython_blas()
        return None  # the module itself is found as always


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


# the numba release whose cache loading :func:`light_cache_loads` has been checked against
# (every cached cubelog kernel loaded through it: tests/test_jit_light.py); any other release
# loads as numba does
LIGHT_LOAD_VERSIONS = ("0.68.1",)
# the global names of numba's ``Cache.load_overload`` and a digest of those of
# ``CPUContext.load_additional_registries`` (what the refresh imports and registers) in that
# release, ``hashlib.sha256(" ".join(co_names).encode()).hexdigest()[:16]``: the shortcut is
# taken only when the installed numba's code has exactly this shape
_LOAD_NAMES = ("refresh", "_guard_against_spurious_io_errors", "_load_overload")
_REGISTRIES_DIGEST = "4d546b80a2ccc2bb"
# cache loads of this process by path: "light" (the shortcut), "full" (numba's own: a miss, then
# a compile, or a load that failed the shortcut)
LOADS = {"light": 0, "full": 0}


# the global names of numba's ``rtsys.initialize`` in that release (what setting up the runtime
# does): :func:`init_runtime` takes its library from the cache only when the code is exactly this
_INIT_NAMES = (
    "_init",
    "config",
    "NRT_STATS",
    "_nrt",
    "memsys_enable_stats",
    "c_helpers",
    "startswith",
    "ll",
    "add_symbol",
    "nrtdynmod",
    "compile_nrt_functions",
    "_library",
)
# how the runtime's library was set up in this process: "cached" (its machine code read from
# the cache), "compiled" (compiled here, and stored when the cache folder is writable)
RUNTIME = {"cached": 0, "compiled": 0}
_NRT_MAGIC = b"cubelog-nrt\x00"


def _digest(names: tuple[str, ...]) -> str:
    import hashlib

    return hashlib.sha256(" ".join(names).encode()).hexdigest()[:16]


def _cache_folder() -> Path | None:
    """Where numba caches a kernel of this module (the same rules: ``NUMBA_CACHE_DIR``, the
    source's ``__pycache__`` when writable, else a user cache folder); None when nowhere."""
    from numba.core import caching

    locators: list[Any] = caching.CacheImpl._locator_classes
    for cls in locators:
        loc = cls.from_function(init_runtime, __file__)
        if loc is not None:
            return Path(loc.get_cache_path())
    return None


def _runtime_blob(obj: bytes, bitcode: bytes) -> bytes:
    import hashlib
    import struct

    body = struct.pack("<QQ", len(obj), len(bitcode)) + obj + bitcode
    return _NRT_MAGIC + hashlib.sha256(body).digest() + body


def _runtime_parts(blob: bytes) -> tuple[bytes, bytes] | None:
    """The object code and bitcode of a stored runtime; None unless intact."""
    import hashlib
    import struct

    head = len(_NRT_MAGIC) + 32
    if len(blob) < head + 16 or not blob.startswith(_NRT_MAGIC):
        return None
    body = blob[head:]
    if hashlib.sha256(body).digest() != blob[len(_NRT_MAGIC) : head]:
        return None
    n_obj, n_bc = struct.unpack_from("<QQ", body)
    if 16 + n_obj + n_bc != len(body):
        return None
    return body[16 : 16 + n_obj], body[16 + n_obj :]


def init_runtime(ctx: Any) -> None:
    """Set up numba's runtime (NRT) as ``rtsys.initialize`` does, its library's machine code
    read from the cache when it is there.

    numba compiles the runtime's few LLVM functions in every process, which runs LLVM's
    optimiser and code generator for the first time: most of what a cold read adds to the
    process beside its arrays (``benchmarks/bench_parse.py`` prints ``rss_ratio_<format>``
    beside ``rss_ratio_runtime_compiled_<format>``). Here the compiled library is stored once,
    keyed by the numba and llvmlite versions, the CPU (numba's ``magic_tuple``) and the text of
    the runtime's IR, and later loaded as numba loads a cached kernel. Anything
    unexpected (another shape of ``rtsys.initialize``, a damaged file) goes through numba's own
    ``rtsys.initialize``; so does ``CUBELOG_NUMBA_RUNTIME_CACHE=0`` (the light loads stay).

    Args:
        ctx: numba's CPU target context.
    """
    import os

    from numba.core.compiler_lock import global_compiler_lock
    from numba.core.runtime import nrt, rtsys

    if rtsys._init:
        return
    with global_compiler_lock:
        if rtsys._init:
            return
        init = getattr(type(rtsys).initialize, "__wrapped__", None)
        code = getattr(init, "__code__", None)
        off = os.environ.get("CUBELOG_NUMBA_RUNTIME_CACHE", "") == "0"
        if off or code is None or code.co_names != _INIT_NAMES:
            rtsys.initialize(ctx)
            return
        try:
            library = _runtime_library(ctx, nrt)
        except Exception:  # numba's own set-up, as if the cache were not there
            library = None
        if library is None:
            rtsys.initialize(ctx)
            return
        rtsys._library = library
        rtsys._init = True


def _runtime_library(ctx: Any, nrt: ModuleType) -> Any:
    """The runtime's library (the body of ``rtsys.initialize``, with the cache)."""
    import hashlib
    import os

    import llvmlite
    import numba
    from llvmlite import binding as ll

    if nrt.config.NRT_STATS:
        nrt._nrt.memsys_enable_stats()
    for py_name, address in nrt._nrt.c_helpers.items():
        ll.add_symbol(py_name if py_name.startswith("_") else "NRT_" + py_name, address)
    ir_mod, library = nrt.nrtdynmod.create_nrt_module(ctx)
    codegen = ctx.codegen()
    key = hashlib.sha256(
        "\n".join(
            (numba.__version__, llvmlite.__version__, repr(codegen.magic_tuple()), str(ir_mod))
        ).encode()
    ).hexdigest()[:20]
    folder = _cache_folder()
    path = None if folder is None else folder / f"cubelog-nrt-{key}.nbc"
    parts = None
    if path is not None:
        try:
            parts = _runtime_parts(path.read_bytes())
        except OSError:
            parts = None
    if parts is not None:
        RUNTIME["cached"] += 1
        return codegen.unserialize_library((library.name, "object", parts))
    library.enable_object_caching()
    library.add_ir_module(ir_mod)
    library.finalize()
    RUNTIME["compiled"] += 1
    if path is not None:  # the library is in numba's engine now: storing it may only fail quietly
        tmp = path.with_name(f"{path.name}.{os.getpid()}.tmp")
        try:
            _, _, (obj, bitcode) = library.serialize_using_object_code()
            tmp.write_bytes(_runtime_blob(obj, bitcode))
            os.replace(tmp, path)
        except Exception:
            tmp.unlink(missing_ok=True)
    return library


def light_cache_loads() -> bool:
    """Load cached kernels without numba's registry refresh.

    Before numba loads a kernel from its cache it refreshes the CPU target: it initialises its
    runtime (NRT) and imports and registers every lowering implementation it has (numba.np,
    numba.cpython, numba.typed, ...), which a compile needs but a cached kernel's machine code
    does not (see ``replay_demo_full_load_s`` of ``benchmarks/bench_replay.py``). After this
    call a cache load initialises the runtime and the one module whose import gives compiled code
    a symbol (``numba.cpython.hashing``), then loads; a miss, or a load that fails, goes through
    numba's own path (refresh, load, compile), so nothing is ever compiled without the refresh.
    A cached kernel of one's own that calls BLAS imports numba's linear algebra, and with it
    ``scipy.linalg``, as it loads (no cubelog kernel does). A kernel that used one of numba's
    array functions imports their module as it loads; ``cython_blas`` is preloaded for that
    module's BLAS probe (:class:`_PreloadBeforeProbe`).

    Taken only for the numba versions in :data:`LIGHT_LOAD_VERSIONS` whose code has the expected
    shape; otherwise (or with ``CUBELOG_NUMBA_FULL_LOAD=1``) numba is left as it is.

    Returns:
        Whether the shortcut is installed now.
    """
    import os

    if os.environ.get("CUBELOG_NUMBA_FULL_LOAD", "") not in ("", "0"):
        return False
    try:
        import numba
        from numba.core import caching, cpu
    except Exception:
        return False
    if numba.__version__ not in LIGHT_LOAD_VERSIONS:
        return False
    cache = getattr(caching, "Cache", None)
    full = getattr(cache, "load_overload", None)
    registries = getattr(getattr(cpu, "CPUContext", None), "load_additional_registries", None)
    code = getattr(full, "__code__", None)
    head = getattr(registries, "__code__", None)
    if (
        cache is None
        or full is None
        or getattr(full, "_cubelog_light", False)
        or code is None
        or code.co_names != _LOAD_NAMES
        or head is None
        or _digest(head.co_names) != _REGISTRIES_DIGEST
    ):
        return False

    numbas_own: Any = full

    def load_overload(self: Any, sig: Any, target_context: Any) -> Any:
        cres = None
        try:
            init_runtime(target_context)
            import numba.cpython.hashing  # noqa: F401  (its import gives LLVM the hash secret)

            with self._guard_against_spurious_io_errors():
                cres = self._load_overload(sig, target_context)
        except Exception:
            cres = None
        if cres is None:  # a miss or a failed load: numba's own path (with its BLAS probe)
            LOADS["full"] += 1
            preload_cython_blas()
            return numbas_own(self, sig, target_context)
        LOADS["light"] += 1
        return cres

    load_overload._cubelog_light = True  # type: ignore[attr-defined]
    cache.load_overload = load_overload
    if PROBING_MODULE not in sys.modules:
        sys.meta_path.insert(0, _PreloadBeforeProbe())
    return True


if not light_cache_loads():
    preload_cython_blas()

from numba import njit, prange  # noqa: E402  (after the preload, on purpose)

__all__ = ["init_runtime", "light_cache_loads", "njit", "prange", "preload_cython_blas"]

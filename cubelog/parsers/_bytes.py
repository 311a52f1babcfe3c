"""Unaligned little- and big-endian loads from a ``uint8`` array, for the compiled decoders.

numba reads ``data[s]`` with a signed index through a check for negative indices (Python's
wrap-around), one per byte, so four byte reads combined with shifts stay four loads, four checks
and the shifts; the MAVLink decode kernels (:mod:`cubelog.parsers._mavcolumns`) spent most of
their time there. Each
function below is one unaligned machine load (and a byte swap for big-endian), with no check at
all: the caller guarantees ``0 <= s`` and ``s + width <= len(data)``.

With ``NUMBA_DISABLE_JIT`` they are plain Python functions doing the same.
"""

from __future__ import annotations

from typing import Any

import numpy as np

import cubelog.jit  # noqa: F401  (sets numba up before it is imported here)

# isort: split
from numba import config, types
from numba.extending import intrinsic

__all__ = ["load_u16", "load_u32", "load_u64", "load_u64_be", "readonly"]


def readonly(data: Any) -> Any:
    """``data`` (bytes, a buffer or a uint8 array of any shape) as a read-only uint8 array,
    without a copy.

    numba compiles a kernel once per argument type, and an array's writability is part of its
    type. A chunk of a log is bytes (read-only) or a decompression buffer (writable) depending on
    how the file stored it, so a kernel given both is compiled twice, the second time at a
    user's first file of the other kind. The decoders hand the message bytes over read-only
    through this: one specialization, the one ``python -m cubelog.precompile`` builds.
    """
    arr = data.view() if isinstance(data, np.ndarray) else np.frombuffer(data, dtype=np.uint8)
    arr.flags.writeable = False
    return arr


def _loader(width: int, big: bool) -> Any:
    from llvmlite import ir

    nbtype: Any = {2: types.uint16, 4: types.uint32, 8: types.uint64}[width]

    def typer(typingctx: Any, arr: Any, idx: Any) -> Any:
        if not (
            isinstance(arr, types.Array)
            and arr.dtype == types.uint8
            and arr.ndim == 1
            and arr.layout == "C"  # the load adds the index to the data pointer
            and isinstance(idx, types.Integer)
        ):
            return None

        def codegen(context: Any, builder: Any, sig: Any, args: Any) -> Any:
            ary = context.make_array(sig.args[0])(context, builder, args[0])
            i = context.cast(builder, args[1], sig.args[1], types.intp)
            ptr = builder.bitcast(builder.gep(ary.data, [i]), ir.IntType(width * 8).as_pointer())
            value = builder.load(ptr, align=1)
            return builder.bswap(value) if big else value

        return nbtype(arr, idx), codegen

    typer.__name__ = f"load_u{width * 8}{'_be' if big else ''}"
    return intrinsic(typer)


def _python_loader(width: int, big: bool) -> Any:
    dtype = np.dtype(f"{'>' if big else '<'}u{width}")

    def load(data: Any, s: Any) -> Any:
        return dtype.type(np.frombuffer(data[s : s + width].tobytes(), dtype)[0])

    return load


_make = _python_loader if getattr(config, "DISABLE_JIT", 0) else _loader
load_u16 = _make(2, False)
"""``load_u16(data, s)``: the little-endian uint16 at ``data[s:s + 2]``."""
load_u32 = _make(4, False)
"""``load_u32(data, s)``: the little-endian uint32 at ``data[s:s + 4]``."""
load_u64 = _make(8, False)
"""``load_u64(data, s)``: the little-endian uint64 at ``data[s:s + 8]``."""
load_u64_be = _make(8, True)
"""``load_u64_be(data, s)``: the big-endian uint64 at ``data[s:s + 8]``."""

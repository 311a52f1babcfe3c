"""The compiled byte helpers the MAVLink readers are built on: unaligned loads and the x25 CRC.

The loads are checked against numpy's own decoding of the same bytes at every alignment, and the
sliced x25 CRC against pymavlink's ``x25crc`` (the CRC the MAVLink tools check frames with) at
every length around the 8-byte slices, from every alignment.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from numba import njit
from pymavlink.generator.mavcrc import x25crc

from cubelog.parsers._bytes import load_u16, load_u32, load_u64, load_u64_be
from cubelog.parsers._mavframe import _x25


@njit(cache=False)
def _all_loads(data: np.ndarray, width: int, big: bool) -> np.ndarray:
    out = np.empty(data.shape[0] - width + 1, np.uint64)
    for s in range(out.shape[0]):
        if width == 2:
            out[s] = load_u16(data, s)
        elif width == 4:
            out[s] = load_u32(data, s)
        elif big:
            out[s] = load_u64_be(data, s)
        else:
            out[s] = load_u64(data, s)
    return out


@pytest.mark.parametrize(("width", "big"), [(2, False), (4, False), (8, False), (8, True)])
def test_loads_equal_numpy_at_every_offset(width: int, big: bool) -> None:
    data = np.random.default_rng(width).integers(0, 256, 200).astype(np.uint8)
    data[:16] = 0xFF  # the sign bit set: the loads are unsigned
    got = _all_loads(data, width, big)
    dt = np.dtype(f"{'>' if big else '<'}u{width}")
    want = [int(np.frombuffer(data[s : s + width].tobytes(), dt)[0]) for s in range(got.size)]
    assert got.tolist() == want


def test_loads_type_unsigned() -> None:
    @njit(cache=False)
    def signed(data: np.ndarray) -> tuple[int, int, int]:
        return np.int64(load_u16(data, 0)), np.int64(load_u32(data, 0)), load_u64(data, 0) > 0

    assert signed(np.full(8, 0xFF, np.uint8)) == (0xFFFF, 0xFFFFFFFF, True)


def test_x25_equals_pymavlink_for_every_length_and_alignment() -> None:
    rng = np.random.default_rng(0)
    data = rng.integers(0, 256, 300).astype(np.uint8)
    raw = data.tobytes()
    for start in range(9):
        for length in [*range(0, 34), 63, 64, 65, 255, 280]:
            extra = int(rng.integers(0, 256))
            ref = x25crc(raw[start : start + length])
            ref.accumulate(bytes([extra]))
            assert _x25(data, start, start + length, extra) == ref.crc, (start, length)


def test_loads_without_jit_are_the_same_functions_in_python() -> None:
    """With ``NUMBA_DISABLE_JIT`` the kernels run as Python, and the loads with them."""
    import os
    import subprocess
    import sys

    code = (
        "import numpy as np\n"
        "from cubelog.parsers._bytes import load_u16, load_u32, load_u64, load_u64_be\n"
        "d = np.arange(250, 200, -1, dtype=np.uint8)\n"
        "print(int(load_u16(d, 3)), int(load_u32(d, 5)), int(load_u64(d, 7)),"
        " int(load_u64_be(d, 1)))\n"
    )
    env = dict(os.environ, NUMBA_DISABLE_JIT="1")
    out = subprocess.run(
        [sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True
    )
    d = np.arange(250, 200, -1, dtype=np.uint8)
    want = [
        int.from_bytes(d[3:5].tobytes(), "little"),
        int.from_bytes(d[5:9].tobytes(), "little"),
        int.from_bytes(d[7:15].tobytes(), "little"),
        int.from_bytes(d[1:9].tobytes(), "big"),
    ]
    assert [int(x) for x in out.stdout.split()] == want


_DIGEST = """
import hashlib, sys
from pathlib import Path
import numpy as np
from cubelog.parsers import read_log

def digest(path):
    log = read_log(Path(path))
    h = hashlib.sha256()
    for name in sorted(log.topics):
        t = log.topics[name]
        h.update(name.encode() + t.time_ns.tobytes())
        for col in sorted(t.columns):
            h.update(col.encode() + np.ascontiguousarray(t.columns[col]).tobytes())
    h.update(repr(log.damage).encode())
    return h.hexdigest()

print(" ".join(digest(p) for p in sys.argv[1:]))
print(" ".join(" ".join(sorted(read_log(Path(p)).topics)) for p in sys.argv[1:]))
"""


def test_mavlink_readers_without_jit_read_the_same(tmp_path: Path) -> None:
    """The tlog and DataFlash scan and decode kernels run as plain Python with
    ``NUMBA_DISABLE_JIT`` (the loads' Python versions included) and read what the compiled
    kernels read, on the start of a real log of each (cut: the last record is truncated; both
    starts hold data records, DataFlash's scaled integers among them)."""
    import os
    import subprocess
    import sys

    real = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "real"
    files = []
    for src, n in (
        (real / "tlog" / "small.tlog", 30_000),
        (real / "dataflash" / "small.BIN", 80_000),
    ):
        dst = tmp_path / src.name
        dst.write_bytes(src.read_bytes()[:n])
        files.append(str(dst))
    runs = []
    for jit_off in ("0", "1"):
        env = dict(os.environ, NUMBA_DISABLE_JIT=jit_off)
        out = subprocess.run(
            [sys.executable, "-c", _DIGEST, *files],
            env=env,
            capture_output=True,
            text=True,
            check=True,
        )
        runs.append(out.stdout.splitlines())
    assert runs[0] == runs[1]
    topics = runs[0][1].split()
    assert "ATTITUDE" in topics and "IMU" in topics and "ATT" in topics  # data, not headers

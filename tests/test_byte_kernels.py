"""The compiled byte helpers the readers are built on: unaligned loads, the x25 CRC and the
decoding of cut lz4 frames.

The loads are checked against numpy's own decoding of the same bytes at every alignment, and the
sliced x25 CRC against pymavlink's ``x25crc`` (the CRC the MAVLink tools check frames with) at
every length around the 8-byte slices, from every alignment. The lz4 decoding is checked
against the lz4 library's own frames.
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


# ---------------------------------------------------------------- lz4 frames cut short


def _records(n: int, seed: int) -> bytes:
    """Bytes shaped like a ROS 1 chunk: repeated record headers around random doubles, with
    zero runs and short repeats between them (long matches with length bytes, and matches that
    overlap their own output)."""
    rng = np.random.default_rng(seed)
    parts = []
    for i in range(n):
        parts.append(b"\x04\x00\x00\x00op=\x02" + i.to_bytes(4, "little"))
        parts.append(rng.standard_normal(4).tobytes())
        if i % 97 == 0:
            parts.append(bytes(int(rng.integers(300, 3000))))  # a long match
        if i % 89 == 0:
            parts.append(b"ab" * int(rng.integers(20, 400)))  # a match at offset 2
    return b"".join(parts)


LZ4_SETTINGS = [
    {"block_size": 6},  # 1 MiB blocks, as roslz4 writes them
    {"block_size": 4, "block_linked": True},  # matches reach into the block before
    {"block_size": 4, "block_linked": False},  # every block on its own
    {"block_size": 4, "block_checksum": True, "content_checksum": True, "store_size": False},
    {"block_size": 7, "compression_level": 9},
]


def test_the_lz4_test_frames_hold_long_and_overlapping_matches() -> None:
    """The content below decodes through every rule: a sequence whose match needs length bytes
    (19 or more bytes) and one whose offset is shorter than its match."""
    import lz4.frame

    frame = lz4.frame.compress(_records(20_000, seed=1), block_size=6)
    src = np.frombuffer(frame, dtype=np.uint8)
    ip, end = 7 + 4, 7 + 4 + (int.from_bytes(frame[7:11], "little") & 0x7FFFFFFF)
    long = overlap = 0

    def length(n: int, at: int) -> tuple[int, int]:  # the token's 4 bits, then 255-runs
        if n == 15:
            while src[at] == 255:
                n += 255
                at += 1
            n += int(src[at])
            at += 1
        return n, at

    while ip < end:
        token = int(src[ip])
        lit, ip = length(token >> 4, ip + 1)
        ip += lit
        if ip >= end:
            break
        off = int(src[ip]) | int(src[ip + 1]) << 8
        ml, ip = length(token & 15, ip + 2)
        long += ml + 4 >= 19
        overlap += off < ml + 4
    assert long >= 5 and overlap >= 5, (long, overlap)


@pytest.mark.parametrize("settings", LZ4_SETTINGS)
def test_a_cut_lz4_frame_decodes_to_a_prefix_of_its_content(settings: dict[str, object]) -> None:
    """The lz4 library's own frames, cut anywhere: what comes back is the start of the original
    content, never less for a longer cut, about as much as the cut left (the library itself
    gives nothing of a block it does not hold whole), and all of it from the whole frame."""
    import lz4.frame

    from cubelog.parsers.lz4_prefix import lz4_frame_prefix

    content = _records(20_000, seed=1)
    frame = lz4.frame.compress(content, **settings)  # type: ignore[arg-type]
    assert lz4_frame_prefix(frame, len(content)) == content
    assert lz4_frame_prefix(frame, 1000) == content[:1000]
    got_before = 0
    for cut in np.linspace(7, len(frame) - 1, 120).astype(int):
        got = lz4_frame_prefix(frame[:cut], len(content))
        assert got == content[: len(got)], cut
        assert len(got) >= got_before, cut
        got_before = len(got)
    half = len(lz4_frame_prefix(frame[: len(frame) // 2], len(content)))
    assert 0.3 < half / len(content) < 0.7, half
    if settings["block_size"] == 6:  # one block: the library keeps nothing of the cut frame
        assert lz4.frame.LZ4FrameDecompressor().decompress(frame[: len(frame) // 2]) == b""


def test_a_cut_lz4_frame_of_stored_blocks_and_not_a_frame() -> None:
    import lz4.frame

    from cubelog.parsers.lz4_prefix import lz4_frame_prefix

    content = np.random.default_rng(2).bytes(300_000)  # incompressible: stored blocks
    frame = lz4.frame.compress(content, block_size=4)
    got = lz4_frame_prefix(frame[: len(frame) // 2], len(content))
    assert got == content[: len(got)] and len(got) > 0.45 * len(content)
    for junk in (b"", b"\x04\x22\x4d", b"\x04\x22\x4d\x18\x00\x40\x00", content[:100]):
        with pytest.raises(ValueError, match="LZ4 frame"):
            lz4_frame_prefix(junk, 100)


def test_a_cut_lz4_frame_claiming_a_huge_size_takes_what_its_bytes_can_fill() -> None:
    """A damaged chunk header may claim gigabytes: the output is sized by the bytes at hand."""
    import tracemalloc

    import lz4.frame

    from cubelog.parsers.lz4_prefix import lz4_frame_prefix

    content = _records(200, seed=4)
    frame = lz4.frame.compress(content, block_size=6)[:200]
    tracemalloc.start()
    try:
        got = lz4_frame_prefix(frame, 3 << 30)
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert got == content[: len(got)] and len(got) > 0
    assert peak < 1 << 20, peak


def test_a_cut_lz4_frame_of_a_highly_compressed_chunk_keeps_its_start() -> None:
    """Runs of zeros compress some 200 times: the output is sized for that (a bound too small
    for the bytes at hand would cut the decoding short)."""
    import lz4.frame

    from cubelog.parsers.lz4_prefix import lz4_frame_prefix

    rng = np.random.default_rng(6)
    content = b"".join(bytes(60_000) + rng.bytes(8) for _ in range(70))
    frame = lz4.frame.compress(content, block_size=7)
    assert len(frame) * 200 < len(content)
    got = lz4_frame_prefix(frame[: len(frame) // 2], 1 << 32)
    assert got == content[: len(got)] and len(got) > 0.45 * len(content), len(got)


_LZ4_FUZZ = r"""
import sys
import numpy as np
import lz4.frame
sys.path.insert(0, sys.argv[1])
from test_byte_kernels import LZ4_SETTINGS, _records
from cubelog.parsers.lz4_prefix import lz4_frame_prefix
rng = np.random.default_rng(5)
frames = [lz4.frame.compress(_records(300, seed=3), **s) for s in LZ4_SETTINGS]
n = 0
for k in range(3000):
    frame = bytearray(frames[k % len(frames)])
    cut = int(rng.integers(7, len(frame) + 1))
    for _ in range(int(rng.integers(0, 6))):
        frame[int(rng.integers(4, cut))] = int(rng.integers(0, 256))
    limit = int(rng.integers(0, 20_000))
    try:
        assert len(lz4_frame_prefix(bytes(frame[:cut]), limit)) <= limit
        n += 1
    except ValueError as exc:
        assert "LZ4 frame" in str(exc)
print(n)
"""


def test_a_damaged_lz4_frame_never_reads_or_writes_out_of_bounds(tmp_path: Path) -> None:
    """Changed bytes (not only cut ones) decode to something or to a ValueError, never to an
    index outside the input or the output: the decoder compiled with numba's bounds checks
    (a fresh cache, so nothing compiled without them is loaded) raises IndexError on any."""
    import os
    import subprocess
    import sys

    env = dict(os.environ, NUMBA_BOUNDSCHECK="1", NUMBA_CACHE_DIR=str(tmp_path / "cache"))
    here = str(Path(__file__).resolve().parent)
    proc = subprocess.run(
        [sys.executable, "-c", _LZ4_FUZZ, here],
        env=env,
        capture_output=True,
        text=True,
        timeout=600,
        check=False,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert int(proc.stdout.split()[-1]) > 1000  # most damaged frames still decode


def _frame_of(block: bytes) -> bytes:
    """An LZ4 frame (version 01, independent blocks, 64 KiB) of one compressed block."""
    return b"\x04\x22\x4d\x18\x60\x40\x82" + len(block).to_bytes(4, "little") + block


def test_an_lz4_match_before_the_output_start_stops_the_decoding() -> None:
    """A match whose offset reaches before the first output byte cannot come from a frame that
    was only cut: decoding stops at it with what came before (numba wraps a negative index
    even with bounds checks, so this is checked by value)."""
    from cubelog.parsers.lz4_prefix import lz4_frame_prefix

    ok = _frame_of(b"\x34XYZ\x03\x00" + b"\x10!")  # "XYZ", 8 bytes from 3 back, "!"
    assert lz4_frame_prefix(ok, 100) == b"XYZ" + b"XYZXYZXY" + b"!"
    assert lz4_frame_prefix(_frame_of(b"\x34XYZ\x04\x00" + b"\x10!"), 100) == b"XYZ"
    assert lz4_frame_prefix(_frame_of(b"\x34XYZ\x00\x00" + b"\x10!"), 100) == b"XYZ"
    assert lz4_frame_prefix(ok, 5) == b"XYZXY"

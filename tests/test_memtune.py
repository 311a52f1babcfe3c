"""Memory settings of long-log commands (``cubelog.memtune``): the kernel's huge-page mode is
read as Linux writes it, numpy's huge-page advice is dropped only where it stalls and only when
the user did not choose, and the settings hold in the process that asked (each case runs in its
own interpreter: the settings are process-wide)."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest
from helpers import hugepage_env, python_json

from cubelog.memtune import defrag_mode

PROBE = """
import json, sys
from cubelog.memtune import tune_memory
from numpy._core import multiarray
before = multiarray._get_madvise_hugepage()
done = tune_memory(defrag=sys.argv[1], free=None if sys.argv[2] == "none" else int(sys.argv[2]))
print(json.dumps({"before": before, "after": multiarray._get_madvise_hugepage(),
                  "advice_off": done.hugepage_advice_off}))
"""


def _probe(defrag: str, env_hugepage: str | None = None, free: str = "0") -> dict[str, bool]:
    return dict(python_json(PROBE, defrag, free, env=hugepage_env(env_hugepage)))


def test_defrag_mode_reads_the_bracketed_word(tmp_path: Path) -> None:
    f = tmp_path / "defrag"
    f.write_text("always defer defer+madvise [madvise] never\n")
    assert defrag_mode(f) == "madvise"
    f.write_text("[always] defer defer+madvise madvise never\n")
    assert defrag_mode(f) == "always"
    f.write_text("no mode here\n")
    assert defrag_mode(f) is None
    assert defrag_mode(tmp_path / "missing") is None


@pytest.mark.skipif(sys.platform != "linux", reason="huge-page advice is Linux's")
def test_stalling_defrag_drops_numpys_huge_page_advice() -> None:
    got = _probe("madvise")
    assert got["before"] is True  # numpy's default on Linux
    assert got["after"] is False and got["advice_off"] is True


@pytest.mark.skipif(sys.platform != "linux", reason="huge-page advice is Linux's")
def test_defrag_that_does_not_stall_keeps_the_advice() -> None:
    for mode in ("defer", "never"):
        got = _probe(mode)
        assert got["after"] is True and got["advice_off"] is False, mode


@pytest.mark.skipif(sys.platform != "linux", reason="huge-page advice is Linux's")
def test_the_users_own_numpy_setting_wins() -> None:
    got = _probe("madvise", env_hugepage="1")
    assert got["before"] is True and got["after"] is True and got["advice_off"] is False


COMMAND = """
import atexit, sys
from numpy._core import multiarray
import cubelog.memtune as memtune
import cubelog.parsers.pagealloc as pagealloc
memtune.defrag_mode = lambda *a: "madvise"  # a kernel whose huge-page faults compact...
pagealloc.free_hugepage_bytes = lambda *a: 0  # ...and no free huge-page block
atexit.register(lambda: print("advice", multiarray._get_madvise_hugepage()))
sys.argv = ["cubelog", "--version"]
from cubelog.cli.app import main
main()
"""


def test_every_command_starts_with_the_tuning() -> None:
    """The ``cubelog`` entry point tunes its process before any command runs (here where the
    tuning drops numpy's advice, which is on by default)."""
    out = subprocess.run(
        [sys.executable, "-c", COMMAND],
        capture_output=True,
        text=True,
        env=hugepage_env(None),
        check=True,
    )
    assert out.stdout.strip().splitlines()[-1] == "advice False"


@pytest.mark.skipif(sys.platform != "linux", reason="huge-page advice is Linux's")
def test_the_advice_is_kept_while_huge_page_blocks_are_free() -> None:
    plenty = _probe("madvise", free=str(16 << 30))
    assert plenty["after"] is True and plenty["advice_off"] is False
    for free in ("0", str(1 << 30), "none"):  # few free, or not known
        got = _probe("madvise", free=free)
        assert got["after"] is False and got["advice_off"] is True, free


def test_free_hugepage_bytes_sums_the_blocks_of_a_huge_page_and_more(tmp_path: Path) -> None:
    from cubelog.parsers.pagealloc import free_hugepage_bytes

    node0 = (
        "Node 0, zone      DMA      0      0      0      0      0      0      0      0      1"
        "      1      3\n"
        "Node 0, zone   Normal   6355  14822  16088  10085   5338   2452   1101    422      3"
        "      2   1415\n"
    )
    node1 = "Node 1, zone   Normal" + "      0" * 9 + "      1      1\n"
    info, size = tmp_path / "buddyinfo", tmp_path / "hpage_pmd_size"
    size.write_text("2097152\n")
    info.write_text(node0)
    got0 = free_hugepage_bytes(info, size)
    info.write_text(node0 + node1)
    got01 = free_hugepage_bytes(info, size)
    if os.sysconf("SC_PAGE_SIZE") == 4096:  # 2 MB and 4 MB blocks: orders 9 and 10
        assert got0 == (1 + 2) * (2 << 20) + (3 + 1415) * (4 << 20)
        assert got01 == (2 << 20) + (4 << 20)  # a fault is served from its own node: the least
    else:
        assert got0 is not None and got01 is not None and got01 <= got0
    info.write_text("garbage\n")
    assert free_hugepage_bytes(info, size) is None
    assert free_hugepage_bytes(tmp_path / "missing", size) is None

"""Memory settings of long-log commands (``cubelog.memtune``): the kernel's huge-page mode is
read as Linux writes it, numpy's huge-page advice is dropped only where it stalls and only when
the user did not choose, and the settings hold in the process that asked (each case runs in its
own interpreter: the settings are process-wide)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from cubelog.memtune import defrag_mode

PROBE = """
import json, sys
from cubelog.memtune import tune_memory
from numpy._core import multiarray
before = multiarray._get_madvise_hugepage()
done = tune_memory(defrag=sys.argv[1])
print(json.dumps({"before": before, "after": multiarray._get_madvise_hugepage(),
                  "advice_off": done.hugepage_advice_off}))
"""


def _probe(defrag: str, env_hugepage: str | None = None) -> dict[str, bool]:
    env = {k: v for k, v in os.environ.items() if k != "NUMPY_MADVISE_HUGEPAGE"}
    if env_hugepage is not None:
        env["NUMPY_MADVISE_HUGEPAGE"] = env_hugepage
    out = subprocess.run(
        [sys.executable, "-c", PROBE, defrag], capture_output=True, text=True, env=env, check=True
    )
    return dict(json.loads(out.stdout.strip().splitlines()[-1]))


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
atexit.register(lambda: print("advice", multiarray._get_madvise_hugepage()))
sys.argv = ["cubelog", "--version"]
from cubelog.cli.app import main
main()
"""


def test_every_command_starts_with_the_tuning() -> None:
    """The ``cubelog`` entry point tunes its process before any command runs."""
    from cubelog.memtune import STALLING_DEFRAG

    env = {k: v for k, v in os.environ.items() if k != "NUMPY_MADVISE_HUGEPAGE"}
    out = subprocess.run(
        [sys.executable, "-c", COMMAND], capture_output=True, text=True, env=env, check=True
    )
    stalls = defrag_mode() in STALLING_DEFRAG
    assert out.stdout.strip().splitlines()[-1] == f"advice {not stalls}"

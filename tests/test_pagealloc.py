"""numpy's huge-page advice is off while a ROS 2 bag is read (where the kernel's THP mode would
compact memory at each fault) and restored after, so that reading changes nothing in the user's
process; the user's ``NUMPY_MADVISE_HUGEPAGE`` choice is kept. Each case runs in its own
interpreter (the setting is process-wide)."""

from __future__ import annotations

import sys
from pathlib import Path

import pytest
from helpers import hugepage_env, python_json

ROS2_BAG = Path(__file__).resolve().parents[1] / "../shared/data/real/ros2"

PROBE = """
import json, sys
from pathlib import Path
from numpy._core import multiarray
from cubelog.parsers import pagealloc, ros2
pagealloc._mode[:] = [sys.argv[1]]  # the kernel's THP defrag mode, as if read from sysfs
free = None if sys.argv[4] == "none" else int(sys.argv[4])  # free bytes in huge-page blocks
pagealloc.free_hugepage_bytes = lambda *a, **k: free
multiarray._set_madvise_hugepage(sys.argv[2] == "on")
seen = []
orig = ros2.Reader._read
def spy(self, *a, **k):
    seen.append(multiarray._get_madvise_hugepage())
    with pagealloc.no_hugepage_advice():  # nested scope: restored only by the outer one
        pass
    seen.append(multiarray._get_madvise_hugepage())
    return orig(self, *a, **k)
ros2.Reader._read = spy
with ros2.Reader(Path(sys.argv[3])) as r:
    log = r.read()
print(json.dumps({"during": seen, "after": multiarray._get_madvise_hugepage(),
                  "messages": sum(len(t) for t in log.topics.values())}))
"""


def _bag() -> Path:
    bags = sorted(p for p in ROS2_BAG.iterdir() if p.is_dir() and (p / "metadata.yaml").is_file())
    if not bags:
        pytest.skip("no real ROS 2 bag")
    return bags[0]


def _probe(
    mode: str, start: str, env_hugepage: str | None = None, free: str = "0"
) -> dict[str, object]:
    return dict(python_json(PROBE, mode, start, str(_bag()), free, env=hugepage_env(env_hugepage)))


@pytest.mark.skipif(sys.platform != "linux", reason="huge-page advice is Linux's")
def test_read_drops_the_advice_and_restores_it() -> None:
    got = _probe("madvise", "on")
    assert got["during"] == [False, False]
    assert got["after"] is True
    assert isinstance(got["messages"], int) and got["messages"] > 0


@pytest.mark.skipif(sys.platform != "linux", reason="huge-page advice is Linux's")
def test_read_keeps_the_advice_while_huge_blocks_are_free_and_drops_it_when_unknown() -> None:
    plenty = _probe("madvise", "on", free=str(16 << 30))
    assert plenty["during"] == [True, True] and plenty["after"] is True
    unknown = _probe("madvise", "on", free="none")
    assert unknown["during"] == [False, False] and unknown["after"] is True


@pytest.mark.skipif(sys.platform != "linux", reason="huge-page advice is Linux's")
def test_read_keeps_an_advice_already_off() -> None:
    got = _probe("madvise", "off")
    assert got["during"] == [False, False]
    assert got["after"] is False


@pytest.mark.skipif(sys.platform != "linux", reason="huge-page advice is Linux's")
def test_advice_kept_where_faults_do_not_stall_or_the_user_chose() -> None:
    for mode in ("defer", "never"):
        got = _probe(mode, "on")
        assert got["during"] == [True, True] and got["after"] is True
    got = _probe("madvise", "on", env_hugepage="1")
    assert got["during"] == [True, True] and got["after"] is True

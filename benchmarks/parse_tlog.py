"""Benchmark: cubelog's MAVLink tlog reader against pymavlink's per-message ``recv_match()`` loop.

Run: ``python benchmarks/parse_tlog.py [n_messages] [workdir]``; prints the result as JSON.
See ``_mavlink_bench.py``.
"""

from __future__ import annotations

import json
import sys
import tempfile
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parent))

import _mavlink_bench


def run(n_messages: int, workdir: Path) -> dict[str, Any]:
    """Write a synthetic MAVLink tlog log and time both readers on it (``_mavlink_bench.run``)."""
    return _mavlink_bench.run(n_messages, workdir, fmt="tlog")


if __name__ == "__main__":
    n_arg = int(sys.argv[1]) if len(sys.argv) > 1 else 1_000_000
    wd = Path(sys.argv[2]) if len(sys.argv) > 2 else Path(tempfile.mkdtemp(prefix="cubelog-bench-"))
    print(json.dumps(run(n_arg, wd), indent=2))

"""Benchmark: cubelog's ROS 1 bag reader against rosbags' per-message path, on one file.

Run: ``python benchmarks/parse_ros1.py [n_messages] [workdir]``; prints the result as JSON.
See ``_rosbag_bench.py``.
"""

from __future__ import annotations

import json
import sys
import tempfile
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parent))

import _rosbag_bench


def run(n_messages: int, workdir: Path) -> dict[str, Any]:
    """Write a synthetic ROS 1 bag and time both readers on it (see ``_rosbag_bench.run``)."""
    return _rosbag_bench.run(n_messages, workdir, ros1=True)


if __name__ == "__main__":
    count = int(sys.argv[1]) if len(sys.argv) > 1 else 1_000_000
    if len(sys.argv) > 2:
        result = run(count, Path(sys.argv[2]))
    else:
        with tempfile.TemporaryDirectory() as d:
            result = run(count, Path(d))
    print(json.dumps(result, indent=2))

"""docs/vehicle.md runs as written: its TOML blocks are saved under the name on their first line
(as the text says), then its ```sh lines and ```python blocks run in that folder, in order."""

from __future__ import annotations

import os
import re
import shlex
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
DOC = REPO / "docs" / "vehicle.md"
BIN = Path(sys.executable).parent


def blocks(lang: str) -> list[str]:
    """The doc's fenced code blocks of one language, in order."""
    return re.findall(rf"^```{lang}\n(.*?)^```", DOC.read_text(encoding="utf-8"), re.S | re.M)


def _run(args: list[str], cwd: Path) -> subprocess.CompletedProcess[str]:
    env = dict(os.environ)
    env["PATH"] = f"{BIN}{os.pathsep}{env.get('PATH', '')}"
    env["CUBELOG_NO_PROGRESS"] = "1"
    return subprocess.run(
        args, cwd=cwd, env=env, capture_output=True, text=True, timeout=600, check=False
    )


def test_vehicle_doc_blocks_run_as_written(tmp_path: Path) -> None:
    tomls = blocks("toml")
    assert len(tomls) >= 2 and len(blocks("python")) >= 2 and blocks("sh")
    for block in tomls:
        first = block.splitlines()[0]
        assert first.startswith("# ") and first.endswith(".toml"), first
        (tmp_path / first[2:].strip()).write_text(block, encoding="utf-8")
    for block in blocks("python"):
        proc = _run([sys.executable, "-c", block], tmp_path)
        assert proc.returncode == 0, proc.stderr[-3000:]
    out = []
    for block in blocks("sh"):
        for line in block.splitlines():
            cmd = line.split("#", 1)[0].strip()
            if not cmd:
                continue
            proc = _run(shlex.split(cmd), tmp_path)
            assert proc.returncode == 0, f"{cmd}: {proc.stderr[-2000:]}"
            assert "Traceback" not in proc.stderr
            out.append(proc.stdout + proc.stderr)
    joined = "\n".join(out)
    # what the text says the commands print
    assert "CoM truth       [+21.6, +0.0, -14.2] mm" in joined
    assert "caveat:" in joined and "works hardest" in joined
    assert "vehicle tilt-quad (generic): 4 thrusters, 2 servos" in joined

"""The README's code runs as written, in a fresh interpreter, as a user would run it.

Every ```sh block line is run in a temporary folder (except those that take minutes: ``make``,
which builds a venv and runs the whole suite, and ``cubelog bench --runs 20``), then every
```python block runs there with ``python -c``: it reads the files the sh lines wrote.
The notebook API is also checked under every import order: ``cubelog.replay`` and
``cubelog.compare`` stay the functions even after their subpackages are imported.
"""

from __future__ import annotations

import os
import re
import shlex
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
README = REPO / "README.md"
BIN = Path(sys.executable).parent
SLOW = ("make ", "cubelog bench")
"""sh lines not run here: ``make`` sets up a venv and runs the suite, the bench takes minutes."""


def blocks(lang: str) -> list[str]:
    """The README's fenced code blocks of one language, in order."""
    text = README.read_text(encoding="utf-8")
    return re.findall(rf"^```{lang}\n(.*?)^```", text, flags=re.S | re.M)


def _env() -> dict[str, str]:
    env = dict(os.environ)
    env["PATH"] = f"{BIN}{os.pathsep}{env.get('PATH', '')}"
    env["MPLBACKEND"] = "Agg"
    env["CUBELOG_NO_PROGRESS"] = "1"
    return env


def _run(args: list[str], cwd: Path, timeout: float = 300) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        args, cwd=cwd, env=_env(), capture_output=True, text=True, timeout=timeout, check=False
    )


def test_readme_has_the_blocks_this_test_runs() -> None:
    sh = [ln for b in blocks("sh") for ln in b.splitlines() if ln.strip()]
    assert any(ln.startswith("cubelog simulate") for ln in sh)
    assert len(blocks("python")) >= 1
    assert "cubelog.replay(log" in blocks("python")[0]


def test_readme_sh_and_python_blocks_run_as_written(tmp_path: Path) -> None:
    ran = []
    for block in blocks("sh"):
        for line in block.splitlines():
            cmd = line.split("#", 1)[0].strip()
            if not cmd or cmd.startswith(SLOW):
                continue
            proc = _run(shlex.split(cmd), tmp_path)
            assert proc.returncode == 0, f"{cmd}: exit {proc.returncode}\n{proc.stderr[-2000:]}"
            assert "Traceback" not in proc.stderr, f"{cmd}:\n{proc.stderr[-2000:]}"
            ran.append(cmd)
    assert any(c.startswith("cubelog replay h.mcap --check") for c in ran)
    assert (tmp_path / "h.mcap").is_file()
    for block in blocks("python"):
        proc = _run([sys.executable, "-c", block], tmp_path)
        assert proc.returncode == 0, f"README python block failed:\n{proc.stderr[-3000:]}"
    html = tmp_path / "h.html"
    assert html.is_file() and html.stat().st_size > 10_000
    assert "<html" in html.read_text(encoding="utf-8")[:2000].lower()


# Each snippet imports something first, then uses the documented API on a short simulated log.
IMPORTS_FIRST = (
    "",
    "import cubelog.replay",
    "import cubelog.compare",
    "import cubelog.replay.run, cubelog.compare.compare",
    "from cubelog.replay.run import NO_TRUTH",
    "from cubelog.compare import Comparison",
    "import cubelog.api",
    "import cubelog.reports",
    "from cubelog import replay, compare",
    "import cubelog.replay.run as run_module",
    "import cubelog.compare.metrics as metrics_module",
)


@pytest.fixture(scope="module")
def short_log(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("readme") / "short.mcap"
    proc = _run(
        ["cubelog", "simulate", "--duration", "25", "--seed", "2", "--out", str(path)],
        path.parent,
    )
    assert proc.returncode == 0, proc.stderr
    return path


# where the documented calls also run on the log (elsewhere the names are checked to be the
# very functions those calls use: the import order cannot change what they do)
CALLED_AFTER = ("", "import cubelog.replay.run, cubelog.compare.compare")


@pytest.mark.parametrize("first", IMPORTS_FIRST)
def test_api_works_whatever_was_imported_first(first: str, short_log: Path) -> None:
    calls = [
        f"log = cubelog.load({str(short_log)!r})",
        "esc = cubelog.replay(log, 'esc')",
        "cmp = cubelog.compare(log, ['esc', 'kf'])",
        "assert esc.summary['estimator'] == 'esc', esc.summary",
        "assert list(cmp.metrics) == ['esc', 'kf'], cmp.metrics",
    ]
    code = "\n".join(
        [
            first,
            "import cubelog",
            "import cubelog.api as api",
            # the subpackages imported after the first load must not shadow the functions
            "import cubelog.replay, cubelog.compare",
            "assert cubelog.replay.__wrapped__ is api.replay, cubelog.replay",
            "assert cubelog.compare.__wrapped__ is api.compare, cubelog.compare",
            "assert cubelog.load is api.load",
            *(calls if first in CALLED_AFTER else []),
            "from cubelog.replay import replay as lib_replay",
            "assert lib_replay.__module__ == 'cubelog.replay.run'",
            "assert cubelog.replay.__module__ == 'cubelog.api'",
            # and the subpackages' members stay reachable through the same names
            "import cubelog.replay.run as rr, cubelog.compare.metrics as mm",
            "assert rr.NO_TRUTH == 'none' and callable(mm.estimator_metrics)",
            "assert cubelog.replay.run is rr and cubelog.compare.metrics is mm",
            "print('ok')",
        ]
    )
    proc = _run([sys.executable, "-c", code], short_log.parent, timeout=120)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert proc.stdout.strip().endswith("ok")

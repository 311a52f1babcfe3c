"""The CLI's exit without the interpreter's teardown still does what a normal exit does: thread
pools stop, atexit handlers run (temporary folders removed), output is flushed, the exit code
is kept; under a profiler the exit is the normal one, so the profile is written."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

LEAVE = r"""
import sys, tempfile, concurrent.futures as cf
pool = cf.ThreadPoolExecutor(2)
pool.submit(lambda: 1).result()  # an idle pool, never shut down
d = tempfile.TemporaryDirectory(prefix="cubelog-leave-")
open(sys.argv[1], "w").write(d.name)
sys.stdout.write("last words, no newline")
from cubelog.cli.app import leave
leave(3)
"""


def test_leave_finishes_like_a_normal_exit(tmp_path: Path) -> None:
    note = tmp_path / "tmpdir.txt"
    proc = subprocess.run(
        [sys.executable, "-c", LEAVE, str(note)], capture_output=True, text=True, timeout=60
    )
    assert proc.returncode == 3
    assert proc.stdout == "last words, no newline"
    assert not Path(note.read_text()).exists()  # the TemporaryDirectory finalizer ran


def test_a_profiled_command_still_writes_its_profile(tmp_path: Path) -> None:
    prof = tmp_path / "version.prof"
    proc = subprocess.run(
        [sys.executable, "-m", "cProfile", "-o", str(prof), "-m", "cubelog.cli", "--version"],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode == 0, proc.stderr
    assert prof.stat().st_size > 0

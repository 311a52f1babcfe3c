"""The CLI's exit without the interpreter's teardown still does what a normal exit does: thread
pools stop, atexit handlers run (temporary folders removed), output is flushed, the exit code
is kept; under a profiler the exit is the normal one, so the profile is written. And a command
run inside the test process (how most of the suite runs commands) says what the process says."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

from helpers import run_cli, run_cli_process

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


def test_a_command_in_this_process_says_what_the_process_says(
    hover_mcap: Path, real_dir: Path, tmp_path: Path
) -> None:
    """The suite runs most commands in its own process (``helpers.run_cli``, through
    ``cubelog.cli.app.run``): for a result, a table, a usage error, a bad file and a warning,
    that gives the exit code, stdout and stderr of ``cubelog`` in a new process."""
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(b"\x89MCAP0\r\n" + bytes(100))
    tilt = real_dir / "ros1" / "tilt_laser.bag"  # custom types: MCAP cannot carry them all
    cases = [
        ("replay", hover_mcap, "--json"),
        ("info", real_dir / "ulog" / "sample.ulg"),
        ("replay", hover_mcap, "--sweep", "g1=x"),
        ("compare", hover_mcap, "-e", "esc,magic"),
        ("info", bad),
        ("convert", tilt, tmp_path / "tilt.mcap", "--to", "mcap", "-q"),
        ("replay",),
        (),
    ]
    seen = []
    for args in cases:
        here, there = run_cli(*args), run_cli_process(*args)
        seen.append(here.stderr)
        assert here.stdout or here.stderr, args
        assert here.returncode == there.returncode, args
        assert here.stdout == there.stdout, args
        assert here.stderr == there.stderr, args
    assert "cubelog: warning:" in seen[5]  # the convert's: what MCAP cannot carry

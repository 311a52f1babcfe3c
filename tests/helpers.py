"""Shared by the tests: mutated inputs for fuzzing, random cubelog-schema topics, and probes
run in an interpreter of their own (for process-wide settings)."""

from __future__ import annotations

import contextlib
import io
import json
import os
import subprocess
import sys
import time
import warnings
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path
from typing import Any

import numpy as np
from hypothesis import strategies as st

from cubelog import schema
from cubelog.errors import LogFormatError
from cubelog.parsers.base import ParsedLog
from cubelog.table import Topic

OPS = ("flip", "flip", "cut", "splice", "zero")
# examples per format fuzz test; CUBELOG_FUZZ_EXAMPLES=5000 (say) for a longer search
FUZZ_EXAMPLES = int(os.environ.get("CUBELOG_FUZZ_EXAMPLES", "500"))


def mutations(
    bases: Sequence[bytes], splice_max: int = 2000, ops: Sequence[str] = OPS
) -> st.SearchStrategy[bytes]:
    """A strategy of damaged copies of ``bases``: 1 to 4 of bit flips, cuts (truncation),
    zeroed runs and spliced-in copies of other parts (up to ``splice_max`` bytes)."""

    @st.composite
    def mutated(draw: st.DrawFn) -> bytes:
        base = bytearray(draw(st.sampled_from(list(bases))))
        for _ in range(draw(st.integers(1, 4))):
            op = draw(st.sampled_from(list(ops)))
            if not base:
                break
            i = draw(st.integers(0, len(base) - 1))
            if op == "flip":
                base[i] ^= 1 << draw(st.integers(0, 7))
            elif op == "cut":
                base = base[:i]
            elif op == "zero":
                j = min(len(base), i + draw(st.integers(1, 64)))
                base[i:j] = bytes(j - i)
            else:
                j = draw(st.integers(0, len(base) - 1))
                k = min(len(base), j + draw(st.integers(1, splice_max)))
                base[i:i] = base[j:k]
        return bytes(base)

    return mutated()


def schema_topics(n: int, seed: int = 0, t0: int = 1_760_000_000_123_456_789) -> list[Topic]:
    """Every cubelog-schema topic with random values (quaternions of unit norm): ``n`` IMU
    messages, n/5 of the others."""
    rng = np.random.default_rng(seed)
    out = []
    for k, spec in enumerate(schema.TOPICS):
        m = n if spec.name == "/imu" else max(1, n // 5)
        t = t0 + np.cumsum(rng.integers(1_000, 3_000_000, m)) + k
        cols = {f: rng.normal(scale=3.0, size=m) for f in spec.fields}
        quat = [f for f in spec.fields if f.rsplit(".", 1)[-1] in "xyzw" and "orient" in f]
        quat = quat or [f for f in spec.fields if f.startswith("quaternion.")]
        if len(quat) == 4:  # attitudes are unit quaternions (cubelog rejects others)
            norm = np.sqrt(sum(cols[f] ** 2 for f in quat))
            for f in quat:
                cols[f] = cols[f] / norm
        out.append(Topic(spec.name, spec.type, t.astype(np.int64), cols, spec.frame_id))
    return out


def read_survives(reader: Any, path: Path, data: bytes) -> ParsedLog | None:
    """Write ``data`` to ``path`` and read it with ``reader`` (a format's ``Reader`` class): only
    :class:`LogFormatError` may escape, the read finishes within 10 s, and every topic's columns
    are as long as its timestamps. Returns the log, or None when the reader refused the input."""
    path.write_bytes(data)
    t0 = time.perf_counter()
    try:
        with reader(path) as r:
            log: ParsedLog = r.read()
    except LogFormatError:
        return None
    finally:
        assert time.perf_counter() - t0 < 10
    for topic in log.topics.values():
        assert len(topic.time_ns) == topic.count
        for col in topic.columns.values():
            assert len(col) == topic.count
    return log


def assert_prefix_of(log: ParsedLog, whole: ParsedLog) -> int:
    """Every topic of ``log`` (a damaged file's read) is the start of the same topic of
    ``whole`` (the intact file's): times and every column. Returns the messages in ``log``."""
    for name, topic in log.topics.items():
        full = whole.topics[name]
        np.testing.assert_array_equal(topic.time_ns, full.time_ns[: len(topic)], err_msg=name)
        for k, col in topic.columns.items():
            np.testing.assert_array_equal(col, full.columns[k][: len(topic)], err_msg=k)
    return sum(len(t) for t in log.topics.values())


BYTE_OPS = st.lists(
    st.one_of(
        st.tuples(st.just("flip"), st.integers(0, 8191), st.integers(0, 7)),
        st.tuples(st.just("cut"), st.integers(0, 8191), st.just(0)),
        st.tuples(st.just("splice"), st.integers(0, 8191), st.integers(0, 8191)),
        st.tuples(st.just("junk"), st.integers(0, 8191), st.integers(1, 64)),
    ),
    min_size=1,
    max_size=6,
)
"""Edit lists for :func:`apply_ops`: (op, position, argument), 1 to 6 of them."""


def apply_ops(
    data: bytes, ops: list[tuple[str, int, int]], junk: Callable[[int, int], bytes]
) -> bytes:
    """Apply :data:`BYTE_OPS` edits: bit flips, a cut, a spliced copy of 300 bytes from
    elsewhere, and format-shaped junk ``junk(position, argument)`` inserted."""
    b = bytearray(data)
    for op, a, c in ops:
        if not b:
            break
        a %= len(b)
        if op == "flip":
            b[a] ^= 1 << c
        elif op == "cut":
            b = b[:a]
        elif op == "splice":
            c %= len(b)
            b[a:a] = b[c : c + 300]
        else:
            b[a:a] = junk(a, c)
    return bytes(b)


ROUNDTRIP_SIGNALS = (
    "gyro",
    "accel",
    "attitude",
    "position",
    "thrust_cmd",
    "servo_cmd",
    "servo_meas",
    "wrench_des",
    "dither",
    "com_est",
    "com_true",
)
"""The canonical signals a cubelog log carries, compared after a conversion or a round trip."""


def python_json(code: str, *args: str, env: dict[str, str]) -> Any:
    """What ``python -c code args...`` printed as JSON on its last line (it must succeed)."""
    proc = subprocess.run(
        [sys.executable, "-c", code, *args], capture_output=True, text=True, env=env
    )
    assert proc.returncode == 0, proc.stderr[-2000:]
    return json.loads(proc.stdout.strip().splitlines()[-1])


def hugepage_env(choice: str | None) -> dict[str, str]:
    """This environment with the user's ``NUMPY_MADVISE_HUGEPAGE`` set to ``choice`` (None:
    not set)."""
    env = {k: v for k, v in os.environ.items() if k != "NUMPY_MADVISE_HUGEPAGE"}
    if choice is not None:
        env["NUMPY_MADVISE_HUGEPAGE"] = choice
    return env


CLI_ENV = {"CUBELOG_NO_PROGRESS": "1", "COLUMNS": "250"}
"""What every command run by a test sees on top of the environment: no progress bar, and
usage text that does not wrap."""


class _Stream(io.TextIOWrapper):
    """A captured standard stream: text over bytes (``.buffer`` works), never a terminal."""

    def __init__(self) -> None:
        super().__init__(io.BytesIO(), encoding="utf-8", newline="", write_through=True)

    def value(self) -> str:
        self.flush()
        raw = self.buffer
        assert isinstance(raw, io.BytesIO)
        return raw.getvalue().decode("utf-8", errors="replace")


@contextlib.contextmanager
def _python_warnings() -> Iterator[None]:
    """Python's warnings shown on (the captured) stderr as a new interpreter shows them (its
    default filters), not collected by pytest: a stray warning line counts against a command's
    output as it would for a user."""
    with warnings.catch_warnings():
        warnings.resetwarnings()
        warnings.simplefilter("default")
        for category in (DeprecationWarning, PendingDeprecationWarning, ImportWarning):
            warnings.filterwarnings("ignore", category=category)
        warnings.filterwarnings("ignore", category=ResourceWarning)
        warnings.showwarning = warnings._showwarning_orig  # type: ignore[attr-defined]
        yield


def run_cli(
    *args: str | Path, cwd: Path | None = None, env: dict[str, str] | None = None
) -> subprocess.CompletedProcess[str]:
    """``cubelog ARGS`` run in this process: the command's own dispatch
    (:func:`cubelog.cli.app.run`: the same parsing, verbs, one-line errors and exit codes) with
    stdout and stderr captured, in ``cwd``, with ``env`` set on top of :data:`CLI_ENV` for the
    call. A new interpreter per command costs 1-2 s of imports and kernel loads on a slow
    machine; what only a process shows (the exit path, memory tuning, a terminal) is tested
    with :func:`run_cli_process`. An exception a command lets escape fails the test with its
    traceback, where a process would print it."""
    from cubelog.cli.app import run

    out, err = _Stream(), _Stream()
    saved = dict(os.environ)
    here = os.getcwd()
    try:
        os.environ.update({**CLI_ENV, **(env or {})})
        if cwd is not None:
            os.chdir(cwd)
        with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err), _python_warnings():
            try:
                code = run([str(a) for a in args])
            except SystemExit as exc:  # a verb that exits by itself, as the interpreter would
                if isinstance(exc.code, int) or exc.code is None:
                    code = exc.code or 0
                else:
                    err.write(f"{exc.code}\n")
                    code = 1
    finally:
        os.chdir(here)
        os.environ.clear()
        os.environ.update(saved)
    return subprocess.CompletedProcess(["cubelog", *map(str, args)], code, out.value(), err.value())


def run_cli_process(
    *args: str | Path,
    cwd: Path | None = None,
    env: dict[str, str] | None = None,
    timeout: float = 600,
) -> subprocess.CompletedProcess[str]:
    """``python -m cubelog.cli ARGS`` in a new process (as :func:`run_cli`, for what only a
    process shows)."""
    return subprocess.run(
        [sys.executable, "-m", "cubelog.cli", *map(str, args)],
        capture_output=True,
        text=True,
        timeout=timeout,
        cwd=cwd,
        env={**os.environ, **CLI_ENV, **(env or {})},
        check=False,
    )

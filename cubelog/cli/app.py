"""The ``cubelog`` command line: the Typer app, its consoles, and the entry point.

Only the CLI turns library errors into one-line messages and exit codes:
0 success, 1 a check that did not pass, 2 bad input (file, format, arguments).
Every verb lives in its own module of this package (registered on :data:`app` when
:mod:`cubelog.cli` is imported); heavy libraries are imported inside the verb that needs them.
"""

from __future__ import annotations

import os
import sys
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager, suppress
from typing import Annotated, NoReturn

import typer
from rich.console import Console

from cubelog.version import __version__

app = typer.Typer(
    name="cubelog",
    help="Flight-log analysis and offline ESC centre-of-mass estimator replay for "
    "fully-actuated multirotors.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)

err_console = Console(stderr=True)
# Tables keep their columns when piped or captured (rich assumes 80 columns there).
out_console = Console(width=None if sys.stdout.isatty() else 160)


def error_line(message: str) -> None:
    """Write ``cubelog: error: message`` as exactly one line on stderr."""
    sys.stderr.write("cubelog: error: " + " ".join(str(message).split()) + "\n")
    sys.stderr.flush()


def fail(message: str, code: int = 2) -> NoReturn:
    """Print one line to stderr and exit."""
    error_line(message)
    raise typer.Exit(code)


@contextmanager
def progress_bar(label: str, quiet: bool) -> Iterator[Callable[[int, int], None] | None]:
    """A rich progress bar on a terminal; nothing when piped or quiet."""
    if quiet or not sys.stderr.isatty() or os.environ.get("CUBELOG_NO_PROGRESS"):
        yield None
        return
    from rich.progress import BarColumn, Progress, TextColumn, TimeRemainingColumn

    with Progress(
        TextColumn(label),
        BarColumn(),
        TextColumn("{task.percentage:>3.0f}%"),
        TimeRemainingColumn(),
        console=err_console,
        transient=True,
    ) as prog:
        task = prog.add_task(label, total=None)

        def update(done: int, total: int) -> None:
            prog.update(task, completed=done, total=total)

        yield update


def _version(value: bool) -> None:
    if value:
        out_console.print(f"cubelog {__version__}", highlight=False)
        raise typer.Exit()


@app.callback()
def _main(
    version: Annotated[
        bool,
        typer.Option("--version", callback=_version, is_eager=True, help="Show the version."),
    ] = False,
) -> None:
    """cubelog: flight logs in, estimates and reports out."""


def leave(code: int) -> NoReturn:
    """End the process with ``code``, skipping the interpreter's teardown when nothing watches.

    Python's teardown frees numba's compiled code and its typing registries one object at a
    time: some 0.2 s after every command that ran a kernel. What teardown does that a command
    relies on is done here first, in the interpreter's order: ``threading``'s exit hooks and
    the join of the other non-daemon threads (``threading._shutdown``, as at a normal exit:
    thread pools are told to stop first, so idle workers do not block), then the ``atexit``
    handlers (logging, temporary folders, process pools), then the standard streams are
    flushed; then ``os._exit``. Under a tracer or a profiler (coverage, ``python -m cProfile``),
    or off the main thread, this is a plain ``sys.exit``, so that they write their results.
    A file object left open is not flushed by ``os._exit``: every writer closes its files
    before the command returns (they all write inside ``with`` blocks).
    """
    import threading

    shutdown = getattr(threading, "_shutdown", None)
    watched = sys.gettrace() is not None or sys.getprofile() is not None
    if watched or shutdown is None or threading.current_thread() is not threading.main_thread():
        sys.exit(code)
    import atexit

    shutdown()
    atexit._run_exitfuncs()
    for stream in (sys.stdout, sys.stderr):
        with suppress(OSError, ValueError):  # a closed pipe (| head): nothing more to write
            stream.flush()
    os._exit(code)


def _dispatch(argv: Sequence[str] | None) -> tuple[int, bool]:
    """Run the app on ``argv`` (None: the process's arguments): the exit code, and whether the
    process may end the fast way (:func:`leave`; errors exit the ordinary way)."""
    try:  # typer >= 0.20 vendors click
        from typer._click import exceptions as cx
    except ImportError:  # pragma: no cover - older typer depends on click
        from click import exceptions as cx  # type: ignore[no-redef]

    exits: tuple[type[BaseException], ...] = (typer.Exit,)
    if hasattr(cx, "Exit"):
        exits = (*exits, cx.Exit)
    args = None if argv is None else [str(a) for a in argv]
    try:
        rc = app(args=args, prog_name="cubelog", standalone_mode=False)
    except cx.UsageError as exc:
        if type(exc).__name__ == "NoArgsIsHelpError":
            sys.stdout.write(exc.format_message() if exc.ctx is None else exc.ctx.get_help())
            sys.stdout.write("\n")
            return 0, False
        hint = ""
        if exc.ctx is not None:
            hint = f" (see '{exc.ctx.command_path} --help')"
        error_line(exc.format_message() + hint)
        return 2, False
    except exits as exc:
        return int(getattr(exc, "exit_code", 0) or 0), True
    except cx.ClickException as exc:
        error_line(exc.format_message())
        return 2, False
    except (typer.Abort, KeyboardInterrupt):
        err_console.print("cubelog: interrupted")
        return 130, False
    return (rc if isinstance(rc, int) else 0), True


def run(argv: Sequence[str]) -> int:
    """Run ``cubelog ARGV`` in this process, as the command does, and return its exit code.

    What the command writes goes to ``sys.stdout`` and ``sys.stderr``; it does not tune the
    process's memory (:mod:`cubelog.memtune`) and never ends the process. For notebooks and
    tests; ``cubelog`` itself is :func:`main`.
    """
    return _dispatch(argv)[0]


def main() -> None:
    """Console-script entry point: usage errors too are one line on stderr, exit code 2."""
    from cubelog.memtune import tune_memory

    tune_memory()  # a log's arrays: cheap fresh pages for this process (cubelog.memtune)
    code, fast = _dispatch(None)
    if fast:
        leave(code)
    sys.exit(code)

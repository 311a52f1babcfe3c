"""Build numba's compile cache once, at install, so that the first command a user runs is warm.

``python -m cubelog.precompile`` (run by ``make venv`` after ``pip install``) flies a short
hover-com, writes it as MCAP, reads it back, replays it with ``--check`` (and a two-point
``--sweep``, and with ``--servo model``), compares every estimator on it and writes its HTML
report: the same library calls as ``cubelog simulate``,
``replay``, ``compare`` and ``report``; then it writes the flight in every other format the
simulator writes (ROS 1 and 2 bags, ULog, DataFlash, tlog) and reads each back, and flies a
quad-x for 2 s (``cubelog simulate --vehicle``'s multirotor simulator), and reads an MCAP
and a ROS 1 bag cut short and a cut lz4 frame (the recovery reads of damaged files). So every
kernel those commands run is compiled for the argument types they pass, and stored where
numba caches (next to the sources; in a user cache folder when site-packages is read-only; in
``NUMBA_CACHE_DIR`` when that is set). It also writes cubelog's own bytecode (``compileall``, as
``pip install`` does for a non-editable install), which an editable install under
``PYTHONDONTWRITEBYTECODE`` would otherwise compile from source in every command (~0.1 s).
Without it nothing breaks: the first command compiles what it needs and caches it the same way.

This module sits above every layer (like :mod:`cubelog.api`).
"""

from __future__ import annotations

import dataclasses
import sys
import tempfile
import time
from pathlib import Path

READ_FORMATS = (
    ("ros1", "p.bag"),
    ("ros2", "p-ros2"),
    ("ulog", "p.ulg"),
    ("dataflash", "p.bin"),
    ("tlog", "p.tlog"),
)
"""The other formats the simulator writes, and a file name for each (a ROS 2 bag is a folder)."""

PRECOMPILE_DURATION_S = 40.0
"""Long enough that every estimator runs its kernels (the ESC dithers from 5 s, the interval
estimators need 20 s of dither), short enough that the run is mostly compiling."""


def precompile(duration: float = PRECOMPILE_DURATION_S) -> dict[str, float]:
    """Run simulate, replay and compare once on a short flight, compiling (or loading) every
    kernel they use.

    Args:
        duration: Flight time of the throwaway log, s.

    Returns:
        Wall time of each step, s (``simulate``, ``replay``, ``compare``, ``report``,
        ``formats``, ``vehicle``, ``bytecode``).

    Raises:
        CubelogError: When a step fails (as the commands would).
    """
    from cubelog.compare.options import ReplayOptions
    from cubelog.log.flightlog import load_for_replay
    from cubelog.parsers import read_log
    from cubelog.replay import build_inputs
    from cubelog.replay.registry import ESTIMATORS
    from cubelog.replay.run import truth_of
    from cubelog.replay.sweep import parse_sweep, sweep_rows
    from cubelog.reports import report_from_paths
    from cubelog.sim.logs import write_sim_log
    from cubelog.sim.multirotor import simulate_multirotor, write_multirotor_log
    from cubelog.sim.scenario import builtin
    from cubelog.sim.simulate import simulate
    from cubelog.vehicle.file import resolve_vehicle

    times: dict[str, float] = {}
    with tempfile.TemporaryDirectory(prefix="cubelog-precompile-") as tmp:
        path = Path(tmp) / "precompile.mcap"
        t0 = time.perf_counter()
        sc = dataclasses.replace(builtin("hover-com", "on"), duration=duration)
        sc.validate()
        write_sim_log(simulate(sc), path, "mcap")
        times["simulate"] = time.perf_counter() - t0

        t0 = time.perf_counter()
        opts = ReplayOptions()
        log = load_for_replay(path)
        params, origin = opts.params_for(log)
        inputs = build_inputs(log, params, servo=opts.servo, differentiator=opts.differentiator)
        opts.replay(log, "esc", True, (params, origin), inputs)
        # ``--sweep`` (its batch kernel) and ``--servo model`` (the servo model on the commands)
        sweep_rows(parse_sweep(["g1=1,2"]), params, inputs, truth_of(log, opts.truth))
        build_inputs(log, params, servo="model", differentiator=opts.differentiator)
        times["replay"] = time.perf_counter() - t0

        t0 = time.perf_counter()
        opts.compare(log, list(ESTIMATORS))
        times["compare"] = time.perf_counter() - t0

        t0 = time.perf_counter()
        report_from_paths([path], Path(tmp) / "report.html", options=opts)
        times["report"] = time.perf_counter() - t0

        t0 = time.perf_counter()
        short = simulate(dataclasses.replace(sc, duration=2.0))
        for fmt, name in READ_FORMATS:
            other = Path(tmp) / name
            write_sim_log(short, other, fmt)
            read_log(other)
        # a damaged MCAP and ROS 1 bag (cut short): the kernels of their recovery reads
        bag = Path(tmp) / "p.bag"
        for whole, cut in ((path, Path(tmp) / "cut.mcap"), (bag, Path(tmp) / "cut.bag")):
            cut.write_bytes(whole.read_bytes()[: whole.stat().st_size * 2 // 3])
            read_log(cut)
        # and the decoding of a cut lz4 chunk (ROS 1 and MCAP), on a cut frame
        import lz4.frame

        from cubelog.parsers.lz4_prefix import lz4_frame_prefix

        lz4_frame_prefix(lz4.frame.compress(bag.read_bytes()[:100_000])[:20_000], 100_000)
        times["formats"] = time.perf_counter() - t0

        t0 = time.perf_counter()
        quad = Path(tmp) / "quad.mcap"
        write_multirotor_log(simulate_multirotor(short.scenario, resolve_vehicle("quad-x")), quad)
        read_log(quad)
        times["vehicle"] = time.perf_counter() - t0
    times["bytecode"] = compile_bytecode()
    return times


def compile_bytecode() -> float:
    """Write the ``.pyc`` of every cubelog module next to its source (where that folder is
    writable; elsewhere, e.g. a read-only site-packages that pip compiled, nothing changes).

    Returns:
        Wall time, s.
    """
    import compileall

    t0 = time.perf_counter()
    compileall.compile_dir(Path(__file__).resolve().parent, quiet=2, workers=1)
    return time.perf_counter() - t0


def main() -> None:
    """``python -m cubelog.precompile``: one line on stdout; a failure is one line on stderr."""
    from cubelog.errors import CubelogError

    t0 = time.perf_counter()
    try:
        times = precompile()
    except CubelogError as exc:
        sys.stderr.write(f"cubelog: error: precompile: {exc.one_line()}\n")
        sys.exit(2)
    steps = ", ".join(f"{k} {v:.1f} s" for k, v in times.items())
    sys.stdout.write(
        f"cubelog: compiled kernels cached in {time.perf_counter() - t0:.1f} s ({steps})\n"
    )


if __name__ == "__main__":
    main()

"""Report size and speed on a long synthetic log (default: hover-com flown for one hour).

Prints a table, then one JSON line last, e.g.
``{"log_duration_s": 3600.0, "end_to_end_html_s": 11.8, "load_s": 6.1, ...}``.

- ``end_to_end_html_s``: what ``cubelog report LOG -o OUT.html`` waits for, in one process with
  a warm compile cache: ``load_s`` (reading the log, every topic) + ``collect_s`` (the replays:
  ESC and allocation) + ``html_s`` (the report itself). Target: at most 12 s for the 1-hour,
  1.2 GB MCAP.
- ``load_s`` is what the user waits for the log: ``load(LOG)``, every topic decoded, as
  ``cubelog report`` reads it. The report needs every topic: its topics table shows each one's
  count, rate and span, and its summary and figures show every canonical signal the log has.
  ``report_topics`` / ``log_topics`` say how many of the log's topics feed those signals (all
  11 of the simulated log: a ``topics=`` selection would read the same).
- As ``cubelog report`` does, the run first calls :func:`cubelog.memtune.tune_memory` (cheap
  fresh pages; ``memory_tuning`` says what it changed); ``--no-tune`` leaves the defaults.
- Memory: ``peak_rss_gb`` (the process's peak resident set), ``base_rss_gb`` (after the
  imports, before the load), ``decoded_gb`` (the decoded arrays: every column and timestamp
  array of the log, as written) and ``peak_rss_over_decoded`` (``(peak - base) / decoded``:
  what the whole report needs per byte of decoded log). ``held_gb`` of the decoded bytes are
  columns of one value (covariances) that the report never used, so never written
  (:class:`cubelog.parsers.cdr_columns.ColumnSink`): they are in ``decoded_gb``, not in the
  peak. The peak is read before the baseline's pass, which copies out any column still held
  lazily.
- ``collect_s`` in parts: ``collect_signals_s`` (the canonical signals replay reads, built
  from the topics), ``collect_inputs_s`` (aligned on the gyro clock), ``collect_replay_esc_s``
  (the estimator and its summary) and ``collect_allocation_s`` (the allocation rerun, its own
  time: it runs in a second thread beside the replays, so the parts overlap;
  ``collect_allocation_wait_s`` is what ``collect`` still waited for it after the replays).
- ``html_s`` in parts: ``document_s`` (sections, tables and the downsampled figures) and
  ``html_write_s`` (plotly figures and the page); ``pdf_s`` likewise for the PDF. Targets of
  the HTML itself: at most 10 MB, made in at most 30 s.
- Baseline, measured in the same run, warm: the machine's floor for this log,
  ``floor_read_s`` (reading the file's bytes, from the page cache) and ``floor_pass_s`` (one
  numpy pass over every decoded column, what any work on every sample costs at least), and
  ``end_to_end_over_floor`` (``end_to_end_html_s`` over their sum).

Usage: ``python benchmarks/bench_report.py [--log LOG] [--duration S] [--no-pdf] [--keep DIR]
[--no-tune]``.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import resource
import sys
import tempfile
import time
from pathlib import Path
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from cubelog.log.flightlog import FlightLog

HTML_MAX_BYTES = 10_000_000
HTML_MAX_S = 30.0
END_TO_END_MAX_S = 12.0


def make_log(path: Path, duration: float) -> float:
    """Fly hover-com for ``duration`` s into ``path``, in a process of its own (so that the
    measured process starts with none of the simulation's memory, as a new ``cubelog report``
    does); returns the seconds it took."""
    import subprocess

    code = (
        "import dataclasses, sys\n"
        "from cubelog.sim.logs import write_sim_log\n"
        "from cubelog.sim.scenario import builtin\n"
        "from cubelog.sim.simulate import simulate\n"
        "sc = dataclasses.replace(builtin('hover-com'), duration=float(sys.argv[2]), seed=1)\n"
        "write_sim_log(simulate(sc), sys.argv[1])\n"
    )
    t0 = time.perf_counter()
    subprocess.run([sys.executable, "-c", code, str(path), repr(duration)], check=True)
    return time.perf_counter() - t0


def floor_read(path: Path) -> float:
    """Seconds to read every byte of ``path`` (a file, or the files of a folder), warm."""
    files = [path] if path.is_file() else sorted(p for p in path.rglob("*") if p.is_file())
    buf = bytearray(1 << 24)
    view = memoryview(buf)
    t0 = time.perf_counter()
    for f in files:
        with f.open("rb", buffering=0) as fh:
            while fh.readinto(view):
                pass
    return time.perf_counter() - t0


def floor_pass(log: FlightLog) -> float:
    """Seconds for one numpy pass (a sum) over every decoded column and timestamp array."""
    import numpy as np

    arrays = []
    for topic in log.topics.values():
        arrays.append(topic.time_ns)
        arrays.extend(np.asarray(topic.columns[c]) for c in topic.columns)
    t0 = time.perf_counter()
    for a in arrays:
        if a.dtype.kind in "iuf":
            a.sum()
    return time.perf_counter() - t0


def rss_gb() -> float:
    """The process's resident set now, GB (from ``/proc/self/statm``; 0 where there is none)."""
    import os

    try:
        with open("/proc/self/statm") as fh:
            pages = int(fh.read().split()[1])
    except (OSError, ValueError, IndexError):
        return 0.0
    return pages * os.sysconf("SC_PAGE_SIZE") / 1e9


def peak_rss_gb() -> float:
    """The process's peak resident set so far, GB (``ru_maxrss`` is in KiB on Linux)."""
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024 / 1e9


def decoded_gb(log: FlightLog) -> float:
    """GB of the log's decoded arrays: every column and timestamp array (a column still held
    lazily is copied out here: call it after reading the peak RSS)."""
    import numpy as np

    total = 0
    for topic in log.topics.values():
        total += topic.time_ns.nbytes + sum(
            np.asarray(topic.columns[c]).nbytes for c in topic.columns
        )
    return total / 1e9


def held_gb(log: FlightLog) -> float:
    """GB of the columns still held as constant (one value in every message, written at their
    first use; see :class:`cubelog.parsers.cdr_columns.ColumnSink`): counted in
    :func:`decoded_gb`, not in the peak RSS read before it."""
    return sum(int(getattr(t.columns, "held_nbytes", 0)) for t in log.topics.values()) / 1e9


def report_topics(log: FlightLog) -> int:
    """How many of the log's topics the report's signals read (every canonical signal)."""
    from cubelog.log.mapping import CANONICAL

    return len({s.topic for n in CANONICAL if (s := log.signal(n)) is not None})


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--log", type=Path, help="an existing log (default: simulate one)")
    ap.add_argument("--duration", type=float, default=3600.0, help="simulated flight, s")
    ap.add_argument("--no-pdf", action="store_true", help="skip the PDF")
    ap.add_argument("--keep", type=Path, help="write the log and reports here and keep them")
    ap.add_argument(
        "--no-tune",
        action="store_true",
        help="leave the memory settings as they are (cubelog report tunes them)",
    )
    args = ap.parse_args()

    from cubelog.memtune import tune_memory

    tuning = None if args.no_tune else tune_memory()  # what `cubelog report` does first

    from cubelog.log import load
    from cubelog.reports import collect
    from cubelog.reports.content import build_document
    from cubelog.reports.html import write_html
    from cubelog.reports.pdf import write_pdf

    with tempfile.TemporaryDirectory() as tmp:
        out_dir = args.keep or Path(tmp)
        out_dir.mkdir(parents=True, exist_ok=True)
        sim_s = None
        log_path = args.log
        if log_path is None:
            log_path = out_dir / f"hover-{args.duration:g}s.mcap"
            if not log_path.exists():
                sim_s = make_log(log_path, args.duration)
        floor_read(log_path)  # into the page cache, as for the load below
        base_rss = rss_gb()
        t0 = time.perf_counter()
        log = load(log_path)
        load_s = time.perf_counter() - t0
        parts: dict[str, float] = {}
        t0 = time.perf_counter()
        data = collect(log, timings=parts)
        collect_s = time.perf_counter() - t0
        # build_report's work, in its two steps
        t0 = time.perf_counter()
        doc = build_document(data)
        document_s = time.perf_counter() - t0
        t0 = time.perf_counter()
        html = write_html(doc, out_dir / "report.html")
        html_write_s = time.perf_counter() - t0
        html_s = document_s + html_write_s
        html_bytes = html.stat().st_size
        pdf_s = pdf_bytes = pdf_document_s = None
        if not args.no_pdf:
            t0 = time.perf_counter()
            pdf_doc = build_document(data)
            pdf_document_s = time.perf_counter() - t0
            pdf = write_pdf(pdf_doc, out_dir / "report.pdf")
            pdf_s = time.perf_counter() - t0
            pdf_bytes = pdf.stat().st_size
        peak_rss = peak_rss_gb()
        held = held_gb(log)
        decoded = decoded_gb(log)
        read_s = min(floor_read(log_path) for _ in range(2))
        pass_s = min(floor_pass(log) for _ in range(2))
        end_to_end = load_s + collect_s + html_s
        result = {
            "log": str(log_path),
            "log_duration_s": round(log.duration_s, 3),
            "log_bytes": log_path.stat().st_size if log_path.is_file() else None,
            "simulate_s": None if sim_s is None else round(sim_s, 2),
            "load_s": round(load_s, 2),
            "collect_s": round(collect_s, 2),
            **{f"collect_{k}": round(v, 2) for k, v in parts.items()},
            "document_s": round(document_s, 2),
            "html_write_s": round(html_write_s, 2),
            "html_s": round(html_s, 2),
            "html_bytes": html_bytes,
            "pdf_s": None if pdf_s is None else round(pdf_s, 2),
            "pdf_document_s": None if pdf_document_s is None else round(pdf_document_s, 2),
            "pdf_bytes": pdf_bytes,
            "memory_tuning": None if tuning is None else dataclasses.asdict(tuning),
            "report_topics": report_topics(log),
            "log_topics": len(log.topics),
            "base_rss_gb": round(base_rss, 3),
            "peak_rss_gb": round(peak_rss, 3),
            "decoded_gb": round(decoded, 3),
            "held_gb": round(held, 3),
            "peak_rss_over_decoded": round((peak_rss - base_rss) / max(decoded, 1e-9), 2),
            "end_to_end_html_s": round(end_to_end, 2),
            "floor_read_s": round(read_s, 3),
            "floor_pass_s": round(pass_s, 3),
            "end_to_end_over_floor": round(end_to_end / max(read_s + pass_s, 1e-9), 1),
            "end_to_end_within_target": end_to_end <= END_TO_END_MAX_S,
            "html_within_target": html_bytes <= HTML_MAX_BYTES and html_s <= HTML_MAX_S,
        }
    rows: list[tuple[str, object]] = [("log duration (s)", result["log_duration_s"])]
    if sim_s is not None:
        rows.append(("simulate + write (s)", f"{sim_s:.2f}"))
    rows.append(("load (s)", f"{load_s:.2f}"))
    rows.append(("collect: replay esc + allocation (s)", f"{collect_s:.2f}"))
    rows += [(f"  {k.removesuffix('_s')} (s)", f"{v:.2f}") for k, v in parts.items()]
    rows.append(("HTML report (s)", f"{html_s:.2f}"))
    rows.append(("  document (s)", f"{document_s:.2f}"))
    rows.append(("  plotly figures + page (s)", f"{html_write_s:.2f}"))
    rows.append(("HTML size (MB)", f"{html_bytes / 1e6:.2f}"))
    if pdf_s is not None and pdf_bytes is not None:
        rows.append(("PDF report (s)", f"{pdf_s:.2f}"))
        rows.append(("PDF size (MB)", f"{pdf_bytes / 1e6:.2f}"))
    rows.append(
        ("topics the report reads / in the log", f"{result['report_topics']}/{len(log.topics)}")
    )
    rows.append(("decoded arrays (GB)", f"{decoded:.3f}"))
    rows.append(("  of which held as constant, unwritten at the peak (GB)", f"{held:.3f}"))
    rows.append(("RSS after imports (GB)", f"{base_rss:.3f}"))
    rows.append(("peak RSS (GB)", f"{peak_rss:.3f}"))
    rows.append(("(peak - imports) / decoded", result["peak_rss_over_decoded"]))
    rows.append(("end to end, HTML (s)", f"{end_to_end:.2f}"))
    rows.append(("baseline: read the file's bytes (s)", f"{read_s:.3f}"))
    rows.append(("baseline: one pass over the arrays (s)", f"{pass_s:.3f}"))
    rows.append(("end to end over the baseline", result["end_to_end_over_floor"]))
    print(f"{'step':<42}{'value':>12}")
    for name, value in rows:
        print(f"{name:<42}{value!s:>12}")
    print(
        f"target (end to end <= {END_TO_END_MAX_S:g} s): "
        + ("met" if result["end_to_end_within_target"] else "NOT met")
        + f"; (HTML <= {HTML_MAX_BYTES / 1e6:g} MB in <= {HTML_MAX_S:g} s): "
        + ("met" if result["html_within_target"] else "NOT met")
    )
    sys.stdout.write(json.dumps(result) + "\n")


if __name__ == "__main__":
    main()

"""Report size and speed on a long synthetic log (default: hover-com flown for one hour).

Prints a table, then one JSON line last, e.g.
``{"log_duration_s": 3600.0, "html_bytes": 6603487, "html_s": 4.1, ...}``.

- ``html_s`` / ``pdf_s``: :func:`cubelog.reports.build_report` on a loaded and replayed log
  (the report itself: signals, min/max downsampling, figures, file). Targets: the HTML of a
  1-hour log at most 10 MB, made in at most 30 s.
- ``load_s``, ``collect_s``: reading the log and replaying it (ESC and allocation), for the
  end-to-end time of ``cubelog report LOG -o OUT`` (``end_to_end_html_s``).

Usage: ``python benchmarks/bench_report.py [--log LOG] [--duration S] [--no-pdf] [--keep DIR]``.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import tempfile
import time
from pathlib import Path

HTML_MAX_BYTES = 10_000_000
HTML_MAX_S = 30.0


def make_log(path: Path, duration: float) -> float:
    """Fly hover-com for ``duration`` s into ``path``; returns the seconds it took."""
    from cubelog.sim.logs import write_sim_log
    from cubelog.sim.scenario import builtin
    from cubelog.sim.simulate import simulate

    t0 = time.perf_counter()
    sc = dataclasses.replace(builtin("hover-com"), duration=duration, seed=1)
    write_sim_log(simulate(sc), path)
    return time.perf_counter() - t0


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--log", type=Path, help="an existing log (default: simulate one)")
    ap.add_argument("--duration", type=float, default=3600.0, help="simulated flight, s")
    ap.add_argument("--no-pdf", action="store_true", help="skip the PDF")
    ap.add_argument("--keep", type=Path, help="write the log and reports here and keep them")
    args = ap.parse_args()

    from cubelog.log import load
    from cubelog.reports import build_report, collect

    with tempfile.TemporaryDirectory() as tmp:
        out_dir = args.keep or Path(tmp)
        out_dir.mkdir(parents=True, exist_ok=True)
        sim_s = None
        log_path = args.log
        if log_path is None:
            log_path = out_dir / f"hover-{args.duration:g}s.mcap"
            if not log_path.exists():
                sim_s = make_log(log_path, args.duration)
        t0 = time.perf_counter()
        log = load(log_path)
        load_s = time.perf_counter() - t0
        t0 = time.perf_counter()
        data = collect(log)
        collect_s = time.perf_counter() - t0
        t0 = time.perf_counter()
        html = build_report(data, out_dir / "report.html")
        html_s = time.perf_counter() - t0
        html_bytes = html.stat().st_size
        pdf_s = pdf_bytes = None
        if not args.no_pdf:
            t0 = time.perf_counter()
            pdf = build_report(data, out_dir / "report.pdf")
            pdf_s = time.perf_counter() - t0
            pdf_bytes = pdf.stat().st_size
        result = {
            "log": str(log_path),
            "log_duration_s": round(log.duration_s, 3),
            "log_bytes": log_path.stat().st_size if log_path.is_file() else None,
            "simulate_s": None if sim_s is None else round(sim_s, 2),
            "load_s": round(load_s, 2),
            "collect_s": round(collect_s, 2),
            "html_s": round(html_s, 2),
            "html_bytes": html_bytes,
            "pdf_s": None if pdf_s is None else round(pdf_s, 2),
            "pdf_bytes": pdf_bytes,
            "end_to_end_html_s": round(load_s + collect_s + html_s, 2),
            "html_within_target": html_bytes <= HTML_MAX_BYTES and html_s <= HTML_MAX_S,
        }
    print(f"{'step':<34}{'value':>14}")
    print(f"{'log duration (s)':<34}{result['log_duration_s']:>14}")
    if sim_s is not None:
        print(f"{'simulate + write (s)':<34}{sim_s:>14.2f}")
    print(f"{'load (s)':<34}{load_s:>14.2f}")
    print(f"{'replay esc + allocation (s)':<34}{collect_s:>14.2f}")
    print(f"{'HTML report (s)':<34}{html_s:>14.2f}")
    print(f"{'HTML size (MB)':<34}{html_bytes / 1e6:>14.2f}")
    if pdf_s is not None and pdf_bytes is not None:
        print(f"{'PDF report (s)':<34}{pdf_s:>14.2f}")
        print(f"{'PDF size (MB)':<34}{pdf_bytes / 1e6:>14.2f}")
    print(
        f"target (HTML <= {HTML_MAX_BYTES / 1e6:g} MB in <= {HTML_MAX_S:g} s): "
        + ("met" if result["html_within_target"] else "NOT met")
    )
    sys.stdout.write(json.dumps(result) + "\n")


if __name__ == "__main__":
    main()

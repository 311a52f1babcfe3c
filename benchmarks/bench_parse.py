"""Parsing speed and memory per format, against each library's per-message path, same run.

For every format a synthetic log of >= N messages (default 1,000,000) in the cubelog schema is
written, then read by cubelog's bulk decoder and by the library's own per-message path
(pymavlink ``recv_match``, rosbags ``deserialize``, the ``mcap_ros2`` decoder, pyulog's
``ULog``); see ``benchmarks/parse_<format>.py``. Two more processes read the file with cubelog
alone and report their peak RSS against the bytes of the decoded arrays.

Prints a table, then one JSON line last with ``msgs_per_s_<format>`` (cubelog's rate: the
whole ``Reader.read()``; a column of a fixed-layout topic that kept the first message's value,
a covariance most often, is checked there and written at its first use),
``msgs_per_s_<format>_every_column`` and ``speedup_<format>_every_column`` for mcap, ros2
and ros1 (the read and the first use of every column, as the library path decodes every
field: the like-for-like speedup), ``speedup_mcap``,
``speedup_ros2``, ``speedup_ros1``, ``speedup_dataflash``, ``speedup_tlog``, ``speedup_ulog``
(``msgs_per_s_<format>`` over the library's per-message path, warmed up on the file first)
and ``peak_rss_over_arrays``
(max over formats of (peak RSS - import base) / decoded array bytes, where the import base is
the RSS the probe process measures on itself right after importing cubelog and the format's
reader, before decoding: issue 13's measure), ``rss_ratio_<format>`` (the same per format),
``peak_rss_over_arrays_after_kernels`` and ``rss_ratio_after_kernels_<format>`` (the same in a
third process that reads a 200-message log of that format before its base: the first numba
kernel in a process costs some 35 MB whatever the file, LLVM's JIT and numba's runtime, which
that base leaves out), ``rss_ratio_full_load_<format>`` (the cold measure again with
``CUBELOG_NUMBA_FULL_LOAD=1``: numba's own cache loading, which refreshes its registries and
compiles its runtime in every process, the baseline of :mod:`cubelog.jit`'s loads),
``rss_ratio_runtime_compiled_<format>`` (the cold measure with the light loads but numba's
runtime compiled in the process, ``CUBELOG_NUMBA_RUNTIME_CACHE=0``: the share of the runtime
cache alone), and ``base_rss_mb`` (the largest import base). The table's ``runtime`` column
says whether the measured cold process read numba's runtime from the cache.

Usage: ``python benchmarks/bench_parse.py [N] [FORMAT ...]`` (FORMAT from mcap, ros2, ros1,
dataflash, tlog, ulog; all by default)
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

HERE = Path(__file__).resolve().parent
FORMATS = ("mcap", "ros2", "ros1", "dataflash", "tlog", "ulog")

RSS_PROBE = r"""
import json, resource, sys
from pathlib import Path
import numpy as np
from cubelog.parsers import detect_format, format_module, read_log

def hwm():
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024

def rss():  # the resident set now (a base below any transient peak of the imports)
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith("VmRSS:"):
                    return int(line.split()[1]) * 1024
    except OSError:
        pass
    return hwm()

target = Path(sys.argv[1])
fmt = detect_format(target)
module = format_module(fmt)  # the reader and its libraries imported
if len(sys.argv) > 2:  # the reader's compiled kernels loaded: a read of a tiny log first
    read_log(Path(sys.argv[2]))
base = rss()  # RSS before decoding the target
log = read_log(target)
nbytes = 0
for t in log.topics.values():
    nbytes += t.time_ns.nbytes
    for k in list(t.columns):
        nbytes += np.asarray(t.columns[k]).nbytes
peak = hwm()
from cubelog.jit import RUNTIME  # how numba's runtime was set up: read from the cache, compiled
print(json.dumps({"peak_rss": peak, "base_rss": base, "array_bytes": nbytes,
                  "runtime": "cached" if RUNTIME["cached"] else "compiled"}))
"""


def rss_probe(
    target: Path, warm: Path | None, full_load: bool = False, runtime_cache: bool = True
) -> dict[str, float] | None:
    """Peak RSS of a new process reading ``target``, over its base: right after the imports, or
    (``warm`` given) after reading that tiny log of the same format too; ``full_load``: with
    numba's own cache loading (``CUBELOG_NUMBA_FULL_LOAD=1``); not ``runtime_cache``: the light
    loads, but numba's runtime compiled as numba does (``CUBELOG_NUMBA_RUNTIME_CACHE=0``)."""
    args = [str(target)] + ([str(warm)] if warm is not None else [])
    env = {**os.environ, "CUBELOG_NUMBA_FULL_LOAD": "1" if full_load else "0"}
    env["CUBELOG_NUMBA_RUNTIME_CACHE"] = "1" if runtime_cache else "0"
    probe = subprocess.run(
        [sys.executable, "-c", RSS_PROBE, *args], capture_output=True, text=True, env=env
    )
    if probe.returncode != 0:
        mode = ("warm" if warm is not None else "cold") + (" full-load" if full_load else "")
        mode += "" if runtime_cache else " runtime-compiled"
        print(f"{target.name}: {mode} RSS probe failed:\n{probe.stderr[-2000:]}", file=sys.stderr)
        return None
    out: dict[str, float] = json.loads(probe.stdout.strip().splitlines()[-1])
    return out


def tiny_log(fmt: str, folder: Path) -> Path:
    """A 200-message log of the format (written here, not in the measured process)."""
    from _mavlink_bench import synthetic_topics  # beside this script, on its sys.path

    from cubelog.parsers import format_module
    from cubelog.parsers.base import LogMeta

    ext = {"mcap": ".mcap", "ros1": ".bag", "ros2": "", "dataflash": ".bin", "tlog": ".tlog"}
    ext["ulog"] = ".ulg"
    path = folder / f"warm{ext[fmt]}"
    format_module(fmt).write(path, synthetic_topics(200), LogMeta())
    return path


def bench_format(fmt: str, n: int, tmp: Path) -> dict[str, object] | None:
    script = HERE / f"parse_{fmt}.py"
    if not script.exists():
        return None
    wd = tmp / fmt
    wd.mkdir()
    code = (
        f"import json, sys; from pathlib import Path; sys.path.insert(0, {str(HERE)!r})\n"
        f"import parse_{fmt} as b\n"
        f"print(json.dumps(b.run({n}, Path({str(wd)!r}))))\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    if out.returncode != 0:
        print(f"{fmt}: benchmark failed:\n{out.stderr[-2000:]}", file=sys.stderr)
        return None
    res: dict[str, object] = json.loads(out.stdout.strip().splitlines()[-1])
    files = [p for p in wd.iterdir() if not p.name.startswith(".")]
    if files:
        target = max(files, key=lambda p: p.stat().st_size if p.is_file() else 1 << 62)
        warm_dir = tmp / f"{fmt}-warm"
        warm_dir.mkdir()
        cold, warm = rss_probe(target, None), rss_probe(target, tiny_log(fmt, warm_dir))
        full = rss_probe(target, None, full_load=True)
        if full is not None:
            res.update(full_peak_rss=full["peak_rss"], full_import_rss=full["base_rss"])
        rt = rss_probe(target, None, runtime_cache=False)
        if rt is not None:
            res.update(rt_peak_rss=rt["peak_rss"], rt_import_rss=rt["base_rss"])
        if cold is not None:
            res.update(
                runtime=cold["runtime"],
                peak_rss=cold["peak_rss"],
                import_rss=cold["base_rss"],
                array_bytes=cold["array_bytes"],
            )
        if warm is not None:
            res.update(warm_peak_rss=warm["peak_rss"], warm_rss=warm["base_rss"])
    return res


def main() -> None:
    n = int(sys.argv[1]) if len(sys.argv) > 1 else 1_000_000
    chosen = [f for f in FORMATS if f in sys.argv[2:]] or list(FORMATS)
    results: dict[str, dict[str, object]] = {}
    with tempfile.TemporaryDirectory() as tmp:
        for fmt in chosen:
            r = bench_format(fmt, n, Path(tmp))
            if r is not None:
                results[fmt] = r
    print(
        f"{'format':<10}{'messages':>10}{'cubelog msg/s':>15}{'library msg/s':>15}"
        f"{'speedup':>9}{'arrays MB':>11}{'import MB':>11}{'kernels MB':>12}"
        f"{'peak RSS MB':>13}{'ratio':>7}{'after kernels':>15}{'numba loads':>13}"
        f"{'runtime compiled':>18}{'runtime':>10}"
    )
    ratios: dict[str, float] = {}
    colds: dict[str, float] = {}
    fulls: dict[str, float] = {}
    rts: dict[str, float] = {}
    imports = []
    for fmt, r in results.items():
        arrays = float(r.get("array_bytes", 0) or 0)
        peak = float(r.get("peak_rss", 0) or 0)
        imported = float(r.get("import_rss", 0) or 0)
        warm_peak = float(r.get("warm_peak_rss", 0) or 0)
        warm_base = float(r.get("warm_rss", 0) or 0)
        imports.append(imported / 1e6)
        cold = max(0.0, peak - imported) / arrays if arrays and peak else float("nan")
        ratio = max(0.0, warm_peak - warm_base) / arrays if arrays and warm_peak else float("nan")
        full_peak = float(r.get("full_peak_rss", 0) or 0)
        full_base = float(r.get("full_import_rss", 0) or 0)
        full = max(0.0, full_peak - full_base) / arrays if arrays and full_peak else float("nan")
        rt_peak = float(r.get("rt_peak_rss", 0) or 0)
        rt_base = float(r.get("rt_import_rss", 0) or 0)
        rt = max(0.0, rt_peak - rt_base) / arrays if arrays and rt_peak else float("nan")
        ratios[fmt] = ratio
        colds[fmt] = cold
        fulls[fmt] = full
        rts[fmt] = rt
        print(
            f"{fmt:<10}{r['messages']:>10}{float(r['cubelog_msgs_per_s']):>15,.0f}"
            f"{float(r['library_msgs_per_s']):>15,.0f}{float(r['speedup']):>9.1f}"
            f"{arrays / 1e6:>11.1f}{imported / 1e6:>11.1f}{warm_base / 1e6:>12.1f}"
            f"{peak / 1e6:>13.1f}{cold:>7.2f}{ratio:>15.2f}{full:>13.2f}{rt:>18.2f}"
            f"{r.get('runtime', '?')!s:>10}"
        )
    for fmt, r in results.items():
        if "cubelog_every_column_msgs_per_s" in r:
            every = float(r["cubelog_every_column_msgs_per_s"])
            print(
                f"{fmt}: read and every column used (a column that kept one value is written "
                f"at its first use) {every:,.0f} msg/s, "
                f"{every / float(r['library_msgs_per_s']):.1f}x the library path"
            )
    print(
        "ratio = (peak RSS - import base) / decoded array bytes, in a new process that imports "
        "the reader, measures its RSS and reads the file (issue 13's measure); after kernels = "
        "the same in another process that reads a 200-message log of the format before its "
        "base (its compiled kernels loaded); numba loads = the ratio with numba's own cache "
        "loading (CUBELOG_NUMBA_FULL_LOAD=1: registries refreshed, runtime compiled); runtime "
        "compiled = the light loads with numba's runtime compiled in the process "
        "(CUBELOG_NUMBA_RUNTIME_CACHE=0); runtime = how the measured cold process set it up"
    )
    out: dict[str, object] = {
        f"msgs_per_s_{f}": int(float(results[f]["cubelog_msgs_per_s"]))
        for f in FORMATS
        if f in results
    }
    out.update(
        {f"speedup_{f}": round(float(results[f]["speedup"]), 2) for f in FORMATS if f in results}
    )
    for f, r in results.items():
        if "cubelog_every_column_msgs_per_s" in r:
            every = float(r["cubelog_every_column_msgs_per_s"])
            out[f"msgs_per_s_{f}_every_column"] = int(every)
            out[f"speedup_{f}_every_column"] = round(every / float(r["library_msgs_per_s"]), 2)
    out.update({f"rss_ratio_{f}": round(v, 3) for f, v in colds.items()})
    out["peak_rss_over_arrays"] = round(max(colds.values()), 3) if colds else None
    out.update({f"rss_ratio_after_kernels_{f}": round(v, 3) for f, v in ratios.items()})
    out.update({f"rss_ratio_full_load_{f}": round(v, 3) for f, v in fulls.items()})
    out.update({f"rss_ratio_runtime_compiled_{f}": round(v, 3) for f, v in rts.items()})
    out["peak_rss_over_arrays_after_kernels"] = round(max(ratios.values()), 3) if ratios else None
    out["base_rss_mb"] = round(max(imports), 1) if imports else None
    print(json.dumps(out))


if __name__ == "__main__":
    main()

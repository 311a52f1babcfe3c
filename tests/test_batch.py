"""cubelog batch: many logs on a local process pool or a real Dask LocalCluster, bad logs as
rows, a worker killed mid-batch, SIGINT and resume, and the fleet report in headless Chromium."""

from __future__ import annotations

import dataclasses
import json
import multiprocessing
import os
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import pytest
from helpers import run_cli_process

from cubelog.batch import EngineSpec, run_batch
from cubelog.batch.discover import content_hash, discover
from cubelog.batch.store import Store
from cubelog.errors import ConfigError

# Seconds of flight: 15 s of dither after the 5 s take-off (at 15 s of flight, seeds 11-15
# converged 13-14 s in, within 1.3 mm of the truth: 20 s leaves a margin)
DURATION = 20.0
GOOD = {  # file name -> (vehicle folder, seed, start offset in days, format)
    "f1.mcap": ("v1", 11, 0, "mcap"),
    "f2.mcap": ("v1", 12, 1, "mcap"),
    "f3.ulg": ("v2", 13, 2, "ulog"),
    "f4.mcap": ("v2", 14, 3, "mcap"),
    "bag5": ("v2", 15, 4, "ros2"),
}
BAD = ("garbage.mcap", "cut.mcap", "emptybag")
TIME_COLS = ["compute_s"]


@pytest.fixture(scope="module")
def fleet(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Five simulated flights of two vehicles, a garbage file, a truncated log, an empty ROS 2
    bag folder and a note (not a log)."""
    from rosbags.rosbag2 import Writer

    from cubelog.sim.logs import write_sim_log
    from cubelog.sim.scenario import builtin
    from cubelog.sim.simulate import simulate

    root = tmp_path_factory.mktemp("fleet")
    base = builtin("hover-com")
    day = 86_400 * 10**9
    for name, (veh, seed, days, fmt) in GOOD.items():
        sc = dataclasses.replace(
            base, seed=seed, duration=DURATION, start_time_ns=base.start_time_ns + days * day
        )
        (root / veh).mkdir(exist_ok=True)
        write_sim_log(simulate(sc), root / veh / name, fmt)
    data = (root / "v1" / "f1.mcap").read_bytes()
    (root / "v2" / "cut.mcap").write_bytes(data[: len(data) // 3])
    rng = np.random.default_rng(0)
    (root / "v1" / "garbage.mcap").write_bytes(rng.bytes(4096))
    w = Writer(root / "v1" / "emptybag", version=8)
    w.open()
    w.close()
    (root / "v1" / "notes.txt").write_text("flight notes, not a log\n")
    return root


@pytest.fixture(scope="module")
def cluster():  # type: ignore[no-untyped-def]
    """A real Dask LocalCluster: 2 worker processes on loopback."""
    from distributed import LocalCluster

    c = LocalCluster(
        n_workers=2,
        threads_per_worker=1,
        processes=True,
        host="127.0.0.1",
        dashboard_address=None,
    )
    yield c
    c.close()


@pytest.fixture(scope="module")
def local_table(fleet: Path, tmp_path_factory: pytest.TempPathFactory) -> pd.DataFrame:
    out = tmp_path_factory.mktemp("local-out")
    s = run_batch([fleet], out, ["batch"], EngineSpec("local", 2))
    assert not s.interrupted and s.processed == len(GOOD) + len(BAD)
    return pd.read_parquet(out / "flights.parquet")


def _by_name(table: pd.DataFrame) -> dict[str, pd.Series]:
    return {Path(str(r["path"])).name: r for _, r in table.iterrows()}


def _same(a: pd.DataFrame, b: pd.DataFrame) -> None:
    pd.testing.assert_frame_equal(
        a.drop(columns=TIME_COLS).reset_index(drop=True),
        b.drop(columns=TIME_COLS).reset_index(drop=True),
    )


def test_discovery_and_content_hash(fleet: Path, tmp_path: Path) -> None:
    found = discover([fleet], out_dir=fleet / "v1")  # the output folder is never searched
    assert {Path(f.path).name for f in found.logs} <= {"f3.ulg", "f4.mcap", "bag5", "cut.mcap"}
    found = discover([fleet])
    names = sorted(Path(f.path).name for f in found.logs)
    assert names == sorted([*GOOD, *BAD])  # bag folders are one log each, the note is not
    assert found.ignored == 1
    copy = tmp_path / "copy.mcap"
    copy.write_bytes((fleet / "v1" / "f1.mcap").read_bytes())
    twice = discover([fleet, copy])
    assert twice.duplicates == [str(copy)] and len(twice.logs) == len(found.logs)
    # A folder's hash follows its files; a sampled (large-file) hash follows size and samples.
    h_bag, _ = content_hash(fleet / "v2" / "bag5")
    assert h_bag != content_hash(fleet / "v1" / "emptybag")[0]
    import cubelog.batch.discover as D

    big = tmp_path / "big.bin"
    big.write_bytes(bytes(5 * D.EDGE_BYTES))
    old = D.FULL_HASH_BYTES
    D.FULL_HASH_BYTES = D.EDGE_BYTES
    try:
        h0, _ = D.file_hash(big)
        with big.open("r+b") as f:
            f.seek(D.EDGE_BYTES + 10)  # inside the first sampled block
            f.write(b"\x01")
        h1, _ = D.file_hash(big)
        with big.open("ab") as f:
            f.write(b"\x00")
        h2, _ = D.file_hash(big)
    finally:
        D.FULL_HASH_BYTES = old
    assert len({h0, h1, h2}) == 3


def test_rows_of_good_and_bad_logs(local_table: pd.DataFrame) -> None:
    rows = _by_name(local_table)
    assert len(local_table) == len(GOOD) + len(BAD)  # one row per log (one estimator)
    for name, (veh, _, _, fmt) in GOOD.items():
        r = rows[name]
        assert r["status"] == "ok", (name, r["reason"])
        assert r["vehicle"] == veh and r["estimator"] == "batch"
        assert r["format"] == ("ros2" if fmt == "ros2" else fmt)
        assert abs(r["duration_s"] - DURATION) < 0.5
        err = [abs(r[f"error_{a}_mm"]) for a in "xyz"]
        assert max(err) < 5.0, (name, err)  # against the simulation's truth
        assert pd.notna(r["convergence_s"])
    assert rows["garbage.mcap"]["status"] == "error"
    assert "unknown format" in rows["garbage.mcap"]["reason"]
    assert rows["emptybag"]["status"] == "error"
    assert "empty log" in rows["emptybag"]["reason"]
    cut = rows["cut.mcap"]
    assert cut["status"] != "ok" and "truncated" in cut["warnings"]
    # start times: one day apart, in order
    starts = local_table.set_index(local_table["path"].map(lambda p: Path(p).name))["start_ns"]
    assert starts["f2.mcap"] - starts["f1.mcap"] == 86_400 * 10**9


def test_dask_cluster_gives_the_same_table(
    fleet: Path, local_table: pd.DataFrame, cluster: Any, tmp_path: Path
) -> None:
    s = run_batch(
        [fleet], tmp_path, ["batch"], EngineSpec("dask", scheduler=cluster.scheduler_address)
    )
    assert s.engine == "dask" and s.processed == len(GOOD) + len(BAD)
    _same(pd.read_parquet(tmp_path / "flights.parquet"), local_table)
    csv = pd.read_csv(tmp_path / "flights.csv")
    assert len(csv) == len(local_table) and list(csv.columns) == list(local_table.columns)


def test_dask_worker_killed_mid_batch(
    fleet: Path, local_table: pd.DataFrame, cluster: Any, tmp_path: Path
) -> None:
    before = {n.process.pid for n in cluster.workers.values()}  # the nannies' worker processes
    killed: list[int] = []

    def progress(done: int, total: int) -> None:
        if done == 1 and not killed:
            pid = sorted(before)[0]
            os.kill(pid, signal.SIGKILL)
            killed.append(pid)

    s = run_batch(
        [fleet],
        tmp_path,
        ["batch"],
        EngineSpec("dask", scheduler=cluster.scheduler_address),
        progress=progress,
    )
    assert killed and s.processed == len(GOOD) + len(BAD) and not s.interrupted
    table = pd.read_parquet(tmp_path / "flights.parquet")
    assert table["path"].is_unique
    _same(table, local_table)


def test_local_worker_killed_mid_batch(
    fleet: Path, local_table: pd.DataFrame, tmp_path: Path
) -> None:
    killed: list[int] = []

    def progress(done: int, total: int) -> None:
        kids = [p for p in multiprocessing.active_children() if p.pid is not None]
        if done == 1 and kids and not killed:
            assert kids[0].pid is not None
            os.kill(kids[0].pid, signal.SIGKILL)
            killed.append(kids[0].pid)

    s = run_batch([fleet], tmp_path, ["batch"], EngineSpec("local", 2), progress=progress)
    assert killed and s.processed == len(GOOD) + len(BAD)
    table = pd.read_parquet(tmp_path / "flights.parquet")
    assert table["path"].is_unique
    _same(table, local_table)


def test_sigint_then_rerun_finishes_the_rest(
    fleet: Path, local_table: pd.DataFrame, tmp_path: Path
) -> None:
    out = tmp_path / "out"
    args = ["batch", str(fleet), "--out", str(out), "--workers", "2", "--json", "-e", "batch"]
    env = {**os.environ, "CUBELOG_NO_PROGRESS": "1"}
    proc = subprocess.Popen(
        [sys.executable, "-m", "cubelog.cli", *args],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env=env,
    )
    parts = out / ".parts"
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline and proc.poll() is None:
        if parts.is_dir() and any(parts.glob("*.parquet")):
            break
        time.sleep(0.02)
    assert proc.poll() is None, "the batch finished before it could be interrupted"
    proc.send_signal(signal.SIGINT)
    stdout, stderr = proc.communicate(timeout=60)
    assert proc.returncode == 130, stderr
    lines = stderr.strip().splitlines()
    assert len(lines) == 1 and "interrupted" in lines[0], stderr
    assert "Traceback" not in stderr and stdout == ""
    first = pd.read_parquet(out / "flights.parquet")
    n_first = len(first)
    assert 1 <= n_first < len(local_table)
    r = run_cli_process(*args)
    assert r.returncode == 0, r.stderr
    summary = json.loads(r.stdout)
    assert summary["skipped"] == n_first and summary["processed"] == len(local_table) - n_first
    _same(pd.read_parquet(out / "flights.parquet"), local_table)
    assert (out / "fleet.html").stat().st_size > 0 and not any(parts.glob("*.parquet"))


def test_engine_options_are_checked(fleet: Path, tmp_path: Path) -> None:
    for spec in (
        EngineSpec("local", scheduler="tcp://127.0.0.1:1"),
        EngineSpec("dask", scheduler="nowhere"),
        EngineSpec("local", workers=0),
        EngineSpec("spark"),
    ):
        with pytest.raises(ConfigError):
            spec.validate()
    for bad in (["--engine", "dask", "--scheduler", "nowhere"], ["-e", "nonsense"]):
        r = run_cli_process("batch", str(fleet), "--out", str(tmp_path / "o"), *bad)
        assert r.returncode == 2, (bad, r.stderr)
        assert len(r.stderr.strip().splitlines()) == 1 and "Traceback" not in r.stderr
    store = Store(tmp_path / "s")
    (tmp_path / "s" / "flights.parquet").write_bytes(b"not parquet")
    assert len(store.read()) == 0 and store.warnings and "damaged" in store.warnings[0]


def test_fleet_report_in_chromium(local_table: pd.DataFrame, fleet: Path, tmp_path: Path) -> None:
    import shutil

    from cubelog.reports.fleet import build_flight_report, fleet_html, flight_report_path, outliers

    rows = _by_name(local_table)
    f1 = rows["f1.mcap"]
    rep = flight_report_path(tmp_path, str(f1["content_hash"]))
    assert build_flight_report((str(f1["path"]), str(rep), ("batch",))) == str(rep)
    out = fleet_html(local_table, tmp_path / "fleet.html", ["batch"])
    text = out.read_text(encoding="utf-8")
    assert f'href="reports/{rep.name}"' in text  # the flight with a report links to it
    assert text.count('href="reports/') == 1
    assert "modified z-score" in text
    # Outlier rule: a flight far from its vehicle's others is flagged, the others are not.
    synth = pd.concat([local_table[local_table["status"] == "ok"]] * 2, ignore_index=True)
    synth = synth.iloc[:6].copy()
    synth["vehicle"] = "vx"
    synth["com_x_mm"] = [17.0, 17.2, 16.9, 17.1, 17.05, 40.0]
    flags = outliers(synth)
    assert flags["outlier_x"].tolist() == [False] * 5 + [True]
    exe = next(
        (
            shutil.which(n)
            for n in ("chromium", "chromium-browser", "google-chrome")
            if shutil.which(n)
        ),
        None,
    )
    if exe is None:
        pytest.skip("chromium is not installed (apt-get install chromium)")
    with tempfile.TemporaryDirectory(dir=tmp_path) as d:
        cmd = [
            exe,
            "--headless",
            "--no-sandbox",
            "--disable-gpu",
            "--no-first-run",
            "--disable-background-networking",
            "--disable-component-update",
            f"--user-data-dir={Path(d) / 'profile'}",
            "--enable-logging=stderr",
            "--v=0",
            "--virtual-time-budget=8000",
            "--window-size=1280,2400",
            "--dump-dom",
            out.resolve().as_uri(),
        ]
        res = subprocess.run(cmd, capture_output=True, text=True, timeout=120)
    console = [ln for ln in res.stderr.splitlines() if ":CONSOLE" in ln]
    assert not console, "console messages:\n" + "\n".join(console)
    dom = res.stdout
    assert 'id="fleet-trend"' in dom and "js-plotly-plot" in dom
    trend = dom[dom.index('id="fleet-trend"') : dom.index('id="fleet-boxes"')]
    n_ok = int((local_table["status"] == "ok").sum())
    assert trend.count('class="point"') == 3 * n_ok  # one point per flight on each axis


def test_bench_runs_on_the_dask_engine(cluster: Any) -> None:
    import functools

    from cubelog.batch.engine import map_values
    from cubelog.compare.bench import bench

    spec = EngineSpec("dask", scheduler=cluster.scheduler_address)
    runner = functools.partial(map_values, spec=spec)
    on_dask, _ = bench(2, 3, ("payload",), ["esc"], 30.0, runner=runner)
    here, _ = bench(2, 3, ("payload",), ["esc"], 30.0, workers=1)
    drop = ["sim_s", "us_per_sample"]
    pd.testing.assert_frame_equal(on_dask.drop(columns=drop), here.drop(columns=drop))
    assert len(on_dask) == 2 and on_dask["error_norm_mm"].notna().all()

"""Reports: HTML and PDF for synthetic and real logs, escaping, downsampling, offline rendering in
headless Chromium, and the notebook summaries and plots."""

from __future__ import annotations

import dataclasses
import html as _html
import json
import re
import shutil
import subprocess
import tempfile
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import pytest

from cubelog.log import load
from cubelog.log.flightlog import FlightLog
from cubelog.reports import (
    ReportData,
    ReportError,
    build_report,
    collect,
    envelope,
    load_inputs,
    log_html,
    plot_log,
    plot_replay,
    replay_html,
    report_from_paths,
    table_kind,
)
from cubelog.reports.spec import merge_intervals

EVIL = "<script>alert(1)</script>"
SECTION_TITLES = (
    "Flight summary",
    "Flight data",
    "ESC internals",
    "CoM estimates",
    "Allocation replay",
)


# ---------------------------------------------------------------- fixtures
def _sim(tmp: Path, name: str, scenario: str, esc: str, duration: float) -> FlightLog:
    from cubelog.sim.logs import write_sim_log
    from cubelog.sim.scenario import builtin
    from cubelog.sim.simulate import simulate

    sc = dataclasses.replace(builtin(scenario, esc), duration=duration, seed=1)
    path = tmp / f"{name}.mcap"
    write_sim_log(simulate(sc), path)
    return load(path)


@pytest.fixture(scope="module")
def tmp(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return tmp_path_factory.mktemp("reports")


@pytest.fixture(scope="module")
def hover(tmp: Path) -> ReportData:
    """hover-com, shortened to 90 s (the ESC converges after about 74 s)."""
    return collect(_sim(tmp, "hover", "hover-com", "on", 90.0))


@pytest.fixture(scope="module")
def hover_html(hover: ReportData, tmp: Path) -> Path:
    return build_report(hover, tmp / "hover.html")


@pytest.fixture(scope="module")
def hover_pdf(hover: ReportData, tmp: Path) -> Path:
    return build_report(hover, tmp / "hover.pdf")


@pytest.fixture(scope="module")
def evil_log(tmp: Path) -> FlightLog:
    """A log whose only topic (an IMU) and scenario name are a script tag."""
    from cubelog.parsers import mcap
    from cubelog.parsers.base import LogMeta
    from cubelog.table import Topic

    n = 1500
    t = np.arange(n, dtype=np.int64) * 1_000_000 + 1_700_000_000_000_000_000
    k = np.arange(n) / 50.0
    cols = {f"angular_velocity.{a}": np.sin(k + i) for i, a in enumerate("xyz")}
    cols |= {f"linear_acceleration.{a}": np.cos(k + i) for i, a in enumerate("xyz")}
    path = tmp / "evil.mcap"
    meta = LogMeta(metadata={"cubelog.scenario": {"name": EVIL}})
    mcap.write(path, [Topic(EVIL, "sensor_msgs/msg/Imu", t, cols)], meta)
    return load(path)


# ---------------------------------------------------------------- helpers
def _pdf_text(pdf: Path) -> list[str]:
    """The text of each page (pdftotext), skipping when poppler is absent."""
    if shutil.which("pdftotext") is None:
        pytest.skip("pdftotext (poppler-utils) is not installed")
    out = subprocess.run(
        ["pdftotext", "-layout", str(pdf), "-"], capture_output=True, text=True, check=True
    ).stdout
    pages = out.split("\f")
    return pages[:-1] if pages and not pages[-1].strip() else pages


def _check_pdf(pdf: Path, titles: tuple[str, ...]) -> list[str]:
    pages = _pdf_text(pdf)
    n = len(pages)
    assert n >= 2
    if shutil.which("pdfinfo"):
        info = subprocess.run(
            ["pdfinfo", str(pdf)], capture_output=True, text=True, check=True
        ).stdout
        assert int(re.search(r"Pages:\s+(\d+)", info).group(1)) == n  # type: ignore[union-attr]
    for i, page in enumerate(pages, 1):
        assert f"page {i} of {n}" in page, f"page {i} has no page number"
    assert "Contents" in pages[0]
    text = "\n".join(pages)
    for title in titles:
        assert title in text, f"section title {title!r} not in the PDF text"
        assert title in pages[0], f"{title!r} not in the contents"
    return pages


def _check_html(path: Path, sections: tuple[str, ...]) -> str:
    s = path.read_text(encoding="utf-8")
    assert s.startswith("<!DOCTYPE html>")
    # Self-contained: no external script, stylesheet, image or frame.
    assert not re.search(r"<(script|img|iframe)[^>]+src=", s, flags=re.I)
    assert not re.search(r"<link[^>]+href=", s, flags=re.I)
    assert s.count("Plotly.newPlot(") == s.count('class="plotly-graph-div')
    for title in sections:
        assert f"<h2>{_html.escape(title)}</h2>" in s, title
    return s


# ---------------------------------------------------------------- units
def test_envelope_keeps_peaks_and_bounds_points() -> None:
    n = 1_000_003
    t = np.arange(n) * 1e-3
    y = np.sin(t)
    y[123_457] = 50.0
    y[800_001] = -40.0
    y[500_000:500_010] = np.nan
    tt, yy = envelope(t, y, 2000)
    assert len(tt) == len(yy) <= 4000
    assert np.nanmax(yy) == 50.0 and np.nanmin(yy) == -40.0
    assert np.all(np.diff(tt) >= 0)
    _, short_y = envelope(t[:100], y[:100], 2000)
    assert np.array_equal(short_y, y[:100])


def test_merge_intervals() -> None:
    ivs = [(float(i), i + 0.5) for i in range(1000)]
    merged = merge_intervals(ivs, 10)
    assert len(merged) == 10
    assert merged[0][0] == 0.0 and merged[-1][1] == 999.5
    assert merge_intervals(ivs[:5], 10) == ivs[:5]


def test_unknown_suffix_is_a_clear_error(hover: ReportData, tmp: Path) -> None:
    for bad in ("r.docx", "r"):
        with pytest.raises(ReportError) as exc:
            build_report(hover, tmp / bad)
        assert isinstance(exc.value, ValueError)
        assert ("'.docx'" if bad.endswith("docx") else "no suffix") in str(exc.value)
        assert ".html or .pdf" in str(exc.value)
    with pytest.raises(ReportError):
        build_report(ReportData(), tmp / "empty.html")


# ---------------------------------------------------------------- synthetic logs
def test_hover_html(hover: ReportData, hover_html: Path) -> None:
    assert [r.estimator for r in hover.replays] == ["esc"]
    s = _check_html(hover_html, SECTION_TITLES)
    assert s.count("Plotly.newPlot(") >= 6
    for words in (
        "servo angles",
        "esc: Γ and V per channel",
        "V channel z",
        "CoM x",
        "esc converged",
        "/actuators/thrust_command",
        "sensor_msgs/msg/Imu",
    ):
        assert words in s, words
    assert hover_html.stat().st_size < 10e6


def test_hover_pdf(hover_pdf: Path) -> None:
    pages = _check_pdf(hover_pdf, SECTION_TITLES)
    text = "\n".join(pages)
    for words in ("IMU", "Attitude", "Position", "Actuators", "Replay results", "esc: Γ and V"):
        assert words in text, words
    if shutil.which("pdftoppm") is None:
        pytest.skip("pdftoppm (poppler-utils) is not installed")
    with tempfile.TemporaryDirectory() as d:
        subprocess.run(
            ["pdftoppm", "-r", "30", "-png", str(hover_pdf), f"{d}/p"],
            check=True,
            capture_output=True,
        )
        assert len(list(Path(d).glob("p-*.png"))) == len(pages)


@pytest.mark.parametrize(("esc", "duration"), [("on", 30.0), ("off", 40.0)])
def test_transport(tmp: Path, esc: str, duration: float) -> None:
    data = collect(_sim(tmp, f"transport-{esc}", "transport", esc, duration))
    assert data.allocation is not None
    html_path = build_report(data, tmp / f"transport-{esc}.html")
    pdf_path = build_report(data, tmp / f"transport-{esc}.pdf")
    s = _check_html(html_path, SECTION_TITLES)
    pages = _check_pdf(pdf_path, SECTION_TITLES)
    if esc == "off":
        # The un-estimated vehicle saturates its servos: shaded in the servo panel and listed.
        assert data.allocation.servo_saturated
        assert "saturation interval(s) shaded" in s
        assert "Saturation intervals" in "\n".join(pages)
        # Without dither nothing is observable: the replay says so.
        assert "not observable" in s


def test_real_log_without_actuators(real_dir: Path, tmp: Path) -> None:
    log = load(real_dir / "ulog" / "sample.ulg")
    assert log.missing_for_replay()
    data = collect(log)
    assert not data.replays
    s = _check_html(
        build_report(data, tmp / "real.html"), ("Flight summary", "Flight data", "CoM estimates")
    )
    for words in ("IMU", "Attitude", "Replay not possible because", "thrust_cmd"):
        assert words in s, words
    assert "ESC internals" not in s
    pages = _check_pdf(build_report(data, tmp / "real.pdf"), ("Flight summary", "Flight data"))
    text = " ".join(" ".join(pages).split())
    for words in ("IMU", "Attitude", "Replay not possible because"):
        assert words in text, words


def test_log_strings_are_escaped(evil_log: FlightLog, tmp: Path) -> None:
    data = collect(evil_log)
    s = build_report(data, tmp / "evil.html").read_text(encoding="utf-8")
    assert "<script>alert(1)" not in s
    assert "&lt;script&gt;alert(1)&lt;/script&gt;" in s
    build_report(data, tmp / "evil.pdf")
    assert "<script>alert(1)" not in log_html(evil_log)
    assert "&lt;script&gt;" in log_html(evil_log)


# ---------------------------------------------------------------- results
def _sweep() -> pd.DataFrame:
    rows = []
    for g1 in (1.0, 1.5, 2.0):
        for g2 in (0.3, 0.5, 0.7):
            rows.append(
                {
                    "g1": g1,
                    "g2": g2,
                    "convergence_s": 70 + 10 * g1 - 5 * g2,
                    "com_x": 0.0175,
                    "com_y": 0.0085,
                    "com_z": -0.043,
                    "error_mm_x": 0.1 * g1,
                    "error_mm_y": -0.1 * g2,
                    "error_mm_z": 0.3,
                }
            )
    return pd.DataFrame(rows)


def _bench() -> pd.DataFrame:
    rng = np.random.default_rng(0)
    return pd.DataFrame(
        [
            {
                "run": r,
                "estimator": e,
                "error_norm_mm": rng.gamma(2, 1 + i),
                "convergence_s": np.nan if r == 3 and e == "esc" else rng.normal(80, 10),
            }
            for r in range(20)
            for i, e in enumerate(("esc", "kf"))
        ]
    )


def _comparison() -> pd.DataFrame:
    df = pd.DataFrame(
        {
            "com_x": [0.0175, 0.0174],
            "com_y": [0.0085, 0.0086],
            "com_z": [-0.043, np.nan],
            "error_norm_mm": [0.3, 0.5],
            "convergence_s": [73.6, np.nan],
            "us_per_sample": [0.2, 1.4],
        },
        index=pd.Index(["esc", "kf"], name="estimator"),
    )
    return df


def test_table_kinds() -> None:
    assert table_kind(_sweep()) == "sweep"
    assert table_kind(_bench()) == "bench"
    assert table_kind(_comparison()) == "comparison"
    assert table_kind(_comparison().reset_index()) == "comparison"


def test_report_from_saved_results(hover: ReportData, tmp: Path) -> None:
    saved = tmp / "esc.zip"
    hover.replays[0].save(saved)
    _sweep().to_parquet(tmp / "sweep.parquet")
    _bench().to_parquet(tmp / "bench.parquet")
    _comparison().to_parquet(tmp / "comparison.parquet")
    paths = [saved, tmp / "sweep.parquet", tmp / "bench.parquet", tmp / "comparison.parquet"]
    data = load_inputs(paths)
    assert data.log is None and len(data.replays) == 1
    assert data.sweep is not None and data.bench is not None and data.comparison is not None
    titles = ("ESC internals", "CoM estimates", "Comparison", "Parameter sweep")
    s = _check_html(report_from_paths(paths, tmp / "results.html"), titles)
    assert '"texttemplate":"%{text}"' in s and '"boxpoints":"outliers"' in s
    assert "Monte-Carlo runs" in s
    pages = _check_pdf(report_from_paths(paths, tmp / "results.pdf"), titles)
    assert "Monte-Carlo" in "\n".join(pages)
    with pytest.raises(ReportError, match="one log"):
        load_inputs([tmp / "hover.mcap", tmp / "hover.mcap"])
    with pytest.raises(ReportError, match="no such file"):
        load_inputs([tmp / "missing.mcap"])


def test_log_with_saved_replay_is_not_replayed_again(hover: ReportData, tmp: Path) -> None:
    saved = tmp / "esc2.zip"
    hover.replays[0].save(saved)
    data = load_inputs([tmp / "hover.mcap", saved])
    assert data.log is not None and len(data.replays) == 1
    assert data.allocation is not None


# ---------------------------------------------------------------- notebook objects
def test_notebook_summaries_and_plots(hover: ReportData) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.figure import Figure

    assert hover.log is not None
    h = log_html(hover.log)
    assert "FlightLog" in h and "/imu" in h and "replay" in h
    r = replay_html(hover.replays[0])
    assert "ReplayResult" in r and "esc" in r and "mm" in r
    fig = plot_log(hover.log)
    assert isinstance(fig, Figure) and len(fig.axes) >= 4
    fig2 = plot_replay(hover.replays[0])
    assert isinstance(fig2, Figure) and len(fig2.axes) == 3
    f, ax = plt.subplots()
    assert plot_replay(hover.replays[0], ax=ax) is f
    assert plot_log(hover.log, ax=ax) is f
    plt.close("all")


# ---------------------------------------------------------------- headless chromium
CHROMIUM_FLAGS = (
    "--headless",
    "--no-sandbox",
    "--disable-gpu",
    "--disable-quic",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--hide-scrollbars",
)


def _chromium() -> str:
    for name in ("chromium", "chromium-browser", "google-chrome", "chrome"):
        path = shutil.which(name)
        if path:
            return path
    pytest.skip("chromium is not installed (apt-get install chromium)")


def _page_requests(netlog: Path) -> list[str]:
    """URLs the page itself asked for (not the browser's own background requests)."""
    text = netlog.read_text(encoding="utf-8", errors="replace").strip()
    try:
        log = json.loads(text)
    except json.JSONDecodeError:  # cut short when the browser exited: close the event list
        log = json.loads(text.rstrip(",") + "]}")
    names = {v: k for k, v in log["constants"]["logEventTypes"].items()}
    urls = []
    for ev in log["events"]:
        p: dict[str, Any] = ev.get("params") or {}
        if names.get(ev["type"]) != "URL_REQUEST_START_JOB" or "url" not in p:
            continue
        from_page = "file://" in str(p.get("network_isolation_key", "")) or p.get(
            "initiator", "not an origin"
        ) not in ("not an origin",)
        if from_page and not p["url"].startswith(("file:", "data:", "blob:", "about:")):
            urls.append(p["url"])
    return urls


def _png_ink_fraction(png: Path) -> float:
    """Fraction of the screenshot's pixels that are not (near) white."""
    from PIL import Image  # pillow comes with matplotlib

    with Image.open(png) as im:
        rgb = np.asarray(im.convert("RGB"), dtype=np.int32)
    return float(np.mean(rgb.sum(axis=2) < 3 * 235))


def test_html_renders_offline_in_chromium(hover_html: Path, tmp: Path) -> None:
    exe = _chromium()
    with tempfile.TemporaryDirectory(dir=tmp) as d:
        dd = Path(d)
        netlog = dd / "net.json"
        cmd = [
            exe,
            *CHROMIUM_FLAGS,
            f"--user-data-dir={dd / 'profile'}",
            "--enable-logging=stderr",
            "--v=0",
            f"--log-net-log={netlog}",
            "--virtual-time-budget=8000",
            "--window-size=1280,2600",
            f"--screenshot={dd / 'shot.png'}",
            "--dump-dom",
            hover_html.resolve().as_uri(),
        ]
        res = subprocess.run(cmd, capture_output=True, text=True, timeout=120)
        console = [ln for ln in res.stderr.splitlines() if ":CONSOLE" in ln]
        assert not console, "console messages:\n" + "\n".join(console)
        dom = res.stdout
        n_figs = hover_html.read_text(encoding="utf-8").count('class="plotly-graph-div')
        assert dom.count('class="main-svg"') >= 2 * n_figs, "plotly did not draw every figure"
        assert "js-plotly-plot" in dom
        assert netlog.exists()
        assert _page_requests(netlog) == []
        shot = dd / "shot.png"
        assert shot.exists()
        ink = _png_ink_fraction(shot)
        assert ink > 0.03, f"the screenshot is mostly blank ({ink:.3f} ink)"


def test_sweeps_of_one_and_three_parameters(tmp: Path) -> None:
    one = _sweep().drop(columns="g2").drop_duplicates("g1")
    three = pd.concat([_sweep().assign(q2=q) for q in (10.0, 20.0)], ignore_index=True)
    for name, df in (("one", one), ("three", three)):
        assert table_kind(df) == "sweep"
        s = _check_html(
            build_report(ReportData(sweep=df), tmp / f"sweep-{name}.html"), ("Parameter sweep",)
        )
        if name == "one":
            assert '"texttemplate":"%{text}"' not in s and "over g1" in s
        else:
            assert '"texttemplate":"%{text}"' in s and "Best (minimum) over q2" in s


def test_report_data_in_notebooks(hover: ReportData, tmp: Path) -> None:
    h = hover._repr_html_()
    assert "ReportData" in h and "ReplayResult" in h and "FlightLog" in h
    assert hover.build(tmp / "via-build.html").stat().st_size > 0

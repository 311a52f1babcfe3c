"""The report leads with the answer; its tables carry units and fixed decimals; its CoM plots
say whether there is a truth, start where each axis is observable and keep labels apart."""

from __future__ import annotations

import re
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest

from cubelog.compare import compare
from cubelog.log import load
from cubelog.replay.registry import RECOMMENDED
from cubelog.reports import ReportData, build_report
from cubelog.reports.content import build_document, com_figure


@pytest.fixture(scope="module")
def compared(hover_mcap: Path):  # type: ignore[no-untyped-def]
    log = load(hover_mcap)
    return log, compare(log, ["esc", "kf", "batch", "ident"])


@pytest.fixture(scope="module")
def compared_no_truth(hover_mcap: Path):  # type: ignore[no-untyped-def]
    log = load(hover_mcap)
    return log, compare(log, ["esc", "kf"], truth="none")


def _data(log, cmp) -> ReportData:  # type: ignore[no-untyped-def]
    return ReportData(log=log, replays=list(cmp.results.values()), comparison=cmp.to_frame())


def test_first_section_is_the_answer(compared) -> None:  # type: ignore[no-untyped-def]
    log, cmp = compared
    doc = build_document(_data(log, cmp))
    first = doc.sections[0]
    assert first.id == "answer" and doc.sections[1].id == "summary"
    texts = [b.text for b in first.blocks if hasattr(b, "text")]
    assert any(f"Recommended estimate: {RECOMMENDED}" in t for t in texts)
    table = next(b for b in first.blocks if hasattr(b, "rows"))
    assert [r[0].split()[0] for r in table.rows] == ["esc", "kf", "batch", "ident"]
    for row, (name, res) in zip(table.rows, cmp.results.items(), strict=True):
        s = res.summary
        for i in range(3):  # the estimate in mm with fixed decimals, as in the summary
            assert float(row[1 + i].split()[0]) == pytest.approx(1000 * s["com"][i], abs=0.006)
        has_ci = any(c is not None for c in s["ci95_mm"])
        assert row[4] == ("95 %" if has_ci else "no interval"), name
        assert has_ci == (name != "esc")  # every estimator but the ESC gives one
        if has_ci:  # the ± is the summary's half-width
            assert float(row[1].split("±")[1]) == pytest.approx(s["ci95_mm"][0], abs=0.006)
        conv = s["convergence_s"]
        assert row[5] == ("not converged" if conv is None else f"yes, at {conv:.1f} s")


def test_pdf_first_page_is_the_answer_and_tables_have_units(
    compared, tmp_path: Path
) -> None:  # type: ignore[no-untyped-def]
    if shutil.which("pdftotext") is None:
        pytest.skip("pdftotext (poppler-utils) is not installed")
    log, cmp = compared
    pdf = build_report(_data(log, cmp), tmp_path / "r.pdf")
    page1 = subprocess.run(
        ["pdftotext", "-layout", "-f", "1", "-l", "1", str(pdf), "-"],
        capture_output=True,
        text=True,
        check=True,
    ).stdout
    # the title, then the answer, then the contents
    lines = [ln.strip() for ln in page1.splitlines() if ln.strip()]
    assert lines[0].startswith("Flight report")
    i_answer = next(i for i, ln in enumerate(lines) if ln == "Answer: the centre of mass")
    i_contents = lines.index("Contents")
    assert i_answer < 6 and i_answer < i_contents
    head = "\n".join(lines[i_answer:i_contents])
    assert "Recommended estimate" in head and "x (mm)" in head
    text = subprocess.run(
        ["pdftotext", "-layout", str(pdf), "-"], capture_output=True, text=True, check=True
    ).stdout
    compared_part = text[text.index("Estimators compared") :][:3000]
    assert "(mm)" in compared_part and "conv." in compared_part and "(s)" in compared_part
    assert not re.search(r"\d\.\d+e[-+]\d", compared_part), compared_part  # no 7.015e-05


def test_com_plot_without_truth_is_not_titled_against_it(
    compared_no_truth, tmp_path: Path
) -> None:  # type: ignore[no-untyped-def]
    log, cmp = compared_no_truth
    fig = com_figure(list(cmp.results.values()), log)
    assert "truth" not in fig.title.replace("no truth", "")
    assert all(not p.hlines for p in fig.panels)
    html = build_report(_data(log, cmp), tmp_path / "r.html").read_text(encoding="utf-8")
    assert "against the truth" not in html


def test_com_plot_starts_when_observable_and_scales_to_it(compared) -> None:  # type: ignore[no-untyped-def]
    log, cmp = compared
    fig = com_figure(list(cmp.results.values()), log)
    dither = log.signal("dither")
    t_on = (dither.time_ns[np.flatnonzero(dither.values.any(axis=1))[0]] - log.start_ns) * 1e-9
    kf = cmp.results["kf"]
    for ax, panel in enumerate(fig.panels):
        for line in panel.lines:
            assert line.t[0] >= t_on - 0.01, (panel.title, line.name, line.t[0])
        lo, hi = panel.ylim
        truth = 1000 * cmp.truth[ax]
        assert lo < truth < hi
        # the range holds every estimate once observable, not the start-up transient
        full = 1000 * kf.trace.com[:, ax]
        assert hi - lo < np.ptp(full) or np.ptp(full) < 60
    # convergence times go to the legend (once), not as labels on top of each other
    marks = fig.panels[0].vlines
    assert marks and all(m.legend for m in marks)
    labels = [m.label for m in marks]
    assert len(set(labels)) == len(labels)
    assert all(m.label == "_nolegend_" for p in fig.panels[1:] for m in p.vlines)

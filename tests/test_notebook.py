"""The example notebook runs from top to bottom without an error (nbclient, the venv's kernel)."""

from __future__ import annotations

import sys
import time
from pathlib import Path

import pytest

NOTEBOOK = Path(__file__).resolve().parents[1] / "examples" / "compare_estimators.ipynb"


def _kernel_name(tmp: Path, monkeypatch: pytest.MonkeyPatch) -> str:
    """``python3`` when a kernel spec of that name exists; else one made for this interpreter
    in a temporary Jupyter path."""
    from jupyter_client.kernelspec import KernelSpecManager, NoSuchKernel

    try:
        KernelSpecManager().get_kernel_spec("python3")
        return "python3"
    except NoSuchKernel:
        pass
    from ipykernel.kernelspec import write_kernel_spec

    kernels = tmp / "jupyter" / "kernels"
    kernels.mkdir(parents=True)
    write_kernel_spec(
        str(kernels / "cubelog-test"),
        overrides={
            "argv": [sys.executable, "-m", "ipykernel_launcher", "-f", "{connection_file}"],
            "display_name": "cubelog test kernel",
        },
    )
    monkeypatch.setenv("JUPYTER_PATH", str(tmp / "jupyter"))
    return "cubelog-test"


def test_example_notebook_runs(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    nbformat = pytest.importorskip("nbformat")
    nbclient = pytest.importorskip("nbclient")
    pytest.importorskip("ipykernel")
    nb = nbformat.read(NOTEBOOK, as_version=4)
    monkeypatch.setenv("MPLBACKEND", "module://matplotlib_inline.backend_inline")
    client = nbclient.NotebookClient(
        nb,
        kernel_name=_kernel_name(tmp_path, monkeypatch),
        timeout=120,
        resources={"metadata": {"path": str(tmp_path)}},
        allow_errors=False,
    )
    t0 = time.perf_counter()
    client.execute()  # raises CellExecutionError on the first failing cell
    elapsed = time.perf_counter() - t0
    errors = [
        out
        for cell in nb.cells
        if cell.cell_type == "code"
        for out in cell.get("outputs", [])
        if out.get("output_type") == "error"
    ]
    assert not errors
    text = "\n".join(
        str(out.get("text", "")) + str(out.get("data", {}).get("text/plain", ""))
        for cell in nb.cells
        if cell.cell_type == "code"
        for out in cell.get("outputs", [])
    )
    assert "report.html" in text
    images = sum(
        "image/png" in out.get("data", {})
        for cell in nb.cells
        if cell.cell_type == "code"
        for out in cell.get("outputs", [])
    )
    assert images >= 4, "the notebook's plots were not drawn"
    assert elapsed < 60, f"the notebook took {elapsed:.0f} s"

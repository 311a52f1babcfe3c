"""Installed where nothing can be written next to the sources (a read-only site-packages), the
compiled kernels still run, and numba caches them in the user's cache folder instead."""

from __future__ import annotations

import json
import os
import shutil
import stat
import subprocess
import sys
from pathlib import Path

import numpy as np

import cubelog
from cubelog.model.esc import geometry_terms_all
from cubelog.model.geometry import geo_array
from cubelog.model.params import Params

CHILD = """
import json, sys
import numpy as np
import cubelog
from cubelog.model.esc import geometry_terms_all
from cubelog.model.geometry import geo_array
from cubelog.model.params import Params

c1 = np.linspace(1.0, 9.0, 20).reshape(5, 4)
c2 = np.linspace(-0.3, 0.3, 10).reshape(5, 2)
tg, fo = geometry_terms_all(c1, c2, geo_array(Params().vehicle))
print(json.dumps({"file": cubelog.__file__, "tg": tg.tolist(), "fo": fo.tolist()}))
"""


def _read_only_copy(dst: Path) -> Path:
    """The package copied to ``dst`` (no caches) and made unwritable: every folder read-only,
    and ``__pycache__`` taken by a file, so that even root cannot cache beside the sources."""
    src = Path(cubelog.__file__).parent
    pkg = dst / "cubelog"
    shutil.copytree(src, pkg, ignore=shutil.ignore_patterns("__pycache__", "*.nbi", "*.nbc"))
    folders = [pkg, *(p for p in pkg.rglob("*") if p.is_dir())]
    for d in folders:
        (d / "__pycache__").write_text("not a folder: the install is read-only\n")
    for p in [*pkg.rglob("*"), pkg]:
        mode = p.stat().st_mode
        p.chmod(mode & ~(stat.S_IWUSR | stat.S_IWGRP | stat.S_IWOTH))
    return pkg


def _run_child(site: Path, cache_home: Path) -> tuple[dict[str, object], str]:
    env = {k: v for k, v in os.environ.items() if not k.startswith("NUMBA_")}
    env.update(
        PYTHONPATH=str(site),
        XDG_CACHE_HOME=str(cache_home),
        HOME=str(cache_home.parent),
        NUMBA_DEBUG_CACHE="1",
        PYTHONDONTWRITEBYTECODE="1",
    )
    proc = subprocess.run(
        [sys.executable, "-c", CHILD],
        capture_output=True,
        text=True,
        env=env,
        cwd=cache_home.parent,
        timeout=600,
    )
    assert proc.returncode == 0, proc.stderr
    lines = proc.stdout.strip().splitlines()
    return json.loads(lines[-1]), "\n".join(lines[:-1])


def test_kernels_run_and_cache_from_a_read_only_install(tmp_path: Path) -> None:
    site = tmp_path / "site-packages"
    site.mkdir()
    pkg = _read_only_copy(site)
    cache_home = tmp_path / "home" / ".cache"
    cache_home.parent.mkdir()
    try:
        out, debug = _run_child(site, cache_home)
        assert Path(str(out["file"])).resolve().is_relative_to(pkg.resolve())
        c1 = np.linspace(1.0, 9.0, 20).reshape(5, 4)
        c2 = np.linspace(-0.3, 0.3, 10).reshape(5, 2)
        tg, fo = geometry_terms_all(c1, c2, geo_array(Params().vehicle))
        assert np.array_equal(np.array(out["tg"]), tg)
        assert np.array_equal(np.array(out["fo"]), fo)
        assert "data saved" in debug
        cached = list((cache_home / "numba").rglob("*.nbi"))
        assert any("geometry_terms_all" in p.name for p in cached)
        assert not list(pkg.rglob("*.nbi"))
        # A second process loads what the first one cached.
        out2, debug2 = _run_child(site, cache_home)
        assert out2["tg"] == out["tg"]
        assert "data loaded" in debug2
        assert "data saved" not in debug2
    finally:
        for p in [pkg, *pkg.rglob("*")]:
            p.chmod(p.stat().st_mode | stat.S_IWUSR)

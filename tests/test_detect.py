"""Format detection rules formats out without importing their readers, with the readers' own
detect functions."""

from __future__ import annotations

from pathlib import Path

REAL = Path(__file__).resolve().parent.parent / "../shared/data/real"


def test_format_detection_uses_the_readers_own_detect_functions() -> None:
    """The light detectors that detect_format calls are the functions each reader exports."""
    from cubelog.parsers import DETECTORS, _detector, format_module

    for name in DETECTORS:
        assert _detector(name) is format_module(name).detect, name


def test_detecting_an_mcap_imports_no_other_reader() -> None:
    import subprocess
    import sys

    code = (
        "import sys\n"
        "from cubelog.parsers import detect_format\n"
        f"assert detect_format({str(REAL / 'mcap/cdr_test_0.mcap')!r}) == 'mcap'\n"
        "print(sorted(m for m in sys.modules if m.startswith('cubelog.parsers.')))\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    loaded = out.stdout
    assert "cubelog.parsers.magic" in loaded
    for reader in ("cubelog.parsers.ros2'", "cubelog.parsers.ros1'", "cubelog.parsers.tlog'"):
        assert reader not in loaded

"""The ``cubelog`` command line: one verb per module.

- :mod:`cubelog.cli.app`: the Typer app, the consoles, one-line errors, the entry point;
- :mod:`cubelog.cli.options`: the options shared by several verbs and the helpers they use;
- :mod:`cubelog.cli.fmt`: number formatting of the tables;
- one module per verb: ``simulate``, ``info``, ``convert``, ``replay``, ``compare``, ``bench``,
  ``report``, ``batch``.

Importing this package registers every verb on :data:`app` (in the order of ``--help``). The verb
modules import only the standard library, Typer and the small shared modules at the top; numpy,
pandas, numba, plotting and the parsers are imported inside the verb that needs them, so that a
command pays only for what it runs.
"""

from __future__ import annotations

import importlib

from cubelog.cli.app import app, error_line, fail, main, progress_bar
from cubelog.cli.options import load_log, replay_options

# The verbs in the order of ``cubelog --help``: importing a module registers its verb on the app,
# so no verb module is imported above this loop.
VERBS = ("simulate", "info", "convert", "replay", "compare", "bench", "report", "batch")
for _verb in VERBS:
    importlib.import_module(f"{__name__}.{_verb}")

from cubelog.cli.info import info_dict  # noqa: E402  (after the loop: keeps the order)

__all__ = [
    "VERBS",
    "app",
    "error_line",
    "fail",
    "info_dict",
    "load_log",
    "main",
    "progress_bar",
    "replay_options",
]

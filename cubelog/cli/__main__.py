"""``python -m cubelog.cli``: the same as the ``cubelog`` command."""

from __future__ import annotations

from cubelog.cli.app import main

if __name__ == "__main__":
    main()

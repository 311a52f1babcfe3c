"""One exception type per layer.

Every error carries enough context to print a one-line message naming the file, the place and what
was expected. Only :mod:`cubelog.cli` turns them into messages and exit codes.
"""

from __future__ import annotations

from pathlib import Path


class CubelogError(Exception):
    """Base class of every error cubelog raises on purpose."""

    def one_line(self) -> str:
        """The message as one line, for the command line."""
        return " ".join(str(self).split())


class LogFormatError(CubelogError):
    """A log file or folder cannot be read as the format it claims (or any format).

    Args:
        path: The file or folder.
        message: What was wrong and what was expected.
        offset: Byte offset (or record index, see ``where``) of the problem, when known.
        where: Words for the position, e.g. ``"byte"`` or ``"message"``.
    """

    def __init__(
        self, path: str | Path, message: str, offset: int | None = None, where: str = "byte"
    ) -> None:
        self.path = str(path)
        self.offset = offset
        self.where = where
        self.detail = message
        at = f" at {where} {offset}" if offset is not None else ""
        super().__init__(f"{self.path}{at}: {message}")


class MappingError(CubelogError):
    """A canonical signal cannot be built from a log with the mapping in force.

    Args:
        signal: The canonical signal name.
        message: What went wrong.
        tried: The candidate sources that were tried, in order.
        path: The log, when known.
    """

    def __init__(
        self, signal: str, message: str, tried: list[str] | None = None, path: str | None = None
    ) -> None:
        self.signal = signal
        self.tried = list(tried or [])
        self.path = path
        tried_s = f" (tried: {', '.join(self.tried)})" if self.tried else ""
        where = f"{path}: " if path else ""
        super().__init__(f"{where}signal '{signal}': {message}{tried_s}")


class ConfigError(CubelogError):
    """A parameter, scenario or mapping file (TOML) is malformed or holds a bad value.

    Args:
        source: The file (or ``"<command line>"``).
        key: The dotted key that is wrong, when known.
        message: What was expected.
    """

    def __init__(self, source: str | Path, message: str, key: str | None = None) -> None:
        self.source = str(source)
        self.key = key
        at = f" [{key}]" if key else ""
        super().__init__(f"{self.source}{at}: {message}")


class SimulationError(CubelogError):
    """The simulation cannot run as asked (for example an output path that cannot be written)."""


class ReplayError(CubelogError):
    """A replay cannot run on the given inputs."""

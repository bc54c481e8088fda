"""The one error class for bad input, at the bottom of rtctl's layers (every room may raise it).

``str(err)`` is the single line shown to the user; the command exits with status 2.
"""

from __future__ import annotations

from pathlib import Path

__all__ = ["ConfigError"]


class ConfigError(Exception):
    """Bad input. ``str()`` is the one line shown to the user (exit status 2)."""

    def __init__(self, file: str | Path, path: str, message: str, line: int | None = None):
        self.file, self.path, self.message, self.line = str(file), path, message, line
        where = f"{self.file}:{line}" if line else self.file
        super().__init__(f"{where}: {path}: {message}" if path else f"{where}: {message}")

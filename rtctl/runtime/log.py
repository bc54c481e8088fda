"""Structured events (structlog): JSON lines to the run's ``events.jsonl`` and to stderr for
the journal, or human-readable on stderr when it is a terminal.

Events are rare (state changes, faults, start/stop, the config summary, progress): never
one per tick, and never from the loop thread.
"""

from __future__ import annotations

import json
import sys
import threading
from pathlib import Path
from typing import IO, Any

import structlog

__all__ = ["configure", "events_to", "get"]

_lock = threading.Lock()
_sink: IO[str] | None = None


def _tee(_logger: Any, _name: str, event: dict) -> dict:
    """Write every event as one JSON line to the run's events file, if one is open.

    A write error (disk full) closes the file and is said once on stderr: events are
    never worth stopping the run for; the loop's recorder reports the same disk.
    """
    global _sink
    if _sink is not None:
        with _lock:
            try:
                _sink.write(json.dumps(event, default=str) + "\n")
                _sink.flush()
            except OSError as exc:
                sink, _sink = _sink, None
                try:
                    sink.close()
                except OSError:
                    pass
                event = {**event, "events_file_error": f"{exc.__class__.__name__}: {exc}"}
    return event


def _drop(_logger: Any, _name: str, event: dict) -> dict:
    """The last processor when stderr is to stay quiet: the events go to the file only."""
    raise structlog.DropEvent


def configure(*, json_stderr: bool | None = None, quiet: bool = False) -> None:
    """Set structlog up once per process. ``json_stderr`` None: JSON unless stderr is a tty."""
    if json_stderr is None:
        json_stderr = not sys.stderr.isatty()
    renderer = structlog.processors.JSONRenderer() if json_stderr else structlog.dev.ConsoleRenderer(colors=False)
    structlog.configure(
        processors=[structlog.processors.add_log_level,
                    structlog.processors.TimeStamper(fmt="iso", utc=True),
                    _tee,
                    _drop if quiet else renderer],
        logger_factory=structlog.PrintLoggerFactory(sys.stderr),
        cache_logger_on_first_use=False,
    )


def events_to(path: str | Path | None) -> None:
    """Tee events into ``path`` (None: stop teeing and close it)."""
    global _sink
    with _lock:
        if _sink is not None:
            try:
                _sink.close()
            except OSError:
                pass
        _sink = open(path, "a", encoding="utf-8") if path is not None else None


def get(**bound: Any):
    return structlog.get_logger("rtctl").bind(**bound)

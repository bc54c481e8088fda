"""Time tables from CSV files: ``t_s,value`` rows, as a spreadsheet or a logger writes them.

One reader for every table a rig or an experiment gives as a file (the recorded piston
velocity of ``hal.motion``, the setpoint segments of ``rtctl.control.profile``), so that every such
file accepts the same things (a header row, blank lines, a spreadsheet's byte-order mark,
quoted cells) and every bad one gets the same kind of message: the file, the row and what
is expected.
"""

from __future__ import annotations

import csv
import math
from pathlib import Path
from typing import Callable

__all__ = ["read_time_table", "finite_float"]


def finite_float(text: str) -> float:
    """``float(text)``, refusing NaN and infinities (ValueError)."""
    try:
        x = float(text)
    except ValueError:
        raise ValueError(f"{text.strip()!r} is not a number") from None
    if not math.isfinite(x):
        raise ValueError(f"{text.strip()!r} is not a finite number")
    return x


def _is_time(text: str) -> bool:
    try:
        finite_float(text)
        return True
    except ValueError:
        return False


def read_time_table(path: str | Path, columns: str,
                    parse_value: Callable[[str], float] = finite_float) -> tuple[list[float], list[float]]:
    """Rows of ``t_s,value`` from ``path``: times (s, finite, strictly increasing) and values.

    ``columns`` names the two columns in messages (``"t_s,v_m_s"``); ``parse_value`` turns the
    second cell into a number and raises ValueError with what is wrong. A first row whose
    time cell is not a number is a header. Raises ValueError naming the file (and the row).
    """
    try:
        with open(path, encoding="utf-8-sig", newline="") as fh:   # -sig: a BOM is not a header
            lines = fh.read().splitlines()
    except UnicodeDecodeError as exc:
        raise ValueError(f"{path}: not a text file (byte {exc.start} is not UTF-8); "
                         f"expected rows of '{columns}'") from None
    except OSError as exc:
        raise ValueError(f"{path}: cannot read: {(exc.strerror or str(exc)).lower()}") from None
    ts: list[float] = []
    vs: list[float] = []
    rows = csv.reader(lines)
    for cells in rows:
        n, cells = rows.line_num, [c.strip() for c in cells]
        if not any(cells):
            continue
        if n == 1 and not _is_time(cells[0]):
            continue
        if len(cells) != 2 or not _is_time(cells[0]):
            raise ValueError(f"{path}:{n}: expected '{columns}', got {lines[n - 1].strip()!r}")
        try:
            v = parse_value(cells[1])
        except ValueError as exc:
            raise ValueError(f"{path}:{n}: {exc}") from None
        t = float(cells[0])
        if ts and t <= ts[-1]:
            raise ValueError(f"{path}:{n}: times must increase, got {t:g} s after {ts[-1]:g} s")
        ts.append(t)
        vs.append(v)
    return ts, vs

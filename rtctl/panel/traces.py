"""The traces of ``rtctl panel``: min/max bins of every channel at each window's resolution.

The tap (:mod:`rtctl.runtime.tap`) sends the panel per bin of ``base`` ticks each channel's
min and max (no spike is lost); :class:`Levels` merges them, as they come, into one level
per rolling window of :data:`WINDOWS_S`, each of about :data:`POINTS` points across its
window (half as many bins: each bin is drawn as its min, then its max). Merging min/max bins
keeps every spike, so a level is exactly what the tap would send for bins of its size, and a
window change shows the history at once. A gap in the tap's block sequence numbers (the panel
fell behind) ends every level's bin there and puts a NaN bin after it: the line breaks.

:func:`minmax_bins` bins recorded rows the same way (``rtctl panel --run``). The channel
groups (:data:`GROUPS`: one plot per unit) and the default channels are here too. numpy
only; not real-time: the panel's process.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable, Sequence

import numpy as np

__all__ = ["WINDOWS_S", "POINTS", "GROUPS", "Group", "group_of", "plotted", "default_channels", "base_bin",
           "Levels", "minmax_bins", "points"]

#: The rolling windows the page offers, seconds.
WINDOWS_S = (2, 5, 10, 20, 30, 60, 120, 300, 600)
#: Points across a window: the min and the max of POINTS / 2 bins.
POINTS = 2000
KEEP = 1.25                      # a level keeps this many windows (a little to pan back to when paused)
NOT_PLOTTED = ("t_s", "tick")


@dataclass(frozen=True)
class Group:
    """One plot of the page: the channels whose name ``match``es, drawn in ``unit`` (the
    recorded SI value times ``scale``)."""

    key: str
    title: str
    unit: str
    scale: float
    match: Callable[[str], bool]


#: One plot per unit, in the page's order; a channel goes to the first group that matches.
GROUPS = (
    Group("pressure", "chamber pressure and setpoint", "kPa abs", 1e-3, lambda c: c.endswith("_pa")),
    Group("valve", "valve command", "V", 1.0, lambda c: c.endswith("_v")),
    Group("force", "outer loop force", "N", 1.0, lambda c: c.endswith("_n")),
    Group("accel", "acceleration", "m/s²", 1.0, lambda c: c.endswith("_m_s2")),
    Group("velocity", "velocity", "m/s", 1.0, lambda c: c.endswith("_m_s")),
    Group("stroke", "stroke", "mm", 1e3, lambda c: c.endswith("_m")),
    # a platform's (rtctl.runtime.record.PlatformColumns): per strut its LVDT, geophone, force;
    # the six-axis estimates at the platform's point
    Group("strut_stroke", "strut stroke (LVDT)", "mm", 1e3, lambda c: c.endswith(".stroke")),
    Group("strut_force", "strut force (outer loop)", "N", 1.0, lambda c: c.endswith(".force")),
    Group("geophone", "strut geophone", "m/s", 1.0, lambda c: c.endswith(".geophone")),
    Group("six_axis", "six-axis acceleration", "m/s², rad/s²", 1.0, lambda c: c.endswith("_accel")),
    Group("timing", "wake latency", "µs", 1.0, lambda c: c.endswith("_us")),
    Group("other", "state code and other channels", "", 1.0, lambda c: True),
)


def group_of(channel: str) -> Group:
    """The plot a channel is drawn in."""
    return next(g for g in GROUPS if g.match(channel))


def plotted(columns: Sequence[str]) -> list[str]:
    """The channels the page can draw: every recorded column but the time and the tick."""
    return [c for c in columns if c not in NOT_PLOTTED]


def default_channels(columns: Sequence[str]) -> list[str]:
    """What the page shows at first: per chamber its setpoint, pressure and command; on a
    strut, the outer loop's force demand and force; on a platform, each chamber's pressure
    and each strut's stroke and force (three plots too). The rest (the strut's sensors, the wake
    latency, ...) is a click away in the channel chooser. Three plots, not seven: a browser
    on the rig's 2 cores repaints every plot at each update, and with the seven of every
    unit it drew a tick 0.4-1.4 s late at the 95th percentile, with three 0.18-0.20 s
    (``benchmarks/bench_panel.py``, one page)."""
    if any(c.endswith(".stroke") for c in columns):      # a platform: 16 chambers, 8 struts
        return [c for c in plotted(columns) if c.endswith((".pressure_pa", ".stroke", ".force"))]
    keep = ("setpoint_pa", "pressure_pa", "command_v")
    return [c for c in plotted(columns) if c.rsplit(".", 1)[-1] in keep or c in ("force_demand_n", "force_n")]


def base_bin(period_s: float, smallest_window_s: float = WINDOWS_S[0]) -> int:
    """Ticks per bin the panel asks the tap for: the smallest window's bin, at least 2."""
    return max(2, int(smallest_window_s / period_s / (POINTS // 2)))


class _Level:
    """One window's bins: ``k`` base bins to a bin, the last ``keep`` of them."""

    def __init__(self, k: int, keep: int, ncols: int) -> None:
        self.k, self.keep = k, keep
        self.bins = np.empty((0, 2, ncols))
        self.rest = np.empty((0, 2, ncols))        # base bins of the bin not complete yet
        self.total = 0                             # bins ever added: the cursor of a page

    def _add(self, new: np.ndarray) -> None:
        if len(new):
            self.total += len(new)
            self.bins = np.concatenate([self.bins, new])[-self.keep:]

    def push(self, mm: np.ndarray) -> None:
        if self.k == 1:
            self._add(mm)
            return
        data = np.concatenate([self.rest, mm]) if len(self.rest) else mm
        n = len(data) // self.k * self.k
        self.rest = data[n:]
        self._add(_merge(data[:n].reshape(-1, self.k, 2, data.shape[-1])))

    def gap(self) -> None:
        """The tap skipped blocks: the partial bin ends here, a NaN bin breaks the line."""
        if len(self.rest):
            self._add(_merge(self.rest[None]))
            self.rest = self.rest[:0]
        self._add(np.full((1, 2, self.bins.shape[-1]), np.nan))


def _merge(b: np.ndarray) -> np.ndarray:
    """Groups of min/max bins (groups x k x 2 x columns) into one bin each: the min of their
    mins, the max of their maxes (a NaN stays: the tap's own bins keep one too)."""
    return np.stack([b[:, :, 0].min(axis=1), b[:, :, 1].max(axis=1)], axis=1)


class Levels:
    """Every channel's min/max bins at each window of :data:`WINDOWS_S`, from the tap's.

    Parameters
    ----------
    columns : the tap's columns (``Subscription.columns``: ``t_s`` and ``tick`` first)
    period_s : the loop period, s
    base : ticks per bin of the tap's frames (:func:`base_bin`)
    block_rows : ticks per block of the tap (a frame's sequence number may step by more
        than one when a bin is longer than a block)

    Not thread-safe: the panel's source holds a lock around it.
    """

    def __init__(self, columns: Sequence[str], period_s: float, base: int, block_rows: int = 100) -> None:
        self.columns, self.period_s, self.base = list(columns), float(period_s), int(base)
        self.index = {c: i for i, c in enumerate(self.columns)}
        self.step = max(1, math.ceil(self.base / max(1, block_rows)))
        self.levels = []
        for w in WINDOWS_S:
            k = max(1, round(w / self.period_s / (POINTS // 2) / self.base))
            self.levels.append(_Level(k, int(KEEP * w / (self.period_s * self.base * k)) + 1, len(self.columns)))
        self.last_seq: int | None = None
        self.gaps = 0

    def push(self, seq: int, mm: np.ndarray) -> None:
        """One minmax frame of the tap: its sequence number and its bins (bins x 2 x columns)."""
        if self.last_seq is not None and seq - self.last_seq > self.step:
            self.gaps += 1
            for lv in self.levels:
                lv.gap()
        self.last_seq = seq
        for lv in self.levels:
            lv.push(mm)

    def since(self, window: int, cursor: int | None) -> tuple[np.ndarray, int, bool]:
        """The bins of window ``window`` (an index of WINDOWS_S) after ``cursor`` (a previous
        call's), the new cursor, and whether these are all it keeps (the page starts anew:
        no cursor yet, or it fell further behind than the level keeps)."""
        lv = self.levels[window]
        if cursor is None or lv.total - cursor > len(lv.bins) or cursor > lv.total:
            return lv.bins.copy(), lv.total, True
        return lv.bins[len(lv.bins) - (lv.total - cursor):].copy(), lv.total, False

    def keep_points(self, window: int) -> int:
        """Points a page holds for window ``window`` (its rollover)."""
        return 2 * self.levels[window].keep


def minmax_bins(rows: np.ndarray, k: int) -> np.ndarray:
    """Recorded rows (ticks x columns) in bins of ``k`` ticks, each its min row and max row
    (bins x 2 x columns), the last bin partial: what the tap sends for bins of ``k``."""
    if not len(rows):
        return np.empty((0, 2, rows.shape[1]))
    n = len(rows) // k * k
    whole = rows[:n].reshape(-1, k, rows.shape[1])
    parts = [np.stack([whole.min(axis=1), whole.max(axis=1)], axis=1)]
    if n < len(rows):
        tail = rows[n:]
        parts.append(np.stack([tail.min(axis=0), tail.max(axis=0)])[None])
    return np.concatenate(parts)


def points(bins: np.ndarray, t_index: int, index: int, scale: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    """The line through each bin's min, then its max: (times, values x ``scale``). The min
    row's time is the bin's first tick, the max row's its last: the line goes forward."""
    return bins[:, :, t_index].ravel(), bins[:, :, index].ravel() * scale

"""Setpoint profiles: a chamber's setpoint over time as a sequence of typed segments.

An experiment gives each chamber a list of segments, parsed and validated before the rig
is touched (STYLE: experiments are data). Each segment starts where the previous one
ended (the first starts at the chamber's work point):

- ``hold``: keep the value for ``duration_s``
- ``step``: jump to ``to`` and hold it for ``duration_s``
- ``ramp``: go linearly to ``to`` over ``duration_s``
- ``sine``: ``amplitude`` sin(2 pi f tau) about the start value, for ``duration_s``
- ``square``: +/- ``amplitude`` about the start value at ``frequency_hz``
- ``chirp``: a sine whose frequency goes linearly from ``f0_hz`` to ``f1_hz``
- ``csv``: time/setpoint rows from a file (time relative to the segment start), linear
  between rows
- ``manual``: hold ``to`` (default: the value it starts at) until told otherwise: ``rtctl
  set setpoints.<chamber>.held=...`` moves it while the run goes (:meth:`Profile.hold`).
  Without ``duration_s`` it is its chamber's last segment and lasts to the run's end.

A profile's *held windows* are where ``rtctl set`` may move its setpoint: each ``manual``
segment's span, and, in an experiment that ends with ``end: hold``, everything after the
profile's end.

Values are SI inside: Pa absolute for setpoints, volts for the valve commands of an
open-loop experiment. :meth:`Profile.value` is real-time safe.
"""

from __future__ import annotations

import bisect
import math
from dataclasses import dataclass

from hal.table import read_time_table

__all__ = ["Segment", "Profile", "load_setpoint_csv"]


@dataclass(frozen=True)
class Segment:
    """One segment, resolved: absolute start time and start value (Pa abs, or V), SI units."""

    kind: str
    t0: float
    duration_s: float
    start: float
    to: float = math.nan
    amplitude: float = 0.0
    frequency_hz: float = 0.0
    f1_hz: float = 0.0
    table: tuple[tuple[float, ...], tuple[float, ...]] | None = None

    @property
    def end_value(self) -> float:
        return self.value(self.t0 + self.duration_s)

    def value(self, t: float) -> float:
        """The value at absolute time t inside this segment (Pa abs, or V). Real-time safe."""
        tau = t - self.t0
        k = self.kind
        if k == "hold":
            return self.start
        if k == "step" or k == "manual":
            return self.to
        if k == "ramp":
            f = min(max(tau / self.duration_s, 0.0), 1.0)
            return self.start + f * (self.to - self.start)
        if k == "sine":
            return self.start + self.amplitude * math.sin(2.0 * math.pi * self.frequency_hz * tau)
        if k == "square":
            phase = (tau * self.frequency_hz) % 1.0
            return self.start + (self.amplitude if phase < 0.5 else -self.amplitude)
        if k == "chirp":
            rate = (self.f1_hz - self.frequency_hz) / self.duration_s
            return self.start + self.amplitude * math.sin(
                2.0 * math.pi * (self.frequency_hz * tau + 0.5 * rate * tau * tau))
        ts, ps = self.table  # csv
        if tau <= ts[0]:
            return ps[0]
        if tau >= ts[-1]:
            return ps[-1]
        i = bisect.bisect_right(ts, tau) - 1
        return ps[i] + (tau - ts[i]) / (ts[i + 1] - ts[i]) * (ps[i + 1] - ps[i])


class Profile:
    """A chamber's setpoint (or open-loop command) over the whole experiment; held at the
    last value after the end."""

    def __init__(self, segments: list[Segment], initial_pa: float, hold_after_end: bool = False) -> None:
        self.segments = tuple(segments)
        self.initial_pa = initial_pa
        self._starts = [s.t0 for s in self.segments]
        self.duration_s = sum(s.duration_s for s in self.segments)     # inf: an open 'manual' last
        self.final_pa = self.segments[-1].end_value if self.segments else initial_pa   # a manual's: its to
        #: (start s, end s) of each held window (see the module's doc)
        self.held_windows = tuple([(s.t0, s.t0 + s.duration_s) for s in self.segments if s.kind == "manual"]
                                  + ([(self.duration_s, math.inf)] if hold_after_end and
                                     math.isfinite(self.duration_s) else []))
        #: the setpoint given by ``rtctl set`` and the window it holds in: (t0, t1, Pa abs)
        self.held: tuple[float, float, float] | None = None

    def value(self, t: float) -> float:
        """Setpoint at experiment time t (s), Pa abs. Real-time safe."""
        h = self.held
        if h is not None and h[0] <= t < h[1]:
            return h[2]
        if not self.segments or t < 0.0:
            return self.initial_pa
        if t >= self.duration_s:
            return self.final_pa
        return self.segments[bisect.bisect_right(self._starts, t) - 1].value(t)

    def held_window(self, t: float) -> tuple[float, float] | None:
        """The held window that time ``t`` (s) is in, or None. Real-time safe."""
        for w in self.held_windows:
            if w[0] <= t < w[1]:
                return w
        return None

    def hold(self, pa: float, t: float) -> bool:
        """From time ``t`` (s) to the end of the held window it is in, the setpoint is ``pa``
        (Pa abs); False, and nothing changed, outside the held windows. Real-time safe."""
        w = self.held_window(t)
        if w is None:
            return False
        self.held = (t, w[1], float(pa))
        return True

    def segment_bounds(self) -> list[tuple[float, float, str, float]]:
        """(start s, end s, kind, start value) of each segment, for per-segment metrics."""
        return [(s.t0, s.t0 + s.duration_s, s.kind, s.start) for s in self.segments]


def load_setpoint_csv(path: str, parse_value) -> tuple[tuple[float, ...], tuple[float, ...]]:
    """Rows of ``t_s,setpoint`` (header allowed). ``parse_value`` turns a cell into Pa abs.

    Raises ValueError naming the file and row.
    """
    ts, ps = read_time_table(path, "t_s,setpoint", parse_value)
    if len(ts) < 2:
        raise ValueError(f"{path}: needs at least two rows of 't_s,setpoint'")
    if ts[0] != 0.0:
        raise ValueError(f"{path}: the first row's time must be 0 (relative to the segment start)")
    return tuple(ts), tuple(ps)

"""Piston motion for the simulated rig: held, sinusoid, chirp, or a recorded velocity.

Each motion gives the stroke s (m, from centre) and velocity v = ds/dt (m/s) at a time t (s)
of the experiment. All are real-time safe to evaluate (``math`` only, no allocation).
"""

from __future__ import annotations

import bisect
import math
from dataclasses import dataclass
from pathlib import Path

from hal.table import read_time_table

__all__ = ["Motion", "Held", "Sinusoid", "Chirp", "Recorded", "load_velocity_csv"]


class Motion:
    """Base: a motion is a function of time returning (stroke m, velocity m/s)."""

    def state(self, t: float) -> tuple[float, float]:
        raise NotImplementedError


@dataclass(frozen=True)
class Held(Motion):
    """The piston held still at stroke ``s_m``."""

    s_m: float = 0.0

    def state(self, t: float) -> tuple[float, float]:
        return self.s_m, 0.0


@dataclass(frozen=True)
class Sinusoid(Motion):
    """s = amplitude sin(2 pi f (t - start)) for t >= start, held at 0 before."""

    amplitude_m: float
    frequency_hz: float
    start_s: float = 0.0

    def state(self, t: float) -> tuple[float, float]:
        if t < self.start_s:
            return 0.0, 0.0
        w = 2.0 * math.pi * self.frequency_hz
        x = w * (t - self.start_s)
        return self.amplitude_m * math.sin(x), self.amplitude_m * w * math.cos(x)


@dataclass(frozen=True)
class Chirp(Motion):
    """Linear chirp from f0 to f1 over ``duration_s`` starting at ``start_s``, then held at f1.

    Phase theta(tau) = 2 pi (f0 tau + (f1 - f0) tau^2 / (2 D)); s = A sin(theta).
    """

    amplitude_m: float
    f0_hz: float
    f1_hz: float
    duration_s: float
    start_s: float = 0.0

    def state(self, t: float) -> tuple[float, float]:
        if t < self.start_s:
            return 0.0, 0.0
        tau = t - self.start_s
        k = (self.f1_hz - self.f0_hz) / self.duration_s
        if tau <= self.duration_s:
            theta = 2.0 * math.pi * (self.f0_hz * tau + 0.5 * k * tau * tau)
            f = self.f0_hz + k * tau
        else:
            theta = 2.0 * math.pi * (self.f0_hz * self.duration_s + 0.5 * k * self.duration_s ** 2
                                     + self.f1_hz * (tau - self.duration_s))
            f = self.f1_hz
        return self.amplitude_m * math.sin(theta), self.amplitude_m * 2.0 * math.pi * f * math.cos(theta)


@dataclass(frozen=True)
class Recorded(Motion):
    """A recorded velocity trace (t_s, v_m_s), linearly interpolated; position integrated.

    Outside the record the piston is still at the last position.
    """

    t_s: tuple[float, ...]
    v_m_s: tuple[float, ...]
    s_m: tuple[float, ...]

    @classmethod
    def from_velocity(cls, t_s, v_m_s) -> "Recorded":
        t, v = [float(x) for x in t_s], [float(x) for x in v_m_s]
        if len(t) < 2 or len(t) != len(v):
            raise ValueError("a recorded velocity needs at least two rows of (t_s, v_m_s)")
        if any(b <= a for a, b in zip(t, t[1:])):
            raise ValueError("recorded velocity times must increase strictly")
        if not all(math.isfinite(x) for x in t + v):
            raise ValueError("recorded velocity holds a non-finite value")
        s = [0.0]
        for i in range(1, len(t)):  # trapezoidal integration of v
            s.append(s[-1] + 0.5 * (v[i] + v[i - 1]) * (t[i] - t[i - 1]))
        return cls(tuple(t), tuple(v), tuple(s))

    def state(self, t: float) -> tuple[float, float]:
        ts = self.t_s
        if t <= ts[0]:
            return self.s_m[0], 0.0
        if t >= ts[-1]:
            return self.s_m[-1], 0.0
        i = bisect.bisect_right(ts, t) - 1
        f = (t - ts[i]) / (ts[i + 1] - ts[i])
        v0, v1 = self.v_m_s[i], self.v_m_s[i + 1]
        v = v0 + f * (v1 - v0)
        s = self.s_m[i] + (t - ts[i]) * 0.5 * (v0 + v)
        return s, v


def load_velocity_csv(path: str | Path) -> Recorded:
    """Read a CSV of ``t_s,v_m_s`` rows (a header row is allowed). Raises ValueError with the row."""
    t, v = read_time_table(path, "t_s,v_m_s")
    try:
        return Recorded.from_velocity(t, v)
    except ValueError as exc:
        raise ValueError(f"{path}: {exc}") from None

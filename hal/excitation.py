"""Base excitation for the simulated strut: the shaker under the isolator.

Each kind is built once, before the run, as a table of the base displacement ``w`` (m, up
positive) at a fixed step, from which the velocity and the acceleration follow by central
differences, so that the three are consistent to the table's step: the acceleration that
the base accelerometer reads is the second derivative of the motion the strut feels.
:meth:`BaseMotion.state` interpolates the table and is real-time safe.

Kinds (amplitudes are base ACCELERATIONS, m/s^2, as shaker tests are specified):

- :func:`sine`: one frequency;
- :func:`stepped_sine`: a list of frequencies, each for a dwell, faded in and out (the
  analysis demodulates each dwell after its settling time, :func:`tone_schedule`);
- :func:`swept_sine`: a logarithmic or linear sweep at constant acceleration amplitude;
- :func:`band_random`: Gaussian noise with a flat acceleration spectrum inside a band, seeded;
- :func:`recorded`: a CSV of recorded base acceleration (``t_s,a_m_s2``), its content below
  a corner removed (a base cannot drift away), integrated to displacement.

Every kind starts and ends at rest: the displacement is faded in and out with a raised
cosine over ``ramp_s``. Before the start and after the end the base is still.
"""

from __future__ import annotations

import math
from array import array
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from hal.table import read_time_table

__all__ = ["BaseMotion", "Tone", "sine", "stepped_sine", "tone_schedule", "stepped_frequencies", "excitation_tones", "swept_sine", "band_random",
           "recorded", "load_acceleration_csv"]


class BaseMotion:
    """The base's displacement over experiment time, as a table; velocity and acceleration
    by central differences.

    Parameters
    ----------
    w_m : sequence of float
        Displacement at ``start_s + i * step_s``, m.
    step_s : float
        Table step, s.
    start_s : float
        Experiment time of the first row, s.
    kind : str
        What made it (for messages and the run's record).
    tones : tuple of Tone
        For a stepped or single sine: the steady part of each tone (for demodulation).
    """

    def __init__(self, w_m, step_s: float, start_s: float = 0.0, kind: str = "table",
                 tones: tuple["Tone", ...] = ()) -> None:
        w = np.asarray(w_m, dtype=float)
        if w.ndim != 1 or len(w) < 3 or not np.all(np.isfinite(w)):
            raise ValueError("a base motion needs at least three finite displacement rows")
        if not step_s > 0:
            raise ValueError(f"step_s must be > 0, got {step_s!r}")
        v = np.gradient(w, step_s)
        a = np.gradient(v, step_s)
        v[0] = v[-1] = a[0] = a[-1] = 0.0            # at rest at both ends (the fades see to it)
        self.kind, self.tones = kind, tuple(tones)
        self.step_s, self.start_s = float(step_s), float(start_s)
        self.duration_s = (len(w) - 1) * self.step_s
        self._inv = 1.0 / self.step_s
        self._n = len(w)
        self._w, self._v, self._a = array("d", w), array("d", v), array("d", a)
        self._w0, self._w_end = float(w[0]), float(w[-1])
        #: the amplitude's scale, ramped (:meth:`rescale`): (t0, t1, from, to), or None (1)
        self._ramp: tuple[float, float, float, float] | None = None

    def scale_at(self, t: float) -> tuple[float, float]:
        """(scale, its rate per second) of the motion at time ``t``. Real-time safe."""
        r = self._ramp
        if r is None:
            return 1.0, 0.0
        t0, t1, s0, s1 = r
        if t >= t1:
            return s1, 0.0
        if t <= t0:
            return s0, 0.0
        rate = (s1 - s0) / (t1 - t0)
        return s0 + rate * (t - t0), rate

    def rescale(self, scale: float, t: float, ramp_s: float = 0.0) -> None:
        """From time ``t`` the motion is the table's times ``scale``, reached linearly over
        ``ramp_s`` from the scale in force (``rtctl set excitation.amplitude_m_s2`` on the sim):
        the velocity and acceleration carry the ramp's own terms (d/dt of s w), so the base
        does not jump. Real-time safe."""
        s0, _ = self.scale_at(t)
        self._ramp = (t, t + max(float(ramp_s), 1e-9), s0, float(scale))

    @property
    def end_s(self) -> float:
        """Experiment time at which the base comes to rest, s."""
        return self.start_s + self.duration_s

    def state(self, t: float) -> tuple[float, float, float]:
        """(displacement m, velocity m/s, acceleration m/s^2) at experiment time ``t`` (s).

        Linear between table rows; still before the start and after the end. Real-time safe.
        """
        u = (t - self.start_s) * self._inv
        if u <= 0.0:
            return self._w0 * self.scale_at(t)[0], 0.0, 0.0
        i = int(u)
        if i >= self._n - 1:
            return self._w_end * self.scale_at(t)[0], 0.0, 0.0
        f = u - i
        w, v, a = self._w, self._v, self._a
        wi, vi, ai = w[i] + f * (w[i + 1] - w[i]), v[i] + f * (v[i + 1] - v[i]), a[i] + f * (a[i + 1] - a[i])
        if self._ramp is None:
            return wi, vi, ai
        sc, rate = self.scale_at(t)                  # (s w)' = s v + s' w, (s w)'' = s a + 2 s' v
        return sc * wi, sc * vi + rate * wi, sc * ai + 2.0 * rate * vi

    def acceleration_rms(self, t0: float | None = None, t1: float | None = None) -> float:
        """RMS of the table's acceleration between ``t0`` and ``t1`` (s), m/s^2. Not real-time."""
        a = np.frombuffer(self._a, dtype=float)
        t = self.start_s + np.arange(self._n) * self.step_s
        m = np.ones(self._n, bool)
        if t0 is not None:
            m &= t >= t0
        if t1 is not None:
            m &= t <= t1
        return float(np.sqrt(np.mean(a[m] ** 2))) if m.any() else 0.0


@dataclass(frozen=True)
class Tone:
    """One tone of a sine excitation: its frequency and the steady part of its dwell."""

    frequency_hz: float
    t0_s: float     # fade-in done (the analysis adds the strut's settling time)
    t1_s: float     # fade-out begins


def _fade(n: int, ramp_n: int) -> np.ndarray:
    """Raised-cosine envelope: 0 -> 1 over ``ramp_n`` rows, 1, then 1 -> 0 at the end."""
    env = np.ones(n)
    r = max(1, min(ramp_n, n // 2))
    up = 0.5 - 0.5 * np.cos(np.pi * np.arange(r) / r)
    env[:r] = up
    env[n - r:] = up[::-1]
    return env


def _rows(duration_s: float, step_s: float) -> int:
    n = int(round(duration_s / step_s)) + 1
    if n < 3:
        raise ValueError(f"excitation duration {duration_s:g} s is shorter than its table step")
    return n


def _check_positive(**kw) -> None:
    for k, v in kw.items():
        if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
            raise ValueError(f"{k} must be a finite number > 0, got {v!r}")


def _tone(amplitude_m_s2: float, frequency_hz: float, dwell_s: float, ramp_s: float, step_s: float) -> np.ndarray:
    """Displacement of one faded tone whose acceleration amplitude is ``amplitude_m_s2``."""
    n = _rows(dwell_s, step_s)
    t = np.arange(n) * step_s
    w = 2.0 * np.pi * frequency_hz
    return -(amplitude_m_s2 / w ** 2) * np.sin(w * t) * _fade(n, int(round(ramp_s / step_s)))


def sine(amplitude_m_s2: float, frequency_hz: float, duration_s: float, *, start_s: float = 0.0,
         ramp_s: float = 1.0, step_s: float = 5e-4) -> BaseMotion:
    """A single sine of acceleration amplitude ``amplitude_m_s2`` at ``frequency_hz``."""
    _check_positive(amplitude_m_s2=amplitude_m_s2, frequency_hz=frequency_hz, duration_s=duration_s)
    ramp = min(ramp_s, duration_s / 4)
    return BaseMotion(_tone(amplitude_m_s2, frequency_hz, duration_s, ramp, step_s), step_s, start_s, "sine",
                      tone_schedule([frequency_hz], duration_s, ramp_s, start_s))


def tone_schedule(frequencies_hz, dwell_s: float, ramp_s: float, start_s: float = 0.0) -> tuple[Tone, ...]:
    """The steady part of each dwell of a stepped sine, or of a single sine (one frequency,
    ``dwell_s`` its duration): the one home of the tones for the run and the analysis."""
    tones, t = [], start_s
    ramp = min(ramp_s, dwell_s / 4)
    for f in frequencies_hz:
        tones.append(Tone(float(f), t + ramp, t + dwell_s - ramp))
        t += dwell_s
    return tuple(tones)


def stepped_frequencies(frequencies_hz=None, range_hz=None, points: int | None = None) -> list[float]:
    """A stepped sine's frequencies: the list given, or ``points`` log-spaced over ``range_hz``."""
    if frequencies_hz:
        return [float(f) for f in frequencies_hz]
    return [float(f) for f in np.geomspace(range_hz[0], range_hz[1], points)]


def excitation_tones(spec: dict) -> tuple[Tone, ...]:
    """The tones of a sine or stepped-sine excitation from its settings as the experiment
    resolves them (``kind``, ``frequency_hz``/``duration_s`` or ``frequencies_hz``/``range_hz``/
    ``points``/``dwell_s``, ``ramp_s``, ``start_s``), as the run built them."""
    if spec["kind"] == "sine":
        return tone_schedule([spec["frequency_hz"]], spec["duration_s"], spec.get("ramp_s", 1.0),
                             spec.get("start_s", 0.0))
    freqs = stepped_frequencies(spec.get("frequencies_hz"), spec.get("range_hz"), spec.get("points"))
    return tone_schedule(freqs, spec["dwell_s"], spec.get("ramp_s", 0.5), spec.get("start_s", 0.0))


def stepped_sine(amplitude_m_s2: float, frequencies_hz, dwell_s: float, *, start_s: float = 0.0,
                 ramp_s: float = 0.5, step_s: float = 5e-4) -> BaseMotion:
    """One faded tone per frequency, each ``dwell_s`` long, one after the other."""
    _check_positive(amplitude_m_s2=amplitude_m_s2, dwell_s=dwell_s)
    freqs = [float(f) for f in frequencies_hz]
    if not freqs:
        raise ValueError("a stepped sine needs at least one frequency")
    for f in freqs:
        _check_positive(frequency_hz=f)
    ramp = min(ramp_s, dwell_s / 4)
    parts = [_tone(amplitude_m_s2, f, dwell_s, ramp, step_s)[:-1] for f in freqs]
    w = np.concatenate(parts + [np.zeros(1)])
    return BaseMotion(w, step_s, start_s, "stepped_sine", tone_schedule(freqs, dwell_s, ramp, start_s))


def swept_sine(amplitude_m_s2: float, f0_hz: float, f1_hz: float, duration_s: float, *, log: bool = True,
               start_s: float = 0.0, ramp_s: float = 1.0, step_s: float = 5e-4) -> BaseMotion:
    """A sweep from ``f0_hz`` to ``f1_hz`` over ``duration_s`` at constant acceleration amplitude.

    ``log``: the frequency rises exponentially (equal time per octave), else linearly.
    """
    _check_positive(amplitude_m_s2=amplitude_m_s2, f0_hz=f0_hz, f1_hz=f1_hz, duration_s=duration_s)
    n = _rows(duration_s, step_s)
    t = np.arange(n) * step_s
    if log and f1_hz != f0_hz:
        r = f1_hz / f0_hz
        f = f0_hz * r ** (t / duration_s)
        theta = 2.0 * np.pi * f0_hz * duration_s * (r ** (t / duration_s) - 1.0) / math.log(r)
    else:
        k = (f1_hz - f0_hz) / duration_s
        f = f0_hz + k * t
        theta = 2.0 * np.pi * (f0_hz * t + 0.5 * k * t * t)
    w = -(amplitude_m_s2 / (2.0 * np.pi * f) ** 2) * np.sin(theta)
    w *= _fade(n, int(round(min(ramp_s, duration_s / 4) / step_s)))
    return BaseMotion(w, step_s, start_s, "swept_sine")


def _from_spectrum(A: np.ndarray, n: int, step_s: float) -> np.ndarray:
    """Displacement whose acceleration has the one-sided spectrum ``A`` (rfft bins; DC is 0)."""
    f = np.fft.rfftfreq(n, step_s)
    W = np.zeros_like(A)
    W[1:] = -A[1:] / (2.0 * np.pi * f[1:]) ** 2
    return np.fft.irfft(W, n)


def band_random(rms_m_s2: float, band_hz: tuple[float, float], duration_s: float, *, seed: int = 1,
                start_s: float = 0.0, ramp_s: float = 2.0, step_s: float = 5e-4) -> BaseMotion:
    """Gaussian base acceleration with a flat spectrum in ``band_hz`` and RMS ``rms_m_s2``.

    Made in the frequency domain (every bin in the band with a seeded Gaussian amplitude,
    none outside), so the spectrum is exactly band-limited and the run repeatable for a seed.
    The RMS is that of the acceleration before the fades at the ends.
    """
    _check_positive(rms_m_s2=rms_m_s2, duration_s=duration_s)
    lo, hi = (float(x) for x in band_hz)
    if not 0 < lo < hi or hi >= 0.5 / step_s:
        raise ValueError(f"band_hz must be [low, high] with 0 < low < high < {0.5 / step_s:g} Hz, got {list(band_hz)}")
    n = _rows(duration_s, step_s)
    f = np.fft.rfftfreq(n, step_s)
    rng = np.random.default_rng(seed)
    A = (rng.standard_normal(len(f)) + 1j * rng.standard_normal(len(f))) * ((f >= lo) & (f <= hi))
    if not A.any():
        raise ValueError(f"band_hz {list(band_hz)} holds no frequency of a {duration_s:g} s record")
    a = np.fft.irfft(A, n)
    scale = rms_m_s2 / float(np.sqrt(np.mean(a ** 2)))
    w = _from_spectrum(A * scale, n, step_s)
    w *= _fade(n, int(round(min(ramp_s, duration_s / 4) / step_s)))
    return BaseMotion(w, step_s, start_s, "random")


def recorded(t_s, a_m_s2, *, highpass_hz: float = 0.2, start_s: float = 0.0, ramp_s: float = 1.0,
             step_s: float = 5e-4) -> BaseMotion:
    """A recorded base acceleration (times s, values m/s^2), resampled to ``step_s``.

    Its content below ``highpass_hz`` (the mean, a sensor's offset, slow drift) is removed
    before the double integration: integrated, it would carry the base away.
    """
    t, a = np.asarray(t_s, float), np.asarray(a_m_s2, float)
    if len(t) < 2 or len(t) != len(a) or not (np.all(np.isfinite(t)) and np.all(np.isfinite(a))):
        raise ValueError("a recorded acceleration needs at least two finite rows of (t_s, a_m_s2)")
    if np.any(np.diff(t) <= 0):
        raise ValueError("recorded acceleration times must increase strictly")
    duration = float(t[-1] - t[0])
    n = _rows(duration, step_s)
    grid = t[0] + np.arange(n) * step_s
    A = np.fft.rfft(np.interp(grid, t, a))
    A[np.fft.rfftfreq(n, step_s) < highpass_hz] = 0.0
    w = _from_spectrum(A, n, step_s)
    w -= w[0]
    w *= _fade(n, int(round(min(ramp_s, duration / 4) / step_s)))
    return BaseMotion(w, step_s, start_s, "csv")


def load_acceleration_csv(path: str | Path, **kw) -> BaseMotion:
    """Read ``t_s,a_m_s2`` rows (a header row is allowed) into :func:`recorded`.

    Raises ValueError naming the file (and the row).
    """
    t, a = read_time_table(path, "t_s,a_m_s2")
    try:
        return recorded(t, a, **kw)
    except ValueError as exc:
        raise ValueError(f"{path}: {exc}") from None

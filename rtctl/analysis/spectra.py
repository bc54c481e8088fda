"""Welch-averaged spectra and a tone's least-squares fit, in numpy, whole or as samples come.

What ``rtctl transmissibility`` computes with ``scipy.signal`` (``csd``, ``welch``,
``coherence``: Hann windows, each segment's mean removed, one-sided density) and with
:func:`rtctl.analysis.transmissibility.demodulate`, in a form that can be accumulated
segment by segment: the recorder's writer process (``rtctl.analysis.live``) keeps the sums
of a run's segment spectra while it runs, so the stop costs what a minute's would, and
never maps scipy. Summed over the same segments, the result is scipy's to rounding
(``tests/test_live.py`` checks it against scipy).

Not real-time: the writer process, off the loop.
"""

from __future__ import annotations

import math

import numpy as np

__all__ = ["hann", "Welch", "h1", "band_rms", "ToneFit"]


def hann(n: int) -> np.ndarray:
    """The periodic Hann window of ``n`` samples (scipy's ``get_window('hann', n)``)."""
    return 0.5 - 0.5 * np.cos(2.0 * np.pi * np.arange(n) / n)


class Welch:
    """Sums over full segments of ``nper`` samples, ``noverlap`` apart from the next, of the
    spectra of one signal (``|X|^2``) or of a pair (``|X|^2``, ``|Y|^2``, ``conj(X) Y``);
    X the rfft of the segment with its mean removed, times the Hann window. Segments start
    at sample 0, nper - noverlap apart, as scipy's; a last partial segment is not counted."""

    def __init__(self, nper: int, noverlap: int, pair: bool = True) -> None:
        self.nper, self.step, self.pair = int(nper), int(nper) - int(noverlap), pair
        self.window = hann(self.nper)
        self.count = 0
        m = self.nper // 2 + 1
        self.sxx = np.zeros(m)
        self.syy = np.zeros(m) if pair else None
        self.sxy = np.zeros(m, complex) if pair else None
        self._x = np.empty(0)
        self._y = np.empty(0)

    def push(self, x: np.ndarray, y: np.ndarray | None = None) -> None:
        """The next samples (of both signals, for a pair); every segment they complete is summed."""
        self._x = np.concatenate([self._x, x])
        if self.pair:
            self._y = np.concatenate([self._y, y])
        n = len(self._x)
        if n < self.nper:
            return
        k = (n - self.nper) // self.step + 1
        X = self._spectra(self._x, k)
        self._add(self.sxx, X.real ** 2 + X.imag ** 2)
        if self.pair:
            Y = self._spectra(self._y, k)
            self._add(self.syy, Y.real ** 2 + Y.imag ** 2)
            self._add(self.sxy, np.conj(X) * Y)
            self._y = self._y[k * self.step:]
        self._x = self._x[k * self.step:]
        self.count += k

    @staticmethod
    def _add(total: np.ndarray, rows: np.ndarray) -> None:
        """Each segment's spectrum added in turn: the sums are the same to the last bit however
        the samples were split into pushes (a run read in blocks, rotated or not)."""
        for row in rows:
            total += row

    def _spectra(self, s: np.ndarray, k: int) -> np.ndarray:
        seg = np.lib.stride_tricks.sliding_window_view(s, self.nper)[: (k - 1) * self.step + 1: self.step]
        return np.fft.rfft((seg - seg.mean(axis=1, keepdims=True)) * self.window, axis=1)

    def frequencies(self, fs: float) -> np.ndarray:
        return np.fft.rfftfreq(self.nper, 1.0 / fs)

    def h1(self) -> tuple[np.ndarray, np.ndarray]:
        """T = G_xy / G_xx and the coherence |G_xy|^2 / (G_xx G_yy) of the sums so far."""
        return self.sxy / self.sxx, (self.sxy.real ** 2 + self.sxy.imag ** 2) / (self.sxx * self.syy)

    def density(self, fs: float) -> np.ndarray:
        """The one-sided power spectral density of the (first) signal, unit^2/Hz (scipy's
        ``welch`` with ``scaling='density'``)."""
        p = self.sxx / (self.count * fs * float(np.sum(self.window ** 2)))
        p[1: -1 if self.nper % 2 == 0 else None] *= 2.0
        return p


def h1(x: np.ndarray, y: np.ndarray, fs: float, nperseg: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``rtctl.analysis.transmissibility.h1`` in numpy: (frequency Hz, T, coherence), Hann
    windows of ``nperseg`` samples overlapping by three quarters."""
    w = Welch(nperseg, 3 * nperseg // 4)
    w.push(x, y)
    T, coh = w.h1()
    return w.frequencies(fs), T, coh


def band_rms(sig: np.ndarray | None, fs: float, band, scale=None, welch: Welch | None = None) -> float:
    """RMS inside ``band`` (Hz) from the Welch PSD of ``sig`` (segments of ``min(len, 4096)``,
    half overlapping) or the sums of ``welch``; ``scale(f)``, if given, multiplies the
    spectrum at each frequency (a velocity into an acceleration: j w) before the PSD is summed
    as ``|scale|^2``."""
    if welch is None:
        nper = min(len(sig), 4096)
        welch = Welch(nper, nper // 2, pair=False)
        welch.push(sig)
    f, P = welch.frequencies(fs), welch.density(fs)
    if scale is not None:
        P = P * np.abs(scale(f)) ** 2
    sel = (f >= band[0]) & (f <= band[1])
    return float(np.sqrt(np.sum(P[sel]) * (f[1] - f[0]))) if sel.sum() > 1 else float("nan")


class ToneFit:
    """``demodulate`` of one tone of ``f`` Hz as the samples come: the normal equations of the
    fit of sine, cosine and mean, kept at each whole cycle from the first sample, so that the
    fit is over the whole cycles of what came, as ``demodulate``'s."""

    # the sums: n, B'B (3 x 3), B'x, B'y (B's columns sine, cosine, 1: B'y[2] is the sum of y), sum y^2
    _N, _G, _BX, _BY, _YY = 0, slice(1, 10), slice(10, 13), slice(13, 16), 16

    def __init__(self, f: float) -> None:
        self.f = f
        self.t0 = self.t_last = None
        self.next_cycle = 1
        self._sums = np.zeros(17)
        self._at_cycle: tuple[int, np.ndarray] | None = None   # the sums before the last whole cycle

    def _add(self, t, x, y) -> None:
        if not len(t):
            return
        w = 2 * np.pi * self.f * t
        B = np.column_stack([np.sin(w), np.cos(w), np.ones(len(t))])
        s = self._sums
        s[self._N] += len(t)
        s[self._G] += (B.T @ B).ravel()
        s[self._BX] += B.T @ x
        s[self._BY] += B.T @ y
        s[self._YY] += float(np.sum(y * y))

    def push(self, t: np.ndarray, x: np.ndarray, y: np.ndarray) -> None:
        if not len(t):
            return
        if self.t0 is None:
            self.t0 = float(t[0])
        i = 0
        while True:           # each whole-cycle boundary crossed: keep the sums before it
            j = int(np.searchsorted(t, self.t0 + self.next_cycle / self.f, side="left"))
            if j >= len(t):
                break
            self._add(t[i:j], x[i:j], y[i:j])
            i = j
            self._at_cycle = (self.next_cycle, self._sums.copy())
            self.next_cycle += 1
        self._add(t[i:], x[i:], y[i:])
        self.t_last = float(t[-1])

    def result(self) -> tuple[complex, float, complex] | None:
        """What ``demodulate`` returns over the samples pushed: (y over x, the share of y's
        variance the tone explains, x's complex amplitude), or None (under two cycles or 20
        samples)."""
        if self.t0 is None:
            return None
        cycles = math.floor((self.t_last - self.t0) * self.f)
        if self._at_cycle is not None and self._at_cycle[0] == cycles:
            s = self._at_cycle[1]
        elif cycles >= self.next_cycle:     # rounding: that cycle's end is past every sample
            s = self._sums
        else:
            return None
        n = s[self._N]
        if cycles < 2 or n < 20:
            return None
        G = s[self._G].reshape(3, 3)
        cx, cy = np.linalg.solve(G, s[self._BX]), np.linalg.solve(G, s[self._BY])
        a, b = cy[0], cy[1]
        mean = s[self._BY][2] / n
        total = s[self._YY] - n * mean ** 2                                         # sum (y - mean)^2
        cross = a * (s[self._BY][0] - mean * G[0, 2]) + b * (s[self._BY][1] - mean * G[1, 2])
        fitted = a * a * G[0, 0] + 2 * a * b * G[0, 1] + b * b * G[1, 1]            # sum (a sin + b cos)^2
        explained = 1.0 - (total - 2 * cross + fitted) / max(total, 1e-300)
        X, Y = cx[0] + 1j * cx[1], cy[0] + 1j * cy[1]
        return Y / X, float(explained), X

"""``rtctl transmissibility``: the payload's acceleration over the base's, measured from a run,
beside what the linearised cascade predicts.

Estimates, by the run's excitation (its ``resolved.json``):

- random, swept sine, a recorded base acceleration, or none known (a rig shaken from
  outside): the H1 estimate ``T = G_xy / G_xx`` (x the base, y the payload) with
  ``scipy.signal.csd`` and ``scipy.signal.welch`` (Hann, 50 % overlap), and the coherence
  ``|G_xy|^2 / (G_xx G_yy)`` (``scipy.signal.coherence``);
- a single or stepped sine: per tone, the complex amplitudes of base and payload by a
  least-squares fit of sine, cosine and mean over whole cycles of the dwell after the strut
  has settled; their ratio is T. Its "coherence" is the share of the payload's variance in
  the dwell that the fitted tone explains (1: a clean sinusoidal response).

The payload signal is its accelerometer when recorded, else the geophone's velocity, with
``T = j w G_xv / (G_geo G_xx)``: ``G_geo`` the geophone's own response where the rig config
gives its natural frequency (a geophone reads the payload's velocity only above it). The data are first put on a uniform grid at the loop rate (a
missed tick leaves a gap in real time). The prediction is
:func:`rtctl.analysis.cascade.predict` of the run's ``cascade.json``.

Not real-time: reads a finished run folder.
"""

from __future__ import annotations

import json
import math
import sys
from functools import partial
from pathlib import Path
from typing import Sequence

import numpy as np

from rtctl.analysis.cascade import peak, predict
from rtctl.analysis.spectra import ToneFit, Welch, band_rms
from rtctl.analysis.report import blocks_of, open_run
from rtctl.errors import ConfigError
from rtctl.runtime.record import controlled
from rtctl.runtime.runfolder import RunFolder

__all__ = ["h1", "demodulate", "segment_length", "timeline", "estimate", "estimate_arrays", "summary_block",
           "block_of", "window_rule", "tone_windows", "payload_signal", "accel_over_payload", "geophone_of",
           "NotEstimated", "transmissibility_json", "format_table", "estimate_by_change",
           "plot", "transmissibility_main"]

# Skipped after the excitation fades in, and at each tone's start: the strut's own transient
# (1 / (zeta w_n) is 1-2 s at f_n 2 Hz, zeta 0.05-0.08) dies out first.
SETTLE_S = 5.0


def _excitation(run: Path) -> dict | None:
    return RunFolder(run).excitation


def _tones(ex: dict) -> list[tuple[float, float, float]]:
    """(frequency, t0, t1) of each tone's steady part, from the experiment's excitation."""
    from hal.excitation import excitation_tones

    return [(t.frequency_hz, t.t0_s, t.t1_s) for t in excitation_tones(ex)]


def window_rule(ex: dict | None, t_first: float) -> tuple[float, float, float]:
    """The part of the run to analyse, as ``(start, end, lag)``: from ``start`` to ``end``
    (inf: the run's end) and at least ``lag`` before the last sample. The excitation's steady
    part, else the whole run after the settling; for a sine or stepped sine the whole
    excitation (each tone then skips its own settling). ``t_first``: the first sample's time."""
    if ex is None or ex["kind"] == "still":
        return t_first + SETTLE_S, math.inf, 0.0
    if ex["kind"] in ("sine", "stepped_sine"):
        tones = _tones(ex)
        return tones[0][1], tones[-1][2], 0.0
    start, ramp = ex.get("start_s", 0.0), ex.get("ramp_s", 0.0)
    dur = ex.get("duration_s")
    if dur is None:                          # it fades out over the last ramp_s of the run
        return start + ramp + SETTLE_S, math.inf, ramp
    return start + ramp + SETTLE_S, start + dur - ramp, 0.0


def _band(ex: dict | None, fs: float) -> tuple[float, float]:
    if ex is not None and ex["kind"] in ("random", "external"):
        return tuple(ex["band_hz"])
    if ex is not None and ex["kind"] in ("swept_sine", "launch_sine"):
        return tuple(sorted((ex["f0_hz"], ex["f1_hz"])))
    if ex is not None and ex["kind"] == "csv":
        return ex.get("highpass_hz", 0.2) * 2.0, min(50.0, fs / 4.0)
    return 0.3, min(50.0, fs / 4.0)


def h1(x: np.ndarray, y: np.ndarray, fs: float, nperseg: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The H1 estimate of y over x and its coherence: (frequency Hz, T, coherence).

    ``T = G_xy / G_xx`` (``scipy.signal.csd`` over ``scipy.signal.welch``, Hann windows of
    ``nperseg`` samples overlapping by three quarters), coherence ``|G_xy|^2 / (G_xx G_yy)``.
    """
    from scipy import signal

    kw = dict(fs=fs, nperseg=nperseg, noverlap=3 * nperseg // 4)
    f, Pxy = signal.csd(x, y, **kw)
    _, Pxx = signal.welch(x, **kw)
    _, coh = signal.coherence(x, y, **kw)
    return f, Pxy / Pxx, coh


def demodulate(t: np.ndarray, x: np.ndarray, y: np.ndarray, f: float) -> tuple[complex, float, complex] | None:
    """y over x at one frequency ``f`` (Hz) from a least-squares fit of sine, cosine and mean
    over the whole cycles in ``t``; the share of y's variance the tone explains; and x's own
    complex amplitude. None if fewer than two cycles or 20 samples."""
    cycles = math.floor((t[-1] - t[0]) * f) if len(t) > 1 else 0
    m = t < t[0] + cycles / f
    if cycles < 2 or m.sum() < 20:
        return None
    tt = t[m]
    basis = np.column_stack([np.sin(2 * np.pi * f * tt), np.cos(2 * np.pi * f * tt), np.ones(len(tt))])
    cx, *_ = np.linalg.lstsq(basis, x[m], rcond=None)
    cy, *_ = np.linalg.lstsq(basis, y[m], rcond=None)
    X, Y = cx[0] + 1j * cx[1], cy[0] + 1j * cy[1]     # a sin + b cos = Im((a + j b) exp(j w t))
    yv = y[m] - y[m].mean()
    explained = 1.0 - float(np.sum((yv - basis[:, :2] @ cy[:2]) ** 2) / max(np.sum(yv ** 2), 1e-300))
    return Y / X, explained, X


def segment_length(n: int, fs: float, resolution_hz: float | None = None) -> int:
    """Samples per H1 segment: ``fs / resolution``, or the largest power of two that leaves at
    least 8 averages even at half overlap (at most 2^15)."""
    if resolution_hz:
        return min(n, int(round(fs / resolution_hz)))
    return min(n, int(2 ** math.floor(math.log2(max(64.0, min(n / 4.5, 2 ** 15))))))


def estimate(run: str | Path | RunFolder, *, resolution_hz: float | None = None,
             band_hz: tuple[float, float] | None = None) -> dict:
    """The measured transmissibility of one run, its rows read a block at a time.

    Returns {"run", "kind", "method", "frequency_hz", "T" (complex), "coherence", "band_hz",
    "payload_signal", "window_s", "fs_hz", "band_rms"} (the base's and the payload's RMS
    acceleration in the band, m/s^2; None for tones). The numbers of :func:`estimate_arrays`
    of the whole run (its grid, segments and windows: the H1 sums and the tones' fits added
    segment by segment, :class:`Gridded`), with a memory that does not grow with the run.
    Raises ConfigError (one line) when the run lacks what it needs.
    """
    folder = open_run(run)
    try:
        return _streamed(folder, payload_signal(folder.columns), resolution_hz=resolution_hz, band_hz=band_hz)
    except NotEstimated as exc:
        raise ConfigError(folder.path, "", str(exc)) from None


class _Median:
    """The exact median of the values pushed (``np.median``'s), from the count of each distinct
    value: a run's time steps are a few values (the period and its rounding, a missed tick's
    multiples), however long the run."""

    def __init__(self) -> None:
        self.counts: dict[float, int] = {}
        self.n = 0

    def push(self, v: np.ndarray) -> None:
        values, counts = np.unique(v, return_counts=True)
        for x, c in zip(values.tolist(), counts.tolist()):
            self.counts[x] = self.counts.get(x, 0) + c
        self.n += len(v)

    def median(self) -> float:
        keys = sorted(self.counts)
        cum = np.cumsum([self.counts[k] for k in keys])
        at = lambda i: keys[int(np.searchsorted(cum, i, side="right"))]      # the i-th smallest (from 0)
        if self.n % 2:
            return float(at(self.n // 2))
        return float(np.mean([at(self.n // 2 - 1), at(self.n // 2)]))


def timeline(times) -> tuple[int, float | None, float | None, float | None]:
    """The rows' count, first and last time and median time step (s) of a run's times given a
    block at a time (``times``: arrays of t_s), with a memory that does not grow with the run
    (:class:`_Median`); None for what there is not."""
    n, first, last, med = 0, None, None, _Median()
    for t in times:
        med.push(np.diff(t) if last is None else np.diff(t, prepend=last))
        n += len(t)
        first = float(t[0]) if first is None else first
        last = float(t[-1])
    return n, first, last, (med.median() if med.n else None)


def _kept(folder: RunFolder, y_name: str, span: tuple[float, float] = (-math.inf, math.inf)):
    """The controlled rows with finite base and payload readings inside ``span`` (s), as
    (t, base, payload) per block."""
    names = {"t_s", "state", "base_accel_m_s2", y_name}
    for b in blocks_of(folder, names.__contains__):
        t, x, y = b["t_s"], b["base_accel_m_s2"], b[y_name]
        keep = controlled(b["state"]) & np.isfinite(x) & np.isfinite(y) & (t >= span[0]) & (t < span[1])
        if keep.any():
            yield t[keep], x[keep], y[keep]


def _streamed(folder: RunFolder, y_name: str, *, resolution_hz=None, band_hz=None,
              span: tuple[float, float] = (-math.inf, math.inf), t_first: float | None = None) -> dict:
    """:func:`estimate_arrays` of the kept rows inside ``span``, in two passes over the blocks:
    the rows' count, first and last time and time step (the window and the grid), then the
    grid filled (:class:`Gridded`). Raises NotEstimated (or ConfigError for --resolution)."""
    n, first, last, dt = timeline(t for t, _, _ in _kept(folder, y_name, span))
    if n < 100:
        raise NotEstimated("fewer than 100 controlled rows with finite base and payload readings")
    ex = folder.excitation
    t_first = first if t_first is None else t_first
    start, end, lag = window_rule(ex, t_first)
    t0, t1 = start, min(end, last - lag)
    fs = 1.0 / dt
    g0, stop = max(t0, t_first), min(t1, last)
    points = max(0, math.ceil((stop - g0) / dt))              # np.arange(g0, stop, dt)'s length
    if points < int(4 * fs):
        raise NotEstimated(f"the excited part of the run ({t0:.1f} .. {t1:.1f} s) is shorter than 4 s")
    tones = ex is not None and ex["kind"] in ("sine", "stepped_sine")
    nper = None
    if not tones:
        nper = segment_length(points, fs, resolution_hz)
        if resolution_hz and points < 2 * nper:       # one segment: a coherence of 1, whatever the data
            raise ConfigError("rtctl transmissibility", "--resolution",
                              f"{resolution_hz:g} Hz needs {2 * nper / fs:.0f} s of excitation for two averages; "
                              f"{folder.path} has {points / fs:.0f} s: give at least {2 * fs / points:.3g} Hz")
    grid = Gridded(ex, g0, end, lag, dt, tones, nper=nper, points=points)
    for t, x, y in _kept(folder, y_name, span):
        grid.push(t, x, y)
    geophone = geophone_of(folder)
    out, rms = grid.estimate(y_name, geophone, band_hz)
    return {"run": str(folder.path), **out, "band_rms": rms, "params": folder.cascade,
            "experiment": folder.summary.get("experiment", folder.path.name), "last_s": last}


def estimate_by_change(run: str | Path | RunFolder, *, resolution_hz: float | None = None) -> list[dict]:
    """:func:`estimate` of each parameter set of a run tuned while it ran (``rtctl set``):
    the run split at each accepted change (the data file's ``changes``), each part from the
    end of the change's ramp and the strut's settling (``SETTLE_S``) to the next change. Each
    estimate has ``label`` (the set's keys) and ``params`` (cascade.json with the set in
    force: its predicted curve). A part too short is left out, said in ``skipped``. Each
    part is read in blocks (two passes of its rows), as :func:`estimate`."""
    folder = open_run(run)
    run = folder.path
    changes = [c for c in folder.changes if c.get("accepted") and not c.get("dry_run")]
    try:
        y_name = payload_signal(folder.columns)
    except NotEstimated as exc:
        raise ConfigError(run, "", str(exc)) from None
    first = last = None
    for t, _, _ in _kept(folder, y_name):
        first, last = float(t[0]) if first is None else first, float(t[-1])
    if first is None:
        raise ConfigError(run, "", "no controlled rows with finite base and payload readings")
    base = folder.cascade
    starts = [first] + [c["t_s"] + (c.get("ramp_s") or 0.0) + SETTLE_S for c in changes]
    ends = [c["t_s"] for c in changes] + [math.inf]
    settings = [{}] + [c.get("in_force") or {} for c in changes]
    out, skipped = [], []
    redesigned = None                            # when the inner loop was redesigned (rtctl set mpc.*)
    for k, (a, b, st) in enumerate(zip(starts, ends, settings)):
        if k and redesigned is None and any(key.startswith("mpc.") for key in changes[k - 1]["changes"]):
            redesigned = changes[k - 1]["t_s"]
        label = "as started" if k == 0 else ", ".join(f"{key.split('.')[-1]}={changes[k - 1]['changes'][key]['new']}"
                                                      for key in changes[k - 1]["changes"])
        try:
            e = _streamed(folder, y_name, resolution_hz=resolution_hz, span=(a, b), t_first=a)
        except NotEstimated as exc:
            skipped.append(f"{label} ({a:.1f} .. {min(b, last):.1f} s): {exc}")
            continue
        e["label"] = f"{run.name}: {label} (from {a:.1f} s)"
        # cascade.json holds the inner loop's design as the run started: after a redesign its
        # prediction would be of another loop, so that part has none (and says why)
        e["params"] = _with_settings(base, st) if redesigned is None else {
            UNPREDICTED: f"the inner loop was redesigned at {redesigned:.1f} s (rtctl set mpc.*); cascade.json "
                         f"has the design the run started with"}
        e["segment"] = {"from_s": a, "to_s": None if b == math.inf else b, "settings": st}
        out.append(e)
    if not out:
        raise ConfigError(run, "", "no part of the run between its changes is long enough: " + "; ".join(skipped))
    for e in out:
        e["skipped"] = skipped
    return out


def _with_settings(params: dict | None, settings: dict) -> dict | None:
    """cascade.json's parameters with a tuned set in force (``isolation.<field>`` keys)."""
    if params is None or params.get("isolation") is None:
        return params
    iso = dict(params["isolation"])
    for key, v in settings.items():
        field = key.split(".", 1)[1] if key.startswith("isolation.") else None
        if field in iso and v is not None:
            iso[field] = v
    return {**params, "isolation": iso}


def accel_over_payload(f: np.ndarray, y_name: str, geophone: dict | None = None):
    """The payload's acceleration over its sensor's signal ``y_name`` at ``f`` Hz: 1 for the
    accelerometer, j w for the geophone's velocity, and for a geophone with its own natural
    frequency (``geophone``: the rig's ``payload_velocity``, see :func:`geophone_of`) j w over
    its response. The estimate's T is multiplied by it, a power spectrum by its magnitude
    squared: the one place that says what the sensor reads."""
    if not y_name.endswith("_m_s"):
        return 1.0
    f = np.asarray(f)
    fn = (geophone or {}).get("natural_frequency_hz")
    if not fn:
        return 2j * np.pi * f
    from rtctl.control.isolation import geophone_response

    with np.errstate(divide="ignore", invalid="ignore"):    # f = 0: the geophone reads nothing there
        return 2j * np.pi * f / geophone_response(f, fn, geophone.get("damping_ratio", 0.7))


def geophone_of(run: Path | RunFolder) -> dict | None:
    """The run's geophone as its rig config states it (``payload_velocity``: its
    ``natural_frequency_hz`` and ``damping_ratio``), None where the config gives none."""
    return (run if isinstance(run, RunFolder) else RunFolder(run)).rig.get("payload_velocity")


class NotEstimated(Exception):
    """What a run lacks for the estimate (one line, without the run's name)."""


def payload_signal(channels) -> str:
    """The payload's channel among ``channels``: its accelerometer, else the geophone. Raises
    NotEstimated without a base or payload sensor."""
    if "base_accel_m_s2" not in channels:
        raise NotEstimated("no base acceleration recorded (base_accel): the transmissibility needs it")
    if "payload_accel_m_s2" in channels:
        return "payload_accel_m_s2"
    if "payload_velocity_m_s" in channels:
        return "payload_velocity_m_s"
    raise NotEstimated("no payload sensor recorded (payload_accel or payload_velocity)")


def estimate_arrays(t: np.ndarray, x: np.ndarray, y: np.ndarray, y_name: str, ex: dict | None, *,
                    resolution_hz: float | None = None, band_hz: tuple[float, float] | None = None,
                    run: str = "", h1=h1, t_first: float | None = None, dt: float | None = None,
                    geophone: dict | None = None) -> dict:
    """:func:`estimate` of the controlled rows with finite readings: time ``t``, base ``x``,
    payload ``y`` (of channel ``y_name``), the run's excitation ``ex``. ``h1``: the H1
    estimator (``rtctl.analysis.spectra.h1``, numpy, for the recorder's writer); ``t_first``
    and ``dt``: the first row's time and the time step, when ``t`` holds only the rows from
    the window on (``rtctl.analysis.live``); ``geophone``: see :func:`accel_over_payload`. Raises NotEstimated (or ConfigError, for a
    --resolution that cannot be met)."""
    if len(t) < 100:
        raise NotEstimated("fewer than 100 controlled rows with finite base and payload readings")
    t_first = float(t[0]) if t_first is None else t_first
    start, end, lag = window_rule(ex, t_first)
    t0, t1 = start, min(end, float(t[-1]) - lag)
    dt = float(np.median(np.diff(t))) if dt is None else dt
    fs = 1.0 / dt
    grid = np.arange(max(t0, t_first), min(t1, t[-1]), dt)
    if len(grid) < int(4 * fs):
        raise NotEstimated(f"the excited part of the run ({t0:.1f} .. {t1:.1f} s) is shorter than 4 s")
    xs, ys = np.interp(grid, t, x), np.interp(grid, t, y)
    lo, hi = band_hz or _band(ex, fs)
    out = {"run": run, "kind": ex["kind"] if ex else "unknown", "payload_signal": y_name,
           "window_s": [float(grid[0]), float(grid[-1])], "fs_hz": fs, "band_hz": [lo, hi], "base": xs, "payload": ys}
    if ex is not None and ex["kind"] in ("sine", "stepped_sine"):
        fits = []
        for f, a, b in tone_windows(ex):
            m = (grid >= a) & (grid < b)
            fits.append((f, demodulate(grid[m], xs[m], ys[m], f) if m.sum() else None))
        out.update(tones_result(fits, band_hz))
    else:
        nper = segment_length(len(grid), fs, resolution_hz)
        if resolution_hz and len(grid) < 2 * nper:     # one segment: a coherence of 1, whatever the data
            raise ConfigError("rtctl transmissibility", "--resolution",
                              f"{resolution_hz:g} Hz needs {2 * nper / fs:.0f} s of excitation for two averages; "
                              f"{run} has {len(grid) / fs:.0f} s: give at least {2 * fs / len(grid):.3g} Hz")
        out.update(h1_result(*h1(xs, ys, fs, nper), lo, hi, fs, nper))
    out["T"] = out["T"] * accel_over_payload(out["frequency_hz"], y_name, geophone)
    return out


def tone_windows(ex: dict) -> list[tuple[float, float, float]]:
    """(frequency, from, to) of each tone's part that is demodulated: after the strut's transient."""
    return [(f, a + min(max(SETTLE_S, 3.0 / f), 0.5 * (b - a)), b) for f, a, b in _tones(ex)]


def tones_result(fits, band_hz=None) -> dict:
    """The demodulation's part of an estimate from each tone's (frequency, demodulate's result)."""
    fits = [(f, got) for f, got in fits if got is not None]
    if not fits:
        raise NotEstimated("no tone of the sine excitation lasted two cycles after settling")
    freqs = [f for f, _ in fits]
    return {"method": "demodulation", "frequency_hz": np.array(freqs), "T": np.array([g[0] for _, g in fits]),
            "coherence": np.array([g[1] for _, g in fits]), "tone_base": np.array([g[2] for _, g in fits]),
            "band_hz": [min(freqs), max(freqs)] if band_hz is None else list(band_hz)}


def h1_result(f, T, coh, lo, hi, fs, nper) -> dict:
    """The H1 part of an estimate: the frequencies inside the band ``lo .. hi`` Hz."""
    sel = (f >= lo) & (f <= hi)
    if not sel.any():
        raise NotEstimated(f"no frequency of the estimate ({fs / nper:.3g} Hz apart) inside "
                           f"{lo:g} .. {hi:g} Hz; give a finer --resolution")
    return {"method": "H1", "frequency_hz": f[sel], "T": T[sel], "coherence": coh[sel], "nperseg": nper}


class Gridded:
    """The estimate's grid (``np.arange(g0, stop, dt)``, the samples linearly interpolated
    onto it, as the read-back) filled as the samples come, into the H1 and band-RMS sums or
    the tones' fits."""

    def __init__(self, ex: dict | None, g0: float, end: float, lag: float, dt: float, tones: bool,
                 nper: int | None = None, points: int | None = None) -> None:
        """``nper``: the H1 segment (default the read-back's for a grid of at least 4.5 x 2^15
        points, 2^15); ``points``: the grid's length when known (the band RMS's segment is
        then the read-back's, ``min(points, 4096)``)."""
        self.ex, self.g0, self.end, self.lag, self.dt = ex, g0, end, lag, dt
        self.delta = (g0 + dt) - g0                  # np.arange's own step
        self.k = 0                                   # the next grid point
        self.q = (np.empty(0), np.empty(0), np.empty(0))   # samples from the one before the next point
        self.fs = 1.0 / dt
        if tones:
            self.tones = [(f, a, b, ToneFit(f)) for f, a, b in tone_windows(ex)]
        else:
            self.tones = None
            self.nper = nper or segment_length(1 << 30, self.fs)   # the read-back's for a grid this long: 2^15
            self.pair = Welch(self.nper, 3 * self.nper // 4)
            psd = min(4096, self.nper if points is None else points)
            self.px, self.py = Welch(psd, psd // 2, pair=False), Welch(psd, psd // 2, pair=False)
        self.last = None

    def push(self, t, x, y) -> None:
        qt, qx, qy = (np.concatenate([a, b]) for a, b in zip(self.q, (t, x, y)))
        stop = min(self.end, float(qt[-1]) - self.lag)
        count = max(0, math.ceil((stop - self.g0) / self.dt) - self.k) if stop > self.g0 else 0
        g = self.g0 + np.arange(self.k, self.k + count) * self.delta
        if count and self.k <= 1 <= self.k + count - 1:
            g[1 - self.k] = self.g0 + self.dt
        g = g[g < stop]
        if len(g):
            xs, ys = np.interp(g, qt, qx), np.interp(g, qt, qy)
            self._take(g, xs, ys)
            self.k += len(g)
            self.last = float(g[-1])
        nxt = self.g0 + self.k * self.delta
        i = max(0, int(np.searchsorted(qt, nxt, side="right")) - 1)   # keep the sample before the next point
        self.q = (qt[i:], qx[i:], qy[i:])

    def _take(self, g, xs, ys) -> None:
        if self.tones is not None:
            for f, a, b, fit in self.tones:
                m = (g >= a) & (g < b)
                if m.any():
                    fit.push(g[m], xs[m], ys[m])
            return
        self.pair.push(xs, ys)
        self.px.push(xs)
        self.py.push(ys)

    def estimate(self, y_name: str, geophone: dict | None = None, band_hz=None) -> tuple[dict, tuple | None]:
        """The estimate's dict (as ``estimate_arrays``'s, without the signals) and the band RMS."""
        fs, n = self.fs, self.k
        if n < int(4 * fs):
            raise NotEstimated(f"the excited part of the run ({self.g0:.1f} .. {self.last or self.g0:.1f} s) is "
                               f"shorter than 4 s")
        lo, hi = band_hz or _band(self.ex, fs)
        out = {"kind": self.ex["kind"] if self.ex else "unknown", "payload_signal": y_name,
               "window_s": [float(self.g0), float(self.last)], "fs_hz": fs, "band_hz": [lo, hi]}
        rms = None
        if self.tones is not None:
            out.update(tones_result([(f, fit.result()) for f, _, _, fit in self.tones], band_hz))
        else:
            T, coh = self.pair.h1()
            out.update(h1_result(self.pair.frequencies(fs), T, coh, lo, hi, fs, self.nper))
            rms = (band_rms(None, fs, (lo, hi), welch=self.px),
                   band_rms(None, fs, (lo, hi), partial(accel_over_payload, y_name=y_name, geophone=geophone),
                                    welch=self.py))
        out["T"] = out["T"] * accel_over_payload(out["frequency_hz"], y_name, geophone)
        return out, rms


def _cascade(run: Path) -> dict | None:
    return RunFolder(run).cascade


#: ``params`` of a part of a run with no predicted curve: the reason
UNPREDICTED = "unpredicted"


def _predicted(run: Path, f: np.ndarray, params: dict | None = None) -> np.ndarray | None:
    """The linearised cascade's curve at ``f`` (of ``params``, else the run's cascade.json);
    None without them or where the run's chambers have no first-order model (a state-space
    one has no single K and T)."""
    params = _cascade(run) if params is None else params
    if params is None or UNPREDICTED in params:
        return None
    try:
        T = predict(params, f)
    except (ValueError, KeyError, TypeError):
        return None
    return T if np.all(np.isfinite(T)) else None


def _predicted_peak(run: Path, band: Sequence[float], params: dict | None = None) -> dict | None:
    f = np.geomspace(band[0], band[1], 4000)
    T = _predicted(run, f, params)
    return None if T is None else peak(f, T)


def _band_rms(sig: np.ndarray, fs: float, band: Sequence[float], y_name: str | None = None,
              geophone: dict | None = None) -> float:
    """RMS of a signal inside ``band`` (Hz) from its Welch PSD, as an acceleration: the payload
    sensor ``y_name``'s through :func:`accel_over_payload` (None: the base's, as it is)."""
    from scipy import signal

    nper = min(len(sig), 4096)
    f, P = signal.welch(sig, fs=fs, nperseg=nper)
    if y_name is not None:
        P = P * np.abs(accel_over_payload(f, y_name, geophone)) ** 2
    sel = (f >= band[0]) & (f <= band[1])
    return float(np.sqrt(np.sum(P[sel]) * (f[1] - f[0]))) if sel.sum() > 1 else float("nan")


#: An H1 estimate's peak is taken where the estimate holds: where its coherence is at least this.
PEAK_MIN_COHERENCE = 0.8


def measured_peak(e: dict) -> dict:
    """The largest measured |T| of an estimate, and where: {"frequency_hz", "magnitude_db"}.

    For H1, over the frequencies whose coherence is at least :data:`PEAK_MIN_COHERENCE`
    (every one when none is): outside the excitation's band, the base's own noise over the
    payload's gives an |T| of no meaning (an external shaker played 0.5-20 Hz, the default
    band went to 25 Hz, and the peak was +6.7 dB at 24 Hz with coherence 0.35, where the
    strut's own, +2.8 dB at 1.4 Hz, had 0.99). Tones (demodulation): every tone."""
    f, T = np.asarray(e["frequency_hz"]), np.asarray(e["T"])
    if e.get("method") == "H1" and e.get("coherence") is not None:
        ok = np.asarray(e["coherence"]) >= PEAK_MIN_COHERENCE
        if ok.any():
            f, T = f[ok], T[ok]
    return peak(f, T)


def _number(x):
    """A float for JSON: None where it is not finite (strict JSON has no NaN)."""
    return float(x) if x is not None and np.isfinite(x) else None


def summary_block(run: Path) -> dict:
    """The ``isolation`` block's measured part for ``summary.json``: peaks and RMS accelerations
    (in the band, from the PSD; for tones, of their fitted amplitudes)."""
    e = estimate(run)
    return block_of(e, _predicted_peak(Path(run), e["band_hz"], e["params"]), e["band_rms"])


def block_of(e: dict, predicted_peak: dict | None, band_rms: tuple[float, float] | None) -> dict:
    """The ``isolation`` block's measured part from an estimate, the predicted peak and the
    base's and payload's RMS in the band (for H1; tones: from their fitted amplitudes)."""
    if e["method"] == "demodulation":
        base_rms = float(np.sqrt(np.mean(np.abs(e["tone_base"]) ** 2 / 2.0)))
        payload_rms = float(np.sqrt(np.mean(np.abs(e["tone_base"] * e["T"]) ** 2 / 2.0)))
    else:
        base_rms, payload_rms = band_rms
    pk = measured_peak(e)
    return {"kind": e["kind"], "method": e["method"], "window_s": e["window_s"],
            "peak": {k: _number(v) for k, v in pk.items()},
            "predicted_peak": None if predicted_peak is None else {k: _number(v) for k, v in predicted_peak.items()},
            "base_accel_rms_m_s2": _number(base_rms), "payload_accel_rms_m_s2": _number(payload_rms),
            "band_hz": list(e["band_hz"])}


def transmissibility_json(estimates: Sequence[dict]) -> dict:
    """The ``--json`` document: exactly the keys the command promises."""
    runs = []
    for e in estimates:
        T = e["T"]
        pred = _predicted(Path(e["run"]), e["frequency_hz"], e.get("params"))
        runs.append({"run": e["run"], "frequency_hz": [float(x) for x in e["frequency_hz"]],
                     "magnitude_db": [float(x) for x in 20 * np.log10(np.abs(T))],
                     "phase_deg": [float(x) for x in np.degrees(np.angle(T))],
                     "coherence": [float(x) for x in e["coherence"]],
                     "predicted_db": None if pred is None else [float(x) for x in 20 * np.log10(np.abs(pred))],
                     "peak": measured_peak(e),
                     "predicted_peak": _predicted_peak(Path(e["run"]), e["band_hz"], e.get("params")),
                     **({"label": e["label"], "segment": e["segment"]} if "segment" in e else {}),
                     **({"unpredicted": e["params"][UNPREDICTED]} if UNPREDICTED in (e.get("params") or {}) else {})})
    return {"runs": runs}


def _rows_to_show(f: np.ndarray, per_decade: int = 40) -> np.ndarray:
    """Indices of about ``per_decade`` log-spaced rows (all of them for a short table)."""
    if len(f) <= 60:
        return np.arange(len(f))
    want = np.geomspace(f[0], f[-1], int(per_decade * math.log10(f[-1] / f[0])) + 1)
    return np.unique(np.searchsorted(f, want).clip(0, len(f) - 1))


def format_table(e: dict, doc: dict) -> str:
    """The human table of one run: frequency, |T| dB, phase, coherence, predicted dB; the peaks."""
    f, T, coh = e["frequency_hz"], e["T"], e["coherence"]
    pred = _predicted(Path(e["run"]), f, e.get("params"))
    lines = [f"{e.get('label', e['run'])}: {e['kind']} excitation, {e['method']}, {e['payload_signal']} over base_accel_m_s2, "
             f"{e['window_s'][0]:.1f} .. {e['window_s'][1]:.1f} s",
             f"{'f Hz':>8} {'|T| dB':>8} {'phase deg':>10} {'coherence':>10} {'predicted dB':>13}"]
    for i in _rows_to_show(f):
        p = f"{20 * np.log10(abs(pred[i])):13.2f}" if pred is not None else f"{'-':>13}"
        lines.append(f"{f[i]:8.3f} {20 * np.log10(abs(T[i])):8.2f} {np.degrees(np.angle(T[i])):10.1f} "
                     f"{coh[i]:10.3f} {p}")
    pk, pp = doc["peak"], doc["predicted_peak"]
    gated = e["method"] == "H1" and bool(np.any(np.asarray(coh) >= PEAK_MIN_COHERENCE))
    where = f"peak (coherence >= {PEAK_MIN_COHERENCE:g})" if gated else "peak"
    lines.append(f"{where}: {pk['magnitude_db']:+.2f} dB at {pk['frequency_hz']:.3f} Hz; predicted: "
                 + (f"{pp['magnitude_db']:+.2f} dB at {pp['frequency_hz']:.3f} Hz" if pp else
                    f"- ({doc.get('unpredicted') or 'the run has no cascade.json'})"))
    return "\n".join(lines)


def plot(estimates: Sequence[dict], out: str | Path) -> Path:
    """|T| in dB and phase against log frequency, measured (solid) and predicted (dashed), and
    the coherence, the runs overlaid."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax_m, ax_p, ax_c) = plt.subplots(3, 1, figsize=(9, 8.5), sharex=True,
                                           gridspec_kw={"height_ratios": [3, 1.5, 1]})
    for k, e in enumerate(estimates):
        color, f, T = f"C{k}", e["frequency_hz"], e["T"]
        run = Path(e["run"])
        label = e.get("label") or e.get("experiment") or run.name
        style = dict(marker="o", ms=3, lw=1.0) if e["method"] == "demodulation" else dict(lw=1.0)
        ax_m.semilogx(f, 20 * np.log10(np.abs(T)), color=color, label=f"{label}: measured", **style)
        ax_p.semilogx(f, np.degrees(np.angle(T)), color=color, **style)
        ax_c.semilogx(f, e["coherence"], color=color, **style)
        fp = np.geomspace(e["band_hz"][0], e["band_hz"][1], 800)
        Tp = _predicted(run, fp, e.get("params"))
        if Tp is not None:
            ax_m.semilogx(fp, 20 * np.log10(np.abs(Tp)), color=color, ls="--", lw=1.0, label=f"{label}: predicted")
            ax_p.semilogx(fp, np.degrees(np.angle(Tp)), color=color, ls="--", lw=0.8)
    ax_m.axhline(0.0, color="0.5", lw=0.6)
    ax_m.set_ylabel("|T| payload / base, dB")
    ax_p.set_ylabel("phase, deg")
    ax_c.set_ylabel("coherence")
    ax_c.set_ylim(0, 1.05)
    ax_c.set_xlabel("frequency, Hz")
    for a in (ax_m, ax_p, ax_c):
        a.grid(True, which="both", lw=0.3)
    ax_m.legend(fontsize=8, loc="lower left")
    fig.suptitle("rtctl transmissibility: payload over base acceleration")
    fig.tight_layout()
    out = Path(out)
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return out


def transmissibility_main(runs: Sequence[str], *, as_json: bool = False, out: str | None = None,
                          resolution_hz: float | None = None, by_change: bool = False) -> int:
    """``rtctl transmissibility RUN [RUN ...] [--json] [--out PNG] [--resolution HZ] [--by-change]``."""
    if resolution_hz is not None and not (resolution_hz > 0 and math.isfinite(resolution_hz)):
        raise ConfigError("rtctl transmissibility", "--resolution", f"must be a positive number of Hz, "
                                                                     f"got {resolution_hz}")
    if by_change:
        estimates = [e for r in runs for e in estimate_by_change(r, resolution_hz=resolution_hz)]
    else:
        estimates = [estimate(r, resolution_hz=resolution_hz) for r in runs]
    doc = transmissibility_json(estimates)
    path = Path(out) if out else Path(runs[0]) / ("transmissibility-by-change.png" if by_change else
                                                  "transmissibility.png" if len(runs) == 1
                                                  else "transmissibility-overlay.png")
    plot(estimates, path)
    if as_json:
        json.dump(doc, sys.stdout)
        print()
    else:
        for e, d in zip(estimates, doc["runs"]):
            print(format_table(e, d))
            print()
        for note in dict.fromkeys(n for e in estimates for n in e.get("skipped", ())):
            print(f"left out, too short: {note}")
        print(f"plot: {path}")
    return 0

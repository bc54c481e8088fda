"""The 6x6 transmissibility of a platform run: the payload's six-axis acceleration over the
base's, from one run with six uncorrelated base inputs, beside the linearised platform's.

The multi-input H1 estimate (Bendat & Piersol, *Random Data*, ch. 7, multiple-input/output
relationships):

    T(f) = S_yx(f) S_xx(f)^-1

with x the base's six accelerations and y the payload's (``base.x_accel`` ... ``base.rz_accel``,
``payload.x_accel`` ... ``payload.rz_accel``: m/s^2 and rad/s^2 at the platform's point, as the
recorder writes them), S_xx = E[X X^H] (6x6) and S_yx = E[Y X^H] (6x6) the cross-spectral
matrices averaged over Hann-windowed segments overlapping by three quarters (the strut's
Welch sums, :class:`rtctl.analysis.spectra.Welch`, one per channel), T[:, i, j] payload axis i
over base axis j. The multiple coherence of output i

    gamma_i^2(f) = (T S_xx T^H)_ii / S_yy,ii

is the share of that output's power the six inputs explain linearly. The estimate needs six
inputs that are not linearly related at a frequency: where S_xx, normalised to its diagonal
(the inputs' coherence matrix), has a condition number above :data:`CONDITION_MAX`, that
frequency is left out (NaN); a run with most of its band left out is refused in one line
naming the two axes most coherent. The scalar ||T||_F / sqrt(6) (:func:`frobenius_db`) is the
one Hauge & Campbell and stewart-simscape plot.

The run's rows are read in blocks (``RunFolder.blocks``), put on a uniform grid at the loop
rate (a missed tick leaves a gap in real time) and summed segment by segment, so the memory
is that of a segment, not of the run. The prediction is the linearised platform's 6x6 of the
run's ``cascade.json`` (its ``"platform"`` key) by the ``predictor`` the caller gives: the
commands (``rtctl.cli``, the run's stop) pass ``rtctl.platform.predict.predict_platform``,
which this room may not import (``rtctl.platform`` builds on ``rtctl.analysis.cascade``).

A sine sweep along one axis (``launch_sine``, ``swept_sine``: the launch environment's
equivalent sine) cannot give the 6x6; it gives its column, by tone tracking
(:func:`sweep_transmissibility`): the payload's six axes over the base's acceleration along the
sweep, demodulated window by window at the sweep's known instantaneous frequency, and every
strut's stroke and every chamber's pressure envelope against the rig's limits.

Not real-time: reads a finished run folder.
"""

from __future__ import annotations

import json
import math
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Sequence

import numpy as np

from rtctl.analysis.cascade import peak
from rtctl.analysis.report import blocks_of, open_run
from rtctl.analysis.spectra import Welch
from rtctl.analysis.transmissibility import (SETTLE_S, NotEstimated, _band, _rows_to_show, demodulate, segment_length,
                                             timeline, window_rule)
from rtctl.errors import ConfigError
from rtctl.runtime.record import STATE_CODES, controlled
from rtctl.runtime.runfolder import RunFolder

__all__ = ["AXES", "BASE_COLUMNS", "PAYLOAD_COLUMNS", "COHERENCE_MIN", "CONDITION_MAX", "MIN_AVERAGES", "Mimo",
           "CrossSpectra", "ModeIdentifier", "mimo_h1", "frobenius_db", "is_platform_run", "platform_transmissibility",
           "platform_estimates", "document", "degraded_from", "platform_summary_block", "summary_of", "format_table6",
           "figure6", "plot6", "platform_main", "SWEEPS", "is_sweep_run", "sweep_of", "sweep_frequency", "sweep_windows",
           "sweep_transmissibility", "format_sweep", "figure_sweep", "plot_sweep"]

#: The six axes at the platform's point, in the base frame: translations (m) then rotations (rad)
AXES = ("x", "y", "z", "rx", "ry", "rz")
BASE_COLUMNS = tuple(f"base.{a}_accel" for a in AXES)
PAYLOAD_COLUMNS = tuple(f"payload.{a}_accel" for a in AXES)
#: The estimate holds where the output's multiple coherence is at least this (the issue's 0.9):
#: its peaks are taken there, the plot greys the rest
COHERENCE_MIN = 0.9
#: The largest condition number of the inputs' coherence matrix at which T is estimated: above
#: it two or more base axes move together and S_xx^-1 amplifies the noise without bound
CONDITION_MAX = 1e3
#: Averages the default segment leaves (3/4 overlap): the multiple coherence of unrelated
#: signals is about inputs / averages (6 / 24 = 0.25), and S_xx is singular under 6
MIN_AVERAGES = 24
#: Averages below which a --resolution is refused: 2 x the inputs
FEWEST_AVERAGES = 12
#: The longest default segment: 2^17 samples (131 s at 1 kHz, 0.0076 Hz), for the passive
#: platform's lightest mode (0.7 Hz, zeta 0.017: 0.024 Hz wide) on a long run
MAX_SEGMENT = 1 << 17
#: The entries the table and summary name: the diagonal and the rocking couplings (x -> ry, y -> rx)
DIAGONAL = tuple(f"{a}/{a}" for a in AXES)
COUPLINGS = ("ry/x", "rx/y")


def _key(i: int, j: int) -> str:
    """The entry of payload axis ``i`` over base axis ``j``: "ry/x"."""
    return f"{AXES[i]}/{AXES[j]}"


def _unit(key: str) -> str:
    """The unit of an entry's magnitude (dB re 1 of it)."""
    out, inp = (a.startswith("r") for a in key.split("/"))
    return "" if out == inp else ("rad/m" if out else "m/rad")


@dataclass
class Mimo:
    """A multi-input H1 estimate: ``frequency_hz`` (nf,), ``T`` (nf, q, p) complex with
    T[:, i, j] output i over input j, ``coherence`` (nf, q) each output's multiple coherence,
    ``condition`` (nf,) the condition number of the inputs' coherence matrix (inf where an
    input has no power; T and the coherence are NaN where it is over :data:`CONDITION_MAX`),
    ``averages`` and ``nperseg`` of the Welch sums,
    ``input_coherence`` (nf, p, p) the inputs' ordinary coherences."""

    frequency_hz: np.ndarray
    T: np.ndarray
    coherence: np.ndarray
    condition: np.ndarray
    averages: int
    nperseg: int
    input_coherence: np.ndarray

    @property
    def estimated(self) -> np.ndarray:
        """True where T was estimated (the inputs independent enough)."""
        return self.condition <= CONDITION_MAX


class CrossSpectra(Welch):
    """The strut's Welch segments (Hann, each segment's mean removed, ``nper`` samples,
    ``noverlap`` with the next) of p inputs and q outputs at once, summed as cross-spectral
    matrices at the frequency bins ``bins`` only (a band of a long segment: the sums' memory):
    ``sxx`` (nb, p, p) = sum X X^H, ``syx`` (nb, q, p) = sum Y X^H, ``syy`` (nb, q) = sum |Y|^2."""

    def __init__(self, nper: int, noverlap: int, bins: slice, p: int = 6, q: int = 6) -> None:
        super().__init__(nper, noverlap, pair=False)
        self.bins, self.p, self.q = bins, p, q
        nb = len(range(*bins.indices(self.nper // 2 + 1)))
        self.sxx = np.zeros((nb, p, p), complex)
        self.syx = np.zeros((nb, q, p), complex)
        self.syy = np.zeros((nb, q))
        self._x = np.empty((0, p + q))

    def push(self, x: np.ndarray, y: np.ndarray | None = None) -> None:
        """The next rows of the inputs ``x`` (n, p) and outputs ``y`` (n, q); every segment
        they complete is summed."""
        self._x = np.concatenate([self._x, np.column_stack([x, y])])
        n = len(self._x)
        if n < self.nper:
            return
        k = (n - self.nper) // self.step + 1
        S = np.stack([self._spectra(self._x[:, c], k)[:, self.bins] for c in range(self.p + self.q)], axis=-1)
        X, Y = S[..., : self.p], S[..., self.p:]                  # (k, nb, p), (k, nb, q)
        self.sxx += np.einsum("kfi,kfj->fij", X, X.conj())
        self.syx += np.einsum("kfi,kfj->fij", Y, X.conj())
        self.syy += np.sum(Y.real ** 2 + Y.imag ** 2, axis=0)
        self._x = self._x[k * self.step:]
        self.count += k

    def frequencies(self, fs: float) -> np.ndarray:
        return super().frequencies(fs)[self.bins]

    def mimo(self, fs: float) -> Mimo:
        """The H1 estimate of the sums so far (T and the multiple coherence, as above)."""
        return _solve(self.frequencies(fs), self.sxx, self.syx, self.syy, self.count, self.nper)


def _solve(f, sxx, syx, syy, averages: int, nper: int) -> Mimo:
    """T = S_yx S_xx^-1 and the multiple coherences, where the inputs' coherence matrix
    R = D^-1/2 S_xx D^-1/2 (D its diagonal) is well conditioned; NaN elsewhere."""
    d = np.sqrt(np.einsum("fii->fi", sxx).real)
    with np.errstate(divide="ignore", invalid="ignore"):
        R = sxx / (d[:, :, None] * d[:, None, :])
        ok_d = np.all(d > 0, axis=1)
        R = np.where(ok_d[:, None, None], R, np.eye(sxx.shape[1]))
        cond = np.where(ok_d, np.linalg.cond(R), np.inf)
    cond = np.where(np.isfinite(cond), cond, np.inf)
    good = cond <= CONDITION_MAX
    T = np.full(syx.shape, np.nan + 0j)
    coh = np.full(syy.shape, np.nan)
    if good.any():
        # T S_xx = S_yx  <=>  S_xx^T T^T = S_yx^T
        Tg = np.swapaxes(np.linalg.solve(np.swapaxes(sxx[good], 1, 2), np.swapaxes(syx[good], 1, 2)), 1, 2)
        T[good] = Tg
        with np.errstate(divide="ignore", invalid="ignore"):
            coh[good] = np.einsum("fij,fij->fi", syx[good], Tg.conj()).real / syy[good]
    return Mimo(np.asarray(f), T, coh, cond, int(averages), int(nper), np.abs(R) ** 2)


def mimo_h1(x: np.ndarray, y: np.ndarray, fs_hz: float, segment_s: float | None = None,
            band_hz: tuple[float, float] | None = None) -> Mimo:
    """The multi-input H1 estimate of ``y`` (N, q) over ``x`` (N, p) sampled at ``fs_hz``:
    T(f) = S_yx S_xx^-1, Welch sums over Hann segments of ``segment_s`` seconds
    (default :func:`segment_samples`'s) overlapping by three quarters, at the frequencies
    inside ``band_hz`` (default every one). Raises NotEstimated when too short."""
    x, y = np.asarray(x, float), np.asarray(y, float)
    if x.ndim != 2 or y.ndim != 2 or len(x) != len(y):
        raise ValueError(f"x and y must be (N, p) and (N, q) of the same N, got {x.shape} and {y.shape}")
    nper = segment_samples(len(x), fs_hz, None if segment_s is None else 1.0 / segment_s, x.shape[1])
    w = CrossSpectra(nper, 3 * nper // 4, _bins(nper, fs_hz, band_hz), x.shape[1], y.shape[1])
    w.push(x, y)
    return w.mimo(fs_hz)


def frobenius_db(T: np.ndarray) -> np.ndarray:
    """20 log10(||T||_F / sqrt(n)) at each frequency of ``T`` (nf, n, n): the RMS of the n x n
    entries' magnitudes in dB (0 dB: a rigid platform, T = I)."""
    T = np.asarray(T)
    with np.errstate(divide="ignore"):
        return 20.0 * np.log10(np.sqrt(np.sum(np.abs(T) ** 2, axis=(-2, -1)) / T.shape[-1]))


def segment_samples(n: int, fs: float, resolution_hz: float | None = None, inputs: int = 6) -> int:
    """Samples per segment: ``fs / resolution`` (refused in one line under
    :data:`FEWEST_AVERAGES`), else the strut's :func:`segment_length` lengthened by powers of
    two up to :data:`MAX_SEGMENT` while it leaves :data:`MIN_AVERAGES` at 3/4 overlap, or
    shortened until it does."""
    averages = lambda m: (n - m) // (m - 3 * m // 4) + 1 if n >= m else 0
    if resolution_hz:
        nper, least = int(round(fs / resolution_hz)), max(FEWEST_AVERAGES, 2 * inputs)
        if averages(nper) < least:          # n >= nper (1 + (least - 1) / 4) at 3/4 overlap
            raise ConfigError("rtctl transmissibility", "--resolution",
                              f"{resolution_hz:g} Hz needs {nper * (1 + (least - 1) / 4) / fs:.0f} s of excitation "
                              f"for {least} averages ({inputs} base inputs); the run has {n / fs:.0f} s: give at "
                              f"least {fs * (1 + (least - 1) / 4) / n:.3g} Hz")
        return nper
    nper = segment_length(n, fs)
    while 2 * nper <= MAX_SEGMENT and averages(2 * nper) >= MIN_AVERAGES:
        nper *= 2
    while nper > 64 and averages(nper) < MIN_AVERAGES:
        nper //= 2
    return nper


def _bins(nper: int, fs: float, band_hz) -> slice:
    f = np.fft.rfftfreq(nper, 1.0 / fs)
    if band_hz is None:
        return slice(1, len(f))
    idx = np.flatnonzero((f >= band_hz[0]) & (f <= band_hz[1]))
    if not len(idx):
        raise NotEstimated(f"no frequency of the estimate ({fs / nper:.3g} Hz apart) inside "
                           f"{band_hz[0]:g} .. {band_hz[1]:g} Hz; give a finer --resolution")
    return slice(int(idx[0]), int(idx[-1]) + 1)


# --------------------------------------------------------------------------- a run folder
def is_platform_run(run: str | Path | RunFolder) -> bool:
    """Whether ``run`` is a platform's: its rig has a ``platform`` block, or it recorded any
    of the six-axis columns. False for what is not a run folder (the strut's errors say why)."""
    folder = run if isinstance(run, RunFolder) else RunFolder(run)
    try:
        if not folder.path.is_dir() or not folder.files:
            return False
        if folder.rig.get("platform") is not None:
            return True
        return any(c in folder.columns for c in BASE_COLUMNS + PAYLOAD_COLUMNS)
    except Exception:  # npTDMS raises plain exceptions on a file that is not TDMS: the strut's path says so
        return False


class _Grid:
    """Rows of samples at times ``t`` linearly interpolated, column by column, onto the grid
    g0 + k dt (k = 0, 1, ...) below ``end`` as they come, each batch of grid rows handed to
    ``sink``; the sample before the next grid point is kept for the next push."""

    def __init__(self, g0: float, end: float, dt: float, width: int, sink: Callable[[np.ndarray], None]) -> None:
        self.g0, self.end, self.dt, self.sink = g0, end, dt, sink
        self.k = 0
        self.qt, self.qv = np.empty(0), np.empty((0, width))

    def push(self, t: np.ndarray, v: np.ndarray) -> None:
        qt, qv = np.concatenate([self.qt, t]), np.concatenate([self.qv, v])
        last = min(float(qt[-1]), self.end)
        k1 = max(self.k, math.floor((last - self.g0) / self.dt) + 1) if last >= self.g0 else self.k
        g = self.g0 + np.arange(self.k, k1) * self.dt
        # the window's end is exclusive, to a millionth of a step: a point on it by the step's
        # last bit (the median of t_s's differences) is not counted, whichever part's median
        g = g[(g <= qt[-1]) & (g < self.end - 1e-6 * self.dt)]
        if len(g):
            self.sink(np.column_stack([np.interp(g, qt, qv[:, j]) for j in range(qv.shape[1])]))
            self.k += len(g)
        i = max(0, int(np.searchsorted(qt, self.g0 + self.k * self.dt, side="right")) - 1)
        self.qt, self.qv = qt[i:], qv[i:]


def _kept(folder: RunFolder, span: tuple[float, float]):
    """The controlled rows with all twelve readings finite inside ``span`` (s): (t, (n, 12))."""
    names = ("t_s", "state") + BASE_COLUMNS + PAYLOAD_COLUMNS
    for b in blocks_of(folder, set(names).__contains__):
        t = b["t_s"]
        v = np.column_stack([b[c] for c in BASE_COLUMNS + PAYLOAD_COLUMNS])
        keep = controlled(b["state"]) & np.all(np.isfinite(v), axis=1) & (t >= span[0]) & (t < span[1])
        if keep.any():
            yield t[keep], v[keep]


#: The prediction of a platform run: ``f(params, f_hz) -> (nf, 6, 6)`` of its cascade.json
#: (``rtctl.platform.predict.predict_platform``, which the commands pass in: it lies above this
#: room), or a string saying why there is none
Predictor = Callable[[dict, np.ndarray], np.ndarray]


@dataclass(frozen=True)
class ModeIdentifier:
    """The six suspension modes of a platform run identified from its measured 6x6, beside the
    predicted ones (``rtctl.platform.identify.identify_platform``, which the command passes in:
    it lies above this room). ``identify(run_dir, frequency_hz, T, coherence, predicted_T)``
    gives the modes as JSON values (one dict per predicted mode; a mode the run cannot show
    ``identified: false`` with its ``reason``), ``predicted_T`` the run's predicted 6x6 at the
    same frequencies or None; ``text(modes)`` their table."""

    identify: Callable[[Path, np.ndarray, np.ndarray, np.ndarray, np.ndarray | None], list[dict]]
    text: Callable[[list[dict]], str]


def _predict(params: dict | None, f: np.ndarray, predictor: Predictor | str | None
             ) -> tuple[np.ndarray | None, str | None]:
    """The predicted 6x6 at ``f`` and None, or None and why not."""
    if params is None or "platform" not in params:
        return None, "the run's cascade.json has no 'platform' key"
    if predictor is None or isinstance(predictor, str):
        return None, predictor or "no platform prediction given (rtctl.platform.predict.predict_platform)"
    try:
        T = np.asarray(predictor(params, f))
    except Exception as exc:  # another room's model: a failed prediction must not lose the measurement
        return None, f"the prediction failed: {exc.__class__.__name__}: {exc}"
    if T.shape != (len(f), 6, 6) or not np.all(np.isfinite(T)):
        return None, f"the prediction is not a finite (nf, 6, 6) array (shape {T.shape})"
    return T, None


def _db(T) -> np.ndarray:
    with np.errstate(divide="ignore", invalid="ignore"):
        return 20.0 * np.log10(np.abs(T))


def _list(a) -> list:
    """Floats for strict JSON: None where not finite."""
    return [float(v) if np.isfinite(v) else None for v in np.asarray(a, float)]


def _peak(f: np.ndarray, T: np.ndarray, ok: np.ndarray | None = None) -> dict | None:
    """The largest |T| where ``ok`` (every estimated frequency when nowhere), as
    {"frequency_hz", "magnitude_db"}; None when T is nowhere finite."""
    fin = np.isfinite(T)
    sel = fin & ok if ok is not None and np.any(fin & ok) else fin
    if not sel.any():
        return None
    return peak(f[sel], T[sel])


def platform_transmissibility(run: str | Path | RunFolder, *, resolution_hz: float | None = None,
                              band_hz: tuple[float, float] | None = None,
                              span_s: tuple[float, float] | None = None,
                              predictor: Predictor | str | None = None,
                              identifier: ModeIdentifier | str | None = None) -> dict:
    """The measured 6x6 transmissibility of one platform run, and the predicted one beside it.

    Parameters
    ----------
    run : the run folder (its rows read in blocks, twice: the window and the grid, then the sums)
    resolution_hz : the frequency resolution, Hz (default: :func:`segment_samples`)
    band_hz : the frequencies kept, Hz (default the excitation's band)
    span_s : the part of the run estimated, s from its start (default all): after a strut's
        failure, say
    predictor : ``f(params, f_hz) -> (nf, 6, 6)`` of the run's cascade.json where it has a
        ``"platform"`` key (``rtctl.platform.predict.predict_platform``: the command passes it),
        or a string saying why there is none; None: no prediction
    identifier : the modes' identification (:class:`ModeIdentifier`: the command passes
        ``rtctl.platform.identify``'s), or a string saying why there is none; None: none (and
        no ``modes_identified`` key)

    Returns the ``--json`` document of the run: ``run``, ``experiment``, ``kind``, ``window_s``,
    ``fs_hz``, ``nperseg``, ``averages``, ``band_hz``, ``axes``, ``frequency_hz``, ``entries``
    ({"x/x": {db, phase_deg, coherence}, ... 36, "out/in"}), ``coherence`` (each output's
    multiple coherence), ``frobenius_db``, ``input_condition``, ``left_out`` (frequencies
    whose inputs were not independent), ``predicted`` ({entries: {db, phase_deg}, frobenius_db}
    at ``frequency_hz``, or None with ``unpredicted`` saying why), ``peaks`` and, with an
    ``identifier``, ``modes_identified`` (the six modes identified beside the predicted ones,
    or None with ``modes_unidentified`` saying why). Raises ConfigError (one line) when the
    run cannot give it."""
    folder = open_run(run)
    try:
        return _platform(folder, resolution_hz, band_hz, span_s or (-math.inf, math.inf), predictor, identifier)
    except NotEstimated as exc:
        raise ConfigError(folder.path, "", str(exc)) from None


def _platform(folder: RunFolder, resolution_hz, band_hz, span, predictor, identifier=None) -> dict:
    missing = [c for c in BASE_COLUMNS + PAYLOAD_COLUMNS if c not in folder.columns]
    if missing:
        raise NotEstimated(f"a platform run's 6x6 needs the recorded columns {BASE_COLUMNS[0]} .. "
                           f"{PAYLOAD_COLUMNS[-1]}; missing: {', '.join(missing)}")
    ex = folder.excitation
    if ex is not None and ex["kind"] in ("sine", "stepped_sine", "swept_sine", "launch_sine", "still"):
        raise NotEstimated(f"a {ex['kind']} excitation shakes at most one axis at a time: the 6x6 needs six "
                           f"uncorrelated base inputs (excitation kind: random, axis: all)"
                           + ("; a sweep's column is sweep_transmissibility's (rtctl transmissibility RUN)"
                              if ex["kind"] in SWEEPS else ""))
    n, first, last, dt = timeline(t for t, _ in _kept(folder, span))
    if n < 100:
        raise NotEstimated("fewer than 100 controlled rows with all twelve six-axis accelerations finite")
    start, end, lag = window_rule(ex, first if span[0] == -math.inf else max(first, span[0]))
    fs = 1.0 / dt
    g0, stop = max(start, first), min(end, last - lag)
    points = max(0, math.ceil((stop - g0) / dt))
    if points < int(8 * fs):
        raise NotEstimated(f"the excited part of the run ({start:.1f} .. {stop:.1f} s) is shorter than 8 s")
    nper = segment_samples(points, fs, resolution_hz)
    lo, hi = band_hz or _band(ex, fs)
    w = CrossSpectra(nper, 3 * nper // 4, _bins(nper, fs, (lo, hi)))
    grid = _Grid(g0, stop, dt, 12, lambda v: w.push(v[:, :6], v[:, 6:]))
    for t, v in _kept(folder, span):
        grid.push(t, v)
    return document(w.mimo(fs), run=str(folder.path), experiment=folder.summary.get("experiment", folder.path.name),
                    ex=ex, window_s=(g0, g0 + (grid.k - 1) * dt), fs=fs, band_hz=(lo, hi), params=folder.cascade,
                    predictor=predictor, identifier=identifier)


def document(m: Mimo, *, run: str, experiment: str, ex: dict | None, window_s: tuple[float, float], fs: float,
             band_hz: tuple[float, float], params: dict | None, predictor: Predictor | str | None,
             identifier: ModeIdentifier | str | None = None) -> dict:
    """:func:`platform_transmissibility`'s document of the sums ``m`` (``CrossSpectra.mimo``) over
    the grid ``window_s`` (its first and last point, s) at ``fs``: refused (NotEstimated) under
    :data:`FEWEST_AVERAGES` or where the base's axes move together; the prediction of
    ``params`` (cascade.json) beside it. The read-back and the recorder's live sums
    (``rtctl.analysis.live``) share it."""
    nper, (lo, hi) = m.nperseg, band_hz
    if m.averages < FEWEST_AVERAGES:
        raise NotEstimated(f"{m.averages} averages of {nper / fs:.1f} s: the 6x6 needs at least {FEWEST_AVERAGES}")
    _refuse_correlated(m, lo, hi)
    pred, why = _predict(params, m.frequency_hz, predictor)
    doc = {"run": run, "experiment": experiment,
           "kind": ex["kind"] if ex else "unknown", "method": "H1, 6 inputs",
           "window_s": [float(window_s[0]), float(window_s[1])], "fs_hz": fs, "nperseg": nper,
           "averages": m.averages, "band_hz": [lo, hi], "axes": list(AXES)}
    doc.update(_curves(m))
    doc["left_out"] = {"frequencies": int((~m.estimated).sum()), "of": len(m.frequency_hz),
                       "condition_max": CONDITION_MAX}
    doc["predicted"] = None if pred is None else _curves_of(pred)
    if why:
        doc["unpredicted"] = why
    doc["peaks"] = _peaks(m, params, (lo, hi), predictor if pred is not None else None)
    if identifier is not None:
        doc["modes_identified"], why = _identified(identifier, run, m, pred)
        if why:
            doc["modes_unidentified"] = why
    return doc


def _identified(identifier: ModeIdentifier | str, run: str, m: Mimo, pred: np.ndarray | None
                ) -> tuple[list[dict] | None, str | None]:
    """The modes identified from ``m`` beside the prediction ``pred``, and None; or None and why not."""
    if isinstance(identifier, str):
        return None, identifier
    try:
        return identifier.identify(Path(run), m.frequency_hz, m.T, m.coherence, pred), None
    except Exception as exc:  # noqa: BLE001 - another room's fit: a failed one must not lose the measurement
        return None, f"the identification failed: {exc.__class__.__name__}: {exc}"


def _refuse_correlated(m: Mimo, lo: float, hi: float) -> None:
    """One line when most of the band's frequencies have inputs that move together."""
    bad = ~m.estimated
    if bad.sum() * 2 <= len(bad):
        return
    R = m.input_coherence.copy()
    R[:, np.arange(6), np.arange(6)] = 0.0
    R = np.nan_to_num(R)
    k, i, j = np.unravel_index(int(np.argmax(R)), R.shape)
    raise NotEstimated(f"the base's six axes are not independent: S_xx is ill-conditioned (its coherence matrix's "
                       f"condition number over {CONDITION_MAX:g}) at {int(bad.sum())} of the {len(bad)} frequencies "
                       f"in {lo:g} .. {hi:g} Hz (base {AXES[i]} and {AXES[j]} coherent {R[k, i, j]:.3f} at "
                       f"{m.frequency_hz[k]:.2f} Hz); the 6x6 needs six uncorrelated base inputs "
                       f"(excitation kind: random, axis: all)")


def _curves_of(T: np.ndarray) -> dict:
    db, ph = _db(T), np.degrees(np.angle(T))
    return {"entries": {_key(i, j): {"db": _list(db[:, i, j]), "phase_deg": _list(ph[:, i, j])}
                        for i in range(6) for j in range(6)},
            "frobenius_db": _list(frobenius_db(T))}


def _curves(m: Mimo) -> dict:
    c = _curves_of(m.T)
    for i in range(6):
        for j in range(6):
            c["entries"][_key(i, j)]["coherence"] = _list(m.coherence[:, i])
    return {"frequency_hz": _list(m.frequency_hz), "entries": c["entries"], "frobenius_db": c["frobenius_db"],
            "coherence": {a: _list(m.coherence[:, i]) for i, a in enumerate(AXES)},
            "input_condition": _list(np.where(np.isfinite(m.condition), m.condition, np.nan))}


def _peaks(m: Mimo, params: dict | None, band, predictor) -> dict:
    """The diagonal's, the couplings' and ||T||_F's peaks: measured where the output's
    multiple coherence is at least :data:`COHERENCE_MIN`, predicted on 2000 log-spaced
    frequencies of the band."""
    f = m.frequency_hz
    fp = np.geomspace(max(band[0], f[0]), band[1], 2000)
    Tp = _predict(params, fp, predictor)[0] if predictor is not None else None
    out = {}
    for key in DIAGONAL + COUPLINGS:
        i, j = (AXES.index(a) for a in key.split("/"))
        out[key] = {"measured": _peak(f, m.T[:, i, j], m.coherence[:, i] >= COHERENCE_MIN),
                    "predicted": None if Tp is None else peak(fp, Tp[:, i, j]), "unit": _unit(key)}
    all_ok = np.all(np.nan_to_num(m.coherence) >= COHERENCE_MIN, axis=1)
    fro = 10.0 ** (frobenius_db(m.T) / 20.0)
    out["frobenius"] = {"measured": _peak(f, fro, all_ok),
                        "predicted": None if Tp is None else peak(fp, 10.0 ** (frobenius_db(Tp) / 20.0)), "unit": ""}
    out["coherence_min"] = COHERENCE_MIN
    return out


def degraded_from(run: str | Path | RunFolder) -> float | None:
    """The time (s) of a run's first ``degraded`` row (a strut taken out and held, the platform
    controlled on without it), or None: the state column read a block at a time."""
    folder = open_run(run)
    for b in blocks_of(folder, {"t_s", "state"}.__contains__):
        at = np.flatnonzero(b["state"] == STATE_CODES["degraded"])
        if len(at):
            return float(b["t_s"][at[0]])
    return None


#: why the part of a run after a strut's failure has no predicted 6x6
INTACT_ONLY = "cascade.json predicts the platform with every strut; this part ran without one"


def platform_estimates(run: str | Path | RunFolder, *, resolution_hz: float | None = None,
                       predictor: Predictor | str | None = None,
                       identifier: ModeIdentifier | str | None = None) -> tuple[list[dict], list[str]]:
    """:func:`platform_transmissibility` of a run, or of its two parts where it went degraded
    (a strut failed and held): before (to the first degraded row), predicted, and after (from
    :data:`SETTLE_S` past it: the payload's transient), unpredicted (:data:`INTACT_ONLY`),
    each with its ``label`` and ``part``; and the parts left out, why (too short). The modes
    are identified (``identifier``) on the whole run or the part before only: the predicted
    ones are the intact platform's. Raises ConfigError when no part can be estimated."""
    folder = open_run(run)
    if is_sweep_run(folder):
        if resolution_hz is not None:
            raise ConfigError("rtctl transmissibility", "--resolution",
                              f"is the random 6x6's: {folder.path.name} is a sine sweep, demodulated in windows of "
                              f"whole cycles along it")
        return [sweep_transmissibility(folder, predictor=predictor)], []
    t_d = degraded_from(folder)
    if t_d is None:
        return [platform_transmissibility(folder, resolution_hz=resolution_hz, predictor=predictor,
                                          identifier=identifier)], []
    docs, skipped = [], []
    after = None if identifier is None else INTACT_ONLY
    for part, span, pred, ident, label in (("before", (-math.inf, t_d), predictor, identifier,
                                            f"to {t_d:.1f} s, every strut"),
                                           ("degraded", (t_d + SETTLE_S, math.inf), INTACT_ONLY, after,
                                            f"degraded from {t_d:.1f} s (estimated from {t_d + SETTLE_S:.1f} s)")):
        try:
            d = platform_transmissibility(folder, resolution_hz=resolution_hz, span_s=span, predictor=pred,
                                          identifier=ident)
        except ConfigError as exc:
            skipped.append(f"{folder.path.name}: {label}: {exc.message}")
            continue
        d.update(label=f"{folder.path.name}: {label}", part={"name": part, "degraded_from_s": t_d})
        docs.append(d)
    if not docs:
        raise ConfigError(folder.path, "", "neither part of the run (before and after it went degraded) can be "
                                           "estimated: " + "; ".join(skipped))
    return docs, skipped


def _block(d: dict) -> dict:
    out = {"kind": d["kind"], "method": d["method"], "window_s": d["window_s"], "band_hz": d["band_hz"],
           "averages": d["averages"], "peaks": d["peaks"]}
    if "modes_identified" in d:              # each mode's frequency and damping, identified and predicted
        out["modes_identified"] = None if d["modes_identified"] is None else [
            {k: m.get(k) for k in ("mode", "identified", "frequency_hz", "damping_ratio", "predicted_frequency_hz",
                                   "predicted_damping_ratio", "predicted_cascade_frequency_hz",
                                   "predicted_cascade_damping_ratio", "reason") if k in m}
            for m in d["modes_identified"]]
        if "modes_unidentified" in d:
            out["modes_unidentified"] = d["modes_unidentified"]
    return out


def platform_summary_block(run: str | Path | RunFolder, predictor: Predictor | str | None = None,
                           identifier: ModeIdentifier | str | None = None) -> dict:
    """The ``isolation`` block's measured part of a platform run's summary.json: the six
    diagonal peaks, the two rocking couplings and ||T||_F's peak (each {frequency_hz,
    magnitude_db}, measured and predicted by ``predictor``, see :func:`platform_transmissibility`),
    the window and the band; for a run that went degraded, those of the part before, and
    under ``degraded`` ({from_s, and the same keys or ``unestimated``}) those after; with an
    ``identifier``, ``modes_identified`` (each mode's frequency and damping ratio identified and
    predicted, or why not)."""
    return summary_of(*platform_estimates(run, predictor=predictor, identifier=identifier))


def summary_of(docs: Sequence[dict], skipped: Sequence[str] = ()) -> dict:
    """:func:`platform_summary_block` of :func:`platform_estimates`' documents and notes."""
    if docs[0]["method"] == "tone tracking":
        return _sweep_block(docs[0])
    if "part" not in docs[0]:
        return _block(docs[0])
    by = {d["part"]["name"]: d for d in docs}
    t_d = docs[0]["part"]["degraded_from_s"]
    out = _block(by["before"]) if "before" in by else {"unestimated": next(s for s in skipped if "every strut" in s)}
    out["degraded"] = ({"from_s": t_d, **_block(by["degraded"])} if "degraded" in by else
                       {"from_s": t_d, "unestimated": next(s for s in skipped if "degraded from" in s)})
    return out


# --------------------------------------------------------------------------- the command
def _fmt_peak(p: dict | None) -> str:
    return f"{p['magnitude_db']:+8.2f} dB at {p['frequency_hz']:7.3f} Hz" if p else f"{'-':>24}"


def format_table6(doc: dict) -> str:
    """The human table of one platform run: the six diagonal peaks, the rocking couplings and
    ||T||_F / sqrt(6)'s peak, measured and predicted, and how far the estimate holds."""
    res = doc["fs_hz"] / doc["nperseg"]
    lines = [f"{doc.get('label', doc['run'])}: {doc['kind']} excitation, {doc['method']} "
             f"(payload over base at the platform's point), "
             f"{doc['averages']} averages of {doc['nperseg'] / doc['fs_hz']:.1f} s ({res:.3g} Hz), "
             f"{doc['window_s'][0]:.1f} .. {doc['window_s'][1]:.1f} s, "
             f"{doc['band_hz'][0]:g} .. {doc['band_hz'][1]:g} Hz",
             f"peaks where the output's multiple coherence >= {COHERENCE_MIN:g}:",
             f"{'entry':<16} {'unit':<9} {'measured':>24}   {'predicted':>24}"]
    pk = doc["peaks"]
    for key in DIAGONAL + COUPLINGS:
        name = key if key in DIAGONAL else f"{key} ({key.split('/')[1]} -> {key.split('/')[0]})"
        lines.append(f"{name:<16} {'dB' + (' ' + pk[key]['unit'] if pk[key]['unit'] else ''):<9} "
                     f"{_fmt_peak(pk[key]['measured'])}   {_fmt_peak(pk[key]['predicted'])}")
    lines.append(f"{'||T||_F/sqrt(6)':<16} {'dB':<9} {_fmt_peak(pk['frobenius']['measured'])}   "
                 f"{_fmt_peak(pk['frobenius']['predicted'])}")
    share = [np.mean(np.nan_to_num(np.asarray(doc["coherence"][a], float)) >= COHERENCE_MIN) for a in AXES]
    lines.append("multiple coherence >= %g at: " % COHERENCE_MIN +
                 ", ".join(f"{a} {100 * s:.0f}%" for a, s in zip(AXES, share)) + " of the band's frequencies")
    lo = doc["left_out"]
    if lo["frequencies"]:
        lines.append(f"left out: {lo['frequencies']} of {lo['of']} frequencies where the base's axes move together "
                     f"(condition number over {lo['condition_max']:g})")
    if doc.get("unpredicted"):
        lines.append(f"predicted: - ({doc['unpredicted']})")
    return "\n".join(lines)


def _arr(v) -> np.ndarray:
    return np.array([np.nan if x is None else x for x in v], float)


def plot6(docs: Sequence[dict], out: str | Path) -> Path:
    """:func:`figure6` of the documents as a PNG file ``out``."""
    return _save(figure6(docs), out)


def _save(fig, out: str | Path) -> Path:
    """A figure as the PNG file ``out``, closed."""
    import matplotlib.pyplot as plt

    out = Path(out)
    fig.savefig(out, dpi=90)
    plt.close(fig)
    return out


def figure6(docs: Sequence[dict]):
    """The 6x6 grid (rows the payload's axis, columns the base's) of :func:`platform_transmissibility`'s
    documents: |T| in dB over log frequency, the runs overlaid with their names, predicted
    dashed, where the output's multiple coherence is under :data:`COHERENCE_MIN` greyed; under
    it ||T||_F / sqrt(6). A matplotlib Figure (Agg); ``fig.axes[6 * i + j]`` is entry i/j."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig = plt.figure(figsize=(15, 15.5))
    gs = fig.add_gridspec(7, 6, height_ratios=[1] * 6 + [1.5], hspace=0.12, wspace=0.28)
    axes = [[fig.add_subplot(gs[i, j]) for j in range(6)] for i in range(6)]
    fro_ax = fig.add_subplot(gs[6, :])
    handles = []
    for k, d in enumerate(docs):
        color, f = f"C{k}", _arr(d["frequency_hz"])
        name = d.get("label") or d.get("experiment") or Path(d["run"]).name
        for i in range(6):
            coh = _arr(d["coherence"][AXES[i]])
            low = ~(coh >= COHERENCE_MIN)
            for j in range(6):
                a, e = axes[i][j], d["entries"][_key(i, j)]
                db = _arr(e["db"])
                a.semilogx(f, np.where(low, np.nan, db), color=color, lw=0.9)
                a.semilogx(f, np.where(low, db, np.nan), color="0.75", lw=0.6)
                if d.get("predicted"):
                    a.semilogx(f, _arr(d["predicted"]["entries"][_key(i, j)]["db"]), color=color, ls="--", lw=0.8)
        line, = fro_ax.semilogx(f, _arr(d["frobenius_db"]), color=color, lw=1.0, label=f"{name}: measured")
        handles.append(line)
        if d.get("predicted"):
            p, = fro_ax.semilogx(f, _arr(d["predicted"]["frobenius_db"]), color=color, ls="--", lw=1.0,
                                 label=f"{name}: predicted")
            handles.append(p)
    from matplotlib.ticker import FuncFormatter, LogLocator, MaxNLocator, NullFormatter

    hz = FuncFormatter(lambda v, _: f"{v:g}")       # 1, 2, 5, 10, 20, 50: Hz as numbers, not 2 x 10^0

    for i in range(6):
        for j in range(6):
            a = axes[i][j]
            ys = np.concatenate([np.asarray(ln.get_ydata(), float) for ln in a.get_lines()])
            ys = ys[np.isfinite(ys)]
            if len(ys):                          # 50 dB below the entry's top: a zero's -inf not the scale
                top = float(ys.max())
                a.set_ylim(max(float(ys.min()), top - 50.0) - 2.0, top + 5.0)
            # a few ticks: Agg spends most of a 36-panel figure on log axes' default tick labels
            a.xaxis.set_major_locator(LogLocator(numticks=4))
            a.xaxis.set_minor_locator(LogLocator(subs=(2.0, 5.0), numticks=4))
            a.xaxis.set_minor_formatter(NullFormatter())
            a.yaxis.set_major_locator(MaxNLocator(4))
            a.grid(True, which="both", lw=0.3)
            a.tick_params(labelsize=7)
            if i == 0:
                a.set_title(f"base {AXES[j]}", fontsize=10)
            if j == 0:
                a.set_ylabel(f"payload {AXES[i]}\ndB", fontsize=10)
            if i == j:
                a.axhline(0.0, color="0.5", lw=0.6)
            if i < 5:
                a.set_xticklabels([])
            else:
                a.xaxis.set_major_formatter(hz)
                a.xaxis.set_minor_formatter(hz)
                a.tick_params(which="minor", labelsize=6)
    fro_ax.axhline(0.0, color="0.5", lw=0.6)
    fro_ax.xaxis.set_major_formatter(hz)
    fro_ax.xaxis.set_minor_formatter(hz)
    fro_ax.grid(True, which="both", lw=0.3)
    fro_ax.set_ylabel("||T||_F / sqrt(6), dB")
    fro_ax.set_xlabel("frequency, Hz")
    grey, = fro_ax.plot([], [], color="0.75", lw=0.8, label=f"multiple coherence < {COHERENCE_MIN:g}")
    fro_ax.legend(handles=handles + [grey], fontsize=9, loc="lower left")
    fig.suptitle("rtctl transmissibility: payload over base, six axes at the platform's point "
                 "(rows: payload axis, columns: base axis; dB re 1, rad/m or m/rad)", fontsize=12)
    fig.subplots_adjust(left=0.06, right=0.98, top=0.95, bottom=0.05)
    return fig


def platform_main(runs: Sequence[str], *, as_json: bool = False, out: str | None = None,
                  resolution_hz: float | None = None, by_change: bool = False,
                  predictor: Predictor | str | None = None, identifier: ModeIdentifier | str | None = None) -> int:
    """``rtctl transmissibility RUN [RUN ...] [--json] [--out PNG] [--resolution HZ]`` on
    platform runs: the peaks' table and under it the modes identified beside the predicted
    ones (or ``{"runs": [...]}`` of :func:`platform_transmissibility`'s documents, with
    ``modes_identified``; :func:`platform_estimates`: a degraded run's two parts) and the 6x6
    grid plot; ``predictor`` and ``identifier`` as there."""
    if resolution_hz is not None and not (resolution_hz > 0 and math.isfinite(resolution_hz)):
        raise ConfigError("rtctl transmissibility", "--resolution",
                          f"must be a positive number of Hz, got {resolution_hz}")
    if by_change:
        raise ConfigError("rtctl transmissibility", "--by-change",
                          "is the strut's: a platform run's 6x6 is estimated over the whole run")
    for r in runs:
        if not is_platform_run(r):
            raise ConfigError(r, "", "not a platform run (no six-axis columns base.x_accel ..): a platform's 6x6 "
                                     "and a strut's transmissibility cannot be overlaid")
    docs, skipped = [], []
    for r in runs:
        got, left = platform_estimates(r, resolution_hz=resolution_hz, predictor=predictor, identifier=identifier)
        docs += got
        skipped += left
    path = Path(out) if out else Path(runs[0]) / ("transmissibility.png" if len(runs) == 1
                                                  else "transmissibility-overlay.png")
    sweeps = [d["method"] == "tone tracking" for d in docs]
    if any(sweeps) and not all(sweeps):
        raise ConfigError(runs[sweeps.index(False)] if len(docs) == len(runs) else "rtctl transmissibility", "",
                          "a sine sweep's column and a random run's 6x6 cannot be overlaid: give sweeps or random runs")
    (plot_sweep if all(sweeps) else plot6)(docs, path)
    if as_json:
        json.dump({"runs": docs}, sys.stdout)
        print()
    else:
        for d in docs:
            print(format_sweep(d) if d["method"] == "tone tracking" else format_table6(d))
            if d.get("modes_identified") is not None and isinstance(identifier, ModeIdentifier):
                print(identifier.text(d["modes_identified"]))
            elif "modes_unidentified" in d:
                print(f"modes identified: - ({d['modes_unidentified']})")
            print()
        for note in skipped:
            print(f"left out: {note}")
        print(f"plot: {path}")
    return 0


# --------------------------------------------------------------------------- a sine sweep along one axis
#: The excitations measured by tone tracking: a log or linear sweep along one axis or direction
SWEEPS = ("launch_sine", "swept_sine")
#: The phase (rad) the sweep's chirp turns away from a window's fixed tone at the window's ends:
#: pi f' (T_w / 2)^2 with f' the sweep's rate (Hz/s), T_w the window (at 2 octaves a minute: 5
#: cycles at 5 Hz, 23 at 100 Hz)
SWEEP_PHASE_RAD = 0.1
#: The rotation each lateral translation rocks the payload about (the table's cross-axis entry)
ROCKING = {"x": "ry", "y": "rx"}


def is_sweep_run(run: str | Path | RunFolder) -> bool:
    """Whether a run's excitation is a sine sweep (:data:`SWEEPS`)."""
    folder = open_run(run)
    ex = folder.excitation
    return ex is not None and ex.get("kind") in SWEEPS


def sweep_of(ex: dict) -> dict:
    """A sweep's course from its ``resolved.json`` excitation: ``start_s``, ``duration_s``,
    ``ramp_s`` (the fade in and out, as hal.excitation plays it), ``f0_hz``, ``f1_hz``, ``log``
    and ``direction`` (the base's unit 6-vector), ``input`` (the axis's name, or "dir")."""
    from hal import excitation as hx

    if ex["kind"] == "launch_sine":
        dur = hx.launch_duration_s(ex["f0_hz"], ex["f1_hz"], ex["octaves_per_min"])
        g, log = hx.launch_direction(ex["axis"], ex.get("direction")), True
    else:
        dur, log = float(ex["duration_s"]), ex.get("sweep", "log") == "log" and ex["f1_hz"] != ex["f0_hz"]
        g = (hx.axis_vector(direction=ex["direction"]) if ex.get("direction") is not None
             else hx.axis_vector(ex.get("axis") or "z"))
    hot = np.flatnonzero(np.abs(g) > 1e-12)
    name = AXES[int(hot[0])] if len(hot) == 1 else "dir"
    return {"start_s": float(ex.get("start_s", 0.0)), "duration_s": dur,
            "ramp_s": min(float(ex.get("ramp_s", 1.0)), dur / 4.0), "f0_hz": float(ex["f0_hz"]),
            "f1_hz": float(ex["f1_hz"]), "log": bool(log), "direction": g.tolist(), "input": name}


def sweep_frequency(sw: dict, t) -> np.ndarray:
    """The sweep's instantaneous frequency (Hz) at experiment times ``t`` (s), as hal.excitation's
    sweep has it: f0 (f1 / f0)^(u / D) (log) or f0 + (f1 - f0) u / D, u = t - start_s in 0 .. D."""
    u = np.clip(np.asarray(t, float) - sw["start_s"], 0.0, sw["duration_s"]) / sw["duration_s"]
    f0, f1 = sw["f0_hz"], sw["f1_hz"]
    return f0 * (f1 / f0) ** u if sw["log"] else f0 + (f1 - f0) * u


def sweep_windows(sw: dict) -> np.ndarray:
    """The sweep cut into windows (k, 3): (frequency at the window's middle, from, to) s, one after
    the other from the sweep's start to its end, each as long as :data:`SWEEP_PHASE_RAD` allows
    at the sweep's rate there, and at least four cycles."""
    t, end, out = sw["start_s"], sw["start_s"] + sw["duration_s"], []
    f0, f1, D = sw["f0_hz"], sw["f1_hz"], sw["duration_s"]
    while t < end - 1e-9:
        f = float(sweep_frequency(sw, t))
        rate = abs(f * math.log(f1 / f0) / D if sw["log"] else (f1 - f0) / D)
        tw = 2.0 * math.sqrt(SWEEP_PHASE_RAD / (math.pi * rate)) if rate > 0 else 16.0 / f
        tw = max(tw, 4.0 / f)
        b = min(t + tw, end)
        if end - b < 0.5 * tw:                    # no sliver at the end
            b = end
        out.append((float(sweep_frequency(sw, 0.5 * (t + b))), t, b))
        t = b
    return np.array(out)


def _sweep_limits(folder: RunFolder) -> tuple[list[str], dict, list[str], tuple[float | None, float | None]]:
    """The struts recorded (``<strut>.stroke``) with each one's stroke limit (m: its end stops, or
    limits.max_stroke_mm where lower; None when the rig does not say), the chambers recorded
    (``<chamber>.pressure_pa``) and the pressure limits (Pa abs)."""
    rig = folder.rig
    limits = rig.get("limits") or {}
    table = (rig.get("platform") or {}).get("struts") or {}
    struts = [s for s in (table if isinstance(table, dict) else {}) if f"{s}.stroke" in folder.columns]
    struts += [c[: -len(".stroke")] for c in folder.columns if c.endswith(".stroke") and c[: -len(".stroke")] not in struts]
    vent = limits.get("max_stroke_mm")
    lim = {}
    for s in struts:
        mm = [v for v in ((table.get(s) or {}).get("stroke_limit_mm") if isinstance(table, dict) else None, vent)
              if v is not None]
        lim[s] = min(mm) * 1e-3 if mm else None
    chambers = [c[: -len(".pressure_pa")] for c in folder.columns if c.endswith(".pressure_pa")]
    return struts, lim, chambers, (limits.get("min_pressure"), limits.get("max_pressure"))


def sweep_transmissibility(run: str | Path | RunFolder, *, predictor: Predictor | str | None = None) -> dict:
    """A sine sweep along one axis on a platform (``launch_sine``, ``swept_sine``): the payload's
    six-axis acceleration over the base's along the swept direction, by tone tracking, and every
    strut's stroke and chamber's pressure against its limits over the sweep.

    The sweep's instantaneous frequency is known from the run's excitation (:func:`sweep_of`):
    the sweep is cut into windows (:func:`sweep_windows`), and in each the base's acceleration
    along the direction and each payload axis's are demodulated at the window's frequency over its
    whole cycles (:func:`rtctl.analysis.transmissibility.demodulate`, the strut's stepped-sine fit), from the
    fade-in's end and :data:`SETTLE_S` to the fade-out's start; the ratio is that column of the
    6x6 (the cross-axis entries: ry/x, the payload's rocking under a lateral sweep), its
    "coherence" the share of the output's variance the tone explains. Each window also holds the
    largest |stroke| of every strut and the highest and lowest pressure of every chamber (the
    envelopes, over the whole sweep); the largest over the whole run (its controlled rows) are
    checked against the limits. The rows are read a block at a time, in one pass (a window's rows
    kept until it ends: a second or less).

    Returns the ``--json`` document: ``run``, ``experiment``, ``kind``, ``method``, ``sweep``
    (:func:`sweep_of`), ``input``, ``window_s``, ``fs_hz``, ``band_hz``, ``axes``,
    ``frequency_hz`` (the windows demodulated), ``entries`` ({"x/x": {db, phase_deg, coherence},
    "ry/x", ...: each payload axis over the input}), ``predicted`` ({entries: {db, phase_deg}} or
    None with ``unpredicted``), ``envelope`` ({frequency_hz, t_s, strokes_m {strut: [...]},
    pressure_max_pa, pressure_min_pa {chamber: [...]}} per window of the whole sweep),
    ``strokes`` ([{strut, largest_m, t_s, frequency_hz, limit_m, inside}]), ``pressures``
    ([{chamber, max_pa, min_pa, t_s, inside}]), ``pressure_limits_pa``, ``over_limits`` (one
    line each), ``within_limits`` and ``peaks``. Raises ConfigError (one line)."""
    folder = open_run(run)
    try:
        return _sweep(folder, predictor)
    except NotEstimated as exc:
        raise ConfigError(folder.path, "", str(exc)) from None


def _sweep(folder: RunFolder, predictor) -> dict:
    missing = [c for c in BASE_COLUMNS + PAYLOAD_COLUMNS if c not in folder.columns]
    if missing:
        raise NotEstimated(f"a platform sweep needs the recorded columns {BASE_COLUMNS[0]} .. "
                           f"{PAYLOAD_COLUMNS[-1]}; missing: {', '.join(missing)}")
    ex = folder.excitation
    sw = sweep_of(ex)
    g = np.array(sw["direction"])
    inp = sw["input"]
    outs = list(AXES) + (["dir"] if inp == "dir" else [])
    struts, s_lim, chambers, (p_lo, p_hi) = _sweep_limits(folder)
    win = sweep_windows(sw)
    t_fit0 = sw["start_s"] + sw["ramp_s"] + SETTLE_S
    t_fit1 = sw["start_s"] + sw["duration_s"] - sw["ramp_s"]
    fitted = [a >= t_fit0 and b <= t_fit1 for _, a, b in win]
    fits: list[list | None] = [None] * len(win)      # each window's demodulate() per output
    pending: dict[int, list] = {}                    # a window's rows until it is complete
    nw = len(win)
    s_env = np.full((nw, len(struts)), np.nan)
    hi_env, lo_env = np.full((nw, len(chambers)), np.nan), np.full((nw, len(chambers)), np.nan)
    s_big = np.full(len(struts), -np.inf)
    s_at = np.full(len(struts), np.nan)
    p_max, p_min = np.full(len(chambers), -np.inf), np.full(len(chambers), np.inf)
    p_at = np.full((len(chambers), 2), np.nan)
    names = {"t_s", "state", *BASE_COLUMNS, *PAYLOAD_COLUMNS, *(f"{s}.stroke" for s in struts),
             *(f"{c}.pressure_pa" for c in chambers)}
    n, first, last, med = 0, None, None, []
    starts = win[:, 1]
    for blk in blocks_of(folder, names.__contains__):
        ok = controlled(blk["state"])
        t = blk["t_s"][ok]
        if not len(t):
            continue
        n += len(t)
        first = float(t[0]) if first is None else first
        med.append(np.median(np.diff(t)) if len(t) > 1 else np.nan)
        last = float(t[-1])
        x = np.column_stack([blk[c][ok] for c in BASE_COLUMNS]) @ g
        pay = np.column_stack([blk[c][ok] for c in PAYLOAD_COLUMNS])
        y = np.column_stack([pay, pay @ g]) if inp == "dir" else pay
        fin = np.isfinite(x) & np.all(np.isfinite(y), axis=1)
        S = np.abs(np.column_stack([blk[f"{s}.stroke"][ok] for s in struts])) if struts else np.empty((len(t), 0))
        P = np.column_stack([blk[f"{c}.pressure_pa"][ok] for c in chambers]) if chambers else np.empty((len(t), 0))
        with np.errstate(invalid="ignore"):
            for j in range(len(struts)):
                if np.any(np.isfinite(S[:, j])) and np.nanmax(S[:, j]) > s_big[j]:
                    k = int(np.nanargmax(S[:, j]))
                    s_big[j], s_at[j] = S[k, j], t[k]
            for j in range(len(chambers)):
                if np.any(np.isfinite(P[:, j])):
                    k, m = int(np.nanargmax(P[:, j])), int(np.nanargmin(P[:, j]))
                    if P[k, j] > p_max[j]:
                        p_max[j], p_at[j, 0] = P[k, j], t[k]
                    if P[m, j] < p_min[j]:
                        p_min[j], p_at[j, 1] = P[m, j], t[m]
        k0 = max(0, int(np.searchsorted(starts, t[0], side="right")) - 1)
        k1 = int(np.searchsorted(starts, t[-1], side="right"))
        for k in range(k0, k1):
            _, a, b = win[k]
            m = (t >= a) & (t < b)
            if not m.any():
                continue
            with np.errstate(invalid="ignore"), _quiet():
                if struts:
                    s_env[k] = np.fmax(s_env[k], np.nanmax(S[m], axis=0))
                if chambers:
                    hi_env[k] = np.fmax(hi_env[k], np.nanmax(P[m], axis=0))
                    lo_env[k] = np.fmin(lo_env[k], np.nanmin(P[m], axis=0))
            if fitted[k]:
                mf = m & fin
                pending.setdefault(k, []).append((t[mf], x[mf], y[mf]))
        for k in [k for k in pending if win[k, 2] <= t[-1]]:
            fits[k] = _demodulated(win[k, 0], pending.pop(k))
    for k in list(pending):
        fits[k] = _demodulated(win[k, 0], pending.pop(k))
    if n < 100:
        raise NotEstimated("fewer than 100 controlled rows")
    got = [(k, fits[k]) for k in range(nw) if fits[k] is not None and all(v is not None for v in fits[k])]
    if not got:
        raise NotEstimated(f"no window of the sweep ({sw['start_s']:.1f} .. {sw['start_s'] + sw['duration_s']:.1f} s, "
                           f"demodulated from {t_fit0:.1f} s) was recorded")
    f = np.array([win[k, 0] for k, _ in got])
    T = np.array([[v[0] for v in r] for _, r in got])             # (nf, outputs)
    coh = np.array([[v[1] for v in r] for _, r in got])
    key = lambda o: f"{o}/{inp}"
    entries = {key(o): {"db": _list(_db(T[:, i])), "phase_deg": _list(np.degrees(np.angle(T[:, i]))),
                        "coherence": _list(coh[:, i])} for i, o in enumerate(outs)}
    params = folder.cascade
    Tp, why = _predict(params, f, predictor)
    predicted = None
    if Tp is not None:
        col = Tp @ g
        col = np.column_stack([col, col @ g]) if inp == "dir" else col
        predicted = {"entries": {key(o): {"db": _list(_db(col[:, i])), "phase_deg": _list(np.degrees(np.angle(col[:, i])))}
                                 for i, o in enumerate(outs)}}
    fs = 1.0 / float(np.nanmedian(med))
    over = []
    strokes = []
    for j, s in enumerate(struts):
        big = float(s_big[j]) if np.isfinite(s_big[j]) else None
        inside = None if big is None or s_lim[s] is None else big < s_lim[s]
        strokes.append({"strut": s, "largest_m": big, "t_s": _num(s_at[j]), "frequency_hz": _in_sweep(sw, s_at[j]),
                        "limit_m": s_lim[s], "inside": inside})
        if inside is False:
            over.append(f"{s}: stroke {big * 1e3:.2f} mm at {s_at[j]:.2f} s{_at_f(sw, s_at[j])}, over its "
                        f"{s_lim[s] * 1e3:g} mm")
    pressures = []
    for j, c in enumerate(chambers):
        hi, lo = (float(p_max[j]), float(p_min[j])) if np.isfinite(p_max[j]) else (None, None)
        inside = None if hi is None or p_lo is None or p_hi is None else bool(p_lo < lo and hi < p_hi)
        pressures.append({"chamber": c, "max_pa": hi, "min_pa": lo, "t_s": [_num(p_at[j, 0]), _num(p_at[j, 1])],
                          "inside": inside})
        if inside is False:
            which, v, at = (("max", hi, p_at[j, 0]) if hi >= p_hi else ("min", lo, p_at[j, 1]))
            over.append(f"{c}: pressure {v / 1e3:.1f} kPa abs at {at:.2f} s{_at_f(sw, at)}, beyond limits."
                        f"{which}_pressure {(p_hi if which == 'max' else p_lo) / 1e3:.1f} kPa abs")
    checked = [d["inside"] for d in strokes + pressures if d["inside"] is not None]
    main = key(inp)
    cross = [key(ROCKING[inp])] if inp in ROCKING else []
    peaks = {}
    for e in [main] + cross:
        i = outs.index(e.split("/")[0])
        peaks[e] = {"measured": _peak(f, T[:, i], coh[:, i] >= COHERENCE_MIN),
                    "predicted": None if Tp is None else peak(f, (np.column_stack([Tp @ g, (Tp @ g) @ g])
                                                                  if inp == "dir" else Tp @ g)[:, i])}
    doc = {"run": str(folder.path), "experiment": folder.summary.get("experiment", folder.path.name),
           "kind": ex["kind"], "method": "tone tracking", "sweep": sw, "input": inp, "axes": outs,
           "window_s": [float(win[got[0][0], 1]), float(win[got[-1][0], 2])], "fs_hz": fs,
           "band_hz": sorted([sw["f0_hz"], sw["f1_hz"]]), "frequency_hz": _list(f), "entries": entries,
           "predicted": predicted,
           "envelope": {"frequency_hz": _list(win[:, 0]), "t_s": _list(0.5 * (win[:, 1] + win[:, 2])),
                        "strokes_m": {s: _list(s_env[:, j]) for j, s in enumerate(struts)},
                        "pressure_max_pa": {c: _list(hi_env[:, j]) for j, c in enumerate(chambers)},
                        "pressure_min_pa": {c: _list(lo_env[:, j]) for j, c in enumerate(chambers)}},
           "strokes": strokes, "pressures": pressures, "pressure_limits_pa": [p_lo, p_hi],
           "over_limits": over, "within_limits": bool(checked) and all(checked), "peaks": peaks}
    if why:
        doc["unpredicted"] = why
    return doc


def _demodulated(f: float, parts: list) -> list | None:
    """:func:`rtctl.analysis.transmissibility.demodulate` of each output over a window's rows
    (``parts``: its (t, x, y) pieces, a block's each): [(y_i over x, explained, X), ...]."""
    t = np.concatenate([p[0] for p in parts])
    if len(t) < 2:
        return None
    x, y = np.concatenate([p[1] for p in parts]), np.concatenate([p[2] for p in parts])
    return [demodulate(t, x, y[:, i], f) for i in range(y.shape[1])]


class _quiet:
    """All-NaN slices (a window a strut's failed LVDT left NaN) give NaN, not a warning."""

    def __enter__(self):
        import warnings

        self._w = warnings.catch_warnings()
        self._w.__enter__()
        warnings.simplefilter("ignore", RuntimeWarning)

    def __exit__(self, *a):
        return self._w.__exit__(*a)


def _num(v) -> float | None:
    return float(v) if v is not None and np.isfinite(v) else None


def _in_sweep(sw: dict, t) -> float | None:
    """The sweep's frequency at time ``t`` when it is inside the sweep, else None."""
    if t is None or not np.isfinite(t) or not sw["start_s"] <= t <= sw["start_s"] + sw["duration_s"]:
        return None
    return float(sweep_frequency(sw, t))


def _at_f(sw: dict, t) -> str:
    f = _in_sweep(sw, t)
    return f" ({f:.1f} Hz)" if f is not None else " (outside the sweep)"


def _sweep_block(d: dict) -> dict:
    """The summary.json block of a sweep: the swept entry's and the rocking's peaks, each strut's
    largest stroke and each chamber's pressure range against the limits."""
    return {"kind": d["kind"], "method": d["method"], "window_s": d["window_s"], "band_hz": d["band_hz"],
            "input": d["input"], "peaks": d["peaks"],
            "strokes_m": {s["strut"]: s["largest_m"] for s in d["strokes"]},
            "pressures_pa": {p["chamber"]: [p["min_pa"], p["max_pa"]] for p in d["pressures"]},
            "within_limits": d["within_limits"], "over_limits": d["over_limits"]}


def format_sweep(doc: dict) -> str:
    """The table of a sweep: frequency, the swept entry in dB (measured, predicted), the rocking
    coupling, the largest stroke and the pressure range so far; then each limit's verdict."""
    inp, sw = doc["input"], doc["sweep"]
    main = f"{inp}/{inp}"
    cross = f"{ROCKING[inp]}/{inp}" if inp in ROCKING else None
    f = _arr(doc["frequency_hz"])
    env = doc["envelope"]
    fe = _arr(env["frequency_hz"])
    smax = np.array([_arr(v) for v in env["strokes_m"].values()]).reshape(-1, len(fe))
    names = list(env["strokes_m"])
    hi = np.array([_arr(v) for v in env["pressure_max_pa"].values()]).reshape(-1, len(fe))
    lo = np.array([_arr(v) for v in env["pressure_min_pa"].values()]).reshape(-1, len(fe))
    lines = [f"{doc.get('label', doc['run'])}: {doc['kind']} along {inp} "
             f"({', '.join(f'{v:g}' for v in sw['direction'])}), {sw['f0_hz']:g} -> {sw['f1_hz']:g} Hz "
             f"{'log' if sw['log'] else 'linear'} over {sw['duration_s']:.1f} s from {sw['start_s']:g} s; "
             f"tone tracking in {len(f)} windows of whole cycles ({doc['window_s'][0]:.1f} .. {doc['window_s'][1]:.1f} s)",
             f"{'f [Hz]':>8} {main + ' dB':>10} {'predicted':>10}" + (f" {cross + ' dB rad/m':>16}" if cross else "") +
             f" {'stroke so far':>20} {'pressure so far [kPa abs]':>27}"]
    pred = doc.get("predicted")
    for r in _rows_to_show(f, 12):
        upto = fe <= f[r] + 1e-9
        with _quiet():
            s_so = np.nanmax(smax[:, upto], axis=1) if smax.size else np.array([])
            h_so = np.nanmax(hi[:, upto]) if hi.size else np.nan
            l_so = np.nanmin(lo[:, upto]) if lo.size else np.nan
        so = (f"{np.nanmax(s_so) * 1e3:8.2f} mm ({names[int(np.nanargmax(s_so))]})"
              if s_so.size and np.any(np.isfinite(s_so)) else "-")
        row = f"{f[r]:8.2f} {_fmt_db(doc['entries'][main]['db'][r]):>10} " \
              f"{_fmt_db(pred['entries'][main]['db'][r]) if pred else '-':>10}"
        if cross:
            row += f" {_fmt_db(doc['entries'][cross]['db'][r]):>16}"
        row += f" {so:>20} {l_so / 1e3:12.1f} .. {h_so / 1e3:7.1f}" if np.isfinite(h_so) else f" {so:>20} {'-':>27}"
        lines.append(row)
    for key, p in doc["peaks"].items():
        lines.append(f"peak {key}: measured {_fmt_peak(p['measured']).strip()}, predicted {_fmt_peak(p['predicted']).strip()}")
    lines += _limit_lines(doc)
    if doc.get("unpredicted"):
        lines.append(f"predicted: - ({doc['unpredicted']})")
    return "\n".join(lines)


def _fmt_db(v) -> str:
    return "-" if v is None else f"{v:+.2f}"


def _limit_lines(doc: dict) -> list[str]:
    out = []
    st = [s for s in doc["strokes"] if s["largest_m"] is not None]
    if st:
        big = max(st, key=lambda s: s["largest_m"] / (s["limit_m"] or math.inf) if s["limit_m"] else s["largest_m"])
        lim = f" of its {big['limit_m'] * 1e3:g} mm" if big["limit_m"] else " (no limit in the rig)"
        out.append(f"strokes: largest {big['largest_m'] * 1e3:.2f} mm ({big['strut']}{lim}, at {big['t_s']:.2f} s"
                   f"{_at_f(doc['sweep'], big['t_s'])}) over the run")
    ps = [p for p in doc["pressures"] if p["max_pa"] is not None]
    if ps:
        hi, lo = max(ps, key=lambda p: p["max_pa"]), min(ps, key=lambda p: p["min_pa"])
        lim = doc["pressure_limits_pa"]
        out.append(f"pressures: {lo['min_pa'] / 1e3:.1f} kPa abs ({lo['chamber']}) .. {hi['max_pa'] / 1e3:.1f} kPa abs "
                   f"({hi['chamber']})" + (f", limits {lim[0] / 1e3:.1f} .. {lim[1] / 1e3:.1f} kPa abs"
                                           if None not in lim else ""))
    if doc["over_limits"]:
        out += [f"OVER A LIMIT: {line}" for line in doc["over_limits"]]
    elif doc["within_limits"]:
        out.append("every stroke and pressure inside its limits for the whole run")
    return out


def plot_sweep(docs: Sequence[dict], out: str | Path) -> Path:
    """:func:`figure_sweep` of the documents as a PNG file ``out``."""
    return _save(figure_sweep(docs), out)


def figure_sweep(docs: Sequence[dict]):
    """Three panels over log frequency: the swept entry's magnitude (measured solid, predicted
    dashed, the rocking coupling thin), each strut's stroke envelope with its limit, each
    chamber's pressure envelope with the limits. ``fig.axes``: [magnitude, strokes, pressures]."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.ticker import FuncFormatter

    fig, (am, ast, ap) = plt.subplots(3, 1, figsize=(10, 11), sharex=True,
                                      gridspec_kw={"height_ratios": [1.3, 1, 1]})
    for k, d in enumerate(docs):
        color, inp = f"C{k}", d["input"]
        name = d.get("label") or d.get("experiment") or Path(d["run"]).name
        f = _arr(d["frequency_hz"])
        main = f"{inp}/{inp}"
        am.semilogx(f, _arr(d["entries"][main]["db"]), color=color, lw=1.2, label=f"{name}: payload {main}")
        if d.get("predicted"):
            am.semilogx(f, _arr(d["predicted"]["entries"][main]["db"]), color=color, ls="--", lw=1.0,
                        label=f"{name}: predicted")
        if inp in ROCKING:
            cross = f"{ROCKING[inp]}/{inp}"
            am.semilogx(f, _arr(d["entries"][cross]["db"]), color=color, lw=0.6, alpha=0.6,
                        label=f"{name}: payload {cross} (rad/m)")
        fe = _arr(d["envelope"]["frequency_hz"])
        for j, (s, v) in enumerate(d["envelope"]["strokes_m"].items()):
            ast.semilogx(fe, _arr(v) * 1e3, color=color, lw=0.8, alpha=0.5 + 0.5 * (j == 0),
                         label=f"{name}: every strut's |stroke|" if j == 0 else None)
        lims = {s["limit_m"] for s in d["strokes"] if s["limit_m"]}
        for lim in lims:
            ast.axhline(lim * 1e3, color="r", lw=1.0, ls=":", label=f"stroke limit {lim * 1e3:g} mm")
        for j, c in enumerate(d["envelope"]["pressure_max_pa"]):
            ap.semilogx(fe, _arr(d["envelope"]["pressure_max_pa"][c]) / 1e3, color=color, lw=0.7, alpha=0.6,
                        label=f"{name}: every chamber's pressure range" if j == 0 else None)
            ap.semilogx(fe, _arr(d["envelope"]["pressure_min_pa"][c]) / 1e3, color=color, lw=0.7, alpha=0.6)
        for v in d["pressure_limits_pa"]:
            if v is not None:
                ap.axhline(v / 1e3, color="r", lw=1.0, ls=":")
    hz = FuncFormatter(lambda v, _: f"{v:g}")
    for a, label in ((am, "payload over base, dB"), (ast, "stroke envelope, mm"), (ap, "pressure envelope, kPa abs")):
        a.grid(True, which="both", lw=0.3)
        a.set_ylabel(label)
        a.legend(fontsize=8, loc="best")
        a.xaxis.set_major_formatter(hz)
        a.xaxis.set_minor_formatter(hz)
        a.tick_params(which="minor", labelsize=7)
    ap.set_xlabel("frequency along the sweep, Hz")
    ast.set_ylim(bottom=0.0)
    fig.suptitle("rtctl transmissibility: a platform's sine sweep (tone tracking), strokes and pressures", fontsize=12)
    fig.tight_layout()
    return fig

"""The stop's analysis kept up to date while a run goes, in the recorder's writer process.

A run's summary used to read the whole run back at the stop: about 17 s per hour of run at
1 kHz, so that a service that ran for days outlived systemd's stop timeout. :class:`LiveRun`
is the recorder's observer (``rtctl.runtime.record.Recorder``, ``observer=``): the writer
process hands it every block of rows as it passes (full-rate, whether the file keeps every
row or a decimated record), and at the close it returns what the stop needs, at a cost that
does not grow with the run:

- ``chambers``: summary.json's tracking metrics (``rtctl.analysis.metrics``). A setpoint
  segment is kept while it lasts and measured by ``segment_metrics`` itself when the first
  row after it comes (the same numbers as the read-back); the whole run's figures are sums.
  A segment too long to keep (more than ``keep_bytes`` over the chambers), and the cascade's
  one segment once it is, are measured as they pass (:class:`_Streamed`): RMS, IAE and
  steady-state error (from the mean error of time bins, the last partly counted); their
  overshoot and settling are not (``note`` says so);
- ``plot``: what ``rtctl.analysis.report.plot_runs`` draws (``plot_data``), each line's
  min/max envelope in buckets of equal rows, doubled in size as the run grows;
- ``transmissibility``: the isolation block (``rtctl.analysis.transmissibility``): the rows
  are kept for up to ``tf_keep_rows`` (35 min at 1 kHz) and estimated as the read-back
  does; past that, the H1 spectra and the tones' fits are summed as the rows pass
  (``rtctl.analysis.spectra``), on the grid, segments and windows of the read-back;
- ``transmissibility6``: on a platform shaken on six axes at once, the 6x6 cross-spectral
  sums of ``rtctl.analysis.transmissibility6`` (:class:`Platform6Feed`), from which the stop
  makes summary.json's block as ``platform_summary_block`` makes it from the file.

Where the incremental result is the read-back's and where it is not (``tests/test_live.py``):
kept segments and kept transmissibility rows give the same numbers (the H1 and band RMS in
numpy instead of scipy: equal to 1e-12); the whole run's sums differ in the order of
addition (1e-12); a median of time steps past ``dt_keep`` values comes from a histogram (the
mean of the median's bin, 1e-4 of a period); a streamed segment's steady-state error counts
the bin the tail starts in by its time share; a streamed H1 uses the time step measured
over its first ``tf_keep_rows`` rows, so that on a clock that jitters its grid can end a
segment apart from the read-back's.

Not real-time: the writer process, off the loop. numpy only (no scipy).
"""

from __future__ import annotations

import json
import math
from functools import partial
from pathlib import Path
from typing import Sequence

import numpy as np

from rtctl.analysis import spectra
from rtctl.analysis.metrics import cascade_bounds, chamber_figures, segment_metrics
from rtctl.analysis.report import PLOT_POINTS, plot_channel
from rtctl.analysis.transmissibility import (SETTLE_S, Gridded, NotEstimated, _with_settings, _predicted_peak,
                                             accel_over_payload, block_of, estimate_arrays, payload_signal, window_rule)
from rtctl.errors import ConfigError
from rtctl.runtime.record import STATE_CODES, controlled, ending

__all__ = ["LiveRun", "TransmissibilityFeed", "Platform6Feed", "platform6_documents", "six_axis"]

KEEP_BYTES = 64e6             # the setpoint segments kept at once, all chambers
TF_KEEP_ROWS = 1 << 21        # rows the transmissibility keeps before it sums as they pass
DT_KEEP = 1 << 20             # time steps kept for an exact median
BINS = 1 << 14                # time bins of a streamed segment's errors


class LiveRun:
    """The recorder's observer for ``rtctl run`` (see the module docstring).

    Parameters
    ----------
    columns : the recorded columns, in order (``Recorder.columns``)
    bounds : per chamber its profile's segments (start s, end s, kind, start Pa), or None for
        the cascade's setpoints; {} for no tracking metrics (an open-loop run)
    preview_s : per chamber the setpoint preview of its profile (``chamber_metrics``)
    period_s : the loop period
    transmissibility : estimate the isolation block (a run on the strut)
    excitation : the experiment's ``excitation`` as resolved (``resolved.json``), or None
    cascade : the run's ``cascade.json`` parameters (the predicted peak), or None
    geophone : the rig's ``payload_velocity`` as resolved (its own response divided out), or None
    platform6 : a platform run shaken on six axes at once (:func:`six_axis`): its run's
        ``duration_s`` ({"duration_s": s or None}), for summary.json's ``transmissibility6``
        (:class:`Platform6Feed`, the excitation as ``excitation``); None otherwise
    """

    def __init__(self, columns: Sequence[str], *, bounds: dict, preview_s: dict, period_s: float,
                 transmissibility: bool = False, excitation: dict | None = None, cascade: dict | None = None,
                 geophone: dict | None = None, platform6: dict | None = None,
                 keep_bytes: float = KEEP_BYTES, tf_keep_rows: int = TF_KEEP_ROWS, dt_keep: int = DT_KEEP) -> None:
        idx = {c: i for i, c in enumerate(columns)}
        self.metrics = _Metrics(idx, bounds, preview_s, period_s, keep_bytes, dt_keep) if bounds else None
        self.plot = _Plot(columns)
        self.tf = TransmissibilityFeed(idx, excitation, cascade, tf_keep_rows, geophone) if transmissibility else None
        self.parts = _Parts(idx, (excitation, cascade, tf_keep_rows, geophone) if transmissibility else None)
        self.six = None if platform6 is None else Platform6Feed(idx, excitation, platform6.get("duration_s"),
                                                                period_s)

    def feed(self, rows: np.ndarray) -> None:
        """One block of rows (ticks x columns), in order."""
        ctl = controlled(rows[:, 2])
        self.plot.feed(rows, ctl)
        if self.metrics is not None and ctl.any():
            self.metrics.feed(rows[ctl])
        if self.tf is not None:
            self.tf.feed(rows, ctl)
        if self.six is not None:
            self.six.feed(rows, ctl)
        self.parts.feed(rows, ctl)

    def note(self, text: str) -> None:
        """A change record (``Recorder.note``, JSON): an accepted change begins a new part."""
        self.parts.note(json.loads(text))

    def finish(self) -> dict:
        """{"chambers": summary.json's, "plot": ``plot_data``'s dict, "transmissibility":
        {"block": the isolation block's measured part} or {"error": why not}, or None},
        "transmissibility6": :meth:`Platform6Feed.finish`'s (None: not a six-axis platform run)."""
        return {"chambers": self.metrics.finish() if self.metrics is not None else {},
                "plot": self.plot.finish(),
                "transmissibility": self.tf.finish() if self.tf is not None else None,
                "by_change": self.parts.finish(),
                "transmissibility6": self.six.finish() if self.six is not None else None}


# --------------------------------------------------------------------------- helpers
class _Buckets:
    """Rows gathered into at most ``capacity`` buckets of ``size`` rows each (the last one
    filling), ``size`` doubled by merging neighbours whenever all are full: per bucket its
    first and last time, its row count, and per value column a min, max or sum."""

    _OPS = {"min": (np.fmin,), "max": (np.fmax,), "sum": (np.add,)}

    def __init__(self, capacity: int, ops: Sequence[str]) -> None:
        self.cap, self.size, self.nb, self.fill = int(capacity), 1, 0, 0
        self.groups: list[tuple] = []           # (ufunc, first column, last + 1): runs of one op
        for j, o in enumerate(ops):
            f = self._OPS[o][0]
            if self.groups and self.groups[-1][0] is f:
                self.groups[-1] = (f, self.groups[-1][1], j + 1)
            else:
                self.groups.append((f, j, j + 1))
        self.acc = np.empty((self.cap, len(ops)))
        self.t_first = np.empty(self.cap)
        self.t_last = np.empty(self.cap)
        self.count = np.zeros(self.cap, np.int64)

    def _reduce(self, v: np.ndarray, starts: np.ndarray) -> np.ndarray:
        return np.concatenate([f.reduceat(v[:, a:b], starts, axis=0) for f, a, b in self.groups], axis=1)

    def _combine(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        return np.concatenate([f(x[:, a:b], y[:, a:b]) for f, a, b in self.groups], axis=1)

    def push(self, t: np.ndarray, v: np.ndarray) -> None:
        n, i = len(t), 0
        if not n:
            return
        if self.nb and self.fill < self.size:                  # top up the open bucket
            k = min(self.size - self.fill, n)
            b = self.nb - 1
            self.acc[b: b + 1] = self._combine(self.acc[b: b + 1], self._reduce(v[:k], np.array([0])))
            self.t_last[b], self.count[b] = t[k - 1], self.count[b] + k
            self.fill += k
            i = k
        while i < n:
            if self.nb == self.cap:
                self._merge()
            m = min(self.cap - self.nb, -(-(n - i) // self.size))
            starts = np.arange(m) * self.size
            end = min(n, i + m * self.size)
            b = slice(self.nb, self.nb + m)
            self.acc[b] = self._reduce(v[i:end], starts)
            self.t_first[b] = t[i + starts]
            self.t_last[b] = t[np.minimum(i + starts + self.size, end) - 1]
            self.count[b] = np.minimum(starts + self.size, end - i) - starts
            self.nb += m
            self.fill = int(self.count[self.nb - 1])
            i = end

    def _merge(self) -> None:
        """Neighbours into one (all buckets are full here): half as many, twice the size."""
        h = self.cap // 2
        self.acc[:h] = self._combine(self.acc[0:self.cap:2], self.acc[1:self.cap:2])
        self.t_first[:h] = self.t_first[0:self.cap:2]
        self.t_last[:h] = self.t_last[1:self.cap:2]
        self.count[:h] = self.count[0:self.cap:2] + self.count[1:self.cap:2]
        self.nb, self.size = h, self.size * 2
        self.fill = self.size


class _Median:
    """The median of values pushed: exact (``np.median``) up to ``keep`` of them, then from a
    histogram over 0 .. 4x the median so far (the mean of the values in the median's bin)."""

    def __init__(self, keep: int) -> None:
        self.keep, self.kept, self.n = keep, [], 0
        self.hist = None

    def push(self, v: np.ndarray) -> None:
        if not len(v):
            return
        self.n += len(v)
        if self.hist is None:
            self.kept.append(v.copy())
            if self.n > self.keep:
                values = np.concatenate(self.kept)
                self.kept = []
                top = 4.0 * float(np.median(values)) or 1.0
                self.edges = np.linspace(0.0, top, (1 << 16) + 1)   # 2^16 bins, and one each side
                self.hist = [np.zeros((1 << 16) + 2, np.int64), np.zeros((1 << 16) + 2)]
                self.n -= len(values)
                self.push(values)
            return
        j = np.searchsorted(self.edges, v, side="right")       # 0: below, len(edges): above
        self.hist[0] += np.bincount(j, minlength=len(self.hist[0]))[: len(self.hist[0])]
        self.hist[1] += np.bincount(j, weights=v, minlength=len(self.hist[1]))[: len(self.hist[1])]

    def median(self) -> float:
        if self.hist is None:
            return float(np.median(np.concatenate(self.kept))) if self.kept else 0.0
        counts, sums = self.hist
        c = np.cumsum(counts)
        lo, hi = np.searchsorted(c, (self.n - 1) // 2, side="right"), np.searchsorted(c, self.n // 2, side="right")
        return 0.5 * (sums[lo] / counts[lo] + sums[hi] / counts[hi])


# --------------------------------------------------------------------------- metrics
class _Metrics:
    """summary.json's ``chambers`` (``rtctl.analysis.metrics.run_metrics``) as the rows pass."""

    def __init__(self, idx: dict, bounds: dict, preview_s: dict, period_s: float, keep_bytes: float,
                 dt_keep: int) -> None:
        self.names = list(bounds)
        self.cols = [(idx[f"{n}.setpoint_pa"], idx[f"{n}.pressure_pa"]) for n in self.names]
        keep_rows = max(1, int(keep_bytes / (24 * len(self.names))))
        self.segments = [_Segments(bounds[n], preview_s[n], keep_rows, dt_keep) for n in self.names]
        self.whole = np.zeros((len(self.names), 3))            # per chamber: finite rows, sum e^2, sum |e|
        self.peak = np.full(len(self.names), np.nan)
        self.dt = _Median(dt_keep)
        self.rows, self.t_last = 0, None

    def feed(self, rows: np.ndarray) -> None:
        t = rows[:, 0]
        self.dt.push(np.diff(t if self.t_last is None else np.concatenate([[self.t_last], t])))
        for i, (isp, ip) in enumerate(self.cols):
            sp, p = rows[:, isp], rows[:, ip]
            fin = np.isfinite(p)
            e = (sp - p)[fin]
            self.whole[i] += (len(e), float(np.sum(e * e)), float(np.sum(np.abs(e))))
            if fin.any():
                self.peak[i] = np.fmax(self.peak[i], np.max(p[fin]))
            self.segments[i].push(t, sp, p)
        self.rows += len(t)
        self.t_last = float(t[-1])

    def finish(self) -> dict:
        if self.rows <= 1:
            return {}
        dt = self.dt.median()
        out = {}
        for i, n in enumerate(self.names):
            count, e2, ae = self.whole[i]
            out[n] = chamber_figures(self.segments[i].finish(self.t_last),
                                     float(np.sqrt(e2 / count)) if count else None,
                                     float(ae * dt) if count else None,
                                     float(self.peak[i]) if np.isfinite(self.peak[i]) else None)
        return out


class _Segments:
    """One chamber's setpoint segments as the rows come: each kept until a row after its end
    (then ``segment_metrics`` of it), or streamed past ``keep_rows``."""

    def __init__(self, bounds: list | None, preview_s: float, keep_rows: int, dt_keep: int) -> None:
        self.bounds, self.preview_s, self.keep_rows, self.dt_keep = bounds, preview_s, keep_rows, dt_keep
        self.done: dict[int, dict] = {}
        self.kept: dict[int, list] = {}
        self.rows_kept: dict[int, int] = {}
        self.streamed: dict[int, _Streamed] = {}
        self.j = 0                                              # the first segment not measured yet

    def _preview(self, j: int, last: bool) -> float:
        return 0.0 if last or j == len(self.bounds) - 1 else self.preview_s

    def push(self, t: np.ndarray, sp: np.ndarray, p: np.ndarray) -> None:
        if self.bounds is None:
            self.bounds = cascade_bounds(float(sp[0]))
        j = self.j
        while j < len(self.bounds) and self.bounds[j][0] <= t[-1]:
            t0, t1 = self.bounds[j][:2]
            i0, i1 = np.searchsorted(t, (t0, t1))
            if i1 > i0:
                self._add(j, t[i0:i1], sp[i0:i1], p[i0:i1])
            j += 1
        while self.j < len(self.bounds) and self.bounds[self.j][1] < t[-1]:   # a row after its end: measured
            self.done[self.j] = self._measure(self.j, self.bounds[self.j][1], last=False)
            self.j += 1

    def _add(self, j: int, t, sp, p) -> None:
        if j in self.streamed:
            self.streamed[j].push(t, sp, p)
            return
        parts = self.kept.setdefault(j, [])
        parts.append((t.copy(), sp.copy(), p.copy()))
        self.rows_kept[j] = self.rows_kept.get(j, 0) + len(t)
        if self.rows_kept[j] > self.keep_rows:                  # too long to keep: measured as it passes
            t0, t1, kind, start = self.bounds[j]
            s = self.streamed[j] = _Streamed(t0, t1, kind, self.dt_keep)
            for part in self.kept.pop(j):
                s.push(*part)

    def _measure(self, j: int, t1: float, last: bool) -> dict:
        t0, _, kind, start = self.bounds[j]
        preview = self._preview(j, last)
        if j in self.streamed:
            return self.streamed.pop(j).result(t1, preview, cut=last and t1 < self.bounds[j][1])
        parts = self.kept.pop(j, [])
        t, sp, p = (np.concatenate([x[k] for x in parts]) if parts else np.empty(0) for k in range(3))
        return segment_metrics(t, sp, p, t0, t1, kind, start, preview_s=preview)

    def finish(self, end_s: float) -> list[dict]:
        """Every segment begun before the run's last row ``end_s``, as ``chamber_metrics`` lists them."""
        segs = []
        for j, (t0, t1, kind, start) in enumerate(self.bounds or ()):
            if t0 >= end_s:
                break
            if j not in self.done:
                last = j == len(self.bounds) - 1 or t1 >= end_s
                self.done[j] = self._measure(j, min(t1, end_s), last)
            segs.append(self.done[j])
        return segs


class _Streamed:
    """``segment_metrics`` of a segment too long to keep, as its rows pass: RMS and IAE from
    sums, the steady-state error from time bins of the errors. The last row is held back: a
    segment the run's end cuts short does not count its last row (as ``segment_metrics``)."""

    def __init__(self, t0: float, t1: float, kind: str, dt_keep: int) -> None:
        self.t0, self.t1, self.kind = t0, t1, kind
        self.n, self.e2, self.ae = 0, 0.0, 0.0
        self.dt = _Median(dt_keep)
        self.bins = _Buckets(BINS, ("sum",))
        self.t_prev = None                  # the last finite row's time
        self.held = None                    # the row held back

    def push(self, t, sp, p) -> None:
        if self.held is not None:
            t, sp, p = (np.concatenate([[h], x]) for h, x in zip(self.held, (t, sp, p)))
        self.held = (t[-1], sp[-1], p[-1])
        self._count(t[:-1], sp[:-1], p[:-1])

    def _count(self, t, sp, p) -> None:
        m = np.isfinite(p)
        ts, e = t[m], (sp - p)[m]
        if not len(ts):
            return
        self.dt.push(np.diff(ts if self.t_prev is None else np.concatenate([[self.t_prev], ts])))
        self.t_prev = float(ts[-1])
        self.n += len(e)
        self.e2 += float(np.sum(e * e))
        self.ae += float(np.sum(np.abs(e)))
        self.bins.push(ts, e[:, None])

    def result(self, t1: float, preview_s: float, cut: bool) -> dict:
        if self.held is not None and not cut:
            self._count(*(np.array([h]) for h in self.held))
        out = {"kind": self.kind, "t0_s": float(self.t0), "t1_s": float(t1), "overshoot_pct": None,
               "settling_time_s": None, "steady_state_error_pa": None, "rms_error_pa": None, "iae_pa_s": None}
        if self.n < 2:
            return out
        dt = self.dt.median()
        out["rms_error_pa"] = math.sqrt(self.e2 / self.n)
        out["iae_pa_s"] = self.ae * dt
        b = self.bins
        tf, tl = b.t_first[:b.nb], b.t_last[:b.nb]
        own_end = max(t1 - preview_s, self.t0 + 0.5 * (t1 - self.t0))      # before the next step's preview
        # the last row before it: a bin's last row, or one step before it inside the bin it cuts
        before = tl < own_end
        cut = (tf < own_end) & ~before
        first = tf[0]
        last = own_end - dt if cut.any() else tl[before].max() if before.any() else first
        out["steady_state_error_pa"] = _bin_mean(tf, tl, b.acc[:b.nb, 0], b.count[:b.nb],
                                                 first + 0.8 * (last - first), own_end)
        if self.kind in ("step", "ramp"):
            out["note"] = "streamed (too long to keep in memory): overshoot and settling not measured"
        return out


def _bin_mean(t_first, t_last, sums, counts, a: float, b: float) -> float | None:
    """The mean of the values in time bins over [a, b): each bin counted by the share of its
    time span inside (rows evenly spread within a bin)."""
    span = np.maximum(t_last - t_first, 1e-300)
    share = np.clip((np.minimum(t_last, b) - np.maximum(t_first, a)) / span, 0.0, 1.0)
    share[(t_first >= a) & (t_last < b)] = 1.0
    share[(t_last < a) | (t_first >= b)] = 0.0
    n = float(np.sum(share * counts))
    return float(np.sum(share * sums) / n) if n > 0 else None


# --------------------------------------------------------------------------- the plot
class _Plot:
    """``plot_data`` of the run as the rows pass: each drawn channel's min/max in buckets."""

    def __init__(self, columns: Sequence[str]) -> None:
        self.cols = [c for c in columns if plot_channel(c) and c not in ("t_s", "state")]
        self.idx = [list(columns).index(c) for c in self.cols]
        self.chambers = [c[: -len(".pressure_pa")] for c in self.cols if c.endswith(".pressure_pa")]
        self.zoom_idx = [(self.cols.index(f"{c}.pressure_pa"), self.cols.index(f"{c}.setpoint_pa"))
                         for c in self.chambers]
        k = len(self.cols)
        self.buckets = _Buckets(PLOT_POINTS, ["min"] * k + ["max"] * k)
        self.finite = np.zeros(k, bool)
        self.zoom = np.full((len(self.chambers), 2), np.nan)
        self.vent = None
        self.t_end = None

    def feed(self, rows: np.ndarray, ctl: np.ndarray) -> None:
        v = rows[:, self.idx]
        t = rows[:, 0]
        if self.cols:
            self.buckets.push(t, np.hstack([v, v]))
        self.finite |= np.isfinite(v).any(axis=0)
        if ctl.any():
            c = v[ctl]
            for i, (ip, isp) in enumerate(self.zoom_idx):
                both = c[:, [ip, isp]]
                self.zoom[i] = (np.fmin(self.zoom[i, 0], np.fmin.reduce(both, axis=None)),
                                np.fmax(self.zoom[i, 1], np.fmax.reduce(both, axis=None)))
        if self.vent is None:
            e = np.nonzero(ending(rows[:, 2]))[0]
            if len(e):
                self.vent = float(t[e[0]])
        self.t_end = float(t[-1])

    def finish(self) -> dict:
        """``plot_data``'s dict: with no more rows than ``PLOT_POINTS``, the rows as they are
        (as ``envelope``); else each bucket's min and max at its first time, in at most
        ``PLOT_POINTS / 2`` buckets."""
        b, k = self.buckets, len(self.cols)
        n = b.nb
        acc, tf = b.acc[:n], b.t_first[:n]
        if b.size == 1:
            lines = {c: (tf.copy(), acc[:, j].copy()) for j, c in enumerate(self.cols)}
        else:
            if n % 2:                            # neighbours into one: at most PLOT_POINTS / 2 buckets
                acc, tf = np.vstack([acc, acc[-1:]]), np.append(tf, tf[-1])
            lo = np.fmin(acc[0::2, :k], acc[1::2, :k])
            hi = np.fmax(acc[0::2, k:], acc[1::2, k:])
            t2 = np.repeat(tf[0::2], 2)
            lines = {c: (t2, np.column_stack([lo[:, j], hi[:, j]]).ravel()) for j, c in enumerate(self.cols)}
        zoom = {c: None if not np.isfinite(self.zoom[i]).all() else (float(self.zoom[i, 0]), float(self.zoom[i, 1]))
                for i, c in enumerate(self.chambers)}
        return {"chambers": self.chambers, "lines": lines, "finite": dict(zip(self.cols, map(bool, self.finite))),
                "zoom": zoom, "vent": None if self.vent is None else (self.vent, self.t_end),
                "bucket_rows": 2 * b.size if b.size > 1 else 1}


# --------------------------------------------------------------------------- the parts of a tuned run
class _Parts:
    """summary.json's ``by_change``: the run split at each accepted change of settings
    (``rtctl set``), per part each chamber's tracking error (RMS, largest) and, on the strut,
    the isolation block. A part runs from the end of its change's ramp and the strut's
    settling (``SETTLE_S``) to the next change. The rows are routed a block late, so that a
    change's record, which reaches the writer at the latest with the block after its tick,
    always splits them at its own tick."""

    def __init__(self, idx: dict, tf_args: tuple | None) -> None:
        self.idx, self.tf_args = idx, tf_args          # (excitation, cascade, keep rows, geophone): on the strut
        self.chambers = [c[:-len(".pressure_pa")] for c in idx if c.endswith(".pressure_pa")]
        self.parts: list[dict] = []
        self.held: tuple | None = None

    def _part(self, start: float, label: str, settings: dict, tick) -> dict:
        return {"label": label, "from_s": start, "to_s": math.inf, "tick": tick, "settings": settings,
                "sums": {n: [0, 0.0, 0.0] for n in self.chambers},      # rows, sum of e^2, max |e|
                "tf": self._tf(settings) if self.tf_args is not None else None}

    def _tf(self, settings: dict) -> "TransmissibilityFeed":
        ex, cascade, keep, geophone = self.tf_args
        return TransmissibilityFeed(self.idx, ex, _with_settings(cascade, settings), keep, geophone)

    def note(self, rec: dict) -> None:
        if not rec.get("accepted") or rec.get("dry_run"):
            return
        if not self.parts:
            self.parts.append(self._part(-math.inf, "as started", {}, 0))
        t = float(rec["t_s"])
        self.parts[-1]["to_s"] = t
        label = ", ".join(f"{k}={v.get('new')}" for k, v in (rec.get("changes") or {}).items())
        self.parts.append(self._part(t + float(rec.get("ramp_s") or 0.0) + SETTLE_S, label,
                                     rec.get("in_force") or {}, rec.get("tick")))

    def feed(self, rows: np.ndarray, ctl: np.ndarray) -> None:
        held, self.held = self.held, (rows, ctl)
        if held is not None:
            self._route(*held)

    def _route(self, rows: np.ndarray, ctl: np.ndarray) -> None:
        if not self.parts:
            self.parts.append(self._part(-math.inf, "as started", {}, 0))
        t = rows[:, 0]
        for p in self.parts:
            if p["to_s"] <= t[0] or p["from_s"] > t[-1]:
                continue
            sel = (t >= p["from_s"]) & (t < p["to_s"])
            if not sel.any():
                continue
            mine = ctl & sel
            for n, acc in p["sums"].items():
                e = rows[mine, self.idx[f"{n}.pressure_pa"]] - rows[mine, self.idx[f"{n}.setpoint_pa"]]
                e = e[np.isfinite(e)]
                if len(e):
                    acc[0] += len(e)
                    acc[1] += float(np.dot(e, e))
                    acc[2] = max(acc[2], float(np.abs(e).max()))
            if p["tf"] is not None:
                p["tf"].feed(rows[sel], ctl[sel])

    def finish(self) -> list[dict]:
        """[] for a run without an accepted change; else one dict a part."""
        if self.held is not None:
            self._route(*self.held)
            self.held = None
        if len(self.parts) < 2:
            return []
        out = []
        for p in self.parts:
            out.append({"label": p["label"], "from_s": None if p["from_s"] == -math.inf else p["from_s"],
                        "to_s": None if p["to_s"] == math.inf else p["to_s"], "tick": p["tick"],
                        "settings": p["settings"],
                        "chambers": {n: {"rows": a[0], "rms_error_pa": math.sqrt(a[1] / a[0]) if a[0] else None,
                                         "max_abs_error_pa": a[2] if a[0] else None}
                                     for n, a in p["sums"].items()},
                        "isolation": p["tf"].finish() if p["tf"] is not None else None})
        return out


# --------------------------------------------------------------------------- the transmissibility
class TransmissibilityFeed:
    """The isolation block's measured part as the rows pass: the controlled rows with finite
    base and payload readings kept up to ``keep_rows`` (then ``estimate_arrays``, as the
    read-back), past that summed on the read-back's grid (:class:`Gridded`)."""

    def __init__(self, idx: dict, ex: dict | None, cascade: dict | None, keep_rows: int,
                 geophone: dict | None = None) -> None:
        self.ex, self.cascade, self.keep_rows, self.geophone = ex, cascade, keep_rows, geophone
        try:
            self.y_name = payload_signal(idx)
            self.error = None
            self.ix, self.iy = idx["base_accel_m_s2"], idx[self.y_name]
        except NotEstimated as exc:
            self.error = str(exc)
        self.kept: list = []
        self.n = 0
        self.t_first = self.dt = None
        self.retry_at = -math.inf               # when to try _stream again (an H1 waiting for its segments)
        self.grid: Gridded | None = None

    def feed(self, rows: np.ndarray, ctl: np.ndarray) -> None:
        if self.error is not None:
            return
        x, y = rows[:, self.ix], rows[:, self.iy]
        keep = ctl & np.isfinite(x) & np.isfinite(y)
        if not keep.any():
            return
        t, x, y = rows[keep, 0], x[keep], y[keep]
        if self.grid is not None:
            self.grid.push(t, x, y)
            return
        if self.t_first is None:
            self.t_first = float(t[0])
        self.kept.append((t, x, y))
        self.n += len(t)
        if self.n > self.keep_rows and t[-1] >= self.retry_at:
            self._stream()

    def _stream(self) -> None:
        """Past ``keep_rows``: from here on, summed on the grid. An H1 estimate waits until its
        segments are the read-back's (``segment_length``: 2^15 once the grid has 4.5 times
        that); meanwhile the rows before the window are let go."""
        t, x, y = (np.concatenate([k[j] for k in self.kept]) for j in range(3))
        if self.dt is None:
            self.dt = float(np.median(np.diff(t)))
        start, end, lag = window_rule(self.ex, self.t_first)
        tones = self.ex is not None and self.ex["kind"] in ("sine", "stepped_sine")
        g0 = max(start, self.t_first)
        if not tones and (min(end, t[-1] - lag) - g0) / self.dt < 4.5 * (1 << 15):
            i = max(0, int(np.searchsorted(t, g0)) - 1)
            self.kept, self.n = [(t[i:], x[i:], y[i:])], len(t) - i
            self.retry_at = g0 + 4.5 * (1 << 15) * self.dt + lag
            return
        self.grid = Gridded(self.ex, g0, end, lag, self.dt, tones)
        self.kept = []
        self.grid.push(t, x, y)

    def estimate(self, band_rms: bool = True) -> tuple[dict, tuple | None]:
        """The estimate of the rows so far: ``estimate_arrays``' dict (streamed: without the
        signals) and, with ``band_rms``, the base's and payload's RMS in the band (None for
        tones, or without ``band_rms``). Callable at any time (``rtctl panel`` draws the curve
        as the run goes); raises NotEstimated (or ConfigError) while the rows do not suffice."""
        if self.error is not None:
            raise NotEstimated(self.error)
        if self.grid is not None:
            e, rms = self.grid.estimate(self.y_name, self.geophone)
            return e, rms if band_rms else None
        t, x, y = ((np.concatenate([k[j] for k in self.kept]) if self.kept else np.empty(0)) for j in range(3))
        e = estimate_arrays(t, x, y, self.y_name, self.ex, h1=spectra.h1, t_first=self.t_first, dt=self.dt,
                            geophone=self.geophone)
        rms = None
        if band_rms and e["method"] != "demodulation":
            rms = (spectra.band_rms(e["base"], e["fs_hz"], e["band_hz"]),
                   spectra.band_rms(e["payload"], e["fs_hz"], e["band_hz"],
                                    partial(accel_over_payload, y_name=self.y_name, geophone=self.geophone)))
        return e, rms

    def finish(self) -> dict:
        if self.error is not None:
            return {"error": self.error}
        try:
            e, rms = self.estimate()
        except (NotEstimated, ConfigError) as exc:
            return {"error": getattr(exc, "message", None) or str(exc)}
        return {"block": block_of(e, _predicted_peak(None, e["band_hz"], self.cascade) if self.cascade else None,
                                  rms)}


# --------------------------------------------------------------------------- the platform's 6x6
def six_axis(ex: dict | None) -> bool:
    """Whether an experiment's ``excitation`` (as resolved) shakes the base on all six axes at
    once with uncorrelated random motion: the runs whose 6x6 is estimated."""
    return ex is not None and ex.get("kind") == "random" and ex.get("axis") == "all"


class Platform6Feed:
    """summary.json's ``transmissibility6`` as the rows pass: the 6x6 cross-spectral sums of
    ``rtctl.analysis.transmissibility6`` (:class:`CrossSpectra` on its grid, :func:`document`
    of them), the numbers of ``platform_summary_block`` on the finished file without reading it.

    The read-back chooses its segment from the run's length once it has read it; here the
    length is planned at the start (the excitation's window to the run's ``duration_s``) and
    the sums are kept for every power of two its rule (``segment_samples``) can give from 8 s
    of window up to the plan's: at the end the rule of the length the run had picks one of
    them (a run stopped early, the part before a strut failed). A run that goes ``degraded``
    is split as ``platform_estimates`` splits it: the part before its first degraded row and
    the part from :data:`SETTLE_S` after it, each with its own window and sums.

    Where it is the read-back's and where not (``tests/test_platform_live.py``): the same grid
    points, segments and bins, the sums added in another order (1e-12); the time step is the
    median of the part's first second of rows (of the rows before the window's start when
    longer), the read-back's the whole part's (the same on the sim's clock; on a jittering
    clock the grids part by that difference).

    ``idx``: the recorded columns' indices; ``ex``: the experiment's excitation as resolved;
    ``duration_s``: the run's (None: until the excitation ends, or the longest segment);
    ``period_s``: the loop's."""

    def __init__(self, idx: dict, ex: dict | None, duration_s: float | None, period_s: float) -> None:
        from rtctl.analysis.transmissibility6 import BASE_COLUMNS, PAYLOAD_COLUMNS

        missing = [c for c in BASE_COLUMNS + PAYLOAD_COLUMNS if c not in idx]
        self.error = (f"a platform run's 6x6 needs the recorded columns {BASE_COLUMNS[0]} .. "
                      f"{PAYLOAD_COLUMNS[-1]}; missing: {', '.join(missing)}") if missing else None
        self.cols = [idx[c] for c in BASE_COLUMNS + PAYLOAD_COLUMNS] if not missing else []
        self.ist = idx.get("state", 2)
        self.ex, self.duration_s, self.period_s = ex, duration_s, period_s
        self.parts = [_Part6(ex, -math.inf, duration_s, period_s)]
        self.degraded_s: float | None = None

    def feed(self, rows: np.ndarray, ctl: np.ndarray) -> None:
        if self.error is not None:
            return
        t, v = rows[:, 0], rows[:, self.cols]
        keep = ctl & np.all(np.isfinite(v), axis=1)
        if self.degraded_s is None:
            at = np.flatnonzero(rows[:, self.ist] == STATE_CODES["degraded"])
            if len(at):
                self.degraded_s = t_d = float(t[at[0]])
                before = keep & (t < t_d)
                self.parts[0].push(t[before], v[before])
                self.parts.append(_Part6(self.ex, t_d + SETTLE_S, self.duration_s, self.period_s))
        last = self.parts[-1]
        keep &= t >= last.span0
        if keep.any():
            last.push(t[keep], v[keep])

    def finish(self) -> dict:
        """The sums' estimate of the run so far, as :func:`platform6_documents` takes it:
        {"error": why none} or {"excitation", "degraded_from_s", "parts": [{"name": 'whole',
        'before' or 'degraded', "mimo": the :class:`Mimo` of the segment the read-back's rule
        picks, or "error": why not, and the grid's "window_s", "fs_hz", "band_hz"}]}."""
        if self.error is not None:
            return {"error": self.error}
        names = ["whole"] if self.degraded_s is None else ["before", "degraded"]
        parts = []
        for name, p in zip(names, self.parts):
            m, facts = p.mimo()
            parts.append({"name": name, **facts, **({"error": str(m)} if isinstance(m, Exception) else {"mimo": m})})
        return {"excitation": self.ex, "degraded_from_s": self.degraded_s, "parts": parts}


def platform6_documents(result: dict, *, run: str, experiment: str, cascade: dict | None,
                        predictor, identifier=None) -> tuple[list[dict], list[str]]:
    """``transmissibility6.platform_estimates``' documents and notes of a :meth:`Platform6Feed.finish`
    (the prediction of ``cascade`` by ``predictor``, and the modes identified by ``identifier``
    on the whole run or the part before a strut failed, as there); raises ConfigError (one line)
    when no part can be estimated."""
    from rtctl.analysis.transmissibility6 import INTACT_ONLY, document

    if "error" in result:
        raise ConfigError(run, "", result["error"])
    docs, skipped = [], []
    t_d = result["degraded_from_s"]
    for part in result["parts"]:
        name = part["name"]
        label = None if name == "whole" else f"to {t_d:.1f} s, every strut" if name == "before" else \
            f"degraded from {t_d:.1f} s (estimated from {t_d + SETTLE_S:.1f} s)"
        try:
            if "error" in part:
                raise NotEstimated(part["error"])
            d = document(part["mimo"], run=run, experiment=experiment, ex=result["excitation"],
                         window_s=part["window_s"], fs=part["fs_hz"], band_hz=part["band_hz"], params=cascade,
                         predictor=INTACT_ONLY if name == "degraded" else predictor,
                         identifier=(INTACT_ONLY if identifier is not None else None) if name == "degraded" else identifier)
        except NotEstimated as exc:
            if name == "whole":
                raise ConfigError(run, "", str(exc)) from None
            skipped.append(f"{Path(run).name}: {label}: {exc}")
            continue
        if name != "whole":
            d.update(label=f"{Path(run).name}: {label}", part={"name": name, "degraded_from_s": t_d})
        docs.append(d)
    if not docs:
        raise ConfigError(run, "", "neither part of the run (before and after it went degraded) can be "
                                   "estimated: " + "; ".join(skipped))
    return docs, skipped


class _Part6:
    """One part of a platform run (from ``span0`` s): its rows put on the read-back's grid
    (``transmissibility6._Grid``) and summed by a :class:`CrossSpectra` per candidate segment
    length. Rows are held back until a later one comes (and ``lag`` behind the newest), so that
    the grid never passes where the read-back's ends (``min(end, last - lag)``)."""

    DT_ROWS_S = 1.0             # the part's first second of rows measures its time step

    def __init__(self, ex: dict | None, span0: float, duration_s: float | None, period_s: float) -> None:
        from rtctl.analysis.transmissibility import _band

        self.ex, self.span0, self.duration_s, self.period_s = ex, span0, duration_s, period_s
        self.band = _band(ex, 1.0 / period_s)
        self.first = self.last = None
        self.n = 0
        self.pending_t: list = []
        self.pending_v: list = []
        self.grid = None
        self.sums: dict[int, object] = {}

    def push(self, t: np.ndarray, v: np.ndarray) -> None:
        if not len(t):
            return
        if self.first is None:
            self.first = float(t[0])
            self.start, self.end, self.lag = window_rule(self.ex, self.first if self.span0 == -math.inf
                                                         else max(self.first, self.span0))
            self.g0 = max(self.start, self.first)
        self.last = float(t[-1])
        self.n += len(t)
        self.pending_t.append(t)
        self.pending_v.append(v)
        if self.grid is None:
            tt = np.concatenate(self.pending_t)
            if tt[-1] < max(self.g0, self.first + self.DT_ROWS_S) or len(tt) < 2:
                return
            self._begin(float(np.median(np.diff(tt))))
        self._release(self.last - self.lag, hold=True)

    def _begin(self, dt: float) -> None:
        from rtctl.analysis.transmissibility6 import MAX_SEGMENT, CrossSpectra, _Grid, _bins, segment_samples

        self.dt = dt
        fs = 1.0 / dt
        plan_end = self.end if self.duration_s is None else min(self.end, self.duration_s)
        planned = MAX_SEGMENT if not math.isfinite(plan_end) else \
            segment_samples(max(1, math.ceil((plan_end - self.g0) / dt)), fs)
        least = segment_samples(int(8 * fs), fs)
        p = least
        while p <= max(planned, least):
            try:
                self.sums[p] = CrossSpectra(p, 3 * p // 4, _bins(p, fs, self.band))
            except NotEstimated:            # a segment too short to hold a frequency of the band
                pass
            p *= 2
        self.planned = planned

        def sink(rows: np.ndarray) -> None:
            for w in self.sums.values():
                w.push(rows[:, :6], rows[:, 6:])

        self.grid = _Grid(self.g0, self.end, dt, 12, sink)

    def _release(self, upto: float, hold: bool) -> None:
        """The pending rows before ``upto`` onto the grid (``hold``: always keep the newest)."""
        t, v = np.concatenate(self.pending_t), np.concatenate(self.pending_v)
        k = int(np.searchsorted(t, upto, side="left"))
        if hold:
            k = min(k, len(t) - 1)
        if k > 0:
            self.grid.push(t[:k], v[:k])
        self.pending_t, self.pending_v = [t[k:]], [v[k:]]

    def mimo(self):
        """(Mimo of the segment the read-back would choose for the rows so far, facts), or
        (NotEstimated, {}) while they do not suffice. The rows held back are counted as the
        read-back counts them (the grid's end at the last row, ``lag`` before it)."""
        from rtctl.analysis.transmissibility6 import _Grid, segment_samples

        if self.n < 100:
            return NotEstimated("fewer than 100 controlled rows with all twelve six-axis accelerations finite"), {}
        if self.grid is None:
            return NotEstimated(f"the excited part of the run (from {self.g0:.1f} s) has not begun"), {}
        stop = min(self.end, self.last - self.lag)
        fs, dt = 1.0 / self.dt, self.dt
        points = max(0, math.ceil((stop - self.g0) / dt))
        if points < int(8 * fs):
            return NotEstimated(f"the excited part of the run ({self.start:.1f} .. {stop:.1f} s) is shorter than "
                                f"8 s"), {}
        nper = min(segment_samples(points, fs), max(self.sums))
        # the held-back rows through a copy of the grid and of the chosen sums: the live sums go on
        w = self.sums.get(nper) or self.sums[max(self.sums)]
        w2 = _copy_sums(w)
        g2 = _Grid(self.g0, stop, dt, 12, lambda r: w2.push(r[:, :6], r[:, 6:]))
        g2.k, g2.qt, g2.qv = self.grid.k, self.grid.qt, self.grid.qv
        t, v = np.concatenate(self.pending_t), np.concatenate(self.pending_v)
        if len(t):
            g2.push(t, v)
        return w2.mimo(fs), {"window_s": (self.g0, self.g0 + (g2.k - 1) * dt), "fs_hz": fs, "band_hz": self.band,
                   "planned_nperseg": self.planned}

    def best(self):
        """(Mimo, facts) of the longest segment with enough averages so far (the panel's view
        of the estimate building up), or (NotEstimated, {})."""
        from rtctl.analysis.transmissibility6 import FEWEST_AVERAGES

        if self.grid is None:
            return NotEstimated(f"the excited part of the run (from {getattr(self, 'g0', 0.0):.1f} s) has not "
                                f"begun"), {}
        fs = 1.0 / self.dt
        for nper in sorted(self.sums, reverse=True):
            if self.sums[nper].count >= FEWEST_AVERAGES:
                m = self.sums[nper].mimo(fs)
                return m, {"window_s": (self.g0, self.g0 + (self.grid.k - 1) * self.dt), "fs_hz": fs,
                           "band_hz": self.band, "planned_nperseg": self.planned}
        have = max((w.count for w in self.sums.values()), default=0)
        return NotEstimated(f"{have} averages so far, {FEWEST_AVERAGES} needed"), {}


def _copy_sums(w):
    """A copy of a :class:`CrossSpectra`'s sums and its samples not yet in a segment."""
    import copy

    c = copy.copy(w)
    c.sxx, c.syx, c.syy, c._x = w.sxx.copy(), w.syx.copy(), w.syy.copy(), w._x.copy()
    return c

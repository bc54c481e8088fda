"""The platform's 6x6 transmissibility on ``rtctl panel``: its six diagonal entries, as a run goes.

Live, the panel takes the state and the base's and payload's six-axis accelerations
(``base.x_accel`` ... ``payload.rz_accel``) at the full loop rate from the tap and feeds them
to :class:`rtctl.analysis.live.Platform6Feed`, the recorder's own sums behind summary.json's
``transmissibility6`` (``rtctl.analysis.transmissibility6``'s cross-spectral sums on the
read-back's grid): one estimator for the command, the summary and the page. What the page
draws while the run goes is the longest segment with enough averages so far
(``FEWEST_AVERAGES``), so that the diagonal appears early and sharpens as the averages come
in; at the end it is the summary's segment. On a recorded run (``--run``) it is
``rtctl transmissibility``'s document itself. Beside each entry the linearised platform's
(``rtctl.platform.predict.predict_platform`` of the run's cascade.json), dashed.

Not real-time: the panel's process; numpy (the sums) and scipy (the prediction).
"""

from __future__ import annotations

from pathlib import Path
from typing import Sequence

import numpy as np

from rtctl.analysis.live import Platform6Feed, six_axis
from rtctl.analysis.transmissibility import _band
from rtctl.analysis.transmissibility6 import AXES, BASE_COLUMNS, PAYLOAD_COLUMNS, COHERENCE_MIN, Mimo
from rtctl.errors import ConfigError
from rtctl.runtime.record import controlled
from rtctl.runtime.runfolder import RunFolder

__all__ = ["CHANNELS", "is_platform", "LiveTransmissibility6", "curve_of", "recorded"]

#: The tap channels the estimate needs
CHANNELS = ["state", *BASE_COLUMNS, *PAYLOAD_COLUMNS]
PREDICTED_POINTS = 300          # the predicted curves' log-spaced frequencies over the band


def is_platform(columns: Sequence[str]) -> bool:
    """Whether a run's columns are a platform's (the twelve six-axis estimates recorded)."""
    return all(c in columns for c in BASE_COLUMNS + PAYLOAD_COLUMNS)


def _predicted(cascade: dict | None, band: Sequence[float]) -> tuple[np.ndarray | None, np.ndarray | None, str | None]:
    """The predicted diagonal's frequencies and (nf, 6) dB over ``band`` of cascade.json's
    platform, or None and why not."""
    if cascade is None or "platform" not in cascade:
        return None, None, "the run's cascade.json has no 'platform' key"
    from rtctl.platform.predict import predict_platform

    fp = np.geomspace(max(band[0], 1e-3), band[1], PREDICTED_POINTS)
    try:
        T = np.asarray(predict_platform(cascade, fp))
    except Exception as exc:  # another room's model: the measurement is shown without it
        return None, None, f"the prediction failed: {exc.__class__.__name__}: {exc}"
    with np.errstate(divide="ignore"):
        return fp, 20.0 * np.log10(np.abs(T[:, np.arange(6), np.arange(6)])), None


def curve_of(f: np.ndarray, diag_db: np.ndarray, coherence: np.ndarray, *, averages: int, nperseg: int, fs_hz: float,
             window_s: Sequence[float], predicted: tuple, what: str) -> dict:
    """What the page draws: per axis the measured diagonal |T_ii| (dB) and its output's
    multiple coherence at ``frequency_hz``, the predicted dB on ``predicted_hz`` (or None),
    the number of averages and the segment's samples, and one line saying what was estimated."""
    fp, pdb, why = predicted
    peaks = []
    for i, a in enumerate(AXES):
        ok = np.isfinite(diag_db[:, i]) & (np.nan_to_num(coherence[:, i]) >= COHERENCE_MIN)
        if ok.any():
            k = int(np.flatnonzero(ok)[np.argmax(diag_db[ok, i])])
            peaks.append(f"{a}/{a} {diag_db[k, i]:+.1f} dB at {f[k]:.2f} Hz")
    text = (f"6x6 transmissibility ({what}): {averages} averages of {nperseg / fs_hz:.3g} s, {window_s[0]:.1f} .. "
            f"{window_s[1]:.1f} s; diagonal peaks (coherence >= {COHERENCE_MIN:g}): "
            + (", ".join(peaks) or "none yet") + ("" if why is None else f"; predicted: - ({why})"))
    return {"six": True, "frequency_hz": f, "averages": averages, "nperseg": nperseg,
            "diagonal_db": {a: diag_db[:, i] for i, a in enumerate(AXES)},
            "coherence": {a: coherence[:, i] for i, a in enumerate(AXES)},
            "predicted_hz": fp, "predicted_db": None if pdb is None else {a: pdb[:, i] for i, a in enumerate(AXES)},
            "text": text, "window_s": list(window_s)}


def _diag_db(T: np.ndarray) -> np.ndarray:
    with np.errstate(divide="ignore", invalid="ignore"):
        return 20.0 * np.log10(np.abs(T[:, np.arange(6), np.arange(6)]))


class LiveTransmissibility6:
    """The 6x6 of a running platform run, from the tap's full-rate rows of :data:`CHANNELS`
    (``columns``: the subscription's, ``t_s`` first). ``run``: the run folder (its
    resolved.json: the excitation and the run's duration; its cascade.json). The same
    interface as ``rtctl.panel.tf.LiveTransmissibility``."""

    def __init__(self, columns: Sequence[str], run: Path | None) -> None:
        self.run = Path(run) if run else None
        self.index = {c: i for i, c in enumerate(columns)}
        folder = RunFolder(self.run) if self.run else None
        self.ex = folder.excitation if folder is not None else None
        self.cascade = folder.cascade if folder is not None else None
        resolved = folder.resolved if folder is not None else {}
        rate = ((resolved.get("rig") or {}).get("loop") or {}).get("rate_hz") or 1000.0
        self.feed = Platform6Feed(self.index, self.ex, resolved.get("duration_s"), 1.0 / float(rate))
        # the prediction once, here: the panel paces its estimates by what each one costs
        self._pred = _predicted(self.cascade, _band(self.ex, float(rate)))
        self.rows = 0

    def backfill(self, first_tick: float) -> int:
        """The run's rows before the tap's first (``first_tick``), read from its data.tdms, so
        that the estimate is the whole run's whenever the panel began; the rows read."""
        return backfill(self, first_tick)

    def push(self, rows: np.ndarray) -> None:
        """A block of the tap's rows (ticks x the subscription's columns)."""
        self.feed.feed(rows, controlled(rows[:, self.index["state"]]))
        self.rows += len(rows)

    def curve(self) -> tuple[dict | None, str]:
        """The diagonal so far and its line, or None and why there is none yet."""
        if not six_axis(self.ex):
            return None, "transmissibility: the 6x6 needs six uncorrelated base inputs (excitation kind: random, " \
                         "axis: all); this run's base is not shaken so"
        part = self.feed.parts[-1]
        m, facts = part.best()
        if not isinstance(m, Mimo):
            return None, f"transmissibility: 6x6: {m} (it builds up as the run goes)"
        what = "H1, 6 inputs" + ("" if self.feed.degraded_s is None else
                                 f", degraded from {self.feed.degraded_s:.1f} s: the part after it")
        c = curve_of(m.frequency_hz, _diag_db(m.T), m.coherence, averages=m.averages, nperseg=m.nperseg,
                     fs_hz=facts["fs_hz"], window_s=facts["window_s"],
                     predicted=self._pred if self.feed.degraded_s is None else (None, None, "the part after a "
                                                                                "strut failed is not predicted"),
                     what=what)
        return c, c["text"]


def recorded(run: Path | RunFolder) -> tuple[dict | None, str]:
    """The diagonal of a recorded platform run (``rtctl transmissibility RUN``'s document, the
    part before a strut failed where one did), or None and why."""
    from rtctl.analysis.transmissibility6 import platform_estimates
    from rtctl.platform.predict import predict_platform

    try:
        docs, _ = platform_estimates(run, predictor=predict_platform)
    except ConfigError as exc:
        return None, f"transmissibility: {getattr(exc, 'message', None) or exc}"
    d = docs[0]
    arr = lambda v: np.array([np.nan if x is None else x for x in v], float)
    f = arr(d["frequency_hz"])
    diag = np.column_stack([arr(d["entries"][f"{a}/{a}"]["db"]) for a in AXES])
    coh = np.column_stack([arr(d["coherence"][a]) for a in AXES])
    pred = (None, None, d.get("unpredicted") or "no prediction")
    if d.get("predicted"):
        pred = (f, np.column_stack([arr(d["predicted"]["entries"][f"{a}/{a}"]["db"]) for a in AXES]), None)
    c = curve_of(f, diag, coh, averages=d["averages"], nperseg=d["nperseg"], fs_hz=d["fs_hz"],
                 window_s=d["window_s"], predicted=pred, what=d.get("label") or d["method"])
    return c, c["text"]


def backfill(est, first_tick: float) -> int:
    """The rows of ``est``'s run (``est.run``) before the tap's first (``first_tick``), read
    from its data.tdms a block at a time into ``est.push`` in ``est.index``'s columns: the rows
    read (0: none, or no run folder)."""
    if est.run is None:
        return 0
    names = list(est.index)
    n = 0
    try:
        with RunFolder(est.run) as folder:       # a block at a time, up to the tap's first row
            for block in folder.blocks(est.index.__contains__):
                m = int(np.searchsorted(block["tick"], first_tick))
                if m:
                    est.push(np.column_stack([np.asarray(block[c][:m], dtype=float) for c in names]))
                    n += m
                if m < len(block["tick"]):
                    break
    except (OSError, KeyError, ValueError):
        return n
    return n

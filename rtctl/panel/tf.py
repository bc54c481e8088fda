"""The transmissibility on ``rtctl panel``: the estimate of ``rtctl transmissibility``, as a run goes.

Live, the panel takes the base's and the payload's sensor at the full loop rate from the tap
and feeds them to :class:`rtctl.analysis.live.TransmissibilityFeed`, the recorder's own
estimate of summary.json's isolation block (``estimate_arrays`` of the controlled rows with
finite readings, on the read-back's grid, segments and windows; past 35 minutes summed as
the rows pass): one estimator for the command, the summary and the page. On a recorded run
(``--run``) it is :func:`rtctl.analysis.transmissibility.estimate` itself. Beside it, the
linearised cascade's curve of the run's ``cascade.json``.

A live panel that begins after the run reads the rows it missed from the run's data.tdms
first (runs of up to 35 minutes so far; a longer one is estimated from the panel's start). Not real-time: the panel's process; numpy (the live feed) and scipy (the
prediction, the recorded run's estimate).
"""

from __future__ import annotations

from pathlib import Path
from typing import Sequence

import numpy as np

from rtctl.analysis.cascade import peak
from rtctl.analysis.live import TF_KEEP_ROWS, TransmissibilityFeed
from rtctl.analysis.transmissibility import (NotEstimated, _excitation, _predicted, geophone_of, measured_peak,
                                             payload_signal)
from rtctl.errors import ConfigError
from rtctl.runtime.record import controlled
from rtctl.runtime.runfolder import RunFolder
from rtctl.panel.tf6 import backfill  # its one home (the platform's estimate and the strut's share it)

__all__ = ["Curve", "channels_for", "LiveTransmissibility", "live_for", "backfill", "curve_of", "recorded",
           "BACKFILL_TICKS"]

BACKFILL_TICKS = TF_KEEP_ROWS    # a run this long so far (ticks) is read back for the estimate

#: What a curve holds: the measured |T| (dB) and coherence at ``frequency_hz``, the predicted
#: |T| (dB) on ``predicted_hz`` (or None), and one line saying what was estimated.
Curve = dict


def channels_for(columns: Sequence[str]) -> list[str] | None:
    """The tap channels the estimate needs (state, base, payload sensor; a platform's state and
    twelve six-axis accelerations), or None when the run records no base and payload sensors
    (not an isolation run)."""
    from rtctl.panel import tf6

    if tf6.is_platform(columns):
        return list(tf6.CHANNELS)
    try:
        return ["state", "base_accel_m_s2", payload_signal(columns)]
    except NotEstimated:
        return None


def _cascade(run: Path | None) -> dict | None:
    return RunFolder(run).cascade if run else None


def curve_of(e: dict, run: Path | None, cascade: dict | None = None) -> Curve:
    """An estimate's dict (``estimate_arrays``') as the page draws it, with the prediction of
    ``cascade`` (default: the run's ``cascade.json``) over the estimate's band."""
    f, T = np.asarray(e["frequency_hz"]), np.asarray(e["T"])
    cascade = _cascade(run) if cascade is None else cascade
    lo, hi = e["band_hz"]
    fp = np.geomspace(max(lo, 1e-3), hi, 400)
    Tp = _predicted(Path(run) if run else Path("."), fp, cascade) if cascade is not None else None
    pk = measured_peak(e)
    text = (f"{e['method']} of {e['payload_signal']} over base_accel_m_s2, {e['window_s'][0]:.1f} .. "
            f"{e['window_s'][1]:.1f} s" + (f", {e['nperseg'] / e['fs_hz']:.3g} s segments" if "nperseg" in e else "")
            + f": peak {pk['magnitude_db']:+.1f} dB at {pk['frequency_hz']:.2f} Hz")
    if Tp is not None:
        pp = peak(fp, Tp)
        text += f"; predicted {pp['magnitude_db']:+.1f} dB at {pp['frequency_hz']:.2f} Hz"
    with np.errstate(divide="ignore"):
        return {"frequency_hz": f, "magnitude_db": 20 * np.log10(np.abs(T)), "coherence": np.asarray(e["coherence"]),
                "predicted_hz": fp if Tp is not None else None,
                "predicted_db": 20 * np.log10(np.abs(Tp)) if Tp is not None else None,
                "text": text, "window_s": list(e["window_s"])}


class LiveTransmissibility:
    """The estimate of a running isolation run, from the tap's full-rate rows of
    :func:`channels_for` (``columns``: the subscription's, ``t_s`` first). ``run``: the run
    folder (its resolved.json: the excitation and the geophone; its cascade.json)."""

    def __init__(self, columns: Sequence[str], run: Path | None, keep_rows: int = TF_KEEP_ROWS) -> None:
        self.run = Path(run) if run else None
        self.index = {c: i for i, c in enumerate(columns)}
        ex = _excitation(self.run) if self.run else None
        self.cascade = _cascade(self.run)
        self.feed = TransmissibilityFeed(self.index, ex, self.cascade, keep_rows,
                                         geophone_of(self.run) if self.run else None)
        self.rows = 0

    def backfill(self, first_tick: float) -> int:
        """The run's rows before the tap's first (``first_tick``), read from its data.tdms
        (the writer writes a block before the tap sends it), so that the estimate is the whole
        run's, whenever the panel began. The number of rows read (0: none, or no run folder)."""
        return backfill(self, first_tick)

    def push(self, rows: np.ndarray) -> None:
        """A block of the tap's rows (ticks x the subscription's columns)."""
        self.feed.feed(rows, controlled(rows[:, self.index["state"]]))
        self.rows += len(rows)

    def curve(self) -> tuple[Curve | None, str]:
        """The curve so far and its line, or None and why there is none yet."""
        try:
            e, _ = self.feed.estimate(band_rms=False)
        except (NotEstimated, ConfigError) as exc:
            why = getattr(exc, "message", None) or str(exc)
            return None, f"transmissibility: {why} (it builds up as the run goes)"
        c = curve_of(e, self.run, self.cascade)
        return c, c["text"]


def live_for(columns: Sequence[str], run: Path | None):
    """The live estimate for a subscription's ``columns``: the platform's six diagonal entries
    (:class:`rtctl.panel.tf6.LiveTransmissibility6`) or the strut's curve."""
    from rtctl.panel import tf6

    return tf6.LiveTransmissibility6(columns, run) if tf6.is_platform(columns) else LiveTransmissibility(columns, run)


def recorded(run: Path | RunFolder) -> tuple[Curve | None, str]:
    """The curve of a recorded run (``rtctl transmissibility RUN``'s estimate; a platform's
    six diagonal entries, :func:`rtctl.panel.tf6.recorded`), or None and why."""
    from rtctl.analysis.transmissibility import estimate
    from rtctl.panel import tf6

    if tf6.is_platform(RunFolder(run).columns if not isinstance(run, RunFolder) else run.columns):
        return tf6.recorded(run)

    try:
        e = estimate(run)
    except ConfigError as exc:
        return None, f"transmissibility: {getattr(exc, 'message', None) or exc}"
    c = curve_of(e, Path(e["run"]), e.get("params"))
    return c, c["text"]


"""``rtctl panel --run DIR``'s source: a recorded run folder (replay, no daemon needed).

Its rows (``rtctl.runtime.record.read_run_data``: every channel, rotated files read as one),
events.jsonl and summary.json; the page shows the whole run at first and any span of it at
about :data:`rtctl.panel.traces.POINTS` points across, in the tap's min/max bins. The
transmissibility is ``rtctl transmissibility``'s estimate, in a thread. The rows are held in
memory (about 160 bytes a row at 1 kHz: 0.6 GB an hour of run). Not real-time.
"""

from __future__ import annotations

import math
import threading
from pathlib import Path

import numpy as np

from rtctl.errors import ConfigError
from rtctl.panel import strip, tf
from rtctl.panel.store import Store, read_events, read_summary
from rtctl.panel.traces import POINTS, minmax_bins

__all__ = ["ReplaySource"]


class ReplaySource(Store):
    """A recorded run folder (``rtctl panel --run``): its rows (``read_run_data``: every
    channel, rotated files read as one), events.jsonl and summary.json. The transmissibility
    is estimated in a thread (``rtctl transmissibility``'s). Raises ConfigError when ``run``
    is not a run folder with data."""

    live = False

    def __init__(self, run: str | Path) -> None:
        super().__init__()
        from rtctl.runtime.record import data_files, read_run_data

        self.run = Path(run)
        if not self.run.is_dir():
            raise ConfigError(self.run, "", "no such run folder" if not self.run.exists() else "not a folder")
        if not data_files(self.run):
            raise ConfigError(self.run, "", "not a run folder: no data.tdms (nor data-NNNN.tdms) in it")
        try:
            self.data = read_run_data(self.run)
        except Exception as exc:                  # npTDMS on a file that is not TDMS
            raise ConfigError(self.run, "", f"cannot read its data ({exc.__class__.__name__}: {exc})") from None
        if "t_s" not in self.data or len(self.data["t_s"]) < 2:
            raise ConfigError(self.run, "", "the run recorded fewer than 2 rows: nothing to show")
        self.columns = list(self.data)
        self.t_s = self.data["t_s"]
        self.summary = read_summary(self.run)
        self._add_events(read_events(self.run / "events.jsonl"))
        self.generation = 0
        chans = tf.channels_for(self.columns)
        if chans is None:
            self.tf_text = "transmissibility: not an isolation run (no base and payload sensors recorded)"
            self._thread = None
        else:
            self.tf_text = "transmissibility: estimating the run's (rtctl transmissibility's estimate)"
            self._thread = threading.Thread(target=lambda: self._set_tf(*tf.recorded(self.run)),
                                            name="rtctl-panel-tf", daemon=True)

    @property
    def title(self) -> str:
        return f"replay of {self.run}"

    def start(self) -> "ReplaySource":
        if self._thread is not None:
            self._thread.start()
        return self

    def close(self) -> None:
        pass

    def layout_key(self) -> tuple:
        return 0, tuple(self.columns)

    def strip(self) -> dict:
        return strip.of_summary(self.summary, str(self.run))

    @property
    def span_s(self) -> tuple[float, float]:
        return float(self.t_s[0]), float(self.t_s[-1])

    def span(self, t0: float, t1: float, channels) -> tuple[np.ndarray, dict]:
        """The rows from ``t0`` to ``t1`` s of ``t_s`` and ``channels`` in min/max bins, about
        :data:`POINTS` points across (every row for a span that short), and the column of each."""
        i0, i1 = np.searchsorted(self.t_s, [t0, t1], side="left")
        i1 = max(i1 + 1, i0 + 1)
        names = ["t_s", *[c for c in channels if c != "t_s"]]
        rows = np.column_stack([np.asarray(self.data[c][i0:i1], dtype=float) for c in names])
        k = max(1, math.ceil(len(rows) / (POINTS // 2)))
        return minmax_bins(rows, k), {c: i for i, c in enumerate(names)}

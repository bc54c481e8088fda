"""After a run: the plot of a run folder (or several overlaid) and CSV export of its data.

Not real-time: these read the finished run folder.
"""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Sequence, TextIO

import numpy as np

from rtctl.errors import ConfigError
from rtctl.runtime.record import DECIMATED, GROUP, STRUT_COLUMNS, columns_for, controlled, ending
from rtctl.runtime.runfolder import RunFolder

__all__ = ["load_run", "open_run", "blocks_of", "export_csv", "plot_runs", "plot_data", "plot_data_of", "Envelope",
           "envelope", "plot_channel"]

KGF_CM2 = 98066.5


def load_run(run: str | Path | RunFolder, keep=None, decimated_ok: bool = False) -> tuple[dict, dict[str, np.ndarray]]:
    """A run folder's summary and data (every channel, or those ``keep`` accepts: see
    :func:`read_run_data`; a rotated run's files read as one). Raises ConfigError (one line)
    if it is not one; ``decimated_ok``: a run whose whole record is decimated gives no data
    ({}) instead (its bins: :func:`read_run_decimated`). A short run's, or a few channels':
    the readers of a long run go through :meth:`RunFolder.blocks` (:func:`open_run`)."""
    folder = open_run(run)
    try:
        data = folder.read(keep)
    except Exception as exc:  # npTDMS raises plain exceptions on a file that is not TDMS
        raise ConfigError(folder.where, "", f"cannot read the TDMS data: {exc.__class__.__name__}: {exc}") from None
    if not data or "t_s" not in data:
        if decimated_ok and _decimated_only(folder):
            return folder.summary, {}
        raise _no_rows(folder)
    return folder.summary, data


def open_run(run: str | Path | RunFolder) -> RunFolder:
    """The :class:`RunFolder` of ``run``, its data files' metadata read; raises ConfigError (one
    line) when it is not a run folder or its files are not TDMS."""
    folder = run if isinstance(run, RunFolder) else RunFolder(run)
    folder.check()
    try:
        folder.parts
    except Exception as exc:  # npTDMS raises plain exceptions on a file that is not TDMS
        raise ConfigError(folder.where, "", f"cannot read the TDMS data: {exc.__class__.__name__}: {exc}") from None
    return folder


def _no_rows(folder: RunFolder) -> ConfigError:
    return ConfigError(folder.where, "", f"holds no '{GROUP}' data (an empty or truncated run" +
                       (f"; its whole record is decimated: the group '{DECIMATED}')" if _decimated_only(folder)
                        else ")"))


def blocks_of(folder: RunFolder, keep=None, rows: int | None = None, **kw):
    """:meth:`RunFolder.blocks`, a file that is not TDMS raised as one line (ConfigError)."""
    it = folder.blocks(keep, rows, **kw)
    while True:
        try:
            block = next(it)
        except StopIteration:
            return
        except Exception as exc:  # npTDMS raises plain exceptions on a file that is not TDMS
            raise ConfigError(folder.where, "", f"cannot read the TDMS data: {exc.__class__.__name__}: {exc}") from None
        yield block


def _decimated_only(folder: RunFolder) -> bool:
    return ((folder.summary.get("recording") or {}).get("decimated") or {}).get("since_tick") == 0


def _chambers(data) -> list[str]:
    return [k[: -len(".pressure_pa")] for k in data if k.endswith(".pressure_pa")]


#: rows of a block of the CSV: its text (a Python string per value) is the export's memory
EXPORT_ROWS = 1 << 13


def export_csv(run: str | Path | RunFolder, out: TextIO) -> int:
    """Write the run's data as CSV with a header row; returns the number of rows. A rotated
    run's files are written one after the other, in blocks of :data:`EXPORT_ROWS` rows (a
    run of days is never held in memory: the memory is a block's). Floats as ``repr`` (they
    read back exactly), integers as integers."""
    folder = open_run(run)
    if not folder.rows:
        raise _no_rows(folder)
    cols = [c for c in columns_for(_chambers(folder.columns), STRUT_COLUMNS) if c in folder.columns]
    out.write(",".join(cols) + "\n")
    n = 0
    for chunk in blocks_of(folder, cols.__contains__, EXPORT_ROWS):
        text = [list(map(repr if chunk[c].dtype.kind == "f" else str, chunk[c].tolist())) for c in cols]
        out.write("".join(",".join(row) + "\n" for row in zip(*text)))
        n += len(chunk["t_s"])
    return n


#: the most points a plotted line keeps: twice the buckets of :func:`envelope` (the figure is
#: 1100 px wide, so a bucket is still well under a pixel)
PLOT_POINTS = 8000


def envelope(t: np.ndarray, y: np.ndarray, points: int = PLOT_POINTS) -> tuple[np.ndarray, np.ndarray]:
    """``(t, y)`` reduced to at most ``points`` points that draw the same line at plot
    resolution: each of ``points / 2`` equal runs of rows becomes its min and its max (NaN
    ignored, a bucket all NaN stays NaN: a gap), at the bucket's first time. Every spike
    survives (a latency peak, an overshoot), where taking every n-th row would drop it.
    ``(t, y)`` unchanged when already short enough."""
    n = len(y)
    if n <= points:
        return t, y
    starts = np.linspace(0, n, points // 2, endpoint=False).astype(np.intp)
    with np.errstate(invalid="ignore"):
        lo, hi = np.fmin.reduceat(y, starts), np.fmax.reduceat(y, starts)
    return np.repeat(t[starts], 2), np.column_stack([lo, hi]).ravel()


def plot_channel(name: str) -> bool:
    """Whether :func:`plot_runs` draws the channel (the summary's metrics use a part of
    them): t_s, state, latency, each chamber's pressure, setpoint and command, the stroke and
    the outer loop's force. A ``keep`` for :func:`read_run_data`."""
    return name in ("t_s", "state", "latency_us", "stroke_m", "force_n") or \
        name.endswith((".pressure_pa", ".setpoint_pa", ".command_v"))


class Envelope:
    """What :func:`plot_data` makes of a run's ``n`` rows, from the rows given in blocks, in
    order (:meth:`push`): each drawn channel's :func:`envelope` (every bucket's min and max
    merged over the blocks it spans: value for value the envelope of the whole rows), the
    zoom (each chamber's pressure and setpoint while controlled) and the vent's first time.
    ``names``: the channels the blocks hold. Its memory is the buckets', not the run's."""

    def __init__(self, n: int, names, points: int = PLOT_POINTS) -> None:
        self.n, self.names = int(n), list(names)
        self.cols = [c for c in self.names if plot_channel(c) and c not in ("t_s", "state")]
        self.chambers = [c[: -len(".pressure_pa")] for c in self.cols if c.endswith(".pressure_pa")]
        self.whole = self.n <= points                 # drawn as they are
        self.kept: dict[str, list] = {c: [] for c in ["t_s"] + self.cols}
        if not self.whole:
            self.starts = np.linspace(0, self.n, points // 2, endpoint=False).astype(np.intp)
            self.t = np.full(len(self.starts), np.nan)
            self.lo = {c: np.full(len(self.starts), np.nan) for c in self.cols}
            self.hi = {c: np.full(len(self.starts), np.nan) for c in self.cols}
        self.zoom = {c: (np.inf, -np.inf) for c in self.chambers}
        self.i = 0
        self.vent_t = self.t_last = None

    def push(self, block: dict) -> None:
        """The next rows (each channel of ``names``, ``t_s`` and ``state`` among them)."""
        t, state = block["t_s"], block["state"]
        if not len(t):
            return
        a, b = self.i, self.i + len(t)
        if self.whole:
            for c in self.kept:
                self.kept[c].append(block[c])
        else:
            k0 = int(np.searchsorted(self.starts, a, side="right")) - 1      # the bucket row a is in
            k1 = int(np.searchsorted(self.starts, b, side="left"))           # buckets beginning before b
            first = self.starts[k0:k1]
            local = np.maximum(first - a, 0)
            inside = first >= a
            self.t[k0:k1][inside] = t[first[inside] - a]
            for c in self.cols:
                y = block[c]
                self.lo[c][k0:k1] = np.fmin(self.lo[c][k0:k1], np.fmin.reduceat(y, local))
                self.hi[c][k0:k1] = np.fmax(self.hi[c][k0:k1], np.fmax.reduceat(y, local))
        ctl = controlled(state)
        for c in self.chambers:
            both = np.concatenate([block[f"{c}.pressure_pa"][ctl], block[f"{c}.setpoint_pa"][ctl]])
            both = both[np.isfinite(both)]
            if len(both):
                lo, hi = self.zoom[c]
                self.zoom[c] = (min(lo, float(both.min())), max(hi, float(both.max())))
        if self.vent_t is None:
            v = np.nonzero(ending(state))[0]
            if len(v):
                self.vent_t = float(t[v[0]])
        self.i, self.t_last = b, float(t[-1])

    def _line(self, c: str) -> tuple[np.ndarray, np.ndarray]:
        if self.whole:
            return (np.concatenate(self.kept["t_s"]) if self.kept["t_s"] else np.empty(0),
                    np.concatenate(self.kept[c]) if self.kept[c] else np.empty(0))
        return np.repeat(self.t, 2), np.column_stack([self.lo[c], self.hi[c]]).ravel()

    def finish(self, decimated: dict | None = None) -> dict:
        """:func:`plot_data`'s dict of the rows pushed (and the decimated record, if any)."""
        dec = decimated if decimated and len(decimated.get("rows", ())) else {}
        if not self.i and dec and not self.cols:          # a run whose whole record is decimated
            self.__init__(0, [k[:-4] for k in dec if k.endswith(".min")])
        tb, stb = (np.repeat(dec["t_s.min"], 2), np.repeat(dec["state.max"], 2)) if dec else (np.empty(0), np.empty(0))
        lines, finite = {}, {}
        for c in self.cols:
            te, ye = self._line(c)
            yb = np.column_stack([dec[f"{c}.min"], dec[f"{c}.max"]]).ravel() if dec else tb
            lines[c] = (np.concatenate([te, tb]), np.concatenate([ye, yb])) if dec else (te, ye)
            finite[c] = bool(np.isfinite(lines[c][1]).any())
        ctl_b = controlled(stb)
        zoom = {}
        for c in self.chambers:
            lo, hi = self.zoom[c]
            both = np.concatenate([lines[f"{c}.{k}"][1][len(lines[f"{c}.{k}"][1]) - len(tb):][ctl_b]
                                   for k in ("pressure_pa", "setpoint_pa")])
            both = both[np.isfinite(both)]
            if len(both):
                lo, hi = min(lo, float(both.min())), max(hi, float(both.max()))
            zoom[c] = (float(lo), float(hi)) if lo <= hi else None
        first = self.vent_t
        if first is None and len(np.nonzero(ending(stb))[0]):
            first = float(tb[np.nonzero(ending(stb))[0][0]])
        last = float(dec["t_s.max"][-1]) if dec else self.t_last
        return {"chambers": self.chambers, "lines": lines, "finite": finite, "zoom": zoom,
                "vent": (first, last) if first is not None else None}


def plot_data(data: dict, decimated: dict | None = None) -> dict:
    """What :func:`plot_runs` draws of one run, from its channels as read back (and its
    decimated record, if any: each bin's min and max, after the rows kept): the chambers,
    each drawn channel's :func:`envelope` (SI units), whether it has a finite value, the
    range of each chamber's pressure and setpoint while controlled (the zoom), and the vent
    (first and last time). ``rtctl.analysis.live`` keeps the same while a run goes; a run
    read in pieces: :func:`plot_data_of`."""
    e = Envelope(len(data["t_s"]) if data else 0, list(data))
    if data:
        e.push(data)
    return e.finish(decimated)


def plot_data_of(run: str | Path | RunFolder) -> tuple[dict, dict]:
    """A run folder's summary and :func:`plot_data`, its rows read a block at a time (the
    drawn channels only): a run of days costs the memory of a block and of the buckets."""
    folder = open_run(run)
    names = [c for c in folder.columns if plot_channel(c)]
    if not folder.rows or "t_s" not in names:
        if not _decimated_only(folder):
            raise _no_rows(folder)
        return folder.summary, Envelope(0, []).finish(folder.decimated)
    e = Envelope(folder.rows, names)
    for block in blocks_of(folder, plot_channel):
        e.push(block)
    return folder.summary, e.finish(folder.decimated)


def _ink_share(ls: str) -> float:
    """The share of a line style's length that is ink: 1 for a solid line, else its dash
    pattern's (matplotlib's ``lines.dashed_pattern`` and the others, on over on + off)."""
    import matplotlib

    key = {"--": "dashed", "-.": "dashdot", ":": "dotted"}.get(ls, ls)
    if key not in ("dashed", "dashdot", "dotted"):
        return 1.0
    pattern = matplotlib.rcParams[f"lines.{key}_pattern"]
    return float(sum(pattern[0::2]) / sum(pattern))


def _draw(ax, t: np.ndarray, y: np.ndarray, *, color: str, lw: float, ls: str = "-", label: str | None = None) -> None:
    """One of :func:`plot_data`'s lines: as it is, or, an :func:`envelope` (its times in
    equal pairs, each bucket's min then max), as the band from the buckets' minima to their
    maxima. A few buckets share a pixel column, so that the min/max line drawn as it comes
    fills that band, but Agg rasterises a line cell by cell along it: two crossings of each
    bucket's spread, in memory and time that grew with the spread, and so with the run (the
    stop's plot of an `end: hold` service took 42 MB more after 4 simulated hours than after
    one minute, and up to twice the drawing). The band costs its outline instead: filled in
    the line's colour, outlined in its width (a narrow band reads as the line); a dashed or dotted line
    fills its band at the share of its pattern that is ink, and is dashed along the band's
    middle (one path: its dashes in step; a step inside a bucket still drawn whole)."""
    t, y = np.asarray(t), np.asarray(y)
    if len(t) < 4 or len(t) % 2 or not np.array_equal(t[0::2], t[1::2]):
        ax.plot(t, y, color=color, lw=lw, ls=ls, label=label)
        return
    t, lo, hi = t[0::2], y[0::2], y[1::2]
    share = _ink_share(ls)
    if share == 1.0:
        ax.fill_between(t, lo, hi, facecolor=color, edgecolor=color, lw=lw, zorder=2)
        ax.plot([], [], color=color, lw=lw, ls=ls, label=label)
    else:
        ax.fill_between(t, lo, hi, color=color, alpha=share, lw=0, zorder=2)
        ax.plot(t, 0.5 * (lo + hi), color=color, lw=lw, ls=ls, label=label)


def plot_runs(runs: Sequence[str | Path], out: str | Path, p_atm: float = 101325.0,
              loaded: Sequence[tuple[dict, dict]] | None = None) -> Path:
    """Setpoint and pressure per chamber, valve commands and tick latency, runs overlaid.
    A long run is drawn from its :func:`envelope` (a bounded number of points per line).
    ``loaded``: each run's (summary, :func:`plot_data`) already made (the stop of a run:
    ``rtctl.analysis.live``), instead of reading the runs."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    if loaded is not None:
        loaded = [(Path(r), summary, pd) for r, (summary, pd) in zip(runs, loaded)]
    else:
        loaded = []
        for r in runs:
            with RunFolder(r) as folder:
                loaded.append((Path(r), *plot_data_of(folder)))
    chambers = loaded[0][2]["chambers"]
    # a run on the strut: its stroke, and the outer loop's force, in a panel each
    strut = [c for c in ("stroke_m", "force_n") if any(pd["finite"].get(c) for _, _, pd in loaded)]
    nrows = len(chambers) + 2 + len(strut)
    fig, axes = plt.subplots(nrows, 1, figsize=(10, 2.4 * nrows), sharex=True, squeeze=False)
    axes = axes[:, 0]
    extra = dict(zip(strut, axes[len(chambers): len(chambers) + len(strut)]))   # before commands and latency
    gauge = lambda line: (line[0], (line[1] - p_atm) / KGF_CM2)
    for k, (path, summary, pd) in enumerate(loaded):
        label = summary.get("experiment", path.name) if len(loaded) > 1 else None
        lines = pd["lines"]
        color = f"C{k}"
        for ax, c in zip(axes, chambers):
            _draw(ax, *gauge(lines[f"{c}.pressure_pa"]), color=color, lw=1.0,
                  label=f"{label}: pressure" if label else "pressure")
            _draw(ax, *gauge(lines[f"{c}.setpoint_pa"]), color=color if label else "k", lw=0.8,
                  ls="--", label=f"{label}: setpoint" if label else "setpoint")
            ax.set_ylabel(f"{c}\nkgf/cm² gauge")
        for col, ax in extra.items():
            if col in lines:
                scale, unit = (1e3, "stroke\nmm") if col == "stroke_m" else (1.0, "outer loop's\nforce, N")
                _draw(ax, lines[col][0], lines[col][1] * scale, lw=0.8, color=color, label=label)
                ax.set_ylabel(unit)
        ax = axes[-2]
        for j, c in enumerate(chambers):
            _draw(ax, *lines[f"{c}.command_v"], lw=0.8, color=color, ls=["-", ":", "-.", "--"][j % 4],
                  label=f"{label + ': ' if label else ''}{c}")
        ax.set_ylabel("valve command\nV")
        ax = axes[-1]
        if pd["finite"].get("latency_us"):
            _draw(ax, *lines["latency_us"], lw=0.5, color=color, label=label)
        else:
            ax.text(0.5, 0.5, "simulated time (--fast): no wake latency", transform=ax.transAxes,
                    ha="center", va="center")
        ax.set_ylabel("wake latency\nus")
        for ax, c in zip(axes, chambers):   # zoom on the controlled part; the vent's fall to atmosphere would hide it
            if pd["zoom"].get(c) is not None:
                lo, hi = ((v - p_atm) / KGF_CM2 for v in pd["zoom"][c])
                pad = max(0.05, 0.1 * (hi - lo))
                y0, y1 = ax.get_ylim() if k else (np.inf, -np.inf)
                ax.set_ylim(min(y0, lo - pad), max(y1, hi + pad))
        if pd["vent"] is not None:
            for a in axes:
                a.axvspan(*pd["vent"], color="0.9", zorder=0)
    for a in axes:
        a.grid(True, lw=0.3)
        if a.get_legend_handles_labels()[0]:
            a.legend(loc="upper right", fontsize=7)   # not "best": its search over every band's outline costs more than the panel
    axes[-1].set_xlabel("time, s (grey: venting, pressures off the scale)")
    title = ", ".join(s.get("experiment", p.name) for p, s, _ in loaded)
    fig.suptitle(f"rtctl: {title}")
    # Margins in inches, as tight_layout would leave them for these labels, without its trial
    # draw of every axis (a second of the platform's eighteen panels; benchmarks/bench_platform_tick.py)
    h = 2.4 * nrows
    fig.subplots_adjust(left=1.0 / 10, right=1 - 0.15 / 10, bottom=0.55 / h, top=1 - 0.7 / h, hspace=0.12)
    out = Path(out)
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return out


def export_main(run: str, file: str | None) -> int:
    folder = RunFolder(run)
    with folder:
        if file in (None, "-"):
            n = export_csv(folder, sys.stdout)
        else:
            with open(file, "w", newline="", encoding="utf-8") as fh:
                n = export_csv(folder, fh)
            print(f"{n} rows written to {file}", file=sys.stderr)
    dec = (folder.summary.get("recording") or {}).get("decimated")
    if dec:   # what the CSV does not hold: the bins kept once the disk ran low
        print(f"rtctl: {run}: from tick {dec['since_tick']} on, the run kept a decimated record ({dec['bins']} bins, "
              f"{dec['rows']} rows): not in this CSV; it is the group '{DECIMATED}' of its TDMS files",
              file=sys.stderr)
    return 0

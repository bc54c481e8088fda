"""After a run: the plot of a run folder (or several overlaid) and CSV export of its data.

Not real-time: these read the finished run folder.
"""

from __future__ import annotations

import csv
import json
import sys
from pathlib import Path
from typing import Sequence, TextIO

import numpy as np

from rtctl.errors import ConfigError
from rtctl.runtime.record import GROUP, STRUT_COLUMNS, columns_for, controlled, ending, read_run_data

__all__ = ["load_run", "export_csv", "plot_runs"]

KGF_CM2 = 98066.5


def load_run(run: str | Path, keep=None) -> tuple[dict, dict[str, np.ndarray]]:
    """A run folder's summary and data (every channel, or those ``keep`` accepts: see
    :func:`read_run_data`). Raises ConfigError (one line) if it is not one."""
    run = Path(run)
    if not run.is_dir():
        raise ConfigError(run, "", "not a run folder (" + ("a file, not a directory" if run.exists()
                                                        else "no such directory") + ")")
    data_path = run / "data.tdms"
    if not data_path.is_file():
        raise ConfigError(run, "", "not a run folder: it has no data.tdms")
    summary = {}
    if (run / "summary.json").is_file():
        try:
            summary = json.loads((run / "summary.json").read_text())
        except (OSError, ValueError) as exc:
            raise ConfigError(run / "summary.json", "", f"unreadable: {exc}") from None
    try:
        data = read_run_data(data_path, keep)
    except Exception as exc:  # npTDMS raises plain exceptions on a file that is not TDMS
        raise ConfigError(data_path, "", f"cannot read the TDMS data: {exc.__class__.__name__}: {exc}") from None
    if not data or "t_s" not in data:
        raise ConfigError(data_path, "", f"holds no '{GROUP}' data (an empty or truncated run)")
    return summary, data


def _chambers(data: dict) -> list[str]:
    return [k[: -len(".pressure_pa")] for k in data if k.endswith(".pressure_pa")]


def export_csv(run: str | Path, out: TextIO) -> int:
    """Write the run's data as CSV with a header row; returns the number of rows."""
    _, data = load_run(run)
    cols = [c for c in columns_for(_chambers(data), STRUT_COLUMNS) if c in data]
    n = len(data["t_s"])
    writer = csv.writer(out, lineterminator="\n")
    writer.writerow(cols)
    arrays = [data[c] for c in cols]
    for i in range(n):
        writer.writerow([repr(float(a[i])) if a.dtype.kind == "f" else int(a[i]) for a in arrays])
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


def plot_runs(runs: Sequence[str | Path], out: str | Path, p_atm: float = 101325.0,
              loaded: Sequence[tuple[dict, dict]] | None = None) -> Path:
    """Setpoint and pressure per chamber, valve commands and tick latency, runs overlaid.
    A long run is drawn from its :func:`envelope` (a bounded number of points per line).
    ``loaded``: each run's (summary, data) already in memory (at least the :func:`plot_channel` ones),
    instead of reading them again."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    if loaded is not None:
        loaded = [(Path(r), summary, data) for r, (summary, data) in zip(runs, loaded)]
    else:
        loaded = [(Path(r), *load_run(r, plot_channel)) for r in runs]
    chambers = _chambers(loaded[0][2])
    # a run on the strut: its stroke, and the outer loop's force, in a panel each
    strut = [c for c in ("stroke_m", "force_n") if any(c in d and np.isfinite(d[c]).any() for _, _, d in loaded)]
    nrows = len(chambers) + 2 + len(strut)
    fig, axes = plt.subplots(nrows, 1, figsize=(10, 2.4 * nrows), sharex=True, squeeze=False)
    axes = axes[:, 0]
    extra = dict(zip(strut, axes[len(chambers): len(chambers) + len(strut)]))   # before commands and latency
    for k, (path, summary, d) in enumerate(loaded):
        label = summary.get("experiment", path.name) if len(loaded) > 1 else None
        t = d["t_s"]
        color = f"C{k}"
        for ax, c in zip(axes, chambers):
            ax.plot(*envelope(t, (d[f"{c}.pressure_pa"] - p_atm) / KGF_CM2), color=color, lw=1.0,
                    label=f"{label}: pressure" if label else "pressure")
            ax.plot(*envelope(t, (d[f"{c}.setpoint_pa"] - p_atm) / KGF_CM2), color=color if label else "k", lw=0.8,
                    ls="--", label=f"{label}: setpoint" if label else "setpoint")
            ax.set_ylabel(f"{c}\nkgf/cm² gauge")
        for col, ax in extra.items():
            if col in d:
                scale, unit = (1e3, "stroke\nmm") if col == "stroke_m" else (1.0, "outer loop's\nforce, N")
                ax.plot(*envelope(t, d[col] * scale), lw=0.8, color=color, label=label)
                ax.set_ylabel(unit)
        ax = axes[-2]
        for j, c in enumerate(chambers):
            ax.plot(*envelope(t, d[f"{c}.command_v"]), lw=0.8, color=color, ls=["-", ":", "-.", "--"][j % 4],
                    label=f"{label + ': ' if label else ''}{c}")
        ax.set_ylabel("valve command\nV")
        ax = axes[-1]
        lat = d["latency_us"]
        if np.isfinite(lat).any():
            ax.plot(*envelope(t, lat), lw=0.5, color=color, label=label)
        else:
            ax.text(0.5, 0.5, "simulated time (--fast): no wake latency", transform=ax.transAxes,
                    ha="center", va="center")
        ax.set_ylabel("wake latency\nus")
        ctl = controlled(d["state"])
        if ctl.any():  # zoom on the controlled part; the vent's fall to atmosphere would hide it
            for ax, c in zip(axes, chambers):
                both = np.concatenate([d[f"{c}.pressure_pa"][ctl], d[f"{c}.setpoint_pa"][ctl]])
                both = (both[np.isfinite(both)] - p_atm) / KGF_CM2
                if len(both):
                    lo, hi = both.min(), both.max()
                    pad = max(0.05, 0.1 * (hi - lo))
                    y0, y1 = ax.get_ylim() if k else (np.inf, -np.inf)
                    ax.set_ylim(min(y0, lo - pad), max(y1, hi + pad))
        vent = np.nonzero(ending(d["state"]))[0]
        if len(vent):
            for a in axes:
                a.axvspan(t[vent[0]], t[-1], color="0.9", zorder=0)
    for a in axes:
        a.grid(True, lw=0.3)
        if a.get_legend_handles_labels()[0]:
            a.legend(loc="best", fontsize=7)
    axes[-1].set_xlabel("time, s (grey: venting, pressures off the scale)")
    title = ", ".join(s.get("experiment", p.name) for p, s, _ in loaded)
    fig.suptitle(f"rtctl: {title}")
    fig.tight_layout()
    out = Path(out)
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return out


def export_main(run: str, file: str | None) -> int:
    if file in (None, "-"):
        n = export_csv(run, sys.stdout)
    else:
        with open(file, "w", newline="", encoding="utf-8") as fh:
            n = export_csv(run, fh)
        print(f"{n} rows written to {file}", file=sys.stderr)
    return 0

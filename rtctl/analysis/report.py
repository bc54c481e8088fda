"""After a run: the plot of a run folder (or several overlaid) and CSV export of its data.

Not real-time: these read the finished run folder.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Sequence, TextIO

import numpy as np

from rtctl.errors import ConfigError
from rtctl.runtime.record import (DECIMATED, GROUP, STRUT_COLUMNS, columns_for, controlled, data_files, ending, iter_run_data,
                                  read_run_data, read_run_decimated)

__all__ = ["load_run", "export_csv", "plot_runs", "plot_data", "envelope", "plot_channel"]

KGF_CM2 = 98066.5


def load_run(run: str | Path, keep=None, decimated_ok: bool = False) -> tuple[dict, dict[str, np.ndarray]]:
    """A run folder's summary and data (every channel, or those ``keep`` accepts: see
    :func:`read_run_data`; a rotated run's files read as one). Raises ConfigError (one line)
    if it is not one; ``decimated_ok``: a run whose whole record is decimated gives no data
    ({}) instead (its bins: :func:`read_run_decimated`)."""
    run, where = _run_folder(run)
    try:
        data = read_run_data(run, keep)
    except Exception as exc:  # npTDMS raises plain exceptions on a file that is not TDMS
        raise ConfigError(where, "", f"cannot read the TDMS data: {exc.__class__.__name__}: {exc}") from None
    if not data or "t_s" not in data:
        if decimated_ok and _decimated_only(run):
            return _summary_of(run), {}
        raise ConfigError(where, "", f"holds no '{GROUP}' data (an empty or truncated run" +
                          (f"; its whole record is decimated: the group '{DECIMATED}')" if _decimated_only(run)
                           else ")"))
    return _summary_of(run), data


def _decimated_only(run: Path) -> bool:
    return ((_summary_of(run).get("recording") or {}).get("decimated") or {}).get("since_tick") == 0


def _run_folder(run: str | Path) -> tuple[Path, Path]:
    """The run folder and what to name in an error about its data (its one file, or itself).
    Raises ConfigError (one line) if it is not a run folder."""
    run = Path(run)
    if not run.is_dir():
        raise ConfigError(run, "", "not a run folder (" + ("a file, not a directory" if run.exists()
                                                        else "no such directory") + ")")
    files = data_files(run)
    if not files:
        raise ConfigError(run, "", "not a run folder: it has no data.tdms (or data-0001.tdms, ...)")
    return run, files[0] if len(files) == 1 else run


def _summary_of(run: Path) -> dict:
    if not (run / "summary.json").is_file():
        return {}
    try:
        return json.loads((run / "summary.json").read_text())
    except (OSError, ValueError) as exc:
        raise ConfigError(run / "summary.json", "", f"unreadable: {exc}") from None


def _chambers(data: dict) -> list[str]:
    return [k[: -len(".pressure_pa")] for k in data if k.endswith(".pressure_pa")]


def export_csv(run: str | Path, out: TextIO) -> int:
    """Write the run's data as CSV with a header row; returns the number of rows. A rotated
    run's files are written one after the other, in chunks (a run of days is never held in
    memory whole). Floats as ``repr`` (they read back exactly), integers as integers."""
    run, where = _run_folder(run)
    cols, n = None, 0
    chunks = iter_run_data(run)
    while True:
        try:
            chunk = next(chunks)
        except StopIteration:
            break
        except Exception as exc:  # npTDMS raises plain exceptions on a file that is not TDMS
            raise ConfigError(where, "", f"cannot read the TDMS data: {exc.__class__.__name__}: {exc}") from None
        if cols is None:
            cols = [c for c in columns_for(_chambers(chunk), STRUT_COLUMNS) if c in chunk]
            out.write(",".join(cols) + "\n")
        text = [list(map(repr if chunk[c].dtype.kind == "f" else str, chunk[c].tolist())) for c in cols]
        out.write("".join(",".join(row) + "\n" for row in zip(*text)))
        n += len(chunk["t_s"])
    if cols is None:
        load_run(run, keep=lambda name: False)     # the one line that says why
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


def plot_data(data: dict, decimated: dict | None = None) -> dict:
    """What :func:`plot_runs` draws of one run, from its channels as read back (and its
    decimated record, if any: each bin's min and max, after the rows kept): the chambers,
    each drawn channel's :func:`envelope` (SI units), whether it has a finite value, the
    range of each chamber's pressure and setpoint while controlled (the zoom), and the vent
    (first and last time). ``rtctl.analysis.live`` keeps the same while a run goes."""
    dec = decimated if decimated and len(decimated.get("rows", ())) else {}
    names = list(data) or [k[:-4] for k in dec if k.endswith(".min")]
    cols = [c for c in names if plot_channel(c) and c not in ("t_s", "state")]
    t, state = (data["t_s"], data["state"]) if data else (np.empty(0), np.empty(0))
    tb, stb = (np.repeat(dec["t_s.min"], 2), np.repeat(dec["state.max"], 2)) if dec else (np.empty(0), np.empty(0))
    lines, finite = {}, {}
    for c in cols:
        te, ye = envelope(t, data[c]) if data else (t, t)
        yb = np.column_stack([dec[f"{c}.min"], dec[f"{c}.max"]]).ravel() if dec else tb
        lines[c] = (np.concatenate([te, tb]), np.concatenate([ye, yb])) if dec else (te, ye)
        finite[c] = bool(np.isfinite(lines[c][1]).any())
    ctl, ctl_b = controlled(state), controlled(stb)
    zoom = {}
    chambers = [c[: -len(".pressure_pa")] for c in cols if c.endswith(".pressure_pa")]
    for c in chambers:
        both = [data[f"{c}.{k}"][ctl] for k in ("pressure_pa", "setpoint_pa")] if data else []
        both += [lines[f"{c}.{k}"][1][len(lines[f"{c}.{k}"][1]) - len(tb):][ctl_b] for k in ("pressure_pa", "setpoint_pa")]
        both = np.concatenate(both)
        both = both[np.isfinite(both)]
        zoom[c] = (float(both.min()), float(both.max())) if len(both) else None
    t_all = np.concatenate([t, tb])
    vent = np.nonzero(ending(np.concatenate([state, stb])))[0]
    return {"chambers": chambers, "lines": lines, "finite": finite, "zoom": zoom,
            "vent": (float(t_all[vent[0]]), float(dec["t_s.max"][-1] if dec else t[-1])) if len(vent) else None}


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
            summary, data = load_run(r, plot_channel, decimated_ok=True)
            loaded.append((Path(r), summary, plot_data(data, read_run_decimated(r))))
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
            ax.plot(*gauge(lines[f"{c}.pressure_pa"]), color=color, lw=1.0,
                    label=f"{label}: pressure" if label else "pressure")
            ax.plot(*gauge(lines[f"{c}.setpoint_pa"]), color=color if label else "k", lw=0.8,
                    ls="--", label=f"{label}: setpoint" if label else "setpoint")
            ax.set_ylabel(f"{c}\nkgf/cm² gauge")
        for col, ax in extra.items():
            if col in lines:
                scale, unit = (1e3, "stroke\nmm") if col == "stroke_m" else (1.0, "outer loop's\nforce, N")
                ax.plot(lines[col][0], lines[col][1] * scale, lw=0.8, color=color, label=label)
                ax.set_ylabel(unit)
        ax = axes[-2]
        for j, c in enumerate(chambers):
            ax.plot(*lines[f"{c}.command_v"], lw=0.8, color=color, ls=["-", ":", "-.", "--"][j % 4],
                    label=f"{label + ': ' if label else ''}{c}")
        ax.set_ylabel("valve command\nV")
        ax = axes[-1]
        if pd["finite"].get("latency_us"):
            ax.plot(*lines["latency_us"], lw=0.5, color=color, label=label)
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
    dec = (_summary_of(Path(run)).get("recording") or {}).get("decimated")
    if dec:   # what the CSV does not hold: the bins kept once the disk ran low
        print(f"rtctl: {run}: from tick {dec['since_tick']} on, the run kept a decimated record ({dec['bins']} bins, "
              f"{dec['rows']} rows): not in this CSV; it is the group '{DECIMATED}' of its TDMS files",
              file=sys.stderr)
    return 0

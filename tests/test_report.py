"""rtctl export and rtctl plot on a real run folder; bad run folders are one line, exit 2."""

import csv
import io
import json
import subprocess
import sys
from pathlib import Path

import pytest

from rtctl.runtime.record import columns_for, read_run_data

ROOT = Path(__file__).resolve().parents[1]


def rtctl(*args, **kw):
    return subprocess.run([sys.executable, "-m", "rtctl", *args], capture_output=True, text=True, timeout=120, **kw)


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    base = tmp_path_factory.mktemp("rep")
    out = []
    for name in ("fig10_alpha15", "fig10_alpha21"):
        path = base / name
        proc = rtctl("run", "--sim", "--fast", "--experiment", str(ROOT / "config" / "experiments" / f"{name}.yaml"),
                     "--out", str(path))
        assert proc.returncode == 0, proc.stderr
        out.append(path)
    return out


def test_export_writes_every_row_with_a_header(runs, tmp_path):
    run = runs[0]
    data = read_run_data(run / "data.tdms")
    proc = rtctl("export", str(run), "--csv")
    assert proc.returncode == 0, proc.stderr
    rows = list(csv.reader(io.StringIO(proc.stdout)))
    # the figure experiments run on the paper's rig (config/paper.yaml): no strut sensors
    assert rows[0] == columns_for(["upper", "lower"], [])
    assert len(rows) - 1 == len(data["t_s"]) == json.loads((run / "summary.json").read_text())["rows"]
    i = 1234
    assert float(rows[i + 1][rows[0].index("upper.pressure_pa")]) == data["upper.pressure_pa"][i]
    assert int(rows[i + 1][rows[0].index("tick")]) == i
    out = tmp_path / "data.csv"
    proc = rtctl("export", str(run), "--csv", str(out))
    assert proc.returncode == 0 and out.read_text() == "\n".join(",".join(r) for r in rows) + "\n"


def test_plot_of_one_run_and_an_overlay(runs, tmp_path):
    assert (runs[0] / "plot.png").stat().st_size > 10_000          # left by the run itself
    out = tmp_path / "overlay.png"
    proc = rtctl("plot", str(runs[0]), str(runs[1]), "--out", str(out))
    assert proc.returncode == 0, proc.stderr
    head = out.read_bytes()[:24]
    assert head[:8] == b"\x89PNG\r\n\x1a\n"
    width, height = int.from_bytes(head[16:20], "big"), int.from_bytes(head[20:24], "big")
    assert width >= 800 and height >= 600


def test_bad_run_folders_are_one_line_exit_2(tmp_path, runs, cli):
    """export, plot and identify of a missing, an empty, a non-TDMS and a truncated folder:
    exit 2, one line saying what is wrong. Each command once as the process ``python -m
    rtctl`` (on the truncated file), the other cases through the same main() in this process."""
    empty = tmp_path / "empty"
    empty.mkdir()
    (tmp_path / "notdms").mkdir()
    (tmp_path / "notdms" / "data.tdms").write_bytes(b"this is not a TDMS file at all" * 10)
    truncated = tmp_path / "truncated"
    truncated.mkdir()
    (truncated / "data.tdms").write_bytes((runs[0] / "data.tdms").read_bytes()[:40])
    for folder, words in ((tmp_path / "nope", "no such directory"), (empty, "no data.tdms"),
                          (tmp_path / "notdms", "cannot read the TDMS data"), (truncated, "")):
        for cmd in (["export", str(folder), "--csv"], ["plot", str(folder)], ["identify", str(folder)]):
            proc = (rtctl if folder == truncated else cli)(*cmd)
            assert proc.returncode == 2, (cmd, proc.stdout[-300:], proc.stderr[-1000:])
            assert "Traceback" not in proc.stderr and len(proc.stderr.strip().splitlines()) == 1, proc.stderr
            assert words in proc.stderr


def test_a_long_run_is_plotted_from_an_envelope_that_keeps_every_spike():
    """The plot of an hour at 1 kHz draws PLOT_POINTS points per line, not 3.6 million, and
    still shows a one-tick spike and a gap (NaN) where every n-th row would miss them."""
    import numpy as np

    from rtctl.analysis.report import PLOT_POINTS, envelope

    n = 3_600_000
    t = np.arange(n) * 1e-3
    y = np.sin(t)
    y[1_234_567] = 50.0                       # one tick's latency spike
    y[2_000_000:2_010_000] = np.nan           # 10 s unrecorded
    te, ye = envelope(t, y)
    assert len(te) == len(ye) <= PLOT_POINTS
    assert np.nanmax(ye) == 50.0 and np.nanmin(ye) == pytest.approx(-1.0, abs=1e-6)
    gap = (te >= 2000.5) & (te < 2009.5)
    assert gap.any() and np.isnan(ye[gap]).all()
    assert np.all(np.diff(te) >= 0)
    short_t, short_y = t[:100], y[:100]
    assert envelope(short_t, short_y)[1] is short_y          # a short run is drawn as it is

"""A run that lasts for days, end to end (slow): four hours of a service's `end: hold` on the
fast sim, rotated, and rotated runs read as the unrotated run of the same experiment.

`python -m pytest tests/test_long_run.py -m slow` runs them (README "Runs that last for days").
"""

import itertools
import json
import shutil
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from nptdms import TdmsFile

from conftest import as_json, json_close
from rtctl.analysis.metrics import run_metrics
from rtctl.config import load_rig
from rtctl.experiment import load_experiment
from rtctl.runtime.record import GROUP, STATE_CODES, data_files, read_run_data

ROOT = Path(__file__).resolve().parents[1]
SIM = ROOT / "config" / "sim.yaml"

# The default experiment's steps with the piston still, then held until stopped (a service).
SERVICE = f"""kind: experiment
rig: {SIM}
name: service
duration_s: 24
end: hold
start_at: work_point
setpoints:
  all:
    - hold: {{duration_s: 2}}
    - step: {{to: 4.6 kgf/cm2 gauge, duration_s: 3}}
    - step: {{to: 4.2 kgf/cm2 gauge, duration_s: 3}}
    - step: {{to: 4.4 kgf/cm2 gauge, duration_s: 4}}
    - step: {{to: 4.6 kgf/cm2 gauge, duration_s: 4}}
    - step: {{to: 4.2 kgf/cm2 gauge, duration_s: 4}}
    - step: {{to: 4.4 kgf/cm2 gauge, duration_s: 4}}
"""


def rig(tmp_path: Path, recording: str, name: str = "rig.yaml", step_s: str | None = None) -> Path:
    text = SIM.read_text()
    if step_s is not None:       # the sim's integration step (the recording does not care)
        assert "  step_s: 0.0005 " in text
        text = text.replace("  step_s: 0.0005 ", f"  step_s: {step_s} ")
    path = tmp_path / name
    path.write_text(text + f"\nrecording:\n{recording}")
    return path


def rtctl(*args, timeout=3600, **kw):
    return subprocess.run([sys.executable, "-m", "rtctl", *args], capture_output=True, text=True, timeout=timeout,
                          **kw)


def summary(out: Path) -> dict:
    return json.loads((out / "summary.json").read_text())


@pytest.mark.slow
def test_four_hours_of_end_hold_rotate_keep_every_row_and_stop_as_fast_as_one_minute(tmp_path):
    """`rtctl run --sim --fast --duration 14400` of an `end: hold` experiment on a rig that
    rotates every hour: every row is in data-0001.tdms .. data-0005.tdms (each read here by
    npTDMS on its own), `rtctl export` writes exactly those rows, the summary's metrics are
    the read-back's, and the stop (summary.json stop_s) takes at most 10 s, and at most 6 s
    more than the stop of a 1-minute run of the same experiment (a read-back: ~70 s). The sim integrates at 1 ms instead of
    0.5 ms (sim.step_s) to keep the four simulated hours near 15 minutes here."""
    cfg = rig(tmp_path, "  rotate_every_h: 1\n", step_s="0.001")
    exp = tmp_path / "service.yaml"
    exp.write_text(SERVICE)
    short, long_ = tmp_path / "minute", tmp_path / "hours"
    proc = rtctl("run", "--config", str(cfg), "--experiment", str(exp), "--fast", "--duration", "60",
                 "--out", str(short))
    assert proc.returncode == 0, proc.stderr[-2000:]
    started = time.monotonic()
    proc = rtctl("run", "--config", str(cfg), "--experiment", str(exp), "--fast", "--duration", "14400",
                 "--out", str(long_))
    wall = time.monotonic() - started
    assert proc.returncode == 0, proc.stderr[-2000:]
    s, s1 = summary(long_), summary(short)
    print(f"\n4 h run: {wall:.0f} s wall; stop {s['stop_s']:.2f} s, after 1 minute {s1['stop_s']:.2f} s")
    assert s["end_reason"] == "completed" and s["faults"] == [] and s["analysis"] == "complete"
    assert s["timing"]["ticks"] == 14_400_001 and s["rows_dropped"] == 0
    # every row, in the rotated files: ticks 0 .. rows - 1, the vent's rows after the last tick
    files = data_files(long_)
    assert [f.name for f in files] == [f"data-000{k}.tdms" for k in range(1, 6)]
    assert s["recording"]["files"] == [f.name for f in files] and s["recording"]["mode"] == "full"
    raw = [TdmsFile.read(f) for f in files[:1]]             # each a TDMS file on its own: the first...
    assert raw[0].properties["experiment"] == "service" and raw[0].properties["part"] == "1"
    del raw
    ticks = [TdmsFile.read(f)[GROUP]["tick"][:] for f in files]     # ...and every one
    assert [len(t) for t in ticks[:4]] == [3_600_000] * 4
    ticks = np.concatenate(ticks)
    np.testing.assert_array_equal(ticks, np.arange(s["rows"]))
    state = read_run_data(long_, "state".__eq__)["state"]
    vent_rows = int(np.sum(state >= STATE_CODES["venting"])) - 1       # the stopping tick's row is a tick
    assert s["rows"] == s["timing"]["ticks"] + vent_rows
    # the stop does not grow with the run: a stop that read the 2 GB of the four hours back
    # would take about 70 s (README). Seen in CI, 4 hours against 1 minute: 1.22 / 0.70 s,
    # 2.23 / 0.59 s, 2.05 / 1.29 s. The second more is the writer's close of data.tdms
    # (measured 2026-12-22: 0.002 s after a minute, 0.14 s after 20 minutes, the rest of the
    # stop alike): the writer opens the file the Recorder created with O_TRUNC, so ext4
    # (auto_da_alloc) writes the file's dirty pages out at its close, and this VM keeps pages
    # dirty up to 600 s (vm.dirty_expire_centisecs). Bounded by the dirty pages, not the run;
    # kept, as it puts the run's data on its way to the disk when the run ends. The bounds
    # leave that and a loaded disk room, and still tell a read-back apart by 7x.
    assert s["stop_s"] <= 10.0 and s["stop_s"] <= s1["stop_s"] + 6.0, (s["stop_s"], s1["stop_s"])
    assert (long_ / "plot.png").is_file()
    # the summary's metrics, incremental, are the read-back's (sums in another order: 1e-9)
    rigc = load_rig(cfg)
    e = load_experiment(exp, rigc)
    bounds = {n: e.profiles[n].segment_bounds() for n in rigc.chambers}
    preview = {n: rigc.mpc.Hp * rigc.mpc.period_s for n in rigc.chambers}
    keep = {"t_s", "state"} | {f"{n}.{k}" for n in rigc.chambers for k in ("setpoint_pa", "pressure_pa")}
    json_close(as_json(run_metrics(read_run_data(long_, keep.__contains__), bounds, preview)), s["chambers"], rel=1e-9)
    # rtctl export: the rows of the files, each file's read by npTDMS itself
    csv = tmp_path / "hours.csv"
    proc = rtctl("export", str(long_), "--csv", str(csv))
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert proc.stderr.strip() == f"{s['rows']} rows written to {csv}"
    with open(csv) as fh:
        header = fh.readline().strip().split(",")
        for f in files:
            group = TdmsFile.read(f)[GROUP]
            n = len(group["tick"])
            for i in range(0, n, 1 << 20):
                lines = list(itertools.islice(fh, min(1 << 20, n - i)))
                got = np.loadtxt(lines, delimiter=",", ndmin=2)
                for j, name in enumerate(header):
                    np.testing.assert_array_equal(got[:, j], group[name][i: i + len(lines)], err_msg=name)
        assert fh.readline() == ""                         # and no row more
    csv.unlink()                                           # 4.5 GB of the shared /tmp, once it passed
    shutil.rmtree(long_)


@pytest.mark.slow
def test_a_rotated_run_reads_as_the_unrotated_run_of_the_same_experiment(tmp_path):
    """export, plot, transmissibility and identify of a run rotated every 7.2 s are those of
    the same experiment and seed unrotated (the sim is deterministic on simulated time), and
    so are the summaries the recorder's analysis made while each ran."""
    plain, rotated = rig(tmp_path, "  min_free_gb: 0\n", "plain.yaml"), rig(tmp_path, "  rotate_every_h: 0.002\n")
    runs = {}
    for name, duration in (("isolation_active", "30"), ("identify_step", None)):
        for cfg in (plain, rotated):
            out = tmp_path / f"{name}-{cfg.stem}"
            args = ["--duration", duration] if duration else []
            proc = rtctl("run", "--config", str(cfg), "--fast", "--experiment",
                         str(ROOT / "config" / "experiments" / f"{name}.yaml"), *args, "--out", str(out))
            assert proc.returncode == 0, proc.stderr[-2000:]
            runs[name, cfg.stem] = out
    for name in ("isolation_active", "identify_step"):
        a, b = runs[name, "plain"], runs[name, "rig"]
        assert [f.name for f in data_files(a)] == ["data.tdms"] and len(data_files(b)) >= 3
        sa, sb = summary(a), summary(b)
        for key in ("rows", "chambers", "isolation", "timing"):
            if key == "timing":
                sa[key].pop("compute_us"), sb[key].pop("compute_us")
            assert sa[key] == sb[key], key
        ea, eb = rtctl("export", str(a), timeout=300), rtctl("export", str(b), timeout=300)
        assert ea.returncode == eb.returncode == 0 and ea.stdout == eb.stdout and ea.stdout.count("\n") == sa["rows"] + 1
        pa, pb = rtctl("plot", str(a), "--out", str(tmp_path / "a.png")), rtctl("plot", str(b), "--out",
                                                                                   str(tmp_path / "b.png"))
        assert pa.returncode == pb.returncode == 0
        assert (tmp_path / "a.png").read_bytes() == (tmp_path / "b.png").read_bytes()
    ta = rtctl("transmissibility", str(runs["isolation_active", "plain"]), "--json", "--out", str(tmp_path / "t.png"))
    tb = rtctl("transmissibility", str(runs["isolation_active", "rig"]), "--json", "--out", str(tmp_path / "t.png"))
    assert ta.returncode == tb.returncode == 0
    da, db = json.loads(ta.stdout)["runs"][0], json.loads(tb.stdout)["runs"][0]
    da.pop("run"), db.pop("run")
    assert da == db and len(da["frequency_hz"]) > 10
    ia = rtctl("identify", str(runs["identify_step", "plain"]), "--json")
    ib = rtctl("identify", str(runs["identify_step", "rig"]), "--json")
    assert ia.returncode == ib.returncode == 0
    ja, jb = json.loads(ia.stdout), json.loads(ib.stdout)
    ja.pop("run"), jb.pop("run")
    assert ja == jb and set(ja["chambers"]) == {"upper", "lower"}

"""``rtctl sweep``: the files of a grid, the norm, Fig. 8's argmin and trend, bad input,
impossible points, and results that do not depend on the number of workers."""

import argparse
import csv
import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from rtctl import sweep
from rtctl.config import ConfigError
from rtctl.runtime.record import STATE_CODES, read_run_data

ROOT = Path(__file__).resolve().parents[1]
SIM = ROOT / "config" / "sim.yaml"

# 2 s: hold at the work point, then a 0.2 kgf/cm2 step (fig10_alpha21's shape, shorter).
STEP = """kind: experiment
name: sweep-test-step
duration_s: 2
setpoints:
  all:
    - hold: {duration_s: 1}
    - step: {to: 4.6 kgf/cm2 gauge, duration_s: 1}
"""
# The grid of the tests: 2 Hp x 4 alpha, the paper's full setpoint preview (Eq. 37).
GRID = ["--hp", "8,12", "--alpha", "1.0:1.6:4", "--duration", "2", "--preview", "full"]
CSV_HEAD = ["Hp", "Hu", "alpha", "preview_steps", "norm_upper_pa", "norm_lower_pa", "norm_total_pa", "stable",
            "fault"]


def sweep_cli(*args, cwd=None):
    return subprocess.run([sys.executable, "-m", "rtctl.sweep", *args], capture_output=True, text=True, cwd=cwd,
                          timeout=300)


def rows_of(path: Path) -> list[dict]:
    with open(path, newline="") as fh:
        return list(csv.DictReader(fh))


@pytest.fixture(scope="module")
def grid(tmp_path_factory):
    """The same grid in lockstep (1 worker) and one loop per point over 2 workers:
    {1: (process, out folder), 2: (process, out folder)}."""
    tmp = tmp_path_factory.mktemp("sweep")
    exp = tmp / "step.yaml"
    exp.write_text(STEP)
    out = {}
    for w, engine in ((1, "lockstep"), (2, "points")):
        folder = tmp / f"workers{w}"
        proc = sweep_cli("--experiment", str(exp), *GRID, "--workers", str(w), "--engine", engine,
                         "--out", str(folder), cwd=tmp)
        assert proc.returncode == 0, proc.stderr[-2000:]
        out[w] = (proc, folder)
    return out


def test_the_grid_leaves_its_files_with_the_right_rows_and_columns(grid):
    proc, out = grid[2]
    with open(out / "sweep.csv", newline="") as fh:
        assert next(csv.reader(fh)) == CSV_HEAD
    rows = rows_of(out / "sweep.csv")
    assert [(int(r["Hp"]), float(r["alpha"])) for r in rows] == [(h, a) for h in (8, 12) for a in (1.0, 1.2, 1.4, 1.6)]
    assert {r["Hu"] for r in rows} == {"3"} and [int(r["preview_steps"]) for r in rows] == [8] * 4 + [12] * 4
    best = rows_of(out / "best.csv")
    assert list(best[0]) == ["Hp", "Hu", "alpha", "norm_total_pa", "points_ok", "points"]
    assert [int(b["Hp"]) for b in best] == [8, 12] and all(b["points_ok"] == b["points"] == "4" for b in best)
    assert (out / "sweep.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    j = json.loads((out / "sweep.json").read_text())
    assert j["Hp"] == [8, 12] and j["alpha"] == [1.0, 1.2, 1.4, 1.6] and j["Hu"] == 3 and j["preview"] == "full"
    assert len(j["points"]) == 8 and [b["Hp"] for b in j["best"]] == [8, 12]
    t = j["timing"]
    assert t["points"] == 8 and t["workers"] == 2 and t["wall_s"] > 0 and t["grid_s"] > 0
    # The printed table: one row per Hp, the wall time and where the folder is.
    assert f"sweep folder: {out}" in proc.stdout and "wall time" in proc.stdout
    assert [ln.split()[0] for ln in proc.stdout.splitlines() if ln.split() and ln.split()[0] in ("8", "12")] == \
        ["8", "12"]


def test_the_norm_is_finite_and_positive_and_the_total_is_that_of_both_chambers(grid):
    for r in rows_of(grid[2][1] / "sweep.csv"):
        assert r["stable"] == "true" and r["fault"] == ""
        up, lo, total = (float(r[k]) for k in ("norm_upper_pa", "norm_lower_pa", "norm_total_pa"))
        assert all(math.isfinite(v) and v > 0 for v in (up, lo, total))
        assert total == pytest.approx(math.hypot(up, lo), rel=1e-12)
        # a 0.2 kgf/cm2 step (19.6 kPa) tracked over 20 MPC samples: kPa, not Pa nor MPa
        assert 5e3 < up < 1e5


def test_best_alpha_per_hp_is_the_argmin_of_its_row_in_sweep_csv(grid):
    out = grid[2][1]
    rows = rows_of(out / "sweep.csv")
    for b in rows_of(out / "best.csv"):
        mine = [r for r in rows if r["Hp"] == b["Hp"]]
        norms = [float(r["norm_total_pa"]) for r in mine]
        i = int(np.argmin(norms))
        assert float(b["alpha"]) == float(mine[i]["alpha"])
        assert float(b["norm_total_pa"]) == norms[i]


def test_a_longer_horizon_gives_a_smaller_best_alpha_as_in_fig_8(grid):
    # The paper's trend holds on this sim with its command horizon generator (the setpoint
    # previewed over all of Hp, Eq. 37): measured best alpha 1.65 / 1.30 / 1.15 / 1.10 / 1.00
    # for Hp 8 / 10 / 12 / 14 / 16 (alpha 0.9..2.0 by 0.05). On this grid 1.6 and 1.2, with the
    # neighbouring points kPa away, so the order is no accident of noise.
    best = {int(b["Hp"]): float(b["alpha"]) for b in rows_of(grid[2][1] / "best.csv")}
    assert best[12] < best[8], best
    rows = rows_of(grid[2][1] / "sweep.csv")
    for hp in (8, 12):
        norms = {float(r["alpha"]): float(r["norm_total_pa"]) for r in rows if int(r["Hp"]) == hp}
        others = [v for a, v in norms.items() if a != best[hp]]
        assert min(others) - norms[best[hp]] > 500.0, (hp, norms)


def test_results_do_not_depend_on_the_engine_or_the_number_of_workers(grid):
    """Lockstep in one process and a loop per point over two workers: the same files, bit for bit."""
    one, two = grid[1][1], grid[2][1]
    assert (one / "sweep.csv").read_bytes() == (two / "sweep.csv").read_bytes()
    assert (one / "best.csv").read_bytes() == (two / "best.csv").read_bytes()
    t1, t2 = (json.loads((d / "sweep.json").read_text())["timing"] for d in (one, two))
    assert (t1["engine"], t1["workers"], t1["points_alone"]) == ("lockstep", 1, 0)
    assert (t2["engine"], t2["workers"]) == ("points", 2)


def test_a_point_is_the_same_run_as_rtctl_run_fast(grid, tmp_path):
    """The sweep's run of (Hp 8, alpha 1.6) equals ``rtctl run --fast`` of the same override."""
    exp = tmp_path / "point.yaml"
    exp.write_text(STEP + "mpc: {Hp: 8, Hu: 3, alpha: 1.6, preview_steps: 8}\n")
    out = tmp_path / "run"
    proc = subprocess.run([sys.executable, "-m", "rtctl", "run", "--sim", "--fast", "--experiment", str(exp),
                           "--out", str(out)], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr[-2000:]
    d = read_run_data(out / "data.tdms")
    sel = (d["state"] <= STATE_CODES["running"]) & (d["tick"] % 50 == 0)
    row = next(r for r in rows_of(grid[2][1] / "sweep.csv") if r["Hp"] == "8" and float(r["alpha"]) == 1.6)
    for c in ("upper", "lower"):
        e = d[f"{c}.pressure_pa"][sel] - d[f"{c}.setpoint_pa"][sel]
        assert float(row[f"norm_{c}_pa"]) == pytest.approx(float(np.sqrt(np.sum(e ** 2))), rel=1e-9)


SAFETY = "  overrun_window_max: 200\n"      # config/paper.yaml's last safety key: more go after it
TRIPS = [
    # A pressure limit 0.008 kgf/cm2 above the step's target: the points that overshoot it
    # trip over_pressure, the others do not.
    pytest.param("paper.yaml", [("max_pressure: 5.8 kgf/cm2 gauge", "max_pressure: 4.608 kgf/cm2 gauge")], "",
                 "over_pressure: ", marks=pytest.mark.slow),
    # The sensors' range ending just above the step's target: a reading the card clips to
    # its rail trips sensor_range (Safety trips AT the rail: the lockstep check must too).
    ("paper.yaml", [("pressure_range: [0 kPa abs, 1000 kPa abs]", "pressure_range: [0 kPa abs, 553.5 kPa abs]")], "",
     "sensor_range: "),
    # The piston driven 16 mm, past the strut's 15 mm stroke limit (the LVDT, shared by
    # every point): each point trips 'stroke' at the same tick.
    pytest.param("sim.yaml", [], "motion: {kind: sinusoid, amplitude_mm: 16.0, frequency_hz: 1.0, start_s: 0.5}\n",
                 "stroke: ", marks=pytest.mark.slow),
    # A rate limit (3e5 Pa/s) that the step's fastest responses exceed.
    pytest.param("paper.yaml", [(SAFETY, SAFETY + "  max_rate_pa_per_s: 3.0e5\n")], "", "sensor_rate: ",
                 marks=pytest.mark.slow),
    # No noise: a reading unchanged for 0.2 s while its valve moves 0.1 mV is 'stuck'.
    pytest.param("paper.yaml", [(SAFETY, SAFETY + "  stuck_time_s: 0.2\n  stuck_valve_move_v: 0.0001\n"),
                                ("noise_pa: 150.0", "noise_pa: 0.0")], "", "sensor_stuck: ", marks=pytest.mark.slow),
    # Commands limited to 3.5-6.5 V and a tracking limit of 0.02 kgf/cm2 for 0.15 s: the
    # points whose valve stays saturated off the setpoint that long trip 'tracking'.
    pytest.param("paper.yaml", [(SAFETY, SAFETY + "  tracking_error: 0.02 kgf/cm2\n  tracking_time_s: 0.15\n"),
                                ("limits_v: [0.0, 10.0]", "limits_v: [3.5, 6.5]")], "", "tracking: ",
                 marks=pytest.mark.slow),
]


@pytest.mark.parametrize("rig, changes, extra, fault", TRIPS,
                         ids=["over_pressure", "sensor_rail", "stroke", "sensor_rate", "sensor_stuck", "tracking"])
def test_points_a_safety_check_trips_on_run_on_their_own_and_give_the_same_rows(rig, changes, extra, fault, tmp_path):
    """In lockstep, the points a check could trip on run on their own: the same files as one
    loop per point, fault rows and norms alike."""
    text = (ROOT / "config" / rig).read_text()
    for a, b in changes:
        assert a in text
        text = text.replace(a, b)
    tight = tmp_path / "tight.yaml"
    tight.write_text(text)
    exp = tmp_path / "step.yaml"
    exp.write_text(STEP + extra)
    out = {}
    for engine in ("lockstep", "points"):
        out[engine] = tmp_path / engine
        proc = sweep_cli("--config", str(tight), "--experiment", str(exp), "--hp", "4,8,12", "--alpha", "1:3:5",
                         "--duration", "2", "--engine", engine, "--workers", "2", "--out", str(out[engine]))
        assert proc.returncode == 0, proc.stderr[-2000:]
    rows = rows_of(out["lockstep"] / "sweep.csv")
    tripped = [r for r in rows if r["fault"]]
    assert tripped and all(r["fault"].startswith(fault) for r in tripped), {r["fault"][:40] for r in rows}
    assert fault == "stroke: " or len(tripped) < len(rows)          # a mix, but for the shared stroke
    assert all(r["norm_total_pa"] == "inf" for r in tripped)
    assert (out["lockstep"] / "sweep.csv").read_bytes() == (out["points"] / "sweep.csv").read_bytes()
    t = json.loads((out["lockstep"] / "sweep.json").read_text())["timing"]
    assert t["engine"] == "lockstep" and t["points_alone"] == len(tripped)


def test_an_experiment_that_cannot_run_in_lockstep_runs_one_loop_per_point(tmp_path):
    """mpc.solver qp (limit_qp.yaml): the lockstep sweep says why and runs the points engine."""
    exp = ROOT / "config" / "experiments" / "limit_qp.yaml"
    out = tmp_path / "out"
    proc = sweep_cli("--experiment", str(exp), "--hp", "8", "--alpha", "1,2", "--duration", "1", "--workers", "2",
                     "--out", str(out))
    assert proc.returncode == 0, proc.stderr[-2000:]
    t = json.loads((out / "sweep.json").read_text())["timing"]
    assert (t["engine"], t["workers"], t["points_alone"]) == ("points", 2, 2)
    assert "qp" in t["lockstep_refused"]
    assert all(r["fault"] == "" for r in rows_of(out / "sweep.csv"))


def test_a_lockstep_grid_split_over_two_processes_gives_the_same_rows(grid, tmp_path, monkeypatch):
    """Below sweep.LOCKSTEP_MIN_POINTS a grid stays in one process; with the minimum lowered,
    the test grid's 8 points split into two lockstep grids, one in a spawned worker: the
    same sweep.csv as the one-process run of the fixture."""
    monkeypatch.setattr(sweep, "LOCKSTEP_MIN_POINTS", 4)
    exp = tmp_path / "step.yaml"
    exp.write_text(STEP)
    p = argparse.ArgumentParser()
    sweep.add_arguments(p)
    spec = sweep.prepare_sweep(p.parse_args(["--experiment", str(exp), *GRID, "--workers", "2"]))
    result = sweep.run_sweep(spec)
    assert (result["timing"]["workers"], result["timing"]["chunks"]) == (2, 2)
    result["timing"]["wall_s"] = 1.0
    sweep.write_outputs(result, tmp_path)
    assert (tmp_path / "sweep.csv").read_bytes() == (grid[1][1] / "sweep.csv").read_bytes()


def test_invalid_unstable_and_faulted_points_are_rows_that_say_why(tmp_path):
    # The upper chamber with 0.5 s (10 MPC steps) of dead time: Hp 8 cannot see a move's
    # effect (nominal pole at 1); Hp 2 with Hu 3 is impossible; Hp 12 runs into a dropout.
    exp = tmp_path / "bad-points.yaml"
    exp.write_text(STEP + "chambers:\n  upper: {model: {source: physics, dead_time_s: 0.5}}\n"
                   "faults:\n  - {kind: sensor_dropout, at_s: 1.5, duration_s: 0.1, chamber: lower}\n")
    out = tmp_path / "out"
    proc = sweep_cli("--experiment", str(exp), "--hp", "2,8,12", "--alpha", "1,2", "--duration", "2",
                     "--workers", "2", "--out", str(out))
    assert proc.returncode == 0, proc.stderr[-2000:]
    rows = rows_of(out / "sweep.csv")
    assert len(rows) == 6 and all(r["norm_total_pa"] == "inf" for r in rows)
    by_hp = {h: [r for r in rows if r["Hp"] == h] for h in ("2", "8", "12")}
    assert all(r["fault"].startswith("invalid: mpc.Hu: must be <= mpc.Hp (2)") and r["stable"] == ""
               for r in by_hp["2"])
    assert all(r["fault"].startswith("unstable:") and r["stable"] == "false" for r in by_hp["8"])
    assert all(r["fault"].startswith("sensor_invalid:") and r["stable"] == "true" for r in by_hp["12"])
    j = json.loads((out / "sweep.json").read_text())
    assert all(p["norm_total_pa"] is None for p in j["points"])
    assert all(b["alpha"] is None and b["points_ok"] == 0 for b in j["best"])
    assert all(b["alpha"] == "" for b in rows_of(out / "best.csv"))


BAD = [
    (["--hp", "8,,12"], "--hp"),
    (["--hp", "8;12"], "--hp"),
    (["--hp", "0,8"], "--hp"),
    (["--hp", "8,8"], "--hp"),
    (["--alpha", "1:3"], "--alpha"),
    (["--alpha", "0:2:5"], "--alpha"),
    (["--alpha", "2:1:5"], "--alpha"),
    (["--alpha", "1.5,-2"], "--alpha"),
    (["--alpha", "1,nan"], "--alpha"),
    (["--hu", "0"], "--hu"),
    (["--workers", "0"], "--workers"),
    (["--workers", "two"], "--workers"),
    (["--duration", "-1"], "--duration"),
    (["--preview", "most"], "--preview"),
    (["--engine", "fast"], "--engine"),
    (["--experiment", "no-such-experiment.yaml"], "no such file"),
    (["--config", "no-such-rig.yaml"], "no such file"),
    (["--config", str(ROOT / "config" / "rig.yaml")], "sim rig config"),
    (["--experiment", str(SIM)], "expected an experiment"),
]


@pytest.mark.parametrize("args, says", BAD, ids=[" ".join(a) for a, _ in BAD])
def test_bad_input_is_one_line_and_exit_2_before_anything_runs(args, says, tmp_path, capsys):
    out = tmp_path / "out"
    assert sweep.main([*args, "--out", str(out)]) == 2
    cap = capsys.readouterr()
    assert cap.out == "" and len(cap.err.strip().splitlines()) == 1, cap.err
    assert cap.err.startswith("rtctl: ") and says in cap.err
    assert not out.exists()


def test_bad_input_raises_config_error_for_the_cli(tmp_path):
    import argparse

    p = argparse.ArgumentParser()
    sweep.add_arguments(p)
    with pytest.raises(ConfigError, match="--alpha: must be > 0"):
        sweep.sweep_main(p.parse_args(["--alpha=-1,2", "--out", str(tmp_path / "o")]))


def test_rtctl_sweep_from_the_cli():
    from rtctl.cli import build_parser

    sub = next(a for a in build_parser()._actions if a.dest == "command")
    assert "sweep" in sub.choices, "rtctl sweep is not a command of rtctl/cli.py"
    proc = subprocess.run([sys.executable, "-m", "rtctl", "sweep", "--hp", "0"], capture_output=True, text=True)
    assert proc.returncode == 2 and proc.stderr.strip() == "rtctl: rtctl sweep: --hp: must be >= 1, got 0"


def test_the_list_syntax():
    assert sweep.parse_hp("8, 10,12") == (8, 10, 12)
    assert sweep.parse_alpha("1:3:5") == (1.0, 1.5, 2.0, 2.5, 3.0)
    assert sweep.parse_alpha("2:2:1") == (2.0,) and sweep.parse_alpha("1.5,2.1") == (1.5, 2.1)
    assert len(sweep.parse_alpha(sweep.DEFAULT_ALPHA)) == 40 and len(sweep.parse_hp(sweep.DEFAULT_HP)) == 5
    assert sweep.parse_preview("full") == "full" and sweep.parse_preview("3") == 3


@pytest.mark.slow                  # two sweeps of 3 s runs: the default set keeps under 5 minutes
def test_a_moving_piston_with_velocity_compensation_gives_the_same_rows_in_lockstep(tmp_path):
    """Fig. 15's experiment (the piston driven 2 mm at 1 Hz, velocity compensation on, the
    velocity sensor read every tick) on the paper's rig: the two engines' files are equal."""
    exp = ROOT / "config" / "experiments" / "fig15_vc.yaml"
    out = {}
    for engine in ("lockstep", "points"):
        out[engine] = tmp_path / engine
        proc = sweep_cli("--config", str(ROOT / "config" / "paper.yaml"), "--experiment", str(exp), "--hp", "8,16",
                         "--alpha", "1,3", "--duration", "3", "--engine", engine, "--out", str(out[engine]))
        assert proc.returncode == 0, proc.stderr[-2000:]
    rows = rows_of(out["lockstep"] / "sweep.csv")
    assert len(rows) == 4 and all(r["fault"] == "" and 1e3 < float(r["norm_total_pa"]) < 1e5 for r in rows)
    assert (out["lockstep"] / "sweep.csv").read_bytes() == (out["points"] / "sweep.csv").read_bytes()
    assert json.loads((out["lockstep"] / "sweep.json").read_text())["timing"]["points_alone"] == 0

"""Open-loop experiments and rtctl identify: the fitted model is the chamber's."""

import json
import re
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
SIM = ROOT / "config" / "sim.yaml"


def rtctl(*args, **kw):
    return subprocess.run([sys.executable, "-m", "rtctl", *args], capture_output=True, text=True, timeout=180, **kw)


@pytest.fixture(scope="module")
def step_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("id") / "run"
    proc = rtctl("run", "--sim", "--fast", "--experiment", str(ROOT / "config/experiments/identify_step.yaml"),
                 "--out", str(out))
    assert proc.returncode == 0, proc.stderr
    return out


def test_an_open_loop_run_follows_the_commands(step_run):
    from rtctl.runtime.record import read_run_data
    d = read_run_data(step_run / "data.tdms")
    s = json.loads((step_run / "summary.json").read_text())
    assert s["open_loop"] is True and s["end_reason"] == "completed"
    lin = json.loads(rtctl("linearize", str(SIM), "--json").stdout)["chambers"]["upper"]
    u = d["upper.command_v"]
    assert u[1000] == pytest.approx(lin["u0"]) and u[3000] == pytest.approx(lin["u0"] + 0.05)
    assert u[13000] == pytest.approx(lin["u0"] - 0.05)


def test_identify_recovers_the_linearised_model(step_run):
    proc = rtctl("identify", str(step_run), "--json")
    assert proc.returncode == 0, proc.stderr
    out = json.loads(proc.stdout)["chambers"]
    lin = json.loads(rtctl("linearize", str(SIM), "--json").stdout)["chambers"]
    for n in ("upper", "lower"):
        assert len(out[n]["steps"]) == 4
        assert out[n]["K_pa_per_v"] == pytest.approx(lin[n]["K"], rel=0.02)
        assert out[n]["T_s"] == pytest.approx(lin[n]["T"], rel=0.03)
        assert out[n]["dead_time_s"] < 0.02          # the valve's 5 ms lag, no real dead time
        assert out[n]["u0_v"] == pytest.approx(lin[n]["u0"], abs=1e-6)
        # The asymmetry NOTES describes, small-step version: the chamber's gain is lower on
        # the charging side of u0 (the two steps between u0 and u0 + 0.05 V) than on the
        # exhausting side (between u0 - 0.05 V and u0).
        mid = lambda s: s["u_before_v"] + s["du_v"] / 2 - lin[n]["u0"]
        above = [s["K_pa_per_v"] for s in out[n]["steps"] if mid(s) > 0]
        below = [s["K_pa_per_v"] for s in out[n]["steps"] if mid(s) < 0]
        assert len(above) == len(below) == 2 and max(above) < min(below)


def test_the_printed_block_pastes_into_a_rig_config_that_checks(step_run, tmp_path):
    proc = rtctl("identify", str(step_run))
    assert proc.returncode == 0
    models = dict(re.findall(r"^  (\w+):\n    (model: \{.*\})$", proc.stdout, re.M))
    assert set(models) == {"upper", "lower"}
    text = SIM.read_text()
    for n, line in models.items():
        text = re.sub(rf"(  {n}:\n(?:    .*\n)*?)    model: \{{source: physics\}}", rf"\g<1>    {line}", text)
    assert text.count("source: first_order") == 2
    path = tmp_path / "rig.yaml"
    path.write_text(text)
    check = rtctl("check", str(path))
    assert check.returncode == 0, check.stderr
    gains = json.loads(rtctl("gains", str(path), "--json").stdout)
    assert gains["chambers"]["upper"]["stable"] is True


def test_identify_refuses_a_closed_loop_run_and_a_non_run(tmp_path):
    out = tmp_path / "closed"
    assert rtctl("run", "--sim", "--fast", "--duration", "3", "--out", str(out)).returncode == 0
    proc = rtctl("identify", str(out))
    assert proc.returncode == 2 and "not an open-loop run" in proc.stderr and len(proc.stderr.splitlines()) == 1
    proc = rtctl("identify", str(tmp_path))
    assert proc.returncode == 2 and "not a run folder" in proc.stderr

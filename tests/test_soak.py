"""``rtctl soak`` (rtctl.soak): a short soak of the real-time daemon on the sim passes and
reports every key; bad input is one line and exit 2, with no daemon started."""

import argparse
import json
import subprocess
import sys
from pathlib import Path

import pytest
import yaml

from rtctl.experiment import load_experiment
from rtctl.soak import REPORT_KEYS, add_arguments, experiment_yaml, soak_main
from rtctl.soak import main as soak_process_main

ROOT = Path(__file__).resolve().parents[1]
SIM = ROOT / "config" / "sim.yaml"


def soak(*args, timeout=180):
    return subprocess.run([sys.executable, "-m", "rtctl.soak", *args], capture_output=True, text=True,
                          timeout=timeout)


def test_the_generated_experiment_is_valid_and_fills_the_duration(tmp_path):
    path = tmp_path / "soak.yaml"
    path.write_text(experiment_yaml(SIM, 61.5))
    e = load_experiment(path)
    assert e.duration_s == pytest.approx(61.5) and e.spec.motion is not None
    kinds = {next(iter(seg)) for seg in yaml.safe_load(path.read_text())["setpoints"]["all"]}
    assert {"hold", "step", "ramp", "sine"} <= kinds


@pytest.mark.slow
def test_a_half_minute_soak_passes_and_reports_every_key(tmp_path):
    out, report = tmp_path / "run", tmp_path / "report.json"
    proc = soak("--minutes", "0.5", "--out", str(out), "--json", str(report))
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-2000:]
    assert "PASSED" in proc.stdout
    r = json.loads(report.read_text())
    assert set(REPORT_KEYS) <= set(r)
    assert r["passed"] is True and r["failures"] == [] and r["faults"] == []
    assert r["end_reason"] == "signal" and r["daemon_exit"] == 0
    assert r["ticks"] >= 25_000                                  # ~30 s at 1 kHz
    assert r["rows_file"] == r["rows_summary"] == r["rows_expected"] >= r["ticks"]
    assert r["rss_start_kb"] > 0 and r["rss_growth_kb"] <= 5 * 1024
    assert r["status_queries"] >= 5 and r["status_failures"] == 0 and "running" in r["status_states"]
    assert set(r["status_states"]) <= {"starting", "running"}
    assert r["file_bytes"] == (out / "data.tdms").stat().st_size > 0


BAD_SOAK = [
    (["--minutes", "0"], "--minutes"),
    (["--minutes", "nan"], "--minutes"),
    (["--minutes", "abc"], "--minutes"),
    (["--minutes", "1", "--status-every", "-1"], "--status-every"),
    (["--minutes", "1", "--config", str(ROOT / "config" / "rig.yaml")], "the soak runs on the sim"),
    (["--minutes", "1", "--config", "/nonexistent/rig.yaml"], "/nonexistent/rig.yaml"),
]


@pytest.mark.parametrize("args, words", BAD_SOAK)
def test_bad_input_is_one_line_and_exit_2(tmp_path, args, words, capsys):
    """A bad soak option or config: exit 2, the last line names it, no run (the first case as
    the process ``python -m rtctl.soak``, the others through its main() in this process)."""
    out = tmp_path / "run"
    if args == BAD_SOAK[0][0]:
        proc = soak(*args, "--out", str(out), timeout=60)
    else:
        status = soak_process_main([*args, "--out", str(out)])
        proc = subprocess.CompletedProcess(args, status, *capsys.readouterr())
    assert proc.returncode == 2 and "Traceback" not in proc.stderr, proc.stderr
    assert words in proc.stderr.strip().splitlines()[-1]
    assert not (out / "data.tdms").exists()


def test_soak_main_in_process_refuses_an_out_folder_holding_a_run(tmp_path, capsys):
    out = tmp_path / "run"
    out.mkdir()
    (out / "data.tdms").write_bytes(b"")
    p = argparse.ArgumentParser()
    add_arguments(p)
    assert soak_main(p.parse_args(["--minutes", "1", "--out", str(out)])) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "already holds a run" in err[0]

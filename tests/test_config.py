"""Rig config validation: every class of bad input gives one line, the key path, exit 2."""

import subprocess
import sys
from pathlib import Path

import pytest
import yaml

from rtctl.cli import main
from rtctl.config import load_rig
from rtctl.units import KGF_CM2, P_ATM, parse_pressure

ROOT = Path(__file__).resolve().parents[1]
SIM = ROOT / "config" / "sim.yaml"


def write(tmp_path: Path, text: str, name: str = "rig.yaml") -> Path:
    path = tmp_path / name
    path.write_text(text)
    return path


def edited(old: str, new: str) -> str:
    text = SIM.read_text()
    assert text.count(old) == 1, f"fixture text {old!r} not unique in sim.yaml"
    return text.replace(old, new)


def line_no(text: str, fragment: str) -> int:
    return next(i for i, line in enumerate(text.splitlines(), 1) if fragment in line)


def check(capsys, path: Path) -> tuple[int, str]:
    status = main(["check", str(path)])
    err = capsys.readouterr().err.strip()
    return status, err


def test_shipped_sim_config_is_valid(capsys):
    assert main(["check", str(SIM)]) == 0
    out = capsys.readouterr().out
    assert "rig config 'sim-isolator' OK" in out and "2 chamber(s)" in out


def test_pressures_are_parsed_to_pascal_absolute():
    cfg = load_rig(SIM)
    assert cfg.chambers["upper"].work_point == pytest.approx(4.4 * KGF_CM2 + P_ATM)
    assert cfg.gas.supply == pytest.approx(6.0 * KGF_CM2 + P_ATM)
    assert parse_pressure("533 kPa abs") == pytest.approx(533e3)
    assert parse_pressure("1 bar gauge", p_atm=95000.0) == pytest.approx(195000.0)


# (old text, new text, key path expected in the message, words of what is allowed)
CASES = {
    "unknown key (typo)": ("  rho: 1.0", "  roh: 1.0", "mpc.roh", "unknown key; allowed here: period_s, Hp, Hu"),
    "nan": ("  alpha: 2.0", "  alpha: .nan", "mpc.alpha", "finite number"),
    "inf": ("  q: 1.5", "  q: .inf", "mpc.q", "finite number"),
    "wrong type (string)": ("  Hp: 16", "  Hp: sixteen", "mpc.Hp", "valid integer"),
    "wrong type (float for int)": ("  Hu: 3", "  Hu: 3.5", "mpc.Hu", "valid integer"),
    "Hu > Hp": ("  Hu: 3", "  Hu: 20", "mpc.Hu", "must be <= mpc.Hp (16), got 20"),
    "Hp < 1": ("  Hp: 16", "  Hp: 0", "mpc.Hp", "greater than or equal to 1"),
    "rho <= 0": ("  rho: 1.0", "  rho: 0.0", "mpc.rho", "greater than 0"),
    "alpha <= 0": ("  alpha: 2.0", "  alpha: -1.5", "mpc.alpha", "greater than 0"),
    "period not a multiple": ("  period_s: 0.05 ", "  period_s: 0.0505 ", "mpc.period_s",
                              "whole multiple of the loop period (0.001 s"),
    "pressure without reference": ("  supply: 6.0 kgf/cm2 gauge", "  supply: 6.0 kgf/cm2", "gas.supply",
                                   "'4.4 kgf/cm2 gauge' or '533 kPa abs'"),
    "pressure as a bare number": ("  supply: 6.0 kgf/cm2 gauge", "  supply: 600000", "gas.supply", "reference: abs or gauge"),
    "list where a mapping belongs": ("  rate_hz: 1000 ", "  rate_hz: [1000] ", "loop.rate_hz", "valid number"),
    "spin longer than half the period": ("  timing: on_demand\n", "  timing: on_demand\n  spin_us: 600\n",
                                         "loop.spin_us", "less than half the loop period (500 us"),
    "bad enum": ("backend: sim", "backend: simulated", "backend", "'sim' or 'ni'"),
    "bad model source": ("    model: {source: physics}\n    limits_v: [0.0, 10.0]\n    sensor: {channel: ai0",
                         "    model: {source: guess}\n    limits_v: [0.0, 10.0]\n    sensor: {channel: ai0",
                         "chambers.upper.model.source", "must be one of: physics, first_order, state_space"),
    "channel used twice": ("channel: ai1,", "channel: ai0,", "chambers.lower.sensor.channel", "already used"),
    "dead time not a multiple": ("    model: {source: physics}\n    limits_v: [0.0, 10.0]\n    sensor: {channel: ai1",
                                 "    model: {source: physics, dead_time_s: 0.07}\n    limits_v: [0.0, 10.0]\n    sensor: {channel: ai1",
                                 "chambers.lower.model.dead_time_s", "whole multiple of mpc.period_s"),
}


@pytest.mark.parametrize("case", list(CASES))
def test_each_error_class_is_one_line_with_file_line_and_key_path(tmp_path, capsys, case):
    old, new, keypath, allowed = CASES[case]
    text = edited(old, new)
    path = write(tmp_path, text)
    status, err = check(capsys, path)
    assert status == 2
    assert len(err.splitlines()) == 1, err
    assert f"{path}:" in err and f" {keypath}: " in err, err
    assert allowed in err, err
    # The line number points at the offending key: the line the edit changed.
    original = SIM.read_text().splitlines()
    expected = next(i for i, (a, b) in enumerate(zip(original, text.splitlines()), 1) if a != b)
    assert f"{path}:{expected}:" in err, (err, expected)


def test_missing_key_names_it(tmp_path, capsys):
    data = yaml.safe_load(SIM.read_text())
    del data["mpc"]["Hp"]
    status, err = check(capsys, write(tmp_path, yaml.safe_dump(data)))
    assert status == 2 and "mpc.Hp: required key is missing" in err


def test_invalid_yaml_and_missing_file(tmp_path, capsys):
    status, err = check(capsys, write(tmp_path, "mpc: {Hp: 3\nloop: ]\n"))
    assert status == 2 and "not valid YAML" in err and len(err.splitlines()) == 1
    status, err = check(capsys, tmp_path / "nope.yaml")
    assert status == 2 and "nope.yaml: no such file" in err
    status, err = check(capsys, write(tmp_path, "- a\n- b\n"))
    assert status == 2 and "expected a mapping" in err


def test_ni_backend_needs_its_section(tmp_path, capsys):
    status, err = check(capsys, write(tmp_path, edited("backend: sim", "backend: ni")))
    assert status == 2 and " ni: required when backend is 'ni'" in err


def test_check_as_a_process_prints_no_traceback(tmp_path):
    path = write(tmp_path, edited("  rho: 1.0", "  rho: .nan"))
    proc = subprocess.run([sys.executable, "-m", "rtctl", "check", str(path)], capture_output=True, text=True)
    assert proc.returncode == 2
    assert "Traceback" not in proc.stderr
    assert proc.stderr.strip().splitlines() == [f"rtctl: {path}:{line_no(path.read_text(), 'rho:')}: "
                                                "mpc.rho: must be a finite number, got nan"]

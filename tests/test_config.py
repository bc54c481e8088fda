"""Rig config validation: every class of bad input gives one line, the key path, exit 2."""

import re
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
    "Hp impossibly long": ("  Hp: 16", "  Hp: 4734395114", "mpc.Hp", "less than or equal to 500"),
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
    "helpers not below the loop": ("  timing: on_demand\n", "  timing: on_demand\n  helper_priority: 80\n",
                                   "loop.helper_priority", "must be below loop.priority (80), got 80"),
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


# --------------------------------------------------------------------------- YAML as engineers write it
def test_a_key_given_twice_is_refused_naming_it_and_both_lines(tmp_path, capsys):
    text = edited("  period_s: 0.05 ", "  period_s: 0.05\n  period_s: 0.1 ")
    path = write(tmp_path, text)
    status, err = check(capsys, path)
    first, second = line_no(text, "period_s: 0.05"), line_no(text, "period_s: 0.1")
    assert status == 2 and len(err.splitlines()) == 1
    assert err == (f"rtctl: {path}:{second}: mpc.period_s: given twice, at lines {first} and {second}; give each "
                   "key once (YAML would silently keep the last)")


def test_a_key_given_twice_anywhere_is_refused(tmp_path, capsys):
    # deep in a flow mapping, and at the top level (a whole section twice)
    text = edited("output: {channel: ao0, safe_v: 0.0, rest_v: 5.0}", "output: {channel: ao0, safe_v: 0.0, safe_v: 1.0}")
    status, err = check(capsys, write(tmp_path, text))
    assert status == 2 and "chambers.upper.output.safe_v: given twice" in err
    status, err = check(capsys, write(tmp_path, SIM.read_text() + "\nmpc: {Hp: 12, Hu: 3, alpha: 2.0}\n"))
    assert status == 2 and " mpc: given twice, at lines " in err


def test_experiments_refuse_a_key_given_twice_too(tmp_path, capsys):
    path = write(tmp_path, f"kind: experiment\nrig: {SIM}\nname: x\nduration_s: 4\nduration_s: 8\n"
                           "setpoints:\n  all:\n    - hold: {duration_s: 1}\n", "exp.yaml")
    status = main(["check", str(path)])
    err = capsys.readouterr().err
    assert status == 2 and f"{path}:5: duration_s: given twice, at lines 4 and 5" in err


@pytest.mark.parametrize("old,new,get,want", [
    ("  period_s: 0.05 ", "  period_s: 5e-2 ", lambda c: c.mpc.period_s, 0.05),
    ("  step_s: 0.0005 ", "  step_s: 5E-4 ", lambda c: c.sim.step_s, 5e-4),
    ("  rate_hz: 1000 ", "  rate_hz: 1e3 ", lambda c: c.loop.rate_hz, 1000.0),
    ("  damping_n_s_per_m: 141.0", "  damping_n_s_per_m: 1.41e+2", lambda c: c.strut.damping_n_s_per_m, 141.0),
    ("limits_v: [0.0, 10.0]\n    sensor: {channel: ai0", "limits_v: [0.0, 1e1]\n    sensor: {channel: ai0",
     lambda c: c.chambers["upper"].limits_v[1], 10.0),
    ("  noise_pa: 150.0 ", "  noise_pa: 1.5e2 ", lambda c: c.sim.noise_pa, 150.0),
])
def test_scientific_notation_is_a_number_everywhere(tmp_path, old, new, get, want):
    cfg = load_rig(write(tmp_path, edited(old, new)))
    assert get(cfg) == pytest.approx(want) and isinstance(get(cfg), float)


def test_scientific_notation_in_an_experiment(tmp_path):
    from rtctl.experiment import load_experiment

    path = write(tmp_path, f"kind: experiment\nrig: {SIM}\nname: x\nisolation: {{skyhook_n_s_per_m: 8.5e2, geophone_extend_to_hz: 0.2}}\n"
                           "excitation: {kind: random, rms_m_s2: 2e-1, band_hz: [5e-1, 2e1], duration_s: 1e1}\n",
                 "exp.yaml")
    e = load_experiment(path)
    assert e.isolation.skyhook_n_s_per_m == 850.0 and e.duration_s == pytest.approx(10.0)
    assert e.base.acceleration_rms(e.base.start_s + 2.5, e.base.end_s - 2.5) == pytest.approx(0.2, rel=0.15)  # between the fades


# --------------------------------------------------------------------------- the strut
STRUT_CASES = {
    "payload the work points do not carry": ("  payload_kg: 110.0", "  payload_kg: 120.0", "strut.payload_kg",
                                             "the work points carry 110.00 kg at mid-stroke"),
    "stroke limit beyond the end stops": ("  max_stroke_mm: 15.0", "  max_stroke_mm: 25.0", "limits.max_stroke_mm",
                                          "must be below strut.stroke_limit_mm (20 mm"),
    "end stops beyond the chamber": ("  stroke_limit_mm: 20.0", "  stroke_limit_mm: 150.0", "strut.stroke_limit_mm",
                                     "half the shortest chamber length"),
    "area and length both": ("    area_cm2: 50.0\n", "    area_cm2: 50.0\n    half_length_mm: 19.0\n",
                             "chambers.lower.area_cm2", "exactly one of the two"),
    "a sensor's gain of 0": ("  gain_mm_per_v: 2.5", "  gain_mm_per_v: 0", "stroke.gain_mm_per_v", "must not be 0"),
    "a sensor on a used channel": ("  channel: ai5", "  channel: ai4", "stroke.channel", "already used by base_accel"),
}


@pytest.mark.parametrize("case", list(STRUT_CASES))
def test_the_struts_errors_are_one_line_with_the_key_path(tmp_path, capsys, case):
    old, new, keypath, words = STRUT_CASES[case]
    status, err = check(capsys, write(tmp_path, edited(old, new)))
    assert status == 2 and len(err.splitlines()) == 1, err
    assert f" {keypath}: " in err and words in err, err


def test_max_stroke_needs_the_lvdt(tmp_path, capsys):
    text = re.sub(r"stroke:  .*\n  channel: ai5\n  gain_mm_per_v: 2.5\n", "", SIM.read_text())
    text = re.sub(r"\nstroke:[^\n]*\n  channel: ai5\n  gain_mm_per_v: 2.5[^\n]*\n", "\n", text)
    assert "channel: ai5" not in text
    status, err = check(capsys, write(tmp_path, text))
    assert status == 2 and "limits.max_stroke_mm: needs a stroke sensor" in err


@pytest.mark.parametrize("body", ["a: &x [*x]\n",                                   # an alias inside itself
                                  "loop: {rate_hz: &a [x, x, x, x, x, x, x, x]}\nname: [*a, *a, *a, *a, *a, *a]\n"])
def test_aliases_that_recurse_or_multiply_are_one_line(tmp_path, capsys, body):
    status, err = check(capsys, write(tmp_path, "kind: rig\n" + body))
    assert status == 2 and len(err.splitlines()) == 1 and len(err) < 400, err

"""The control-core commands as a user runs them: linearize and gains, human and JSON."""

import json
import math
import subprocess
import sys
from pathlib import Path

import pytest

from hal.physics import KGF_CM2

ROOT = Path(__file__).resolve().parents[1]
SIM = ROOT / "config" / "sim.yaml"


def rtctl(*args, cwd=None):
    return subprocess.run([sys.executable, "-m", "rtctl", *args], capture_output=True, text=True, cwd=cwd)


def test_gains_json_from_another_folder_has_exactly_the_documented_keys(tmp_path, cli):
    proc = rtctl("gains", str(SIM), "--json", cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr
    out = json.loads(proc.stdout)
    assert set(out) == {"chambers"} and set(out["chambers"]) == {"upper", "lower"}
    g = out["chambers"]["upper"]
    assert set(g) == {"Ts", "A", "B", "C", "Hp", "Hu", "Q", "R", "km", "Psi", "Upsilon", "Theta", "poles", "stable"}
    assert g["Ts"] == 0.05 and g["Hp"] == 16 and g["Hu"] == 3
    # The erratum: the discrete pole is exp(-Ts/T) of the linearised chamber, not -1.39.
    lin = json.loads(cli("linearize", SIM, "--json").stdout)["chambers"]["upper"]      # (in this process)
    assert g["A"] == [[pytest.approx(math.exp(-0.05 / lin["T"]), rel=1e-9)]]
    assert g["B"] == [[pytest.approx(lin["K"] * (1 - math.exp(-0.05 / lin["T"])), rel=1e-9)]]
    assert len(g["Psi"]) == 16 and len(g["Theta"]) == 16 and len(g["Theta"][0]) == 3
    assert len(g["km"]) == 16 and len(g["Q"]) == 16 and len(g["R"]) == 3
    # Eq. 36 with the paper's q = 1.5 per (kgf/cm2)^2 and alpha = 2, the model in Pa.
    assert g["Q"][0] == pytest.approx(1.5 / KGF_CM2 ** 2) and g["Q"][1] / g["Q"][0] == pytest.approx(2.0)
    assert g["R"] == [1.0, 1.0, 1.0]
    assert g["stable"] is True and all(math.hypot(re, im) < 1 for re, im in g["poles"])
    # The paper's first valve move: 0.9-3.3 V per kgf/cm2 of setpoint step (NOTES.md).
    first_move = sum(g["km"]) * KGF_CM2
    assert 0.9 <= first_move <= 3.3


def test_linearize_json_gives_the_papers_model(tmp_path):
    proc = rtctl("linearize", str(SIM), "--json", cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr
    out = json.loads(proc.stdout)["chambers"]
    for name, sign in (("upper", -1), ("lower", 1)):   # the lower chamber grows as the strut extends
        m = out[name]
        assert set(m) == {"u0", "K", "T", "velocity_gain", "work_point_pa"}
        assert m["K"] / KGF_CM2 == pytest.approx(2.22, rel=0.01)
        assert m["T"] == pytest.approx(0.7191, rel=0.01)
        assert m["u0"] == pytest.approx(6.02, abs=0.02)
        assert m["work_point_pa"] == pytest.approx(4.4 * KGF_CM2 + 101325.0)
        assert math.copysign(1, m["velocity_gain"]) == sign


def test_human_forms_print_a_table(cli):
    """linearize's table as the process prints it; gains' through rtctl's main() in this process."""
    lin = rtctl("linearize", str(SIM))
    assert lin.returncode == 0
    assert "4.400 kgf/cm2 gauge" in lin.stdout and "2.21" in lin.stdout
    gains = cli("gains", SIM)
    assert gains.returncode == 0 and "upper: Ts 0.05 s, Hp 16, Hu 3" in gains.stdout and "stable" in gains.stdout


def test_a_first_order_model_from_the_rig_and_a_dead_time(tmp_path, cli):
    """A first-order model with a dead time in the rig config: gains and linearize (both through
    rtctl's main() in this process; the tests above run them as processes) use it."""
    text = SIM.read_text().replace(
        "    model: {source: physics}\n    limits_v: [0.0, 10.0]\n    sensor: {channel: ai0",
        "    model: {source: first_order, K_kgf_cm2_per_v: 2.0, T_s: 0.5, u0_v: 6.1, dead_time_s: 0.1}\n"
        "    limits_v: [0.0, 10.0]\n    sensor: {channel: ai0", 1)
    path = tmp_path / "rig.yaml"
    path.write_text(text)
    out = json.loads(cli("gains", path, "--json").stdout)["chambers"]["upper"]
    assert len(out["A"]) == 3  # one plant state plus two delayed inputs (0.1 s / 0.05 s)
    assert out["A"][0][0] == pytest.approx(math.exp(-0.05 / 0.5))
    lin = json.loads(cli("linearize", path, "--json").stdout)["chambers"]["upper"]
    assert lin["u0"] == 6.1 and lin["K"] == pytest.approx(2.0 * KGF_CM2)


def test_an_unreachable_work_point_is_one_line_exit_2(tmp_path):
    text = SIM.read_text().replace("  max_pressure: 5.8 kgf/cm2 gauge", "  max_pressure: 6.0 kgf/cm2 gauge")
    text = text.replace("    work_point: 4.4 kgf/cm2 gauge\n    model: {source: physics}\n    limits_v: [0.0, 10.0]\n"
                        "    sensor: {channel: ai0",
                        "    work_point: 5.95 kgf/cm2 gauge\n    model: {source: physics}\n    limits_v: [0.0, 10.0]\n"
                        "    sensor: {channel: ai0", 1)
    # the lower chamber carries the 110 kg payload still (50 x 5.175 - 25 x 5.95 = 110 kgf): only
    # the upper's work point is wrong
    text = text.replace("    area_cm2: 50.0\n    work_point: 4.4 kgf/cm2 gauge", "    area_cm2: 50.0\n    work_point: 5.175 kgf/cm2 gauge")
    path = tmp_path / "rig.yaml"
    path.write_text(text)
    proc = rtctl("gains", str(path))
    assert proc.returncode == 2 and "Traceback" not in proc.stderr
    assert len(proc.stderr.strip().splitlines()) == 1
    assert "chambers.upper.work_point" in proc.stderr
    # rtctl run designs in a child process (rtctl.plant.plan_isolated): the same one line.
    out = tmp_path / "run"
    ran = rtctl("run", "--config", str(path), "--fast", "--duration", "0.1", "--out", str(out))
    assert ran.returncode == 2 and ran.stderr.strip().splitlines() == proc.stderr.strip().splitlines()
    assert not out.exists()

"""The shipped experiments: every one checks, and the paper's comparisons come out as the
paper says (run on the sim in fast mode)."""

import json
import subprocess
import sys
from pathlib import Path

import pytest

from hal.physics import KGF_CM2

ROOT = Path(__file__).resolve().parents[1]
EXPERIMENTS = sorted((ROOT / "config" / "experiments").glob("*.yaml"))


def rtctl(*args, **kw):
    return subprocess.run([sys.executable, "-m", "rtctl", *args], capture_output=True, text=True, **kw)


@pytest.mark.parametrize("path", EXPERIMENTS, ids=[p.stem for p in EXPERIMENTS])
def test_every_shipped_experiment_passes_check(path, tmp_path, cli):
    """Every shipped experiment checks, exit 0 (the first as the process ``python -m rtctl
    check``, the others through the same main() in this process: a second of imports each)."""
    check = rtctl if path == EXPERIMENTS[0] else cli
    proc = check("check", str(path), cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr
    assert "experiment '" in proc.stdout and "OK against rig config" in proc.stdout


def test_every_shipped_rig_config_passes_check(tmp_path, cli):
    for path in (ROOT / "config").glob("*.yaml"):
        proc = cli("check", str(path), cwd=tmp_path)
        assert proc.returncode == 0 and "rig config" in proc.stdout, (path, proc.stderr)


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    """Run the paper's comparison experiments once (fast mode)."""
    base = tmp_path_factory.mktemp("paper")
    out = {}
    for name in ("fig09_hp12", "fig09_hp16", "fig13_H0", "fig13_H1", "fig15_novc", "fig15_vc"):
        proc = rtctl("run", "--sim", "--fast", "--experiment", str(ROOT / "config" / "experiments" / f"{name}.yaml"),
                     "--out", str(base / name), timeout=180)
        assert proc.returncode == 0, (name, proc.stderr[-2000:])
        out[name] = json.loads((base / name / "summary.json").read_text())
    return out


def test_model_error_correction_removes_the_steady_offset_of_a_mismatched_model(runs):
    for chamber in ("upper", "lower"):
        without = runs["fig13_H0"]["chambers"][chamber]["segments"]
        with_h = runs["fig13_H1"]["chambers"][chamber]["segments"]
        for a, b in zip(without[1:], with_h[1:]):      # both steps
            assert abs(a["steady_state_error_pa"]) > 0.05 * KGF_CM2       # Fig. 13: a visible offset
            assert abs(b["steady_state_error_pa"]) < 0.01 * KGF_CM2       # gone with H = 1
            assert abs(b["steady_state_error_pa"]) < abs(a["steady_state_error_pa"]) / 5


def test_velocity_compensation_keeps_the_pressure_while_the_piston_moves(runs):
    for chamber in ("upper", "lower"):
        off = runs["fig15_novc"]["chambers"][chamber]["rms_error_pa"]
        on = runs["fig15_vc"]["chambers"][chamber]["rms_error_pa"]
        assert on < off / 3, (chamber, off, on)


def test_a_longer_horizon_lowers_the_overshoot(runs):
    """Fig. 9: Hp 12 -> 16 (alpha 2) lowers the overshoot of the step."""
    for chamber in ("upper", "lower"):
        for step in (1, 2):                             # the step up and the step back down
            o12 = runs["fig09_hp12"]["chambers"][chamber]["segments"][step]["overshoot_pct"]
            o16 = runs["fig09_hp16"]["chambers"][chamber]["segments"][step]["overshoot_pct"]
            assert o16 < o12, (chamber, step, o12, o16)
            assert o12 < 5.0 and o16 < 5.0


# --------------------------------------------------------------------------- the cascade's keys
SIM = ROOT / "config" / "sim.yaml"
RIG = ROOT / "config" / "rig.yaml"
SHAKE = "excitation: {kind: random, rms_m_s2: 0.2, band_hz: [0.5, 20], duration_s: 10}\n"

# body -> (key path, words of the message); each against the sim unless it says rig:
BAD_CASCADE = {
    "setpoints with isolation": ("isolation: off\n" + SHAKE + "setpoints:\n  all:\n    - hold: {duration_s: 1}\n",
                                 "setpoints", "the outer loop gives the setpoints"),
    "setpoints under a free payload": (SHAKE + "setpoints:\n  all:\n    - hold: {duration_s: 1}\n", "setpoints",
                                       "a held pressure would leave the payload without stiffness"),
    "both skyhook keys": ("isolation: {skyhook_n_s_per_m: 800, skyhook_damping_ratio: 0.3}\n" + SHAKE,
                          "isolation.skyhook_n_s_per_m", "exactly one"),
    "no skyhook gain": ("isolation: {highpass_hz: 0.1}\n" + SHAKE, "isolation.skyhook_n_s_per_m", "exactly one"),
    "motion and excitation": ("isolation: off\n" + SHAKE + "motion: {kind: sinusoid, amplitude_mm: 1, frequency_hz: 1}\n",
                              "motion", "give one or the other"),
    "velocity compensation in the cascade": ("isolation: off\nvelocity_compensation: true\n" + SHAKE,
                                             "velocity_compensation", "would cancel"),
    "an accelerometer the rig has not": ("isolation: {skyhook_damping_ratio: 0.3, sensor: payload_accel}\n" + SHAKE,
                                         "isolation.sensor", "has no payload_accel sensor"),
    "a setpoint range outside the limits": ("isolation: {skyhook_damping_ratio: 0.3, setpoint_range: "
                                            "[3 kgf/cm2 gauge, 6.5 kgf/cm2 gauge]}\n" + SHAKE,
                                            "isolation.setpoint_range", "inside the rig's limits"),
    "a setpoint range without the work point": ("isolation: {skyhook_damping_ratio: 0.3, setpoint_range: "
                                                "[1 kgf/cm2 gauge, 3 kgf/cm2 gauge]}\n" + SHAKE,
                                                "isolation.setpoint_range", "hold every chamber's work point"),
    "a stepped sine with both lists": ("isolation: off\nexcitation: {kind: stepped_sine, amplitude_m_s2: 0.2, "
                                       "frequencies_hz: [1, 2], range_hz: [1, 2], points: 3, dwell_s: 5}\n",
                                       "excitation.frequencies_hz", "exactly one"),
    "a bad random band": ("isolation: off\nexcitation: {kind: random, rms_m_s2: 0.2, band_hz: [20, 5], duration_s: 4}\n",
                          "excitation", "band_hz must be [low, high]"),
    "an unknown excitation kind": ("isolation: off\nexcitation: {kind: shock}\n", "excitation.kind", "sine"),
    "a fault on a sensor the rig has not": ("isolation: off\n" + SHAKE + "faults:\n  - {kind: sensor_stuck, "
                                            "sensor: payload_accel, at_s: 1}\n", "faults[0].sensor",
                                            "has no payload_accel sensor"),
    "a sensor fault with a pressure's parameter": ("isolation: off\n" + SHAKE + "faults:\n  - {kind: sensor_spike, "
                                                   "sensor: stroke, at_s: 1, magnitude: 0.1 kgf/cm2}\n",
                                                   "faults[0].magnitude", "it takes offset"),
    "a geophone whose resonance is left uncompensated": ("isolation: {skyhook_damping_ratio: 0.3}\n" + SHAKE,
                                                         "isolation.geophone_extend_to_hz", "must be compensated"),
    "a geophone extended above its resonance": ("isolation: {skyhook_damping_ratio: 0.3, geophone_extend_to_hz: 2}\n"
                                                + SHAKE, "isolation.geophone_extend_to_hz",
                                                "below the geophone's natural frequency (1 Hz)"),
    "a geophone's corner that is neither a number nor none": ("isolation: {skyhook_damping_ratio: 0.3, "
                                                              "geophone_extend_to_hz: fast}\n" + SHAKE,
                                                              "isolation.geophone_extend_to_hz",
                                                              "a valid number, got 'fast' (or 'none')"),
    "a geophone's override that is not a number": ("isolation: off\npayload_velocity: {natural_frequency_hz: fast}\n"
                                                   + SHAKE, "payload_velocity.natural_frequency_hz", "number"),
    "the sim's sensors on a rig": ("rig: RIG\nduration_s: 5\nisolation: off\nsim: {sensors: {stroke: {offset_mm: 1}}}\n",
                                   "sim", "only for the sim backend"),
    "no duration on a rig": ("rig: RIG\nisolation: {skyhook_damping_ratio: 0.3}\n", "duration_s",
                             "the outer loop runs until its duration"),
    "an excitation on a rig": ("rig: RIG\nduration_s: 5\nisolation: off\n" + SHAKE, "excitation",
                               "a shaker outside rtctl is excitation: {kind: external"),
    "an external shaker on the sim": ("isolation: off\nduration_s: 5\nexcitation: {kind: external, band_hz: [0.5, 20]}\n",
                                      "excitation.kind", "on the sim give the base's motion"),
    "an external band above the loop's Nyquist": ("rig: RIG\nduration_s: 5\nisolation: off\n"
                                                  "excitation: {kind: external, band_hz: [0.5, 600]}\n",
                                                  "excitation.band_hz", "0 < low < high < 500"),
    "an external band upside down": ("rig: RIG\nduration_s: 5\nisolation: off\n"
                                     "excitation: {kind: external, band_hz: [20, 0.5]}\n",
                                     "excitation.band_hz", "got [20.0, 0.5]"),
}


@pytest.mark.parametrize("case", list(BAD_CASCADE))
def test_the_cascades_bad_experiments_are_one_line_exit_2(tmp_path, case, cli):
    """Each bad cascade key: exit 2, one line naming the key path and what is allowed (the
    first case as the process ``python -m rtctl check``, the others through its main() here)."""
    body, keypath, words = BAD_CASCADE[case]
    rig = RIG if body.startswith("rig: RIG") else SIM
    body = body.replace("rig: RIG\n", "")
    path = tmp_path / "exp.yaml"
    path.write_text(f"kind: experiment\nrig: {rig}\nname: bad\n" + body)
    check = rtctl if case == next(iter(BAD_CASCADE)) else cli
    proc = check("check", str(path), cwd=tmp_path)
    assert proc.returncode == 2 and "Traceback" not in proc.stderr, proc.stderr
    assert len(proc.stderr.strip().splitlines()) == 1, proc.stderr
    assert f" {keypath}: " in proc.stderr and words in proc.stderr, proc.stderr


def test_isolation_off_reads_as_yaml_off_and_as_a_string(tmp_path):
    from rtctl.experiment import load_experiment

    for off in ("off", "'off'", "false"):
        path = tmp_path / "exp.yaml"
        path.write_text(f"kind: experiment\nrig: {SIM}\nname: p\nisolation: {off}\n" + SHAKE)
        e = load_experiment(path)
        assert e.isolation is not None and not e.isolation.active and e.free and e.duration_s == pytest.approx(10.0)


def test_an_external_shaker_on_a_rig_plays_nothing_and_sets_the_estimates_band_and_window(tmp_path, cli):
    """On the rig, ``excitation: {kind: external}`` says a shaker outside rtctl moves the base:
    nothing is played, and the transmissibility is estimated over its band and from its start
    (the strut's settling after it), not over the default band from the run's start."""
    from rtctl.analysis.transmissibility import SETTLE_S, _band, window_rule
    from rtctl.experiment import load_experiment

    path = tmp_path / "exp.yaml"
    path.write_text(f"kind: experiment\nrig: {RIG}\nname: shaker\nduration_s: 60\nisolation: off\n"
                    "excitation: {kind: external, band_hz: [0.5, 20], start_s: 2, duration_s: 40}\n")
    e = load_experiment(path)
    assert e.base is None and e.free and e.isolation is not None and not e.isolation.active
    ex = e.spec.model_dump()["excitation"]
    assert _band(ex, 1000.0) == (0.5, 20.0) and _band(None, 1000.0) == (0.3, 50.0)
    assert window_rule(ex, 0.0) == (2.0 + SETTLE_S, 42.0, 0.0)
    proc = cli("check", str(path), cwd=tmp_path)
    assert proc.returncode == 0 and "the base shaken from outside rtctl, 0.5-20 Hz" in proc.stdout, proc


def test_an_experiment_overrides_any_mpc_key_and_only_the_keys_it_gives(tmp_path, cli):
    """``mpc:`` in an experiment takes every key of the rig's ``mpc:`` (one declaration, made
    from the rig's), nested ``qp:`` key by key: the keys not given stay the rig's; a bad value
    is refused as in the rig config."""
    from rtctl.config import Mpc, load_rig
    from rtctl.experiment import MpcOverride, load_experiment

    sim = ROOT / "config" / "sim.yaml"
    assert set(MpcOverride.model_fields) == set(Mpc.model_fields)
    rig = load_rig(sim)
    exp = tmp_path / "e.yaml"
    exp.write_text(f"kind: experiment\nname: o\nrig: {sim}\nduration_s: 1\n"
                   "mpc: {Hp: 12, stagger: true, qp: {slack_weight: 50.0}}\n"
                   "setpoints:\n  all:\n    - hold: {duration_s: 1}\n")
    m = load_experiment(exp, rig).rig.mpc
    assert (m.Hp, m.stagger, m.qp.slack_weight) == (12, True, 50.0)
    assert (m.Hu, m.alpha, m.solver) == (rig.mpc.Hu, rig.mpc.alpha, rig.mpc.solver)
    assert (m.qp.pressure_margin, m.qp.max_iterations) == (rig.mpc.qp.pressure_margin, rig.mpc.qp.max_iterations)
    exp.write_text(exp.read_text().replace("slack_weight: 50.0", "slack_weight: -1.0"))
    proc = cli("check", str(exp))
    assert proc.returncode == 2 and "mpc.qp.slack_weight" in proc.stderr and "Traceback" not in proc.stderr

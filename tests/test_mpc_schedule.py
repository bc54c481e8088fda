"""MPC steps scheduled by time (issue 11): a missed tick makes a step late, never lost, and the
internal model keeps the plant's time; staggered chambers each keep their period.

The runs are fast-sim ``rtctl run`` processes; a ``read_block`` fault is the deterministic way
to make the loop miss the tick an MPC step is due at.
"""

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from rtctl.control.gainlaw import GainLaw
from rtctl.control.mpc import design_mpc, first_order_ss
from rtctl.runtime.record import controlled, read_run_data

ROOT = Path(__file__).resolve().parents[1]
SIM = ROOT / "config" / "sim.yaml"
END_S = 8.0


def experiment(tmp_path: Path, name: str, body: str, rig: Path = SIM) -> Path:
    p = tmp_path / f"{name}.yaml"
    p.write_text(f"kind: experiment\nrig: {rig}\nname: {name}\nduration_s: {END_S}\n" + body)
    return p


STEPS = """setpoints:
  all:
    - hold: {duration_s: 2}
    - step: {to: 4.6 kgf/cm2 gauge, duration_s: 3}
    - step: {to: 4.2 kgf/cm2 gauge, duration_s: 3}
"""


def run(exp: Path, out: Path, rig: Path | None = None) -> tuple[dict, dict]:
    where = ["--sim"] if rig is None else ["--config", str(rig)]
    proc = subprocess.run([sys.executable, "-m", "rtctl", "run", *where, "--fast", "--experiment", str(exp),
                           "--out", str(out)], capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-2000:]
    return json.loads((out / "summary.json").read_text()), read_run_data(out / "data.tdms")


def rms_error_after(d: dict, t_from: float) -> dict:
    m = controlled(d["state"]) & (d["t_s"] > t_from) & (d["t_s"] < END_S)
    return {n: float(np.sqrt(np.mean((d[f"{n}.pressure_pa"][m] - d[f"{n}.setpoint_pa"][m]) ** 2)))
            for n in ("upper", "lower")}


def step_ticks(d: dict, chamber: str) -> set[int]:
    """The ticks where the chamber's command changed: its MPC steps (the piston is held, so
    the velocity feed-forward is 0 and the command moves only when the MPC steps)."""
    run = controlled(d["state"])
    tick, u = d["tick"][run].astype(int), d[f"{chamber}.command_v"][run]
    return set(tick[1:][np.diff(u) != 0].tolist())


def test_a_block_over_a_due_tick_makes_the_step_late_not_lost(tmp_path):
    """The block (5.097..5.102 s) spans the due tick of the step at 5.100 s, during the
    response to the 5.0 s setpoint step. Guards two defects: before issue 11 that step was
    lost (the error after the block was three times the fault-free run's); before issue 18
    the scan after the block was computed and recorded under a stale tick number (5098, for
    a scan at 5.102 s), and the late step ran at tick 5103. Now every scan's tick is its
    time on the (simulated) card's clock, and the late step runs on the first scan after
    the block, tick 5102 (ticks 5097..5101 missed: the read of 5097 blocked)."""
    at, block = 5.0965, 0.005                     # fires at the read of 5.097 s (float sums of 1 ms)
    s0, d0 = run(experiment(tmp_path, "clean", STEPS), tmp_path / "clean")
    s1, d1 = run(experiment(tmp_path, "blocked", STEPS + f"faults:\n  - {{kind: read_block, at_s: {at}, "
                                                         f"block_s: {block}}}\n"), tmp_path / "blocked")
    for s in (s0, s1):
        assert s["end_reason"] == "completed"
        assert s["timing"]["mpc_steps"] == s["timing"]["mpc_steps_due"] == 2 * 160   # 2 chambers, 8 s / 50 ms
    assert s0["timing"]["mpc_steps_late"] == 0 and s0["timing"]["missed_ticks"] == 0
    t1 = s1["timing"]
    assert t1["missed_ticks"] == 5 and t1["overruns"] == 1 and t1["mpc_steps_late"] == 2   # each chamber's 5.100 s step
    for d in (d0, d1):                             # every row's tick is its scan's time on the card's clock
        np.testing.assert_array_equal(d["tick"].astype(int), np.round(d["t_s"] * 1000).astype(int))
    ticks = d1["tick"].astype(int)
    assert ticks[ticks >= 5096][:3].tolist() == [5096, 5102, 5103]   # the read of 5097 came back at 5102
    due = set(range(0, 8001, 50))
    for n in ("upper", "lower"):
        steps = step_ticks(d1, n)
        assert 5102 in steps and steps <= (due - {5100}) | {5102}, (n, sorted(steps - due))
        assert step_ticks(d0, n) <= due
    e0, e1 = rms_error_after(d0, at + block), rms_error_after(d1, at + block)
    for n in e0:
        assert e1[n] == pytest.approx(e0[n], rel=0.10), (n, e0[n], e1[n])


def test_rtctl_run_sim_fast_runs_every_due_step(tmp_path):
    out = tmp_path / "run"
    proc = subprocess.run([sys.executable, "-m", "rtctl", "run", "--sim", "--fast", "--out", str(out)],
                          capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-2000:]
    t = json.loads((out / "summary.json").read_text())["timing"]
    assert t["mpc_steps"] == t["mpc_steps_due"] == 2 * 480 and t["mpc_steps_late"] == 0   # 24 s, 2 chambers
    assert f"MPC steps: {t['mpc_steps']} of {t['mpc_steps_due']} due, 0 late" in proc.stdout


def test_a_block_over_several_periods_advances_the_model_over_them(tmp_path):
    """A 120 ms block (3.030..3.150 s) passes the due ticks 3050 and 3100 of each chamber: those
    periods are counted as skipped (the model advanced over them) and the step due at 3150
    runs on time, on the first scan after the block, which the card's clock numbers 3150;
    steps + skipped = due."""
    s, d = run(experiment(tmp_path, "long", STEPS + "faults:\n  - {kind: read_block, at_s: 3.0295, block_s: 0.12}\n"),
               tmp_path / "long")
    t = s["timing"]
    assert t["missed_ticks"] == 120 and t["overruns"] == 1       # the read of 3030 came back at 3150
    assert t["mpc_periods_skipped"] == 2 * 2 and t["mpc_steps_late"] == 0
    assert t["mpc_steps"] + t["mpc_periods_skipped"] == t["mpc_steps_due"] == 2 * 160
    ticks = d["tick"].astype(int)
    assert ticks[(ticks > 3030)][0] == 3150
    for n in ("upper", "lower"):
        steps = step_ticks(d, n)
        assert 3150 in steps and not steps & {3050, 3100}, n


def test_advance_moves_the_model_as_the_plant_moves_with_the_held_command():
    d = design_mpc(*first_order_ss(2.22 * 98066.5, 0.7191), Ts=0.05, Hp=16, Hu=3, q=1.5 / 98066.5 ** 2,
                   alpha=2.0, rho=1.0)
    y0 = 101325.0 + 4.4 * 98066.5
    a, b = GainLaw(d, u0=6.0, y0=y0, u_min=0.0, u_max=10.0), GainLaw(d, u0=6.0, y0=y0, u_min=0.0, u_max=10.0)
    for law in (a, b):                            # the same start, one step towards a new setpoint
        law.reset(6.5, y0 + 1.0e4)
        law.step(y0 + 1.0e4, law.new_horizon(y0 + 5.0e4))
    a.advance(3)
    A, B = np.asarray(d.A), np.asarray(d.B)
    x = np.asarray(b._xm, dtype=float)
    for _ in range(3):
        x = A @ x + B @ np.asarray(b._up)
    np.testing.assert_allclose(a._xm, x, rtol=1e-12)
    assert not np.allclose(a._xm, b._xm)          # the model did move


def test_a_staggered_chamber_is_the_same_loop_shifted_by_its_phase(tmp_path):
    """Stagger on: the lower chamber's steps come 25 ticks (half the 50-tick period) after
    the upper's. With its setpoints shifted by the same 25 ms its pressure is the unstaggered
    run's, shifted; the upper chamber (phase 0) is unchanged. Sensor noise and quantisation
    off, so that the two runs can be compared sample by sample."""
    rig = tmp_path / "rig.yaml"
    text = SIM.read_text()
    assert "  noise_pa: 150.0 " in text and "  quantise: true " in text
    rig.write_text(text.replace("  noise_pa: 150.0 ", "  noise_pa: 0.0 ").replace("  quantise: true ", "  quantise: false "))
    per = lambda first: (f"setpoints:\n  upper:\n    - hold: {{duration_s: 2}}\n"
                         f"    - step: {{to: 4.6 kgf/cm2 gauge, duration_s: 3}}\n"
                         f"    - step: {{to: 4.2 kgf/cm2 gauge, duration_s: 3}}\n"
                         f"  lower:\n    - hold: {{duration_s: {first}}}\n"
                         f"    - step: {{to: 4.6 kgf/cm2 gauge, duration_s: 3}}\n"
                         f"    - step: {{to: 4.2 kgf/cm2 gauge, duration_s: 3}}\n")
    sa, a = run(experiment(tmp_path, "plain", per(2) + "mpc: {stagger: false}\n", rig), tmp_path / "plain", rig)
    sb, b = run(experiment(tmp_path, "stag", per(2.025) + "mpc: {stagger: true}\n", rig), tmp_path / "stag", rig)
    assert sb["timing"]["mpc_steps"] == sb["timing"]["mpc_steps_due"]
    tick_a, tick_b = a["tick"].astype(int), b["tick"].astype(int)
    run_a = controlled(a["state"]) & (tick_a <= 7900)
    ia = np.nonzero(run_a)[0]
    pos_b = {k: i for i, k in enumerate(tick_b)}
    ib = np.array([pos_b[k] for k in tick_a[ia]])
    # The upper chamber (phase 0): the same run, to within the sim's arithmetic
    np.testing.assert_allclose(b["upper.pressure_pa"][ib], a["upper.pressure_pa"][ia], rtol=0, atol=1.0)
    # The lower chamber: tick k of the plain run is tick k + 25 of the staggered one
    ib25 = np.array([pos_b[k + 25] for k in tick_a[ia]])
    np.testing.assert_allclose(b["lower.pressure_pa"][ib25], a["lower.pressure_pa"][ia], rtol=0, atol=1.0)
    np.testing.assert_allclose(b["lower.command_v"][ib25], a["lower.command_v"][ia], rtol=0, atol=1e-6)
    # ...and not the same as the unshifted one (the test would see a phase it did not get)
    assert np.abs(b["lower.pressure_pa"][ib] - a["lower.pressure_pa"][ia]).max() > 1000.0


def test_a_staggered_chambers_first_preview_is_taken_from_its_own_phase():
    """Guards the staggered start: chamber i's step m runs at m Ts + its phase, so its first
    window Gamma(0) must hold the setpoints at phase + Ts, phase + 2 Ts, ... (here a ramp
    from t = 0, where the phase shows), not those of the unstaggered chamber."""
    from hal.interface import Sample
    from rtctl.control.linearize import ChamberModel
    from rtctl.control.pressure import ChamberPlan, Controller
    from rtctl.control.profile import Profile, Segment

    K, T, y0 = 2.22 * 98066.5, 0.7191, 101325.0 + 4.4 * 98066.5
    A, B, C = first_order_ss(K, T)
    d = design_mpc(A, B, C, Ts=0.05, Hp=16, Hu=3, q=1.5 / 98066.5 ** 2, alpha=2.0, rho=1.0)
    model = ChamberModel(u0_v=6.0, K_pa_per_v=K, T_s=T, velocity_gain_v_per_m_s=0.0, work_point_pa=y0)
    plans = [ChamberPlan(n, model, A, B, C, d) for n in ("upper", "lower")]
    ramp = Profile([Segment("ramp", 0.0, 2.0, y0, to=y0 + 1.0e5)], y0)
    ctl = Controller(plans, [ramp, ramp], [(0.0, 10.0)] * 2, ticks_per_mpc=50, loop_period_s=1e-3, H=1.0,
                     du_max=None, velocity_compensation=False, preview_steps=16, stagger=True)
    assert ctl.phase == [0, 25]
    ctl.start(Sample(t_s=0.0, pressures_pa=[y0, y0]), [6.0, 6.0])
    for i, phase_s in enumerate((0.0, 0.025)):
        want = [ramp.value(phase_s + (j + 1) * 0.05) for j in range(16)]
        assert ctl.horizons[i].values == pytest.approx(want, rel=1e-12), i

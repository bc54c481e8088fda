"""The constrained MPC law (issue 12, ``mpc.solver: qp``): Eq. 28 solved by DAQP with the valve,
move and pressure limits inside.

- with no limit active it is the paper's gain law, step for step (one fast-sim run, both laws
  computed from the same state at every MPC step);
- on a saturated run every constraint holds on every step: the valve range, the move limit,
  and the predicted pressures within the band plus the slack the law reports;
- a solver that fails (the iteration cap) falls back to the gain law's command, is counted in
  summary.json and written to events.jsonl;
- ``limit_qp.yaml`` and its full-preview twin run to the end below limits.max_pressure, where
  the gain law with the full preview trips;
- a step keeps the interpreter lock from start to end: no other thread runs in the middle
  of it.
"""

import json
import math
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from rtctl.assemble import backend_for, controller_for, safety_for
from rtctl.config import load_rig
from rtctl.control.gainlaw import GainLaw
from rtctl.control.qplaw import QpLaw
from rtctl.experiment import load_experiment
from rtctl.plant import plan
from rtctl.runtime.loop import Loop, LoopSettings
from rtctl.runtime.record import read_run_data

ROOT = Path(__file__).resolve().parents[1]
SIM = ROOT / "config" / "sim.yaml"
EXPS = ROOT / "config" / "experiments"
P = 98066.5


def loop_for(tmp_path: Path, body: str, duration: float) -> Loop:
    """A fast-sim loop of config/sim.yaml with the experiment ``body`` (no recorder)."""
    exp_path = tmp_path / "exp.yaml"
    exp_path.write_text(f"kind: experiment\nname: qp-test\nrig: {SIM}\nduration_s: {duration}\nstart_at: work_point\n"
                        + body)
    exp = load_experiment(exp_path, load_rig(SIM))
    plans = plan(exp.rig)
    sc = exp.rig.safety
    loop = Loop(backend_for(exp, plans, fast=True), controller_for(exp, plans), safety_for(exp.rig), None,
                LoopSettings(rate_hz=exp.rig.loop.rate_hz, duration_s=duration, vent_until_pa=sc.vent_until,
                             vent_timeout_s=2.0))
    loop.backend.open()
    return loop


def snapshot(law: GainLaw):
    return list(law._xm), list(law._up), list(law._u)


def restore(law: GainLaw, snap) -> None:
    law._xm[:], law._up[:], law._u[:] = (list(x) for x in snap)


def shadowed(law: QpLaw, rows: list):
    """Wrap ``law.step``: at every MPC step, the gain law's command from the same state first
    (state restored), then the QP's; both kept in ``rows``."""
    qp_step = law.step

    def step(y, horizon):
        snap = snapshot(law)
        u_gain = GainLaw.step(law, y, horizon)          # the paper's law, general path
        restore(law, snap)
        u0_prev = snap[1][0] + law.u0[0]
        u_qp = qp_step(y, horizon)
        rows.append((u_gain, u_qp, law.last_active, law.last_fallback, u0_prev, law.last_slack_pa,
                     snap, y, list(horizon.values), None if law.last_dU is None else np.array(law.last_dU)))
        return u_qp

    law.step = step


STEPS_SMALL = """mpc: {solver: qp}
setpoints:
  all:
    - hold: {duration_s: 1}
    - step: {to: 4.6 kgf/cm2 gauge, duration_s: 2}
    - step: {to: 4.3 kgf/cm2 gauge, duration_s: 2}
"""


def test_with_no_limit_active_the_qp_is_the_gain_law_on_every_step(tmp_path):
    loop = loop_for(tmp_path, STEPS_SMALL, 5.0)
    ctl = loop.controller
    assert ctl.solver == "qp" and all(isinstance(law, QpLaw) for law in ctl.laws)
    rows = {i: [] for i in range(len(ctl.laws))}
    for i, law in enumerate(ctl.laws):
        shadowed(law, rows[i])
    loop.run()
    assert loop.end_reason == "completed"
    for i, r in rows.items():
        assert len(r) == 100                               # 5 s of 50 ms steps
        assert not any(x[2] for x in r), "a limit was active: the run must stay inside every limit"
        assert not any(x[3] for x in r)                    # no fallback
        diff = max(abs(x[0] - x[1]) for x in r)
        assert diff <= 1e-6, f"chamber {i}: QP and gain law differ by {diff:.3g} V"
    # ...and the commands moved: a run that held still would pass trivially
    assert max(x[1] for x in rows[0]) - min(x[1] for x in rows[0]) > 0.05


SATURATED = """mpc: {solver: qp, preview_steps: 16, max_move_v: 1.5}
setpoints:
  all:
    - hold: {duration_s: 1}
    - step: {to: 5.7 kgf/cm2 gauge, duration_s: 3}
    - step: {to: 4.4 kgf/cm2 gauge, duration_s: 3}
    - step: {to: 5.6 kgf/cm2 gauge, duration_s: 3}
"""


def test_on_a_saturated_run_every_constraint_holds_on_every_step(tmp_path):
    """Every step's solution (all Hu moves, not only the applied one, which the law clips
    anyway) keeps the valve range and the move limit, and its predicted pressures, rebuilt
    here from the design, stay within the band plus the reported slack, and that slack is
    small: the band really holds. The band binds on many steps."""
    loop = loop_for(tmp_path, SATURATED, 10.0)
    ctl = loop.controller
    rows = {i: [] for i in range(len(ctl.laws))}
    for i, law in enumerate(ctl.laws):
        shadowed(law, rows[i])
    peaks = [0.0, 0.0]
    orig_read = loop.backend.read

    def read():
        s = orig_read()
        for i, p in enumerate(s.pressures_pa):
            peaks[i] = max(peaks[i], p)
        return s

    loop.backend.read = read
    loop.run()
    assert loop.end_reason == "completed" and loop.safety.fault is None
    lim = load_rig(SIM).limits
    band_top = lim.max_pressure - 0.1 * P                  # mpc.qp.pressure_margin's default
    at_band = 0
    for i, law in enumerate(ctl.laws):
        lo, hi = ctl.limits[i]
        d = law.design
        for u_gain, u_qp, act, fb, u_prev, slack, snap, y, gamma, dU in rows[i]:
            assert not fb
            xm, up = np.array(snap[0]), np.array(snap[1])
            e = y - law.y0[0] - float(d.C[0] @ xm)          # the band takes the whole model error
            pred = law.y0[0] + d.Psi @ xm + d.Upsilon @ up + e + d.Theta @ dU
            assert slack < 50.0                                          # Pa: a hard band in effect
            assert pred.max() <= band_top + slack + 1.0, (pred.max() - band_top, slack)
            assert pred.min() >= lim.min_pressure - slack - 1.0
            at_band += pred.max() > band_top - 100.0
            cum = up[0] + np.cumsum(dU) + law.u0[0]                      # u over the Hu moves
            assert np.all(cum >= lo - 1e-6) and np.all(cum <= hi + 1e-6)
            assert np.all(np.abs(dU) <= 1.5 + 1e-6)                      # mpc.max_move_v
    assert at_band > 20                                    # the pressure band really bound
    assert max(peaks) < lim.max_pressure                   # and the rig never reached the safety limit
    # The gain law, from the same states, would have commanded otherwise
    assert max(abs(x[0] - x[1]) for r in rows.values() for x in r) > 0.1
    assert isinstance(ctl.qp_counts()["constrained_steps"], int)       # a JSON number, not a numpy one


def mimo_design():
    """Two valves, two outputs, two MPC periods of dead time (nx 6): the layouts that the
    first-order chambers never exercise."""
    from rtctl.control.mpc import design_mpc

    A = np.array([[-1.0, 0.3], [0.2, -2.0]])
    B = np.array([[1e4, 2e3], [1e3, 8e3]])
    return design_mpc(A, B, np.eye(2), Ts=0.05, Hp=8, Hu=3, q=[1e-9, 2e-9], alpha=1.5, rho=1.0, dead_time_steps=2)


def test_mimo_with_dead_time_equals_the_gain_law_unconstrained_and_keeps_tight_limits():
    from rtctl.control.qplaw import QpSettings

    d = mimo_design()
    assert d.A.shape == (6, 6) and d.B.shape[1] == 2 and d.C.shape[0] == 2
    kw = dict(u0=[5.0, 4.0], y0=[3e5, 2.5e5], H=[1.0, 0.5])
    rng = np.random.default_rng(1)
    q = QpLaw(d, u_min=[-1e3, -1e3], u_max=[1e3, 1e3], qp=QpSettings(-1e9, 1e9), **kw)
    g = GainLaw(d, u_min=[-1e3, -1e3], u_max=[1e3, 1e3], fast_path=False, **kw)
    hq, hg = q.new_horizon(), g.new_horizon()
    for _ in range(30):
        y = [3e5 + rng.normal() * 2e3, 2.5e5 + rng.normal() * 2e3]
        r = [3e5 + rng.normal() * 5e3, 2.5e5 + rng.normal() * 5e3]
        hq.push(r)
        hg.push(r)
        uq, ug = list(q.step(y, hq)), list(g.step(y, hg))
        assert not q.last_active and not q.last_fallback
        assert max(abs(a - b) for a, b in zip(uq, ug)) < 1e-6
    # output 1 (work point 3e5) is driven up into the band's top, output 2 (2.5e5) down into its bottom
    lo, hi, dm, band = [4.0, 3.0], [6.0, 5.0], [0.3, 0.2], (2.4e5, 3.05e5)
    q = QpLaw(d, u_min=lo, u_max=hi, du_max=dm, qp=QpSettings(*band), **kw)
    hq, active = q.new_horizon(), 0
    for k in range(40):
        y = [3e5 + rng.normal() * 3e3, 2.5e5 + rng.normal() * 3e3]
        hq.push([3.2e5, 2.7e5] if k % 20 < 10 else [2.8e5, 2.3e5])
        xm, up = np.array(q._xm), np.array(q._up)
        q.step(y, hq)
        assert not q.last_fallback
        active += q.last_active
        dU = np.asarray(q.last_dU)
        cum = np.tile(up, d.Hu) + np.kron(np.tril(np.ones((3, 3))), np.eye(2)) @ dU + np.tile(kw["u0"], 3)
        assert np.all(cum <= np.tile(hi, 3) + 1e-6) and np.all(cum >= np.tile(lo, 3) - 1e-6)
        assert np.all(np.abs(dU) <= np.tile(dm, 3) + 1e-6)
        e = np.array(y) - np.array(kw["y0"]) - d.C @ xm
        Y = np.tile(kw["y0"], d.Hp) + d.Psi @ xm + d.Upsilon @ up + np.tile(e, d.Hp) + d.Theta @ dU
        reach = np.any(d.Theta != 0, axis=1)        # the dead time's first rows: no move reaches them
        assert reach.sum() == (d.Hp - 2) * 2 and np.array_equal(np.flatnonzero(reach), q._rows)
        Y = Y[reach]
        excess = max((Y - band[1]).max(), (band[0] - Y).max(), 0.0)
        assert excess == pytest.approx(q.last_slack_pa, rel=1e-3, abs=1e-3)
    assert active > 10


def test_a_nan_reading_falls_back_and_a_failed_solve_does_not_spoil_the_next():
    from rtctl.control.mpc import design_mpc, first_order_ss
    from rtctl.control.qplaw import QpSettings

    A, B, C = first_order_ss(2.22 * P, 0.7191)
    d = design_mpc(A, B, C, Ts=0.05, Hp=16, Hu=3, q=1.5 / P**2, alpha=2.0, rho=1.0)
    y0 = 101325.0 + 4.4 * P
    mk = lambda: QpLaw(d, u0=6.0, y0=y0, u_min=0.0, u_max=10.0, qp=QpSettings(y0 - P, y0 + 0.2 * P))
    law = mk()
    hz = law.new_horizon(y0 + 0.5 * P)
    assert math.isnan(law.step(math.nan, hz)) and law.last_fallback and law.fallbacks_by_flag == {0: 1}
    # one step capped at 1 iteration (fails), then the cap back: the next steps are a fresh law's
    a, b = float(d.A[0, 0]), float(d.B[0, 0])
    law, ref = mk(), mk()
    hz, hr, y = law.new_horizon(y0 + 0.5 * P), ref.new_horizon(y0 + 0.5 * P), y0
    law._model.settings = {"iter_limit": 1}
    u = law.step(y, hz)
    assert law.last_fallback and law.last_exit == -4
    u_ref_gain = GainLaw(d, u0=6.0, y0=y0, u_min=0.0, u_max=10.0).step(y, hr)
    assert u == pytest.approx(u_ref_gain, abs=1e-9)          # the fallback is the gain law's command
    law._model.settings = {"iter_limit": 100}
    ref._xm[:], ref._up[:] = law._xm, law._up                # the same state from here on
    hr = ref.new_horizon(y0 + 0.5 * P)
    for _ in range(50):
        y = y0 + a * (y - y0) + b * (u - 6.0)
        u, ur = law.step(y, hz), ref.step(y, hr)
        assert not law.last_fallback and u == pytest.approx(ur, abs=1e-9)


def band_run(laws, steps=1500):
    """Each law in closed loop with the first-order model, the setpoint swinging (0.7 Hz,
    +/- 0.3 kgf/cm2) across the top of the band: per law, per step (u, active, slack,
    DAQP's iterations)."""
    d = laws[0].design
    a, b, y0 = float(d.A[0, 0]), float(d.B[0, 0]), laws[0].y0[0]
    out = []
    for law in laws:
        hz, y, rows = law.new_horizon(y0), y0, []
        for k in range(steps):
            hz.push(y0 + 0.3 * P * math.sin(2 * math.pi * 0.7 * 0.05 * k))
            u = law.step(y + 150.0 * math.sin(0.37 * k), hz)
            rows.append((u, law.last_active, law.last_slack_pa, law.last_iterations))
            y = y0 + a * (y - y0) + b * (u - 6.0)
        out.append(rows)
    return out


def first_order_qp(max_iterations=100, **kw) -> QpLaw:
    from rtctl.control.mpc import design_mpc, first_order_ss
    from rtctl.control.qplaw import QpSettings

    A, B, C = first_order_ss(2.22 * P, 0.7191)
    d = design_mpc(A, B, C, Ts=0.05, Hp=16, Hu=3, q=1.5 / P**2, alpha=2.0, rho=1.0)
    y0 = 101325.0 + 4.4 * P
    band = QpSettings(y0 - P, y0 + 0.2 * P, slack_weight=30.0, max_iterations=max_iterations)
    return QpLaw(d, u0=6.0, y0=y0, u_min=0.0, u_max=10.0, qp=band, **kw)


def test_daqps_c_calls_made_directly_are_the_bindings_step_for_step():
    """The direct calls (rtctl.control.daqpcall, the default) and the binding's Model.update /
    Model.solve give the same command on every step, from the same active sets (the same
    iterations: the layout check's solve leaves nothing behind), and the same slack: DAQP's
    own (direct) against rho |lambda| (binding), with the band soft enough to be exceeded."""
    direct, binding = first_order_qp(), first_order_qp(daqp_direct=False)
    assert (direct.daqp_calls, binding.daqp_calls) == ("direct", "binding")
    rd, rb = band_run([direct, binding])
    assert [r[0] for r in rd] == pytest.approx([r[0] for r in rb], abs=1e-12)
    assert [r[1] for r in rd] == [r[1] for r in rb]
    assert [r[3] for r in rd] == [r[3] for r in rb] and max(r[3] for r in rd) > 1
    assert [r[2] for r in rd] == pytest.approx([r[2] for r in rb], rel=1e-6, abs=1e-6)
    assert sum(r[1] for r in rd) > 300 and sum(r[2] > 100.0 for r in rd) > 50   # the band bound, and gave way
    assert direct.fallbacks == binding.fallbacks == 0


@pytest.mark.parametrize("cap", [1, 3])
def test_a_low_iteration_cap_still_gets_the_direct_calls_and_binds_the_same(cap):
    """The layout check solves before the cap is set (the check's problem may need more
    iterations than the cap allows); the cap then holds on the direct calls as on the
    binding's: the same steps fall back."""
    direct, binding = first_order_qp(max_iterations=cap), first_order_qp(max_iterations=cap, daqp_direct=False)
    assert direct.daqp_calls == "direct", direct.daqp_calls_reason
    assert direct._model.settings["iter_limit"] == cap
    rd, rb = band_run([direct, binding], steps=400)
    assert [r[0] for r in rd] == pytest.approx([r[0] for r in rb], abs=1e-12)
    assert direct.fallbacks == binding.fallbacks > 0 and direct.fallbacks_by_flag == binding.fallbacks_by_flag
    assert max(r[3] for r in rd) <= cap


def test_a_daqp_whose_layout_is_not_the_known_one_keeps_the_bindings_calls(monkeypatch):
    """The layout check refuses a Model that does not point at the arrays it is given, and a
    law whose check fails runs on the binding's calls, saying why."""
    import daqp

    from rtctl.control import daqpcall, qplaw

    law, direct = first_order_qp(), first_order_qp()
    m = daqp.Model()
    f, bu, bl = law._f.copy(), law._bu.copy(), law._bl.copy()
    m.setup(law._Hq, f, law._A_qp, bu, bl, law._sense.copy())       # a copy of sense: not the array given
    with pytest.raises(daqpcall.NotAttached, match="no DAQPProblem"):
        daqpcall.attach(m, f=f, bupper=bu, blower=bl, sense=law._sense, simple_bounds=law._f.size)
    monkeypatch.setattr(daqpcall, "KNOWN_VERSIONS", frozenset({"0.0.1"}))      # a release not read
    with pytest.raises(daqpcall.NotAttached, match="checked for 0.0.1 only"):
        daqpcall.attach(law._model, f=law._f, bupper=law._bu, blower=law._bl, sense=law._sense,
                        simple_bounds=law._f.size)
    monkeypatch.undo()

    def refuse(*a, **kw):
        raise daqpcall.NotAttached("layout unknown (test)")
    monkeypatch.setattr(qplaw, "attach", refuse)
    fell_back = first_order_qp()
    assert fell_back.daqp_calls == "binding" and fell_back.daqp_calls_reason == "layout unknown (test)"
    assert direct.daqp_calls == "direct"                              # (made before the patch)
    rf, rd = band_run([fell_back, direct], steps=300)
    assert [r[0] for r in rf] == pytest.approx([r[0] for r in rd], abs=1e-12)


def test_a_run_on_the_bindings_calls_says_so_in_its_events_and_summary(tmp_path):
    """The same refusal in a whole run (the daemon's process): a warning at start with the
    cause, ``daqp_calls: binding`` in summary.json, and the run otherwise the same."""
    out = tmp_path / "b"
    code = ("import sys, rtctl.control.qplaw as q, rtctl.control.daqpcall as dc\n"
            "def refuse(*a, **k):\n    raise dc.NotAttached('layout unknown (test)')\n"
            "q.attach = refuse\n"
            "from rtctl.cli import main\n"
            f"sys.exit(main(['run', '--sim', '--fast', '--experiment', {str(EXPS / 'limit_qp.yaml')!r}, '--out', {str(out)!r}]))\n")
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-2000:]
    events = [json.loads(ln) for ln in (out / "events.jsonl").read_text().splitlines()]
    warn = [e for e in events if e["event"] == "daqp_calls"]
    assert len(warn) == 1 and warn[0]["calls"] == "binding" and warn[0]["cause"] == "layout unknown (test)"
    s = json.loads((out / "summary.json").read_text())
    assert s["qp"]["daqp_calls"] == "binding" and s["qp"]["fallbacks"] == 0 and s["end_reason"] == "completed"


def run_cli(exp: Path, out: Path) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "rtctl", "run", "--sim", "--fast", "--experiment", str(exp),
                           "--out", str(out)], capture_output=True, text=True, timeout=300)


def test_a_failed_solve_falls_back_to_the_gain_law_counted_and_logged(tmp_path):
    """The iteration cap at 1: no step can finish, each falls back. With the full preview the
    gain law trips the pressure limit: the fallback run trips exactly as the gain law run does."""
    text = (EXPS / "limit_qp_full_preview.yaml").read_text()
    exp = tmp_path / "capped.yaml"
    exp.write_text(text.replace("  solver: qp\n", "  solver: qp\n  qp: {max_iterations: 1}\n")
                   .replace("name: limit-qp-full-preview", "name: capped") + f"rig: {SIM}\n")
    gain = tmp_path / "gain.yaml"
    gain.write_text((EXPS / "limit_gain_full_preview.yaml").read_text() + f"rig: {SIM}\n")
    p1, p0 = run_cli(exp, tmp_path / "capped"), run_cli(gain, tmp_path / "gain")
    s1 = json.loads((tmp_path / "capped" / "summary.json").read_text())
    s0 = json.loads((tmp_path / "gain" / "summary.json").read_text())
    assert s0["qp"] is None
    qp = s1["qp"]
    assert qp["fallbacks"] == qp["steps"] == s1["timing"]["mpc_steps"] > 0
    assert qp["fallback_causes"] == {"iteration_limit": qp["fallbacks"]}
    assert all(type(qp[k]) is int for k in ("steps", "fallbacks", "constrained_steps", "max_iterations"))
    events = [json.loads(ln) for ln in (tmp_path / "capped" / "events.jsonl").read_text().splitlines()]
    fb = [e for e in events if e["event"] == "qp_fallback"]
    assert len(fb) == qp["fallbacks"] and {e["chamber"] for e in fb} == {"upper", "lower"}
    assert fb[0]["cause"] == "iteration_limit" and fb[0]["level"] == "warning"
    assert f"{qp['fallbacks']} fallbacks to the gain law" in p1.stdout
    # the fallback is the gain law's command: the same trip, at the same tick
    assert p0.returncode == p1.returncode == 3                 # a run that ended on a fault
    assert [f["kind"] for f in s1["faults"]] == [f["kind"] for f in s0["faults"]] == ["over_pressure"]
    assert s1["faults"][0]["t_s"] == pytest.approx(s0["faults"][0]["t_s"], abs=1e-9)


@pytest.mark.parametrize("name", ["limit_qp", "limit_qp_full_preview"])
def test_limit_qp_runs_to_the_end_below_the_pressure_limit(tmp_path, name):
    out = tmp_path / name
    proc = run_cli(EXPS / f"{name}.yaml", out)
    assert proc.returncode == 0, proc.stderr[-2000:]
    s = json.loads((out / "summary.json").read_text())
    assert s["end_reason"] == "completed" and not s["faults"]
    d = read_run_data(out / "data.tdms")
    lim = load_rig(SIM).limits
    for n in ("upper", "lower"):
        assert np.nanmax(d[f"{n}.pressure_pa"]) < lim.max_pressure
    qp = s["qp"]
    assert qp["fallbacks"] == 0 and qp["steps"] == s["timing"]["mpc_steps"]
    assert qp["daqp_calls"] == "direct"                     # DAQP's C calls, not the binding's wrappers
    assert 0 < qp["constrained_steps"] < qp["steps"]        # the valve saturates in the big steps
    for key in ("solve_us", "step_us"):
        assert 0 < qp[key]["p50"] <= qp[key]["p99"] and math.isfinite(qp[key]["p99"])


def test_the_gain_law_with_the_full_preview_trips_where_the_qp_does_not(tmp_path):
    proc = run_cli(EXPS / "limit_gain_full_preview.yaml", tmp_path / "g")
    assert proc.returncode == 3                                  # ended on a fault
    s = json.loads((tmp_path / "g" / "summary.json").read_text())
    assert s["faults"][0]["kind"] == "over_pressure"


def test_check_refuses_qp_without_daqp(tmp_path, cli):
    """Without the package (hidden from the import), one line naming the key and the install."""
    exp = tmp_path / "e.yaml"
    exp.write_text((EXPS / "limit_qp.yaml").read_text() + f"rig: {SIM}\n")
    hide = tmp_path / "hide"
    hide.mkdir()
    (hide / "daqp.py").write_text("raise ImportError('No module named daqp')\n")
    env = {**__import__("os").environ}
    env["PYTHONPATH"] = f"{hide}:{env.get('PYTHONPATH', '')}"
    proc = subprocess.run([sys.executable, "-m", "rtctl", "check", str(exp)], capture_output=True, text=True,
                          timeout=120, env=env)
    assert proc.returncode == 2
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in proc.stderr
    assert "mpc.solver" in lines[0] and "pip install daqp" in lines[0]
    ok = cli("check", exp)                           # with daqp importable (this process has it)
    assert ok.returncode == 0, ok.stderr


BAD_QP = [
    ("mpc: {solver: qpp}", "mpc.solver"),
    ("mpc: {solver: qp, qp: {max_iterations: 0}}", "mpc.qp.max_iterations"),
    ("mpc: {solver: qp, qp: {pressure_margin: 2 kgf/cm2}}", "mpc.qp.pressure_margin"),
    ("mpc: {solver: qp, qp: {slack_weight: -1}}", "mpc.qp.slack_weight"),
]


@pytest.mark.parametrize("body, where", BAD_QP)
def test_bad_qp_settings_are_one_line_naming_the_key(tmp_path, body, where, cli):
    """A bad mpc.solver or mpc.qp key: check exits 2 with one line naming the key (the first
    as the process ``python -m rtctl check``, the others through its main() in this process)."""
    exp = tmp_path / "e.yaml"
    exp.write_text(f"kind: experiment\nname: e\nrig: {SIM}\n{body}\nsetpoints:\n  all:\n"
                   "    - hold: {duration_s: 1}\n")
    if body == BAD_QP[0][0]:
        proc = subprocess.run([sys.executable, "-m", "rtctl", "check", str(exp)], capture_output=True, text=True,
                              timeout=120)
    else:
        proc = cli("check", exp)
    assert proc.returncode == 2
    assert len(proc.stderr.strip().splitlines()) == 1 and where in proc.stderr, proc.stderr


def test_the_slack_weight_decides_how_hard_the_pressure_band_is():
    """A setpoint 0.5 kgf/cm2 above the work point, the band's top 0.2 above it. With the
    default weight the pressure stops at the band (the slack a few Pa); with a weight of 1e-6
    the band hardly costs anything and the law tracks the setpoint through it."""
    from rtctl.control.mpc import design_mpc, first_order_ss
    from rtctl.control.qplaw import QpSettings

    A, B, C = first_order_ss(2.22 * P, 0.7191)
    d = design_mpc(A, B, C, Ts=0.05, Hp=16, Hu=3, q=1.5 / P**2, alpha=2.0, rho=1.0)
    y0 = 101325.0 + 4.4 * P
    a, b = float(d.A[0, 0]), float(d.B[0, 0])
    final = {}
    for w in (1.0e4, 1.0e-6):
        law = QpLaw(d, u0=6.0, y0=y0, u_min=0.0, u_max=10.0, H=1.0,
                    qp=QpSettings(y_min_pa=y0 - P, y_max_pa=y0 + 0.2 * P, slack_weight=w))
        hz, y = law.new_horizon(y0 + 0.5 * P), y0
        for _ in range(200):
            u = law.step(y, hz)
            y = y0 + a * (y - y0) + b * (u - 6.0)
        final[w] = (y - y0) / P, law.last_slack_pa
    assert final[1.0e4][0] == pytest.approx(0.2, abs=0.002) and final[1.0e4][1] < 50.0
    assert final[1.0e-6][0] == pytest.approx(0.5, abs=0.01) and final[1.0e-6][1] > 0.25 * P


def turns_taken_during(calls, n: int) -> int:
    """How many times a second Python thread took the interpreter lock while ``calls()`` ran
    ``n`` times in this one.

    The switch interval is set far longer than the window (as the loop sets SWITCH_TICK_S,
    5 ms, for its tick, only longer), so the other thread is never handed the lock at an
    interval: it gets it only when this thread releases it (a C call that drops the lock,
    e.g. BLAS in np.dot). It gives it straight back (``time.sleep(0)`` releases it), so a
    release costs this thread microseconds, not an interval. The garbage collector is off in
    the window, as in the loop (a finalizer that closes a file releases the lock too). A
    count, not a time."""
    import gc

    turns, stop = [0], [False]

    def other():
        while not stop[0]:
            turns[0] += 1
            time.sleep(0)

    old = sys.getswitchinterval()
    sys.setswitchinterval(1000.0)
    th = threading.Thread(target=other, name="gil-taker", daemon=True)
    gc.collect()
    try:
        th.start()
        time.sleep(0.02)                    # it runs (this sleep releases the lock), then waits for it
        gc.disable()
        before = turns[0]
        for _ in range(n):
            calls()
        return turns[0] - before
    finally:
        gc.enable()
        stop[0] = True
        th.join(10.0)
        sys.setswitchinterval(old)


@pytest.mark.parametrize("fast_path", [True, False])
def test_a_qp_step_keeps_the_interpreter_lock(fast_path):
    """The direct DAQP calls are there so that no status or notify thread runs in the middle of
    a tick (issue 18: np.dot in the step released the lock, and another thread took it 278
    times in 20,000 steps). 20,000 steps of a law that hits the band (both DAQP paths, active
    and not), on the SISO path (no numpy call) and on the general one (np.matmul): the other
    thread never runs. The same harness sees a call that releases the lock: time.sleep (nearly
    every time), np.dot on the step's own arrays (a race the other thread wins only sometimes;
    hundreds of times in 20,000 here, idle or loaded)."""
    law = first_order_qp(fast_path=fast_path)
    assert law.daqp_calls == "direct", law.daqp_calls_reason
    assert law._fill == (law._fill_siso if fast_path else law._fill_general)
    d = law.design
    a, b, y0 = float(d.A[0, 0]), float(d.B[0, 0]), law.y0[0]
    hz, y, k, active = law.new_horizon(y0), [y0], [0], [0]

    def step():
        j = k[0] = k[0] + 1
        hz.push(y0 + 0.3 * P * math.sin(2 * math.pi * 0.7 * 0.05 * j))
        u = law.step(y[0] + 150.0 * math.sin(0.37 * j), hz)
        y[0] = y0 + a * (y[0] - y0) + b * (u - 6.0)
        active[0] += law.last_active

    n = 20000
    assert turns_taken_during(step, n) == 0
    assert law.fallbacks == 0 and n // 4 < active[0] < n              # constrained steps and free ones
    assert turns_taken_during(lambda: time.sleep(0.001), 100) >= 10     # the harness sees a release
    G, z, buf = law._G, law._z, law._buf
    assert turns_taken_during(lambda: np.dot(G, z, out=buf), n) > 0    # ... and np.dot's


def test_a_qp_of_more_than_500_rows_keeps_the_lock_too():
    """numpy's matmul releases the lock for more than 500 output rows: the law splits G z in
    blocks of at most GIL_ROWS rows (Hp = 260 here: 2 m + n = 535 rows), which give the same
    product, and its steps still never let the other thread in."""
    from rtctl.control import qplaw
    from rtctl.control.mpc import design_mpc, first_order_ss

    A, B, C = first_order_ss(2.22 * P, 0.7191)
    d = design_mpc(A, B, C, Ts=0.05, Hp=260, Hu=3, q=1.5 / P**2, alpha=1.0, rho=1.0)
    y0 = 101325.0 + 4.4 * P
    law = QpLaw(d, u0=6.0, y0=y0, u_min=0.0, u_max=10.0, qp=qplaw.QpSettings(y0 - P, y0 + 0.2 * P),
                fast_path=False)                          # the general path: G z by np.matmul
    assert law._buf.size == 535 and [bb.size for _, bb in law._products] == [qplaw.GIL_ROWS, 35]
    z0 = law._z.copy()                                   # (its constant term among them)
    law._z[:] = np.random.default_rng(2).normal(size=law._z.size)
    law._fill_buf()
    assert np.allclose(law._buf, law._G @ law._z, rtol=1e-12, atol=1e-6)
    law._z[:] = z0
    hz, k = law.new_horizon(y0), [0]

    def step():
        k[0] += 1
        hz.push(y0 + (0.5 * P if (k[0] // 40) % 2 else 0.0))
        law.step(y0, hz)

    assert turns_taken_during(step, 2000) == 0 and law.constrained > 1000     # DAQP solved them


def test_the_siso_path_is_the_general_path():
    """One valve, one output, no dead time (every chamber of the rigs): the step's bounds and
    f in Python floats, with the horizon's held and single-step shortcuts, against G z by
    np.matmul (fast_path=False) on a run across the band: the same active constraints, DAQP
    iterations and slack on every step, and the commands within 1e-9 V (rounding: f sums
    absolute pressures that cancel). The horizon took each of its shortcuts."""
    fast, general = first_order_qp(), first_order_qp(fast_path=False)
    assert (fast._fill, general._fill) == (fast._fill_siso, general._fill_general)
    seen = set()
    step = fast.step

    def counting(y, hz):
        seen.add(min(hz.n_changes, 2))
        return step(y, hz)

    fast.step = counting
    rf, rg = band_run([fast, general], steps=3000)
    assert seen == {0, 1, 2}
    assert [r[1] for r in rf] == [r[1] for r in rg] and sum(r[1] for r in rf) > 1000
    assert [r[3] for r in rf] == [r[3] for r in rg]
    assert [r[0] for r in rf] == pytest.approx([r[0] for r in rg], abs=1e-9)
    assert [r[2] for r in rf] == pytest.approx([r[2] for r in rg], rel=1e-6, abs=1e-6)


@pytest.mark.parametrize("kind", ["siso", "mimo"])
def test_the_warm_up_at_construction_leaves_no_trace(kind):
    """Each law runs WARM_UP_STEPS steps on its own model when built (a run's first steps then
    cost what later ones do) and forgets them: counts zero, timers untouched, and every later
    step exactly that of a law built without it (commands, DAQP iterations, active sets)."""
    from rtctl.control.qplaw import WARM_UP_STEPS
    from rtctl.runtime.timing import Histogram

    assert WARM_UP_STEPS > 0
    if kind == "siso":
        timers = Histogram(), Histogram()
        warm = first_order_qp(solve_timer=timers[0], step_timer=timers[1])
        cold = first_order_qp(warm_up=0)
        assert timers[0].count == timers[1].count == 0
        assert (warm.steps, warm.constrained, warm.fallbacks, warm.max_iterations_used, warm.last_dU) == (0, 0, 0, 0, None)
        rw, rc = band_run([warm, cold], steps=1500)
        assert [r[:2] + r[3:] for r in rw] == [r[:2] + r[3:] for r in rc] and [r[2] for r in rw] == [r[2] for r in rc]
        assert timers[1].count == 1500
        return
    from rtctl.control.qplaw import QpSettings

    d = mimo_design()
    kw = dict(u0=[5.0, 4.0], y0=[3e5, 2.5e5], H=[1.0, 0.5], u_min=[4.0, 3.0], u_max=[6.0, 5.0], du_max=[0.3, 0.2],
              qp=QpSettings(2.4e5, 3.05e5))
    warm, cold = QpLaw(d, **kw), QpLaw(d, warm_up=0, **kw)
    assert (warm.steps, warm.constrained) == (0, 0) and warm._xm == cold._xm and warm._up == cold._up
    hw, hc, rng = warm.new_horizon(), cold.new_horizon(), np.random.default_rng(3)
    for k in range(60):
        y = [3e5 + rng.normal() * 3e3, 2.5e5 + rng.normal() * 3e3]
        r = [3.2e5, 2.7e5] if k % 20 < 10 else [2.8e5, 2.3e5]
        hw.push(r)
        hc.push(r)
        assert list(warm.step(y, hw)) == list(cold.step(y, hc))
        assert (warm.last_iterations, warm.last_active) == (cold.last_iterations, cold.last_active)
    assert warm.constrained == cold.constrained > 10

"""A strut held (platform.on_strut_fault: hold) in the platform's modal outer loop
(rtctl.control.platform_loops): the modes its skyhook acts on after the hold, the same as the
prediction's (rtctl.platform.predict), the modal tick's allocation, and the hold's record for
data.tdms when the recorder's notes' lock is busy (rtctl.runtime.loop).

The outer loop is built as rtctl run builds it (platform_outer_loop on config/platform.yaml's
platform and chamber plans) and driven with a PlatformSample's fields; no sim is needed for
the matrices it holds, which are the oracle: the wrench per payload velocity
``D = J^T G J^+_est J`` in the held modes' coordinates.
"""

from __future__ import annotations

import math
import sys
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent))
from platform_harness import PlatformSampleLike, gains, platform  # noqa: E402

from rtctl.control.platform_loops import held_modes, platform_outer_loop  # noqa: E402
from rtctl.platform.predict import platform_cascade_params  # noqa: E402
from rtctl.runtime.loop import PENDING_NOTES, Loop, LoopSettings  # noqa: E402
from rtctl.runtime.record import Recorder, read_run_changes  # noqa: E402

ZETAS = (0.1, 0.15, 0.2, 0.25, 0.3, 0.35)


def modal_loop(pf_cfg=None, **kw):
    """config/platform.yaml's modal outer loop as rtctl run builds it, started at rest."""
    cfg, pf, plans = pf_cfg or platform()
    margin = 0.3 * 98066.5
    exp = SimpleNamespace(rig=cfg, isolation=gains("modal", **kw),
                          setpoint_range_pa=(cfg.limits.min_pressure + margin, cfg.limits.max_pressure - margin))
    outer = platform_outer_loop(exp, plans, pf)
    sample = PlatformSampleLike(len(pf.names), len(cfg.chambers))
    outer.start(sample)
    return outer, sample


def loop_damping(outer) -> np.ndarray:
    """The modal loop's wrench per payload velocity (6x6): W = J^T tau, tau = G X'_hat,
    X'_hat = J^+_est v, v = J X' (ideal geophones)."""
    J = outer.J
    return J.T @ outer._G @ outer._Jp @ J


@pytest.mark.parametrize("kind, vented", [("tracking", True), ("stroke", True), ("sensor_invalid", False),
                                          (None, False)])
def test_a_held_struts_modal_loop_damps_each_mode_it_leaves_by_its_ratio(kind, vented):
    """With s3 held the modal skyhook acts on the modes the held strut leaves: for a valve
    stuck or a stroke at its stop (a chamber drains, the strut out wholly) the platform without
    s3's tangent modes (0.42 .. 2.70 Hz), for a lost sensor or no kind given (its valves obey
    u0, a sealed spring carrying its load) the eight struts' tangent modes; in those modes' coordinates the loop's
    damping matrix is diagonal, -2 zeta_j w_j on mode j (1e-9 of the diagonal), with a
    different ratio on each mode. The prediction (platform_cascade_params(held={'s3': kind}))
    takes the same modes."""
    cfg, pf, _ = platform()
    outer, _ = modal_loop(mode_damping=ZETAS)
    assert outer.hold_strut(2, "strut s3 held", kind) is None
    m = held_modes(pf, 2, kind)
    want = pf.failed[2].tangent_modes if vented else pf.tangent_modes
    assert np.array_equal(m.frequency_hz, want.frequency_hz)
    if vented:
        assert m.frequency_hz[0] == pytest.approx(0.421, abs=1e-3)
    w = 2.0 * math.pi * m.frequency_hz
    modal = m.shapes.T @ loop_damping(outer) @ m.shapes
    expected = -np.diag(2.0 * np.array(ZETAS) * w)
    scale = np.max(np.abs(expected))
    assert np.max(np.abs(modal - expected)) < 1e-9 * scale, np.round(modal / np.diag(expected)[:, None], 3)
    assert np.max(np.abs(outer._G[2])) < 1e-9 * np.max(np.abs(outer._G))      # nothing asked of s3

    spec = SimpleNamespace(isolation=SimpleNamespace(mode="modal", modes=[{"damping_ratio": z} for z in ZETAS]))
    exp = SimpleNamespace(open_loop=False, isolation=gains("modal", mode_damping=ZETAS), spec=spec)
    params = platform_cascade_params(cfg, exp, pf, plans=platform()[2], held={"s3": kind})
    assert np.array_equal(params["platform"]["modes"]["frequency_hz"], m.frequency_hz.tolist())
    assert np.array_equal(params["platform"]["modes"]["shapes"], m.shapes.tolist())


def test_the_modal_tick_allocates_nothing_that_lasts_beyond_a_few_floats():
    """The modal tick (PlatformIsolation.update: the estimate, the residual test, the skyhook,
    the eight struts' split and feed-forward) writes into preallocated float lists element by
    element: after 300 ticks of warm-up, on each of 400 ticks with fresh readings (a
    payload moving within every strut's range, so the null-space balancing does not run;
    the geophones a rigid payload's, so the residual test runs), the most memory the update
    holds at once beyond what it started with (tracemalloc's peak) is under 256 bytes (a
    handful of float objects: the residual test's numpy max held ~1 kB, the lists per tick,
    the per-strut tuples and the generator of the force norm ~500 bytes more on their own),
    and the setpoints are all set."""
    import tracemalloc

    outer, s = modal_loop()
    _, pf, _ = platform()
    t = np.arange(400) * 1e-3
    xd = np.array([0.004, 0.003, 0.002, 0.01, 0.008, 0.006])[:, None] * np.sin(2 * np.pi * 1.3 * t + np.arange(6)[:, None])
    V = (pf.J @ xd).T.tolist()                                 # a rigid payload's geophones: the residual test runs
    S = (0.002 * np.sin(2 * np.pi * 0.9 * t)[:, None] * np.ones(8)).tolist()

    def fresh(k):
        s.strut_velocity_m_s[:] = V[k % 400]
        s.strut_stroke_m[:] = S[k % 400]

    for k in range(300):
        fresh(k)
        outer.update(s, 1e-3)
    held = []
    tracemalloc.start()
    try:
        for k in range(300, 700):
            fresh(k)
            before = tracemalloc.get_traced_memory()[0]
            tracemalloc.reset_peak()
            outer.update(s, 1e-3)
            held.append(tracemalloc.get_traced_memory()[1] - before)
    finally:
        tracemalloc.stop()
    assert outer.state == "active" and outer.balanced_ticks == 0
    assert not outer.residual.stopped and not any(outer.sensor_dropped)
    assert all(math.isfinite(p) for p in outer.setpoint_pa) and any(f != 0.0 for f in outer.strut_force_n)
    assert max(held) < 256, (max(held), sorted(held)[len(held) // 2])


# --------------------------------------------------------------------------- the hold's record
# A real Loop over a real Recorder (its writer process, its data.tdms); the backend, controller,
# outer loop and safety block are stand-ins holding only what the loop's hold and missed-tick
# paths read, so that this thread can hold the notes' lock across them.
class _Safety:
    """What Loop._hold_struts and Loop._missed read of rtctl.runtime.safety.Safety."""

    def __init__(self) -> None:
        self.held, self.state, self.degraded, self.fault = [], "running", None, None
        self.struts = SimpleNamespace(chambers=[(0,)] * 8)
        self.next = None                     # what note_missed does on its next call

    def note_missed(self, k, t, missed, outer_on) -> bool:
        kind, cause = self.next
        rec = SimpleNamespace(t_s=t, tick=k, kind=kind, cause=cause)
        if kind == "missed_ticks":           # past the second bound: the trip
            self.fault, self.state = rec, "fault"
            return False
        self.degraded, self.state = rec, "degraded"
        return True


def _loop(tmp_path):
    rec = Recorder(tmp_path / "data.tdms", ["a"], block_rows=10, pool=4, wait_when_full=False)
    outer = SimpleNamespace(state="active", hold_strut=lambda i, cause, kind: None)
    ctl = SimpleNamespace(names=["a"], outer=outer, hold=lambda c: 2.5)
    backend = SimpleNamespace(hardware_timed=False)
    safety = _Safety()
    return Loop(backend, ctl, safety, rec, LoopSettings(rate_hz=1000.0, duration_s=None)), safety, rec


def _hold(loop, safety, i, t):
    safety.held.append({"strut": f"s{i + 1}", "index": i, "t_s": t, "tick": int(t * 1e3), "kind": "tracking",
                        "cause": f"strut s{i + 1}: valve stuck"})
    loop._hold_struts()


def test_a_held_struts_record_survives_a_busy_lock_and_the_transitions_after_it(tmp_path):
    """With the recorder's notes' lock held by another producer, a strut held (s3 at 1.0 s),
    then a degradation (missed ticks past the first bound at 1.5 s) and the trip (past the
    second at 2.0 s) each leave their record pending; once the lock is free the next tick's
    try writes all three, in order, into data.tdms's changes (the held strut's record was
    replaced by the degradation's and lost). The loop never waited on the lock."""
    loop, safety, rec = _loop(tmp_path)
    rec._notes_lock.acquire()
    try:
        _hold(loop, safety, 2, 1.0)
        safety.next = ("missed_share", "missed 5 % of the last 1 s")
        assert loop._missed(1500, 1.5, 3)
        safety.next = ("missed_ticks", "missed 20 % of the last 1 s")
        assert not loop._missed(2000, 2.0, 40)
        assert read_run_changes(tmp_path) == []
    finally:
        rec._notes_lock.release()
    loop._note_safety(wait=False)
    rec.close()
    got = [(r["kind"], r.get("strut"), r["t_s"]) for r in read_run_changes(tmp_path)]
    assert got == [("strut_held", "s3", 1.0), ("missed_share", None, 1.5), ("missed_ticks", None, 2.0)]
    assert loop.safety_notes_dropped == 0


def test_the_pending_queue_is_bounded_and_counts_what_it_drops(tmp_path):
    """Past PENDING_NOTES records pending at once (the lock held throughout), the newest are
    dropped and counted (safety_notes_dropped), the first PENDING_NOTES all reach data.tdms
    in order when the vent's try (which may wait) comes."""
    loop, safety, rec = _loop(tmp_path)
    rec._notes_lock.acquire()
    try:
        for i in range(PENDING_NOTES + 3):
            _hold(loop, safety, i % 8, 0.1 * (i + 1))
    finally:
        rec._notes_lock.release()
    assert loop.safety_notes_dropped == 3
    loop._note_safety(wait=True)
    rec.close()
    got = [r["t_s"] for r in read_run_changes(tmp_path)]
    assert got == [0.1 * (i + 1) for i in range(PENDING_NOTES)]


# --------------------------------------------------------------------------- a verdict it cannot drop
def seven_strut_loop():
    """config/platform.yaml's modal loop on seven of its struts (s3 left out): J's rows of s1,
    s5 and s7 are then needed (leverage 1: rank 5 without any of them), the other four share
    the one redundant reading."""
    cfg, pf, plans = platform()
    eight, _ = modal_loop()
    keep = [i for i in range(8) if i != 2]
    from rtctl.control.platform_loops import PlatformIsolation
    outer = PlatformIsolation([(eight.struts[i].lower, eight.struts[i].upper) for i in keep], pf.J[keep], pf.M,
                              pf.tangent_modes.shapes, 2.0 * math.pi * pf.tangent_modes.frequency_hz,
                              gains("modal"), n_poly=cfg.gas.n, dt=1e-3, n_chambers=16,
                              names=[pf.names[i] for i in keep])
    sample = PlatformSampleLike(7, 16)
    outer.start(sample)
    return outer, sample


def test_a_residual_verdict_on_a_strut_that_cannot_be_dropped_holds_that_strut(tmp_path):
    """On seven struts (s3 out) the needed rows (s1, s5, s7) have no leave-one-out estimate
    and are no candidates of the residual test (their geophones' faults do not show in it);
    when the test's verdict names a strut whose leave-one-out is refused (here s2's taken
    away, as a geometry whose rest loses rank would), the verdict is not lost: the loop records
    it (sensor_fault_strut, the cause naming the residual and the needed row, the time), the
    failing geophone is out of this tick's estimate, and the runtime loop takes the strut out
    through the safety block (a strut fault of kind geophone_residual: held under
    on_strut_fault: hold, the run degraded with the cause)."""
    outer, s = seven_strut_loop()
    needed = [i for i in range(7) if outer._loo[i] is None]
    assert [outer.names[i] for i in needed] == ["s1", "s5", "s7"]
    assert not any(outer.residual.live[i] for i in needed)
    k = outer.names.index("s2")
    outer._loo[k] = None
    for tick in range(1000):
        s.strut_velocity_m_s[k] = 0.01 if tick >= 200 else 0.0   # s2's geophone steps 0.01 m/s at 0.2 s
        outer.update(s, 1e-3)
        if outer.sensor_fault_strut >= 0:
            break
    assert outer.sensor_fault_strut == k and not any(outer.sensor_dropped)
    assert "residual test" in outer.sensor_fault_cause and "its row is needed" in outer.sensor_fault_cause
    assert 0.2 < outer.sensor_fault_t_s < 0.7

    loop, safety, rec = _loop(tmp_path)
    faults = []

    def strut_fault(i, t, tick, kind, cause):
        faults.append((i, kind, cause))
        return True

    safety.strut_fault = strut_fault
    safety.check_sample = lambda k, sample, applied: True
    safety.ok = True
    loop._outer, loop._started = outer, True
    assert loop._check(900, SimpleNamespace(t_s=0.9))
    rec.close()
    assert faults == [(k, "geophone_residual", outer.sensor_fault_cause)] and outer.sensor_fault_strut == -1


def test_a_stuck_valves_run_records_the_hold_and_counts_no_lost_record(tmp_path):
    """End to end (rtctl run --fast, config/platform.yaml, modal, s3_lower's valve stuck
    closed at 0.5 s): the run completes degraded with s3 held (kind stroke, its chamber drained
    onto its stop: the skyhook now on the modes without s3), data.tdms's changes hold its strut_held record, and summary.json's
    timing says no safety record was dropped (safety_notes_dropped 0)."""
    from test_platform_failure import STRUCK, run

    status, out, summary, _ = run(tmp_path, [STRUCK])
    assert status == 0, summary.get("faults")
    assert [h["strut"] for h in summary["platform"]["held_struts"]] == ["s3"]
    assert summary["platform"]["held_struts"][0]["kind"] == "stroke"     # it drains onto its stop first
    held = [r for r in read_run_changes(out) if r.get("kind") == "strut_held"]
    assert [r["strut"] for r in held] == ["s3"]
    assert summary["timing"]["safety_notes_dropped"] == 0

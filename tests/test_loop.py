"""rtctl.runtime.loop.Loop on the sim: order of the tick, counts, overruns without bursts, an
exception inside the tick still ends vented."""

import time
from pathlib import Path

import pytest

from rtctl.config import load_rig
from rtctl.control.pressure import Controller
from rtctl.experiment import load_experiment
from rtctl.runtime.loop import Loop, LoopSettings
from rtctl.plant import io_config, make_backend, plan
from rtctl.runtime.safety import Safety, SafetyLimits

ROOT = Path(__file__).resolve().parents[1]
SIM = ROOT / "config" / "sim.yaml"


def build(tmp_path, *, fast=True, duration=1.0, controller_cls=Controller, backend_wrap=None, rate=1000):
    exp_path = tmp_path / "exp.yaml"
    exp_path.write_text("kind: experiment\nname: t\nsetpoints:\n  all:\n    - hold: {duration_s: 1}\n"
                        "    - step: {to: 4.6 kgf/cm2 gauge, duration_s: 1}\n")
    text = SIM.read_text().replace("  rate_hz: 1000 ", f"  rate_hz: {rate} ")
    (tmp_path / "rig.yaml").write_text(text)
    cfg = load_rig(tmp_path / "rig.yaml")
    exp = load_experiment(exp_path, cfg)
    cfg = exp.rig
    names = list(cfg.chambers)
    plans = plan(cfg)
    backend = make_backend(cfg, fast=fast, p_init_pa=[plans[n].model.work_point_pa for n in names],
                           u_init_v=[plans[n].model.u0_v for n in names])
    if backend_wrap:
        backend = backend_wrap(backend)
    period = 1.0 / cfg.loop.rate_hz
    ctl = controller_cls([plans[n] for n in names], [exp.profiles[n] for n in names],
                         [cfg.chambers[n].limits_v for n in names], ticks_per_mpc=round(cfg.mpc.period_s / period),
                         loop_period_s=period, H=1.0, du_max=None, velocity_compensation=True)
    sc = cfg.safety
    safety = Safety(io_config(cfg), SafetyLimits(cfg.limits.max_pressure, cfg.limits.min_pressure,
                                                 sc.max_rate_pa_per_s, sc.stuck_time_s, sc.stuck_valve_move_v,
                                                 sc.overrun_consecutive, sc.overrun_window_ticks,
                                                 sc.overrun_window_max))
    loop = Loop(backend, ctl, safety, None, LoopSettings(rate_hz=cfg.loop.rate_hz, duration_s=duration,
                                                         vent_until_pa=sc.vent_until, vent_timeout_s=2.0))
    backend.open()
    return loop, backend


def test_a_fast_run_ticks_exactly_its_duration_and_ends_vented(tmp_path):
    loop, backend = build(tmp_path, duration=1.5)
    loop.run()
    assert loop.end_reason == "completed"
    assert loop.ticks_run == 1501               # ticks 0..1500; the last one ends the run
    assert loop.missed_ticks == 0 and loop.overruns == 0
    assert loop.controller.mpc_steps == 60      # every 50 ticks: 0, 50, ..., 1450, both chambers
    assert loop.controller.mpc_counts() == {"mpc_steps": 60, "mpc_steps_due": 60, "mpc_steps_late": 0,
                                            "mpc_periods_skipped": 0}
    assert loop.safety.state == "vented" and backend.last_commands() == [5.0, 5.0]


def test_the_tick_reads_then_checks_then_computes_then_writes(tmp_path):
    calls = []

    class Spy:
        def __init__(self, inner):
            self.inner, self.hardware_timed = inner, inner.hardware_timed

        def read(self):
            calls.append("read")
            return self.inner.read()

        def write(self, c):
            calls.append("write")
            return self.inner.write(c)

        def __getattr__(self, name):
            return getattr(self.inner, name)

    class SpyController(Controller):
        def compute(self, tick, sample):
            calls.append("compute")
            return super().compute(tick, sample)

    loop, _ = build(tmp_path, duration=0.005, controller_cls=SpyController, backend_wrap=Spy)
    loop.run()
    ticks = calls[: calls.index("write", 10) + 1]
    assert calls[:6] == ["read", "compute", "write", "read", "compute", "write"]
    assert ticks.count("read") == ticks.count("compute") == ticks.count("write")


def test_an_exception_inside_the_tick_still_ends_vented_with_its_cause(tmp_path):
    class Broken(Controller):
        def compute(self, tick, sample):
            if tick == 300:
                raise ZeroDivisionError("a bug in the controller")
            return super().compute(tick, sample)

    loop, backend = build(tmp_path, duration=1.0, controller_cls=Broken)
    loop.run()
    f = loop.safety.fault
    assert f.kind == "exception" and "ZeroDivisionError: a bug in the controller" in f.cause
    assert loop.safety.state in ("vented", "fault")
    assert backend.last_commands() in ([5.0, 5.0], [0.0, 0.0])


class VirtualTime:
    """The loop's clock, virtual: waiting jumps to the deadline (plus ``late(deadline)``, a
    host that wakes the loop late), and a tick costs what ``cost(tick)`` says (virtual s).
    With it the loop's timing rules are checked exactly, independent of the machine."""

    def __init__(self, cost=lambda k: 1e-4, late=lambda deadline: 0.0):
        self.t, self.cost, self.late = 1000.0, cost, late
        self.at: dict[int, float] = {}        # tick -> the virtual time its compute started

    def now(self) -> float:
        return self.t

    def wait_until(self, deadline, spin_s, *switch):
        if switch:                            # the loop's waits (the vent's have no switch arguments)
            self.t = max(self.t, deadline + self.late(deadline))
        else:
            self.t = max(self.t, deadline)
        return self.t

    def install(self, monkeypatch):
        import rtctl.runtime.loop as loop_mod

        monkeypatch.setattr(loop_mod, "now", self.now)
        monkeypatch.setattr(loop_mod, "wait_until", self.wait_until)
        clock = self

        class Costly(Controller):
            def compute(self, tick, sample):
                clock.at[tick] = clock.t
                clock.t += clock.cost(tick)
                return super().compute(tick, sample)

        return Costly


class OnDemand:
    """The fast sim as an on-demand backend: the loop paces itself (on the virtual clock)."""

    def __init__(self, inner):
        self.inner, self.hardware_timed = inner, False

    def __getattr__(self, name):
        return getattr(self.inner, name)


def test_an_overrun_is_counted_and_realigned_without_a_burst(tmp_path, monkeypatch):
    """Guards the loop's rule for a long tick: tick 200 takes 25 periods (5 ms each). The
    deadlines 201..224 are a whole period past when the loop comes back: skipped (24 missed
    ticks, one overrun), not run back to back; tick 225, past by less than a period, runs at
    once, late, and 226 waits for its own deadline. A single overrun does not trip."""
    period = 1 / 200
    clock = VirtualTime(cost=lambda k: 25 * period if k == 200 else 1e-4)
    loop, _ = build(tmp_path, duration=1.5, controller_cls=clock.install(monkeypatch), backend_wrap=OnDemand, rate=200)
    loop.run()
    assert loop.end_reason == "completed" and loop.safety.fault is None
    assert loop.missed_ticks == 24 and loop.overruns == 1
    ticks = sorted(clock.at)
    assert ticks[ticks.index(200) + 1] == 225                         # re-aligned: the missed ticks skipped
    at = clock.at
    assert at[225] == pytest.approx(at[200] + 25 * period + 1e-4)     # at once after the slow tick...
    assert at[226] == pytest.approx(at[200] + 26 * period)            # ...and then on its own deadline: no burst
    assert loop.ticks_run == 301 - 24                                 # ticks 0..300, less the skipped


def test_the_heartbeat_names_the_tick_running_after_skipped_deadlines(tmp_path, monkeypatch):
    """The supervisor watches Loop.tick and names it in "loop stalled at tick N": while the
    tick after a skip runs (tick 200 took 25 periods, 201..224 skipped), it is that tick, 225,
    not the one before the skip."""
    period = 1 / 200
    clock = VirtualTime(cost=lambda k: 25 * period if k == 200 else 1e-4)
    seen, loops = {}, []

    class Watched(clock.install(monkeypatch)):
        def compute(self, tick, sample):
            seen[tick] = loops[0].tick                 # what the supervisor would read now
            return super().compute(tick, sample)

    loop, _ = build(tmp_path, duration=1.5, controller_cls=Watched, backend_wrap=OnDemand, rate=200)
    loops.append(loop)
    loop.run()
    assert loop.missed_ticks == 24 and 201 not in seen
    assert seen[200] == 200 and seen[225] == 225 and seen[226] == 226


def test_a_tick_that_overruns_by_less_than_a_period_delays_the_next_one_without_losing_it(tmp_path, monkeypatch):
    """Guards the late-tick rule: tick 200 takes 1.4 periods. The next deadline has passed by
    then, but not by a whole period: tick 201 runs at once, late by 0.4 period (an overrun, no
    missed tick, its wake latency says 2 ms), and 202 waits for its own deadline (no burst)."""
    period = 1 / 200
    clock = VirtualTime(cost=lambda k: 1.4 * period if k == 200 else 1e-4)
    loop, _ = build(tmp_path, duration=1.5, controller_cls=clock.install(monkeypatch), backend_wrap=OnDemand, rate=200)
    loop.run()
    assert loop.end_reason == "completed" and loop.overruns == 1 and loop.missed_ticks == 0
    at = clock.at
    assert [k in at for k in (200, 201, 202)] == [True, True, True]    # the late tick ran, none skipped
    assert at[201] == pytest.approx(at[200] + 1.4 * period)            # at once after the slow one
    assert at[202] == pytest.approx(at[200] + 2 * period)              # 202 waited for its deadline
    assert loop.wake.max == pytest.approx(0.4 * period * 1e6, abs=1.0) # 201 started 2 ms late, and says so


def test_wake_ups_a_period_late_in_a_row_trip_the_overrun_limit(tmp_path, monkeypatch):
    """A host that keeps stopping the vCPU: from tick 100 on every wake-up comes 5.5 periods
    late, though each tick is short. Each is an overrun with 5 ticks missed, and in a row
    they must trip safety.overrun_consecutive (20 in sim.yaml) and end the run vented."""
    period, t_late = 1 / 200, []

    def late(deadline):
        if clock.at and max(clock.at) >= 100:
            t_late.append(deadline)
            return 5.5 * period
        return 0.0

    clock = VirtualTime(late=late)
    loop, backend = build(tmp_path, duration=4.0, controller_cls=clock.install(monkeypatch), backend_wrap=OnDemand,
                          rate=200)
    loop.run()
    f = loop.safety.fault
    assert f is not None and f.kind == "overrun" and "20 consecutive overruns" in f.cause, f
    assert loop.end_reason == "fault" and loop.overruns == 20 and loop.missed_ticks == 20 * 5
    assert loop.safety.state in ("vented", "fault") and backend.last_commands() in ([5.0, 5.0], [0.0, 0.0])


def test_a_loop_that_resumes_after_the_supervisor_vented_writes_nothing_more(tmp_path):
    """The supervisor vents a stalled loop; if the blocked read then returns, the loop must
    not drive the valves again (it would undo the vent)."""
    import threading

    from rtctl.run import Supervisor

    writes_after_vent = []
    vented = threading.Event()

    class BlocksOnce:
        def __init__(self, inner):
            self.inner, self.hardware_timed, self.n = inner, inner.hardware_timed, 0

        def read(self):
            self.n += 1
            if self.n == 300:
                time.sleep(0.6)            # longer than the 0.2 s stall timeout
            return self.inner.read()

        def write(self, c):
            if vented.is_set():
                writes_after_vent.append(list(c))
            return self.inner.write(c)

        def __getattr__(self, name):
            return getattr(self.inner, name)

    loop, backend = build(tmp_path, fast=False, duration=2.0, backend_wrap=BlocksOnce, rate=500)

    def on_stall(tick, for_s):
        backend.vent()
        loop.safety.trip(tick * loop.period, tick, "stall", f"stalled {for_s:.2f} s")
        vented.set()

    sup = Supervisor(loop, 0.2, on_stall)
    th = threading.Thread(target=loop.run)
    th.start()
    sup.start()
    th.join(timeout=30)
    sup.stop()
    assert vented.is_set() and loop.safety.fault.kind == "stall"
    assert writes_after_vent == []
    assert backend.last_commands() in ([0.0, 0.0], [5.0, 5.0])   # safe, or rest after a confirmed vent


def test_other_threads_may_break_in_only_while_the_loop_waits(tmp_path):
    """The interpreter's switch interval: short while the loop waits (a thread that holds the
    lock when the loop wakes hands it back within 20 us), long while it ticks (no other
    thread may force the lock away mid-tick); restored when the run ends."""
    import sys

    from rtctl.runtime.loop import SWITCH_TICK_S, SWITCH_WAIT_S

    for fast in (False, True):      # on demand: the loop sleeps; fast sim: the read is the wait
        seen = {"read": set(), "write": set()}

        class Spy:
            def __init__(self, inner):
                self.inner, self.hardware_timed = inner, inner.hardware_timed

            def read(self):
                if loop.safety.state == "running":
                    seen["read"].add(sys.getswitchinterval())
                return self.inner.read()

            def write(self, c):
                if loop.safety.state == "running":
                    seen["write"].add(sys.getswitchinterval())
                return self.inner.write(c)

            def __getattr__(self, name):
                return getattr(self.inner, name)

        before = sys.getswitchinterval()
        loop, _ = build(tmp_path, fast=fast, duration=0.05, backend_wrap=Spy)
        loop.run()
        assert loop.end_reason == "completed"
        us = lambda xs: {round(x * 1e6) for x in xs}   # the interpreter keeps whole microseconds
        assert us(seen["write"]) == us([SWITCH_TICK_S]), (fast, seen)
        assert us(seen["read"]) == us([SWITCH_WAIT_S if fast else SWITCH_TICK_S]), (fast, seen)
        assert sys.getswitchinterval() == before


def _locked_kb() -> int:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmLck:"):
            return int(line.split()[1])
    raise AssertionError("no VmLck in /proc/self/status")


def test_the_memory_lock_is_held_while_the_loop_runs_and_given_back_when_it_ends(tmp_path):
    """mlockall for the loop, munlockall after its vent: the summary that follows reads the
    run's data back, and must not grow locked memory by the size of the run."""
    import dataclasses

    loop, backend = build(tmp_path, duration=0.2)
    loop.s = dataclasses.replace(loop.s, lock_memory=True)
    during = []
    read = backend.read

    def sampled():
        if not during:
            during.append(_locked_kb())
        return read()

    backend.read = sampled
    assert _locked_kb() == 0
    loop.run()
    assert loop.end_reason == "completed"
    if any("mlockall not permitted" in n for n in loop.rt.notes):   # without the right: said, not locked
        assert during == [0]
    else:
        assert during[0] > 10_000                  # kB: the interpreter, numpy, the sim, all locked
    assert _locked_kb() == 0                       # and given back

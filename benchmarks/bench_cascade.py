"""What the cascade costs: the outer loop's share of a tick, and the sim with the payload free.

    python benchmarks/bench_cascade.py                 # table
    python benchmarks/bench_cascade.py --check         # exit 1 if a target is missed
    python benchmarks/bench_cascade.py --json out.json --ticks 20000 --rounds 10

Side by side in one run, interleaved so that the host's drift hits all alike (the two ticks
alternate tick by tick: in blocks of a thousand, the host's own slow drift of a few us
would be larger than the difference measured):

- ``cascade tick``: the real tick (``rtctl.runtime.loop.Loop._tick``, a real Recorder) of
  ``config/experiments/isolation_active.yaml`` on the fast sim: the payload free on the strut,
  the base shaken, the outer loop (rtctl.control.isolation) giving the setpoints, the MPC.
- ``inner-only tick``, its anchor: the same loop, the same free payload and excitation, the
  outer loop left out (the chambers hold the work point from a profile).
  The difference of the two p50 is what the outer loop adds to a tick (its update, its force
  feed-forward, its two recorded columns).
- ``outer loop update``: ``StrutIsolation.update`` alone, p50.
- ``sim with mechanics``: the sim backend's ``read()`` + ``write()`` with the payload free and
  the base shaken, as ticks per second; its anchor, the same sim with the piston clamped.
- ``orifice call``: one ``hal.physics.orifice_mass_flow`` call, p50: a yardstick of this
  host's Python speed at the moment (bench_sim.py uses it too), so that a reader can scale the
  microseconds of a slow (shared, throttled) host: the outer loop's cost in orifice calls.

Targets (issue 10): the outer loop adds at most 3 us to a tick; the fast sim with mechanics
does at least 30,000 ticks/s with 2 chambers.
"""

from __future__ import annotations

import argparse
import dataclasses
import gc
import json
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from bench_tick import helpers_off_loop_cpu, machine, pin_loop_cpu, stats_us, time_read_write, time_ticks  # noqa: E402
from hal.physics import orifice_mass_flow  # noqa: E402
from rtctl.assemble import backend_for, controller_for, safety_for  # noqa: E402
from rtctl.config import load_rig  # noqa: E402
from rtctl.control.profile import Profile, Segment  # noqa: E402
from rtctl.experiment import load_experiment  # noqa: E402
from rtctl.plant import io_config, make_backend, plan  # noqa: E402
from rtctl.runtime.loop import Loop, LoopSettings  # noqa: E402
from rtctl.runtime.record import Recorder, strut_columns  # noqa: E402

SIM_YAML = ROOT / "config" / "sim.yaml"
ACTIVE = ROOT / "config" / "experiments" / "isolation_active.yaml"
TARGET_ADDED_US = 3.0
TARGET_TICKS_PER_S = 30_000.0


class TickCase:
    """A loop on the fast sim whose tick is timed; ``outer``: with the outer loop or without."""

    def __init__(self, exp, plans, workdir: Path, outer: bool) -> None:
        if not outer:   # the same free payload and shaken base; the chambers hold the work point
            hold = {n: Profile([Segment("hold", 0.0, exp.duration_s, p.model.work_point_pa)], p.model.work_point_pa)
                    for n, p in plans.items()}
            exp = dataclasses.replace(exp, isolation=None, profiles=hold)
        self.name = "cascade tick" if outer else "inner-only tick"
        cfg, names = exp.rig, list(exp.rig.chambers)
        self.backend = backend_for(exp, plans, fast=True)
        ctl = controller_for(exp, plans)
        self.outer = ctl.outer
        self.recorder = Recorder(workdir / f"{'outer' if outer else 'inner'}.tdms", names, block_rows=100,
                                 wait_when_full=True, extra=strut_columns(io_config(cfg), ctl.outer))
        self.safety = safety_for(cfg, exp.isolation)
        sc = cfg.safety
        self.loop = Loop(self.backend, ctl, self.safety, self.recorder, LoopSettings(
            rate_hz=cfg.loop.rate_hz, duration_s=exp.duration_s, vent_until_pa=sc.vent_until,
            vent_timeout_s=sc.vent_timeout_s))
        self.k = 0
        self.ns: list[int] = []
        self.update_ns: list[int] = []

    def open(self) -> None:
        self.backend.open()
        self.backend.start()

    def close(self) -> None:
        try:
            self.backend.close()
        finally:
            self.recorder.close()

    def ticks(self, count: int, keep: bool) -> None:
        out, self.k = time_ticks(self.loop, self.k, count, self.name)
        if keep:
            self.ns += out

    def updates(self, count: int) -> None:
        """The outer loop's update alone, on the last sample (its state moves on; harmless here)."""
        if self.outer is None:
            return
        update, sample, clock = self.outer.update, self.loop.last_sample, time.perf_counter_ns
        dt = self.outer.dt
        out = [0] * count
        for i in range(count):
            t0 = clock()
            update(sample, dt)
            out[i] = clock() - t0
        self.update_ns += out


class SimCase:
    """The sim backend's read + write: with the payload free and the base shaken, or clamped."""

    def __init__(self, exp, plans, free: bool) -> None:
        self.name = "sim with mechanics" if free else "sim, piston clamped"
        names = list(exp.rig.chambers)
        if free:
            self.backend = backend_for(exp, plans, fast=True)
        else:
            self.backend = make_backend(exp.rig, fast=True, p_init_pa=[plans[n].model.work_point_pa for n in names],
                                        u_init_v=[plans[n].model.u0_v for n in names])
        self.cmd = [plans[n].model.u0_v for n in names]
        self.ns: list[int] = []

    def run(self, count: int, keep: bool) -> None:
        out = time_read_write(self.backend, self.cmd, count)
        if keep:
            self.ns += out


def orifice_calls(count: int) -> list[int]:
    f, clock = orifice_mass_flow, time.perf_counter_ns
    out = [0] * count
    for i in range(count):
        t0 = clock()
        f(7.0e5, 5.3e5, 2.75e-8, 0.3, 293.15)
        out[i] = clock() - t0
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--check", action="store_true", help="exit 1 if a target is missed")
    ap.add_argument("--ticks", type=int, default=10_000, help="timed ticks per case (default 10000)")
    ap.add_argument("--rounds", type=int, default=10, help="rounds the ticks are split into, interleaved")
    ap.add_argument("--warmup", type=int, default=2000, help="untimed ticks first (tick 0 starts the controller)")
    ap.add_argument("--json", metavar="FILE", help="write every number to FILE")
    args = ap.parse_args(argv)
    per_round = max(1, args.ticks // args.rounds)
    mach = machine()
    print(f"machine: {mach['cores']} logical cores ({mach['affinity']} usable), kernel {mach['kernel']}, "
          f"Python {mach['python']} ({mach['machine']})")
    cfg = load_rig(SIM_YAML)
    exp = load_experiment(ACTIVE, cfg)
    need_s = (args.warmup + per_round * args.rounds) / cfg.loop.rate_hz
    if exp.duration_s < need_s + 1.0:
        raise SystemExit(f"{ACTIVE} lasts {exp.duration_s:g} s, the benchmark needs {need_s:.0f} s: fewer --ticks")
    plans = plan(exp.rig)
    print(f"{ACTIVE.relative_to(ROOT)} on the fast sim; {per_round * args.rounds} timed ticks per case in "
          f"{args.rounds} interleaved rounds after {args.warmup} warm-up ticks; gc frozen and disabled")
    res: dict = {}
    with tempfile.TemporaryDirectory(prefix="bench_cascade_") as tmp:
        loop_cpu = helpers_off_loop_cpu()
        ticks = [TickCase(exp, plans, Path(tmp), outer=True), TickCase(exp, plans, Path(tmp), outer=False)]
        sims = [SimCase(exp, plans, free=True), SimCase(exp, plans, free=False)]
        try:
            for c in ticks:
                c.open()
            for s in sims:
                s.backend.open()
                s.backend.start()
            print(f"affinity: {pin_loop_cpu(loop_cpu)}")
            for c in ticks:
                c.ticks(args.warmup, keep=False)
            for s in sims:
                s.run(args.warmup, keep=False)
            orifice_ns: list[int] = []
            gc.collect()
            gc.freeze()
            gc.disable()
            try:
                for r in range(args.rounds):
                    pair = ticks if r % 2 == 0 else ticks[::-1]
                    for _ in range(per_round):
                        for c in pair:
                            c.ticks(1, keep=True)
                    ticks[0].updates(per_round)
                    orifice_ns += orifice_calls(per_round)
                    for s in (sims if r % 2 == 0 else sims[::-1]):
                        s.run(per_round, keep=True)
            finally:
                gc.enable()
                gc.unfreeze()
            for c in ticks:
                res[c.name] = stats_us(c.ns)
            res["outer loop update"] = stats_us(ticks[0].update_ns)
            res["orifice call"] = stats_us(orifice_ns)
            for s in sims:
                res[s.name] = stats_us(s.ns)
            states = {c.name: c.safety.state for c in ticks}
        finally:
            for c in ticks:
                c.close()
            for s in sims:
                s.backend.close()
    added = res["cascade tick"]["p50"] - res["inner-only tick"]["p50"]
    mech_tps = 1e6 / res["sim with mechanics"]["p50"]
    clamped_tps = 1e6 / res["sim, piston clamped"]["p50"]
    print()
    print(f"{'case':<22} {'p50 us':>8} {'p99 us':>8} {'mean us':>8}")
    for name, st in res.items():
        print(f"{name:<22} {st['p50']:>8.2f} {st['p99']:>8.2f} {st['mean']:>8.2f}")
    print()
    yard = res["orifice call"]["p50"]
    print(f"outer loop adds {added:.2f} us to a tick (cascade {res['cascade tick']['p50']:.2f} - inner-only "
          f"{res['inner-only tick']['p50']:.2f} us p50) = {added / yard:.1f} orifice calls of {yard:.3f} us; "
          f"its update alone {res['outer loop update']['p50']:.2f} us ({res['outer loop update']['p50'] / yard:.1f} calls)")
    print(f"sim with mechanics: {mech_tps:,.0f} ticks/s (read+write p50); piston clamped {clamped_tps:,.0f} ticks/s "
          f"in the same run ({mech_tps / clamped_tps:.2f}x)")
    for name, state in states.items():
        if state != "running":
            print(f"WARNING: {name} ended in state {state}")
    checks = [(f"outer loop adds <= {TARGET_ADDED_US:g} us to a tick", added <= TARGET_ADDED_US, f"{added:.2f} us"),
              (f"sim with mechanics >= {TARGET_TICKS_PER_S:,.0f} ticks/s, 2 chambers", mech_tps >= TARGET_TICKS_PER_S,
               f"{mech_tps:,.0f} ticks/s")]
    for name, ok, detail in checks:
        print(f"target: {name}: {detail}  {'PASS' if ok else 'FAIL'}")
    failed = [c for c in checks if not c[1]]
    print("result: " + ("PASS" if not failed else "FAIL"))
    if args.json:
        Path(args.json).write_text(json.dumps({"machine": mach, "settings": vars(args), "cases": res,
                                               "added_us": added, "added_orifice_calls": added / yard,
                                               "mechanics_ticks_per_s": mech_tps,
                                               "clamped_ticks_per_s": clamped_tps,
                                               "checks": [{"check": c[0], "pass": c[1], "detail": c[2]}
                                                          for c in checks]}, indent=2) + "\n")
    return 1 if (args.check and failed) else 0


if __name__ == "__main__":
    sys.exit(main())

"""Throughput of the platform's fast sim (hal.platform) beside today's 2-chamber strut sim.

    python benchmarks/bench_platform.py            # report
    python benchmarks/bench_platform.py --check    # also exit 1 if the target is missed
    python benchmarks/bench_platform.py --ticks 2000 --rounds 10 --json out.json

One tick is one loop period of the fast sim (1 kHz, config/sim.yaml's ``sim.step_s`` 0.5 ms:
two integration steps) with the valve commands held over it and changed between ticks, as
the loop writes them. Cases, timed in interleaved rounds in one process pinned to one CPU
(gc frozen and disabled while timing), medians over the rounds:

- ``platform``: ``PlatformRig.advance`` of eight of config/sim.yaml's struts (16 chambers)
  under a 600 kg payload in an octo-strut layout (four mirror pairs around two rings), the
  base moving in all six axes (a sine per axis, hal.excitation.SixAxisMotion: what a
  platform run plays), each chamber's command its holding command less a position term on
  its strut's stroke (the loop's part of a tick, two numpy calls) and 0.05 V alternating;
- ``platform + sensors``: the same with ``PlatformSensors.read`` (every LVDT, stroke rate,
  geophone and two accelerometers, each with its noise stream) each tick;
- ``strut``: ``hal.rig.SimRig.advance`` of config/sim.yaml's strut, its payload free on the
  base sine (2 chambers): the same plant work for one strut;
- ``strut backend``: ``SimBackend.read`` + ``write`` of the same free strut (what
  ``rtctl run --sim --fast`` ticks: the strut plus its card, noise and 12 bits);
- anchors: one 16-element ``numpy.add`` (the host's numpy call cost at the moment) and one
  ``hal.physics.orifice_mass_flow`` call (its Python speed), so that runs on a loaded host
  compare.

Each round times a block of ticks by the wall clock and by the thread's CPU time
(``time.thread_time_ns``); ticks/s is the CPU time's, what one core does (a loaded host's other
processes lengthen the wall clock's, printed beside it).

Target (issue 26): the platform at least 5,000 ticks/s on one core.

Measured (Python 3.11, numpy 2.4, on the 2-core development host shared with seven other
jobs, load 7-8, five runs of the defaults): the platform 6,050-10,300 ticks/s, 9.5-12.8x the
strut's tick (strut 65,000-123,000; the slow runs are the host's: a numpy call then costs
0.63 us instead of 0.37), with the sensors 5,200-8,900; the step before this one (hal/platform.py
at 504a0cb) was 1.45x slower on the same benchmark in the same process. A step is about forty
numpy calls and some 200 float operations in Python (about half the time each); a compiled
kernel (numba, not a dependency) would make it one call, some ten to fifty times faster: worth
it only if the platform must run far faster than its loop (a sweep of many platforms).
"""

from __future__ import annotations

import argparse
import gc
import json
import math
import os
import platform as host
import statistics
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from hal.excitation import SixAxisMotion, sine  # noqa: E402
from hal.physics import KGF_CM2, P_ATM, net_mass_flow, orifice_mass_flow  # noqa: E402
from hal.platform import (Accelerometer, Payload, PlatformParameters, PlatformRig, PlatformSensors,  # noqa: E402
                          PlatformStrut, jacobian)
from rtctl.config import load_rig  # noqa: E402
from rtctl.plant import chamber_models, make_backend, sensor_models_of, sim_rig  # noqa: E402

sys.path.insert(0, str(ROOT / "benchmarks"))
from bench_sim import pin_one_core  # noqa: E402  (the same pinning as the strut's benchmark)

SIM_YAML = ROOT / "config" / "sim.yaml"
TARGET_TICKS_PER_S = 5_000.0
P0 = 4.4 * KGF_CM2 + P_ATM
MASS_KG = 600.0
BASE_LEVELS = (0.3, 0.3, 0.3, 3e-3, 3e-3, 3e-3)   # m/s^2, rad/s^2: every stroke inside its stops (under 1 mm)
POSITION_GAIN_V_PER_M = 5.0                       # each lower chamber's command down, upper's up, per m of stroke


def holding_command(valve, bleed, gas, p: float) -> float:
    """The valve command (V) that holds a chamber at ``p`` against its bleed (bisection)."""
    lo, hi = valve.u_min, valve.u_max
    for _ in range(60):
        mid = 0.5 * (lo + hi)
        lo, hi = (lo, mid) if net_mass_flow(mid, p, valve, bleed, gas) > 0.0 else (mid, hi)
    return 0.5 * (lo + hi)


def octo_platform(cfg, seconds: float):
    """Eight of config/sim.yaml's struts under the benchmark's payload, at the pressures that
    carry it (minimum-norm strut forces, Eq. 3 with the upper chamber at the work point), on a
    base shaken in six axes; and the strut's rig."""
    u0 = chamber_models(cfg)["lower"].u0_v
    rig = sim_rig(cfg, p_init_pa=P0, u_init_v=u0, free=True)
    ch = {c.name: c for c in rig.chambers}
    lo, up, mech = ch["lower"], ch["upper"], rig.strut
    a, b = [], []
    for k in range(4):
        az = math.radians(45 + 90 * k)
        for sg in (1, -1):
            ta, tb = az + sg * math.radians(25), az - sg * math.radians(10)
            a.append([0.45 * math.cos(ta), 0.45 * math.sin(ta), 0.0])
            b.append([0.30 * math.cos(tb), 0.30 * math.sin(tb), 0.35])
    a, b = np.array(a), np.array(b)
    com = np.array([0.0, 0.0, 0.45])
    tau = np.linalg.lstsq(jacobian(a, b, com).T, [0.0, 0.0, MASS_KG * mech.g, 0.0, 0.0, 0.0], rcond=None)[0]
    A_d, A_u, p_a = lo.geometry.area_m2, up.geometry.area_m2, rig.gas.p_a
    p = np.array([p_a + (tau + (P0 - p_a) * A_u) / A_d, np.full(8, P0)])
    struts = tuple(PlatformStrut(f"s{i + 1}", lo.geometry, up.geometry, lo.valve, up.valve, lo.bleed,
                                 mech.damping_n_s_per_m, mech.stroke_limit_m) for i in range(8))
    u = np.array([[holding_command(lo.valve, lo.bleed, rig.gas, x) for x in row] for row in p])
    params = PlatformParameters(a, b, struts, Payload(MASS_KG, np.diag([60.0, 60.0, 90.0]), com), rig.gas, p, u,
                                accelerometers=(Accelerometer("payload_x", "payload", [0.3, 0.0, 0.4], [1, 0, 0]),
                                                Accelerometer("base_z", "base", [0.4, 0.0, 0.0], [0, 0, 1])))
    step = cfg.sim.step_s
    base = SixAxisMotion([(axis, sine(level, f, seconds, step_s=step)) for axis, level, f in
                          zip(("x", "y", "z", "rx", "ry", "rz"), BASE_LEVELS, (3.1, 3.7, 4.3, 5.3, 6.1, 7.9))])
    plat = PlatformRig(params, step_s=step, valve_time_constant_s=cfg.sim.valve_time_constant_s, base=base,
                       sensors=sensor_models_of(cfg))
    return plat, u


def _timed(body, count: int) -> tuple[int, int]:
    """(wall ns, this thread's CPU ns) of ``count`` calls of ``body(i)``."""
    wall, cpu = time.perf_counter_ns, time.thread_time_ns
    w0, c0 = wall(), cpu()
    for i in range(count):
        body(i)
    return wall() - w0, cpu() - c0


def platform_tick(plat, u, sensors=None):
    """One tick of the platform as a loop drives it: each chamber's command its holding
    command, less a position term on its strut's stroke (POSITION_GAIN_V_PER_M: with the
    valves at fixed commands the platform has no stiffness below its chambers' corner and its
    rocking drifts onto the stops in a few seconds), plus 0.05 V alternating tick by tick; one
    period advanced (and the sensors read)."""
    advance, cmd, hi, lo = plat.advance, plat.u_cmd, u + 0.05, u - 0.05
    gain, term, stroke = np.array([[-POSITION_GAIN_V_PER_M], [POSITION_GAIN_V_PER_M]]), np.empty_like(u), plat.stroke_m
    read = sensors.read if sensors is not None else None

    def tick(i: int) -> None:
        np.multiply(gain, stroke, out=term)
        np.add(hi if i & 1 else lo, term, out=cmd)
        advance(1e-3)
        if read is not None:
            read()
    return tick


def strut_tick(rig, u0: float):
    """One tick of the strut's SimRig: the commands changed, one period advanced."""
    advance, cmd = rig.advance, rig.u_cmd

    def tick(i: int) -> None:
        cmd[0] = cmd[1] = u0 + (0.05 if i & 1 else -0.05)
        advance(1e-3)
    return tick


def backend_tick(backend, u0: float):
    read, write = backend.read, backend.write
    hi, lo = [u0 + 0.05] * 2, [u0 - 0.05] * 2

    def tick(i: int) -> None:
        read()
        write(hi if i & 1 else lo)
    return tick


def anchor_tick(what: str):
    a, b, o = np.ones(16), np.ones(16), np.empty(16)
    if what == "numpy":
        return lambda i: np.add(a, b, out=o)
    return lambda i: orifice_mass_flow(7.0e5, 5.3e5, 2.75e-8, 0.3, 293.15)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--check", action="store_true", help="exit 1 if the platform's target is missed")
    ap.add_argument("--ticks", type=int, default=1000, help="timed ticks per case per round (default 1000)")
    ap.add_argument("--rounds", type=int, default=10, help="interleaved rounds (default 10)")
    ap.add_argument("--target", type=float, default=TARGET_TICKS_PER_S,
                    help=f"platform ticks/s required (default {TARGET_TICKS_PER_S:,.0f})")
    ap.add_argument("--json", metavar="FILE", help="write every number to FILE")
    args = ap.parse_args(argv)
    pin = pin_one_core()
    print(f"machine: {host.machine()}, {os.cpu_count()} logical cores ({pin}); Python {host.python_version()}, "
          f"numpy {np.__version__}; load {'%.2f %.2f %.2f' % os.getloadavg()}")
    cfg = load_rig(SIM_YAML)
    seconds = (args.rounds + 1) * args.ticks / 1000.0 + 2.0
    plat, u = octo_platform(cfg, seconds)
    plat_s, _ = octo_platform(cfg, seconds)
    sensors = PlatformSensors(plat_s, noise={"stroke": 2e-6, "payload_velocity": 2e-5, "accel": 2e-3}, seed=1)
    u0 = chamber_models(cfg)["lower"].u0_v
    strut = sim_rig(cfg, p_init_pa=P0, u_init_v=u0, free=True, base=sine(1.0, 3.1, seconds, step_s=cfg.sim.step_s))
    backend = make_backend(cfg, fast=True, p_init_pa=P0, u_init_v=u0, free=True,
                           base=sine(1.0, 3.1, seconds, step_s=cfg.sim.step_s))
    steps, _, _ = plat.substeps(1e-3)
    print(f"one tick = 1 ms of simulated time in {steps} steps of {cfg.sim.step_s * 1e3:g} ms; "
          f"{args.ticks} ticks x {args.rounds} interleaved rounds per case")
    cases = {
        "platform": platform_tick(plat, u),
        "platform + sensors": platform_tick(plat_s, u, sensors),
        "strut": strut_tick(strut, u0),
        "strut backend": backend_tick(backend, u0),
        "numpy add (16)": anchor_tick("numpy"),
        "orifice call": anchor_tick("orifice"),
    }
    rounds: dict[str, list[tuple[int, int]]] = {k: [] for k in cases}
    with backend:
        backend.start()
        for f in cases.values():
            _timed(f, max(1, args.ticks // 10))          # warm up
        gc.collect()
        gc.freeze()
        gc.disable()
        try:
            names = list(cases)
            for r in range(args.rounds):
                for name in (names if r % 2 == 0 else names[::-1]):
                    rounds[name].append(_timed(cases[name], args.ticks))
        finally:
            gc.enable()
            gc.unfreeze()
    res = {}
    for name in cases:
        wall = [w / args.ticks / 1e3 for w, _ in rounds[name]]
        cpu = [c / args.ticks / 1e3 for _, c in rounds[name]]
        res[name] = {"cpu_us": statistics.median(cpu), "wall_us": statistics.median(wall),
                     "ticks_per_s": 1e6 / statistics.median(cpu), "wall_ticks_per_s": 1e6 / statistics.median(wall),
                     "spread": (max(cpu) - min(cpu)) / statistics.median(cpu)}
    yard = res["numpy add (16)"]["cpu_us"]
    print()
    head = (f"{'case':<20} {'ticks/s':>10} {'CPU us':>8} {'wall us':>8} {'wall t/s':>10} {'x numpy add':>11} "
            f"{'spread':>7}")
    print(head)
    print("-" * len(head))
    ticked = ("platform", "platform + sensors", "strut", "strut backend")
    for name, st in res.items():
        tps = f"{st['ticks_per_s']:>10,.0f}" if name in ticked else f"{'-':>10}"
        wtps = f"{st['wall_ticks_per_s']:>10,.0f}" if name in ticked else f"{'-':>10}"
        print(f"{name:<20} {tps} {st['cpu_us']:>8.2f} {st['wall_us']:>8.2f} {wtps} {st['cpu_us'] / yard:>11.0f} "
              f"{st['spread']:>6.0%}")
    p, s = res["platform"], res["strut"]
    ratio = p["cpu_us"] / s["cpu_us"]
    print()
    print("ticks/s: the thread's CPU time per tick (median over the rounds): what one core does; wall t/s:")
    print("the wall clock's, which a loaded host's other processes lengthen. spread: (max - min) / median, CPU.")
    print(f"platform (16 chambers, six axes) / strut (2 chambers, one axis): {ratio:.1f}x the strut's tick "
          f"({p['ticks_per_s']:,.0f} against {s['ticks_per_s']:,.0f} ticks/s in the same run)")
    print(f"a platform tick costs {p['cpu_us'] / yard:.0f} 16-element numpy calls of {yard:.2f} us and "
          f"{p['cpu_us'] / res['orifice call']['cpu_us']:.0f} orifice_mass_flow calls of "
          f"{res['orifice call']['cpu_us']:.2f} us on this host now")
    ok = p["ticks_per_s"] >= args.target
    print(f"target: platform >= {args.target:,.0f} ticks/s on one core: {p['ticks_per_s']:,.0f} "
          f"({p['ticks_per_s'] / args.target:.2f}x) {'PASS' if ok else 'FAIL'}")
    if args.json:
        Path(args.json).write_text(json.dumps({"settings": vars(args), "cases": res, "platform_over_strut": ratio,
                                               "target_ticks_per_s": args.target, "pass": ok}, indent=2) + "\n")
    return 1 if (args.check and not ok) else 0


if __name__ == "__main__":
    sys.exit(main())

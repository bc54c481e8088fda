"""Cost of a platform's outer loop per tick (rtctl.control.platform_loops) beside the strut's.

    python benchmarks/bench_platform_loops.py                 # report
    python benchmarks/bench_platform_loops.py --ticks 5000 --rounds 7 --json out.json

One tick is one ``update(sample, dt)`` with fresh readings (each strut's stroke and geophone
moving, precomputed), as the loop calls it before the 16 MPC steps' chambers. Cases, timed in
interleaved rounds in one process pinned to one CPU (gc frozen and disabled while timing),
medians over the rounds, by the thread's CPU time:

- ``strut``: today's :class:`rtctl.control.isolation.StrutIsolation.update` (one strut, its
  skyhook on its geophone): the anchor;
- ``decentralized``: config/platform.yaml's eight struts, one StrutIsolation each through
  their per-strut views;
- ``modal``: the modal loop (X' = J^+ v, Eq. M1-M2 as products into preallocated arrays,
  the eight struts' split and feed-forward) with its residual test;
- ``modal, balancing``: the same with strut s1 extended 12 mm and a demand beyond its range
  on every tick, so that the null-space least squares (Eq. M3) runs each time (its worst case).

Each is printed in microseconds per tick and as a ratio to ``strut`` in the same run, so
that runs on a loaded host compare, beside the most memory one update holds at once beyond what
it started with (tracemalloc's peak, largest over ``--alloc-ticks`` ticks after the timing: the
transient allocation per tick; a few float objects when the tick writes into preallocated lists).
"""

from __future__ import annotations

import argparse
import gc
import json
import math
import statistics
import sys
import time
import tracemalloc
from pathlib import Path
from types import SimpleNamespace

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from rtctl.control.isolation import IsolationGains, StrutIsolation  # noqa: E402
from rtctl.control.platform_loops import PlatformGains, platform_outer_loop  # noqa: E402
from rtctl.plant import plan  # noqa: E402
from rtctl.platform.model import load_platform  # noqa: E402

sys.path.insert(0, str(ROOT / "benchmarks"))
from bench_sim import pin_one_core  # noqa: E402  (the same pinning as the strut's benchmark)

PLATFORM_YAML = ROOT / "config" / "platform.yaml"


class _Sample:
    """A PlatformSample's fields the outer loop reads (and a strut Sample's)."""

    def __init__(self, n: int) -> None:
        self.strut_stroke_m, self.strut_velocity_m_s = [0.0] * n, [0.0] * n
        self.stroke_m = self.payload_velocity_m_s = self.velocity_m_s = self.payload_accel_m_s2 = math.nan


def build(ticks: int):
    """The four cases: (name, update(k) -> None) with the readings of tick k precomputed."""
    cfg, pf = load_platform(PLATFORM_YAML)
    plans = plan(cfg)
    margin = 0.3 * 98066.5
    window = (cfg.limits.min_pressure + margin, cfg.limits.max_pressure - margin)
    t = np.arange(ticks) * 1e-3
    xd = np.array([0.004, 0.003, 0.002, 0.01, 0.008, 0.006])[:, None] * np.sin(2 * np.pi * 1.3 * t + np.arange(6)[:, None])
    v = (pf.J @ xd).T                                        # the geophones of a rigid payload
    s = 0.002 * np.sin(2 * np.pi * 0.9 * t)[:, None] * np.ones(8)
    cases = []
    sky = dict(skyhook_n_s_per_m=1500.0)

    def outer(gains):
        return platform_outer_loop(SimpleNamespace(rig=cfg, isolation=gains, setpoint_range_pa=window), plans, pf)

    dec = outer(PlatformGains(active=True, mode="decentralized", **sky))
    strut = dec.loops[0]
    one = StrutIsolation(strut.lower, strut.upper, IsolationGains(active=True, **sky), n=cfg.gas.n, dt=1e-3,
                         n_chambers=len(cfg.chambers))
    s1 = _Sample(8)
    one.start(s1)
    vs, ss = v[:, 0].tolist(), s[:, 0].tolist()

    def strut_update(k):
        s1.stroke_m, s1.payload_velocity_m_s = ss[k], vs[k]
        one.update(s1, 1e-3)

    cases.append(("strut", strut_update))
    for name, loop, strokes in (("decentralized", dec, s), ("modal", outer(PlatformGains(active=True, mode="modal")), s)):
        sm = _Sample(8)
        loop.start(sm)
        rows_v, rows_s = v.tolist(), strokes.tolist()

        def update(k, loop=loop, sm=sm, rows_v=rows_v, rows_s=rows_s):
            sm.strut_velocity_m_s, sm.strut_stroke_m = rows_v[k], rows_s[k]
            loop.update(sm, 1e-3)

        cases.append((name, update))
    bal = outer(PlatformGains(active=True, mode="modal"))
    sb = _Sample(8)
    sb.strut_stroke_m = [0.012] + [0.0] * 7
    bal.start(sb)
    H = pf.J @ np.linalg.pinv(pf.J)
    tau = -3000.0 * H[:, 0] / H[0, 0]                        # s1 pulls 3 kN: beyond its range at 12 mm
    big = (pf.J @ np.linalg.lstsq(bal._G, tau, rcond=None)[0]).tolist()

    def balancing(k):
        sb.strut_velocity_m_s = big if k % 2 else [0.0] * 8
        bal.update(sb, 1e-3)

    cases.append(("modal, balancing", balancing))
    return cases, bal


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--ticks", type=int, default=5000)
    ap.add_argument("--rounds", type=int, default=7)
    ap.add_argument("--alloc-ticks", type=int, default=500)
    ap.add_argument("--json", type=Path)
    args = ap.parse_args(argv)
    pinned = pin_one_core()
    cases, bal = build(args.ticks)
    times: dict[str, list[float]] = {name: [] for name, _ in cases}
    gc.collect()
    gc.freeze()
    gc.disable()
    try:
        for _ in range(args.rounds):
            for name, update in cases:
                t0 = time.thread_time_ns()
                for k in range(args.ticks):
                    update(k)
                times[name].append((time.thread_time_ns() - t0) / 1e3 / args.ticks)
    finally:
        gc.enable()
    us = {name: statistics.median(x) for name, x in times.items()}
    held = {}
    tracemalloc.start()
    try:
        for name, update in cases:
            peak = 0
            for k in range(min(args.alloc_ticks, args.ticks)):
                before = tracemalloc.get_traced_memory()[0]
                tracemalloc.reset_peak()
                update(k)
                peak = max(peak, tracemalloc.get_traced_memory()[1] - before)
            held[name] = peak
    finally:
        tracemalloc.stop()
    print(f"outer loop per tick, {args.ticks} ticks x {args.rounds} rounds, {pinned} (thread CPU time, medians; "
          f"bytes: tracemalloc's peak per update, largest of {args.alloc_ticks})")
    for name, x in us.items():
        print(f"  {name:18s} {x:8.1f} us   {x / us['strut']:5.1f} x strut   {held[name]:6d} B held per tick")
    print(f"  (the null-space least squares ran on {bal.balanced_ticks} of the last case's {args.ticks * args.rounds} ticks)")
    if args.json:
        args.json.write_text(json.dumps({"us_per_tick": us, "ratio_to_strut": {k: v / us["strut"] for k, v in us.items()},
                                         "bytes_held_per_tick": held,
                                         "ticks": args.ticks, "rounds": args.rounds}, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

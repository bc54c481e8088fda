"""Throughput of the simulated rig in fast mode (``rtctl run --sim --fast``).

    python benchmarks/bench_sim.py            # report
    python benchmarks/bench_sim.py --check    # also exit 1 if the target is missed

Measures, for 2, 8 and 16 chambers built from ``config/sim.yaml`` (1 kHz loop, internal
step 0.5 ms, so 2 integration steps per tick):

- ticks per second (one tick = ``read()`` + ``write()``) and internal integration steps per
  second (one step advances every chamber by ``step_s``), median of several runs;
- the cost of one read+write, median and p99 in microseconds;
- two anchors timed in the same run, so numbers from different machines compare: an empty
  Python loop of the same count, and a bare ``hal.physics.orifice_mass_flow`` call loop
  (one call per chamber-step; each chamber-step makes three such calls: supply edge, exhaust
  edge, bleed).

Target (from the issue): at least 50,000 integration steps per second for two chambers on
one core. The process is pinned to one CPU where the OS allows it.
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
import sys
import tempfile
import time
from pathlib import Path


ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from hal.physics import KGF_CM2, P_ATM, orifice_mass_flow  # noqa: E402
from bench_tick import rig_yaml, time_read_write  # noqa: E402  (the same N-chamber configs and timing as the tick benchmark)
from rtctl.config import load_rig  # noqa: E402
from rtctl.plant import chamber_models, make_backend  # noqa: E402

SIM_YAML = ROOT / "config" / "sim.yaml"
TARGET_STEPS_PER_S = 50_000.0
P0 = 4.4 * KGF_CM2 + P_ATM


def rig_config(n_chambers: int, workdir: Path):
    """``config/sim.yaml`` with ``n_chambers`` copies of its upper chamber (sides alternating)."""
    return load_rig(SIM_YAML if n_chambers == 2 else rig_yaml(n_chambers, workdir))


class _CountingMotion:
    """Wraps the rig's motion to count ``state()`` calls: one per internal step, plus one."""

    def __init__(self, motion) -> None:
        self.motion, self.calls = motion, 0

    def state(self, t: float):
        self.calls += 1
        return self.motion.state(t)


def steps_per_tick(backend) -> int:
    """Internal integration steps per loop period, counted on one scratch read."""
    rig = backend.rig
    backend.read()  # the first read after start() only scans; it does not advance
    counter = _CountingMotion(rig.motion)
    rig.motion = counter
    try:
        backend.read()
    finally:
        rig.motion = counter.motion
    steps = counter.calls - 1
    if steps < 1:
        raise RuntimeError(f"a read advanced {steps} internal steps; the sim is not in fast mode?")
    return steps


def run_ticks(backend, commands_a, commands_b, ticks: int) -> float:
    """Seconds for ``ticks`` read+write pairs, alternating two command vectors."""
    read, write = backend.read, backend.write
    t0 = time.perf_counter()
    for k in range(ticks):
        read()
        write(commands_a if k & 1 else commands_b)
    return time.perf_counter() - t0


def empty_loop(count: int) -> float:
    t0 = time.perf_counter()
    for _ in range(count):
        pass
    return time.perf_counter() - t0


def orifice_loop(count: int) -> float:
    f = orifice_mass_flow
    p_s, p, C, b, T = 6.0 * KGF_CM2 + P_ATM, P0, 0.56e-8, 0.30, 293.15
    t0 = time.perf_counter()
    for _ in range(count):
        f(p_s, p, C, b, T)
    return time.perf_counter() - t0


def per_call_us(backend, commands, count: int) -> tuple[float, float]:
    """Median and p99 of one read+write, microseconds (timed by bench_tick's time_read_write)."""
    out = sorted(time_read_write(backend, commands, count))
    return out[count // 2] / 1e3, out[min(count - 1, int(0.99 * count))] / 1e3


def bench(n_chambers: int, workdir: Path, ticks: int, repeats: int) -> dict:
    cfg = rig_config(n_chambers, workdir)
    u0 = chamber_models(cfg)[next(iter(cfg.chambers))].u0_v
    b = make_backend(cfg, fast=True, p_init_pa=P0)
    a_cmd, b_cmd = [u0 + 0.1] * n_chambers, [u0 - 0.1] * n_chambers
    with b:
        b.start()
        spt = steps_per_tick(b)
        run_ticks(b, a_cmd, b_cmd, ticks // 10)  # warm up
        t_run, t_empty, t_orifice = [], [], []
        for _ in range(repeats):  # anchors interleaved with the runs: same machine state
            t_run.append(run_ticks(b, a_cmd, b_cmd, ticks))
            t_empty.append(empty_loop(ticks))
            t_orifice.append(orifice_loop(ticks * spt * n_chambers))
        med, p99 = per_call_us(b, a_cmd, ticks)
        sim_t = b.rig.t
    run_s = statistics.median(t_run)
    return {
        "n": n_chambers,
        "steps_per_tick": spt,
        "ticks_per_s": ticks / run_s,
        "steps_per_s": ticks * spt / run_s,
        "chamber_steps_per_s": ticks * spt * n_chambers / run_s,
        "tick_us": run_s / ticks * 1e6,
        "spread": (max(t_run) - min(t_run)) / run_s,
        "median_us": med,
        "p99_us": p99,
        "empty_ratio": run_s / statistics.median(t_empty),
        "orifice_ratio": run_s / statistics.median(t_orifice),
        "sim_s": sim_t,
    }


def pin_one_core() -> str:
    try:
        cpus = sorted(os.sched_getaffinity(0))
        os.sched_setaffinity(0, {cpus[-1]})
        return f"pinned to CPU {cpus[-1]} of {cpus}"
    except (AttributeError, OSError) as exc:
        return f"not pinned ({exc.__class__.__name__})"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--check", action="store_true", help="exit 1 if the two-chamber target is missed")
    ap.add_argument("--ticks", type=int, default=10_000, help="ticks per run (default 10000)")
    ap.add_argument("--repeats", type=int, default=5, help="runs per size; the median is reported")
    ap.add_argument("--chambers", type=int, nargs="+", default=[2, 8, 16])
    ap.add_argument("--target", type=float, default=TARGET_STEPS_PER_S,
                    help=f"integration steps/s required at 2 chambers (default {TARGET_STEPS_PER_S:,.0f})")
    args = ap.parse_args(argv)

    pin = pin_one_core()
    print(f"machine: {platform.machine()}, {os.cpu_count()} logical cores ({pin}); "
          f"{platform.python_implementation()} {platform.python_version()} on {platform.system()} "
          f"{platform.release()}")
    print(f"fast mode, config/sim.yaml chambers replicated; {args.ticks} ticks x {args.repeats} runs, "
          f"median; read+write per tick, noise and 12-bit quantisation on")
    print()
    head = (f"{'chambers':>8} {'steps/tick':>10} {'ticks/s':>10} {'steps/s':>10} {'ch-steps/s':>11} "
            f"{'tick us':>8} {'rw med us':>9} {'rw p99 us':>9} {'x empty':>8} {'x orifice':>9} {'spread':>7}")
    print(head)
    print("-" * len(head))
    results = {}
    with tempfile.TemporaryDirectory() as tmp:
        for n in args.chambers:
            r = bench(n, Path(tmp), args.ticks, args.repeats)
            results[n] = r
            print(f"{n:>8} {r['steps_per_tick']:>10} {r['ticks_per_s']:>10,.0f} {r['steps_per_s']:>10,.0f} "
                  f"{r['chamber_steps_per_s']:>11,.0f} {r['tick_us']:>8.2f} {r['median_us']:>9.2f} "
                  f"{r['p99_us']:>9.2f} {r['empty_ratio']:>8.0f} {r['orifice_ratio']:>9.2f} "
                  f"{r['spread']:>6.1%}")
    print()
    print("x empty: one tick costs this many empty-loop iterations; x orifice: the run takes this many")
    print("times as long as one bare orifice_mass_flow call per chamber-step (3 are made per chamber-step).")
    ok = True
    if 2 in results:
        r = results[2]
        ok = r["steps_per_s"] >= args.target
        print(f"target: >= {args.target:,.0f} integration steps/s for 2 chambers on one core: "
              f"{r['steps_per_s']:,.0f} ({r['steps_per_s'] / args.target:.1f}x) "
              f"{'PASS' if ok else 'FAIL'}")
        print(f"real-time factor at 2 chambers: {r['ticks_per_s'] / 1000.0:.1f}x a 1 kHz loop")
    else:
        print("target: not measured (2 chambers not in --chambers)")
    return 1 if (args.check and not ok) else 0


if __name__ == "__main__":
    sys.exit(main())

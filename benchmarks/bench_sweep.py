"""Wall time of ``rtctl sweep`` (Figs. 7-8): the full default grid, the sweep in lockstep
against today's path (one loop per point over the workers), in one run.

    python benchmarks/bench_sweep.py              # report
    python benchmarks/bench_sweep.py --check      # also exit 1 if a target is missed
    python benchmarks/bench_sweep.py --one-worker # also the per-point path on 1 worker (48 s more)

Runs the command as a user does (``python -m rtctl.sweep``, a fresh interpreter each time)
on the default grid: Hp 8,10,12,14,16 x 40 alphas in 1..3, Hu 3, 5 s runs of
fig10_alpha21 on the sim in fast mode (1 kHz loop, 0.5 ms integration step). Timed from
the process start to its exit, so interpreter start, worker start-up (spawn: each worker
imports numpy, scipy, pydantic) and the output files (the plot: about 1.3 s of matplotlib)
are included.

The anchor is the per-point engine (``--engine points``, the sweep before lockstep) with
all cores' workers; the lockstep engine (the default) runs beside it, the two interleaved
``--repeats`` times, and the fastest of each is reported with the speed-up as a ratio of
the two in this run. Every run's sweep.csv must be byte-identical (the runs are seeded and
on simulated time, and lockstep gives each point its own run's numbers).

Targets (issue 20): lockstep at least 5x faster than the per-point path, and the full grid
in at most 5 s on 2 cores. The load average is printed: the machines are shared; on a
shared VM, rerun before trusting a missed target.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
TARGET_S = 5.0
TARGET_SPEEDUP = 5.0
TARGET_WORKERS = 2


def run_grid(engine: str, workers: int, out: Path, extra: list[str]) -> dict:
    """One sweep in a fresh interpreter; its timing plus the wall time seen from here."""
    t0 = time.perf_counter()
    proc = subprocess.run([sys.executable, "-m", "rtctl.sweep", "--engine", engine, "--workers", str(workers),
                           "--out", str(out), *extra], capture_output=True, text=True, cwd=ROOT)
    wall = time.perf_counter() - t0
    if proc.returncode != 0:
        raise SystemExit(f"rtctl sweep --engine {engine} --workers {workers} failed ({proc.returncode}): "
                         f"{proc.stderr.strip()}")
    j = json.loads((out / "sweep.json").read_text())
    t = j["timing"]
    return {"engine": engine, "workers": workers, "used": t["workers"], "wall_s": wall, "grid_s": t["grid_s"],
            "points": t["points"], "alone": t.get("points_alone"), "csv": (out / "sweep.csv").read_bytes(),
            "best": j["best"]}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--check", action="store_true", help="exit 1 if a target is missed")
    ap.add_argument("--target", type=float, default=TARGET_S, help=f"seconds for lockstep (default {TARGET_S:g})")
    ap.add_argument("--repeats", type=int, default=2, help="interleaved runs per engine; the fastest is reported")
    ap.add_argument("--one-worker", action="store_true", help="also the per-point path on 1 worker")
    ap.add_argument("sweep_args", nargs="*", help="extra arguments for rtctl sweep (after --), e.g. -- --hp 8,16")
    args = ap.parse_args(argv)

    cpus = os.cpu_count() or 1
    workers = min(TARGET_WORKERS, cpus)
    load = os.getloadavg() if hasattr(os, "getloadavg") else (float("nan"),) * 3
    print(f"machine: {platform.machine()}, {cpus} logical cores; {platform.python_implementation()} "
          f"{platform.python_version()} on {platform.system()} {platform.release()}; "
          f"load average {load[0]:.2f} {load[1]:.2f} {load[2]:.2f}")
    print("grid: rtctl sweep defaults (Hp 8,10,12,14,16 x alpha 1.0:3.0:40, Hu 3, 5 s runs, sim fast)"
          + (f" + {' '.join(args.sweep_args)}" if args.sweep_args else ""))
    print()
    configs = [("points", workers), ("lockstep", workers)]
    if args.one_worker and workers > 1:
        configs.insert(0, ("points", 1))
    runs: dict[tuple[str, int], list[dict]] = {c: [] for c in configs}
    with tempfile.TemporaryDirectory() as tmp:
        for k in range(max(1, args.repeats)):                   # interleaved: a busy spell hits both
            for engine, w in configs:
                runs[(engine, w)].append(run_grid(engine, w, Path(tmp) / f"{engine}-w{w}-{k}", args.sweep_args))
    best = {c: min(rs, key=lambda r: r["wall_s"]) for c, rs in runs.items()}
    anchor = best[("points", workers)]
    head = f"{'engine':>8} {'workers':>7} {'points':>6} {'wall s':>7} {'grid s':>7} {'speed-up':>9}"
    print(head)
    print("-" * len(head))
    for (engine, w), r in best.items():
        print(f"{engine:>8} {r['used']:>7} {r['points']:>6} {r['wall_s']:>7.1f} {r['grid_s']:>7.1f} "
              f"{anchor['wall_s'] / r['wall_s']:>8.2f}x")
    every = [r for rs in runs.values() for r in rs]
    same = len({r["csv"] for r in every}) == 1
    lock = best[("lockstep", workers)]
    print()
    print(f"all {len(every)} runs' sweep.csv identical: {'yes' if same else 'NO'}"
          f" (lockstep ran {lock['alone']} point(s) on their own)")
    print("best alpha per Hp: " + ", ".join(f"Hp {b['Hp']}: {b['alpha']}" for b in lock["best"]))
    speedup = anchor["wall_s"] / lock["wall_s"]
    ok = same
    if cpus < TARGET_WORKERS:
        print(f"target: {TARGET_WORKERS} cores needed, this machine has {cpus}: not measured")
        ok = False
    else:
        v1 = "PASS" if speedup >= TARGET_SPEEDUP else "FAIL"
        v2 = "PASS" if lock["wall_s"] <= args.target else "FAIL"
        print(f"target: lockstep >= {TARGET_SPEEDUP:g}x the per-point path on {workers} workers: "
              f"{speedup:.1f}x  {v1}")
        print(f"target: full grid <= {args.target:g} s on {TARGET_WORKERS} cores (lockstep): "
              f"{lock['wall_s']:.1f} s  {v2}")
        ok = ok and v1 == v2 == "PASS"
    return 0 if ok or not args.check else 1


if __name__ == "__main__":
    sys.exit(main())

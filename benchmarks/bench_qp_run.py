"""The QP step's cost in a run beside the benchmark's, and where the difference goes.

    python benchmarks/bench_qp_run.py                 # 5 rounds, medians
    python benchmarks/bench_qp_run.py --rounds 9 --json out.json

Each round, in the same session, one after the other:

- **run**: ``python -m rtctl run --sim --fast --experiment
  config/experiments/limit_qp_full_preview.yaml --out DIR``, as a user types it; its
  ``summary.json`` ``qp.step_us`` (p50 / p99), the figure issue 18 set the target on
  (p99 <= 30 us);
- **traced run**: the same run with every QP step recorded (this script as the child, rtctl's
  run in its process, ``QpLaw._step_qp`` wrapped): the step's wall and thread CPU time, its
  position in the tick (the two chambers step on the same tick: the first comes to it after
  49 ticks of other work, the second right after the first), DAQP's iterations, whether a
  limit was active, and the reading and horizon it was given;
- **replay**: the traced run's own QP problems stepped again, back to back, in this process:
  the run's problem mix, warm (the replay checks that it reproduces the run's commands);
  and again with 49 reads and writes of the fast sim before each tick's steps (the run's
  other work between two MPC ticks, without the loop around it);
- **bench**: bench_gain_law.py's case (q), its own problem mix (75 % of the steps with a
  limit active), warm.

The table gives the medians over the rounds of each figure (p50 / p99, us). The difference
between *run* and *replay* is the run's conditions (cold caches, the first steps), between
*replay* and *bench* the problem mix. ``--check`` exits 1 when the run's p99 (median over the
rounds) is above 30 us.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
EXPERIMENT = ROOT / "config" / "experiments" / "limit_qp_full_preview.yaml"
RUN_P99_MAX_US = 30.0          # issue 18: the QP step in a run, p99
GAP_TICKS = 49                 # the loop ticks between two MPC ticks (50 ms at 1 kHz)


# --------------------------------------------------------------------------- the traced child
def traced_run(out: Path) -> None:
    """rtctl's run of EXPERIMENT in this process, every QP step recorded into out/qp_steps.npz."""
    sys.path.insert(0, str(ROOT))
    from rtctl.control import qplaw

    rows, problems, starts = [], [], {}
    inner, now, cpu = qplaw.QpLaw._step_qp, time.perf_counter_ns, time.thread_time_ns

    def step(law, y, hz):
        if law.step_timer is None:                     # the law's warm-up when built (QpLaw._warm_up)
            return inner(law, y, hz)
        i = starts.setdefault(id(law), (len(starts), list(law._xm), list(law._up), list(law._u)))[0]
        problems.append((i, y, *hz.values))
        c0, t0 = cpu(), now()
        u = inner(law, y, hz)
        t1, c1 = now(), cpu()
        rows.append((i, t0, t1 - t0, c1 - c0, law.last_iterations, law.last_active, law.last_fallback, u))
        return u

    qplaw.QpLaw._step_qp = step
    from rtctl.cli import main

    rc = main(["run", "--sim", "--fast", "--experiment", str(EXPERIMENT), "--out", str(out)])
    state = sorted(starts.values())
    np.savez(out / "qp_steps.npz", rows=np.array(rows, float), problems=np.array(problems, float),
             start=np.array([s[1] + s[2] + s[3] for s in state], float))
    sys.exit(rc)


# --------------------------------------------------------------------------- the parent
def percentiles(us) -> tuple[float, float]:
    us = np.asarray(us, float)
    return (float(np.median(us)), float(np.percentile(us, 99))) if us.size else (math.nan, math.nan)


def run_summary(work: Path, k: int) -> dict:
    """The run as a user types it: summary.json's qp.step_us."""
    out = work / f"run{k}"
    subprocess.run([sys.executable, "-m", "rtctl", "run", "--sim", "--fast", "--experiment", str(EXPERIMENT),
                    "--out", str(out)], cwd=ROOT, capture_output=True, text=True, timeout=600, check=True)
    qp = json.loads((out / "summary.json").read_text())["qp"]
    return {"p50": qp["step_us"]["p50"], "p99": qp["step_us"]["p99"], "calls": qp["daqp_calls"]}


def traced(work: Path, k: int) -> dict:
    """The traced run: the step's time by what it was, and the problems for the replay."""
    out = work / f"traced{k}"
    subprocess.run([sys.executable, str(Path(__file__).resolve()), "--child", str(out)], cwd=ROOT,
                   capture_output=True, text=True, timeout=600, check=True)
    data = np.load(out / "qp_steps.npz")
    r = data["rows"]
    wall, cpu = r[:, 2] / 1e3, r[:, 3] / 1e3
    first = np.r_[True, r[1:, 1] - (r[:-1, 1] + r[:-1, 2]) > 100e3]      # not right after another step
    later, it, active = np.arange(len(r)) >= 40, r[:, 4], r[:, 5] > 0
    off_cpu = wall - cpu > 5.0                                             # descheduled during the step
    groups = {"all": np.ones(len(r), bool), "first in its tick": first & later,
              "second in its tick": ~first & later, "the first 40 steps": ~later,
              "limit active": active & later, "no limit active": ~active & later,
              "1 iteration": (it <= 1) & later, "2-3 iterations": (it >= 2) & (it <= 3) & later,
              ">= 4 iterations": (it >= 4) & later}
    return {"groups": {k: (int(m.sum()), *percentiles(wall[m])) for k, m in groups.items()},
            "off_cpu": int(off_cpu.sum()), "data": data}


def replay(data, gap_ticks: int = 0) -> dict[str, tuple[float, float]]:
    """The traced run's problems, stepped on fresh laws as the run built them: back to back,
    or each tick's after ``gap_ticks`` reads and writes of the fast sim (the run's other work
    between two MPC ticks, without the rest of the loop). p50 / p99 of all the steps but the
    first 40, and of the first and the second in each tick."""
    sys.path.insert(0, str(ROOT))
    from rtctl.assemble import backend_for, controller_for
    from rtctl.config import load_rig
    from rtctl.experiment import load_experiment
    from rtctl.plant import plan

    exp = load_experiment(EXPERIMENT, load_rig(ROOT / "config" / "sim.yaml"))
    plans = plan(exp.rig)
    laws = controller_for(exp, plans).laws
    sim = backend_for(exp, plans, fast=True)
    sim.open()
    sim.start()
    held = [p.model.u0_v for p in plans.values()]
    for law, s in zip(laws, data["start"]):
        nx, nu = law.nx, law.nu
        law._xm[:], law._up[:], law._u[:] = list(s[:nx]), list(s[nx:nx + nu]), list(s[nx + nu:])
    hzs = [law.new_horizon() for law in laws]
    probs, want = data["problems"], data["rows"][:, 7]
    times, worst, first = np.empty(len(probs)), 0.0, np.zeros(len(probs), bool)
    try:
        for k, p in enumerate(probs):
            i = int(p[0])
            if i == 0:                                  # a new tick: the other work first
                first[k] = True
                for _ in range(gap_ticks):
                    sim.read()
                    sim.write(held)
            law, hz = laws[i], hzs[i]
            hz.values[:] = [float(v) for v in p[2:]]
            hz.recount()
            t0 = time.perf_counter_ns()
            u = law.step(float(p[1]), hz)
            times[k] = (time.perf_counter_ns() - t0) / 1e3
            worst = max(worst, abs(u - want[k]))
    finally:
        sim.close()
    if worst > 1e-9:
        raise SystemExit(f"the replay does not reproduce the run: commands differ by {worst:.3g} V")
    later = np.arange(len(probs)) >= 40
    return {"all": percentiles(times[later]), "first": percentiles(times[later & first]),
            "second": percentiles(times[later & ~first])}


def bench_q(steps: int) -> tuple[float, float]:
    """bench_gain_law.py's case (q), warm."""
    sys.path.insert(0, str(HERE))
    import bench_gain_law as bg

    d = bg.make_design()
    bg.qp_cases(d, 500)
    out, _ = bg.qp_cases(d, steps)
    return percentiles(out["q"])


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rounds", type=int, default=5)
    ap.add_argument("--bench-steps", type=int, default=5000, help="closed-loop steps of case (q) per round")
    ap.add_argument("--json", help="write the figures here")
    ap.add_argument("--check", action="store_true", help=f"exit 1 if the run's p99 is above {RUN_P99_MAX_US:g} us")
    ap.add_argument("--child", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.child:
        traced_run(Path(args.child))
    import gc

    rounds = []
    with tempfile.TemporaryDirectory(prefix="bench_qp_run_") as tmp:
        work = Path(tmp)
        for k in range(args.rounds):
            load = os.getloadavg()[0]
            run = run_summary(work, k)
            tr = traced(work, k)
            gc.disable()
            try:
                warm, gap, bq = replay(tr["data"]), replay(tr["data"], GAP_TICKS), bench_q(args.bench_steps)
            finally:
                gc.enable()
            rp = warm["all"]
            rounds.append({"load": load, "run": (run["p50"], run["p99"]), "calls": run["calls"],
                           "traced": tr["groups"], "off_cpu": tr["off_cpu"], "replay": rp,
                           "gap": gap["all"], "gap_first": gap["first"], "gap_second": gap["second"], "bench": bq})
            print(f"round {k + 1}: load {load:.2f}; run p50/p99 {run['p50']:.1f}/{run['p99']:.1f} us "
                  f"({run['calls']}); replay {rp[0]:.1f}/{rp[1]:.1f}, after {GAP_TICKS} sim ticks "
                  f"{gap['all'][0]:.1f}/{gap['all'][1]:.1f}; bench (q) {bq[0]:.1f}/{bq[1]:.1f}; "
                  f"traced first in tick {tr['groups']['first in its tick'][1]:.1f}/{tr['groups']['first in its tick'][2]:.1f}, "
                  f"second {tr['groups']['second in its tick'][1]:.1f}/{tr['groups']['second in its tick'][2]:.1f}", flush=True)
    med = lambda xs: float(np.median(xs))
    print(f"\npython {platform.python_version()}, {os.cpu_count()} cores, {args.rounds} rounds; "
          f"load average at the rounds' starts {min(r['load'] for r in rounds):.2f}-{max(r['load'] for r in rounds):.2f}")
    print(f"{'QP step per chamber (us), median of the rounds':52s} {'p50':>7s} {'p99':>7s}  steps")
    n_run = sum(g[0] for g in [rounds[0]["traced"]["all"]])
    table = [("run: summary.json qp.step_us", [r["run"] for r in rounds], n_run),
             ("replay: the run's problems, warm", [r["replay"] for r in rounds], n_run - 40),
             (f"replay, each tick after {GAP_TICKS} sim ticks", [r["gap"] for r in rounds], n_run - 40),
             ("  ... its first step in the tick", [r["gap_first"] for r in rounds], (n_run - 40) // 2),
             ("  ... its second", [r["gap_second"] for r in rounds], (n_run - 40) // 2),
             ("bench: bench_gain_law (q), warm", [r["bench"] for r in rounds], args.bench_steps)]
    for name in rounds[0]["traced"]:
        table.append((f"traced run: {name}", [r["traced"][name][1:] for r in rounds], rounds[0]["traced"][name][0]))
    figures = {}
    for name, vals, n in table:
        p50, p99 = med([v[0] for v in vals]), med([v[1] for v in vals])
        figures[name] = {"p50": p50, "p99": p99, "steps": n}
        print(f"{name:52s} {p50:7.1f} {p99:7.1f}  {n}")
    run99 = figures["run: summary.json qp.step_us"]["p99"]
    ok = run99 <= RUN_P99_MAX_US
    print(f"steps descheduled during the traced runs (wall - thread CPU > 5 us): "
          f"{', '.join(str(r['off_cpu']) for r in rounds)}")
    print(f"ratios (p99, medians): run / replay {run99 / figures['replay: the run' + chr(39) + 's problems, warm']['p99']:.1f}x, "
          f"run / bench (q) {run99 / figures['bench: bench_gain_law (q), warm']['p99']:.1f}x")
    print(f"run p99 <= {RUN_P99_MAX_US:g} us: " + ("PASS" if ok else "FAIL"))
    if args.json:
        Path(args.json).write_text(json.dumps({"rounds": [{k: v for k, v in r.items()} for r in rounds],
                                               "figures": figures, "load": [r["load"] for r in rounds]}, indent=1))
    return 1 if (args.check and not ok) else 0


if __name__ == "__main__":
    sys.exit(main())

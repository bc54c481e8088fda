"""Cost of one real-time platform tick (16 chambers, the modal outer loop) beside the strut's,
and the fast sim's run rate of each, in the same run.

    python benchmarks/bench_platform_tick.py                  # table
    python benchmarks/bench_platform_tick.py --check          # exit 1 if a target is missed
    python benchmarks/bench_platform_tick.py --ticks 6000 --rounds 6 --json out.json

What it times is the real tick, ``rtctl.runtime.loop.Loop._tick`` (read, check, compute, write,
record), of loops built as ``rtctl run`` builds them (``rtctl.run.prepare``, ``rtctl.assemble``;
a real ``rtctl.runtime.record.Recorder`` with its writer process and every column of the run,
the platform's included, in a temp dir), for:

- ``strut``: config/sim.yaml with config/experiments/isolation_active.yaml (2 chambers, the
  strut's skyhook cascade, its payload free on the random base): the anchor;
- ``modal``: config/platform.yaml with config/experiments/platform_modal.yaml (16 chambers, 16
  MPCs staggered, the modal outer loop on eight geophones, the payload free on the six-axis
  random base); ``decentralized``: the same with platform_decentralized.yaml.

The sim runs on simulated time (one loop period per read, as an on-time tick of the paced sim
reads). The sim's own part is timed inside the same ticks: the backend's ``read`` and ``write``
are wrapped (two ``perf_counter_ns`` calls each, ~0.1 us), and within the read the rig's
integration (``PlatformRig.advance`` / ``SimRig.advance``) and the platform's sensors
(``PlatformSensors.read``) too. ``own`` is each tick less its sim read+write (p50 of the
per-tick differences): what rtctl adds, which a rig pays whatever its card. Ticks are timed
alone, gc frozen and disabled, the cases interleaved round by round, the timing thread on one
CPU and the recorders' writers on the others (as ``loop.cpu`` runs them).

The MPC of each chamber runs every 50th tick, staggered (``mpc.stagger``): ``costliest`` is the
highest p50 over the 50 tick positions of the MPC period.

Then, the fast sim's rate: ``Loop.run`` on simulated time (``rtctl run --fast``'s loop: no
sleep, the recorder's writer keeping up), ``--run-s`` seconds of simulated time of each case,
in ticks of simulated time per second of wall time and of the thread's CPU time.

Each tick is also timed by the thread's CPU clock (``time.thread_time_ns``): on a shared host
the wall clock's p99 is other tenants' (a preempted or stopped vCPU), the CPU clock's is the
tick's own work.

Targets: the modal platform's costliest tick of the MPC period (p50, sim included) within half
a 1 kHz period (500 us: the other half is the wake-up's and the host's; a p99 on a shared
2-core host is its other tenants', by either clock); its own part (p50) within 20x the strut's
(8x the chambers, and the modal loop's 6x8 algebra); the fast modal run at least 1,000 ticks
of simulated time per CPU second of its loop (the issue's 5,000 a second is the sim's alone:
benchmarks/bench_platform.py; per wall second is printed beside it).

``held``: config/experiments/platform_steps.yaml, the payload held at its rest pose (no outer
loop): the sim puts it back after every step (hal.platform_sim).

The stop's plot: ``rtctl.analysis.report.plot_runs`` of each fast run's record (strut and
modal, ``--plots`` times, alternating), drawn from its envelope as the stop draws it.
"""

from __future__ import annotations

import argparse
import gc
import json
import os
import statistics
import sys
import tempfile
import threading
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))

from rtctl.assemble import backend_for, controller_for, platform_for, safety_for  # noqa: E402
from rtctl.plant import io_config  # noqa: E402
from rtctl.run import RunRequest, block_rows, prepare  # noqa: E402
from rtctl.runtime.loop import Loop, LoopSettings  # noqa: E402
from rtctl.runtime.record import Recorder, platform_columns, strut_columns  # noqa: E402
from bench_tick import helpers_off_loop_cpu, machine, pin_loop_cpu, stats_us, wait_writers  # noqa: E402

CASES = {
    "strut": ("config/sim.yaml", "config/experiments/isolation_active.yaml"),
    "modal": ("config/platform.yaml", "config/experiments/platform_modal.yaml"),
    "decentralized": ("config/platform.yaml", "config/experiments/platform_decentralized.yaml"),
    "held": ("config/platform.yaml", "config/experiments/platform_steps.yaml"),
}
COSTLIEST_MAX_US = 500.0       # half the 1 kHz period: the other half the host's
OWN_RATIO_MAX = 20.0
FAST_RUN_MIN = 1_000.0


class _Stopwatch:
    """``fn`` wrapped: each call's ns added to ``self.ns`` (reset by the tick's timer)."""

    __slots__ = ("fn", "ns")

    def __init__(self, fn) -> None:
        self.fn, self.ns = fn, 0

    def __call__(self, *a):
        t0 = time.perf_counter_ns()
        out = self.fn(*a)
        self.ns += time.perf_counter_ns() - t0
        return out


def build(name: str, workdir: Path, seconds: float) -> tuple[Loop, Recorder]:
    """The loop of ``rtctl run --fast --config C --experiment E --duration seconds``, as
    ``rtctl.run._run`` builds it (no status socket, no live analysis: the loop thread's work)."""
    rig, exp_path = CASES[name]
    prep = prepare(RunRequest(config=str(ROOT / rig), experiment=str(ROOT / exp_path), fast=True,
                              duration_s=seconds))
    cfg, exp = prep.cfg, prep.exp
    backend = backend_for(exp, prep.plans, fast=True)
    safety = safety_for(cfg, exp.isolation)
    ctl = controller_for(exp, prep.plans)
    outer = getattr(ctl, "outer", None)
    io, pf = io_config(cfg), platform_for(cfg)
    pcols = platform_columns(io, pf.point, outer) if pf is not None else None
    extra = strut_columns(io, outer) + (pcols.names if pcols is not None else [])
    names = list(cfg.chambers)
    out = workdir / name
    out.mkdir(parents=True, exist_ok=True)
    rec = Recorder(out / "data.tdms", names, block_rows=block_rows(cfg), properties={"experiment": exp.spec.name},
                   wait_when_full=True, extra=extra)
    sc = cfg.safety
    loop = Loop(backend, ctl, safety, rec, LoopSettings(rate_hz=cfg.loop.rate_hz, duration_s=seconds,
                                                        vent_until_pa=sc.vent_until, vent_timeout_s=sc.vent_timeout_s),
                platform=pcols)
    return loop, rec


class Case:
    """One loop: its ticks timed, its sim's read/write/advance/sensors timed inside them."""

    def __init__(self, name: str, workdir: Path, seconds: float) -> None:
        self.name = name
        self.loop, self.recorder = build(name, workdir, seconds)
        b = self.loop.backend
        self.read, self.write = _Stopwatch(b.read), _Stopwatch(b.write)
        b.read, b.write = self.read, self.write                      # the loop looks them up per tick
        rig = getattr(b, "platform", None) or b.rig
        self.advance = _Stopwatch(rig.advance)
        rig.advance = self.advance
        self.sensors = None
        if getattr(b, "sensors", None) is not None:
            self.sensors = _Stopwatch(b.sensors.read)
            b.sensors.read = self.sensors
        self.k = 0
        self.tick_ns, self.cpu_ns, self.sim_ns, self.own_ns, self.adv_ns, self.sens_ns = [], [], [], [], [], []
        self.phase_ns: dict[int, list[int]] = {}
        self.round_p50: list[float] = []

    def open(self) -> None:
        self.loop.backend.open()
        self.loop.backend.start()

    def close(self) -> None:
        try:
            self.loop.backend.close()
        except Exception:
            pass
        self.recorder.close()

    def ticks(self, count: int, keep: bool) -> None:
        loop, rd, wr, adv, sen = self.loop, self.read, self.write, self.advance, self.sensors
        tick, safety, clock, cpu = loop._tick, loop.safety, time.perf_counter_ns, time.thread_time_ns
        every = loop.controller.N
        for _ in range(count):
            rd.ns = wr.ns = adv.ns = 0
            if sen is not None:
                sen.ns = 0
            c0 = cpu()
            t0 = clock()
            ok = tick(self.k, 0.0)
            t = clock() - t0
            c = cpu() - c0
            if not ok:
                raise RuntimeError(f"{self.name}: the tick ended the run at tick {self.k}: {safety.state} "
                                   f"{safety.fault}")
            safety.note_on_time()
            if keep:
                sim = rd.ns + wr.ns
                self.tick_ns.append(t)
                self.cpu_ns.append(c)
                self.sim_ns.append(sim)
                self.own_ns.append(t - sim)
                self.adv_ns.append(adv.ns)
                self.sens_ns.append(sen.ns if sen is not None else 0)
                self.phase_ns.setdefault(self.k % every, []).append(t)
            self.k += 1
            loop.tick = self.k
        if keep:
            self.round_p50.append(sorted(self.tick_ns[-count:])[count // 2] / 1e3)

    def result(self) -> dict:
        phases = {ph: stats_us(v)["p50"] for ph, v in self.phase_ns.items()}
        worst = max(phases, key=phases.get)
        rp = self.round_p50
        return {"tick": stats_us(self.tick_ns), "cpu": stats_us(self.cpu_ns), "sim_rw": stats_us(self.sim_ns), "own": stats_us(self.own_ns),
                "advance": stats_us(self.adv_ns), "sensors": stats_us(self.sens_ns),
                "costliest_phase": worst, "costliest_p50": phases[worst],
                "spread": (max(rp) - min(rp)) / statistics.median(rp) if rp else float("nan"),
                "state": self.loop.safety.state, "outer": getattr(self.loop.controller.outer, "state", None),
                "dropped_rows": self.recorder.dropped, "chambers": self.loop.n}


def fast_run(name: str, workdir: Path, seconds: float, poll_s: float = 0.05) -> dict:
    """``Loop.run`` of ``seconds`` of simulated time on its own thread, as ``rtctl run`` runs it:
    ticks of simulated time per second of wall time and of the loop thread's CPU time, counted
    from the first poll after the recorder's writer has written a block (its process's start-up,
    a second or two on a loaded host, stalls a fast loop once: a run's start, not its rate; a run
    so short that the writer's first block comes in its second half: the whole run)."""
    loop, rec = build(name, workdir / "fast", seconds)
    loop.backend.open()
    cpu: list[float] = []

    def run() -> None:
        loop.run()
        cpu.append(time.thread_time())

    th = threading.Thread(target=run, name="rtctl-loop")
    try:
        start = time.perf_counter()
        th.start()
        mark = None
        while th.is_alive():
            if mark is None and rec.written > 0:
                mark = (loop.ticks_run, time.perf_counter())
            time.sleep(poll_s)
        th.join()
        end = time.perf_counter()
    finally:
        loop.backend.close()
        rec.close()
    whole = mark is None or loop.ticks_run - mark[0] < loop.ticks_run // 2
    k0, t0 = (0, start) if whole else mark        # a run too short for the writer's start: all of it
    ticks, wall = loop.ticks_run - k0, end - t0
    c = cpu[0] if cpu else float("nan")
    return {"ticks": ticks, "wall_s": wall, "whole_run": whole, "ticks_per_s": ticks / wall if wall > 0 else float("nan"),
            "all_ticks": loop.ticks_run, "loop_cpu_s": c, "ticks_per_cpu_s": loop.ticks_run / c, "end_reason": loop.end_reason,
            "state": loop.safety.state, "fault": str(loop.safety.fault) if loop.safety.fault else None}


def plot_time(name: str, workdir: Path, repeats: int) -> dict:
    """The stop's plot (``rtctl.analysis.report.plot_runs``) of the fast run's record, its
    envelope made first (as the live analysis hands it to the stop): seconds, each repeat."""
    from rtctl.analysis.report import plot_data, plot_runs
    from rtctl.runtime.record import read_run_data

    pd = plot_data(read_run_data(workdir / "fast" / name / "data.tdms"))
    out = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        plot_runs([workdir / "fast" / name], workdir / f"plot_{name}.png", loaded=[({"experiment": name}, pd)])
        out.append(time.perf_counter() - t0)
    return {"seconds": out, "median_s": statistics.median(out), "panels": len(pd["chambers"]) + 2 + sum(bool(pd["finite"].get(c)) for c in ("stroke_m", "force_n"))}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--check", action="store_true", help="exit 1 if a target is missed")
    ap.add_argument("--cases", nargs="+", choices=list(CASES), default=["strut", "modal", "decentralized", "held"])
    ap.add_argument("--ticks", type=int, default=6000, help="timed ticks per case (default 6000)")
    ap.add_argument("--rounds", type=int, default=6, help="rounds the ticks are split into, interleaved")
    ap.add_argument("--warmup", type=int, default=3000,
                    help="untimed ticks first (default 3000: past the excitation's 1 s start, into its ramp)")
    ap.add_argument("--run-s", type=float, default=10.0, help="simulated seconds of each fast run (0: none)")
    ap.add_argument("--plots", type=int, default=3, help="times each fast run's stop plot is drawn (default 3; 0: none)")
    ap.add_argument("--json", metavar="FILE", help="write every number to FILE")
    args = ap.parse_args(argv)
    if "strut" not in args.cases:
        args.cases = ["strut", *args.cases]
    per_round = max(50, args.ticks // args.rounds)
    seconds = (args.warmup + per_round * args.rounds) / 1000.0 + 5.0
    mach = machine()
    print(f"machine: {mach['cores']} logical cores ({mach['affinity']} usable), kernel {mach['kernel']}, "
          f"Python {mach['python']}, load {mach['load'][0]:.2f}" if mach["load"] else "")
    print(f"Loop._tick on the sim (simulated time), as rtctl run builds it, real Recorder; {per_round * args.rounds} "
          f"ticks per case in {args.rounds} interleaved rounds after {args.warmup} warm-up ticks; gc frozen and disabled")
    res: dict = {}
    with tempfile.TemporaryDirectory(prefix="bench_platform_tick_") as tmp:
        cases: list[Case] = []
        try:
            loop_cpu = helpers_off_loop_cpu()
            for name in args.cases:
                c = Case(name, Path(tmp), seconds)
                cases.append(c)
                c.open()
            print(f"affinity: {pin_loop_cpu(loop_cpu)}")
            for c in cases:
                c.ticks(args.warmup, keep=False)
            wait_writers(cases)
            gc.collect()
            gc.freeze()
            gc.disable()
            try:
                for r in range(args.rounds):
                    for c in cases[r % len(cases):] + cases[:r % len(cases)]:
                        c.ticks(per_round, keep=True)
            finally:
                gc.enable()
                gc.unfreeze()
            for c in cases:
                res[c.name] = c.result()
        finally:
            for c in cases:
                c.close()
        fast, plots = {}, {}
        if args.run_s > 0:
            for name in args.cases:
                fast[name] = fast_run(name, Path(tmp), args.run_s)
            for r in range(args.plots):
                for name in [n for n in ("strut", "modal") if n in fast][::1 if r % 2 == 0 else -1]:
                    p = plot_time(name, Path(tmp), 1)
                    plots.setdefault(name, {"seconds": [], "panels": p["panels"]})["seconds"] += p["seconds"]
            for p in plots.values():
                p["median_s"] = statistics.median(p["seconds"])

    base = res["strut"]
    print()
    head = (f"{'case':>13} {'ch':>3} {'tick p50':>9} {'tick p99':>9} {'cpu p50':>8} {'cpu p99':>8} {'sim p50':>8} {'sim p99':>8} {'advance':>8} "
            f"{'sensors':>8} {'own p50':>8} {'own p99':>8} {'costliest':>9} {'/strut':>7} {'own/strut':>9} {'spread':>7}")
    print(head + "   (us)")
    print("-" * len(head))
    for name, r in res.items():
        r["ratio_to_strut"] = r["tick"]["p50"] / base["tick"]["p50"]
        r["own_ratio_to_strut"] = r["own"]["p50"] / base["own"]["p50"]
        print(f"{name:>13} {r['chambers']:>3} {r['tick']['p50']:>9.1f} {r['tick']['p99']:>9.1f} "
              f"{r['cpu']['p50']:>8.1f} {r['cpu']['p99']:>8.1f} {r['sim_rw']['p50']:>8.1f} {r['sim_rw']['p99']:>8.1f} {r['advance']['p50']:>8.1f} "
              f"{r['sensors']['p50']:>8.1f} {r['own']['p50']:>8.1f} {r['own']['p99']:>8.1f} "
              f"{r['costliest_p50']:>9.1f} {r['ratio_to_strut']:>6.2f}x {r['own_ratio_to_strut']:>8.2f}x "
              f"{r['spread']:>6.1%}")
    print()
    print("tick = wall time of Loop._tick; cpu = the thread's CPU time in it (time.thread_time_ns: what the host's")
    print("other tenants and a stopped vCPU do not lengthen); sim = the backend's read + write inside the tick (the rig's integration, its card, the platform's")
    print("sensors); advance = the rig's integration alone; sensors = PlatformSensors.read; own = tick - sim,")
    print("p50/p99 of the per-tick differences (rtctl's checks, 16 MPCs staggered, the outer loop, the record);")
    print("costliest = the highest p50 over the 50 ticks of the MPC period; /strut = tick p50 over the strut's.")
    for name, r in res.items():
        if r["state"] != "running" or r["dropped_rows"]:
            print(f"WARNING: {name} ended in state {r['state']}, {r['dropped_rows']} rows dropped")
    if fast:
        print()
        print(f"{'fast run':>13} {'ticks':>7} {'wall s':>7} {'ticks/s':>9} {'/strut':>7} {'loop cpu s':>10} "
              f"{'ticks/cpu s':>11}  end")
        for name, f in fast.items():
            f["ratio_to_strut"] = f["ticks_per_s"] / fast["strut"]["ticks_per_s"]
            print(f"{name:>13} {f['ticks']:>7} {f['wall_s']:>7.2f} {f['ticks_per_s']:>9,.0f} {f['ratio_to_strut']:>6.3f}x "
                  f"{f['loop_cpu_s']:>10.2f} {f['ticks_per_cpu_s']:>11,.0f}  {f['end_reason']}"
                  + (" (too short to wait for the writer: the whole run, its start-up included)" if f["whole_run"] else "")
                  + (f" ({f['fault']})" if f["fault"] else ""))
        print("(Loop.run on simulated time on its own thread, as rtctl run --fast runs it, the recorder's writer")
        print(" keeping up; ticks/s from the writer's first block to the end; ticks/cpu s: all the loop thread's)")
    for name, p in plots.items():
        print(f"stop's plot of the {name} run ({p['panels']} panels): {p['median_s']:.2f} s median of "
              f"{len(p['seconds'])} ({', '.join(f'{x:.2f}' for x in p['seconds'])})"
              + (f"; {p['median_s'] / plots['strut']['median_s']:.2f}x the strut's" if name != "strut" and "strut" in plots
                 else ""))

    checks = []
    if "modal" in res:
        m = res["modal"]
        checks.append((f"modal platform: the costliest tick of the MPC period (p50, sim included) <= {COSTLIEST_MAX_US:g} us",
                       m["costliest_p50"] <= COSTLIEST_MAX_US,
                       f"{m['costliest_p50']:.1f} us (tick {m['costliest_phase']} of the period; CPU p99 {m['cpu']['p99']:.1f}, "
                       f"wall p99 {m['tick']['p99']:.1f} us)"))
        checks.append((f"modal platform own p50 <= {OWN_RATIO_MAX:g}x the strut's", m["own_ratio_to_strut"] <= OWN_RATIO_MAX,
                       f"{m['own_ratio_to_strut']:.2f}x ({m['own']['p50']:.1f} against {base['own']['p50']:.1f} us)"))
    if "modal" in fast:
        f = fast["modal"]
        checks.append((f"fast modal run >= {FAST_RUN_MIN:,.0f} ticks of simulated time per CPU second of its loop",
                       f["ticks_per_cpu_s"] >= FAST_RUN_MIN and f["end_reason"] == "completed",
                       f"{f['ticks_per_cpu_s']:,.0f} ({f['end_reason']}; {f['ticks_per_s']:,.0f} per wall second)"))
    for name, ok, detail in checks:
        print(f"target: {name}: {detail}  {'PASS' if ok else 'FAIL'}")
    failed = [c for c in checks if not c[1]]
    print("result: " + ("PASS" if not failed else "FAIL"))
    if args.json:
        Path(args.json).write_text(json.dumps({"machine": mach, "settings": vars(args), "cases": res, "fast": fast, "plots": plots,
                                               "checks": [{"check": c[0], "pass": c[1], "detail": c[2]}
                                                          for c in checks]}, indent=2) + "\n")
    return 1 if (args.check and failed) else 0


if __name__ == "__main__":
    sys.exit(main())

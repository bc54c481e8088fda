"""Cost of one full control tick on the sim: read, checks, control, write, record.

    python benchmarks/bench_tick.py                 # table
    python benchmarks/bench_tick.py --check         # exit 1 if a target is missed
    python benchmarks/bench_tick.py --json out.json --ticks 20000 --rounds 10

What it times is the real tick, ``rtctl.runtime.loop.Loop._tick``, of a loop built as ``rtctl run``
builds it (``rtctl.assemble``: backend, safety, MPC controller; a real
``rtctl.runtime.record.Recorder`` with its writer process, in a temp dir), for rig configs derived
from ``config/sim.yaml`` with 2, 8 and 16 chambers (copies of its upper chamber, distinct
sensor/output channels, sides alternating upper/lower) and an experiment that holds the
work point and then steps the setpoint 4.6 / 4.2 / 4.4 kgf/cm^2 gauge. The sim runs in fast
mode (simulated time, 2 integration steps of 0.5 ms per 1 ms tick), so the tick includes
the sim's integration, which a real rig does on the card instead.

Each tick is timed alone with ``time.perf_counter_ns`` (gc frozen and disabled, as the loop
does). In the same run, interleaved round by round with the ticks so drift hits all alike:

- ``sim r+w``: the sim's own ``read()`` + ``write()`` on a second backend of the same
  config, the part of a tick that is the rig (and on hardware the I/O);
- ``empty``: two ``perf_counter_ns`` calls around nothing, the timer's own cost.

``loop own`` is tick minus sim r+w (medians): what rtctl adds. The MPC runs every 50 ticks,
so p99 shows the MPC ticks and p50 the others.

With ``mpc.stagger`` on (the counts of ``--staggered``, also timed), each chamber's MPC step
has its own tick of the 50-tick period; the "costliest" tick of the period is the highest
p50 over the period's 50 tick positions.

Targets: 2 chambers p50 <= 20 us; 16 chambers p50 <= 200 us (sim integration included);
ratio p50(16) / p50(2) <= 8, i.e. no worse than linear in the chambers, "within noise"
meaning up to 8 x (1 + the rounds' spread of those medians, capped at 10 %); 16 chambers
staggered: the costliest tick of the period <= 1.3 x the plain tick (p50); 2 chambers
staggered: the costliest tick no slower than unstaggered (within noise); 16 chambers
staggered with ``mpc.solver: qp`` (``--qp``): the costliest tick <= 1.5 x the plain tick.
"""

from __future__ import annotations

import argparse
import gc
import json
import os
import platform
import statistics
import sys
import tempfile
import time
from pathlib import Path

import yaml

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from rtctl.assemble import backend_for, controller_for, safety_for  # noqa: E402
from rtctl.config import load_rig  # noqa: E402
from rtctl.experiment import load_experiment  # noqa: E402
from rtctl.runtime.loop import Loop, LoopSettings  # noqa: E402
from rtctl.plant import plan  # noqa: E402
from rtctl.runtime.record import Recorder  # noqa: E402
from rigs import replicate_chambers  # noqa: E402  (benchmarks/rigs.py, beside this script)

SIM_YAML = ROOT / "config" / "sim.yaml"
TARGET_P50_2_US = 20.0
TARGET_P50_16_US = 200.0
RATIO_MAX = 8.0
NOISE_CAP = 0.10
COSTLIEST_MAX = 1.3          # staggered, 16 chambers: the costliest tick of the MPC period over the plain tick
QP_COSTLIEST_MAX = 1.5       # the same with mpc.solver qp (issue 12)


def rig_yaml(n: int, workdir: Path, stagger: bool = False, solver: str = "gain") -> Path:
    """``config/sim.yaml`` with ``n`` copies of its upper chamber (:func:`rigs.replicate_chambers`),
    ``mpc.stagger`` and ``mpc.solver`` as given."""
    data = replicate_chambers(yaml.safe_load(SIM_YAML.read_text()), n, stagger)
    data["mpc"]["solver"] = solver
    path = workdir / f"rig{n}{'s' if stagger else ''}{'q' if solver == 'qp' else ''}.yaml"
    path.write_text(yaml.safe_dump(data, sort_keys=False))
    return path


def experiment_yaml(seconds: float, rig: Path, workdir: Path, n: int) -> Path:
    """Hold the work point 2 s, then step 4.6 / 4.2 / 4.4 kgf/cm^2 gauge every 3 s, for ``seconds``."""
    segs, t, i = [{"hold": {"duration_s": 2.0}}], 2.0, 0
    while seconds - t > 1e-9:
        d = min(3.0, seconds - t)
        segs.append({"step": {"to": f"{(4.6, 4.2, 4.4)[i % 3]} kgf/cm2 gauge", "duration_s": round(d, 6)}})
        t, i = t + d, i + 1
    data = {"kind": "experiment", "name": f"bench-tick-{n}ch", "description": "bench_tick: hold, then steps",
            "rig": rig.name, "duration_s": round(seconds, 6), "end": "vent", "start_at": "work_point",
            "setpoints": {"all": segs}}
    path = workdir / f"exp{rig.stem}.yaml"
    path.write_text(yaml.safe_dump(data, sort_keys=False))
    return path


class Case:
    """One chamber count: the loop (its tick timed), and a second sim backend for the anchor."""

    def __init__(self, n: int, workdir: Path, seconds: float, stagger: bool = False, solver: str = "gain") -> None:
        self.n, self.stagger = n, stagger
        self.label = f"{n}{' stag' if stagger else ''}{' qp' if solver == 'qp' else ''}"
        self.solver = solver
        rig_path = rig_yaml(n, workdir, stagger, solver)
        cfg = load_rig(rig_path)
        exp = load_experiment(experiment_yaml(seconds, rig_path, workdir, n), cfg)
        plans = plan(exp.rig)
        names = list(exp.rig.chambers)
        period = 1.0 / exp.rig.loop.rate_hz
        self.backend = backend_for(exp, plans, fast=True)
        self.anchor = backend_for(exp, plans, fast=True)
        self.recorder = Recorder(workdir / f"data{rig_path.stem}.tdms", names, block_rows=max(1, round(0.1 / period)),
                                 properties={"experiment": exp.spec.name, "rig": cfg.name}, wait_when_full=True)
        sc = exp.rig.safety
        self.safety = safety_for(exp.rig)
        self.loop = Loop(self.backend, controller_for(exp, plans), self.safety, self.recorder, LoopSettings(
            rate_hz=exp.rig.loop.rate_hz, duration_s=exp.duration_s, vent_until_pa=sc.vent_until,
            vent_timeout_s=sc.vent_timeout_s))
        self.k = 0
        self.cmd: list[float] = []
        self.tick_ns: list[int] = []
        self.sim_ns: list[int] = []
        self.mpc_ns: list[int] = []       # the ticks that run an MPC step
        self.plain_ns: list[int] = []     # the ticks that run none
        self.phase_ns: dict[int, list[int]] = {}   # by tick of the MPC period (k mod N)
        self.round_p50: list[float] = []

    def open(self) -> None:
        self.backend.open()
        self.anchor.open()
        self.backend.start()
        self.anchor.start()
        self.cmd = list(self.anchor.last_commands())

    def close(self) -> None:
        for b in (self.backend, self.anchor):
            try:
                b.close()
            except Exception:
                pass
        self.recorder.close()

    def ticks(self, count: int, keep: bool) -> None:
        """``count`` ticks of the loop, each timed; the loop's own bookkeeping between them."""
        out, self.k = time_ticks(self.loop, self.k, count, f"{self.label} chambers")
        if keep:
            self.tick_ns += out
            ctl = self.loop.controller
            every, steps = ctl.N, set(ctl.phase)          # the ticks of the period with a step
            for i in range(count):
                ph = (self.k - count + i) % every
                (self.mpc_ns if ph in steps else self.plain_ns).append(out[i])
                self.phase_ns.setdefault(ph, []).append(out[i])
            self.round_p50.append(sorted(out)[count // 2] / 1e3)

    def sim_rw(self, count: int, keep: bool) -> None:
        out = time_read_write(self.anchor, self.cmd, count)
        if keep:
            self.sim_ns += out


def time_read_write(backend, commands, count: int) -> list[int]:
    """``count`` pairs of the backend's ``read()`` and ``write(commands)``, each pair timed (ns)."""
    read, write, clock = backend.read, backend.write, time.perf_counter_ns
    out = [0] * count
    for i in range(count):
        t0 = clock()
        read()
        write(commands)
        out[i] = clock() - t0
    return out


def time_ticks(loop: Loop, k: int, count: int, what: str) -> tuple[list[int], int]:
    """``count`` ticks of ``loop`` from tick ``k``, each timed alone (ns), and the next tick.

    Between ticks, the loop's own bookkeeping (the tick counter, an on-time deadline); a tick
    that ends the run raises RuntimeError naming ``what``."""
    tick, safety, clock = loop._tick, loop.safety, time.perf_counter_ns
    out = [0] * count
    for i in range(count):
        t0 = clock()
        ok = tick(k, 0.0)
        out[i] = clock() - t0
        if not ok:
            raise RuntimeError(f"{what}: the tick ended the run at tick {k}: {safety.state} {safety.fault}")
        safety.note_on_time()
        k += 1
        loop.tick = k
    return out, k


def helpers_off_loop_cpu() -> int | None:
    """As ``rtctl run`` with ``loop.cpu``: processes started from here (the recorders' writers)
    get every CPU but the last; returns that CPU (None: one CPU only, or not allowed)."""
    try:
        cpus = sorted(os.sched_getaffinity(0))
        if len(cpus) < 2:
            return None
        os.sched_setaffinity(0, set(cpus[:-1]))
        return cpus[-1]
    except (AttributeError, OSError):
        return None


def pin_loop_cpu(cpu: int | None) -> str:
    """This (the timing) thread onto ``cpu``, the writers stay off it."""
    if cpu is None:
        return "not pinned (one CPU, or affinity not allowed): the writers share its CPU"
    try:
        os.sched_setaffinity(0, {cpu})
    except OSError as exc:
        return f"not pinned ({exc})"
    return f"ticks timed on CPU {cpu}, recorder writer processes on the other CPUs"


def wait_writers(cases: list[Case], timeout_s: float = 60.0) -> None:
    """Until every writer process has written the warm-up's blocks (spawn start-up is slow)."""
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout_s:
        if all(c.recorder.written >= c.recorder.rows for c in cases):
            return
        time.sleep(0.05)
    raise RuntimeError("the recorder writer processes did not catch up within "
                       f"{timeout_s:g} s: {[(c.recorder.written, c.recorder.rows) for c in cases]}")


def empty(count: int) -> list[int]:
    clock = time.perf_counter_ns
    out = [0] * count
    for i in range(count):
        t0 = clock()
        out[i] = clock() - t0
    return out


def stats_us(ns: list[int]) -> dict:
    s = sorted(ns)
    n = len(s)
    return {"count": n, "p50": s[n // 2] / 1e3, "p99": s[min(n - 1, int(0.99 * n))] / 1e3,
            "mean": sum(s) / n / 1e3, "max": s[-1] / 1e3}


def machine() -> dict:
    try:
        aff = len(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        aff = None
    return {"cores": os.cpu_count(), "affinity": aff, "kernel": platform.release(),
            "python": platform.python_version(), "machine": platform.machine(),
            "load": list(os.getloadavg()) if hasattr(os, "getloadavg") else None}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--check", action="store_true", help="exit 1 if a target is missed")
    ap.add_argument("--chambers", type=int, nargs="+", default=[2, 8, 16])
    ap.add_argument("--staggered", type=int, nargs="*", default=[2, 16], metavar="N",
                    help="chamber counts also timed with mpc.stagger on (default 2 16)")
    ap.add_argument("--qp", type=int, nargs="*", default=[16], metavar="N",
                    help="chamber counts also timed with mpc.solver qp and mpc.stagger on (default 16)")
    ap.add_argument("--ticks", type=int, default=10_000, help="timed ticks per chamber count (default 10000)")
    ap.add_argument("--rounds", type=int, default=10, help="rounds the ticks are split into, interleaved")
    ap.add_argument("--warmup", type=int, default=500, help="untimed ticks first (tick 0 starts the controller)")
    ap.add_argument("--json", metavar="FILE", help="write every number to FILE")
    args = ap.parse_args(argv)
    per_round = max(1, args.ticks // args.rounds)
    total_ticks = args.warmup + per_round * args.rounds
    seconds = total_ticks / 1000.0 + 5.0      # the experiment outlasts the ticks (1 kHz loop)

    mach = machine()
    load = f", load {mach['load'][0]:.2f}" if mach["load"] else ""
    print(f"machine: {mach['cores']} logical cores ({mach['affinity']} usable), kernel {mach['kernel']}, "
          f"Python {mach['python']} ({mach['machine']}){load}")
    print(f"Loop._tick on the sim (fast, simulated time), config/sim.yaml chambers replicated, real Recorder; "
          f"{per_round * args.rounds} ticks per size in {args.rounds} interleaved rounds after {args.warmup} "
          f"warm-up ticks; gc frozen and disabled")
    cases: list[Case] = []
    res: dict = {}                # by chamber count, mpc.stagger off (the default)
    res_st: dict = {}             # the same, stagger on
    res_qp: dict = {}             # stagger on, mpc.solver qp
    with tempfile.TemporaryDirectory(prefix="bench_tick_") as tmp:
        try:
            loop_cpu = helpers_off_loop_cpu()       # the writer processes inherit the other CPUs
            for n, st, sv in ([(n, False, "gain") for n in args.chambers] + [(n, True, "gain") for n in args.staggered]
                              + [(n, True, "qp") for n in args.qp]):
                c = Case(n, Path(tmp), seconds, stagger=st, solver=sv)
                cases.append(c)
                c.open()
            pin = pin_loop_cpu(loop_cpu)
            print(f"affinity: {pin}")
            for c in cases:
                c.ticks(args.warmup, keep=False)
                c.sim_rw(args.warmup // 5, keep=False)
            wait_writers(cases)
            empty_ns: list[int] = []
            gc.collect()
            gc.freeze()
            gc.disable()
            try:
                for r in range(args.rounds):
                    order = cases[r % len(cases):] + cases[: r % len(cases)]   # no position bias
                    for c in order:
                        c.ticks(per_round, keep=True)
                        c.sim_rw(per_round, keep=True)
                    empty_ns += empty(per_round)
            finally:
                gc.enable()
                gc.unfreeze()
            for c in cases:
                phases = {ph: stats_us(v)["p50"] for ph, v in c.phase_ns.items()}
                worst = max(phases, key=phases.get)
                (res_qp if c.solver == "qp" else res_st if c.stagger else res)[c.n] = {
                    "tick": stats_us(c.tick_ns), "mpc_tick": stats_us(c.mpc_ns), "plain_tick": stats_us(c.plain_ns),
                    "costliest_phase": worst, "costliest_p50": phases[worst], "sim_rw": stats_us(c.sim_ns),
                    "round_p50": c.round_p50, "state": c.safety.state, "stagger": c.stagger,
                    "rows_recorded": c.recorder.rows + c.recorder._n, "dropped": c.recorder.dropped}
        finally:
            for c in cases:
                c.close()
    emp = stats_us(empty_ns)
    base = res.get(2) or res[min(res)]
    print()
    head = (f"{'chambers':>8} {'tick p50':>9} {'tick p99':>9} {'tick mean':>9} {'sim r+w p50':>11} "
            f"{'sim r+w p99':>11} {'MPC tick':>9} {'loop own':>9} {'x empty':>8} {'ratio/2':>8} {'own /2':>7} {'spread':>7}"
            f" {'plain':>8} {'costliest':>9} {'/plain':>6}")
    print(head + "   (us)")
    print("-" * len(head))
    for n, r in [*res.items(), *((f"{n} stag", r) for n, r in res_st.items()),
                 *((f"{n} qp", r) for n, r in res_qp.items())]:
        t, s = r["tick"], r["sim_rw"]
        own = t["p50"] - s["p50"]
        rp = r["round_p50"]
        r["own_p50"] = own
        r["ratio_to_2"] = t["p50"] / base["tick"]["p50"]
        r["own_ratio_to_2"] = own / (base["tick"]["p50"] - base["sim_rw"]["p50"])
        r["costliest_to_plain"] = r["costliest_p50"] / r["plain_tick"]["p50"]
        r["x_empty"] = t["p50"] / emp["p50"] if emp["p50"] else float("nan")
        r["spread"] = (max(rp) - min(rp)) / statistics.median(rp)
        print(f"{n:>8} {t['p50']:>9.2f} {t['p99']:>9.2f} {t['mean']:>9.2f} {s['p50']:>11.2f} {s['p99']:>11.2f} "
              f"{r['mpc_tick']['p50']:>9.2f} {own:>9.2f} {r['x_empty']:>8.0f} {r['ratio_to_2']:>8.2f} {r['own_ratio_to_2']:>7.2f} "
              f"{r['spread']:>6.1%} {r['plain_tick']['p50']:>8.2f} {r['costliest_p50']:>9.2f} "
              f"{r['costliest_to_plain']:>5.2f}x")
    print(f"{'empty':>8} {emp['p50']:>9.3f} {emp['p99']:>9.3f} {emp['mean']:>9.3f}   (perf_counter_ns pair)")
    print()
    print("loop own = tick p50 - sim r+w p50 (rtctl's checks, control and recording); ratio/2 = tick p50 over")
    print("2 chambers'; own /2 likewise for loop own; spread = (max - min) / median of the rounds' p50;")
    print("MPC tick = p50 of the ticks that run an MPC step (every 50th at 1 kHz; staggered: the")
    print("chambers' own ticks); plain = p50 of the others; costliest = the highest p50 of a tick of the")
    print("MPC period (k mod 50), over plain. 'stag': mpc.stagger on, the chambers' steps spread over the period;")
    print("'qp': stagger on and mpc.solver qp (each chamber's step a DAQP solve).")
    for n, r in [*res.items(), *res_st.items(), *res_qp.items()]:
        if r["state"] != "running" or r["dropped"]:
            print(f"WARNING: {n} chambers ended in state {r['state']}, {r['dropped']} rows dropped")

    checks = []
    if 2 in res:
        v = res[2]["tick"]["p50"]
        checks.append(("2 chambers tick p50 <= 20 us", v <= TARGET_P50_2_US, f"{v:.2f} us"))
    if 16 in res:
        v = res[16]["tick"]["p50"]
        checks.append(("16 chambers tick p50 <= 200 us (sim integration included)", v <= TARGET_P50_16_US,
                       f"{v:.2f} us"))
    if 2 in res and 16 in res:
        ratio = res[16]["ratio_to_2"]
        tol = min(NOISE_CAP, max(res[2]["spread"], res[16]["spread"]))
        limit = RATIO_MAX * (1 + tol)
        checks.append((f"ratio p50(16)/p50(2) <= {RATIO_MAX:g} (no worse than linear)", ratio <= limit,
                       f"{ratio:.2f} (limit {limit:.2f} with {tol:.1%} noise)"))
    if 16 in res_st:
        v = res_st[16]["costliest_to_plain"]
        checks.append((f"16 chambers staggered: costliest tick of the MPC period <= {COSTLIEST_MAX:g} x the plain tick (p50)",
                       v <= COSTLIEST_MAX, f"{v:.2f}x ({res_st[16]['costliest_p50']:.2f} against "
                                           f"{res_st[16]['plain_tick']['p50']:.2f} us; unstaggered "
                                           f"{res[16]['costliest_to_plain']:.2f}x)" if 16 in res else f"{v:.2f}x"))
    if 2 in res_st and 2 in res:
        a, b = res_st[2]["costliest_p50"], res[2]["costliest_p50"]
        tol = min(NOISE_CAP, max(res[2]["spread"], res_st[2]["spread"]))
        checks.append(("2 chambers staggered: costliest tick no slower than unstaggered (p50, within noise)",
                       a <= b * (1 + tol), f"{a:.2f} against {b:.2f} us ({tol:.1%} noise)"))
    if 16 in res_qp:
        v = res_qp[16]["costliest_to_plain"]
        checks.append((f"16 chambers staggered, mpc.solver qp: costliest tick of the MPC period <= {QP_COSTLIEST_MAX:g} x "
                       "the plain tick (p50)", v <= QP_COSTLIEST_MAX,
                       f"{v:.2f}x ({res_qp[16]['costliest_p50']:.2f} against {res_qp[16]['plain_tick']['p50']:.2f} us)"))
    for name, ok, detail in checks:
        print(f"target: {name}: {detail}  {'PASS' if ok else 'FAIL'}")
    failed = [c for c in checks if not c[1]]
    print("result: " + ("PASS" if not failed else "FAIL"))
    if args.json:
        out = {"machine": mach, "settings": vars(args) | {"per_round": per_round}, "empty": emp,
               "chambers": {str(n): r for n, r in res.items()},
               "staggered": {str(n): r for n, r in res_st.items()},
               "qp": {str(n): r for n, r in res_qp.items()},
               "checks": [{"check": c[0], "pass": c[1], "detail": c[2]} for c in checks]}
        Path(args.json).write_text(json.dumps(out, indent=2) + "\n")
    return 1 if (args.check and failed) else 0


if __name__ == "__main__":
    sys.exit(main())

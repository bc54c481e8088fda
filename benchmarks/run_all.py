"""Every benchmark in benchmarks/, one command, one table: benchmarks/RESULTS.md.

    python benchmarks/run_all.py            # full lengths (loop 30 s per run)
    python benchmarks/run_all.py --quick    # shorter (loop 10 s per run, fewer batches/rounds)
    python benchmarks/run_all.py --only tick gain_law --out /tmp/r.md --logs /tmp/logs

Runs each script as a subprocess, one after the other (never two at once: they would time
each other), with ``--json`` where the script has it (bench_tick, bench_cascade, bench_platform_tick, bench_loop) and otherwise
parsing its printed table (bench_gain_law, bench_sim, bench_ni, bench_sweep). The loop
benchmark runs four times: 1 kHz and 2 kHz, idle and with ``--hog``. Each figure is written
with its anchor (what it is compared with in the same run) and the ratio, and PASS/FAIL per
target as the script itself judges it; ``info`` where the benchmark sets no target.
A script that fails or cannot run (cyclictest absent, ...) gets an ``ERROR`` row that says
why; the others still run. Exit status 1 if any target FAILed or any script errored.
"""

from __future__ import annotations

import argparse
import datetime as dt
import json
import os
import platform
import re
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
PY = sys.executable


# --------------------------------------------------------------------------- machine
def sched_fifo_granted() -> str:
    """Whether a process started here may take SCHED_FIFO (asked in a child, then dropped)."""
    code = ("import os\ntry:\n os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(1)); print('yes')\n"
            "except (AttributeError, OSError) as e:\n print('no (%s)' % e.__class__.__name__)")
    try:
        return subprocess.run([PY, "-c", code], capture_output=True, text=True, timeout=20).stdout.strip() or "no"
    except (OSError, subprocess.SubprocessError) as exc:
        return f"unknown ({exc.__class__.__name__})"


def machine() -> dict:
    cpu = ""
    try:
        for ln in Path("/proc/cpuinfo").read_text().splitlines():
            if ln.startswith("model name"):
                cpu = ln.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    idle = ""
    try:
        idle = Path("/sys/devices/system/cpu/cpuidle/current_driver").read_text().strip()
    except OSError:
        pass
    return {"cores": os.cpu_count(), "cpu": cpu, "kernel": platform.release(), "python": platform.python_version(),
            "host": platform.node(), "cpuidle": idle or "-", "sched_fifo": sched_fifo_granted(),
            "load": "%.2f %.2f %.2f" % os.getloadavg() if hasattr(os, "getloadavg") else "-"}


# --------------------------------------------------------------------------- running
class Result:
    """One benchmark run: its rows for the table, its exit status, its output."""

    def __init__(self, name: str, argv: list[str]) -> None:
        self.name, self.argv = name, argv
        self.rows: list[tuple[str, str, str, str, str]] = []   # figure, value, anchor, ratio, verdict
        self.rc: int | None = None
        self.out = self.err = ""
        self.seconds = 0.0

    def add(self, figure: str, value: str, anchor: str = "-", ratio: str = "-", verdict: str = "info") -> None:
        self.rows.append((figure, value, anchor, ratio, verdict))

    def error(self, why: str) -> None:
        self.add("(did not run)", "-", "-", "-", f"ERROR: {why}")


def run(name: str, argv: list[str], timeout_s: float) -> Result:
    r = Result(name, argv)
    print(f"== {name}: {' '.join(argv)}", flush=True)
    t0 = time.monotonic()
    # Its own process group, so that a timeout ends the script's children too (rtctl, workers).
    # The checkout's rtctl and hal first, for the script and every process it starts: an
    # installed (older) copy must not be what is measured.
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(ROOT), *filter(None, [os.environ.get("PYTHONPATH")])])}
    p = subprocess.Popen([PY, *argv], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=ROOT,
                         start_new_session=True, env=env)
    try:
        r.out, r.err = p.communicate(timeout=timeout_s)
        r.rc = p.returncode
    except subprocess.TimeoutExpired:
        out, err = _end_group(p)
        r.rc, r.out, r.err = -1, out or "", (err or "") + f"\ntimed out after {timeout_s:g} s"
    r.seconds = time.monotonic() - t0
    print(r.out.rstrip())
    if r.rc != 0:
        print(f"[{name}: exit {r.rc}] {r.err.strip()[-600:]}", flush=True)
    print(f"== {name}: {r.seconds:.1f} s, exit {r.rc}\n", flush=True)
    return r


def _end_group(p: subprocess.Popen) -> tuple[str, str]:
    """SIGTERM to the group (multiprocessing's resource trackers ignore it, then clean up their
    semaphores when their parent is gone), SIGKILL to what is left after 5 s."""
    for sig in (signal.SIGTERM, signal.SIGKILL):
        try:
            os.killpg(p.pid, sig)
        except ProcessLookupError:
            break
        try:
            out, err = p.communicate(timeout=5)
        except subprocess.TimeoutExpired:
            continue
        time.sleep(1.0)            # the group's others (trackers) finish after the script itself
        try:
            os.killpg(p.pid, signal.SIGKILL)
        except ProcessLookupError:
            pass
        return out or "", err or ""
    out, err = p.communicate()
    return out or "", err or ""


def _f(x: float, spec: str = ".2f") -> str:
    return "-" if x is None or x != x else format(x, spec)


def _pf(ok: bool) -> str:
    return "PASS" if ok else "FAIL"


# --------------------------------------------------------------------------- parsers
def gain_law(quick: bool) -> Result:
    r = run("gain law", ["benchmarks/bench_gain_law.py", *(["--batches", "500"] if quick else [])], 600)
    rows = {}
    for ln in r.out.splitlines():
        m = re.match(r"^(.{32}) +([\d.]+) +([\d.]+) +([\d.]+)%", ln)
        if m:
            rows[m.group(1).strip()] = (float(m.group(2)), float(m.group(3)))
    if not rows:
        r.error(f"no table in the output (exit {r.rc}): {r.err.strip()[-200:]}")
        return r
    empty = rows.get("empty loop (overhead)", (float("nan"),))[0]
    g = rows.get("(g) GainLaw, closed loop", (float("nan"),))[0]
    q = rows.get("(q) QpLaw, DAQP warm", (float("nan"),))[0]
    targets = {"(a)": 1.0, "(b)": 1.0, "(c)": 2.0}
    for label, (med, p99) in rows.items():
        if label.startswith("empty"):
            continue
        key = label[:3]
        if key in targets:
            verdict = f"< {targets[key]:g} us: {_pf(med < targets[key])}"
        elif key == "(q)":
            verdict = f"p99 <= 20 us: {_pf(p99 <= 20.0)}"     # issue 12
        else:
            verdict = "info"
        if key == "(q)":
            anchor, ratio = f"(g) gain law {g:.3f} us", f"{med / g:.1f}x (g)"
        elif key in ("(s)", "(w)"):
            anchor, ratio = f"(q) warm QP {q:.3f} us", f"{med / q:.2f}x (q)"
        else:
            anchor, ratio = f"empty loop {empty:.3f} us", f"{med / empty:.0f}x"
        r.add(f"MPC step per chamber: {label} (p50 / p99 us)", f"{med:.3f} / {p99:.3f}", anchor, ratio, verdict)
    share = next((ln for ln in r.out.splitlines() if ln.startswith("QP: a limit active")), "")
    if share:
        r.add("QP cases: steps with a limit active", share.split(",")[0].replace("QP: a limit active in ", ""),
              "-", "-", "info")
    noisy = next((ln for ln in r.out.splitlines() if ln.startswith("machine:")), "")
    if "NOISY" in noisy:
        r.add("gain law machine check", "NOISY", "-", "-", "info: rerun on a quiet machine")
    return r


def tick(quick: bool, work: Path) -> Result:
    js = work / "tick.json"
    r = run("tick scaling", ["benchmarks/bench_tick.py", "--json", str(js),
                             *(["--ticks", "5000", "--rounds", "5"] if quick else [])], 600)
    if not js.exists():
        r.error(f"no --json output (exit {r.rc}): {r.err.strip()[-200:]}")
        return r
    j = json.loads(js.read_text())
    ch = j["chambers"]
    emp = j["empty"]["p50"]
    checks = {c["check"]: c for c in j["checks"]}
    for n, x in ch.items():
        t, s = x["tick"], x["sim_rw"]
        verdict = "info"
        for name, c in checks.items():
            if name.startswith(f"{n} chambers tick"):
                verdict = f"{name.split('tick ', 1)[-1].split(' (')[0]}: {_pf(c['pass'])}"
        r.add(f"full tick (Loop._tick), {n} chambers (p50 / p99 us)", f"{t['p50']:.2f} / {t['p99']:.2f}",
              f"sim read+write {s['p50']:.2f} us; 2 ch {ch['2']['tick']['p50']:.2f} us" if "2" in ch else
              f"sim read+write {s['p50']:.2f} us",
              f"{t['p50'] / s['p50']:.2f}x sim; {x['ratio_to_2']:.2f}x 2 ch", verdict)
        r.add(f"rtctl's own part of the tick, {n} chambers (p50 us, tick - sim)", f"{x['own_p50']:.2f}",
              f"2 ch {ch['2']['own_p50']:.2f} us" if "2" in ch else "-", f"{x['own_ratio_to_2']:.2f}x 2 ch")
        r.add(f"tick that runs the MPC step, {n} chambers (p50 us)", f"{x['mpc_tick']['p50']:.2f}",
              f"full tick p50 {t['p50']:.2f} us", f"{x['mpc_tick']['p50'] / t['p50']:.2f}x")
    for n, x in j.get("staggered", {}).items():
        c = next((c for name, c in checks.items() if name.startswith(f"{n} chambers staggered")), None)
        plain = ch.get(n, {})
        r.add(f"costliest tick of the MPC period, {n} chambers, mpc.stagger on (p50 us)",
              f"{x['costliest_p50']:.2f} (tick {x['costliest_phase']} of 50)",
              f"plain tick {x['plain_tick']['p50']:.2f} us; unstaggered costliest "
              f"{plain['costliest_p50']:.2f} us" if plain else f"plain tick {x['plain_tick']['p50']:.2f} us",
              f"{x['costliest_to_plain']:.2f}x plain" + (f" ({plain['costliest_to_plain']:.2f}x unstaggered)" if plain else ""),
              "info" if c is None else f"{c['check'].split(': ', 1)[-1]}: {_pf(c['pass'])}")
    for n, x in j.get("qp", {}).items():
        c = next((c for name, c in checks.items() if name.startswith(f"{n} chambers staggered, mpc.solver qp")), None)
        st = j.get("staggered", {}).get(n)
        r.add(f"costliest tick of the MPC period, {n} chambers, stagger on, mpc.solver qp (p50 us)",
              f"{x['costliest_p50']:.2f} (tick {x['costliest_phase']} of 50)",
              f"plain tick {x['plain_tick']['p50']:.2f} us" + (f"; gain law staggered {st['costliest_p50']:.2f} us"
                                                               if st else ""),
              f"{x['costliest_to_plain']:.2f}x plain",
              "info" if c is None else f"<= 1.5x plain: {_pf(c['pass'])}")
    ratio = next((c for name, c in checks.items() if name.startswith("ratio")), None)
    if ratio is not None:
        r.add("tick p50 ratio 16 / 2 chambers", ratio["detail"], f"linear: {16 / 2:g}x", ratio["detail"].split()[0],
              f"<= 8 within noise: {_pf(ratio['pass'])}")
    r.add("timer anchor: perf_counter_ns pair (p50 us)", f"{emp:.3f}")
    return r


def sim(quick: bool) -> Result:
    r = run("sim throughput", ["benchmarks/bench_sim.py", *(["--ticks", "5000", "--repeats", "3"] if quick else [])],
            600)
    rows = []
    for ln in r.out.splitlines():
        f = ln.split()
        if len(f) == 11 and f[0].isdigit():
            rows.append(f)
    if not rows:
        r.error(f"no table in the output (exit {r.rc}): {r.err.strip()[-200:]}")
        return r
    tgt = next((ln for ln in r.out.splitlines() if ln.startswith("target:")), "")
    for f in rows:
        n = f[0]
        verdict = "info"
        if n == "2" and tgt:
            verdict = f">= 50,000 steps/s: {'PASS' if tgt.rstrip().endswith('PASS') else 'FAIL'}"
        r.add(f"sim fast mode, {n} chambers: integration steps/s (read+write p50 us)",
              f"{f[3]} ({f[6]} us)", "empty loop; orifice_mass_flow call per chamber-step",
              f"{f[8]}x empty; {f[9]}x orifice", verdict)
    return r


def cascade(quick: bool, work: Path) -> Result:
    js = work / "cascade.json"
    r = run("cascade", ["benchmarks/bench_cascade.py", "--json", str(js),
                        *(["--ticks", "5000", "--rounds", "5"] if quick else [])], 600)
    if not js.exists():
        r.error(f"no --json output (exit {r.rc}): {r.err.strip()[-200:]}")
        return r
    j = json.loads(js.read_text())
    c, checks = j["cases"], {x["check"]: x for x in j["checks"]}
    added = next(x for name, x in checks.items() if name.startswith("outer loop adds"))
    mech = next(x for name, x in checks.items() if name.startswith("sim with mechanics"))
    r.add("tick with the outer loop, 2 chambers, free payload (p50 / p99 us)",
          f"{c['cascade tick']['p50']:.2f} / {c['cascade tick']['p99']:.2f}",
          f"inner-only tick {c['inner-only tick']['p50']:.2f} us", f"+{j['added_us']:.2f} us "
          f"({j['added_orifice_calls']:.1f} orifice calls of {c['orifice call']['p50']:.3f} us)",
          f"<= 3 us added: {_pf(added['pass'])}")
    r.add("outer loop update alone (p50 us)", f"{c['outer loop update']['p50']:.2f}",
          f"orifice call {c['orifice call']['p50']:.3f} us",
          f"{c['outer loop update']['p50'] / c['orifice call']['p50']:.1f}x", "info")
    r.add("sim with mechanics, 2 chambers: ticks/s (read+write p50 us)",
          f"{j['mechanics_ticks_per_s']:,.0f} ({c['sim with mechanics']['p50']:.2f} us)",
          f"piston clamped {j['clamped_ticks_per_s']:,.0f} ticks/s",
          f"{j['mechanics_ticks_per_s'] / j['clamped_ticks_per_s']:.2f}x", f">= 30,000 ticks/s: {_pf(mech['pass'])}")
    return r


def platform_tick(quick: bool, work: Path) -> Result:
    js = work / "platform_tick.json"
    r = run("platform tick", ["benchmarks/bench_platform_tick.py", "--json", str(js),
                              *(["--ticks", "3000", "--rounds", "3", "--run-s", "5", "--plots", "1"] if quick else [])],
            900)
    if not js.exists():
        r.error(f"no --json output (exit {r.rc}): {r.err.strip()[-200:]}")
        return r
    j = json.loads(js.read_text())
    c, fast, plots = j["cases"], j["fast"], j.get("plots", {})
    checks = {x["check"]: x for x in j["checks"]}
    costliest = next((x for name, x in checks.items() if name.startswith("modal platform: the costliest")), None)
    own = next((x for name, x in checks.items() if name.startswith("modal platform own")), None)
    st = c["strut"]
    for name, x in c.items():
        what = {"strut": "strut, skyhook cascade, 2 chambers", "modal": "platform, modal loop, 16 chambers staggered",
                "decentralized": "platform, decentralized loop, 16 chambers staggered",
                "held": "platform, payload held (platform_steps), 16 chambers"}.get(name, name)
        t, s_, o = x["tick"], x["sim_rw"], x["own"]
        r.add(f"full tick (Loop._tick), {what} (p50 / p99 us; CPU p50 / p99)",
              f"{t['p50']:.1f} / {t['p99']:.1f}; {x['cpu']['p50']:.1f} / {x['cpu']['p99']:.1f}",
              f"strut {st['tick']['p50']:.1f} us", f"{x['ratio_to_strut']:.2f}x strut", "info")
        r.add(f"sim read+write inside the tick, {name} (p50 us: rig integration, sensors)",
              f"{s_['p50']:.1f} ({x['advance']['p50']:.1f}, {x['sensors']['p50']:.1f})",
              f"strut {st['sim_rw']['p50']:.1f} us", f"{s_['p50'] / st['sim_rw']['p50']:.2f}x strut", "info")
        r.add(f"rtctl's own part of the tick, {name} (p50 / p99 us, tick - sim)", f"{o['p50']:.1f} / {o['p99']:.1f}",
              f"strut {st['own']['p50']:.1f} us", f"{x['own_ratio_to_strut']:.2f}x strut",
              f"<= 20x strut: {_pf(own['pass'])}" if name == "modal" and own else "info")
        r.add(f"costliest tick of the MPC period, {name} (p50 us)",
              f"{x['costliest_p50']:.1f} (tick {x['costliest_phase']} of 50)", f"strut {st['costliest_p50']:.1f} us",
              f"{x['costliest_p50'] / st['costliest_p50']:.2f}x strut",
              f"<= 500 us: {_pf(costliest['pass'])}" if name == "modal" and costliest else "info")
    fc = next((x for name, x in checks.items() if name.startswith("fast modal run")), None)
    for name, f in fast.items():
        r.add(f"fast sim run (Loop.run, simulated time), {name}: ticks per wall s (per loop CPU s)",
              f"{f['ticks_per_s']:,.0f} ({f['ticks_per_cpu_s']:,.0f})", f"strut {fast['strut']['ticks_per_s']:,.0f}",
              f"{f['ratio_to_strut']:.3f}x strut",
              f">= 1,000 per CPU s: {_pf(fc['pass'])}" if name == "modal" and fc else "info")
    for name, p in plots.items():
        r.add(f"stop's plot (plot_runs), {name} run, {p['panels']} panels: s (median)", f"{p['median_s']:.2f}",
              f"strut {plots['strut']['median_s']:.2f} s" if "strut" in plots else "-",
              f"{p['median_s'] / plots['strut']['median_s']:.2f}x strut" if "strut" in plots else "-", "info")
    return r


def ni(quick: bool) -> Result:
    r = run("NI backend", ["benchmarks/bench_ni.py", *(["--rounds", "5"] if quick else [])], 900)
    rows = {}
    for ln in r.out.splitlines():
        f = ln.split()
        if f and f[0] in ("bare", "backend", "backend+hb") and len(f) == 8:
            rows[f[0]] = f
        elif ln.startswith("python only"):
            rows["python only"] = f
    if "bare" not in rows:
        r.error(f"no table in the output (exit {r.rc}): {r.err.strip()[-300:]}")
        return r
    b = rows["bare"]
    for name in ("backend", "backend+hb"):
        if name in rows:
            f = rows[name]
            r.add(f"NiBackend read+write over gRPC simcard, {name} (wall / cpu p50 us)", f"{f[1]} / {f[4]}",
                  f"bare nidaqmx {b[1]} / {b[4]} us", f"{f[3]}x wall; {f[6]}x cpu; own cpu {f[7]} us",
                  "info (no target)")
    if "python only" in rows:
        f = rows["python only"]
        r.add("NiBackend's own Python, streams stubbed (p50 / p99 us)", f"{f[2]} / {f[3]}",
              f"bare nidaqmx cpu {b[4]} us", f"{float(f[2]) / float(b[4]):.3f}x", "info (no target)")
    return r


def loop(quick: bool, work: Path, rate: int, hog: bool) -> Result:
    secs = 10 if quick else 30
    # The judged run (1 kHz idle) repeats the interleaved run 3 times and is judged on the
    # totals: one host stall of 1-20 ms decides a single 30 s run either way.
    rounds = 3 if rate == 1000 and not hog and not quick else 1
    js = work / f"loop-{rate}-{'hog' if hog else 'idle'}.json"
    label = f"loop {rate} Hz {'--hog' if hog else 'idle'}"
    # With ftrace at hand (root, tracefs mounted), the idle runs also say why each missed tick
    # was missed (bench_loop.py --trace): the host's doing (timer, run) or rtctl's (gil, cpu).
    trace = not hog and os.geteuid() == 0 and Path("/sys/kernel/tracing/trace").exists()
    r = run(label, ["benchmarks/bench_loop.py", "--rate", str(rate), "--seconds", str(secs), "--json", str(js),
                    "--rounds", str(rounds), *(["--hog"] if hog else []), *(["--trace"] if trace else [])],
            (secs * 4 + 60) * rounds + 120)
    if not js.exists():
        r.error(f"no --json output (exit {r.rc}): {r.err.strip()[-300:]}")
        return r
    j = json.loads(js.read_text())
    res = j["result"]
    rt, ct = res["rtctl"], res["cyclictest"]
    sched = ", ".join(str(s) for s in res.get("sched") or []) or "-"
    checks = j["checks"]
    ratio_c = next((c for c in checks if c["check"].startswith("rtctl p99")), None)
    each = res.get("rounds") or []
    per_round = (f", {len(each)} rounds ({', '.join(str(x['missed_ticks']) + '/' + str(x['cyclictest_periods']) for x in each)})"
                 if len(each) > 1 else "")
    r.add(f"wake latency {label}, {secs} s{' x ' + str(len(each)) if len(each) > 1 else ''} (rtctl p50 / p99 / p99.9 / max us)",
          f"{_f(rt.get('p50'), '.1f')} / {_f(rt.get('p99'), '.1f')} / {_f(rt.get('p99.9'), '.1f')} / "
          f"{_f(rt.get('max'), '.0f')}",
          f"cyclictest {_f(ct.get('p50'), '.1f')} / {_f(ct.get('p99'), '.1f')} / {_f(ct.get('p99.9'), '.1f')} / "
          f"{_f(ct.get('max'), '.0f')} us",
          f"p99 {_f(res.get('ratio_p99'))}x",
          f"<= 1.0: {_pf(ratio_c['pass'])}" if ratio_c else "-")
    missed_c = next((c for c in checks if c["check"].startswith("missed ticks /")), None)
    host = next((c["detail"] for c in checks if c["check"].startswith("host idle")), "stolen: none")
    steal, _, causes = host.partition("; causes of the missed ticks (trace): ")
    # The issue's target (11): no more missed ticks than the periods cyclictest skipped, at
    # 1 kHz idle; the other rates and --hog are shown against the same ratio.
    judged = missed_c is not None and rate == 1000 and not hog
    mr = res.get("missed_ratio")
    r.add(f"missed ticks {label}{per_round} (overruns)", f"{res['missed_ticks']} ({res['overruns']})",
          f"cyclictest skipped {res['full_period_late'].get('cyclictest_periods', '-')} periods in "
          f"{res['full_period_late']['cyclictest_cycles']} cycles a period late "
          f"(overruns / late cycles {_f(res.get('overrun_ratio'))}); "
          + (f"the C work loop with rtctl's rule and tick time (benchmarks/workloop.c) missed "
             f"{res['workloop']['missed_ticks']} in {res['workloop']['overruns']} overruns; "
             if "runs" in (res.get("workloop") or {}) else "")
          + f"vCPU time the host {steal.replace('stolen: ', 'stole: ')}"
          + (f"; missed ticks by cause (ftrace): {causes}" if causes else ""),
          "-" if mr is None else f"{mr:.2f}x cyclictest",
          f"<= 1.0: {_pf(missed_c['pass'])}" if judged else
          f"info (<= 1.0: {_pf(missed_c['pass'])}; the target is 1 kHz idle)" if missed_c else "-")
    fault_c = next((c for c in checks if c["check"].startswith("rtctl runs completed")), None)
    if fault_c:
        r.add(f"no fault {label}", fault_c["detail"][:80], "-", "-", _pf(fault_c["pass"]))
    quiet = [c["detail"] for c in checks if c["check"].startswith("machine quiet") and not c["pass"]]
    r.add(f"SCHED_FIFO {label}", f"rtctl: {sched}; cyclictest: {res.get('cyclictest_sched')}",
          "-", "-", "info" + (f"; machine NOT quiet: {quiet[0][:90]}" if quiet else ""))
    return r


def sweep(quick: bool) -> Result:
    # --quick: a 2 x 3 grid, which says whether the sweep runs and both engines agree; the
    # targets (5x, 5 s) are for the full 5 x 40 grid, so they are not judged on the reduced one.
    grid = ["--repeats", "1", "--", "--hp", "8,16", "--alpha", "1.0:3.0:3"] if quick else []
    r = run("sweep", ["benchmarks/bench_sweep.py", *grid], 150 if quick else 1800)
    rows = []
    for ln in r.out.splitlines():
        f = ln.split()
        if len(f) == 6 and f[0] in ("points", "lockstep") and f[5].endswith("x"):
            rows.append(f)
    if not rows:
        r.error(f"no table in the output (exit {r.rc}): {r.err.strip()[-300:]}")
        return r
    anchor = next((f for f in rows if f[0] == "points" and f[1] != "1"), rows[0])
    lines = r.out.splitlines()
    targets = [ln for ln in lines if ln.startswith("target:")]
    same = next((ln for ln in lines if ln.startswith("all ") and "identical" in ln), "")
    for f in rows:
        verdict = "info"
        if f[0] == "lockstep":
            if quick:
                verdict = "info (reduced grid: the targets are for the full grid)"
            elif targets:
                verdict = ">= 5x, <= 5 s: " + ("PASS" if all(t.rstrip().endswith("PASS") for t in targets) else "FAIL")
        r.add(f"rtctl sweep {'reduced' if quick else 'full'} grid ({f[2]} points), {f[0]}, {f[1]} worker(s): wall s",
              f[3], f"points engine {anchor[3]} s", f"{f[5]} speed-up", verdict)
    if same:
        r.add("sweep results identical across engines and runs", "yes" if ": yes" in same else "NO", "-", "-",
              _pf(": yes" in same))
    return r


# --------------------------------------------------------------------------- report
def markdown(results: list[Result], mach: dict, quick: bool, started: str, total_s: float) -> str:
    out = [
        "# Benchmark results",
        "",
        f"Generated by `python benchmarks/run_all.py{' --quick' if quick else ''}` on {started} "
        f"({total_s / 60:.1f} min). Machine: {mach['cores']} logical cores ({mach['cpu'] or '?'}), kernel "
        f"{mach['kernel']}, cpuidle {mach['cpuidle']}, Python {mach['python']}; SCHED_FIFO granted: "
        f"{mach['sched_fifo']}; load average before {mach['load']}.",
        "",
        "Each figure with its anchor (timed in the same run) and the ratio to it; the verdict is the "
        "script's own target (`info`: no target). On a shared VM rerun before trusting a FAIL.",
        "",
        "| benchmark | figure | value | anchor | ratio | target |",
        "|-----------|--------|------:|--------|------:|--------|",
    ]
    cell = lambda s: str(s).replace("|", "\\|").replace("\n", " ")
    for r in results:
        for i, (fig, val, anchor, ratio, verdict) in enumerate(r.rows):
            v = verdict.replace("PASS", "**PASS**").replace("FAIL", "**FAIL**").replace("ERROR", "**ERROR**")
            out.append(f"| {cell(r.name) if i == 0 else ''} | {cell(fig)} | {cell(val)} | {cell(anchor)} | "
                       f"{cell(ratio)} | {cell(v)} |")
    out += ["", "Commands run (from the repository root):", ""]
    out += [f"- {r.name}: `python {' '.join(Path(a).name if a.startswith(tempfile.gettempdir()) else a for a in r.argv)}` "
            f"({r.seconds:.0f} s, exit {r.rc})" for r in results]
    return "\n".join(out) + "\n"


ALL = ("gain_law", "tick", "sim", "cascade", "platform_tick", "ni", "loop", "sweep")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true", help="shorter runs (loop 10 s instead of 30 s)")
    ap.add_argument("--only", nargs="+", choices=ALL, default=list(ALL), help="run only these")
    ap.add_argument("--out", default=str(HERE / "RESULTS.md"), help="the Markdown file (default benchmarks/RESULTS.md)")
    ap.add_argument("--logs", metavar="DIR", help="also keep each script's output and JSON in DIR")
    args = ap.parse_args(argv)

    mach = machine()
    print(f"machine: {mach['cores']} logical cores ({mach['cpu']}), kernel {mach['kernel']}, Python "
          f"{mach['python']}, cpuidle {mach['cpuidle']}, SCHED_FIFO granted: {mach['sched_fifo']}, "
          f"load {mach['load']}\n", flush=True)
    started = dt.datetime.now(dt.timezone.utc).strftime("%Y-%m-%d %H:%M UTC")
    t0 = time.monotonic()
    results: list[Result] = []
    with tempfile.TemporaryDirectory(prefix="run_all_") as tmp:
        work = Path(args.logs) if args.logs else Path(tmp)
        work.mkdir(parents=True, exist_ok=True)
        for what in args.only:
            if what == "gain_law":
                results.append(gain_law(args.quick))
            elif what == "tick":
                results.append(tick(args.quick, work))
            elif what == "sim":
                results.append(sim(args.quick))
            elif what == "cascade":
                results.append(cascade(args.quick, work))
            elif what == "platform_tick":
                results.append(platform_tick(args.quick, work))
            elif what == "ni":
                results.append(ni(args.quick))
            elif what == "loop":
                for rate in (1000, 2000):
                    for hog in (False, True):
                        results.append(loop(args.quick, work, rate, hog))
            elif what == "sweep":
                results.append(sweep(args.quick))
        if args.logs:
            for r in results:
                stem = re.sub(r"[^a-z0-9]+", "-", r.name.lower()).strip("-")
                (work / f"{stem}.out").write_text(r.out + ("\n--- stderr\n" + r.err if r.err else ""))
    text = markdown(results, mach, args.quick, started, time.monotonic() - t0)
    Path(args.out).write_text(text)
    print(text)
    print(f"written: {args.out}")
    bad = [v for r in results for *_, v in r.rows if "FAIL" in v or "ERROR" in v]
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())

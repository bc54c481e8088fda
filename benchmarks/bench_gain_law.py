"""Cost of one MPC step per chamber: the precomputed GainLaw, the QpLaw (DAQP warm), DAQP from scratch.

Run ``python benchmarks/bench_gain_law.py`` (add ``--check`` to exit 1 when a target is
missed). All cases run in the same process, interleaved batch by batch, so machine noise
hits them alike. Each batch times ``--batch`` consecutive steps with
``time.perf_counter_ns``; the table shows the median and p99 over batches of the mean
per-step time, including the loop and the CommandHorizon push.

Design: the paper's (Ts 0.05 s, Hp 16, Hu 3, q 1.5 per (kgf/cm^2)^2, alpha 2, rho 1),
model K = 2.22 (kgf/cm^2)/V, T = 0.7191 s, valve 0-10 V around u0 = 6.02 V.
Targets: held and stepped setpoints < 1 us, moving setpoint < 2 us; the constrained law
(``mpc.solver: qp``, rtctl.control.qplaw) p99 <= 20 us per step. The QP cases (g, q, w, s)
run the same closed loop on the first-order model, each step timed alone: the GainLaw as the
anchor, the QpLaw as the loop runs it (DAQP set up once, warm-started from the last active
set, its two C calls made directly: rtctl.control.daqpcall), the same through the daqp
binding's ``Model.update`` / ``Model.solve`` (what the direct calls save), and the QpLaw
with DAQP set up from scratch every step (``daqp.solve``); the setpoint moves across the top
of the QP's output band, so part of the steps have a limit active. These are warm steps;
benchmarks/bench_qp_run.py sets them beside the step's cost in a run.
"""

from __future__ import annotations

import argparse
import importlib.metadata
import gc
import math
import platform
import sys
import time

import numpy as np

from rtctl.control.mpc import PA_PER_KGF_CM2 as P
from rtctl.control.gainlaw import GainLaw
from rtctl.control.mpc import design_mpc, first_order_ss

import daqp

from rtctl.control.qplaw import QpLaw, QpSettings

TARGETS_US = {"a": 1.0, "b": 1.0, "c": 2.0}
QP_P99_MAX_US = 20.0         # issue 12: the QP step per chamber, p99
Y0, U0, U_MIN, U_MAX = 101325.0 + 4.4 * P, 6.02, 0.0, 10.0


def make_design():
    A, B, C = first_order_ss(2.22 * P, 0.7191)
    return design_mpc(A, B, C, Ts=0.05, Hp=16, Hu=3, q=1.5 / P**2, alpha=2.0, rho=1.0)


def setpoints(kind, n, Hp):
    """Setpoint sequences (Pa absolute), as plain float lists."""
    if kind == "a":
        return [Y0] * n
    if kind == "b":   # square wave, half period Hp: one step inside the window almost always
        return [Y0 + (0.5 * P if (k // Hp) % 2 else 0.0) for k in range(n)]
    return [Y0 + 0.3 * P * math.sin(2 * math.pi * 0.7 * 0.05 * k) for k in range(n)]


def law_case(design, kind, batch):
    """A closure running one batch of GainLaw steps with a moving plant-like measurement."""
    law = GainLaw(design, u0=U0, y0=Y0, u_min=U_MIN, u_max=U_MAX, H=1.0)
    n = 64 * design.Hp
    r = setpoints(kind, n + batch, design.Hp)
    y = [Y0 + 200.0 * math.sin(0.37 * k) for k in range(n + batch)]
    hz = law.new_horizon(r[0])
    state = [0]

    def run():
        k0 = state[0]
        push, step = hz.push, law.step
        for k in range(k0, k0 + batch):
            push(r[k])
            step(y[k], hz)
        state[0] = (k0 + batch) % n
    return run, law, hz


def empty_case(design, batch):
    """The same loop as :func:`law_case` without the law: its overhead."""
    n = 64 * design.Hp
    r, y, state = setpoints("a", n + batch, design.Hp), [Y0] * (n + batch), [0]

    def run():
        k0 = state[0]
        for k in range(k0, k0 + batch):
            r[k]
            y[k]
        state[0] = (k0 + batch) % n
    return run


class ScratchModel:
    """DAQP without a kept workspace: each solve sets the problem up from scratch
    (``daqp.solve``: the factorisation and a cold active set every step), on the arrays the
    QpLaw hands its own model. What the warm start and the setup-once save."""

    def __init__(self, law) -> None:
        m = law._model
        self.H, self.A, self.sense, self.it = law._Hq, law._A_qp, law._sense, int(m.settings["iter_limit"])
        self.settings = m.settings
        self.f = self.bu = self.bl = None

    def update(self, f=None, bupper=None, blower=None, sense=None) -> int:
        """As Model.update: 0, the data taken (kept for the next solve's setup)."""
        if f is not None:
            self.f, self.bu, self.bl = f, bupper, blower
        return 0

    def solve(self):
        return daqp.solve(self.H, self.f, self.A, self.bu, self.bl, self.sense, iter_limit=self.it)


def qp_cases(design, steps):
    """Closed-loop runs, one MPC step at a time, of the first-order model under three laws on
    the same trajectory: the GainLaw (anchor), the QpLaw (DAQP set up once, warm-started)
    and the QpLaw with DAQP set up from scratch each step. The setpoint moves (0.7 Hz,
    +/- 0.3 kgf/cm^2) across the top of the QP's output band (the work point + 0.2
    kgf/cm^2), so part of the steps have a limit active. Each step timed alone."""
    a, b = float(design.A[0, 0]), float(design.B[0, 0])
    band = QpSettings(y_min_pa=Y0 - 1.0 * P, y_max_pa=Y0 + 0.2 * P)
    laws = {"g": GainLaw(design, u0=U0, y0=Y0, u_min=U_MIN, u_max=U_MAX, H=1.0),
            "q": QpLaw(design, u0=U0, y0=Y0, u_min=U_MIN, u_max=U_MAX, H=1.0, qp=band),
            "w": QpLaw(design, u0=U0, y0=Y0, u_min=U_MIN, u_max=U_MAX, H=1.0, qp=band, daqp_direct=False),
            "s": QpLaw(design, u0=U0, y0=Y0, u_min=U_MIN, u_max=U_MAX, H=1.0, qp=band, daqp_direct=False)}
    laws["s"]._model = ScratchModel(laws["s"])
    r = setpoints("c", steps, design.Hp)
    out = {k: np.empty(steps) for k in laws}
    state = {k: {"y": Y0, "hz": law.new_horizon(r[0])} for k, law in laws.items()}
    for k in range(steps):
        for name, law in laws.items():
            st = state[name]
            hz, y = st["hz"], st["y"] + 150.0 * math.sin(0.37 * k)    # sensor noise, same for all
            hz.push(r[k])
            t0 = time.perf_counter_ns()
            u = law.step(y, hz)
            out[name][k] = (time.perf_counter_ns() - t0) / 1000.0
            st["y"] = Y0 + a * (st["y"] - Y0) + b * (u - U0)
    q = laws["q"]
    assert q.daqp_calls == "direct", q.daqp_calls_reason
    return out, {"constrained": q.constrained / max(1, q.steps),
                 "fallbacks": q.fallbacks + laws["w"].fallbacks + laws["s"].fallbacks}


def measure(cases, batches, rounds_per_group=50):
    """Interleave one batch of every case per round; return per-case arrays (us per step)."""
    out = {name: np.empty(batches) for name in cases}
    for fn, _ in cases.values():
        for _ in range(20):
            fn()                                   # warm-up (interpreter specialisation)
    gc.collect()
    gc.disable()
    try:
        for i in range(batches):
            for name, (fn, batch) in cases.items():
                t0 = time.perf_counter_ns()
                fn()
                out[name][i] = (time.perf_counter_ns() - t0) / batch / 1000.0
    finally:
        gc.enable()
    return out


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--check", action="store_true", help="exit 1 if a target is missed")
    ap.add_argument("--batches", type=int, default=2000, help="batches per case")
    ap.add_argument("--batch", type=int, default=100, help="MPC steps per batch")
    ap.add_argument("--qp-steps", type=int, default=20000, help="closed-loop MPC steps of the QP cases")
    args = ap.parse_args(argv)
    d, B = make_design(), args.batch
    cases = {"a": (law_case(d, "a", B)[0], B), "b": (law_case(d, "b", B)[0], B),
             "c": (law_case(d, "c", B)[0], B), "loop": (empty_case(d, B), B)}
    res = measure(cases, args.batches)
    gc.collect()
    gc.disable()
    try:
        qp_cases(d, 500)                                   # warm-up
        qp, qinfo = qp_cases(d, args.qp_steps)
    finally:
        gc.enable()
    labels = {"a": "(a) GainLaw, held setpoint", "b": "(b) GainLaw, step in horizon",
              "c": "(c) GainLaw, moving setpoint", "loop": "    empty loop (overhead)",
              "g": "(g) GainLaw, closed loop", "q": "(q) QpLaw, DAQP warm", "w": "(w) QpLaw, warm, binding's calls",
              "s": "(s) QpLaw, DAQP from scratch"}
    print(f"python {platform.python_version()}, {platform.machine()}, numpy {np.__version__}, "
          f"daqp {importlib.metadata.version('daqp')}; {args.batches} batches x {B} steps (a-c: per-step "
          f"mean of each batch); g, q, w, s: {args.qp_steps} closed-loop steps each timed alone; gc disabled while timing")
    print(f"{'case':32s} {'median us':>10s} {'p99 us':>9s} {'spread':>7s} {'target':>8s}")
    failures, noisy = [], False
    med = {k: float(np.median(v)) for k, v in (res | qp).items()}
    for name in ["a", "b", "c", "loop", "g", "q", "w", "s"]:
        v = res[name] if name in res else qp[name]
        groups = np.median(v[: len(v) // 10 * 10].reshape(10, -1), axis=1)
        spread = (groups.max() - groups.min()) / med[name]
        p99 = float(np.percentile(v, 99))
        if name in res:
            noisy |= spread > 0.15 or p99 > 3 * med[name]
        tgt = TARGETS_US.get(name)
        ok = "" if tgt is None else ("< %.1f ok" % tgt if med[name] < tgt else "MISSED")
        if tgt is not None and med[name] >= tgt:
            failures.append(f"{labels[name].strip()}: {med[name]:.2f} us >= {tgt} us")
        if name == "q":
            ok = f"p99<={QP_P99_MAX_US:g} " + ("ok" if p99 <= QP_P99_MAX_US else "MISSED")
            if p99 > QP_P99_MAX_US:
                failures.append(f"QpLaw step p99 {p99:.1f} us > {QP_P99_MAX_US:g} us")
        print(f"{labels[name]:32s} {med[name]:10.3f} {p99:9.3f} {spread:7.1%} {ok:>8s}")
    print(f"QP: a limit active in {qinfo['constrained']:.0%} of the steps, {qinfo['fallbacks']} fallbacks; "
          f"ratios (p50): warm QP / gain law (g) {med['q'] / med['g']:.1f}x, binding's calls / direct "
          f"{med['w'] / med['q']:.2f}x, from scratch / warm {med['s'] / med['q']:.2f}x")
    print("machine: " + ("NOISY (batch-median spread > 15 % or p99 > 3x median); rerun "
                         "on a quiet machine before trusting targets" if noisy else "quiet"))
    for msg in failures:
        print("MISSED: " + msg)
    return 1 if (args.check and failures) else 0


if __name__ == "__main__":
    sys.exit(main())

"""Cost of one MPC step per chamber: the precomputed GainLaw against a warm-started DAQP QP.

Run ``python benchmarks/bench_gain_law.py`` (add ``--check`` to exit 1 when a target is
missed). All cases run in the same process, interleaved batch by batch, so machine noise
hits them alike. Each batch times ``--batch`` consecutive steps with
``time.perf_counter_ns``; the table shows the median and p99 over batches of the mean
per-step time, including the loop and the CommandHorizon push.

Design: the paper's (Ts 0.05 s, Hp 16, Hu 3, q 1.5 per (kgf/cm^2)^2, alpha 2, rho 1),
model K = 2.22 (kgf/cm^2)/V, T = 0.7191 s, valve 0-10 V around u0 = 6.02 V.
Targets: held and stepped setpoints < 1 us, moving setpoint < 2 us, DAQP >= 6x the
moving-setpoint law.
"""

from __future__ import annotations

import argparse
import gc
import math
import platform
import sys
import time

import numpy as np

from rtctl.control.mpc import PA_PER_KGF_CM2 as P
from rtctl.control.gainlaw import GainLaw
from rtctl.control.mpc import design_mpc, first_order_ss

try:
    import daqp
except ImportError as exc:  # optional: pip install -e '.[bench]'
    daqp, DAQP_ERROR = None, exc

TARGETS_US = {"a": 1.0, "b": 1.0, "c": 2.0}
DAQP_MIN_RATIO = 6.0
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


def daqp_case(design, batch, solve_only=False):
    """The same problem as a QP per step, warm-started DAQP (daqp.Model keeps the active set).

    min 1/2 dU' (Theta'Q Theta + R) dU - (Theta'Q (Gamma - Y_f'))' dU,
    u_min - u0 <= u(k-1) + cumsum(dU) <= u_max - u0.
    """
    d, Hp = design, design.Hp
    TQ = d.Theta.T @ d.Q
    Hqp = np.ascontiguousarray(TQ @ d.Theta + d.R)
    L = np.tril(np.ones((d.Hu, d.Hu)))
    law_ref = GainLaw(d, u0=U0, y0=Y0, u_min=U_MIN, u_max=U_MAX, H=1.0)
    n = 64 * Hp
    r = setpoints("c", n + batch, Hp)
    y = [Y0 + 200.0 * math.sin(0.37 * k) for k in range(n + batch)]
    hz = law_ref.new_horizon(r[0])
    a, b, c = float(d.A[0, 0]), float(d.B[0, 0]), float(d.C[0, 0])
    Psi, Ups, ones = d.Psi[:, 0].copy(), d.Upsilon[:, 0].copy(), np.ones(Hp)
    gam, f = np.empty(Hp), np.empty(d.Hu)
    lo, hi = np.full(d.Hu, U_MIN - U0), np.full(d.Hu, U_MAX - U0)
    model = daqp.Model()
    model.setup(Hqp, np.zeros(d.Hu), L, hi.copy(), lo.copy())
    st = {"k": 0, "x": 0.0, "u": 0.0}

    def run():
        k0, xm, up = st["k"], st["x"], st["u"]
        for k in range(k0, k0 + batch):
            hz.push(r[k])
            if not solve_only:
                gam[:] = hz.values
                e = (y[k] - Y0) - c * xm
                f[:] = TQ @ (Psi * xm + Ups * up + e * ones - (gam - Y0))   # -Theta'Q(...)
            model.update(f=f, bupper=hi - up, blower=lo - up)
            dU = model.solve()[0]
            if not solve_only:
                up = up + dU[0]
                xm = a * xm + b * up
        st.update(k=(k0 + batch) % n, x=xm, u=up)
    return run, st, (y, r, law_ref, hz)


def check_same_problem(design):
    """DAQP's first move equals the law's while no limit is active (sanity of the QP)."""
    run, st, (y, r, law, hz) = daqp_case(design, 1)
    hz2 = law.new_horizon(r[0])
    worst = 0.0
    for _ in range(200):
        k = st["k"]
        hz2.push(r[k])
        u_law = law.step(y[k], hz2)
        run()
        worst = max(worst, abs((st["u"] + U0) - u_law))
    return worst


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
    args = ap.parse_args(argv)
    d, B = make_design(), args.batch
    cases = {"a": (law_case(d, "a", B)[0], B), "b": (law_case(d, "b", B)[0], B),
             "c": (law_case(d, "c", B)[0], B), "loop": (empty_case(d, B), B)}
    if daqp is not None:
        cases["d"] = (daqp_case(d, B)[0], B)
        cases["d_solve"] = (daqp_case(d, B, solve_only=True)[0], B)
        worst = check_same_problem(d)
    res = measure(cases, args.batches)
    labels = {"a": "(a) GainLaw, held setpoint", "b": "(b) GainLaw, step in horizon",
              "c": "(c) GainLaw, moving setpoint", "d": "(d) DAQP warm QP, full step",
              "d_solve": "    DAQP update+solve only", "loop": "    empty loop (overhead)"}
    print(f"python {platform.python_version()}, {platform.machine()}, numpy {np.__version__}, "
          f"daqp {'absent' if daqp is None else 'present'}; {args.batches} batches x {B} "
          f"steps, gc disabled while timing")
    print(f"{'case':32s} {'median us':>10s} {'p99 us':>9s} {'spread':>7s} {'target':>8s}")
    failures, noisy = [], False
    med = {k: float(np.median(v)) for k, v in res.items()}
    for name in ["a", "b", "c", "d", "d_solve", "loop"]:
        if name not in res:
            continue
        v = res[name]
        groups = np.median(v[: len(v) // 10 * 10].reshape(10, -1), axis=1)
        spread = (groups.max() - groups.min()) / med[name]
        noisy |= spread > 0.15 or np.percentile(v, 99) > 3 * med[name]
        tgt = TARGETS_US.get(name)
        ok = "" if tgt is None else ("< %.1f ok" % tgt if med[name] < tgt else "MISSED")
        if tgt is not None and med[name] >= tgt:
            failures.append(f"{labels[name].strip()}: {med[name]:.2f} us >= {tgt} us")
        print(f"{labels[name]:32s} {med[name]:10.3f} {np.percentile(v, 99):9.3f} "
              f"{spread:7.1%} {ok:>8s}")
    if daqp is None:
        print(f"(d) skipped: daqp is not importable ({DAQP_ERROR}); pip install daqp")
    else:
        print("ratios DAQP/law (full step): " + ", ".join(
            f"/{k} {med['d'] / med[k]:.1f}x" for k in "abc")
            + f"; solve-only/{'c'} {med['d_solve'] / med['c']:.1f}x")
        print(f"same problem: |u_DAQP - u_law| <= {worst:.1e} V over 200 unconstrained steps")
        if med["d"] / med["c"] < DAQP_MIN_RATIO:
            failures.append(f"DAQP only {med['d'] / med['c']:.1f}x the law (c), "
                            f"target >= {DAQP_MIN_RATIO}x")
    print("machine: " + ("NOISY (batch-median spread > 15 % or p99 > 3x median); rerun "
                         "on a quiet machine before trusting targets" if noisy else "quiet"))
    for msg in failures:
        print("MISSED: " + msg)
    return 1 if (args.check and failures) else 0


if __name__ == "__main__":
    sys.exit(main())

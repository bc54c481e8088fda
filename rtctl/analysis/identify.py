"""``rtctl identify RUN``: K, T and dead time of each chamber from a recorded open-loop step.

For each valve-command step found in the run (an open-loop experiment such as
``config/experiments/identify_step.yaml``), the chamber's pressure after the step is fitted
(``scipy.optimize.curve_fit``) with the step response of the paper's model, Eq. 17-18 with
an input dead time L::

    p(t) = p_b + K du (1 - exp(-(t - t_s - L) / T))   for t >= t_s + L,   p_b before

where p_b is the pressure held before the step. The steps of one chamber are averaged
(the chamber is asymmetric: report both, use the mean about the work point) and the model
block printed, ready to paste into the rig config; the dead time is rounded to a whole
number of MPC periods, as the config requires.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
from scipy.optimize import curve_fit

from rtctl.errors import ConfigError
from rtctl.analysis.report import _no_rows, blocks_of, open_run
from rtctl.runtime.record import controlled
from rtctl.runtime.runfolder import RunFolder

__all__ = ["find_steps", "fit_step", "identify", "identify_main", "MAX_FIT_S"]

KGF_CM2 = 98066.5


def find_steps(u: np.ndarray, min_step_v: float = 0.005) -> list[int]:
    """Indices where the command jumps by more than ``min_step_v``."""
    return [int(i) + 1 for i in np.nonzero(np.abs(np.diff(u)) > min_step_v)[0]]


def _response(t, K, T, L, *, du, p_b):
    tau = np.maximum(t - L, 0.0)
    return p_b + K * du * (1.0 - np.exp(-tau / T))


def fit_step(t: np.ndarray, p: np.ndarray, du: float, p_b: float) -> dict:
    """Fit K (Pa/V), T (s) and L (s) to one step response; ``t`` from the step's instant."""
    span = float(t[-1])
    p_end = float(np.mean(p[t >= 0.9 * span]))
    K0 = (p_end - p_b) / du
    reached = np.nonzero(np.abs(p - p_b) >= 0.632 * abs(p_end - p_b))[0]
    T0 = float(t[reached[0]]) if len(reached) else span / 3
    f = lambda tt, K, T, L: _response(tt, K, T, L, du=du, p_b=p_b)
    (K, T, L), cov = curve_fit(f, t, p, p0=[K0, max(T0, 1e-3), 0.0],
                               bounds=([-np.inf, 1e-4, 0.0], [np.inf, 100.0, span / 2]))
    resid = p - f(t, K, T, L)
    return {"K_pa_per_v": float(K), "T_s": float(T), "dead_time_s": float(L), "du_v": float(du),
            "rms_residual_pa": float(np.sqrt(np.mean(resid ** 2))), "settled": bool(span >= 4 * T)}


#: the longest part of a step that is fitted (s): a first-order chamber has settled long before
#: (T is under a second), and a step held for hours (an ``end: hold``) is read in a bounded piece
MAX_FIT_S = 60.0


def _steps(folder: RunFolder, names: list[str], min_step_v: float = 0.005):
    """One pass over the run's blocks: per chamber its valve-command steps among the
    controlled rows (:func:`find_steps` of the controlled command, as one array) as
    (run row, time, command before, command after), and the smallest time step."""
    cols = {"t_s", "state"} | {f"{n}.command_v" for n in names}
    steps = {n: [] for n in names}
    prev = {n: None for n in names}
    row, t_prev, min_dt = 0, None, math.inf
    for b in blocks_of(folder, cols.__contains__):
        t = b["t_s"]
        if len(t) > 1 or t_prev is not None:
            d = np.diff(t) if t_prev is None else np.diff(t, prepend=t_prev)
            min_dt = min(min_dt, float(d.min())) if len(d) else min_dt
        t_prev = float(t[-1]) if len(t) else t_prev
        at = np.nonzero(controlled(b["state"]))[0]
        for n in names:
            u = b[f"{n}.command_v"][at]
            if not len(u):
                continue
            full = u if prev[n] is None else np.concatenate([[prev[n]], u])
            off = 0 if prev[n] is None else 1
            for i in find_steps(full, min_step_v):
                j = i - off                                   # the step's row among this block's kept rows
                steps[n].append((row + int(at[j]), float(t[at[j]]), float(full[i - 1]), float(full[i])))
            prev[n] = float(u[-1])
        row += len(t)
    return steps, min_dt


def identify(run: str | Path | RunFolder) -> dict:
    """Every chamber's fitted model from a run folder (see the module docstring), its rows
    read in blocks: one pass finds the steps, then each step's rows (0.2 s before it to the
    next step, at most :data:`MAX_FIT_S` after it) are read and fitted on their own."""
    folder = open_run(run)
    run = folder.path
    summary = folder.summary
    period = folder.rig.get("mpc", {}).get("period_s")
    if not summary.get("open_loop", False):
        raise ConfigError(run, "", "not an open-loop run: the controller moved the valves, so the steps are not "
                                   "the plant's; record one with an experiment that gives `commands:` (e.g. "
                                   "config/experiments/identify_step.yaml)")
    if not folder.rows or "t_s" not in folder.columns:
        raise _no_rows(folder)
    names = [k[: -len(".command_v")] for k in folder.columns if k.endswith(".command_v")]
    steps, min_dt = _steps(folder, names)
    back = int(math.ceil(0.2 / min_dt)) + 1 if math.isfinite(min_dt) and min_dt > 0 else folder.rows
    out = {"run": str(run), "mpc_period_s": period, "chambers": {}}
    for n in names:
        if not steps[n]:
            raise ConfigError(run, "", f"chamber {n}: no valve-command step in the run; record an open-loop step "
                                       "(e.g. config/experiments/identify_step.yaml) and identify that")
        fits = []
        for j, (r, t_s, u_before, u_after) in enumerate(steps[n]):
            nxt = steps[n][j + 1] if j + 1 < len(steps[n]) else (folder.rows, math.inf)
            r_end, t_end = nxt[0], nxt[1]
            t_end = min(t_end, t_s + MAX_FIT_S)
            r_end = min(r_end, r + int(math.ceil(MAX_FIT_S / min_dt)) + 1) if back < folder.rows else r_end
            d = folder.rows_between(max(0, r - back), r_end, {"t_s", "state", f"{n}.pressure_pa"}.__contains__)
            ctl = controlled(d["state"])
            tt, p = d["t_s"][ctl], d[f"{n}.pressure_pa"][ctl]
            pre = (tt >= t_s - 0.2) & (tt < t_s)
            after = (tt >= t_s) & (tt < t_end)
            if pre.sum() < 5 or after.sum() < 50:
                continue
            p_b = float(np.mean(p[pre]))
            fit = fit_step(tt[after] - t_s, p[after], u_after - u_before, p_b)
            fit.update(t_step_s=t_s, u_before_v=u_before, p_before_pa=p_b)
            fits.append(fit)
        if not fits:
            raise ConfigError(run, "", f"chamber {n}: the steps are too short to fit (need 0.2 s before, 50 ticks after)")
        K = float(np.mean([f["K_pa_per_v"] for f in fits]))
        T = float(np.mean([f["T_s"] for f in fits]))
        L = float(np.mean([f["dead_time_s"] for f in fits]))
        d = round(L / period) * period if period else 0.0
        out["chambers"][n] = {"steps": fits, "K_pa_per_v": K, "K_kgf_cm2_per_v": K / KGF_CM2, "T_s": T,
                              "dead_time_s": L, "dead_time_config_s": d, "u0_v": fits[0]["u_before_v"]}
    return out


def model_block(result: dict) -> str:
    """The rig config lines to paste: one ``model:`` per chamber."""
    lines = ["# identified by rtctl identify " + result["run"]]
    for n, c in result["chambers"].items():
        lines.append(f"  {n}:")
        lines.append(f"    model: {{source: first_order, K_kgf_cm2_per_v: {c['K_kgf_cm2_per_v']:.4f}, "
                     f"T_s: {c['T_s']:.4f}, u0_v: {c['u0_v']:.4f}, dead_time_s: {c['dead_time_config_s']:g}}}")
    return "\n".join(lines)


def identify_main(run: str, as_json: bool) -> int:
    result = identify(run)
    if as_json:
        print(json.dumps(result, indent=2))
        return 0
    print(f"{'chamber':<10} {'step':>8} {'du V':>7} {'K kgf/cm2/V':>12} {'T s':>8} {'L ms':>7} {'rms Pa':>8}")
    for n, c in result["chambers"].items():
        for f in c["steps"]:
            flag = "" if f["settled"] else "  (not settled: step too short)"
            print(f"{n:<10} {f['t_step_s']:>7.2f}s {f['du_v']:>+7.3f} {f['K_pa_per_v'] / KGF_CM2:>12.4f} "
                  f"{f['T_s']:>8.4f} {f['dead_time_s'] * 1e3:>7.1f} {f['rms_residual_pa']:>8.0f}{flag}")
        print(f"{n:<10} {'mean':>8} {'':>7} {c['K_kgf_cm2_per_v']:>12.4f} {c['T_s']:>8.4f} "
              f"{c['dead_time_s'] * 1e3:>7.1f}")
    print()
    print("Paste under chambers: in the rig config:")
    print(model_block(result))
    if any(not math.isclose(c["dead_time_s"], c["dead_time_config_s"], abs_tol=1e-9)
           for c in result["chambers"].values()):
        print(f"(dead time rounded to whole MPC periods of {result['mpc_period_s']} s)")
    return 0

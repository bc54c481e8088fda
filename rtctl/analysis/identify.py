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
from rtctl.analysis.report import load_run
from rtctl.runtime.record import controlled

__all__ = ["find_steps", "fit_step", "identify", "identify_main"]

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


def identify(run: str | Path) -> dict:
    """Every chamber's fitted model from a run folder (see the module docstring)."""
    run = Path(run)
    summary, data = load_run(run)
    resolved = {}
    if (run / "resolved.json").is_file():
        resolved = json.loads((run / "resolved.json").read_text())
    period = resolved.get("rig", {}).get("mpc", {}).get("period_s")
    if not summary.get("open_loop", False):
        raise ConfigError(run, "", "not an open-loop run: the controller moved the valves, so the steps are not "
                                   "the plant's; record one with an experiment that gives `commands:` (e.g. "
                                   "config/experiments/identify_step.yaml)")
    t = data["t_s"]
    in_control = controlled(data["state"])
    names = [k[: -len(".command_v")] for k in data if k.endswith(".command_v")]
    out = {"run": str(run), "mpc_period_s": period, "chambers": {}}
    for n in names:
        u, p = data[f"{n}.command_v"][in_control], data[f"{n}.pressure_pa"][in_control]
        tt = t[in_control]
        steps = find_steps(u)
        if not steps:
            raise ConfigError(run, "", f"chamber {n}: no valve-command step in the run; record an open-loop step "
                                       "(e.g. config/experiments/identify_step.yaml) and identify that")
        fits = []
        for j, i in enumerate(steps):
            end = steps[j + 1] if j + 1 < len(steps) else len(tt)
            pre = (tt >= tt[i] - 0.2) & (tt < tt[i])
            if pre.sum() < 5 or end - i < 50:
                continue
            p_b = float(np.mean(p[pre]))
            fit = fit_step(tt[i:end] - tt[i], p[i:end], float(u[i] - u[i - 1]), p_b)
            fit.update(t_step_s=float(tt[i]), u_before_v=float(u[i - 1]), p_before_pa=p_b)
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

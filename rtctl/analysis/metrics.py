"""Tracking metrics of a recorded run, per chamber and per setpoint segment (SI units).

Overshoot and settling are read from the pressure averaged over ``smooth_s`` (25 ms by
default), so sensor noise and 12-bit quantisation do not pass for overshoot; the settling
band is 2 % of the step or the measurement's noise floor, whichever is wider; the error
figures (steady-state, RMS, IAE) use the raw samples.

The MPC sees the setpoint ``Hp Ts`` ahead (Eq. 37) and starts moving before a step, so the
last ``preview_s`` of a segment that another follows belongs to the next step: overshoot,
settling and steady-state error are read before it.
"""

from __future__ import annotations

import math

import numpy as np

__all__ = ["segment_metrics", "chamber_metrics", "chamber_figures", "cascade_bounds", "run_metrics"]

SETTLE_BAND = 0.02  # 2 % of the step


def _smooth(x: np.ndarray, n: int) -> np.ndarray:
    if n <= 1 or len(x) < n:
        return x
    kernel = np.ones(n) / n
    pad = np.concatenate([np.full(n // 2, x[0]), x, np.full(n - 1 - n // 2, x[-1])])
    return np.convolve(pad, kernel, mode="valid")


def segment_metrics(t: np.ndarray, sp: np.ndarray, p: np.ndarray, t0: float, t1: float, kind: str,
                    start_pa: float, *, smooth_s: float = 0.025, preview_s: float = 0.0) -> dict:
    """Metrics of one segment [t0, t1): overshoot and settling for steps, errors for all.

    ``preview_s``: the tail that anticipates the next segment (excluded from overshoot,
    settling and steady-state error).
    """
    i0, i1 = np.searchsorted(t, (t0, t1))                 # t ascends: the segment's rows, in O(log n)
    t, sp, p = t[i0:i1], sp[i0:i1], p[i0:i1]                # (a run of hours has thousands of segments)
    m = np.isfinite(p)
    out = {"kind": kind, "t0_s": float(t0), "t1_s": float(t1), "overshoot_pct": None, "settling_time_s": None,
           "steady_state_error_pa": None, "rms_error_pa": None, "iae_pa_s": None}
    if m.sum() < 2:
        return out
    ts, sps, ps = t[m], sp[m], p[m]
    e = sps - ps
    dt = float(np.median(np.diff(ts)))
    out["rms_error_pa"] = float(np.sqrt(np.mean(e ** 2)))
    out["iae_pa_s"] = float(np.sum(np.abs(e)) * dt)
    own = ts < max(t1 - preview_s, t0 + 0.5 * (t1 - t0))   # before the next step's preview
    ts, sps, ps, e = ts[own], sps[own], ps[own], e[own]
    tail = ts >= ts[0] + 0.8 * (ts[-1] - ts[0])
    out["steady_state_error_pa"] = float(np.mean(e[tail]))
    step = float(sps[-1] - start_pa)
    if kind in ("step", "ramp") and abs(step) > 0:
        ps_s = _smooth(ps, max(1, int(round(smooth_s / dt))))
        target = float(sps[-1])
        excess = (ps_s - target) * math.copysign(1.0, step)
        out["overshoot_pct"] = float(max(0.0, excess.max()) / abs(step) * 100.0)
        # The 2 % band, widened to the measurement's own floor (3 sigma of the smoothed
        # pressure about its mean over the settled tail): a 0.2 kgf/cm2 step's band is
        # 392 Pa, less than one or two LSBs of a 12-bit card over 1 MPa.
        floor = 3.0 * float(np.std(ps_s[tail])) if tail.sum() > 2 else 0.0
        outside = np.abs(ps_s - target) > max(SETTLE_BAND * abs(step), floor)
        if not outside[-1]:
            last = np.nonzero(outside)[0]
            out["settling_time_s"] = float(ts[last[-1] + 1] - t0) if len(last) else 0.0
    return out


def chamber_metrics(t: np.ndarray, sp: np.ndarray, p: np.ndarray, bounds: list[tuple[float, float, str, float]],
                    end_s: float | None = None, preview_s: float = 0.0) -> dict:
    """Whole-run figures of one chamber plus its per-segment ones.

    ``bounds`` are (start s, end s, kind, start value Pa) of the profile's segments; the
    run's own end cuts the last one short. Whole-run overshoot and settling are the worst
    over the steps; the steady-state error is the last segment's.
    """
    segs = []
    if len(t) > 1 and not np.all(np.diff(t) >= 0):          # segment_metrics slices by time
        order = np.argsort(t, kind="stable")
        t, sp, p = t[order], sp[order], p[order]
    end_s = float(t[-1]) if end_s is None and len(t) else end_s
    for j, (t0, t1, kind, start) in enumerate(bounds):
        if end_s is not None and t0 >= end_s:
            break
        last = j == len(bounds) - 1 or (end_s is not None and t1 >= end_s)
        segs.append(segment_metrics(t, sp, p, t0, min(t1, end_s if end_s is not None else t1), kind, start,
                                    preview_s=0.0 if last else preview_s))
    finite = np.isfinite(p)
    e = (sp - p)[finite]
    dt = float(np.median(np.diff(t))) if len(t) > 1 else 0.0
    return chamber_figures(segs, float(np.sqrt(np.mean(e ** 2))) if len(e) else None,
                           float(np.sum(np.abs(e)) * dt) if len(e) else None,
                           float(np.max(p[finite])) if finite.any() else None)


def chamber_figures(segs: list[dict], rms_error_pa: float | None, iae_pa_s: float | None,
                    peak_pa: float | None) -> dict:
    """A chamber's whole-run figures from its segments' and the whole run's errors: overshoot
    and settling the worst over the steps, the steady-state error the last segment's."""
    def worst(key):
        vals = [s[key] for s in segs if s[key] is not None]
        return max(vals) if vals else None

    last = next((s for s in reversed(segs) if s["steady_state_error_pa"] is not None), None)
    return {
        "overshoot_pct": worst("overshoot_pct"),
        "settling_time_s": worst("settling_time_s"),
        "steady_state_error_pa": last["steady_state_error_pa"] if last else None,
        "rms_error_pa": rms_error_pa,
        "iae_pa_s": iae_pa_s,
        "peak_pa": peak_pa,    # the highest pressure, Pa abs
        "segments": segs,
    }


def cascade_bounds(sp0: float) -> list[tuple[float, float, str, float]]:
    """The one segment of a chamber whose setpoints come from the outer loop (the cascade),
    starting from its first setpoint ``sp0``: its tracking errors over the whole run."""
    return [(0.0, math.inf, "cascade", sp0)]


def run_metrics(data: dict, bounds: dict[str, list | None], preview_s: dict[str, float]) -> dict:
    """summary.json's ``chambers`` from a run's channels as read back: per chamber,
    :func:`chamber_metrics` of the rows where the controller had the rig. ``bounds[name]``:
    its profile's segments, or None (the cascade: :func:`cascade_bounds`); ``preview_s[name]``
    its preview. {} with fewer than two such rows (or no chamber)."""
    from rtctl.runtime.record import controlled

    running = controlled(data["state"]) if data and "state" in data else None
    if running is None or running.sum() <= 1:
        return {}
    t = data["t_s"][running]
    out = {}
    for n, b in bounds.items():
        sp = data[f"{n}.setpoint_pa"][running]
        out[n] = chamber_metrics(t, sp, data[f"{n}.pressure_pa"][running], b or cascade_bounds(float(sp[0])),
                                 preview_s=preview_s[n])
    return out

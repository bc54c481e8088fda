"""rtctl.analysis.metrics on a synthetic record: per-segment figures of a run of many setpoint
segments (the 1-hour soak has 1,253), each read from its own rows only."""

import numpy as np
import pytest

from rtctl.analysis.metrics import chamber_metrics

DT = 0.001


def staircase(n_seg: int, seg_s: float = 0.5, tau: float = 0.05, seed: int = 3):
    """Setpoint steps of alternating sign every ``seg_s``; the pressure a first-order lag of
    it with a little noise. Returns t, setpoint, pressure, the profile's bounds."""
    rng = np.random.default_rng(seed)
    t = np.arange(int(n_seg * seg_s / DT)) * DT
    levels = 5.0e5 + 2.0e4 * (np.arange(n_seg) % 2)
    sp = levels[np.minimum((t / seg_s).astype(int), n_seg - 1)]
    p = np.empty_like(sp)
    a = np.exp(-DT / tau)
    x = sp[0]
    for i, r in enumerate(sp):
        x = a * x + (1 - a) * r
        p[i] = x
    p += rng.normal(0.0, 20.0, p.size)
    bounds = [(j * seg_s, (j + 1) * seg_s, "hold" if j == 0 else "step", float(levels[j - 1] if j else levels[0]))
              for j in range(n_seg)]
    return t, sp, p, bounds


def test_each_segment_is_read_from_its_own_rows():
    t, sp, p, bounds = staircase(200)
    m = chamber_metrics(t, sp, p, bounds)
    assert len(m["segments"]) == 200
    for (t0, t1, _, _), seg in zip(bounds, m["segments"]):
        assert seg["t0_s"] == t0 and seg["t1_s"] == min(t1, t[-1])     # the run's end cuts the last one
        own = (t >= seg["t0_s"]) & (t < seg["t1_s"])
        assert seg["rms_error_pa"] == pytest.approx(float(np.sqrt(np.mean((sp[own] - p[own]) ** 2))), rel=1e-12)
    steps = [s for s in m["segments"] if s["kind"] == "step"]
    # a first-order lag does not overshoot (noise only: well under 1 %) and settles in ~4 tau
    assert max(s["overshoot_pct"] for s in steps) < 1.0
    assert all(0.1 < s["settling_time_s"] < 0.35 for s in steps)


def test_rows_out_of_time_order_give_the_same_figures():
    t, sp, p, bounds = staircase(20)
    order = np.random.default_rng(0).permutation(t.size)
    a, b = chamber_metrics(t, sp, p, bounds), chamber_metrics(t[order], sp[order], p[order], bounds)
    assert a["segments"] == b["segments"] and a["rms_error_pa"] == pytest.approx(b["rms_error_pa"])

"""A strut held (platform.on_strut_fault: hold) in the platform's modal outer loop
(rtctl.control.platform_loops): the modes its skyhook acts on after the hold, the same as the
prediction's (rtctl.platform.predict), and the modal tick's allocation.

The outer loop is built as rtctl run builds it (platform_outer_loop on config/platform.yaml's
platform and chamber plans) and driven with a PlatformSample's fields; no sim is needed for
the matrices it holds, which are the oracle: the wrench per payload velocity
``D = J^T G J^+_est J`` in the held modes' coordinates.
"""

from __future__ import annotations

import math
import sys
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent))
from platform_harness import PlatformSampleLike, gains, platform  # noqa: E402

from rtctl.control.platform_loops import held_modes, platform_outer_loop  # noqa: E402
from rtctl.platform.predict import platform_cascade_params  # noqa: E402

ZETAS = (0.1, 0.15, 0.2, 0.25, 0.3, 0.35)


def modal_loop(pf_cfg=None, **kw):
    """config/platform.yaml's modal outer loop as rtctl run builds it, started at rest."""
    cfg, pf, plans = pf_cfg or platform()
    margin = 0.3 * 98066.5
    exp = SimpleNamespace(rig=cfg, isolation=gains("modal", **kw),
                          setpoint_range_pa=(cfg.limits.min_pressure + margin, cfg.limits.max_pressure - margin))
    outer = platform_outer_loop(exp, plans, pf)
    sample = PlatformSampleLike(len(pf.names), len(cfg.chambers))
    outer.start(sample)
    return outer, sample


def loop_damping(outer) -> np.ndarray:
    """The modal loop's wrench per payload velocity (6x6): W = J^T tau, tau = G X'_hat,
    X'_hat = J^+_est v, v = J X' (ideal geophones)."""
    J = outer.J
    return J.T @ outer._G @ outer._Jp @ J


@pytest.mark.parametrize("kind, vented", [("tracking", True), ("sensor_invalid", False)])
def test_a_held_struts_modal_loop_damps_each_mode_it_leaves_by_its_ratio(kind, vented):
    """With s3 held the modal skyhook acts on the modes the held strut leaves: for a valve
    fault (tracking: its chamber drains, the strut out wholly) the platform without s3's
    tangent modes (0.42 .. 2.70 Hz), for a lost sensor (its valves obey u0, a sealed spring
    carrying its load) the eight struts' tangent modes; in those modes' coordinates the loop's
    damping matrix is diagonal, -2 zeta_j w_j on mode j (1e-9 of the diagonal), with a
    different ratio on each mode. The prediction (platform_cascade_params(held={'s3': kind}))
    takes the same modes."""
    cfg, pf, _ = platform()
    outer, _ = modal_loop(mode_damping=ZETAS)
    assert outer.hold_strut(2, "strut s3 held", kind) is None
    m = held_modes(pf, 2, kind)
    want = pf.failed[2].tangent_modes if vented else pf.tangent_modes
    assert np.array_equal(m.frequency_hz, want.frequency_hz)
    if vented:
        assert m.frequency_hz[0] == pytest.approx(0.421, abs=1e-3)
    w = 2.0 * math.pi * m.frequency_hz
    modal = m.shapes.T @ loop_damping(outer) @ m.shapes
    expected = -np.diag(2.0 * np.array(ZETAS) * w)
    scale = np.max(np.abs(expected))
    assert np.max(np.abs(modal - expected)) < 1e-9 * scale, np.round(modal / np.diag(expected)[:, None], 3)
    assert np.max(np.abs(outer._G[2])) < 1e-9 * np.max(np.abs(outer._G))      # nothing asked of s3

    spec = SimpleNamespace(isolation=SimpleNamespace(mode="modal", modes=[{"damping_ratio": z} for z in ZETAS]))
    exp = SimpleNamespace(open_loop=False, isolation=gains("modal", mode_damping=ZETAS), spec=spec)
    params = platform_cascade_params(cfg, exp, pf, plans=platform()[2], held={"s3": kind})
    assert np.array_equal(params["platform"]["modes"]["frequency_hz"], m.frequency_hz.tolist())
    assert np.array_equal(params["platform"]["modes"]["shapes"], m.shapes.tolist())


def test_the_modal_tick_allocates_nothing_that_lasts_beyond_a_few_floats():
    """The modal tick (PlatformIsolation.update: the estimate, the residual test, the skyhook,
    the eight struts' split and feed-forward) writes into preallocated float lists element by
    element: after 300 ticks of warm-up, on each of 400 ticks with fresh readings (a
    payload moving within every strut's range, so the null-space balancing does not run;
    the geophones a rigid payload's, so the residual test runs), the most memory the update
    holds at once beyond what it started with (tracemalloc's peak) is under 256 bytes (a
    handful of float objects: the residual test's numpy max held ~1 kB, the lists per tick,
    the per-strut tuples and the generator of the force norm ~500 bytes more on their own),
    and the setpoints are all set."""
    import tracemalloc

    outer, s = modal_loop()
    _, pf, _ = platform()
    t = np.arange(400) * 1e-3
    xd = np.array([0.004, 0.003, 0.002, 0.01, 0.008, 0.006])[:, None] * np.sin(2 * np.pi * 1.3 * t + np.arange(6)[:, None])
    V = (pf.J @ xd).T.tolist()                                 # a rigid payload's geophones: the residual test runs
    S = (0.002 * np.sin(2 * np.pi * 0.9 * t)[:, None] * np.ones(8)).tolist()

    def fresh(k):
        s.strut_velocity_m_s[:] = V[k % 400]
        s.strut_stroke_m[:] = S[k % 400]

    for k in range(300):
        fresh(k)
        outer.update(s, 1e-3)
    held = []
    tracemalloc.start()
    try:
        for k in range(300, 700):
            fresh(k)
            before = tracemalloc.get_traced_memory()[0]
            tracemalloc.reset_peak()
            outer.update(s, 1e-3)
            held.append(tracemalloc.get_traced_memory()[1] - before)
    finally:
        tracemalloc.stop()
    assert outer.state == "active" and outer.balanced_ticks == 0
    assert not outer.residual.stopped and not any(outer.sensor_dropped)
    assert all(math.isfinite(p) for p in outer.setpoint_pa) and any(f != 0.0 for f in outer.strut_force_n)
    assert max(held) < 256, (max(held), sorted(held)[len(held) // 2])


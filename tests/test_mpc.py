"""Tests of rtctl.control.mpc: what a user of the pressure loop notices.

Reference numbers are computed here (by hand or with an independent formula), never copied
from the module's output. Paper: K = 2.22 (kgf/cm^2)/V, T = 0.7191 s, Ts = 0.05 s,
Hu = 3, q = 1.5 per (kgf/cm^2)^2, rho = 1 per V^2.
"""

from __future__ import annotations

import math
import tracemalloc
from collections import deque

import numpy as np
import pytest

from rtctl.control.gainlaw import CommandHorizon, GainLaw
from rtctl.control.mpc import (
    PA_PER_KGF_CM2, augment_input_delay, c2d_zoh,
    closed_loop_poles, design_mpc, first_order_ss, mpc_gain, prediction_matrices,
    weight_matrices,
)

P = PA_PER_KGF_CM2
K_PAPER, T_PAPER, TS = 2.22, 0.7191, 0.05
Y0 = 101325.0 + 4.4 * P          # work point, Pa absolute
U0 = 6.02                        # work point, V
STEP = 1.0 * P                   # 1 kgf/cm^2 setpoint step


def paper_design(Hp=16, alpha=2.0, dead_time_steps=0, **kw):
    """The paper's design in SI units: K in Pa/V, so q = 1.5 / P^2 per Pa^2."""
    A, B, C = first_order_ss(K_PAPER * P, T_PAPER)
    return design_mpc(A, B, C, Ts=TS, Hp=Hp, Hu=3, q=1.5 / P**2, alpha=alpha, rho=1.0,
                      dead_time_steps=dead_time_steps, **kw)


def simulate(law, *, N=300, K=K_PAPER * P, T=T_PAPER, delay=0, setpoint=None):
    """First-order plant with ZOH written out here, optional true input delay.

    The setpoint steps by STEP at k = 0 with no preview (Gamma(0) = r1 throughout).
    Returns (y deviation / STEP, u applied in V absolute).
    """
    a = math.exp(-TS / T)
    b = K * (1.0 - a)
    r = setpoint if setpoint is not None else (lambda k: Y0 + STEP)
    hz = law.new_horizon(r(1))
    for i in range(2, law.Hp + 1):
        hz.push(r(i))
    pipe = deque([0.0] * delay)
    x, ys, us = 0.0, [], []
    for k in range(N):
        if k:
            hz.push(r(k + law.Hp))
        u = law.step(Y0 + x, hz)
        ys.append(x)
        us.append(u)
        pipe.append(u - U0)
        x = a * x + b * pipe.popleft()
    return np.array(ys) / STEP, np.array(us)


def make_law(design, **kw):
    kw.setdefault("u_min", -1e6)
    kw.setdefault("u_max", 1e6)
    return GainLaw(design, u0=U0, y0=Y0, **kw)


def overshoot_pct(y):
    return (y.max() - 1.0) * 100.0


def settling_time(y, band=0.02):
    outside = np.nonzero(np.abs(y - 1.0) > band)[0]
    return (outside[-1] + 1) * TS


# ----------------------------------------------------------------- models (Eqs. 19, 34-35)
def test_paper_matrices_are_continuous_and_zoh_gives_stable_discrete_model():
    A, B, C = first_order_ss(K_PAPER, T_PAPER)
    assert A[0, 0] == pytest.approx(-1.39, abs=0.005)     # the paper's "A = -1.39"
    assert B[0, 0] == pytest.approx(3.09, abs=0.005)      # the paper's "B = 3.09"
    assert abs(-1.39) > 1.0                               # as a discrete pole: unstable
    Ad, Bd = c2d_zoh(A, B, TS)
    a = math.exp(-0.05 / 0.7191)
    assert Ad[0, 0] == pytest.approx(a, rel=1e-12)
    assert Bd[0, 0] == pytest.approx(2.22 * (1.0 - a), rel=1e-12)
    d = design_mpc(A, B, C, Ts=TS, Hp=16, Hu=3, q=1.5, alpha=2.0, rho=1.0)
    assert d.stable and np.all(np.abs(closed_loop_poles(d)) < 1.0)


def test_zoh_of_a_double_integrator():
    Ad, Bd = c2d_zoh([[0.0, 1.0], [0.0, 0.0]], [[0.0], [1.0]], 0.1)
    np.testing.assert_allclose(Ad, [[1.0, 0.1], [0.0, 1.0]], atol=1e-14)
    np.testing.assert_allclose(Bd, [[0.005], [0.1]], atol=1e-14)


# ------------------------------------------------------------- prediction (Eqs. 24-26)
def test_prediction_matrices_by_hand():
    # a = 0.5, b = 1, c = 1, Hp = 4, Hu = 2; S_i = 1 + 0.5 + ... (i terms)
    Psi, Ups, Theta = prediction_matrices([[0.5]], [[1.0]], [[1.0]], Hp=4, Hu=2)
    np.testing.assert_allclose(Psi[:, 0], [0.5, 0.25, 0.125, 0.0625])
    np.testing.assert_allclose(Ups[:, 0], [1.0, 1.5, 1.75, 1.875])
    np.testing.assert_allclose(Theta, [[1.0, 0.0], [1.5, 1.0], [1.75, 1.5], [1.875, 1.75]])


def test_prediction_matches_simulation_mimo():
    rng = np.random.default_rng(1)
    A = np.array([[0.9, 0.1], [-0.05, 0.8]])
    B = rng.normal(size=(2, 2))
    C = rng.normal(size=(2, 2))
    Hp, Hu = 5, 3
    Psi, Ups, Theta = prediction_matrices(A, B, C, Hp, Hu)
    assert (Psi.shape, Ups.shape, Theta.shape) == ((10, 2), (10, 2), (10, 6))
    x0, u_prev, dU = rng.normal(size=2), rng.normal(size=2), rng.normal(size=(Hu, 2))
    x, u, Y = x0.copy(), u_prev.copy(), []
    for i in range(Hp):                  # Eq. 23: moves stop after Hu
        if i < Hu:
            u = u + dU[i]
        x = A @ x + B @ u
        Y.append(C @ x)
    np.testing.assert_allclose(Psi @ x0 + Ups @ u_prev + Theta @ dU.ravel(),
                               np.concatenate(Y), rtol=1e-12, atol=1e-12)


def test_the_pressure_unit_is_one_kgf_per_cm2():
    assert PA_PER_KGF_CM2 == pytest.approx(9.80665 / 1e-4, rel=1e-15)   # g0 * 1 kg / 1 cm^2


def test_weight_matrices_eq36():
    Q, R = weight_matrices(3, 2, 1.5, 2.0, 0.5)
    np.testing.assert_allclose(Q, np.diag([1.5, 3.0, 6.0]))
    np.testing.assert_allclose(R, 0.5 * np.eye(2))
    Q, R = weight_matrices(2, 1, [1.0, 10.0], 3.0, 1.0, ny=2, nu=2)
    np.testing.assert_allclose(np.diag(Q), [1.0, 10.0, 3.0, 30.0])
    assert R.shape == (2, 2)


def test_gain_is_the_least_squares_minimiser_eq30():
    rng = np.random.default_rng(2)
    Theta = rng.normal(size=(6, 4))
    Q, R = np.diag(rng.uniform(1, 3, 6)), 0.7 * np.eye(4)
    K, km = mpc_gain(Theta, Q, R, nu=2)
    eps = rng.normal(size=6)
    M = np.vstack([np.sqrt(Q) @ Theta, np.sqrt(R)])
    dU = np.linalg.lstsq(M, np.concatenate([np.sqrt(Q) @ eps, np.zeros(4)]), rcond=None)[0]
    np.testing.assert_allclose(K @ eps, dU, rtol=1e-10)
    np.testing.assert_allclose(km, K[:2])


def test_closed_loop_poles_first_order_by_hand():
    d = paper_design()
    a, b = d.A[0, 0], d.B[0, 0]
    kpsi, kups = (d.km @ d.Psi).item(), (d.km @ d.Upsilon).item()
    M = np.array([[a - b * kpsi, b * (1 - kups)], [-kpsi, 1 - kups]])
    np.testing.assert_allclose(np.sort_complex(closed_loop_poles(d)),
                               np.sort_complex(np.linalg.eigvals(M)), atol=1e-12)


# ---------------------------------------------------- steady state (Eqs. 33, 38-44)
def test_zero_steady_state_error_on_the_nominal_model():
    y, _ = simulate(make_law(paper_design()))
    assert abs(y[-1] - 1.0) < 1e-6


@pytest.mark.parametrize("T_factor", [1.2, 0.8])
def test_model_error_correction_removes_offset_under_mismatch(T_factor):
    plant = dict(K=1.3 * K_PAPER * P, T=T_factor * T_PAPER, N=400)
    y, _ = simulate(make_law(paper_design(), H=1.0), **plant)
    assert abs(y[-1] - 1.0) < 1e-6
    y0, _ = simulate(make_law(paper_design(), H=0.0), **plant)
    assert abs(y0[-1] - 1.3) < 1e-3      # H = 0: open loop on the model, 30 % off


def test_eq43_printed_sign_leaves_an_offset():
    """Correction -H (y - y_m) (Eq. 43 as printed): r = 2 y_m - y, y = g y_m -> y/r = g/(2-g)."""
    d, g = paper_design(), 0.7
    a, b = math.exp(-TS / T_PAPER), g * K_PAPER * P * (1 - math.exp(-TS / T_PAPER))
    km, Psi, Ups = d.km[0], d.Psi[:, 0], d.Upsilon[:, 0]
    x = xm = up = 0.0
    for _ in range(600):
        Yf = Psi * xm + Ups * up - 1.0 * (x - xm)
        up = up + km @ (STEP - Yf)
        xm, x = d.A[0, 0] * xm + d.B[0, 0] * up, a * x + b * up
    assert x / STEP == pytest.approx(g / (2 - g), rel=1e-6)


def test_eq33_read_literally_settles_short_of_the_setpoint():
    """u(k) = km Gamma - km Psi x + (1 - km) u(k-1), with (1 - km) read as 1 - sum(km).

    Units as in the paper (kgf/cm^2, V). Steady state: x = K u, so y/r = K s/(s + K km Psi)
    with s = sum(km). Only (Hp 12, alpha 1.5) of the paper's grid gives a stable loop; the
    others diverge (|1 - s| > 1), so "settles" is checked by simulation where it is stable.
    """
    A, B, C = first_order_ss(K_PAPER, T_PAPER)
    a = math.exp(-TS / T_PAPER)
    b = K_PAPER * (1 - a)
    for Hp in (12, 14, 16):
        for alpha in (1.5, 2.0, 2.1):
            d = design_mpc(A, B, C, Ts=TS, Hp=Hp, Hu=3, q=1.5, alpha=alpha, rho=1.0)
            s, kpsi = d.km.sum(), (d.km @ d.Psi).item()
            assert 0.74 < K_PAPER * s / (s + K_PAPER * kpsi) < 0.82
    d = design_mpc(A, B, C, Ts=TS, Hp=12, Hu=3, q=1.5, alpha=1.5, rho=1.0)
    s, kpsi = d.km.sum(), (d.km @ d.Psi).item()
    x = up = 0.0
    for _ in range(400):
        up = s * 1.0 - kpsi * x + (1 - s) * up
        x = a * x + b * up
    assert 0.75 <= x <= 0.82


# ------------------------------------------------------ NOTES.md facts at Ts = 0.05 s
@pytest.mark.parametrize("Hp", [12, 14, 16])
@pytest.mark.parametrize("alpha", [1.5, 2.0, 2.1])
def test_paper_parameters_overshoot_settling_first_move(Hp, alpha):
    y, u = simulate(make_law(paper_design(Hp=Hp, alpha=alpha)), N=120)
    assert 1.0 <= overshoot_pct(y) <= 4.0            # NOTES: 1.3-3.5 %
    assert 0.15 <= settling_time(y) <= 0.55          # NOTES: 0.2-0.5 s (2 % band)
    assert 0.85 <= (u[0] - U0) <= 3.5                # NOTES: 0.9-3.3 V per kgf/cm^2


def test_longer_horizon_lowers_overshoot_by_about_1_2_points():
    y12, _ = simulate(make_law(paper_design(Hp=12, alpha=2.0)), N=120)
    y16, _ = simulate(make_law(paper_design(Hp=16, alpha=2.0)), N=120)
    assert 0.9 <= overshoot_pct(y12) - overshoot_pct(y16) <= 1.5


# ------------------------------------------------------------------- fast paths
def _run_pair(fast, slow, y_seq, r_seq):
    hf, hs = fast.new_horizon(r_seq[0]), slow.new_horizon(r_seq[0])
    out = []
    for y, r in zip(y_seq, r_seq):
        hf.push(r)
        hs.push(r)
        out.append((fast.step(y, hf), slow.step(y, hs)))
    return np.array(out)


def test_fast_path_equals_full_dot_product():
    d = paper_design()
    fast, slow = make_law(d, u_min=0.0, u_max=10.0), make_law(d, u_min=0.0, u_max=10.0,
                                                              fast_path=False)
    # The bound methods differ on every instance; the functions behind them tell the paths apart
    assert fast.step.__func__ is GainLaw._step_siso and slow.step.__func__ is GainLaw.step
    r = [Y0] * 40 + [Y0 + 0.3 * P] * 40 + [Y0 + 0.3 * P + 2e3 * math.sin(0.3 * k)
                                           for k in range(60)] + [Y0 - 0.2 * P] * 40
    rng = np.random.default_rng(3)
    y = Y0 + 0.1 * P * rng.normal(size=len(r))
    out = _run_pair(fast, slow, y, r)
    np.testing.assert_allclose(out[:, 0], out[:, 1], rtol=0, atol=1e-9)


def test_horizon_change_tracking_matches_brute_force():
    rng = np.random.default_rng(4)
    for ny in (1, 2):
        hz = CommandHorizon(6, [0.0] * ny, ny=ny)
        for _ in range(400):
            r = [float(rng.integers(0, 2)) if rng.random() < 0.3 else hz.values[-ny + o]
                 for o in range(ny)]
            hz.push(r[0] if ny == 1 else r)
            rows = np.array(hz.values).reshape(6, ny)
            changes = [m for m in range(1, 6) if np.any(rows[m] != rows[m - 1])]
            assert hz.n_changes == len(changes)
            if len(changes) == 1:
                assert hz.change_index == changes[0]


def test_general_mimo_path_matches_numpy_eq40():
    rng = np.random.default_rng(5)
    A = np.array([[0.85, 0.1], [0.0, 0.7]])
    B = np.array([[1.0, 0.2], [0.3, 0.8]])
    C = np.array([[1.0, 0.0], [0.5, 1.0]])
    d = design_mpc(A, B, C, Ts=0.05, Hp=5, Hu=2, q=[1.0, 2.0], alpha=1.5, rho=0.5,
                   continuous=False)
    u0, y0, H = np.array([5.0, 4.0]), np.array([3e5, 2e5]), np.array([1.0, 0.5])
    lo, hi = np.array([4.0, 3.9]), np.array([6.0, 5.0])
    law = GainLaw(d, u0=u0, y0=y0, u_min=lo, u_max=hi, H=H)
    hz = law.new_horizon()
    xm, up = np.zeros(2), np.zeros(2)
    for k in range(150):
        r = y0 + (0 if k < 20 else [1.0, -0.5]) + (0 if k < 60 else rng.normal(size=2))
        hz.push(list(r))
        y = y0 + rng.normal(size=2)
        e = (y - y0) - C @ xm
        Yf = d.Psi @ xm + d.Upsilon @ up + np.tile(H * e, 5)          # Eq. 38
        u = np.clip(up + d.km @ (np.array(hz.values) - np.tile(y0, 5) - Yf), lo - u0, hi - u0)
        np.testing.assert_allclose(law.step(list(y), hz), u + u0, rtol=0, atol=1e-9)
        xm, up = A @ xm + B @ u, u


# ------------------------------------------------------------------- dead time
def test_delay_augmentation_matches_a_truly_delayed_plant():
    a, b, d = 0.93, 0.4, 2
    Aa, Ba, Ca = augment_input_delay([[a]], [[b]], [[1.0]], d)
    rng = np.random.default_rng(6)
    u_seq = rng.normal(size=50)
    x, pipe, z, ya, yt = 0.0, deque([0.0] * d), np.zeros(Aa.shape[0]), [], []
    for u in u_seq:
        yt.append(x)
        ya.append((Ca @ z).item())
        pipe.append(u)
        x = a * x + b * pipe.popleft()
        z = Aa @ z + Ba[:, 0] * u
    np.testing.assert_array_equal(np.array(yt) == 0.0, np.arange(50) < d + 1)
    np.testing.assert_allclose(ya, yt, rtol=0, atol=1e-14)


def test_delay_aware_design_controls_the_delayed_plant():
    y, _ = simulate(make_law(paper_design(dead_time_steps=2)), delay=2)
    assert abs(y[-1] - 1.0) < 1e-6
    assert overshoot_pct(y) < 5.0
    assert y[np.argmax(y):].min() > 0.98             # no ringing after the peak
    y_naive, _ = simulate(make_law(paper_design()), delay=2)
    assert overshoot_pct(y_naive) > 3 * overshoot_pct(y) + 10.0


# ---------------------------------------------------------- saturation and rate limits
def test_clipped_u_does_not_wind_up():
    d = paper_design()
    hi, lo = U0 + 0.6, U0 - 0.6
    y, u = simulate(make_law(d, u_min=lo, u_max=hi), N=150)
    assert np.all(u <= hi) and np.all(u >= lo) and np.any(u == hi)
    # the wrong variant: keeps the unclipped u as u(k-1) and in the model
    a, b = math.exp(-TS / T_PAPER), K_PAPER * P * (1 - math.exp(-TS / T_PAPER))
    km, Psi, Ups = d.km[0], d.Psi[:, 0], d.Upsilon[:, 0]
    x = xm = up = 0.0
    yw, uw = [], []
    for _ in range(150):
        up = up + km @ (STEP - (Psi * xm + Ups * up + (x - xm)))
        ua = min(max(up + U0, lo), hi)
        yw.append(x / STEP)
        uw.append(ua)
        xm, x = d.A[0, 0] * xm + d.B[0, 0] * up, a * x + b * (ua - U0)
    yw, uw = np.array(yw), np.array(uw)
    cross = np.argmax(y >= 1.0)                  # error changes sign
    assert np.nonzero(u == hi)[0][-1] < cross    # leaves the limit by then
    cross_w = np.argmax(yw >= 1.0)
    assert np.all(uw[cross_w:cross_w + 5] == hi)  # the wound-up variant stays pinned
    assert overshoot_pct(y) < 1.0 < 10.0 < overshoot_pct(yw)
    assert abs(y[-1] - 1.0) < 1e-6


def test_move_rate_limit():
    y, u = simulate(make_law(paper_design(), du_max=0.2), N=300)
    moves = np.diff(np.concatenate([[U0], u]))
    assert np.max(np.abs(moves)) <= 0.2 + 1e-12 and np.max(np.abs(moves)) > 0.19
    assert abs(y[-1] - 1.0) < 1e-6


# ------------------------------------------------------------------- run time
def test_reset_at_rest_holds_still():
    law = make_law(paper_design(), u_min=0.0, u_max=10.0)
    law.reset(U0 + 0.1, Y0 + 0.1 * K_PAPER * P)
    hz = law.new_horizon(Y0 + 0.1 * K_PAPER * P)
    for _ in range(20):
        hz.push(Y0 + 0.1 * K_PAPER * P)
        assert law.step(Y0 + 0.1 * K_PAPER * P, hz) == pytest.approx(U0 + 0.1, abs=1e-12)


def test_step_reuses_its_buffers():
    law = make_law(paper_design(dead_time_steps=1))        # nx = 2: general path
    hz = law.new_horizon()
    bufs = [hz.values, law._up]
    tracemalloc.start()
    for k in range(2000):
        hz.push(Y0 + 1e3 * math.sin(0.01 * k))
        law.step(Y0, hz)
    snap1 = tracemalloc.take_snapshot()
    for k in range(2000):
        hz.push(Y0 + 1e3 * math.sin(0.01 * k))
        law.step(Y0, hz)
    grown = sum(s.size_diff for s in tracemalloc.take_snapshot().compare_to(snap1, "filename"))
    tracemalloc.stop()
    assert grown < 1024
    assert hz.values is bufs[0] and law._up is bufs[1] and len(hz.values) == law.Hp


# ------------------------------------------------------------------- validation
@pytest.mark.parametrize("kw, word", [
    (dict(Hu=20), "Hu"), (dict(Hp=0), "Hp"), (dict(rho=0.0), "rho"),
    (dict(alpha=-1.0), "alpha"), (dict(q=float("nan")), "q"), (dict(Ts=float("nan")), "Ts"),
    (dict(dead_time_steps=-1), "dead_time_steps"),
])
def test_design_argument_errors_name_the_parameter(kw, word):
    args = dict(Ts=0.05, Hp=16, Hu=3, q=1.5, alpha=2.0, rho=1.0) | kw
    with pytest.raises(ValueError, match=word):
        design_mpc([[-1.0]], [[1.0]], [[1.0]], **args)


def test_shape_and_limit_errors():
    with pytest.raises(ValueError, match="shapes"):
        design_mpc([[-1.0]], [[1.0], [2.0]], [[1.0]], Ts=0.05, Hp=4, Hu=2, q=1, alpha=1, rho=1)
    with pytest.raises(ValueError, match="u_min"):
        GainLaw(paper_design(), u0=6.0, y0=Y0, u_min=7.0, u_max=5.0)
    with pytest.raises(ValueError, match="du_max"):
        GainLaw(paper_design(), u0=6.0, y0=Y0, u_min=0.0, u_max=10.0, du_max=0.0)


def test_every_public_argument_is_documented():
    import inspect
    import re

    import rtctl.control.gainlaw as gainlaw
    import rtctl.control.mpc as mpc
    for mod, name in [(m, n) for m in (mpc, gainlaw) for n in m.__all__]:
        obj = getattr(mod, name)
        if not callable(obj) or name == "MpcDesign":
            continue
        members = [obj] + [getattr(obj, m) for m in ("step", "reset", "push", "fill")
                           if inspect.isclass(obj) and hasattr(obj, m)]
        for fn in members:
            doc = inspect.getdoc(fn) or ""
            for p in inspect.signature(fn).parameters:
                if p != "self":
                    assert re.search(rf"\b{p}\b", doc), f"{name}: {p} undocumented"

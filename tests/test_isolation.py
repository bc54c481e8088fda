"""The outer loop (rtctl.control.isolation): the force to pressure split, the rate feedback, its
filters, the feed-forward, the dropout ramp. Unit level; the runs are in tests/test_cascade.py."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from hal.interface import Sample
from hal.physics import KGF_CM2, P_ATM, ChamberGeometry, pneumatic_force, sealed_pressure
from rtctl.control.isolation import (Highpass, IsolationGains, LeakyIntegrator, Lowpass, StrutChamber,
                                     StrutIsolation, force_feedforward, force_range, rate_feedback, split_force)

P0 = 4.4 * KGF_CM2 + P_ATM
LO, HI = P_ATM + 0.1 * KGF_CM2, P_ATM + 5.5 * KGF_CM2
K, T = 217_628.0, 0.7187
DT = 1e-3


def chambers(lo=LO, hi=HI):
    lower = StrutChamber(1, ChamberGeometry(50e-4, 1.106e-3, +1), P0, lo, hi, K, T)
    upper = StrutChamber(0, ChamberGeometry(25e-4, 1.106e-3, -1), P0, lo, hi, K, T)
    return lower, upper


# --------------------------------------------------------------------------- the split
# (F, base_l, base_u, limits) -> what the chambers must do
SPLIT = [
    # inside the limits: +F/(2 A_l) on the lower, -F/(2 A_u) on the upper, all of F given
    (200.0, P0, P0, (LO, HI)),
    (-350.0, P0, P0, (LO, HI)),
    # the lower is near its top: its excess goes to the upper
    (400.0, HI - 0.02 * KGF_CM2, P0, (LO, HI)),
    # beyond what both can give: limited, both at their limits
    (1e5, P0, P0, (LO, HI)),
    (-1e5, P0, P0, (LO, HI)),
]


@pytest.mark.parametrize("F,base_l,base_u,limits", SPLIT)
def test_split_force_gives_the_force_within_the_limits(F, base_l, base_u, limits):
    lower, upper = chambers(*limits)
    p_l, p_u, given = split_force(F, lower, upper, base_l, base_u)
    a_l, a_u = 50e-4, 25e-4
    assert LO <= p_l <= HI and LO <= p_u <= HI
    # Eq. 3 (hal.physics.pneumatic_force): the force the setpoints add to the base pressures'
    assert given == pytest.approx(pneumatic_force(p_u, p_l, a_u, a_l, P_ATM) - pneumatic_force(base_u, base_l, a_u, a_l, P_ATM),
                                  abs=1e-6)
    f_min, f_max = force_range(lower, upper, base_l, base_u)
    assert given == pytest.approx(min(max(F, f_min), f_max), abs=1e-6)
    if f_min <= F <= f_max and LO < base_l + F / (2 * a_l) < HI:
        assert p_l - base_l == pytest.approx(F / (2 * a_l))
        assert p_u - base_u == pytest.approx(-F / (2 * a_u))
    if F > f_max:
        assert p_l == pytest.approx(HI) and p_u == pytest.approx(LO)
    if F < f_min:
        assert p_l == pytest.approx(LO) and p_u == pytest.approx(HI)


def test_split_keeps_the_sum_of_the_pressures_for_equal_areas():
    lower = StrutChamber(1, ChamberGeometry(40e-4, 1e-3, +1), P0, LO, HI, K, T)
    upper = StrutChamber(0, ChamberGeometry(40e-4, 1e-3, -1), P0, LO, HI, K, T)
    p_l, p_u, _ = split_force(300.0, lower, upper, P0, P0)
    assert p_l + p_u == pytest.approx(2 * P0)      # the mean pressure, and the stiffness, stay put


def test_the_force_range_is_eq3_at_the_limits():
    lower, upper = chambers()
    f_min, f_max = force_range(lower, upper, P0, P0)
    assert f_max == pytest.approx(50e-4 * (HI - P0) + 25e-4 * (P0 - LO))
    assert f_min == pytest.approx(50e-4 * (LO - P0) + 25e-4 * (P0 - HI))


def test_rate_feedback_is_skyhook_plus_the_optional_terms():
    assert rate_feedback(0.01, 0.0, 0.0, 800.0, 0.0, 0.0) == pytest.approx(-8.0)
    assert rate_feedback(0.0, 0.02, 0.003, 0.0, 100.0, 1000.0) == pytest.approx(-2.0 - 3.0)


def test_force_feedforward_inverts_the_first_order_chamber():
    assert force_feedforward(T, K, 1000.0) == pytest.approx(T / K * 1000.0)


# --------------------------------------------------------------------------- the filters
@pytest.mark.parametrize("make", [lambda: Highpass(0.5, DT), lambda: LeakyIntegrator(0.2, DT),
                                  lambda: Lowpass(30.0, DT)])
@pytest.mark.parametrize("f", [0.3, 2.0, 15.0])
def test_each_filters_response_is_what_its_step_does(make, f):
    """The prediction uses each filter's ``response``: it must be what ``step`` does to a sine."""
    flt = make()
    t = np.arange(0, 40.0, DT)
    y = np.array([flt.step(math.sin(2 * math.pi * f * x), DT) for x in t])
    m = t > 25.0                                       # the transient gone
    basis = np.column_stack([np.sin(2 * np.pi * f * t[m]), np.cos(2 * np.pi * f * t[m])])
    c, *_ = np.linalg.lstsq(basis, y[m], rcond=None)
    got = c[0] + 1j * c[1]
    assert got == pytest.approx(complex(make().response(np.array([f]))[0]), rel=1e-3)


def test_the_highpass_removes_an_offset_and_the_integrator_does_not_wind_up():
    hp, li = Highpass(0.05, DT), LeakyIntegrator(0.1, DT)
    for _ in range(200_000):                           # 200 s of a constant offset
        y, v = hp.step(0.01, DT), li.step(0.05, DT)
    assert abs(y) < 1e-6
    assert v == pytest.approx(0.05 / (2 * math.pi * 0.1), rel=1e-3)   # a gain of 1 / w_c, bounded


# --------------------------------------------------------------------------- the loop
def sample(stroke=0.0, v=0.0, a=math.nan, ds=0.0) -> Sample:
    return Sample(t_s=0.0, pressures_pa=[P0, P0], velocity_m_s=ds, payload_velocity_m_s=v, payload_accel_m_s2=a,
                  stroke_m=stroke)


def test_off_the_setpoints_are_the_sealed_air_springs():
    lower, upper = chambers()
    iso = StrutIsolation(lower, upper, IsolationGains(active=False), n=1.2, dt=DT, n_chambers=2)
    iso.start(sample())
    for s in (0.0, 0.004, -0.006):
        iso.update(sample(stroke=s, v=0.3), DT)       # the payload moves: no force, the spring only
        assert iso.setpoint_pa[1] == pytest.approx(sealed_pressure(s, P0, lower.geometry, 1.2))
        assert iso.setpoint_pa[0] == pytest.approx(sealed_pressure(s, P0, upper.geometry, 1.2))
        assert iso.force_n == 0.0
    assert iso.state == "off"


def test_active_the_force_is_minus_c_sky_v_and_drops_to_zero_over_the_ramp():
    lower, upper = chambers()
    g = IsolationGains(active=True, skyhook_n_s_per_m=1000.0, highpass_hz=1e-6, force_feedforward=False,
                       dropout_ramp_s=0.5)
    iso = StrutIsolation(lower, upper, g, n=1.2, dt=DT, n_chambers=2)
    iso.start(sample(v=0.0))
    iso.update(sample(v=0.02), DT)
    assert iso.force_demand_n == pytest.approx(-20.0, rel=1e-4)
    assert iso.setpoint_pa[1] - P0 == pytest.approx(-20.0 / (2 * 50e-4), rel=1e-4)
    assert iso.setpoint_pa[0] - P0 == pytest.approx(20.0 / (2 * 25e-4), rel=1e-4)
    iso.drop("payload_velocity: reading is nan")
    forces = []
    for _ in range(600):
        iso.update(sample(v=math.nan), DT)
        forces.append(iso.force_n)
    assert iso.state == "dropped" and iso.drop_cause.startswith("payload_velocity")
    assert forces[0] == pytest.approx(-20.0, rel=0.01)
    assert abs(forces[249]) == pytest.approx(10.0, rel=0.02)          # half way down the 0.5 s ramp
    assert forces[510:] == [0.0] * 90                                 # then none: the passive strut
    assert all(x == x for x in iso.setpoint_pa)                       # NaN never reaches the MPC


def test_a_nan_velocity_drops_the_loop_even_before_the_safety_block_does():
    lower, upper = chambers()
    iso = StrutIsolation(lower, upper, IsolationGains(active=True, skyhook_n_s_per_m=500.0), n=1.2, dt=DT,
                         n_chambers=2)
    iso.start(sample())
    iso.update(sample(v=math.nan), DT)
    assert iso.state == "dropped" and all(x == x for x in iso.setpoint_pa + iso.ff_v)


def fitted(t, y, f):
    """The complex amplitude of ``y`` at ``f`` (y = Re(c exp(j 2 pi f t))), least squares."""
    basis = np.column_stack([np.cos(2 * np.pi * f * t), -np.sin(2 * np.pi * f * t)])
    c, *_ = np.linalg.lstsq(basis, y, rcond=None)
    return complex(c[0], c[1])


@pytest.mark.parametrize("offset", [0.0, 0.05, 9.81], ids=["no offset", "0.05 m/s2", "1 g DC"])
def test_the_accelerometer_path_is_skyhook_on_the_integrated_velocity_whatever_its_offset(offset):
    """Guards the accelerometer path's sign, phase and start. The payload moves at
    v = 0.01 sin(2 pi 2 t); the accelerometer reads its derivative plus a constant ``offset``
    (a bias, or gravity in a DC-coupled one) from the first sample on. The force demand must
    be -c_sky v through the filters' own responses (integrator and high-pass: the phase a
    sign-flipped integrator, which is negative damping, gets wrong by 180 degrees), and the
    offset must never push the payload: under 0.5 N in the first second and after."""
    lower, upper = chambers()
    c_sky, f = 1000.0, 2.0
    g = IsolationGains(active=True, skyhook_n_s_per_m=c_sky, sensor="payload_accel", integrator_hz=0.1,
                       highpass_hz=0.05, force_feedforward=False)
    iso = StrutIsolation(lower, upper, g, n=1.2, dt=DT, n_chambers=2)
    w = 2 * math.pi * f
    # v = 0.01 sin(w t) e(t), e fading in over 2 s from rest; a = dv/dt, read with the offset
    fade = lambda x: 0.5 - 0.5 * math.cos(math.pi * min(x, 2.0) / 2.0)
    dfade = lambda x: 0.25 * math.pi * math.sin(math.pi * x / 2.0) if x < 2.0 else 0.0
    accel = lambda x: 0.01 * (w * math.cos(w * x) * fade(x) + math.sin(w * x) * dfade(x)) + offset
    iso.start(sample(a=accel(0.0)))
    t = np.arange(DT, 20.0, DT)
    forces = []
    for x in t:
        iso.update(sample(a=accel(x)), DT)
        forces.append(iso.force_demand_n)
    forces = np.array(forces)
    want = -c_sky * complex(iso.highpass.response([f])[0] * iso.integrator.response([f])[0]) * (0.01 * w)
    got = fitted(t[t > 14.0], forces[t > 14.0], f)
    assert abs(got - want) < 0.02 * abs(want), (got, want)
    assert abs(np.angle(got / (-c_sky * -0.01j))) < math.radians(5)     # -c_sky V, V = -0.01j (v = 0.01 sin)
    # the offset alone (the payload still): no push, from the first tick
    iso2 = StrutIsolation(lower, upper, g, n=1.2, dt=DT, n_chambers=2)
    iso2.start(sample(a=offset))
    still = []
    for _ in range(10_000):
        iso2.update(sample(a=offset), DT)
        still.append(abs(iso2.force_demand_n))
    assert max(still) < 0.5, max(still)


def test_the_feedforward_follows_the_force_part_of_the_setpoint():
    lower, upper = chambers()
    g = IsolationGains(active=True, skyhook_n_s_per_m=1000.0, highpass_hz=1e-6, feedforward_lowpass_hz=1e6)
    iso = StrutIsolation(lower, upper, g, n=1.2, dt=DT, n_chambers=2)
    iso.start(sample())
    iso.update(sample(v=0.001), DT)                   # a step of 1 N down in one tick
    dp_l = -1.0 / (2 * 50e-4)
    assert iso.ff_v[1] == pytest.approx(T / K * dp_l / DT, rel=1e-3)
    iso.update(sample(v=0.001), DT)
    assert iso.ff_v[1] == pytest.approx(0.0, abs=1e-6)                # no change, no feed-forward


def test_the_tick_over_many_ticks_and_gaps_is_its_laws_and_filters_composed():
    """Guards the tick's own arithmetic (Eq. 2 written out, split_force's usual case, the
    feed-forward's rate over the time that passed) against the reference functions and
    filter objects stepped on their own, over 3000 ticks of a random trajectory with the
    filters live and gaps of 1 to 60 periods, at random limits."""
    rng = np.random.default_rng(11)
    for trial in range(5):
        lo = P_ATM + rng.uniform(0.0, 3.0) * KGF_CM2
        hi = lo + rng.uniform(1.0, 3.0) * KGF_CM2
        lower, upper = chambers(lo, hi)
        lower = StrutChamber(1, lower.geometry, min(max(P0, lo + 1e4), hi - 1e4), lo, hi, K, T)
        upper = StrutChamber(0, upper.geometry, lower.p0_pa, lo, hi, K, T)
        g = IsolationGains(active=True, skyhook_n_s_per_m=rng.uniform(500, 5000), highpass_hz=0.3,
                           relative_damping_n_s_per_m=rng.uniform(0, 500), position_n_per_m=rng.uniform(0, 5000),
                           feedforward_lowpass_hz=40.0)
        iso = StrutIsolation(lower, upper, g, n=1.2, dt=DT, n_chambers=2)
        hp, ff_l, ff_u = Highpass(0.3, DT), Lowpass(40.0, DT), Lowpass(40.0, DT)
        s0 = sample()
        iso.start(s0)
        hp.reset(0.0)
        base0 = [sealed_pressure(0.0, c.p0_pa, c.geometry, 1.2) for c in (lower, upper)]
        p0_l, p0_u, _ = split_force(0.0, lower, upper, *base0)
        dp_prev = (p0_l - base0[0], p0_u - base0[1])
        sat = 0
        for k in range(600):
            dt = DT * (int(rng.integers(2, 61)) if rng.random() < 0.05 else 1)
            s, v, ds = rng.uniform(-0.012, 0.012), rng.uniform(-0.2, 0.2), rng.uniform(-0.1, 0.1)
            iso.update(sample(stroke=s, v=v, ds=ds), dt)
            vh = hp.step(v, dt)
            base_l, base_u = (sealed_pressure(s, c.p0_pa, c.geometry, 1.2) for c in (lower, upper))
            F = rate_feedback(vh, ds, s, g.skyhook_n_s_per_m, g.relative_damping_n_s_per_m, g.position_n_per_m)
            p_l, p_u, given = split_force(F, lower, upper, base_l, base_u)
            sat += abs(given - F) > 1e-6 * (1 + abs(F))
            assert iso.force_demand_n == pytest.approx(F, rel=1e-9, abs=1e-9), (trial, k)
            assert (iso.setpoint_pa[1], iso.setpoint_pa[0], iso.force_n) == pytest.approx((p_l, p_u, given), rel=1e-9)
            dp = (p_l - base_l, p_u - base_u)
            want_l = ff_l.step(force_feedforward(T, K, (dp[0] - dp_prev[0]) / dt), dt)
            want_u = ff_u.step(force_feedforward(T, K, (dp[1] - dp_prev[1]) / dt), dt)
            dp_prev = dp
            assert (iso.ff_v[1], iso.ff_v[0]) == pytest.approx((want_l, want_u), rel=1e-9, abs=1e-12), (trial, k)
        assert iso.saturated_ticks == sat


def test_a_gap_moves_the_filters_on_by_the_time_that_passed():
    """Guards the outer loop on elapsed time: a low-pass stepped once over 20 periods lands
    where 20 steps with the input held do (exactly, for its exponential step); a setpoint
    that keeps changing at the same rate gives the same feed-forward after a 60 ms gap as
    before it (the rate is the change over the time that passed, not over one period)."""
    lp1, lp20 = Lowpass(5.0, DT), Lowpass(5.0, DT)
    for _ in range(20):
        lp1.step(1.0, DT)
    assert lp20.step(1.0, 20 * DT) == pytest.approx(lp1.y, rel=1e-12)
    lower, upper = chambers()
    g = IsolationGains(active=True, skyhook_n_s_per_m=1000.0, highpass_hz=1e-9, feedforward_lowpass_hz=1e6)
    iso = StrutIsolation(lower, upper, g, n=1.2, dt=DT, n_chambers=2)
    iso.start(sample())
    ff = []
    v = 0.0
    for k in range(200):
        dt = 60 * DT if k == 100 else DT
        v += 1e-4 * dt / DT                     # the payload's velocity ramps: the force demand too
        iso.update(sample(v=v), dt)
        ff.append(iso.ff_v[1])
    assert ff[100] == pytest.approx(ff[99], rel=1e-3) and ff[101] == pytest.approx(ff[99], rel=1e-3)


# --------------------------------------------------------------------------- retune (rtctl set)
def _running(gains: IsolationGains) -> StrutIsolation:
    lower, upper = chambers()
    iso = StrutIsolation(lower, upper, gains, n=1.2, dt=DT, n_chambers=2)
    iso.start(sample())
    return iso


def _c_in_force(iso: StrutIsolation, k: int) -> float:
    """One tick of a 1 Hz payload velocity; the c_sky the tick used: F = -c_sky v_hp (no other term)."""
    iso.update(sample(v=0.01 * math.sin(2 * math.pi * k * DT) + 0.002), DT)
    return -iso.force_demand_n / iso.highpass.y


def test_a_retune_ramps_c_sky_linearly_over_its_ramp_no_step():
    """Guards the ramp: a retune that set c_sky at once (the force stepping by the change times
    the payload's velocity) fails the per-tick bound."""
    g = IsolationGains(active=True, skyhook_n_s_per_m=846.0)
    iso = _running(g)
    for k in range(2000):
        assert _c_in_force(iso, k) == pytest.approx(846.0, rel=1e-9)
    iso.retune(IsolationGains(active=True, skyhook_n_s_per_m=1410.0), ramp_s=1.0)
    c = [_c_in_force(iso, 2000 + k) for k in range(1500)]
    steps = np.diff([846.0] + c)
    assert np.all(steps[:999] > 0) and steps.max() <= (1410.0 - 846.0) * DT / 1.0 * (1 + 1e-6)
    assert np.abs(steps[1001:]).max() < 1e-6
    assert c[998] < 1410.0 and c[1010:] == pytest.approx([1410.0] * 490, rel=1e-9)
    assert iso.state == "active" and not iso.ramping


def test_a_retune_off_ramps_the_force_out_then_the_strut_is_passive_and_back_on_from_rest():
    iso = _running(IsolationGains(active=True, skyhook_n_s_per_m=846.0))
    for k in range(1000):
        _c_in_force(iso, k)
    iso.retune(IsolationGains(active=False, skyhook_n_s_per_m=846.0), ramp_s=0.5)
    forces = []
    for k in range(1000):
        iso.update(sample(v=0.01 * math.sin(2 * math.pi * k * DT) + 0.002), DT)
        forces.append(iso.force_demand_n)
    assert iso.state == "off" and forces[-1] == 0.0
    assert np.abs(np.diff(forces)).max() < 0.2                     # out over 0.5 s, no step
    iso.retune(IsolationGains(active=True, skyhook_n_s_per_m=846.0), ramp_s=0.5)
    iso.update(sample(v=0.05), DT)                                 # on: its filters at rest on this reading
    assert iso.state == "active" and iso.highpass.y == 0.0 and iso.force_demand_n == 0.0


def test_a_retuned_high_pass_corner_takes_hold_at_once_its_state_kept():
    """rtctl set isolation.highpass_hz: the payload velocity's high-pass has the new corner
    from the next tick (a step of the velocity then decays with the new time constant,
    1 / (2 pi f_c)), and its output goes on from where it was (no jump at the change)."""
    g = IsolationGains(active=True, skyhook_n_s_per_m=846.0, highpass_hz=0.05)
    iso = _running(g)
    v = 0.002
    ys = []
    for _ in range(500):                               # a velocity step at the start: decays at 0.05 Hz
        iso.update(sample(v=v), DT)
        ys.append(iso.highpass.y)
    iso.retune(dataclasses.replace(g, highpass_hz=0.5), ramp_s=0.0)
    for _ in range(2000):
        iso.update(sample(v=v), DT)
        ys.append(iso.highpass.y)
    ys = np.array(ys)
    # no jump: the first tick after the change is the new filter's own step from the state kept
    assert ys[500] == pytest.approx(ys[499] / (1 + 2 * math.pi * 0.5 * DT), rel=1e-9)
    tau_old, tau_new = 1 / (2 * math.pi * 0.05), 1 / (2 * math.pi * 0.5)
    assert ys[499] / ys[0] == pytest.approx(math.exp(-0.499 / tau_old), rel=0.01)
    assert ys[500 + 999] / ys[500] == pytest.approx(math.exp(-1.0 / tau_new), rel=0.02)
    assert iso.gains.highpass_hz == 0.5

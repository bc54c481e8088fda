"""Tests for rtctl.control.linearize (the paper's Eqs. 14-18 and Sec. 5.4)."""

from __future__ import annotations

import math
from dataclasses import replace

import pytest
from scipy.integrate import solve_ivp
from scipy.optimize import brentq

from hal.physics import (
    KGF_CM2,
    P_ATM,
    R_AIR,
    RHO0,
    T0,
    default_rig,
    net_mass_flow,
    phi,
    pressure_rate,
)
from rtctl.control.linearize import ChamberModel, linearize_chamber, work_point_input

P0 = 4.4 * KGF_CM2 + P_ATM  # the paper's work point, 4.4 kgf/cm^2 gauge


@pytest.fixture(scope="module")
def rig():
    return default_rig()


@pytest.fixture(scope="module")
def upper(rig) -> ChamberModel:
    return linearize_chamber(P0, rig.valve, rig.bleed, rig.gas, rig.upper)


def step_response(rig, u: float, t_end: float):
    """Integrate the NONLINEAR chamber (Eq. 12, constant volume) from P0 at command u.

    Returns (final pressure, 63 % time) of the step.
    """
    gas, V = rig.gas, rig.upper.volume_m3

    def rhs(_t, y):
        q = net_mass_flow(u, y[0], rig.valve, rig.bleed, gas)
        return [pressure_rate(y[0], q, V, 0.0, gas.n, gas.R, gas.T)]

    sol = solve_ivp(rhs, (0.0, t_end), [P0], method="DOP853", rtol=1e-11, atol=1e-7, dense_output=True)
    assert sol.success
    p_end = sol.y[0, -1]
    # settled: the remaining rate is negligible against the step size
    assert abs(rhs(0.0, [p_end])[0]) * t_end < 1e-6 * abs(p_end - P0)
    target = P0 + (1.0 - math.exp(-1.0)) * (p_end - P0)
    t63 = brentq(lambda t: sol.sol(t)[0] - target, 1e-9, t_end, xtol=1e-9)
    return p_end, t63


# --------------------------------------------------------------------------- the paper's model
def test_work_point_input_is_6_02_volts(rig, upper):
    assert upper.u0_v == pytest.approx(6.02, abs=0.02)
    assert net_mass_flow(upper.u0_v, P0, rig.valve, rig.bleed, rig.gas) == pytest.approx(0.0, abs=1e-12)
    assert upper.work_point_pa == P0


def test_linear_model_matches_paper_eq34(upper):
    assert upper.K_pa_per_v / KGF_CM2 == pytest.approx(2.22, rel=0.01)
    assert upper.T_s == pytest.approx(0.7191, rel=0.01)


def test_upper_and_lower_chambers_share_K_and_T(rig, upper):
    lower = linearize_chamber(P0, rig.valve, rig.bleed, rig.gas, rig.lower)
    assert (lower.u0_v, lower.K_pa_per_v, lower.T_s) == (upper.u0_v, upper.K_pa_per_v, upper.T_s)
    assert lower.velocity_gain_v_per_m_s == pytest.approx(-upper.velocity_gain_v_per_m_s)


def hand_g_f(rig, u0):
    """Eq. 14's g = dq/du and f = dq/dp at (u0, P0), written out for this rig.

    u0 > 5 V: only the supply edge's conductance varies with u; the supply edge is
    subsonic (p0/p_s = 0.77 > b), the exhaust leak and the bleed are choked.
    """
    gas, v = rig.gas, rig.valve
    kt = RHO0 * math.sqrt(T0 / gas.T)
    sigma = P0 / gas.p_s
    x = (sigma - v.b) / (1 - v.b)
    c_s = v.C_max * (u0 - 5.0) / 5.0 + v.C_leak
    g = v.C_max / 5.0 * kt * gas.p_s * phi(sigma, v.b)
    f = c_s * kt * (-x / (math.sqrt(1 - x * x) * (1 - v.b))) - (v.C_leak + rig.bleed.C) * kt
    return g, f


def test_model_by_hand(rig, upper):
    gas = rig.gas
    g, f = hand_g_f(rig, upper.u0_v)
    k1, k2 = gas.n * R_AIR * gas.T * g, gas.n * R_AIR * gas.T * f
    assert upper.K_pa_per_v == pytest.approx(-k1 / k2, rel=1e-9)
    assert upper.T_s == pytest.approx(-rig.upper.volume_m3 / k2, rel=1e-9)


# --------------------------------------------------------------------------- against the nonlinear model
@pytest.mark.parametrize("du", [+0.01, -0.01])
def test_small_steps_of_nonlinear_model_match_linear_model(rig, upper, du):
    p_end, t63 = step_response(rig, upper.u0_v + du, t_end=20 * upper.T_s)
    assert (p_end - P0) / du == pytest.approx(upper.K_pa_per_v, rel=0.02)
    assert t63 == pytest.approx(upper.T_s, rel=0.02)


@pytest.mark.parametrize("du,K_notes,T_notes", [(+0.2, 1.87, 0.59), (-0.2, 2.68, 0.89)])
def test_large_steps_are_asymmetric_as_notes_say(rig, upper, du, K_notes, T_notes):
    p_end, t63 = step_response(rig, upper.u0_v + du, t_end=30 * upper.T_s)
    assert (p_end - P0) / du / KGF_CM2 == pytest.approx(K_notes, rel=0.02)
    assert t63 == pytest.approx(T_notes, rel=0.02)


# --------------------------------------------------------------------------- velocity compensation
def test_velocity_gain_sign_and_magnitude(rig, upper):
    # du_ff = (T/K) n p0 (dV/dt)/V with T/K = V/k1 = V/(n R T g): gain = p0 A / (R T g)
    g, _ = hand_g_f(rig, upper.u0_v)
    by_hand = P0 * rig.upper.area_m2 / (R_AIR * rig.gas.T * g)
    # the upper chamber shrinks as the strut extends (ds/dt > 0): its valve must let air out
    assert upper.velocity_gain_v_per_m_s < 0.0
    assert -upper.velocity_gain_v_per_m_s == pytest.approx(by_hand, rel=1e-9)
    # (0.7187 s / 217.6 kPa/V) * 1.2 * 532.8 kPa / 19 mm
    assert -upper.velocity_gain_v_per_m_s == pytest.approx(111.1, rel=1e-3)


@pytest.mark.parametrize("side", ["upper", "lower"])
@pytest.mark.parametrize("v", [+0.005, -0.005])  # keeps u0 + du above the 5 V centre
def test_velocity_feed_forward_cancels_volume_change(rig, side, v):
    chamber = getattr(rig, side)
    model = linearize_chamber(P0, rig.valve, rig.bleed, rig.gas, chamber)
    gas, V, dV = rig.gas, chamber.volume_m3, chamber.volume_rate(v)

    def dp_dt(u):
        q = net_mass_flow(u, P0, rig.valve, rig.bleed, gas)
        return pressure_rate(P0, q, V, dV, gas.n, gas.R, gas.T)

    uncompensated = dp_dt(model.u0_v)
    assert math.copysign(1.0, uncompensated) == -chamber.side * math.copysign(1.0, v)
    compensated = dp_dt(model.u0_v + model.velocity_gain_v_per_m_s * v)
    assert abs(compensated) < 1e-6 * abs(uncompensated)


# --------------------------------------------------------------------------- errors
def test_pressure_above_supply_is_rejected(rig):
    p_bad = rig.gas.p_s + 0.5 * KGF_CM2
    with pytest.raises(ValueError, match=r"cannot be held.*hold only") as err:
        work_point_input(p_bad, rig.valve, rig.bleed, rig.gas)
    assert f"{p_bad:.1f}" in str(err.value)
    with pytest.raises(ValueError, match="cannot be held"):
        linearize_chamber(p_bad, rig.valve, rig.bleed, rig.gas, rig.upper)


def test_reachable_range_in_message_is_right(rig):
    # fully open exhaust against the supply leak holds about 15 Pa above atmosphere
    with pytest.raises(ValueError) as err:
        work_point_input(P_ATM + 5.0, rig.valve, rig.bleed, rig.gas)
    lo, hi = (float(s) for s in str(err.value).split("hold only ")[1].split(" Pa")[0].split(".."))
    assert P_ATM + 5.0 < lo < P_ATM + 100.0
    assert P0 < hi < rig.gas.p_s
    assert work_point_input(lo + 1.0, rig.valve, rig.bleed, rig.gas) > 0.0
    assert work_point_input(hi - 1.0, rig.valve, rig.bleed, rig.gas) < 10.0
    with pytest.raises(ValueError):
        work_point_input(hi + 10.0, rig.valve, rig.bleed, rig.gas)


def test_integrating_chamber_is_rejected(rig):
    tight = replace(rig.valve, C_leak=0.0)
    # without bleed or leakage the valve at its centre holds every pressure: no static gain
    with pytest.raises(ValueError, match="bleed or .*leakage"):
        linearize_chamber(P0, tight, None, rig.gas, rig.upper)


def test_leakage_alone_gives_a_first_order_model(rig):
    model = linearize_chamber(P0, rig.valve, None, rig.gas, rig.upper)
    assert 5.0 < model.u0_v < 5.1
    assert model.K_pa_per_v > 0.0 and model.T_s > 0.0

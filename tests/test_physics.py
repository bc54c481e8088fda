"""Tests for hal.physics (the paper's Eqs. 1-13)."""

from __future__ import annotations

import ast
import math
from pathlib import Path

import pytest

from hal import physics as ph
from hal.physics import (
    KGF_CM2,
    L_PER_S_BAR,
    P_ATM,
    RHO0,
    T0,
    ChamberGeometry,
    Gas,
    Orifice,
    ProportionalValve,
    default_rig,
    effective_area,
    net_mass_flow,
    orifice_mass_flow,
    orifice_mass_flow_partials,
    phi,
    pressure_rate,
    spring_force,
    spring_pressures,
    spring_stiffness,
)

C1 = 1.0 * L_PER_S_BAR  # 1 l/(s bar)
T = 293.15


# --------------------------------------------------------------------------- Eq. 11
def test_phi_is_one_when_choked_and_at_critical_ratio():
    assert phi(0.0, 0.3) == 1.0
    assert phi(0.29, 0.3) == 1.0
    assert phi(0.3, 0.3) == 1.0


def test_phi_is_continuous_at_critical_ratio_and_zero_at_one():
    assert phi(0.3 + 1e-9, 0.3) == pytest.approx(1.0, abs=1e-12)
    assert phi(1.0, 0.3) == 0.0
    assert phi(1.0 - 1e-12, 0.3) == pytest.approx(0.0, abs=1e-5)


def test_phi_subsonic_value():
    # (0.65 - 0.3) / 0.7 = 0.5 -> sqrt(0.75)
    assert phi(0.65, 0.3) == pytest.approx(math.sqrt(0.75), rel=1e-12)


# --------------------------------------------------------------------------- Eqs. 7-10
def test_flow_is_zero_at_equal_pressures():
    assert orifice_mass_flow(5e5, 5e5, C1, 0.3, T) == 0.0


@pytest.mark.parametrize("p1,p2", [(6e5, 1e5), (6e5, 5e5), (2e5, 1.9e5), (1.2e5, 1.0e5)])
def test_flow_is_antisymmetric(p1, p2):
    q = orifice_mass_flow(p1, p2, C1, 0.3, T)
    assert q > 0.0
    assert orifice_mass_flow(p2, p1, C1, 0.3, T) == pytest.approx(-q, rel=1e-14)


def test_choked_flow_is_iso6358_value_and_independent_of_downstream():
    # 1 l/(s bar) at 6 bar abs: 6 l/s ANR = 6e-3 m^3/s * 1.185 kg/m^3
    q_a = orifice_mass_flow(6e5, 1.0e5, C1, 0.3, T0)
    q_b = orifice_mass_flow(6e5, 1.7e5, C1, 0.3, T0)
    assert q_a == pytest.approx(6e-3 * 1.185, rel=1e-12)
    assert q_b == q_a
    # subsonic: less than choked
    assert orifice_mass_flow(6e5, 3e5, C1, 0.3, T0) < q_a


def test_flow_scales_with_sqrt_of_temperature():
    q_cold = orifice_mass_flow(6e5, 1e5, C1, 0.3, T0)
    q_hot = orifice_mass_flow(6e5, 1e5, C1, 0.3, 4 * T0)
    assert q_hot == pytest.approx(q_cold / 2, rel=1e-12)


def test_iso6358_form_equals_paper_eq7_with_effective_area():
    b, R = 0.3, ph.R_AIR
    cA = effective_area(C1, b)
    for p_up, p_dn in [(6e5, 1e5), (6e5, 4.5e5)]:
        eq7 = p_up * (R * T) ** -0.5 * cA * (1 - b) ** 0.5 * phi(p_dn / p_up, b)
        assert orifice_mass_flow(p_up, p_dn, C1, b, T) == pytest.approx(eq7, rel=1e-12)


def test_sonic_conductance_conversion():
    assert ph.sonic_conductance(2.75) == pytest.approx(2.75e-8, rel=1e-15)


@pytest.mark.parametrize(
    "p1,p2",
    [(6e5, 1e5), (6e5, 4.5e5), (5.3e5, 6.9e5), (1.0e5, 5.3e5), (3e5, 2.5e5)],
)
def test_orifice_partials_match_finite_differences(p1, p2):
    b = 0.3
    q, d1, d2 = orifice_mass_flow_partials(p1, p2, C1, b, T)
    h = 1.0
    assert q == pytest.approx(orifice_mass_flow(p1, p2, C1, b, T), rel=1e-14)
    fd1 = (orifice_mass_flow(p1 + h, p2, C1, b, T) - orifice_mass_flow(p1 - h, p2, C1, b, T)) / (2 * h)
    fd2 = (orifice_mass_flow(p1, p2 + h, C1, b, T) - orifice_mass_flow(p1, p2 - h, C1, b, T)) / (2 * h)
    scale = C1 * RHO0  # kg/(s Pa) at unit phi
    assert d1 == pytest.approx(fd1, rel=1e-6, abs=1e-9 * scale)
    assert d2 == pytest.approx(fd2, rel=1e-6, abs=1e-9 * scale)


def test_orifice_partials_singular_at_zero_drop():
    assert orifice_mass_flow_partials(5e5, 5e5, C1, 0.3, T) == (0.0, math.inf, -math.inf)
    assert orifice_mass_flow_partials(5e5, 5e5, 0.0, 0.3, T) == (0.0, 0.0, 0.0)


# --------------------------------------------------------------------------- valve, Eqs. 5-6
@pytest.fixture
def valve() -> ProportionalValve:
    return ProportionalValve(C_max=2.75e-8, b=0.3, C_leak=1e-10)


def test_valve_conductances_at_0_5_10_volts(valve):
    cs, ce = valve.conductances(0.0)
    assert (cs, ce) == (pytest.approx(1e-10), pytest.approx(2.75e-8 + 1e-10))
    assert valve.conductances(5.0) == (pytest.approx(1e-10), pytest.approx(1e-10))
    cs, ce = valve.conductances(10.0)
    assert (cs, ce) == (pytest.approx(2.75e-8 + 1e-10), pytest.approx(1e-10))
    cs, ce = valve.conductances(7.5)
    assert cs == pytest.approx(0.5 * 2.75e-8 + 1e-10)
    assert valve.conductances(12.0) == valve.conductances(10.0)
    assert valve.conductances(-3.0) == valve.conductances(0.0)


def test_valve_fills_below_supply_and_reverses_above_it(valve):
    p_s, p_a = 6.9e5, P_ATM
    assert valve.mass_flow(10.0, 3e5, p_s, p_a, T) > 0.0
    assert valve.mass_flow(10.0, 6.8e5, p_s, p_a, T) > 0.0
    # chamber above supply: the supply edge flows backwards, the chamber empties
    assert valve.mass_flow(10.0, 7.5e5, p_s, p_a, T) < 0.0


def test_valve_empties_above_atmosphere_and_reverses_below_it(valve):
    p_s, p_a = 6.9e5, P_ATM
    assert valve.mass_flow(0.0, 3e5, p_s, p_a, T) < 0.0
    assert valve.mass_flow(0.0, 1.02e5, p_s, p_a, T) < 0.0
    assert valve.mass_flow(0.0, 0.9e5, p_s, p_a, T) > 0.0


def test_valve_mass_flow_is_supply_minus_exhaust_edge(valve):
    p_s, p_a, p = 6.9e5, P_ATM, 5.3e5
    cs, ce = valve.conductances(3.0)
    expected = orifice_mass_flow(p_s, p, cs, 0.3, T) - orifice_mass_flow(p, p_a, ce, 0.3, T)
    assert valve.mass_flow(3.0, p, p_s, p_a, T) == pytest.approx(expected, rel=1e-14)


@pytest.mark.parametrize("u", [0.5, 3.0, 6.0, 9.5])
@pytest.mark.parametrize("p", [1.5e5, 5.3e5, 6.5e5])
def test_valve_derivatives_match_finite_differences(valve, u, p):
    p_s, p_a = 6.9e5, P_ATM
    du, dp = 1e-4, 1.0
    fd_u = (valve.mass_flow(u + du, p, p_s, p_a, T) - valve.mass_flow(u - du, p, p_s, p_a, T)) / (2 * du)
    fd_p = (valve.mass_flow(u, p + dp, p_s, p_a, T) - valve.mass_flow(u, p - dp, p_s, p_a, T)) / (2 * dp)
    assert valve.dmass_flow_du(u, p, p_s, p_a, T) == pytest.approx(fd_u, rel=1e-6)
    assert valve.dmass_flow_dp(u, p, p_s, p_a, T) == pytest.approx(fd_p, rel=1e-5)


def test_valve_du_is_zero_outside_command_range(valve):
    assert valve.dmass_flow_du(10.5, 5e5, 6.9e5, P_ATM, T) == 0.0
    assert valve.dmass_flow_du(-0.5, 5e5, 6.9e5, P_ATM, T) == 0.0


def test_bleed_empties_chamber_and_derivative_matches_fd():
    bleed = Orifice(C=0.533e-8, b=0.45)
    p = 5.3e5
    assert bleed.mass_flow(p, P_ATM, T) == pytest.approx(-orifice_mass_flow(p, P_ATM, 0.533e-8, 0.45, T))
    assert bleed.mass_flow(p, P_ATM, T) < 0.0
    fd = (bleed.mass_flow(p + 1, P_ATM, T) - bleed.mass_flow(p - 1, P_ATM, T)) / 2
    assert bleed.dmass_flow_dp(p, P_ATM, T) == pytest.approx(fd, rel=1e-6)


def test_net_mass_flow_adds_optional_bleed(valve):
    gas = Gas(p_s=6.9e5, p_a=P_ATM, T=T, n=1.2)
    bleed = Orifice(C=0.533e-8, b=0.45)
    p = 5.3e5
    v_only = valve.mass_flow(6.0, p, gas.p_s, gas.p_a, gas.T)
    assert net_mass_flow(6.0, p, valve, None, gas) == v_only
    with_bleed = v_only + bleed.mass_flow(p, gas.p_a, gas.T)
    assert net_mass_flow(6.0, p, valve, bleed, gas) == pytest.approx(with_bleed, rel=1e-14)


@pytest.mark.parametrize(
    "kwargs",
    [
        dict(C_max=0.0, b=0.3, C_leak=0.0),
        dict(C_max=1e-8, b=1.0, C_leak=0.0),
        dict(C_max=1e-8, b=0.3, C_leak=-1e-9),
        dict(C_max=1e-8, b=0.3, C_leak=0.0, u_centre=10.0),
    ],
)
def test_valve_rejects_bad_parameters(kwargs):
    with pytest.raises(ValueError):
        ProportionalValve(**kwargs)


def test_gas_and_geometry_reject_bad_parameters():
    with pytest.raises(ValueError, match="p_s"):
        Gas(p_s=P_ATM, p_a=P_ATM, T=T, n=1.2)
    with pytest.raises(ValueError, match="side"):
        ChamberGeometry(area_m2=1e-3, volume_m3=1e-4, side=0)


# --------------------------------------------------------------------------- Eqs. 12-13
def test_chamber_geometry_volume_and_rate():
    # s is the strut's extension: the lower chamber (side +1) grows, the upper (-1) shrinks
    lo = ChamberGeometry(area_m2=2e-3, volume_m3=4e-5, side=+1)
    up = ChamberGeometry(area_m2=2e-3, volume_m3=4e-5, side=-1)
    assert up.half_length_m == pytest.approx(0.02)
    assert lo.volume(0.005) == pytest.approx(5e-5)
    assert up.volume(0.005) == pytest.approx(3e-5)
    assert lo.volume_rate(0.1) == pytest.approx(2e-4)
    assert up.volume_rate(0.1) == pytest.approx(-2e-4)


def test_pressure_rate_sign_under_piston_motion():
    rig = default_rig()
    p, V, v = 5.3e5, rig.upper.volume_m3, 0.05
    n, R, Tg = rig.gas.n, rig.gas.R, rig.gas.T
    up = pressure_rate(p, 0.0, V, rig.upper.volume_rate(v), n, R, Tg)
    lo = pressure_rate(p, 0.0, V, rig.lower.volume_rate(v), n, R, Tg)
    expected = n * p * rig.upper.area_m2 * v / V
    assert up == pytest.approx(+expected, rel=1e-12)  # the strut extends: the upper chamber is compressed
    assert lo == pytest.approx(-expected, rel=1e-12)  # the lower expands: its pressure falls


def test_pressure_rate_from_flow():
    q, V = 1e-4, 1e-3
    assert pressure_rate(5e5, q, V, 0.0, 1.2, 287.05, 293.15) == pytest.approx(1.2 * 287.05 * 293.15 * q / V)


# --------------------------------------------------------------------------- Eqs. 1-4
def test_spring_pressures_follow_pv_n():
    n, l0, p0 = 1.2, 0.019, 5.3e5
    pu, pd = spring_pressures(0.004, p0, p0, l0, l0, n)   # extended by 4 mm
    assert pu * (l0 - 0.004) ** n == pytest.approx(p0 * l0**n, rel=1e-12)
    assert pd * (l0 + 0.004) ** n == pytest.approx(p0 * l0**n, rel=1e-12)
    assert pd < p0 < pu
    assert spring_pressures(0.0, p0, 4e5, l0, 0.02, n) == (p0, 4e5)


@pytest.mark.parametrize("n,l0_mm", [(1.2, 19.0), (1.0, 17.6), (1.4, 20.4)])
def test_fig3_stiffness_ratio_at_4mm(n, l0_mm):
    l0, p0, A = l0_mm * 1e-3, 4.4 * KGF_CM2 + P_ATM, 1.106e-3 / 0.019
    k0 = spring_stiffness(0.0, p0, p0, l0, l0, A, A, n)
    k4 = spring_stiffness(0.004, p0, p0, l0, l0, A, A, n)
    assert k0 == pytest.approx(2 * n * p0 * A / l0, rel=1e-12)
    assert k4 / k0 == pytest.approx(1.17, rel=0.01)


def test_fig3_ratio_depends_on_half_length():
    # guard the test above: a clearly different l0 does not give 1.17
    n, p0, A = 1.2, 5.3e5, 0.05
    k0 = spring_stiffness(0.0, p0, p0, 0.030, 0.030, A, A, n)
    ratio = spring_stiffness(0.004, p0, p0, 0.030, 0.030, A, A, n) / k0
    assert ratio < 1.10


def test_stiffness_is_derivative_of_force():
    args = (5.3e5, 4.1e5, 0.019, 0.023, 5.8e-2, 4.9e-2, 1.3)
    for s in (-0.006, 0.0, 0.003, 0.008):
        h = 1e-6
        fd = (spring_force(s + h, *args) - spring_force(s - h, *args)) / (2 * h)
        assert spring_stiffness(s, *args) == pytest.approx(-fd, rel=1e-7)   # k = -dF/ds: restoring
        assert spring_stiffness(s, *args) > 0


def test_spring_force_is_eq3():
    pu, pd = spring_pressures(0.002, 5.3e5, 4.1e5, 0.019, 0.023, 1.3)
    assert spring_force(0.002, 5.3e5, 4.1e5, 0.019, 0.023, 5.8e-2, 4.9e-2, 1.3) == pytest.approx(
        pd * 4.9e-2 - pu * 5.8e-2, rel=1e-14
    )


# --------------------------------------------------------------------------- default rig
def test_default_rig_matches_notes():
    rig = default_rig()
    assert rig.gas.p_s == pytest.approx(6 * KGF_CM2 + P_ATM)
    assert rig.gas.p_a == P_ATM and rig.gas.n == 1.2 and rig.gas.T == 293.15
    assert rig.valve.C_max == pytest.approx(2.75e-8) and rig.valve.b == 0.30
    assert rig.valve.C_leak == pytest.approx(1e-10)
    assert (rig.valve.u_min, rig.valve.u_centre, rig.valve.u_max) == (0.0, 5.0, 10.0)
    assert rig.bleed.C == pytest.approx(0.533e-8) and rig.bleed.b == 0.45
    for ch, side in ((rig.upper, -1), (rig.lower, 1)):
        assert ch.volume_m3 == pytest.approx(1.106e-3)
        assert ch.half_length_m == pytest.approx(0.019, rel=1e-12)
        assert ch.side == side


def test_physics_imports_only_stdlib():
    """The float functions the real-time sim calls need nothing but the standard library;
    numpy is imported only inside the array forms (the lockstep sweep's), when called."""
    tree = ast.parse(open(ph.__file__, encoding="utf-8").read())
    top = [node for node in tree.body if isinstance(node, (ast.Import, ast.ImportFrom))]
    imported = {a.name for node in top if isinstance(node, ast.Import) for a in node.names}
    imported |= {node.module for node in top if isinstance(node, ast.ImportFrom)}
    assert imported == {"__future__", "math", "dataclasses"}
    inner = {a.name for node in ast.walk(tree) if isinstance(node, ast.Import) and node not in top
             for a in node.names}
    assert inner == {"numpy"}
    users = {f.name for f in ast.walk(tree) if isinstance(f, ast.FunctionDef)
             and any(isinstance(n, ast.Import) for n in ast.walk(f))}
    assert users == {"orifice_mass_flow_array", "valve_conductances_array"}
    assert set(ph.__all__) <= set(dir(ph))


# --------------------------------------------------------------------------- config/paper.yaml
def test_the_paper_rig_file_has_the_papers_chambers_fig3_ratio_k_and_t():
    """#20 item 1: config/paper.yaml is the paper's rig as NOTES.md reconstructs it: on the
    file itself, each chamber's geometry gives Fig. 3's stiffness ratio (1.17 at 4 mm) and
    linearises to K = 2.22 kgf/cm^2/V, T = 0.7191 s at 4.4 kgf/cm^2 gauge (config/sim.yaml,
    the isolation strut, does not: its ratio is about 1.03)."""
    from rtctl.config import load_rig
    from rtctl.plant import chamber_models, geometry_of

    ROOT = Path(__file__).resolve().parents[1]

    def ratio(path):
        cfg = load_rig(path)
        g = geometry_of(cfg, "lower")
        p0 = cfg.chambers["lower"].work_point
        l0 = g.half_length_m
        return spring_stiffness(0.004, p0, p0, l0, l0, g.area_m2, g.area_m2, cfg.gas.n) / \
            spring_stiffness(0.0, p0, p0, l0, l0, g.area_m2, g.area_m2, cfg.gas.n)

    paper = ROOT / "config" / "paper.yaml"
    assert ratio(paper) == pytest.approx(1.17, rel=0.01)
    assert ratio(ROOT / "config" / "sim.yaml") < 1.05
    cfg = load_rig(paper)
    assert cfg.strut is None and cfg.payload_velocity is None           # the paper's rig: no payload
    for name, m in chamber_models(cfg).items():
        assert m.K_pa_per_v / KGF_CM2 == pytest.approx(2.22, rel=0.01), name
        assert m.T_s == pytest.approx(0.7191, rel=0.01), name


def test_the_array_forms_give_the_scalar_functions_floats_bit_for_bit(valve):
    """hal.physics' array forms (the lockstep sweep's) against its float functions (the
    sim's), element by element: equal, not close, over choked, subsonic and reversed flow,
    no drop, and commands past both ends of the range."""
    import numpy as np

    rng = np.random.default_rng(7)
    p_s, p_a, T = 6.0 * KGF_CM2 + P_ATM, P_ATM, 293.15
    p = np.concatenate([rng.uniform(5e4, 8e5, 400), [p_s, p_a, 1.0, p_s * 1.01, p_a * 0.5]])
    u = np.concatenate([rng.uniform(-2.0, 12.0, 400), [5.0, 0.0, 10.0, -1.0, 11.0]])
    c_s, c_e = ph.valve_conductances_array(u, C_max=valve.C_max, C_leak=valve.C_leak, u_min=valve.u_min,
                                           u_max=valve.u_max, u_centre=valve.u_centre)
    assert list(zip(c_s.tolist(), c_e.tolist())) == [valve.conductances(float(a)) for a in u]
    # Eqs. 5-6 as hal.sim.LockstepSim composes them: supply edge in, exhaust edge out
    q = ph.orifice_mass_flow_array(p_s, p, c_s, valve.b, T) - ph.orifice_mass_flow_array(p, p_a, c_e, valve.b, T)
    assert q.tolist() == [valve.mass_flow(float(a), float(b), p_s, p_a, T) for a, b in zip(u, p)]
    p2 = np.concatenate([rng.uniform(5e4, 8e5, 400), p[400:]])
    C = rng.uniform(0.0, 3e-8, p.size)
    for b in (0.3, 0.45, 0.0):
        got = ph.orifice_mass_flow_array(p, p2, C, b, T)
        assert got.tolist() == [orifice_mass_flow(float(x), float(y), float(c), b, T) for x, y, c in zip(p, p2, C)]
    same = ph.orifice_mass_flow_array(p, p, C, 0.3, T)
    assert not same.any()                                       # no drop, no flow

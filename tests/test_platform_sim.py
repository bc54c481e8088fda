"""The platform in the sim (hal.platform): a rigid payload in six axes on eight of today's struts.

The oracles are the test's own: the static strut forces from numpy's lstsq (the minimum-norm
J^T tau = weight) and the chamber pressures from Eq. 3; the strut physics and the 1-DOF payload
from today's hal.rig.SimRig; the small-motion Jacobian from the joints; the vertical mode
from Eq. 4's stiffness with the preload's geometric term; Euler's equations' invariants.
"""

from __future__ import annotations

import math
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from hal.excitation import sine
from hal.physics import KGF_CM2, P_ATM, net_mass_flow
from hal.platform import (Accelerometer, Payload, PlatformParameters, PlatformRig, PlatformSensors, PlatformStrut,
                          jacobian, rotation_matrix)
from hal.strut import strut_stiffness
from rtctl.config import load_rig
from rtctl.plant import chamber_models, sensor_models_of, sim_rig

SIM_YAML = Path(__file__).resolve().parents[1] / "config" / "sim.yaml"
P0 = 4.4 * KGF_CM2 + P_ATM          # config/sim.yaml's work point, Pa abs
COM = np.array([0.03, -0.02, 0.45])   # off the axis: the struts' static forces differ
INERTIA = np.array([[60.0, 2.0, -1.5], [2.0, 55.0, 1.0], [-1.5, 1.0, 90.0]])   # kg m^2, with products


@pytest.fixture(scope="module")
def cfg():
    return load_rig(SIM_YAML)


@pytest.fixture(scope="module")
def strut_rig(cfg):
    """Today's strut (config/sim.yaml) as hal.rig.SimRig has it: its chambers, gas, mechanics."""
    u0 = chamber_models(cfg)["lower"].u0_v
    return sim_rig(cfg, p_init_pa=P0, u_init_v=u0, free=True), u0


class Still:
    """A base-motion object of the six-axis interface at a constant pose (m, rad)."""

    def __init__(self, pose=(0.0,) * 6) -> None:
        self.pose, self.zero = np.array(pose, dtype=float), np.zeros(6)

    def state(self, t):
        return self.pose, self.zero, self.zero


class SixAxisSine:
    """A base-motion object moving in all six axes at once: sines of amplitudes ``amp`` (m, rad)
    at ``f_hz``, phases apart, with exact derivatives."""

    def __init__(self, amp, f_hz: float) -> None:
        self.amp, self.w = np.array(amp, dtype=float), 2.0 * math.pi * f_hz
        self.phase = np.arange(6) * 0.7

    def state(self, t):
        arg = self.w * t + self.phase
        return (self.amp * np.sin(arg), self.amp * self.w * np.cos(arg), -self.amp * self.w ** 2 * np.sin(arg))


class OneAxis:
    """Today's one-axis hal.excitation.BaseMotion along one of the six axes."""

    def __init__(self, motion, axis: int) -> None:
        self.motion, self.axis = motion, axis

    def state(self, t):
        out = (np.zeros(6), np.zeros(6), np.zeros(6))
        for o, x in zip(out, self.motion.state(t)):
            o[self.axis] = x
        return out


def octo_joints(rb=0.45, rp=0.30, h=0.35):
    """Four pairs of struts around two rings (Liu, Zheng & Huang's octo-strut layout): base ring
    radius rb, payload ring rp at height h, each pair mirror-symmetric about its azimuth."""
    a, b = [], []
    for k in range(4):
        az = math.radians(45 + 90 * k)
        for sg in (1, -1):
            ta, tb = az + sg * math.radians(25), az - sg * math.radians(10)
            a.append([rb * math.cos(ta), rb * math.sin(ta), 0.0])
            b.append([rp * math.cos(tb), rp * math.sin(tb), h])
    return np.array(a), np.array(b)


def holding_command(valve, bleed, gas, p: float) -> float:
    """The valve command (V) whose flow balances the bleed at pressure p (bisection on
    hal.physics.net_mass_flow): the chamber then holds p."""
    lo, hi = valve.u_min, valve.u_max
    for _ in range(100):
        mid = 0.5 * (lo + hi)
        if net_mass_flow(mid, p, valve, bleed, gas) > 0.0:
            hi = mid
        else:
            lo = mid
    return 0.5 * (lo + hi)


def platform(strut_rig, *, mass=600.0, com=COM, inertia=INERTIA, joints=None, g=None, **strut_kw):
    """Eight of today's struts under a payload, the chambers at the pressures that carry it:
    the minimum-norm strut forces of J^T tau = the weight wrench (numpy lstsq), the upper
    chamber at the work point and the lower one from Eq. 3, each valve at the command that
    holds its chamber's pressure. Returns (params, tau)."""
    rig, _ = strut_rig
    ch = {c.name: c for c in rig.chambers}
    lo, up, mech = ch["lower"], ch["upper"], rig.strut
    a, b = octo_joints() if joints is None else joints
    n = len(a)
    g = mech.g if g is None else g
    J = jacobian(a, b, com)
    tau = np.linalg.lstsq(J.T, np.array([0.0, 0.0, mass * g, 0.0, 0.0, 0.0]), rcond=None)[0]
    A_d, A_u, p_a = lo.geometry.area_m2, up.geometry.area_m2, rig.gas.p_a
    p_d = p_a + (tau + (P0 - p_a) * A_u) / A_d        # Eq. 3 in gauge: tau = (p_d - p_a) A_d - (p_u - p_a) A_u
    p = np.array([p_d, np.full(n, P0)])
    kw = dict(damping_n_s_per_m=mech.damping_n_s_per_m, stroke_limit_m=mech.stroke_limit_m)
    kw.update(strut_kw)
    valve_lo, valve_up = kw.pop("valve_lower", lo.valve), kw.pop("valve_upper", up.valve)
    bleed = kw.pop("bleed", lo.bleed)
    struts = tuple(PlatformStrut(f"s{i + 1}", lo.geometry, up.geometry, valve_lo, valve_up, bleed, **kw)
                   for i in range(n))
    u = np.array([[holding_command(valve_lo, bleed, rig.gas, x) for x in p[0]],
                  [holding_command(valve_up, bleed, rig.gas, x) for x in p[1]]])
    params = PlatformParameters(a, b, struts, Payload(mass, inertia, com), rig.gas, p, u, g=g,
                                accelerometers=(Accelerometer("payload_x", "payload", [0.25, 0.1, 0.4], [1, 0, 0]),
                                                Accelerometer("base_z", "base", [0.4, 0.0, 0.0], [0, 0, 1])))
    return params, tau


def make_rig(strut_rig, params, base=None, **kw) -> PlatformRig:
    rig, _ = strut_rig
    return PlatformRig(params, step_s=rig.step_s, valve_time_constant_s=rig.tau_v, base=base, **kw)


# --------------------------------------------------------------------------- at rest
def test_on_the_min_norm_forces_at_their_pressures_the_payload_stays_still(strut_rig):
    """At rest on the chamber pressures that Eq. 3 gives for the minimum-norm strut forces
    (lstsq of J^T tau = weight, the COM off the axis so that the forces differ), with each
    valve at the command that holds its chamber, the payload does not move: over 2 s its pose
    stays within 1e-7 m / 1e-7 rad and every chamber within 1 Pa of where it started."""
    params, tau = platform(strut_rig)
    assert np.ptp(tau) > 10.0                                       # the forces really differ
    rig = make_rig(strut_rig, params, base=Still())
    p0 = rig.p.copy()
    for _ in range(2000):
        rig.advance(1e-3)
    assert np.abs(rig.pose()).max() < 1e-7, rig.pose()
    assert np.abs(rig.stroke_m).max() < 1e-7
    assert np.abs(rig.p - p0).max() < 1.0
    assert np.allclose(rig.force_n, tau, rtol=1e-6, atol=1e-3)      # the struts carry the min-norm forces


# --------------------------------------------------------------------------- one strut = today's strut
def _one_strut_against_simrig(cfg, strut_rig, step_s: float):
    """One vertical strut whose top joint is the payload's centre of mass, and today's
    hal.rig.SimRig of the same strut, both at ``step_s``, under the same base sine along z
    and the same valve steps for 2 s: the largest differences of stroke (m), both pressures
    (Pa), the geophone and the stroke rate (m/s), the largest stroke, and the platform's
    sideways/turned pose."""
    rig0, u0 = strut_rig
    models = sensor_models_of(cfg)
    strut = sim_rig(cfg, p_init_pa=P0, u_init_v=u0, free=True, base=sine(2.0, 3.0, 4.0, step_s=rig0.step_s))
    strut = type(strut)(strut.chambers, strut.gas, step_s=step_s, valve_time_constant_s=strut.tau_v,
                        strut=strut.strut, base=strut.base, sensors=models)
    ch = {c.name: c for c in strut.chambers}
    lo, up, mech = ch["lower"], ch["upper"], strut.strut
    il, iu = [c.name for c in strut.chambers].index("lower"), [c.name for c in strut.chambers].index("upper")
    one = PlatformStrut("s1", lo.geometry, up.geometry, lo.valve, up.valve, lo.bleed, mech.damping_n_s_per_m,
                        mech.stroke_limit_m, mech.stop_stiffness_n_per_m, mech.stop_damping_n_s_per_m)
    params = PlatformParameters([[0.0, 0.0, 0.0]], [[0.0, 0.0, 0.3]], (one,),
                                Payload(mech.payload_kg, np.eye(3), [0.0, 0.0, 0.3]), strut.gas,
                                [[P0], [P0]], [[u0], [u0]], g=mech.g)
    plat = PlatformRig(params, step_s=step_s, valve_time_constant_s=strut.tau_v,
                       base=OneAxis(sine(2.0, 3.0, 4.0, step_s=rig0.step_s), 2), sensors=models)
    geo_offset = models["payload_velocity"].offset
    worst, stroke = np.zeros(5), 0.0
    geophone = lambda: strut.sensor_value("payload_velocity") - geo_offset - plat.geophone_velocity()[0]
    for k in range(2000):
        if k % 500 == 0:
            u = u0 + (0.3 if (k // 500) % 2 else -0.2)
            strut.u_cmd[:] = [u, u]
            plat.u_cmd[:] = u
        strut.advance(1e-3)
        plat.advance(1e-3)
        worst = np.maximum(worst, [abs(strut.s_m - plat.stroke_m[0]), abs(strut.p[il] - plat.p[0, 0]),
                                   abs(strut.p[iu] - plat.p[1, 0]), abs(geophone()),
                                   abs(strut.v_m_s - plat.stroke_rate_m_s[0])])
        stroke = max(stroke, abs(strut.s_m))
    return worst, stroke, np.abs(plat.pose()[[0, 1, 3, 4, 5]]).max()


def test_one_vertical_strut_under_its_centre_of_mass_is_todays_strut_sim(cfg, strut_rig):
    """One vertical strut whose top joint is the payload's centre of mass is a 1-DOF strut:
    under the same base sine (today's BaseMotion along z) and the same valve steps, its stroke,
    both chamber pressures, its stroke rate and its geophone (config/sim.yaml's 1 Hz one)
    follow hal.rig.SimRig's, and the payload neither turns nor moves sideways. The two
    integrate the same equations by different schemes (the platform's chambers take each
    step's volume change exactly, SimRig's strut by its stroke rate at the step's start), so
    they agree to the schemes' first-order error, not to rounding: at the sim's 0.5 ms step
    within 0.2 mm of the 13 mm stroke, 1 kPa, 3 mm/s of geophone and of stroke rate
    (measured 0.11 mm, 0.50 / 0.26 kPa, 1.6 / 1.7 mm/s), and at half the step every
    difference half (0.4-0.6 of it: measured 0.50; a physics difference, a bleed or a damper
    wrong, would not shrink with the step)."""
    rig0, _ = strut_rig
    coarse, stroke, sideways = _one_strut_against_simrig(cfg, strut_rig, rig0.step_s)
    fine, _, sideways_fine = _one_strut_against_simrig(cfg, strut_rig, rig0.step_s / 2)
    assert stroke > 1e-2                                             # it did move
    assert np.all(coarse < [2e-4, 1e3, 1e3, 3e-3, 3e-3]), coarse
    assert np.all((0.4 < fine / coarse) & (fine / coarse < 0.6)), fine / coarse
    assert sideways == 0.0 and sideways_fine == 0.0


# --------------------------------------------------------------------------- kinematics
def _stroke_at(strut_rig, params, X=None, base_pose=None):
    rig = make_rig(strut_rig, params, base=Still(base_pose if base_pose is not None else (0.0,) * 6))
    rig.displace(np.zeros(6) if X is None else X)
    return rig.stroke_m.copy()


def test_exact_strut_lengths_equal_j_dx_to_first_order_and_how_far_apart_at_the_stroke_limit(strut_rig):
    """The sim's exact strut lengths against the small-motion dl = J dX (J about the centre of
    mass, rows [s_i, (b_i - c) x s_i]): for the payload displaced by dX, and for the base
    displaced (dl = -J_a dX_b, rows [s_i, a_i x s_i]), the difference is second order (a
    tenth of the motion: a hundredth of the difference) and below 1e-9 m at 1e-5 m/rad. At a
    15 mm stroke (config/sim.yaml's vent limit), each axis alone, the difference is what a
    user must expect of J: measured 0.76 mm (5.1 % of the stroke) in x and y, 0.14 mm (0.96 %)
    in z, 0.56 / 0.54 / 0.70 mm (3.7 / 3.6 / 4.6 %) in rx / ry / rz; held to those within a
    tenth."""
    params, _ = platform(strut_rig)
    a, b = params.base_joints_m, params.payload_joints_m
    J, Ja = jacobian(a, b, COM), jacobian(a, b, np.zeros(3))
    Ja[:, 3:] = np.cross(a, Ja[:, :3])
    rng = np.random.default_rng(3)
    d = rng.normal(size=6)
    d /= np.linalg.norm(d)
    for jac, payload in ((J, True), (-Ja, False)):
        err = []
        for eps in (1e-5, 1e-4):
            X = eps * d
            s = _stroke_at(strut_rig, params, X=X) if payload else _stroke_at(strut_rig, params, base_pose=X)
            err.append(np.abs(s - jac @ X).max())
        assert err[0] < 1e-9, err
        assert 60.0 < err[1] / err[0] < 140.0, err                  # second order: x10 motion, x100 error
    # At the vent limit's stroke: each axis alone, scaled so that the largest stroke is 15 mm.
    rel = []
    for k in range(6):
        e = np.zeros(6)
        e[k] = 1.0
        X = e * 0.015 / np.abs(J @ e).max()
        s = _stroke_at(strut_rig, params, X=X)
        rel.append(np.abs(s - J @ X).max() / 0.015)
    measured = [0.0508, 0.0508, 0.0096, 0.0374, 0.0363, 0.0464]
    assert np.allclose(rel, measured, rtol=0.1), rel


def test_the_stroke_rate_and_geophone_are_the_joint_velocities_along_the_axes(strut_rig):
    """Moving, the stroke rate each strut reports is the time derivative of its stroke, and
    each geophone (no resonance here) reads the payload's velocity along the strut's current
    axis at its top joint: both against central differences of the sim's own positions
    (the payload ringing after a push in all six axes), to 1e-3 of the speed."""
    params, _ = platform(strut_rig)
    rig = make_rig(strut_rig, params, base=SixAxisSine([1e-3, -1e-3, 5e-4, 1e-3, 2e-3, -1e-3], 3.0))
    rig.displace([0.002, -0.001, 0.003, 0.004, -0.003, 0.005])
    for _ in range(1100):
        rig.advance(1e-3)
    h = 1e-5
    joints = lambda r: np.array(r.c) + (r.R @ (params.payload_joints_m - COM).T).T
    s0, b0, e = rig.stroke_m.copy(), joints(rig), rig.axis.copy()
    ds, vj = rig.stroke_rate_m_s.copy(), rig.geophone_velocity().copy()
    rig.step_s = h
    rig.advance(h)
    s1, b1 = rig.stroke_m.copy(), joints(rig)
    assert np.abs(ds).max() > 1e-3
    assert np.allclose((s1 - s0) / h, ds, atol=1e-3 * np.abs(ds).max())
    assert np.allclose(np.sum(e * (b1 - b0) / h, axis=1), vj, atol=1e-3 * np.abs(vj).max())


# --------------------------------------------------------------------------- what a user would notice
def test_the_vertical_mode_rings_at_sqrt_k_over_m_with_the_preloads_geometric_stiffness(strut_rig):
    """Pushed 1 mm up and let go, the symmetric platform (centre of mass on its axis) rings in z
    at sqrt(K_zz / m) / 2 pi within 0.5 % (measured 0.012 %; 0.003 % with the old scheme),
    where K_zz = sum k_i e_iz^2 - sum f_i / l_i (1 - e_iz^2): Eq. 4's stiffness along each
    strut plus the geometric stiffness of its preload (inclined struts in compression soften
    the platform). The small-motion J^T diag(k) J alone is 4 % off."""
    params, tau = platform(strut_rig, com=np.array([0.0, 0.0, 0.45]), inertia=np.diag([60.0, 60.0, 90.0]))
    rig = make_rig(strut_rig, params, base=Still())
    ch = {c.name: c for c in strut_rig[0].chambers}
    k = np.array([strut_stiffness(pd, pu, ch["lower"].geometry, ch["upper"].geometry, params.gas.n)
                  for pd, pu in params.p_init_pa.T])
    L = params.payload_joints_m - params.base_joints_m
    l0 = np.linalg.norm(L, axis=1)
    ez = L[:, 2] / l0
    Kzz = np.sum(k * ez ** 2) - np.sum(tau / l0 * (1.0 - ez ** 2))
    f_pred = math.sqrt(Kzz / params.payload.mass_kg) / (2.0 * math.pi)
    f_jkj = math.sqrt(np.sum(k * ez ** 2) / params.payload.mass_kg) / (2.0 * math.pi)
    rig.displace([0.0, 0.0, 0.001, 0.0, 0.0, 0.0])
    z = []
    for _ in range(4000):
        rig.advance(1e-3)
        z.append(rig.c[2] - 0.45)
    z = np.array(z) - np.mean(z[-1000:])
    up = np.flatnonzero((z[:-1] < 0.0) & (z[1:] >= 0.0))
    t_up = (up + z[up] / (z[up] - z[up + 1])) * 1e-3                # interpolated upward zero crossings
    f_meas = (len(t_up) - 1) / (t_up[-1] - t_up[0])
    assert len(t_up) >= 6
    assert f_meas == pytest.approx(f_pred, rel=0.005), (f_meas, f_pred, f_jkj)
    assert abs(f_jkj / f_pred - 1.0) > 0.03
    assert np.abs(rig.pose()[[0, 1, 3, 4, 5]]).max() < 1e-9        # z alone: the symmetry holds it


def test_vented_the_payload_comes_down_on_its_end_stops_and_they_hold(strut_rig):
    """Every valve at 0 V (the vent): the chambers empty, the payload comes down onto the lower
    stops and rests there. No stroke ever passes -stroke_limit by more than 5 mm (the landing
    from the work point, measured 3.2 mm), every strut ends on its stop no deeper than twice an
    eighth of the weight over the stop's stiffness, and over the last half second the payload
    moves less than 0.1 mm."""
    params, tau = platform(strut_rig)
    rig = make_rig(strut_rig, params, base=Still())
    rig.u_cmd[:] = 0.0
    st = params.struts[0]
    lim, k_stop = st.stroke_limit_m, st.stop_stiffness_n_per_m
    share = params.payload.mass_kg * params.g / len(params.struts) / k_stop
    lowest = 0.0
    for k in range(3000):
        rig.advance(1e-3)
        lowest = min(lowest, float(rig.stroke_m.min()))
        if k == 2499:
            late = rig.pose()
    assert -lim - 0.005 < lowest < -lim, lowest                       # the landing: measured 3.2 mm past
    assert np.all(rig.stroke_m < -lim)                                 # all eight on their stops
    assert np.all(-lim - rig.stroke_m < 2.0 * share)                   # resting: the contact's depth
    assert np.abs(rig.pose() - late).max() < 1e-4
    assert np.abs(rig.p - P_ATM).max() < 0.05 * KGF_CM2


def test_with_struts_through_the_centre_of_mass_a_tumbling_payload_keeps_its_angular_momentum(strut_rig):
    """Newton-Euler with the inertia rotated to the base frame: every strut's top joint at the
    centre of mass (their forces make no moment about it), no gravity, the chambers sealed
    (valves closed, no leak, no bleed) at pressures that leave each strut without force, a
    payload with products of inertia spun about a skew axis and pushed off centre: over 2 s
    its angular momentum R I_c R^T w stays within 1e-9 of its start, its rotational energy
    within 1e-3 and its attitude orthonormal to 1e-12."""
    rig0, _ = strut_rig
    closed = replace(rig0.chambers[0].valve, C_leak=0.0)
    a, _ = octo_joints()
    params, _ = platform(strut_rig, joints=(a, np.tile(COM, (8, 1))), g=0.0, valve_lower=closed, valve_upper=closed,
                         bleed=None, damping_n_s_per_m=0.0)
    params = replace(params, u_init_v=np.full((2, 8), closed.u_centre))
    rig = make_rig(strut_rig, params, base=Still())
    rig.displace([0.002, -0.001, 0.001, 0.0, 0.0, 0.0])
    rig.set_velocity(rig.v, [1.5, -0.8, 2.0])

    def invariants():
        R, w = rig.R, np.array(rig.w)
        Iw = R @ INERTIA @ R.T
        return Iw @ w, 0.5 * w @ Iw @ w

    L0, E0 = invariants()
    for _ in range(2000):
        rig.advance(1e-3)
    L1, E1 = invariants()
    assert np.abs(rig.pose()[:3]).max() > 1e-4                       # the struts did push it about
    assert np.linalg.norm(L1 - L0) < 1e-9 * np.linalg.norm(L0), (L0, L1)
    assert abs(E1 - E0) < 1e-3 * E0, (E0, E1)
    R = rig.R
    assert np.abs(R @ R.T - np.eye(3)).max() < 1e-12
    assert np.abs(rotation_matrix(rig.pose()[3:]) - R).max() < 1e-9


def test_sealed_and_undamped_the_platform_keeps_its_energy_in_all_six_axes(strut_rig):
    """The eight struts sealed (valves closed, no leak, no bleed, no oil damping) under the
    off-axis payload at its static pressures, pushed in all six axes and spun: its energy,
    kinetic (m v^2 / 2 + w I_w w / 2) plus the chambers' (p V / (n - 1) at Eq. 1's pressure for
    the volume, the atmosphere's work on the rods) plus gravity's (m g z), stays within 1 % of
    the largest kinetic energy over 8 s at the sim's 0.5 ms step (5 to 15 periods of the six
    modes; measured 0.31 %, where the old scheme, the chambers by explicit Euler at the step
    start's stroke rate, gained 28 %: 4 % of the oscillation's energy a second), with no
    drift (the last second's mean within 0.1 % of the first's: measured 0.007 %, the old
    scheme 25 %), every sealed chamber's p V^n held to 1e-9 (measured 1e-13; the old scheme
    1.2e-4) and half the step halving the oscillation (measured 0.50: the symplectic scheme's
    bounded first-order error, not the physics'). A moment arm or a strut axis wrong by a sign
    makes the energy grow or fall by the whole of it."""
    rig0, _ = strut_rig
    closed = replace(rig0.chambers[0].valve, C_leak=0.0)
    params, _ = platform(strut_rig, valve_lower=closed, valve_upper=closed, bleed=None, damping_n_s_per_m=0.0)
    params = replace(params, u_init_v=np.full((2, 8), closed.u_centre))
    st, gas, m = params.struts[0], params.gas, params.payload.mass_kg
    V0 = np.array([[st.lower.volume_m3], [st.upper.volume_m3]])
    dVds = np.array([[st.lower.area_m2], [-st.upper.area_m2]])

    def run(step: float, seconds: float):
        rig = PlatformRig(params, step_s=step, valve_time_constant_s=rig0.tau_v, base=Still())
        rig.displace([0.002, -0.0015, 0.001, 0.004, -0.003, 0.005])
        rig.set_velocity([0.01, 0.0, -0.005], [0.02, -0.01, 0.03])
        invariant = rig.p * (dVds * rig.stroke_m + V0) ** gas.n            # p V^n of each sealed chamber (Eq. 1)
        kin, total, sealed = [], [], 0.0
        for _ in range(int(round(seconds * 1000))):
            rig.advance(1e-3)
            R, w = rig.R, np.array(rig.w)
            kinetic = 0.5 * m * float(np.dot(rig.v, rig.v)) + 0.5 * w @ (R @ INERTIA @ R.T) @ w
            V = dVds * rig.stroke_m + V0
            chambers = np.sum(invariant * V ** (1.0 - gas.n)) / (gas.n - 1.0)
            rods = np.sum(gas.p_a * (st.lower.area_m2 - st.upper.area_m2) * rig.stroke_m)
            kin.append(kinetic)
            total.append(kinetic + chambers + rods + m * params.g * rig.c[2])
            sealed = max(sealed, float(np.abs(rig.p * V ** gas.n / invariant - 1.0).max()))
        assert np.abs(rig.stroke_m).max() < st.stroke_limit_m           # no stop touched
        return np.array(total), np.array(kin), sealed

    total, kin, sealed = run(rig0.step_s, 8.0)
    assert np.ptp(total) < 0.01 * kin.max(), np.ptp(total) / kin.max()
    assert abs(total[-1000:].mean() - total[:1000].mean()) < 1e-3 * kin.max()
    assert sealed < 1e-9, sealed
    half, kin_half, _ = run(rig0.step_s / 2, 2.0)
    ratio = (np.ptp(half) / kin_half.max()) / (np.ptp(total[:2000]) / kin[:2000].max())
    assert 0.4 < ratio < 0.6, ratio


# --------------------------------------------------------------------------- sensors
def test_the_accelerometers_read_their_points_acceleration_along_their_turned_directions(strut_rig):
    """An accelerometer on the payload reads its point's acceleration along its direction as
    the payload has turned it: against the central difference of the point's velocity
    (v + w x r) over one step, the payload ringing in six axes; one on the base, shaken in six
    axes, against the same difference of the base's point (to 1e-3 of the reading's scale)."""
    params, _ = platform(strut_rig)
    base = SixAxisSine([1e-3, -1e-3, 5e-4, 1e-3, 2e-3, -1e-3], 3.0)
    rig = make_rig(strut_rig, params, base=base)
    rig.displace([0.002, -0.001, 0.003, 0.004, -0.003, 0.005])
    for _ in range(300):
        rig.advance(1e-3)
    acc = params.accelerometers[0]

    def point_velocity(r):
        arm = r.R @ (acc.point_m - COM)
        return np.array(r.v) + np.cross(r.w, arm), r.R @ acc.direction

    v0, d0 = point_velocity(rig)
    rig.step_s = 1e-6
    rig.advance(1e-6)
    v1, d1 = point_velocity(rig)
    reading = rig.point_acceleration("payload", acc.point_m, acc.direction)
    scale = np.abs((v1 - v0) / 1e-6).max()
    assert scale > 0.01
    assert reading == pytest.approx(float((v1 - v0) / 1e-6 @ d1), abs=1e-3 * scale)
    assert rig.sensor_values()["accel"][0] == pytest.approx(reading, rel=1e-12)    # all accelerometers in one product

    b = params.accelerometers[1]
    t, h = rig.t, 1e-6

    def base_point_velocity(t):
        pose, vel, _ = base.state(t)
        arm = rotation_matrix(pose[3:]) @ b.point_m
        return vel[:3] + np.cross(vel[3:], arm), rotation_matrix(pose[3:]) @ b.direction

    (va, _), (vb, d) = base_point_velocity(t - h), base_point_velocity(t + h)
    fd = float((vb - va) / (2 * h) @ d)
    assert abs(fd) > 0.01
    assert rig.sensor_values()["accel"][1] == pytest.approx(fd, abs=1e-3 * abs(fd))


def test_each_platform_sensor_has_its_own_noise_stream_offset_and_sigma(cfg, strut_rig):
    """PlatformSensors: each sensor's noise has the sigma given for its kind, and comes from a
    stream of its own (seeded by the seed and its name, hal.sim's): a payload accelerometer
    added leaves every strut's LVDT and geophone draws as they were, bit for bit; a kind's
    SensorModel offset (config/sim.yaml's LVDT zero, 0.05 mm) is added to the truth."""
    params, _ = platform(strut_rig)
    models = sensor_models_of(cfg)
    noise = {"stroke": 2e-6, "payload_velocity": 2e-5, "accel": 2e-3}
    one = PlatformSensors(make_rig(strut_rig, params, base=Still(), sensors=models), noise=noise, seed=4)
    extra = Accelerometer("extra", "payload", [0, 0, 0.5], [0, 1, 0])
    more = replace(params, accelerometers=params.accelerometers + (extra,))
    two = PlatformSensors(make_rig(strut_rig, more, base=Still(), sensors=models), noise=noise, seed=4)
    other_seed = PlatformSensors(make_rig(strut_rig, params, base=Still(), sensors=models), noise=noise, seed=5)
    reads = [[{k: v.copy() for k, v in s.read().items()} for _ in range(400)] for s in (one, two, other_seed)]
    for kind in ("stroke", "payload_velocity", "velocity"):
        a, b = np.array([r[kind] for r in reads[0]]), np.array([r[kind] for r in reads[1]])
        assert np.array_equal(a, b), kind
        assert not np.array_equal(a, np.array([r[kind] for r in reads[2]])) or kind == "velocity"
    strokes = np.array([r["stroke"] for r in reads[0]])
    assert np.mean(strokes) == pytest.approx(models["stroke"].offset, abs=1e-6)
    assert np.std(strokes) == pytest.approx(2e-6, rel=0.1)
    assert np.array_equal(np.array([r["accel"][:2] for r in reads[0]]), np.array([r["accel"][:2] for r in reads[1]]))
    assert np.std([r["accel"][0] for r in reads[0]]) == pytest.approx(2e-3, rel=0.15)
    with pytest.raises(ValueError, match="names no sensor kind"):
        PlatformSensors(one.rig, noise={"lvdt": 1e-6})


def test_the_platform_sensors_faults_hit_the_named_sensor_only_while_active(strut_rig):
    """PlatformSensors' faults (hal.faults.Fault, as the strut's sensors take them): a geophone
    offset of 0.01 m/s on strut s3 (a spike lasting 0.2 s) reads 0.01 above the truth on s3
    only and only meanwhile; a stuck LVDT on s2 holds its value while the payload rings, and
    follows again after; an accelerometer's dropout reads NaN; a drift grows at its rate; a
    fault naming no platform sensor is refused in one line naming the sensors' form."""
    from hal.faults import Fault

    params, _ = platform(strut_rig)
    faults = (Fault("sensor_spike", 0.1, 0.2, param=0.01, sensor="payload_velocity:s3"),
              Fault("sensor_stuck", 0.1, 0.2, sensor="stroke:s2"),
              Fault("sensor_dropout", 0.1, 0.2, sensor="accel:payload_x"),
              Fault("sensor_drift", 0.1, 0.2, param=0.5, sensor="velocity:s1"))
    clean = PlatformSensors(make_rig(strut_rig, params, base=OneAxis(sine(2.0, 3.0, 2.0, step_s=5e-4), 2)))
    hit = PlatformSensors(make_rig(strut_rig, params, base=OneAxis(sine(2.0, 3.0, 2.0, step_s=5e-4), 2)), faults=faults)
    rows = []
    for _ in range(400):
        clean.rig.advance(1e-3)
        hit.rig.advance(1e-3)
        a, b = clean.read(), hit.read()
        rows.append((hit.rig.t, {k: v.copy() for k, v in a.items()}, {k: v.copy() for k, v in b.items()}))
    during = [r for r in rows if 0.1 <= r[0] < 0.3]
    after = [r for r in rows if r[0] >= 0.3]
    for t, a, b in during:
        assert b["payload_velocity"][2] - a["payload_velocity"][2] == pytest.approx(0.01, abs=1e-12)
        assert np.array_equal(np.delete(b["payload_velocity"], 2), np.delete(a["payload_velocity"], 2))
        assert b["stroke"][1] == during[0][2]["stroke"][1]
        assert math.isnan(b["accel"][0]) and b["accel"][1] == a["accel"][1]
        assert b["velocity"][0] - a["velocity"][0] == pytest.approx(0.5 * (t - 0.1), abs=1e-12)
    assert np.ptp([a["stroke"][1] for _, a, _ in during]) > 1e-5            # the truth moved meanwhile
    for t, a, b in after:
        for kind in a:
            assert np.array_equal(a[kind], b[kind]), (t, kind)
    with pytest.raises(ValueError, match=r"names sensor 'geophone:s3'.*<kind>:<name>"):
        PlatformSensors(hit.rig, faults=(Fault("sensor_dropout", 0.1, sensor="geophone:s3"),))


def test_the_chambers_flows_are_hal_physics_array_forms_in_place(strut_rig):
    """The platform's step takes every chamber's net inflow in place (its constants folded in
    ahead, Eq. 11's root as (1 - sigma')(1 + sigma' - 2 b)): it equals hal.physics'
    valve_conductances_array and orifice_mass_flow_array (supply edge in, exhaust edge and
    bleed out) to 1e-12 of the flows' scale, for spools across and beyond the valve's range
    and pressures below the atmosphere, between it and the supply, and above the supply
    (reversed, choked and unchoked), with valves and bleeds that differ strut by strut."""
    from hal.physics import Orifice, orifice_mass_flow_array, valve_conductances_array

    params, _ = platform(strut_rig)
    rig0, _ = strut_rig
    v0 = rig0.chambers[0].valve
    struts = tuple(replace(s, valve_lower=replace(v0, C_max=v0.C_max * (1.0 + 0.1 * i), u_centre=4.5 + 0.2 * i),
                           valve_upper=replace(v0, b=0.2 + 0.02 * i, C_leak=v0.C_leak * (i + 1)),
                           bleed=None if i == 3 else Orifice(C=2e-9 * (1 + i), b=0.3 + 0.03 * i))
                   for i, s in enumerate(params.struts))
    rig = make_rig(strut_rig, replace(params, struts=struts), base=Still())
    gas, rng = params.gas, np.random.default_rng(5)
    rows = lambda f: np.array([[f(s, s.valve_lower) for s in struts], [f(s, s.valve_upper) for s in struts]])
    for _ in range(20):
        u = rng.uniform(-1.0, 11.0, (2, 8))
        p = rng.uniform(0.3 * gas.p_a, 1.3 * gas.p_s, (2, 8))
        u[0, 0], u[1, 0], p[0, 1], p[1, 1], p[0, 2] = 11.0, -1.0, 1.2 * gas.p_s, 0.5 * gas.p_a, gas.p_a
        rig.u_spool[...] = u
        rig._U[1] = u
        rig._P3[...] = p
        rig._flows()
        kw = {k: rows(lambda s, v, k=k: getattr(v, k)) for k in ("C_max", "C_leak", "u_min", "u_max", "u_centre")}
        c_s, c_e = valve_conductances_array(u, **kw)
        b = rows(lambda s, v: v.b)
        bleed_C = rows(lambda s, v: s.bleed.C if s.bleed is not None else 0.0)
        bleed_b = rows(lambda s, v: s.bleed.b if s.bleed is not None else 0.0)
        q = (orifice_mass_flow_array(gas.p_s, p, c_s, b, gas.T) - orifice_mass_flow_array(p, gas.p_a, c_e, b, gas.T)
             - orifice_mass_flow_array(p, gas.p_a, bleed_C, bleed_b, gas.T))
        assert np.any(p > gas.p_s) and np.any(p < gas.p_a) and np.any(u > 10.0) and np.any(u < 0.0)
        assert np.allclose(rig._q[0], q, rtol=1e-12, atol=1e-12 * np.abs(q).max()), np.abs(rig._q[0] - q).max()
        assert np.array_equal(rig._q[1], rig._q[0]) and np.array_equal(rig._q[2], rig._q[0])


def test_a_dozen_accelerometers_on_both_bodies_each_read_its_points_acceleration(strut_rig):
    """sensor_values reads all accelerometers in one product of body-frame features: a dozen
    of them, six on the payload and six on the base at scattered points and directions, the
    payload ringing in six axes on a base moving in six, each read what point_acceleration
    computes for it directly, to 1e-12 of the readings' scale."""
    params, _ = platform(strut_rig)
    rng = np.random.default_rng(11)
    units = rng.normal(size=(12, 3))
    units /= np.linalg.norm(units, axis=1, keepdims=True)
    points = rng.uniform(-0.5, 0.5, (12, 3)) + [0.0, 0.0, 0.4]
    acc = tuple(Accelerometer(f"a{k}", "payload" if k < 6 else "base", points[k], units[k]) for k in range(12))
    rig = make_rig(strut_rig, replace(params, accelerometers=acc),
                   base=SixAxisSine([1e-3, -1e-3, 5e-4, 1e-3, 2e-3, -1e-3], 3.0))
    rig.displace([0.002, -0.001, 0.003, 0.004, -0.003, 0.005])
    for _ in range(3):
        for _ in range(70):
            rig.advance(1e-3)
        got = rig.sensor_values()["accel"]
        want = np.array([rig.point_acceleration(a.body, a.point_m, a.direction) for a in acc])
        assert np.abs(want[:6]).min() > 1e-4 and np.abs(want[6:]).min() > 1e-4
        assert np.allclose(got, want, rtol=0.0, atol=1e-12 * np.abs(want).max()), got - want


def test_the_platform_sensors_noise_is_each_sensors_own_stream_bit_for_bit(strut_rig):
    """PlatformSensors draws each kind's noise for all its sensors at once from blocks, each
    column refilled from its sensor's own stream: over 4,200 reads (past the 4,096-draw block),
    every reading is the truth plus sigma times the draws that sensor's own hal.sim._Noise
    (seeded by the run's seed and its name) gives, bit for bit."""
    from hal.sim import _Noise

    params, _ = platform(strut_rig)
    rig = make_rig(strut_rig, params, base=Still())
    noise = {"stroke": 2e-6, "velocity": 1e-4, "payload_velocity": 2e-5, "accel": 2e-3}
    sensors = PlatformSensors(rig, noise=noise, seed=7)
    truth = {k: v.copy() for k, v in rig.sensor_values().items()}
    names = {"stroke": [s.name for s in params.struts], "accel": [a.name for a in params.accelerometers]}
    names["velocity"] = names["payload_velocity"] = names["stroke"]
    streams = {k: [_Noise(7, f"{k}:{x}") for x in v] for k, v in names.items()}
    for _ in range(4200):
        got = sensors.read()
        for kind, x in got.items():
            want = truth[kind].copy()
            for i, stream in enumerate(streams[kind]):
                want[i] += noise[kind] * stream.draw()
            assert np.array_equal(x, want), kind

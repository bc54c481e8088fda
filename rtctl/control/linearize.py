"""First-order chamber model at a work point: the paper's Eqs. 14-18 and Sec. 5.4.

Linearising Eq. 12 at (u0, p0) gives ``dp/dt = (k1 u + k2 p) / V - n p (dV/dt) / V``
(Eq. 15) with ``k1 = n R T g`` and ``k2 = n R T f``, where ``g = dq/du`` (Eq. 14's
``g1 a1 + g2 a2``) and ``f = dq/dp`` (Eq. 14's ``f1``), both analytic from
:mod:`hal.physics`. With constant volume this is ``G = K / (1 + T s)``, ``K = -k1/k2``,
``T = -V/k2`` (Eqs. 17-18).

Not real-time: call once, before the loop starts. Units: Pa absolute, V, s, m/s.
"""

from __future__ import annotations

from dataclasses import dataclass

from hal.physics import ChamberGeometry, Gas, Orifice, ProportionalValve, net_mass_flow

__all__ = ["ChamberModel", "work_point_input", "linearize_chamber"]


@dataclass(frozen=True)
class ChamberModel:
    """Linear model ``K / (1 + T s)`` of one chamber around its work point.

    Attributes
    ----------
    u0_v : float
        Valve command that holds the work point, V.
    K_pa_per_v : float
        Static gain, Pa per V (divide by ``hal.physics.KGF_CM2`` for the paper's unit).
    T_s : float
        Time constant, s.
    velocity_gain_v_per_m_s : float
        Velocity feed-forward gain (Sec. 5.4), V per m/s of piston velocity ds/dt.
    work_point_pa : float
        Work-point pressure p0, Pa absolute.
    """

    u0_v: float
    K_pa_per_v: float
    T_s: float
    velocity_gain_v_per_m_s: float
    work_point_pa: float


def _held_pressure(u: float, valve: ProportionalValve, bleed: Orifice | None, gas: Gas) -> float:
    """Pressure (Pa abs) at which command ``u`` gives zero net flow."""
    from scipy.optimize import brentq  # here, not at the top: see rtctl.plant.plan_isolated
    return brentq(lambda p: net_mass_flow(u, p, valve, bleed, gas), gas.p_a, gas.p_s, xtol=1e-6)


def work_point_input(
    p0: float, valve: ProportionalValve, bleed: Orifice | None, gas: Gas
) -> float:
    """Valve command u0 (V) whose net mass flow is zero at chamber pressure ``p0``.

    Parameters
    ----------
    p0 : float
        Work-point pressure, Pa absolute.
    valve, bleed, gas
        The chamber's valve, optional bleed and gas (see :mod:`hal.physics`).

    Raises
    ------
    ValueError
        If no command in [u_min, u_max] holds ``p0``; the message gives the reachable range.
    """
    from scipy.optimize import brentq  # here, not at the top: see rtctl.plant.plan_isolated

    def q(u: float) -> float:
        return net_mass_flow(u, p0, valve, bleed, gas)

    q_lo, q_hi = q(valve.u_min), q(valve.u_max)  # the net flow rises with u
    if not (p0 > 0.0 and q_lo <= 0.0 <= q_hi):
        lo = _held_pressure(valve.u_min, valve, bleed, gas)
        hi = _held_pressure(valve.u_max, valve, bleed, gas)
        raise ValueError(
            f"p0 = {p0:.1f} Pa abs cannot be held: commands {valve.u_min:g}..{valve.u_max:g} V "
            f"hold only {lo:.1f}..{hi:.1f} Pa abs (supply {gas.p_s:.1f}, atmosphere {gas.p_a:.1f} Pa abs)"
        )
    # Search the half of the range on the root's side of the centre, where the
    # conductance law is smooth; an exact zero (e.g. a closed valve with no leak or bleed
    # holds any pressure at the centre) is returned as is.
    q_c = q(valve.u_centre)
    for u, q_u in ((valve.u_centre, q_c), (valve.u_min, q_lo), (valve.u_max, q_hi)):
        if q_u == 0.0:
            return u
    if q_c > 0.0:
        return brentq(q, valve.u_min, valve.u_centre, xtol=1e-12)
    return brentq(q, valve.u_centre, valve.u_max, xtol=1e-12)


def linearize_chamber(
    p0: float, valve: ProportionalValve, bleed: Orifice | None, gas: Gas, geometry: ChamberGeometry
) -> ChamberModel:
    """Linearise one chamber at pressure ``p0`` (Eqs. 14-18) and its velocity gain (Sec. 5.4).

    Parameters
    ----------
    p0 : float
        Work-point pressure, Pa absolute.
    valve, bleed, gas
        The chamber's valve, optional bleed and gas.
    geometry : ChamberGeometry
        The chamber; the work point is at stroke s = 0, volume ``geometry.volume_m3``.

    Returns
    -------
    ChamberModel
        ``K = -k1/k2`` and ``T = -V/k2`` (Eqs. 17-18). The velocity feed-forward that
        cancels Eq. 15's ``-n p (dV/dt) / V`` is ``du = (T/K) n p0 (dV/dt) / V``, so its
        gain per m/s of ds/dt is ``side (T/K) n p0 A / V``: positive for the lower chamber (it grows as the strut extends).

    Raises
    ------
    ValueError
        If ``p0`` cannot be held, or if ``f = dq/dp >= 0``: without a bleed or leakage the
        chamber integrates and has no finite static gain.
    """
    u0 = work_point_input(p0, valve, bleed, gas)
    p_s, p_a, T = gas.p_s, gas.p_a, gas.T
    g = valve.dmass_flow_du(u0, p0, p_s, p_a, T)  # Eq. 14: g1 a1 + g2 a2, kg/(s V)
    f = valve.dmass_flow_dp(u0, p0, p_s, p_a, T)  # Eq. 14: f1, kg/(s Pa)
    if bleed is not None:
        f += bleed.dmass_flow_dp(p0, p_a, T)
    if not f < 0.0:
        raise ValueError(
            f"dq/dp = {f!r} kg/(s Pa) at p0 = {p0:.1f} Pa abs, u0 = {u0:.4f} V: the chamber is an "
            "integrator with no finite static gain; it needs a bleed or valve leakage to have "
            "a first-order model"
        )
    k1 = gas.n * gas.R * T * g  # Eq. 15
    k2 = gas.n * gas.R * T * f
    V = geometry.volume_m3
    K = -k1 / k2  # Eq. 17
    T_s = -V / k2
    gain = geometry.side * (T_s / K) * gas.n * p0 * geometry.area_m2 / V  # Sec. 5.4
    return ChamberModel(u0_v=u0, K_pa_per_v=K, T_s=T_s, velocity_gain_v_per_m_s=gain, work_point_pa=p0)

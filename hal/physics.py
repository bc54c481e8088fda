"""Pneumatic physics of one isolator: the paper's Eqs. 1-13, in SI units.

Pressures are ABSOLUTE (Pa), temperatures in K, volumes in m^3, mass flows in kg/s,
valve commands in volts. The valve flow (Eqs. 5-11) is written in the ISO 6358 form with
the sonic conductance ``C`` (m^3/(s Pa)) and critical pressure ratio ``b`` (the paper's
sigma*), which catalogues quote; :func:`effective_area` gives the paper's ``c A`` product.

The scalar functions and the ``mass_flow``/``dmass_flow_*`` methods are real-time safe:
pure :mod:`math`, no numpy, no I/O, no allocation beyond floats (and a returned tuple).
The simulated rig calls them about 1e5 times per second, so they are flat on purpose.
At the end, the valve's conductances and the orifice flow (Eqs. 5-11) have array forms for many copies of a
rig at once (``rtctl sweep`` in lockstep), written in the float functions' order of
operations so that they give the same floats, bit for bit; numpy is imported only there.

Layering: ``hal`` imports nothing from ``rtctl``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

__all__ = [
    "R_AIR",
    "P_ATM",
    "KGF_CM2",
    "RHO0",
    "T0",
    "L_PER_S_BAR",
    "sonic_conductance",
    "effective_area",
    "phi",
    "orifice_mass_flow",
    "orifice_mass_flow_partials",
    "ProportionalValve",
    "Orifice",
    "Gas",
    "ChamberGeometry",
    "pressure_rate",
    "net_mass_flow",
    "sealed_pressure",
    "sealed_pressure_at",
    "spring_pressures",
    "pneumatic_force",
    "spring_force",
    "spring_stiffness",
    "RigParameters",
    "default_rig",
    "orifice_mass_flow_array",
    "valve_conductances_array",
]

# The paper calls R "the molar gas constant", but Eqs. 7-13 use mass flow (kg/s), which
# needs the SPECIFIC gas constant of air, R = R_molar / M_air = 8.314 / 0.028965.
R_AIR = 287.05  # J/(kg K)
P_ATM = 101325.0  # Pa, standard atmosphere
KGF_CM2 = 98066.5  # Pa per kgf/cm^2 (the paper's pressure unit)
RHO0 = 1.185  # kg/m^3, ISO 6358 reference density (ANR)
T0 = 293.15  # K, ISO 6358 reference temperature
L_PER_S_BAR = 1e-8  # m^3/(s Pa) per l/(s bar): 1e-3 m^3 / 1e5 Pa

_SQRT_T0 = math.sqrt(T0)


def sonic_conductance(c_l_per_s_bar: float) -> float:
    """Sonic conductance in m^3/(s Pa) from a catalogue value in l/(s bar)."""
    return c_l_per_s_bar * L_PER_S_BAR


def effective_area(C: float, b: float) -> float:
    """The paper's ``c A`` (m^2) for sonic conductance ``C`` (m^3/(s Pa)), ratio ``b``.

    ``c A = C rho0 sqrt(R T0) / sqrt(1 - b)``; with it Eq. 7's
    ``p_up (R T)^-1/2 c A (1 - b)^1/2 phi`` equals :func:`orifice_mass_flow`.
    """
    return C * RHO0 * math.sqrt(R_AIR * T0) / math.sqrt(1.0 - b)


def phi(sigma: float, b: float) -> float:
    """Flow function phi(sigma, sigma*) of Eq. 11.

    Parameters
    ----------
    sigma : float
        Pressure ratio p_down / p_up, dimensionless, in [0, 1].
    b : float
        Critical pressure ratio sigma* (ISO 6358 ``b``), dimensionless, in [0, 1).

    Returns
    -------
    float
        1 when choked (sigma < sigma*), ``sqrt(1 - ((sigma - b)/(1 - b))^2)`` otherwise;
        0 at sigma >= 1 (no pressure drop). Real-time safe.
    """
    if sigma < b:
        return 1.0
    if sigma >= 1.0:
        return 0.0
    x = (sigma - b) / (1.0 - b)
    return math.sqrt(1.0 - x * x)


def orifice_mass_flow(p1: float, p2: float, C: float, b: float, T: float) -> float:
    """Signed mass flow through one orifice, Eqs. 7-10 in ISO 6358 form.

    ``q = C p_up rho0 sqrt(T0 / T) phi(p_down / p_up, b)``, which is Eq. 7's
    ``psi A`` with ``c A`` from :func:`effective_area`.

    Parameters
    ----------
    p1, p2 : float
        Absolute pressures on the two sides, Pa.
    C : float
        Sonic conductance, m^3/(s Pa) (see :data:`L_PER_S_BAR`).
    b : float
        Critical pressure ratio sigma*, dimensionless.
    T : float
        Upstream gas temperature, K.

    Returns
    -------
    float
        Mass flow from side 1 to side 2, kg/s; negative when ``p2 > p1`` (antisymmetric:
        ``q(p1, p2) = -q(p2, p1)``). Real-time safe.
    """
    if p1 > p2:
        return C * p1 * RHO0 * _SQRT_T0 / math.sqrt(T) * phi(p2 / p1, b)
    if p2 > p1:
        return -C * p2 * RHO0 * _SQRT_T0 / math.sqrt(T) * phi(p1 / p2, b)
    return 0.0


def orifice_mass_flow_partials(
    p1: float, p2: float, C: float, b: float, T: float
) -> tuple[float, float, float]:
    """:func:`orifice_mass_flow` and its analytic partials, for Eq. 14's f terms.

    Arguments as :func:`orifice_mass_flow`. ``q`` is linear in ``C``, so Eq. 14's g terms
    are ``q / C`` times the conductance's slope.

    Returns
    -------
    (q, dq_dp1, dq_dp2) : tuple of float
        kg/s, kg/(s Pa), kg/(s Pa). The ISO 6358 law has a square-root singularity at zero
        pressure drop, so at ``p1 == p2`` the partials are ``(+inf, -inf)`` (0 if C is 0).
        Real-time safe.
    """
    if p1 == p2:
        return (0.0, math.inf, -math.inf) if C > 0.0 else (0.0, 0.0, 0.0)
    k = C * RHO0 * _SQRT_T0 / math.sqrt(T)
    forward = p1 > p2
    p_up, p_down = (p1, p2) if forward else (p2, p1)
    sigma = p_down / p_up
    if sigma < b:
        ph, dph = 1.0, 0.0
    else:
        x = (sigma - b) / (1.0 - b)
        ph = math.sqrt(1.0 - x * x)
        dph = -x / (ph * (1.0 - b))
    q = k * p_up * ph
    dq_dup = k * (ph - sigma * dph)  # d(p_up phi(p_down/p_up))/dp_up
    dq_ddown = k * dph
    if forward:
        return q, dq_dup, dq_ddown
    return -q, -dq_ddown, -dq_dup


def _check(condition: bool, message: str) -> None:
    if not condition:
        raise ValueError(message)


@dataclass(frozen=True, slots=True)
class ProportionalValve:
    """5/3 proportional valve of the MPYE class feeding one chamber (Eqs. 5-6).

    The supply (charging) edge opens above ``u_centre``, the exhaust (discharging) edge
    below it, both linearly in the command, each with a constant leakage ``C_leak``.

    Parameters
    ----------
    C_max : float
        Sonic conductance of one edge at full opening, m^3/(s Pa).
    b : float
        Critical pressure ratio of both edges, dimensionless.
    C_leak : float
        Leakage conductance per edge (underlap), m^3/(s Pa).
    u_min, u_max, u_centre : float
        Command range and centre (both edges closed), V.
    """

    C_max: float
    b: float
    C_leak: float
    u_min: float = 0.0
    u_max: float = 10.0
    u_centre: float = 5.0

    def __post_init__(self) -> None:
        _check(self.C_max > 0.0, f"C_max must be > 0 m^3/(s Pa), got {self.C_max!r}")
        _check(self.C_leak >= 0.0, f"C_leak must be >= 0 m^3/(s Pa), got {self.C_leak!r}")
        _check(0.0 <= self.b < 1.0, f"b must be in [0, 1), got {self.b!r}")
        _check(
            self.u_min < self.u_centre < self.u_max,
            f"need u_min < u_centre < u_max, got {self.u_min!r}, {self.u_centre!r}, {self.u_max!r} V",
        )

    def conductances(self, u: float) -> tuple[float, float]:
        """(supply edge, exhaust edge) conductances in m^3/(s Pa) at command ``u`` (V).

        ``u`` is clamped to [u_min, u_max]. Real-time safe.
        """
        uc = self.u_centre
        if u > uc:
            du = (min(u, self.u_max) - uc) / (self.u_max - uc)
            return self.C_max * du + self.C_leak, self.C_leak
        du = (uc - max(u, self.u_min)) / (uc - self.u_min)
        return self.C_leak, self.C_max * du + self.C_leak

    def mass_flow(self, u: float, p: float, p_s: float, p_a: float, T: float) -> float:
        """Net mass flow INTO the chamber, kg/s (Eqs. 5-6: charging minus discharging edge).

        Parameters
        ----------
        u : float
            Valve command, V (clamped).
        p, p_s, p_a : float
            Chamber, supply and atmosphere pressures, Pa absolute.
        T : float
            Gas temperature, K.

        Each edge goes through :func:`orifice_mass_flow`, so flow reverses when the chamber
        is above supply or below atmosphere. Real-time safe.
        """
        c_s, c_e = self.conductances(u)
        return orifice_mass_flow(p_s, p, c_s, self.b, T) - orifice_mass_flow(p, p_a, c_e, self.b, T)

    def dmass_flow_dp(self, u: float, p: float, p_s: float, p_a: float, T: float) -> float:
        """d(:meth:`mass_flow`)/dp, kg/(s Pa); Eq. 14's f1 (valve part). Arguments as there."""
        c_s, c_e = self.conductances(u)
        dq_s = orifice_mass_flow_partials(p_s, p, c_s, self.b, T)[2]
        dq_e = orifice_mass_flow_partials(p, p_a, c_e, self.b, T)[1]
        return dq_s - dq_e

    def dmass_flow_du(self, u: float, p: float, p_s: float, p_a: float, T: float) -> float:
        """d(:meth:`mass_flow`)/du, kg/(s V); Eq. 14's ``g1 a1 + g2 a2``. Arguments as there.

        ``q`` is linear in each edge's conductance, so this is the per-unit-conductance
        flow times the edge's slope dC/du. Zero outside [u_min, u_max]; at ``u_centre``
        exactly, the supply edge's (right-hand) slope is used. Real-time safe.
        """
        if u < self.u_min or u > self.u_max:
            return 0.0
        if u >= self.u_centre:
            slope = self.C_max / (self.u_max - self.u_centre)
            return slope * orifice_mass_flow(p_s, p, 1.0, self.b, T)
        slope = self.C_max / (self.u_centre - self.u_min)  # exhaust opens as u falls
        return slope * orifice_mass_flow(p, p_a, 1.0, self.b, T)


@dataclass(frozen=True, slots=True)
class Orifice:
    """Fixed bleed from the chamber to atmosphere.

    Parameters
    ----------
    C : float
        Sonic conductance, m^3/(s Pa).
    b : float
        Critical pressure ratio, dimensionless.
    """

    C: float
    b: float

    def __post_init__(self) -> None:
        _check(self.C >= 0.0, f"C must be >= 0 m^3/(s Pa), got {self.C!r}")
        _check(0.0 <= self.b < 1.0, f"b must be in [0, 1), got {self.b!r}")

    def mass_flow(self, p: float, p_a: float, T: float) -> float:
        """Mass flow INTO the chamber, kg/s (negative: the bleed empties it).

        ``p``, ``p_a``: chamber and atmosphere pressures, Pa absolute; ``T`` in K.
        Real-time safe.
        """
        return -orifice_mass_flow(p, p_a, self.C, self.b, T)

    def dmass_flow_dp(self, p: float, p_a: float, T: float) -> float:
        """d(:meth:`mass_flow`)/dp, kg/(s Pa); the bleed's part of Eq. 14's f1."""
        return -orifice_mass_flow_partials(p, p_a, self.C, self.b, T)[1]


@dataclass(frozen=True, slots=True)
class Gas:
    """Supply and ambient conditions.

    Parameters
    ----------
    p_s : float
        Supply pressure, Pa absolute.
    p_a : float
        Atmosphere pressure, Pa absolute.
    T : float
        Gas temperature (supply = chambers, as the paper assumes), K.
    n : float
        Polytropic (thermal) coefficient, dimensionless: 1 isothermal, 1.4 adiabatic.
    R : float
        Specific gas constant, J/(kg K).
    """

    p_s: float
    p_a: float
    T: float
    n: float
    R: float = R_AIR

    def __post_init__(self) -> None:
        _check(
            self.p_s > self.p_a > 0.0,
            f"need p_s > p_a > 0 Pa abs, got p_s={self.p_s!r}, p_a={self.p_a!r}",
        )
        _check(self.T > 0.0, f"T must be > 0 K, got {self.T!r}")
        _check(self.n > 0.0, f"n must be > 0, got {self.n!r}")
        _check(self.R > 0.0, f"R must be > 0 J/(kg K), got {self.R!r}")


@dataclass(frozen=True, slots=True)
class ChamberGeometry:
    """One air chamber of the strut.

    The stroke ``s`` is the strut's extension, payload minus base displacement (m, up
    positive, 0 at the work point). The lower chamber, under the piston, carries the payload
    and grows as the strut extends; the upper chamber, above it (around the rod), shrinks.

    Parameters
    ----------
    area_m2 : float
        Piston area on this side, m^2 (the upper side is the bore minus the rod).
    volume_m3 : float
        Volume at stroke s = 0, m^3 (cylinder plus any reservoir on that side).
    side : int
        +1 for the lower chamber (volume grows with s), -1 for the upper (shrinks).
    """

    area_m2: float
    volume_m3: float
    side: int

    def __post_init__(self) -> None:
        _check(self.area_m2 > 0.0, f"area_m2 must be > 0, got {self.area_m2!r}")
        _check(self.volume_m3 > 0.0, f"volume_m3 must be > 0, got {self.volume_m3!r}")
        _check(self.side in (1, -1), f"side must be +1 (lower) or -1 (upper), got {self.side!r}")

    @property
    def half_length_m(self) -> float:
        """Effective chamber length at s = 0, l0 = V / A, m (the paper's l_u0 / l_d0)."""
        return self.volume_m3 / self.area_m2

    def volume(self, s: float) -> float:
        """Volume at stroke ``s`` (m), m^3; valid for ``|s| < l0``. Real-time safe."""
        return self.volume_m3 + self.side * self.area_m2 * s

    def volume_rate(self, v: float) -> float:
        """dV/dt, m^3/s, for stroke rate ``v`` = ds/dt (m/s). Real-time safe."""
        return self.side * self.area_m2 * v


def pressure_rate(p: float, q: float, V: float, dV_dt: float, n: float, R: float, T: float) -> float:
    """Chamber pressure derivative, Eqs. 12-13: ``dp/dt = n R T q / V - n p (dV/dt) / V``.

    With the chamber's actual dV/dt this one form covers both chambers: Eq. 13's '+' sign
    for the lower chamber is this '-' with ``dV_d/dt = -A_d v``, v the paper's piston
    velocity toward the lower chamber (here ``-ds/dt``, :meth:`ChamberGeometry.volume_rate`).

    Parameters
    ----------
    p : float
        Chamber pressure, Pa absolute.
    q : float
        Net mass flow into the chamber, kg/s.
    V : float
        Chamber volume, m^3.
    dV_dt : float
        Rate of change of the chamber volume, m^3/s.
    n : float
        Polytropic coefficient, dimensionless.
    R : float
        Specific gas constant, J/(kg K).
    T : float
        Gas temperature, K.

    Returns
    -------
    float
        dp/dt, Pa/s. Real-time safe.
    """
    return n * (R * T * q - p * dV_dt) / V


def net_mass_flow(
    u: float, p: float, valve: ProportionalValve, bleed: Orifice | None, gas: Gas
) -> float:
    """Net mass flow into a chamber, kg/s: valve (Eqs. 5-6) plus the optional bleed.

    ``u`` valve command, V; ``p`` chamber pressure, Pa absolute. Real-time safe.
    """
    q = valve.mass_flow(u, p, gas.p_s, gas.p_a, gas.T)
    if bleed is not None:
        q -= orifice_mass_flow(p, gas.p_a, bleed.C, bleed.b, gas.T)
    return q


def sealed_pressure(s: float, p0: float, geometry: ChamberGeometry, n: float) -> float:
    """Pressure of a sealed chamber at stroke ``s``: Eq. 1, ``P V^n = P0 V0^n``, Pa absolute.

    ``p0`` is the pressure at s = 0 (Pa abs); ``geometry`` gives V(s); ``n`` the polytropic
    coefficient. Eq. 2 is this for each chamber of the strut. Real-time safe.
    """
    return sealed_pressure_at(s, p0, geometry.volume_m3, geometry.side * geometry.area_m2, n)


def sealed_pressure_at(s: float, p0: float, V0: float, dV_ds: float, n: float) -> float:
    """:func:`sealed_pressure` from the numbers: ``p0 (V0 / (V0 + dV_ds s))^n``, Pa abs.

    ``V0`` the volume at s = 0 (m^3), ``dV_ds`` = side x area (m^2). For a loop that
    precomputes them. Real-time safe.
    """
    return p0 * (V0 / (V0 + dV_ds * s)) ** n


def spring_pressures(
    s: float, p_u0: float, p_d0: float, l_u0: float, l_d0: float, n: float
) -> tuple[float, float]:
    """Chamber pressures at stroke ``s``, Eq. 2 (from PV^n = const, Eq. 1).

    The paper's s moves the piston toward the lower chamber; here ``s`` is the strut's
    extension (payload minus base, see :class:`ChamberGeometry`), so the paper's s is -s:
    ``P_u = P_u0 (l_u0 / (l_u0 - s))^n``, ``P_d = P_d0 (l_d0 / (l_d0 + s))^n``.

    Parameters
    ----------
    s : float
        Stroke (extension) from the initial position, m (the lower chamber lengthens).
    p_u0, p_d0 : float
        Upper and lower chamber pressures at s = 0, Pa absolute.
    l_u0, l_d0 : float
        Upper and lower chamber lengths at s = 0, m.
    n : float
        Polytropic coefficient, dimensionless.

    Returns
    -------
    (P_u, P_d) : tuple of float
        Pa absolute.
    """
    return p_u0 * (l_u0 / (l_u0 - s)) ** n, p_d0 * (l_d0 / (l_d0 + s)) ** n


def pneumatic_force(p_u: float, p_d: float, A_u: float, A_d: float, p_a: float = 0.0) -> float:
    """Force of the air on the piston, Eq. 3: ``F = P_d A_d - P_u A_u``, N, up on the payload.

    With a rod (``A_u < A_d``) the rod's end sits in the atmosphere, which pushes it down
    with ``p_a (A_d - A_u)``; so the force is Eq. 3 in gauge pressures,
    ``(P_d - p_a) A_d - (P_u - p_a) A_u``. The paper writes absolute pressures, which is the
    same for equal areas; give ``p_a`` = 0 for its literal form. Pressures in Pa absolute,
    areas in m^2. Real-time safe.
    """
    return (p_d - p_a) * A_d - (p_u - p_a) * A_u


def spring_force(
    s: float, p_u0: float, p_d0: float, l_u0: float, l_d0: float, A_u: float, A_d: float, n: float,
    p_a: float = 0.0,
) -> float:
    """Load force of the pneumatic spring at stroke ``s``, Eq. 3 with Eq. 2's pressures, N.

    Arguments as :func:`spring_pressures`, plus ``A_u``, ``A_d``: piston areas, m^2, and
    ``p_a`` as :func:`pneumatic_force`.
    """
    p_u, p_d = spring_pressures(s, p_u0, p_d0, l_u0, l_d0, n)
    return pneumatic_force(p_u, p_d, A_u, A_d, p_a)


def spring_stiffness(
    s: float, p_u0: float, p_d0: float, l_u0: float, l_d0: float, A_u: float, A_d: float, n: float
) -> float:
    """Stiffness ``k = -dF/ds = P_d A_d n / l_d + P_u A_u n / l_u``, Eq. 4, N/m.

    ``l_d = l_d0 + s``, ``l_u = l_u0 - s`` (``s`` the extension: the paper's ``l_d0 - s`` and
    ``l_u0 + s`` with its s = -s). The force falls as the strut extends, so k > 0.
    Arguments as :func:`spring_force`.
    """
    p_u, p_d = spring_pressures(s, p_u0, p_d0, l_u0, l_d0, n)
    return n * (p_d * A_d / (l_d0 + s) + p_u * A_u / (l_u0 - s))


@dataclass(frozen=True, slots=True)
class RigParameters:
    """The physical rig of one isolator: gas, one valve per chamber (same type), bleed, chambers."""

    gas: Gas
    valve: ProportionalValve
    bleed: Orifice | None
    upper: ChamberGeometry
    lower: ChamberGeometry


def default_rig() -> RigParameters:
    """The rig of NOTES.md, whose linearisation at 4.4 kgf/cm^2 gauge gives the paper's
    K = 2.22 kgf/cm^2/V, T = 0.7191 s (Eq. 34)."""
    gas = Gas(p_s=6.0 * KGF_CM2 + P_ATM, p_a=P_ATM, T=293.15, n=1.2)
    valve = ProportionalValve(
        C_max=sonic_conductance(2.75), b=0.30, C_leak=sonic_conductance(0.01),
        u_min=0.0, u_max=10.0, u_centre=5.0,
    )
    bleed = Orifice(C=sonic_conductance(0.533), b=0.45)
    volume = 1.106e-3
    # The paper gives no piston area. Fig. 3 (k(4 mm)/k(0) = 1.17) at n = 1.2 needs a
    # half-length l0 = V/A of about 19 mm, so A = V / 0.019 m (about 582 cm^2).
    area = volume / 0.019
    return RigParameters(
        gas=gas,
        valve=valve,
        bleed=bleed,
        upper=ChamberGeometry(area_m2=area, volume_m3=volume, side=-1),
        lower=ChamberGeometry(area_m2=area, volume_m3=volume, side=+1),
    )


# --------------------------------------------------------------------------- arrays
# The same equations on numpy arrays, for many copies of one rig stepped in lockstep
# (``hal.sim.LockstepSim``, ``rtctl sweep``). Each is written in the scalar function's own
# order of operations, so that it gives the same float, bit for bit, element by element
# (tests/test_physics.py holds them to it). The real-time sim keeps the float functions
# above: on its two chambers numpy's per-call cost is larger than the arithmetic.
def orifice_mass_flow_array(p1, p2, C, b, T: float):
    """:func:`orifice_mass_flow` (Eqs. 7-11) on arrays: ``p1``, ``p2`` (Pa abs), ``C``
    (m^3/(s Pa)) and ``b`` broadcast together; ``T`` (K) one value. Returns kg/s from side 1
    to side 2. Pressures must be > 0 (the rig keeps them >= 1 Pa). Not real-time safe
    (allocates arrays)."""
    import numpy as np

    up, down = np.maximum(p1, p2), np.minimum(p1, p2)
    # phi of Eq. 11 with sigma clamped to sigma* from below: x is then 0 when choked, so
    # phi = sqrt(1 - 0) = 1 exactly, and 0 at sigma = 1, as the scalar phi's branches give
    x = (np.maximum(down / up, b) - b) / (1.0 - b)
    q = C * up * RHO0 * _SQRT_T0 / math.sqrt(T) * np.sqrt(1.0 - x * x)
    return q * np.sign(p1 - p2)            # from side 1 to side 2; 0 at no drop


def valve_conductances_array(u, *, C_max, C_leak, u_min, u_max, u_centre):
    """:meth:`ProportionalValve.conductances` on an array of commands ``u`` (V): the supply
    and exhaust edges' conductances, m^3/(s Pa). The valve's parameters broadcast against
    ``u``, so one call covers chambers with valves of their own. Not real-time safe."""
    import numpy as np

    opening = u > u_centre
    du_s = (np.minimum(u, u_max) - u_centre) / (u_max - u_centre)
    du_e = (u_centre - np.maximum(u, u_min)) / (u_centre - u_min)
    return (np.where(opening, C_max * du_s + C_leak, C_leak),
            np.where(opening, C_leak, C_max * du_e + C_leak))

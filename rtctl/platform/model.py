"""A rig config's platform: its joints, its static load and work points, its matrices and modes.

:func:`load_platform` reads a rig config with a ``platform:`` block and checks what each key
alone cannot say (one line each, the file and the key path, as every config error):

- each strut names two chambers of ``chambers:``, its lower one of side ``lower`` and its
  upper one of side ``upper``, no chamber held by two struts, none held by no strut; its end
  stops inside half the shorter chamber's length l0 = V/A (as today's strut's);
- the joints come from the struts (``base_m``, ``payload_m``) or from ``layout:``, not both;
- no strut of length 0; the geometry of rank 6 (the payload held in all six axes);
- the payload's inertia symmetric and positive definite, a rigid body's (each principal
  moment at most the sum of the other two);
- the payload carried: the struts' static forces within what their chambers give between
  their pressure limits.

The static load (:func:`platform_of`): each strut's axial force at rest is the minimum-norm
solution of ``J^T tau = W`` (W the wrench that holds the payload's weight, gravity along -z
in the base frame). Its chambers' work points follow from it by Eq. 3 with the rule the
outer loop adds a force to a strut by (:func:`rtctl.control.isolation.split_force`): about
the chambers' configured work points (today's strut's), the lower chamber takes ``+dF / (2
A_lower)`` and the upper ``-dF / (2 A_upper)``, dF the force beyond what the configured work
points carry, each within [max(gas.atmosphere, limits.min_pressure), limits.max_pressure]
and the excess moved to the other chamber. A strut that carries what today's strut carries
keeps today's work points. Its stiffness is Eq. 4 at those work points
(:func:`hal.strut.strut_stiffness`), its damping the oil damper's ``damping_n_s_per_m``.

The tangent stiffness (:func:`rtctl.platform.geometry.tangent_stiffness`): K above plus the
geometric stiffness of the struts' static forces and of the payload's weight, the stiffness
the sim's exact wrench has; its modes beside K's. One strut failed is taken out wholly (vented:
no force, no stiffness): the other struts carry the weight by the minimum-norm forces of their
J^T (the same rule as all of them), at the work points and Eq. 4 stiffnesses those give; the
case is ``stable`` when its tangent stiffness is positive definite, and ``carried`` when every
force is inside its chambers' range (else the pressures clipped at the limits).

Not real-time: computed once. Layering: ``hal``, ``rtctl.config``, ``rtctl.plant`` and
``rtctl.control`` below it.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from hal.physics import ChamberGeometry, pneumatic_force
from hal.strut import strut_stiffness
from rtctl.config import ConfigError, RigConfig, _fmt, line_of, load_rig, load_yaml
from rtctl.control.isolation import _split
from rtctl.plant import geometry_of
from rtctl.platform import geometry as geo
from rtctl.platform.layout import CUBIC_STRUTS, OCTO_STRUTS, cubic_joints, octo_strut_joints

__all__ = ["Platform", "Failed", "platform_of", "load_platform", "failer", "describe", "MIN_STRUT_LENGTH_M"]

#: A strut shorter than this (m) has joints that coincide: no direction, refused.
MIN_STRUT_LENGTH_M = 1e-6
#: The static forces must meet the weight to this share (else the chambers cannot give them).
_FORCE_TOLERANCE = 1e-9


@dataclass(frozen=True)
class Failed:
    """The platform with one strut out (its row of J, its k and c gone): rank, condition, modes;
    and the strut out wholly (vented): the others' minimum-norm forces (N, the failed one 0),
    whether their chambers carry them, the tangent stiffness there, its modes, and whether it
    is positive definite (False below rank 6: a mechanism, the others' forces and tangent None)."""

    strut: str
    rank: int
    condition: float | None
    modes: geo.Modes
    force_n: np.ndarray | None = None
    work_points_pa: np.ndarray | None = None      # (n, 2) as Platform's; the failed strut at atmosphere
    carried: bool | None = None
    tangent: np.ndarray | None = None
    tangent_modes: geo.Modes | None = None
    stable: bool | None = None


@dataclass(frozen=True)
class Platform:
    """Everything ``rtctl platform`` prints, SI, in the base frame. Per-strut arrays in the
    order of ``names``; work points as (p_lower, p_upper), Pa abs."""

    names: tuple[str, ...]
    chambers: tuple[tuple[str, str], ...]         # (lower, upper) chamber names per strut
    geometry: tuple[tuple[ChamberGeometry, ChamberGeometry], ...]
    base: np.ndarray                              # a_i (n, 3), m
    top: np.ndarray                               # b_i (n, 3), m, the payload at rest
    mass_kg: float
    inertia_kg_m2: np.ndarray                     # (3, 3) about the centre of mass
    com: np.ndarray                               # (3,), m
    point: np.ndarray                             # P (3,), m
    point_is_com: bool
    g: float
    J: np.ndarray                                 # (n, 6) about P
    singular_values: np.ndarray
    condition: float
    force_n: np.ndarray                           # static axial force per strut, N (push positive)
    work_points_pa: np.ndarray                    # (n, 2): p_lower, p_upper, Pa abs
    stiffness_n_per_m: np.ndarray                 # k_i, Eq. 4 at the work points
    damping_n_s_per_m: np.ndarray                 # c_i
    K: np.ndarray
    C: np.ndarray
    M: np.ndarray
    modes: geo.Modes
    tangent: np.ndarray                           # K_t = K + the preload's and the weight's geometric stiffness
    tangent_modes: geo.Modes                      # eig(K_t, M), damping from C
    failed: tuple[Failed, ...]
    stroke_limit_m: np.ndarray                    # each strut's end stops at +/- this stroke (for the sim)
    end_stop_stiffness_n_per_m: np.ndarray
    end_stop_damping_n_s_per_m: np.ndarray


def load_platform(path: str | Path) -> tuple[RigConfig, Platform]:
    """Load a rig config and its platform. Raises ConfigError (one line) for a bad file, a
    config without ``platform:``, and every check of this module's docstring."""
    cfg = load_rig(path)
    if cfg.platform is None:
        raise ConfigError(path, "platform", "this rig config has no platform block (struts, payload; see "
                                            "config/platform.yaml)")
    return cfg, platform_of(cfg, failer(path))


def failer(path: str | Path):
    """The ``fail(loc, message)`` of :func:`platform_of` for the file ``path``: a ConfigError
    naming the file, its line and the key path."""
    def fail(loc: tuple, msg: str) -> None:
        raise ConfigError(path, _fmt(loc), msg, line=line_of(load_yaml(path)[1], loc))   # read again for the line

    return fail


def platform_of(cfg: RigConfig, fail) -> Platform:
    """The platform of a validated rig config; ``fail(loc, message)`` raises on a check."""
    pf = cfg.platform
    names = tuple(pf.struts)
    pairs = _chambers(cfg, fail)
    a, b = _joints(cfg, fail)
    _, length = geo.unit_vectors(a, b)
    for i, n in enumerate(names):
        if not length[i] >= MIN_STRUT_LENGTH_M:
            where = ("platform", "layout") if pf.layout is not None else ("platform", "struts", n, "payload_m")
            fail(where, f"strut {n}'s joints coincide (length {length[i]:.3g} m): a strut needs a base joint and "
                        f"a payload joint apart")
    load = pf.payload
    inertia = np.array(load.inertia_kg_m2, float)
    _check_inertia(inertia, fail)
    com = np.array(load.com_m, float)
    point = com if pf.point_m is None else np.array(pf.point_m, float)
    J = geo.jacobian(a, b, point)
    rank, cond, sv = geo.rank_and_condition(J)
    if rank < 6:
        free = _free_direction(J)
        where = ("platform", "layout") if pf.layout is not None else ("platform", "struts")
        fail(where, f"the struts' geometry has rank {rank} (singular values of J "
                    f"{', '.join(f'{x:.3g}' for x in sv)}): the payload is free in {6 - rank} "
                    f"direction{'s' if rank < 5 else ''} ({'one: ' if rank < 5 else ''}{free}); a platform needs "
                    f"rank 6")
    W = geo.weight_wrench(load.mass_kg, com, point, pf.gravity_m_s2)
    tau = geo.min_norm_forces(J, W)
    geoms = tuple((geometry_of(cfg, lo), geometry_of(cfg, up)) for lo, up in pairs)
    wp = []
    for i in range(len(names)):
        p_l, p_u, ok = _work_point(cfg, pairs[i], geoms[i], tau[i])
        if not ok:
            _cannot_carry(cfg, names[i], pairs[i], geoms[i], tau[i], fail)
        wp.append((p_l, p_u))
    wp = np.array(wp)
    k = np.array([strut_stiffness(wp[i, 0], wp[i, 1], *geoms[i], cfg.gas.n) for i in range(len(names))])
    c = np.array([pf.struts[n].damping_n_s_per_m for n in names])
    K, C = geo.cartesian_matrix(J, k), geo.cartesian_matrix(J, c)
    M = geo.mass_matrix(load.mass_kg, inertia, com, point)
    Kf = lambda keep, t: geo.preload_stiffness(a[keep], b[keep], point, t)   # noqa: E731
    Kg = geo.gravity_stiffness(load.mass_kg, com, point, pf.gravity_m_s2)
    K_t = K + Kf(slice(None), tau) + Kg
    failed = []
    for i, n in enumerate(names):
        keep = np.arange(len(names)) != i
        Ji = J[keep]
        r_i, c_i, _ = geo.rank_and_condition(Ji)
        C_i = geo.cartesian_matrix(Ji, c[keep])
        fail_i = dict(strut=n, rank=r_i, condition=c_i, modes=geo.modes(geo.cartesian_matrix(Ji, k[keep]), M, C_i))
        if r_i == 6:                          # the others carry the weight: minimum norm, as all of them do
            t_i = geo.min_norm_forces(Ji, W)
            carried = [_work_point(cfg, pairs[j], geoms[j], t) for j, t in zip(np.flatnonzero(keep), t_i)]
            k_i = np.array([strut_stiffness(p_l, p_u, *geoms[j], cfg.gas.n)
                            for j, (p_l, p_u, _) in zip(np.flatnonzero(keep), carried)])
            Kt_i = geo.cartesian_matrix(Ji, k_i) + Kf(keep, t_i) + Kg
            wp_i = np.insert(np.array([(p_l, p_u) for p_l, p_u, _ in carried]), i, cfg.gas.atmosphere, axis=0)
            fail_i.update(force_n=np.insert(t_i, i, 0.0), work_points_pa=wp_i, carried=all(ok for *_, ok in carried),
                          tangent=Kt_i, tangent_modes=geo.modes(_symmetric(Kt_i), M, C_i),
                          stable=geo.is_positive_definite(Kt_i))
        else:                                 # a mechanism: no stiffness holds its free direction
            fail_i.update(stable=False)
        failed.append(Failed(**fail_i))
    st = [pf.struts[n] for n in names]
    return Platform(names=names, chambers=pairs, geometry=geoms, base=a, top=b, mass_kg=load.mass_kg,
                    inertia_kg_m2=inertia, com=com, point=point, point_is_com=pf.point_m is None,
                    g=pf.gravity_m_s2, J=J, singular_values=sv, condition=cond, force_n=tau, work_points_pa=wp,
                    stiffness_n_per_m=k, damping_n_s_per_m=c, K=K, C=C, M=M, modes=geo.modes(K, M, C),
                    tangent=K_t, tangent_modes=geo.modes(_symmetric(K_t), M, C), failed=tuple(failed),
                    stroke_limit_m=np.array([s.stroke_limit_mm * 1e-3 for s in st]),
                    end_stop_stiffness_n_per_m=np.array([s.end_stop_stiffness_n_per_m for s in st]),
                    end_stop_damping_n_s_per_m=np.array([s.end_stop_damping_n_s_per_m for s in st]))


def _chambers(cfg: RigConfig, fail) -> tuple[tuple[str, str], ...]:
    """Each strut's (lower, upper) chamber names, checked against ``chambers:``."""
    held: dict[str, tuple] = {}
    out = []
    if cfg.strut is not None:
        fail(("strut",), "a platform rig has no strut block: each strut's mechanics are in platform.struts")
    for name, st in cfg.platform.struts.items():
        for side in ("lower", "upper"):
            chamber, loc = getattr(st, side), ("platform", "struts", name, side)
            if chamber not in cfg.chambers:
                fail(loc, f"no chamber {chamber!r} in chambers (there: {', '.join(cfg.chambers)})")
            if chamber in held:
                fail(loc, f"chamber {chamber!r} is already held by {_fmt(held[chamber])}; each chamber "
                          f"belongs to one strut")
            if cfg.chambers[chamber].side != side:
                fail(loc, f"chamber {chamber!r} has side {cfg.chambers[chamber].side!r}; a strut's {side} chamber "
                          f"has side {side!r}")
            held[chamber] = loc
        l0 = {c: geometry_of(cfg, c).half_length_m for c in (st.lower, st.upper)}
        shortest = min(l0, key=l0.get)
        if st.stroke_limit_mm * 1e-3 >= 0.5 * l0[shortest]:            # as today's strut (rtctl.config)
            fail(("platform", "struts", name, "stroke_limit_mm"),
                 f"must stay below half the shortest chamber length l0 = V/A ({shortest}: {l0[shortest] * 1e3:.1f} mm), "
                 f"got {st.stroke_limit_mm:g}")
        out.append((st.lower, st.upper))
    for chamber in cfg.chambers:
        if chamber not in held:
            fail(("chambers", chamber), "held by no strut of platform.struts: on a platform every chamber "
                                        "is a strut's lower or upper one")
    return tuple(out)


def _joints(cfg: RigConfig, fail) -> tuple[np.ndarray, np.ndarray]:
    """(a, b): the struts' joints, from ``layout:`` or from each strut's ``base_m`` and ``payload_m``."""
    pf = cfg.platform
    lay, n = pf.layout, len(pf.struts)
    if lay is not None:
        for name, st in pf.struts.items():
            for key in ("base_m", "payload_m"):
                if getattr(st, key) is not None:
                    fail(("platform", "struts", name, key), "give the joints in platform.layout or in every "
                                                           "strut, not both")
        want = OCTO_STRUTS if lay.kind == "octo_strut" else CUBIC_STRUTS
        if n != want:
            fail(("platform", "layout", "kind"), f"{lay.kind} lays out {want} struts; platform.struts has {n}")
        if lay.kind == "octo_strut":
            return octo_strut_joints(lay.base_radius_m, lay.payload_radius_m, lay.base_height_m, lay.payload_height_m,
                                     lay.base_pair_deg, lay.payload_pair_deg, lay.rotation_deg)
        return cubic_joints(lay.edge_m, lay.centre_m, lay.base_height_m, lay.payload_height_m, lay.rotation_deg)
    for name, st in pf.struts.items():
        for key in ("base_m", "payload_m"):
            if getattr(st, key) is None:
                fail(("platform", "struts", name, key), "required key is missing (or give platform.layout)")
    return (np.array([st.base_m for st in pf.struts.values()], float),
            np.array([st.payload_m for st in pf.struts.values()], float))


def _check_inertia(inertia: np.ndarray, fail) -> None:
    """A rigid body's inertia about its centre of mass: symmetric, positive definite, and each
    principal moment at most the sum of the other two."""
    loc = ("platform", "payload", "inertia_kg_m2")
    if not np.allclose(inertia, inertia.T, rtol=1e-9, atol=0.0):
        fail(loc, "must be symmetric (I_xy = I_yx, ...), got " + _rows(inertia))
    eig = np.linalg.eigvalsh(inertia)
    if not eig[0] > 0:
        fail(loc, f"must be positive definite (principal moments {', '.join(f'{x:.4g}' for x in eig)} kg m^2), "
                  f"got {_rows(inertia)}")
    if eig[2] > (eig[0] + eig[1]) * (1 + 1e-9):
        fail(loc, f"is not a rigid body's: its largest principal moment ({eig[2]:.4g} kg m^2) exceeds the sum of "
                  f"the other two ({eig[0]:.4g} + {eig[1]:.4g})")


def _rows(x: np.ndarray) -> str:
    return "[" + ", ".join("[" + ", ".join(f"{v:g}" for v in row) + "]" for row in x) + "]"


def _free_direction(J: np.ndarray) -> str:
    """The payload's free direction (the null space of J) in words."""
    _, _, vt = np.linalg.svd(J)
    v = vt[-1]
    return describe(v / np.max(np.abs(v)), weights=np.ones(6))


AXES = geo.AXES


def describe(shape: np.ndarray, weights: np.ndarray) -> str:
    """A mode shape (or a free direction) in words: its axes with their share of the energy
    ``weights_j shape_j^2``, the largest first, those of 5 % and more."""
    e = np.asarray(weights, float) * np.asarray(shape, float) ** 2
    share = e / e.sum()
    parts = [f"{AXES[j]} {share[j]:.0%}" for j in np.argsort(-share) if share[j] >= 0.05]
    return " + ".join(parts)


def _work_point(cfg: RigConfig, pair: tuple[str, str], geoms, tau: float) -> tuple[float, float, bool]:
    """The strut's (p_lower, p_upper), Pa abs, that carry ``tau`` (N) by Eq. 3 (module
    docstring), and whether they do (False: the pressures clipped at the limits give less)."""
    lower, upper = pair
    g_l, g_u = geoms
    p_a = cfg.gas.atmosphere
    lo, hi = max(p_a, cfg.limits.min_pressure), cfg.limits.max_pressure
    base_l, base_u = cfg.chambers[lower].work_point, cfg.chambers[upper].work_point
    f0 = pneumatic_force(base_u, base_l, g_u.area_m2, g_l.area_m2, p_a)
    p_l, p_u, given = _split(tau - f0, g_l.area_m2, g_u.area_m2, lo, hi, lo, hi, base_l, base_u)
    return p_l, p_u, abs(given - (tau - f0)) <= _FORCE_TOLERANCE * max(abs(tau), 1.0)


def _cannot_carry(cfg: RigConfig, name: str, pair: tuple[str, str], geoms, tau: float, fail) -> None:
    """The one line for a payload the struts cannot carry: strut ``name`` would need ``tau``."""
    (lower, upper), (g_l, g_u) = pair, geoms
    p_a = cfg.gas.atmosphere
    lo, hi = max(p_a, cfg.limits.min_pressure), cfg.limits.max_pressure
    f_lo = pneumatic_force(hi, lo, g_u.area_m2, g_l.area_m2, p_a)     # Eq. 3: lower at its least, upper full
    f_hi = pneumatic_force(lo, hi, g_u.area_m2, g_l.area_m2, p_a)
    fail(("platform", "payload", "mass_kg"),
         f"the struts cannot carry {cfg.platform.payload.mass_kg:g} kg: strut {name} would need {tau:.0f} N "
         f"(Eq. 3), its chambers {lower} and {upper} give {f_lo:.0f} .. {f_hi:.0f} N between "
         f"{lo:.0f} Pa abs (atmosphere or limits.min_pressure) and "
         f"limits.max_pressure ({hi:.0f} Pa abs)")


def _symmetric(K: np.ndarray) -> np.ndarray:
    """A tangent stiffness's symmetric part (it is symmetric at equilibrium, to rounding; eigh
    reads one triangle)."""
    return 0.5 * (K + K.T)

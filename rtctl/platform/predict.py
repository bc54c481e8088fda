"""The 6x6 transmissibility the linearised platform predicts: a rigid payload on n struts, each
strut its own linearised cascade (:mod:`rtctl.analysis.cascade`).

A platform run writes what the prediction needs to ``cascade.json`` (:func:`platform_cascade_params`:
the joints, the point P, the payload, the struts' static forces, one strut cascade per strut in
today's shape, the outer loop's mode and gains); :func:`predict_platform` turns it into
``T(f)`` (nf, 6, 6), ``T[:, i, j]`` = the payload's axis i over the base's axis j, both poses
``[x y z rx ry rz]`` of the point P in the base frame (m, rad; the same for accelerations).

At each frequency the payload's pose X (about P, absolute) under the base's pose Xb (the base's
motion at P) solves the linearised Newton-Euler equations about P:

    -w^2 M X = J^T (A o J (X - Xb)) + J^T (G o F) - K_f (X - Xb) - K_g X + K_b Xb

- M the payload's mass matrix about P (:func:`rtctl.platform.geometry.mass_matrix`), J the
  small-motion Jacobian (``dl = J dX``); each strut's stroke is ``J_i (X - Xb)`` (the base's
  rotation moves a_i and b_i alike along the strut's axis);
- each strut's axial force ``A_i S_i + G_i F_i`` (:func:`rtctl.analysis.cascade.strut_response`:
  the passive strut through its pressure loop, or through its bleed with the valves held, and
  the force demand F_i through the MPC, valve and chambers);
- the static terms, :mod:`rtctl.platform.geometry`'s (their one home; tests/test_platform_geometry.py
  and this module's tests difference them on the sim): K_f the preload's geometric stiffness
  (:func:`~rtctl.platform.geometry.preload_stiffness`, Eq. G1: the struts' static forces f_i
  turning with their axes and arms, on the pose relative to the base), K_g the weight's
  (:func:`~rtctl.platform.geometry.gravity_stiffness`, G2: on the payload's absolute rotation,
  gravity does not turn with the base) and ``K_b = turned_wrench(J^T tau)`` (the struts' static
  wrench turning with the base's rotation);
- the outer loop's demand F (n): ``decentralized``, each strut's own law from its stroke and its
  colocated geophone ``J_i X`` (:func:`rtctl.analysis.cascade.outer_demand`); ``modal``, the
  skyhook per suspension mode, ``F = (J^T)^+ W + per_s o J (X - Xb)`` with
  ``W = -M Phi diag(2 zeta_k w_k) Phi^T M X'_hat`` and ``X'_hat = J^+ (V o J X)``, V each
  geophone's chain through its extension and high-pass (:func:`rtctl.analysis.cascade.sensed_velocity`),
  Phi, w_k the tangent modes of ``rtctl platform``, ``eig(K_t, M)`` with ``K_t = J^T diag(k) J + K_f
  + K_g`` (:func:`rtctl.platform.geometry.tangent_stiffness`: the modes the sim and the rig have,
  ``Phi^T M Phi = I``), so that in modal coordinates the law adds ``2 zeta_k w_k`` to mode k
  alone (times the struts' demand-to-force and the sensors' chain, near 1 in the modes' band:
  a mode near a geophone extension's corner sees its phase lead, and a skyhook there softens
  the mode as much as it damps it, as the tests' TALL layout's 0.40 Hz pair under the strut
  rig's 1 Hz geophone extended to 0.2 Hz); off (``active: false``) or with the valves held: no
  demand;
- a strut ``held`` (``platform.on_strut_fault: hold``, its valves held where they are) is the
  open-loop strut with its bleed and no demand, and the modal loop goes on with J without its
  row (the rest must have rank 6).

The null-space pressure balancing, limits, saturation, a dropped sensor and a velocity
compensation (Sec. 5.4) are not in the linear model. The static terms matter: on
config/platform.yaml they take the modes from the 1.35 (x2), 1.60, 2.33 (x2), 2.91 Hz of
``J^T diag(k) J`` to the tangent 1.23 (x2), 1.50, 2.10 (x2), 2.84 Hz; on the first, taller layout
(tests/test_platform_predict.py's TALL) the lateral-rocking pair from 0.70 to 0.40 Hz, the
vertical from 1.83 to 1.64 Hz. With the valves held and the bleed, the air holds nothing at
rest and that platform topples: real poles at 1.78 and 0.44 1/s (x/ry, y/rx),
0.40 (rz) and 0.11 (z); PlatformRig diverges along x and ry at the fastest one's rate. A
platform of one vertical strut under its payload's centre of mass is today's strut: its z/z
entry is :func:`rtctl.analysis.cascade.predict`'s (tests/test_platform_predict.py).
Not real-time; numpy only (and the platform's config at :func:`platform_cascade_params`).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numpy as np

from rtctl.analysis.cascade import frequencies, outer_demand, sensed_velocity, strut_response
from rtctl.control.platform_loops import held_modes
from rtctl.platform import geometry as geo

__all__ = ["MODES", "PEAK_BAND_HZ", "PlatformLoop", "platform_cascade_params", "dynamic_stiffness", "predict_platform",
           "default_loops", "predicted_peaks"]

#: The outer loop's modes a platform's prediction knows.
MODES = ("decentralized", "modal")
#: The band :func:`predicted_peaks` looks for the peaks in, Hz, and its grid's points per decade.
PEAK_BAND_HZ = (0.1, 100.0)
_PER_DECADE = 400


@dataclass(frozen=True)
class PlatformLoop:
    """A platform's outer loop given directly, not by an experiment (``rtctl platform --predict``):
    its ``mode`` (one of :data:`MODES`), each strut's :class:`rtctl.control.isolation.IsolationGains`
    (``gains``, config order; the passive platform: ``active=False``), and the modal loop's
    damping ratio per tangent mode (``modes``, [{damping_ratio}] x 6)."""

    mode: str
    gains: tuple
    modes: list | None = None


def predict_platform(params: dict, f_hz) -> np.ndarray:
    """Complex 6x6 transmissibility (nf, 6, 6), payload over base at the point P, at ``f_hz``
    (Hz), from a platform run's ``cascade.json`` (module docstring): ``T = Z^-1 R``
    (:func:`dynamic_stiffness`). Raises what :func:`dynamic_stiffness` raises."""
    Z, R = dynamic_stiffness(params, f_hz)
    return np.linalg.solve(Z, R)


def dynamic_stiffness(params: dict, f_hz, *, demand: bool = False) -> tuple[np.ndarray, ...]:
    """The linearised platform's equations ``Z X = R Xb`` at ``f_hz`` (Hz) as (Z, R), each
    (nf, 6, 6) complex (module docstring's equation, X's terms on the left). With the valves
    held, ``f_hz`` may be complex (``s / (2 pi j)``, see :func:`rtctl.analysis.cascade.strut_response`):
    a real s > 0 where ``det Z`` is 0 is a pole that makes the platform diverge. Raises
    ValueError for an outer-loop mode it does not know, a modal loop without its six damping
    ratios or with the struts not held of rank below 6, or a strut without a first-order
    chamber model. ``demand``: also the outer loop's force demand per strut, ``F = Dx X + Ds (X - Xb)``,
    as (Z, R, Dx, Ds), Dx and Ds (nf, n, 6) (what :mod:`rtctl.platform.launch` needs for the chambers'
    pressures)."""
    f = frequencies(f_hz)
    w = 2.0 * np.pi * f
    pl = params["platform"]
    a, b = np.array(pl["base_m"], float), np.array(pl["payload_m"], float)
    P, com = np.array(pl["point_m"], float), np.array(pl["com_m"], float)
    J = geo.jacobian(a, b, P)
    M = geo.mass_matrix(pl["mass_kg"], np.array(pl["inertia_kg_m2"], float), com, P)
    tau = np.array(pl["force_n"], float)
    K_f = geo.preload_stiffness(a, b, P, tau)                      # on X - Xb (G1)
    K_g = geo.gravity_stiffness(pl["mass_kg"], com, P, pl["gravity_m_s2"])   # on X (G2)
    K_b = geo.turned_wrench(J.T @ tau)                             # on Xb: the struts' wrench turning with the base
    struts = params["struts"]
    iso = params.get("isolation") or {}
    mode = iso.get("mode", "decentralized")
    if mode not in MODES:
        raise ValueError(f"isolation mode {mode!r}: the platform's prediction knows {', '.join(MODES)}")
    held = np.array([bool(s.get("held")) for s in struts])
    struts = [{**s, "mpc": None, "isolation": None} if h else s for s, h in zip(struts, held)]
    resp = [strut_response(s, f) for s in struts]
    A = np.stack([r.stroke for r in resp], axis=1)                 # (nf, n)
    G = np.stack([r.demand for r in resp], axis=1)
    demands = [outer_demand(s, f) for s in struts]
    per_x = np.stack([d[0] for d in demands], axis=1)
    per_s = np.stack([d[1] for d in demands], axis=1)
    Ds = per_s[:, :, None] * J                                     # demand per relative pose (nf, n, 6)
    live = ~held
    if mode == "decentralized":
        Dx = per_x[:, :, None] * J                                 # each strut's own geophone
    elif not (iso.get("active") and live.any() and all(s["isolation"] and s["isolation"]["active"]
                                                        for s, h in zip(struts, held) if not h)):
        Dx = np.zeros_like(Ds)                                     # off, or the valves held
    else:
        Jl = J[live]
        if np.linalg.matrix_rank(Jl, tol=geo.RANK_TOLERANCE * np.linalg.norm(Jl, 2)) < 6:
            raise ValueError(f"the modal outer loop needs rank 6 of the struts not held; "
                             f"{int(np.sum(live))} struts give rank {np.linalg.matrix_rank(Jl)}")
        V = np.stack([sensed_velocity(s["isolation"], f, 1.0 / s["loop_rate_hz"])
                      for s, h in zip(struts, held) if not h], axis=1)
        shapes = np.array(pl["modes"]["shapes"], float)
        wk = 2.0 * np.pi * np.array(pl["modes"]["frequency_hz"], float)
        if not iso.get("modes") or len(iso["modes"]) != len(wk):
            raise ValueError(f"the modal outer loop needs {len(wk)} damping ratios (isolation.modes), got "
                             f"{iso.get('modes')!r}")
        if not np.all(wk > 0.0):
            raise ValueError(f"the modal outer loop damps the platform's tangent modes; these are not all modes "
                             f"(a frequency <= 0 Hz is a divergence or a free direction): "
                             f"{', '.join(f'{x:.3g}' for x in wk / (2.0 * np.pi))} Hz")
        zeta = np.array([m["damping_ratio"] for m in iso["modes"]], float)
        C_sky = M @ shapes @ np.diag(2.0 * zeta * wk) @ shapes.T @ M
        law = -np.linalg.pinv(Jl.T) @ C_sky @ np.linalg.pinv(Jl)    # demand per sensed strut velocity
        Dx = np.zeros_like(Ds)
        Dx[:, live] = law @ (V[:, :, None] * Jl)
    JT = J.T
    stiff = JT @ (A[:, :, None] * J)                               # J^T diag(A) J (nf, 6, 6)
    Z = -(w ** 2)[:, None, None] * M - stiff - JT @ (G[:, :, None] * (Dx + Ds)) + K_f + K_g
    R = -stiff - JT @ (G[:, :, None] * Ds) + K_f + K_b
    if demand:
        return Z, R, Dx, Ds
    return Z, R


def platform_cascade_params(cfg, exp, pf, *, plans=None, held=(), loop: PlatformLoop | None = None) -> dict:
    """What :func:`predict_platform` needs of a platform run, as plain JSON (``cascade.json``).

    ``cfg``: the rig as run (the experiment's overrides applied); ``exp``: the
    :class:`rtctl.experiment.LoadedExperiment` (its ``open_loop``, its outer loop's gains
    ``isolation`` applied to every strut, ``spec.isolation.mode`` and ``.modes``), or None for
    the valves held at their work points; ``pf``: the :class:`rtctl.platform.model.Platform`.
    ``plans``: the run's chamber plans (``rtctl.plant.plan``); None: designed here with every
    chamber linearised at the platform's work point (the static solver's). Each strut's entry
    is today's ``cascade.json`` of a strut carrying its share (``payload_kg`` = f_i / g) with
    its two chambers. ``held``: the names of struts held (a strut fault under
    ``platform.on_strut_fault: hold``), or {name: the fault's kind}: each gets ``"held": true``,
    and with one strut held the modal loop's modes are those it leaves
    (:func:`rtctl.control.platform_loops.held_modes`, the loop's own: the whole platform's for its
    own sensor or no kind, the platform without that strut's for a valve stuck or a stroke at
    its stop). Raises ValueError
    for a name that is no strut's. ``loop``: a :class:`PlatformLoop` in place of ``exp``'s outer loop (its
    gains per strut; ``isolation.gains`` is then their list). Not real-time (designs the MPC when
    ``plans`` is None).
    """
    from rtctl.config import Strut
    from rtctl.plant import cascade_params, plan

    unknown = set(held) - set(pf.names)
    if unknown:
        raise ValueError(f"no strut {', '.join(sorted(unknown))} to hold; the platform's: {', '.join(pf.names)}")
    if plans is None:
        plans = plan(_at_work_points(cfg, pf))
    if loop is not None:
        open_loop, gains, mode, modes = False, loop.gains[0], loop.mode, loop.modes
        each = tuple(loop.gains)
        if len(each) != len(pf.names):
            raise ValueError(f"{len(each)} struts' gains for a platform of {len(pf.names)} struts")
    else:
        open_loop = exp is None or exp.open_loop
        gains = None if exp is None or open_loop else exp.isolation
        mode, modes = _mode_of(exp)
        each = (gains,) * len(pf.names)
    struts = []
    for i, name in enumerate(pf.names):
        lower, upper = pf.chambers[i]
        share = Strut.model_construct(payload_kg=float(pf.force_n[i]) / pf.g,
                                      damping_n_s_per_m=float(pf.damping_n_s_per_m[i]), gravity_m_s2=pf.g)
        sub = cfg.model_copy(update={"strut": share, "chambers": {lower: cfg.chambers[lower],
                                                                   upper: cfg.chambers[upper]}})
        sub._path = cfg.path
        struts.append({"name": name, **cascade_params(sub, plans, isolation=each[i], open_loop=open_loop),
                       **({"held": True} if name in held else {})})
    kinds = dict(held) if isinstance(held, dict) else dict.fromkeys(held)
    m = pf.tangent_modes                  # the modes the sim and the rig have: eig(K_t, M)
    if len(kinds) == 1:                   # the modes the held strut leaves (the loop's rule)
        (name, kind), = kinds.items()
        m = held_modes(pf, pf.names.index(name), kind) or m
    return {"platform": {"names": list(pf.names), "base_m": pf.base.tolist(), "payload_m": pf.top.tolist(),
                         "point_m": pf.point.tolist(), "com_m": pf.com.tolist(), "mass_kg": pf.mass_kg,
                         "inertia_kg_m2": pf.inertia_kg_m2.tolist(), "mass_matrix": pf.M.tolist(),
                         "gravity_m_s2": pf.g, "force_n": pf.force_n.tolist(),
                         "work_points_pa": pf.work_points_pa.tolist(),
                         "modes": {"frequency_hz": m.frequency_hz.tolist(), "shapes": m.shapes.tolist()}},
            "struts": struts,
            "isolation": None if gains is None else {"mode": mode, "active": gains.active,
                                                      "gains": (dataclasses.asdict(gains) if loop is None else
                                                                [dataclasses.asdict(g) for g in each]),
                                                      "modes": modes}}


def default_loops(pf, zeta: float) -> dict[str, PlatformLoop]:
    """The three loops ``rtctl platform --predict`` compares, each with the outer loop's default
    gains (:class:`rtctl.control.isolation.IsolationGains`: the 0.05 Hz high-pass on an ideal
    geophone, the force feed-forward, no relative damping or position term):

    - ``passive``: the outer loop off, each strut's pressure loop tracking its sealed-chamber
      pressures (Eq. 2), as ``isolation: off``;
    - ``decentralized``: each strut's skyhook on its own geophone, ``c_sky,i = 2 zeta sqrt(k_i
      m_i)`` with k_i its Eq. 4 stiffness and ``m_i = f_i / g`` its share of the weight (the
      strut's ``skyhook_damping_ratio``);
    - ``modal``: the skyhook per tangent mode, damping ratio ``zeta`` on each of the six.
    """
    from rtctl.control.isolation import IsolationGains

    m = pf.force_n / pf.g
    sky = 2.0 * zeta * np.sqrt(np.maximum(pf.stiffness_n_per_m * m, 0.0))
    n = len(pf.names)
    return {"passive": PlatformLoop("decentralized", (IsolationGains(active=False),) * n),
            "decentralized": PlatformLoop("decentralized", tuple(IsolationGains(active=True, skyhook_n_s_per_m=float(c))
                                                                 for c in sky)),
            "modal": PlatformLoop("modal", (IsolationGains(active=True),) * n, [{"damping_ratio": float(zeta)}] * 6)}


def predicted_peaks(cfg, pf, zeta: float, *, band_hz=PEAK_BAND_HZ, plans=None) -> dict:
    """The predicted peaks of ``||T||_F / sqrt 6`` and of each diagonal entry of the 6x6
    transmissibility (payload over base at the platform's point P) for the loops of
    :func:`default_loops`: ``{"damping_ratio", "band_hz", "loops": {name: {"skyhook_n_s_per_m"
    (per strut, decentralized only), "frobenius": {frequency_hz, magnitude_db}, "entries":
    {"x/x": {frequency_hz, magnitude_db}, ...}}}}``. Each peak is the largest of
    :func:`predict_platform` on a grid of :data:`_PER_DECADE` points a decade over ``band_hz``,
    refined between its grid neighbours (40 steps). ``plans``: as :func:`platform_cascade_params`
    (None: designed once here for the three). Raises ValueError for a platform whose tangent
    stiffness is not positive definite (it falls). Not real-time (about half a second a loop)."""
    from rtctl.plant import plan

    if not geo.is_positive_definite(pf.tangent):
        raise ValueError(f"the platform's tangent stiffness is not positive definite (tangent modes "
                         f"{', '.join(f'{x:.3g}' for x in pf.tangent_modes.frequency_hz)} Hz, a negative one a "
                         f"divergence): it falls, there is no transmissibility to predict")
    lo, hi = (float(x) for x in band_hz)
    f = np.geomspace(lo, hi, int(round(_PER_DECADE * math.log10(hi / lo))) + 1)
    plans = plan(_at_work_points(cfg, pf)) if plans is None else plans
    measures = [("frobenius", lambda T: np.linalg.norm(T, axis=(1, 2)) / math.sqrt(6.0))]
    measures += [(f"{a}/{a}", lambda T, k=k: np.abs(T[:, k, k])) for k, a in enumerate(geo.AXES)]
    out = {"damping_ratio": float(zeta), "band_hz": [lo, hi], "loops": {}}
    for name, loop in default_loops(pf, zeta).items():
        params = platform_cascade_params(cfg, None, pf, plans=plans, loop=loop)
        T = predict_platform(params, f)
        fine = []
        for _, of in measures:
            i = int(np.argmax(of(T)))
            fine.append(np.geomspace(f[max(i - 1, 0)], f[min(i + 1, len(f) - 1)], 41))
        Tf = predict_platform(params, np.concatenate(fine)).reshape(len(measures), 41, 6, 6)
        peaks = {}
        for (key, of), fk, Tk in zip(measures, fine, Tf):
            y = of(Tk)
            j = int(np.argmax(y))
            peaks[key] = {"frequency_hz": float(fk[j]), "magnitude_db": float(20.0 * np.log10(y[j]))}
        entry = {"frobenius": peaks.pop("frobenius"), "entries": peaks}
        if name == "decentralized":
            entry["skyhook_n_s_per_m"] = [g.skyhook_n_s_per_m for g in loop.gains]
        out["loops"][name] = entry
    return out


def _mode_of(exp) -> tuple[str, list | None]:
    """The experiment's outer-loop mode and its six modal damping ratios (``isolation.modes``)."""
    spec = getattr(getattr(exp, "spec", None), "isolation", None)
    mode = getattr(spec, "mode", None) or "decentralized"
    raw = getattr(spec, "modes", None)
    modes = None if raw is None else [{"damping_ratio": float(m["damping_ratio"] if isinstance(m, dict)
                                                              else m.damping_ratio)} for m in raw]
    return mode, modes


def _at_work_points(cfg, pf):
    """The rig config with every chamber's work point at the platform's (Pa abs), so that the
    chambers' linear models and MPC designs are the ones of the pressures the struts carry
    (:func:`rtctl.plant.with_static_work_points`)."""
    from rtctl.plant import with_static_work_points

    return with_static_work_points(cfg, pf)

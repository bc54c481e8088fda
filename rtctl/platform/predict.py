"""The 6x6 transmissibility the linearised platform predicts: a rigid payload on n struts, each
strut its own linearised cascade (:mod:`rtctl.analysis.cascade`).

A platform run writes what the prediction needs to ``cascade.json`` (:func:`platform_cascade_params`:
the joints, the point P, the payload, the struts' static forces, one strut cascade per strut in
today's shape, the outer loop's mode and gains); :func:`predict_platform` turns it into
``T(f)`` (nf, 6, 6), ``T[:, i, j]`` = the payload's axis i over the base's axis j, both poses
``[x y z rx ry rz]`` of the point P in the base frame (m, rad; the same for accelerations).

At each frequency the payload's pose X (about P, absolute) under the base's pose Xb (the base's
motion at P) solves the linearised Newton-Euler equations about P:

    -w^2 M X = J^T (A o J (X - Xb)) + J^T (G o F) + G_rel (X - Xb) + G_abs X + G_base Xb

- M the payload's mass matrix about P (:func:`rtctl.platform.geometry.mass_matrix`), J the
  small-motion Jacobian (``dl = J dX``); each strut's stroke is ``J_i (X - Xb)`` (the base's
  rotation moves a_i and b_i alike along the strut's axis);
- each strut's axial force ``A_i S_i + G_i F_i`` (:func:`rtctl.analysis.cascade.strut_response`:
  the passive strut through its pressure loop, or through its bleed with the valves held, and
  the force demand F_i through the MPC, valve and chambers);
- the static terms of the preloaded struts and of gravity (:func:`static_wrench_matrices`): the
  struts' static forces f_i turning with their axes (which follow the two joints' relative
  motion, and the base's rotation), the moment arms turning with the payload, and the weight
  fixed in the base frame while the payload turns;
- the outer loop's demand F (n): ``decentralized``, each strut's own law from its stroke and its
  colocated geophone ``J_i X`` (:func:`rtctl.analysis.cascade.outer_demand`); ``modal``, the
  skyhook per suspension mode, ``F = (J^T)^+ W + per_s o J (X - Xb)`` with
  ``W = -M Phi diag(2 zeta_k w_k) Phi^T M X'_hat`` and ``X'_hat = J^+ (V o J X)``, V each
  geophone's chain through its extension and high-pass (:func:`rtctl.analysis.cascade.sensed_velocity`),
  Phi, w_k the modes of ``rtctl platform`` (``Phi^T M Phi = I``); off (``active: false``) or
  with the valves held: no demand;
- a strut ``held`` (``platform.on_strut_fault: hold``, its valves held where they are) is the
  open-loop strut with its bleed and no demand, and the modal loop goes on with J without its
  row (the rest must have rank 6).

The null-space pressure balancing, limits, saturation, a dropped sensor and a velocity
compensation (Sec. 5.4) are not in the linear model. The static terms matter: on
config/platform.yaml they take the lateral-rocking modes from the 0.70 Hz of ``J^T diag(k) J``
to 0.40 Hz, the vertical from 1.83 to 1.64 Hz (with the struts' air springs; the modal loop's
Phi, w_k are the ones ``cascade.json`` holds). With the valves held and the bleed, the air
holds nothing at rest and the platform topples: real poles at 1.78 and 0.44 1/s (x/ry, y/rx),
0.40 (rz) and 0.11 (z); PlatformRig diverges along x and ry at the fastest one's rate. A
platform of one vertical strut under its payload's centre of mass is today's strut: its z/z
entry is :func:`rtctl.analysis.cascade.predict`'s (tests/test_platform_predict.py).
Not real-time; numpy only (and the platform's config at :func:`platform_cascade_params`).
"""

from __future__ import annotations

import dataclasses

import numpy as np

from rtctl.analysis.cascade import frequencies, outer_demand, sensed_velocity, strut_response
from rtctl.platform import geometry as geo

__all__ = ["MODES", "platform_cascade_params", "static_wrench_matrices", "dynamic_stiffness", "predict_platform"]

#: The outer loop's modes a platform's prediction knows.
MODES = ("decentralized", "modal")


def static_wrench_matrices(a, b, point, forces_n, mass_kg: float, com, g: float):
    """The wrench on the payload about P (N, N m) that the struts' static forces and the weight
    add under small poses, as three (6, 6) matrices: ``dW = G_rel (X - Xb) + G_abs X + G_base Xb``.

    With r_i = b_i - P, e_i the strut's axis, l_i its length, f_i its static force (N, + pushes)
    and ``E_i = [I; [r_i]x]`` (6x3): the relative motion of strut i's ends is
    ``u_i = E_i^T (X - Xb) - l_i [e_i]x theta_b``, its axis turns by ``(I - e e^T) u_i / l_i``, so

    - ``G_rel = sum f_i / l_i E_i (I - e_i e_i^T) E_i^T`` (the preload's geometric stiffness,
      negated: inclined struts in compression soften the platform);
    - ``G_abs``: the rotation block ``sum f_i [e_i]x [r_i]x - m g [z]x [c - P]x`` (the moment
      arms turning with the payload's rotation theta; the weight at the centre of mass c, fixed
      along -z);
    - ``G_base``: the rotation columns ``-sum E_i f_i [e_i]x`` (the base's rotation theta_b
      turns every strut with it).

    A rigid rotation of base and payload together turns the struts' wrench with them and leaves
    the weight where it is. ``a``, ``b``: (n, 3) joints (m); ``point``, ``com``: (3,) m;
    ``forces_n``: (n,); ``g``: m/s^2. Not real-time.
    """
    a, b = np.asarray(a, float), np.asarray(b, float)
    e, length = geo.unit_vectors(a, b)
    P = np.asarray(point, float)
    G_rel, G_abs, G_base = np.zeros((6, 6)), np.zeros((6, 6)), np.zeros((6, 6))
    for e_i, l_i, r_i, f_i in zip(e, length, b - P, np.asarray(forces_n, float)):
        E = np.vstack([np.eye(3), geo.skew(r_i)])
        G_rel += (f_i / l_i) * E @ (np.eye(3) - np.outer(e_i, e_i)) @ E.T
        G_abs[3:, 3:] += f_i * geo.skew(e_i) @ geo.skew(r_i)
        G_base[:, 3:] -= f_i * E @ geo.skew(e_i)
    rc = np.asarray(com, float) - P
    G_abs[3:, 3:] -= mass_kg * g * geo.skew([0.0, 0.0, 1.0]) @ geo.skew(rc)
    return G_rel, G_abs, G_base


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
    G_rel, G_abs, G_base = static_wrench_matrices(a, b, P, pl["force_n"], pl["mass_kg"], com, pl["gravity_m_s2"])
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
        zeta = np.array([m["damping_ratio"] for m in iso["modes"]], float)
        C_sky = M @ shapes @ np.diag(2.0 * zeta * wk) @ shapes.T @ M
        law = -np.linalg.pinv(Jl.T) @ C_sky @ np.linalg.pinv(Jl)    # demand per sensed strut velocity
        Dx = np.zeros_like(Ds)
        Dx[:, live] = law @ (V[:, :, None] * Jl)
    JT = J.T
    stiff = JT @ (A[:, :, None] * J)                               # J^T diag(A) J (nf, 6, 6)
    Z = -(w ** 2)[:, None, None] * M - stiff - JT @ (G[:, :, None] * (Dx + Ds)) - G_rel - G_abs
    R = -stiff - JT @ (G[:, :, None] * Ds) - G_rel + G_base
    if demand:
        return Z, R, Dx, Ds
    return Z, R


def platform_cascade_params(cfg, exp, pf, *, plans=None, held=()) -> dict:
    """What :func:`predict_platform` needs of a platform run, as plain JSON (``cascade.json``).

    ``cfg``: the rig as run (the experiment's overrides applied); ``exp``: the
    :class:`rtctl.experiment.LoadedExperiment` (its ``open_loop``, its outer loop's gains
    ``isolation`` applied to every strut, ``spec.isolation.mode`` and ``.modes``), or None for
    the valves held at their work points; ``pf``: the :class:`rtctl.platform.model.Platform`.
    ``plans``: the run's chamber plans (``rtctl.plant.plan``); None: designed here with every
    chamber linearised at the platform's work point (the static solver's). Each strut's entry
    is today's ``cascade.json`` of a strut carrying its share (``payload_kg`` = f_i / g) with
    its two chambers. ``held``: the names of struts held (a strut fault under
    ``platform.on_strut_fault: hold``): each gets ``"held": true``. Raises ValueError for a name
    that is no strut's. Not real-time (designs the MPC when ``plans`` is None).
    """
    from rtctl.config import Strut
    from rtctl.plant import cascade_params, plan

    unknown = set(held) - set(pf.names)
    if unknown:
        raise ValueError(f"no strut {', '.join(sorted(unknown))} to hold; the platform's: {', '.join(pf.names)}")
    if plans is None:
        plans = plan(_at_work_points(cfg, pf))
    open_loop = exp is None or exp.open_loop
    gains = None if exp is None or open_loop else exp.isolation
    mode, modes = _mode_of(exp)
    struts = []
    for i, name in enumerate(pf.names):
        lower, upper = pf.chambers[i]
        share = Strut.model_construct(payload_kg=float(pf.force_n[i]) / pf.g,
                                      damping_n_s_per_m=float(pf.damping_n_s_per_m[i]), gravity_m_s2=pf.g)
        sub = cfg.model_copy(update={"strut": share, "chambers": {lower: cfg.chambers[lower],
                                                                   upper: cfg.chambers[upper]}})
        sub._path = cfg.path
        struts.append({"name": name, **cascade_params(sub, plans, isolation=gains, open_loop=open_loop),
                       **({"held": True} if name in held else {})})
    m = pf.modes
    return {"platform": {"names": list(pf.names), "base_m": pf.base.tolist(), "payload_m": pf.top.tolist(),
                         "point_m": pf.point.tolist(), "com_m": pf.com.tolist(), "mass_kg": pf.mass_kg,
                         "inertia_kg_m2": pf.inertia_kg_m2.tolist(), "mass_matrix": pf.M.tolist(),
                         "gravity_m_s2": pf.g, "force_n": pf.force_n.tolist(),
                         "work_points_pa": pf.work_points_pa.tolist(),
                         "modes": {"frequency_hz": m.frequency_hz.tolist(), "shapes": m.shapes.tolist()}},
            "struts": struts,
            "isolation": None if gains is None else {"mode": mode, "active": gains.active,
                                                      "gains": dataclasses.asdict(gains), "modes": modes}}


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
    chambers' linear models and MPC designs are the ones of the pressures the struts carry."""
    chambers = dict(cfg.chambers)
    for (lower, upper), (p_lower, p_upper) in zip(pf.chambers, pf.work_points_pa):
        chambers[lower] = chambers[lower].model_copy(update={"work_point": float(p_lower)})
        chambers[upper] = chambers[upper].model_copy(update={"work_point": float(p_upper)})
    out = cfg.model_copy(update={"chambers": chambers})
    out._path = cfg.path
    return out

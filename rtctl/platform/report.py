"""``rtctl platform CONFIG [--json] [--out FILE.png]``: the platform's joints, J, K, M, modes and
static load, its tangent stiffness and modes, each strut failed, and how linear J is.

The JSON's keys (every length in metres, in the base frame; pressures Pa abs): ``struts``
([{name, base_m, payload_m, stiffness_n_per_m, damping_n_s_per_m, force_n, work_points_pa
({chamber: Pa abs}, the lower chamber first)}]), ``payload`` ({mass_kg, inertia_kg_m2 (about
the centre of mass), com_m}), ``point_m`` (P, the point J, K and M are taken about),
``jacobian`` (n x 6), ``singular_values``, ``condition``, ``stiffness`` (6 x 6, the issue's
J^T diag(k) J), ``mass`` (6 x 6), ``modes`` ([{frequency_hz, damping_ratio, shape
(mass-normalised, about P)}]), ``tangent_stiffness`` (6 x 6: K plus the geometric stiffness of
the struts' static forces and of the weight, :func:`rtctl.platform.geometry.tangent_stiffness`),
``tangent_modes`` (its modes, as ``modes``), ``one_strut_failed`` ([{strut, rank, condition
(null below rank 6), modes_hz (K without the strut), tangent_modes_hz (the strut vented, the
others carrying the weight by their minimum-norm forces; null below rank 6; a negative value
is a divergence), stable (that tangent stiffness positive definite; false below rank 6: a
mechanism), carried (those forces inside their chambers' range), force_n (those forces, the
failed strut 0)}]), ``kinematics_error`` ([{axis, stroke_m, pose, error_m, relative}]: the
largest difference of J X from the exact strut lengths, each axis alone at largest strokes of
5, 10 and 20 mm, :func:`rtctl.platform.geometry.kinematics_error`). A failed strut that leaves
rank 5 leaves a mode at 0 Hz: the payload's free direction. ``--out`` draws the joints and
struts from above and from the side (:mod:`rtctl.platform.picture`).

``--predict`` adds the predicted 6x6 transmissibility's peaks (payload over base at P, the
linearised platform with each strut's cascade, :func:`rtctl.platform.predict.predicted_peaks`):
``||T||_F / sqrt 6`` and each diagonal entry, passive, decentralized (each strut's skyhook of
damping ratio ``--zeta``) and modal (``--zeta`` on each tangent mode), ``--zeta`` 0.3 unless
given (0 .. 2); the JSON's ``predicted`` holds them ({damping_ratio, band_hz, loops: {passive,
decentralized, modal: {frobenius, entries: {"x/x": {frequency_hz, magnitude_db}, ...}}}}).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

import numpy as np

from rtctl.config import ConfigError, RigConfig
from rtctl.platform.geometry import AXES, LINEARITY_STROKES_M, kinematics_error, shape_at
from rtctl.platform.model import Platform, describe, load_platform
from rtctl.ranges import DAMPING_RATIO_MAX
from rtctl.units import format_pressure

__all__ = ["platform_json", "platform_text", "platform_main", "mode_words", "predicted_text", "DEFAULT_ZETA"]

#: ``--predict``'s damping ratio unless ``--zeta`` gives one.
DEFAULT_ZETA = 0.3


def platform_json(pf: Platform) -> dict:
    """The platform as the JSON of ``rtctl platform --json`` (module docstring)."""
    return {
        "struts": [{"name": n, "base_m": pf.base[i].tolist(), "payload_m": pf.top[i].tolist(),
                    "stiffness_n_per_m": float(pf.stiffness_n_per_m[i]),
                    "damping_n_s_per_m": float(pf.damping_n_s_per_m[i]), "force_n": float(pf.force_n[i]),
                    "work_points_pa": dict(zip(pf.chambers[i], map(float, pf.work_points_pa[i])))}
                   for i, n in enumerate(pf.names)],
        "payload": {"mass_kg": pf.mass_kg, "inertia_kg_m2": pf.inertia_kg_m2.tolist(), "com_m": pf.com.tolist()},
        "point_m": pf.point.tolist(),
        "jacobian": pf.J.tolist(),
        "singular_values": pf.singular_values.tolist(),
        "condition": pf.condition,
        "stiffness": pf.K.tolist(),
        "mass": pf.M.tolist(),
        "modes": _modes_json(pf.modes),
        "tangent_stiffness": pf.tangent.tolist(),
        "tangent_modes": _modes_json(pf.tangent_modes),
        "one_strut_failed": [{"strut": f.strut, "rank": f.rank, "condition": f.condition,
                              "modes_hz": f.modes.frequency_hz.tolist(),
                              "tangent_modes_hz": (None if f.tangent_modes is None
                                                   else f.tangent_modes.frequency_hz.tolist()),
                              "stable": f.stable, "carried": f.carried,
                              "force_n": None if f.force_n is None else f.force_n.tolist()} for f in pf.failed],
        "kinematics_error": kinematics_error(pf.base, pf.top, pf.point),
    }


def _modes_json(m) -> list[dict]:
    return [{"frequency_hz": float(m.frequency_hz[j]), "damping_ratio": m.damping_ratio[j],
             "shape": m.shapes[:, j].tolist()} for j in range(len(m.frequency_hz))]


def mode_words(pf: Platform, shape: np.ndarray) -> str:
    """A mode's shape in words: each axis's share of its kinetic energy at the centre of mass
    (m per translation, the diagonal of I_c per rotation), and what it is called."""
    at_com = shape_at(shape, pf.com, pf.point)
    weights = np.concatenate([np.full(3, pf.mass_kg), np.diag(pf.inertia_kg_m2)])
    words = describe(at_com, weights)
    e = weights * at_com ** 2
    main = int(np.argmax(e))
    share = e / e.sum()
    names = {0: "lateral x", 1: "lateral y", 2: "vertical", 3: "tilt about x", 4: "tilt about y", 5: "torsion about z"}
    rocking = {(0, 4), (4, 0), (1, 3), (3, 1)}
    second = int(np.argsort(-share)[1])
    if (main, second) in rocking and share[second] >= 0.05:
        return f"{words} (rocking: {names[main]} with {names[second]})"
    if share[main] >= 0.9:
        return f"{words} ({names[main]})"
    return words


def _vec(v) -> str:
    return "[" + ", ".join(f"{x:7.3f}" for x in v) + "]"


def _matrix(rows, width: int = 11) -> list[str]:
    return ["  " + " ".join(f"{x:{width}.4g}" for x in row) for row in rows]


def platform_text(cfg: RigConfig, pf: Platform) -> str:
    """The human-readable tables of ``rtctl platform``."""
    p_a = cfg.gas.atmosphere
    where = "the centre of mass" if pf.point_is_com else "platform.point_m"
    out = [f"{cfg.path}: {len(pf.names)} struts under a payload of {pf.mass_kg:g} kg, centre of mass "
           f"{_vec(pf.com)} m; J, K and M about P = {_vec(pf.point)} m ({where}); base frame z up, gravity "
           f"{pf.g:g} m/s^2 along -z", ""]
    length = np.linalg.norm(pf.top - pf.base, axis=1)
    out.append(f"{'strut':<8} {'base joint a_i [m]':<27} {'payload joint b_i [m]':<27} {'length':>7} "
               f"{'force [N]':>10} {'k [N/m]':>9} {'c [N s/m]':>9}  work points (lower, upper)")
    for i, n in enumerate(pf.names):
        lo, up = pf.chambers[i]
        out.append(f"{n:<8} {_vec(pf.base[i]):<27} {_vec(pf.top[i]):<27} {length[i]:7.3f} {pf.force_n[i]:10.1f} "
                   f"{pf.stiffness_n_per_m[i]:9.0f} {pf.damping_n_s_per_m[i]:9.1f}  "
                   f"{lo} {format_pressure(pf.work_points_pa[i, 0], p_a)}, "
                   f"{up} {format_pressure(pf.work_points_pa[i, 1], p_a)}")
    out += ["", f"Jacobian J ({len(pf.names)} x 6) about P, dl = J X, columns x y z rx ry rz "
                "(the rotation columns in m):"]
    out += [f"  {n:<6}" + " ".join(f"{x:9.4f}" for x in row) for n, row in zip(pf.names, pf.J)]
    out.append(f"singular values {' '.join(f'{x:.4f}' for x in pf.singular_values)}; condition number "
               f"{pf.condition:.3f}")
    out += ["", "stiffness K = J^T diag(k) J about P (N/m, N/rad, N m/rad by block):"] + _matrix(pf.K)
    out += ["", "tangent stiffness K_t = K + K_f + K_g about P: K_f the struts' static forces turning with them, "
                "K_g the weight's arm turning (the stiffness of the sim's exact wrench):"] + _matrix(pf.tangent)
    out += ["", "mass M about P (kg, kg m, kg m^2 by block):"] + _matrix(pf.M)
    out += ["", "modes, eig(K, M); damping ratio from the diagonal of Phi^T C Phi; shape as shares of the "
                "kinetic energy at the centre of mass:",
            f"  {'#':<2} {'f [Hz]':>8} {'zeta':>7}  shape"]
    for j in range(6):
        z = pf.modes.damping_ratio[j]
        out.append(f"  {j + 1:<2} {pf.modes.frequency_hz[j]:8.3f} {z:7.4f}  {mode_words(pf, pf.modes.shapes[:, j])}")
    if pf.modes.coupling < 1e-6:
        out.append("  the damping is proportional (every strut's c/k the same): Phi^T C Phi is diagonal, the "
                   "modes do not couple")
    else:
        out.append(f"  the modal damping's off-diagonal terms reach {pf.modes.coupling:.1%} of its diagonal "
                   f"(the struts' damping is not proportional to their stiffness: the ratios above neglect them)")
    out += ["", "tangent modes, eig(K_t, M) (what the payload rings at; K's modes above leave out K_f and K_g):",
            f"  {'#':<2} {'f [Hz]':>8} {'zeta':>7} {'K: f [Hz]':>10}  shape"]
    for j in range(6):
        z = pf.tangent_modes.damping_ratio[j]
        out.append(f"  {j + 1:<2} {pf.tangent_modes.frequency_hz[j]:8.3f} {_zeta(z)} {pf.modes.frequency_hz[j]:10.3f}  "
                   f"{mode_words(pf, pf.tangent_modes.shapes[:, j])}")
    out += ["", "one strut failed (its row out of J, its k and c out of K and C); tangent: the strut vented (no "
                "force, no stiffness), the others carrying the weight by their minimum-norm forces:",
            f"  {'strut':<8} {'rank':>4} {'condition':>10}  {'modes of K [Hz]':<41}  tangent modes [Hz]"]
    for f in pf.failed:
        cond = f"{f.condition:10.3f}" if f.condition is not None else f"{'-':>10}"
        line = f"  {f.strut:<8} {f.rank:>4} {cond}  " + " ".join(f"{x:6.3f}" for x in f.modes.frequency_hz)
        if f.rank < 6:
            free = f.modes.shapes[:, int(np.argmin(f.modes.frequency_hz))]
            line += f"   a mode at 0 Hz: the payload is free along {mode_words(pf, free)} (a mechanism: unstable)"
        else:
            line += "  " + " ".join(f"{x:6.3f}" for x in f.tangent_modes.frequency_hz)
            line += "  stable" if f.stable else "  UNSTABLE: K_t not positive definite (a negative value: a divergence)"
            if not f.carried:
                line += "; the others' forces exceed their chambers' range"
        out.append(line)
    out += ["", "J against the exact strut lengths: the largest |dl_exact - J X| over the struts, each axis alone at "
                "the pose whose largest stroke is:",
            "  axis " + "".join(f"{s * 1e3:>17.0f} mm" for s in LINEARITY_STROKES_M)]
    err = kinematics_error(pf.base, pf.top, pf.point)
    for axis in AXES:
        row = [e for e in err if e["axis"] == axis]
        out.append(f"  {axis:<4} " + "".join(f"{e['error_m'] * 1e3:>10.3f} mm {e['relative']:>6.1%}" for e in row))
    return "\n".join(out)


def _zeta(z) -> str:
    return f"{z:7.4f}" if z is not None else f"{'-':>7}"


def predicted_text(pred: dict) -> str:
    """``rtctl platform --predict``'s table: each peak as dB at Hz, a loop per column."""
    z = pred["damping_ratio"]
    loops = pred["loops"]
    heads = {"passive": "passive", "decentralized": f"decentralized {z:g}", "modal": f"modal {z:g}"}
    cell = lambda p: f"{p['magnitude_db']:7.2f} dB @ {p['frequency_hz']:6.3f} Hz"   # noqa: E731
    lo, hi = pred["band_hz"]
    out = [f"predicted transmissibility, payload over base at P (the linearised platform, each strut's cascade; "
           f"peaks over {lo:g}-{hi:g} Hz):",
           f"passive (outer loop off), decentralized (each strut's skyhook, damping ratio {z:g} of its k and share of "
           f"the weight), modal (damping ratio {z:g} on each tangent mode); each peak in dB at Hz:",
           f"  {'':<14}" + "".join(f"{heads[n]:>26}" for n in loops)]
    out.append(f"  {'||T||_F/sqrt6':<14}" + "".join(f"{cell(l['frobenius']):>26}" for l in loops.values()))
    for key in AXES:
        out.append(f"  {key + '/' + key:<14}" + "".join(f"{cell(l['entries'][key + '/' + key]):>26}"
                                                       for l in loops.values()))
    return "\n".join(out)


def _zeta_of(args: argparse.Namespace) -> float | None:
    """``--zeta`` checked (ConfigError, one line): None without ``--predict``."""
    text = getattr(args, "zeta", None)
    if not getattr(args, "predict", False):
        if text is not None:
            raise ConfigError("--zeta", "", "goes with --predict (the predicted loops' damping ratio)")
        return None
    if text is None:
        return DEFAULT_ZETA
    try:
        zeta = float(text)
    except ValueError:
        zeta = math.nan
    if not (math.isfinite(zeta) and 0.0 <= zeta <= DAMPING_RATIO_MAX):
        raise ConfigError(f"--zeta {text}", "", f"the predicted loops' damping ratio is a number from 0 to "
                                                f"{DAMPING_RATIO_MAX:g}")
    return zeta


def platform_main(args: argparse.Namespace) -> int:
    """``rtctl platform``: 0, or ConfigError (exit 2) for a bad config, an ``--out`` that
    cannot be written, or a bad ``--zeta``."""
    out = getattr(args, "out", None)
    zeta = _zeta_of(args)
    if out and not Path(out).resolve().parent.is_dir():
        raise ConfigError(out, "", f"--out: {Path(out).resolve().parent} is not a folder")
    cfg, pf = load_platform(args.config)
    pred = None
    if zeta is not None:
        from rtctl.platform.predict import predicted_peaks   # the MPC's design: scipy, at --predict only

        from rtctl.platform.launch import launch_level, launch_text

        try:
            pred = predicted_peaks(cfg, pf, zeta)
            launch = launch_level(cfg, pf, damping_ratio=zeta)   # the launch sine's strokes and pressures
        except ValueError as err:                     # a platform that falls: nothing to predict
            raise ConfigError(cfg.path, "platform", f"--predict: {err}") from None
    if out:
        from rtctl.platform.picture import draw_platform

        try:
            draw_platform(pf, out, title=str(cfg.path))
        except OSError as err:
            raise ConfigError(out, "", f"--out: cannot write the picture ({err.strerror or err})") from None
    if args.json:
        json.dump({**platform_json(pf), **({"predicted": pred, "launch": launch} if pred else {})}, sys.stdout,
                  indent=2)
        print()
    else:
        print(platform_text(cfg, pf))
        if pred:
            print("\n" + predicted_text(pred) + "\n\n" + launch_text(launch))
    return 0

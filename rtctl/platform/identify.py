"""The platform's six suspension modes identified from a measured 6x6 transmissibility.

:func:`identify_modes` takes a run's measured T(f) (payload over base, accelerations at the
platform's point P, ``T[:, i, j]`` = payload axis i over base axis j, axes x y z rx ry rz)
and the predicted modal matrix Phi of ``eig(K, M)`` about the same P, and gives each
predicted mode its natural frequency and damping ratio as the run shows them:

1. Modal coordinates (Ewins, *Modal Testing*, Sec. 6): for the linear platform
   ``M X'' + C (X' - X_b') + K (X - X_b) = F_active``, with Phi mass-normalised
   (``Phi^T M Phi = I``, ``Phi^T K Phi = Omega^2``) and a modal damping law, the modal
   transmissibility ``H(f) = Phi^-1 T(f) Phi`` is diagonal, each entry a single degree of
   freedom (Eq. M1 below). Off its diagonal stays what the prediction does not hold: other
   shapes, non-proportional damping.
2. Close modes (predicted frequencies within :data:`CLUSTER_SHARE` of each other, as the
   symmetric octo-strut's x/y pair and its rocking pair, each twice): their shapes are
   known only as the space they span (for a repeated pair, any basis of it is a basis of
   modes). Within such a cluster the block ``B(f) = H[c, c]`` of a lightly damped platform is
   ``V diag(h_k(f)) V^T`` with V orthogonal (the real platform's shapes in that space); V is
   the generalised eigenvectors of the block's first two spectral moments
   ``A_n = -sum f^n Im B(f) df`` (``A_1 v = lambda A_0 v``, lambda the centroid frequency of
   each mode's resonance; the moments are the same V diag(...) V^T for every n). When the
   cluster's centroids do not differ by :data:`RESOLVED_SHARE`, the modes are repeated in the
   run too and the predicted basis is kept. The enhanced response ``h_k = v_k^T B v_k``
   (the CMIF's enhanced FRF, Shih, Tsuei, Allemang & Brown, MSSP 2 (1988) 367-377) is one
   mode's.
3. Each modal response is fitted, on its points of multiple coherence at least
   ``min_coherence`` around its peak (then once more around the fitted natural
   frequency), by least squares of the complex residual
   (``scipy.optimize.least_squares``) with the single-degree-of-freedom transmissibility::

       h(s) = (b1 s + b0) / (s^2 + 2 zeta w_n s + w_n^2)                       (M1)

   The passive platform's is the base-excited SDOF's, ``b1 = 2 zeta w_n``, ``b0 = w_n^2``;
   an active loop's skyhook damps the denominator only (its force acts on the payload's
   absolute velocity), so b1 and b0 are fitted free and zeta is the poles' damping. The
   half-power bandwidth ``zeta ~ (f_2 - f_1) / (2 f_peak)`` is reported beside it as a check.
4. The shape: the measured response to a base motion along the mode's modal direction at
   its identified frequency, ``psi = (T(f_n) - I) Phi v`` (its real part after the phase
   that makes it most real), compared with the predicted shapes by the mass-weighted modal
   assurance criterion ``MAC(psi, phi) = (psi^T M phi)^2 / ((psi^T M psi)(phi^T M phi))``
   (M weighs the metres and radians of a pose by its kinetic energy), and for a cluster by
   the MAC against its space, ``|Phi_c^T M psi|^2 / (psi^T M psi)``. Within a cluster the
   identified modes are matched one to one to the predicted ones by the largest total MAC
   (``scipy.optimize.linear_sum_assignment``).

A mode is *identified* only when the run shows it: its search band holds coherent points,
the fit has at least :data:`MIN_POINTS` of them, its natural frequency lies among them (half
of MIN_POINTS on either side: nothing extrapolated) and inside its search band, its damping
ratio is in (0, 1) and its relative error at most :data:`MAX_FIT_ERROR`. Else it is reported
as not identified, with the reason (and no numbers to be read as a mode's); nothing is
invented for a mode the run did not excite or did not measure. The search band
(:func:`search_band`) is the predicted frequency / :data:`SEARCH_FACTOR` .. x SEARCH_FACTOR,
but no further than halfway in log frequency (the geometric mean) to the next predicted
mode on either side: every frequency is searched for the mode predicted nearest it only.
Modes closer than a factor SEARCH_FACTOR (config/platform.yaml's x/y pair, 1.23 Hz, is 18 %
under z, 1.50 Hz) would otherwise each search the other's resonance; where the real
platform's shapes are not quite the predicted ones (a strut softer than predicted, the pair
damped heavily by a skyhook and z not) the pair's modal response carries z's peak, larger
than its own flank, and f/1.5 .. 1.5 f would fit it and report it as the pair's. The fit's
points still reach SEARCH_FACTOR about its centre (a heavily damped mode needs the width;
the projection keeps the neighbours out of a modal response), and the natural frequency it
gives must lie in the search band. A mode damped so much that its modal response has no
peak (an active skyhook's zeta of 0.6 and more) is fitted about the predicted frequency,
by the same rules.

Not real-time: reads a finished run's estimate. Layering: numpy, scipy and
:mod:`rtctl.platform.geometry` (the predicted shapes, as ``rtctl platform`` gives them).
"""

from __future__ import annotations

import math

import numpy as np
import scipy.linalg
from scipy.optimize import least_squares, linear_sum_assignment

from rtctl.platform.geometry import modes             # the platform's own shapes (repeated pairs turned to the axes)
from rtctl.platform.geometry import tangent_stiffness

__all__ = ["identify_modes", "identify_platform", "modal_transmissibility", "fit_sdof", "sdof_transmissibility",
           "half_power_damping", "mass_mac", "search_band", "identified_modes_json", "identified_modes_text",
           "run_identifier", "RUN_TITLE",
           "CLUSTER_SHARE", "RESOLVED_SHARE", "SEARCH_FACTOR", "FIT_FACTOR", "MIN_POINTS", "MAX_FIT_ERROR"]

#: Predicted modes whose frequencies differ by less than this share are one cluster (step 2).
CLUSTER_SHARE = 0.05
#: A cluster's centroid frequencies closer than this share: the modes are repeated in the run too.
RESOLVED_SHARE = 0.005
#: Each mode's peak is looked for between f_predicted / this and f_predicted x this (no further
#: than the geometric mean with the next predicted mode: :func:`search_band`); the fit's points
#: reach this far about its centre.
SEARCH_FACTOR = 1.5
#: The fit's band: the peak's frequency / F .. x F on the coherent points, F = 1 + 3 zeta (the
#: half-power damping of the search band) but at least this and at most SEARCH_FACTOR.
FIT_FACTOR = 1.25
#: The fewest coherent points a fit is made on.
MIN_POINTS = 6
#: The largest relative error ||h - fit|| / ||h|| of an identified mode's fit.
MAX_FIT_ERROR = 0.15
#: An axis whose share of a shape's kinetic energy is below this does not need to be coherent.
_SHARE = 0.05


def sdof_transmissibility(f_hz: np.ndarray, f_n: float, zeta: float, b1: float, b0: float) -> np.ndarray:
    """Eq. M1 at the frequencies ``f_hz`` (Hz): ``(b1 s + b0) / (s^2 + 2 zeta w_n s + w_n^2)``,
    ``s = j 2 pi f``, ``w_n = 2 pi f_n`` (rad/s); b1 in rad/s, b0 in (rad/s)^2."""
    s = 2j * np.pi * np.asarray(f_hz, float)
    w = 2.0 * np.pi * f_n
    return (b1 * s + b0) / (s * s + 2.0 * zeta * w * s + w * w)


def modal_transmissibility(T: np.ndarray, M: np.ndarray, K: np.ndarray):
    """(H, Phi, f_n): the modal transmissibility ``H(f) = Phi^-1 T(f) Phi`` (nf, 6, 6), the
    mass-normalised shapes Phi (columns, ``eig(K, M)``, as :func:`rtctl.platform.geometry.modes`
    gives them) and the predicted natural frequencies f_n (Hz, lowest first).

    ``Phi^-1 = Phi^T M`` for mass-normalised shapes."""
    md = modes(np.asarray(K, float), np.asarray(M, float))
    phi = md.shapes
    inv = phi.T @ np.asarray(M, float)
    return np.einsum("ab,fbc,cd->fad", inv, np.asarray(T), phi), phi, np.asarray(md.frequency_hz, float)


def half_power_damping(f_hz: np.ndarray, h: np.ndarray) -> float | None:
    """The half-power check: ``zeta ~ (f_2 - f_1) / (2 f_peak)`` with f_1, f_2 where |h| falls
    to its peak / sqrt 2 on either side (linear interpolation between points); None when
    either side does not fall that far within the points given."""
    mag = np.abs(h)
    k = int(np.argmax(mag))
    level = mag[k] / math.sqrt(2.0)
    below = np.nonzero(mag[:k] <= level)[0]
    above = np.nonzero(mag[k:] <= level)[0]
    if not len(below) or not len(above):
        return None
    i, j = int(below[-1]), k + int(above[0])
    f1 = np.interp(level, [mag[i], mag[i + 1]], [f_hz[i], f_hz[i + 1]])
    f2 = np.interp(level, [mag[j], mag[j - 1]], [f_hz[j], f_hz[j - 1]])
    return float((f2 - f1) / (2.0 * f_hz[k]))


def fit_sdof(f_hz: np.ndarray, h: np.ndarray) -> dict:
    """Fit Eq. M1 to one modal response ``h`` (complex) at ``f_hz`` (Hz) by least squares of
    the complex residual, from the peak's frequency and the half-power damping. Returns
    ``{frequency_hz, damping_ratio, b1, b0, fit_error (||h - fit|| / ||h||), half_power_damping_ratio}``.
    """
    f = np.asarray(f_hz, float)
    h = np.asarray(h, complex)
    k = int(np.argmax(np.abs(h)))
    z_hp = half_power_damping(f, h)
    f0, z0 = float(f[k]), min(max(z_hp if z_hp else 0.05, 1e-3), 0.9)
    w0 = 2.0 * np.pi * f0

    def residual(p):
        r = sdof_transmissibility(f, p[0], p[1], p[2] * w0, p[3] * w0 * w0) - h
        return np.concatenate([r.real, r.imag])

    best = None
    for z_start in {z0, 0.05, 0.3}:                        # the half-power guess first; two more for a poor one
        start = [f0, z_start, 2.0 * z_start, 1.0]
        try:
            sol = least_squares(residual, start, bounds=([0.2 * f0, 1e-5, -np.inf, -np.inf],
                                                         [5.0 * f0, 5.0, np.inf, np.inf]), x_scale="jac")
        except ValueError:
            continue
        if best is None or sol.cost < best.cost:
            best = sol
    fn, zeta, b1, b0 = best.x
    fit = sdof_transmissibility(f, fn, zeta, b1 * w0, b0 * w0 * w0)
    return {"frequency_hz": float(fn), "damping_ratio": float(zeta), "b1": float(b1 * w0), "b0": float(b0 * w0 * w0),
            "fit_error": float(np.linalg.norm(fit - h) / np.linalg.norm(h)), "half_power_damping_ratio": z_hp}


def mass_mac(psi: np.ndarray, phi: np.ndarray, M: np.ndarray) -> float:
    """The mass-weighted modal assurance criterion of two real shapes:
    ``(psi^T M phi)^2 / ((psi^T M psi)(phi^T M phi))``, 0 .. 1."""
    a, b = np.asarray(psi, float), np.asarray(phi, float)
    return float((a @ M @ b) ** 2 / ((a @ M @ a) * (b @ M @ b)))


def _clusters(f_n: np.ndarray) -> list[list[int]]:
    """The predicted modes in clusters: neighbours (by frequency) within CLUSTER_SHARE chain."""
    order = np.argsort(f_n)
    out = [[int(order[0])]]
    for j in order[1:]:
        prev = f_n[out[-1][-1]]
        if prev > 0 and f_n[j] - prev <= CLUSTER_SHARE * prev:
            out[-1].append(int(j))
        else:
            out.append([int(j)])
    return out


def search_band(f_n: np.ndarray, cluster: list[int]) -> tuple[float, float]:
    """(lo, hi), Hz: where the peak of the cluster's modes is looked for (module docstring): its
    predicted frequencies / SEARCH_FACTOR .. x SEARCH_FACTOR, but no further than the geometric
    mean of its own and the next cluster's predicted frequencies on either side, so that every
    frequency is searched for the modes predicted nearest it (in log frequency) only. A free
    direction (0 Hz) or a divergence (below 0) bounds no band."""
    f_c = f_n[cluster]
    lo, hi = float(f_c.min()) / SEARCH_FACTOR, float(f_c.max()) * SEARCH_FACTOR
    others = np.delete(f_n, cluster)
    below, above = others[(others > 0) & (others < f_c.min())], others[others > f_c.max()]
    if f_c.min() > 0 and len(below):
        lo = max(lo, math.sqrt(float(below.max()) * float(f_c.min())))
    if f_c.min() > 0 and len(above):
        hi = min(hi, math.sqrt(float(above.min()) * float(f_c.max())))
    return lo, hi


def _real(v: np.ndarray) -> np.ndarray:
    """A complex vector turned by the phase that makes it most real, its real part."""
    angle = 0.5 * np.angle(np.sum(v * v))
    return (v * np.exp(-1j * angle)).real


def _cluster_basis(f: np.ndarray, B: np.ndarray, ok: np.ndarray) -> tuple[np.ndarray, bool]:
    """(V, resolved): the cluster's modal directions (columns, unit length) from the spectral
    moments of its block (module docstring, step 2); the identity when the block gives none
    or the modes are repeated."""
    m = B.shape[1]
    if m == 1 or ok.sum() < 2:
        return np.eye(m), False
    df = np.gradient(f)[ok][:, None, None]
    im = -0.5 * (B[ok] + np.transpose(B[ok], (0, 2, 1))).imag      # symmetric part
    a0, a1 = np.sum(im * df, axis=0), np.sum(im * (f[ok][:, None, None] * df), axis=0)
    if np.linalg.eigvalsh(a0)[0] <= 0:
        return np.eye(m), False
    lam, V = scipy.linalg.eigh(a1, a0)
    if np.max(np.diff(lam)) < RESOLVED_SHARE * float(np.mean(lam)):    # not resolved (lam sorted)
        return np.eye(m), False
    return V / np.linalg.norm(V, axis=0), True


def identify_modes(frequency_hz, T, coherence, M, K, *, C=None, min_coherence: float = 0.9) -> list[dict]:
    """The six suspension modes identified from a measured 6x6 transmissibility (module docstring).

    Parameters
    ----------
    frequency_hz : (nf,) the estimate's frequencies, Hz, increasing.
    T : (nf, 6, 6) complex, payload over base at the point P (accelerations, m/s^2 and
        rad/s^2), ``T[:, i, j]`` payload axis i over base axis j; non-finite bins are unused.
    coherence : (nf, 6) the multiple coherence of each payload axis, 0 .. 1.
    M, K : (6, 6) the payload's mass matrix and the platform's stiffness about the same P
        (``rtctl.platform.model.Platform.M`` and ``.K``, or the tangent stiffness).
    C : (6, 6) optional, the predicted damping (``Platform.C``, N s/m ...): each mode's
        predicted damping ratio ``(Phi^T C Phi)_jj / (2 w_j)`` is reported beside.
    min_coherence : the points fitted have the coherence of every axis the mode moves (5 %
        of its kinetic energy and more) at least this.

    Returns one dict per predicted mode, in the order ``rtctl platform`` lists them: ``mode``
    (1-based), ``predicted_frequency_hz``, ``predicted_damping_ratio`` (None without C),
    ``identified`` (bool), ``frequency_hz``, ``damping_ratio``, ``half_power_damping_ratio``,
    ``fit_error``, ``points``, ``band_hz`` ([lo, hi] fitted), ``mac`` (the measured shape
    against this predicted mode), ``mac_space`` (against its cluster's space), ``cluster``
    (the 1-based modes predicted within CLUSTER_SHARE of it, itself included), and
    ``reason`` (why not identified; None when it is).
    """
    f = np.asarray(frequency_hz, float)
    T = np.asarray(T, complex)
    coh = np.asarray(coherence, float)
    M = np.asarray(M, float)
    if T.shape != (len(f), 6, 6) or coh.shape != (len(f), 6):
        raise ValueError(f"T must be (nf, 6, 6) and coherence (nf, 6) for nf = {len(f)} frequencies, got "
                         f"{T.shape} and {coh.shape}")
    H, phi, f_n = modal_transmissibility(T, M, K)
    zeta_pred = None if C is None else modes(np.asarray(K, float), M, np.asarray(C, float)).damping_ratio
    finite = np.all(np.isfinite(T.reshape(len(f), -1)), axis=1) & np.all(np.isfinite(coh), axis=1)
    out: list[dict | None] = [None] * 6
    for cluster in _clusters(f_n):
        lo, hi = search_band(f_n, cluster)
        moves = np.any(np.diag(M)[:, None] * phi[:, cluster] ** 2 >= _SHARE * np.sum(
            np.diag(M)[:, None] * phi[:, cluster] ** 2, axis=0), axis=1)
        ok = finite & (np.min(np.where(moves, coh, 1.0), axis=1) >= min_coherence)
        B = H[:, cluster][:, :, cluster]
        V, _ = _cluster_basis(f, B, ok & (f >= lo) & (f <= hi))
        found = [_one(f, np.einsum("a,fab,b->f", V[:, k], B, V[:, k]), ok, f_n[cluster], (lo, hi), T,
                      phi[:, cluster] @ V[:, k]) for k in range(len(cluster))]
        mac = np.zeros((len(cluster), len(cluster)))
        for k, r in enumerate(found):
            shape = r.pop("shape")
            r["mac_space"] = None if shape is None else float(
                np.sum((phi[:, cluster].T @ M @ shape) ** 2) / (shape @ M @ shape))
            for a, j in enumerate(cluster):
                mac[k, a] = 0.0 if shape is None else mass_mac(shape, phi[:, j], M)
            r["_mac"] = mac[k]
        rows, cols = linear_sum_assignment(-(mac + 1e-9 * np.eye(len(cluster))))   # ties: the predicted basis's order
        for k, a in zip(rows, cols):
            j = cluster[a]
            r = found[k]
            macs = r.pop("_mac")
            out[j] = {"mode": j + 1, "predicted_frequency_hz": float(f_n[j]),
                      "predicted_damping_ratio": None if zeta_pred is None else zeta_pred[j],
                      **r, "mac": float(macs[a]) if r["identified"] else None,
                      "cluster": [c + 1 for c in sorted(cluster)]}
    return out


def identify_platform(pf, frequency_hz, T, coherence, *, predicted_T=None, K=None,
                      min_coherence: float = 0.9) -> list[dict]:
    """:func:`identify_modes` on a platform's run: ``pf`` the :class:`rtctl.platform.model.Platform`
    (its M, K and C about its point P, the point the run's six-axis accelerations are at),
    ``frequency_hz``, ``T``, ``coherence`` the run's measured 6x6 (``transmissibility6.mimo_h1``'s
    Mimo fields). With ``predicted_T`` (nf, 6, 6), the predicted transmissibility at the same
    frequencies (``rtctl.platform.predict.predict_platform`` of the run's cascade.json: the
    platform with its loops, active or passive), each mode also gets the modes identified the
    same way from the prediction, ``predicted_cascade_frequency_hz`` and
    ``predicted_cascade_damping_ratio`` (None where the prediction shows no such mode): eig(K, M)
    is the passive platform's, the cascade's fit is what the run's loops are predicted to give.
    ``K``: the stiffness the modes are predicted with; unless given, the tangent stiffness
    ``rtctl.platform.geometry.tangent_stiffness(pf)`` (J^T diag(k) J with the preload's and
    gravity's geometric terms, Eq. G3: what the sim's exact wrench and a rig have, so its modes
    are ``rtctl platform``'s tangent modes, 1.23-2.84 Hz on config/platform.yaml against K's
    1.35-2.91 Hz); ``K=pf.K`` for the issue's J^T diag(k) J."""
    K = tangent_stiffness(pf) if K is None else K
    found = identify_modes(frequency_hz, T, coherence, pf.M, K, C=pf.C, min_coherence=min_coherence)
    if predicted_T is not None:
        pred = identify_modes(frequency_hz, predicted_T, np.ones((len(frequency_hz), 6)), pf.M, K)
        for m, p in zip(found, pred):
            m["predicted_cascade_frequency_hz"] = p["frequency_hz"]
            m["predicted_cascade_damping_ratio"] = p["damping_ratio"]
    return found


#: The title of a run's modes' table (rtctl transmissibility RUN, under the peaks)
RUN_TITLE = "the six modes identified from the run beside the predicted (K: the tangent stiffness):"


def run_identifier():
    """A platform run's modes identification for ``rtctl.analysis.transmissibility6`` (its
    ``ModeIdentifier``, which that room cannot build: it may not import this one):
    :func:`identify_platform` on the platform of the run folder's own ``rig.yaml`` (the rig as
    the run copied it at its start), K its tangent stiffness, beside the run's predicted 6x6
    when there is one, as JSON values (:func:`identified_modes_json`); the table
    :func:`identified_modes_text`. ``rtctl transmissibility RUN`` and the run's summary.json use it."""
    from pathlib import Path

    from rtctl.analysis.transmissibility6 import ModeIdentifier
    from rtctl.platform.model import load_platform

    def identify(run_dir, f, T, coherence, predicted_T):
        rig = Path(run_dir) / "rig.yaml"
        if not rig.is_file():
            raise FileNotFoundError(f"{rig} is not there: the predicted modes are the platform of the run's rig")
        pf = load_platform(rig)[1]
        return identified_modes_json(identify_platform(pf, f, T, coherence, predicted_T=predicted_T))

    return ModeIdentifier(identify, lambda modes: identified_modes_text(modes, title=RUN_TITLE))


def _one(f, h, ok, f_pred, band, T, shape_dir) -> dict:
    """One modal response's identification: search, fit, checks, measured shape (see module).

    ``band``: the cluster's search band (:func:`search_band`). The fit's band is centred on
    the response's peak inside the search band (or, a mode damped so much that its response
    has no peak there, on the predicted frequency), then once again on the fitted natural
    frequency, on the coherent points within SEARCH_FACTOR of the predicted frequencies; the
    mode is identified when at least MIN_POINTS / 2 coherent points lie on either side of it
    in that band (nothing extrapolated), it lies inside the search band (not a neighbour's),
    its damping ratio is in (0, 1) and its fit error at most MAX_FIT_ERROR."""
    lo, hi = band
    empty = {"identified": False, "frequency_hz": None, "damping_ratio": None, "half_power_damping_ratio": None,
             "fit_error": None, "points": 0, "band_hz": None, "shape": None}
    if not f_pred.min() > 0:
        return {**empty, "reason": "predicted at 0 Hz: a free direction of the stiffness given (rank below 6), "
                                   "no resonance to identify"}
    where = np.nonzero(ok & (f >= lo) & (f <= hi))[0]
    reach = np.nonzero(ok & (f >= f_pred.min() / SEARCH_FACTOR) & (f <= f_pred.max() * SEARCH_FACTOR))[0]
    span = f"{f[ok].min():.3g}-{f[ok].max():.3g} Hz" if ok.any() else "none"
    if len(where) < MIN_POINTS:
        return {**empty, "reason": f"no coherent measurement around its predicted {f_pred.mean():.3g} Hz "
                                   f"(searched {lo:.3g}-{hi:.3g} Hz; coherent points at {span})"}
    k = int(np.argmax(np.abs(h[where])))
    peaked = 0 < k < len(where) - 1
    z_hp = half_power_damping(f[where], h[where]) if peaked else None
    wide = SEARCH_FACTOR if z_hp is None else min(max(1.0 + 3.0 * z_hp, FIT_FACTOR), SEARCH_FACTOR)
    centre = f[where[k]] if peaked else float(f_pred.mean())
    for _ in range(2):                                         # on the peak, then on the fitted natural frequency
        use = reach[(f[reach] >= centre / wide) & (f[reach] <= centre * wide)]
        if len(use) < MIN_POINTS:
            break
        fit = fit_sdof(f[use], h[use])
        centre = fit["frequency_hz"]
    edge = "" if peaked else (f"its modal response has no peak inside the coherent points of {f[where[0]]:.3g}-"
                              f"{f[where[-1]]:.3g} Hz (largest at {f[where[k]]:.3g} Hz, the band's edge), and ")
    if len(use) < MIN_POINTS:
        return {**empty, "points": int(len(use)), "reason": f"{edge}{len(use)} coherent points around "
                                                            f"{centre:.3g} Hz (at least {MIN_POINTS})"}
    fn, zeta = fit["frequency_hz"], fit["damping_ratio"]
    base = {"frequency_hz": fn, "damping_ratio": zeta, "half_power_damping_ratio": fit["half_power_damping_ratio"],
            "fit_error": fit["fit_error"], "points": int(len(use)), "band_hz": [float(f[use[0]]), float(f[use[-1]])]}
    side = min(int(np.sum(f[use] < fn)), int(np.sum(f[use] > fn)))
    reason = None
    if side < MIN_POINTS // 2:
        reason = (f"the fitted natural frequency {fn:.3g} Hz has {side} coherent points on one side "
                  f"(at least {MIN_POINTS // 2} each side in {f[use[0]]:.3g}-{f[use[-1]]:.3g} Hz)")
    elif not lo <= fn <= hi:
        reason = (f"the fitted natural frequency {fn:.3g} Hz lies outside {lo:.3g}-{hi:.3g} Hz, where its predicted "
                  f"{f_pred.mean():.3g} Hz is the nearest predicted mode: a neighbour's resonance, not this mode's")
    elif not 0.0 < zeta < 1.0:
        reason = f"the fitted damping ratio {zeta:.3g} is not that of a resonance (0 .. 1)"
    elif fit["fit_error"] > MAX_FIT_ERROR:
        reason = (f"the single-mode fit ({fn:.3g} Hz, zeta {zeta:.3g}) misses its points by {fit['fit_error']:.0%} "
                  f"(at most {MAX_FIT_ERROR:.0%})")
    if reason is not None:                 # the rejected fit's numbers only in the reason: none to be read as a mode
        return {**empty, "fit_error": base["fit_error"], "points": base["points"], "band_hz": base["band_hz"],
                "reason": edge + reason}
    at = int(np.argmin(np.abs(f - fn)))
    shape = _real((T[at] - np.eye(6)) @ shape_dir)
    return {**base, "identified": True, "shape": shape, "reason": None}


def _num(x):
    if x is None:
        return None
    if isinstance(x, (list, tuple)):
        return [_num(v) for v in x]
    if isinstance(x, (bool, np.bool_)):
        return bool(x)
    if isinstance(x, (int, np.integer)):
        return int(x)
    v = float(x)
    return v if math.isfinite(v) else None


def identified_modes_json(modes: list[dict]) -> list[dict]:
    """The identified modes as JSON values (NaN and numpy scalars out): ``rtctl platform
    CONFIG --run RUN --json``'s ``identified_modes`` and summary.json's."""
    return [{k: (v if isinstance(v, str) else _num(v)) for k, v in m.items()} for m in modes]


def identified_modes_text(modes: list[dict], *, title: str | None = None) -> str:
    """The table of predicted beside identified modes: per mode the predicted frequency and
    damping ratio (eig of the K given and M, the passive C: 'predicted, passive'; with the
    loops' prediction, its fit beside: 'predicted, loops'), the identified ones with the half-power check, the fit's error and points,
    and the measured shape's MAC (against the mode, against its cluster's space); a mode not
    identified says why."""
    out = [title] if title else []
    cascade = any("predicted_cascade_frequency_hz" in m for m in modes)
    opt = lambda x, spec: "-" if x is None else format(x, spec)
    out += [f"  {'#':<2} {'predicted, passive':>19}" + (f" {'predicted, loops':>19}" if cascade else "") +
            f"   {'identified':>17} {'half-power':>10} {'fit err':>8} {'pts':>4} {'MAC':>5} {'space':>5}",
            f"  {'':<2} {'f [Hz]':>10} {'zeta':>8}" + (f" {'f [Hz]':>10} {'zeta':>8}" if cascade else "") +
            f"   {'f [Hz]':>8} {'zeta':>8} {'zeta':>10}"]
    for m in modes:
        head = f"  {m['mode']:<2} {m['predicted_frequency_hz']:10.3f} {opt(m['predicted_damping_ratio'], '.4f'):>8}"
        if cascade:
            head += (f" {opt(m.get('predicted_cascade_frequency_hz'), '.3f'):>10}"
                     f" {opt(m.get('predicted_cascade_damping_ratio'), '.4f'):>8}")
        head += "   "
        if m["identified"]:
            out.append(head + f"{m['frequency_hz']:8.3f} {m['damping_ratio']:8.4f} "
                              f"{opt(m['half_power_damping_ratio'], '.4f'):>10} {m['fit_error']:8.1%} {m['points']:4d} "
                              f"{m['mac']:5.2f} {m['mac_space']:5.2f}")
        else:
            out.append(head + f"not identified: {m['reason']}")
    clusters = sorted({tuple(m["cluster"]) for m in modes if len(m["cluster"]) > 1})
    if clusters:
        out.append(f"  modes {'; '.join(', '.join(map(str, c)) for c in clusters)}: predicted within "
                   f"{CLUSTER_SHARE:.0%} of each other, their shapes known as the space they span ('space': the "
                   f"measured shape's MAC against it), matched one to one by MAC")
    return "\n".join(out)

"""The launch environment on a platform: each strut's largest stroke and each chamber's largest
pressure excursion under the equivalent sine (``hal.excitation.launch_sine``: a log sweep 5-100 Hz
at 0.5 g, lateral and axial), by the linearised platform (:mod:`rtctl.platform.predict`), and the
level the limits allow.

At each frequency f of the sweep, a base acceleration of amplitude A along the unit 6-vector g is
the base pose ``Xb = -g A / w^2``; the payload's pose is ``X = T Xb`` (:func:`predict_platform`),
each strut's stroke ``S = J (X - Xb) = -J (T - I) g A / w^2`` and the outer loop's force demand
``F = Dx X + Ds (X - Xb)`` (:func:`rtctl.platform.predict.dynamic_stiffness`); each chamber's
pressure deviation is ``P_c = Ps_c S_i + Pf_c F_i``, Ps_c and Pf_c its share of the strut's
response (:func:`rtctl.analysis.cascade.strut_response` of the strut with that chamber alone and no
damper, over ``side A``: the pressure loop tracking Eq. 2's sealed pressure, Eq. 15's volume term).
Every amplitude is linear in A, so the level the limits allow is A times the least ratio of a
limit to its excursion: each strut's end stops (``stroke_limit_mm``, or ``limits.max_stroke_mm``
where it is lower: the run vents there), each chamber's ``limits.max_pressure`` above its work point
and ``limits.min_pressure`` below it.

Steady state per frequency. The sweep is slow against the platform's modes: it starts at 5 Hz,
above all six (config/platform.yaml: 1.23-2.84 Hz), and rises 2 octaves a minute, so that the
response at a frequency is the steady one there; :func:`sweep_check` verifies it by the linear
platform's exact response to the whole sweep as ``hal.excitation`` plays it (its raised-cosine
fade-in included: the transient it starts in the modes), by FFT: on config/platform.yaml the
largest stroke in time is within a few per cent of the steady-state one (module's README text).

Not real-time; numpy (and the MPC's design, through :func:`platform_cascade_params`).
"""

from __future__ import annotations

from dataclasses import dataclass
from types import SimpleNamespace

import numpy as np

from rtctl.analysis.cascade import strut_response
from rtctl.control.isolation import IsolationGains
from rtctl.platform import geometry as geo
from rtctl.platform.predict import dynamic_stiffness, platform_cascade_params

__all__ = ["LOOPS", "AXES", "MARGIN_DB", "SweepResponse", "launch_params", "sweep_response", "launch_level",
           "launch_text", "sweep_check"]

#: The platform's loops the level is computed for: passive (the pressure loops tracking Eq. 2,
#: no outer loop) and the modal skyhook with this damping ratio on every mode
LOOPS = ("passive", "modal")
MODAL_DAMPING = 0.3
#: The launch sine's axes: lateral (along x) and axial (along z)
AXES = ("lateral", "axial")
#: The margin the level keeps below the first limit: 3 dB, a qualification's over the flight level
MARGIN_DB = 3.0


def launch_params(cfg, pf, loop: str, damping_ratio: float = MODAL_DAMPING) -> dict:
    """The platform's cascade parameters (``cascade.json``'s, :func:`platform_cascade_params`)
    under ``loop``: ``passive`` (the outer loop off) or ``modal`` (the skyhook of
    ``damping_ratio`` on each of the six suspension modes, an ideal geophone, the strut's default
    high-pass and feed-forward). Raises ValueError for another loop."""
    if loop not in LOOPS:
        raise ValueError(f"loop must be one of {', '.join(LOOPS)}, got {loop!r}")
    gains = IsolationGains(active=loop == "modal")
    modes = [{"damping_ratio": float(damping_ratio)}] * 6 if loop == "modal" else None
    # what platform_cascade_params reads of a LoadedExperiment
    exp = SimpleNamespace(open_loop=False, isolation=gains,
                          spec=SimpleNamespace(isolation=SimpleNamespace(mode="modal", modes=modes)))
    return platform_cascade_params(cfg, exp, pf)


@dataclass(frozen=True)
class SweepResponse:
    """The platform's steady response to a base acceleration of 1 m/s^2 amplitude along
    ``direction`` at each of ``frequency_hz``: ``T`` (nf, 6) the payload's pose over the base's
    (the column of the 6x6 along the direction), ``stroke_m`` (nf, n) each strut's stroke (m),
    ``pressure_pa`` (nf, 2n) each chamber's pressure deviation (Pa) in ``chambers`` order (each
    strut's lower, then upper), complex phasors."""

    frequency_hz: np.ndarray
    T: np.ndarray
    stroke_m: np.ndarray
    pressure_pa: np.ndarray
    chambers: tuple[str, ...]


def _chamber_shares(strut: dict, f: np.ndarray) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """Each chamber's pressure per unit stroke and per unit force demand (Pa/m, Pa/N): its term of
    :func:`strut_response` (the strut with that chamber alone and no damper) over ``side A``."""
    if strut.get("held"):                     # as predict_platform takes a held strut
        strut = {**strut, "mpc": None, "isolation": None}
    out = {}
    for name, c in strut["chambers"].items():
        alone = {**strut, "chambers": {name: c}, "strut": {**strut["strut"], "damping_n_s_per_m": 0.0}}
        r = strut_response(alone, f)
        out[name] = (r.stroke / (c["side"] * c["area_m2"]), r.demand / (c["side"] * c["area_m2"]))
    return out


def sweep_response(params: dict, f_hz, direction) -> SweepResponse:
    """:class:`SweepResponse` of the platform of ``params`` (``cascade.json``'s) at ``f_hz`` (Hz)
    for a unit base acceleration along ``direction`` (6-vector, normalised), module docstring."""
    f = np.atleast_1d(np.asarray(f_hz, float))
    w = 2.0 * np.pi * f
    g = np.asarray(direction, float)
    g = g / np.linalg.norm(g)
    Z, R, Dx, Ds = dynamic_stiffness(params, f, demand=True)
    xb = -g[None, :] / (w ** 2)[:, None]                          # the base's pose per 1 m/s^2 (nf, 6)
    X = np.linalg.solve(Z, np.einsum("fij,fj->fi", R, xb)[:, :, None])[:, :, 0]
    pl = params["platform"]
    J = geo.jacobian(np.array(pl["base_m"], float), np.array(pl["payload_m"], float), np.array(pl["point_m"], float))
    S = (X - xb) @ J.T                                             # (nf, n)
    F = np.einsum("fnj,fj->fn", Dx, X) + np.einsum("fnj,fj->fn", Ds, X - xb)
    names, P = [], []
    for i, strut in enumerate(params["struts"]):
        shares = _chamber_shares(strut, f)
        order = sorted(shares, key=lambda c: -strut["chambers"][c]["side"])    # lower (side +1) first
        for c in order:
            ps, pf_ = shares[c]
            names.append(c)
            P.append(ps * S[:, i] + pf_ * F[:, i])
    return SweepResponse(f, -X * (w ** 2)[:, None], S, np.stack(P, axis=1), tuple(names))


def _limits(cfg, pf) -> tuple[np.ndarray, float, float]:
    """Each strut's stroke limit (m): its end stops, or limits.max_stroke_mm where lower; and the
    pressure limits (Pa abs)."""
    stroke = np.array(pf.stroke_limit_m, float)
    if cfg.limits.max_stroke_mm is not None:
        stroke = np.minimum(stroke, cfg.limits.max_stroke_mm * 1e-3)
    return stroke, float(cfg.limits.min_pressure), float(cfg.limits.max_pressure)


def launch_level(cfg, pf, *, amplitude_m_s2: float | None = None, band_hz=None, octaves_per_min: float | None = None,
                 points: int = 400, margin_db: float = MARGIN_DB, damping_ratio: float = MODAL_DAMPING,
                 loops=LOOPS, axes=AXES) -> dict:
    """The launch sine's strokes and pressures on the platform ``pf`` of rig ``cfg``, for each loop
    (:data:`LOOPS`) and axis (:data:`AXES`), steady state at ``points`` log-spaced frequencies of
    ``band_hz`` (default hal.excitation's 5-100 Hz) at ``amplitude_m_s2`` (default 0.5 g), and the
    level the limits allow.

    Returns the JSON ``{"amplitude_m_s2", "band_hz", "margin_db", "cases": [{loop, axis, struts:
    [{name, stroke_m, frequency_hz, limit_m}], chambers: [{name, work_point_pa, excursion_pa,
    max_pa, min_pa, frequency_hz}], largest_stroke: {strut, stroke_m, frequency_hz, limit_m},
    largest_pressure: {chamber, excursion_pa, max_pa, min_pa, frequency_hz}, limit_ratio (the
    least limit over its excursion), limited_by, allowed_m_s2 (the level that reaches the first
    limit), fits}], "pressure_limits_pa", "level_m_s2" (the requested amplitude, or the least
    allowed over the cases less ``margin_db`` when that is lower), "level_g", "fits" (every case
    inside every limit with the margin at the requested amplitude)}``."""
    from hal import excitation as ex

    A = ex.LAUNCH_SINE_G * ex.G0 if amplitude_m_s2 is None else float(amplitude_m_s2)
    lo, hi = band_hz or ex.LAUNCH_BAND_HZ
    f = np.geomspace(lo, hi, points)
    s_lim, p_min, p_max = _limits(cfg, pf)
    work = np.asarray(pf.work_points_pa, float).reshape(-1)      # lower, upper per strut
    margin = 10.0 ** (margin_db / 20.0)
    cases = []
    for loop in loops:
        params = launch_params(cfg, pf, loop, damping_ratio)
        for axis in axes:
            r = sweep_response(params, f, ex.launch_direction(axis))
            s = np.abs(r.stroke_m) * A                              # (nf, n)
            p = np.abs(r.pressure_pa) * A                           # (nf, 2n)
            si, pi = np.argmax(s, axis=0), np.argmax(p, axis=0)
            smax, pmax = s.max(axis=0), p.max(axis=0)
            ratios = np.concatenate([s_lim / smax, (p_max - work) / pmax, (work - p_min) / pmax])
            k = int(np.argmin(ratios))
            n = len(pf.names)
            limited = (f"{pf.names[k]}'s stroke" if k < n else
                       f"{r.chambers[(k - n) % (2 * n)]}'s {'max' if k < 3 * n else 'min'}_pressure")
            struts = [{"name": nm, "stroke_m": float(smax[i]), "frequency_hz": float(f[si[i]]),
                       "limit_m": float(s_lim[i])} for i, nm in enumerate(pf.names)]
            chambers = [{"name": nm, "work_point_pa": float(work[j]), "excursion_pa": float(pmax[j]),
                         "max_pa": float(work[j] + pmax[j]), "min_pa": float(work[j] - pmax[j]),
                         "frequency_hz": float(f[pi[j]])} for j, nm in enumerate(r.chambers)]
            ratio = float(ratios[k])
            cases.append({"loop": loop, "axis": axis, "struts": struts, "chambers": chambers,
                          "largest_stroke": {"strut": struts[int(np.argmax(smax))]["name"],
                                             **{key: struts[int(np.argmax(smax))][key]
                                                for key in ("stroke_m", "frequency_hz", "limit_m")}},
                          "largest_pressure": {"chamber": chambers[int(np.argmax(pmax))]["name"],
                                               **{key: chambers[int(np.argmax(pmax))][key]
                                                  for key in ("excursion_pa", "max_pa", "min_pa", "frequency_hz")}},
                          "limit_ratio": ratio, "limited_by": limited, "allowed_m_s2": A * ratio,
                          "fits": ratio >= margin * (1.0 - 1e-9)})
    least = min(c["allowed_m_s2"] for c in cases)
    level = min(A, least / margin)
    return {"amplitude_m_s2": A, "band_hz": [float(lo), float(hi)], "margin_db": margin_db,
            "damping_ratio": damping_ratio, "pressure_limits_pa": [p_min, p_max], "cases": cases,
            "level_m_s2": level, "level_g": level / ex.G0, "fits": all(c["fits"] for c in cases)}


def launch_text(doc: dict) -> str:
    """The lines of ``rtctl platform``'s launch-sine check of :func:`launch_level`'s document."""
    from hal.excitation import G0 as g0

    lines = [f"launch sine {doc['band_hz'][0]:g}-{doc['band_hz'][1]:g} Hz at {doc['amplitude_m_s2'] / g0:.2g} g "
             f"({doc['amplitude_m_s2']:.3g} m/s^2), steady state per frequency (passive; modal, zeta "
             f"{doc['damping_ratio']:g} on every mode):",
             f"  {'loop':<8} {'axis':<8} {'largest stroke':>27} {'largest pressure excursion':>38}  "
             f"{'limits allow':>14}"]
    for c in doc["cases"]:
        s, p = c["largest_stroke"], c["largest_pressure"]
        lines.append(f"  {c['loop']:<8} {c['axis']:<8} {s['stroke_m'] * 1e3:6.2f} of {s['limit_m'] * 1e3:g} mm "
                     f"({s['strut']}, {s['frequency_hz']:4.1f} Hz) {p['excursion_pa'] / 1e3:+7.2f} kPa "
                     f"({p['chamber']}, {p['frequency_hz']:4.1f} Hz; {p['min_pa'] / 1e3:.1f}-{p['max_pa'] / 1e3:.1f} "
                     f"kPa abs)  {c['allowed_m_s2'] / g0:6.2f} g ({c['limited_by']})")
    lo, hi = doc["pressure_limits_pa"]
    spare = 20.0 * np.log10(min(c["limit_ratio"] for c in doc["cases"]))
    verdict = (f"{doc['amplitude_m_s2'] / g0:.2g} g fits: {spare:.1f} dB below the first limit (the margin asked: "
               f"{doc['margin_db']:g} dB)" if doc["fits"] else
               f"{doc['amplitude_m_s2'] / g0:.2g} g does not fit with {doc['margin_db']:g} dB to spare: run at "
               f"{doc['level_g']:.3g} g ({doc['level_m_s2']:.3g} m/s^2)")
    lines.append(f"  pressure limits {lo / 1e3:.1f}-{hi / 1e3:.1f} kPa abs; {verdict}")
    return "\n".join(lines)


def sweep_check(params: dict, direction, *, amplitude_m_s2: float | None = None, f0_hz: float | None = None,
                f1_hz: float | None = None, octaves_per_min: float | None = None, ramp_s: float = 1.0,
                fs_hz: float = 256.0, tail_s: float = 40.0, points: int = 4000) -> dict:
    """The steady-state assumption checked: the linear platform's exact response to the whole sweep
    as ``hal.excitation.launch_sine`` plays it (its displacement rows at ``fs_hz``, the fade-in and
    fade-out, then ``tail_s`` at rest for the modes' ring-down), by FFT of the rows times the
    strokes' response (:func:`sweep_response` at ``points`` log-spaced frequencies 0.01 Hz .. fs/2,
    real and imaginary parts interpolated in log f onto the FFT's bins: a passive mode of zeta
    0.036 at 1.23 Hz has some 30 of them across its half-power band). Returns {"time_m": the
    largest |stroke| in time per strut, "steady_m": the steady-state envelope's largest over
    the band, "ratio": their ratio per strut (1: the sweep is steady)}."""
    from hal import excitation as ex

    A = ex.LAUNCH_SINE_G * ex.G0 if amplitude_m_s2 is None else float(amplitude_m_s2)
    f0 = ex.LAUNCH_BAND_HZ[0] if f0_hz is None else f0_hz
    f1 = ex.LAUNCH_BAND_HZ[1] if f1_hz is None else f1_hz
    rate = ex.LAUNCH_OCTAVES_PER_MIN if octaves_per_min is None else octaves_per_min
    motion = ex.launch_sine(A, f0_hz=f0, f1_hz=f1, octaves_per_min=rate, ramp_s=ramp_s, step_s=1.0 / fs_hz)
    motion.AHEAD = False
    rows = int(round(motion.duration_s * fs_hz)) + 1
    w = np.array([motion.state(i / fs_hz)[0] for i in range(rows)])
    n = 1 << int(np.ceil(np.log2(rows + tail_s * fs_hz)))
    W = np.fft.rfft(w, n)
    fb = np.fft.rfftfreq(n, 1.0 / fs_hz)
    grid = np.geomspace(0.01, fs_hz / 2.0, points)
    r = sweep_response(params, grid, direction)
    # the stroke per unit base displacement along g: -w^2 times the response per unit acceleration
    per_w = -r.stroke_m * ((2.0 * np.pi * grid) ** 2)[:, None]
    lf = np.log(np.maximum(fb, grid[0]))
    H = np.stack([np.interp(lf, np.log(grid), per_w[:, i].real) + 1j * np.interp(lf, np.log(grid), per_w[:, i].imag)
                  for i in range(per_w.shape[1])], axis=1)
    H[0] = 0.0                                     # a steady offset of the base moves no strut
    s = np.fft.irfft(W[:, None] * H, n, axis=0)
    band = (grid >= f0) & (grid <= f1)
    steady = np.abs(r.stroke_m[band]).max(axis=0) * A
    time = np.abs(s).max(axis=0)
    return {"time_m": time.tolist(), "steady_m": steady.tolist(), "ratio": (time / steady).tolist()}

"""The transmissibility the linearised cascade predicts: strut, chambers, inner MPC, outer loop.

A run writes the parameters of its cascade to ``cascade.json`` (``rtctl.plant.cascade_params``);
:func:`predict` turns them into the payload-over-base transmissibility ``T(f) = X / W`` (the
same for accelerations). At each frequency the phasors of the payload displacement ``X``
and of each chamber's pressure ``P_i`` (base ``W = 1``, stroke ``S = X - 1``) solve:

- the payload (``hal.strut``, Eq. 3): ``-m w^2 X = sum_i side_i A_i P_i - c j w S``;
- each chamber, linearised at its work point (Eqs. 14-18 with the volume term of Eq. 15):
  ``(1 + j w T) P = K U_spool - T (n p0 / V) j w side A S``, the spool a first-order lag
  behind the command, ``U_spool = U / (1 + j w tau_v)``;
- the inner MPC (Eq. 40), sampled every ``Ts`` with a hold: ``U_mpc = h (Cr R - Cy P)``,
  ``Cr, Cy`` from :func:`rtctl.control.gainlaw.gain_law_response` at ``z = exp(j w Ts)``
  and ``h = (1 - exp(-j w Ts)) / (j w Ts)``, the sample-and-hold's response below
  Nyquist (aliasing neglected: the MPC's part is small above a few Hz);
- the outer loop (``rtctl.control.isolation``), at the loop rate: the setpoint ``R_i = g_i S
  + q_i F`` with the air spring's slope ``g_i = -n p0 side A / V`` (Eq. 2 linearised) and the
  split ``q_i = side / (2 A)``; ``F = -c_sky HP(v) - c_rel j w S - k_pos S``, v from the
  geophone (``j w X``, times its own response and its extension where the rig gives its
  natural frequency) or the accelerometer's leaky integrator (``LI (-w^2 X)``), through
  the same discrete filters as the loop (``response`` of each); the force feed-forward
  ``U_ff = (T/K) LP D q_i F``, D the loop's backward difference.

An open-loop run (``commands:``: the valves held at the work point) is the passive strut
with its bleed: ``U = 0`` in deviations. Limits and saturation are not in the linear model.

The strut's parts are functions of their own, so that a platform of struts
(:mod:`rtctl.platform.predict`) is made of the same: :func:`strut_response`, the strut's axial
force ``A S + G F`` (the chambers eliminated), :func:`outer_demand`, the outer loop's
``F = per_x X + per_s S`` from the strut's own sensors (:func:`sensed_velocity`, the payload's
velocity as the loop senses it); :func:`predict` is then ``-m w^2 X = A S + G F``, solved in
closed form. Not real-time; numpy only.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from rtctl.control.gainlaw import gain_law_response
from rtctl.control.isolation import GeophoneExtension, Highpass, LeakyIntegrator, Lowpass, geophone_response

__all__ = ["StrutResponse", "frequencies", "strut_response", "sensed_velocity", "outer_demand", "predict", "peak"]


@dataclass(frozen=True)
class StrutResponse:
    """One strut's linearised axial force on its payload (N, + pushes the payload away from the
    base), at the frequencies it was computed for: ``F_strut = stroke * S + demand * F``, S the
    stroke's phasor (m), F the outer loop's force demand's (N).

    ``stroke`` (N/m, complex): the passive strut, the demand held at zero: the chambers'
    pressures through the pressure loop tracking Eq. 2's sealed pressure (or through their bleed
    when the valves are held), the volume term of Eq. 15, less the oil damper ``c j w``.
    ``demand`` (N/N): the demand's split (``q_i = side / (2 A)``) through the MPC (its setpoint
    response ``Cr``), the force feed-forward, the valve's lag and the chambers; 0 without an
    outer loop."""

    stroke: np.ndarray
    demand: np.ndarray


def frequencies(f_hz) -> np.ndarray:
    """``f_hz`` as a 1-D array, float, or complex where it is (``f = s / (2 pi j)``)."""
    f = np.atleast_1d(np.asarray(f_hz))
    return f.astype(complex if np.iscomplexobj(f) else float)


def _check_first_order(params: dict) -> list[dict]:
    chambers = sorted(params["chambers"].values(), key=lambda c: c["index"])
    for c in chambers:
        if not (c["K_pa_per_v"] == c["K_pa_per_v"] and c["T_s"] == c["T_s"]):
            raise ValueError("the prediction needs each chamber's first-order model (K, T); "
                             "a state-space model has none")
    return chambers


def strut_response(params: dict, f_hz) -> StrutResponse:
    """The strut's axial force's response to its stroke and to a force demand (:class:`StrutResponse`),
    from one strut's cascade parameters (``cascade.json``'s shape) at ``f_hz`` (Hz).

    Each chamber, linearised at its work point (Eqs. 14-18, the volume term of Eq. 15), under
    the MPC (Eq. 40) with its hold, solves ``a P = (K Hv Cr g + volume) S + K Hv (Cr + ff) q F``
    with ``a = 1 + j w T + K Hv Cy`` (module docstring); the strut's force is ``sum side A P -
    c j w S``. Held valves (``mpc`` None): ``a = 1 + j w T``, the volume term alone. Held
    setpoints (``isolation`` None): the volume term alone through the pressure loop. With the
    valves held, ``f_hz`` may be complex, ``f = s / (2 pi j)``: the response at a Laplace
    variable s off the imaginary axis (a pole's search; the discrete filters need real f)."""
    f = frequencies(f_hz)
    w = 2.0 * np.pi * f
    jw = 1j * w
    chambers = _check_first_order(params)
    n_gas = params["gas"]["n"]
    dt = 1.0 / params["loop_rate_hz"]
    iso = params.get("isolation")
    mpc = params.get("mpc")                     # None: open loop (the valves held)
    Hv = 1.0 / (1.0 + jw * params.get("valve_time_constant_s", 0.0))
    D = (1.0 - np.exp(-jw * dt)) / dt
    lp = 0.0 * jw
    if iso is not None and iso["force_feedforward"]:
        lp = Lowpass(iso["feedforward_lowpass_hz"], dt).response(f)
    stroke = -params["strut"]["damping_n_s_per_m"] * jw
    demand = 0.0 * jw
    for c in chambers:
        K, T, side, A, V, p0 = c["K_pa_per_v"], c["T_s"], c["side"], c["area_m2"], c["volume_m3"], c["p0_pa"]
        volume = -T * n_gas * p0 * side * A * jw / V             # Eq. 15's volume term, per unit S
        per_s, per_f = volume, 0.0 * jw
        if mpc is None:
            a = 1.0 + jw * T
        else:
            z = np.exp(jw * mpc["period_s"])
            hold = (1.0 - 1.0 / z) / (jw * mpc["period_s"])
            d = c["design"]
            Cr, Cy = gain_law_response(d["A"], d["B"], d["C"], d["km"], d["Psi"], d["Upsilon"], mpc["H"], z)
            Cr, Cy = Cr * hold, Cy * hold
            a = 1.0 + jw * T + K * Hv * Cy
            if iso is not None:                                  # else held setpoints: R = 0 in deviations
                g = -n_gas * p0 * side * A / V                    # Eq. 2 linearised: dP/dS
                q = side / (2.0 * A)                             # the split of split_force
                per_s = K * Hv * Cr * g + volume
                per_f = K * Hv * (Cr + (T / K) * lp * D) * q
        stroke = stroke + side * A * per_s / a
        demand = demand + side * A * per_f / a
    return StrutResponse(stroke=stroke, demand=demand)


def sensed_velocity(iso: dict, f_hz, dt: float) -> np.ndarray:
    """What the outer loop takes for the payload's velocity, per unit of the payload's absolute
    displacement along the strut (m/s per m, complex) at ``f_hz`` (Hz), loop period ``dt`` (s):
    the geophone ``j w`` (through its own response and its extension where the rig gives its
    natural frequency) or the accelerometer's leaky integrator ``LI (-w^2)``, high-passed, each
    through the loop's discrete filter (``response``)."""
    f = np.atleast_1d(np.asarray(f_hz, float))
    w = 2.0 * np.pi * f
    jw = 1j * w
    hp = Highpass(iso["highpass_hz"], dt).response(f)
    if iso["sensor"] != "payload_velocity":
        return LeakyIntegrator(iso["integrator_hz"], dt).response(f) * (-(w ** 2)) * hp
    v_per_x = jw * hp
    fn = iso.get("geophone_hz")
    if fn:                                # the geophone's own response, and its extension
        v_per_x = v_per_x * geophone_response(f, fn, iso.get("geophone_damping", 0.7))
        if iso.get("geophone_extend_to_hz"):
            v_per_x = v_per_x * GeophoneExtension(fn, iso.get("geophone_damping", 0.7),
                                                  iso["geophone_extend_to_hz"], dt).response(f)
    return v_per_x


def outer_demand(params: dict, f_hz) -> tuple[np.ndarray, np.ndarray]:
    """The strut's outer loop's force demand from its own sensors (``rtctl.control.isolation``,
    :func:`~rtctl.control.isolation.rate_feedback`): ``F = per_x X + per_s S`` with
    ``per_x = -c_sky v(X)/X`` (:func:`sensed_velocity`: X the payload's absolute displacement
    along the strut) and ``per_s = -c_rel j w - k_pos`` (S the stroke); N/m, complex, at
    ``f_hz`` (Hz). Both 0 with the outer loop off or absent."""
    f = frequencies(f_hz)
    jw = 2j * np.pi * f
    iso = params.get("isolation")
    if iso is None or not iso["active"]:
        return 0.0 * jw, 0.0 * jw
    per_x = -iso["skyhook_n_s_per_m"] * sensed_velocity(iso, f, 1.0 / params["loop_rate_hz"])
    per_s = -iso["relative_damping_n_s_per_m"] * jw - iso["position_n_per_m"]
    return per_x, per_s


def predict(params: dict, f_hz) -> np.ndarray:
    """Complex transmissibility, payload over base, at frequencies ``f_hz`` (Hz): the payload
    ``-m w^2 X = A S + G F`` with S = X - 1, F = per_x X + per_s S (:func:`strut_response`,
    :func:`outer_demand`), so ``X = (A + G per_s) / (A + G per_s + G per_x + m w^2)``."""
    f = np.atleast_1d(np.asarray(f_hz, float))
    w = 2.0 * np.pi * f
    r = strut_response(params, f)
    per_x, per_s = outer_demand(params, f)
    relative = r.stroke + r.demand * per_s
    return relative / (relative + r.demand * per_x + params["strut"]["payload_kg"] * w ** 2)


def peak(f_hz: np.ndarray, T: np.ndarray) -> dict:
    """The largest |T| and where it is: {"frequency_hz", "magnitude_db"}."""
    db = 20.0 * np.log10(np.maximum(np.abs(T), 1e-300))
    i = int(np.argmax(db))
    return {"frequency_hz": float(f_hz[i]), "magnitude_db": float(db[i])}

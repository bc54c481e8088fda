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
Not real-time; numpy only.
"""

from __future__ import annotations

import numpy as np

from rtctl.control.gainlaw import gain_law_response
from rtctl.control.isolation import GeophoneExtension, Highpass, LeakyIntegrator, Lowpass, geophone_response

__all__ = ["predict", "peak"]


def predict(params: dict, f_hz) -> np.ndarray:
    """Complex transmissibility, payload over base, at frequencies ``f_hz`` (Hz)."""
    f = np.atleast_1d(np.asarray(f_hz, float))
    w = 2.0 * np.pi * f
    jw = 1j * w
    st, gas = params["strut"], params["gas"]
    n_gas = gas["n"]
    dt = 1.0 / params["loop_rate_hz"]
    chambers = sorted(params["chambers"].values(), key=lambda c: c["index"])
    for c in chambers:
        if not (c["K_pa_per_v"] == c["K_pa_per_v"] and c["T_s"] == c["T_s"]):
            raise ValueError("the prediction needs each chamber's first-order model (K, T); "
                             "a state-space model has none")
    iso = params.get("isolation")
    mpc = params.get("mpc")                     # None: open loop (the valves held)
    Hv = 1.0 / (1.0 + jw * params.get("valve_time_constant_s", 0.0))
    D = (1.0 - np.exp(-jw * dt)) / dt
    if iso is not None:
        hp = Highpass(iso["highpass_hz"], dt).response(f)
        if iso["sensor"] == "payload_velocity":
            v_per_x = jw * hp
            fn = iso.get("geophone_hz")
            if fn:                                # the geophone's own response, and its extension
                v_per_x = v_per_x * geophone_response(f, fn, iso.get("geophone_damping", 0.7))
                if iso.get("geophone_extend_to_hz"):
                    v_per_x = v_per_x * GeophoneExtension(fn, iso.get("geophone_damping", 0.7),
                                                          iso["geophone_extend_to_hz"], dt).response(f)
        else:
            v_per_x = LeakyIntegrator(iso["integrator_hz"], dt).response(f) * (-(w ** 2)) * hp
        active = iso["active"]
        f_x = -iso["skyhook_n_s_per_m"] * v_per_x if active else 0.0 * jw
        f_s = (-iso["relative_damping_n_s_per_m"] * jw - iso["position_n_per_m"]) if active else 0.0 * jw
        lp = Lowpass(iso["feedforward_lowpass_hz"], dt).response(f) if iso["force_feedforward"] else 0.0 * jw
    n = len(chambers)
    M = np.zeros((len(f), n + 1, n + 1), complex)
    b = np.zeros((len(f), n + 1), complex)
    M[:, 0, 0] = -st["payload_kg"] * w ** 2 + st["damping_n_s_per_m"] * jw
    b[:, 0] = st["damping_n_s_per_m"] * jw
    for i, c in enumerate(chambers, start=1):
        K, T, side, A, V, p0 = c["K_pa_per_v"], c["T_s"], c["side"], c["area_m2"], c["volume_m3"], c["p0_pa"]
        M[:, 0, i] = -side * A
        volume = -T * n_gas * p0 * side * A * jw / V             # Eq. 15's volume term, per unit S
        if mpc is None:
            a, alpha, beta = 1.0 + jw * T, 0.0, volume
        else:
            z = np.exp(jw * mpc["period_s"])
            hold = (1.0 - 1.0 / z) / (jw * mpc["period_s"])
            d = c["design"]
            Cr, Cy = gain_law_response(d["A"], d["B"], d["C"], d["km"], d["Psi"], d["Upsilon"], mpc["H"], z)
            Cr, Cy = Cr * hold, Cy * hold
            a = 1.0 + jw * T + K * Hv * Cy
            if iso is None:                                      # held setpoints: R = 0 in deviations
                alpha, beta = 0.0, volume
            else:
                g = -n_gas * p0 * side * A / V                    # Eq. 2 linearised: dP/dS
                q = side / (2.0 * A)                             # the split of split_force
                ff = (T / K) * lp * D
                alpha = K * Hv * (Cr + ff) * q * f_x
                beta = K * Hv * (Cr * (g + q * f_s) + ff * q * f_s) + volume
        M[:, i, i] = a
        M[:, i, 0] = -(alpha + beta)
        b[:, i] = -beta
    x = np.linalg.solve(M, b[..., None])[..., 0]
    return x[:, 0]


def peak(f_hz: np.ndarray, T: np.ndarray) -> dict:
    """The largest |T| and where it is: {"frequency_hz", "magnitude_db"}."""
    db = 20.0 * np.log10(np.maximum(np.abs(T), 1e-300))
    i = int(np.argmax(db))
    return {"frequency_hz": float(f_hz[i]), "magnitude_db": float(db[i])}

"""The cascade's outer loop (Sec. 3, Fig. 4): rate feedback from the payload's velocity to
the two chambers' pressure setpoints, which the inner MPC loop (:mod:`rtctl.control.pressure`)
then tracks.

Every loop tick (:meth:`StrutIsolation.update`):

1. The strut's own air spring. Each chamber's setpoint starts from the pressure a sealed
   chamber would have at the measured stroke (Eq. 2, :func:`hal.physics.sealed_pressure`):
   the work point at mid-stroke. So the inner loop does not fight the pressure change the
   piston's motion makes: the strut keeps the stiffness of Eq. 4 at every frequency (the
   bleed would otherwise let it relax to nothing below about 0.2 Hz, and a loop holding a
   constant pressure would cancel it below its bandwidth) and the payload cannot drift.
   With the outer loop off (``isolation: off``) this is all there is: the passive strut.
2. The force demand, :func:`rate_feedback`: ``F = -c_sky v - c_rel ds/dt - k_pos s``, v the
   payload's absolute velocity (a geophone, or an accelerometer through a leaky integrator,
   :class:`LeakyIntegrator`), high-passed (:class:`Highpass`) so that a sensor offset does not
   push the payload.
3. :func:`split_force`: the demand limited to what the chambers can give, then split about
   the spring's pressures, ``+F/(2 A_lower)`` and ``-F/(2 A_upper)``, each clamped to the
   setpoint limits and any excess moved to the other chamber. The two changes keep the sum of
   the pressures (and with it the stiffness) near its work-point value.
4. The force feed-forward, :func:`force_feedforward`: ``du = (T/K) d(dp)/dt`` per chamber on
   the force part of its setpoint, at the loop rate, low-passed. The MPC runs every 50 ms and
   its closed loop lags about 0.09 s; without the feed-forward, skyhook damping of zeta 0.3
   leaves a +10 dB peak at 2.5 Hz, with it +3.4 dB at 1.5 Hz (README, 'Isolating vibration').

The inner MPC tracks the setpoints without preview (the future of a feedback setpoint is
unknown). Velocity compensation (Sec. 5.4) is off in the cascade: it would cancel the air
spring that step 1 keeps.

If the payload sensor fails, :meth:`StrutIsolation.drop` freezes the last force and ramps it
to zero over ``dropout_ramp_s``: the chambers return to the passive strut's pressures and
the run goes on (the safety state is then ``degraded``).

Real-time safe: :meth:`StrutIsolation.update` and the filters' ``step`` (floats only).
Layering: ``hal`` and ``rtctl.control`` only.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

import numpy as np

from hal.interface import Sample
from hal.physics import ChamberGeometry, sealed_pressure

__all__ = ["IsolationGains", "StrutChamber", "Highpass", "LeakyIntegrator", "Lowpass", "rate_feedback",
           "force_range", "split_force", "force_feedforward", "StrutIsolation"]


@dataclass(frozen=True)
class IsolationGains:
    """The outer loop's settings, SI.

    Parameters
    ----------
    active : bool
        False: the outer loop is off, the chambers hold the passive strut's pressures.
    skyhook_n_s_per_m : float
        c_sky, force per unit of the payload's absolute velocity, N s/m.
    relative_damping_n_s_per_m : float
        c_rel, force per unit of stroke rate (extra damping across the strut), N s/m.
    position_n_per_m : float
        k_pos, a weak position term on the stroke, N/m (the spring already holds the payload).
    highpass_hz : float
        Corner of the first-order high-pass on the payload velocity, Hz.
    sensor : 'payload_velocity' or 'payload_accel'
        The payload sensor the rate feedback uses.
    integrator_hz : float
        Corner of the leaky integrator that turns the payload acceleration into velocity, Hz.
    force_feedforward : bool
        Add :func:`force_feedforward` to the valve commands.
    feedforward_lowpass_hz : float
        Corner of the first-order low-pass on the feed-forward, Hz.
    dropout_ramp_s : float
        After a payload sensor failure, the force ramps to zero over this, s.
    """

    active: bool
    skyhook_n_s_per_m: float = 0.0
    relative_damping_n_s_per_m: float = 0.0
    position_n_per_m: float = 0.0
    highpass_hz: float = 0.05
    sensor: Literal["payload_velocity", "payload_accel"] = "payload_velocity"
    integrator_hz: float = 0.1
    force_feedforward: bool = True
    feedforward_lowpass_hz: float = 50.0
    dropout_ramp_s: float = 1.0


@dataclass(frozen=True)
class StrutChamber:
    """What the outer loop knows of one chamber: where it is, its geometry and work point,
    its setpoint limits and its first-order model (for the feed-forward). SI."""

    index: int                  # in the controller's chamber order
    geometry: ChamberGeometry
    p0_pa: float                # work point, Pa abs
    lo_pa: float                # setpoint limits, Pa abs
    hi_pa: float
    K_pa_per_v: float
    T_s: float


# --------------------------------------------------------------------------- filters
class Highpass:
    """First-order high-pass, backward Euler: ``y_k = a (y_{k-1} + x_k - x_{k-1})``,
    ``a = 1 / (1 + w_c dt)``; continuous ``s / (s + w_c)``. :meth:`step` is real-time safe."""

    __slots__ = ("a", "b", "d", "dt", "x", "y")

    def __init__(self, corner_hz: float, dt: float) -> None:
        self.a = 1.0 / (1.0 + 2.0 * math.pi * corner_hz * dt)
        self.dt = dt
        self.x = self.y = 0.0

    def reset(self, x: float) -> None:
        """Start at rest on input ``x`` (output 0)."""
        self.x, self.y = x, 0.0

    def step(self, x: float) -> float:
        self.y = self.a * (self.y + x - self.x)
        self.x = x
        return self.y

    def response(self, f_hz: np.ndarray) -> np.ndarray:
        """Frequency response of :meth:`step` at ``f_hz`` (z = exp(j w dt)). Not real-time."""
        zi = np.exp(-2j * np.pi * np.asarray(f_hz) * self.dt)
        return self.a * (1.0 - zi) / (1.0 - self.a * zi)


class LeakyIntegrator:
    """Velocity from acceleration: ``y_k = (y_{k-1} + dt x_k) / (1 + w_c dt)``, backward
    Euler of ``1 / (s + w_c)``: an integrator above the corner, a gain of ``1/w_c`` below, so
    an accelerometer's offset does not wind up. :meth:`step` is real-time safe."""

    __slots__ = ("a", "b", "d", "dt", "x", "y")

    def __init__(self, corner_hz: float, dt: float) -> None:
        self.d = 1.0 / (1.0 + 2.0 * math.pi * corner_hz * dt)
        self.dt = dt
        self.y = 0.0

    def reset(self, y: float = 0.0) -> None:
        self.y = y

    def step(self, x: float) -> float:
        self.y = (self.y + self.dt * x) * self.d
        return self.y

    def response(self, f_hz: np.ndarray) -> np.ndarray:
        zi = np.exp(-2j * np.pi * np.asarray(f_hz) * self.dt)
        return self.dt * self.d / (1.0 - self.d * zi)


class Lowpass:
    """First-order low-pass, ``y_k = y_{k-1} + b (x_k - y_{k-1})``, ``b = 1 - exp(-w_c dt)``.
    :meth:`step` is real-time safe."""

    __slots__ = ("a", "b", "d", "dt", "x", "y")

    def __init__(self, corner_hz: float, dt: float) -> None:
        self.b = 1.0 - math.exp(-2.0 * math.pi * corner_hz * dt) if corner_hz > 0 else 1.0
        self.dt = dt
        self.y = 0.0

    def reset(self, y: float = 0.0) -> None:
        self.y = y

    def step(self, x: float) -> float:
        self.y += self.b * (x - self.y)
        return self.y

    def response(self, f_hz: np.ndarray) -> np.ndarray:
        zi = np.exp(-2j * np.pi * np.asarray(f_hz) * self.dt)
        return self.b / (1.0 - (1.0 - self.b) * zi)


# --------------------------------------------------------------------------- the laws
def rate_feedback(v_payload_m_s: float, ds_m_s: float, s_m: float, c_sky: float, c_rel: float,
                  k_pos: float) -> float:
    """The outer loop's force demand, N, up on the payload: ``F = -c_sky v - c_rel ds/dt - k_pos s``.

    Skyhook damping (Karnopp): ``c_sky`` (N s/m) on the payload's absolute velocity ``v``
    (m/s, high-passed); ``c_rel`` (N s/m) on the stroke rate ``ds/dt``; ``k_pos`` (N/m) on
    the stroke ``s`` (m). With ``c_sky`` alone, the 1-DOF strut's transmissibility is
    ``(c s + k) / (m s^2 + (c + c_sky) s + k)``: the resonance is damped and the roll-off
    above it is kept. Real-time safe.
    """
    return -c_sky * v_payload_m_s - c_rel * ds_m_s - k_pos * s_m


def force_range(lower: StrutChamber, upper: StrutChamber, base_l: float, base_u: float) -> tuple[float, float]:
    """(F_min, F_max), N: the force the chambers can add about their base pressures (Pa abs)
    within their setpoint limits (Eq. 3: the lower chamber pushes up, the upper down)."""
    a_l, a_u = lower.geometry.area_m2, upper.geometry.area_m2
    f_max = a_l * (lower.hi_pa - base_l) + a_u * (base_u - upper.lo_pa)
    f_min = a_l * (lower.lo_pa - base_l) + a_u * (base_u - upper.hi_pa)
    return f_min, f_max


def _clamp(x: float, lo: float, hi: float) -> float:
    return lo if x < lo else hi if x > hi else x


def split_force(F: float, lower: StrutChamber, upper: StrutChamber, base_l: float,
                base_u: float) -> tuple[float, float, float]:
    """The pressure setpoints that add force ``F`` (N, up) about the base pressures (Pa abs).

    ``F`` is first limited to :func:`force_range`; then the lower chamber takes
    ``+F / (2 A_lower)`` and the upper ``-F / (2 A_upper)``, each clamped to its limits, and
    what one cannot give is moved to the other. A base pressure outside the limits (the air
    spring far out at a large stroke) is clamped first. Returns (p_lower, p_upper, F given),
    Pa abs, Pa abs, N: the force the setpoints add to the UNCLAMPED base pressures' (Eq. 3),
    so a clamped spring counts as saturation too. Real-time safe.
    """
    return _split(F, lower.geometry.area_m2, upper.geometry.area_m2, lower.lo_pa, lower.hi_pa, upper.lo_pa,
                  upper.hi_pa, base_l, base_u)


def _split(F: float, a_l: float, a_u: float, lo_l: float, hi_l: float, lo_u: float, hi_u: float, base_l: float,
           base_u: float) -> tuple[float, float, float]:
    """:func:`split_force` on plain numbers (the outer loop's tick calls this). Real-time safe."""
    bl = lo_l if base_l < lo_l else hi_l if base_l > hi_l else base_l
    bu = lo_u if base_u < lo_u else hi_u if base_u > hi_u else base_u
    f_max = a_l * (hi_l - bl) + a_u * (bu - lo_u)                      # force_range
    f_min = a_l * (lo_l - bl) + a_u * (bu - hi_u)
    f = F - (a_l * (bl - base_l) - a_u * (bu - base_u))               # less what the clamps gave
    f = f_min if f < f_min else f_max if f > f_max else f
    want_l = bl + 0.5 * f / a_l
    p_l = lo_l if want_l < lo_l else hi_l if want_l > hi_l else want_l
    want_u = bu - 0.5 * f / a_u - (want_l - p_l) * a_l / a_u          # the lower's excess to the upper
    p_u = lo_u if want_u < lo_u else hi_u if want_u > hi_u else want_u
    x = p_l + (p_u - want_u) * a_u / a_l                              # and back, if the upper is full
    p_l = lo_l if x < lo_l else hi_l if x > hi_l else x
    return p_l, p_u, a_l * (p_l - base_l) - a_u * (p_u - base_u)


def force_feedforward(T_s: float, K_pa_per_v: float, dp_dt_pa_s: float) -> float:
    """Valve feed-forward for a setpoint that changes at ``dp_dt`` (Pa/s): ``(T / K) dp/dt``, V.

    The first-order chamber ``T dp/dt + p = K u`` (Eqs. 17-18) needs this command on top of
    the MPC's to follow a changing setpoint between MPC steps; the MPC's model-error
    correction keeps the static part. Like the velocity compensation of Sec. 5.4, which is
    this for the pressure change of the volume term. Real-time safe.
    """
    return T_s / K_pa_per_v * dp_dt_pa_s


# --------------------------------------------------------------------------- the outer loop
class StrutIsolation:
    """The outer loop of one strut: sample in, one pressure setpoint per chamber out.

    Parameters
    ----------
    lower, upper : StrutChamber
    gains : IsolationGains
    n : float
        Polytropic coefficient (Eq. 1).
    dt : float
        Loop period, s.
    n_chambers : int
        Chambers of the controller (the outputs' length).
    """

    def __init__(self, lower: StrutChamber, upper: StrutChamber, gains: IsolationGains, *, n: float, dt: float,
                 n_chambers: int) -> None:
        if lower.geometry.side != 1 or upper.geometry.side != -1:
            raise ValueError("the outer loop needs the lower chamber (side +1) and the upper (side -1)")
        self.lower, self.upper, self.gains, self.n, self.dt = lower, upper, gains, n, dt
        self.highpass = Highpass(gains.highpass_hz, dt)
        self.integrator = LeakyIntegrator(gains.integrator_hz, dt)
        self.ff_filter = [Lowpass(gains.feedforward_lowpass_hz, dt), Lowpass(gains.feedforward_lowpass_hz, dt)]
        #: 'active' (rate feedback), 'off' (the passive strut), 'dropped' (a payload sensor failed)
        self.state = "active" if gains.active else "off"
        self.drop_cause: str | None = None
        # Outputs of the last update, preallocated (read by the controller, recorder, status).
        self.setpoint_pa = [math.nan] * n_chambers
        self.ff_v = [0.0] * n_chambers
        self.force_demand_n = 0.0
        self.force_n = 0.0
        self.saturated_ticks = 0
        self._frozen_n = 0.0
        self._ramp_left = self._ramp_total = 0
        self._geophone = gains.sensor == "payload_velocity"
        # The tick's constants, as plain floats (attribute lookups cost more than the arithmetic).
        gl, gu = lower.geometry, upper.geometry
        self._k = (lower.index, upper.index, lower.p0_pa, gl.side * gl.area_m2 / gl.volume_m3,
                   upper.p0_pa, gu.side * gu.area_m2 / gu.volume_m3, gl.area_m2, gu.area_m2,
                   lower.lo_pa, lower.hi_pa, upper.lo_pa, upper.hi_pa,
                   lower.T_s / lower.K_pa_per_v / dt if gains.force_feedforward else 0.0,
                   upper.T_s / upper.K_pa_per_v / dt if gains.force_feedforward else 0.0,
                   gains.skyhook_n_s_per_m, gains.relative_damping_n_s_per_m, gains.position_n_per_m,
                   self.highpass.a, self.ff_filter[0].b, self.ff_filter[1].b)
        # The tick's state, one flat list: stroke before, the high-pass's input and output, the
        # feed-forward low-passes' outputs, the force parts of the setpoints before.
        self._x = [math.nan, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0]
    def start(self, sample: Sample) -> None:
        """Initialise the filters at rest on the first sample, and the setpoints at the passive
        strut's pressures there (the tick's :meth:`update` then runs as on every tick). Not real-time."""
        v = sample.payload_velocity_m_s if self.gains.sensor == "payload_velocity" else 0.0
        s = sample.stroke_m if sample.stroke_m == sample.stroke_m else 0.0
        self.integrator.reset()
        lo, up = self.lower, self.upper
        base_l, base_u = (sealed_pressure(s, c.p0_pa, c.geometry, self.n) for c in (lo, up))
        p_l, p_u, _ = split_force(0.0, lo, up, base_l, base_u)
        self.setpoint_pa[lo.index], self.setpoint_pa[up.index] = p_l, p_u
        self._x[:] = [s, v if v == v else 0.0, 0.0, 0.0, 0.0, p_l - base_l, p_u - base_u]

    def drop(self, cause: str) -> None:
        """The payload sensor failed: freeze the last force and ramp it to zero. Not real-time
        (called once)."""
        if self.state != "active":
            return
        self.state, self.drop_cause = "dropped", cause
        self._frozen_n = self.force_n
        self._ramp_total = self._ramp_left = max(1, int(round(self.gains.dropout_ramp_s / self.dt)))

    def _payload_velocity(self, sample: Sample) -> float:
        """The payload's velocity before the high-pass: the geophone's, or the accelerometer's
        through the leaky integrator. Real-time safe."""
        if self._geophone:
            return sample.payload_velocity_m_s
        a = sample.payload_accel_m_s2
        return self.integrator.step(a) if a == a else math.nan

    def update(self, sample: Sample) -> None:
        """This tick's setpoints and feed-forward (into ``setpoint_pa`` and ``ff_v``). Real-time safe.

        Eq. 2 at the measured stroke (:func:`hal.physics.sealed_pressure_at`), the force
        demand (:func:`rate_feedback`), its split (:func:`split_force`) and the feed-forward
        (:func:`force_feedforward`, low-passed): written out here with their constants
        precomputed, as the gain law's SISO path is (each call costs a tenth of a microsecond,
        and the tick has 3 us for all of it); tests/test_isolation.py checks this against
        those functions.
        """
        (i_l, i_u, p0_l, e_l, p0_u, e_u, a_l, a_u, lo_l, hi_l, lo_u, hi_u, ffk_l, ffk_u,
         c_sky, c_rel, k_pos, hp_a, b_l, b_u) = self._k
        x = self._x
        n = self.n
        s = sample.stroke_m
        s_prev = x[0]
        if s != s:                          # a failed LVDT trips the safety block; keep NaN out regardless
            s = s_prev if s_prev == s_prev else 0.0
        base_l = p0_l * (1.0 + e_l * s) ** -n                          # Eq. 2 at the measured stroke:
        base_u = p0_u * (1.0 + e_u * s) ** -n                          # p0 (V0 / (V0 + side A s))^n
        ds = sample.velocity_m_s
        if ds != ds:                                                   # no stroke-rate sensor: the LVDT's
            ds = (s - s_prev) / self.dt if s_prev == s_prev else 0.0
        x[0] = s
        state = self.state
        if state == "active":
            v_raw = sample.payload_velocity_m_s if self._geophone else self._payload_velocity(sample)
            v = hp_a * (x[2] + v_raw - x[1])                           # Highpass.step, written out
            if v != v:                      # the safety block degrades first; this keeps NaN out regardless
                self.drop("payload sensor reading is NaN")
                F = self._frozen_n
            else:
                x[1], x[2] = v_raw, v
                F = -c_sky * v - c_rel * ds - k_pos * s                # rate_feedback
        elif state == "dropped":
            F = self._frozen_n * self._ramp_left / self._ramp_total
            if self._ramp_left:
                self._ramp_left -= 1
        else:
            F = 0.0
        self.force_demand_n = F
        # split_force (_split), written out; first its usual case, nothing at a limit (then the
        # lower takes +F/2A, the upper -F/2A and all of F is given: the general path's result)
        p_l = base_l + 0.5 * F / a_l
        p_u = base_u - 0.5 * F / a_u
        if not (lo_l < p_l < hi_l and lo_u < p_u < hi_u and lo_l < base_l < hi_l and lo_u < base_u < hi_u):
            bl = lo_l if base_l < lo_l else hi_l if base_l > hi_l else base_l
            bu = lo_u if base_u < lo_u else hi_u if base_u > hi_u else base_u
            f_max = a_l * (hi_l - bl) + a_u * (bu - lo_u)
            f_min = a_l * (lo_l - bl) + a_u * (bu - hi_u)
            f = F - (a_l * (bl - base_l) - a_u * (bu - base_u))
            f = f_min if f < f_min else f_max if f > f_max else f
            want_l = bl + 0.5 * f / a_l
            p_l = lo_l if want_l < lo_l else hi_l if want_l > hi_l else want_l
            want_u = bu - 0.5 * f / a_u - (want_l - p_l) * a_l / a_u
            p_u = lo_u if want_u < lo_u else hi_u if want_u > hi_u else want_u
            if p_u != want_u:
                y = p_l + (p_u - want_u) * a_u / a_l
                p_l = lo_l if y < lo_l else hi_l if y > hi_l else y
            given = a_l * (p_l - base_l) - a_u * (p_u - base_u)
            d = given - F
            if d * d > 1e-12 * (1.0 + F * F):                          # limited: counted
                self.saturated_ticks += 1
        else:
            given = F
        self.force_n = given
        sp = self.setpoint_pa
        sp[i_l] = p_l
        sp[i_u] = p_u
        dp_l, dp_u = p_l - base_l, p_u - base_u                        # the force parts of the setpoints
        if ffk_l or ffk_u:                  # force_feedforward: (T/K) d(dp)/dt, Lowpass.step written out
            ff = self.ff_v
            ff[i_l] = x[3] = x[3] + b_l * (ffk_l * (dp_l - x[5]) - x[3])
            ff[i_u] = x[4] = x[4] + b_u * (ffk_u * (dp_u - x[6]) - x[4])
        x[5], x[6] = dp_l, dp_u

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
   leaves a +9 dB peak at 2.6 Hz, with it +3.9 dB at 1.5 Hz (README, 'Isolating vibration').

Every derivative, filter and integrator steps over the time since the last tick that ran
(``dt`` of :meth:`StrutIsolation.update`: one period, or several after a missed tick or a
block), so a gap moves them on by what passed instead of kicking the valves when the loop
comes back. Every filter starts at rest on its first reading (:meth:`StrutIsolation.start`):
a sensor's offset, or gravity in a DC-coupled accelerometer, never pushes the payload. A
geophone whose own natural frequency is given (the rig's ``payload_velocity.natural_frequency_hz``)
can be compensated down to a stated corner (:class:`GeophoneExtension`).

The inner MPC tracks the setpoints without preview (the future of a feedback setpoint is
unknown). Velocity compensation (Sec. 5.4) is off in the cascade: it would cancel the air
spring that step 1 keeps.

If the payload sensor fails, or the loop misses more of its ticks than the outer loop stands
(``loop.max_missed_share.active_isolation.degrade``: long holds of the valves make the
cascade unstable where the passive strut is not), :meth:`StrutIsolation.drop` freezes the
last force and ramps it to zero over ``dropout_ramp_s``: the chambers return to the passive
strut's pressures and the run goes on (the safety state is then ``degraded``).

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

__all__ = ["IsolationGains", "StrutChamber", "Highpass", "LeakyIntegrator", "Lowpass", "GeophoneExtension",
           "geophone_response", "rate_feedback", "force_range", "split_force", "force_feedforward", "StrutIsolation"]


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
    geophone_hz : float or None
        The geophone's own natural frequency, Hz, as the rig config states it (None: an
        ideal velocity sensor, flat to DC). With ``geophone_extend_to_hz``, the loop
        compensates it (:class:`GeophoneExtension`); without, the feedback sees the geophone's
        response as it is (:func:`geophone_response`).
    geophone_damping : float
        The geophone's damping ratio.
    geophone_extend_to_hz : float or None
        The corner the inverse filter extends the geophone down to, Hz (None: no compensation).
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
    geophone_hz: float | None = None
    geophone_damping: float = 0.7
    geophone_extend_to_hz: float | None = None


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
# Each filter keeps its own state and steps over the time since the tick before (``dt``, a
# whole number of loop periods: one, or more after a missed tick or a block), so that a gap
# moves it on by what passed, and nothing kicks when the loop comes back. The coefficients at
# the loop period are computed once; another ``dt`` recomputes them for that step.

def _zi(f_hz, dt: float) -> np.ndarray:
    return np.exp(-2j * np.pi * np.asarray(f_hz, float) * dt)


class Highpass:
    """First-order high-pass, backward Euler: ``y_k = a (y_{k-1} + x_k - x_{k-1})``,
    ``a = 1 / (1 + w_c dt)``; continuous ``s / (s + w_c)``. :meth:`step` is real-time safe."""

    __slots__ = ("w", "dt", "a", "x", "y")

    def __init__(self, corner_hz: float, dt: float) -> None:
        self.w, self.dt = 2.0 * math.pi * corner_hz, dt
        self.a = 1.0 / (1.0 + self.w * dt)
        self.x = self.y = 0.0

    def reset(self, x: float) -> None:
        """Start at rest on input ``x`` (output 0)."""
        self.x, self.y = x, 0.0

    def set_corner(self, corner_hz: float) -> None:
        """A new corner, the state kept (``rtctl set isolation.highpass_hz``). Real-time safe."""
        self.w = 2.0 * math.pi * corner_hz
        self.a = 1.0 / (1.0 + self.w * self.dt)

    def step(self, x: float, dt: float) -> float:
        """The output after ``dt`` seconds with input ``x`` now. Real-time safe."""
        a = self.a if dt == self.dt else 1.0 / (1.0 + self.w * dt)
        self.y = a * (self.y + x - self.x)
        self.x = x
        return self.y

    def response(self, f_hz) -> np.ndarray:
        """Frequency response of :meth:`step` at the loop period (z = exp(j w dt)). Not real-time."""
        zi = _zi(f_hz, self.dt)
        return self.a * (1.0 - zi) / (1.0 - self.a * zi)


class LeakyIntegrator:
    """Velocity from acceleration: ``y_k = (y_{k-1} + dt x_k) / (1 + w_c dt)``, backward
    Euler of ``1 / (s + w_c)``: an integrator above the corner, a gain of ``1/w_c`` below, so
    an accelerometer's offset does not wind up. :meth:`step` is real-time safe."""

    __slots__ = ("w", "dt", "d", "y")

    def __init__(self, corner_hz: float, dt: float) -> None:
        self.w, self.dt = 2.0 * math.pi * corner_hz, dt
        self.d = 1.0 / (1.0 + self.w * dt)
        self.y = 0.0

    def reset(self, x: float = 0.0) -> None:
        """Start at rest on input ``x``: at its steady output ``x / w_c``, so that a constant
        reading (an offset, gravity on a DC-coupled accelerometer) gives no transient."""
        self.y = x / self.w

    def step(self, x: float, dt: float) -> float:
        """The output after ``dt`` seconds with input ``x`` now. Real-time safe."""
        d = self.d if dt == self.dt else 1.0 / (1.0 + self.w * dt)
        self.y = (self.y + dt * x) * d
        return self.y

    def response(self, f_hz) -> np.ndarray:
        zi = _zi(f_hz, self.dt)
        return self.dt * self.d / (1.0 - self.d * zi)


class Lowpass:
    """First-order low-pass, ``y_k = y_{k-1} + b (x_k - y_{k-1})``, ``b = 1 - exp(-w_c dt)``.
    :meth:`step` is real-time safe."""

    __slots__ = ("w", "dt", "b", "y")

    def __init__(self, corner_hz: float, dt: float) -> None:
        self.w, self.dt = 2.0 * math.pi * corner_hz, dt
        self.b = self._b(dt)
        self.y = 0.0

    def _b(self, dt: float) -> float:
        return 1.0 - math.exp(-self.w * dt) if self.w > 0 else 1.0

    def reset(self, y: float = 0.0) -> None:
        self.y = y

    def step(self, x: float, dt: float) -> float:
        """The output after ``dt`` seconds with input ``x`` now. Real-time safe."""
        self.y += (self.b if dt == self.dt else self._b(dt)) * (x - self.y)
        return self.y

    def response(self, f_hz) -> np.ndarray:
        zi = _zi(f_hz, self.dt)
        return self.b / (1.0 - (1.0 - self.b) * zi)


def geophone_response(f_hz, natural_frequency_hz: float, damping_ratio: float) -> np.ndarray:
    """A geophone's output over the velocity of its case: ``s^2 / (s^2 + 2 zeta w_n s + w_n^2)``.

    Its proof mass on a spring of natural frequency ``w_n`` (1-4.5 Hz for the usual ones):
    flat above ``w_n``, falling 40 dB a decade below it with a phase lead of up to 180 degrees
    (90 at ``w_n``). Not real-time."""
    s = 2j * np.pi * np.asarray(f_hz, float)
    wn = 2.0 * np.pi * natural_frequency_hz
    return s * s / (s * s + 2.0 * damping_ratio * wn * s + wn * wn)


class GeophoneExtension:
    """The inverse filter that extends a geophone's flat response down to ``extend_to_hz``:

    ``C(s) = (s^2 + 2 zeta_n w_n s + w_n^2) / (s^2 + 2 zeta_c w_c s + w_c^2)``,

    so that the geophone and ``C`` together are a geophone of natural frequency ``w_c``
    (damping ``zeta_c``, 0.7 by default). Its gain below ``w_c`` is ``(w_n / w_c)^2``: the lower
    the corner, the more of the geophone's low-frequency noise and offset it lifts (the loop's
    high-pass takes the offset out). Tustin (bilinear) at the loop period; a step over several
    periods runs that many, the input taken linearly between the two readings. :meth:`step`
    is real-time safe.
    """

    __slots__ = ("dt", "b0", "b1", "b2", "a1", "a2", "dc", "z1", "z2", "x")

    #: A gap longer than this many periods restarts the filter at rest on the new reading.
    MAX_SUBSTEPS = 2000

    def __init__(self, natural_frequency_hz: float, damping_ratio: float, extend_to_hz: float, dt: float,
                 extended_damping_ratio: float = 0.7) -> None:
        if not 0 < extend_to_hz < natural_frequency_hz:
            raise ValueError(f"the extension's corner ({extend_to_hz} Hz) must lie below the geophone's "
                             f"natural frequency ({natural_frequency_hz} Hz)")
        wn, wc, k = 2.0 * math.pi * natural_frequency_hz, 2.0 * math.pi * extend_to_hz, 2.0 / dt
        num = (1.0, 2.0 * damping_ratio * wn, wn * wn)           # s^2, s, 1
        den = (1.0, 2.0 * extended_damping_ratio * wc, wc * wc)
        bz = (num[0] * k * k + num[1] * k + num[2], 2.0 * (num[2] - num[0] * k * k), num[0] * k * k - num[1] * k + num[2])
        az = (den[0] * k * k + den[1] * k + den[2], 2.0 * (den[2] - den[0] * k * k), den[0] * k * k - den[1] * k + den[2])
        self.dt = dt
        self.b0, self.b1, self.b2 = (b / az[0] for b in bz)
        self.a1, self.a2 = az[1] / az[0], az[2] / az[0]
        self.dc = num[2] / den[2]
        self.z1 = self.z2 = self.x = 0.0

    def reset(self, x: float) -> None:
        """Start at rest on input ``x`` (the output its steady value, ``(w_n/w_c)^2 x``)."""
        y = self.dc * x
        self.x = x
        self.z1 = y - self.b0 * x                           # direct form II transposed at rest
        self.z2 = self.b2 * x - self.a2 * y

    def _one(self, x: float) -> float:
        y = self.b0 * x + self.z1
        self.z1 = self.b1 * x - self.a1 * y + self.z2
        self.z2 = self.b2 * x - self.a2 * y
        return y

    def step(self, x: float, dt: float) -> float:
        """The output after ``dt`` seconds with input ``x`` now. Real-time safe."""
        if dt == self.dt:                   # _one, written out: the usual tick
            self.x = x
            y = self.b0 * x + self.z1
            self.z1 = self.b1 * x - self.a1 * y + self.z2
            self.z2 = self.b2 * x - self.a2 * y
            return y
        n = int(round(dt / self.dt))
        if n > self.MAX_SUBSTEPS:
            self.reset(x)
            return self.dc * x
        x0, y = self.x, 0.0
        for j in range(1, max(n, 1) + 1):
            y = self._one(x0 + (x - x0) * j / n)
        self.x = x
        return y

    def response(self, f_hz) -> np.ndarray:
        zi = _zi(f_hz, self.dt)
        return (self.b0 + self.b1 * zi + self.b2 * zi * zi) / (1.0 + self.a1 * zi + self.a2 * zi * zi)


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


def split_tick(F: float, a_l: float, a_u: float, lo_l: float, hi_l: float, lo_u: float, hi_u: float,
               base_l: float, base_u: float) -> tuple[float, float, float, bool]:
    """:func:`split_force` as a tick computes it: the usual case (nothing at a limit: half the
    force from each chamber) written out first, else :func:`_split`; returns (p_l, p_u, the
    force given, whether the limits cut it). The one home of the strut's split for the strut's
    loop and the platform's. Real-time safe (floats only)."""
    p_l = base_l + 0.5 * F / a_l
    p_u = base_u - 0.5 * F / a_u
    if lo_l < p_l < hi_l and lo_u < p_u < hi_u and lo_l < base_l < hi_l and lo_u < base_u < hi_u:
        return p_l, p_u, F, False
    p_l, p_u, given = _split(F, a_l, a_u, lo_l, hi_l, lo_u, hi_u, base_l, base_u)
    d = given - F
    return p_l, p_u, given, d * d > 1e-12 * (1.0 + F * F)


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
        # The payload velocity's path: the geophone (through its extension), or the
        # accelerometer through the leaky integrator; then the high-pass. Each filter keeps its state.
        self.highpass = Highpass(gains.highpass_hz, dt)
        self.integrator = LeakyIntegrator(gains.integrator_hz, dt)
        self.extension = (GeophoneExtension(gains.geophone_hz, gains.geophone_damping, gains.geophone_extend_to_hz, dt)
                          if gains.geophone_hz and gains.geophone_extend_to_hz else None)
        self.ff_lower = Lowpass(gains.feedforward_lowpass_hz, dt)
        self.ff_upper = Lowpass(gains.feedforward_lowpass_hz, dt)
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
        self._since_drop_s = 0.0
        self._geophone = gains.sensor == "payload_velocity"
        # The tick's constants, as plain floats (attribute lookups cost more than the arithmetic).
        gl, gu = lower.geometry, upper.geometry
        self._k = (lower.index, upper.index, lower.p0_pa, gl.side * gl.area_m2 / gl.volume_m3,
                   upper.p0_pa, gu.side * gu.area_m2 / gu.volume_m3, gl.area_m2, gu.area_m2,
                   lower.lo_pa, lower.hi_pa, upper.lo_pa, upper.hi_pa,
                   lower.T_s / lower.K_pa_per_v if gains.force_feedforward else 0.0,
                   upper.T_s / upper.K_pa_per_v if gains.force_feedforward else 0.0)
        # The feedback's gains (c_sky, c_rel, k_pos) in force; a retune ramps them (_ramp_*).
        self._fb = (gains.skyhook_n_s_per_m, gains.relative_damping_n_s_per_m, gains.position_n_per_m)
        self._fb_from = self._fb_to = self._fb
        self._ramp_s = self._ramp_t = 0.0
        self._off_after_ramp = False         # active -> off: the force ramps out, then the passive strut
        self._restart = False                # off -> active: the filters start at rest on the next sample
        # The tick's state: the stroke before, and the force parts of the setpoints before (Pa).
        self._s_prev = math.nan
        self._dp_lower = self._dp_upper = 0.0

    def start(self, sample: Sample) -> None:
        """Initialise at rest on the first sample: every filter at the steady state of its
        first reading (a sensor's offset, or gravity in a DC-coupled accelerometer, then
        gives no transient and, high-passed, no force), and the setpoints at the passive
        strut's pressures there (the tick's :meth:`update` then runs as on every tick). Not real-time."""
        s = sample.stroke_m if sample.stroke_m == sample.stroke_m else 0.0
        self._at_rest(sample.payload_velocity_m_s if self._geophone else sample.payload_accel_m_s2)
        self.ff_lower.reset()
        self.ff_upper.reset()
        lo, up = self.lower, self.upper
        base_l, base_u = (sealed_pressure(s, c.p0_pa, c.geometry, self.n) for c in (lo, up))
        p_l, p_u, _ = split_force(0.0, lo, up, base_l, base_u)
        self.setpoint_pa[lo.index], self.setpoint_pa[up.index] = p_l, p_u
        self._s_prev, self._dp_lower, self._dp_upper = s, p_l - base_l, p_u - base_u

    def retune(self, gains: IsolationGains, ramp_s: float) -> None:
        """New gains, from the next :meth:`update` on (the loop thread, between two ticks:
        ``Controller.compute`` applies a pending change first). The feedback's gains (c_sky,
        c_rel, k_pos) go linearly from those in force to the new ones over ``ramp_s``, so
        the force demand has no step; ``active`` False ramps them to 0 and then holds the
        passive strut; True (from off) starts every filter at rest on the next sample and
        ramps up from 0. The high-pass corner changes at once, its state kept; the force
        feed-forward's switch goes through its low-pass. Real-time safe (a few assignments)."""
        target = (gains.skyhook_n_s_per_m, gains.relative_damping_n_s_per_m, gains.position_n_per_m)
        if not gains.active:
            target = (0.0, 0.0, 0.0)
        if gains.active and self.state == "off":
            self._fb = (0.0, 0.0, 0.0)
            self._restart = True
        self._off_after_ramp = not gains.active and self.state == "active"
        self._fb_from, self._fb_to = self._fb, target
        self._ramp_s, self._ramp_t = max(float(ramp_s), 0.0), 0.0
        if self._ramp_s == 0.0:
            self._fb = target
            if self._off_after_ramp:
                self.state, self._off_after_ramp = "off", False
        self.highpass.set_corner(gains.highpass_hz)
        lo, up, k = self.lower, self.upper, self._k
        self._k = k[:12] + (lo.T_s / lo.K_pa_per_v if gains.force_feedforward else 0.0,
                            up.T_s / up.K_pa_per_v if gains.force_feedforward else 0.0)
        self.gains = gains

    @property
    def ramping(self) -> bool:
        """A retune's ramp is under way."""
        return self._ramp_t < self._ramp_s

    def _ramp(self, dt: float) -> None:
        """The feedback's gains ``dt`` further along the ramp. Real-time safe."""
        self._ramp_t += dt
        w = self._ramp_t / self._ramp_s
        if w >= 1.0:
            self._fb, self._ramp_s, self._ramp_t = self._fb_to, 0.0, 0.0
            if self._off_after_ramp:
                self.state, self._off_after_ramp = "off", False
            return
        a, b = self._fb_from, self._fb_to
        self._fb = (a[0] + w * (b[0] - a[0]), a[1] + w * (b[1] - a[1]), a[2] + w * (b[2] - a[2]))

    def _at_rest(self, raw: float) -> float:
        """Every filter of the payload's velocity path at rest on its reading ``raw``; the
        high-pass's input. Not real-time (at the start, and once at an off -> active retune)."""
        raw = raw if raw == raw else 0.0
        if self._geophone:
            if self.extension is not None:
                self.extension.reset(raw)
                raw = self.extension.dc * raw
        else:
            self.integrator.reset(raw)
            raw = self.integrator.y
        self.highpass.reset(raw)
        return raw

    def drop(self, cause: str) -> None:
        """The payload sensor failed, or the loop missed too many ticks (``cause`` says which):
        freeze the last force and ramp it to zero. Not real-time (called once)."""
        if self.state != "active":
            return
        self.state, self.drop_cause = "dropped", cause
        self._frozen_n = self.force_n
        self._since_drop_s = 0.0

    def update(self, sample: Sample, dt: float) -> None:
        """This tick's setpoints and feed-forward (into ``setpoint_pa`` and ``ff_v``), ``dt``
        seconds after the tick before (a period, or more after a missed tick). Real-time safe.

        Eq. 2 at the measured stroke (:func:`hal.physics.sealed_pressure`, written out), the
        force demand (:func:`rate_feedback`), its split (the usual case, nothing at a limit,
        first; else :func:`split_force`) and the feed-forward (:func:`force_feedforward` on
        the force parts' rate of change over ``dt``, low-passed). A ``dt`` that is not
        positive (a scan numbered twice, a clock gone back) is taken as one period: the rates
        it divides stay finite.
        """
        if not dt > 0.0:
            dt = self.dt
        (i_l, i_u, p0_l, e_l, p0_u, e_u, a_l, a_u, lo_l, hi_l, lo_u, hi_u, tk_l, tk_u) = self._k
        if self._ramp_s:                    # a retune's ramp (rtctl set) under way
            self._ramp(dt)
        c_sky, c_rel, k_pos = self._fb
        n = self.n
        s = sample.stroke_m
        s_prev = self._s_prev
        if s != s:                          # a failed LVDT trips the safety block; keep NaN out regardless
            s = s_prev if s_prev == s_prev else 0.0
        base_l = p0_l * (1.0 + e_l * s) ** -n                          # Eq. 2 at the measured stroke:
        base_u = p0_u * (1.0 + e_u * s) ** -n                          # p0 (V0 / (V0 + side A s))^n
        ds = sample.velocity_m_s
        if ds != ds:                                                   # no stroke-rate sensor: the LVDT's
            ds = (s - s_prev) / dt if s_prev == s_prev else 0.0
        self._s_prev = s
        if self._restart:                   # off -> active (rtctl set): the filters at rest first
            self._restart = False
            self.state = "active"
            self._at_rest(sample.payload_velocity_m_s if self._geophone else sample.payload_accel_m_s2)
        state = self.state
        if state == "active":
            if self._geophone:              # the payload's velocity (_payload_velocity, written out)
                v = sample.payload_velocity_m_s
                if v == v and self.extension is not None:
                    v = self.extension.step(v, dt)
            else:
                v = sample.payload_accel_m_s2
                if v == v:
                    v = self.integrator.step(v, dt)
            if v != v:                      # the safety block degrades first; this keeps NaN out regardless
                self.drop("payload sensor reading is NaN")
                F = self._frozen_n
            else:
                v = self.highpass.step(v, dt)
                F = -c_sky * v - c_rel * ds - k_pos * s                # rate_feedback
        elif state == "dropped":
            left = 1.0 - self._since_drop_s / self.gains.dropout_ramp_s
            F = self._frozen_n * left if left > 0.0 else 0.0
            self._since_drop_s += dt
        else:
            F = 0.0
        self.force_demand_n = F
        p_l, p_u, given, limited = split_tick(F, a_l, a_u, lo_l, hi_l, lo_u, hi_u, base_l, base_u)
        if limited:                                                    # limited: counted
            self.saturated_ticks += 1
        self.force_n = given
        sp = self.setpoint_pa
        sp[i_l] = p_l
        sp[i_u] = p_u
        dp_l, dp_u = p_l - base_l, p_u - base_u                        # the force parts of the setpoints
        if tk_l or tk_u:                    # force_feedforward: (T/K) d(dp)/dt over the time that passed
            ff = self.ff_v
            ff[i_l] = self.ff_lower.step(tk_l * (dp_l - self._dp_lower) / dt, dt)
            ff[i_u] = self.ff_upper.step(tk_u * (dp_u - self._dp_upper) / dt, dt)
        self._dp_lower, self._dp_upper = dp_l, dp_u

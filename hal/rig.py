"""The simulated rig's physics: the nonlinear chambers of one strut, integrated in time.

State per chamber: pressure ``p`` (Pa abs) and the valve spool's effective command
(first-order lag behind the written command). The stroke ``s`` (the strut's extension,
payload minus base, ``hal.physics``) comes one of three ways:

- held (the piston clamped, as for the paper's pressure-tracking tests);
- prescribed by a ``Motion`` (Fig. 15: the piston driven through a stroke);
- free: a payload sits on the strut (``hal.strut``) and the base moves under it
  (``hal.excitation``); the chambers' pressures push the payload, the payload's motion
  changes the chambers' volumes: Eqs. 3 and 12-13 coupled both ways.

The equations are ``hal.physics``' and ``hal.strut``'s; this module only integrates them:
explicit Euler for the chambers (stable and accurate for their 0.1-1 s time constants at
steps up to a few ms), semi-implicit Euler for the payload (stable for the end stops'
contact at the default 0.5 ms step).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from hal.excitation import BaseMotion
from hal.motion import Held, Motion
from hal.physics import ChamberGeometry, Gas, Orifice, ProportionalValve, pressure_rate
from hal.strut import StrutMechanics, payload_force

__all__ = ["SimChamber", "SensorModel", "SimRig", "CardPlant"]


@dataclass(frozen=True)
class SimChamber:
    """One simulated chamber: its geometry, valve, optional bleed and initial pressure."""

    name: str
    geometry: ChamberGeometry
    valve: ProportionalValve
    bleed: Orifice | None
    p_init_pa: float
    u_init_v: float


@dataclass(frozen=True)
class SensorModel:
    """What a real sensor adds to the quantity it measures (the sim's truth), SI.

    ``offset``: a constant, in the sensor's unit (a bias; 9.81 m/s^2 for gravity on a
    DC-coupled accelerometer); ``drift_per_s``: the offset's change per second;
    ``natural_frequency_hz``/``damping_ratio``: a geophone's own resonance (velocity of the
    payload only): its proof mass on its spring, ``z'' + 2 zeta w_n z' + w_n^2 z = -x''``, read
    as ``-z'``, which is the case's velocity through ``s^2 / (s^2 + 2 zeta w_n s + w_n^2)``.
    """

    offset: float = 0.0
    drift_per_s: float = 0.0
    natural_frequency_hz: float | None = None
    damping_ratio: float = 0.7

    def __post_init__(self) -> None:
        if self.natural_frequency_hz is not None and not self.natural_frequency_hz > 0:
            raise ValueError(f"a geophone's natural frequency must be > 0 Hz, got {self.natural_frequency_hz!r}")
        if not self.damping_ratio > 0:
            raise ValueError(f"a sensor's damping ratio must be > 0, got {self.damping_ratio!r}")


class SimRig:
    """Integrates the chambers (and, when free, the payload) of one strut from ``t`` to ``t + dt``.

    Parameters
    ----------
    chambers : sequence of SimChamber
        In the order of the backend's pressure channels.
    gas : Gas
        Supply, atmosphere, temperature and polytropic coefficient.
    step_s : float
        Internal integration step, s.
    valve_time_constant_s : float
        First-order lag of each valve spool behind its command, s (0: none).
    motion : Motion, optional
        A prescribed stroke over time. Without it (and without ``strut``) the piston is held.
    strut : StrutMechanics, optional
        A payload free on the strut; needs one lower (side +1) and one upper (side -1)
        chamber. Not with ``motion``.
    base : BaseMotion, optional
        The base's motion under a free payload (None: the base is still).
    sensors : dict of role -> SensorModel, optional
        What each sensor adds to the truth it measures (:meth:`sensor_value`); a geophone's
        resonance only for ``payload_velocity``.
    """

    def __init__(self, chambers, gas: Gas, *, step_s: float, valve_time_constant_s: float,
                 motion: Motion | None = None, strut: StrutMechanics | None = None,
                 base: BaseMotion | None = None, sensors: dict[str, SensorModel] | None = None) -> None:
        if not step_s > 0:
            raise ValueError(f"step_s must be > 0 s, got {step_s!r}")
        self.chambers = tuple(chambers)
        if strut is not None:
            if motion is not None:
                raise ValueError("a free payload (strut) and a prescribed motion exclude each other")
            sides = [c.geometry.side for c in self.chambers]
            if sorted(sides) != [-1, 1]:
                raise ValueError(f"a free payload needs exactly one lower and one upper chamber, got sides {sides}")
        sides = [c.geometry.side for c in self.chambers]
        self._lower = sides.index(1) if 1 in sides else None      # the payload's chambers (hal.strut)
        self._upper = sides.index(-1) if -1 in sides else None
        self.sensors = dict(sensors or {})
        for role, m in self.sensors.items():
            if m.natural_frequency_hz is not None and role != "payload_velocity":
                raise ValueError(f"only the payload's geophone (payload_velocity) has a natural frequency, not {role}")
        geo = self.sensors.get("payload_velocity")
        # The geophone's proof mass, relative to its case: displacement, velocity (reads -velocity).
        self._geo = (2.0 * geo.damping_ratio * 2.0 * math.pi * geo.natural_frequency_hz,
                     (2.0 * math.pi * geo.natural_frequency_hz) ** 2) if geo and geo.natural_frequency_hz else None
        self.geo_z = self.geo_zd = 0.0
        self._geo_v = math.nan          # the case's velocity the proof mass last saw (set below)
        self.gas = gas
        self.step_s = step_s
        self.tau_v = valve_time_constant_s
        self.motion = motion or Held()
        self.strut, self.base = strut, base
        n = len(self.chambers)
        self.t = 0.0
        self.supply_pa = gas.p_s
        self.p = [c.p_init_pa for c in self.chambers]
        self.u_cmd = [c.u_init_v for c in self.chambers]
        self.u_spool = list(self.u_cmd)
        #: None, or the volts a stuck valve holds whatever it is commanded.
        self.stuck_v: list[float | None] = [None] * n
        # The payload (free strut): displacement, velocity, acceleration, up positive.
        self.x_m = self.xd_m_s = self.xdd_m_s2 = 0.0
        # The base: displacement, velocity, acceleration.
        self.w_m = self.wd_m_s = self.wdd_m_s2 = 0.0
        if strut is not None:
            self.s_m, self.v_m_s = 0.0, 0.0
            if base is not None:
                self.w_m, self.wd_m_s, self.wdd_m_s2 = base.state(0.0)
                self.x_m = self.w_m
        else:
            self.s_m, self.v_m_s = self.motion.state(0.0)
            self.x_m, self.xd_m_s = self.s_m, self.v_m_s       # the base is still
        self._geo_v = self.xd_m_s       # the geophone starts at rest on its case

    @property
    def free(self) -> bool:
        """True when a payload rides on the strut (its motion is computed, not prescribed)."""
        return self.strut is not None

    def substeps(self, dt: float) -> tuple[int, float, float]:
        """How :meth:`advance` splits ``dt`` (s): the number of steps, each step's length h
        (s, at most ``step_s``) and the valve spool's lag over one, ``1 - exp(-h / tau)``.
        Real-time safe."""
        steps = max(1, math.ceil(dt / self.step_s - 1e-9))
        h = dt / steps
        return steps, h, (1.0 - math.exp(-h / self.tau_v) if self.tau_v > 0 else 1.0)

    def advance(self, dt: float, chambers: bool = True) -> None:
        """Integrate ``dt`` seconds in steps of at most ``step_s``. Real-time safe.

        ``chambers`` False moves only the clock, the motion and the sensors' own dynamics
        of a held or driven piston (not a free payload), for a caller that integrates the
        chambers itself (``hal.sim.LockstepSim``).

        Per step: the stroke and its rate (the motion's, or, with the payload free, the
        payload's against the base's state), each chamber's pressure (Eqs. 5-13 at the volume
        the stroke gives), then a free payload (``hal.strut``: Eq. 3 in gauge, oil damping,
        end stops, weight).
        """
        if dt <= 0.0:
            return
        if not chambers and self.strut is not None:
            raise ValueError("advance(chambers=False) needs a held or driven piston: a free payload moves "
                             "with the chambers' pressures")
        steps, h, lag = self.substeps(dt)
        p_a, T, n, R = self.gas.p_a, self.gas.T, self.gas.n, self.gas.R
        p_s = self.supply_pa
        p, u_cmd, u_sp, stuck = self.p, self.u_cmd, self.u_spool, self.stuck_v
        mech, base, motion = self.strut, self.base, self.motion
        free = mech is not None
        if free:
            m = mech.payload_kg
            il, iu = self._lower, self._upper
            geo_l, geo_u = self.chambers[il].geometry, self.chambers[iu].geometry
        x, xd, xdd, t = self.x_m, self.xd_m_s, self.xdd_m_s2, self.t
        w = wd = 0.0
        geophone = self._geo
        if geophone is not None:
            c_geo, k_geo = geophone
            z, zd, case_v = self.geo_z, self.geo_zd, self._geo_v
        for _ in range(steps):
            if not free:
                s, v = motion.state(t)
            else:
                if base is not None:
                    w, wd, _ = base.state(t)
                s, v = x - w, xd - wd
            if free:                    # the payload's force at the step's start (Eq. 3, damper, stops, weight)
                xdd = payload_force(p[il], p[iu], geo_l, geo_u, p_a, s, v, mech) / m
            for i, ch in enumerate(self.chambers if chambers else ()):
                target = u_cmd[i] if stuck[i] is None else stuck[i]
                u = u_sp[i] = u_sp[i] + (target - u_sp[i]) * lag
                q = ch.valve.mass_flow(u, p[i], p_s, p_a, T)
                if ch.bleed is not None:
                    q += ch.bleed.mass_flow(p[i], p_a, T)
                geo = ch.geometry
                dp = pressure_rate(p[i], q, geo.volume(s), geo.volume_rate(v), n, R, T)
                p[i] = max(p[i] + h * dp, 1.0)
            if free:
                xd += h * xdd
                x += h * xd
            if geophone is not None:   # the proof mass, semi-implicit Euler, driven by the case's velocity change
                v_case = xd if free else v
                zd += -(v_case - case_v) - h * (c_geo * zd + k_geo * z)
                z += h * zd
                case_v = v_case
            t += h
        self.t = t
        if geophone is not None:
            self.geo_z, self.geo_zd, self._geo_v = z, zd, case_v
        if not free:
            self.s_m, self.v_m_s = motion.state(t)
            self.x_m, self.xd_m_s = self.s_m, self.v_m_s          # the base is still
            return
        w, wd, wdd = base.state(t) if base is not None else (0.0, 0.0, 0.0)
        self.x_m, self.xd_m_s, self.xdd_m_s2 = x, xd, xdd
        self.w_m, self.wd_m_s, self.wdd_m_s2 = w, wd, wdd
        self.s_m, self.v_m_s = x - w, xd - wd

    def sensor_value(self, role: str) -> float:
        """What a sensor of ``role`` (``hal.interface.SENSOR_ROLES``) gives now, SI: the truth,
        through a geophone's own response, plus the offset and drift of its :class:`SensorModel`.

        Real-time safe.
        """
        if role == "velocity":
            x = self.v_m_s
        elif role == "stroke":
            x = self.s_m
        elif role == "payload_velocity":
            x = -self.geo_zd if self._geo is not None else self.xd_m_s
        elif role == "payload_accel":
            x = self.xdd_m_s2
        elif role == "base_accel":
            x = self.wdd_m_s2
        else:
            raise ValueError(f"no sensor role {role!r}")
        m = self.sensors.get(role)
        return x if m is None else x + m.offset + m.drift_per_s * self.t

    def displace(self, s_m: float) -> None:
        """Push a free payload to stroke ``s_m`` and hold it there at rest, as if pushed fast:
        the chambers sealed meanwhile (Eq. 1, :func:`hal.physics.sealed_pressure`). For a
        free-oscillation test: let go and it rings at the strut's natural frequency. Not real-time."""
        if self.strut is None:
            raise ValueError("displace() needs a free payload (strut)")
        ds = s_m - self.s_m
        for i, ch in enumerate(self.chambers):
            geo = ch.geometry
            self.p[i] = self.p[i] * (geo.volume(self.s_m) / geo.volume(s_m)) ** self.gas.n
        self.x_m, self.xd_m_s = self.x_m + ds, self.wd_m_s
        self.s_m, self.v_m_s = s_m, 0.0


def _card_index(physical: str) -> int:
    """'Dev1/ai3' or 'ai3' -> 3."""
    name = physical.rsplit("/", 1)[-1]
    digits = name.lstrip("abcdefghijklmnopqrstuvwxyz")
    if not digits.isdigit():
        raise ValueError(f"cannot tell the card channel of {physical!r} (expected e.g. 'Dev1/ai0')")
    return int(digits)


class CardPlant:
    """A ``SimRig`` behind a simulated card's channels (``hal.simcard.AnalogPlant``).

    The channel map (``hal.interface.IoConfig``) says which AI input carries which chamber's
    pressure sensor (volts through its scaling) and which the other sensors (stroke rate,
    payload velocity or acceleration, base acceleration, stroke), and which AO output drives
    which valve. Sensor noise (``noise_pa`` for the pressures, ``sensor_noise`` by role, 1
    sigma, seeded) is added here; the card quantises. ``faults`` (``hal.faults.Fault`` with a
    ``sensor``) act on the strut's other sensors as on a card: a dropout reads the input's
    rail (a broken wire), a stuck sensor its frozen volts, a spike or drift its offset.
    """

    def __init__(self, rig: SimRig, io, *, noise_pa: float = 0.0, seed: int = 1,
                 sensor_noise: dict[str, float] | None = None, faults=()) -> None:
        import random

        self.rig = rig
        self._ai: dict[int, tuple[str, object, float, random.Random]] = {}
        names = [c.name for c in rig.chambers]
        # Each input's noise from a stream of its own (seeded by the seed and its name, as the
        # sim's: a sensor added leaves the others' draws as they were).
        for ch in io.pressures:
            self._ai[_card_index(ch.physical)] = ("p", (names.index(ch.chamber), ch.scaling), noise_pa,
                                                  random.Random(f"{seed}:pressure:{ch.chamber}"))
        for role, ch in io.sensors():
            self._ai[_card_index(ch.physical)] = (role, ch, (sensor_noise or {}).get(role, 0.0),
                                                  random.Random(f"{seed}:{role}"))
        self._ao = {_card_index(v.physical): names.index(v.chamber) for v in io.valves}
        self._faults = tuple(f for f in faults if f.sensor is not None)
        self._frozen = [math.nan] * len(self._faults)
        self._fired: set[int] = set()           # one-sample spikes already given

    def advance(self, dt_s: float) -> None:
        self.rig.advance(dt_s)

    def ai_volts(self, channel: int) -> float:
        role = self._ai.get(channel)
        if role is None:
            return 0.0
        kind, what, noise, rng = role
        if kind == "p":
            i, scaling = what
            return scaling.to_volts(self.rig.p[i] + (rng.gauss(0.0, noise) if noise else 0.0))
        v = what.to_volts(self.rig.sensor_value(kind) + (rng.gauss(0.0, noise) if noise else 0.0))
        t = self.rig.t
        for k, f in enumerate(self._faults):
            if f.sensor != kind:
                continue
            if not f.active(t):
                self._frozen[k] = math.nan
            elif f.kind == "sensor_dropout":
                v = math.inf                       # the card reads its rail
            elif f.kind == "sensor_stuck":
                if self._frozen[k] != self._frozen[k]:
                    self._frozen[k] = v
                v = self._frozen[k]
            elif f.kind == "sensor_spike":
                if f.duration_s is None:        # one sample, as hal.faults says
                    if k in self._fired:
                        continue
                    self._fired.add(k)
                v += f.param / what.gain_per_v
            elif f.kind == "sensor_drift":
                v += f.param * (t - f.at_s) / what.gain_per_v
        return v

    def set_ao(self, channel: int, volts: float) -> None:
        i = self._ao.get(channel)
        if i is not None:
            self.rig.u_cmd[i] = volts

"""Safety: the checks of every tick, the latched fault, and the run's state machine.

States (LinuxCNC estop_latch style: default to safe, latch, re-arm only by a new start)::

    starting --first good ticks--> running --fault or end--> venting --> vented
                                      |                 /            \\-> fault  (vent not confirmed)
                                      v                /
                                  degraded ----------'

``degraded``: the cascade's outer loop lost its payload sensor (NaN, at its range's end, or
stuck while the stroke moves), or the loop missed more of its ticks than the outer loop
stands (:meth:`Safety.note_missed`). The run goes on with the passive strut; like a fault,
the degradation latches with its first cause. On a platform under ``platform.on_strut_fault:
hold`` a strut's own fault (its LVDT or geophone NaN or at a rail, its stroke at its end stop,
its valve stuck: a chamber of it off its setpoint with the valve saturated, the tracking
check) degrades the run too, that strut named (:meth:`Safety.hold_strut`, :attr:`held`): the
loop then holds the strut's valves and the outer loop goes on without it. One strut may
fail: a second strut's fault vents, as every fault does under ``vent``. The held strut's
chambers keep their pressure checks (a pressure past its limits vents the platform).

A fault is latched: once tripped, ``fault`` keeps its first kind and cause until a new
``Safety`` is made for a new run. Every transition is kept with its time and cause.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Sequence

from hal.interface import SENSOR_ROLES, IoConfig, Sample
from rtctl.runtime.timing import MissedShare

__all__ = ["SafetyLimits", "StrutLimits", "Safety", "Transition", "FaultRecord"]


@dataclass(frozen=True)
class SafetyLimits:
    """Thresholds of the per-tick checks, SI."""

    max_pa: float
    min_pa: float
    max_rate_pa_per_s: float
    stuck_time_s: float
    stuck_valve_move_v: float
    overrun_consecutive: int
    overrun_window_ticks: int
    overrun_window_max: int
    tracking_error_pa: float = float("inf")
    tracking_time_s: float = 3.0
    good_ticks_to_run: int = 3
    max_stroke_m: float | None = None          # |stroke| beyond this trips 'stroke' (needs the LVDT)
    payload_sensor: str | None = None          # the outer loop's sensor role, watched while it runs
    payload_stuck_time_s: float = 0.5
    payload_stuck_stroke_m: float = 5e-5
    # The share of ticks missed over the last missed_window_ticks (loop.max_missed_share; 0:
    # no such rule): with the outer loop running, past the first bound of missed_share_isolation
    # the run degrades to the passive strut, past the second it vents; without, past
    # missed_share_pressure it vents. A bound of 1 is never passed.
    missed_window_ticks: int = 0
    missed_share_isolation: tuple[float, float] = (1.0, 1.0)    # (degrade, vent), shares 0..1
    missed_share_pressure: float = 1.0                          # vent, share 0..1


@dataclass(frozen=True)
class StrutLimits:
    """A platform's per-strut checks: each strut's name and the stroke (m) beyond which it is
    at its end stop (``platform.struts.<strut>.stroke_limit_mm``), in the struts' order."""

    struts: tuple[str, ...]
    stroke_limit_m: tuple[float, ...]
    #: each strut's (lower, upper) chamber indices, in the controller's order
    chambers: tuple[tuple[int, int], ...] = ()
    #: ``platform.on_strut_fault``: 'hold' (the first strut's fault degrades, holding it) or 'vent'
    on_fault: str = "vent"


@dataclass(frozen=True)
class Transition:
    t_s: float
    from_state: str
    to_state: str
    cause: str


@dataclass(frozen=True)
class FaultRecord:
    t_s: float
    tick: int
    kind: str
    cause: str


@dataclass
class _Chamber:
    last_pa: float = math.nan
    changed_t: float = 0.0
    u_lo: float = math.inf
    u_hi: float = -math.inf
    off_since: float = math.nan   # tracking: since when off the setpoint with the valve saturated


def _inside(ch) -> tuple[float, float]:
    """A sensor's valid readings (SI): its range, 2 LSB in from each rail (a 12-bit card's top
    code is full scale less one LSB: a sensor at its rail reads there, so 'at the range's
    end' allows 2 LSB, as the pressures' rate check does)."""
    lo, hi = sorted((ch.to_si(ch.min_v), ch.to_si(ch.max_v)))
    slack = 2.0 * abs(ch.gain_per_v) * (ch.max_v - ch.min_v) / 4096.0
    return lo + slack, hi - slack


class Safety:
    """Per-tick checks of one run. ``check_*`` methods are real-time safe until they trip."""

    def __init__(self, io: IoConfig, limits: SafetyLimits,
                 command_limits: Sequence[tuple[float, float]] | None = None, struts: StrutLimits | None = None) -> None:
        self.io, self.lim = io, limits
        self.names = list(io.chambers)
        self.state = "starting"
        self.fault: FaultRecord | None = None
        self.degraded: FaultRecord | None = None   # the outer loop's lost sensor (the run goes on)
        self.fault_strut: str | None = None        # a platform: the strut whose sensor or stroke tripped
        self.transitions: list[Transition] = []
        self._ch = [_Chamber() for _ in self.names]
        self._good = 0
        self._t_prev = math.nan
        self._overruns_in_row = 0
        self._overrun_ticks: list[int] = []
        # The checks' bounds, read-only after this (rtctl.sweep's lockstep engine applies them
        # to many points at once): each pressure sensor's range (Pa abs) and its rate check's
        # slack, each valve's range and command limits (V), the LVDT's range (m) or None.
        self.ranges_pa = [(p.scaling.to_pa(p.scaling.min_v), p.scaling.to_pa(p.scaling.max_v))
                        for p in io.pressures]
        self.valve_ranges_v = [(v.min_v, v.max_v) for v in io.valves]
        self._period = 1.0 / io.rate_hz
        self.slack_pa = [4.0 * (hi - lo) / 4096.0 for lo, hi in self.ranges_pa]   # 4 LSB of a 12-bit card
        self.command_limits_v = list(command_limits) if command_limits else list(self.valve_ranges_v)
        st = io.stroke
        self.stroke_range_m = tuple(sorted((st.to_si(st.min_v), st.to_si(st.max_v)))) if st is not None else None
        ps = getattr(io, limits.payload_sensor) if limits.payload_sensor else None
        self._payload = None        # the outer loop's sensor: its Sample attribute, role, range (SI)
        if ps is not None:
            self._payload = SENSOR_ROLES[limits.payload_sensor][0]
            self._payload_role = limits.payload_sensor
            self._payload_lo, self._payload_hi = _inside(ps)
        self._payload_last = math.nan
        self._payload_since = 0.0
        self._stroke_armed = False
        self._stroke_lo = self._stroke_hi = math.nan
        self.missed_window = MissedShare(limits.missed_window_ticks) if limits.missed_window_ticks > 0 else None
        # A platform's struts (io.platform): each LVDT's and geophone's range (SI, 2 LSB in from its
        # rails, as the payload sensor's) and each strut's end stops; armed once inside them
        pio = io.platform
        self.struts = struts if pio is not None else None
        if self.struts is not None:
            self._lvdt_range = [_inside(ch) for ch in pio.lvdt]
            self._geophone_range = [_inside(ch) for ch in pio.geophone]
            self._strut_armed = [False] * len(pio.struts)
        #: the struts held for their own fault (``on_fault: hold``): each {strut, index, t_s, tick,
        #: kind, cause}, in order; the loop applies each (:meth:`rtctl.runtime.loop.Loop`)
        self.held: list[dict] = []
        n_st = len(self.struts.struts) if self.struts is not None else 0
        self._held = [False] * n_st
        self._strut_of = {c: i for i, pair in enumerate(self.struts.chambers) for c in pair} \
            if self.struts is not None else {}
        self._held_ch = [False] * len(self.names)   # the held struts' chambers: no tracking check

    # ------------------------------------------------------------------ state machine
    def _go(self, t: float, to: str, cause: str) -> None:
        self.transitions.append(Transition(t, self.state, to, cause))
        self.state = to

    def trip(self, t: float, tick: int, kind: str, cause: str) -> None:
        """Latch a fault (the first one wins) and go to venting. Not real-time safe (allocates)."""
        if self.fault is None:
            self.fault = FaultRecord(t, tick, kind, cause)
        if self.state in ("starting", "running", "degraded"):
            self._go(t, "venting", f"fault: {kind}: {cause}")

    def end(self, t: float, cause: str) -> None:
        """Normal end (completed, or a signal): go to venting."""
        if self.state in ("starting", "running", "degraded"):
            self._go(t, "venting", cause)

    def degrade(self, t: float, tick: int, kind: str, cause: str) -> None:
        """The outer loop lost its sensor, or the loop missed too many ticks for it: latch it
        and go to ``degraded`` (the run goes on). Not real-time safe (allocates; called once)."""
        if self.degraded is None:
            self.degraded = FaultRecord(t, tick, kind, cause)
        if self.state in ("starting", "running"):
            self._go(t, "degraded", f"{kind}: {cause}")

    def vent_done(self, t: float, confirmed: bool, cause: str) -> None:
        """The vent finished: ``vented`` when the pressures were seen low, else ``fault``."""
        if self.state == "venting":
            self._go(t, "vented" if confirmed else "fault", cause)

    @property
    def ok(self) -> bool:
        return self.fault is None and self.state in ("starting", "running", "degraded")

    # ------------------------------------------------------------------ checks
    def check_sample(self, tick: int, s: Sample, applied_v: Sequence[float]) -> bool:
        """Check one scan against the limits; False (and tripped) on the first violation."""
        lim, t = self.lim, s.t_s
        dt = t - self._t_prev
        for i, p in enumerate(s.pressures_pa):
            name = self.names[i]
            if p != p or p in (math.inf, -math.inf):
                self.trip(t, tick, "sensor_invalid", f"{name}: pressure reading is {p}")
                return False
            lo, hi = self.ranges_pa[i]
            if p <= lo or p >= hi:
                self.trip(t, tick, "sensor_range", f"{name}: reading {p:.0f} Pa abs is at the sensor's range "
                                                    f"limit ({lo:.0f} .. {hi:.0f} Pa abs)")
                return False
            if p > lim.max_pa:
                self.trip(t, tick, "over_pressure", f"{name}: {p:.0f} Pa abs > max {lim.max_pa:.0f} Pa abs")
                return False
            if p < lim.min_pa:
                self.trip(t, tick, "under_pressure", f"{name}: {p:.0f} Pa abs < min {lim.min_pa:.0f} Pa abs")
                return False
            c = self._ch[i]
            # A late scan followed by an on-time one can come a fraction of a period apart:
            # judge the change over at least one period, and allow for the sensor's noise and
            # a few steps of its 12-bit quantisation.
            if (dt > 0 and c.last_pa == c.last_pa
                    and abs(p - c.last_pa) > lim.max_rate_pa_per_s * max(dt, self._period) + self.slack_pa[i]):
                self.trip(t, tick, "sensor_rate", f"{name}: changed {p - c.last_pa:+.0f} Pa in {dt * 1e3:.1f} ms "
                                                   f"(physical max {lim.max_rate_pa_per_s:.3g} Pa/s)")
                return False
            u = applied_v[i]
            if p != c.last_pa:
                c.last_pa, c.changed_t, c.u_lo, c.u_hi = p, t, u, u
            else:
                c.u_lo = u if u < c.u_lo else c.u_lo
                c.u_hi = u if u > c.u_hi else c.u_hi
                if t - c.changed_t >= lim.stuck_time_s and c.u_hi - c.u_lo >= lim.stuck_valve_move_v:
                    self.trip(t, tick, "sensor_stuck",
                              f"{name}: reading unchanged at {p:.0f} Pa abs for {t - c.changed_t:.2f} s while "
                              f"the valve moved {c.u_hi - c.u_lo:.2f} V")
                    return False
        if self.stroke_range_m is not None and not self.check_stroke(tick, t, s.stroke_m):
            return False
        if self.struts is not None and not self.check_struts(tick, t, s):
            return False
        if self._payload is not None and self.degraded is None:
            x = getattr(s, self._payload)
            if x != self._payload_last and self._payload_lo < x < self._payload_hi:   # a new, valid reading
                self._payload_last, self._payload_since = x, t
                self._stroke_lo = self._stroke_hi = s.stroke_m
            else:                                                   # NaN, at its rail, or unchanged
                self._check_payload_sensor(tick, t, x, s.stroke_m)
        self._t_prev = t
        if self.state == "starting":
            self._good += 1
            if self._good >= lim.good_ticks_to_run:
                self._go(t, "running", f"{self._good} good ticks")
        return True

    def check_stroke(self, tick: int, t: float, x: float) -> bool:
        """The LVDT: a number, inside its range, and the stroke inside ``max_stroke_m``.

        The stroke limit arms once the stroke has been inside it: a rig starts with its
        payload on an end stop (chambers vented) and the run must lift it first."""
        lo, hi = self.stroke_range_m
        if x != x or x in (math.inf, -math.inf):
            self.trip(t, tick, "sensor_invalid", f"stroke: reading is {x}")
            return False
        if x <= lo or x >= hi:
            self.trip(t, tick, "sensor_range", f"stroke: reading {x * 1e3:.2f} mm is at the sensor's range limit "
                                               f"({lo * 1e3:.2f} .. {hi * 1e3:.2f} mm)")
            return False
        m = self.lim.max_stroke_m
        if m is not None:
            if abs(x) <= m:
                self._stroke_armed = True     # a payload lifted off its end stop at the start arms it here
            elif self._stroke_armed:
                self.trip(t, tick, "stroke", f"stroke {x * 1e3:+.2f} mm beyond the limit of +/- {m * 1e3:.2f} mm")
                return False
        return True

    def check_struts(self, tick: int, t: float, s) -> bool:
        """A platform's struts (a :class:`hal.interface.PlatformSample`): each LVDT and geophone
        a number inside its range, each stroke inside its end stops once it has been (a
        platform may start with a strut on a stop). On the first that is not, the strut's
        fault (:meth:`strut_fault`): held (True, the run goes on degraded; a held strut's
        sensors and stroke are no longer checked) or tripped (False, the strut named).
        Real-time safe until it holds or trips."""
        names, limit, held = self.struts.struts, self.struts.stroke_limit_m, self._held
        stroke, geo = s.strut_stroke_m, s.strut_velocity_m_s
        for i, name in enumerate(names):
            if held[i]:
                continue
            x = stroke[i]
            bad = (self._strut_sensor(name, "LVDT", x, self._lvdt_range[i], "mm")
                   or self._strut_sensor(name, "geophone", geo[i], self._geophone_range[i], "mm/s"))
            if bad is None:
                if abs(x) < limit[i]:
                    self._strut_armed[i] = True
                    continue
                if not self._strut_armed[i]:
                    continue
                bad = ("stroke", f"strut {name}: stroke {x * 1e3:+.2f} mm at its end stop "
                                 f"(+/- {limit[i] * 1e3:.2f} mm)")
            if not self.strut_fault(i, t, tick, *bad):
                return False
        return True

    @staticmethod
    def _strut_sensor(strut: str, what: str, x: float, valid: tuple, unit: str) -> tuple[str, str] | None:
        """One strut sensor's reading ``x`` (SI): None for a number inside ``valid``, else the
        fault's (kind, cause) (shown in m/1000 as ``unit``). Real-time safe while None."""
        lo, hi = valid
        if x != x or x in (math.inf, -math.inf):
            return "sensor_invalid", f"strut {strut}: {what} reading is {x}"
        if x <= lo or x >= hi:
            return "sensor_range", (f"strut {strut}: {what} reading {x * 1e3:.2f} {unit} is at the sensor's range "
                                    f"limit ({lo * 1e3:.2f} .. {hi * 1e3:.2f} {unit})")
        return None

    def strut_fault(self, i: int, t: float, tick: int, kind: str, cause: str) -> bool:
        """Strut i's own fault: under ``on_fault: hold`` the first strut is held
        (:meth:`hold_strut`, True: the run goes on); a second, or any under ``vent``, trips
        (False), the strut named. Not real-time safe (allocates; once)."""
        name = self.struts.struts[i]
        if self.struts.on_fault == "hold" and self.fault is None:
            if not self.held:
                self.hold_strut(i, t, tick, kind, cause)
                return True
            first = self.held[0]
            cause = (f"{cause}; a second strut's fault (strut {first['strut']} held since {first['t_s']:.3f} s): "
                     f"platform.on_strut_fault: hold takes one strut out, not two")
        if self.fault is None:
            self.fault_strut = name
        self.trip(t, tick, kind, cause)
        return False

    def hold_strut(self, i: int, t: float, tick: int, kind: str, cause: str) -> None:
        """Latch strut i as held (:attr:`held`) and go to ``degraded`` with it named: its
        sensors and its chambers' tracking no longer checked, its chambers' pressures still.
        Not real-time safe (allocates; once)."""
        name = self.struts.struts[i]
        self._held[i] = True
        for c in self.struts.chambers[i] if i < len(self.struts.chambers) else ():
            self._held_ch[c] = True
        self.held.append({"strut": name, "index": i, "t_s": t, "tick": tick, "kind": kind, "cause": cause})
        if self.state in ("starting", "running"):
            self._go(t, "degraded", f"strut {name} held: {kind}: {cause}")

    def _check_payload_sensor(self, tick: int, t: float, x: float, stroke: float) -> None:
        """The outer loop's sensor: NaN, at its range's end, or stuck while the stroke moves
        degrade the run (:meth:`degrade`). Real-time safe until it degrades."""
        role, lo, hi = self._payload_role, self._payload_lo, self._payload_hi
        if x != x or x in (math.inf, -math.inf):
            self.degrade(t, tick, "payload_sensor", f"{role}: reading is {x}")
            return
        if x <= lo or x >= hi:
            self.degrade(t, tick, "payload_sensor", f"{role}: reading {x:.4g} at the sensor's range limit "
                                                    f"({lo:.4g} .. {hi:.4g})")
            return
        if x != self._payload_last:
            self._payload_last, self._payload_since = x, t
            self._stroke_lo = self._stroke_hi = stroke
            return
        if stroke == stroke:
            self._stroke_lo = stroke if not stroke >= self._stroke_lo else self._stroke_lo
            self._stroke_hi = stroke if not stroke <= self._stroke_hi else self._stroke_hi
        moved = self._stroke_hi - self._stroke_lo
        if t - self._payload_since >= self.lim.payload_stuck_time_s and moved >= self.lim.payload_stuck_stroke_m:
            self.degrade(t, tick, "payload_sensor", f"{role}: reading unchanged at {x:.4g} for "
                                                    f"{t - self._payload_since:.2f} s while the stroke moved "
                                                    f"{moved * 1e3:.2f} mm")

    def check_commands(self, tick: int, t: float, commands_v: Sequence[float]) -> bool:
        """Every command finite and inside its valve's range; False (and tripped) otherwise."""
        for i, u in enumerate(commands_v):
            lo, hi = self.valve_ranges_v[i]
            if not lo <= u <= hi:  # also catches NaN
                self.trip(t, tick, "command_range", f"{self.names[i]}: command {u} V outside [{lo:g}, {hi:g}] V")
                return False
        return True

    def check_tracking(self, tick: int, t: float, setpoints_pa: Sequence[float], pressures_pa: Sequence[float],
                       commands_v: Sequence[float]) -> bool:
        """Off the setpoint by more than the limit, with the valve saturated, for too long.

        What no sensor check sees: a lost supply, a valve stuck away from its command, a
        drifting sensor the controller follows. False (and tripped) on the first chamber
        that has been so for ``tracking_time_s``. Real-time safe until it trips.
        """
        lim, held = self.lim, self._held_ch
        for i, c in enumerate(self._ch):
            if held[i]:                 # a held strut's chamber: nothing tracked
                continue
            lo, hi = self.command_limits_v[i]
            u, err = commands_v[i], setpoints_pa[i] - pressures_pa[i]
            saturated = (u >= hi and err > 0) or (u <= lo and err < 0)
            if saturated and abs(err) > lim.tracking_error_pa:
                if c.off_since != c.off_since:
                    c.off_since = t
                elif t - c.off_since >= lim.tracking_time_s:
                    cause = (f"{self.names[i]}: {err:+.0f} Pa off the setpoint for {t - c.off_since:.2f} s with the "
                             f"valve saturated at {u:g} V")
                    k = self._strut_of.get(i)
                    if k is None or self.struts.on_fault != "hold":
                        self.trip(t, tick, "tracking", cause)
                        return False
                    if not self.strut_fault(k, t, tick, "tracking", f"strut {self.struts.struts[k]}: {cause}"):
                        return False
            else:
                c.off_since = math.nan
        return True

    def note_overrun(self, tick: int, t: float, missed: int) -> bool:
        """Count an overrun (``missed`` ticks lost); False (and tripped) past the limits."""
        lim = self.lim
        self._overruns_in_row += 1
        ticks = self._overrun_ticks
        ticks.append(tick)
        while ticks and ticks[0] <= tick - lim.overrun_window_ticks:
            ticks.pop(0)
        if self._overruns_in_row >= lim.overrun_consecutive:
            self.trip(t, tick, "overrun", f"{self._overruns_in_row} consecutive overruns")
            return False
        if len(ticks) > lim.overrun_window_max:
            self.trip(t, tick, "overrun", f"{len(ticks)} overruns within {lim.overrun_window_ticks} ticks")
            return False
        return True

    def note_missed(self, tick: int, t: float, missed: int, isolating: bool) -> bool:
        """The ``missed`` ticks before ``tick`` into the missed-share window; False (and
        tripped 'missed_ticks') past its vent bound. ``isolating``: the outer loop runs (active,
        or dropped from active), so its bounds hold, and past the first the run degrades (the
        loop then ramps the outer loop to the passive strut, :meth:`StrutIsolation.drop`).
        Real-time safe until it degrades or trips."""
        w = self.missed_window
        if w is None:
            return True
        share = w.add(tick, missed)
        lim = self.lim
        degrade, vent = lim.missed_share_isolation if isolating else (1.0, lim.missed_share_pressure)
        if share > vent:
            mode = "active_isolation" if isolating else "pressure_only"
            self.trip(t, tick, "missed_ticks", f"{w.missed} of the last {w.window} ticks missed (share {share:.3f} > "
                                               f"loop.max_missed_share.{mode}.vent {vent:g})")
            return False
        if share > degrade and self.degraded is None:
            self.degrade(t, tick, "missed_ticks", f"{w.missed} of the last {w.window} ticks missed (share {share:.3f} "
                                                  f"> loop.max_missed_share.active_isolation.degrade {degrade:g}): "
                                                  "the outer loop ramps to the passive strut")
        return True

    def note_on_time(self) -> None:
        """A tick that met its deadline: resets the consecutive-overrun count. Real-time safe."""
        self._overruns_in_row = 0

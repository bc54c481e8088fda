"""The controller: the paper's inner loop for every chamber, one tick at a time.

Every loop tick: velocity feed-forward (Sec. 5.4) on the measured piston velocity. Every
MPC period (N loop ticks): one MPC step per chamber (Eqs. 37-40), its setpoint preview
taken from the experiment's profile. The steps are scheduled by time, not by the tick's
number alone: each chamber's step m is due at tick m N + its phase, and runs at the first
tick at or after that (a late scan, a block, a missed tick make it late, never lost); for
each period that passed without a step, the chamber's internal model moves on with the
command the valve held (:meth:`GainLaw.advance`). With ``stagger``, the chambers' phases
spread over the period, so that no tick carries every chamber's step. In the cascade, the
outer loop (:mod:`rtctl.control.isolation`) gives the setpoints instead, every tick, and a force
feed-forward; the MPC then holds the present setpoint over its horizon (no preview). The
controller never touches hardware (ros2_control): it maps a Sample to valve commands.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Sequence

import numpy as np

from hal.interface import Sample
from rtctl.control.gainlaw import GainLaw
from rtctl.control.isolation import StrutIsolation
from rtctl.control.linearize import ChamberModel
from rtctl.control.mpc import MpcDesign
from rtctl.control.profile import Profile
from rtctl.control.qplaw import QpLaw, QpSettings, fallback_cause

__all__ = ["ChamberPlan", "Controller", "OpenLoop", "velocity_feedforward"]


@dataclass(frozen=True)
class ChamberPlan:
    """One chamber ready to control: its linear model, MPC design and limits (SI)."""

    name: str
    model: ChamberModel
    A: np.ndarray  # continuous-time model, input V about u0, output Pa about work point
    B: np.ndarray
    C: np.ndarray
    design: MpcDesign


def velocity_feedforward(gain_v_per_m_s: float, v_m_s: float) -> float:
    """Sec. 5.4: du_ff = (T/K) n p0 (dV/dt)/V = gain * v, cancelling the volume-change term.

    ``gain`` (V per m/s, signed per chamber) comes from ``rtctl.control.linearize``; a non-finite
    velocity (sensor not wired or dropped out) gives no feed-forward. Real-time safe.
    """
    return gain_v_per_m_s * v_m_s if v_m_s == v_m_s and abs(v_m_s) != math.inf else 0.0


class Controller:
    """All chambers' control laws; :meth:`compute` is the tick's 'compute' step.

    Parameters
    ----------
    plans : ChamberPlan per chamber, in the backend's channel order
    profiles : Profile per chamber (setpoints, Pa abs, over experiment time)
    limits_v : (min, max) valve command limits per chamber, V
    ticks_per_mpc : loop ticks per MPC period (N)
    loop_period_s : loop period, s
    H : model error correction gain (Eq. 38)
    du_max : optional move-rate limit per MPC step, V
    velocity_compensation : add the Sec. 5.4 feed-forward
    outer : the cascade's outer loop, which then gives the setpoints (``profiles`` unused)
    stagger : spread the chambers' MPC steps over the N ticks of the period (chamber i's
        phase ``i N // n`` ticks); each keeps its exact period
    qp : with :class:`QpSettings`, every chamber's law is the constrained :class:`QpLaw`
        (``mpc.solver: qp``), else the paper's :class:`GainLaw`
    qp_timers : (solve, step) histograms (``add(us)``) for the QP's solve and step times
    """

    #: fallbacks kept with their tick and cause (all are counted); beyond, only counted
    QP_FALLBACKS_KEPT = 1000

    def __init__(self, plans: Sequence[ChamberPlan], profiles: Sequence[Profile | None],
                 limits_v: Sequence[tuple[float, float]], *, ticks_per_mpc: int, loop_period_s: float,
                 H: float, du_max: float | None, velocity_compensation: bool,
                 preview_steps: int | None = None, outer: StrutIsolation | None = None,
                 stagger: bool = False, qp: QpSettings | None = None, qp_timers=(None, None)) -> None:
        self.names = [p.name for p in plans]
        self.profiles = list(profiles)
        self.outer = outer
        self.N = int(ticks_per_mpc)
        self.dt = float(loop_period_s)
        self.Ts = self.N * self.dt
        self.limits = [tuple(map(float, lim)) for lim in limits_v]
        if qp is None:
            self.laws = [GainLaw(p.design, u0=p.model.u0_v, y0=p.model.work_point_pa, u_min=lo, u_max=hi,
                                 H=H, du_max=du_max) for p, (lo, hi) in zip(plans, self.limits)]
        else:
            self.laws = [QpLaw(p.design, u0=p.model.u0_v, y0=p.model.work_point_pa, u_min=lo, u_max=hi,
                               H=H, du_max=du_max, qp=qp, solve_timer=qp_timers[0], step_timer=qp_timers[1])
                         for p, (lo, hi) in zip(plans, self.limits)]
        self.solver = "gain" if qp is None else "qp"
        self.qp_timers = qp_timers
        #: the QP's fallbacks to the gain law, the first QP_FALLBACKS_KEPT of them (all are
        #: counted by the laws): tick, chamber index and DAQP exit flag, preallocated; entry j
        #: is valid once qp_fallbacks_n > j (the main thread logs them as they come)
        kept = self.QP_FALLBACKS_KEPT                # (also with the gain law: rtctl set mpc.solver=qp)
        self.qp_fallback_tick, self.qp_fallback_chamber, self.qp_fallback_flag = [0] * kept, [0] * kept, [0] * kept
        self.qp_fallbacks_n = 0
        self.horizons = [law.new_horizon() for law in self.laws]
        #: the constrained laws a swap may replace (rtctl set mpc.*), kept before it (off the
        #: loop: :meth:`keep_qp_counts`) so that their counts stay the run's
        self.retired: list[QpLaw] = []
        self.Hp = plans[0].design.Hp if plans else 0
        #: MPC steps of setpoint lookahead, 0..Hp (Eq. 37 sees r up to k+P, held beyond).
        self.P = self.Hp if preview_steps is None else max(0, min(int(preview_steps), self.Hp))
        #: per chamber its preview (a new design swapped in at that chamber's step may change it)
        self.Ps = [self.P] * len(plans)
        self.vel_gain = [p.model.velocity_gain_v_per_m_s if velocity_compensation else 0.0 for p in plans]
        n = len(plans)
        # Outputs of the last tick, preallocated (read by the recorder and the status server).
        self.setpoint_pa = [0.0] * n
        self.u_mpc = [0.0] * n
        self.u_ff = [0.0] * n
        self.commands_v = [0.0] * n
        #: per chamber the command it is held at (NaN: not held; :meth:`hold`)
        self.held_v = [math.nan] * n
        #: each chamber's phase in ticks: its step m is due at tick m N + phase
        self.phase = [(i * self.N) // n if stagger and n else 0 for i in range(n)]
        self._next = list(self.phase)            # the tick of each chamber's next due step
        self._m = [0] * n                        # the index of that step
        self.mpc_steps = 0                       # steps run (chambers summed)
        self.mpc_steps_late = 0                  # of those, run after their due tick
        self.mpc_periods_skipped = 0             # periods that passed with no step (the model advanced)
        self._rebuild = [False] * n              # a held setpoint moved: the next step's preview anew
        self.last_tick = -1                      # the last tick computed
        #: a change of settings (``rtctl set``) to apply at the start of the next tick: an
        #: object with ``apply(controller, tick)``, built whole by another thread beforehand
        #: (``rtctl.tuning``); the loop thread takes it, applies it, and clears this
        self.pending = None
        self._vel_ramp: list | None = None       # [from, to, t, duration]: velocity compensation switched
        #: a new design (``rtctl set mpc.*``): per chamber (law, horizon, preview steps) to swap
        #: in at that chamber's next MPC step, or None once swapped; ``swapped_tick`` its ticks
        self.swap: list | None = None
        self.swapped_tick: list = [None] * len(plans)

    def ramp_velocity_gain(self, to: Sequence[float], ramp_s: float) -> None:
        """Velocity compensation's gains to ``to`` (per chamber, V per m/s), linearly over
        ``ramp_s`` from those in force, so that switching it on or off puts no step into the
        commands. Real-time safe (the loop thread, from a pending change)."""
        if ramp_s <= 0.0:
            self.vel_gain[:] = to
            self._vel_ramp = None
        else:
            self._vel_ramp = [list(self.vel_gain), list(to), 0.0, float(ramp_s)]

    def _step_vel_ramp(self, dt: float) -> None:
        r = self._vel_ramp
        r[2] += dt
        w = min(r[2] / r[3], 1.0)
        for i, (a, b) in enumerate(zip(r[0], r[1])):
            self.vel_gain[i] = a + w * (b - a)
        if w >= 1.0:
            self._vel_ramp = None

    def mpc_steps_due(self, tick: int | None = None) -> int:
        """MPC steps due up to and including ``tick`` (default: the last tick computed),
        chambers summed: one per chamber per MPC period. Not real-time."""
        tick = self.last_tick if tick is None else tick
        return sum((tick - ph) // self.N + 1 for ph in self.phase if tick >= ph)

    def mpc_counts(self) -> dict:
        """``mpc_steps`` (run), ``mpc_steps_due`` (due by the last tick computed),
        ``mpc_steps_late`` (run after their due tick) and ``mpc_periods_skipped`` (due steps
        that a later one replaced: the loop missed a whole period; the model advanced over
        it), chambers summed, for the summary and the status. ``mpc_steps +
        mpc_periods_skipped == mpc_steps_due``. Not real-time."""
        return {"mpc_steps": self.mpc_steps, "mpc_steps_due": self.mpc_steps_due(),
                "mpc_steps_late": self.mpc_steps_late, "mpc_periods_skipped": self.mpc_periods_skipped}

    def qp_counts(self, timings: bool = True) -> dict | None:
        """The constrained law's figures for the summary and the status (None with the gain
        law): steps solved, fallbacks to the gain law (and by cause), steps with a limit
        active, the largest slack of the output band (Pa), the most iterations of a step,
        how DAQP is called (``direct`` or ``binding``, :mod:`rtctl.control.daqpcall`), and (``timings``) the solve / step time histograms' summaries (us; these scan the
        histograms, so the status server leaves them out). Not real-time."""
        laws = list({id(law): law for law in (*self.laws, *self.retired) if isinstance(law, QpLaw)}.values())
        if not laws:
            return None
        causes: dict[str, int] = {}
        for law in laws:
            for flag, count in list(law.fallbacks_by_flag.items()):
                key = fallback_cause(flag)
                causes[key] = causes.get(key, 0) + count
        solve, step = self.qp_timers
        return {"steps": sum(law.steps for law in laws), "fallbacks": sum(law.fallbacks for law in laws),
                "fallback_causes": causes, "constrained_steps": sum(law.constrained for law in laws),
                "max_slack_pa": max((law.max_slack_pa for law in laws), default=0.0),
                "max_iterations": max((law.max_iterations_used for law in laws), default=0),
                "daqp_calls": ",".join(sorted({law.daqp_calls for law in laws})),
                "solve_us": solve.summary() if solve is not None and timings else None,
                "step_us": step.summary() if step is not None and timings else None}

    def start(self, sample: Sample, applied_v: Sequence[float]) -> None:
        """Initialise every law at rest at the applied command, and fill Gamma(0). Not real-time."""
        outer = self.outer
        if outer is not None:
            outer.start(sample)
        for i, (law, hz, prof) in enumerate(zip(self.laws, self.horizons, self.profiles)):
            law.reset(applied_v[i], sample.pressures_pa[i])
            if outer is None:
                self._preview(hz, prof, 0, self.phase[i] * self.dt)   # Gamma(0) from the chamber's own phase
                self.setpoint_pa[i] = prof.value(0.0)
            else:
                self.setpoint_pa[i] = outer.setpoint_pa[i]
                hz.hold(self.setpoint_pa[i])
            self.u_mpc[i] = float(applied_v[i])
        self._next = list(self.phase)
        self._m = [0] * len(self.laws)
        self.mpc_steps = self.mpc_steps_late = self.mpc_periods_skipped = 0
        self.last_tick = -1

    def _preview(self, hz, prof: Profile, m: int, t0: float = 0.0, shift: bool = True, P: int | None = None) -> None:
        """Gamma(m) = [r(m+1) .. r(m+P), r(m+P) ...] over Hp MPC steps (Eq. 37), the steps at
        ``t0 + m Ts`` (``t0``: the chamber's phase, s). Real-time safe.

        With the full preview (P = Hp) and the previous step just before (``shift``), this is
        the paper's shift register: one new value per step. Otherwise the window is rebuilt in
        place (P profile values).
        """
        Ts, Hp = self.Ts, hz.Hp
        P = self.P if P is None else P
        if P == Hp and m and shift:
            hz.push(prof.value(t0 + (m + P) * Ts))           # r(k+Hp) shifted in
            return
        v = hz.values
        r = prof.value(t0 + m * Ts)
        for j in range(Hp):
            if j < P:
                r = prof.value(t0 + (m + j + 1) * Ts)
            v[j] = r
        hz.recount()

    def compute(self, tick: int, sample: Sample) -> list[float]:
        """Valve commands for this tick (a list owned by the controller). Real-time safe.

        ``tick`` counts loop periods from the start (the loop's clock, late ticks included):
        a chamber whose next step is due at or before it steps now.
        """
        elapsed = (tick - self.last_tick) * self.dt if self.last_tick >= 0 else self.dt   # since the tick before
        self.last_tick = tick
        change = self.pending
        if change is not None and (not change.at_step or tick >= self._next[0]):   # rtctl set: a group,
            self.pending = None                                   # on this tick (a new design: on a step's)
            change.apply(self, tick)
        if self._vel_ramp is not None:
            self._step_vel_ramp(elapsed)
        t = tick * self.dt
        v = sample.velocity_m_s
        p = sample.pressures_pa
        outer = self.outer
        if outer is not None:
            outer.update(sample, elapsed)                         # the cascade's outer loop first
        nxt = self._next
        for i, law in enumerate(self.laws):
            prof = self.profiles[i]
            sp = self.setpoint_pa[i] = prof.value(t) if outer is None else outer.setpoint_pa[i]
            held = self.held_v[i]
            if held == held:                                      # held: nothing tracked (hold())
                sp = self.setpoint_pa[i] = p[i]
            if tick >= nxt[i]:                                    # this chamber's MPC step is due
                self._mpc_step(i, law, tick, p[i], sp, prof)
            ff = velocity_feedforward(self.vel_gain[i], v)
            if outer is not None:
                ff += outer.ff_v[i]
            lo, hi = self.limits[i]
            u = self.u_mpc[i] + ff if held != held else held
            self.u_ff[i] = ff if held != held else 0.0
            self.commands_v[i] = lo if u < lo else hi if u > hi else u
        return self.commands_v

    def hold(self, i: int, u_v: float | None = None) -> float:
        """Chamber i's valve held at ``u_v`` (default its work-point command u0, the opening
        that balances its bleed at its work point) from now on, latched: a strut taken out
        (``platform.on_strut_fault: hold``). Its MPC steps still run on their schedule (the
        step counts stay whole) on a setpoint that is the measured pressure, and their output
        is not applied; its setpoint is recorded as that pressure. Returns the command held.
        Real-time safe."""
        lo, hi = self.limits[i]
        u = self.laws[i].u0[0] if u_v is None else float(u_v)
        u = lo if u < lo else hi if u > hi else u
        self.held_v[i] = self.commands_v[i] = u
        self.u_ff[i] = 0.0
        return u

    def hold_setpoint(self, i: int, pa: float, tick: int) -> bool:
        """``rtctl set setpoints.<chamber>.held``: chamber i's setpoint is ``pa`` (Pa abs) from
        ``tick`` to the end of the held window it is in; its next MPC step sees it across the
        whole horizon (no preview of a value nobody knew). False outside the held windows.
        Real-time safe."""
        if not self.profiles[i].hold(pa, tick * self.dt):
            return False
        self._rebuild[i] = True
        return True

    def keep_qp_counts(self) -> None:
        """Before a new design is handed to the loop (``rtctl set mpc.*``; not real-time): the
        constrained laws in force are kept in :attr:`retired`, so that their steps and
        fallbacks stay counted once swapped out, and the loop thread's swap grows no list."""
        self.retired.extend(law for law in self.laws if isinstance(law, QpLaw) and law not in self.retired)

    def _swap_in(self, i: int, tick: int) -> GainLaw:
        """Chamber i's new law, built whole off the loop, takes the old one's state (the
        internal model's state, the command applied, the model error) and its place. Real-time
        safe (list copies)."""
        new, hz, P = self.swap[i]
        old = self.laws[i]
        for dst, src in ((new._xm, old._xm), (new._xn, old._xn), (new._up, old._up), (new._u, old._u),
                         (new._e, old._e)):
            dst[:] = src
        self.laws[i], self.horizons[i], self.Ps[i] = new, hz, P
        self.swap[i], self.swapped_tick[i] = None, tick
        if all(x is None for x in self.swap):
            self.swap = None
            self.solver = "qp" if isinstance(new, QpLaw) else "gain"     # a group swaps every chamber's
        return new

    def _mpc_step(self, i: int, law: GainLaw, tick: int, y: float, sp: float, prof) -> None:
        """Chamber i's due MPC step at ``tick``: the latest due one, the model first moved on
        over any period that passed without a step. Real-time safe."""
        N, ph = self.N, self.phase[i]
        m = (tick - ph) // N                                      # the latest step due by now
        skipped = m - self._m[i]
        if skipped:                                               # periods with no step: the valve
            law.advance(skipped)                                  # held its command meanwhile
            self.mpc_periods_skipped += skipped
        swap = self.swap
        if swap is not None and swap[i] is not None:              # rtctl set mpc.*: the new design
            law = self._swap_in(i, tick)                          # from this step on (bumpless)
            skipped = skipped or 1                                # its horizon filled whole below
        hz = self.horizons[i]
        if self.outer is not None:
            hz.hold(sp)                                           # no preview of a feedback setpoint
        elif m:
            self._preview(hz, prof, m, ph * self.dt, shift=not (skipped or self._rebuild[i]), P=self.Ps[i])
            self._rebuild[i] = False
        self.u_mpc[i] = law.step(y, hz)
        if law.last_fallback and self.qp_fallbacks_n < self.QP_FALLBACKS_KEPT:
            j = self.qp_fallbacks_n
            self.qp_fallback_tick[j], self.qp_fallback_chamber[j], self.qp_fallback_flag[j] = tick, i, law.last_exit
            self.qp_fallbacks_n = j + 1                           # last: the entry is complete
        self.mpc_steps += 1
        if tick > m * N + ph:
            self.mpc_steps_late += 1
        self._m[i] = m + 1
        self._next[i] = (m + 1) * N + ph


class OpenLoop:
    """No control: each valve follows its command profile (volts), for identification runs.

    Same face as :class:`Controller` to the loop and the recorder; the setpoints are NaN.
    """

    def __init__(self, names: Sequence[str], profiles: Sequence[Profile], limits_v: Sequence[tuple[float, float]],
                 *, loop_period_s: float) -> None:
        self.names = list(names)
        self.profiles = list(profiles)
        self.limits = [tuple(map(float, lim)) for lim in limits_v]
        self.dt = float(loop_period_s)
        n = len(self.names)
        self.setpoint_pa = [math.nan] * n
        self.u_mpc = [0.0] * n
        self.u_ff = [0.0] * n
        self.commands_v = [0.0] * n
        self.mpc_steps = self.mpc_steps_late = self.mpc_periods_skipped = 0   # no MPC

    def mpc_steps_due(self, tick: int | None = None) -> int:
        """No MPC step is ever due (the same face as :class:`Controller`)."""
        return 0

    solver = None
    qp_fallbacks_n = QP_FALLBACKS_KEPT = 0

    def qp_counts(self, timings: bool = True) -> None:
        """None: the open loop runs no MPC."""
        return None

    def mpc_counts(self) -> dict:
        """All zero: the open loop runs no MPC."""
        return {"mpc_steps": 0, "mpc_steps_due": 0, "mpc_steps_late": 0, "mpc_periods_skipped": 0}

    def start(self, sample: Sample, applied_v: Sequence[float]) -> None:
        """Nothing to initialise. Not real-time."""

    def compute(self, tick: int, sample: Sample) -> list[float]:
        """The profiles' commands at this tick (a list owned by the controller). Real-time safe."""
        t = tick * self.dt
        for i, prof in enumerate(self.profiles):
            lo, hi = self.limits[i]
            u = prof.value(t)
            self.commands_v[i] = self.u_mpc[i] = lo if u < lo else hi if u > hi else u
        return self.commands_v

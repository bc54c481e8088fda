"""The controller: the paper's inner loop for every chamber, one tick at a time.

Every loop tick: velocity feed-forward (Sec. 5.4) on the measured piston velocity. Every
N ticks (N = MPC period / loop period): one MPC step per chamber (Eqs. 37-40), its
setpoint preview taken from the experiment's profile. In the cascade, the outer loop
(:mod:`rtctl.control.isolation`) gives the setpoints instead, every tick, and a force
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
    """

    def __init__(self, plans: Sequence[ChamberPlan], profiles: Sequence[Profile | None],
                 limits_v: Sequence[tuple[float, float]], *, ticks_per_mpc: int, loop_period_s: float,
                 H: float, du_max: float | None, velocity_compensation: bool,
                 preview_steps: int | None = None, outer: StrutIsolation | None = None) -> None:
        self.names = [p.name for p in plans]
        self.profiles = list(profiles)
        self.outer = outer
        self.N = int(ticks_per_mpc)
        self.dt = float(loop_period_s)
        self.Ts = self.N * self.dt
        self.limits = [tuple(map(float, lim)) for lim in limits_v]
        self.laws = [GainLaw(p.design, u0=p.model.u0_v, y0=p.model.work_point_pa, u_min=lo, u_max=hi,
                             H=H, du_max=du_max) for p, (lo, hi) in zip(plans, self.limits)]
        self.horizons = [law.new_horizon() for law in self.laws]
        self.Hp = plans[0].design.Hp if plans else 0
        #: MPC steps of setpoint lookahead, 0..Hp (Eq. 37 sees r up to k+P, held beyond).
        self.P = self.Hp if preview_steps is None else max(0, min(int(preview_steps), self.Hp))
        self.vel_gain = [p.model.velocity_gain_v_per_m_s if velocity_compensation else 0.0 for p in plans]
        n = len(plans)
        # Outputs of the last tick, preallocated (read by the recorder and the status server).
        self.setpoint_pa = [0.0] * n
        self.u_mpc = [0.0] * n
        self.u_ff = [0.0] * n
        self.commands_v = [0.0] * n
        self.mpc_steps = 0

    def start(self, sample: Sample, applied_v: Sequence[float]) -> None:
        """Initialise every law at rest at the applied command, and fill Gamma(0). Not real-time."""
        outer = self.outer
        if outer is not None:
            outer.start(sample)
        for i, (law, hz, prof) in enumerate(zip(self.laws, self.horizons, self.profiles)):
            law.reset(applied_v[i], sample.pressures_pa[i])
            if outer is None:
                self._preview(hz, prof, 0)
                self.setpoint_pa[i] = prof.value(0.0)
            else:
                self.setpoint_pa[i] = outer.setpoint_pa[i]
                hz.hold(self.setpoint_pa[i])
            self.u_mpc[i] = float(applied_v[i])
        self.mpc_steps = 0

    def _preview(self, hz, prof: Profile, m: int) -> None:
        """Gamma(m) = [r(m+1) .. r(m+P), r(m+P) ...] over Hp MPC steps (Eq. 37). Real-time safe.

        With the full preview (P = Hp) this is the paper's shift register: one new value
        per step. A shorter lookahead is rebuilt in place (P profile values per step).
        """
        Ts, P = self.Ts, self.P
        if P == self.Hp and m:
            hz.push(prof.value((m + P) * Ts))                # r(k+Hp) shifted in
            return
        v = hz.values
        r = prof.value(m * Ts)
        for j in range(self.Hp):
            if j < P:
                r = prof.value((m + j + 1) * Ts)
            v[j] = r
        hz.recount()

    def compute(self, tick: int, sample: Sample) -> list[float]:
        """Valve commands for this tick (a list owned by the controller). Real-time safe."""
        t = tick * self.dt
        mpc_now = tick % self.N == 0
        m = tick // self.N
        v = sample.velocity_m_s
        p = sample.pressures_pa
        outer = self.outer
        if outer is not None:
            outer.update(sample)                                  # the cascade's outer loop first
        for i, law in enumerate(self.laws):
            prof = self.profiles[i]
            sp = self.setpoint_pa[i] = prof.value(t) if outer is None else outer.setpoint_pa[i]
            if mpc_now:
                hz = self.horizons[i]
                if outer is not None:
                    hz.hold(sp)                                   # no preview of a feedback setpoint
                elif m:
                    self._preview(hz, prof, m)
                self.u_mpc[i] = law.step(p[i], hz)
            ff = velocity_feedforward(self.vel_gain[i], v)
            if outer is not None:
                ff += outer.ff_v[i]
            lo, hi = self.limits[i]
            u = self.u_mpc[i] + ff
            self.u_ff[i] = ff
            self.commands_v[i] = lo if u < lo else hi if u > hi else u
        if mpc_now:
            self.mpc_steps += 1
        return self.commands_v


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
        self.mpc_steps = 0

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

"""The parts of one run, built from a resolved experiment: backend, safety, controller.

``rtctl run`` and ``rtctl sweep`` both build their loop from these, so a sweep point is
the same tick as a run. Not real-time: runs once, before the loop.
"""

from __future__ import annotations

from hal.interface import Backend
from rtctl.config import RigConfig
from rtctl.control.pressure import Controller, OpenLoop
from rtctl.experiment import LoadedExperiment
from rtctl.plant import ChamberPlan, io_config, make_backend
from rtctl.runtime.safety import Safety, SafetyLimits

__all__ = ["backend_for", "safety_for", "controller_for"]


def backend_for(exp: LoadedExperiment, plans: dict[str, ChamberPlan], *, fast: bool) -> Backend:
    """The rig's backend, not yet opened; on the sim, with the experiment's motion, faults and
    start (each chamber at its work point, holding u0, for ``start_at: work_point``)."""
    cfg, names = exp.rig, list(exp.rig.chambers)
    at_wp = cfg.backend == "sim" and exp.spec.start_at == "work_point"
    return make_backend(cfg, fast=fast, motion=exp.motion, faults=exp.faults,
                        p_init_pa=[plans[n].model.work_point_pa for n in names] if at_wp else None,
                        u_init_v=[plans[n].model.u0_v for n in names] if at_wp else None)


def safety_for(cfg: RigConfig) -> Safety:
    """The per-tick checks with the config's limits."""
    sc, names = cfg.safety, list(cfg.chambers)
    return Safety(io_config(cfg), SafetyLimits(
        max_pa=cfg.limits.max_pressure, min_pa=cfg.limits.min_pressure, max_rate_pa_per_s=sc.max_rate_pa_per_s,
        stuck_time_s=sc.stuck_time_s, stuck_valve_move_v=sc.stuck_valve_move_v,
        overrun_consecutive=sc.overrun_consecutive, overrun_window_ticks=sc.overrun_window_ticks,
        overrun_window_max=sc.overrun_window_max, tracking_error_pa=sc.tracking_error,
        tracking_time_s=sc.tracking_time_s), command_limits=[cfg.chambers[n].limits_v for n in names])


def controller_for(exp: LoadedExperiment, plans: dict[str, ChamberPlan]) -> Controller | OpenLoop:
    """The MPC controller of every chamber, or the open-loop command follower."""
    cfg, names = exp.rig, list(exp.rig.chambers)
    period = 1.0 / cfg.loop.rate_hz
    limits = [cfg.chambers[n].limits_v for n in names]
    profiles = [exp.profiles[n] for n in names]
    if exp.open_loop:
        return OpenLoop(names, profiles, limits, loop_period_s=period)
    return Controller([plans[n] for n in names], profiles, limits, ticks_per_mpc=round(cfg.mpc.period_s / period),
                      loop_period_s=period, H=cfg.mpc.H, du_max=cfg.mpc.max_move_v,
                      velocity_compensation=exp.velocity_compensation, preview_steps=cfg.mpc.preview_steps)

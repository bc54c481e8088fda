"""The parts of one run, built from a resolved experiment: backend, safety, controller.

``rtctl run`` and ``rtctl sweep`` both build their loop from these, so a sweep point is
the same tick as a run. Not real-time: runs once, before the loop.
"""

from __future__ import annotations

import dataclasses

from hal.interface import Backend
from rtctl.config import RigConfig
from rtctl.control.isolation import IsolationGains, StrutChamber, StrutIsolation
from rtctl.control.pressure import Controller, OpenLoop
from rtctl.control.qplaw import QpSettings
from rtctl.experiment import LoadedExperiment
from rtctl.plant import ChamberPlan, geometry_of, io_config, make_backend
from rtctl.runtime.safety import Safety, SafetyLimits, StrutLimits
from rtctl.runtime.timing import Histogram

__all__ = ["backend_for", "platform_for", "safety_for", "outer_loop_for", "controller_for", "qp_for"]


def backend_for(exp: LoadedExperiment, plans: dict[str, ChamberPlan], *, fast: bool) -> Backend:
    """The rig's backend, not yet opened; on the sim, with the experiment's motion (or free
    payload and base excitation), faults and start (each chamber at its work point, holding
    u0, for ``start_at: work_point``)."""
    cfg, names = exp.rig, list(exp.rig.chambers)
    at_wp = cfg.backend == "sim" and exp.spec.start_at == "work_point"
    return make_backend(cfg, fast=fast, motion=None if exp.free else exp.motion, faults=exp.faults,
                        p_init_pa=[plans[n].model.work_point_pa for n in names] if at_wp else None,
                        u_init_v=[plans[n].model.u0_v for n in names] if at_wp else None,
                        free=exp.free and cfg.backend == "sim", base=exp.base, platform=platform_for(cfg))


def platform_for(cfg: RigConfig):
    """The rig's platform (:class:`rtctl.platform.model.Platform`: joints, J, static load),
    or None for a strut. Raises ConfigError."""
    if cfg.platform is None:
        return None
    from rtctl.platform.model import failer, platform_of     # rtctl.platform imports rtctl.plant

    return platform_of(cfg, failer(cfg.path))


def safety_for(cfg: RigConfig, isolation: IsolationGains | None = None) -> Safety:
    """The per-tick checks with the config's limits; with an active outer loop, also the
    watch on its payload sensor (a failure degrades the run, it does not end it); the share
    of missed ticks over ``loop.max_missed_share.window_s`` and its bounds; a platform's struts'
    checks, a strut's own fault under ``platform.on_strut_fault`` when the platform runs an
    outer loop (a pressure-only platform run vents on it)."""
    sc, names = cfg.safety, list(cfg.chambers)
    lim, ms = cfg.limits, cfg.loop.max_missed_share
    return Safety(io_config(cfg), SafetyLimits(
        max_pa=lim.max_pressure, min_pa=lim.min_pressure, max_rate_pa_per_s=sc.max_rate_pa_per_s,
        stuck_time_s=sc.stuck_time_s, stuck_valve_move_v=sc.stuck_valve_move_v,
        overrun_consecutive=sc.overrun_consecutive, overrun_window_ticks=sc.overrun_window_ticks,
        overrun_window_max=sc.overrun_window_max, tracking_error_pa=sc.tracking_error,
        tracking_time_s=sc.tracking_time_s,
        max_stroke_m=lim.max_stroke_mm * 1e-3 if lim.max_stroke_mm is not None else None,
        payload_sensor=(isolation.sensor if isolation is not None and getattr(isolation, "active", False)
                        and cfg.platform is None else None),
        payload_stuck_time_s=sc.payload_stuck_time_s, payload_stuck_stroke_m=sc.payload_stuck_stroke_mm * 1e-3,
        missed_window_ticks=max(1, round(ms.window_s * cfg.loop.rate_hz)),
        missed_share_isolation=(ms.active_isolation.degrade, ms.active_isolation.vent),
        missed_share_pressure=ms.pressure_only.vent),
        command_limits=[cfg.chambers[n].limits_v for n in names],
        struts=None if cfg.platform is None else StrutLimits(
            tuple(cfg.platform.struts), tuple(st.stroke_limit_mm * 1e-3 for st in cfg.platform.struts.values()),
            chambers=tuple((names.index(st.lower), names.index(st.upper)) for st in cfg.platform.struts.values()),
            # a strut held needs an outer loop to go on without it: a pressure-only run vents
            on_fault=cfg.platform.on_strut_fault if isolation is not None else "vent"))


def outer_loop_for(exp: LoadedExperiment, plans: dict[str, ChamberPlan]) -> StrutIsolation | None:
    """The cascade's outer loop of the strut, or None when the experiment's profiles give the setpoints."""
    if exp.isolation is None:
        return None
    if exp.rig.platform is not None:          # the platform's outer loop (decentralized or modal)
        from rtctl.control.platform_loops import platform_outer_loop

        return platform_outer_loop(exp, plans, platform_for(exp.rig))
    cfg, names = exp.rig, list(exp.rig.chambers)
    lo, hi = exp.setpoint_range_pa

    def chamber(side: str) -> StrutChamber:
        name = next(n for n in names if cfg.chambers[n].side == side)
        model = plans[name].model
        return StrutChamber(index=names.index(name), geometry=geometry_of(cfg, name), p0_pa=model.work_point_pa,
                            lo_pa=lo, hi_pa=hi, K_pa_per_v=model.K_pa_per_v, T_s=model.T_s)

    gains = exp.isolation
    lower, upper = chamber("lower"), chamber("upper")
    if not (lower.T_s == lower.T_s and upper.T_s == upper.T_s):   # a state-space model has no single T
        gains = dataclasses.replace(gains, force_feedforward=False)
    return StrutIsolation(lower, upper, gains, n=cfg.gas.n, dt=1.0 / cfg.loop.rate_hz, n_chambers=len(names))


def controller_for(exp: LoadedExperiment, plans: dict[str, ChamberPlan]) -> Controller | OpenLoop:
    """The MPC controller of every chamber, or the open-loop command follower."""
    cfg, names = exp.rig, list(exp.rig.chambers)
    period = 1.0 / cfg.loop.rate_hz
    limits = [cfg.chambers[n].limits_v for n in names]
    profiles = [exp.profiles.get(n) for n in names]
    if exp.open_loop:
        return OpenLoop(names, profiles, limits, loop_period_s=period)
    return Controller([plans[n] for n in names], profiles, limits, ticks_per_mpc=round(cfg.mpc.period_s / period),
                      loop_period_s=period, H=cfg.mpc.H, du_max=cfg.mpc.max_move_v,
                      velocity_compensation=exp.velocity_compensation and cfg.platform is None, preview_steps=cfg.mpc.preview_steps,
                      outer=outer_loop_for(exp, plans), stagger=cfg.mpc.stagger, **qp_for(cfg))


def qp_for(cfg: RigConfig) -> dict:
    """The constrained law's settings (``mpc.solver: qp``) and its two timers (DAQP's solve
    time in 0.01 us bins, the whole step's in 0.1 us), as Controller keywords; none for the
    gain law."""
    m, lim = cfg.mpc, cfg.limits
    if m.solver != "qp":
        return {}
    return {"qp": QpSettings(y_min_pa=lim.min_pressure, y_max_pa=lim.max_pressure - m.qp.pressure_margin,
                             slack_weight=m.qp.slack_weight, max_iterations=m.qp.max_iterations),
            "qp_timers": (Histogram(max_us=200, resolution_us=0.01), Histogram(max_us=2000, resolution_us=0.1))}

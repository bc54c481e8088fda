"""From a validated rig config to the objects the physics and the controller need.

Not real-time: runs once, before the loop starts. Everything that can be precomputed
(linear models, MPC designs) is computed here.
"""

from __future__ import annotations

import multiprocessing as mp

import numpy as np

from hal.faults import Fault
from hal.interface import Backend, IoConfig, PressureChannel, PressureScaling, ValveChannel, VelocityChannel
from hal.motion import Motion
from hal.physics import KGF_CM2, L_PER_S_BAR, ChamberGeometry, Gas, Orifice, ProportionalValve
from hal.rig import SimChamber, SimRig
from hal.sim import SimBackend, SimOptions
from rtctl.config import ConfigError, FirstOrderModel, RigConfig, SimCfg, StateSpaceModel
from rtctl.control.linearize import ChamberModel, linearize_chamber
from rtctl.control.pressure import ChamberPlan
from rtctl.control.mpc import MpcDesign, design_mpc, first_order_ss

__all__ = ["gains_json", "ChamberPlan", "gas_of", "valve_of", "bleed_of", "geometry_of", "chamber_models", "plan",
           "plan_isolated", "io_config", "sim_rig", "make_backend"]


def gas_of(cfg: RigConfig) -> Gas:
    g = cfg.gas
    return Gas(p_s=g.supply, p_a=g.atmosphere, T=g.temperature_k, n=g.n)


def valve_of(cfg: RigConfig) -> ProportionalValve:
    v = cfg.valve
    return ProportionalValve(C_max=v.conductance_l_per_s_bar * L_PER_S_BAR, b=v.critical_ratio,
                             C_leak=v.leakage_l_per_s_bar * L_PER_S_BAR,
                             u_min=v.range_v[0], u_max=v.range_v[1], u_centre=v.centre_v)


def bleed_of(cfg: RigConfig) -> Orifice | None:
    b = cfg.bleed
    return None if b is None else Orifice(C=b.conductance_l_per_s_bar * L_PER_S_BAR, b=b.critical_ratio)


def geometry_of(cfg: RigConfig, name: str) -> ChamberGeometry:
    ch = cfg.chambers[name]
    volume = ch.volume_l * 1e-3
    return ChamberGeometry(area_m2=volume / (ch.half_length_mm * 1e-3), volume_m3=volume,
                           side=+1 if ch.side == "upper" else -1)


def _model_of(cfg: RigConfig, name: str) -> tuple[ChamberModel, np.ndarray, np.ndarray, np.ndarray]:
    ch = cfg.chambers[name]
    m = ch.model
    geo = geometry_of(cfg, name)
    gas = gas_of(cfg)
    where = ("chambers", name, "work_point")
    if isinstance(m, FirstOrderModel):
        K = m.K_kgf_cm2_per_v * KGF_CM2
        vel = geo.side * (m.T_s / K) * gas.n * ch.work_point * geo.area_m2 / geo.volume_m3
        lin = ChamberModel(u0_v=m.u0_v, K_pa_per_v=K, T_s=m.T_s, velocity_gain_v_per_m_s=vel,
                           work_point_pa=ch.work_point)
        return (lin, *first_order_ss(K, m.T_s))
    try:
        lin = linearize_chamber(ch.work_point, valve_of(cfg), bleed_of(cfg), gas, geo)
    except ValueError as exc:
        if isinstance(m, StateSpaceModel):
            lin = None
        else:
            raise ConfigError(cfg.path, ".".join(where), str(exc)) from None
    if isinstance(m, StateSpaceModel):
        A, B, C = (np.array(x, dtype=float) for x in (m.A, m.B, m.C))
        dc = float((C @ np.linalg.solve(-A, B))[0, 0]) if np.linalg.matrix_rank(A) == len(A) else float("nan")
        vel = lin.velocity_gain_v_per_m_s if lin else 0.0
        lin = ChamberModel(u0_v=m.u0_v, K_pa_per_v=dc, T_s=float("nan"), velocity_gain_v_per_m_s=vel,
                           work_point_pa=ch.work_point)
        return lin, A, B, C
    return (lin, *first_order_ss(lin.K_pa_per_v, lin.T_s))


def chamber_models(cfg: RigConfig) -> dict[str, ChamberModel]:
    """Work point and first-order model of every chamber (``rtctl linearize``)."""
    return {name: _model_of(cfg, name)[0] for name in cfg.chambers}


def plan(cfg: RigConfig) -> dict[str, ChamberPlan]:
    """Linear model and MPC design of every chamber (``rtctl gains``, and the loop's set-up)."""
    out = {}
    m = cfg.mpc
    for name, ch in cfg.chambers.items():
        lin, A, B, C = _model_of(cfg, name)
        d = round(ch.model.dead_time_s / m.period_s)
        try:
            # The paper's q weighs errors in kgf/cm^2 (its model is in kgf/cm^2 per V); the
            # model here is in Pa, so q is rescaled to keep the paper's design.
            design = design_mpc(A, B, C, Ts=m.period_s, Hp=m.Hp, Hu=m.Hu, q=m.q / KGF_CM2 ** 2,
                                alpha=m.alpha, rho=m.rho,
                                dead_time_steps=d, continuous=True)
        except ValueError as exc:
            raise ConfigError(cfg.path, "mpc", f"chamber {name}: {exc}") from None
        out[name] = ChamberPlan(name=name, model=lin, A=A, B=B, C=C, design=design)
    return out


def plan_isolated(cfg: RigConfig) -> dict[str, ChamberPlan]:
    """:func:`plan` in a forked child process: the same result, but this process never maps scipy.

    The design needs scipy (``expm``, ``solve``, ``brentq``); the loop does not. Under the
    loop's mlockall every library mapped stays resident and locked, and scipy is about
    120 MB of the daemon's memory; so the daemon designs in a child and gets the plans back
    (numpy arrays and dataclasses, pickled). Raises what :func:`plan` raises
    (ConfigError). Falls back to :func:`plan` where fork is unavailable. Not real-time:
    call before any thread starts.
    """
    if "fork" not in mp.get_all_start_methods():
        return plan(cfg)
    ctx = mp.get_context("fork")
    inbox, outbox = ctx.Pipe(duplex=False)
    child = ctx.Process(target=_plan_child, args=(cfg, outbox), name="rtctl-design", daemon=True)
    child.start()
    outbox.close()
    try:
        kind, value = inbox.recv()
    except EOFError:
        kind, value = "died", None
    finally:
        inbox.close()
        child.join()
    if kind == "ok":
        return value
    if kind == "config":
        raise ConfigError(*value)
    raise RuntimeError(f"the MPC design process failed: {value or f'exit status {child.exitcode}'}")


def _plan_child(cfg: RigConfig, outbox) -> None:
    try:
        result = ("ok", plan(cfg))
    except ConfigError as exc:
        result = ("config", (exc.file, exc.path, exc.message, exc.line))
    except BaseException as exc:  # reported by the parent, which has the user's terminal
        result = ("error", f"{exc.__class__.__name__}: {exc}")
    outbox.send(result)
    outbox.close()


# --------------------------------------------------------------------------- backends
def io_config(cfg: RigConfig) -> IoConfig:
    """The channel map of the config as the backends see it (physical names with device)."""
    prefix = f"{cfg.ni.device}/" if cfg.backend == "ni" and cfg.ni else ""
    pressures, valves = [], []
    for name, ch in cfg.chambers.items():
        (v0, v1), (p0, p1) = ch.sensor.range_v, ch.sensor.pressure_range
        gain = (p1 - p0) / (v1 - v0)
        pressures.append(PressureChannel(name, prefix + ch.sensor.channel,
                                         PressureScaling(gain_pa_per_v=gain, offset_pa=p0 - gain * v0,
                                                         min_v=v0, max_v=v1)))
        lo, hi = cfg.valve.range_v
        valves.append(ValveChannel(name, prefix + ch.output.channel, min_v=lo, max_v=hi,
                                   safe_v=ch.output.safe_v, rest_v=ch.output.rest_v))
    vel = None
    if cfg.velocity is not None:
        v = cfg.velocity
        vel = VelocityChannel(prefix + v.channel, gain_m_s_per_v=v.gain_m_s_per_v, offset_m_s=v.offset_m_s,
                              min_v=v.range_v[0], max_v=v.range_v[1])
    return IoConfig(pressures=tuple(pressures), valves=tuple(valves), rate_hz=cfg.loop.rate_hz,
                    timing=cfg.loop.timing, velocity=vel,
                    heartbeat_line=(prefix + cfg.ni.heartbeat_line) if cfg.ni and cfg.ni.heartbeat_line else None)


def sim_rig(cfg: RigConfig, motion: Motion | None = None, p_init_pa=None, u_init_v=None) -> SimRig:
    """The simulated rig of a config. Chambers start at ``p_init_pa`` (default: atmosphere)
    with their valves at ``u_init_v`` (default: rest); each a float or one per chamber."""
    gas, valve, bleed = gas_of(cfg), valve_of(cfg), bleed_of(cfg)
    names = list(cfg.chambers)
    per = lambda x, default: ([default(n) for n in names] if x is None else
                              list(x) if isinstance(x, (list, tuple)) else [float(x)] * len(names))
    p0 = per(p_init_pa, lambda n: gas.p_a)
    u0 = per(u_init_v, lambda n: cfg.chambers[n].output.rest_v)
    chambers = [SimChamber(n, geometry_of(cfg, n), valve, bleed, p0[i], u0[i]) for i, n in enumerate(names)]
    sim = cfg.sim or SimCfg()
    return SimRig(chambers, gas, step_s=sim.step_s, valve_time_constant_s=sim.valve_time_constant_s, motion=motion)


def make_backend(cfg: RigConfig, *, fast: bool = False, motion: Motion | None = None,
                 faults: tuple[Fault, ...] = (), p_init_pa=None, u_init_v=None, reclaim: bool = False) -> Backend:
    """The backend the config names, not yet opened. ``motion``, ``faults`` and the initial
    state (see :func:`sim_rig`) concern the sim only; ``reclaim`` (NI over gRPC) takes over
    the sessions a crashed run left on the device server (``rtctl vent`` after a crash)."""
    io = io_config(cfg)
    if cfg.backend == "sim":
        sim = cfg.sim or SimCfg()
        opts = SimOptions(fast=fast, noise_pa=sim.noise_pa, quantise=sim.quantise, seed=sim.seed, faults=faults)
        return SimBackend(io, sim_rig(cfg, motion, p_init_pa, u_init_v), opts)
    from hal.ni import NiBackend, NiOptions  # imports nidaqmx: only when asked for

    ni = cfg.ni
    # One AI range for the task: the narrowest that holds every sensor's output range.
    lows = [p.scaling.min_v for p in io.pressures] + ([io.velocity.min_v] if io.velocity else [])
    highs = [p.scaling.max_v for p in io.pressures] + ([io.velocity.max_v] if io.velocity else [])
    return NiBackend(io, NiOptions(device=ni.device, product_type=ni.product_type,
                                   ai_min_v=min(lows), ai_max_v=max(highs),
                                   terminal_config=ni.terminal_config, timeout_s=ni.timeout_s,
                                   ai_pad_channel=ni.ai_pad_channel,
                                   grpc_address=ni.grpc.address if ni.grpc else None,
                                   grpc_session=ni.grpc.session if ni.grpc else None, grpc_reclaim=reclaim))


def gains_json(plans) -> dict:
    """The MPC design of every chamber as ``rtctl gains --json`` prints it."""
    out = {"chambers": {}}
    for name, p in plans.items():
        d = p.design
        m = lambda a: [[float(x) for x in row] for row in np.atleast_2d(a)]
        out["chambers"][name] = {
            "Ts": d.Ts, "A": m(d.A), "B": m(d.B), "C": m(d.C), "Hp": d.Hp, "Hu": d.Hu,
            "Q": [float(x) for x in np.diag(d.Q)], "R": [float(x) for x in np.diag(d.R)],
            "km": [float(x) for x in np.asarray(d.km)[0]],
            "Psi": m(d.Psi), "Upsilon": m(d.Upsilon), "Theta": m(d.Theta),
            "poles": [[float(np.real(z)), float(np.imag(z))] for z in d.poles],
            "stable": bool(d.stable),
        }
    return out

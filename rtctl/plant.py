"""From a validated rig config to the objects the physics and the controller need.

Not real-time: runs once, before the loop starts. Everything that can be precomputed
(linear models, MPC designs) is computed here.
"""

from __future__ import annotations

import multiprocessing as mp
import os

import numpy as np

from hal.faults import Fault
from hal.excitation import BaseMotion
from hal.interface import (Backend, IoConfig, PlatformAccelerometerChannel, PlatformIo, PressureChannel, PressureScaling,
                           SensorChannel, ValveChannel)
from hal.motion import Held, Motion
from hal.physics import KGF_CM2, L_PER_S_BAR, ChamberGeometry, Gas, Orifice, ProportionalValve
from hal.rig import SensorModel, SimChamber, SimRig
from hal.sim import SimBackend, SimOptions
from hal.strut import StrutMechanics
from rtctl.config import SENSOR_KEYS, ConfigError, FirstOrderModel, RigConfig, SimCfg, StateSpaceModel, chamber_area_m2
from rtctl.control.linearize import ChamberModel, linearize_chamber
from rtctl.control.pressure import ChamberPlan
from rtctl.control.mpc import design_mpc, first_order_ss

__all__ = ["gains_json", "ChamberPlan", "card_plant", "card_rig", "gas_of", "valve_of", "bleed_of", "geometry_of", "strut_of", "chamber_models",
           "plan", "plan_isolated", "plan_spawned", "in_child", "io_config", "platform_io", "platform_rig",
           "with_static_work_points", "platform_sensor_noise_of", "sensor_noise_of", "sensor_models_of", "sim_rig", "make_backend", "cascade_params"]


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
    """A chamber's geometry; the lower chamber grows as the strut extends (``hal.physics``)."""
    ch = cfg.chambers[name]
    return ChamberGeometry(area_m2=chamber_area_m2(ch), volume_m3=ch.volume_l * 1e-3,
                           side=+1 if ch.side == "lower" else -1)


def strut_of(cfg: RigConfig) -> StrutMechanics | None:
    """The strut's mechanics (payload, oil damper, end stops), or None if the config has none."""
    st = cfg.strut
    if st is None:
        return None
    return StrutMechanics(payload_kg=st.payload_kg, damping_n_s_per_m=st.damping_n_s_per_m,
                          stroke_limit_m=st.stroke_limit_mm * 1e-3, stop_stiffness_n_per_m=st.end_stop_stiffness_n_per_m,
                          stop_damping_n_s_per_m=st.end_stop_damping_n_s_per_m, g=st.gravity_m_s2)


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


#: The MPC design takes well under a second per chamber; past this, something is wrong.
DESIGN_TIMEOUT_S = 120.0


def plan_isolated(cfg: RigConfig) -> dict[str, ChamberPlan]:
    """:func:`plan` in a forked child process: the same result, but this process never maps scipy.

    The design needs scipy (``expm``, ``solve``, ``brentq``); the loop does not. Under the
    loop's mlockall every library mapped stays resident and locked, and scipy is about
    120 MB of the daemon's memory; so the daemon designs in a child and gets the plans back
    (numpy arrays and dataclasses, pickled). Raises what :func:`plan` raises
    (ConfigError). Falls back to :func:`plan` where fork is unavailable. Not real-time:
    call before any thread starts.
    """
    return in_child(plan, cfg, name="rtctl-design", what="the MPC design process", timeout_s=DESIGN_TIMEOUT_S)


def plan_spawned(cfg: RigConfig) -> dict[str, ChamberPlan]:
    """:func:`plan` in a spawned interpreter (``rtctl set mpc.*`` while the loop runs): not a
    fork of the running daemon, whose locked memory and real-time thread a fork would copy
    and stall. Raises what :func:`plan` raises (ConfigError). Not real-time."""
    import concurrent.futures as cf
    import multiprocessing as mp

    from rtctl.runtime.timing import ordinary_priority, restore_priority

    # The process (and the pool's thread) inherit the calling thread's policy from its start:
    # an ordinary one, not the daemon's helpers' SCHED_FIFO (scipy's design is seconds of a core).
    was = ordinary_priority()
    try:
        with cf.ProcessPoolExecutor(max_workers=1, mp_context=mp.get_context("spawn"), initializer=_design_child,
                                    initargs=(os.getpid(),)) as pool:
            try:
                return pool.submit(plan, cfg).result(timeout=DESIGN_TIMEOUT_S)
            except cf.TimeoutError:
                raise ChildTimeout(f"the MPC design process did not answer in {DESIGN_TIMEOUT_S:g} s") from None
    finally:
        restore_priority(was)


def _design_child(parent: int) -> None:
    """The spawned design process, first thing: an ordinary process's priority (it inherits
    the daemon's helper priority, and scipy's design is seconds of a core), and killed with
    the daemon (PR_SET_PDEATHSIG: a daemon killed mid-design leaves no orphan)."""
    import ctypes
    import signal

    from rtctl.runtime.timing import ordinary_priority

    ordinary_priority()
    try:
        ctypes.CDLL(None, use_errno=True).prctl(1, signal.SIGKILL, 0, 0, 0)   # PR_SET_PDEATHSIG = 1
    except (OSError, AttributeError):
        pass
    if os.getppid() != parent:                  # the daemon went before the prctl: go too
        os._exit(1)


def in_child(fn, *args, name: str = "rtctl-child", what: str = "a child process", timeout_s: float | None = None):
    """``fn(*args)`` in a forked child process, its result back (pickled): for work that needs
    scipy, which the daemon must not map (see :func:`plan_isolated`). A ConfigError raised
    there is raised here; anything else as RuntimeError naming ``what``; a child that has not
    answered within ``timeout_s`` is killed and :class:`ChildTimeout` (a RuntimeError) says
    so. Runs ``fn`` here where fork is unavailable. Not real-time: call with no other thread
    running."""
    if "fork" not in mp.get_all_start_methods():
        return fn(*args)
    ctx = mp.get_context("fork")
    inbox, outbox = ctx.Pipe(duplex=False)
    child = ctx.Process(target=_child, args=(fn, args, outbox), name=name, daemon=True)
    child.start()
    outbox.close()
    try:
        if timeout_s is not None and not inbox.poll(timeout_s):
            child.kill()
            raise ChildTimeout(f"{what} did not finish within {timeout_s:g} s (killed)")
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
    raise RuntimeError(f"{what} failed: {value or f'exit status {child.exitcode}'}")


class ChildTimeout(RuntimeError):
    """:func:`in_child`'s child ran out of time."""


def _child(fn, args, outbox) -> None:
    try:
        result = ("ok", fn(*args))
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
    sensors = {}
    for role in SENSOR_KEYS:
        c = getattr(cfg, role)
        if c is None:
            continue
        gain_key = next(k for k in type(c).model_fields if k.startswith("gain_"))
        offset_key = next(k for k in type(c).model_fields if k.startswith("offset_"))
        scale = 1e-3 if gain_key.startswith("gain_mm") else 1.0      # the LVDT's keys are in mm
        sensors[role] = SensorChannel(prefix + c.channel, gain_per_v=getattr(c, gain_key) * scale,
                                      offset=getattr(c, offset_key) * scale, min_v=c.range_v[0], max_v=c.range_v[1])
    return IoConfig(pressures=tuple(pressures), valves=tuple(valves), rate_hz=cfg.loop.rate_hz,
                    timing=cfg.loop.timing, **sensors, platform=platform_io(cfg, prefix),
                    heartbeat_line=(prefix + cfg.ni.heartbeat_line) if cfg.ni and cfg.ni.heartbeat_line else None)


def platform_io(cfg: RigConfig, prefix: str = "") -> PlatformIo | None:
    """A platform's strut sensors and accelerometers as the backends see them (None: not
    wired, or no platform): ``platform_sensors``, struts in ``platform.struts`` order."""
    ps = cfg.platform_sensors
    if ps is None or cfg.platform is None:
        return None
    chan = lambda c, gain, offset, sc: SensorChannel(prefix + c, gain_per_v=gain, offset=offset,
                                                     min_v=sc.range_v[0], max_v=sc.range_v[1])
    lv, geo, acc = ps.lvdt, ps.geophone, ps.accelerometer
    struts = tuple(cfg.platform.struts)
    accels = []
    for name, a in ps.accelerometers.items():
        d = np.array(a.direction, float)
        accels.append(PlatformAccelerometerChannel(name, a.body, tuple(a.point_m), tuple((d / np.linalg.norm(d)).tolist()),
                                                   chan(a.channel, acc.gain_m_s2_per_v, acc.offset_m_s2, acc)))
    return PlatformIo(struts=struts,
                      lvdt=tuple(chan(ps.struts[s].lvdt, lv.gain_mm_per_v * 1e-3, lv.offset_mm * 1e-3, lv) for s in struts),
                      geophone=tuple(chan(ps.struts[s].geophone, geo.gain_m_s_per_v, geo.offset_m_s, geo) for s in struts),
                      accelerometers=tuple(accels))


def with_static_work_points(cfg: RigConfig, pf) -> RigConfig:
    """A platform rig with each chamber's ``work_point`` the one its strut's static load gives
    (``pf``, the rig's :class:`rtctl.platform.model.Platform`: J^T tau = the payload's weight,
    Eq. 3), so that the chambers' models, MPC designs, held setpoints and the sim's start are at
    the pressures that carry the payload; a rig without a platform (``pf`` None) as it is. Not
    real-time."""
    if pf is None:
        return cfg
    chambers = dict(cfg.chambers)
    for (lower, upper), (p_l, p_u) in zip(pf.chambers, pf.work_points_pa):
        chambers[lower] = chambers[lower].model_copy(update={"work_point": float(p_l)})
        chambers[upper] = chambers[upper].model_copy(update={"work_point": float(p_u)})
    out = cfg.model_copy(update={"chambers": chambers})
    out._path = cfg.path
    return out


def platform_rig(cfg: RigConfig, pf, p_init_pa=None, u_init_v=None, base=None):
    """The simulated platform of a config (:class:`hal.platform.PlatformRig`) whose
    :class:`rtctl.platform.model.Platform` is ``pf`` (its joints, payload, struts), and each
    chamber's (strut, row) in it, row 0 the strut's lower chamber. Chambers start at
    ``p_init_pa`` (default atmosphere) with their valves at ``u_init_v`` (default rest), each a
    float or one per chamber in the config's order; the base moves by ``base`` (a six-axis
    motion, None: still). Not real-time."""
    from hal.platform import Accelerometer, Payload, PlatformParameters, PlatformRig, PlatformStrut

    gas, valve, bleed = gas_of(cfg), valve_of(cfg), bleed_of(cfg)
    names = list(cfg.chambers)
    per = lambda x, default: ([default(n) for n in names] if x is None else
                              list(x) if isinstance(x, (list, tuple)) else [float(x)] * len(names))
    p0, u0 = per(p_init_pa, lambda n: gas.p_a), per(u_init_v, lambda n: cfg.chambers[n].output.rest_v)
    where = {}
    for i, (lower, upper) in enumerate(pf.chambers):
        where[lower], where[upper] = (i, 0), (i, 1)
    index = [where[n] for n in names]
    p_init, u_init = np.zeros((2, len(pf.names))), np.zeros((2, len(pf.names)))
    for k, (i, r) in enumerate(index):
        p_init[r, i], u_init[r, i] = p0[k], u0[k]
    struts = tuple(PlatformStrut(name, lower=g_l, upper=g_u, valve_lower=valve, valve_upper=valve, bleed=bleed,
                                 damping_n_s_per_m=float(pf.damping_n_s_per_m[i]),
                                 stroke_limit_m=float(pf.stroke_limit_m[i]),
                                 stop_stiffness_n_per_m=float(pf.end_stop_stiffness_n_per_m[i]),
                                 stop_damping_n_s_per_m=float(pf.end_stop_damping_n_s_per_m[i]))
                   for i, (name, (g_l, g_u)) in enumerate(zip(pf.names, pf.geometry)))
    pio = platform_io(cfg)
    accels = () if pio is None else tuple(Accelerometer(a.name, a.body, np.array(a.point_m), np.array(a.direction))
                                          for a in pio.accelerometers)
    params = PlatformParameters(base_joints_m=pf.base, payload_joints_m=pf.top, struts=struts,
                                payload=Payload(pf.mass_kg, pf.inertia_kg_m2, pf.com), gas=gas, p_init_pa=p_init,
                                u_init_v=u_init, accelerometers=accels, g=pf.g)
    sim = cfg.sim or SimCfg()
    models = sensor_models_of(cfg)
    sensors = {kind: models[role] for kind, role in (("stroke", "stroke"), ("payload_velocity", "payload_velocity"),
                                                     ("accel", "payload_accel")) if role in models}
    rig = PlatformRig(params, step_s=sim.step_s, valve_time_constant_s=sim.valve_time_constant_s, base=base,
                      sensors=sensors)
    return rig, index


def platform_sensor_noise_of(cfg: RigConfig) -> dict[str, float]:
    """The sim's noise on a platform's sensors, by kind (``hal.platform.PlatformSensors``), 1
    sigma, SI: the LVDTs the strut's stroke's, the geophones its payload_velocity's, every
    accelerometer its payload_accel's."""
    n = sensor_noise_of(cfg)
    return {"stroke": n["stroke"], "payload_velocity": n["payload_velocity"], "accel": n["payload_accel"]}


def sensor_noise_of(cfg: RigConfig) -> dict[str, float]:
    """The sim's noise on the strut's other sensors, by role, 1 sigma in SI."""
    n = (cfg.sim or SimCfg()).sensor_noise
    return {"velocity": n.velocity_m_s, "payload_velocity": n.payload_velocity_m_s,
            "payload_accel": n.payload_accel_m_s2, "base_accel": n.base_accel_m_s2, "stroke": n.stroke_mm * 1e-3}


def sensor_models_of(cfg: RigConfig) -> dict[str, SensorModel]:
    """What the sim's sensors add to the truth (``sim.sensors``), by role, SI."""
    m = (cfg.sim or SimCfg()).sensors
    out = {"velocity": SensorModel(offset=m.velocity.offset_m_s),
           "payload_velocity": SensorModel(offset=m.payload_velocity.offset_m_s,
                                           natural_frequency_hz=m.payload_velocity.natural_frequency_hz,
                                           damping_ratio=m.payload_velocity.damping_ratio),
           "payload_accel": SensorModel(offset=m.payload_accel.offset_m_s2, drift_per_s=m.payload_accel.drift_m_s2_per_s),
           "base_accel": SensorModel(offset=m.base_accel.offset_m_s2, drift_per_s=m.base_accel.drift_m_s2_per_s),
           "stroke": SensorModel(offset=m.stroke.offset_mm * 1e-3)}
    return {role: x for role, x in out.items() if x != SensorModel()}


def sim_rig(cfg: RigConfig, motion: Motion | None = None, p_init_pa=None, u_init_v=None, *,
            free: bool = False, base: BaseMotion | None = None) -> SimRig:
    """The simulated rig of a config. Chambers start at ``p_init_pa`` (default: atmosphere)
    with their valves at ``u_init_v`` (default: rest); each a float or one per chamber.

    ``free``: the payload rides on the strut (the config's ``strut``), the base moving by
    ``base`` (None: still); otherwise the stroke is held, or follows ``motion``."""
    gas, valve, bleed = gas_of(cfg), valve_of(cfg), bleed_of(cfg)
    names = list(cfg.chambers)
    per = lambda x, default: ([default(n) for n in names] if x is None else
                              list(x) if isinstance(x, (list, tuple)) else [float(x)] * len(names))
    p0 = per(p_init_pa, lambda n: gas.p_a)
    u0 = per(u_init_v, lambda n: cfg.chambers[n].output.rest_v)
    chambers = [SimChamber(n, geometry_of(cfg, n), valve, bleed, p0[i], u0[i]) for i, n in enumerate(names)]
    sim = cfg.sim or SimCfg()
    strut = strut_of(cfg) if free else None
    if free and strut is None:
        raise ValueError(f"{cfg.path}: a free payload needs the rig config's strut block")
    return SimRig(chambers, gas, step_s=sim.step_s, valve_time_constant_s=sim.valve_time_constant_s, motion=motion,
                  strut=strut, base=base, sensors=sensor_models_of(cfg))


def card_rig(cfg: RigConfig) -> RigConfig:
    """The rig config as ``rtctl simcard`` simulates it behind the card: the sim backend (its
    ``sim`` block, or the defaults) on demand. Load an excitation experiment against this one
    for :func:`card_plant`."""
    as_sim = cfg.model_copy(update={"backend": "sim", "sim": cfg.sim or SimCfg(),
                                    "loop": cfg.loop.model_copy(update={"timing": "on_demand"})})
    as_sim._path = cfg.path
    return as_sim


def card_plant(cfg: RigConfig, *, start_at: str = "atmosphere", experiment=None):
    """What ``rtctl simcard`` puts behind a simulated card's channels: a factory of the
    config's chambers as a :class:`hal.rig.CardPlant` (its ``sim`` block's noise and seed).

    ``start_at``: ``atmosphere`` or ``work_point``. ``experiment``: a loaded experiment
    (``rtctl.experiment.load_experiment`` against :func:`card_rig`) whose base motion the card
    plays under a payload free on the strut (and its faults of the strut's sensors); the
    caller loads it, so this module needs nothing of ``rtctl.experiment`` (which imports it).
    Raises ConfigError. Not real-time."""
    from hal.rig import CardPlant

    as_sim = card_rig(cfg)
    sim = as_sim.sim
    io = io_config(as_sim)  # channel names without the device
    models = chamber_models(cfg) if start_at == "work_point" else None
    names = list(cfg.chambers)
    base, free, faults = None, False, ()
    if experiment is not None:
        # The card plays the shaker: the experiment's base motion under a payload free on the strut,
        # and its faults of the strut's sensors.
        if not experiment.free:
            raise ConfigError(experiment.path, "excitation", "gives no excitation (the card's base motion)")
        base, free, faults = experiment.base, True, experiment.faults

    def plant():
        # A free payload starts held at its work point (valves at u0), as the sim's runs do;
        # otherwise the card holds the safe commands, as a real card does after a vent.
        hold = models is not None and free
        rig = sim_rig(cfg, p_init_pa=[models[n].work_point_pa for n in names] if models else None,
                      u_init_v=[models[n].u0_v if hold else cfg.chambers[n].output.safe_v for n in names],
                      free=free, base=base)
        return CardPlant(rig, io, noise_pa=sim.noise_pa, seed=sim.seed, sensor_noise=sensor_noise_of(cfg),
                         faults=faults)

    return plant


def make_backend(cfg: RigConfig, *, fast: bool = False, motion: Motion | None = None,
                 faults: tuple[Fault, ...] = (), p_init_pa=None, u_init_v=None, reclaim: bool = False,
                 free: bool = False, base: BaseMotion | None = None, platform=None) -> Backend:
    """The backend the config names, not yet opened. ``motion``, ``faults``, the initial
    state, ``free`` and ``base`` (see :func:`sim_rig`) concern the sim only, ``platform`` a
    platform rig's (its :class:`rtctl.platform.model.Platform`); ``reclaim`` (NI
    over gRPC) takes over the sessions a crashed run left on the device server
    (``rtctl vent`` after a crash)."""
    io = io_config(cfg)
    if cfg.backend == "sim" and cfg.platform is not None:
        from hal.platform_sim import PlatformBackend

        sim = cfg.sim or SimCfg()
        opts = SimOptions(fast=fast, noise_pa=sim.noise_pa, quantise=sim.quantise, seed=sim.seed, faults=faults)
        if motion is not None and motion != Held():
            raise ConfigError(cfg.path, "platform", "motion prescribes one strut's stroke: a platform's payload is "
                                                    "held (no motion, no excitation) or rides free (excitation, isolation)")
        if platform is None:
            raise ValueError(f"{cfg.path}: a platform rig's backend needs its platform (rtctl.assemble.platform_for)")
        rig, index = platform_rig(cfg, platform, p_init_pa, u_init_v, base if free else None)
        return PlatformBackend(io, rig, index, opts, platform_sensor_noise_of(cfg), held=not free)
    if cfg.platform is not None:
        raise ConfigError(cfg.path, "backend", "a platform rig runs on the sim only this far (backend: sim): the NI "
                                               "backend scans one strut's sensors")
    if cfg.backend == "sim":
        sim = cfg.sim or SimCfg()
        opts = SimOptions(fast=fast, noise_pa=sim.noise_pa, quantise=sim.quantise, seed=sim.seed, faults=faults,
                          sensor_noise=tuple(sensor_noise_of(cfg).items()))
        return SimBackend(io, sim_rig(cfg, motion, p_init_pa, u_init_v, free=free, base=base), opts)
    from hal.ni import NiBackend, NiOptions  # imports nidaqmx: only when asked for

    ni = cfg.ni
    # One AI range for the task: the narrowest that holds every sensor's output range.
    lows = [p.scaling.min_v for p in io.pressures] + [ch.min_v for _, ch in io.sensors()]
    highs = [p.scaling.max_v for p in io.pressures] + [ch.max_v for _, ch in io.sensors()]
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


def cascade_params(cfg: RigConfig, plans: dict[str, ChamberPlan], *, isolation=None, open_loop: bool = False) -> dict:
    """What :func:`rtctl.analysis.cascade.predict` needs of a run, as plain JSON (``cascade.json``).

    ``cfg`` is the rig as run (with the experiment's overrides), ``isolation`` the outer
    loop's :class:`rtctl.control.isolation.IsolationGains` (None: setpoints from profiles, or
    ``open_loop``: the valves held). Raises ValueError if the rig has no strut.
    """
    import dataclasses

    st = cfg.strut
    if st is None:
        raise ValueError(f"{cfg.path}: no strut block: nothing to predict")
    names = list(cfg.chambers)
    m = lambda a: [[float(x) for x in row] for row in np.atleast_2d(a)]
    chambers = {}
    for i, name in enumerate(names):
        geo, p = geometry_of(cfg, name), plans[name]
        d = p.design
        chambers[name] = {"index": i, "side": geo.side, "area_m2": geo.area_m2, "volume_m3": geo.volume_m3,
                          "p0_pa": p.model.work_point_pa, "K_pa_per_v": p.model.K_pa_per_v, "T_s": p.model.T_s,
                          "u0_v": p.model.u0_v,
                          "design": {"A": m(d.A), "B": m(d.B), "C": m(d.C), "km": m(d.km), "Psi": m(d.Psi),
                                     "Upsilon": m(d.Upsilon)}}
    sim = cfg.sim if cfg.backend == "sim" else None
    return {"strut": {"payload_kg": st.payload_kg, "damping_n_s_per_m": st.damping_n_s_per_m,
                      "gravity_m_s2": st.gravity_m_s2},
            "gas": {"n": cfg.gas.n, "p_a_pa": cfg.gas.atmosphere},
            "loop_rate_hz": cfg.loop.rate_hz,
            # the sim's spool lag; a rig's valve is not modelled (0) unless the config says
            "valve_time_constant_s": sim.valve_time_constant_s if sim else 0.0,
            "mpc": None if open_loop else {"period_s": cfg.mpc.period_s, "H": cfg.mpc.H},
            "isolation": dataclasses.asdict(isolation) if isolation is not None else None,
            "chambers": chambers}

"""A closed-loop harness of the platform before the run wiring: hal.platform's sim (config/
platform.yaml's struts, payload and chambers, as rtctl.platform.model has them), its sensors,
the real Controller (16 MPC pressure loops, staggered) and rtctl.control.platform_loops's
outer loop, ticked at 1 kHz on the sim's clock (the fast sim: no wall clock).

Shared by tests/test_platform_loops.py and benchmarks/bench_platform_loops.py. Not part of
rtctl: the backend's run (rtctl.assemble) builds the same parts from an experiment.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass, field
from pathlib import Path
from types import SimpleNamespace

import numpy as np

from hal.excitation import SixAxisMotion, axis_stream, band_random, random_design
from hal.platform import Payload, PlatformParameters, PlatformRig, PlatformSensors, PlatformStrut
from rtctl.control.platform_loops import PlatformGains, platform_outer_loop
from rtctl.control.pressure import Controller
from rtctl.plant import bleed_of, gas_of, plan, valve_of
from rtctl.platform.model import load_platform

ROOT = Path(__file__).resolve().parents[1]
PLATFORM_YAML = ROOT / "config" / "platform.yaml"
AXES = ("x", "y", "z", "rx", "ry", "rz")
#: the sensors' noise, 1 sigma, SI: config/sim.yaml's sim.sensor_noise (LVDT 0.002 mm, geophone 2e-5 m/s)
NOISE = {"stroke": 2e-6, "payload_velocity": 2e-5}
PRESSURE_NOISE_PA = 150.0           # config/platform.yaml's sim.noise_pa


@functools.lru_cache(maxsize=2)
def platform(path: str = str(PLATFORM_YAML)):
    """(cfg, pf, plans) of a platform rig config, loaded once."""
    cfg, pf = load_platform(path)
    return cfg, pf, plan(cfg)


@dataclass
class PlatformSampleLike:
    """The fields of hal.interface's PlatformSample the outer loop and the Controller read."""

    n: int
    chambers: int
    t_s: float = 0.0
    scan: int = 0
    velocity_m_s: float = math.nan
    payload_velocity_m_s: float = math.nan
    payload_accel_m_s2: float = math.nan
    base_accel_m_s2: float = math.nan
    stroke_m: float = math.nan
    pressures_pa: list = field(default_factory=list)
    strut_stroke_m: list = field(default_factory=list)
    strut_velocity_m_s: list = field(default_factory=list)

    def __post_init__(self) -> None:
        self.pressures_pa = [0.0] * self.chambers
        self.strut_stroke_m = [0.0] * self.n
        self.strut_velocity_m_s = [0.0] * self.n


def six_axis_random(rms_m_s2: float, rms_rad_s2: float, band_hz=(0.3, 30.0), duration_s: float = 60.0, *,
                    seed: int = 7, step_s: float = 5e-4, ramp_s: float = 1.0) -> SixAxisMotion:
    """Uncorrelated band-limited random base motion on all six axes (hal.excitation's)."""
    design = random_design(band_hz, step_s)
    comps = []
    for k, name in enumerate(AXES):
        rms = rms_m_s2 if k < 3 else rms_rad_s2
        comps.append((name, band_random(rms, band_hz, duration_s, seed=axis_stream(seed, k), step_s=step_s,
                                        ramp_s=ramp_s, design=design)))
    return SixAxisMotion(comps, "random")


def gains(mode: str = "modal", active: bool = True, **kw) -> PlatformGains:
    """The outer loop's gains as an experiment resolves them (defaults: the module's)."""
    return PlatformGains(active=active, mode=mode, **kw)


class Harness:
    """The platform in closed loop on the fast sim, one tick per :meth:`tick`."""

    def __init__(self, gains: PlatformGains, *, base=None, faults=(), seed: int = 1, noise=NOISE,
                 stagger: bool = True, sensor_models=None) -> None:
        cfg, pf, plans = platform()
        self.cfg, self.pf, self.plans = cfg, pf, plans
        names = list(cfg.chambers)
        self.names = names
        n = len(pf.names)
        valve, bleed = valve_of(cfg), bleed_of(cfg)
        struts = tuple(PlatformStrut(pf.names[i], pf.geometry[i][0], pf.geometry[i][1], valve, valve, bleed,
                                     float(pf.damping_n_s_per_m[i]), float(pf.stroke_limit_m[i]),
                                     float(pf.end_stop_stiffness_n_per_m[i]), float(pf.end_stop_damping_n_s_per_m[i]))
                       for i in range(n))
        self.il = [names.index(lo) for lo, _ in pf.chambers]
        self.iu = [names.index(up) for _, up in pf.chambers]
        u0 = np.array([[plans[lo].model.u0_v for lo, _ in pf.chambers], [plans[up].model.u0_v for _, up in pf.chambers]])
        params = PlatformParameters(pf.base, pf.top, struts, Payload(pf.mass_kg, pf.inertia_kg_m2, pf.com),
                                    gas_of(cfg), pf.work_points_pa.T.copy(), u0, g=pf.g)
        self.rig = PlatformRig(params, step_s=cfg.sim.step_s, valve_time_constant_s=cfg.sim.valve_time_constant_s,
                               base=base, sensors=sensor_models)
        self.sensors = PlatformSensors(self.rig, noise=dict(noise), seed=seed, faults=tuple(faults))
        margin = 0.3 * 98066.5
        exp = SimpleNamespace(rig=cfg, isolation=gains,
                              setpoint_range_pa=(cfg.limits.min_pressure + margin, cfg.limits.max_pressure - margin))
        self.outer = platform_outer_loop(exp, plans, pf)
        dt = 1.0 / cfg.loop.rate_hz
        self.dt = dt
        self.ctl = Controller([plans[c] for c in names], [None] * len(names), [cfg.chambers[c].limits_v for c in names],
                              ticks_per_mpc=round(cfg.mpc.period_s / dt), loop_period_s=dt, H=cfg.mpc.H,
                              du_max=cfg.mpc.max_move_v, velocity_compensation=False, outer=self.outer,
                              stagger=stagger)
        self.sample = PlatformSampleLike(n, len(names))
        self.rng = np.random.default_rng(seed)
        self.k = 0
        self._read()
        self.ctl.start(self.sample, [float(u0[0 if c.endswith("lower") else 1][0]) for c in names])
        self.applied = self.ctl.commands_v

    def _read(self) -> None:
        s, rig = self.sample, self.rig
        r = self.sensors.read()
        s.strut_stroke_m[:] = r["stroke"].tolist()
        s.strut_velocity_m_s[:] = r["payload_velocity"].tolist()
        p = rig.p
        noise = self.rng.standard_normal(2 * rig.n) * PRESSURE_NOISE_PA
        for i in range(rig.n):
            s.pressures_pa[self.il[i]] = float(p[0, i]) + noise[i]
            s.pressures_pa[self.iu[i]] = float(p[1, i]) + noise[rig.n + i]
        s.t_s, s.scan = rig.t, self.k

    def tick(self) -> None:
        """One loop period: the controller's commands to the valves, the plant a period on, read."""
        u = self.ctl.compute(self.k, self.sample)
        cmd = self.rig.u_cmd
        for i in range(self.rig.n):
            cmd[0, i] = u[self.il[i]]
            cmd[1, i] = u[self.iu[i]]
        self.rig.advance(self.dt)
        self.k += 1
        self._read()

    def pressures(self) -> np.ndarray:
        """The chambers' pressures now, (2, n) Pa abs (row 0 lower)."""
        return self.rig.p.copy()

    def accelerations(self) -> tuple[np.ndarray, np.ndarray]:
        """(base, payload) six-axis accelerations at the platform's point (the centre of
        mass), m/s^2 and rad/s^2, from the sim's truth (small motion: a_P = a_o + alpha x P)."""
        rig, P = self.rig, self.pf.point
        ba = rig.base_acc
        base = np.concatenate([ba[:3] + np.cross(ba[3:], P), ba[3:]])
        pay = np.concatenate([rig.a, rig.alpha])
        return base, pay

    def run(self, seconds: float, every: int = 1, record=None) -> dict:
        """Tick for ``seconds``; every ``every`` ticks record the accelerations, pose, strokes,
        pressures (and ``record(self)``'s value). Returns the records as arrays."""
        out: dict[str, list] = {"base": [], "payload": [], "pose": [], "stroke": [], "p": [], "extra": []}
        for _ in range(int(round(seconds / self.dt))):
            self.tick()
            if self.k % every == 0:
                b, a = self.accelerations()
                out["base"].append(b)
                out["payload"].append(a)
                out["pose"].append(self.rig.pose())
                out["stroke"].append(self.rig.stroke_m.copy())
                out["p"].append(self.rig.p.copy())
                if record is not None:
                    out["extra"].append(record(self))
        return {k: np.array(v) for k, v in out.items()}


def frobenius_db(base: np.ndarray, payload: np.ndarray, fs_hz: float, segment_s: float = 10.0):
    """A quick multi-input H1 of the run (T = S_yx S_xx^-1, Welch, Hann, half overlap) and
    20 log10(||T||_F / sqrt 6) per frequency: (f, db, T). The harness's own estimate (the
    run's is rtctl.analysis.transmissibility6)."""
    from scipy.signal import csd

    nper = int(segment_s * fs_hz)
    f, _ = csd(base[:, 0], base[:, 0], fs=fs_hz, nperseg=nper)
    Sxx = np.empty((len(f), 6, 6), complex)
    Syx = np.empty((len(f), 6, 6), complex)
    for i in range(6):
        for j in range(6):
            Sxx[:, i, j] = csd(base[:, j], base[:, i], fs=fs_hz, nperseg=nper)[1]     # E[x_i x_j*]
            Syx[:, i, j] = csd(base[:, j], payload[:, i], fs=fs_hz, nperseg=nper)[1]  # E[y_i x_j*]
    T = np.einsum("fij,fjk->fik", Syx, np.linalg.inv(Sxx))
    fro = np.sqrt(np.sum(np.abs(T) ** 2, axis=(1, 2)) / 6.0)
    return f, 20.0 * np.log10(fro), T

"""``rtctl sweep``: the paper's Figs. 7 and 8 on the sim, in parallel over the CPU cores.

For every point of a grid of predictive horizons Hp and forgetting factors alpha (Eq. 36,
Hu fixed), the experiment runs on the sim in fast mode with ``mpc.Hp``, ``mpc.Hu`` and
``mpc.alpha`` overridden, and the Euclidean norm of its tracking error is computed::

    ||y - y0||_2 = sqrt(sum_k (p(k Ts) - r(k Ts))^2)      Pa, per chamber

sampled at the MPC period Ts (the instants at which the law measures y and that its
prediction and cost, Eqs. 19-36, are written for; the paper's own simulation is
discrete-time at Ts), over every tick the loop ran (``starting`` and ``running``). The
total is the norm of all chambers' errors together, sqrt(sum over chambers of norm^2);
the best alpha of each Hp (Fig. 8) is the argmin of the total. Sampling every 1 ms tick
instead gives 7-8 times the value (sqrt(Ts / tick) = 7, plus the error between MPC
updates) and the same trend, its best alphas one 0.05 grid step lower; but it depends on
the loop rate and weighs the sensor noise 50 times more than the law itself sees it.

Each point goes through the same schema path as a user's override (``validate`` then
``resolve``), so an impossible point (Hu > Hp, ...) is an *invalid* row; a point whose
nominal closed loop is unstable (``MpcDesign.stable`` False) is not run; a run that trips
a fault is a *fault* row. Those rows have no norm (``inf`` in the CSV, ``null`` in JSON)
and say why. Runs are seeded and on simulated time, so the results do not depend on the
number of workers.

``--preview`` matters for Fig. 8, so it defaults to ``full``. With the shipped sim's
``preview_steps: 1`` (``--preview config``) the norm falls
monotonically with alpha to a plateau (the alpha -> inf limit of the law), so the argmin
lies on the plateau, a few Pa deep. With ``--preview full`` (the setpoint known over all of
Hp, the paper's Eq. 37) large alphas swing the law ahead of a step, each Hp has a minimum,
and it moves to smaller alpha as Hp grows, as the paper's Fig. 8 says.

Two engines give the same numbers, bit for bit (tests/test_sweep.py):

- ``points``: each point is the tick of ``rtctl run --sim --fast`` (``rtctl.runtime.loop.Loop``
  with the controller and safety of ``rtctl.run``), with an in-memory collector in place of
  the TDMS recorder; the points spread over worker processes.
- ``lockstep`` (the default): the points that share one plant (a sim rig, the piston held
  or driven, no injected faults, the gain law of the profiles) step together: their
  chambers as arrays on :class:`hal.sim.LockstepSim` (Eqs. 5-13 in the array forms of
  :mod:`hal.physics`), each point's own ``Controller`` at its MPC steps, the tick's
  feed-forward, clipping and safety checks as arrays. A point a safety check could trip on
  (or one that cannot join: a free payload, faults, the QP or the cascade) runs on its own
  as in ``points``, so its row (and fault) is that engine's. About 6 times faster on 2 cores
  for the 200-point default grid (benchmarks/bench_sweep.py: 24.8 s -> 4.0 s). An
  experiment that cannot run in lockstep at all runs as ``points``.

Not real-time: a batch tool.
"""

from __future__ import annotations

import argparse
import array
import csv
import dataclasses
import functools
import json
import math
import multiprocessing
import os
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

# Only what rtctl.cli loads anyway: building the CLI's parser imports this module. The
# loop, the controller and the sim (numpy, scipy) are imported where a sweep needs them.
from rtctl.config import ConfigError, load_rig, load_yaml, validate

if TYPE_CHECKING:
    from rtctl.config import RigConfig

__all__ = ["SweepSpec", "add_arguments", "sweep_main", "prepare_sweep", "run_sweep", "run_point",
           "best_alpha", "write_outputs", "parse_hp", "parse_alpha", "parse_preview", "main"]

WHERE = "rtctl sweep"
DEFAULT_HP = "8,10,12,14,16"
DEFAULT_ALPHA = "1.0:3.0:40"
DEFAULT_EXPERIMENT = "fig10_alpha21.yaml"   # hold at the work point, then a 0.2 kgf/cm2 step at 2 s
NORM_SAMPLING = "every MPC period (Ts), ticks in the starting and running states"
NORM_TOTAL = "sqrt(sum over chambers of norm^2)"

#: The fewest points worth a process of their own in lockstep: a tick of the grid costs
#: mostly numpy's per-call overhead, so 200 points cost little more than 100, while a
#: spawned worker's start (an interpreter importing numpy, scipy, pydantic) costs about as
#: much as 100 points (measured on 2 cores: the 200-point grid 3.1 s in one process, 3.3-4.1 s
#: split over two).
LOCKSTEP_MIN_POINTS = 150


@dataclass(frozen=True)
class SweepSpec:
    """A validated sweep: the files, the grid and how to run it."""

    rig_path: str
    exp_path: str
    hp: tuple[int, ...]
    alpha: tuple[float, ...]
    hu: int
    preview: str | int          # 'config' (the experiment's or rig's), 'full' (= Hp), or steps
    duration_s: float
    workers: int
    chambers: tuple[str, ...]
    engine: str = "lockstep"    # 'lockstep' (the grid as arrays) or 'points' (one loop per point)
    lockstep_refused: str | None = None   # why the experiment cannot run in lockstep (lockstep_reason)


# --------------------------------------------------------------------------- arguments
def add_arguments(p: argparse.ArgumentParser) -> None:
    """The options of ``rtctl sweep``; values are parsed by :func:`prepare_sweep` (one-line errors)."""
    p.add_argument("--config", metavar="RIG", help="sim rig config (default: the built-in sim)")
    p.add_argument("--experiment", metavar="FILE",
                   help=f"experiment whose mpc is overridden (default: the built-in {DEFAULT_EXPERIMENT})")
    p.add_argument("--hp", default=DEFAULT_HP, metavar="LIST", help=f"predictive horizons (default {DEFAULT_HP})")
    p.add_argument("--alpha", default=DEFAULT_ALPHA, metavar="GRID",
                   help=f"forgetting factors: start:stop:count or a list (default {DEFAULT_ALPHA})")
    p.add_argument("--hu", default="3", metavar="N", help="control horizon (default 3)")
    p.add_argument("--preview", default="full", metavar="P",
                   help="setpoint lookahead (Eq. 37): 'full' (= Hp, the paper's command horizon generator: "
                        "the default, as Figs. 7-8 need it), 'config' (the experiment's or rig's "
                        "mpc.preview_steps) or a number of MPC steps")
    p.add_argument("--duration", default="5", metavar="S", help="seconds of each run (default 5)")
    p.add_argument("--workers", default=None, metavar="N",
                   help=f"processes, at most (default: the number of CPUs); in lockstep one per "
                        f"{LOCKSTEP_MIN_POINTS} points, as a process's start costs about as much as 100 points")
    p.add_argument("--engine", default="lockstep", metavar="E",
                   help="'lockstep' (default: each worker steps its points together, as arrays) or 'points' "
                        "(each point its own loop, as rtctl run --sim --fast); the numbers are the same")
    p.add_argument("--out", metavar="DIR", help="output folder (default runs/<UTC time>-sweep)")
    p.add_argument("--json", action="store_true", help="print sweep.json instead of the table")


def _bad(option: str, message: str) -> ConfigError:
    return ConfigError(WHERE, option, message)


def _int(option: str, text: str, lo: int) -> int:
    try:
        v = int(str(text).strip())
    except ValueError:
        raise _bad(option, f"must be an integer, got {text!r}") from None
    if v < lo:
        raise _bad(option, f"must be >= {lo}, got {v}")
    return v


def _float(option: str, text: str) -> float:
    try:
        v = float(str(text).strip())
    except ValueError:
        raise _bad(option, f"must be a number, got {text!r}") from None
    if not math.isfinite(v):
        raise _bad(option, f"must be a finite number, got {text!r}")
    return v


def parse_hp(text: str) -> tuple[int, ...]:
    """'8,10,12' -> (8, 10, 12): distinct integers >= 1. Raises ConfigError."""
    items = [s for s in str(text).split(",")]
    if not items or any(not s.strip() for s in items):
        raise _bad("--hp", f"must be a comma-separated list of integers, got {text!r}")
    hp = tuple(_int("--hp", s, 1) for s in items)
    if len(set(hp)) != len(hp):
        raise _bad("--hp", f"lists a horizon twice: {text!r}")
    return hp


def parse_alpha(text: str) -> tuple[float, ...]:
    """'1:3:40' (start:stop:count, both ends included) or '1.5,2.1' -> alphas > 0. Raises ConfigError."""
    text = str(text)
    if ":" in text:
        parts = text.split(":")
        if len(parts) != 3:
            raise _bad("--alpha", f"must be start:stop:count or a comma-separated list, got {text!r}")
        start, stop = _float("--alpha", parts[0]), _float("--alpha", parts[1])
        count = _int("--alpha", parts[2], 1)
        if stop < start or (count == 1 and stop != start) or (count > 1 and stop == start):
            raise _bad("--alpha", f"start:stop:count needs start < stop and count >= 2 "
                                  f"(or start = stop and count 1), got {text!r}")
        # 12 significant digits: 1.0:1.6:4 gives 1.4, as a user would write it, not 1.4000000000000001
        step = (stop - start) / (count - 1) if count > 1 else 0.0
        values = tuple(float(f"{start + i * step:.12g}") for i in range(count))
    else:
        items = text.split(",")
        if any(not s.strip() for s in items):
            raise _bad("--alpha", f"must be start:stop:count or a comma-separated list, got {text!r}")
        values = tuple(_float("--alpha", s) for s in items)
        if len(set(values)) != len(values):
            raise _bad("--alpha", f"lists a value twice: {text!r}")
    bad = [a for a in values if not a > 0]
    if bad:
        raise _bad("--alpha", f"must be > 0 (Eq. 36's forgetting factor), got {bad[0]:g}")
    return values


def _with_mpc(data: dict, Hp: int, Hu: int, alpha: float, preview: str | int = "config") -> dict:
    """The experiment's data with mpc.Hp, Hu, alpha (and preview_steps) set, as a user would write them."""
    out = dict(data)
    out["mpc"] = {**(data.get("mpc") or {}), "Hp": int(Hp), "Hu": int(Hu), "alpha": float(alpha)}
    if preview != "config":
        out["mpc"]["preview_steps"] = int(Hp) if preview == "full" else int(preview)
    return out


def parse_preview(text: str) -> str | int:
    """'config', 'full' or a whole number of MPC steps >= 0. Raises ConfigError."""
    t = str(text).strip()
    if t in ("config", "full"):
        return t
    try:
        return _int("--preview", t, 0)
    except ConfigError:
        raise _bad("--preview", f"must be 'config', 'full' or a whole number of MPC steps >= 0, "
                                f"got {text!r}") from None


def prepare_sweep(args: argparse.Namespace) -> SweepSpec:
    """Check every argument and the files before any process starts. Raises ConfigError (exit 2)."""
    from rtctl.experiment import Experiment, default_paths, resolve

    hp, alpha = parse_hp(args.hp), parse_alpha(args.alpha)
    hu = _int("--hu", args.hu, 1)
    preview = parse_preview(args.preview)
    duration = _float("--duration", args.duration)
    if not duration > 0:
        raise _bad("--duration", f"must be a positive number of seconds, got {args.duration!r}")
    workers = (os.cpu_count() or 1) if args.workers is None else _int("--workers", args.workers, 1)
    rig_path = Path(args.config) if args.config else default_paths()[0]
    rig = load_rig(rig_path)
    if rig.backend != "sim":
        raise ConfigError(rig_path, "backend", f"rtctl sweep runs on simulated time: needs a sim rig config, "
                                               f"this one is {rig.backend!r}")
    exp_path = Path(args.experiment) if args.experiment else default_paths()[1].parent / DEFAULT_EXPERIMENT
    data, node = load_yaml(exp_path)
    if not isinstance(data, dict) or data.get("kind") != "experiment":
        got = data.get("kind") if isinstance(data, dict) else type(data).__name__
        raise ConfigError(exp_path, "kind", f"expected an experiment (kind: experiment), got {got!r}")
    # Whatever fails with the widest horizon and Hu 1 is the experiment's fault, not the grid's.
    spec = validate(_with_mpc(data, max(hp), 1, alpha[0], preview), Experiment, exp_path, node,
                    {"p_atm": rig.gas.atmosphere})
    exp = resolve(spec, rig, exp_path, node)
    engine = str(getattr(args, "engine", "lockstep")).strip()
    if engine not in ("lockstep", "points"):
        raise _bad("--engine", f"must be 'lockstep' or 'points', got {engine!r}")
    return SweepSpec(str(rig_path), str(exp_path), hp, alpha, hu, preview, duration, workers, tuple(rig.chambers),
                     engine, lockstep_reason(exp))


# --------------------------------------------------------------------------- one point
class _Collector:
    """The loop's recorder for a sweep: tick, state, setpoint and pressure of each chamber per
    row, into one array allocated at construction; rows past its end are ignored.
    :meth:`record` is real-time safe."""

    error = None

    def __init__(self, chambers, rows: int) -> None:
        from rtctl.runtime.record import columns_for

        cols = columns_for(chambers)
        self._src = [cols.index("tick"), cols.index("state")]
        for c in chambers:
            self._src += [cols.index(f"{c}.setpoint_pa"), cols.index(f"{c}.pressure_pa")]
        self.width, self.capacity, self.rows = len(self._src), int(rows), 0
        self._buf = array.array("d", bytes(8 * self.width * self.capacity))

    def record(self, values) -> None:
        k = self.rows
        if k >= self.capacity:
            return
        buf, b = self._buf, k * self.width
        for j, i in enumerate(self._src):
            buf[b + j] = values[i]
        self.rows = k + 1

    def norms(self, every: int) -> list[float]:
        """||p - r||_2 of each chamber over the rows of every ``every``-th tick while the loop
        was starting or running (Pa). Not real-time safe (after the run)."""
        from rtctl.runtime.record import STATE_CODES

        buf, w, n, running = self._buf, self.width, (self.width - 2) // 2, STATE_CODES["running"]
        sums = [0.0] * n
        for b in range(0, self.rows * w, w):
            if buf[b + 1] <= running and int(buf[b]) % every == 0:
                for i in range(n):
                    e = buf[b + 3 + 2 * i] - buf[b + 2 + 2 * i]
                    sums[i] += e * e
        return [math.sqrt(x) for x in sums]


def _prepare(rig: RigConfig, data: dict, node, exp_path: str | Path, Hp: int, Hu: int, alpha: float,
             preview: str | int):
    """A point's row, its resolved experiment and plans: validated as a user's override
    and designed. The experiment is None when the row already says why it is not run
    (invalid, or its nominal closed loop unstable). Not real-time."""
    from rtctl.experiment import Experiment, resolve
    from rtctl.plant import plan

    names = list(rig.chambers)
    row = {"Hp": int(Hp), "Hu": int(Hu), "alpha": float(alpha), "preview_steps": None,
           "norm_pa": {n: None for n in names},
           "norm_total_pa": None, "stable": None, "fault": None, "run_s": 0.0}
    try:
        spec = validate(_with_mpc(data, Hp, Hu, alpha, preview), Experiment, exp_path, node,
                        {"p_atm": rig.gas.atmosphere})
        exp = resolve(spec, rig, exp_path, node)
        row["preview_steps"] = exp.rig.mpc.preview_steps
        plans = plan(exp.rig)
    except ConfigError as exc:
        row["fault"] = f"invalid: {exc.path}: {exc.message}" if exc.path else f"invalid: {exc}"
        return row, None, None
    row["stable"] = stable = all(plans[n].design.stable for n in names)
    if not stable:
        radius = max(max(abs(z) for z in plans[n].design.poles) for n in names)
        row["fault"] = f"unstable: nominal closed-loop pole radius {radius:.4f} (not run)"
        return row, None, None
    return row, exp, plans


def run_point(rig: RigConfig, data: dict, node, exp_path: str | Path, Hp: int, Hu: int, alpha: float,
              duration_s: float, preview: str | int = "config") -> dict:
    """One grid point on its own: validate the override, design, run on the fast sim, take the norms.

    Returns a row: ``Hp``, ``Hu``, ``alpha``, ``preview_steps`` (None if invalid),
    ``norm_pa`` (per chamber), ``norm_total_pa`` (None unless the run completed), ``stable``
    (None if invalid), ``fault`` (None, or ``'invalid: ...'``, ``'unstable: ...'``,
    ``'<fault kind>: <cause>'``) and ``run_s``. Not real-time (it runs a loop).
    """
    t0 = time.perf_counter()
    row, exp, plans = _prepare(rig, data, node, exp_path, Hp, Hu, alpha, preview)
    if exp is not None:
        try:
            _run(exp, plans, list(rig.chambers), duration_s, row)
        except Exception as exc:  # one broken point must not end the sweep: its row says why
            row["fault"] = f"error: {exc.__class__.__name__}: {exc}"
    row["run_s"] = time.perf_counter() - t0
    return row


def _run(exp, plans: dict, names: list, duration_s: float, row: dict) -> None:
    from rtctl.assemble import backend_for, controller_for, safety_for
    from rtctl.runtime.loop import Loop, LoopSettings

    cfg = exp.rig
    backend = backend_for(exp, plans, fast=True)
    period = 1.0 / cfg.loop.rate_hz
    ctl = controller_for(exp, plans)
    safety = safety_for(cfg)
    rec = _Collector(names, int(math.ceil(duration_s * cfg.loop.rate_hz)) + 2)
    # The vent lasts one tick (vent_timeout_s = one period): the sim is thrown away after.
    loop = Loop(backend, ctl, safety, rec, LoopSettings(
        rate_hz=cfg.loop.rate_hz, duration_s=duration_s, spin_s=0.0, priority=0, cpu=None, lock_memory=False,
        vent_until_pa=cfg.safety.vent_until, vent_timeout_s=period))
    backend.open()
    try:
        loop.run()
    finally:
        backend.close()
    if safety.fault is not None:
        f = safety.fault
        row["fault"] = f"{f.kind}: {f.cause} (at {f.t_s:.3f} s)"
        return
    if loop.end_reason != "completed":
        row["fault"] = f"ended: {loop.end_reason}"
        return
    _set_norms(row, names, rec.norms(round(cfg.mpc.period_s / period)))   # sampled at the MPC period


def _set_norms(row: dict, names: list, norms: list[float]) -> None:
    """A completed point's norms into its row: per chamber, and the total (``NORM_TOTAL``)."""
    row["norm_pa"] = dict(zip(names, norms))
    row["norm_total_pa"] = math.sqrt(sum(v * v for v in norms))


# --------------------------------------------------------------------------- lockstep
def lockstep_reason(exp) -> str | None:
    """Why a point cannot run in lockstep with others (then it runs on its own), or None:
    the grid's points must share one plant that their valves alone tell apart."""
    cfg = exp.rig
    if cfg.backend != "sim":
        return "not a sim rig"
    if exp.free:
        return "a free payload (its motion depends on the valves)"
    if exp.faults:
        return "injected faults"
    if exp.open_loop or exp.isolation is not None:
        return "no MPC of the profiles (open loop or the cascade)"
    if cfg.mpc.solver != "gain" or cfg.mpc.stagger:
        return "mpc.solver qp or mpc.stagger"
    return None


def run_lockstep(items: list[tuple[dict, object, dict]], duration_s: float) -> list[tuple[dict, object, dict]]:
    """Run many designed points (``(row, experiment, plans)`` of :func:`_prepare`) as one
    grid: their rigs in lockstep on :class:`hal.sim.LockstepSim`, each point's own
    :class:`~rtctl.control.pressure.Controller` (built as ``rtctl run`` builds it) stepping
    at its MPC steps, the per-tick part (velocity feed-forward, clipping, the safety checks)
    as arrays. Fills each row's norms and returns the items of the points that must run on
    their own instead (:func:`_run`): those a safety check could trip on. A point's numbers
    are those of its own run, bit for bit (tests/test_sweep.py). Not real-time."""
    import numpy as np

    from hal.interface import Sample
    from hal.sim import LockstepSim
    from rtctl.assemble import backend_for, controller_for, safety_for

    rows = [r for r, _, _ in items]
    exp0, plans0 = items[0][1], items[0][2]
    cfg, names = exp0.rig, list(exp0.rig.chambers)
    P, nc = len(items), len(names)
    period = 1.0 / cfg.loop.rate_hz
    every = round(cfg.mpc.period_s / period)
    backend = backend_for(exp0, plans0, fast=True)
    ctls = [controller_for(exp, plans) for _, exp, plans in items]
    safety = safety_for(cfg)           # its limits and ranges; the strut's shared sensors go through it
    lim = safety.lim
    full = lambda xs: np.tile(np.array(xs, dtype=float), (P, 1))   # (points, chambers): no broadcasting per tick
    y_lo = full(np.maximum([a for a, _ in safety.ranges_pa], lim.min_pa))
    y_hi = full(np.minimum([b for _, b in safety.ranges_pa], lim.max_pa))
    slack = full(safety.slack_pa)
    vlo, vhi = full([a for a, _ in safety.valve_ranges_v]), full([b for _, b in safety.valve_ranges_v])
    clo, chi = full([a for a, _ in safety.command_limits_v]), full([b for _, b in safety.command_limits_v])
    u_lo_lim, u_hi_lim = full([lo for lo, _ in ctls[0].limits]), full([hi for _, hi in ctls[0].limits])
    vel_gain = np.array([c.vel_gain for c in ctls])
    profiles = ctls[0].profiles
    trip = np.zeros(P, dtype=bool)                       # a check could trip: the point runs on its own
    sums = np.zeros((P, nc))
    last = np.full((P, nc), np.nan)
    changed_t = np.zeros((P, nc))
    u_min_seen = np.full((P, nc), np.inf)
    u_max_seen = np.full((P, nc), -np.inf)
    off_since = np.full((P, nc), np.nan)
    u_mpc = np.zeros((P, nc))
    sp = np.zeros((P, nc))                               # every point's setpoints (the same profiles)
    samples = [Sample(pressures_pa=[math.nan] * nc) for _ in range(P)]
    backend.open()
    try:
        backend.start()
        sim = LockstepSim(backend, P)
        shared = sim.sample
        applied = sim.u_cmd.copy()
        t_prev, next_due, k = math.nan, 0, 0
        while True:
            y = sim.read()
            t, k = shared.t_s, shared.scan
            if k == 0:                                   # the loop's first scan starts every controller
                for j, c in enumerate(ctls):
                    _point_sample(samples[j], shared, y[j])
                    c.start(samples[j], applied[j].tolist())
                    u_mpc[j] = c.u_mpc
            # Safety.check_sample: range, limits (a reading on a bound is taken as a trip:
            # Safety trips at the sensor's rails, so this is never less strict), rate, and a
            # reading stuck while its valve moves
            bad = ~((y > y_lo) & (y < y_hi))
            dt = t - t_prev
            if dt > 0:
                bad |= (last == last) & (np.abs(y - last) > lim.max_rate_pa_per_s * max(dt, period) + slack)
            moved = y != last
            last = np.where(moved, y, last)
            changed_t = np.where(moved, t, changed_t)
            u_min_seen = np.where(moved, applied, np.minimum(u_min_seen, applied))
            u_max_seen = np.where(moved, applied, np.maximum(u_max_seen, applied))
            bad |= ~moved & (t - changed_t >= lim.stuck_time_s) & (u_max_seen - u_min_seen >= lim.stuck_valve_move_v)
            if safety.stroke_range_m is not None and not safety.check_stroke(k, t, shared.stroke_m):
                trip[:] = True                           # the stroke is every point's: each runs on its own
            t_prev = t
            if k * period >= duration_s:                 # the experiment's end: this tick is not computed
                trip |= bad.any(axis=1)
                break
            tc = k * period                              # the controller's time (Controller.compute)
            sp_now = [prof.value(tc) for prof in profiles]
            sp[:] = sp_now
            if k >= next_due:                            # MPC steps: each point's own controller
                next_due = math.inf
                for j, c in enumerate(ctls):
                    if trip[j]:
                        continue
                    _point_sample(samples[j], shared, y[j])
                    c.compute(k, samples[j])
                    u_mpc[j] = c.u_mpc
                    next_due = min(next_due, min(c._next))
                    if c.setpoint_pa != sp_now:
                        trip[j] = True                   # (profiles differ between points: not one grid)
            v = shared.velocity_m_s
            ff = vel_gain * v if v == v and abs(v) != math.inf else np.zeros_like(vel_gain)
            u = u_mpc + ff
            u = np.where(u < u_lo_lim, u_lo_lim, np.where(u > u_hi_lim, u_hi_lim, u))
            # Safety.check_commands and check_tracking
            bad |= ~((vlo <= u) & (u <= vhi))
            err = sp - y
            off = (((u >= chi) & (err > 0)) | ((u <= clo) & (err < 0))) & (np.abs(err) > lim.tracking_error_pa)
            bad |= off & (off_since == off_since) & (t - off_since >= lim.tracking_time_s)
            off_since = np.where(off, np.where(off_since == off_since, off_since, t), np.nan)
            trip |= bad.any(axis=1)
            if trip.all():                               # every point runs on its own: stop here
                break
            sim.write(u)
            applied = u
            if k % every == 0:                           # _Collector.norms: sampled at the MPC period
                e = y - sp
                sums += e * e
    finally:
        backend.close()
    for j, r in enumerate(rows):
        if not trip[j]:
            _set_norms(r, names, [math.sqrt(x) for x in sums[j].tolist()])
    return [it for j, it in enumerate(items) if trip[j]]


def _point_sample(s, shared, pressures) -> None:
    """One point's Sample: its own pressures, every other field the shared scan's."""
    from hal.interface import Sample

    for name in _shared_fields(Sample):
        setattr(s, name, getattr(shared, name))
    s.pressures_pa[:] = pressures.tolist()


@functools.cache
def _shared_fields(cls) -> tuple[str, ...]:
    """A Sample's fields but the pressures: the time, the scan and the strut's sensors."""
    return tuple(f.name for f in dataclasses.fields(cls) if f.name != "pressures_pa")


# --------------------------------------------------------------------------- the grid
_WORKER: dict = {}


#: One BLAS thread per worker: the designs' matrices are tiny, and OpenBLAS's idle threads
#: spin, so with one worker per core each worker's BLAS threads took the other's core
#: (measured on 2 cores: 2 workers 1.02x faster than 1 without this, 1.96x with it).
BLAS_ENV = ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS")


def _init_worker(rig_path: str, exp_path: str) -> None:
    """Once per process: one BLAS thread (before numpy loads), then parse the rig and the
    experiment (already validated by the parent)."""
    if "numpy" not in sys.modules:  # spawn: a fresh interpreter, nothing numeric loaded yet
        for k in BLAS_ENV:
            os.environ[k] = "1"
    data, node = load_yaml(exp_path)
    _WORKER.update(rig=load_rig(rig_path), data=data, node=node, exp_path=Path(exp_path))


def _run_chunk(points: list[tuple[int, int, float]], duration_s: float, preview: str | int) -> list[dict]:
    w = _WORKER
    return [run_point(w["rig"], w["data"], w["node"], w["exp_path"], hp, hu, a, duration_s, preview)
            for hp, hu, a in points]


def _lockstep_chunk(points: list[tuple[int, int, float]], duration_s: float, preview: str | int) -> list[dict]:
    """A worker's share of the grid in lockstep (:func:`run_lockstep`); the points that cannot
    join it, or that a safety check could trip on, run on their own (:func:`_run`)."""
    w = _WORKER
    t0 = time.perf_counter()
    prepared = [_prepare(w["rig"], w["data"], w["node"], w["exp_path"], hp, hu, a, preview) for hp, hu, a in points]
    runnable = [it for it in prepared if it[1] is not None]
    together, alone = [], []
    for it in runnable:
        ref = (together or [it])[0]
        same = all(it[2][n].model.work_point_pa == ref[2][n].model.work_point_pa
                   and it[2][n].model.u0_v == ref[2][n].model.u0_v for n in it[2])
        (together if lockstep_reason(it[1]) is None and same else alone).append(it)
    if together:
        try:
            alone += run_lockstep(together, duration_s)
        except Exception:   # one broken point must not end the sweep: each runs on its own, its row says why
            for row, _, _ in together:
                row["norm_pa"], row["norm_total_pa"] = {n: None for n in row["norm_pa"]}, None
            alone += together
    names = list(w["rig"].chambers)
    for row, exp, plans in alone:
        try:
            _run(exp, plans, names, duration_s, row)
        except Exception as exc:  # one broken point must not end the sweep: its row says why
            row["fault"] = f"error: {exc.__class__.__name__}: {exc}"
        row["alone"] = True
    share = (time.perf_counter() - t0) / max(1, len(prepared))
    for row, _, _ in prepared:
        row["run_s"] = share
    return [row for row, _, _ in prepared]


def _chunks(points: list, workers: int, engine: str = "points") -> list[list]:
    """``points``: about four chunks per worker (small per-task overhead, and the load still
    balances); ``lockstep``: one grid per worker, none under :data:`LOCKSTEP_MIN_POINTS`."""
    if engine == "lockstep":
        workers = max(1, min(workers, len(points) // LOCKSTEP_MIN_POINTS))
        size = max(1, math.ceil(len(points) / workers))
    else:
        size = max(1, math.ceil(len(points) / (4 * workers)))
    return [points[i:i + size] for i in range(0, len(points), size)]


def _lockstep_grid(spec: SweepSpec, chunks: list[list]) -> list[dict]:
    """One lockstep grid per chunk: the first in this process, the others in spawned workers
    meanwhile (a worker's start, an interpreter importing numpy and scipy, costs about as
    much CPU as a hundred points in lockstep). Rows in grid order."""
    if len(chunks) == 1:
        _init_worker(spec.rig_path, spec.exp_path)
        return _lockstep_chunk(chunks[0], spec.duration_s, spec.preview)
    # spawn: the workers inherit no threads or locks of the caller (a CLI, a test runner)
    with ProcessPoolExecutor(max_workers=len(chunks) - 1, mp_context=multiprocessing.get_context("spawn"),
                             initializer=_init_worker, initargs=(spec.rig_path, spec.exp_path)) as pool:
        others = [pool.submit(_lockstep_chunk, c, spec.duration_s, spec.preview) for c in chunks[1:]]
        _init_worker(spec.rig_path, spec.exp_path)
        rows = _lockstep_chunk(chunks[0], spec.duration_s, spec.preview)
        for f in others:
            rows += f.result()
    return rows


def run_sweep(spec: SweepSpec) -> dict:
    """Run every point, over at most ``spec.workers`` processes; rows in grid order (Hp, then
    alpha). A lockstep sweep of an experiment that cannot run in lockstep (the reason is in
    ``timing.lockstep_refused``) runs one loop per point over the workers instead."""
    points = [(hp, spec.hu, a) for hp in spec.hp for a in spec.alpha]
    engine = "points" if spec.lockstep_refused else spec.engine
    chunks = _chunks(points, spec.workers, engine)
    workers = min(spec.workers, len(chunks))
    t0 = time.perf_counter()
    if engine == "lockstep":
        rows = _lockstep_grid(spec, chunks)
    else:
        # spawn: the workers inherit no threads or locks of the caller (a CLI, a test runner)
        with ProcessPoolExecutor(max_workers=workers, mp_context=multiprocessing.get_context("spawn"),
                                 initializer=_init_worker, initargs=(spec.rig_path, spec.exp_path)) as pool:
            rows = [r for chunk in pool.map(_run_chunk, chunks, [spec.duration_s] * len(chunks),
                                            [spec.preview] * len(chunks)) for r in chunk]
    grid_s = time.perf_counter() - t0
    alone = sum(1 for r in rows if r.pop("alone", False) or (engine == "points" and r["stable"]))
    run_s = sorted(r["run_s"] for r in rows if r["run_s"])
    return {"rig": spec.rig_path, "experiment": spec.exp_path, "duration_s": spec.duration_s, "Hu": spec.hu,
            "preview": spec.preview,
            "Hp": list(spec.hp), "alpha": list(spec.alpha), "chambers": list(spec.chambers),
            "norm": {"unit": "Pa", "sampled": NORM_SAMPLING, "total": NORM_TOTAL},
            "points": rows, "best": best_alpha(rows, spec.hp),
            "timing": {"grid_s": grid_s, "points": len(rows), "workers": workers, "chunks": len(chunks),
                       "chunk_size": len(chunks[0]) if chunks else 0, "engine": engine,
                       "lockstep_refused": spec.lockstep_refused if spec.engine == "lockstep" else None,
                       "points_alone": alone,       # points run through a loop of their own
                       "point_s_median": run_s[len(run_s) // 2] if run_s else None}}   # lockstep: a share


def best_alpha(rows: list[dict], hp) -> list[dict]:
    """Fig. 8: per Hp, the alpha of the least total norm (the first on a tie), or None."""
    out = []
    for h in hp:
        mine = [r for r in rows if r["Hp"] == h]
        ok = [r for r in mine if r["norm_total_pa"] is not None]
        b = min(ok, key=lambda r: r["norm_total_pa"]) if ok else None
        out.append({"Hp": h, "Hu": mine[0]["Hu"] if mine else None, "alpha": b["alpha"] if b else None,
                    "norm_total_pa": b["norm_total_pa"] if b else None, "points_ok": len(ok), "points": len(mine)})
    return out


# --------------------------------------------------------------------------- output
def _out_dir(out: str | None) -> Path:
    from rtctl.run import output_dir

    return output_dir(out, "sweep", "sweep.csv", what="sweep")


def _num(v) -> str:
    return "inf" if v is None else repr(float(v))


def write_outputs(result: dict, out: Path) -> None:
    """sweep.csv, best.csv, sweep.json and sweep.png (Fig. 7 and Fig. 8) in ``out``."""
    names = result["chambers"]
    with open(out / "sweep.csv", "w", newline="", encoding="utf-8") as fh:
        w = csv.writer(fh, lineterminator="\n")
        w.writerow(["Hp", "Hu", "alpha", "preview_steps"] + [f"norm_{n}_pa" for n in names]
                   + ["norm_total_pa", "stable", "fault"])
        for r in result["points"]:
            w.writerow([r["Hp"], r["Hu"], repr(r["alpha"]), "" if r["preview_steps"] is None else r["preview_steps"]]
                       + [_num(r["norm_pa"][n]) for n in names]
                       + [_num(r["norm_total_pa"]), "" if r["stable"] is None else str(r["stable"]).lower(),
                          r["fault"] or ""])
    with open(out / "best.csv", "w", newline="", encoding="utf-8") as fh:
        w = csv.writer(fh, lineterminator="\n")
        w.writerow(["Hp", "Hu", "alpha", "norm_total_pa", "points_ok", "points"])
        for b in result["best"]:
            w.writerow([b["Hp"], b["Hu"], "" if b["alpha"] is None else repr(b["alpha"]), _num(b["norm_total_pa"]),
                        b["points_ok"], b["points"]])
    tmp = out / "sweep.json.tmp"
    tmp.write_text(json.dumps(result, indent=2) + "\n")
    os.replace(tmp, out / "sweep.json")
    _plot(result, out / "sweep.png")


def _plot(result: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (a7, a8) = plt.subplots(1, 2, figsize=(11, 4.2), gridspec_kw={"width_ratios": [3, 2]})
    for k, h in enumerate(result["Hp"]):
        rows = [r for r in result["points"] if r["Hp"] == h]
        x = [r["alpha"] for r in rows]
        y = [math.nan if r["norm_total_pa"] is None else r["norm_total_pa"] for r in rows]
        a7.plot(x, y, color=f"C{k}", lw=1.2, label=f"Hp = {h}")
    for k, b in enumerate(result["best"]):
        if b["alpha"] is not None:
            a7.plot([b["alpha"]], [b["norm_total_pa"]], "o", color=f"C{k}", ms=5)
    a7.set_xlabel("forgetting factor alpha")
    a7.set_ylabel("||y - y0||_2, Pa")
    a7.set_title(f"Fig. 7: tracking error vs alpha (Hu = {result['Hu']})", fontsize=10)
    a7.legend(fontsize=8)
    best = [b for b in result["best"] if b["alpha"] is not None]
    a8.plot([b["Hp"] for b in best], [b["alpha"] for b in best], "o-", color="k")
    a8.set_xlabel("predictive horizon Hp")
    a8.set_ylabel("alpha of least tracking error")
    a8.set_title("Fig. 8: best alpha vs Hp", fontsize=10)
    for a in (a7, a8):
        a.grid(True, lw=0.3)
    fig.suptitle(f"rtctl sweep: {Path(result['experiment']).name}, {result['duration_s']:g} s runs on the sim, "
                 f"preview {result['preview']}; norm sampled at the MPC period, all chambers", fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _print_table(result: dict, out: Path) -> None:
    t = result["timing"]
    rows = result["points"]
    kinds: dict[str, int] = {}
    for r in rows:
        if r["fault"]:
            k = r["fault"].split(":", 1)[0]
            kinds[k] = kinds.get(k, 0) + 1
    other = ", ".join(f"{n} {k}" for k, n in sorted(kinds.items()))
    print(f"sweep: {len(result['Hp'])} Hp x {len(result['alpha'])} alpha = {t['points']} points "
          f"(Hu {result['Hu']}, preview {result['preview']}, {result['duration_s']:g} s runs)"
          f"{'; ' + other if other else ''}")
    print(f"{'Hp':>4} {'best alpha':>11} {'||y-y0||_2 Pa':>14} {'ok/points':>10}")
    for b in result["best"]:
        a = "-" if b["alpha"] is None else f"{b['alpha']:.3f}"
        v = "-" if b["norm_total_pa"] is None else f"{b['norm_total_pa']:.0f}"
        print(f"{b['Hp']:>4} {a:>11} {v:>14} {b['points_ok']:>4}/{b['points']:<5}")
    print(f"wall time {t['wall_s']:.1f} s on {t['workers']} worker(s) (grid {t['grid_s']:.1f} s)")
    print(f"sweep folder: {out}")


def sweep_main(args: argparse.Namespace) -> int:
    """``rtctl sweep``: returns 0; bad input raises ConfigError (the CLI's exit 2)."""
    t0 = time.perf_counter()
    spec = prepare_sweep(args)
    out = _out_dir(args.out)
    result = run_sweep(spec)
    result["timing"]["wall_s"] = time.perf_counter() - t0
    result["out"] = str(out)
    write_outputs(result, out)
    if args.json:
        json.dump(result, sys.stdout, indent=2)
        print()
    else:
        _print_table(result, out)
    return 0


def main(argv=None) -> int:
    """``python -m rtctl.sweep``: the command on its own, with the CLI's exit statuses."""
    p = argparse.ArgumentParser(prog="rtctl sweep", description=__doc__.splitlines()[0])
    add_arguments(p)
    try:
        args = p.parse_args(argv)
    except SystemExit as exc:
        return int(exc.code or 0) and 2
    try:
        return sweep_main(args)
    except ConfigError as exc:
        print(f"rtctl: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())

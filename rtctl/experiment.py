"""Experiment files: what to run against a rig config, validated as strictly as the rig.

An experiment names its setpoint profile per chamber (segments, see ``rtctl.control.profile``),
optional MPC and model overrides, and, on the sim only, piston motion and scheduled
faults. Everything is parsed into typed objects before the rig is touched.
"""

from __future__ import annotations

import importlib.resources
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Any, Literal, Union

from pydantic import Discriminator, Field, Tag

from hal.faults import FAULT_KINDS, Fault
from hal.motion import Chirp, Held, Motion, Sinusoid, load_velocity_csv
from rtctl.config import (ChamberModelCfg, ConfigError, Delta, NonNegative, Positive, Pressure, RigConfig, Strict,
                          _fmt, _semantics, line_of, load_rig, load_yaml, validate)
from rtctl.plant import chamber_models
from rtctl.control.profile import Profile, Segment, load_setpoint_csv
from rtctl.units import parse_pressure

__all__ = ["Experiment", "LoadedExperiment", "load_experiment", "default_paths", "default_experiment", "resolve"]


# --------------------------------------------------------------------------- segments
class HoldP(Strict):
    duration_s: Positive


class StepP(Strict):
    to: Pressure
    duration_s: Positive


class RampP(Strict):
    to: Pressure
    duration_s: Positive


class SineP(Strict):
    amplitude: Delta
    frequency_hz: Positive
    duration_s: Positive


class ChirpP(Strict):
    amplitude: Delta
    f0_hz: Positive
    f1_hz: Positive
    duration_s: Positive


class CsvP(Strict):
    file: str


class StepV(Strict):
    """An open-loop valve command step (or ramp), volts: to ``to_v``, or by ``by_v``."""

    to_v: Annotated[float, Field(ge=-10.0, le=10.0)] | None = None
    by_v: Annotated[float, Field(ge=-20.0, le=20.0)] | None = None
    duration_s: Positive


class _StepV(Strict):
    step: StepV


class _RampV(Strict):
    ramp: StepV


class _Hold(Strict):
    hold: HoldP


class _Step(Strict):
    step: StepP


class _Ramp(Strict):
    ramp: RampP


class _Sine(Strict):
    sine: SineP


class _Square(Strict):
    square: SineP


class _Chirp(Strict):
    chirp: ChirpP


class _Csv(Strict):
    csv: CsvP


SEGMENT_KINDS = ("hold", "step", "ramp", "sine", "square", "chirp", "csv")


def _one_key(value: Any) -> str | None:
    if isinstance(value, dict) and len(value) == 1:
        return next(iter(value))
    return None


SegmentItem = Annotated[
    Union[Annotated[_Hold, Tag("hold")], Annotated[_Step, Tag("step")], Annotated[_Ramp, Tag("ramp")],
          Annotated[_Sine, Tag("sine")], Annotated[_Square, Tag("square")], Annotated[_Chirp, Tag("chirp")],
          Annotated[_Csv, Tag("csv")]],
    Discriminator(_one_key, custom_error_type="one_key_of",
                  custom_error_message="each segment is a one-key mapping, one of: " + ", ".join(SEGMENT_KINDS)),
]


COMMAND_KINDS = ("hold", "step", "ramp")
CommandItem = Annotated[
    Union[Annotated[_Hold, Tag("hold")], Annotated[_StepV, Tag("step")], Annotated[_RampV, Tag("ramp")]],
    Discriminator(_one_key, custom_error_type="one_key_of",
                  custom_error_message="each command segment is a one-key mapping, one of: "
                                       + ", ".join(COMMAND_KINDS)),
]


# --------------------------------------------------------------------------- motion, faults
class HeldMotion(Strict):
    kind: Literal["held"]
    stroke_mm: float = 0.0


class SineMotion(Strict):
    kind: Literal["sinusoid"]
    amplitude_mm: Positive
    frequency_hz: Positive
    start_s: NonNegative = 0.0


class ChirpMotion(Strict):
    kind: Literal["chirp"]
    amplitude_mm: Positive
    f0_hz: Positive
    f1_hz: Positive
    duration_s: Positive
    start_s: NonNegative = 0.0


class RecordedMotion(Strict):
    kind: Literal["recorded"]
    file: str


MotionCfg = Annotated[Union[HeldMotion, SineMotion, ChirpMotion, RecordedMotion], Field(discriminator="kind")]

FAULT_PARAM_KEYS = {"magnitude": "sensor_spike", "rate_pa_per_s": "sensor_drift", "block_s": "read_block",
                    "value_v": "valve_stuck", "ramp_s": "supply_loss"}


class FaultCfg(Strict):
    kind: Literal[tuple(FAULT_KINDS)]  # type: ignore[valid-type]
    at_s: NonNegative
    duration_s: Positive | None = None
    chamber: str | None = None
    magnitude: Delta | None = None
    rate_pa_per_s: float | None = None
    block_s: Positive | None = None
    value_v: float | None = None
    ramp_s: NonNegative | None = None


class MpcOverride(Strict):
    period_s: Positive | None = None
    Hp: Annotated[int, Field(ge=1)] | None = None
    Hu: Annotated[int, Field(ge=1)] | None = None
    q: Positive | None = None
    alpha: Positive | None = None
    rho: Positive | None = None
    H: NonNegative | None = None
    max_move_v: Positive | None = None
    preview_steps: Annotated[int, Field(ge=0)] | None = None


class ChamberOverride(Strict):
    model: ChamberModelCfg | None = None


class Experiment(Strict):
    kind: Literal["experiment"] = "experiment"
    name: Annotated[str, Field(pattern=r"^[A-Za-z0-9][A-Za-z0-9_.-]*$")]
    description: str = ""
    rig: str | None = None
    duration_s: Positive | Literal["hold"] | None = None
    end: Literal["vent", "hold"] = "vent"
    start_at: Literal["work_point", "atmosphere"] = "work_point"
    # Closed loop: the setpoint per chamber (or 'all'). Open loop (for `rtctl identify`):
    # the valve command per chamber instead, volts, starting at the work-point command u0.
    setpoints: Annotated[dict[str, Annotated[list[SegmentItem], Field(min_length=1)]], Field(min_length=1)] | None = None
    commands: Annotated[dict[str, Annotated[list[CommandItem], Field(min_length=1)]], Field(min_length=1)] | None = None
    mpc: MpcOverride = MpcOverride()
    velocity_compensation: bool | None = None
    chambers: dict[str, ChamberOverride] = {}
    motion: MotionCfg | None = None
    faults: list[FaultCfg] = []


# --------------------------------------------------------------------------- loading
@dataclass(frozen=True)
class LoadedExperiment:
    """An experiment resolved against its rig: everything the run needs, validated."""

    path: str
    spec: Experiment
    rig: RigConfig              # with the experiment's overrides applied
    profiles: dict[str, Profile]
    motion: Motion
    faults: tuple[Fault, ...]
    duration_s: float | None    # None: run until stopped
    velocity_compensation: bool
    open_loop: bool = False     # profiles are valve commands (V), not setpoints


def _shipped() -> Path:
    """Where the shipped configs are: the installed ``rtctl.defaults`` (``config/`` of the
    source, mapped by pyproject.toml), or ``config/`` itself when run from a checkout."""
    try:
        return Path(str(importlib.resources.files("rtctl.defaults")))
    except ModuleNotFoundError:
        return Path(__file__).resolve().parents[1] / "config"


def default_paths() -> tuple[Path, Path]:
    """The packaged sim rig config and default experiment (work after a plain pip install)."""
    base = _shipped()
    return base / "sim.yaml", base / "experiments" / "default.yaml"


def default_experiment(rig: RigConfig) -> Path:
    """The built-in experiment for a rig: the default on the sim, plain steps on a real rig
    (piston motion and faults are the sim's)."""
    return _shipped() / "experiments" / ("default.yaml" if rig.backend == "sim" else "steps.yaml")


def _profile(path: Path, fail, name: str, items: list, rig: RigConfig) -> Profile:
    start = rig.chambers[name].work_point
    p_atm = rig.gas.atmosphere
    segs, t, value = [], 0.0, start
    for i, item in enumerate(items):
        kind = next(iter(type(item).model_fields))
        p = getattr(item, kind)
        loc = ("setpoints", name, i, kind)
        if kind == "csv":
            file = (path.parent / p.file)
            try:
                table = load_setpoint_csv(str(file), lambda c: parse_pressure(c, p_atm))
            except ValueError as exc:
                fail(loc + ("file",), str(exc))
            seg = Segment("csv", t, table[0][-1], value, table=table)
        elif kind in ("hold",):
            seg = Segment(kind, t, p.duration_s, value)
        elif kind in ("step", "ramp"):
            seg = Segment(kind, t, p.duration_s, value, to=p.to)
        elif kind in ("sine", "square"):
            seg = Segment(kind, t, p.duration_s, value, amplitude=p.amplitude, frequency_hz=p.frequency_hz)
        else:
            seg = Segment("chirp", t, p.duration_s, value, amplitude=p.amplitude, frequency_hz=p.f0_hz,
                          f1_hz=p.f1_hz)
        lo, hi = rig.limits.min_pressure, rig.limits.max_pressure
        peak = [seg.start + s * seg.amplitude for s in (-1, 1)] + [seg.to] if kind != "csv" \
            else list(seg.table[1])
        for v in peak:
            if v == v and not lo < v < hi:
                fail(loc, f"setpoint {v / 1e3:.1f} kPa abs leaves the rig's limits "
                          f"({lo / 1e3:.1f} .. {hi / 1e3:.1f} kPa abs)")
        segs.append(seg)
        t += seg.duration_s
        value = seg.end_value
    return Profile(segs, start)


def _command_profile(items: list, u0: float, limits: tuple[float, float], fail) -> Profile:
    """An open-loop valve command over time, volts, starting at the work-point command."""
    segs, t, value = [], 0.0, u0
    for i, item in enumerate(items):
        kind = next(iter(type(item).model_fields))
        p = getattr(item, kind)
        if kind == "hold":
            seg = Segment("hold", t, p.duration_s, value)
        else:
            if (p.to_v is None) == (p.by_v is None):
                fail((i, kind), "give either to_v (volts) or by_v (a change, volts)")
            to = p.to_v if p.to_v is not None else value + p.by_v
            if not limits[0] <= to <= limits[1]:
                fail((i, kind, "to_v" if p.to_v is not None else "by_v"),
                     f"the command {to:.3f} V must lie inside the chamber's limits_v [{limits[0]:g}, {limits[1]:g}]")
            seg = Segment(kind, t, p.duration_s, value, to=to)
        segs.append(seg)
        t += seg.duration_s
        value = seg.end_value
    return Profile(segs, u0)


def resolve(spec: Experiment, rig: RigConfig, path: str | Path, node=None) -> LoadedExperiment:
    """Apply an experiment to a rig config; check everything that depends on both."""
    path = Path(path)

    def fail(loc: tuple, msg: str):
        raise ConfigError(path, _fmt(loc), msg, line=line_of(node, loc))

    names = list(rig.chambers)
    if (spec.setpoints is None) == (spec.commands is None):
        fail(("setpoints",), "give either setpoints (closed loop) or commands (open loop), not "
                             + ("both" if spec.setpoints else "neither"))
    open_loop = spec.commands is not None
    key_name = "commands" if open_loop else "setpoints"
    given = spec.commands if open_loop else spec.setpoints
    for name in list(given) + list(spec.chambers):
        if name != "all" and name not in rig.chambers:
            where = key_name if name in given else "chambers"
            fail((where, name), f"no such chamber in rig config {rig.path}; chambers: {', '.join(names)} (or 'all')")
    # Overrides, then the rig's own cross-key checks again on the result.
    mpc = rig.mpc.model_copy(update={k: v for k, v in spec.mpc.model_dump().items() if v is not None})
    chambers = {n: (c.model_copy(update={"model": spec.chambers[n].model})
                    if n in spec.chambers and spec.chambers[n].model is not None else c)
                for n, c in rig.chambers.items()}
    merged = rig.model_copy(update={"mpc": mpc, "chambers": chambers})
    merged._path = rig.path

    def fail_merged(loc: tuple, msg: str):
        key = loc[0]
        if key == "mpc" and len(loc) > 1 and getattr(spec.mpc, loc[1]) is not None:
            fail(loc, msg)
        if key == "chambers" and len(loc) > 2 and loc[1] in spec.chambers and loc[2] == "model":
            fail(loc, msg)
        raise ConfigError(rig.path, _fmt(loc), msg + f" (with the overrides of {path})")

    _semantics(merged, fail_merged)
    profiles = {}
    plans = None
    for name in names:
        items = given.get(name, given.get("all"))
        if items is None:
            fail((key_name,), f"no profile for chamber {name!r}: give one per chamber, or 'all'")
        key = name if name in given else "all"
        if open_loop:
            if plans is None:
                plans = chamber_models(merged)
            profiles[name] = _command_profile(items, plans[name].u0_v, merged.chambers[name].limits_v,
                                              lambda loc, msg: fail(("commands", key) + loc, msg))
        else:
            profiles[name] = _profile(path, lambda loc, msg: fail(("setpoints", key) + loc[2:], msg), name, items,
                                      merged)
    sim_only = [k for k in ("motion", "faults") if getattr(spec, k)]
    if rig.backend != "sim" and sim_only:
        fail((sim_only[0],), f"only for the sim backend; rig config {rig.path} uses backend {rig.backend!r}")
    motion: Motion = Held()
    m = spec.motion
    if isinstance(m, HeldMotion):
        motion = Held(m.stroke_mm * 1e-3)
    elif isinstance(m, SineMotion):
        motion = Sinusoid(m.amplitude_mm * 1e-3, m.frequency_hz, m.start_s)
    elif isinstance(m, ChirpMotion):
        motion = Chirp(m.amplitude_mm * 1e-3, m.f0_hz, m.f1_hz, m.duration_s, m.start_s)
    elif isinstance(m, RecordedMotion):
        try:
            motion = load_velocity_csv(path.parent / m.file)
        except (OSError, ValueError) as exc:
            fail(("motion", "file"), str(exc))
    if m is not None and not isinstance(m, RecordedMotion):
        half = min(c.half_length_mm for c in rig.chambers.values())
        amp = getattr(m, "amplitude_mm", abs(getattr(m, "stroke_mm", 0.0)))
        if amp >= 0.5 * half:
            fail(("motion",), f"stroke {amp:g} mm must stay below half the chamber half-length ({half / 2:g} mm)")
    faults = []
    for i, f in enumerate(spec.faults):
        if f.chamber is not None and f.chamber not in rig.chambers:
            fail(("faults", i, "chamber"), f"no such chamber; chambers: {', '.join(names)}")
        given = {k: getattr(f, k) for k in FAULT_PARAM_KEYS if getattr(f, k) is not None}
        wanted = [k for k, kind in FAULT_PARAM_KEYS.items() if kind == f.kind]
        for k in given:
            if k not in wanted:
                fail(("faults", i, k), f"not a parameter of fault kind {f.kind!r}"
                                       + (f"; it takes {wanted[0]}" if wanted else "; it takes none"))
        if wanted and wanted[0] not in given:
            fail(("faults", i), f"fault kind {f.kind!r} needs {wanted[0]} ({FAULT_KINDS[f.kind][0]})")
        try:
            faults.append(Fault(f.kind, f.at_s, f.duration_s, f.chamber, given.get(wanted[0]) if wanted else None))
        except ValueError as exc:
            fail(("faults", i), str(exc))
    if spec.duration_s == "hold":
        duration = None
    elif spec.duration_s is not None:
        duration = float(spec.duration_s)
    else:
        duration = max(p.duration_s for p in profiles.values())
        if duration <= 0:
            fail(("duration_s",), "the profiles are empty; give duration_s (seconds, or 'hold')")
    vc = spec.velocity_compensation
    vel_comp = (rig.velocity is not None and rig.velocity.compensation) if vc is None else vc
    if vel_comp and rig.velocity is None:
        fail(("velocity_compensation",), f"needs a velocity sensor; rig config {rig.path} has no 'velocity'")
    return LoadedExperiment(str(path), spec, merged, profiles, motion, tuple(faults), duration,
                            vel_comp and not open_loop, open_loop)


def load_experiment(path: str | Path, rig: RigConfig | None = None) -> LoadedExperiment:
    """Load an experiment and the rig config it runs against (given, named, or the default sim)."""
    path = Path(path)
    data, node = load_yaml(path)
    if isinstance(data, dict) and data.get("kind") != "experiment":
        raise ConfigError(path, "kind", f"expected an experiment (kind: experiment), got {data.get('kind')!r}",
                          line_of(node, ("kind",)))
    if rig is None:  # the rig first: its atmosphere turns the experiment's gauge pressures into abs
        named = data.get("rig") if isinstance(data, dict) else None
        if named is not None and not isinstance(named, str):
            raise ConfigError(path, "rig", f"must be the path of a rig config file, got {named!r}",
                              line_of(node, ("rig",)))
        rig = load_rig(path.parent / named if named else default_paths()[0])
    spec = validate(data, Experiment, path, node, {"p_atm": rig.gas.atmosphere})
    return resolve(spec, rig, path, node)

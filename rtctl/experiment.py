"""Experiment files: what to run against a rig config, validated as strictly as the rig.

An experiment names its setpoint profile per chamber (segments, see ``rtctl.control.profile``),
optional MPC and model overrides, and, on the sim only, piston motion and scheduled
faults. Everything is parsed into typed objects before the rig is touched.
"""

from __future__ import annotations

import functools
import importlib.resources
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Any, Literal, Union

from pydantic import Discriminator, Field, Tag

from hal import excitation as ex
from hal.excitation import BaseMotion
from hal.faults import FAULT_KINDS, SENSOR_KINDS, Fault
from hal.motion import Chirp, Held, Motion, Sinusoid, load_velocity_csv
from hal.strut import strut_stiffness
from rtctl.config import (ChamberModelCfg, ConfigError, Delta, Geophone, Mpc, NonNegative, Pair, Positive, Pressure, PressurePair,
                          RigConfig, SimCfg, Strict, _fmt, _semantics, line_of, load_rig, load_yaml, overridden, override_of,
                          validate)
from rtctl.control.isolation import IsolationGains
from rtctl.control.platform_loops import DEFAULT_MODE_DAMPING, DEFAULT_RESIDUAL, PlatformGains
from rtctl.plant import chamber_models, geometry_of
from rtctl.control.profile import Profile, Segment, load_setpoint_csv
from rtctl.units import parse_pressure
from rtctl.ranges import DAMPING_RATIO_MAX, RANGES, refusal

__all__ = ["Experiment", "LoadedExperiment", "load_experiment", "default_paths", "default_experiment", "resolve",
           "setpoint_outside_limits", "SIM_RIGS", "shipped_rig", "rig_named", "sim_rig_named_by", "six_axis_motion",
           "has_platform"]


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


class ManualP(Strict):
    """Held at ``to`` (default: where it starts) until ``rtctl set setpoints.<chamber>.held``
    says otherwise; without ``duration_s``, to the run's end (its chamber's last segment)."""

    to: Pressure | None = None
    duration_s: Positive | None = None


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


class _Manual(Strict):
    manual: ManualP


SEGMENT_KINDS = ("hold", "step", "ramp", "sine", "square", "chirp", "csv", "manual")


def _one_key(value: Any) -> str | None:
    if isinstance(value, dict) and len(value) == 1:
        return next(iter(value))
    return None


SegmentItem = Annotated[
    Union[Annotated[_Hold, Tag("hold")], Annotated[_Step, Tag("step")], Annotated[_Ramp, Tag("ramp")],
          Annotated[_Sine, Tag("sine")], Annotated[_Square, Tag("square")], Annotated[_Chirp, Tag("chirp")],
          Annotated[_Csv, Tag("csv")], Annotated[_Manual, Tag("manual")]],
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
#: The parameters of the sensor kinds when they hit one of the strut's sensors (SI of that sensor).
SENSOR_PARAM_KEYS = {"offset": "sensor_spike", "rate_per_s": "sensor_drift"}


# --------------------------------------------------------------------------- excitation (sim)
#: An axis of the base frame (``hal.excitation.AXES``): x, y, z translations (the kinds' sizes
#: in m/s^2), rx, ry, rz rotations (in rad/s^2). The strut moves along z only.
AxisName = Literal["x", "y", "z", "rx", "ry", "rz"]
Direction = Annotated[list[float], Field(min_length=3, max_length=3)]


class _Ex(Strict):
    start_s: NonNegative = 0.0


class _Along(_Ex):
    """Where a kind plays: along ``axis`` (default z, the strut's one axis) or as a translation
    along ``direction`` [dx, dy, dz] (normalised); the six-axis forms on a platform rig only."""

    axis: AxisName | None = None
    direction: Direction | None = None


class SineEx(_Along):
    kind: Literal["sine"]
    amplitude_m_s2: Positive | None = None      # a translation's (x, y, z, a direction), or:
    amplitude_rad_s2: Positive | None = None    # a rotation's (rx, ry, rz)
    frequency_hz: Positive
    duration_s: Positive
    ramp_s: Positive = 1.0


class SteppedSineEx(_Along):
    kind: Literal["stepped_sine"]
    amplitude_m_s2: Positive | None = None
    amplitude_rad_s2: Positive | None = None
    frequencies_hz: Annotated[list[Positive], Field(min_length=1)] | None = None
    range_hz: Pair | None = None          # with points: log-spaced from range_hz[0] to range_hz[1]
    points: Annotated[int, Field(ge=2, le=500)] | None = None
    dwell_s: Positive
    ramp_s: Positive = 0.5


class SweptSineEx(_Along):
    kind: Literal["swept_sine"]
    amplitude_m_s2: Positive | None = None
    amplitude_rad_s2: Positive | None = None
    f0_hz: Positive
    f1_hz: Positive
    duration_s: Positive
    sweep: Literal["log", "linear"] = "log"
    ramp_s: Positive = 1.0


class RandomEx(_Along):
    kind: Literal["random"]
    # axis 'all': the six axes at once, each its own stream of the seed (uncorrelated), the
    # translations at rms_m_s2 and the rotations at rms_rad_s2 (a platform's 6x6 from one run)
    axis: AxisName | Literal["all"] | None = None
    rms_m_s2: Positive | None = None
    rms_rad_s2: Positive | None = None
    band_hz: Pair
    duration_s: Positive
    seed: int = 1
    ramp_s: Positive = 2.0


class CsvEx(_Along):
    kind: Literal["csv"]
    file: str                             # rows of t_s,a_m_s2 (the base's acceleration)
    highpass_hz: Positive = 0.2
    ramp_s: Positive = 1.0


class LaunchSineEx(_Ex):
    """The launch environment's equivalent sine (``hal.excitation.launch_sine``): a log sweep
    from f0_hz to f1_hz at octaves_per_min, at amplitude_m_s2 (default 0.5 g, Falcon 9's
    lateral), ``lateral`` (along x, or a horizontal ``direction``) or ``axial`` (along z)."""

    kind: Literal["launch_sine"]
    axis: Literal["lateral", "axial"]
    direction: Direction | None = None
    amplitude_m_s2: Positive = ex.LAUNCH_SINE_G * ex.G0
    f0_hz: Positive = ex.LAUNCH_BAND_HZ[0]
    f1_hz: Positive = ex.LAUNCH_BAND_HZ[1]
    octaves_per_min: Positive = ex.LAUNCH_OCTAVES_PER_MIN
    ramp_s: Positive = 1.0


class StillEx(Strict):
    kind: Literal["still"]


class ExternalEx(_Ex):
    """On a rig (backend ni): the base is shaken from outside rtctl (the rig's shaker, a
    building's floor). rtctl plays nothing; the transmissibility is estimated over ``band_hz``,
    from ``start_s`` (+ the settling) for ``duration_s`` (default: to the run's end)."""
    kind: Literal["external"]
    band_hz: Pair
    duration_s: Positive | None = None


#: One kind along one axis (or all six, random): an item of ``kind: axes``.
OneAxisCfg = Annotated[Union[SineEx, SteppedSineEx, SweptSineEx, RandomEx, CsvEx, LaunchSineEx],
                       Field(discriminator="kind")]


class AxesEx(Strict):
    """Several axes at once, each its own kind (a platform rig's base): ``each`` a list of
    kinds, each with its ``axis`` or ``direction``, played together (summed where two share an
    axis)."""
    kind: Literal["axes"]
    each: Annotated[list[OneAxisCfg], Field(min_length=1)]


ExcitationCfg = Annotated[Union[SineEx, SteppedSineEx, SweptSineEx, RandomEx, CsvEx, LaunchSineEx, AxesEx, StillEx,
                                ExternalEx], Field(discriminator="kind")]


class ModeDampingCfg(Strict):
    """One suspension mode's added damping ratio (the modal skyhook, rtctl.control.platform_loops)."""
    damping_ratio: NonNegative


class ResidualCfg(Strict):
    """The modal loop's residual test on the geophones (rtctl.control.platform_loops.ResidualTest)."""
    threshold_m_s: Positive = DEFAULT_RESIDUAL[0]     # on the normalised residual's RMS, m/s
    time_s: Positive = DEFAULT_RESIDUAL[1]            # how long it must stay above, s


class IsolationCfg(Strict):
    """The outer loop's gains (Sec. 3's rate feedback), see ``rtctl.control.isolation``."""

    # strut: one strut's loop (a strut rig's, the default); a platform rig's (platform:) are
    # decentralized (today's loop on each strut's own sensors) or modal (skyhook per
    # suspension mode), rtctl.control.platform_loops
    mode: Literal["strut", "decentralized", "modal"] | None = None
    active: bool = True                                  # false: the passive strut / platform
    modes: Annotated[list[ModeDampingCfg], Field(min_length=1)] | None = None   # modal: six, lowest first
    residual: ResidualCfg | None = None                  # modal: the geophones' residual test

    skyhook_n_s_per_m: NonNegative | None = None        # c_sky, or:
    skyhook_damping_ratio: NonNegative | None = None    # c_sky = 2 zeta sqrt(k m), k from Eq. 4
    relative_damping_n_s_per_m: NonNegative = 0.0
    position_n_per_m: NonNegative = 0.0
    highpass_hz: Positive = 0.05
    sensor: Literal["payload_velocity", "payload_accel"] | None = None   # default: the one wired
    accel_integrator_hz: Positive = 0.1
    force_feedforward: bool = True
    feedforward_lowpass_hz: Positive = 50.0
    pressure_margin: Delta = 0.3 * 98066.5               # setpoints stay this far inside limits.*_pressure
    setpoint_range: PressurePair | None = None           # or: the setpoints' range, inside the limits
    dropout_ramp_s: Positive = 1.0
    # Compensate the geophone's own resonance (the rig's payload_velocity.natural_frequency_hz)
    # down to this corner (rtctl.control.isolation.GeophoneExtension); 'none': feed it back as
    # it reads. Required when the rig gives the resonance: uncompensated, a geophone at or
    # above the strut's f_n turns the skyhook's damping negative (README, 'Real sensors').
    geophone_extend_to_hz: Positive | Literal["none"] | None = None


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
    sensor: Literal["velocity", "payload_velocity", "payload_accel", "base_accel", "stroke"] | None = None
    strut: str | None = None              # a platform: the strut whose sensor (stroke, payload_velocity) it hits
    accelerometer: str | None = None      # a platform: the accelerometer it hits (platform_sensors.accelerometers)
    offset: float | None = None           # sensor_spike on a strut sensor, its SI unit
    rate_per_s: float | None = None       # sensor_drift on a strut sensor, its SI unit per s


#: the experiment's ``mpc:`` (and ``mpc.qp:``): every key of the rig's, optional
MpcOverride = override_of(Mpc)
GeophoneOverride = override_of(Geophone)
SimOverride = override_of(SimCfg)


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
    # The rig's geophone as this experiment has it (its natural frequency, damping, ...), and on
    # the sim what its sensors add (sim.sensors), its noise and seed: key by key, as mpc.
    payload_velocity: GeophoneOverride | None = None
    sim: SimOverride | None = None
    velocity_compensation: bool | None = None
    chambers: dict[str, ChamberOverride] = {}
    motion: MotionCfg | None = None
    # The cascade: the outer loop's gains ('off': the passive strut); on the sim, the base's motion
    # under the payload, which then rides free on the strut.
    isolation: IsolationCfg | Literal["off", False] | None = None
    excitation: ExcitationCfg | None = None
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
    free: bool = False          # on the sim: the payload rides on the strut (mechanics computed)
    base: BaseMotion | ex.SixAxisMotion | None = None   # on the sim: the base's motion (six axes on a platform)
    isolation: IsolationGains | None = None       # the cascade's outer loop (None: setpoints from profiles)
    setpoint_range_pa: tuple[float, float] | None = None   # the outer loop's setpoints' range, Pa abs


def _shipped() -> Path:
    """Where the shipped configs are: ``config/`` beside this package when it runs from a
    checkout (first: an editable install of another checkout maps ``rtctl.defaults`` to that
    one's), else the installed ``rtctl.defaults`` (``config/`` of the source, mapped by
    pyproject.toml)."""
    here = Path(__file__).resolve().parents[1] / "config"
    if (here / "sim.yaml").is_file():
        return here
    return Path(str(importlib.resources.files("rtctl.defaults")))


#: The simulated rigs shipped with rtctl, by the name an experiment (``rig: paper``) and the
#: command line (``rtctl run --sim paper``) give them.
SIM_RIGS = {"sim": "sim.yaml", "paper": "paper.yaml"}


def shipped_rig(name: str) -> Path:
    """The shipped simulated rig called ``name`` (:data:`SIM_RIGS`). Raises ConfigError."""
    if name not in SIM_RIGS:
        raise ConfigError("rtctl run", "--sim", f"no simulated rig {name!r}; the shipped ones: {', '.join(SIM_RIGS)}")
    return _shipped() / SIM_RIGS[name]


def rig_named(named: str, base: Path) -> Path:
    """The rig config an experiment's ``rig:`` names: a shipped simulated rig by its name
    (``paper``), else a file path relative to the experiment's folder."""
    return _shipped() / SIM_RIGS[named] if named in SIM_RIGS else base / named


def sim_rig_named_by(experiment: str | Path) -> str | None:
    """The shipped simulated rig an experiment file names (``rig: paper``), or None (a path,
    no rig, or an unreadable file: its own loading says what is wrong)."""
    try:
        data, _ = load_yaml(Path(experiment))
    except ConfigError:
        return None
    named = data.get("rig") if isinstance(data, dict) else None
    return named if isinstance(named, str) and named in SIM_RIGS else None


def default_paths() -> tuple[Path, Path]:
    """The packaged sim rig config and default experiment (work after a plain pip install)."""
    base = _shipped()
    return base / "sim.yaml", base / "experiments" / "default.yaml"


def default_experiment(rig: RigConfig) -> Path:
    """The built-in experiment for a rig: the default on the sim, plain steps on a real rig
    (piston motion and faults are the sim's)."""
    if has_platform(rig):           # a platform's pressure loops alone, its payload held
        return _shipped() / "experiments" / "platform_steps.yaml"
    return _shipped() / "experiments" / ("default.yaml" if rig.backend == "sim" else "steps.yaml")


def setpoint_outside_limits(pa: float, rig: RigConfig) -> str | None:
    """Why a setpoint (Pa abs) is refused, or None: it must lie inside the rig's pressure
    limits (the file's segments and ``rtctl set setpoints.<chamber>.held`` alike)."""
    lo, hi = rig.limits.min_pressure, rig.limits.max_pressure
    if pa == pa and not lo < pa < hi:
        return f"setpoint {pa / 1e3:.1f} kPa abs leaves the rig's limits ({lo / 1e3:.1f} .. {hi / 1e3:.1f} kPa abs)"
    return None


def _profile(path: Path, fail, name: str, items: list, rig: RigConfig, hold_after_end: bool = False) -> Profile:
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
        elif kind == "manual":
            if p.duration_s is None and i != len(items) - 1:
                fail(loc, "a manual segment without duration_s holds to the run's end: it must be the "
                          "chamber's last (or give duration_s)")
            seg = Segment("manual", t, math.inf if p.duration_s is None else p.duration_s, value,
                          to=value if p.to is None else p.to)
        elif kind in ("sine", "square"):
            seg = Segment(kind, t, p.duration_s, value, amplitude=p.amplitude, frequency_hz=p.frequency_hz)
        else:
            seg = Segment("chirp", t, p.duration_s, value, amplitude=p.amplitude, frequency_hz=p.f0_hz,
                          f1_hz=p.f1_hz)
        peak = [seg.start + s * seg.amplitude for s in (-1, 1)] + [seg.to] if kind != "csv" \
            else list(seg.table[1])
        for v in peak:
            why = setpoint_outside_limits(v, rig)
            if why:
                fail(loc, why)
        segs.append(seg)
        t += seg.duration_s
        value = seg.end_value
    return Profile(segs, start, hold_after_end=hold_after_end)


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
    cascade = spec.isolation is not None or (spec.excitation is not None and spec.commands is None)
    if cascade:
        if spec.setpoints is not None:
            fail(("setpoints",), "with a payload on the strut the outer loop gives the setpoints: give "
                                 "isolation (its gains, or 'off' for the passive strut), or commands for "
                                 "open-loop valves; a held pressure would leave the payload without stiffness")
        if spec.commands is not None:
            fail(("commands",), "isolation runs the closed loop; give it or commands, not both")
    elif (spec.setpoints is None) == (spec.commands is None):
        fail(("setpoints",), "give either setpoints (closed loop), commands (open loop) or isolation "
                             "(the cascade), not " + ("both" if spec.setpoints else "neither"))
    open_loop = spec.commands is not None
    key_name = "commands" if open_loop else "setpoints"
    given = (spec.commands if open_loop else spec.setpoints) or {}
    for name in list(given) + list(spec.chambers):
        if name != "all" and name not in rig.chambers:
            where = key_name if name in given else "chambers"
            fail((where, name), f"no such chamber in rig config {rig.path}; chambers: {', '.join(names)} (or 'all')")
    # Overrides, then the rig's own cross-key checks again on the result.
    mpc = overridden(rig.mpc, spec.mpc)    # key by key: mpc.qp's other settings stay the rig's
    chambers = {n: (c.model_copy(update={"model": spec.chambers[n].model})
                    if n in spec.chambers and spec.chambers[n].model is not None else c)
                for n, c in rig.chambers.items()}
    update = {"mpc": mpc, "chambers": chambers}
    if spec.payload_velocity is not None:
        if rig.payload_velocity is None:
            fail(("payload_velocity",), f"rig config {rig.path} has no payload_velocity sensor (a geophone) to override")
        update["payload_velocity"] = overridden(rig.payload_velocity, spec.payload_velocity)
    if spec.sim is not None:
        if rig.backend != "sim":
            fail(("sim",), f"only for the sim backend; rig config {rig.path} uses backend {rig.backend!r}")
        update["sim"] = overridden(rig.sim or SimCfg(), spec.sim)
    merged = rig.model_copy(update=update)
    merged._path = rig.path

    def fail_merged(loc: tuple, msg: str):
        key = loc[0]
        if key in ("mpc", "payload_velocity", "sim") and len(loc) > 1 and getattr(getattr(spec, key), loc[1], None) is not None:
            fail(loc, msg)
        if key == "chambers" and len(loc) > 2 and loc[1] in spec.chambers and loc[2] == "model":
            fail(loc, msg)
        raise ConfigError(rig.path, _fmt(loc), msg + f" (with the overrides of {path})")

    _semantics(merged, fail_merged)
    profiles = {}
    plans = None
    for name in names if not cascade else ():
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
                                      merged, hold_after_end=spec.end == "hold")
    external = isinstance(spec.excitation, ExternalEx)
    if external and rig.backend == "sim":
        fail(("excitation", "kind"), "'external' is a rig's shaker, outside rtctl (backend ni); on the sim give the "
                                     "base's motion: sine, stepped_sine, swept_sine, random, csv or still")
    sim_only = [k for k in ("motion", "excitation", "faults") if getattr(spec, k)]
    if external:
        sim_only.remove("excitation")        # the rig's own shaker: for a rig
    if rig.backend != "sim" and sim_only:
        fail((sim_only[0],), f"only for the sim backend; rig config {rig.path} uses backend {rig.backend!r}"
                             + ("; a shaker outside rtctl is excitation: {kind: external, band_hz: [low, high]}"
                                if sim_only[0] == "excitation" else ""))
    if spec.motion is not None and has_platform(rig):
        fail(("motion",), "prescribes one strut's stroke; a platform's payload is held (setpoints alone) or rides "
                          "free on its struts (excitation, isolation): leave motion out")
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
        half = min(geometry_of(rig, n).half_length_m for n in names) * 1e3
        amp = getattr(m, "amplitude_mm", abs(getattr(m, "stroke_mm", 0.0)))
        if amp >= 0.5 * half:
            fail(("motion",), f"stroke {amp:g} mm must stay below half the chamber half-length ({half / 2:g} mm)")
    faults = []
    for i, f in enumerate(spec.faults):
        if f.chamber is not None and f.chamber not in rig.chambers:
            fail(("faults", i, "chamber"), f"no such chamber; chambers: {', '.join(names)}")
        sensor = f.sensor
        if has_platform(rig) and (f.sensor or f.strut or f.accelerometer):
            sensor = _platform_sensor(f, ("faults", i), rig, fail)
        elif f.strut is not None or f.accelerometer is not None:
            fail(("faults", i, "strut" if f.strut is not None else "accelerometer"),
                 f"a platform's sensors (a rig config with platform:); rig config {rig.path} is one strut: give sensor")
        elif f.sensor is not None:
            if f.kind not in SENSOR_KINDS:
                fail(("faults", i, "sensor"), f"fault kind {f.kind!r} cannot hit a sensor; sensor kinds: "
                                              f"{', '.join(SENSOR_KINDS)}")
            if getattr(rig, f.sensor) is None:
                fail(("faults", i, "sensor"), f"rig config {rig.path} has no {f.sensor} sensor")
        keys = SENSOR_PARAM_KEYS if sensor is not None else FAULT_PARAM_KEYS
        given = {k: getattr(f, k) for k in (*FAULT_PARAM_KEYS, *SENSOR_PARAM_KEYS) if getattr(f, k) is not None}
        wanted = [k for k, kind in keys.items() if kind == f.kind]
        for k in given:
            if k not in wanted:
                fail(("faults", i, k), f"not a parameter of fault kind {f.kind!r}"
                                       + (f"; it takes {wanted[0]}" if wanted else "; it takes none"))
        if wanted and wanted[0] not in given:
            fail(("faults", i), f"fault kind {f.kind!r} needs {wanted[0]} ({FAULT_KINDS[f.kind][0]})")
        try:
            faults.append(Fault(f.kind, f.at_s, f.duration_s, f.chamber, given.get(wanted[0]) if wanted else None,
                                sensor=sensor))
        except ValueError as exc:
            fail(("faults", i), str(exc))
    free = spec.excitation is not None or (cascade and rig.backend == "sim")
    base, gains, window = None, None, None
    if spec.excitation is not None or cascade:
        base = _excitation(spec, merged, path, fail)
        if cascade:
            gains, window = _isolation(spec, merged, fail)
    if spec.duration_s == "hold":
        duration = None
    elif spec.duration_s is not None:
        duration = float(spec.duration_s)
    elif cascade or not profiles:
        if base is None:
            fail(("duration_s",), "the outer loop runs until its duration: give duration_s (seconds, or 'hold')")
        duration = base.end_s
    else:
        duration = max(p.duration_s for p in profiles.values())
        if duration <= 0:
            fail(("duration_s",), "the profiles are empty; give duration_s (seconds, or 'hold')")
        if math.isinf(duration):             # an open 'manual' segment: until stopped, as 'hold'
            duration = None
    vc = spec.velocity_compensation
    if cascade and vc:
        fail(("velocity_compensation",), "the cascade keeps the air spring that Sec. 5.4's compensation would "
                                         "cancel: leave it out (it is off with isolation)")
    vel_comp = (rig.velocity is not None and rig.velocity.compensation) if vc is None else vc
    if vel_comp and rig.velocity is None:
        fail(("velocity_compensation",), f"needs a velocity sensor; rig config {rig.path} has no 'velocity'")
    return LoadedExperiment(str(path), spec, merged, profiles, motion, tuple(faults), duration,
                            vel_comp and not open_loop and not cascade, open_loop, free=free, base=base,
                            isolation=gains, setpoint_range_pa=window)


def _platform_sensor(f: FaultCfg, loc: tuple, rig: RigConfig, fail) -> str:
    """A platform sensor's fault: its sensor's name as ``hal.platform.PlatformSensors`` names it
    (``stroke:s3``, ``payload_velocity:s3``, ``accel:base_1x``), checked against the rig."""
    if f.kind not in SENSOR_KINDS:
        fail(loc + ("kind",), f"fault kind {f.kind!r} cannot hit a sensor; sensor kinds: {', '.join(SENSOR_KINDS)}")
    ps = rig.platform_sensors
    if ps is None:
        fail(loc, f"rig config {rig.path} has no platform_sensors (its struts' LVDTs, geophones, accelerometers)")
    if f.accelerometer is not None:
        if f.sensor is not None or f.strut is not None:
            fail(loc + ("accelerometer",), "an accelerometer's fault names the accelerometer alone (no sensor, strut)")
        if f.accelerometer not in ps.accelerometers:
            fail(loc + ("accelerometer",), f"no accelerometer {f.accelerometer!r} in platform_sensors.accelerometers "
                                           f"(there: {', '.join(ps.accelerometers)})")
        return f"accel:{f.accelerometer}"
    if f.sensor not in ("stroke", "payload_velocity"):
        fail(loc + ("sensor",), "a platform strut's sensors are stroke (its LVDT) and payload_velocity (its geophone), "
                                "with strut: NAME; or give accelerometer: NAME")
    if f.strut not in rig.platform.struts:
        fail(loc + ("strut",), f"{'give the strut' if f.strut is None else f'no strut {f.strut!r}'}: one of "
                               f"{', '.join(rig.platform.struts)}")
    return f"{f.sensor}:{f.strut}"


def has_platform(rig: RigConfig) -> bool:
    """True when the rig config describes a platform (a ``platform:`` block: a base that moves
    in six axes); else the rig is one strut, moving along z."""
    return getattr(rig, "platform", None) is not None


def _excitation(spec: Experiment, rig: RigConfig, path: Path, fail) -> BaseMotion | ex.SixAxisMotion | None:
    """The base's motion under a free payload (None: still), built and checked before the run:
    along z for a strut, in six axes for a platform rig (:func:`six_axis_motion`)."""
    e = spec.excitation
    if spec.motion is not None and (e is not None or spec.isolation is not None):
        fail(("motion",), "motion prescribes the stroke; with a payload on the strut (excitation, isolation) "
                          "the stroke follows from the mechanics: give one or the other")
    platform = has_platform(rig)
    if rig.backend == "sim" and rig.strut is None and not platform:
        fail(("excitation",) if e is not None else ("isolation",),
             f"a payload on the strut needs the rig's strut block (payload_kg, damping, stroke limit); "
             f"rig config {rig.path} has none")
    if isinstance(e, ExternalEx):            # nothing played by rtctl: only its band to check
        nyquist = rig.loop.rate_hz / 2.0
        if not 0 < e.band_hz[0] < e.band_hz[1] < nyquist:
            fail(("excitation", "band_hz"), f"must be [low, high] in Hz with 0 < low < high < {nyquist:g} "
                                            f"(half the loop's rate); got {list(e.band_hz)}")
        return None
    if e is None or isinstance(e, StillEx):
        return None
    step = (rig.sim.step_s if rig.sim else 5e-4)
    if platform:
        return six_axis_motion(e, step, base_dir=path.parent, fail=fail, rig=rig)
    _along_z(e, rig, fail)
    return _one_axis(e, step, path.parent, ("excitation",), fail, rig)


def _along_z(e, rig: RigConfig, fail) -> None:
    """Refuses, in one line, an excitation a strut cannot play: the strut moves along z only."""
    platform = f"a platform's (a rig config with platform:; rig config {rig.path} is one strut)"
    if isinstance(e, AxesEx):
        fail(("excitation", "kind"), f"several axes at once (kind: axes) are {platform}; the strut moves along z "
                                     f"only: give one kind")
    if isinstance(e, LaunchSineEx):
        if e.axis != "axial":
            fail(("excitation", "axis"), f"the strut moves along z only: give axial; a lateral launch sine is {platform}")
    elif e.axis not in (None, "z"):
        fail(("excitation", "axis"), f"the strut moves along z only: give z or leave it out; axis {e.axis} is {platform}")
    if e.direction is not None:
        fail(("excitation", "direction"), f"the strut moves along z only: leave direction out; a direction is {platform}")


def _size(e, rotation: bool, loc: tuple, fail, rig: RigConfig | None) -> float:
    """A kind's size, SI: its amplitude (the sines) or RMS (random), m/s^2 along a translation,
    rad/s^2 along a rotation; the other unit's key refused, the value held to its range
    (``rtctl.ranges``: excitation.amplitude_m_s2 ...), one line each."""
    head = "rms" if isinstance(e, RandomEx) else "amplitude"
    want, other = (f"{head}_rad_s2", f"{head}_m_s2") if rotation else (f"{head}_m_s2", f"{head}_rad_s2")
    what = f"axis {e.axis}: a rotation" if rotation else "a translation"
    if getattr(e, other, None) is not None:
        fail(loc + (other,), f"{what}'s size is {want} ({'rad/s^2' if rotation else 'm/s^2'}), not {other}")
    value = getattr(e, want, None)
    if value is None:
        fail(loc + (want,), f"required key is missing ({what}'s {head}, {'rad/s^2' if rotation else 'm/s^2'})")
    why = refusal(f"excitation.{want}", value, rig)
    if why:
        fail(loc + (want,), why)
    return float(value)


def _one_axis(e, step: float, base_dir: Path, loc: tuple, fail, rig: RigConfig | None, *, rotation: bool = False,
              seed=None) -> BaseMotion:
    """One kind along one axis, as ``hal.excitation`` plays it (``seed``: a random kind's
    stream, default its own seed's). ``loc``: the kind's key path, for its one-line errors."""
    try:
        if isinstance(e, LaunchSineEx):
            return ex.launch_sine(_size(e, False, loc, fail, rig), f0_hz=e.f0_hz, f1_hz=e.f1_hz,
                                  octaves_per_min=e.octaves_per_min, start_s=e.start_s, ramp_s=e.ramp_s, step_s=step)
        if isinstance(e, CsvEx):
            if rotation:
                fail(loc + ("axis",), f"a recorded file is a translation's acceleration (t_s,a_m_s2): give x, y, z "
                                      f"or a direction, not {e.axis}")
            return ex.load_acceleration_csv(base_dir / e.file, highpass_hz=e.highpass_hz, start_s=e.start_s,
                                            ramp_s=e.ramp_s, step_s=step)
        size = _size(e, rotation, loc, fail, rig)
        if isinstance(e, SineEx):
            return ex.sine(size, e.frequency_hz, e.duration_s, start_s=e.start_s, ramp_s=e.ramp_s, step_s=step)
        if isinstance(e, SteppedSineEx):
            if (e.frequencies_hz is None) == (e.range_hz is None):
                fail(loc + ("frequencies_hz",), "give frequencies_hz (a list), or range_hz [low, high] "
                                                "with points (log-spaced), exactly one")
            if e.range_hz is not None and (e.points is None or not 0 < e.range_hz[0] < e.range_hz[1]):
                fail(loc + ("range_hz",), "must be [low, high] with 0 < low < high, and needs points")
            freqs = ex.stepped_frequencies(e.frequencies_hz, e.range_hz, e.points)
            return ex.stepped_sine(size, freqs, e.dwell_s, start_s=e.start_s, ramp_s=e.ramp_s, step_s=step)
        if isinstance(e, SweptSineEx):
            return ex.swept_sine(size, e.f0_hz, e.f1_hz, e.duration_s, log=e.sweep == "log",
                                 start_s=e.start_s, ramp_s=e.ramp_s, step_s=step)
        return ex.band_random(size, e.band_hz, e.duration_s, seed=e.seed if seed is None else seed, start_s=e.start_s,
                              ramp_s=e.ramp_s, step_s=step, design=_random_design(ex.random_band(e.band_hz, step), step))
    except ValueError as exc:
        fail(loc + ("file",) if isinstance(e, CsvEx) else loc, str(exc))


def six_axis_motion(spec, step_s: float, *, base_dir: Path = Path("."), fail=None,
                    rig: RigConfig | None = None) -> ex.SixAxisMotion:
    """The base's motion in six axes (``hal.excitation.SixAxisMotion``) of a parsed excitation
    ``spec`` at the sim's step ``step_s``: what a platform rig's sim plays (``hal.platform``).

    ``spec``: one kind along its ``axis`` (default z) or ``direction``; ``kind: random`` with
    ``axis: all`` (the six axes at once, uncorrelated: translations at rms_m_s2, rotations at
    rms_rad_s2); ``kind: launch_sine`` (lateral or axial); or ``kind: axes`` with ``each`` a list
    of these, played together. Each random component draws from a stream of its own: the
    seed's child for its axis (``hal.excitation.axis_stream``: x .. rz are 0 .. 5, a stated
    direction 6 on, in the order given; a second random on the same axis with the same seed
    the next child), so that no two are correlated. ``fail(loc, msg)`` raises the one-line
    error (default: a ConfigError naming ``excitation``); ``rig``: the rig config whose ranges
    (``rtctl.ranges``, its ``tuning.limits``) hold, default the ranges without a rig's.
    ``base_dir``: where a csv's file is. Not real-time (the random filter's design runs in a
    child process, ``_random_design``)."""
    if fail is None:
        def fail(loc, msg):
            raise ConfigError("excitation", _fmt(loc), msg)
    if isinstance(spec, (StillEx, ExternalEx)):
        fail(("excitation", "kind"), f"a {spec.kind} base moves no axis: six_axis_motion needs a kind that plays")
    items = ([(("excitation", "each", i), x) for i, x in enumerate(spec.each)] if isinstance(spec, AxesEx)
             else [(("excitation",), spec)])
    comps, taken, directions = [], {}, 0

    def stream(seed: int, k: int):
        n = taken.get((seed, k), 0)
        taken[(seed, k)] = n + 1
        return ex.axis_stream(seed, k, n)

    for loc, e in items:
        if isinstance(e, LaunchSineEx):
            try:
                g = ex.launch_direction(e.axis, e.direction)
            except ValueError as exc:
                fail(loc + ("direction",), str(exc))
            comps.append((g, _one_axis(e, step_s, base_dir, loc, fail, rig)))
            continue
        if e.axis is not None and e.direction is not None:
            fail(loc + ("direction",), "give axis or direction, not both")
        if isinstance(e, RandomEx) and e.axis == "all":
            rms = []
            for key in ("rms_m_s2", "rms_rad_s2"):
                value = getattr(e, key)
                if value is None:
                    fail(loc + (key,), "required key is missing (axis all shakes the translations at rms_m_s2, "
                                       "m/s^2, and the rotations at rms_rad_s2, rad/s^2)")
                why = refusal(f"excitation.{key}", value, rig)
                if why:
                    fail(loc + (key,), why)
                rms.append(value)
            for k, name in enumerate(ex.AXES):
                one = e.model_copy(update={"axis": name, "rms_m_s2": rms[0], "rms_rad_s2": None} if k < 3
                                   else {"axis": name, "rms_m_s2": None, "rms_rad_s2": rms[1]})
                comps.append((name, _one_axis(one, step_s, base_dir, loc, fail, rig, rotation=k >= 3,
                                              seed=stream(e.seed, k))))
            continue
        if e.direction is not None:
            try:
                g = ex.axis_vector(direction=e.direction)
            except ValueError as exc:
                fail(loc + ("direction",), str(exc))
            k, rotation = 6 + directions, False
            directions += 1
        else:
            name = e.axis or "z"
            g, k, rotation = ex.axis_vector(name), ex.AXES.index(name), name in ex.ROTATIONS
        seed = stream(e.seed, k) if isinstance(e, RandomEx) else None
        comps.append((g, _one_axis(e, step_s, base_dir, loc, fail, rig, rotation=rotation, seed=seed)))
    return ex.SixAxisMotion(comps, spec.kind)


@functools.lru_cache(maxsize=8)
def _random_design(band_hz: tuple[float, float], step_s: float) -> ex.RandomFilter:
    """A random excitation's filter (``hal.excitation.random_design``: scipy), designed in a
    child process so that the daemon never maps scipy (``rtctl.plant.plan_isolated``), once
    per band and step: ``rtctl set excitation.rms_m_s2`` resolves the experiment again while
    the loop runs, and finds it here."""
    from rtctl.plant import in_child

    return in_child(ex.random_design, band_hz, step_s, name="rtctl-design", what="the random excitation's filter design",
                    timeout_s=60.0)


def _isolation(spec: Experiment, rig: RigConfig, fail) -> tuple[IsolationGains, tuple[float, float]]:
    """The outer loop's gains in SI and its setpoints' range (Pa abs), checked against the rig."""
    iso = spec.isolation
    loc = ("isolation",)
    if has_platform(rig):
        return _platform_isolation(iso, rig, fail)
    if isinstance(iso, IsolationCfg):
        for key in ("modes", "residual"):
            if getattr(iso, key) is not None:
                fail(loc + (key,), f"a platform's modal loop's (a rig config with platform:); rig config {rig.path} "
                                   f"is one strut: leave it out")
        if iso.mode not in (None, "strut"):
            fail(loc + ("mode",), f"{iso.mode} is a platform's outer loop (a rig config with platform:); rig config "
                                  f"{rig.path} is one strut: give strut or leave it out")
        if not iso.active:
            iso = "off"
    if rig.strut is None:
        fail(loc, f"the outer loop needs the rig's strut block (areas, payload); rig config {rig.path} has none")
    if rig.stroke is None:
        fail(loc, f"the outer loop needs a stroke sensor (stroke: an LVDT), for the air spring's pressures; "
                  f"rig config {rig.path} has none")
    if not isinstance(iso, IsolationCfg):
        margin = 0.3 * 98066.5
        return IsolationGains(active=False), (rig.limits.min_pressure + margin, rig.limits.max_pressure - margin)
    if (iso.skyhook_n_s_per_m is None) == (iso.skyhook_damping_ratio is None):
        fail(loc + ("skyhook_n_s_per_m",), "give skyhook_n_s_per_m (N s/m) or skyhook_damping_ratio "
                                           "(of the strut at its work point), exactly one")
    for key in RANGES:                                  # the gains' physical ranges (rtctl.ranges)
        if key.startswith("isolation."):
            why = refusal(key, getattr(iso, key.split(".", 1)[1]), rig)
            if why:
                fail(loc + (key.split(".", 1)[1],), why)
    sensor = iso.sensor or ("payload_velocity" if rig.payload_velocity is not None else "payload_accel")
    if getattr(rig, sensor) is None:
        fail(loc + ("sensor",), f"rig config {rig.path} has no {sensor} sensor (a geophone: payload_velocity, "
                                f"or an accelerometer: payload_accel)")
    c_sky = iso.skyhook_n_s_per_m
    if c_sky is None:
        names = list(rig.chambers)
        lo = next(n for n in names if rig.chambers[n].side == "lower")
        up = next(n for n in names if rig.chambers[n].side == "upper")
        k = strut_stiffness(rig.chambers[lo].work_point, rig.chambers[up].work_point, geometry_of(rig, lo),
                            geometry_of(rig, up), rig.gas.n)
        c_sky = 2.0 * iso.skyhook_damping_ratio * math.sqrt(k * rig.strut.payload_kg)
    window = _setpoint_window(iso, rig, fail)
    geo, fn, extend = _geophone_extension(iso, rig, fail, sensor)
    return IsolationGains(active=True, skyhook_n_s_per_m=c_sky, relative_damping_n_s_per_m=iso.relative_damping_n_s_per_m,
                          position_n_per_m=iso.position_n_per_m, highpass_hz=iso.highpass_hz, sensor=sensor,
                          integrator_hz=iso.accel_integrator_hz, force_feedforward=iso.force_feedforward,
                          feedforward_lowpass_hz=iso.feedforward_lowpass_hz,
                          dropout_ramp_s=iso.dropout_ramp_s, geophone_hz=fn,
                          geophone_damping=geo.damping_ratio if geo is not None else 0.7,
                          geophone_extend_to_hz=extend), window


def _setpoint_window(iso: IsolationCfg, rig: RigConfig, fail) -> tuple[float, float]:
    """The outer loop's setpoints' range (Pa abs): ``setpoint_range``, or the limits less
    ``pressure_margin``; checked against the rig's limits and its chambers' work points."""
    loc = ("isolation",)
    lim = rig.limits
    span = lim.max_pressure - lim.min_pressure
    if not 0 <= iso.pressure_margin < 0.5 * span:
        fail(loc + ("pressure_margin",), f"must leave room between the limits ({span / 1e3:.0f} kPa apart), "
                                         f"got {iso.pressure_margin / 1e3:g} kPa")
    if iso.setpoint_range is not None:
        lo, hi = iso.setpoint_range
        if not lim.min_pressure < lo < hi < lim.max_pressure:
            fail(loc + ("setpoint_range",), f"must be [low, high] inside the rig's limits ({lim.min_pressure / 1e3:.1f} "
                                            f".. {lim.max_pressure / 1e3:.1f} kPa abs)")
        wp = [c.work_point for c in rig.chambers.values()]
        if not all(lo < w < hi for w in wp):
            fail(loc + ("setpoint_range",), "must hold every chamber's work point")
    return iso.setpoint_range or (lim.min_pressure + iso.pressure_margin, lim.max_pressure - iso.pressure_margin)


def _geophone_extension(iso: IsolationCfg, rig: RigConfig, fail, sensor: str):
    """(the geophone's config or None, its natural frequency or None, the extension's corner
    or None): ``geophone_extend_to_hz`` checked against the rig's ``payload_velocity``."""
    loc = ("isolation",)
    geo = getattr(rig, "payload_velocity", None) if sensor == "payload_velocity" else None
    fn = geo.natural_frequency_hz if geo is not None else None
    extend = iso.geophone_extend_to_hz
    if extend is None and fn is not None:
        fail(loc + ("geophone_extend_to_hz",), f"the geophone's own resonance ({fn:g} Hz, rig config {rig.path}) "
                                               f"must be compensated: give the corner to extend it down to, below "
                                               f"{fn:g} Hz (e.g. {fn / 5:.2g}), or 'none' to feed it back as it reads")
    if extend not in (None, "none"):
        if fn is None:
            fail(loc + ("geophone_extend_to_hz",), f"compensates the geophone's resonance: give its "
                                                   f"payload_velocity.natural_frequency_hz in rig config {rig.path}"
                 + ("" if sensor == "payload_velocity" else " (and isolation.sensor: payload_velocity)"))
        if not extend < fn:
            fail(loc + ("geophone_extend_to_hz",), f"must lie below the geophone's natural frequency "
                                                   f"({fn:g} Hz), got {extend:g} Hz")
    return geo, fn, None if extend == "none" else extend


def _platform_isolation(iso, rig: RigConfig, fail) -> tuple[PlatformGains, tuple[float, float]]:
    """A platform rig's outer loop (``isolation.mode`` decentralized or modal,
    rtctl.control.platform_loops): its gains in SI and its setpoints' range, checked."""
    loc = ("isolation",)
    lim = rig.limits
    margin = 0.3 * 98066.5
    if not isinstance(iso, IsolationCfg):            # off: the passive platform
        return PlatformGains(active=False), (lim.min_pressure + margin, lim.max_pressure - margin)
    if iso.mode in (None, "strut"):
        fail(loc + ("mode",), f"rig config {rig.path} is a platform: its outer loop is decentralized (today's "
                              f"loop on each strut's own sensors) or modal (skyhook per suspension mode), "
                              f"not {iso.mode or 'the strut default'}")
    modal = iso.mode == "modal"
    sky = [k for k in ("skyhook_n_s_per_m", "skyhook_damping_ratio") if getattr(iso, k) is not None]
    if modal:
        if sky:
            fail(loc + (sky[0],), "the modal loop damps each suspension mode: give isolation.modes (six "
                                  "{damping_ratio: x}), not a strut's skyhook")
    else:
        for key in ("modes", "residual"):
            if getattr(iso, key) is not None:
                fail(loc + (key,), "the modal loop's (isolation.mode: modal); decentralized runs each strut's own "
                                   "skyhook: leave it out")
        if len(sky) != 1 and iso.active:
            fail(loc + ("skyhook_n_s_per_m",), "give skyhook_n_s_per_m (N s/m) or skyhook_damping_ratio "
                                               "(of a strut at its work point under its share of the payload), "
                                               "exactly one")
    zeta = DEFAULT_MODE_DAMPING
    if iso.modes is not None:
        if len(iso.modes) != 6:
            fail(loc + ("modes",), f"give six modes' damping ratios (one per suspension mode, lowest first as "
                                   f"rtctl platform lists them), got {len(iso.modes)}")
        zeta = tuple(m.damping_ratio for m in iso.modes)
        for j, z in enumerate(zeta):
            if not z <= DAMPING_RATIO_MAX:
                fail(loc + ("modes", j, "damping_ratio"), f"must be within 0 .. {DAMPING_RATIO_MAX:g} (an added "
                                                          f"damping ratio), got {z:g}")
    if iso.sensor not in (None, "payload_velocity"):
        fail(loc + ("sensor",), "a platform's outer loops feed back each strut's colocated geophone "
                                "(payload_velocity)")
    for key in RANGES:                                  # the gains' physical ranges (rtctl.ranges)
        if key.startswith("isolation.") and key.split(".", 1)[1] in IsolationCfg.model_fields:
            value = getattr(iso, key.split(".", 1)[1])
            why = refusal(key, value, rig) if value is not None else None
            if why:
                fail(loc + (key.split(".", 1)[1],), why)
    c_sky = iso.skyhook_n_s_per_m or 0.0
    if iso.skyhook_damping_ratio is not None:
        from rtctl.platform.model import platform_of

        pf = platform_of(rig, lambda where, msg: fail(where, msg))
        k, m = float(pf.stiffness_n_per_m.mean()), float(pf.force_n.mean()) / pf.g
        c_sky = 2.0 * iso.skyhook_damping_ratio * math.sqrt(k * m)
    window = _setpoint_window(iso, rig, fail)
    geo, fn, extend = _geophone_extension(iso, rig, fail, "payload_velocity")
    res = iso.residual or ResidualCfg()
    return PlatformGains(active=iso.active, mode=iso.mode, skyhook_n_s_per_m=c_sky,
                         relative_damping_n_s_per_m=iso.relative_damping_n_s_per_m,
                         position_n_per_m=iso.position_n_per_m, highpass_hz=iso.highpass_hz,
                         force_feedforward=iso.force_feedforward, feedforward_lowpass_hz=iso.feedforward_lowpass_hz,
                         dropout_ramp_s=iso.dropout_ramp_s, geophone_hz=fn,
                         geophone_damping=geo.damping_ratio if geo is not None else 0.7,
                         geophone_extend_to_hz=extend, mode_damping=tuple(float(z) for z in zeta),
                         residual_threshold_m_s=res.threshold_m_s, residual_time_s=res.time_s), window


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
        rig = load_rig(rig_named(named, path.parent) if named else default_paths()[0])
    spec = validate(data, Experiment, path, node, {"p_atm": rig.gas.atmosphere})
    return resolve(spec, rig, path, node)

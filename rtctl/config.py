"""The rig config: schema, loading and validation.

A rig config is YAML read with ``yaml.safe_load`` and validated strictly (pydantic, strict
mode): unknown keys, wrong types, NaN/inf, missing keys and impossible combinations are
errors, reported as ONE line naming the file, the line, the key path and what is allowed::

    config/sim.yaml:31: mpc.Hu: must be <= mpc.Hp (12), got 16

Physics is SI inside the code; in the file each value names its unit in its key
(``volume_l``, ``period_s``) or, for pressures, in its value (``"4.4 kgf/cm2 gauge"``).
"""

from __future__ import annotations

import re
import reprlib
import types
import typing
from pathlib import Path
from typing import Annotated, Any, Literal, Union

import yaml
from pydantic import (BaseModel, BeforeValidator, ConfigDict, Field, PrivateAttr, Tag, ValidationError, create_model,
                      ValidationInfo)

from hal.physics import pneumatic_force
from rtctl.errors import ConfigError
from rtctl.ranges import check_rig
from rtctl.units import P_ATM, parse_pressure, parse_pressure_delta

__all__ = ["ConfigError", "RigConfig", "load_rig", "load_yaml", "validate", "check_file"]


# --------------------------------------------------------------------------- field types
def _pressure(value: Any, info: ValidationInfo) -> float:
    p_atm = (info.context or {}).get("p_atm", P_ATM)
    return parse_pressure(value, p_atm)


def _delta(value: Any) -> float:
    return parse_pressure_delta(value)


#: A pressure difference with its unit ('0.2 kgf/cm2'); Pa after validation.
Delta = Annotated[float, BeforeValidator(_delta)]
#: A pressure given with unit and reference in the file; Pa absolute after validation.
Pressure = Annotated[float, BeforeValidator(_pressure)]
Positive = Annotated[float, Field(gt=0)]
NonNegative = Annotated[float, Field(ge=0)]
Volts = Annotated[float, Field(ge=-10.0, le=10.0)]


def _list_to_tuple(value: Any) -> Any:
    return tuple(value) if isinstance(value, list) else value


#: ``[low, high]`` in the file (YAML has lists, not tuples).
Pair = Annotated[tuple[float, float], BeforeValidator(_list_to_tuple)]
PressurePair = Annotated[tuple[Pressure, Pressure], BeforeValidator(_list_to_tuple)]


class Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", strict=True, allow_inf_nan=False, frozen=True)


def override_of(base: type[Strict]) -> type[Strict]:
    """A model with every field of ``base``, each optional (None: keep the rig's value), with
    the same types and constraints; a field that is itself a section is overridden key by
    key (its own ``override_of``). An experiment's override of a rig section, declared once,
    with the section: a field added to the rig is overridable at once. See :func:`overridden`."""
    fields = {}
    for name, f in base.model_fields.items():
        ann = f.annotation
        if isinstance(ann, type) and issubclass(ann, Strict):
            ann = override_of(ann)
        elif f.metadata:                                  # Field(ge=...) and the like
            ann = Annotated[(ann, *f.metadata)]
        fields[name] = (ann | None, None)
    return create_model(f"{base.__name__}Override", __base__=Strict, __doc__=f"{base.__name__}, every key optional.",
                        **fields)


def overridden(section: Strict, override: Strict) -> Strict:
    """``section`` with the keys ``override`` gives (not None) replaced, sections key by key.
    Not validated again here: the caller runs the rig's cross-key checks on the result."""
    update = {}
    for name in type(override).model_fields:
        value = getattr(override, name)
        if value is not None:
            current = getattr(section, name)
            update[name] = overridden(current, value) if isinstance(current, Strict) else value
    return section.model_copy(update=update)


# --------------------------------------------------------------------------- schema
#: A share of the loop's ticks, 0..1 (1: every tick; a bound of 1 is never passed).
Share = Annotated[float, Field(gt=0, le=1)]


class MissedIsolationCfg(Strict):
    """With the outer loop on: past ``degrade`` it ramps to the passive strut (the run goes
    on, degraded), past ``vent`` the run vents (fault ``missed_ticks``)."""

    degrade: Share = 0.2
    vent: Share = 0.6


class MissedPressureCfg(Strict):
    """Without an active outer loop (setpoints from profiles, the passive strut): past ``vent``
    the run vents (fault ``missed_ticks``)."""

    vent: Share = 0.6


class MissedShareCfg(Strict):
    """``loop.max_missed_share``: the share of the loop's ticks missed over the last
    ``window_s``, and the bounds it may not pass, per outer-loop mode (README). Measured on the
    fast sim (isolation_active.yaml's shaking, read blocks every second): the cascade holds a
    share of 0.5 in blocks of 250 ms or less and is unstable at 0.5 in blocks of 500 ms (a
    stroke fault); the passive strut holds 0.8."""

    window_s: Annotated[float, Field(gt=0, le=60)] = 2.0
    active_isolation: MissedIsolationCfg = MissedIsolationCfg()
    pressure_only: MissedPressureCfg = MissedPressureCfg()


class Loop(Strict):
    rate_hz: Annotated[float, Field(gt=0, le=20000)] = 1000.0
    timing: Literal["hardware", "on_demand"] = "on_demand"
    spin_us: Annotated[float, Field(ge=0)] = 200.0     # sleep until this long before the deadline, then spin
    priority: Annotated[int, Field(ge=0, le=99)] = 80  # SCHED_FIFO priority of the loop thread (0: none)
    # SCHED_FIFO priority of the daemon's other threads and its recorder's writer process
    # (0: none; ignored when priority is 0): below the loop's, above every ordinary process,
    # so that a busy machine (a browser, a build) cannot stop one of them while it holds the
    # interpreter lock the loop needs, or starve the writer that serves the tap (README).
    helper_priority: Annotated[int, Field(ge=0, le=98)] = 1
    cpu: Annotated[int, Field(ge=0)] | None = None     # pin the loop thread to this CPU
    lock_memory: bool = True
    max_missed_share: MissedShareCfg = MissedShareCfg()


class Gas(Strict):
    supply: Pressure
    atmosphere: Pressure = P_ATM
    temperature_k: Positive = 293.15
    n: Annotated[float, Field(ge=1.0, le=1.4)] = 1.2


class ValvePhysics(Strict):
    conductance_l_per_s_bar: Positive
    critical_ratio: Annotated[float, Field(ge=0.0, lt=1.0)]
    leakage_l_per_s_bar: NonNegative = 0.0
    range_v: Pair = (0.0, 10.0)
    centre_v: float = 5.0


class Bleed(Strict):
    conductance_l_per_s_bar: Positive
    critical_ratio: Annotated[float, Field(ge=0.0, lt=1.0)]


class QpCfg(Strict):
    """``mpc.solver: qp``: Eq. 28 solved with the limits inside (DAQP), ``rtctl.control.qplaw``."""

    # The predicted pressures are kept within [limits.min_pressure, limits.max_pressure - this]
    # over the horizon (soft: never infeasible), so the safety block's limit is not reached.
    pressure_margin: Delta = 0.1 * 98066.5
    # The output limits' slack costs this many times a tracking error of the same size at the
    # horizon's heaviest weight (alpha^(Hp-1) q): dimensionless, the higher the harder the limit.
    slack_weight: Positive = 1.0e4
    # DAQP's cap per step; a step that reaches it applies the gain law's command. A warm-started
    # step takes 1-5 here; DAQP's last iteration confirms the optimum, so 1 fails every step.
    max_iterations: Annotated[int, Field(ge=1)] = 100


class Mpc(Strict):
    period_s: Positive = 0.05
    # At most 500 MPC steps (25 s at 50 ms, far past this plant's settling): the design's
    # matrices are Hp x Hp, and a horizon of billions (a fuzzed config) asked for 35 GiB.
    Hp: Annotated[int, Field(ge=1, le=500)]
    Hu: Annotated[int, Field(ge=1)]
    q: Positive = 1.5          # weight of the tracking error in (kgf/cm^2)^-2, as the paper's q (Eq. 36)
    alpha: Positive
    rho: Positive = 1.0
    H: NonNegative = 1.0
    max_move_v: Positive | None = None
    # Setpoint lookahead of Eq. 37's command horizon generator, in MPC steps (0..Hp). Hp is
    # the full window; with alpha > 1 the far weights then make the law swing the wrong way
    # before a step (README). 1 anticipates a step by one MPC period: least tracking error.
    preview_steps: Annotated[int, Field(ge=0)] = 1
    # Spread the chambers' MPC steps over the ticks of the MPC period (chamber i at tick
    # i N / n of it), so that no tick carries every chamber's step; each keeps its period.
    stagger: bool = False
    # gain: the paper's law, the unconstrained optimum (Eq. 30) rate-limited and clipped.
    # qp: Eq. 28 solved every MPC step with the valve, move and pressure limits inside (DAQP).
    solver: Literal["gain", "qp"] = "gain"
    qp: QpCfg = QpCfg()


class PhysicsModel(Strict):
    """Linearise the chamber from the physics at its work point (Eqs. 14-18)."""

    source: Literal["physics"]
    dead_time_s: NonNegative = 0.0


class FirstOrderModel(Strict):
    """K / (1 + T s), as identified on the rig (e.g. by ``rtctl identify``)."""

    source: Literal["first_order"]
    K_kgf_cm2_per_v: Positive
    T_s: Positive
    u0_v: Volts
    dead_time_s: NonNegative = 0.0


class StateSpaceModel(Strict):
    """General continuous-time model: input volts about u0, output Pa about the work point."""

    source: Literal["state_space"]
    A: list[list[float]]
    B: list[list[float]]
    C: list[list[float]]
    u0_v: Volts
    dead_time_s: NonNegative = 0.0


_MODEL_TAGS = ("physics", "first_order", "state_space")
ChamberModelCfg = Annotated[
    Union[PhysicsModel, FirstOrderModel, StateSpaceModel], Field(discriminator="source")
]


class Sensor(Strict):
    channel: str
    range_v: Pair = (0.0, 10.0)
    pressure_range: PressurePair


class Output(Strict):
    channel: str
    safe_v: Volts = 0.0
    rest_v: Volts = 5.0


class Chamber(Strict):
    side: Literal["upper", "lower"]
    volume_l: Positive
    # The piston area on this side (the upper side: the bore minus the rod), or the chamber's
    # effective length l0 = V / A (the paper's l_u0, l_d0): give exactly one.
    area_cm2: Positive | None = None
    half_length_mm: Positive | None = None
    work_point: Pressure
    model: ChamberModelCfg = PhysicsModel(source="physics")
    limits_v: Pair = (0.0, 10.0)
    sensor: Sensor
    output: Output


class Velocity(Strict):
    channel: str
    gain_m_s_per_v: float
    offset_m_s: float = 0.0
    range_v: Pair = (-10.0, 10.0)
    compensation: bool = True


class Geophone(Strict):
    """The payload's absolute velocity: ``v = offset + gain * volts``.

    ``natural_frequency_hz``/``damping_ratio``: the geophone's own resonance (its data sheet:
    1-4.5 Hz, about 0.7 with its shunt); below it the reading falls off and leads. None: a
    velocity sensor flat to DC. The outer loop compensates it with ``isolation.geophone_extend_to_hz``.
    """

    channel: str
    gain_m_s_per_v: float
    offset_m_s: float = 0.0
    range_v: Pair = (-10.0, 10.0)
    natural_frequency_hz: Positive | None = None
    damping_ratio: Positive = 0.7


class Accelerometer(Strict):
    """An acceleration: ``a = offset + gain * volts``."""

    channel: str
    gain_m_s2_per_v: float
    offset_m_s2: float = 0.0
    range_v: Pair = (-10.0, 10.0)


class Lvdt(Strict):
    """The stroke, payload minus base displacement: ``s = offset + gain * volts``."""

    channel: str
    gain_mm_per_v: float
    offset_mm: float = 0.0
    range_v: Pair = (-10.0, 10.0)


class Strut(Strict):
    """The isolator's mechanics (Fig. 1): the payload it carries, the oil damper, the end stops."""

    payload_kg: Positive
    damping_n_s_per_m: NonNegative            # the oil damper across the strut (orifices open)
    stroke_limit_mm: Positive                 # the mechanical end stops at +/- this stroke
    end_stop_stiffness_n_per_m: Positive = 2.0e6   # the sim's contact at an end stop
    end_stop_damping_n_s_per_m: NonNegative = 2.0e3
    gravity_m_s2: Positive = 9.80665
    balance_tolerance: Annotated[float, Field(gt=0, le=0.5)] = 0.02   # of the weight, see rtctl check


# --------------------------------------------------------------------------- the platform
# A platform of struts under one rigid payload (``platform:``): the schema here, the checks
# across keys and the kinematics in rtctl.platform (``rtctl platform CONFIG``).
def _three(what: str):
    def check(value: Any) -> Any:
        if isinstance(value, list) and len(value) != 3:
            raise ValueError(f"must be {what}, got {_short(value)}")
        return _list_to_tuple(value)
    return BeforeValidator(check)


#: A point in the platform's base frame, ``[x, y, z]`` in metres (z up, against gravity).
Vec3 = Annotated[tuple[float, float, float], _three("[x, y, z], three numbers")]
#: A 3 x 3 matrix, three rows.
Matrix3 = Annotated[tuple[Vec3, Vec3, Vec3], _three("three rows of three numbers, [[xx, xy, xz], [yx, yy, yz], [zx, zy, zz]]")]

#: The strut's mechanics of today (Strut: the oil damper, the end stops) for each strut of a
#: platform; the payload, gravity and the balance are the platform's.
_StrutMechanics = create_model("StrutMechanics", __base__=Strict, __doc__="The strut's mechanics (Strut, per strut).",
                               **{n: (f.annotation, f) for n, f in Strut.model_fields.items()
                                  if n not in ("payload_kg", "gravity_m_s2", "balance_tolerance")})


class PlatformStrut(_StrutMechanics):
    """One strut of the platform: its two chambers (keys of ``chambers:``), today's strut's
    mechanics, and its joints in the base frame (or the platform's ``layout:`` gives them)."""

    lower: str
    upper: str
    base_m: Vec3 | None = None           # a_i, the joint on the base
    payload_m: Vec3 | None = None        # b_i, the joint on the payload at rest


class OctoStrutLayout(Strict):
    """Liu, Zheng & Huang's octo-strut: four pairs of struts between two rings (rtctl.platform.layout)."""

    kind: Literal["octo_strut"]
    base_radius_m: Positive
    payload_radius_m: Positive
    base_height_m: float = 0.0
    payload_height_m: float
    base_pair_deg: Annotated[float, Field(ge=0, lt=90)]       # the two joints of a base pair, this far apart
    payload_pair_deg: Annotated[float, Field(ge=0, lt=90)]
    rotation_deg: float = 0.0                                 # base pair 1's centre, from +x toward +y


class CubicLayout(Strict):
    """The cubic hexapod: six struts on six edges of a cube standing on a corner (rtctl.platform.layout)."""

    kind: Literal["cubic"]
    edge_m: Positive
    centre_m: Vec3
    base_height_m: float | None = None       # the planes of the joints (None: the edges' own ends)
    payload_height_m: float | None = None
    rotation_deg: float = 0.0


class PlatformPayload(Strict):
    mass_kg: Positive
    com_m: Vec3                              # the centre of mass, at rest
    inertia_kg_m2: Matrix3                   # about the centre of mass, along the base frame's axes


class PlatformCfg(Strict):
    struts: Annotated[dict[str, PlatformStrut], Field(min_length=1)]
    layout: Annotated[Union[OctoStrutLayout, CubicLayout], Field(discriminator="kind")] | None = None
    payload: PlatformPayload
    point_m: Vec3 | None = None              # P, the point J, K and M are taken about (None: the centre of mass)
    gravity_m_s2: Positive = 9.80665
    # A strut's fault (its valve stuck, its LVDT or geophone lost, its stroke at a stop): 'hold'
    # seals that strut (its valves at valve.centre_v) and the run goes on degraded without it (one
    # strut may fail); 'vent' vents the whole platform.
    on_strut_fault: Literal["hold", "vent"] = "hold"


# The platform's sensors (``platform_sensors:``): each strut's LVDT and colocated geophone, and
# accelerometers on the base and the payload; the sim's noise and offsets are sim.sensor_noise's
# and sim.sensors' (stroke, payload_velocity, payload_accel), as the strut's sensors have them.
def _without_channel(cls: type[Strict], doc: str) -> type[Strict]:
    return create_model(f"Platform{cls.__name__}", __base__=Strict, __doc__=doc,
                        **{n: (f.annotation, f) for n, f in cls.model_fields.items() if n != "channel"})


PlatformLvdt = _without_channel(Lvdt, "Every strut's LVDT (Lvdt without its channel): s = offset + gain * volts.")
PlatformGeophone = _without_channel(Geophone, "Every strut's colocated geophone (Geophone without its channel).")
PlatformAccelerometerScale = _without_channel(Accelerometer, "Every accelerometer's scaling (Accelerometer "
                                                             "without its channel).")


class PlatformStrutChannels(Strict):
    """One strut's two sensor channels."""

    lvdt: str
    geophone: str


class PlatformAccelerometerCfg(Strict):
    """An accelerometer fixed to the base or the payload at ``point_m`` (m, the base frame at
    rest), sensitive along ``direction`` (normalised), on ``channel``."""

    body: Literal["base", "payload"]
    point_m: Vec3
    direction: Vec3
    channel: str


class PlatformSensorsCfg(Strict):
    lvdt: PlatformLvdt                                    # type: ignore[valid-type]
    geophone: PlatformGeophone                            # type: ignore[valid-type]
    accelerometer: PlatformAccelerometerScale             # type: ignore[valid-type]
    struts: Annotated[dict[str, PlatformStrutChannels], Field(min_length=1)]
    accelerometers: dict[str, PlatformAccelerometerCfg] = {}


class Limits(Strict):
    max_pressure: Pressure
    min_pressure: Pressure
    max_stroke_mm: Positive | None = None     # beyond it (either way) the run vents: inside the end stops


class SafetyCfg(Strict):
    """Thresholds of the per-tick checks and of the vent (defaults suit the paper's rig)."""

    max_rate_pa_per_s: Positive = 5.0e6      # physical max at full opening is about 2e6 Pa/s
    stuck_time_s: Positive = 1.0
    stuck_valve_move_v: Positive = 0.5
    overrun_consecutive: Annotated[int, Field(ge=1)] = 5
    overrun_window_ticks: Annotated[int, Field(ge=1)] = 1000
    overrun_window_max: Annotated[int, Field(ge=1)] = 50
    tracking_error: Delta = 0.5 * 98066.5   # off the setpoint this far with the valve saturated...
    tracking_time_s: Positive = 3.0         # ...this long is a fault (lost supply, stuck valve)
    vent_until: Pressure = P_ATM + 0.1 * 98066.5
    vent_timeout_s: Positive = 10.0
    stall_timeout_s: Positive = 0.2
    # The outer loop's payload sensor is stuck if its reading stays bit-identical this long while
    # the stroke moves more than payload_stuck_stroke_mm: the run then goes on degraded.
    payload_stuck_time_s: Positive = 0.5
    payload_stuck_stroke_mm: Positive = 0.05


class Grpc(Strict):
    address: str
    session: str = "rtctl"


class Ni(Strict):
    device: str
    product_type: str | None = "PXI-6070E"
    terminal_config: Literal["RSE", "NRSE", "DIFF", "DEFAULT"] = "RSE"
    heartbeat_line: str | None = None
    # A spare AI input added to the scan when hardware timing is refused for an odd number of
    # channels (DAQmx -200820, some E-series cards): e.g. ai15. Its readings are ignored.
    ai_pad_channel: str | None = None
    timeout_s: Positive = 1.0
    grpc: Grpc | None = None


class SensorNoise(Strict):
    """The sim's noise on the strut's other sensors, 1 sigma, in each key's unit."""

    velocity_m_s: NonNegative = 0.0
    payload_velocity_m_s: NonNegative = 2.0e-5
    payload_accel_m_s2: NonNegative = 2.0e-3
    base_accel_m_s2: NonNegative = 2.0e-3
    stroke_mm: NonNegative = 0.002


class SimVelocitySensor(Strict):
    """The sim's stroke-rate sensor: it reads the truth plus ``offset_m_s``."""

    offset_m_s: float = 0.0


class SimGeophone(Strict):
    """The sim's payload geophone: the truth through its own resonance (None: flat), plus ``offset_m_s``."""

    offset_m_s: float = 0.0
    natural_frequency_hz: Positive | None = None
    damping_ratio: Positive = 0.7


class SimAccelerometer(Strict):
    """The sim's accelerometer: the truth plus a bias ``offset_m_s2`` (9.81 for gravity on a
    DC-coupled one) that drifts by ``drift_m_s2_per_s``."""

    offset_m_s2: float = 0.0
    drift_m_s2_per_s: float = 0.0


class SimLvdt(Strict):
    """The sim's LVDT: the truth plus ``offset_mm``."""

    offset_mm: float = 0.0


class SimSensors(Strict):
    """What the sim's sensors add to what they measure, as real ones do (``hal.rig.SensorModel``)."""

    velocity: SimVelocitySensor = SimVelocitySensor()
    payload_velocity: SimGeophone = SimGeophone()
    payload_accel: SimAccelerometer = SimAccelerometer()
    base_accel: SimAccelerometer = SimAccelerometer()
    stroke: SimLvdt = SimLvdt()


class SimCfg(Strict):
    step_s: Positive = 0.0005
    valve_time_constant_s: NonNegative = 0.005
    noise_pa: NonNegative = 150.0
    sensor_noise: SensorNoise = SensorNoise()
    sensors: SimSensors = SimSensors()
    quantise: bool = True
    seed: int = 1


class Tuning(Strict):
    """Live tuning of a running rtctl (``rtctl set``, README "Live tuning").

    ``group``: besides the daemon's own user, the members of this group may change settings
    (the socket's peer credentials decide); None: the daemon's user only. ``ramp_s``: an
    outer-loop gain change (and velocity compensation switched) goes linearly from the old
    value to the new over this time. ``min_interval_s``: accepted changes at most this often.
    """

    group: str | None = None
    ramp_s: NonNegative = 1.0
    min_interval_s: NonNegative = 1.0
    # Narrower ranges of tuned values than rtctl.ranges.RANGES' (key -> [min, max], SI as the
    # key's unit): checked in the files and by rtctl set; a widening is a config error.
    limits: dict[str, Pair] = {}


class Recording(Strict):
    """How a run's data is kept on disk (``rtctl.runtime.record``). Without a rotation key the
    run writes one ``data.tdms``; with one it writes ``data-0001.tdms``, ``data-0002.tdms``, ...
    each a whole TDMS file, the next begun when this one holds ``rotate_every_h`` hours of
    rows or reaches ``rotate_mb`` megabytes (10^6 bytes), whichever comes first."""

    rotate_every_h: Positive | None = None
    rotate_mb: Positive | None = None
    # Below this much free space (10^9 bytes) on the run folder's disk, the recorder keeps a
    # decimated record (min/max/mean per 0.1 s) instead of every tick; None: every tick
    # until the disk is full (then the write error vents the run).
    min_free_gb: NonNegative | None = None
    # How often the writer puts the rows onto the disk itself (fdatasync), seconds: a power
    # cut or a host crash then loses at most this much of the record. 'none': when the
    # kernel's writeback does (vm.dirty_expire_centisecs: 30 s by default, longer on some hosts).
    sync_every_s: Positive | Literal["none"] = 5.0
    # The triggered captures' own budget (rtctl capture), 10^9 bytes of the run folder: a capture
    # that would pass it is refused or its trigger stopped, the run goes on. The default (20)
    # is what a week of heavy use does not meet: 200 of the longest captures a day (60 s at
    # 1 kHz, 19 channels: 9.1 MB each) for 7 days is 12.8 GB. Captures never take the space
    # min_free_gb keeps for the run's record either.
    captures_max_gb: Positive = 20.0
    # The captures' files at most (inodes: a capture is its folder, data.tdms and capture.json):
    # 30000 is 10,000 captures, 50 a day for 200 days. Their bytes count as the disk gives
    # them (allocated blocks), and the disk's last 10,000 inodes are never a capture's.
    captures_max_files: Annotated[int, Field(ge=3)] = 30_000


class RigConfig(Strict):
    kind: Literal["rig"] = "rig"
    name: str
    backend: Literal["sim", "ni"]
    loop: Loop = Loop()
    gas: Gas
    valve: ValvePhysics
    bleed: Bleed | None = None
    mpc: Mpc
    chambers: Annotated[dict[str, Chamber], Field(min_length=1)]
    strut: Strut | None = None
    platform: PlatformCfg | None = None           # struts under one payload (rtctl.platform)
    platform_sensors: PlatformSensorsCfg | None = None   # its struts' LVDTs, geophones, accelerometers
    velocity: Velocity | None = None            # the stroke rate ds/dt, for Sec. 5.4's compensation
    payload_velocity: Geophone | None = None
    payload_accel: Accelerometer | None = None
    base_accel: Accelerometer | None = None
    stroke: Lvdt | None = None
    limits: Limits
    safety: SafetyCfg = SafetyCfg()
    recording: Recording = Recording()
    tuning: Tuning = Tuning()
    sim: SimCfg | None = None
    ni: Ni | None = None
    _path: str = PrivateAttr("config")

    @property
    def path(self) -> str:
        """The file this config was read from."""
        return self._path


# --------------------------------------------------------------------------- loading
class _Loader(yaml.SafeLoader):
    """``yaml.SafeLoader`` reading numbers as engineers write them.

    PyYAML follows YAML 1.1, whose floats need a dot: ``5e-2`` and ``1e6`` would be strings
    (and then "not a valid number"). This loader also resolves YAML 1.2's floats
    (``5e-2``, ``1E6``, ``-2.5e+3``, ``.5``) as numbers, in every file rtctl reads.
    """


_Loader.yaml_implicit_resolvers = {k: list(v) for k, v in yaml.SafeLoader.yaml_implicit_resolvers.items()}
_FLOAT_12 = re.compile(r"^[-+]?(?:[0-9][0-9_]*(?:\.[0-9_]*)?|\.[0-9_]+)[eE][-+]?[0-9]+$")
for _first in "-+0123456789.":
    _Loader.yaml_implicit_resolvers.setdefault(_first, []).insert(0, ("tag:yaml.org,2002:float", _FLOAT_12))


def _duplicates(node: yaml.Node | None, path: tuple = (), seen: set | None = None) -> tuple[tuple, int, int] | None:
    """The first key given twice in one mapping: (key path, first line, second line).

    Each node is looked at once: an alias points at a node already seen (a recursive alias,
    or a 'billion laughs' of nested ones, would otherwise never end)."""
    seen = set() if seen is None else seen
    if node is None or id(node) in seen:
        return None
    seen.add(id(node))
    if isinstance(node, yaml.MappingNode):
        keys: dict = {}
        for k, v in node.value:
            key = k.value if isinstance(k, yaml.ScalarNode) else None
            if key is not None and key in keys:
                return path + (key,), keys[key], k.start_mark.line + 1
            if key is not None:
                keys[key] = k.start_mark.line + 1
            found = _duplicates(v, path + ((key if key is not None else "?"),), seen)
            if found:
                return found
    elif isinstance(node, yaml.SequenceNode):
        for i, v in enumerate(node.value):
            found = _duplicates(v, path + (i,), seen)
            if found:
                return found
    return None


def load_yaml(path: str | Path) -> tuple[Any, yaml.Node | None]:
    """Read a YAML file safely; returns (data, node tree for line numbers). Raises ConfigError.

    A key given twice in one mapping is refused (YAML would keep the last silently), and
    numbers in scientific notation (``5e-2``) are numbers (see :class:`_Loader`).
    """
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise ConfigError(path, "", "no such file") from None
    except IsADirectoryError:
        raise ConfigError(path, "", "is a directory, expected a YAML file") from None
    except UnicodeDecodeError as exc:
        raise ConfigError(path, "", f"not a text file (byte {exc.start} is not UTF-8); expected YAML") from None
    except OSError as exc:
        raise ConfigError(path, "", f"cannot read: {(exc.strerror or str(exc)).lower()}") from None
    if not text.strip():
        raise ConfigError(path, "", "is empty; expected YAML keys (see config/ for examples)")
    try:
        node = yaml.compose(text, Loader=_Loader)
        twice = _duplicates(node)
        if twice is None:
            data = yaml.load(text, Loader=_Loader)  # noqa: S506 (a SafeLoader)
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        problem = getattr(exc, "problem", None) or str(exc).splitlines()[0]
        raise ConfigError(path, "", f"not valid YAML: {problem}",
                          line=mark.line + 1 if mark else None) from None
    if twice is not None:
        loc, first, second = twice
        raise ConfigError(path, _fmt(loc), f"given twice, at lines {first} and {second}; give each key once "
                                           f"(YAML would silently keep the last)", line=second)
    return data, node


def line_of(node: yaml.Node | None, loc: tuple) -> int | None:
    """The 1-based line of the deepest node along ``loc`` that exists in the file."""
    line = None
    for key in loc:
        if node is None:
            break
        line = node.start_mark.line + 1
        if isinstance(node, yaml.MappingNode):
            nxt = None
            for k, v in node.value:
                if k.value == str(key):
                    nxt, line = v, k.start_mark.line + 1
                    break
            node = nxt
        elif isinstance(node, yaml.SequenceNode) and isinstance(key, int) and key < len(node.value):
            node = node.value[key]
        else:
            node = None
    if node is not None:
        line = node.start_mark.line + 1
    return line


def _model_at(cls: Any, loc: tuple) -> Any:
    """The schema type reached by following ``loc`` from ``cls`` (for 'allowed keys')."""
    for key in loc:
        cls = _unwrap(cls)
        if typing.get_origin(cls) in (Union, types.UnionType):  # a tagged union: pick the tag's model
            members = [m for m in typing.get_args(cls) if _tag_of(m) == key]
            # a plain union (``isolation: IsolationCfg | "off"``): pydantic names the member by its class
            members = members or [m for m in typing.get_args(cls) if getattr(_unwrap(m), "__name__", None) == key]
            if not members:
                return None
            cls = members[0]
            continue
        if isinstance(cls, type) and issubclass(cls, BaseModel):
            field = cls.model_fields.get(str(key))
            if field is None:
                return None
            cls = field.annotation
        elif typing.get_origin(cls) is dict:
            cls = typing.get_args(cls)[1]
        elif typing.get_origin(cls) in (list, tuple):
            cls = typing.get_args(cls)[0]
        else:
            return None
    return _unwrap(cls)


def _tag_of(member: Any) -> str | None:
    """The tag of one member of a discriminated union (``Tag`` metadata or a ``source`` literal)."""
    if typing.get_origin(member) is Annotated:
        for meta in typing.get_args(member)[1:]:
            if isinstance(meta, Tag):
                return meta.tag
        member = typing.get_args(member)[0]
    for key in ("source", "kind"):                     # model.source; layout.kind, excitation.kind, motion.kind
        if isinstance(member, type) and issubclass(member, BaseModel) and key in member.model_fields:
            args = typing.get_args(member.model_fields[key].annotation)
            return args[0] if args else None
    return None


def _user_loc(raw: tuple, data: Any = None) -> tuple:
    """The key path as written in the file: without the tags pydantic adds for unions (a
    discriminated union's tag; a plain union's member, by its class name, ``isolation:
    IsolationCfg | 'off'``, its literal, or a constrained number's ``constrained-float``;
    with the file's ``data``, a ``kind:`` union's tag, ``excitation.sine.amplitude_m_s2``
    where the file has ``excitation: {kind: sine, ...}``)."""
    out, node = [], data
    for i, k in enumerate(raw):
        if isinstance(node, dict) and isinstance(k, str) and k not in node and node.get("kind") == k:
            continue                                       # the tag of the node's kind
        if i and isinstance(k, str) and (raw[i - 1] == k or (raw[i - 1] == "model" and k in _MODEL_TAGS)
                                         or k in _schema_class_names() or k.startswith("literal[")
                                         or k.startswith("constrained-")):
            continue                                       # a union's member: not a level of the file
        node = node.get(k) if isinstance(node, dict) else (
            node[k] if isinstance(node, list) and isinstance(k, int) and 0 <= k < len(node) else None)
        out.append(k)
    return tuple(out)


def _schema_class_names() -> set[str]:
    """The names of rtctl's schema classes (pydantic models), as a plain union puts them in a loc."""
    seen, todo = set(), [BaseModel]
    while todo:
        for c in todo.pop().__subclasses__():
            if c.__module__.startswith("rtctl.") and c.__name__ not in seen:
                seen.add(c.__name__)
            todo.append(c)
    return seen


def _unwrap(cls: Any) -> Any:
    while typing.get_origin(cls) is Annotated:
        cls = typing.get_args(cls)[0]
    if typing.get_origin(cls) in (Union, types.UnionType):
        args = [a for a in typing.get_args(cls) if a is not type(None)]
        if len(args) == 1:
            return _unwrap(args[0])
    return cls


def _describe(err: dict, schema: type[BaseModel], data: Any = None) -> tuple[tuple, str]:
    """Turn one pydantic error into (loc, 'what is wrong and what is allowed')."""
    raw, kind, got = tuple(err["loc"]), err["type"], err.get("input")
    # Discriminated unions put the tag in the loc: drop it for the user's key path.
    loc = _user_loc(raw, data)
    if kind == "extra_forbidden":
        parent = _model_at(schema, raw[:-1])
        allowed = ", ".join(parent.model_fields) if isinstance(parent, type) and issubclass(parent, BaseModel) else "none"
        return loc, f"unknown key; allowed here: {allowed}"
    if kind == "missing":
        return loc, "required key is missing"
    if kind == "finite_number":
        return loc, f"must be a finite number, got {_short(got)}"
    if kind == "value_error":
        msg = str(err["ctx"]["error"]) if "ctx" in err else err["msg"]
        return loc, msg
    if kind in ("union_tag_invalid", "union_tag_not_found"):
        # a tagged union (model.source, motion.kind, excitation.kind): name the tag's key and its values
        ctx = err.get("ctx") or {}
        key = ctx.get("discriminator", "'source'").strip("'")
        tags = ctx.get("expected_tags")
        if tags is None:
            union = _model_at(schema, raw)
            members = typing.get_args(union) if typing.get_origin(union) in (Union, types.UnionType) else ()
            tags = ", ".join(str(a) for m in members if isinstance(m, type) and key in getattr(m, "model_fields", {})
                             for a in typing.get_args(m.model_fields[key].annotation))
        return loc + (key,), f"must be one of: {tags.replace(chr(39), '')}"
    if kind == "one_key_of":
        return loc, err["msg"]
    msg = err["msg"][0].lower() + err["msg"][1:]
    return loc, f"{msg}, got {_short(got)}" if kind != "model_type" else f"{msg}"


_REPR = reprlib.Repr()
_REPR.maxlevel, _REPR.maxlist, _REPR.maxdict, _REPR.maxstring, _REPR.maxother = 2, 4, 4, 60, 60


def _short(value: Any) -> str:
    """A value for a one-line message: its repr, cut short (a list of a million rows, or an
    alias nested a thousand times, stays one readable line)."""
    return _REPR.repr(value)


def _fmt(loc: tuple) -> str:
    """A key path as the user reads it: ``mpc.Hp``, ``faults[0].kind``; a key that is not plain
    printable text (a newline, a space, an empty key) is quoted, so the message stays one line."""
    def key(k) -> str:
        if isinstance(k, int):
            return f"[{k}]"
        k = str(k)
        return k if k and k.isprintable() and not any(c.isspace() for c in k) else repr(k)

    return ".".join(key(k) for k in loc).replace(".[", "[")


def validate(data: Any, schema: type[BaseModel], file: str | Path, node: yaml.Node | None,
             context: dict | None = None) -> Any:
    """Validate ``data`` against ``schema``; the first error becomes a one-line ConfigError."""
    if not isinstance(data, dict):
        raise ConfigError(file, "", f"expected a mapping of keys at the top level, got {type(data).__name__}",
                          line=1)
    try:
        return schema.model_validate(data, context=context or {})
    except ValidationError as exc:
        errors = exc.errors()
        # A typo shows as an unknown key and a missing one: name the typo.
        first = next((e for e in errors if e["type"] == "extra_forbidden"), errors[0])
        loc, msg = _describe(first, schema, data)
        # A plain union of a number and words (``Positive | Literal["none"]``): each member
        # failed; say the words it also takes.
        words = [e["ctx"]["expected"] for e in errors if e["type"] == "literal_error" and e is not first
                 and _user_loc(tuple(e["loc"]), data) == loc and "ctx" in e]
        if words and first["type"] != "literal_error":
            msg += f" (or {' or '.join(words)})"
        raise ConfigError(file, _fmt(loc), msg, line=line_of(node, loc)) from None


def _atmosphere(data: dict, file: str | Path, node: yaml.Node | None) -> float:
    raw = (data.get("gas") or {}).get("atmosphere") if isinstance(data.get("gas"), dict) else None
    if raw is None:
        return P_ATM
    try:
        p = parse_pressure(raw)
    except ValueError as exc:
        raise ConfigError(file, "gas.atmosphere", str(exc), line_of(node, ("gas", "atmosphere"))) from None
    if not (isinstance(raw, str) and raw.rstrip().endswith("abs")):
        raise ConfigError(file, "gas.atmosphere", f"must be an absolute pressure ('... abs'), got {raw!r}",
                          line_of(node, ("gas", "atmosphere")))
    return p


def _semantics(cfg: RigConfig, fail) -> None:
    """Checks across keys: things each key alone cannot say."""
    m, loop = cfg.mpc, cfg.loop
    if m.Hu > m.Hp:
        fail(("mpc", "Hu"), f"must be <= mpc.Hp ({m.Hp}), got {m.Hu}")
    if m.preview_steps > m.Hp:
        fail(("mpc", "preview_steps"), f"must be <= mpc.Hp ({m.Hp}), got {m.preview_steps}")
    check_rig(cfg, fail)                             # the tuned values' ranges, tuning.limits
    if m.solver == "qp":
        top = cfg.limits.max_pressure - m.qp.pressure_margin
        if m.qp.pressure_margin < 0:
            fail(("mpc", "qp", "pressure_margin"), "must be >= 0 (a pressure difference, e.g. 0.1 kgf/cm2)")
        if top <= cfg.limits.min_pressure:
            fail(("mpc", "qp", "pressure_margin"), "must leave room between limits.min_pressure and "
                                                   "limits.max_pressure minus the margin")
        for name, ch in cfg.chambers.items():
            if not ch.work_point < top:
                fail(("mpc", "qp", "pressure_margin"), f"puts limits.max_pressure minus the margin at or below "
                                                       f"chambers.{name}.work_point")
        from rtctl.control.qplaw import daqp_missing      # cheap: numpy is imported already
        missing = daqp_missing()
        if missing:
            fail(("mpc", "solver"), missing)
    ratio = m.period_s * loop.rate_hz
    if abs(ratio - round(ratio)) > 1e-6 or round(ratio) < 1:
        fail(("mpc", "period_s"),
             f"must be a whole multiple of the loop period ({1.0 / loop.rate_hz:g} s at loop.rate_hz "
             f"{loop.rate_hz:g}), got {m.period_s:g} s")
    if loop.timing == "on_demand" and loop.spin_us * 1e-6 * loop.rate_hz >= 0.5:
        # A loop that spins most of its period gains nothing and, at SCHED_FIFO, is stopped by
        # the kernel's real-time throttling (sched_rt_runtime_us: 50 ms in every second):
        # measured as ~45 missed ticks once a second with spin_us = the period.
        fail(("loop", "spin_us"), f"must be less than half the loop period ({0.5e6 / loop.rate_hz:g} us at "
                                  f"loop.rate_hz {loop.rate_hz:g}), got {loop.spin_us:g}")
    ms = loop.max_missed_share
    if ms.window_s * loop.rate_hz < 10:
        fail(("loop", "max_missed_share", "window_s"), f"must hold at least 10 loop ticks ({10.0 / loop.rate_hz:g} s "
                                                       f"at loop.rate_hz {loop.rate_hz:g}), got {ms.window_s:g} s")
    if ms.active_isolation.vent < ms.active_isolation.degrade:
        fail(("loop", "max_missed_share", "active_isolation", "vent"),
             f"must be at or above loop.max_missed_share.active_isolation.degrade ({ms.active_isolation.degrade:g}): "
             f"the outer loop drops first, then the run vents; got {ms.active_isolation.vent:g}")
    if loop.priority and loop.helper_priority >= loop.priority:
        fail(("loop", "helper_priority"), f"must be below loop.priority ({loop.priority}), got {loop.helper_priority}")
    lo, hi = cfg.valve.range_v
    if not lo < cfg.valve.centre_v < hi:
        fail(("valve", "centre_v"), f"must lie inside valve.range_v [{lo:g}, {hi:g}], got {cfg.valve.centre_v:g}")
    if cfg.limits.min_pressure >= cfg.limits.max_pressure:
        fail(("limits", "min_pressure"), "must be below limits.max_pressure")
    if cfg.safety.stall_timeout_s < 2.0 / loop.rate_hz:
        fail(("safety", "stall_timeout_s"), f"must be at least two loop periods ({2.0 / loop.rate_hz:g} s)")
    if cfg.limits.max_pressure > cfg.gas.supply:
        fail(("limits", "max_pressure"), "must not exceed gas.supply")
    if cfg.gas.supply <= cfg.gas.atmosphere:
        fail(("gas", "supply"), "must be above gas.atmosphere")
    channels: dict[str, tuple] = {}
    for name, ch in cfg.chambers.items():
        base = ("chambers", name)
        if not lo <= ch.limits_v[0] < ch.limits_v[1] <= hi:
            fail(base + ("limits_v",), f"must be [min, max] with {lo:g} <= min < max <= {hi:g}, got {list(ch.limits_v)}")
        for key in ("safe_v", "rest_v"):
            v = getattr(ch.output, key)
            if not lo <= v <= hi:
                fail(base + ("output", key), f"must lie inside valve.range_v [{lo:g}, {hi:g}], got {v:g}")
        if not cfg.limits.min_pressure < ch.work_point < cfg.limits.max_pressure:
            fail(base + ("work_point",), "must lie between limits.min_pressure and limits.max_pressure")
        if ch.sensor.range_v[0] >= ch.sensor.range_v[1]:
            fail(base + ("sensor", "range_v"), "must be [min, max] with min < max")
        if ch.sensor.pressure_range[0] >= ch.sensor.pressure_range[1]:
            fail(base + ("sensor", "pressure_range"), "must be [low, high] with low < high")
        d = ch.model.dead_time_s / m.period_s
        if abs(d - round(d)) > 1e-6:
            fail(base + ("model", "dead_time_s"),
                 f"must be a whole multiple of mpc.period_s ({m.period_s:g} s), got {ch.model.dead_time_s:g}")
        if isinstance(ch.model, StateSpaceModel):
            A, B, C = ch.model.A, ch.model.B, ch.model.C
            n = len(A)
            if n == 0 or any(len(r) != n for r in A):
                fail(base + ("model", "A"), "must be a square, non-empty matrix (list of rows)")
            if len(B) != n or any(len(r) != 1 for r in B):
                fail(base + ("model", "B"), f"must be {n} x 1 (one valve input)")
            if len(C) != 1 or len(C[0]) != n:
                fail(base + ("model", "C"), f"must be 1 x {n} (one pressure output)")
        if (ch.area_cm2 is None) == (ch.half_length_mm is None):
            fail(base + ("area_cm2",), "give the piston area (area_cm2) or the chamber's length l0 = V/A "
                                       "(half_length_mm), exactly one of the two")
        for key, chan in (("sensor", ch.sensor.channel), ("output", ch.output.channel)):
            if chan in channels:
                fail(base + (key, "channel"), f"channel {chan!r} is already used by {_fmt(channels[chan])}")
            channels[chan] = base + (key, "channel")
    for role in SENSOR_KEYS:
        sensor = getattr(cfg, role)
        if sensor is None:
            continue
        if sensor.channel in channels:
            fail((role, "channel"), f"channel {sensor.channel!r} is already used by {_fmt(channels[sensor.channel])}")
        channels[sensor.channel] = (role, "channel")
        gain_key = next(k for k in type(sensor).model_fields if k.startswith("gain_"))
        if getattr(sensor, gain_key) == 0.0:
            fail((role, gain_key), "must not be 0 (the sensor's volts would say nothing)")
        if sensor.range_v[0] >= sensor.range_v[1]:
            fail((role, "range_v"), "must be [min, max] with min < max")
    _strut_semantics(cfg, fail)
    _platform_sensor_semantics(cfg, fail, channels)
    if cfg.ni is not None and cfg.ni.ai_pad_channel is not None and cfg.ni.ai_pad_channel in channels:
        fail(("ni", "ai_pad_channel"), f"channel {cfg.ni.ai_pad_channel!r} is already used by "
                                       f"{_fmt(channels[cfg.ni.ai_pad_channel])}; give a free AI input")
    if cfg.backend == "ni" and cfg.ni is None:
        fail(("ni",), "required when backend is 'ni' (device, and optionally grpc)")
    if cfg.backend == "sim" and cfg.loop.timing == "hardware":
        fail(("loop", "timing"), "must be 'on_demand' for the sim backend ('hardware' needs a card)")


#: The rig config's keys of the strut's sensors other than the pressures (hal.interface.SENSOR_ROLES).
SENSOR_KEYS = ("velocity", "payload_velocity", "payload_accel", "base_accel", "stroke")


def chamber_area_m2(ch: Chamber) -> float:
    """The piston area of a chamber, m^2: ``area_cm2``, or V / l0 from ``half_length_mm``."""
    if ch.area_cm2 is not None:
        return ch.area_cm2 * 1e-4
    return ch.volume_l * 1e-3 / (ch.half_length_mm * 1e-3)


def _strut_semantics(cfg: RigConfig, fail) -> None:
    """The strut's checks: two chambers, the payload carried at the work point, the stroke limits."""
    st, lim = cfg.strut, cfg.limits
    if lim.max_stroke_mm is not None and cfg.stroke is None:
        fail(("limits", "max_stroke_mm"), "needs a stroke sensor (stroke: {channel, gain_mm_per_v})")
    if st is None:
        return
    sides = sorted(ch.side for ch in cfg.chambers.values())
    if sides != ["lower", "upper"]:
        fail(("strut",), f"a strut has one lower and one upper chamber; chambers' sides: {sides}")
    lower = next(c for c in cfg.chambers.values() if c.side == "lower")
    upper = next(c for c in cfg.chambers.values() if c.side == "upper")
    a_l, a_u = chamber_area_m2(lower), chamber_area_m2(upper)
    lengths = {n: c.volume_l * 1e-3 / chamber_area_m2(c) * 1e3 for n, c in cfg.chambers.items()}
    shortest = min(lengths, key=lengths.get)
    if st.stroke_limit_mm >= 0.5 * lengths[shortest]:
        fail(("strut", "stroke_limit_mm"), f"must stay below half the shortest chamber length l0 = V/A "
                                          f"({shortest}: {lengths[shortest]:.1f} mm), got {st.stroke_limit_mm:g}")
    if lim.max_stroke_mm is not None and lim.max_stroke_mm >= st.stroke_limit_mm:
        fail(("limits", "max_stroke_mm"), f"must be below strut.stroke_limit_mm ({st.stroke_limit_mm:g} mm, "
                                          f"the end stops), got {lim.max_stroke_mm:g}")
    p_a = cfg.gas.atmosphere
    carried = pneumatic_force(upper.work_point, lower.work_point, a_u, a_l, p_a) / st.gravity_m_s2
    if abs(carried - st.payload_kg) > st.balance_tolerance * st.payload_kg:
        fail(("strut", "payload_kg"),
             f"the work points carry {carried:.2f} kg at mid-stroke (Eq. 3: (p_lower - p_a) A_lower - "
             f"(p_upper - p_a) A_upper = m g), not {st.payload_kg:g} kg; change the payload, the areas or "
             f"the work points (tolerance {st.balance_tolerance:.0%})")


def _platform_sensor_semantics(cfg: RigConfig, fail, channels: dict) -> None:
    """``platform_sensors``: a platform's; every strut's two channels, each channel once; the
    scalings' gains not 0; on each body, accelerometers that give its six axes (least squares
    on a = a_P + alpha x r: rank 6)."""
    import numpy as np

    ps = cfg.platform_sensors
    if ps is None:
        return
    if cfg.platform is None:
        fail(("platform_sensors",), "a platform's sensors need its platform block (struts, payload)")
    for key, gain in (("lvdt", "gain_mm_per_v"), ("geophone", "gain_m_s_per_v"), ("accelerometer", "gain_m_s2_per_v")):
        sc = getattr(ps, key)
        if getattr(sc, gain) == 0.0:
            fail(("platform_sensors", key, gain), "must not be 0 (the sensor's volts would say nothing)")
        if sc.range_v[0] >= sc.range_v[1]:
            fail(("platform_sensors", key, "range_v"), "must be [min, max] with min < max")
    for name in ps.struts:
        if name not in cfg.platform.struts:
            fail(("platform_sensors", "struts", name), f"no strut {name!r} in platform.struts (there: "
                                                       f"{', '.join(cfg.platform.struts)})")
    for name in cfg.platform.struts:
        if name not in ps.struts:
            fail(("platform_sensors", "struts"), f"strut {name!r} has no sensor channels: give "
                                                 f"{name}: {{lvdt: CHANNEL, geophone: CHANNEL}}")
    used = [(("platform_sensors", "struts", n, k), getattr(c, k)) for n, c in ps.struts.items() for k in ("lvdt", "geophone")]
    used += [(("platform_sensors", "accelerometers", n, "channel"), a.channel) for n, a in ps.accelerometers.items()]
    for loc, chan in used:
        if chan in channels:
            fail(loc, f"channel {chan!r} is already used by {_fmt(channels[chan])}")
        channels[chan] = loc
    point = cfg.platform.point_m or cfg.platform.payload.com_m
    for name, a in ps.accelerometers.items():
        if not sum(x * x for x in a.direction) > 0.0:
            fail(("platform_sensors", "accelerometers", name, "direction"), "must not be [0, 0, 0] (the axis it "
                                                                            "is sensitive along)")
    for body in ("base", "payload"):
        rows = [_accel_row(a, point) for a in ps.accelerometers.values() if a.body == body]
        if len(rows) < 6 or np.linalg.matrix_rank(np.array(rows), tol=1e-6) < 6:
            fail(("platform_sensors", "accelerometers"),
                 f"the {body}'s accelerometers ({len(rows)}) cannot give its six axes (rank "
                 f"{np.linalg.matrix_rank(np.array(rows), tol=1e-6) if rows else 0} of 6): give at least six, "
                 f"e.g. three triaxial ones at three points not on one line")


def _accel_row(a: "PlatformAccelerometerCfg", point) -> list[float]:
    """An accelerometer's row of the rigid body's small motion about ``point``
    (:func:`hal.platform.accelerometer_row`: [d, r x d])."""
    from hal.platform import accelerometer_row

    return accelerometer_row(a.point_m, a.direction, point)


def load_rig(path: str | Path) -> RigConfig:
    """Load and validate a rig config file. Raises ConfigError (one line)."""
    data, node = load_yaml(path)
    if isinstance(data, dict) and data.get("kind", "rig") != "rig":
        raise ConfigError(path, "kind", f"expected a rig config (kind: rig), got {data.get('kind')!r}",
                          line_of(node, ("kind",)))
    if not isinstance(data, dict):
        validate(data, RigConfig, path, node)
    p_atm = _atmosphere(data, path, node)
    cfg = validate(data, RigConfig, path, node, {"p_atm": p_atm})

    def fail(loc: tuple, msg: str) -> None:
        raise ConfigError(path, _fmt(loc), msg, line=line_of(node, loc))

    _semantics(cfg, fail)
    cfg = cfg.model_copy(update={"sim": cfg.sim or (SimCfg() if cfg.backend == "sim" else None)})
    cfg._path = str(path)
    return cfg


def check_file(path: str | Path) -> str:
    """Validate a file; returns a one-line description of what it is. Raises ConfigError."""
    cfg = load_rig(path)
    return (f"{path}: rig config '{cfg.name}' OK (backend {cfg.backend}, "
            f"{len(cfg.chambers)} chamber(s), loop {cfg.loop.rate_hz:g} Hz, MPC {cfg.mpc.period_s:g} s"
            + (", solver qp (DAQP)" if cfg.mpc.solver == "qp" else "") + ")")



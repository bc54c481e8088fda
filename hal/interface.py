"""The one backend interface that the simulated rig and the NI-DAQmx backend implement.

Modelled on ros2_control's ``SystemInterface`` (a lifecycle plus ``read``/``write``) and
ophyd-async's single backend class: the controller never touches hardware, only this.

Lifecycle::

    open() -> start() -> read()/write() ... -> stop() -> close()
                   vent() is allowed in every state after open(), from any thread.

Units: pressures in Pa absolute, velocities in m/s, accelerations in m/s^2, the stroke in m,
valve commands in volts, time in seconds. ``hal`` imports nothing from ``rtctl``.
"""

from __future__ import annotations

import abc
import math
from dataclasses import dataclass, field
from typing import Literal, Sequence

__all__ = [
    "BackendError",
    "ReadFault",
    "WriteFault",
    "LateSample",
    "DeviceMissing",
    "DriverMissing",
    "ChannelError",
    "PressureScaling",
    "PressureChannel",
    "ValveChannel",
    "SensorChannel",
    "SENSOR_ROLES",
    "IoConfig",
    "PlatformAccelerometerChannel",
    "PlatformIo",
    "Sample",
    "PlatformSample",
    "ChannelInfo",
    "Backend",
]


# --------------------------------------------------------------------------- errors
class BackendError(Exception):
    """Base of every error a backend raises. ``str(err)`` is one line a user can act on."""

    kind = "backend"

    def __init__(self, message: str, *, code: int | None = None) -> None:
        super().__init__(message)
        self.code = code


class ReadFault(BackendError):
    """Reading the sensors failed (driver error, timeout, injected fault)."""

    kind = "read_fault"


class WriteFault(BackendError):
    """Writing the valve commands failed."""

    kind = "write_fault"


class LateSample(BackendError):
    """A hardware-timed read came after its sample clock: the loop missed its slot."""

    kind = "late_sample"


class DeviceMissing(BackendError):
    """The configured device is absent, or of another product type than configured."""

    kind = "device_missing"


class DriverMissing(BackendError):
    """The vendor driver (e.g. NI-DAQmx) is not installed on this machine."""

    kind = "driver_missing"


class ChannelError(BackendError):
    """A configured physical channel does not exist or cannot be used as configured."""

    kind = "channel_error"


# --------------------------------------------------------------------------- channel map
@dataclass(frozen=True)
class PressureScaling:
    """Linear volts-to-pressure scaling of one sensor: ``p = offset_pa + gain_pa_per_v * v``.

    ``min_v``/``max_v`` is the sensor's valid output range; a reading outside it is
    implausible. ``p`` is absolute pressure in Pa.
    """

    gain_pa_per_v: float
    offset_pa: float
    min_v: float
    max_v: float

    def to_pa(self, volts: float) -> float:
        """Volts to Pa absolute. Real-time safe."""
        return self.offset_pa + self.gain_pa_per_v * volts

    def to_volts(self, pa: float) -> float:
        """Pa absolute to the volts this sensor would give. Real-time safe."""
        return (pa - self.offset_pa) / self.gain_pa_per_v


@dataclass(frozen=True)
class PressureChannel:
    """One chamber pressure sensor: chamber name, physical channel and scaling."""

    chamber: str
    physical: str
    scaling: PressureScaling


@dataclass(frozen=True)
class ValveChannel:
    """One proportional valve: its output range and its safe (vent) and rest commands, volts."""

    chamber: str
    physical: str
    min_v: float
    max_v: float
    safe_v: float
    rest_v: float


@dataclass(frozen=True)
class SensorChannel:
    """A linear sensor on one analog input: ``value = offset + gain_per_v * volts``.

    ``value`` is in the SI unit of the sensor's role (:data:`SENSOR_ROLES`); ``min_v`` and
    ``max_v`` are the sensor's valid output range (a reading at either end is saturated).
    """

    physical: str
    gain_per_v: float
    offset: float = 0.0
    min_v: float = -10.0
    max_v: float = 10.0

    def to_si(self, volts: float) -> float:
        """Volts to the sensor's SI value. Real-time safe."""
        return self.offset + self.gain_per_v * volts

    def to_volts(self, value: float) -> float:
        """The sensor's SI value to the volts it would give. Real-time safe."""
        return (value - self.offset) / self.gain_per_v


#: The strut's sensors besides the pressures, in the order backends scan them:
#: role -> (Sample attribute, SI unit, what it measures).
SENSOR_ROLES: dict[str, tuple[str, str, str]] = {
    "velocity": ("velocity_m_s", "m/s", "stroke rate ds/dt, the piston's velocity relative to the base (Sec. 5.4)"),
    "payload_velocity": ("payload_velocity_m_s", "m/s", "the payload's absolute velocity (geophone)"),
    "payload_accel": ("payload_accel_m_s2", "m/s^2", "the payload's acceleration (accelerometer)"),
    "base_accel": ("base_accel_m_s2", "m/s^2", "the base's acceleration (accelerometer)"),
    "stroke": ("stroke_m", "m", "the stroke, payload minus base displacement (LVDT)"),
}


@dataclass(frozen=True)
class PlatformAccelerometerChannel:
    """One accelerometer of a platform: fixed to ``body`` (``base`` or ``payload``) at
    ``point_m`` (m, the base frame at rest), sensitive along the unit vector ``direction``,
    read on ``channel`` (m/s^2, gravity not included)."""

    name: str
    body: Literal["base", "payload"]
    point_m: tuple[float, float, float]
    direction: tuple[float, float, float]
    channel: SensorChannel


@dataclass(frozen=True)
class PlatformIo:
    """A platform's sensors besides the pressures, in the order backends scan them: each
    strut's LVDT (its stroke, m) and colocated geophone (the payload's velocity along the
    strut's axis at its top joint, m/s), struts in config order, then every accelerometer."""

    struts: tuple[str, ...]
    lvdt: tuple[SensorChannel, ...]
    geophone: tuple[SensorChannel, ...]
    accelerometers: tuple[PlatformAccelerometerChannel, ...] = ()


@dataclass(frozen=True)
class IoConfig:
    """What a backend must know about the wiring and the loop, whichever backend it is.

    ``timing`` is ``"hardware"`` (the card's sample clock paces the loop) or
    ``"on_demand"`` (software-timed; the loop paces itself). Each sensor of
    :data:`SENSOR_ROLES` is optional (None: not wired).
    """

    pressures: tuple[PressureChannel, ...]
    valves: tuple[ValveChannel, ...]
    rate_hz: float
    timing: Literal["hardware", "on_demand"] = "on_demand"
    velocity: SensorChannel | None = None
    payload_velocity: SensorChannel | None = None
    payload_accel: SensorChannel | None = None
    base_accel: SensorChannel | None = None
    stroke: SensorChannel | None = None
    heartbeat_line: str | None = None
    platform: PlatformIo | None = None          # a platform's strut sensors and accelerometers

    @property
    def chambers(self) -> tuple[str, ...]:
        return tuple(p.chamber for p in self.pressures)

    def sensors(self) -> list[tuple[str, SensorChannel]]:
        """The wired sensors besides the pressures, (role, channel), in :data:`SENSOR_ROLES` order."""
        return [(role, ch) for role in SENSOR_ROLES if (ch := getattr(self, role)) is not None]


# --------------------------------------------------------------------------- sample
@dataclass
class Sample:
    """One scan of the sensors. Backends allocate one and refill it on every read.

    ``scan`` numbers the scan on the backend's clock, counted from the first scan after
    ``start()`` (0): when ``hardware_timed``, the card's sample clock (a scan after two lost
    clocks is numbered two more than the one before; the loop takes its tick number from
    this), else the reads counted. ``t_s`` is the backend's timestamp of the scan, seconds:
    when hardware-timed, the card's time, ``scan`` periods after the first scan (simulated
    time on the fast sim); else host monotonic time when the read returned. Each sensor of
    :data:`SENSOR_ROLES` has its attribute, NaN where not wired.
    """

    t_s: float = 0.0
    scan: int = 0
    pressures_pa: list[float] = field(default_factory=list)
    velocity_m_s: float = math.nan
    payload_velocity_m_s: float = math.nan
    payload_accel_m_s2: float = math.nan
    base_accel_m_s2: float = math.nan
    stroke_m: float = math.nan


@dataclass
class PlatformSample(Sample):
    """One scan of a platform (:class:`PlatformIo`): ``pressures_pa`` has the 2n chambers in
    the config's order; ``strut_stroke_m`` each strut's LVDT (m, its length minus its rest
    length), ``strut_velocity_m_s`` each strut's colocated geophone (m/s), ``accel_m_s2``
    every accelerometer in config order (m/s^2), NaN where a sensor failed. The scalar strut
    fields of :class:`Sample` stay NaN. Allocated once, refilled on every read."""

    strut_stroke_m: list[float] = field(default_factory=list)
    strut_velocity_m_s: list[float] = field(default_factory=list)
    accel_m_s2: list[float] = field(default_factory=list)


@dataclass(frozen=True)
class ChannelInfo:
    """One channel the backend drives or reads: its role, name and physical address."""

    role: Literal["pressure", "valve", "velocity", "payload_velocity", "payload_accel", "base_accel", "stroke",
                  "heartbeat", "accel"]
    name: str
    physical: str


# --------------------------------------------------------------------------- the interface
class Backend(abc.ABC):
    """The interface every backend implements exactly; chosen by the config's ``backend``."""

    #: True when ``read()`` itself paces the loop (card sample clock, or simulated time).
    hardware_timed: bool = False

    @abc.abstractmethod
    def open(self) -> None:
        """Find the device and create and configure the tasks. Not real-time safe.

        Raises DriverMissing, DeviceMissing or ChannelError with one actionable line;
        leaves nothing half-configured (everything created so far is released).
        """

    @abc.abstractmethod
    def start(self) -> None:
        """Start acquisition and output. Not real-time safe."""

    @abc.abstractmethod
    def read(self) -> Sample:
        """Read one scan into the backend's own Sample and return it. Real-time safe.

        When ``hardware_timed``, blocks until the next sample clock and numbers the scan
        by the card's clock (``Sample.scan``). Raises ReadFault, or LateSample when the
        scan's slot was missed (the scans lost then show as a jump in the next ``scan``).
        """

    @abc.abstractmethod
    def write(self, commands_v: Sequence[float]) -> None:
        """Write one command per valve, volts, in ``IoConfig.valves`` order. Real-time safe.

        Raises WriteFault, or LateSample when a hardware-timed write came after its clock
        (the commands were taken and go out a clock later; ``last_commands`` has them).
        """

    @abc.abstractmethod
    def vent(self) -> None:
        """Drive every valve to its ``safe_v``. Thread-safe; works after any error."""

    @abc.abstractmethod
    def rest(self) -> None:
        """Drive every valve to its ``rest_v`` (after venting). Thread-safe.

        Rest after a vent is a safe final state: ``stop``/``close`` keep it, until the
        next ``write``.
        """

    @abc.abstractmethod
    def stop(self) -> None:
        """Stop the tasks; vents first unless the valves are at rest after a vent. Idempotent."""

    @abc.abstractmethod
    def close(self) -> None:
        """Release every resource; vents first unless at rest after a vent. Idempotent."""

    @abc.abstractmethod
    def channels(self) -> list[ChannelInfo]:
        """Every channel this backend reads or drives."""

    @abc.abstractmethod
    def last_commands(self) -> list[float]:
        """The valve commands most recently written, volts (what the rig holds now)."""

    # ------------------------------------------------------------------ context manager
    def __enter__(self) -> "Backend":
        self.open()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()  # vents, unless the valves are already at rest after a vent

"""Faults the simulated rig can inject, scheduled by the experiment.

Each kind is named and documented in ``FAULT_KINDS``; a ``Fault`` is active from ``at_s``
for ``duration_s`` (``None``: until the end) on one chamber (``None``: all chambers, for
kinds that concern a chamber) or, for the sensor kinds, on one of the strut's other
sensors (``sensor``: a role of ``hal.interface.SENSOR_ROLES``, e.g. ``payload_velocity``;
its parameter is then in that sensor's SI unit). Times are experiment (simulated) seconds.
"""

from __future__ import annotations

from dataclasses import dataclass

__all__ = ["FAULT_KINDS", "SENSOR_KINDS", "Fault"]

#: kind -> (what it does, the parameter it takes or None)
FAULT_KINDS: dict[str, tuple[str, str | None]] = {
    "sensor_dropout": ("the chamber's pressure reads NaN", None),
    "sensor_stuck": ("the pressure reading freezes at its value when the fault starts", None),
    "sensor_spike": ("adds magnitude_pa to the reading (one sample, or for duration_s)", "magnitude_pa"),
    "sensor_drift": ("the reading drifts by rate_pa_per_s from the fault's start", "rate_pa_per_s"),
    "read_error": ("read() raises a ReadFault", None),
    "write_error": ("write() raises a WriteFault", None),
    "read_block": ("read() blocks for block_s, longer than the loop period", "block_s"),
    "valve_stuck": ("the valve ignores its command and holds value_v", "value_v"),
    "supply_loss": ("the supply pressure falls to atmosphere over ramp_s", "ramp_s"),
}

_CHAMBER_KINDS = {"sensor_dropout", "sensor_stuck", "sensor_spike", "sensor_drift", "valve_stuck"}
#: Kinds that can hit one of the strut's other sensors instead of a pressure sensor.
SENSOR_KINDS = ("sensor_dropout", "sensor_stuck", "sensor_spike", "sensor_drift")


@dataclass(frozen=True)
class Fault:
    """One scheduled fault. ``param`` is the kind's parameter (see ``FAULT_KINDS``).

    A ``sensor_spike`` with no ``duration_s`` hits exactly one sample (the first read at or
    after ``at_s``); every other kind with no ``duration_s`` lasts until the end.
    """

    kind: str
    at_s: float
    duration_s: float | None = None
    chamber: str | None = None
    param: float | None = None
    sensor: str | None = None

    def __post_init__(self) -> None:
        if self.kind not in FAULT_KINDS:
            raise ValueError(f"unknown fault kind {self.kind!r}; known: {', '.join(FAULT_KINDS)}")
        if self.at_s < 0:
            raise ValueError(f"fault {self.kind}: at_s must be >= 0, got {self.at_s}")
        if self.duration_s is not None and self.duration_s <= 0:
            raise ValueError(f"fault {self.kind}: duration_s must be > 0, got {self.duration_s}")
        needs = FAULT_KINDS[self.kind][1]
        if needs and self.param is None:
            raise ValueError(f"fault {self.kind} needs {needs}")
        if self.chamber is not None and self.kind not in _CHAMBER_KINDS:
            raise ValueError(f"fault {self.kind} concerns the whole rig, not a chamber")
        if self.sensor is not None:
            if self.kind not in SENSOR_KINDS:
                raise ValueError(f"fault {self.kind} cannot hit a sensor; sensor faults: {', '.join(SENSOR_KINDS)}")
            if self.chamber is not None:
                raise ValueError(f"fault {self.kind}: give a chamber (its pressure sensor) or a sensor, not both")

    @property
    def concerns_chamber(self) -> bool:
        """A fault of a chamber's pressure sensor or valve (not of another sensor)."""
        return self.kind in _CHAMBER_KINDS and self.sensor is None

    def active(self, t: float) -> bool:
        """True while the fault is in force at experiment time ``t``. Real-time safe."""
        if t < self.at_s:
            return False
        return self.duration_s is None or t < self.at_s + self.duration_s

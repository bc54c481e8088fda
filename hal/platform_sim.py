"""The simulated platform behind the backend interface (``rtctl run --sim`` of a platform rig).

:class:`PlatformBackend` is :class:`hal.sim.SimBackend` over a :class:`hal.platform.PlatformRig`
instead of a strut: the same card (each pressure sensor's noise stream, 12-bit quantisation
and range, the valves' command limits, vent and rest), the same two clocks (fast: simulated
time, one loop period per read, ``hardware_timed``; paced: the wall time elapsed) and the same
faults of the chambers and of the rig (``sensor_*`` on a chamber, ``valve_stuck``,
``supply_loss``, ``read_error``, ``write_error``, ``read_block``): SimBackend does all of it,
through :class:`_Chambers`, which shows the platform's ``(2, n)`` chamber arrays in the
config's chamber order. What the platform adds is scanned after the pressures, into a
:class:`hal.interface.PlatformSample`: each strut's LVDT and geophone and every accelerometer,
their truth, offsets, noise streams and faults from :class:`hal.platform.PlatformSensors`
(a fault's ``sensor`` is ``stroke:<strut>``, ``payload_velocity:<strut>`` or
``accel:<accelerometer>``), then through the card: volts on the sensor's channel, clipped to
its range, quantised to 12 bits, scaled back.

Layering: ``hal`` only.
"""

from __future__ import annotations

import math
from typing import Sequence

import numpy as np

from hal.interface import ChannelInfo, IoConfig, PlatformSample
from hal.platform import PlatformRig, PlatformSensors
from hal.sim import SimBackend, SimOptions, _quantise

__all__ = ["PlatformBackend", "platform_sensor_names"]


def platform_sensor_names(rig: PlatformRig) -> list[str]:
    """Every platform sensor's name as a fault names it (``stroke:s1``, ``payload_velocity:s1``,
    ``accel:base_1x``), struts in order, then the accelerometers."""
    struts = [s.name for s in rig.params.struts]
    return ([f"stroke:{s}" for s in struts] + [f"payload_velocity:{s}" for s in struts]
            + [f"accel:{a.name}" for a in rig.params.accelerometers])


class _Flat:
    """A ``(2, n)`` array of the rig seen as one value per chamber in the config's order
    (``index[i]``: chamber i's flat position, row 0 the lower chambers). ``None`` written
    means NaN (a valve that follows its command again). Real-time safe."""

    __slots__ = ("_a", "_k")

    def __init__(self, array, index: Sequence[int]) -> None:
        self._a, self._k = array.reshape(-1), tuple(index)      # a view: writes reach the rig

    def __getitem__(self, i: int) -> float:
        return float(self._a[self._k[i]])

    def __setitem__(self, i: int, v) -> None:
        self._a[self._k[i]] = math.nan if v is None else v

    def __len__(self) -> int:
        return len(self._k)

    def __iter__(self):
        return (float(self._a[k]) for k in self._k)


class _Name:
    __slots__ = ("name",)

    def __init__(self, name: str) -> None:
        self.name = name


class _Chambers:
    """The face of :class:`hal.rig.SimRig` that :class:`hal.sim.SimBackend` drives, over a
    :class:`PlatformRig`: ``chambers`` (their names, the config's order), ``p``, ``u_cmd`` and
    ``stuck_v`` per chamber, ``supply_pa``, ``gas``, ``t`` and ``advance``."""

    def __init__(self, rig: PlatformRig, chambers: Sequence[str], index: Sequence[int], held: bool) -> None:
        self.platform, self.held = rig, held
        self._rest = np.zeros(6)
        self._held = None                        # the held payload's pose state (PlatformRig._pose_state)
        self.chambers = [_Name(c) for c in chambers]
        self.gas = rig.gas
        self.p = _Flat(rig.p, index)
        self.u_cmd = _Flat(rig.u_cmd, index)
        self.stuck_v = _Flat(rig.stuck_v, index)

    @property
    def t(self) -> float:
        return self.platform.t

    @property
    def supply_pa(self) -> float:
        return self.platform.supply_pa

    @supply_pa.setter
    def supply_pa(self, value: float) -> None:
        self.platform.supply_pa = value

    def advance(self, dt: float) -> None:
        """The rig over ``dt``; a held payload is then put back at its rest pose, its chambers
        sealed meanwhile (:meth:`PlatformRig.displace`: the small volume change of the step
        undone at ``p V^n`` held), still; after the first step by :meth:`PlatformRig._return_to`,
        the same floats in place. Real-time safe (but for a few small lists when held)."""
        rig = self.platform
        rig.advance(dt)
        if self.held:
            if self._held is None:               # the first step: displace, and keep the pose it gives
                rig.displace(self._rest)
                self._held = rig._pose_state()
            else:                                # the same floats, in place: 20 us instead of 150
                rig._return_to(self._held)
            rig.a, rig.alpha = [0.0, 0.0, 0.0], [0.0, 0.0, 0.0]     # held: its accelerometers read it still


class PlatformBackend(SimBackend):
    """A simulated card driving a :class:`PlatformRig`; implements ``hal.interface.Backend``
    exactly, as :class:`hal.sim.SimBackend` (module docstring).

    Parameters
    ----------
    io : IoConfig
        The 2n chambers' pressures and valves (the config's order) and ``io.platform``: each
        strut's LVDT and geophone channel and every accelerometer's, in the rig's order.
    rig : PlatformRig
    chambers : (strut index, row) per chamber of ``io``, row 0 the strut's lower chamber, 1 its upper
    options : SimOptions
        The card's clock, pressure noise and faults; a fault whose ``sensor`` is a platform
        sensor (:func:`platform_sensor_names`) goes to the platform's sensors.
    sensor_noise : dict of kind -> 1 sigma, SI (``stroke``, ``payload_velocity``, ``accel``)
    held : bool
        The payload held at its rest pose on its base (a payload on its transport locks: the
        platform's pressure loops commissioned alone, as the strut's with its piston held);
        False: it rides free on the struts. Held payloads need a still base.
    """

    def __init__(self, io: IoConfig, rig: PlatformRig, chambers: Sequence[tuple[int, int]],
                 options: SimOptions = SimOptions(), sensor_noise: dict | None = None, *, held: bool = False) -> None:
        if held and rig.base is not None:
            raise ValueError("a held payload moves with its base: give a still base (base=None) or a free payload")
        n = rig.n
        if len(chambers) != 2 * n or sorted(chambers) != sorted((i, r) for i in range(n) for r in (0, 1)):
            raise ValueError(f"a platform of {n} struts has {2 * n} chambers, each strut's lower and upper once; "
                             f"got {list(chambers)}")
        names = set(platform_sensor_names(rig))
        own = tuple(f for f in options.faults if f.sensor in names)
        for f in options.faults:
            if f.sensor is not None and f.sensor not in names:
                raise ValueError(f"fault {f.kind} at {f.at_s:g} s names sensor {f.sensor!r}; the platform's sensors "
                                 f"are {', '.join(sorted(names))}")
        card = SimOptions(fast=options.fast, noise_pa=options.noise_pa, quantise=options.quantise,
                          adc_bits=options.adc_bits, seed=options.seed,
                          faults=tuple(f for f in options.faults if f not in own))
        super().__init__(io, _Chambers(rig, io.chambers, [r * n + i for i, r in chambers], held), card)
        self.platform = rig
        self.sensors = PlatformSensors(rig, noise=dict(sensor_noise or {}), seed=options.seed, faults=own)
        pio = io.platform
        if pio is not None and (list(pio.struts) != [s.name for s in rig.params.struts]
                                or [a.name for a in pio.accelerometers] != [a.name for a in rig.params.accelerometers]):
            raise ValueError("the channel map's struts and accelerometers must be the platform's, in its order")
        div = float(2 ** options.adc_bits) if options.quantise else math.inf
        lsb = lambda ch: (ch.max_v - ch.min_v) / div
        # Per kind of PlatformSensors' readings: its channels, each with its LSB (V)
        self._platform = [] if pio is None else [
            ("stroke", [(ch, lsb(ch)) for ch in pio.lvdt]),
            ("payload_velocity", [(ch, lsb(ch)) for ch in pio.geophone]),
            ("accel", [(a.channel, lsb(a.channel)) for a in pio.accelerometers])]
        k = len(pio.accelerometers) if pio is not None else 0
        m = n if pio is not None else 0
        self._sample = PlatformSample(pressures_pa=[math.nan] * (2 * n), strut_stroke_m=[math.nan] * m,
                                      strut_velocity_m_s=[math.nan] * m, accel_m_s2=[math.nan] * k)
        self._lists = {"stroke": self._sample.strut_stroke_m, "payload_velocity": self._sample.strut_velocity_m_s,
                       "accel": self._sample.accel_m_s2}

    def read(self) -> PlatformSample:
        """Advance the physics, scan the pressures (SimBackend's), then the platform's sensors.
        Real-time safe (but for numpy's temporaries in the rig)."""
        s = super().read()
        if self._platform:
            truth = self.sensors.read()
            for kind, chans in self._platform:
                x, out = truth[kind], self._lists[kind]
                for j, (ch, lsb) in enumerate(chans):
                    v = _quantise(ch.to_volts(float(x[j])), ch.min_v, ch.max_v, lsb)
                    out[j] = ch.to_si(v)
        return s

    def channels(self) -> list[ChannelInfo]:
        out = super().channels()
        pio = self.io.platform
        if pio is not None:
            out += [ChannelInfo("stroke", f"{s}.stroke", ch.physical) for s, ch in zip(pio.struts, pio.lvdt)]
            out += [ChannelInfo("payload_velocity", f"{s}.geophone", ch.physical)
                    for s, ch in zip(pio.struts, pio.geophone)]
            out += [ChannelInfo("accel", a.name, a.channel.physical) for a in pio.accelerometers]
        return out

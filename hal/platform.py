"""The platform in the sim: a rigid payload in six degrees of freedom on n pneumatic struts.

Each strut is today's strut (``hal.physics``, ``hal.strut``): two chambers under a valve each
(Eqs. 5-11), an optional bleed, the chamber pressures of Eqs. 12-13 at the volumes the
strut's stroke gives, the air force of Eq. 3 (in gauge pressure), the oil damper and the end
stops, all acting along the strut's axis. Here the n struts' 2n chambers are integrated at
once as arrays (the array forms of :mod:`hal.physics`, written in place), and the payload is
a rigid body:

- Frames: the base frame is the world frame at rest, z up, gravity along -z. The base moves
  in six axes by a base-motion object (``state(t)`` -> pose, velocity, acceleration, three
  length-6 arrays ``[x y z rx ry rz]`` in m, rad; m/s, rad/s; m/s^2, rad/s^2 at the base
  frame's origin; the pose's rotation is the rotation vector of the base's attitude, its
  rate part the base's angular velocity in the base frame at rest).
- Full kinematics, exactly: the base joint ``A_i = p_b + R_b a_i``, the payload joint
  ``B_i = c + R (b_i - c0)`` (c the centre of mass, R the payload's attitude from its rest
  pose), the strut vector ``L_i = B_i - A_i``, its length ``l_i = |L_i|``, its unit axis
  ``e_i = L_i / l_i``, its stroke ``s_i = l_i - l_rest_i`` and stroke rate
  ``ds_i/dt = e_i . (v_B_i - v_A_i)`` with ``v_B = v + w x R (b_i - c0)`` and
  ``v_A = v_b + w_b x R_b a_i``. Each strut's force ``f_i`` (Eq. 3, damper, stops) acts
  along ``e_i`` at ``B_i``.
- Newton-Euler about the centre of mass: ``m c'' = sum f_i e_i - m g z``,
  ``I_w w' = tau - w x (I_w w)`` with ``I_w = R I_c R^T`` (I_c about the centre of mass in
  the rest pose's axes) and ``tau = sum (B_i - c) x f_i e_i``, integrated as the angular
  momentum ``H = I_w w`` (``H' = tau``, ``w = R I_c^-1 R^T H``: the gyroscopic term is then
  implicit, and with no moment H holds to rounding); the attitude a unit quaternion,
  renormalised every step (R is then orthonormal to rounding).
- The integrator: per step, the forces and the valves' flows from the state at the step's
  start; the payload by symplectic (semi-implicit) Euler, velocity first and the position
  with the new velocity, the angular momentum by the moment and the attitude turned by the
  angular velocity it gives (``w = R I_c^-1 R^T H``) as a unit quaternion; then each chamber:
  the flows over the step at its start's volume (Eqs. 12-13's first term, explicit Euler) and
  the step's volume change exactly (Eq. 1, ``p V^n`` held from the volume at the step's start
  to the one at its end: Eqs. 12-13's second term integrated in closed form). A sealed
  chamber's pressure is then its stroke's alone, the gas springs are conservative and the
  whole is a symplectic scheme: sealed and undamped, the platform's energy oscillates within
  a bound first order in the step (0.3 % of its kinetic energy at 0.5 ms over 8 s) and does
  not drift, where SimRig's scheme (the chambers by explicit Euler at the step start's
  stroke rate) gains about 4 % of it a second (tests/test_platform_sim.py). One vertical
  strut under its payload's centre of mass gives what :class:`hal.rig.SimRig` gives to the
  two schemes' first-order difference (0.11 mm of a 13 mm stroke at 0.5 ms, half at half the
  step).

Chambers are held as ``(2, n)`` arrays: row 0 the lower chambers (under the piston: grow as
the strut extends), row 1 the upper, column i strut i; :attr:`PlatformRig.u_cmd` takes the
valve commands in that shape, held between :meth:`PlatformRig.advance` calls.

Sensors as a platform has them (:meth:`PlatformRig.sensor_values`): each strut's LVDT (its
stroke), stroke rate, colocated geophone (the payload's velocity along the strut's axis at
its top joint, through the geophone's own resonance when a :class:`hal.rig.SensorModel`
gives one) and accelerometers on base or payload at stated points and directions;
:class:`PlatformSensors` adds each sensor's offset, drift, noise stream of its own and faults.

Speed (benchmarks/bench_platform.py): a step is about forty numpy calls for all the struts at
once, each on operands of one shape (the lengths, pressures and spools tiled where a
(3, 2, n) array reads them: a broadcast costs two or three plain calls), writing work arrays
allocated once (``out=``); the payload's state is plain floats, and the floats the arrays
need each step are packed straight into their buffers (``struct``).

Layering: ``hal`` only (numpy). Not real-time safe where it says so; ``advance`` allocates
nothing but a stuck valve's targets (once a call) and the end stops' temporaries in contact.
"""

from __future__ import annotations

import math
import struct
from dataclasses import dataclass, field, fields

import numpy as np

from hal.physics import RHO0, T0, ChamberGeometry, Gas, Orifice, ProportionalValve
from hal.rig import SensorModel, SimRig
from hal.strut import G, StrutMechanics, end_stop_force_array

__all__ = ["PlatformStrut", "Payload", "Accelerometer", "PlatformParameters", "PlatformRig", "PlatformSensors",
           "rotation_matrix", "rotation_vector", "jacobian", "accelerometer_row"]

_STOP = {f.name: f.default for f in fields(StrutMechanics)}   # the end stops' defaults: one home


def _check(condition: bool, message: str) -> None:
    if not condition:
        raise ValueError(message)


def _vec(x, shape: tuple[int, ...], what: str) -> np.ndarray:
    a = np.array(x, dtype=float)
    _check(a.shape == shape, f"{what} must have shape {shape}, got {a.shape}")
    _check(bool(np.all(np.isfinite(a))), f"{what} must be finite, got {a.tolist()}")
    a.setflags(write=False)
    return a


def rotation_matrix(rv) -> np.ndarray:
    """The rotation matrix of rotation vector ``rv`` (rad; axis times angle), Rodrigues'
    formula. Not real-time safe (allocates)."""
    x, y, z = (float(c) for c in rv)
    return np.array(_quat_matrix(*_quat_exp(x, y, z)))


def rotation_vector(R) -> np.ndarray:
    """The rotation vector (rad) of rotation matrix ``R``, the inverse of
    :func:`rotation_matrix` for angles below pi. Not real-time safe."""
    R = np.asarray(R, dtype=float)
    c = max(-1.0, min(1.0, (np.trace(R) - 1.0) / 2.0))
    th = math.acos(c)
    w = np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]])
    return w / 2.0 if th < 1e-8 else w * (th / (2.0 * math.sin(th)))


def _quat_exp(x: float, y: float, z: float) -> tuple[float, float, float, float]:
    """The unit quaternion (w, x, y, z) of rotation vector (x, y, z) rad. Real-time safe."""
    th = math.sqrt(x * x + y * y + z * z)
    if th < 1e-12:
        return 1.0, 0.5 * x, 0.5 * y, 0.5 * z
    k = math.sin(0.5 * th) / th
    return math.cos(0.5 * th), k * x, k * y, k * z


def _omega(R, Ic_inv, hx: float, hy: float, hz: float) -> tuple[float, float, float]:
    """The angular velocity ``w = R I_c^-1 R^T H`` (rad/s, base frame) of angular momentum
    ``H`` about the centre of mass (kg m^2/s) at attitude ``R`` (rows), ``I_c^-1`` (rows) in
    the rest pose's axes. Real-time safe."""
    (r00, r01, r02), (r10, r11, r12), (r20, r21, r22) = R
    bx = r00 * hx + r10 * hy + r20 * hz
    by = r01 * hx + r11 * hy + r21 * hz
    bz = r02 * hx + r12 * hy + r22 * hz
    (i00, i01, i02), (i10, i11, i12), (i20, i21, i22) = Ic_inv
    kx = i00 * bx + i01 * by + i02 * bz
    ky = i10 * bx + i11 * by + i12 * bz
    kz = i20 * bx + i21 * by + i22 * bz
    return r00 * kx + r01 * ky + r02 * kz, r10 * kx + r11 * ky + r12 * kz, r20 * kx + r21 * ky + r22 * kz


def _quat_matrix(w: float, x: float, y: float, z: float):
    """The rotation matrix (rows) of the unit quaternion (w, x, y, z). Real-time safe."""
    return ((1.0 - 2.0 * (y * y + z * z), 2.0 * (x * y - w * z), 2.0 * (x * z + w * y)),
            (2.0 * (x * y + w * z), 1.0 - 2.0 * (x * x + z * z), 2.0 * (y * z - w * x)),
            (2.0 * (x * z - w * y), 2.0 * (y * z + w * x), 1.0 - 2.0 * (x * x + y * y)))


def jacobian(base_m, payload_m, point_m) -> np.ndarray:
    """The small-motion Jacobian about ``point_m`` (m, base frame): row i
    ``[s_i^T, ((b_i - P) x s_i)^T]``, ``s_i = (b_i - a_i) / |b_i - a_i|``, so that the struts'
    extensions are ``dl = J dX`` for a payload pose change ``dX = [dx dy dz rx ry rz]`` about
    P (m, rad). ``base_m``, ``payload_m``: (n, 3) joints a_i, b_i in m. Not real-time safe."""
    a, b = np.asarray(base_m, dtype=float), np.asarray(payload_m, dtype=float)
    s = (b - a) / np.linalg.norm(b - a, axis=1, keepdims=True)
    return np.hstack([s, np.cross(b - np.asarray(point_m, dtype=float), s)])


@dataclass(frozen=True)
class PlatformStrut:
    """One strut of the platform: today's strut physics (``hal.physics``, ``hal.strut``).

    Parameters
    ----------
    name : str
        The strut's name (its sensors' noise streams are named after it).
    lower, upper : ChamberGeometry
        The chamber under the piston (side +1, grows as the strut extends) and the one above
        it (side -1); each ``volume_m3`` at stroke 0.
    valve_lower, valve_upper : ProportionalValve
        Each chamber's valve (Eqs. 5-11).
    bleed : Orifice or None
        The fixed bleed of each chamber to atmosphere (the same on both), or none.
    damping_n_s_per_m : float
        The oil damper across the strut, N s/m.
    stroke_limit_m, stop_stiffness_n_per_m, stop_damping_n_s_per_m : float
        The end stops (``hal.strut.end_stop_force``), at stroke +/- the limit; the contact's
        defaults are :class:`hal.strut.StrutMechanics`'.
    rest_length_m : float or None
        The strut's length at stroke 0, m; None: ``|b_i - a_i|`` (the joints given at the
        rest pose are at stroke 0).
    """

    name: str
    lower: ChamberGeometry
    upper: ChamberGeometry
    valve_lower: ProportionalValve
    valve_upper: ProportionalValve
    bleed: Orifice | None
    damping_n_s_per_m: float
    stroke_limit_m: float
    stop_stiffness_n_per_m: float = _STOP["stop_stiffness_n_per_m"]
    stop_damping_n_s_per_m: float = _STOP["stop_damping_n_s_per_m"]
    rest_length_m: float | None = None

    def __post_init__(self) -> None:
        _check(self.lower.side == 1 and self.upper.side == -1,
               f"strut {self.name}: lower must be side +1 and upper side -1, got {self.lower.side}, {self.upper.side}")
        _check(self.damping_n_s_per_m >= 0.0, f"strut {self.name}: damping must be >= 0 N s/m")
        _check(self.stroke_limit_m > 0.0, f"strut {self.name}: stroke_limit_m must be > 0")
        _check(self.stop_stiffness_n_per_m > 0.0 and self.stop_damping_n_s_per_m >= 0.0,
               f"strut {self.name}: stop stiffness must be > 0 N/m and its damping >= 0 N s/m")
        _check(self.rest_length_m is None or self.rest_length_m > 0.0,
               f"strut {self.name}: rest_length_m must be > 0, got {self.rest_length_m!r}")


@dataclass(frozen=True)
class Payload:
    """The rigid payload: mass (kg), inertia about its centre of mass in the rest pose's axes
    (3x3, kg m^2, symmetric positive definite) and the centre of mass at rest (m, base frame)."""

    mass_kg: float
    inertia_kg_m2: np.ndarray
    com_m: np.ndarray

    def __post_init__(self) -> None:
        _check(self.mass_kg > 0.0, f"payload mass_kg must be > 0, got {self.mass_kg!r}")
        object.__setattr__(self, "inertia_kg_m2", _vec(self.inertia_kg_m2, (3, 3), "payload inertia_kg_m2"))
        object.__setattr__(self, "com_m", _vec(self.com_m, (3,), "payload com_m"))
        i = self.inertia_kg_m2
        _check(bool(np.allclose(i, i.T, rtol=1e-12, atol=0.0)), "payload inertia_kg_m2 must be symmetric")
        _check(bool(np.all(np.linalg.eigvalsh(i) > 0.0)), "payload inertia_kg_m2 must be positive definite")


@dataclass(frozen=True)
class Accelerometer:
    """An accelerometer fixed to the base or the payload: its ``point_m`` and sensitive
    ``direction`` (unit vector) in the base frame at rest; it reads the point's acceleration
    (m/s^2, gravity not included, as today's base accelerometer) along the direction as the
    body has turned it."""

    name: str
    body: str
    point_m: np.ndarray
    direction: np.ndarray

    def __post_init__(self) -> None:
        _check(self.body in ("base", "payload"), f"accelerometer {self.name}: body must be base or payload")
        object.__setattr__(self, "point_m", _vec(self.point_m, (3,), f"accelerometer {self.name} point_m"))
        d = _vec(self.direction, (3,), f"accelerometer {self.name} direction")
        _check(abs(float(np.linalg.norm(d)) - 1.0) < 1e-9,
               f"accelerometer {self.name}: direction must be a unit vector")
        object.__setattr__(self, "direction", d)
        object.__setattr__(self, "_point", tuple(self.point_m.tolist()))     # as floats, for the sim's reads
        object.__setattr__(self, "_direction", tuple(d.tolist()))


@dataclass(frozen=True)
class PlatformParameters:
    """The platform: joints, struts, payload, gas, initial chamber state, accelerometers.

    ``base_joints_m`` (n, 3): a_i in the base frame; ``payload_joints_m`` (n, 3): b_i at the
    rest pose in the base frame; ``struts``: n :class:`PlatformStrut`; ``p_init_pa`` (2, n):
    the chambers' initial pressures, Pa absolute (row 0 lower, row 1 upper; the static
    solver's work points); ``u_init_v`` (2, n): the valves' initial commands, V.
    """

    base_joints_m: np.ndarray
    payload_joints_m: np.ndarray
    struts: tuple[PlatformStrut, ...]
    payload: Payload
    gas: Gas
    p_init_pa: np.ndarray
    u_init_v: np.ndarray
    accelerometers: tuple[Accelerometer, ...] = ()
    g: float = G

    def __post_init__(self) -> None:
        n = len(self.struts)
        _check(n >= 1, "a platform needs at least one strut")
        object.__setattr__(self, "struts", tuple(self.struts))
        object.__setattr__(self, "accelerometers", tuple(self.accelerometers))
        for key, shape in (("base_joints_m", (n, 3)), ("payload_joints_m", (n, 3)), ("p_init_pa", (2, n)),
                           ("u_init_v", (2, n))):
            object.__setattr__(self, key, _vec(getattr(self, key), shape, key))
        lengths = np.linalg.norm(self.payload_joints_m - self.base_joints_m, axis=1)
        for st, l0 in zip(self.struts, lengths):
            _check(l0 > 0.0, f"strut {st.name}: its joints coincide (zero length)")
        _check(bool(np.all(self.p_init_pa > 0.0)), "p_init_pa must be > 0 Pa abs")
        _check(self.g >= 0.0, f"g must be >= 0 m/s^2, got {self.g!r}")

    @property
    def n(self) -> int:
        """The number of struts."""
        return len(self.struts)

    @property
    def rest_lengths_m(self) -> np.ndarray:
        """Each strut's length at stroke 0, m."""
        l0 = np.linalg.norm(self.payload_joints_m - self.base_joints_m, axis=1)
        return np.array([l if s.rest_length_m is None else s.rest_length_m for s, l in zip(self.struts, l0)])


class PlatformRig:
    """Integrates the platform's 2n chambers and its rigid payload from ``t`` to ``t + dt``.

    Parameters
    ----------
    params : PlatformParameters
    step_s : float
        Internal integration step, s (the sim's ``sim.step_s``).
    valve_time_constant_s : float
        First-order lag of each valve spool behind its command, s (0: none).
    base : object with ``state(t)``, optional
        The base's six-axis motion (module docstring); None: the base is still.
    sensors : dict of kind -> SensorModel, optional
        For :class:`PlatformSensors`; here only the geophone's resonance of
        ``payload_velocity`` is used (each strut's geophone, integrated with the payload).

    State (SI, base frame): ``p`` (2, n) Pa abs, ``u_cmd``/``u_spool`` (2, n) V, ``stuck_v``
    (2, n) V (NaN: the valve follows its command), the payload's centre of mass ``c``,
    velocity ``v``, attitude ``R`` (3x3) and angular velocity ``w`` (world frame), and per strut
    ``length_m``, ``stroke_m``, ``stroke_rate_m_s``, ``axis`` (n, 3), current after every call.

    The work arrays are allocated here, once; a step writes them in place (``out=``), and the
    payload's state is plain floats (arrays of three cost more than they save).
    """

    def __init__(self, params: PlatformParameters, *, step_s: float, valve_time_constant_s: float,
                 base=None, sensors: dict[str, SensorModel] | None = None) -> None:
        _check(step_s > 0, f"step_s must be > 0 s, got {step_s!r}")
        self.params, self.base = params, base
        self.step_s, self.tau_v = float(step_s), float(valve_time_constant_s)
        st, n = params.struts, params.n
        self.n = n
        pl, gas = params.payload, params.gas
        self.gas = gas
        self.supply_pa = gas.p_s
        self.m, self.g = pl.mass_kg, params.g
        self._Ic_inv = np.linalg.inv(pl.inertia_kg_m2).tolist()
        self.c0 = pl.com_m
        rb = params.payload_joints_m - pl.com_m                      # the top joints from the centre of mass
        self.rest_length_m = params.rest_lengths_m
        rows = lambda f: np.array([[f(s, s.lower, s.valve_lower) for s in st],         # (2, n): lower, upper
                                   [f(s, s.upper, s.valve_upper) for s in st]], dtype=float)
        # The step's numpy calls all take operands of one shape (a broadcast costs two or three
        # times a plain call): what is read beside a (3, 2, n) array is tiled to that shape.
        # Kinematics, all struts in one product: the rows of X^T = M^T Z^T are the components of
        # L_i = c - p_b + R r_i - R_b a_i, of v_B_i = v + w x R r_i, of v_B_i - v_A_i (module
        # docstring) and L_i three times more; Z^T = [1; r_i; a_i] fixed, M^T (18, 7) written from
        # the payload's and the base's floats each step straight into its buffer (struct).
        self._ZT = np.ascontiguousarray(np.vstack([np.ones(n), rb.T, params.base_joints_m.T]))
        self._Zr = np.ascontiguousarray(np.hstack([np.ones((n, 1)), rb]))        # [1 | r_i]: force and moment
        self._Mbuf = bytearray(126 * 8)
        self._MT = np.frombuffer(self._Mbuf).reshape(18, 7)
        self._pack_M = struct.Struct("126d").pack_into
        self._XT = np.empty((18, n))
        self._LT = self._XT[0:3]                                     # L_i, as rows x, y, z
        self._X9, self._L9 = self._XT[0:9], self._XT[9:18]
        self._PT = np.empty((9, n))
        # |L_i|^2 nine times (the lengths tiled for the forces' rows and the chambers' (3, 2, n)),
        # L_i . v_B_i, L_i . (v_B_i - v_A_i): sums of three rows each of [L; v_B; v_B - v_A] * L
        self._sum3 = np.vstack([np.tile([1.0, 1.0, 1.0, 0, 0, 0, 0, 0, 0], (9, 1)),
                                [0, 0, 0, 1.0, 1.0, 1.0, 0, 0, 0], [0, 0, 0, 0, 0, 0, 1.0, 1.0, 1.0]])
        self._S = np.empty((11, n))
        self._LL = np.empty((9, n))                                  # l_i, tiled nine times
        self._LL3, self._LL6 = self._LL[0:3], self._LL[3:9].reshape(3, 2, n)
        self.length_m, self.stroke_m = self._LL[0], np.empty(n)
        self._ET = np.empty((3, n))
        self.axis = self._ET.T                                       # e_i, (n, 3)
        # Per strut, the rows the step reads together: the geophone's proof mass (z, z'), the
        # case's velocity it last saw, the top joint's velocity along the axis, the stroke rate,
        # 1, the two pressures (and twice more: the chambers' (3, 2, n) tiles). The axial force
        # is rows 3-7 weighted by _fcoef and summed: Eq. 3 in gauge,
        # f = p_d A_d - p_u A_u - p_a (A_d - A_u), less the oil damper's c ds/dt.
        W = self._W = np.zeros((12, n))
        W[5] = 1.0
        self.geo_z, self.geo_zd, self._geo_case = W[0], W[1], W[2]
        self._kin_arrays = (self._MT, self._ZT, self._XT, self._X9, self._L9, self._PT, self._sum3, self._S,
                            self._S[0:9], self._S[9:11], self._LL, self._LL[0:2], W[3:5], self.length_m,
                            self.rest_length_m, self.stroke_m)
        self.joint_velocity_m_s, self.stroke_rate_m_s = W[3], W[4]   # e_i . v_B_i (the geophone's case), ds_i/dt
        self.p = W[6:8]                                              # the chambers' pressures, Pa abs
        self._P3 = W[6:12].reshape(3, 2, n)                          # p, tiled for the three orifices
        self.p[...] = params.p_init_pa
        A_d = np.array([s.lower.area_m2 for s in st])
        A_u = np.array([s.upper.area_m2 for s in st])
        self._fcoef = np.array([np.zeros(n), -np.array([s.damping_n_s_per_m for s in st]),
                                -gas.p_a * (A_d - A_u), A_d, -A_u])
        self._F5, self._ones35 = np.empty((5, n)), np.ones((3, 5))
        self._f3 = np.zeros((3, n))                                  # each strut's force, tiled three times
        self._limit = np.array([s.stroke_limit_m for s in st])
        self._limit_min = float(self._limit.min())
        self._k_stop = np.array([s.stop_stiffness_n_per_m for s in st])
        self._c_stop = np.array([s.stop_damping_n_s_per_m for s in st])
        self.force_n = self._f3[0]                                   # each strut's axial force, N (+: pushes)
        self._FT, self._F34 = np.empty((3, n)), np.empty((3, 4))
        self._force_arrays = (W[3:8], self._fcoef, self._F5, self._ones35, self._f3, self.stroke_m, self._LT, self._FT,
                              self._LL3, self._Zr, self._F34)
        # The chambers, as (3, 2, n) tiles: volumes (Eqs. 12-13) from the lengths,
        # V = V0 + dV/ds (l - l_rest).
        tile = lambda x: np.ascontiguousarray(np.broadcast_to(x, (3, 2, n)))
        V0, dVds = rows(lambda s, g, v: g.volume_m3), rows(lambda s, g, v: g.side * g.area_m2)
        self._V0, self._dVds = V0, dVds                              # ChamberGeometry.volume's side x area
        self._dV3, self._Vl3 = tile(dVds), tile(V0 - dVds * self.rest_length_m)
        self._V, self._Vn, self._r, self._q = (np.empty((3, 2, n)) for _ in range(4))
        self._q6n = self._q.reshape(3, 2 * n)
        self._ones33, self._hk, self._one3 = np.ones((3, 3)), np.empty((3, 2, n)), np.ones((3, 2, n))
        # The valves' spools, tiled for their two edges: u_spool is the first tile.
        self._U, self._target, self._tl, self._keep = (np.empty((2, 2, n)) for _ in range(4))
        # The three orifices of every chamber (valve's supply edge, exhaust edge, bleed), (3, 2, n),
        # each between the chamber and _O3 (supply, atmosphere, atmosphere): _flows. Each valve
        # edge's conductance is Eq. 5's C_leak + C_max clip((u - u_c) / (u_max - u_c), 0, 1) (the
        # supply edge; the exhaust edge's toward u_min), taken as clip(u A + B, C_leak, C_leak +
        # C_max); every conductance carries orifice_mass_flow's constants and _flows' 1 / (1 - b).
        k0 = RHO0 * math.sqrt(T0) / math.sqrt(gas.T)                 # orifice_mass_flow's C p_up -> kg/s
        c_max = rows(lambda s, g, v: v.C_max * k0 / (1.0 - v.b))
        c_leak = rows(lambda s, g, v: v.C_leak * k0 / (1.0 - v.b))
        u_c = rows(lambda s, g, v: v.u_centre)
        slope = np.array([c_max * rows(lambda s, g, v: 1.0 / (v.u_max - v.u_centre)),
                          -c_max * rows(lambda s, g, v: 1.0 / (v.u_centre - v.u_min))])
        self._edgeA, self._edgeB = slope, c_leak - u_c * slope
        self._Clo, self._Chi = tile(c_leak)[:2].copy(), tile(c_leak + c_max)[:2].copy()
        self._C3, self._b3, self._O3 = np.empty((3, 2, n)), np.empty((3, 2, n)), np.empty((3, 2, n))
        self._C3[2] = rows(lambda s, g, v: s.bleed.C * k0 / (1.0 - s.bleed.b) if s.bleed is not None else 0.0)
        self._b3[0] = self._b3[1] = rows(lambda s, g, v: v.b)
        self._b3[2] = rows(lambda s, g, v: s.bleed.b if s.bleed is not None else 0.0)
        self._omb3 = 1.0 - 2.0 * self._b3
        self._O3[0], self._O3[1], self._O3[2] = gas.p_s, gas.p_a, gas.p_a     # _O3[0]: supply_pa at each advance
        self._up, self._x, self._y = np.empty((3, 2, n)), np.empty((3, 2, n)), np.empty((3, 2, n))
        self.u_cmd = np.array(params.u_init_v, dtype=float)
        self.u_spool = self._U[0]
        self._flow_arrays = (self._C3, self._C3[0:2], self._x, self._x.reshape(3, 2 * n), self._y, self._up, self._O3,
                             self._P3, self._U, self._edgeA, self._edgeB, self._Clo, self._Chi, self._b3, self._one3,
                             self._omb3, self._ones33, self._q6n)
        self.u_spool[...] = self.u_cmd
        self.stuck_v = np.full((2, n), np.nan)
        # Geophones: the proof mass of each strut's, relative to its case (hal.rig.SimRig's).
        self.sensors = dict(sensors or {})
        geo = self.sensors.get("payload_velocity")
        self._geo = ((2.0 * geo.damping_ratio * 2.0 * math.pi * geo.natural_frequency_hz,
                      (2.0 * math.pi * geo.natural_frequency_hz) ** 2) if geo and geo.natural_frequency_hz else None)
        self._A34, self._G3 = np.zeros((3, 4)), np.empty((3, n))
        self._geo_read = np.zeros(n)                                 # -z' of each proof mass
        # Accelerometers, all in one product (sensor_values).
        acc = params.accelerometers
        self._acc_G = np.zeros((len(acc), 24))
        for k, a in enumerate(acc):
            arm = a.point_m - (self.c0 if a.body == "payload" else 0.0)
            self._acc_G[k, (0 if a.body == "payload" else 12):][:12] = _accelerometer_row(arm, a.direction)
        self._acc_bodies = (any(a.body == "payload" for a in acc), any(a.body == "base" for a in acc))
        self._phibuf = bytearray(24 * 8)
        self._phi = np.frombuffer(self._phibuf)
        self._pack_phi = struct.Struct("12d").pack_into
        self._truth = {"stroke": np.empty(n), "velocity": np.empty(n), "payload_velocity": np.empty(n),
                       "accel": np.empty(len(acc))}
        self.t = 0.0
        # The base, and the payload carried rigidly at its rest pose by the base's first pose.
        self.base_pose, self.base_vel, self.base_acc = np.zeros(6), np.zeros(6), np.zeros(6)
        self.a = [0.0, 0.0, 0.0]                                     # payload acceleration, m/s^2
        self.alpha = [0.0, 0.0, 0.0]                                 # angular acceleration, rad/s^2
        self._base_state(0.0)
        self._carry(np.zeros(6))
        self._kinematics()
        self._geo_case[:] = self.joint_velocity_m_s                  # the geophones start at rest on their cases

    # ------------------------------------------------------------------ state
    @property
    def R(self) -> np.ndarray:
        """The payload's attitude from its rest pose, 3x3 (a copy)."""
        return np.array(self._Rl)

    def _set_attitude(self, q) -> None:
        w, x, y, z = q
        k = 1.0 / math.sqrt(w * w + x * x + y * y + z * z)
        self.q = (w * k, x * k, y * k, z * k)
        self._Rl = _quat_matrix(*self.q)

    def _carry(self, X) -> None:
        """The payload at pose ``X`` = [dx dy dz rx ry rz] from its rest pose (about its centre
        of mass), carried by the base's current pose, moving with the base. Not real-time."""
        pb, Rb = self.base_pose[:3], rotation_matrix(self.base_pose[3:])
        Rp = rotation_matrix(X[3:])
        c = pb + Rb @ (self.c0 + X[:3])
        R = Rb @ Rp
        wb = self.base_vel[3:]
        v = self.base_vel[:3] + np.cross(wb, c - pb)
        self.c = c.tolist()
        self._set_attitude(_quat_of(R))
        self.set_velocity(v, wb)

    def _base_state(self, t: float) -> None:
        if self.base is None:
            return
        self.base_pose, self.base_vel, self.base_acc = self.base.state(t)   # read, never written

    def displace(self, X, point_m=None) -> None:
        """Push the payload to pose ``X = [dx dy dz rx ry rz]`` (m, rad; a rotation vector about
        ``point_m``, default the centre of mass) from its rest pose in the base frame at rest
        (wherever the base is now) and hold it there, moving with the base, as if pushed fast:
        each chamber sealed meanwhile (Eq. 1, ``p V^n`` held, as :meth:`hal.rig.SimRig.displace`).
        Let go, it rings at the platform's modes. Not real-time."""
        X = np.asarray(X, dtype=float)
        P = self.c0 if point_m is None else np.asarray(point_m, dtype=float)
        R = rotation_matrix(X[3:])
        com = P + R @ (self.c0 - P) + X[:3]
        V_old = self._dVds * self.stroke_m + self._V0
        self.c = com.tolist()
        self._set_attitude(_quat_of(R))
        wb = self.base_vel[3:]
        self.set_velocity(self.base_vel[:3] + np.cross(wb, com - self.base_pose[:3]), wb)
        V_new = self._dVds * self.stroke_m + self._V0
        self.p *= (V_old / V_new) ** self.gas.n
        self._geo_case[:] = self.joint_velocity_m_s

    def _pose_state(self) -> tuple:
        """The payload's state as :meth:`_return_to` puts it back (its volumes' sealing
        included): after :meth:`displace`, what a held payload returns to each step."""
        return (tuple(self.c), self.q, self._Rl, tuple(self.v), tuple(self.w), tuple(self.H),
                self._dVds * self.stroke_m + self._V0, np.empty(self.p.shape), np.empty(self.p.shape))

    def _return_to(self, state: tuple) -> None:
        """The payload put back to ``state`` (:meth:`_pose_state`), the chambers sealed
        meanwhile: :meth:`displace` to that pose with the same floats, in place (no
        rotation, no quaternion, no inertia products: a held payload's per-step cost).
        Real-time safe (but for the small lists of the state)."""
        c, q, Rl, v, w, H, V_new, V, r = state
        np.multiply(self._dVds, self.stroke_m, out=V)
        V += self._V0
        self.c, self.q, self._Rl, self.v, self.w, self.H = list(c), q, Rl, list(v), list(w), list(H)
        self._kinematics()
        np.divide(V, V_new, out=r)
        np.power(r, self.gas.n, out=r)
        self.p *= r
        self._geo_case[:] = self.joint_velocity_m_s

    def set_velocity(self, v, w) -> None:
        """Set the payload's velocity ``v`` (m/s, its centre of mass) and angular velocity ``w``
        (rad/s), both in the base frame (the angular momentum ``H = R I_c R^T w`` follows). The
        struts' rates follow at once. Not real-time."""
        R = self.R
        self.v = [float(x) for x in v]
        self.w = [float(x) for x in w]
        self.H = (R @ self.params.payload.inertia_kg_m2 @ R.T @ np.asarray(self.w)).tolist()
        self._kinematics()

    def pose(self) -> np.ndarray:
        """The payload's pose [dx dy dz rx ry rz] from its rest pose: its centre of mass's
        displacement (m) and its attitude's rotation vector (rad). Not real-time safe."""
        return np.concatenate([np.array(self.c) - self.c0, rotation_vector(self.R)])

    def substeps(self, dt: float) -> tuple[int, float, float]:
        """:meth:`hal.rig.SimRig.substeps`: the steps of ``dt``, each one's length h and the
        valve spool's lag over one. Real-time safe."""
        return SimRig.substeps(self, dt)  # type: ignore[arg-type]  (it reads step_s and tau_v only)

    # ------------------------------------------------------------------ integration
    def _kinematics(self) -> None:
        """:meth:`_kin` from the rig's attributes, and every strut's axis. Real-time safe."""
        (cx, cy, cz), (vx, vy, vz), (wx, wy, wz) = self.c, self.v, self.w
        self._kin(cx, cy, cz, vx, vy, vz, wx, wy, wz, self._Rl, self.base_pose.tolist(), self.base_vel.tolist())
        np.divide(self._LT, self._LL3, out=self._ET)

    def _kin(self, cx, cy, cz, vx, vy, vz, wx, wy, wz, R, bp, bv) -> None:
        """Every strut's length, stroke and stroke rate, and each top joint's velocity along
        its axis, from the payload's state (centre of mass c, velocity v, angular velocity w,
        attitude R as rows; floats) and the base's (pose bp, velocity bv: six floats each), by
        the module docstring's exact kinematics. Real-time safe (writes the work arrays; six
        numpy calls for all the struts)."""
        (r00, r01, r02), (r10, r11, r12), (r20, r21, r22) = R
        # [w]x R: column k is w x (column k of R)
        a00, a10, a20 = wy * r20 - wz * r10, wz * r00 - wx * r20, wx * r10 - wy * r00
        a01, a11, a21 = wy * r21 - wz * r11, wz * r01 - wx * r21, wx * r11 - wy * r01
        a02, a12, a22 = wy * r22 - wz * r12, wz * r02 - wx * r22, wx * r12 - wy * r02
        if bp[3] or bp[4] or bp[5]:
            (s00, s01, s02), (s10, s11, s12), (s20, s21, s22) = _quat_matrix(*_quat_exp(bp[3], bp[4], bp[5]))
        else:
            s00, s01, s02, s10, s11, s12, s20, s21, s22 = 1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0
        ux, uy, uz = bv[3], bv[4], bv[5]                             # [w_b]x R_b, as [w]x R
        if ux or uy or uz:
            b00, b10, b20 = uy * s20 - uz * s10, uz * s00 - ux * s20, ux * s10 - uy * s00
            b01, b11, b21 = uy * s21 - uz * s11, uz * s01 - ux * s21, ux * s11 - uy * s01
            b02, b12, b22 = uy * s22 - uz * s12, uz * s02 - ux * s22, ux * s12 - uy * s02
        else:
            b00 = b10 = b20 = b01 = b11 = b21 = b02 = b12 = b22 = 0.0
        L = (cx - bp[0], r00, r01, r02, -s00, -s01, -s02,            # L_i = c - p_b + R r_i - R_b a_i
             cy - bp[1], r10, r11, r12, -s10, -s11, -s12,
             cz - bp[2], r20, r21, r22, -s20, -s21, -s22)
        self._pack_M(self._Mbuf, 0, *L,
                     vx, a00, a01, a02, 0.0, 0.0, 0.0,                     # v_B_i = v + w x R r_i
                     vy, a10, a11, a12, 0.0, 0.0, 0.0,
                     vz, a20, a21, a22, 0.0, 0.0, 0.0,
                     vx - bv[0], a00, a01, a02, -b00, -b01, -b02,          # v_B_i - v_A_i, v_A_i = v_b + w_b x R_b a_i
                     vy - bv[1], a10, a11, a12, -b10, -b11, -b12,
                     vz - bv[2], a20, a21, a22, -b20, -b21, -b22, *L, *L, *L)
        MT, ZT, XT, X9, L9, PT, sum3, S, S9, S2, LL, LL2, W2, length, rest, stroke = self._kin_arrays
        np.dot(MT, ZT, out=XT)
        np.multiply(X9, L9, out=PT)
        np.dot(sum3, PT, out=S)
        np.sqrt(S9, out=LL)                                          # l_i = |L_i|, tiled
        np.divide(S2, LL2, out=W2)                                   # e_i . v_B_i, ds_i/dt = e_i . (v_B_i - v_A_i)
        np.subtract(length, rest, out=stroke)

    def _forces(self, R) -> tuple[float, float, float, float, float, float]:
        """Each strut's axial force (N, + pushes the payload away from the base; ``force_n``):
        Eq. 3 in gauge pressure, the oil damper and the end stops, as
        :func:`hal.strut.payload_force` adds them; and their sum on the payload, the force and
        its moment about the centre of mass (N, N m; ``sum f_i e_i``, ``sum R r_i x f_i e_i``)
        at attitude ``R`` (rows). Real-time safe but for the stops' temporaries in contact."""
        W5, fcoef, F5, ones35, f3, stroke, LT, FT, LL3, Zr, F34 = self._force_arrays
        np.multiply(W5, fcoef, out=F5)
        np.dot(ones35, F5, out=f3)
        st = stroke.tolist()                             # in contact with a stop? (else its force is 0)
        if max(st) > self._limit_min or min(st) < -self._limit_min:
            f3 += end_stop_force_array(stroke, self.stroke_rate_m_s, self._limit, self._k_stop, self._c_stop)
        np.multiply(LT, f3, out=FT)
        np.divide(FT, LL3, out=FT)                                   # f_i e_i, rows x, y, z
        np.dot(FT, Zr, out=F34)                                      # row j: sum f_i e_ij, sum f_i e_ij r_i
        (fx, x0, x1, x2), (fy, y0, y1, y2), (fz, z0, z1, z2) = F34.tolist()
        (r00, r01, r02), (r10, r11, r12), (r20, r21, r22) = R
        return (fx, fy, fz,                                          # sum (R r_i) x f_i e_i
                r10 * z0 + r11 * z1 + r12 * z2 - (r20 * y0 + r21 * y1 + r22 * y2),
                r20 * x0 + r21 * x1 + r22 * x2 - (r00 * z0 + r01 * z1 + r02 * z2),
                r00 * y0 + r01 * y1 + r02 * y2 - (r10 * x0 + r11 * x1 + r12 * x2))

    def _strut_forces(self) -> None:
        """Each strut's axial force (``force_n``, N) from the state as it is now (:meth:`_forces`,
        its sum on the payload left out), for a caller that set the pose and the pressures
        itself. Real-time safe but for the stops' temporaries in contact."""
        self._forces(self._Rl)

    def _flows(self) -> None:
        """Each chamber's net mass flow in (kg/s, ``_q``, tiled) at the spools' positions and
        the chambers' pressures: :func:`hal.physics.valve_conductances_array` and
        :func:`hal.physics.orifice_mass_flow_array` (Eqs. 5-11) written in place for the three
        orifices of all 2n chambers at once, their constants folded in ahead (held to those
        array forms to rounding by tests/test_platform_sim.py). Eq. 11's
        ``sqrt(1 - x^2)``, ``x = (max(sigma, b) - b) / (1 - b)``, is taken as
        ``sqrt((1 - sigma') (1 + sigma' - 2 b)) / (1 - b)``, sigma' = max(sigma, b). Real-time safe."""
        C, E, x, x6n, y, up, O3, P3, U, eA, eB, c_lo, c_hi, b3, one3, omb3, ones33, q6n = self._flow_arrays
        np.multiply(U, eA, out=E)                        # the valve's edges, conductance: Eq. 5
        np.add(E, eB, out=E)
        np.maximum(E, c_lo, out=E)
        np.minimum(E, c_hi, out=E)
        np.maximum(P3, O3, out=up)                       # Eqs. 7-11 for each orifice
        np.minimum(P3, O3, out=x)
        np.divide(x, up, out=x)                          # sigma
        np.maximum(x, b3, out=x)
        np.subtract(one3, x, out=y)
        np.add(x, omb3, out=x)
        np.multiply(x, y, out=x)
        np.sqrt(x, out=x)
        np.multiply(x, up, out=x)
        np.multiply(x, C, out=x)
        np.subtract(O3, P3, out=y)
        np.copysign(x, y, out=x)                         # into the chamber: 0 at no drop
        np.dot(ones33, x6n, out=q6n)                     # their sum, tiled

    def advance(self, dt: float) -> None:
        """Integrate ``dt`` seconds in steps of at most ``step_s`` (module docstring), the valve
        commands held. Real-time safe (writes the work arrays; the only temporaries are a
        stuck valve's targets, once a call, and the end stops' in contact)."""
        if dt <= 0.0:
            return
        steps, h, lag = self.substeps(dt)
        gas = self.gas
        n_poly = gas.n
        W, P3, U, q, r, one3 = self._W, self._P3, self._U, self._q, self._r, self._one3
        V, Vn, dV3, Vl3, LL6 = self._V, self._Vn, self._dV3, self._Vl3, self._LL6
        P3[1] = P3[2] = self.p                           # the tiles from what p holds now (it may have been set)
        U[1] = self.u_spool
        stuck = self.stuck_v
        target = self.u_cmd if not np.any(stuck == stuck) else np.where(stuck == stuck, stuck, self.u_cmd)
        tl, keep = self._tl, self._keep
        self._target[0] = self._target[1] = target
        np.multiply(self._target, lag, out=tl)           # the spool's lag over a step: u <- (1 - lag) u + lag u_cmd
        keep.fill(1.0 - lag)
        self._O3[0] = self.supply_pa
        hk = self._hk
        hk.fill(h * n_poly * gas.R * gas.T)              # Eqs. 12-13's flow term over one step, times V
        np.multiply(dV3, LL6, out=V)                     # the volumes at the step's start
        V += Vl3
        geophone = self._geo is not None
        if geophone:
            # z'' + c z' + k z = -(case acceleration), stepped as SimRig steps it:
            #   z_d <- z_d - dv - h (c z_d + k z),  z <- z + h z_d   (dv: the case's velocity change)
            # which is, on the rows [z; z_d; case velocity; joint velocity now] of W, one product.
            c_geo, k_geo = self._geo
            self._A34[...] = ((1.0 - h * h * k_geo, h * (1.0 - h * c_geo), h, -h),
                              (-h * k_geo, 1.0 - h * c_geo, 1.0, -1.0), (0.0, 0.0, 0.0, 1.0))
            A34, G3, W4 = self._A34, self._G3, W[0:4]
        m, mg, Ic, base = self.m, self.m * self.g, self._Ic_inv, self.base
        (cx, cy, cz), (vx, vy, vz), (hx, hy, hz), (wx, wy, wz) = self.c, self.v, self.H, self.w
        qu, R = self.q, self._Rl
        bp, bv = self.base_pose.tolist(), self.base_vel.tolist()
        ax = ay = az = lx = ly = lz = 0.0
        t = self.t
        for _ in range(steps):
            # the forces from the state at the step's start; the flows at its pressures
            fx, fy, fz, tx, ty, tz = self._forces(R)
            U *= keep
            U += tl
            self._flows()
            # the payload, symplectic Euler: velocity first, the position with the new velocity;
            # the rotation through the angular momentum about the centre of mass, H = I_w w
            # (dH/dt = tau holds the gyroscopic term w x I_w w implicitly: with no moment H
            # stays what it was, to rounding), the attitude turned by the new angular velocity
            ax, ay, az = fx / m, fy / m, (fz - mg) / m
            vx, vy, vz = vx + h * ax, vy + h * ay, vz + h * az
            cx, cy, cz = cx + h * vx, cy + h * vy, cz + h * vz
            hx, hy, hz = hx + h * tx, hy + h * ty, hz + h * tz
            w0x, w0y, w0z = wx, wy, wz
            if hx or hy or hz:
                ox, oy, oz = _omega(R, Ic, hx, hy, hz)                 # w = R I_c^-1 R^T H
                qw, qx, qy, qz = _quat_exp(h * ox, h * oy, h * oz)
                pw, px, py, pz = qu
                qw, qx, qy, qz = (qw * pw - qx * px - qy * py - qz * pz, qw * px + qx * pw + qy * pz - qz * py,
                                  qw * py - qx * pz + qy * pw + qz * px, qw * pz + qx * py - qy * px + qz * pw)
                k = 1.0 / math.sqrt(qw * qw + qx * qx + qy * qy + qz * qz)
                qu = (qw * k, qx * k, qy * k, qz * k)
                R = _quat_matrix(*qu)
                wx, wy, wz = _omega(R, Ic, hx, hy, hz)                 # at the turned attitude
            else:
                wx = wy = wz = 0.0
            lx, ly, lz = (wx - w0x) / h, (wy - w0y) / h, (wz - w0z) / h
            t += h
            if base is not None:
                self.base_pose, self.base_vel, self.base_acc = base.state(t)   # read, never written
                bp, bv = self.base_pose.tolist(), self.base_vel.tolist()
            self._kin(cx, cy, cz, vx, vy, vz, wx, wy, wz, R, bp, bv)
            # the chambers: the flows over the step at its start's volumes (Eqs. 12-13's first
            # term, explicit Euler), then the step's volume change, exactly (Eq. 1: p V^n held
            # from V to V_n), so that a sealed chamber's pressure is its stroke's alone
            np.multiply(dV3, LL6, out=Vn)
            Vn += Vl3
            q *= hk
            q /= V
            P3 += q
            np.divide(V, Vn, out=r)
            np.power(r, n_poly, out=r)
            P3 *= r
            np.maximum(P3, one3, out=P3)                 # at least 1 Pa (SimRig's)
            V, Vn = Vn, V
            if geophone:   # each geophone's proof mass, SimRig's semi-implicit Euler as one map
                np.dot(A34, W4, out=G3)
                W[0:3] = G3
        self._V, self._Vn = V, Vn
        self.t = t
        self.c, self.v, self.H, self.w, self.q, self._Rl = [cx, cy, cz], [vx, vy, vz], [hx, hy, hz], [wx, wy, wz], qu, R
        self.a, self.alpha = [ax, ay, az], [lx, ly, lz]
        np.divide(self._LT, self._LL3, out=self._ET)
        if geophone:
            np.negative(self.geo_zd, out=self._geo_read)

    # ------------------------------------------------------------------ sensors
    def geophone_velocity(self) -> np.ndarray:
        """What each strut's geophone reads (m/s): the payload's velocity along the strut's
        axis at its top joint, through the geophone's resonance if it has one (the proof
        mass's velocity relative to its case, read as ``-z'``). Owned by the rig: valid until
        the next :meth:`advance`. Real-time safe."""
        return self._geo_read if self._geo is not None else self.joint_velocity_m_s

    def point_acceleration(self, body: str, point_m, direction) -> float:
        """The acceleration (m/s^2, gravity not included) of a point fixed to ``body`` ("base"
        or "payload") at ``point_m`` (base frame at rest) along ``direction`` as the body has
        turned it: ``(a + alpha x r + w x (w x r)) . R d`` with ``r`` the point's arm from the
        payload's centre of mass (from the base's origin), turned. Real-time safe."""
        px, py, pz = point_m
        if body == "payload":
            R = self._Rl
            px, py, pz = px - self.c0[0], py - self.c0[1], pz - self.c0[2]
            (ax, ay, az), (lx, ly, lz), (wx, wy, wz) = self.a, self.alpha, self.w
        else:
            bp, bv, ba = self.base_pose, self.base_vel, self.base_acc
            R = _quat_matrix(*_quat_exp(bp[3], bp[4], bp[5]))
            ax, ay, az, lx, ly, lz = ba[0], ba[1], ba[2], ba[3], ba[4], ba[5]
            wx, wy, wz = bv[3], bv[4], bv[5]
        (r00, r01, r02), (r10, r11, r12), (r20, r21, r22) = R
        rx, ry, rz = r00 * px + r01 * py + r02 * pz, r10 * px + r11 * py + r12 * pz, r20 * px + r21 * py + r22 * pz
        dx, dy, dz = direction
        ux, uy, uz = r00 * dx + r01 * dy + r02 * dz, r10 * dx + r11 * dy + r12 * dz, r20 * dx + r21 * dy + r22 * dz
        vx, vy, vz = wy * rz - wz * ry, wz * rx - wx * rz, wx * ry - wy * rx                 # w x r
        ax += ly * rz - lz * ry + wy * vz - wz * vy                                         # + alpha x r + w x (w x r)
        ay += lz * rx - lx * rz + wz * vx - wx * vz
        az += lx * ry - ly * rx + wx * vy - wy * vx
        return ax * ux + ay * uy + az * uz

    def _body_features(self, offset: int, R, a, alpha, w) -> None:
        """The twelve body-frame features of one body's motion that every accelerometer on it
        reads linearly (:func:`_accelerometer_row`): ``R^T a``, ``R^T alpha`` and the products
        of ``R^T w``'s components, into the feature buffer at ``offset``. Real-time safe."""
        (r00, r01, r02), (r10, r11, r12), (r20, r21, r22) = R
        ax, ay, az = a
        lx, ly, lz = alpha
        wx, wy, wz = w
        ox, oy, oz = r00 * wx + r10 * wy + r20 * wz, r01 * wx + r11 * wy + r21 * wz, r02 * wx + r12 * wy + r22 * wz
        self._pack_phi(self._phibuf, offset,
                       r00 * ax + r10 * ay + r20 * az, r01 * ax + r11 * ay + r21 * az, r02 * ax + r12 * ay + r22 * az,
                       r00 * lx + r10 * ly + r20 * lz, r01 * lx + r11 * ly + r21 * lz, r02 * lx + r12 * ly + r22 * lz,
                       ox * ox, oy * oy, oz * oz, ox * oy, ox * oz, oy * oz)

    def sensor_values(self) -> dict[str, np.ndarray]:
        """The truth each platform sensor measures, SI: ``stroke`` (n, m: the LVDTs),
        ``velocity`` (n, m/s: stroke rates), ``payload_velocity`` (n, m/s: the geophones,
        through their resonance) and ``accel`` (one per :attr:`PlatformParameters.accelerometers`,
        m/s^2: :meth:`point_acceleration` of each, all in one product). The arrays are the
        rig's own, overwritten at the next call. Real-time safe."""
        out = self._truth
        payload, base = self._acc_bodies
        if payload:
            self._body_features(0, self._Rl, self.a, self.alpha, self.w)
        if base:
            bp, bv, ba = self.base_pose.tolist(), self.base_vel.tolist(), self.base_acc.tolist()
            Rb = _quat_matrix(*_quat_exp(bp[3], bp[4], bp[5]))
            self._body_features(96, Rb, ba[0:3], ba[3:6], bv[3:6])
        if payload or base:
            np.dot(self._acc_G, self._phi, out=out["accel"])
        out["stroke"][:] = self.stroke_m
        out["velocity"][:] = self.stroke_rate_m_s
        out["payload_velocity"][:] = self.geophone_velocity()
        return out


def accelerometer_row(point_m, direction, about_m) -> list[float]:
    """An accelerometer's row of the rigid body's small motion about the point ``about_m``: at
    ``point_m`` along ``direction`` (normalised here) it reads
    ``d . (a_P + alpha x r) = [d, r x d] . [a_P, alpha]``, r = point - P: the first six features
    of :func:`_accelerometer_row` (the body at rest, no rate). The recorder's six-axis estimate
    and the config's check of it use this. Not real-time."""
    d = np.asarray(direction, dtype=float)
    arm = np.asarray(point_m, dtype=float) - np.asarray(about_m, dtype=float)
    return _accelerometer_row(arm, d / np.linalg.norm(d))[:6]


def _accelerometer_row(arm, d) -> list[float]:
    """What an accelerometer at ``arm`` (m, from the centre of mass or the base's origin, in
    the body's rest axes) along ``d`` reads per feature of :meth:`PlatformRig._body_features`:
    with r = R arm, u = R d, the reading ``(a + alpha x r + w x (w x r)) . u`` is
    ``d . R^T a + (arm x d) . R^T alpha + (w' . arm)(w' . d) - |w'|^2 (arm . d)``, w' = R^T w,
    linear in the features. Not real-time."""
    (px, py, pz), (dx, dy, dz) = (float(x) for x in arm), (float(x) for x in d)
    pd = px * dx + py * dy + pz * dz
    return [dx, dy, dz, py * dz - pz * dy, pz * dx - px * dz, px * dy - py * dx,
            px * dx - pd, py * dy - pd, pz * dz - pd, px * dy + py * dx, px * dz + pz * dx, py * dz + pz * dy]


def _quat_of(R) -> tuple[float, float, float, float]:
    """A unit quaternion (w, x, y, z) of rotation matrix ``R`` (Shepperd's method). Not real-time."""
    R = np.asarray(R, dtype=float)
    tr = float(np.trace(R))
    if tr > 0.0:
        s = 2.0 * math.sqrt(1.0 + tr)
        return 0.25 * s, (R[2, 1] - R[1, 2]) / s, (R[0, 2] - R[2, 0]) / s, (R[1, 0] - R[0, 1]) / s
    i = int(np.argmax(np.diag(R)))
    j, k = (i + 1) % 3, (i + 2) % 3
    s = 2.0 * math.sqrt(1.0 + R[i, i] - R[j, j] - R[k, k])
    q = [0.0, 0.0, 0.0, 0.0]
    q[0] = (R[k, j] - R[j, k]) / s
    q[1 + i] = 0.25 * s
    q[1 + j] = (R[j, i] + R[i, j]) / s
    q[1 + k] = (R[k, i] + R[i, k]) / s
    return q[0], q[1], q[2], q[3]


@dataclass
class PlatformSensors:
    """The platform's sensors as readings: each sensor's truth (:meth:`PlatformRig.sensor_values`)
    plus its :class:`hal.rig.SensorModel` offset and drift (by kind: ``stroke``, ``velocity``,
    ``payload_velocity``, ``accel``), its own noise stream (1 sigma by kind, SI) and its
    faults. A sensor is named ``<kind>:<strut>`` (``stroke:s3``, ``payload_velocity:s3``,
    ``velocity:s3``) or ``accel:<accelerometer>``; its noise stream is seeded by the run's seed
    and that name as :class:`hal.sim.SimBackend` seeds its sensors', so that a sensor added
    leaves every other's draws as they were. ``faults``: :class:`hal.faults.Fault` of the
    sensor kinds (dropout, stuck, spike, drift) whose ``sensor`` is such a name, applied in SI
    as :class:`hal.sim.SimBackend` applies a strut sensor's (its own ``_fault_volts``, the
    scaling one to one). The card (12 bits, range) is the backend's. Not real-time safe
    where it says so."""

    rig: PlatformRig
    noise: dict = field(default_factory=dict)
    seed: int = 1
    faults: tuple = ()

    def __post_init__(self) -> None:
        from hal.faults import SENSOR_KINDS
        from hal.sim import _NOISE_BLOCK, _Noise  # one home for a sensor's noise stream

        struts = [s.name for s in self.rig.params.struts]
        names = {"stroke": struts, "velocity": struts, "payload_velocity": struts,
                 "accel": [a.name for a in self.rig.params.accelerometers]}
        unknown = set(self.noise) - set(names)
        _check(not unknown, f"platform sensor noise names no sensor kind: {sorted(unknown)}; kinds: {list(names)}")
        self._streams = {k: [_Noise(self.seed, f"{k}:{x}") for x in v] for k, v in names.items()}
        # Each kind's draws as one block (a row per read, a column per sensor), each column
        # refilled from its sensor's own stream as _Noise refills its block: the same draws,
        # read for all of a kind's sensors in one call.
        self._size = _NOISE_BLOCK
        self._block = {k: np.empty((_NOISE_BLOCK, len(v))) for k, v in names.items()}
        self._row = dict.fromkeys(names, _NOISE_BLOCK)
        self._scratch = np.empty(_NOISE_BLOCK)
        self._draw = {k: np.empty(len(v)) for k, v in names.items()}
        index = {f"{k}:{x}": (k, i) for k, v in names.items() for i, x in enumerate(v)}
        self.faults = tuple(self.faults)
        for f in self.faults:
            _check(f.kind in SENSOR_KINDS,
                   f"fault {f.kind} at {f.at_s:g} s is not a sensor fault ({', '.join(SENSOR_KINDS)})")
            _check(f.sensor in index, f"fault {f.kind} at {f.at_s:g} s names sensor {f.sensor!r}; the platform's "
                                      f"sensors are <kind>:<name>, e.g. {next(iter(index))}")
        self._where = [index[f.sensor] for f in self.faults]
        self._fired: set = set()                  # one-sample spikes already given (SimBackend's)
        self._stuck = [math.nan] * len(self.faults)

    def read(self) -> dict[str, np.ndarray]:
        """Every sensor's reading now, SI, by kind (as :meth:`PlatformRig.sensor_values`;
        the arrays are overwritten at the next read). Real-time safe (a block refill of the
        noise streams, every 4096 reads, writes into the blocks in place)."""
        rig = self.rig
        out = rig.sensor_values()
        t = rig.t
        for kind, x in out.items():
            m = rig.sensors.get(kind)
            if m is not None:
                x += m.offset + m.drift_per_s * t
            sigma = self.noise.get(kind, 0.0)
            if sigma > 0.0 and len(x):
                k = self._row[kind]
                if k >= self._size:
                    self._refill(kind)
                    k = 0
                self._row[kind] = k + 1
                z = self._draw[kind]
                np.multiply(self._block[kind][k], sigma, out=z)
                x += z
        if self.faults:
            self._apply_faults(out, t)
        return out

    def _refill(self, kind: str) -> None:
        """The next block of each of ``kind``'s streams (:class:`hal.sim._Noise`'s draws, the
        block its own draw() would make). Real-time safe (in place)."""
        block, z = self._block[kind], self._scratch
        for i, stream in enumerate(self._streams[kind]):
            stream._rng.standard_normal(out=z)
            block[:, i] = z

    def _apply_faults(self, out: dict, t: float) -> None:
        from hal.sim import SimBackend

        one = _identity
        for k, (f, (kind, i)) in enumerate(zip(self.faults, self._where)):
            if not f.active(t):
                self._stuck[k] = math.nan
                continue
            x = out[kind]
            x[i] = SimBackend._fault_volts(self, k, f, t, float(x[i]), f.sensor, self._stuck, k, one, one, 1.0)


def _identity(x: float) -> float:
    return x

"""The outer loops of a platform: n struts under one rigid payload (issue 26, part 3).

The inner loops stay the strut's: one MPC pressure loop per chamber
(:class:`rtctl.control.pressure.Controller`, 2n of them); this module gives them their
setpoints and force feed-forward every tick, one of two ways (``isolation.mode``):

``decentralized`` (Preumont's decentralised scheme)
    Today's strut loop (:class:`rtctl.control.isolation.StrutIsolation`) on each strut's own
    sensors, one per strut: its LVDT's stroke (its stroke rate the LVDT's difference, there
    being no stroke-rate sensor), its colocated geophone as the payload's velocity. Each
    loop reads a per-strut view of the platform's sample (:class:`StrutView`, refilled each
    tick, never allocated) and writes its two chambers' entries of the shared setpoint and
    feed-forward lists. ``active: false`` is the passive platform: every strut's loop holds
    its sealed-chamber pressures (Eq. 2) at its measured stroke, as the passive strut does.

``modal`` (skyhook per suspension mode)
    1. The payload's six-axis velocity from the n geophones (each through its extension and
       the high-pass, as the strut's loop takes it): ``X' = J^+ v`` (J the small-motion
       Jacobian about the platform's point, ``dl = J dX``).
    2. The skyhook wrench per suspension mode, through the mass-normalised modal matrix Phi
       of ``K phi = w^2 M phi`` (``Phi^T M Phi = I``, :func:`rtctl.platform.geometry.modes`):
       ``W = -M Phi diag(2 zeta_j w_j) Phi^T M X'`` (Eq. M1): in modal coordinates
       ``q = Phi^T M X`` each mode j gets ``-2 zeta_j w_j q_j'``, an added damping ratio
       ``zeta_j`` (``isolation.modes[j].damping_ratio``).
    3. The wrench to the struts by the minimum-norm ``tau = (J^T)^+ W`` (Eq. M2), plus each
       strut's relative-damping and position terms as today (``-c_rel ds_i - k_pos s_i``).
    4. Pressure balancing (Eq. M3): eight struts leave a null space N of ``J^T`` (``J^T N =
       0``: internal forces that move nothing). When a strut's force would leave what its
       chambers give between their setpoint limits (:func:`rtctl.control.isolation.force_range`
       at its air spring's pressures), ``tau + N z`` with the z of least squares on the
       struts outside their range takes the excess to the others, the wrench unchanged;
       nothing is added while every strut is inside.
    5. Each strut's force split into its two chambers about its air spring's pressures (Eq.
       2), as :func:`rtctl.control.isolation.split_force` does, and the force feed-forward
       (:func:`rtctl.control.isolation.force_feedforward`, low-passed) per chamber.

    The redundancy also watches the sensors (:class:`ResidualTest`): the residual
    ``r = (I - J J^+) v`` (Eq. M4), each entry over ``sqrt(1 - (J J^+)_ii)`` (its standard
    deviation for equal sensor noise), squared and low-passed. A geophone that drifts or
    sticks makes it rise; once it is above ``isolation.residual.threshold_m_s`` for
    ``time_s``, the strut whose own reading is at fault is dropped from the estimate
    (:attr:`PlatformIsolation.sensor_dropped`), ``J^+`` becomes the pseudo-inverse of the
    other rows (all n leave-one-out pseudo-inverses precomputed) and the loop goes on.

    Which of the sensors is at fault is the residual's alone only when the geometry lets it
    say: a symmetric layout (the octo-strut of config/platform.yaml) has groups of struts
    whose residual columns are parallel (``(I - J J^+) e_1 = -(I - J J^+) e_3`` there: a
    payload motion reads +d on both and nothing elsewhere), so that an offset +d on strut 1
    and -d on strut 3 give the same readings. Within such a group the test asks which
    sensor's own reading changed the way a sensor fails: it stopped (stuck: its reading
    flat since the onset while the other seven's prediction of it moved), or it jumped from
    one tick to the next while the other seven's prediction of it did not (an offset: the
    payload's velocity cannot jump, and its motion, as large as the offset over the decision's
    window on a shaken base, moves the reading and its prediction alike). The residual finds
    it, the reading's own history names it.

Every filter steps over the time since the tick before (``dt``), as the strut's loop's do.
:meth:`PlatformIsolation.update` is real-time safe: numpy products into preallocated arrays,
the rest on floats; the least squares of step 4 runs only on ticks where a strut would leave
its range. Layering: ``hal`` and ``rtctl.control`` only (the platform's matrices come in as
arrays, built by :mod:`rtctl.platform.model`).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Literal, Sequence

import numpy as np

from hal.physics import sealed_pressure
from rtctl.control.isolation import (GeophoneExtension, Highpass, IsolationGains, Lowpass, StrutChamber,
                                     StrutIsolation, _split, split_tick)

__all__ = ["PlatformGains", "StrutView", "ResidualTest", "PlatformIsolation", "platform_outer_loop",
           "modal_damping_gain", "held_modes", "SENSOR_FAULT_KINDS", "DEFAULT_MODE_DAMPING", "DEFAULT_RESIDUAL"]

#: The modal skyhook's added damping ratio per suspension mode, by default (six modes).
DEFAULT_MODE_DAMPING = (0.5, 0.5, 0.5, 0.5, 0.5, 0.5)
#: The residual test's defaults: (threshold_m_s, time_s, lowpass_hz).
DEFAULT_RESIDUAL = (0.0005, 0.1, 5.0)


@dataclass(frozen=True)
class PlatformGains(IsolationGains):
    """The strut's outer-loop gains (:class:`IsolationGains`: each strut's in ``decentralized``;
    the relative-damping, position, high-pass, geophone and feed-forward settings in
    ``modal``) and the platform's own, SI.

    Parameters
    ----------
    mode : 'decentralized' or 'modal'
    mode_damping : six floats
        The skyhook's added damping ratio per suspension mode (modal), lowest mode first as
        ``rtctl platform`` lists them.
    residual_threshold_m_s : float
        The residual test's threshold on the normalised residual's RMS, m/s.
    residual_time_s : float
        How long it must stay above, s.
    residual_lowpass_hz : float
        The corner of the low-pass on the squared residual, Hz.
    """

    mode: Literal["decentralized", "modal"] = "decentralized"
    mode_damping: tuple = DEFAULT_MODE_DAMPING
    residual_threshold_m_s: float = DEFAULT_RESIDUAL[0]
    residual_time_s: float = DEFAULT_RESIDUAL[1]
    residual_lowpass_hz: float = DEFAULT_RESIDUAL[2]

    def summary(self) -> str:
        """One line for ``rtctl check``: the platform's outer loop and its gains."""
        if not self.active:
            return "the passive platform (each strut's sealed-chamber pressures)"
        if self.mode == "modal":
            return (f"the platform's modal loop, added damping ratios {', '.join(f'{z:g}' for z in self.mode_damping)}, "
                    f"residual test {self.residual_threshold_m_s:g} m/s for {self.residual_time_s:g} s")
        return f"the platform's decentralized loops, skyhook {self.skyhook_n_s_per_m:.0f} N s/m per strut"


class StrutView:
    """One strut's sensors as a strut's :class:`hal.interface.Sample` has them, for its
    :class:`StrutIsolation`: refilled from the platform's sample each tick (no stroke-rate
    sensor: ``velocity_m_s`` stays NaN, the loop differentiates the LVDT)."""

    __slots__ = ("stroke_m", "velocity_m_s", "payload_velocity_m_s", "payload_accel_m_s2")

    def __init__(self) -> None:
        self.stroke_m = self.velocity_m_s = self.payload_velocity_m_s = self.payload_accel_m_s2 = math.nan


def modal_damping_gain(M: np.ndarray, shapes: np.ndarray, omega: np.ndarray) -> np.ndarray:
    """The skyhook's wrench per unit of each mode's damping ratio (Eq. M1): ``B[:, :, j] =
    -2 w_j (M phi_j)(M phi_j)^T``, (6, 6, 6), so that ``W = (B @ zeta) X'`` is
    ``-M Phi diag(2 zeta_j w_j) Phi^T M X'``. ``shapes``: Phi (6, 6) mass-normalised, columns
    the modes; ``omega``: their natural frequencies, rad/s. Not real-time."""
    Mphi = np.asarray(M, float) @ np.asarray(shapes, float)
    return np.stack([-2.0 * omega[j] * np.outer(Mphi[:, j], Mphi[:, j]) for j in range(len(omega))], axis=2)


#: The kinds of a strut's fault that leave its valves obeying their held commands: its own
#: LVDT or geophone lost (NaN, at a rail) or failing the residual test. Every other kind (the
#: tracking check's valve stuck, its stroke at an end stop) says its chambers do not hold their
#: pressures: that strut's held modes are the vented strut's (:func:`held_modes`).
SENSOR_FAULT_KINDS = ("sensor_invalid", "sensor_range", "geophone_residual")


def _drains(kind: str | None) -> bool:
    """A strut held for a fault of ``kind`` is taken as vented (:func:`held_modes`)."""
    return kind is not None and kind not in SENSOR_FAULT_KINDS


def held_modes(pf, i: int, kind: str | None = None):
    """The suspension modes the platform ``pf`` (:class:`rtctl.platform.model.Platform`) has
    with strut i held (``platform.on_strut_fault: hold``) for a fault of ``kind`` (the safety
    block's), as :class:`rtctl.platform.geometry.Modes`; None when they are no modes (the
    rest not of rank 6, or not stable). The outer loop's skyhook and the prediction
    (:func:`rtctl.platform.predict.platform_cascade_params`) both take these.

    The physics decides, by what the held strut's chambers do:

    - its own sensor lost (:data:`SENSOR_FAULT_KINDS`; ``kind`` None, the prediction's held
      strut, is taken so too): its two valves obey the held work-point commands u0 (the
      opening that balances each chamber's bleed at its work point), so each chamber is a gas
      spring about its work pressure (Eq. 4 over the modes' band: the bleed's time constant,
      about 3 s from the 45 kPa in 0.35 s a chamber 400 kPa over atmosphere drains, puts its
      corner a decade below the lowest mode) that still carries its static force. The strut
      keeps its row of K and its preload; it loses only its active part (no force asked of
      it). The modes are the whole platform's tangent modes, ``pf.tangent_modes``.
    - any other kind: its valve stuck (``tracking``: one chamber off its setpoint with its
      valve saturated) or its stroke at an end stop (``stroke``: a strut whose valves held its
      pressures would not get there; in platform_strut_failed s3_lower's valve stuck closed
      drops s3 onto its stop before the tracking check fires): a chamber does not hold u0;
      stuck closed it drains through its bleed to atmosphere (45 kPa in 0.35 s measured),
      stuck open it fills. The strut no longer carries its static force and its stiffness goes
      with the chamber's pressure: the other struts take the weight by their minimum-norm
      forces and the modes are those of the platform with the strut out wholly,
      ``pf.failed[i].tangent_modes`` (config/platform.yaml without s3: 0.421, 1.281, 1.386,
      1.698, 2.238, 2.695 Hz, where the eight struts' are 1.23 (x2), 1.50, 2.10 (x2), 2.84
      Hz). The held chamber that still holds u0 (the other one of the strut) is not in this
      model: it is the approximation's. Not real-time."""
    if not _drains(kind):
        return pf.tangent_modes
    f = pf.failed[i]
    if f.tangent_modes is None or not f.stable or f.rank < 6:
        return None
    return f.tangent_modes


class ResidualTest:
    """The geophones' consistency with a rigid payload (Eq. M4), and which one is at fault.

    Parameters
    ----------
    J : (n, 6) the small-motion Jacobian
    threshold_m_s, time_s, lowpass_hz : the test's settings (:class:`PlatformGains`)
    dt : the loop period, s

    :meth:`step` with the readings ``v`` (n, the geophones as they read: neither extended
    nor high-passed, so that an offset shows whole; every geophone's own resonance is the same
    filter on each reading, which ``I - J J^+`` passes through) returns the strut to drop (its index) on the tick the
    test decides, else -1. After one drop the test stops: with n - 1 = 7 sensors one
    redundant reading is left, which can tell that a second sensor fails but not which.
    Real-time safe (products into preallocated arrays; the decision, once, reads its ring
    buffers with numpy's reductions).
    """

    #: a candidate's reading counts as stopped when it moved less than this share of what the
    #: other sensors' prediction of it moved since the onset
    FLAT_SHARE = 0.1
    #: the candidates: struts whose normalised residual is at least this share of the largest
    GROUP_SHARE = 0.7
    #: the ring buffers' span beyond time_s, s (the onset's before-window and some margin)
    SPAN_S = 0.3

    def __init__(self, J: np.ndarray, *, threshold_m_s: float, time_s: float, lowpass_hz: float, dt: float) -> None:
        J = np.asarray(J, float)
        n = J.shape[0]
        self.n, self.dt = n, dt
        Jp = np.linalg.pinv(J)
        H = J @ Jp
        self.R = np.ascontiguousarray(np.eye(n) - H)                         # I - J J^+
        d = np.clip(1.0 - np.diag(H), 0.0, None)
        self.live = d > 1e-9                                                  # a row J needs has no residual
        self.inv_sd = np.where(self.live, 1.0 / np.sqrt(np.where(self.live, d, 1.0)), 0.0)
        self.loo = np.where(self.live, 1.0 / np.where(self.live, d, 1.0), 0.0)   # 1 / (1 - h_ii)
        self.configure(threshold_m_s, time_s, lowpass_hz)
        self.r, self.rn, self.ms = np.zeros(n), np.zeros(n), np.zeros(n)
        self.pred = np.zeros(n)                     # each sensor's reading as the other n-1 predict it
        self.L = int(math.ceil((time_s + self.SPAN_S) / dt)) + 2
        self.buf_v, self.buf_p = np.zeros((n, self.L)), np.zeros((n, self.L))
        self.k = 0                                   # ticks stepped (the ring's write index is k % L)
        self.onset = -1                              # the tick the residual rose above half the threshold
        self.above_s = 0.0
        self.stopped = not bool(np.any(self.live))
        self.rms_m_s = 0.0                           # the largest normalised residual RMS, this tick
        self.decision: dict | None = None            # what the test found (the drop's record)

    def configure(self, threshold_m_s: float, time_s: float, lowpass_hz: float) -> None:
        """New settings, the state kept (retune). Real-time safe."""
        self.threshold_m_s, self.time_s = float(threshold_m_s), float(time_s)
        self.lp = Lowpass(lowpass_hz, self.dt)

    def reset(self, v: np.ndarray) -> None:
        """At rest on the first reading. Not real-time."""
        self.ms[:] = 0.0
        self.onset, self.above_s, self.k = -1, 0.0, 0
        self.buf_v[:] = np.asarray(v, float)[:, None]
        self.buf_p[:] = self.buf_v

    def step(self, v: np.ndarray, dt: float) -> int:
        """One tick's test (module docstring); the strut to drop or -1. Real-time safe."""
        if self.stopped:
            return -1
        r, rn, ms = self.r, self.rn, self.ms
        np.dot(self.R, v, out=r)
        np.multiply(r, self.loo, out=self.pred)
        np.subtract(v, self.pred, out=self.pred)                   # the leave-one-out prediction
        j = self.k % self.L
        bv, bp, pred = self.buf_v, self.buf_p, self.pred
        for i in range(self.n):                                    # element-wise: no view per tick
            bv[i, j] = v.item(i)
            bp[i, j] = pred.item(i)
        self.k += 1
        np.multiply(r, self.inv_sd, out=rn)
        np.multiply(rn, rn, out=rn)
        lp = self.lp
        b = lp.b if dt == lp.dt else 1.0 - math.exp(-lp.w * dt)
        rn -= ms
        rn *= b
        ms += rn                                                   # ms: the low-passed square
        worst = 0.0
        for i in range(self.n):                                    # the largest, without numpy's reduction's
            x = ms.item(i)                                         # ~1 kB of temporaries a tick
            if x > worst:
                worst = x
        rms = math.sqrt(worst) if worst > 0.0 else 0.0
        self.rms_m_s = rms
        thr = self.threshold_m_s
        if rms < 0.5 * thr:
            self.onset, self.above_s = -1, 0.0
            return -1
        if self.onset < 0:
            self.onset = self.k - 1
        if rms < thr:
            self.above_s = 0.0
            return -1
        self.above_s += dt
        if self.above_s < self.time_s:
            return -1
        return self._decide(rms)

    def _decide(self, rms: float) -> int:
        """The strut at fault among the residual's candidates (module docstring); stops the
        test. Runs once."""
        self.stopped = True
        ms = self.ms
        cand = [i for i in range(self.n) if self.live[i] and ms[i] >= self.GROUP_SHARE ** 2 * ms.max()]
        L, now = self.L, self.k
        since = max(1, min(now - self.onset, L - 2))
        before = max(1, min(int(round(0.05 / self.dt)), L - since - 1))
        idx_after = [(now - 1 - m) % L for m in range(since)]
        idx_before = [(now - 1 - since - m) % L for m in range(before)]
        best, how, score = cand[0], "", -math.inf
        flat = []
        for i in cand:
            va, pa = self.buf_v[i, idx_after], self.buf_p[i, idx_after]
            if float(np.ptp(va)) <= self.FLAT_SHARE * float(np.ptp(pa)):
                flat.append(i)
        if len(flat) == 1:
            best, how = flat[0], "its reading stopped (stuck) while the other sensors' prediction of it moved"
        else:
            # the reading jumped, its prediction did not: the largest change from one tick to the
            # next (a payload's velocity cannot jump; its motion moves both alike, and at 1 Hz
            # moves them as much as the offset over the window, which a step of means took for one)
            ticks = idx_before[::-1] + idx_after[::-1]
            for i in cand:
                jump_v = float(np.abs(np.diff(self.buf_v[i, ticks])).max())
                jump_p = float(np.abs(np.diff(self.buf_p[i, ticks])).max())
                if jump_v - jump_p > score:
                    best, score = i, jump_v - jump_p
            how = "its reading stepped away from what the other sensors predict for it"
        self.decision = {"strut": best, "residual_m_s": rms, "candidates": cand, "how": how,
                         "onset_s": self.onset * self.dt}
        return best


@dataclass(frozen=True)
class _Strut:
    """One strut of the loop: its chambers (controller indices), geometry, work points, limits."""

    lower: StrutChamber
    upper: StrutChamber


class PlatformIsolation:
    """The outer loop of a platform: the platform's sample in, one setpoint per chamber out.

    Parameters
    ----------
    struts : per strut its (lower, upper) :class:`StrutChamber` (controller indices, the
        platform's work points as p0)
    J : (n, 6) the small-motion Jacobian about the platform's point
    M : (6, 6) the payload's mass matrix about the same point
    shapes, omega : the suspension modes (mass-normalised shapes, columns; rad/s)
    gains : PlatformGains
    n_poly : the polytropic coefficient (Eq. 1)
    dt : the loop period, s
    n_chambers : the controller's chambers
    names : the struts' names (for the records)
    held_modes : per strut, the suspension modes (shapes, omega) the platform has with that
        strut held for a fault that drains it (:func:`held_modes`; None: the modes above)

    The outputs (preallocated, read by the controller, the recorder and the status):
    ``setpoint_pa``, ``ff_v`` (per chamber), ``strut_force_n`` (per strut, N, the force each
    strut is asked for), ``sensor_dropped`` (per strut: its geophone out of the estimate),
    ``velocity_estimate`` (6: X' at the point, m/s and rad/s; NaN in decentralized mode),
    ``force_n`` (the strut forces' Euclidean norm), ``force_demand_n`` (the same before the
    limits), ``saturated_ticks``, ``state`` ('active', 'off', 'dropped'). A dropped sensor is
    told by ``sensor_drops`` (counts up) with ``sensor_drop_cause[i]`` (one line) and
    ``sensor_drop_t_s[i]`` (the loop's time of the drop): the loop's events read them.
    """

    def __init__(self, struts: Sequence[tuple[StrutChamber, StrutChamber]], J: np.ndarray, M: np.ndarray,
                 shapes: np.ndarray, omega: np.ndarray, gains: PlatformGains, *, n_poly: float, dt: float,
                 n_chambers: int, names: Sequence[str] | None = None, held_modes: Sequence | None = None) -> None:
        self.struts = [_Strut(lo, up) for lo, up in struts]
        n = len(self.struts)
        self.n, self.names = n, list(names) if names is not None else [f"s{i + 1}" for i in range(n)]
        self.gains, self.n_poly, self.dt = gains, n_poly, dt
        self.mode = gains.mode
        J = np.asarray(J, float)
        self.J = J
        self.setpoint_pa = [math.nan] * n_chambers
        self.ff_v = [0.0] * n_chambers
        self.strut_force_n = [0.0] * n
        self.sensor_dropped = [False] * n
        self.sensor_drop_cause: list = [None] * n
        self.sensor_drop_t_s = [math.nan] * n
        self.sensor_drops = 0
        #: the strut whose geophone the residual test found at fault but could not drop (the
        #: other rows without it not of rank 6): -1 if none; the loop holds it (the safety
        #: block's strut fault, kind ``geophone_residual``) with :attr:`sensor_fault_cause`
        self.sensor_fault_strut = -1
        self.sensor_fault_cause: str | None = None
        self.sensor_fault_t_s = math.nan
        #: per strut: taken out, its valves held (:meth:`hold_strut`)
        self.held = [False] * n
        #: the one line saying why active isolation ended (fewer than rank 6 left), and when
        self.active_ended: str | None = None
        self.active_ended_t_s = math.nan
        self.velocity_estimate = [math.nan] * 6
        self.force_n = self.force_demand_n = 0.0
        self.drop_cause: str | None = None
        self._t = 0.0
        self.views = [StrutView() for _ in range(n)]
        if self.mode == "decentralized":
            self.loops = []
            for (lo, up), view in zip(struts, self.views):
                loop = StrutIsolation(lo, up, gains, n=n_poly, dt=dt, n_chambers=n_chambers)
                loop.setpoint_pa, loop.ff_v = self.setpoint_pa, self.ff_v      # one set of outputs
                self.loops.append(loop)
            self.state = self.loops[0].state if self.loops else "off"
            self.residual = None
            return
        self.loops = []
        rank = np.linalg.matrix_rank(J)
        if rank < 6:
            raise ValueError(f"modal isolation needs the struts' geometry of rank 6, got rank {rank}")
        # Eq. M1-M2: X' = J^+ v, W = (B zeta) X', tau = (J^T)^+ W
        self._Jp_all = np.linalg.pinv(J)
        self._Jp = self._Jp_all.copy()                            # the estimate's, in force
        self._loo = []                                            # J^+ without row i (column i zero)
        for i in range(n):
            Ji = J.copy()
            Ji[i] = 0.0
            self._loo.append(np.linalg.pinv(Ji) if np.linalg.matrix_rank(Ji) == 6 else None)
        self._JTp = np.linalg.pinv(J.T)                           # (n, 6): the minimum-norm forces
        self._M = np.asarray(M, float)
        self._B = np.ascontiguousarray(modal_damping_gain(M, shapes, np.asarray(omega, float)))
        #: per strut, the modes (shapes, omega) its hold for a fault that drains it leaves (None: the same)
        self._held_modes = list(held_modes) if held_modes is not None else [None] * n
        self._Z = np.ascontiguousarray(np.einsum("ik,kjm->ijm", self._JTp, self._B))   # (n, 6, 6): tau per zeta
        self._G = np.zeros((n, 6))                                # tau = G X', G = (J^T)^+ B zeta
        _, sv, vt = np.linalg.svd(J.T)
        self._N = [row[:] for row in vt[6:].T.tolist()] if n > 6 else [[] for _ in range(n)]   # null(J^T), rows
        self._m = n - 6
        zeta = gains.mode_damping if gains.active else (0.0,) * 6
        self._zeta = np.array(zeta, float)
        self._zeta_from = self._zeta_to = tuple(self._zeta)
        np.dot(self._Z, self._zeta, out=self._G)
        self._fb = (gains.relative_damping_n_s_per_m, gains.position_n_per_m) if gains.active else (0.0, 0.0)
        self._fb_from = self._fb_to = self._fb
        self._ramp_s = self._ramp_t = 0.0
        self._off_after_ramp = False
        self._restart = False
        self.state = "active" if gains.active else "off"
        self._frozen = [0.0] * n
        self._since_drop_s = 0.0
        # the velocity path per strut (StrutIsolation's): extension, then the high-pass
        self._hp = [Highpass(gains.highpass_hz, dt) for _ in range(n)]
        self._ext = [GeophoneExtension(gains.geophone_hz, gains.geophone_damping, gains.geophone_extend_to_hz, dt)
                     if gains.geophone_hz and gains.geophone_extend_to_hz else None for _ in range(n)]
        self._ffl = [(Lowpass(gains.feedforward_lowpass_hz, dt), Lowpass(gains.feedforward_lowpass_hz, dt))
                     for _ in range(n)]
        self._v = np.zeros(n)                                     # the readings through the extension
        self._raw = np.zeros(n)                                   # as they come, for the residual test
        self._vf = np.zeros(n)                                    # and high-passed
        self._xd = np.zeros(6)
        self._tau = np.zeros(n)
        self._s_prev = [math.nan] * n
        # per strut, preallocated float lists the tick writes element by element (no tuples)
        self._dp_l, self._dp_u = [0.0] * n, [0.0] * n             # last tick's pressure steps, Pa
        self._F = [0.0] * n
        self._tl = [0.0] * n                                      # tau = G X' as floats
        self._lim_lo, self._lim_hi = [0.0] * n, [0.0] * n         # each strut's force range, N
        self._base_l, self._base_u = [0.0] * n, [0.0] * n         # each strut's air spring (Eq. 2), Pa abs
        self._consts = [self._strut_consts(st.lower, st.upper, gains) for st in self.struts]
        self.saturated_ticks_own = 0
        self.balanced_ticks = 0                                   # ticks the null space moved forces
        self.residual = (ResidualTest(J, threshold_m_s=gains.residual_threshold_m_s, time_s=gains.residual_time_s,
                                      lowpass_hz=gains.residual_lowpass_hz, dt=dt) if n > 6 else None)

    @staticmethod
    def _strut_consts(lo: StrutChamber, up: StrutChamber, gains: IsolationGains) -> tuple:
        """One strut's tick constants as plain floats; no feed-forward for a chamber whose
        model has no single time constant (a state-space model's T is NaN)."""
        gl, gu = lo.geometry, up.geometry
        ff = gains.force_feedforward and lo.T_s == lo.T_s and up.T_s == up.T_s
        return (lo.index, up.index, lo.p0_pa, gl.side * gl.area_m2 / gl.volume_m3, up.p0_pa,
                gu.side * gu.area_m2 / gu.volume_m3, gl.area_m2, gu.area_m2, lo.lo_pa, lo.hi_pa, up.lo_pa, up.hi_pa,
                lo.T_s / lo.K_pa_per_v if ff else 0.0, up.T_s / up.K_pa_per_v if ff else 0.0)

    # ------------------------------------------------------------------ the face of StrutIsolation
    @property
    def saturated_ticks(self) -> int:
        """Ticks on which a strut's force was limited (struts summed)."""
        if self.loops:
            return sum(loop.saturated_ticks for loop in self.loops)
        return self.saturated_ticks_own

    @property
    def ramping(self) -> bool:
        """A retune's ramp is under way."""
        if self.loops:
            return any(loop.ramping for loop in self.loops)
        return self._ramp_t < self._ramp_s

    def _fill_views(self, sample) -> None:
        st, gv = sample.strut_stroke_m, sample.strut_velocity_m_s
        for i, view in enumerate(self.views):
            view.stroke_m = st[i]
            view.payload_velocity_m_s = gv[i]

    def start(self, sample) -> None:
        """Initialise at rest on the first sample (every filter at rest on its first reading,
        the setpoints at the passive platform's pressures there). Not real-time."""
        self._t = 0.0
        self._fill_views(sample)
        if self.loops:
            for loop, view in zip(self.loops, self.views):
                loop.start(view)
            self.state = self.loops[0].state
            self.strut_force_n[:] = [0.0] * self.n
            return
        self._at_rest(sample)
        for i, st in enumerate(self.struts):
            s = sample.strut_stroke_m[i]
            s = s if s == s else 0.0
            lo, up = st.lower, st.upper
            base_l, base_u = (sealed_pressure(s, c.p0_pa, c.geometry, self.n_poly) for c in (lo, up))
            k = self._consts[i]
            p_l, p_u, _ = _split(0.0, k[6], k[7], k[8], k[9], k[10], k[11], base_l, base_u)
            self.setpoint_pa[lo.index], self.setpoint_pa[up.index] = p_l, p_u
            self._s_prev[i] = s
            self._dp_l[i], self._dp_u[i] = p_l - base_l, p_u - base_u
            self._ffl[i][0].reset()
            self._ffl[i][1].reset()
        if self.residual is not None:
            self._raw[:] = [x if x == x else 0.0 for x in sample.strut_velocity_m_s]
            self.residual.reset(self._raw)

    def _at_rest(self, sample) -> None:
        """The velocity path's filters at rest on this sample's readings. Not real-time."""
        for i in range(self.n):
            raw = sample.strut_velocity_m_s[i]
            raw = raw if raw == raw else 0.0
            ext = self._ext[i]
            if ext is not None:
                ext.reset(raw)
                raw = ext.dc * raw
            self._hp[i].reset(raw)
            self._v[i] = raw
            self._vf[i] = 0.0

    def drop(self, cause: str) -> None:
        """The outer loop drops out (a payload sensor's failure the safety block saw, too many
        missed ticks): every strut's force frozen and ramped to zero over ``dropout_ramp_s``;
        the chambers go back to the passive platform's pressures. Not real-time (once)."""
        if self.state != "active":
            return
        if self.loops:
            for loop in self.loops:
                loop.drop(cause)
        else:
            self._frozen[:] = self._F
            self._since_drop_s = 0.0
        self.state, self.drop_cause = "dropped", cause

    def hold_strut(self, i: int, cause: str, kind: str | None = None) -> str | None:
        """Strut i taken out (its fault, ``platform.on_strut_fault: hold``; its valves held by
        the controller): no force asked of it from now on. Decentralized: the other struts'
        loops go on. Modal: ``J`` without row i (the estimate ``X' = J_r^+ v`` and the forces
        ``(J_r^T)^+ W`` from the rows left, a geophone the residual dropped before kept out
        too) and the skyhook rebuilt on the modes the held strut leaves (:func:`held_modes` by
        the fault's ``kind``: the whole platform's for its own sensor, the platform without
        the strut's for a valve stuck or a stroke at its stop; Eq. M1 in those modes'
        coordinates adds ``2 zeta_j w_j`` to mode j alone), the null space of ``J_r^T`` over
        the struts left (8 - 1 - 6 = 1 dimension on the octo-strut) for the balancing; the
        residual test stops (with seven rows one redundant reading is left: it could tell that
        a second sensor fails, not which).
        With fewer than rank 6 left (the hexapod's five) the active loop cannot go on: it
        ends (:meth:`drop`: every strut's loop ramps to its passive pressures) and the one
        line saying so is returned (and kept in :attr:`active_ended`; ``cause`` heads the
        drop's cause); else None. Not real-time safe (once: pseudo-inverses)."""
        if self.held[i]:
            return None
        self.held[i] = True
        self.strut_force_n[i] = 0.0
        left = [k for k in range(self.n) if not self.held[k]]
        rank = int(np.linalg.matrix_rank(self.J[left])) if left else 0
        if rank < 6:
            self.active_ended = f"active isolation ended: {len(left)} struts left, rank {rank} < 6"
            self.active_ended_t_s = self._t
            if not self.loops:
                self._F[i] = 0.0
            if self.state == "active":
                self.drop(f"{cause}: {self.active_ended}")
            return self.active_ended
        if self.loops:
            return None
        Jr = self.J.copy()
        Jr[i] = 0.0
        hm = self._held_modes[i] if _drains(kind) else None
        if hm is not None:
            self._B = np.ascontiguousarray(modal_damping_gain(self._M, hm[0], np.asarray(hm[1], float)))
        self._JTp = np.linalg.pinv(Jr.T)
        self._Z = np.ascontiguousarray(np.einsum("ik,kjm->ijm", self._JTp, self._B))
        np.dot(self._Z, self._zeta, out=self._G)
        Je = Jr.copy()
        Je[[k for k in range(self.n) if self.sensor_dropped[k]]] = 0.0
        self._Jp[...] = np.linalg.pinv(Je if np.linalg.matrix_rank(Je) == 6 else Jr)
        _, _, vt = np.linalg.svd(self.J[left].T)
        null = np.zeros((self.n, len(left) - 6))
        null[left] = vt[6:].T
        self._N = [row[:] for row in null.tolist()]
        self._m = len(left) - 6
        if self.residual is not None:
            self.residual.stopped = True
        return None

    def drop_sensor(self, i: int, cause: str) -> bool:
        """Strut i's geophone out of the modal estimate: ``J^+`` from the other rows (False when
        they do not hold rank 6, or in decentralized mode). Real-time safe (a precomputed
        matrix copied in place; the cause formatted once)."""
        if self.loops or self.sensor_dropped[i] or self._loo[i] is None or any(self.held):
            return False
        self._Jp[...] = self._loo[i]
        self.sensor_dropped[i] = True
        self.sensor_drop_cause[i] = cause
        self.sensor_drop_t_s[i] = self._t
        self.sensor_drops += 1
        if self.residual is not None:
            self.residual.stopped = True
        return True

    def retune(self, gains: PlatformGains, ramp_s: float) -> None:
        """New gains from the next update on (the loop thread, between ticks): in
        decentralized mode each strut's loop's :meth:`StrutIsolation.retune`; in modal mode
        the modes' damping ratios and the relative/position terms ramp linearly from those in
        force over ``ramp_s``, ``active`` False ramps them to 0 and then holds the passive
        platform, True from off starts the filters at rest on the next sample. Real-time
        safe (a few assignments)."""
        if self.loops:
            for loop in self.loops:
                loop.retune(gains, ramp_s)
            self.gains = gains
            self.state = "active" if gains.active else self.loops[0].state
            return
        zeta = tuple(float(z) for z in gains.mode_damping) if gains.active else (0.0,) * 6
        fb = (gains.relative_damping_n_s_per_m, gains.position_n_per_m) if gains.active else (0.0, 0.0)
        if gains.active and self.state == "off":
            self._zeta[:] = 0.0
            self._fb = (0.0, 0.0)
            self._restart = True
        self._off_after_ramp = not gains.active and self.state == "active"
        self._zeta_from, self._zeta_to = tuple(self._zeta.tolist()), zeta
        self._fb_from, self._fb_to = self._fb, fb
        self._ramp_s, self._ramp_t = max(float(ramp_s), 0.0), 0.0
        if self._ramp_s == 0.0:
            self._ramp_to(1.0)
        for hp in self._hp:
            hp.set_corner(gains.highpass_hz)
        if self.residual is not None:
            self.residual.configure(gains.residual_threshold_m_s, gains.residual_time_s, gains.residual_lowpass_hz)
        self._consts = [self._strut_consts(st.lower, st.upper, gains) for st in self.struts]
        self.gains = gains

    def _ramp_to(self, w: float) -> None:
        """The ramp's gains at share ``w`` (1: its end). Real-time safe."""
        a, b = self._zeta_from, self._zeta_to
        z = self._zeta
        for j in range(6):
            z[j] = a[j] + w * (b[j] - a[j])
        np.dot(self._Z, z, out=self._G)
        fa, fb = self._fb_from, self._fb_to
        self._fb = (fa[0] + w * (fb[0] - fa[0]), fa[1] + w * (fb[1] - fa[1]))
        if w >= 1.0:
            self._ramp_s = self._ramp_t = 0.0
            if self._off_after_ramp:
                self.state, self._off_after_ramp = "off", False

    @property
    def mode_damping_in_force(self) -> tuple:
        """The modes' added damping ratios in force (a ramp's present values)."""
        return tuple(self._zeta.tolist()) if not self.loops else ()

    # ------------------------------------------------------------------ the tick
    def update(self, sample, dt: float) -> None:
        """This tick's setpoints and feed-forward, ``dt`` seconds after the tick before.
        Real-time safe."""
        if not dt > 0.0:
            dt = self.dt
        self._t += dt
        self._fill_views(sample)
        if self.loops:
            f2 = 0.0
            d2 = 0.0
            live = False
            for i, (loop, view) in enumerate(zip(self.loops, self.views)):
                if self.held[i]:                               # taken out: its valves held
                    self.strut_force_n[i] = 0.0
                    continue
                loop.update(view, dt)
                f = loop.force_n
                self.strut_force_n[i] = f
                f2 += f * f
                d2 += loop.force_demand_n * loop.force_demand_n
                st = loop.state
                if st == "dropped" and self.state == "active" and not self.sensor_dropped[i]:
                    self.sensor_dropped[i] = True              # its own geophone failed: that strut passive
                    self.sensor_drop_cause[i] = f"strut {self.names[i]}: {loop.drop_cause}"
                    self.sensor_drop_t_s[i] = self._t
                    self.sensor_drops += 1
                live = live or st == "active"
            self.force_n, self.force_demand_n = math.sqrt(f2), math.sqrt(d2)
            if self.state != "dropped" and not live:        # off after a retune, or every strut's dropped
                if all(self.sensor_dropped):
                    self.state, self.drop_cause = "dropped", "every strut's geophone failed"
                else:
                    self.state = "off"
            elif self.state == "off" and live:             # on again (rtctl set isolation.active=true)
                self.state = "active"
            return
        self._modal(sample, dt)

    def _modal(self, sample, dt: float) -> None:
        n = self.n
        if self._ramp_s:
            self._ramp_t += dt
            self._ramp_to(min(self._ramp_t / self._ramp_s, 1.0))
        if self._restart:
            self._restart = False
            self.state = "active"
            self._at_rest(sample)
        gv, strokes = sample.strut_velocity_m_s, sample.strut_stroke_m
        v, vf = self._v, self._vf
        dropped = self.sensor_dropped
        for i in range(n):                                           # the velocity path, per strut
            x = gv[i]
            if x != x:                                               # a geophone lost: out of the estimate
                if not dropped[i] and not self.held[i]:
                    self.drop_sensor(i, f"geophone of strut {self.names[i]} reads NaN")
                v[i] = vf[i] = 0.0
                continue
            ext = self._ext[i]
            if ext is not None:
                x = ext.step(x, dt)
            v[i] = x
            vf[i] = self._hp[i].step(x, dt) if not dropped[i] else 0.0
        res = self.residual
        if res is not None and not res.stopped:
            raw = self._raw
            for i in range(n):                                       # the readings as they come (module docstring)
                x = gv[i]
                raw[i] = x if x == x else 0.0
            k = res.step(raw, dt)
            if k >= 0:
                d = res.decision
                cause = (f"geophone of strut {self.names[k]} failed the residual test: normalised "
                         f"residual {d['residual_m_s']:.4f} m/s over {res.threshold_m_s:g} m/s for "
                         f"{res.time_s:g} s; {d['how']}")
                if not self.drop_sensor(k, cause):              # no estimate without its row: hold it
                    self.sensor_fault_cause = (f"{cause}; its row is needed (the other struts' rows are not of "
                                               f"rank 6 without it): the strut is taken out")
                    self.sensor_fault_t_s = self._t
                    self.sensor_fault_strut = k
                vf[k] = 0.0
        state = self.state
        xd = self._xd
        np.dot(self._Jp, vf, out=xd)                                 # X' = J^+ v (Eq. M1)
        ve = self.velocity_estimate
        for j in range(6):                                           # element-wise: no list per tick
            ve[j] = xd.item(j)
        tau = self._tau
        F = self._F
        c_rel, k_pos = self._fb
        if state == "active":
            np.dot(self._G, xd, out=tau)                             # tau = (J^T)^+ W (Eq. M2)
            tl = self._tl
            for i in range(n):
                tl[i] = tau.item(i)
        elif state == "dropped":                                      # the frozen forces ramped out
            left = 1.0 - self._since_drop_s / self.gains.dropout_ramp_s
            left = left if left > 0.0 else 0.0
            tl = self._frozen
            self._since_drop_s += dt
            c_rel = k_pos = 0.0
        else:
            tl = None                                                # off: the passive platform
            left = 0.0
        n_poly = self.n_poly
        lim_lo, lim_hi = self._lim_lo, self._lim_hi
        bases_l, bases_u = self._base_l, self._base_u
        outside = False
        d2 = 0.0
        for i in range(n):
            (i_l, i_u, p0_l, e_l, p0_u, e_u, a_l, a_u, lo_l, hi_l, lo_u, hi_u, tk_l, tk_u) = self._consts[i]
            s = strokes[i]
            s_prev = self._s_prev[i]
            if s != s:
                s = s_prev if s_prev == s_prev else 0.0
            base_l = p0_l * (1.0 + e_l * s) ** -n_poly                 # Eq. 2 at the measured stroke
            base_u = p0_u * (1.0 + e_u * s) ** -n_poly
            bases_l[i] = base_l
            bases_u[i] = base_u
            ds = (s - s_prev) / dt if s_prev == s_prev else 0.0
            self._s_prev[i] = s
            if self.held[i]:                                           # taken out: no force asked of it
                F[i] = 0.0
                lim_lo[i], lim_hi[i] = -math.inf, math.inf
                continue
            if state == "active":
                f = tl[i] - c_rel * ds - k_pos * s
            else:
                f = 0.0 if tl is None else tl[i] * left
            F[i] = f
            d2 += f * f
            bl = lo_l if base_l < lo_l else hi_l if base_l > hi_l else base_l   # force_range about the spring
            bu = lo_u if base_u < lo_u else hi_u if base_u > hi_u else base_u
            shift = a_l * (bl - base_l) - a_u * (bu - base_u)
            f_max = a_l * (hi_l - bl) + a_u * (bu - lo_u) + shift
            f_min = a_l * (lo_l - bl) + a_u * (bu - hi_u) + shift
            lim_lo[i] = f_min
            lim_hi[i] = f_max
            if f < f_min or f > f_max:
                outside = True
        demand = math.sqrt(d2)
        if outside and self._m > 0:
            self._balance(F, lim_lo, lim_hi)                         # Eq. M3
            self.balanced_ticks += 1
        f2 = 0.0
        sp, ff = self.setpoint_pa, self.ff_v
        for i in range(n):
            (i_l, i_u, p0_l, e_l, p0_u, e_u, a_l, a_u, lo_l, hi_l, lo_u, hi_u, tk_l, tk_u) = self._consts[i]
            base_l, base_u = bases_l[i], bases_u[i]
            f = F[i]
            p_l, p_u, given, limited = split_tick(f, a_l, a_u, lo_l, hi_l, lo_u, hi_u, base_l, base_u)
            if limited:
                self.saturated_ticks_own += 1
            self.strut_force_n[i] = given
            f2 += given * given
            sp[i_l] = p_l
            sp[i_u] = p_u
            dp_l, dp_u = p_l - base_l, p_u - base_u
            if tk_l or tk_u:                                           # force_feedforward, low-passed
                pl, pu = self._dp_l[i], self._dp_u[i]
                lp_l, lp_u = self._ffl[i]
                ff[i_l] = lp_l.step(tk_l * (dp_l - pl) / dt, dt)
                ff[i_u] = lp_u.step(tk_u * (dp_u - pu) / dt, dt)
            self._dp_l[i] = dp_l
            self._dp_u[i] = dp_u
        self.force_n, self.force_demand_n = math.sqrt(f2), demand

    def _balance(self, F: list, lim_lo: list, lim_hi: list) -> None:
        """Eq. M3: ``F + N z`` with z the least squares that brings the struts outside their
        force range to its edge (three passes of the active set: a strut the shift pushes out
        joins); the wrench ``J^T F`` is unchanged. Real-time safe for a null space of one or
        two dimensions (closed form), numpy's lstsq beyond."""
        N, m, n = self._N, self._m, self.n
        z = [0.0] * m
        for _ in range(3):
            rows, rhs = [], []
            for i in range(n):
                g = F[i] + sum(N[i][j] * z[j] for j in range(m))
                lo, hi = lim_lo[i], lim_hi[i]
                if g < lo:
                    rows.append(N[i]), rhs.append(lo - F[i])
                elif g > hi:
                    rows.append(N[i]), rhs.append(hi - F[i])
            if not rows:
                break
            z = _least_squares(rows, rhs, m, z)
        for i in range(n):
            F[i] += sum(N[i][j] * z[j] for j in range(m))


def _least_squares(rows: list, rhs: list, m: int, z0: list) -> list:
    """min_z sum (rows_k . z - rhs_k)^2 for m = 1, 2 in closed form (the minimum-norm z when
    singular: z0 kept along the free direction); numpy beyond. Real-time safe for m <= 2."""
    if m == 1:
        a = sum(r[0] * r[0] for r in rows)
        return [sum(r[0] * b for r, b in zip(rows, rhs)) / a] if a > 0 else z0
    if m == 2:
        a = sum(r[0] * r[0] for r in rows)
        b = sum(r[0] * r[1] for r in rows)
        d = sum(r[1] * r[1] for r in rows)
        p = sum(r[0] * y for r, y in zip(rows, rhs))
        q = sum(r[1] * y for r, y in zip(rows, rhs))
        det = a * d - b * b
        if det > 1e-12 * (a * d + 1e-300):
            return [(d * p - b * q) / det, (a * q - b * p) / det]
        if a + d > 0:                                # one direction only: along it
            t = (p * rows[0][0] + q * rows[0][1]) / ((a + d) * (rows[0][0] ** 2 + rows[0][1] ** 2) or 1.0)
            return [t * rows[0][0], t * rows[0][1]]
        return z0
    sol, *_ = np.linalg.lstsq(np.array(rows), np.array(rhs), rcond=None)
    return sol.tolist()


def platform_outer_loop(exp, plans: dict, pf, modes=None) -> PlatformIsolation:
    """The platform's outer loop of a resolved experiment (``exp``: its ``isolation``, a
    :class:`PlatformGains`; its rig's chambers and gas; its ``setpoint_range_pa``), the
    chambers' plans (``plans``: {chamber: ChamberPlan}, the feed-forward's first-order model)
    and the platform (``pf``: :class:`rtctl.platform.model.Platform`: its J, M, modes and work
    points). ``modes``: the suspension modes the skyhook acts on (``frequency_hz``,
    mass-normalised ``shapes``), default ``pf.tangent_modes``: eig(K_t, M) of the tangent
    stiffness (J^T diag(k) J with the preload's and the weight's geometric terms), the modes
    the payload rings at (``pf.modes``, of J^T diag(k) J alone, put the octo-strut's lateral
    pair 9 % high); the prediction (rtctl.platform.predict) takes the same. The chambers in
    the controller's order (the rig's ``chambers:``). Not real-time."""
    cfg = exp.rig
    names = list(cfg.chambers)
    lo_pa, hi_pa = exp.setpoint_range_pa
    gains = exp.isolation
    if not isinstance(gains, PlatformGains):
        gains = PlatformGains(**{f.name: getattr(gains, f.name) for f in dataclasses.fields(IsolationGains)})
    struts = []
    ff_ok = True
    for i, (lower, upper) in enumerate(pf.chambers):
        pair = []
        for name, (geo, p0) in ((lower, (pf.geometry[i][0], pf.work_points_pa[i][0])),
                                (upper, (pf.geometry[i][1], pf.work_points_pa[i][1]))):
            model = plans[name].model
            ff_ok = ff_ok and model.T_s == model.T_s
            pair.append(StrutChamber(index=names.index(name), geometry=geo, p0_pa=float(p0), lo_pa=lo_pa, hi_pa=hi_pa,
                                     K_pa_per_v=model.K_pa_per_v, T_s=model.T_s))
        struts.append(tuple(pair))
    if not ff_ok:                                  # a state-space model has no single T
        gains = dataclasses.replace(gains, force_feedforward=False)
    modes = pf.tangent_modes if modes is None else modes
    vented = [held_modes(pf, i, "tracking") for i in range(len(pf.names))]
    return PlatformIsolation(struts, pf.J, pf.M, modes.shapes, 2.0 * math.pi * np.asarray(modes.frequency_hz),
                             gains, n_poly=cfg.gas.n, dt=1.0 / cfg.loop.rate_hz, n_chambers=len(names),
                             names=list(pf.names),
                             held_modes=[None if m is None else (m.shapes, 2.0 * math.pi * np.asarray(m.frequency_hz))
                                         for m in vented])

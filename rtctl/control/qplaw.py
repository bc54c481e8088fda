"""The constrained MPC law (``mpc.solver: qp``): Eq. 28 solved with the limits inside, by DAQP.

The paper's law (:class:`rtctl.control.gainlaw.GainLaw`) is the unconstrained optimum of
Eq. 28 (Eq. 30's gain), then rate-limited and clipped: cheap, and wrong exactly when a limit
binds, since the clipped first move is not the constrained optimum and nothing in it knows
the pressure limits. :class:`QpLaw` solves, every MPC step, over the Hu moves dU::

    minimise   (T - Theta dU)' Q (T - Theta dU) + dU' R dU          (Eq. 28)
    T        = Gamma(k) - Y0 - Y_f'                                   (Eq. 38's free response)
    subject to u_min <= u(k-1) + du(k) + ... + du(k+j) <= u_max      (j < Hu: the valve's range)
               |du(k+j)| <= du_max                                    (mpc.max_move_v)
               y_min - s <= Y0 + Y_f' + Theta dU <= y_max + s         (the steps of Hp the moves reach;
                                                                      soft: s >= 0)

with the same model, model-error correction (Eqs. 38-44), horizon (preview) and, in the
controller, velocity feed-forward as the gain law. With no limit active it is the gain law
exactly (the same optimum). The output limits are soft: a slack ``s`` whose cost is
``slack_weight`` times a tracking error of the same size at the horizon's heaviest weight
(``alpha**(Hp-1) q``), so the problem is always feasible (the input limits hold at du = 0,
since u(k-1) is within them).

DAQP (a dual active-set solver for small dense QPs, https://darnstrom.github.io/daqp/) is
set up once, before the loop: the Hessian ``Theta' Q Theta + R`` and the constraint matrix
never change, so its factorisation is reused and every step only updates the linear term
and the bounds; each solve starts from the previous step's active set (warm start), with an
iteration cap. A step that fails (or hits the cap) falls back to the gain law's clipped
command for that step; the fallbacks are counted (and the controller logs them).

Real-time: the step writes its data into arrays allocated once, and DAQP writes its solution
and multipliers into arrays allocated once too (rtctl.control.daqpcall); what is left is a
few Python floats. With one valve and one output (every chamber of the rigs) the bounds and
f are Python arithmetic on G's coefficients, with the horizon's held and single-step
shortcuts, and no numpy call: a tick comes to the step with cold caches, and there each
numpy call costs 15-65 us (docs/qp.md, "Cost"); otherwise one product G z, by np.matmul. No
call on the step's path releases the interpreter lock (np.matmul, not np.dot: see
GIL_ROWS), so no other thread of the daemon runs in the middle of a tick. Each law runs a
few steps on its own model when built and forgets them (:meth:`QpLaw._warm_up`), so that a
run's first steps cost what the later ones do.
The slack it reports is the one DAQP's multipliers give, s = rho |lambda| on the soft rows.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from operator import mul as _mul

import numpy as np

from rtctl.control.daqpcall import (RES_ITER, RES_SOFT_SLACK, RES_SOLVE_TIME, UPDATE_D, UPDATE_SENSE as _UPDATE_SENSE,
                                    UPDATE_V, NotAttached, attach)
from rtctl.control.gainlaw import GainLaw
from rtctl.control.mpc import MpcDesign, _vec

__all__ = ["QpSettings", "QpLaw", "DAQP_EXIT", "daqp_missing", "fallback_cause"]

#: DAQP's exit flags (daqp/include/constants.h): > 0 solved, < 0 failed.
DAQP_EXIT = {1: "optimal", 2: "soft_optimal", -1: "infeasible", -2: "cycling", -3: "unbounded",
             -4: "iteration_limit", -5: "nonconvex", -6: "initial_infeasible", -7: "time_limit",
             -8: "unsupported"}
#: the cause of a fallback that never reached DAQP: the reading was not a number
NOT_FINITE = 0


def fallback_cause(flag: int) -> str:
    """The name of a fallback's cause: DAQP's exit, or ``not_finite`` (flag 0)."""
    return "not_finite" if flag == NOT_FINITE else DAQP_EXIT.get(flag, f"exit_{flag}")
_INF = 1e30           # DAQP's infinity
_SOFT = 8             # DAQP's sense flag of a soft constraint
_NOW = time.perf_counter_ns
_UPDATE_VD = UPDATE_V | UPDATE_D      # a step changes f and the bounds
_matmul = np.matmul
#: The most rows one matmul of the step computes. np.dot hands a matrix-vector product to
#: BLAS with the interpreter lock released, whatever its size (numpy's cblas_matrixproduct),
#: which lets a status or notify thread take the lock in the middle of a tick. np.matmul, a
#: generalized ufunc, releases it only when its iteration, here the output's rows, exceeds
#: 500 (NPY_BEGIN_THREADS_THRESHOLDED in PyUFunc_GeneralizedFunctionInternal), and computes
#: the same product with the same BLAS kernel below that. tests/test_qp.py counts a second
#: thread's turns during the steps, so a numpy that changes this is seen.
GIL_ROWS = 500
#: steps each law runs on its own model when built, then forgets (QpLaw._warm_up)
WARM_UP_STEPS = 40
_max, _min = np.maximum.reduce, np.minimum.reduce    # without ndarray.max's Python wrapper


def daqp_missing() -> str | None:
    """None if the ``daqp`` package imports, else one line saying how to install it."""
    try:
        import daqp  # noqa: F401
    except ImportError as exc:
        return f"mpc.solver: qp needs the daqp package, which is not installed ({exc}): pip install daqp"
    return None


@dataclass(frozen=True)
class QpSettings:
    """What the QP adds to the gain law's settings (SI).

    y_min_pa, y_max_pa : the band the predicted pressures must keep (Pa, absolute; soft)
    slack_weight : the slack's cost over a tracking error of the same size at the
        horizon's heaviest weight (dimensionless, > 0)
    max_iterations : DAQP's iteration cap per step (>= 1)
    """

    y_min_pa: float
    y_max_pa: float
    slack_weight: float = 1.0e4
    max_iterations: int = 100


class QpLaw(GainLaw):
    """One loop's constrained MPC step (Eq. 28 with the limits), the :class:`GainLaw`'s face.

    Parameters as :class:`GainLaw`, plus ``qp`` (:class:`QpSettings`), and ``solve_timer`` /
    ``step_timer``: objects with ``add(us)`` that receive each step's solve time (DAQP's own
    clock) and the whole step's (wall, from the reading to the command), or None.

    After each :meth:`step`: ``last_exit`` (DAQP's exit flag; 0 for a fallback that did not
    reach DAQP), ``last_fallback`` (bool), ``last_slack_pa`` (the largest predicted excursion
    beyond the output band, Pa), ``last_active`` (whether any constraint is active); counts
    ``steps``, ``fallbacks``, ``constrained``; ``max_slack_pa``, ``max_iterations_used``;
    ``last_dU``, the moves solved (an array the next step overwrites; copy it to keep it).

    ``warm_up`` (default WARM_UP_STEPS): steps run on the law's own model when built, then
    forgotten (state, counts, timers and DAQP's active set as built); 0 for none.

    ``daqp_direct`` (default True): make DAQP's two per-step calls on the binding's
    workspace directly (:mod:`rtctl.control.daqpcall`: no allocation, the GIL kept);
    ``daqp_calls`` says what the law uses, ``"direct"`` or ``"binding"`` (the binding's
    ``Model.update`` / ``Model.solve``, when the layout check fails: ``daqp_calls_reason``).
    Both make the same C calls on the same workspace.
    """

    def __init__(self, design: MpcDesign, *, u0, y0, u_min, u_max, qp: QpSettings, H=1.0, du_max=None,
                 solve_timer=None, step_timer=None, fast_path=True, daqp_direct=True, warm_up=WARM_UP_STEPS):
        super().__init__(design, u0=u0, y0=y0, u_min=u_min, u_max=u_max, H=H, du_max=du_max,
                         fast_path=fast_path)
        import daqp   # here: the gain law never maps it

        self._fallback_step = self.step       # the gain law's step (its SISO fast path if it has one)
        self.step = self._step_qp
        d, nu, ny, Hp, Hu = design, self.nu, self.ny, design.Hp, design.Hu
        if not (qp.y_min_pa < qp.y_max_pa):
            raise ValueError(f"the output band must have y_min < y_max, got {qp.y_min_pa!r}, {qp.y_max_pa!r}")
        if not (qp.slack_weight > 0 and math.isfinite(qp.slack_weight)):
            raise ValueError(f"slack_weight must be a finite number > 0, got {qp.slack_weight!r}")
        self.qp, self.solve_timer, self.step_timer = qp, solve_timer, step_timer
        n, nx, Hpy = Hu * nu, self.nx, Hp * ny
        Theta, Q, R = (np.asarray(x, float) for x in (d.Theta, d.Q, d.R))
        self._Hq = Theta.T @ Q @ Theta + R                       # Eq. 28's Hessian (/2)
        E = Theta.T @ Q                                          # f = -E T
        model = daqp.Model()
        # A soft row's slack s (Pa) costs s^2 / (2 rho) in DAQP's objective, which is Eq. 28's
        # cost / 2; rho per row (Model.soft_weights, in the row's own units: measured, DAQP
        # normalises rows internally and rescales these weights with them). slack_weight x the
        # heaviest tracking weight: rho = 1 / (slack_weight q_max).
        self._rho_soft = 1.0 / (qp.slack_weight * float(np.max(np.diag(Q))))
        Lc = np.kron(np.tril(np.ones((Hu, Hu))), np.eye(nu))    # u(k+j) - u(k-1), j < Hu
        # The output rows the moves reach: with a dead time of d periods the first d steps'
        # rows of Theta are zero (nothing done now changes them), so they cannot be limited.
        kept = np.flatnonzero(np.any(Theta != 0.0, axis=1))
        self._rows = kept
        self._A_qp = A = np.vstack([Lc, Theta[kept]])       # the constraint rows (fixed)
        m = n + A.shape[0]                                      # DAQP: n simple bounds, then A's rows
        # Everything a step hands DAQP is linear in z = [x_m; u(k-1); y - y_m; 1; Gamma] (deviations
        # but Gamma, absolute), so one product G z fills it: buf = [bupper (m) | blower (m) | f (n)].
        #   free response, Eq. 38:  Y = Y0 + Psi x_m + Upsilon u(k-1) + 1 (x) H (y - y_m) = M z
        #   f = -Theta' Q (Gamma - Y) = E M z - E Gamma
        #   valve rows: u_min - u0 - u(k-1) <= Lc dU <= u_max - u0 - u(k-1)
        #   output rows (soft): y_min - Y <= Theta dU <= y_max - Y
        #   move bounds: |du| <= du_max (constants)
        Hv = np.array(_vec("H", H, ny))
        iu, ie, i1, ig = nx, nx + nu, nx + nu + ny, nx + nu + ny + 1
        nz = ig + Hpy
        M = np.zeros((Hpy, nz))
        M[:, :iu], M[:, iu:ie], M[:, ie:i1] = d.Psi, d.Upsilon, np.kron(np.ones((Hp, 1)), np.diag(Hv))
        M[:, i1] = np.tile(self.y0, Hp)
        # The band limits the best estimate of the pressures, y_m + (y - y_m): the whole model
        # error, whatever H (with H < 1 the tracking keeps only part of it; the band must not).
        Mb = M.copy()
        Mb[:, ie:i1] = np.kron(np.ones((Hp, 1)), np.eye(ny))
        G = np.zeros((2 * m + n, nz))
        dmax = np.tile([min(x, _INF) for x in self._dmax], Hu)
        G[:n, i1], G[m:m + n, i1] = dmax, -dmax                              # move bounds
        U = np.kron(np.ones((Hu, 1)), np.eye(nu))                            # u(k-1) on every valve row
        G[n:2 * n, iu:ie], G[n:2 * n, i1] = -U, np.tile(self._hi, Hu)
        G[m + n:m + 2 * n, iu:ie], G[m + n:m + 2 * n, i1] = -U, np.tile(self._lo, Hu)
        G[2 * n:m] = -Mb[kept]
        G[2 * n:m, i1] += qp.y_max_pa
        G[m + 2 * n:2 * m] = -Mb[kept]
        G[m + 2 * n:2 * m, i1] += qp.y_min_pa
        G[2 * m:] = E @ M
        G[2 * m:, ig:] = -E
        self._G = np.ascontiguousarray(G)
        self._z = np.zeros(nz)
        self._z[i1] = 1.0
        self._zmv = memoryview(self._z)
        self._iu, self._ie, self._ig = iu, ie, ig
        self._buf = np.zeros(2 * m + n)
        # buf = G z in blocks of at most GIL_ROWS rows, so that no product releases the lock
        self._products = tuple((self._G[a:a + GIL_ROWS], self._buf[a:a + GIL_ROWS])
                               for a in range(0, self._buf.size, GIL_ROWS))
        self._bu, self._bl, self._f = self._buf[:m], self._buf[m:2 * m], self._buf[2 * m:]
        self._bu_y, self._bl_y = self._bu[2 * n:], self._bl[2 * n:]
        self._sense = np.zeros(m, dtype=np.int32)
        self._sense[2 * n:] = _SOFT                                          # the output rows
        self._soft0 = 2 * n                                                  # the first output row in lam
        self._siso = nx == nu == 1
        self._a, self._b = float(self._A[0][0]), float(self._B[0][0])
        self._bmv = memoryview(self._buf)
        self._m_rows = m
        if fast_path and nx == nu == ny == 1:
            self._fill = self._fill_siso
            self._siso_rows(G, n, m, iu, ie, i1, ig)
        else:
            self._fill = self._fill_general
        self._fill_buf()                                                     # a valid problem for setup
        exitflag, _ = model.setup(self._Hq, self._f, A, self._bu, self._bl, self._sense)
        if exitflag < 0:
            raise ValueError(f"DAQP could not set up the QP of this design (exit {exitflag}: "
                             f"{DAQP_EXIT.get(exitflag, 'unknown')}): the weights q, alpha, rho are too far apart")
        rho = np.full(m, self._rho_soft)                         # (only the soft rows use theirs)
        model.soft_weights(rho_l=rho, rho_u=rho)
        self._model = model
        # DAQP's two C calls made on the binding's workspace, without its per-call wrapping
        # (rtctl.control.daqpcall); the binding's own calls if its layout is not the known one.
        # Checked by a solve of the problem as set up, so before the iteration cap.
        self._direct, self.daqp_calls, self.daqp_calls_reason = None, "binding", "not asked"
        if daqp_direct:
            try:
                direct = attach(model, f=self._f, bupper=self._bu, blower=self._bl, sense=self._sense,
                                simple_bounds=n, H=self._Hq, A=A)
                sl, sl_ref = direct.res.soft_slack, self._slack_from(direct.lam)
                if not math.isclose(sl, sl_ref, rel_tol=1e-6, abs_tol=1e-6):
                    raise NotAttached(f"DAQP's soft_slack {sl!r} is not rho |lambda| {sl_ref!r}")
                self._direct, self._xmv = direct, memoryview(direct.x)
                self._lammv = memoryview(direct.lam)
                self.daqp_calls, self.daqp_calls_reason = "direct", ""
            except NotAttached as exc:
                self.daqp_calls_reason = str(exc)
        model.settings = {"iter_limit": int(qp.max_iterations)}
        self._zero_counts()
        if warm_up:
            self._warm_up(int(warm_up))

    def _zero_counts(self):
        """The counts and the last step's figures as before any step. Not real-time safe."""
        self.steps = self.fallbacks = self.constrained = 0
        #: fallbacks by DAQP exit flag (NOT_FINITE for a reading that was not a number); the
        #: keys are the few flags of DAQP_EXIT, so it stops growing at once
        self.fallbacks_by_flag: dict[int, int] = {}
        self.max_slack_pa, self.max_iterations_used = 0.0, 0
        self.last_exit, self.last_fallback, self.last_slack_pa, self.last_active = 0, False, 0.0, False
        self.last_iterations, self.last_dU = 0, None

    def _warm_up(self, steps: int) -> None:
        """``steps`` steps in a closed loop on the law's own model, the setpoint swinging about
        the work point, then held there, then past the output band's top (DAQP solves free and
        constrained problems, the horizon takes each of its shortcuts), and then everything as
        built again: the state, the counts, the timers, DAQP's active set (the next solve starts
        cold, as after the layout check). What it leaves is what a run's first steps paid for:
        the interpreter's specialisation of the step's code, and the first calls into ctypes,
        numpy and DAQP (lazy binding, first touch of their pages). Not real-time safe."""
        saved = (self._xm, self._xn, list(self._xm), list(self._xn), list(self._up), list(self._u), list(self._e))
        timers, self.solve_timer, self.step_timer = (self.solve_timer, self.step_timer), None, None
        ny, y0, band = self.ny, self.y0, self.qp
        high = [band.y_max_pa + 0.5 * (band.y_max_pa - y0[o]) for o in range(ny)]
        hz = self.new_horizon()
        for k in range(steps):
            phase = 3 * k // steps                              # swinging, held, past the band
            r = high if phase == 2 else [y0[o] + (0.0 if phase else 0.05 * (k % 3) * (band.y_max_pa - y0[o]))
                                         for o in range(ny)]
            hz.push(r[0] if ny == 1 else r)
            xm, C = self._xm, self._C
            y = [y0[o] + sum(C[o][s] * xm[s] for s in range(self.nx)) for o in range(ny)]
            self.step(y[0] if ny == 1 else y, hz)
        self._xm, self._xn = saved[0], saved[1]
        for dst, src in zip((self._xm, self._xn, self._up, self._u, self._e), saved[2:]):
            dst[:] = src
        self.solve_timer, self.step_timer = timers
        self._forget_active_set()
        self._zero_counts()

    def _step_qp(self, y_measured_pa, horizon):
        """One constrained MPC step (Eq. 28 with the limits), or the gain law's on a failed
        solve. Same contract as :meth:`GainLaw.step`. Real-time safe: no array is allocated
        on the direct calls (DAQP writes into arrays allocated once); on the binding's calls,
        the binding allocates its result arrays and a dict."""
        t0 = _NOW()
        nu, ny, nx = self.nu, self.ny, self.nx
        xm, up, C, y0, e = self._xm, self._up, self._C, self.y0, self._e
        bad = False
        for o in range(ny):                                    # e = y - y_m (Eq. 43 sign erratum)
            acc = (y_measured_pa if ny == 1 else y_measured_pa[o]) - y0[o]
            Co = C[o]
            for s in range(nx):
                acc -= Co[s] * xm[s]
            e[o] = acc
            bad = bad or acc - acc != 0.0                      # NaN or inf
        if bad:                                                # a NaN reading: the gain law's step
            return self._fall_back(y_measured_pa, horizon, NOT_FINITE, t0)  # propagates it as ever
        self._fill(horizon)                                    # this step's bounds and f, in place
        direct = self._direct
        if direct is not None:                                 # DAQP reads them where they are
            flag = direct.update_and_solve(_UPDATE_VD)
            if direct.refused:                                 # the data refused, not re-formed
                return self._fall_back(y_measured_pa, horizon, flag, t0)
            rd = direct.res_d
            x, dU, lam, it, solve_s = self._xmv, direct.x, self._lammv, direct.res_i[RES_ITER], rd[RES_SOLVE_TIME]
        else:
            flag = self._model.update(f=self._f, bupper=self._bu, blower=self._bl)
            if flag < 0:
                return self._fall_back(y_measured_pa, horizon, flag, t0)
            dU, _, flag, info = self._model.solve()
            x, lam, it, solve_s = memoryview(dU), info["lam"], info["iterations"], info["solve_time"]
        if self.solve_timer is not None:
            self.solve_timer.add(solve_s * 1e6)
        self.last_iterations = it
        if it > self.max_iterations_used:
            self.max_iterations_used = it
        if flag < 0 or x[0] != x[0]:                           # (a solved QP of finite data is finite)
            self._forget_active_set()
            return self._fall_back(y_measured_pa, horizon, flag, t0)
        self.last_exit, self.last_fallback, self.last_dU = flag, False, dU
        active = any(lam)                                      # (not np.count_nonzero: no numpy call)
        self.last_active = active
        self.steps += 1
        sl = 0.0
        if active:                                             # the output band's slack (Pa)
            self.constrained += 1
            sl = rd[RES_SOFT_SLACK] if direct is not None else self._slack_from(lam)
        self.last_slack_pa = sl
        if sl > self.max_slack_pa:
            self.max_slack_pa = sl
        lo, hi, dmax, uabs, u0 = self._lo, self._hi, self._dmax, self._u, self.u0
        for j in range(nu):                                    # the hard limits exactly (DAQP's primal_tol)
            dj, dm = x[j], dmax[j]
            u = up[j] + (dm if dj > dm else -dm if dj < -dm else dj)
            u = hi[j] if u > hi[j] else lo[j] if u < lo[j] else u
            up[j] = u
            uabs[j] = u + u0[j]
        if self._siso:                                         # x_m(k+1) = A x_m + B u(k)
            xm[0] = self._a * xm[0] + self._b * up[0]
        else:
            self.advance(1)
        if self.step_timer is not None:
            self.step_timer.add((_NOW() - t0) * 1e-3)
        return uabs[0] if nu == 1 else uabs

    def _fill_general(self, horizon):
        """This step's bounds and f: buf = G z, z = [x_m; u(k-1); y - y_m; 1; Gamma(k)] written
        in place (Gamma: Eq. 37, no temporary). Real-time safe."""
        z, xm, up, e = self._zmv, self._xm, self._up, self._e     # z: a memoryview, floats in
        iu, ie, ig = self._iu, self._ie, self._ig
        for s in range(self.nx):
            z[s] = xm[s]
        for j in range(self.nu):
            z[iu + j] = up[j]
        for o in range(self.ny):
            z[ie + o] = e[o]
        v = horizon.values
        for i in range(len(v)):
            z[ig + i] = v[i]
        self._fill_buf()

    def _siso_rows(self, G, n, m, iu, ie, i1, ig):
        """G's rows as the floats :meth:`_fill_siso` needs (nx = nu = ny = 1): the valve rows'
        constants, the output rows' coefficients (the same in bupper and blower, the constants
        differ), f's rows with the cumulative sums of their Gamma part (the horizon's
        shortcuts). Not real-time safe."""
        t = lambda a: tuple(float(x) for x in a)
        assert np.array_equal(G[2 * n:m, :i1], G[m + 2 * n:2 * m, :i1])
        self._rows_valve = tuple((n + r, m + n + r, float(G[n + r, i1]), float(G[m + n + r, i1]))
                                 for r in range(n))
        assert np.all(G[2 * n:m, ie] == -1.0)
        self._rows_out = tuple((r, m + r, float(G[r, 0]), float(G[r, iu]), float(G[r, i1]), float(G[m + r, i1]))
                               for r in range(2 * n, m))
        rows = []
        for r in range(2 * m, 2 * m + n):
            g = G[r, ig:]
            head = np.concatenate([[0.0], np.cumsum(g)])                 # g[:c] summed
            tail = np.concatenate([np.cumsum(g[::-1])[::-1], [0.0]])     # g[c:] summed
            rows.append((r, float(G[r, 0]), float(G[r, iu]), float(G[r, ie]), float(G[r, i1]), t(g), t(head),
                         t(tail)))
        self._rows_f = tuple(rows)

    def _fill_siso(self, horizon):
        """:meth:`_fill_general` for nx = nu = ny = 1, in Python floats from G's coefficients
        (:meth:`_siso_rows`) and without numpy: every numpy call costs 15-65 us when a tick
        comes to it with cold caches (docs/qp.md, "Cost"). With a held or single-step horizon, f's
        Gamma part is O(1), as in GainLaw._step_siso. Real-time safe."""
        b, x, u, e = self._bmv, self._xm[0], self._up[0], self._e[0]
        for r_hi, r_lo, c_hi, c_lo in self._rows_valve:     # u_max - u0 - u(k-1), u_min - u0 - u(k-1)
            b[r_hi] = c_hi - u
            b[r_lo] = c_lo - u
        for r_hi, r_lo, cx, cu, c_hi, c_lo in self._rows_out:   # the band less the free response Y
            y = cx * x + cu * u - e                         # (G's coefficient of e is -1)
            b[r_hi] = c_hi + y
            b[r_lo] = c_lo + y
        v, nch = horizon.values, horizon.n_changes          # f = E M z - E Gamma
        if nch == 0:
            v0 = v[0]
            for r, cx, cu, ce, c1, g, head, tail in self._rows_f:
                b[r] = c1 + cx * x + cu * u + ce * e + head[-1] * v0
        elif nch == 1:
            c, v0, v1 = horizon.change_index, v[0], v[-1]
            for r, cx, cu, ce, c1, g, head, tail in self._rows_f:
                b[r] = c1 + cx * x + cu * u + ce * e + (head[c] * v0 + tail[c] * v1)
        else:
            for r, cx, cu, ce, c1, g, head, tail in self._rows_f:
                b[r] = c1 + cx * x + cu * u + ce * e + sum(map(_mul, g, v))

    def _fill_buf(self):
        """buf = G z (the bounds and f of this step's QP) from the z written in place, keeping
        the interpreter lock (see GIL_ROWS). Real-time safe."""
        zarr = self._z
        for Gb, bb in self._products:
            _matmul(Gb, zarr, out=bb)

    def reset(self, u_applied_volts, y_pa):
        """As :meth:`GainLaw.reset`, with u(k-1) brought inside the valve limits: the QP's
        valve rows hold at du = 0 only from inside (the gain law clips its first command the
        same way). Not real-time safe."""
        super().reset(u_applied_volts, y_pa)
        for j in range(self.nu):
            self._up[j] = min(max(self._up[j], self._lo[j]), self._hi[j])
            self._u[j] = self._up[j] + self.u0[j]

    def _slack_from(self, lam):
        """The largest predicted excursion beyond the output band (Pa), from the soft rows'
        multipliers: a soft row's quadratic cost s^2 / (2 rho) makes s = rho |lambda| (KKT).
        DAQP reports the same figure (``DAQPResult.soft_slack``, unscaled), which the direct
        calls read; the binding's ``solve`` does not return it. tests/test_qp.py checks both
        against the excursion rebuilt from the design."""
        ls = lam[self._soft0:]
        hi, lo = float(_max(ls)), -float(_min(ls))
        return max(0.0, self._rho_soft * (hi if hi > lo else lo))

    def _forget_active_set(self):
        """After a failed solve: start the next one from no active constraint (the sense
        flags as set up: the output rows soft, nothing active)."""
        if self._direct is not None:
            self._direct.update(_UPDATE_SENSE)
        else:
            self._model.update(sense=self._sense)

    def _fall_back(self, y_measured_pa, horizon, flag, t0):
        """This step is the gain law's (the clipped unconstrained optimum), counted by cause."""
        self.steps += 1
        self.fallbacks += 1
        self.fallbacks_by_flag[flag] = self.fallbacks_by_flag.get(flag, 0) + 1
        self.last_exit, self.last_fallback, self.last_active, self.last_slack_pa = flag, True, False, 0.0
        self.last_dU = None
        u = self._fallback_step(y_measured_pa, horizon)
        if self.step_timer is not None:
            self.step_timer.add((_NOW() - t0) * 1e-3)
        return u

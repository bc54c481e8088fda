"""The MPC law at run time (paper Eqs. 37-44): the command horizon and the gain law.

Split from :mod:`rtctl.control.mpc`, which designs the gain (numpy/scipy, once, before the loop):
this module is what runs every MPC step. It works on plain Python floats (numpy costs more
than it saves at this size, see NOTES.md), and :meth:`CommandHorizon.push` and
:meth:`GainLaw.step` are real-time safe.
"""

from __future__ import annotations

import math

import numpy as np

from rtctl.control.mpc import MpcDesign, _int, _vec

__all__ = ["CommandHorizon", "GainLaw", "gain_law_response"]


class CommandHorizon:
    """Command horizon generator, Eq. 37: Gamma(k) = [r(k+1); ...; r(k+Hp)] as a shift register.

    ``values`` is the flat, time-ordered window (Hp rows of ny, absolute output units).
    ``n_changes`` counts adjacent rows that differ; when it is 1, ``change_index`` is the
    first row holding the new value (otherwise it is meaningless). :meth:`push` is
    real-time safe (no new lists, O(ny)).

    Parameters
    ----------
    Hp : int
        Output horizon, >= 1.
    r : float or sequence of ny floats
        Initial setpoint held over the window.
    ny : int
        Number of outputs.
    """

    def __init__(self, Hp, r=0.0, *, ny=1):
        self.Hp, self.ny = _int("Hp", Hp, 1), _int("ny", ny, 1)
        self.values = [0.0] * (self.Hp * self.ny)
        self.fill(r)
        if self.ny == 1 and self.Hp > 1:
            self.push = self._push_scalar

    def fill(self, r):
        """Hold r(k+1) = ... = r(k+Hp) = r (float, or ny floats). Not real-time safe."""
        self.values[:] = _vec("r", r, self.ny) * self.Hp
        self.n_changes, self.change_index = 0, 0

    def hold(self, r):
        """Hold r(k+1) = ... = r(k+Hp) = r (a float; ny = 1): no preview. Real-time safe.

        For a setpoint whose future is unknown (the outer loop's), the horizon holds its
        present value (Eq. 37 with the command generator's input frozen).
        """
        v = self.values
        r = float(r)
        for j in range(len(v)):
            v[j] = r
        self.n_changes, self.change_index = 0, 0

    def recount(self):
        """Recompute the change structure after ``values`` were written in place. Real-time safe.

        For a window that is not a pure shift, e.g. a preview shorter than Hp (the setpoint
        beyond the lookahead held at its last previewed value). O(Hp ny).
        """
        v, ny, n, idx = self.values, self.ny, 0, 0
        for i in range(1, self.Hp):
            for o in range(ny):
                if v[(i - 1) * ny + o] != v[i * ny + o]:
                    n += 1
                    idx = i
                    break
        self.n_changes, self.change_index = n, idx

    def push(self, r):
        """Shift in r(k+Hp): a float, or a sequence of ny floats. Real-time safe."""
        v, ny = self.values, self.ny
        if self.Hp == 1:
            for o in range(ny):
                v[o] = float(r if ny == 1 else r[o])
            return
        for o in range(ny):
            if v[o] != v[ny + o]:
                self.n_changes -= 1
                break
        del v[:ny]
        base, new = len(v) - ny, False
        for o in range(ny):
            x = float(r if ny == 1 else r[o])
            new = new or x != v[base + o]
            v.append(x)
        if new:
            self.n_changes += 1
            self.change_index = self.Hp - 1
        else:
            self.change_index -= 1

    def _push_scalar(self, r):
        """:meth:`push` for ny = 1, Hp > 1."""
        v = self.values
        if v[0] != v[1]:
            self.n_changes -= 1
        del v[0]
        r = float(r)
        if r != v[-1]:
            self.n_changes += 1
            self.change_index = self.Hp - 1
        else:
            self.change_index -= 1
        v.append(r)

    def gamma(self):
        """Gamma(k) as a new numpy array (Hp ny,). Not real-time safe."""
        return np.array(self.values)


class GainLaw:
    """The MPC law of one loop at run time: Eqs. 32-33 with model error correction, Eqs. 38-40.

    Per step, with the internal model x_m and the applied u(k-1) (deviations)::

        Y_f' = Psi x_m + Upsilon u(k-1) + H (y - y_m)        (Eq. 38; sign: erratum of Eq. 43)
        u(k) = u(k-1) + k_m (Gamma - Y_f')                    (Eq. 40)
        u(k) <- rate-limit to du_max, clip to [u_min, u_max]
        x_m(k+1) = A x_m + B u(k)                             (applied u: no wind-up)

    Everything is precomputed (k_m Psi, k_m Upsilon, sum(k_m) per output, cumulative sums
    of k_m) as plain floats, so a constant or single-step Gamma costs O(1) and a general one
    one Hp-term dot product. :meth:`step` is real-time safe: no new lists or arrays, no
    I/O, no logging.

    Parameters
    ----------
    design : MpcDesign
    u0 : float or sequence of nu floats
        Work-point valve command (V, absolute).
    y0 : float or sequence of ny floats
        Work-point output (Pa, absolute).
    u_min, u_max : float or sequence of nu floats
        Valve command limits (V, absolute), u_min < u_max.
    H : float or sequence of ny floats
        Model error correction gain (Eq. 38); 1 removes steady error (Eq. 44), 0 disables.
    du_max : float or sequence of nu floats, optional
        Largest move |u(k) - u(k-1)| per MPC step (V), > 0.
    fast_path : bool
        Use the SISO and constant/single-step shortcuts; False forces the general path.
    """

    #: what the constrained law (:class:`rtctl.control.qplaw.QpLaw`) reports after each step:
    #: the gain law never falls back (the controller reads it of whichever law a chamber has)
    last_fallback = False
    last_exit = 0

    def __init__(self, design: MpcDesign, *, u0, y0, u_min, u_max, H=1.0, du_max=None, fast_path=True):
        d = design
        (nx, nu), ny, Hp = d.B.shape, d.C.shape[0], d.Hp
        self.design, self.nx, self.nu, self.ny, self.Hp = d, nx, nu, ny, Hp
        self.u0, self.y0 = _vec("u0", u0, nu), _vec("y0", y0, ny)
        lo, hi = _vec("u_min", u_min, nu), _vec("u_max", u_max, nu)
        if any(a >= b for a, b in zip(lo, hi)):
            raise ValueError(f"u_min must be < u_max, got u_min={u_min!r}, u_max={u_max!r}")
        self._lo = [a - b for a, b in zip(lo, self.u0)]
        self._hi = [a - b for a, b in zip(hi, self.u0)]
        Hv = np.array(_vec("H", H, ny))
        self._dmax = [math.inf] * nu if du_max is None else _vec("du_max", du_max, nu,
                                                                   positive=True)
        km = np.asarray(d.km).reshape(nu, Hp, ny)
        ksum = km.sum(axis=1)                                           # (nu, ny)
        cum = np.concatenate([np.zeros((nu, 1, ny)), np.cumsum(km, axis=1)], axis=1)
        t = lambda M: tuple(tuple(float(x) for x in row) for row in np.atleast_2d(M))
        self._k, self._ksum, self._A, self._B, self._C = (
            t(d.km), t(ksum), t(d.A), t(d.B), t(d.C))
        self._cum = tuple(tuple(t(cum[j].T)) for j in range(nu))      # [j][o][m]
        self._kpsi, self._kups = t(d.km @ d.Psi), t(d.km @ d.Upsilon)
        self._kh, self._koff = t(ksum * Hv), tuple(float(x) for x in ksum @ np.array(self.y0))
        self._xm, self._xn = [0.0] * nx, [0.0] * nx
        self._up, self._du, self._e, self._u = [0.0] * nu, [0.0] * nu, [0.0] * ny, [0.0] * nu
        if fast_path and nu == ny == nx == 1:   # merged scalars: kx = km Psi - ksum H C
            kh = self._kh[0][0]
            self._s = (self._k[0], self._ksum[0][0], self._cum[0][0],
                       self._kpsi[0][0] - kh * self._C[0][0], self._kups[0][0], kh,
                       self._koff[0] - kh * self.y0[0], self.u0[0], self._lo[0],
                       self._hi[0], self._dmax[0], self._A[0][0], self._B[0][0], Hp)
            self.step = self._step_siso
        self._fast = fast_path
        self.reset(self.u0, self.y0)

    def new_horizon(self, r=None):
        """A :class:`CommandHorizon` sized for this law, holding r (default y0, Pa)."""
        return CommandHorizon(self.Hp, self.y0 if r is None else r, ny=self.ny)

    def reset(self, u_applied_volts, y_pa):
        """Initialise at rest: u(k-1) = u_applied, x_m = the model's rest state for it.

        If the model has a pole at 1 (no rest state), x_m is the least-squares fit of
        rest and C x_m = y - y0. Not real-time safe (numpy).

        Parameters
        ----------
        u_applied_volts : float or sequence of nu floats
            The command now applied (V, absolute).
        y_pa : float or sequence of ny floats
            The output now measured (Pa, absolute).
        """
        d = self.design
        u = np.array(_vec("u_applied_volts", u_applied_volts, self.nu)) - self.u0
        y = np.array(_vec("y_pa", y_pa, self.ny)) - self.y0
        IA = np.eye(self.nx) - d.A
        if np.linalg.cond(IA) < 1e12:
            x = np.linalg.solve(IA, d.B @ u)
        else:
            x = np.linalg.lstsq(np.vstack([IA, d.C]), np.concatenate([d.B @ u, y]),
                                rcond=None)[0]
        self._xm[:] = [float(v) for v in x]
        self._up[:] = [float(v) for v in u]
        self._u[:] = [float(v) + w for v, w in zip(u, self.u0)]

    def advance(self, periods):
        """Move the internal model on by ``periods`` MPC periods with the command applied,
        ``x_m <- A x_m + B u(k-1)`` each: a step that was not run (the loop missed its tick)
        left the valve at u(k-1), and the model must keep the plant's time. Real-time safe."""
        A, B, up, nx, nu = self._A, self._B, self._up, self.nx, self.nu
        for _ in range(periods):
            xm, xn = self._xm, self._xn
            for s in range(nx):
                As, Bs, acc = A[s], B[s], 0.0
                for t in range(nx):
                    acc += As[t] * xm[t]
                for j in range(nu):
                    acc += Bs[j] * up[j]
                xn[s] = acc
            self._xm, self._xn = xn, xm

    def step(self, y_measured_pa, horizon):
        """One MPC step, Eq. 40 with Eq. 38. Real-time safe.

        y is not checked (the caller's safety block does that): a NaN propagates to u and
        into x_m, and only :meth:`reset` clears it.

        Parameters
        ----------
        y_measured_pa : float or sequence of ny floats
            Measured output y(k) (Pa, absolute).
        horizon : CommandHorizon
            Gamma(k) = [r(k+1) .. r(k+Hp)] (Pa, absolute), already pushed for this step.

        Returns
        -------
        float or list
            Applied command u(k) (V, absolute); for nu > 1 a list owned by the law and
            overwritten by the next step.
        """
        nx, nu, ny, Hp = self.nx, self.nu, self.ny, self.Hp
        xm, up, du, e, C, y0 = self._xm, self._up, self._du, self._e, self._C, self.y0
        for o in range(ny):
            acc = (y_measured_pa if ny == 1 else y_measured_pa[o]) - y0[o]
            Co = C[o]
            for s in range(nx):
                acc -= Co[s] * xm[s]
            e[o] = acc          # y - y_m, enters as +H (y - y_m): Eq. 43 sign erratum
        v, nch = horizon.values, horizon.n_changes if self._fast else -1
        last = (Hp - 1) * ny
        for j in range(nu):
            acc = -self._koff[j]
            if nch == 0:
                ks = self._ksum[j]
                for o in range(ny):
                    acc += ks[o] * v[o]
            elif nch == 1:
                m, ks, cj = horizon.change_index, self._ksum[j], self._cum[j]
                for o in range(ny):
                    c = cj[o][m]
                    acc += c * v[o] + (ks[o] - c) * v[last + o]
            else:
                kj = self._k[j]
                for i in range(Hp * ny):
                    acc += kj[i] * v[i]
            kp, ku, kh = self._kpsi[j], self._kups[j], self._kh[j]
            for s in range(nx):
                acc -= kp[s] * xm[s]
            for i in range(nu):       # km Upsilon u(k-1): Eq. 33 erratum, not km u(k-1)
                acc -= ku[i] * up[i]
            for o in range(ny):
                acc -= kh[o] * e[o]
            du[j] = acc
        lo, hi, dmax, uabs, u0 = self._lo, self._hi, self._dmax, self._u, self.u0
        for j in range(nu):
            dj, dm = du[j], dmax[j]
            u = up[j] + (dm if dj > dm else -dm if dj < -dm else dj)
            u = hi[j] if u > hi[j] else lo[j] if u < lo[j] else u
            up[j] = u
            uabs[j] = u + u0[j]
        self.advance(1)                 # x_m(k+1) = A x_m + B u(k), the applied u
        return uabs[0] if nu == 1 else uabs

    def _step_siso(self, y_measured_pa, horizon):
        """:meth:`step` for nu = ny = nx = 1 (checked against the general path in tests)."""
        k, ks, cum, kx, ku, kh, koff, u0, lo, hi, dm, a, b, Hp = self._s
        v, nch = horizon.values, horizon.n_changes
        if nch == 0:
            g = ks * v[0]
        elif nch == 1:
            cm = cum[horizon.change_index]
            g = cm * v[0] + (ks - cm) * v[-1]
        else:
            g = 0.0
            for i in range(Hp):
                g += k[i] * v[i]
        xm, up = self._xm, self._up
        x, u_prev = xm[0], up[0]
        # Eq. 40 with (1 - km Upsilon) (Eq. 33 erratum) and +H (y - y_m) (Eq. 43 erratum),
        # its y - y_m terms merged into kx and koff at construction
        du = g - koff - kx * x - ku * u_prev - kh * y_measured_pa
        u = u_prev + (dm if du > dm else -dm if du < -dm else du)
        u = hi if u > hi else lo if u < lo else u
        up[0] = u
        xm[0] = a * x + b * u
        return u + u0


def gain_law_response(A, B, C, km, Psi, Upsilon, H, z):
    """The unconstrained SISO gain law as two transfer functions, ``u = Cr(z) r - Cy(z) y``.

    Eq. 40 with a held horizon (``Gamma(k) = r(k) 1``, no preview) and the internal model
    ``x_m(k+1) = A x_m + B u(k)``, deviations about the work point. With
    ``L = km 1 H C - km Psi`` and ``a = 1 - km Upsilon`` (Eq. 33 erratum), the law's state
    ``[x_m; u(k-1)]`` evolves by ``[[A + B L, B a], [L, a]]`` driven by
    ``[B; 1] (sum(km) r - sum(km) H y)``, and ``u`` is ``[L, a]`` of it plus that drive.

    Parameters
    ----------
    A, B, C : array_like
        The design's DISCRETE model (nx x nx, nx x 1, 1 x nx).
    km : array_like
        First row of the gain, Eq. 31 (1 x Hp).
    Psi, Upsilon : array_like
        Prediction matrices of Eq. 25 (Hp x nx, Hp x 1).
    H : float
        Model-error correction gain (Eq. 38).
    z : array_like of complex
        Points of the z-plane (``exp(j w Ts)`` for a frequency response).

    Returns
    -------
    (Cr, Cy) : ndarrays of complex, V per Pa. Not real-time (numpy, for analysis).
    """
    A, B, C = (np.atleast_2d(np.asarray(x, float)) for x in (A, B, C))
    km = np.atleast_2d(np.asarray(km, float))
    ksum = float(km.sum())
    L = ksum * H * C - km @ np.atleast_2d(np.asarray(Psi, float)).reshape(km.shape[1], -1)   # 1 x nx
    a = 1.0 - float((km @ np.asarray(Upsilon, float).reshape(-1, 1))[0, 0])
    nx = A.shape[0]
    Phi = np.block([[A + B @ L, B * a], [L, np.array([[a]])]])
    G = np.vstack([B, [[1.0]]])
    Lo = np.hstack([L, [[a]]])
    z = np.atleast_1d(np.asarray(z, complex))
    eye = np.eye(nx + 1)
    resp = np.array([1.0 + (Lo @ np.linalg.solve(zk * eye - Phi, G))[0, 0] for zk in z])
    return ksum * resp, ksum * H * resp

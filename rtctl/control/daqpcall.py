"""DAQP's two per-step C calls (``daqp_update_ldp``, ``daqp_solve``), made on the workspace
that the ``daqp`` binding's :class:`daqp.Model` set up, without the binding's per-call work.

Why: the QP step (rtctl.control.qplaw) spends ~0.3 us in DAQP's solve and ~4 us around it
in the binding: ``Model.update`` re-wraps every array it is given (``ascontiguousarray``
plus a typed memoryview each), and ``Model.solve`` builds a dict and copies x and the
multipliers into new arrays. Here the problem data stay where the binding already points
(our own preallocated arrays, written in place), and the result goes into preallocated
arrays, so a step allocates nothing and makes two foreign calls (benchmarks/bench_gain_law.py
measures both ways). The calls are made through :class:`ctypes.PyDLL`, which keeps the GIL:
the binding releases it (``with nogil``) around each call, which lets the status or notify
thread take it for up to a switch interval in the middle of a tick.

The binding keeps everything else: the setup and factorisation, the settings, the soft
weights, and the workspace's lifetime (hold the Model as long as this object).

This relies on two layouts that are not DAQP's Python API: ``DAQPProblem`` and ``DAQPResult``
(DAQP's public C API, ``types.h`` / ``api.h`` of daqp 0.11), and the Model's C fields
``_work`` then ``_qp`` (daqp.pyx, the order of declaration). :func:`attach` checks them all
before anything is called: the DAQPProblem it finds inside the Model must hold exactly the
problem's n, m, ms and the addresses of the very arrays handed to ``setup``, and one solve
through both paths must give the same result (the result structure is padded so that a
longer one could not write past it). Anything else raises :class:`NotAttached`, and the QP
law keeps the binding's calls (``QpLaw.daqp_calls`` says which it uses).
"""

from __future__ import annotations

import ctypes
from ctypes import c_double, c_int, c_void_p

import numpy as np

__all__ = ["NotAttached", "DirectCalls", "attach", "UPDATE_V", "UPDATE_D", "UPDATE_SENSE"]

#: daqp_update_ldp's mask bits (daqp/include/constants.h)
UPDATE_V, UPDATE_D, UPDATE_SENSE = 4, 8, 16


class NotAttached(RuntimeError):
    """The binding's layout is not the one this module knows: use the binding's calls."""


class _Problem(ctypes.Structure):
    """DAQPProblem (daqp 0.11 include/types.h)."""

    _fields_ = [("n", c_int), ("m", c_int), ("ms", c_int), ("H", c_void_p), ("f", c_void_p),
                ("A", c_void_p), ("bupper", c_void_p), ("blower", c_void_p), ("sense", c_void_p),
                ("break_points", c_void_p), ("nh", c_int), ("problem_type", c_int)]


class _Result(ctypes.Structure):
    """DAQPResult (daqp 0.11 include/api.h), padded: a longer structure in another version
    would write into the padding, and the check in :func:`attach` would see the difference."""

    _fields_ = [("x", c_void_p), ("lam", c_void_p), ("fval", c_double), ("soft_slack", c_double),
                ("exitflag", c_int), ("iter", c_int), ("nodes", c_int), ("solve_time", c_double),
                ("setup_time", c_double), ("_pad", c_double * 32)]


class DirectCalls:
    """The two calls on an attached workspace. After :meth:`solve`: ``x`` and ``lam`` (the
    preallocated arrays DAQP wrote) and ``res``, DAQP's result (``res.iter``,
    ``res.solve_time`` in s, ``res.exitflag``)."""

    def __init__(self, lib, work: int, problem_address: int, n: int, m: int):
        self._update, self._solve = lib.daqp_update_ldp, lib.daqp_solve
        self._update.argtypes, self._update.restype = [c_int, c_void_p, c_void_p], c_int
        self._solve.argtypes, self._solve.restype = [c_void_p, c_void_p], None
        self.x, self.lam = np.zeros(n), np.zeros(m)
        self.res = _Result(self.x.ctypes.data, self.lam.ctypes.data)
        self._work, self._qp = c_void_p(work), c_void_p(problem_address)
        self.res_ref = ctypes.byref(self.res)

    def update(self, mask: int) -> int:
        """``daqp_update_ldp(mask)``: re-form the parts of DAQP's problem that ``mask`` names
        from the arrays the binding points at (written in place by the caller)."""
        return self._update(mask, self._work, self._qp)

    def solve(self) -> int:
        """``daqp_solve``, warm from the last active set; returns DAQP's exit flag."""
        self._solve(self.res_ref, self._work)
        return self.res.exitflag


def attach(model, *, f: np.ndarray, bupper: np.ndarray, blower: np.ndarray, sense: np.ndarray) -> DirectCalls:
    """The direct calls on ``model``'s workspace, checked, or :class:`NotAttached` with the reason.

    ``model`` must have been set up with exactly these arrays (contiguous float64, int32
    ``sense``), so that the binding points at them. The check solves the problem once
    through each path (so call it where a solve may run: before the loop); the workspace is
left warm from that solve."""
    import daqp

    n, m = f.shape[0], bupper.shape[0]
    want = {"n": n, "m": m, "f": f.ctypes.data, "bupper": bupper.ctypes.data,
            "blower": blower.ctypes.data, "sense": sense.ctypes.data}
    base, size = id(model), type(model).__basicsize__
    found = None
    for off in range(ctypes.sizeof(c_void_p) * 2, size - ctypes.sizeof(_Problem) + 1, ctypes.alignment(_Problem)):
        p = _Problem.from_address(base + off)
        if all(getattr(p, k) == v for k, v in want.items()):
            found = off
            break
    if found is None:
        raise NotAttached("no DAQPProblem with this problem's sizes and arrays inside daqp.Model")
    work = c_void_p.from_address(base + found - ctypes.sizeof(c_void_p)).value
    if not work:
        raise NotAttached("daqp.Model's workspace pointer is not where daqp 0.11 keeps it")
    try:
        lib = ctypes.PyDLL(daqp.__file__)
        calls = DirectCalls(lib, work, base + found, n, m)
    except (OSError, AttributeError) as exc:
        raise NotAttached(f"DAQP's C functions are not reachable in {daqp.__file__}: {exc}") from None
    x_ref, _, flag_ref, info = model.solve()
    calls.update(UPDATE_V | UPDATE_D)
    flag = calls.solve()
    # (the second solve starts from the first's active set, so only the iteration counts differ)
    if not (flag == flag_ref and 0 <= calls.res.iter <= max(1, info["iterations"])
            and np.allclose(calls.x, x_ref, rtol=1e-9, atol=1e-9)
            and np.allclose(calls.lam, info["lam"], rtol=1e-9, atol=1e-9)
            and not any(calls.res._pad)):
        raise NotAttached(f"a solve through DAQP's C functions differs from the binding's "
                          f"(exit {flag} vs {flag_ref}): the result layout is not daqp 0.11's")
    return calls

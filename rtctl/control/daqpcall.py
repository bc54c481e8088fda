"""DAQP's two per-step C calls (``daqp_update_ldp``, ``daqp_solve``), made on the workspace
that the ``daqp`` binding's :class:`daqp.Model` set up, without the binding's per-call work.

Why: the QP step (rtctl.control.qplaw) spends ~0.3 us in DAQP's solve and ~4 us around it
in the binding: ``Model.update`` re-wraps every array it is given (``ascontiguousarray``
plus a typed memoryview each), and ``Model.solve`` builds a dict and copies x and the
multipliers into new arrays. Here the problem data stay where the binding already points
(our own preallocated arrays, written in place), and the result goes into preallocated
arrays, so a step allocates no arrays and makes two foreign calls (benchmarks/bench_gain_law.py
measures both ways). The calls are made through :class:`ctypes.PyDLL`, which keeps the GIL:
the binding releases it (``with nogil``) around each call, which lets the status or notify
thread take it for up to a switch interval in the middle of a tick.

The binding keeps everything else: the setup and factorisation, the settings, the soft
weights, and the workspace's lifetime (hold the Model as long as this object).

This relies on layouts that are not DAQP's Python API: ``DAQPProblem``, ``DAQPResult`` and
the head of ``DAQPWorkspace`` (DAQP's C API, ``types.h`` / ``api.h``), and the Model's C
fields ``_work`` then ``_qp`` (daqp.pyx, the order of declaration), all read from the
sources of the daqp releases in :data:`KNOWN_VERSIONS`. :func:`attach` checks, before any C
call, the version, then that the DAQPProblem it finds inside the Model holds exactly the
problem's n, m, ms and the addresses of the very arrays handed to ``setup``, and that the
workspace pointer beside it leads to a workspace whose problem is that one; then one solve
through both paths must give the same result (the result structure is padded, so a longer
one would write into the padding, which is checked). Anything else raises
:class:`NotAttached`, and the QP law keeps the binding's calls (``QpLaw.daqp_calls`` says
which it uses, and the run's events say why).
"""

from __future__ import annotations

import ctypes
import importlib.metadata
import math
from ctypes import c_double, c_int, c_void_p

import numpy as np

__all__ = ["KNOWN_VERSIONS", "UPDATE_D", "UPDATE_SENSE", "UPDATE_V", "DirectCalls", "NotAttached", "attach"]

#: daqp_update_ldp's mask bits (daqp/include/constants.h)
UPDATE_V, UPDATE_D, UPDATE_SENSE = 4, 8, 16
#: the daqp releases whose DAQPProblem, DAQPResult, workspace head and Model fields this
#: module was checked against (read from their sources); another gets the binding's calls
KNOWN_VERSIONS = frozenset({"0.11.0"})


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


class _WorkspaceHead(ctypes.Structure):
    """The first fields of DAQPWorkspace (daqp 0.11 include/types.h): its problem and sizes."""

    _fields_ = [("qp", c_void_p), ("n", c_int), ("m", c_int), ("ms", c_int)]


class DirectCalls:
    """The two calls on an attached workspace. After :meth:`solve`: ``x`` and ``lam`` (the
    preallocated arrays DAQP wrote) and ``res``, DAQP's result (``res.iter``,
    ``res.solve_time`` in s, ``res.exitflag``)."""

    def __init__(self, lib, model, work: int, problem_address: int, n: int, m: int):
        self._model = model                    # the workspace lives as long as the Model
        self._update, self._solve = lib.daqp_update_ldp, lib.daqp_solve
        self._update.argtypes, self._update.restype = [c_int, c_void_p, c_void_p], c_int
        self._solve.argtypes, self._solve.restype = [c_void_p, c_void_p], None
        self.x, self.lam = np.zeros(n), np.zeros(m)
        self.res = _Result(self.x.ctypes.data, self.lam.ctypes.data)
        self._work, self._qp = c_void_p(work), c_void_p(problem_address)
        self.res_ref = ctypes.byref(self.res)

    def update(self, mask: int) -> int:
        """``daqp_update_ldp(mask)``: re-form the parts of DAQP's problem that ``mask`` names
        from the arrays the binding points at (written in place by the caller). < 0: DAQP
        refused the data (e.g. crossed bounds) and did not re-form it."""
        return self._update(mask, self._work, self._qp)

    def solve(self) -> int:
        """``daqp_solve``, warm from the last active set; returns DAQP's exit flag."""
        self._solve(self.res_ref, self._work)
        return self.res.exitflag


def attach(model, *, f: np.ndarray, bupper: np.ndarray, blower: np.ndarray, sense: np.ndarray,
           simple_bounds: int) -> DirectCalls:
    """The direct calls on ``model``'s workspace, checked, or :class:`NotAttached` with the reason.

    ``model`` must have been set up with exactly these arrays (contiguous float64, int32
    ``sense``; ``simple_bounds`` of the rows are bounds on x), so that the binding points at them, and with an iteration cap that lets the
    problem as set up be solved (set the real cap after). Before any C call: the daqp
    version is one whose layouts are known, the DAQPProblem found inside the Model holds
    this problem's n, m, ms and the addresses of these arrays, and the workspace pointer
    before it leads to a workspace whose ``qp`` is that problem and whose n, m, ms are
    these. Then one solve through each path must agree (exit flag, x, multipliers, cost).
    Afterwards the workspace's active set is reset, so the first real solve starts cold, as
    with the binding."""
    import daqp

    try:
        version = importlib.metadata.version("daqp")
    except importlib.metadata.PackageNotFoundError:
        version = "unknown"
    if version not in KNOWN_VERSIONS:
        raise NotAttached(f"daqp {version}: the C layouts are checked for {', '.join(sorted(KNOWN_VERSIONS))} only")
    n, m = f.shape[0], bupper.shape[0]
    ms = int(simple_bounds)
    want = {"n": n, "m": m, "ms": ms, "f": f.ctypes.data, "bupper": bupper.ctypes.data,
            "blower": blower.ctypes.data, "sense": sense.ctypes.data}
    ptr = ctypes.sizeof(c_void_p)
    base, size = id(model), type(model).__basicsize__
    found = None
    # PyObject_HEAD, then the Model's C fields in declaration order: _work, then _qp
    for off in range(3 * ptr, size - ctypes.sizeof(_Problem) + 1, ctypes.alignment(_Problem)):
        p = _Problem.from_address(base + off)
        if all(getattr(p, k) == v for k, v in want.items()):
            found = off
            break
    if found is None:
        raise NotAttached("no DAQPProblem with this problem's sizes and arrays inside daqp.Model")
    work = c_void_p.from_address(base + found - ptr).value
    if not work:
        raise NotAttached("daqp.Model's workspace pointer is not where daqp 0.11 keeps it")
    head = _WorkspaceHead.from_address(work)
    if not (head.qp == base + found and (head.n, head.m, head.ms) == (n, m, ms)):
        raise NotAttached("daqp.Model's workspace does not lead back to its problem (layout unknown)")
    try:
        lib = ctypes.PyDLL(daqp.__file__)
        calls = DirectCalls(lib, model, work, base + found, n, m)
    except (OSError, AttributeError) as exc:
        raise NotAttached(f"DAQP's C functions are not reachable in {daqp.__file__}: {exc}") from None
    x_ref, fval_ref, flag_ref, info = model.solve()
    if flag_ref <= 0:
        raise NotAttached(f"the check's solve through the binding did not succeed (exit {flag_ref}): "
                          f"set the iteration cap after attach()")
    if calls.update(UPDATE_V | UPDATE_D) < 0:
        raise NotAttached("daqp_update_ldp refused the problem the binding solved")
    flag = calls.solve()
    # (the second solve starts from the first's active set, so only the iteration counts differ)
    r = calls.res
    if not (flag == flag_ref and 0 <= r.iter <= max(1, info["iterations"])
            and np.allclose(calls.x, x_ref, rtol=1e-9, atol=1e-9)
            and np.allclose(calls.lam, info["lam"], rtol=1e-9, atol=1e-9)
            and math.isclose(r.fval, fval_ref, rel_tol=1e-9, abs_tol=1e-9)
            and not any(r._pad)):
        raise NotAttached(f"a solve through DAQP's C functions differs from the binding's "
                          f"(exit {flag} vs {flag_ref}): the result layout is not daqp 0.11's")
    calls.update(UPDATE_SENSE)                 # forget the check's active set
    return calls

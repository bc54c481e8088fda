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
call and without dereferencing anything it has not validated:

1. the release (:func:`loaded_release`): DAQP's library carries no version of its own, so
   the release is the one whose installed record lists the very file this process mapped,
   with the same sha256;
2. inside the Model's own memory, a DAQPProblem that holds exactly the problem's n, m, ms
   and the addresses of the very arrays handed to ``setup``;
3. the workspace pointer in the slot before it (:data:`WORK_SLOT`): non-null, aligned, and
   readable (read through ``/proc/self/mem``, which answers an unmapped address with an
   error instead of a crash), and the workspace it leads to has that problem as its ``qp``
   and the same n, m, ms;
4. then one solve through both paths must give the same result (the result structure is
   padded, so a longer one would write into the padding, which is checked).

Anything else raises :class:`NotAttached` with the reason, and the QP law keeps the
binding's calls (``QpLaw.daqp_calls`` says which it uses, and the run's events say why).
"""

from __future__ import annotations

import base64
import ctypes
import hashlib
import importlib.metadata
import math
import os
from ctypes import c_double, c_int, c_void_p
from pathlib import Path

import numpy as np

__all__ = ["KNOWN_VERSIONS", "RES_EXITFLAG", "RES_ITER", "RES_SOFT_SLACK", "RES_SOLVE_TIME", "UPDATE_D",
           "UPDATE_SENSE", "UPDATE_V", "WORK_SLOT", "DirectCalls", "NotAttached", "attach", "loaded_release",
           "locate_workspace"]

#: daqp_update_ldp's mask bits (daqp/include/constants.h)
UPDATE_V, UPDATE_D, UPDATE_SENSE = 4, 8, 16
#: the daqp releases whose DAQPProblem, DAQPResult, workspace head and Model fields this
#: module was checked against (read from their sources); another gets the binding's calls
KNOWN_VERSIONS = frozenset({"0.11.0"})
#: where daqp.Model keeps its workspace pointer: this many pointer sizes from its DAQPProblem
#: (daqp.pyx 0.11: ``cdef DAQPWorkspace* _work`` declared just before ``cdef DAQPProblem _qp``)
WORK_SLOT = -1
_PTR = ctypes.sizeof(c_void_p)
_releases: dict[str, str] = {}     # loaded_release's answer per library path (it hashes the file)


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


class _Memory:
    """Reads of this process's memory that fail instead of crashing: ``/proc/self/mem``
    answers an address that is not mapped with EIO. Not real-time safe (set-up only)."""

    def __init__(self) -> None:
        try:
            self._fd = os.open("/proc/self/mem", os.O_RDONLY)
        except OSError as exc:
            raise NotAttached(f"this process's memory cannot be read safely (/proc/self/mem: {exc}), "
                              "so no pointer inside daqp.Model can be checked") from None

    def read(self, address: int, size: int, what: str) -> bytes:
        """``size`` bytes at ``address``, or NotAttached naming ``what`` was not readable."""
        try:
            data = os.pread(self._fd, size, address)
        except (OSError, OverflowError) as exc:
            raise NotAttached(f"{what} at {address:#x} is not readable memory ({exc}): the layout is not "
                              "daqp 0.11's") from None
        if len(data) != size:
            raise NotAttached(f"{what} at {address:#x}: only {len(data)} of {size} bytes readable")
        return data

    def close(self) -> None:
        os.close(self._fd)


def locate_workspace(base: int, size: int, want: dict[str, int], mem: _Memory | None = None) -> tuple[int, int]:
    """(workspace, problem) addresses of the DAQPWorkspace and DAQPProblem of the object of
    ``size`` bytes at ``base`` (a daqp.Model), each checked before it is used, or NotAttached.

    ``want``: the problem's n, m, ms and the addresses of its arrays (any of H, f, A, bupper,
    blower, sense), all of which the DAQPProblem must hold. Everything is read through
    :class:`_Memory`, never dereferenced directly, so a layout that is not the known one
    gives the reason, not a crash. Not real-time safe."""
    own = mem is None
    mem = _Memory() if own else mem
    try:
        blob = mem.read(base, size, "the daqp.Model object")
        found = None
        # PyObject_HEAD (refcount, type), then the Model's C fields in declaration order
        for off in range(2 * _PTR, size - ctypes.sizeof(_Problem) + 1, ctypes.alignment(_Problem)):
            p = _Problem.from_buffer_copy(blob, off)
            if all(getattr(p, k) == v for k, v in want.items()):
                found = off
                break
        if found is None:
            raise NotAttached("no DAQPProblem with this problem's sizes and arrays inside daqp.Model")
        slot = found + WORK_SLOT * _PTR
        if not 0 <= slot <= size - _PTR:
            raise NotAttached(f"the workspace pointer's slot ({WORK_SLOT:+d} pointers from the DAQPProblem) "
                              "is outside daqp.Model")
        work = c_void_p.from_buffer_copy(blob, slot).value or 0
        if work == 0 or work % ctypes.alignment(_WorkspaceHead):
            raise NotAttached(f"daqp.Model's workspace pointer {work:#x} is null or misaligned: it is not "
                              "where daqp 0.11 keeps it")
        head = _WorkspaceHead.from_buffer_copy(mem.read(work, ctypes.sizeof(_WorkspaceHead), "the workspace"))
        if not (head.qp == base + found and (head.n, head.m, head.ms) == (want["n"], want["m"], want["ms"])):
            raise NotAttached(f"the workspace at {work:#x} does not lead back to daqp.Model's problem "
                              f"(qp {head.qp or 0:#x}, n m ms {head.n} {head.m} {head.ms}): layout unknown")
        return work, base + found
    finally:
        if own:
            mem.close()


def _digest(path: Path) -> str:
    """The file's sha256 as a wheel's RECORD writes it (urlsafe base64, no padding)."""
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            h.update(block)
    return base64.urlsafe_b64encode(h.digest()).rstrip(b"=").decode()


def _mapped(path: Path) -> bool:
    """Whether this process maps ``path`` as it is on disk now (its inode, not one replaced
    since the import: /proc/self/maps)."""
    ino = os.stat(path).st_ino
    with open("/proc/self/maps") as fh:
        for line in fh:
            parts = line.split(None, 5)
            if len(parts) == 6 and parts[5].strip() == str(path) and int(parts[4]) == ino:
                return True
    return False


def loaded_release(module, distributions=None) -> str:
    """The daqp release that ``module`` (the imported daqp) is, or NotAttached with the reason.

    DAQP's library says nothing of its version: daqp 0.11.0's C sources define no version
    macro, string or function, its Cython module no ``__version__``, and the shared object
    exports none (checked in the 0.11.0 sdist and wheel). What the package metadata gives is
    the version of a distribution, which need not be the library that was loaded (another
    copy earlier on sys.path, a build over the top of the wheel, a file replaced after the
    import). So the release is taken from the installed distribution whose RECORD lists the
    very file this process maps, with the same sha256; any other case is refused (and the
    law keeps the binding's calls). Not real-time safe (it reads the file)."""
    try:
        path = Path(module.__file__).resolve()
        if not _mapped(path):
            raise NotAttached(f"{path} is not the daqp library mapped in this process (replaced since the import?)")
        digest = _digest(path)
    except OSError as exc:
        raise NotAttached(f"the loaded daqp library cannot be identified: {exc}") from None
    dists = importlib.metadata.distributions(name="daqp") if distributions is None else distributions
    for dist in dists:
        for f in dist.files or ():
            try:
                same = Path(dist.locate_file(f)).resolve() == path
            except OSError:
                continue
            if not same:
                continue
            if f.hash is None or f.hash.mode != "sha256":
                raise NotAttached(f"daqp {dist.version}'s RECORD gives no sha256 for {path}: the loaded library "
                                  "cannot be tied to a release")
            if f.hash.value != digest:
                raise NotAttached(f"{path} is not the file daqp {dist.version} installed (its sha256 differs "
                                  "from the RECORD's): its release is unknown")
            return dist.version
    raise NotAttached(f"{path} is in no installed daqp distribution's RECORD: its release is unknown")


#: DAQPResult's fields as indices into DirectCalls.res_d (doubles) and res_i (ints)
RES_SOFT_SLACK, RES_SOLVE_TIME = _Result.soft_slack.offset // 8, _Result.solve_time.offset // 8
RES_EXITFLAG, RES_ITER = _Result.exitflag.offset // 4, _Result.iter.offset // 4


class DirectCalls:
    """The two calls on an attached workspace. After :meth:`solve`: ``x`` and ``lam`` (the
    preallocated arrays DAQP wrote) and ``res``, DAQP's result (``res.iter``,
    ``res.solve_time`` in s, ``res.exitflag``), also as ``res_d[RES_SOFT_SLACK]``,
    ``res_d[RES_SOLVE_TIME]``, ``res_i[RES_EXITFLAG]``, ``res_i[RES_ITER]`` (memoryviews of
    the same bytes: cheaper to read on the step's path than ctypes' field descriptors)."""

    def __init__(self, lib, model, work: int, problem_address: int, n: int, m: int):
        self._model = model                    # the workspace lives as long as the Model
        self._update, self._solve = lib.daqp_update_ldp, lib.daqp_solve
        self._update.argtypes, self._update.restype = [c_int, c_void_p, c_void_p], c_int
        self._solve.argtypes, self._solve.restype = [c_void_p, c_void_p], None
        self.x, self.lam = np.zeros(n), np.zeros(m)
        self.res = _Result(self.x.ctypes.data, self.lam.ctypes.data)
        raw = memoryview(self.res).cast("B")
        self.res_d, self.res_i = raw.cast("d"), raw.cast("i")
        self._work, self._qp = c_void_p(work), c_void_p(problem_address)
        self.res_ref = ctypes.byref(self.res)
        self.refused = False

    def update(self, mask: int) -> int:
        """``daqp_update_ldp(mask)``: re-form the parts of DAQP's problem that ``mask`` names
        from the arrays the binding points at (written in place by the caller). < 0: DAQP
        refused the data (e.g. crossed bounds) and did not re-form it."""
        return self._update(mask, self._work, self._qp)

    def solve(self) -> int:
        """``daqp_solve``, warm from the last active set; returns DAQP's exit flag."""
        self._solve(self.res_ref, self._work)
        return self.res.exitflag

    def update_and_solve(self, mask: int) -> int:
        """:meth:`update` then, unless DAQP refused the data (``refused`` then True, and the
        update's flag, < 0, is returned), :meth:`solve`: DAQP's exit flag. One Python call
        for the step's two C calls. Real-time safe."""
        flag = self._update(mask, self._work, self._qp)
        self.refused = flag < 0
        if flag < 0:
            return flag
        self._solve(self.res_ref, self._work)
        return self.res_i[RES_EXITFLAG]


def attach(model, *, f: np.ndarray, bupper: np.ndarray, blower: np.ndarray, sense: np.ndarray,
           simple_bounds: int, H: np.ndarray | None = None, A: np.ndarray | None = None) -> DirectCalls:
    """The direct calls on ``model``'s workspace, checked, or :class:`NotAttached` with the reason.

    ``model`` must have been set up with exactly these arrays (contiguous float64, int32
    ``sense``; ``simple_bounds`` of the rows are bounds on x; ``H`` and ``A``, if given, are
    checked too), so that the binding points at them, and with an iteration cap that lets
    the problem as set up be solved (set the real cap after). Before any C call: the release
    of the loaded library is one whose layouts are known (:func:`loaded_release`), and the
    problem and workspace inside the Model are found and validated
    (:func:`locate_workspace`). Then one solve through each path must agree (exit flag, x,
    multipliers, cost). Afterwards the workspace's active set is reset, so the first real
    solve starts cold, as with the binding. Not real-time safe."""
    import daqp

    version = _releases.get(daqp.__file__) or _releases.setdefault(daqp.__file__, loaded_release(daqp))
    if version not in KNOWN_VERSIONS:
        raise NotAttached(f"daqp {version}: the C layouts are checked for {', '.join(sorted(KNOWN_VERSIONS))} only")
    if type(model) is not daqp.Model:
        raise NotAttached(f"{type(model).__name__} is not daqp.Model")
    n, m = f.shape[0], bupper.shape[0]
    want = {"n": n, "m": m, "ms": int(simple_bounds), "f": f.ctypes.data, "bupper": bupper.ctypes.data,
            "blower": blower.ctypes.data, "sense": sense.ctypes.data}
    want |= {k: a.ctypes.data for k, a in (("H", H), ("A", A)) if a is not None}
    work, problem = locate_workspace(id(model), type(model).__basicsize__, want)
    try:
        lib = ctypes.PyDLL(daqp.__file__)
        calls = DirectCalls(lib, model, work, problem, n, m)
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

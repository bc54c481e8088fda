"""Loop timing: absolute deadlines, sleep-then-spin waits, allocation-free statistics,
and the real-time set-up of the loop thread (SCHED_FIFO, affinity, locked memory).
"""

from __future__ import annotations

import ctypes
import ctypes.util
import os
import sys
import time
from dataclasses import dataclass

__all__ = ["Histogram", "MissedShare", "wait_until", "RealtimeReport", "make_realtime", "release_realtime",
           "name_thread", "make_helpers_realtime", "ordinary_priority", "restore_priority"]

now = time.monotonic


class Histogram:
    """Durations in microseconds, bins of ``resolution_us`` (1 us) up to ``max_us``; exact
    max; allocation-free add."""

    def __init__(self, max_us: int = 20000, resolution_us: float = 1.0) -> None:
        self.res = float(resolution_us)
        self.nbins = int(round(max_us / self.res))
        self.bins = [0] * (self.nbins + 1)
        self.max_us = max_us
        self.count = 0
        self.max = 0.0

    def add(self, us: float) -> None:
        """Count one duration (us). Real-time safe."""
        i = int(us / self.res) if us > 0 else 0
        self.bins[i if i < self.nbins else self.nbins] += 1
        self.count += 1
        if us > self.max:
            self.max = us

    def percentile(self, q: float) -> float:
        """The q-th percentile (0-100), us, to the bin's resolution (overflow reports max)."""
        if not self.count:
            return 0.0
        need, seen = q / 100.0 * self.count, 0
        for i, c in enumerate(self.bins):
            seen += c
            if seen >= need and c:
                return self.max if i == self.nbins else min((i + 0.5) * self.res, self.max)
        return self.max

    def summary(self) -> dict[str, float]:
        return {"p50": self.percentile(50), "p99": self.percentile(99), "p999": self.percentile(99.9),
                "max": self.max}


class MissedShare:
    """The share of the loop's clock ticks that were missed over its last ``window_ticks``:
    a ring of ``buckets`` preallocated counts, each of ``width`` ticks (the window rounded up
    to whole buckets)::

        share = (ticks missed in the ring's buckets) / (buckets * width)

    The newest bucket fills as the clock goes; the ticks before the first are counted as on
    time. :meth:`add` is real-time safe and allocation-free: O(1) on a tick after a miss,
    and at most ``buckets`` steps after a gap however long (the part of a gap older than the
    window is not counted). Ticks that ran on time need no call: the window moves on at the
    next miss."""

    __slots__ = ("width", "buckets", "window", "counts", "missed", "_at")

    def __init__(self, window_ticks: int, buckets: int = 50) -> None:
        self.width = max(1, -(-int(window_ticks) // buckets))     # ticks per bucket
        self.buckets = -(-int(window_ticks) // self.width)
        self.window = self.buckets * self.width                    # ticks the share is over
        self.counts = [0] * self.buckets
        self.missed = 0                                            # ticks missed inside the window
        self._at = 0                                               # the newest bucket's number

    def add(self, tick: int, missed: int) -> float:
        """Ticks ``tick - missed`` .. ``tick - 1`` were missed and ``tick`` runs; the share
        now (0..1). Real-time safe."""
        w, nb, c = self.width, self.buckets, self.counts
        b = tick // w
        if b > self._at:                          # the window moves on: the buckets it enters start empty
            for j in range(self._at + 1, min(b, self._at + nb) + 1):
                i = j % nb
                self.missed -= c[i]
                c[i] = 0
            self._at = b
        lo = max(tick - missed, (b - nb + 1) * w)  # the missed ticks still inside the window
        while lo < tick:                          # bucket by bucket: at most nb steps
            j = lo // w
            n = min(tick, (j + 1) * w) - lo
            c[j % nb] += n
            self.missed += n
            lo += n
        return self.missed / self.window


def wait_until(deadline: float, spin_s: float, switch_sleep_s: float | None = None,
               switch_spin_s: float | None = None) -> float:
    """Sleep until ``spin_s`` before the deadline, then spin; returns the wake time. Real-time safe.

    ``time.sleep`` sleeps on CLOCK_MONOTONIC (Python 3.11 has no clock_nanosleep). With
    ``switch_sleep_s``/``switch_spin_s``, the interpreter's switch interval is set to the first
    for the sleep (how soon another thread must hand back the lock when this one wakes) and to
    the second for the spin (how long others wait before they may force it away).
    """
    t = now()
    rest = deadline - t - spin_s
    if rest > 0:
        if switch_sleep_s is not None:
            sys.setswitchinterval(switch_sleep_s)
        time.sleep(rest)
        if switch_spin_s is not None:
            sys.setswitchinterval(switch_spin_s)
    t = now()
    while t < deadline:
        t = now()
    return t


@dataclass
class RealtimeReport:
    sched: str = "SCHED_OTHER"
    priority: int = 0
    cpu: int | None = None
    memory_locked: bool = False
    notes: tuple[str, ...] = ()
    dma_latency_fd: int | None = None  # held open: the PM QoS request of no idle-exit latency


_MCL_CURRENT, _MCL_FUTURE = 1, 2
_PR_SET_NAME = 15
_libc = None


def _c():
    global _libc
    if _libc is None:
        _libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6", use_errno=True)
    return _libc


def name_thread(name: str) -> None:
    """Give the calling thread a kernel name (``top -H``, ``ps -L``, ftrace show it), at most 15
    bytes. Python 3.11 leaves every thread named after the process. Best effort."""
    try:
        _c().prctl(_PR_SET_NAME, ctypes.c_char_p(name.encode()[:15]), 0, 0, 0)
    except (OSError, AttributeError):
        pass


def make_realtime(priority: int | None, cpu: int | None, lock_memory: bool) -> RealtimeReport:
    """Give the CALLING thread SCHED_FIFO and a CPU, and lock memory, where permitted.

    Never fails: what was not permitted is listed in ``notes`` (said once by the caller).
    Not real-time safe (called once, before the loop).
    """
    rep, notes = RealtimeReport(), []
    if priority:
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))  # 0 = this thread
            rep.sched, rep.priority = "SCHED_FIFO", priority
        except (PermissionError, OSError) as exc:
            notes.append(f"SCHED_FIFO {priority} not permitted ({exc.strerror or exc}); running SCHED_OTHER")
    if cpu is not None:
        try:
            os.sched_setaffinity(0, {cpu})
            rep.cpu = cpu
        except (OSError, ValueError) as exc:
            notes.append(f"CPU affinity {cpu} not permitted ({exc})")
    if lock_memory:
        libc = _c()
        if libc.mlockall(_MCL_CURRENT | _MCL_FUTURE) == 0:
            rep.memory_locked = True
        else:
            notes.append(f"mlockall not permitted ({os.strerror(ctypes.get_errno())})")
    if priority:
        rep.dma_latency_fd = _hold_cpu_dma_latency(notes)
    rep.notes = tuple(notes)
    return rep


def make_helpers_realtime(priority: int) -> str | None:
    """Give the CALLING thread SCHED_FIFO ``priority`` (the threads and processes it starts
    afterwards inherit it: the daemon's status, notify and supervisor threads, the recorder's
    writer), or leave it and say why (one line). Called once, before they start."""
    if not priority:
        return None
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
    except (PermissionError, OSError) as exc:
        return f"SCHED_FIFO {priority} for the helper threads not permitted ({exc.strerror or exc}); they run SCHED_OTHER"
    return None


def ordinary_priority() -> tuple[int, int] | None:
    """The CALLING thread (or a child process, first thing) back to SCHED_OTHER: work that is
    not the loop's helpers' (the read-back at the stop, an MPC design) must not hold a core
    above ordinary processes. Best effort; the policy it had, for :func:`restore_priority`."""
    try:
        policy = os.sched_getscheduler(0)
        if policy != os.SCHED_OTHER:
            was = (policy, os.sched_getparam(0).sched_priority)
            os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
            return was
    except OSError:
        pass
    return None


def restore_priority(was: tuple[int, int] | None) -> None:
    """The calling thread's policy back to what :func:`ordinary_priority` returned. Best effort."""
    if was is not None:
        try:
            os.sched_setscheduler(0, was[0], os.sched_param(was[1]))
        except OSError:
            pass


def _hold_cpu_dma_latency(notes: list[str]) -> int | None:
    """Ask the kernel's PM QoS for no CPU idle-state exit latency while the file stays open.

    What cyclictest does by default: deep idle states of the CPUs (the haltpoll driver of a
    VM, C-states of a PC) otherwise add tens to hundreds of us to a wake-up, and showed as
    missed ticks in benchmarks/bench_loop.py. Released when the fd is closed (process exit).
    """
    try:
        fd = os.open("/dev/cpu_dma_latency", os.O_WRONLY)
    except OSError as exc:
        notes.append(f"/dev/cpu_dma_latency not writable ({exc.strerror}); CPU idle states may add wake latency")
        return None
    try:
        os.write(fd, (0).to_bytes(4, "little"))
    except OSError as exc:
        os.close(fd)
        notes.append(f"/dev/cpu_dma_latency refused ({exc.strerror})")
        return None
    return fd


def release_realtime(rep: "RealtimeReport") -> None:
    """Give back what :func:`make_realtime` holds: the PM QoS request, and the memory lock
    (``munlockall``: what follows the loop, the summary reading the run's data back, must
    not grow locked memory by the size of the run). The lock is the process's: one loop per
    process. Idempotent."""
    if rep.memory_locked:
        _c().munlockall()
        rep.memory_locked = False
    if rep.dma_latency_fd is not None:
        try:
            os.close(rep.dma_latency_fd)
        except OSError:
            pass
        rep.dma_latency_fd = None

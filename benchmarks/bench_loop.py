"""Wake latency of rtctl's real-time loop against cyclictest, in the same run, same interval and priority.

Run ``python benchmarks/bench_loop.py`` (30 s at 1 kHz, SCHED_FIFO 80; ``--hog`` adds a CPU
hog pinned to the other core; ``--check`` exits 1 when a target is missed; ``--json FILE``
keeps every number; ``--trace`` says why late ticks were late; ``--chambers N`` runs N copies of
the sim's upper chamber without the strut, ``--stagger`` with mpc.stagger on). Needs ``cyclictest`` (Debian:
``apt-get install -y rt-tests``; exit 2 without it) and the right to use SCHED_FIFO and
mlockall (root, or rtprio/memlock limits).

What runs, one after the other, interleaved in halves so that slow drift of the machine
(other VMs, other jobs) hits both alike (ABA: both have the same mid-point in time)::

    rtctl half 1 (N/2 s) | cyclictest (N s) | work loop (N s) | rtctl half 2 (N/2 s)
                                          (--order ab: rtctl N, then the others; --rounds: again)

- rtctl: ``python -m rtctl run --config RIG --experiment EXP --out DIR``: the sim backend,
  real time (paced by the loop's own deadlines, not ``--fast``), with the recorder writing
  data.tdms, the status socket (queried ``--queries`` times per half, with the client
  ``rtctl status`` uses, from this process; ``--query-with process``: ``rtctl status
  --socket PATH --json``; the path comes from the run's events.jsonl) and the systemd
  notify thread (``$NOTIFY_SOCKET`` is a datagram socket this script binds and drains,
  ``$WATCHDOG_USEC`` 2 s) all active, as in the daemon. RIG is config/sim.yaml with
  ``loop.rate_hz``, ``loop.priority`` (and ``loop.cpu`` with ``--cpu``) set (``rtctl run``
  takes ``--sim`` or ``--config``, not both: a sim rig config is the same backend); EXP holds
  the work point 2 s, then steps the setpoint 4.6 / 4.2 / 4.4 kgf/cm^2 every 3 s.
- the work loop (``benchmarks/workloop.c``, built with ``cc -O2``; ``--no-workloop``: left
  out): cyclictest's wake-up with rtctl's spin, rtctl's rule for overruns and missed ticks,
  and a tick of fixed arithmetic as long as rtctl's tick compute p50 in the half before it.
  Not a target: the ticks any loop doing rtctl's work misses here. It and cyclictest take
  turns going first.
- cyclictest: ``-i 1e6/rate -p PRIO -t 1 -m -q -h 20000 --histfile F -l N*rate`` (and
  ``-a CPU`` with ``--cpu``): one thread, the same number of cycles as rtctl's ticks. By
  default it holds /dev/cpu_dma_latency at 0 while it runs, which rtctl does not: see
  ``--pm-qos``.

rtctl's wake latency is ``wake - deadline`` of every tick (``Loop.wake``): the loop sleeps
until ``spin_us`` (200 us) before the deadline, then spins, so it is the lateness at which
the tick starts, and the spin hides sleep overshoots shorter than the spin (at the price of
20 % of a core at 1 kHz); cyclictest's is the plain overshoot of clock_nanosleep. It is read
from the ``latency_us`` channel of data.tdms (every tick; the summary's
``timing.wake_latency_us`` is shown beside it as a check). Both distributions are put in
1 us bins (values truncated, as cyclictest does) and read the same way: a percentile is
the bin's middle, the max is exact.

Targets (issues 4 and 11): rtctl's p99 no worse than cyclictest's (ratio <= 1.0), and no
more missed ticks than the periods cyclictest skipped in the same run (ratio <= 1.0; "no
missed tick" cannot be met on a host that stops the vCPU: cyclictest misses too). Like with
like: a cyclictest cycle woken L late skips floor(L / period) deadlines and counts one late
cycle. rtctl's loop skips the same deadlines (those a whole period past when it comes to
them; a tick that ends after the next deadline only delays the next tick) and counts them as
missed ticks; so missed ticks are set against the skipped periods, and rtctl's overruns
against the late cycles, shown beside it.
A run that ends on a fault fails too (the measurement stops
there). The script also says how loaded the machine was during each part (busy cores, CPU
pressure) and whether another process ran a real-time thread meanwhile, and counts the
cyclictest cycles woken a full period late: ticks that no loop at that priority could have
kept on this machine. On a shared VM the absolute numbers move from run to run; the ratio
(same run) is the figure to compare.

``--trace`` (root, tracefs) records the scheduler and futex/clock_nanosleep events of the
rtctl process and puts every tick later than 100 us under one cause: timer (the sleep
ended late), cpu (woken, but not given a CPU), gil (woken, then blocked on the interpreter
lock held by another rtctl thread, named by start order) or run (on a CPU, not progressing:
a vCPU the hypervisor stopped). ``--helpers-cpu``/``--helpers-nice`` start rtctl so that its
threads other than the loop run on one CPU / at a nice value: experiments on the loop's
neighbours without editing rtctl.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import os
import platform
import re
import shutil
import signal
import socket
import struct
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np
import yaml

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))          # the checkout's rtctl, not an installed copy, here
os.environ["PYTHONPATH"] = os.pathsep.join([str(ROOT), *filter(None, [os.environ.get("PYTHONPATH")])])  # and in children

from rtctl.experiment import default_paths  # noqa: E402
from rtctl.runtime.status import StatusError, query  # noqa: E402
from rtctl.runtime.record import read_run_data  # noqa: E402

from rigs import replicate_chambers  # noqa: E402  (benchmarks/rigs.py, beside this script)

APT_LINE = "apt-get install -y rt-tests"
QUANTILES = (50.0, 90.0, 99.0, 99.9)
MISSED_RATIO_MAX = 1.0       # rtctl's missed ticks over cyclictest's period-late cycles, same run
HIST_MAX_US = 20000           # cyclictest -h; rtctl's Histogram has the same range
RATIO_MAX = 1.0
SCHED_NAMES = {0: "SCHED_OTHER", 1: "SCHED_FIFO", 2: "SCHED_RR", 3: "SCHED_BATCH", 5: "SCHED_IDLE"}
WATCHDOG_USEC = 2_000_000
PYTHON = sys.executable
NOTE = ("2-core shared VM: absolute latencies vary from run to run (hypervisor noise); "
        "the ratio (same run, interleaved) is the figure to compare.")


# --------------------------------------------------------------------------- the machine
def _read(path: str) -> str:
    try:
        return Path(path).read_text().strip()
    except OSError:
        return ""


def machine_info() -> dict:
    """Cores, kernel, Python, CPU model, hypervisor, cpuidle driver, load average."""
    model = next((ln.split(":", 1)[1].strip() for ln in _read("/proc/cpuinfo").splitlines()
                  if ln.startswith("model name")), platform.processor())
    flags = next((ln for ln in _read("/proc/cpuinfo").splitlines() if ln.startswith("flags")), "")
    return {
        "host": platform.node(), "cores": os.cpu_count(), "affinity": sorted(os.sched_getaffinity(0)),
        "kernel": platform.release(), "kernel_version": platform.version(), "python": platform.python_version(),
        "cpu": model, "hypervisor": " hypervisor" in flags,
        "preempt_rt": _read("/sys/kernel/realtime") == "1",
        "cpuidle": _read("/sys/devices/system/cpu/cpuidle/current_driver") or None,
        "loadavg_before": os.getloadavg(),
        "date_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
    }


def thread_policies(pid: int) -> list[tuple[int, str, int]]:
    """(tid, policy, rt priority) of every thread of ``pid``, from /proc/PID/task/*/stat."""
    out = []
    for task in Path(f"/proc/{pid}/task").glob("*"):
        fields = _read(str(task / "stat")).rsplit(")", 1)[-1].split()
        if len(fields) > 39:  # after the comm: field 3 is fields[0]; rt_priority 40, policy 41
            out.append((int(task.name), SCHED_NAMES.get(int(fields[38]), fields[38]), int(fields[37])))
    return out


def fifo_thread(pid: int) -> str | None:
    """'SCHED_FIFO <prio>' if a thread of ``pid`` runs SCHED_FIFO now, else None."""
    for _, pol, prio in thread_policies(pid):
        if pol == "SCHED_FIFO":
            return f"SCHED_FIFO {prio}"
    return None


# --------------------------------------------------------------------------- distributions
def hist_of(values_us: np.ndarray) -> np.ndarray:
    """1 us bins, truncated (cyclictest's convention); the last bin holds the overflow."""
    v = np.clip(np.floor(np.nan_to_num(values_us, nan=0.0)), 0, HIST_MAX_US).astype(np.int64)
    return np.bincount(v, minlength=HIST_MAX_US + 1)


def describe(hist: np.ndarray, max_us: float) -> dict:
    """count, p50, p90, p99, p99.9 (bin middles, us) and the exact max of a 1 us histogram."""
    n = int(hist.sum())
    out: dict = {"count": n}
    if not n:
        return out | {f"p{q:g}": None for q in QUANTILES} | {"max": None}
    cum = np.cumsum(hist)
    for q in QUANTILES:
        i = int(np.searchsorted(cum, q / 100.0 * n))
        out[f"p{q:g}"] = float(max_us) if i >= HIST_MAX_US else min(i + 0.5, float(max_us))
    out["max"] = float(max_us)
    return out


# --------------------------------------------------------------------------- inputs
def experiment_yaml(name: str, seconds: float) -> dict:
    """Hold the work point, then step 4.6 / 4.2 / 4.4 kgf/cm^2 gauge every 3 s, for ``seconds``."""
    hold = min(2.0, seconds / 3)
    segs, t, i = [{"hold": {"duration_s": round(hold, 6)}}], hold, 0
    while seconds - t > 1e-9:
        d = min(3.0, seconds - t)
        segs.append({"step": {"to": f"{(4.6, 4.2, 4.4)[i % 3]} kgf/cm2 gauge", "duration_s": round(d, 6)}})
        t, i = t + d, i + 1
    return {"kind": "experiment", "name": name, "description": "bench_loop: hold, then setpoint steps",
            "duration_s": round(seconds, 6), "end": "vent", "start_at": "work_point", "setpoints": {"all": segs}}


def rig_yaml(rate_hz: float, priority: int, cpu: int | None, max_rate: float | None,
             spin_us: float | None = None, chambers: int | None = None, stagger: bool = False) -> dict:
    """config/sim.yaml with the loop's rate, priority (and CPU, spin) set; with ``chambers``,
    that many copies of its upper chamber and no strut (:func:`rigs.replicate_chambers`)."""
    rig = yaml.safe_load(default_paths()[0].read_text())
    if chambers is not None:
        rig = replicate_chambers(rig, chambers, stagger)
    elif stagger:
        rig["mpc"]["stagger"] = True
    rig["name"] = "sim-isolator-bench"
    rig["loop"] = {**rig.get("loop", {}), "rate_hz": rate_hz, "priority": priority}
    if cpu is not None:
        rig["loop"]["cpu"] = cpu
    if spin_us is not None:
        rig["loop"]["spin_us"] = spin_us
    if max_rate is not None:
        rig["safety"] = {**rig.get("safety", {}), "max_rate_pa_per_s": max_rate}
    return rig


# --------------------------------------------------------------------------- helpers
class Children:
    """Every process this script starts; :meth:`kill_all` ends the ones still running."""

    def __init__(self) -> None:
        self.procs: list[tuple[str, subprocess.Popen]] = []

    def start(self, label: str, argv: list[str], **kw) -> subprocess.Popen:
        p = subprocess.Popen(argv, **kw)
        self.procs.append((label, p))
        return p

    def kill_all(self) -> list[str]:
        killed = []
        for label, p in self.procs:
            if p.poll() is None:
                with contextlib.suppress(ProcessLookupError):
                    p.send_signal(signal.SIGTERM)
                try:
                    p.wait(5.0)
                except subprocess.TimeoutExpired:
                    p.kill()
                    p.wait(5.0)
                killed.append(f"{label} (pid {p.pid})")
        return killed


def start_hog(children: Children, cpu: int) -> tuple[subprocess.Popen, str]:
    """A busy process pinned to ``cpu``: stress-ng if installed, else a Python busy loop."""
    if shutil.which("stress-ng"):
        argv, what = ["stress-ng", "--cpu", "1", "--taskset", str(cpu), "--timeout", "0"], "stress-ng --cpu 1"
    else:
        argv, what = [PYTHON, "-c", "while True: pass"], "python -c 'while True: pass'"
    p = children.start("hog", argv, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                       preexec_fn=lambda: os.sched_setaffinity(0, {cpu}))
    return p, f"{what} pinned to CPU {cpu}"


@contextlib.contextmanager
def pm_qos_zero(enabled: bool):
    """Hold /dev/cpu_dma_latency at 0 us while inside (what cyclictest does by default)."""
    if not enabled:
        yield None
        return
    fd = os.open("/dev/cpu_dma_latency", os.O_WRONLY)
    try:
        os.write(fd, struct.pack("i", 0))
        yield fd
    finally:
        os.close(fd)


def events(path: Path) -> list[dict]:
    out = []
    for ln in _read(str(path)).splitlines():
        with contextlib.suppress(ValueError):
            out.append(json.loads(ln))
    return out


class NotifyDrain(threading.Thread):
    """Reads the datagrams rtctl's notify thread sends, as systemd would (an undrained
    queue holds only net.unix.max_dgram_qlen, 10, and then each send waits 1 s)."""

    def __init__(self, path: Path) -> None:
        super().__init__(name="bench-notify", daemon=True)
        self.path = path
        self.sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        self.sock.bind(str(path))
        self.sock.settimeout(0.2)
        self.counts: dict[str, int] = {}
        self._quit = threading.Event()

    def run(self) -> None:
        while not self._quit.is_set():
            try:
                msg = self.sock.recv(4096).decode(errors="replace")
            except socket.timeout:
                continue
            except OSError:
                return
            for ln in msg.splitlines():
                key = ln.split("=", 1)[0]
                self.counts[key] = self.counts.get(key, 0) + 1

    def stop(self) -> dict[str, int]:
        self._quit.set()
        self.join(2.0)
        self.sock.close()
        return dict(self.counts)


class Monitor(threading.Thread):
    """Is the machine quiet? Real-time threads of processes this script did not start
    (another rtctl, a cyclictest...), looked for once a second; see also :meth:`cpu_times`."""

    def __init__(self, ours) -> None:
        super().__init__(name="bench-monitor", daemon=True)
        self.ours = ours                   # callable: the pids this script started
        self.foreign: dict[int, str] = {}
        self._quit = threading.Event()

    @staticmethod
    def cpu_times() -> tuple[float, float, float, float]:
        """(idle s summed over the CPUs, CPU pressure 'some' s, monotonic s, steal s). The first
        two are exact (idle from /proc/uptime, pressure from /proc/pressure/cpu); /proc/stat's
        busy ticks are sampled at HZ and miss most of a 1 kHz loop's spin. Steal (/proc/stat,
        USER_HZ ticks summed over the CPUs) is the time the hypervisor ran something else
        while one of our vCPUs wanted to run: a stolen vCPU wakes no loop, whatever its priority."""
        idle = float(_read("/proc/uptime").split()[1])
        psi = _read("/proc/pressure/cpu").split("total=")
        cpu = _read("/proc/stat").split("\n", 1)[0].split()
        steal = int(cpu[8]) / os.sysconf("SC_CLK_TCK") if len(cpu) > 8 else math.nan
        return (idle, (float(psi[1].split()[0]) / 1e6 if len(psi) > 1 else math.nan), time.monotonic(), steal)

    def scan(self) -> None:
        ours = set(self.ours())
        for proc in Path("/proc").glob("[0-9]*"):
            pid = int(proc.name)
            if pid in ours or pid == os.getpid() or pid in self.foreign:
                continue
            cmd = _read(str(proc / "cmdline")).replace("\0", " ").strip()
            if not cmd:                    # kernel threads (migration/N, watchdog/N...)
                continue
            for _, pol, prio in thread_policies(pid):
                if pol in ("SCHED_FIFO", "SCHED_RR"):
                    self.foreign[pid] = f"{pol} {prio}: {cmd[:100]}"
                    break

    def run(self) -> None:
        while not self._quit.wait(1.0):
            with contextlib.suppress(OSError, ValueError):
                self.scan()

    def stop(self) -> None:
        self._quit.set()
        self.join(5.0)


def busy_between(a, b) -> dict:
    """Busy cores (time-averaged) and the share of time some task waited for a CPU, between
    two :meth:`Monitor.cpu_times`."""
    wall = b[2] - a[2]
    if wall <= 0:
        return {}
    n = len(os.sched_getaffinity(0))
    return {"busy_cores": round(n - (b[0] - a[0]) / wall, 2),
            "cpu_pressure_pct": round(100 * (b[1] - a[1]) / wall, 1),
            "steal_ms": round(1000 * (b[3] - a[3]))}


def wait_quiet(max_s: float, monitor: Monitor, busy_max: float = 0.25) -> dict:
    """Wait (up to ``max_s``) for 3 s in which the machine is idle: under ``busy_max`` busy
    cores and no real-time thread of another process. The last sample, and the time waited."""
    t0 = time.monotonic()
    while True:
        a = Monitor.cpu_times()
        time.sleep(3.0)
        b = busy_between(a, Monitor.cpu_times())
        monitor.foreign.clear()
        with contextlib.suppress(OSError, ValueError):
            monitor.scan()
        quiet = b.get("busy_cores", 9) < busy_max and not monitor.foreign
        waited = time.monotonic() - t0
        if quiet or waited >= max_s:
            return b | {"quiet": quiet, "waited_s": round(waited, 1), "foreign": dict(monitor.foreign)}


# --------------------------------------------------------------------------- --trace
TRACEFS = Path("/sys/kernel/tracing")
TRACE_EVENTS = ("sched:sched_switch", "sched:sched_waking", "syscalls:sys_enter_futex", "syscalls:sys_exit_futex",
                "syscalls:sys_enter_clock_nanosleep", "syscalls:sys_exit_clock_nanosleep",
                "irq:irq_handler_entry", "irq:irq_handler_exit", "irq:softirq_entry", "irq:softirq_exit",
                "exceptions:page_fault_user")
LATE_US = 100.0
_TRACE_LINE = re.compile(r"^\s*(.+?)-(\d+)\s+\[(\d+)\]\s+\S+\s+([\d.]+): (.*)$")
_SWITCH = re.compile(r"prev_pid=(\d+) prev_prio=(\d+) prev_state=(\S+) ==> "
                     r"next_comm=(.*) next_pid=(\d+) next_prio=(\d+)")


class Ftrace:
    """Kernel scheduler and syscall events of one process (its threads), CLOCK_MONOTONIC stamped."""

    def __init__(self) -> None:
        if not (TRACEFS / "trace").exists():
            raise RuntimeError(f"no tracefs at {TRACEFS} (as root: mount -t tracefs nodev {TRACEFS})")
        self.saved = {f: _read(str(TRACEFS / f)) for f in ("set_event", "set_event_pid", "options/event-fork")}
        clock = _read(str(TRACEFS / "trace_clock"))
        self.saved["trace_clock"] = clock[clock.index("[") + 1:clock.index("]")] if "[" in clock else "local"
        self.saved["buffer_size_kb"] = _read(str(TRACEFS / "buffer_size_kb")).split()[0]

    def _w(self, name: str, text: str, append: bool = False) -> None:
        fd = os.open(TRACEFS / name, os.O_WRONLY | (os.O_APPEND if append else os.O_TRUNC))
        try:
            os.write(fd, (text + "\n").encode())
        finally:
            os.close(fd)

    def start(self, pid: int) -> None:
        self._w("tracing_on", "0")
        self._w("trace", "")
        self._w("trace_clock", "mono")
        self._w("buffer_size_kb", "32768")
        self._w("set_event", "")
        for e in TRACE_EVENTS:
            self._w("set_event", e, append=True)
        self._w("options/event-fork", "1")
        self._w("set_event_pid", str(pid))
        self._w("tracing_on", "1")

    def stop(self) -> str:
        self._w("tracing_on", "0")
        text = (TRACEFS / "trace").read_text(errors="replace")
        self.restore()
        return text

    def restore(self) -> None:
        with contextlib.suppress(OSError):
            self._w("tracing_on", "0")
            self._w("set_event_pid", "")
            self._w("set_event", "")
            for e in self.saved["set_event"].split():
                self._w("set_event", e, append=True)
            self._w("options/event-fork", self.saved["options/event-fork"] or "0")
            self._w("trace_clock", self.saved["trace_clock"])
            self._w("buffer_size_kb", self.saved["buffer_size_kb"])
            self._w("trace", "")


def parse_trace(text: str) -> list[tuple]:
    """(t, tid, comm, kind, rest) per event; syscalls as sys_enter_X / sys_exit_X."""
    ev = []
    for ln in text.splitlines():
        m = _TRACE_LINE.match(ln)
        if not m:
            continue
        body = m.group(5)
        sc = re.match(r"sys_(\w+)(\(| -> )(.*)", body)
        if sc:
            kind, rest = ("sys_enter_" if sc.group(2) == "(" else "sys_exit_") + sc.group(1), sc.group(3)
        else:
            k = re.match(r"(\w+): ?(.*)", body)
            if not k:
                continue
            kind, rest = k.group(1), k.group(2)
        ev.append((float(m.group(4)), int(m.group(2)), m.group(1), kind, rest))
    return ev


def classify_late_ticks(ev: list[tuple], lat_us: np.ndarray, tick: np.ndarray, period_s: float,
                        spin_s: float, rt_prio: int) -> dict:
    """Where the time of every tick later than LATE_US went, from the kernel's view of the loop thread.

    The loop thread is the process's thread scheduled at kernel priority ``99 - rt_prio``.
    Its first sleep is for the second recorded tick k1 and ends ``k1 * period - spin`` after
    the loop's t0; deadlines follow at ``t0 + k * period`` (phase: the median over its sleeps).
    Between ``deadline - spin`` and the tick's start the thread is either still in clock_nanosleep (timer: the wake-up
    itself was late - hypervisor, non-preemptible kernel), runnable but not on a CPU (cpu:
    another real-time task, or the kernel, held it), blocked in a futex after its sleep
    (gil: the interpreter lock was held by another thread of rtctl), interrupted on its CPU
    (irq: hard or soft interrupt handlers), or running beyond the spin (run: its own work,
    or a vCPU stopped by the hypervisor while "running"). Each late tick is put under the
    largest.
    """
    kprio = str(99 - rt_prio)
    own = {tid for _, tid, _, kind, _ in ev if kind.startswith("sys_")}   # syscalls: only rtctl's threads
    loop = next((int(m.group(1)) for _, _, _, kind, rest in ev if kind == "sched_switch"
                 for m in [_SWITCH.search(rest)] if m and m.group(2) == kprio and int(m.group(1)) in own), None)
    if loop is None:
        return {"error": "no real-time thread of rtctl in the trace"}
    # rtctl.run starts its threads in this order, so their ids rank so (threads started at
    # import, e.g. by OpenBLAS, rank lower): a label, not a proof.
    ranked = sorted(own)
    i0 = ranked.index(loop)
    role = {t: r for r, j in (("recorder", i0 - 2), ("status", i0 - 1), ("supervisor", i0 + 1), ("notify", i0 + 2))
            if 0 <= j < len(ranked) for t in [ranked[j]]}
    role[loop] = "loop"
    role[ranked[0]] = "main"               # the process's first thread (tid = pid)
    for _, tid, comm, _, _ in ev:          # rtctl names its threads (rtctl-status...): better than rank
        if comm.startswith("rtctl-") and tid in own:
            role[tid] = comm[len("rtctl-"):]
    exits = np.array([t for t, tid, _, kind, _ in ev if tid == loop and kind == "sys_exit_clock_nanosleep"])
    if exits.size < 10:
        return {"error": "too few sleeps of the loop thread in the trace"}
    k1 = int(tick[1]) if tick.size > 1 else 1                   # tick 0 runs at t0 without a sleep
    first = exits[0] - (k1 * period_s - spin_s)                 # t0, from the first sleep
    k = np.round((exits - first - (period_s - spin_s)) / period_s)
    resid = (exits - first - (period_s - spin_s)) - k * period_s
    t0 = first + float(np.median(resid[:2000]))                 # on-time sleeps end at the phase
    ts = np.array([e[0] for e in ev])
    causes, holders, rows = {"timer": 0, "cpu": 0, "gil": 0, "irq": 0, "run": 0}, {}, []
    late = np.nonzero(np.isfinite(lat_us) & (lat_us > LATE_US))[0]
    # The deadline each row's latency counts from: the one the loop waited for, the tick after
    # the row before (a wake-up a period late then skips to a later tick: the row's number).
    waited = np.r_[tick[:1], tick[:-1] + 1] if tick.size else tick
    for i in late:
        D = t0 + int(waited[i]) * period_s
        T, wake = D - spin_s, D + lat_us[i] * 1e-6
        acc, waker, preempted, _ = _account(ev, ts, loop, own, D - period_s, T, wake, "run")
        acc["run"] = max(0.0, acc["run"] - spin_s)   # the spin itself is the normal use of the margin
        main = max(acc, key=acc.get)
        causes[main] += 1
        if main == "gil":
            by = [x[1] for x in preempted if x[0] == waker]
            key = f"{role.get(waker, 'thread')} {waker}" + (f", preempted by {by[0]}" if by else "")
            holders[key] = holders.get(key, 0) + 1
        rows.append({"tick": int(tick[i]), "latency_us": round(float(lat_us[i])), "cause": main,
                     "us": {k2: round(v * 1e6) for k2, v in acc.items() if v},
                     "gil_from": None if waker is None else f"{role.get(waker, 'thread')} {waker}",
                     "holder_preempted_by": sorted({x[1] for x in preempted if x[0] == waker})})
    # Ticks that overran (a gap in the recorded ticks follows them): where did their time go
    # between the wake-up and the loop's next sleep? Same causes; 'run' is the tick's own work
    # plus any time the hypervisor stopped the vCPU; page faults are counted.
    long_compute = []
    sleeps = np.array([t for t, tid, _, kind, _ in ev if tid == loop and kind == "sys_enter_clock_nanosleep"])
    for i in np.nonzero(np.diff(tick) > 1)[0]:
        D = t0 + int(waited[i]) * period_s
        start = D + (lat_us[i] * 1e-6 if np.isfinite(lat_us[i]) else 0.0)
        j = np.searchsorted(sleeps, start)
        if j >= sleeps.size:
            continue
        end = float(sleeps[j])
        acc, waker, preempted, faults = _account(ev, ts, loop, own, start, start, end, "run")
        main = max(acc, key=acc.get)
        long_compute.append({"tick": int(tick[i]), "compute_us": round((end - start) * 1e6), "cause": main,
                             "us": {k2: round(v * 1e6) for k2, v in acc.items() if v}, "page_faults": faults,
                             "gil_from": None if waker is None else f"{role.get(waker, 'thread')} {waker}"})
    rows.sort(key=lambda r: -r["latency_us"])
    return {"loop_tid": loop, "roles": {str(t): r for t, r in role.items()}, "late_us": LATE_US,
            "late_ticks": int(late.size), "causes": causes, "gil_holders": holders, "worst": rows[:10],
            "cause_of": {r["tick"]: r["cause"] for r in rows}, "long_compute": long_compute}


def _account(ev: list[tuple], ts: np.ndarray, loop: int, own: set, look_from: float, T: float, end: float,
             sched: str) -> tuple[dict, int | None, set, int]:
    """The loop thread's time between ``T`` and ``end`` by state (events from ``look_from`` on,
    to learn the state at ``T``): timer, cpu, gil, irq, run; also the thread that woke it from a
    futex, the rtctl threads preempted meanwhile, and its page faults."""
    a, b = np.searchsorted(ts, look_from), np.searchsorted(ts, end + 20e-6)
    acc = {"timer": 0.0, "cpu": 0.0, "gil": 0.0, "irq": 0.0, "run": 0.0}
    sysc, since, waker, preempted, faults = None, T, None, set(), 0

    def add(t):
        lo = max(since, T)
        if t > lo:
            key = ("run" if sched == "run" else "irq" if sched == "irq" else "cpu" if sched == "rq" else
                   "timer" if sysc == "nanosleep" else "gil" if sysc == "futex" else "run")
            acc[key] += min(t, end) - lo
    for t, tid, comm, kind, rest in ev[a:b]:
        if tid == loop and kind in ("irq_handler_entry", "softirq_entry", "irq_handler_exit", "softirq_exit"):
            if sched in ("run", "irq"):        # an interrupt taken while the loop thread was on its CPU
                add(t)
                sched, since = ("irq" if kind.endswith("entry") else "run"), t
        elif tid == loop and kind == "page_fault_user":
            faults += T <= t <= end
        elif tid == loop and kind.startswith("sys_"):
            sysc = (kind[10:] if kind.startswith("sys_enter_") else None)
            sysc = {"clock_nanosleep": "nanosleep"}.get(sysc, sysc)
        elif kind == "sched_waking" and f"pid={loop} " in rest + " ":
            add(t)
            sched, since = "rq", t
            if sysc == "futex":
                waker = tid
        elif kind == "sched_switch":
            m = _SWITCH.search(rest)
            if not m:
                continue
            prev, state, nxt = int(m.group(1)), m.group(3), int(m.group(5))
            if prev == loop:
                add(t)
                sched, since = ("rq" if state.startswith("R") else "S"), t
            elif nxt == loop:
                add(t)
                sched, since = "run", t
            elif t > T and prev in own and state.startswith("R"):
                preempted.add((prev, f"{m.group(4)}-{nxt} prio {m.group(6)}"))
    add(end)
    return acc, waker, preempted, faults


# --------------------------------------------------------------------------- (a) rtctl
def run_rtctl(children: Children, work: Path, label: str, rig: Path, seconds: float, *, queries: int,
              notify: bool, pm_qos: bool, helpers_cpu: int | None = None, helpers_nice: int | None = None,
              trace: Ftrace | None = None, query_with: str = "socket") -> dict:
    """One paced ``rtctl run`` of ``seconds`` on the sim; status queried ``queries`` times.

    ``helpers_cpu`` / ``helpers_nice``: start the process on that CPU / at that nice value,
    which its threads other than the loop keep (the loop thread sets its own CPU and policy).
    """
    name = f"bench_loop_{os.getpid()}_{label}"
    exp = work / f"{label}.experiment.yaml"
    exp.write_text(yaml.safe_dump(experiment_yaml(name, seconds), sort_keys=False))
    run_dir = work / f"run_{label}"
    env = {k: v for k, v in os.environ.items() if k not in ("RUNTIME_DIRECTORY", "NOTIFY_SOCKET",
                                                            "WATCHDOG_USEC", "WATCHDOG_PID")}
    env["RTCTL_RUNTIME_DIR"] = str(work)   # the status socket goes here, not /run/rtctl
    drain = None
    if notify:
        drain = NotifyDrain(work / f"notify_{label}.sock")
        drain.start()
        env["NOTIFY_SOCKET"], env["WATCHDOG_USEC"] = str(drain.path), str(WATCHDOG_USEC)
    argv = [PYTHON, "-m", "rtctl", "run", "--config", str(rig), "--experiment", str(exp), "--out", str(run_dir)]
    out = {"label": label, "seconds": seconds, "run_dir": str(run_dir), "argv": argv, "queries": []}

    def pre() -> None:  # in the child, before exec
        if helpers_cpu is not None:
            os.sched_setaffinity(0, {helpers_cpu})
        if helpers_nice is not None:
            os.setpriority(os.PRIO_PROCESS, 0, helpers_nice)

    with pm_qos_zero(pm_qos), open(work / f"{label}.stdout", "w") as so, open(work / f"{label}.stderr", "w") as se:
        t_launch = time.monotonic()
        proc = children.start(f"rtctl {label}", argv, stdout=so, stderr=se, env=env, preexec_fn=pre)
        if trace is not None:
            trace.start(proc.pid)
        sock, started = None, None
        while proc.poll() is None and time.monotonic() - t_launch < 120:
            ev = events(run_dir / "events.jsonl")
            sock = sock or next((e.get("path") for e in ev if e.get("event") == "status_socket"), None)
            if any(e.get("event") == "start" for e in ev):
                started = time.monotonic()
                break
            time.sleep(0.02)
        out["startup_s"] = None if started is None else round(started - t_launch, 3)
        out["status_socket"] = sock
        c0 = Monitor.cpu_times()
        if started is not None and sock:
            for i in range(queries):
                at = started + seconds * (i + 1) / (queries + 1)
                while proc.poll() is None and time.monotonic() < at:
                    time.sleep(min(0.05, max(0.0, at - time.monotonic())))
                if proc.poll() is not None:
                    break
                out["queries"].append(query_status(sock, proc.pid, query_with))
        while proc.poll() is None and started is not None and time.monotonic() < started + seconds:
            time.sleep(0.05)
        out["machine"] = busy_between(c0, Monitor.cpu_times())
        try:
            rc = proc.wait(seconds + 120)
        except subprocess.TimeoutExpired:
            proc.send_signal(signal.SIGTERM)
            rc = proc.wait(30)
        out["wall_s"] = round(time.monotonic() - t_launch, 3)
    text = trace.stop() if trace is not None else None
    out["rc"] = rc
    out["notify"] = drain.stop() if drain is not None else None
    out.update(read_rtctl(run_dir))
    if text is not None and "latency_us" in out:
        cfg = yaml.safe_load(rig.read_text())["loop"]
        out["trace"] = classify_late_ticks(parse_trace(text), out["latency_us"], out["tick"],
                                           1.0 / cfg["rate_hz"], cfg.get("spin_us", 200.0) * 1e-6, cfg["priority"])
        if "cause_of" in out["trace"]:            # why each overrun that missed ticks was late
            mc: dict[str, int] = {}
            lc = {c["tick"]: c for c in out["trace"].get("long_compute", [])}
            half_us = 0.5e6 / cfg["rate_hz"]
            for g in out["gaps"]:
                # A gap follows a tick that ran long (the loop came to the next deadline a period
                # late), or a wake-up a period late for the tick after it.
                comp = lc.get(g["after_tick"])
                wake_c = out["trace"]["cause_of"].get(g["after_tick"] + g["missed"] + 1)
                c = (f"compute: {comp['cause']}" if comp and comp["compute_us"] >= half_us else
                     f"wake: {wake_c}" if wake_c else f"compute: {comp['cause']}" if comp else "unknown")
                mc[c] = mc.get(c, 0) + g["missed"]
            out["trace"]["missed_causes"] = mc
    return out


def query_status(sock: str, pid: int, how: str = "socket") -> dict:
    """One status query; also whether a thread of ``pid`` is SCHED_FIFO now.

    ``socket``: from this process, with the client ``rtctl status`` uses
    (rtctl.runtime.status.query). ``process``: ``rtctl status --socket PATH --json``, a new
    Python process, whose start-up (~0.3 s of a core) loads the machine during rtctl's
    halves only, not during cyclictest's or the work loop's.
    """
    live = fifo_thread(pid)
    t = time.monotonic()
    if how == "socket":
        try:
            reply, rc, err = query(sock, timeout=10.0), 0, ""
        except StatusError as exc:
            reply, rc, err = None, 2, str(exc)
    else:
        r = subprocess.run([PYTHON, "-m", "rtctl", "status", "--socket", sock, "--json"],
                           capture_output=True, text=True, timeout=20)
        rc, err = r.returncode, (r.stderr or r.stdout).strip()
        try:
            reply = json.loads(r.stdout)
        except ValueError:
            reply = None
    q = {"rc": rc, "ms": round((time.monotonic() - t) * 1e3, 1), "fifo_live": live}
    if reply is not None:
        q.update(state=reply.get("state"), tick=reply.get("tick"), late_ticks=reply.get("late_ticks"))
    else:
        q["error"] = err[:200]
    return q


def read_rtctl(run_dir: Path) -> dict:
    """summary.json's timing, and the full wake-latency distribution from data.tdms."""
    out: dict = {}
    try:
        s = json.loads((run_dir / "summary.json").read_text())
    except (OSError, ValueError) as exc:
        return {"error": f"no summary.json: {exc}"}
    tm = s["timing"]
    out["summary"] = {k: tm.get(k) for k in ("sched", "ticks", "missed_ticks", "overruns", "late_samples",
                                             "wake_latency_us", "compute_us", "realtime_notes")}
    out["end_reason"], out["faults"], out["rows"] = s["end_reason"], s["faults"], s["rows"]
    data = read_run_data(run_dir / "data.tdms")
    lat, tick = data.get("latency_us", np.array([])), data.get("tick", np.array([]))
    ok = np.isfinite(lat)                     # vent rows carry NaN
    lat, tick = lat[ok], tick[ok]
    out["latency_us"], out["tick"] = lat, tick
    gaps = np.nonzero(np.diff(tick) > 1)[0]
    out["gaps"] = [{"after_tick": int(tick[i]), "missed": int(tick[i + 1] - tick[i] - 1)} for i in gaps]
    worst = np.argsort(lat)[::-1][:8]
    out["worst"] = [{"tick": int(tick[i]), "latency_us": round(float(lat[i]), 1)} for i in worst]
    return out


# --------------------------------------------------------------------------- (b) cyclictest
def run_cyclictest(children: Children, work: Path, interval_us: int, priority: int, seconds: float,
                   cpu: int | None, default_system: bool, label: str = "c1") -> dict:
    hist_file, json_file, stdout = (work / f"cyclictest-{label}.{x}" for x in ("hist", "json", "stdout"))
    loops = max(1, int(round(seconds * 1e6 / interval_us)))
    argv = ["cyclictest", "-i", str(interval_us), "-p", str(priority), "-t", "1", "-m", "-q",
            "-h", str(HIST_MAX_US), f"--histfile={hist_file}", f"--json={json_file}", "-l", str(loops)]
    if cpu is not None:
        argv += ["-a", str(cpu)]
    if default_system:
        argv.append("--default-system")
    out = {"label": label, "argv": argv}
    with open(stdout, "w") as so:
        t0, c0 = time.monotonic(), Monitor.cpu_times()
        proc = children.start("cyclictest", argv, stdout=so, stderr=subprocess.STDOUT)
        fifo = None
        while proc.poll() is None and fifo is None and time.monotonic() - t0 < 2.0:
            time.sleep(0.1)
            fifo = fifo_thread(proc.pid)
        out["fifo_live"] = fifo
        try:
            out["rc"] = proc.wait(seconds * 2 + 30)
            out["machine"] = busy_between(c0, Monitor.cpu_times())
        except subprocess.TimeoutExpired:
            proc.send_signal(signal.SIGINT)   # cyclictest writes its histogram on SIGINT
            out["rc"] = proc.wait(10)
        out["wall_s"] = round(time.monotonic() - t0, 3)
    hist = np.zeros(HIST_MAX_US + 1, dtype=np.int64)
    max_us, overflows = 0.0, 0
    for ln in _read(str(hist_file)).splitlines():
        if ln.startswith("# Max Latencies:"):
            max_us = float(ln.split(":")[1].split()[0])
        elif ln.startswith("# Histogram Overflows:"):
            overflows = int(ln.split(":")[1].split()[0])
        elif ln and not ln.startswith("#"):
            b, c = ln.split()[:2]
            hist[min(int(b), HIST_MAX_US)] += int(c)
    hist[HIST_MAX_US] += overflows
    out["hist"], out["max_us"], out["overflows"] = hist, max_us, overflows
    out["stdout"] = _read(str(stdout))[-400:]
    return out


def merge_cyclictest(parts: list[dict]) -> dict:
    """The rounds' cyclictest runs as one: histograms summed, the worst max; ``parts`` kept
    (each with its own machine load and histogram, for the per-round lines)."""
    return {"hist": sum(c["hist"] for c in parts), "max_us": max(c["max_us"] for c in parts),
            "overflows": sum(c["overflows"] for c in parts),
            "fifo_live": parts[0].get("fifo_live") if all(c.get("fifo_live") for c in parts) else None,
            "rc": next((c.get("rc") for c in parts if c.get("rc")), parts[0].get("rc")),
            "wall_s": round(sum(c.get("wall_s", 0.0) for c in parts), 3), "parts": parts}


# --------------------------------------------------------------------------- (c) the C work loop
def build_workloop(work: Path) -> tuple[Path | None, str]:
    """benchmarks/workloop.c compiled into the work folder; (None, why) without a C compiler."""
    cc = shutil.which("cc") or shutil.which("gcc")
    if cc is None:
        return None, "no C compiler (cc): the work-loop anchor is left out"
    exe = work / "workloop"
    p = subprocess.run([cc, "-O2", "-o", str(exe), str(ROOT / "benchmarks" / "workloop.c")],
                       capture_output=True, text=True)
    return (exe, "") if p.returncode == 0 else (None, f"cc failed: {p.stderr.strip()[-200:]}")


def run_workloop(children: Children, exe: Path, label: str, interval_us: int, work_us: float, spin_us: float,
                 priority: int, seconds: float, cpu: int | None, pm_qos: bool) -> dict:
    """The C loop with rtctl's rule, spin and tick time (``work_us`` of fixed work), ``seconds``;
    ``pm_qos``: it holds /dev/cpu_dma_latency at 0 (as rtctl with a priority, cyclictest by default)."""
    argv = [str(exe), str(interval_us), f"{work_us:.1f}", f"{spin_us:g}", str(priority), f"{seconds:g}",
            "1" if pm_qos else "0"]
    if cpu is not None:
        argv = ["taskset", "-c", str(cpu), *argv]
    out = {"label": label, "argv": argv}
    t0, c0 = time.monotonic(), Monitor.cpu_times()
    proc = children.start(label, argv, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        text, _ = proc.communicate(timeout=seconds * 2 + 30)
    except subprocess.TimeoutExpired:
        proc.kill()
        text, _ = proc.communicate()
    out["machine"] = busy_between(c0, Monitor.cpu_times())
    out["wall_s"], out["rc"] = round(time.monotonic() - t0, 3), proc.returncode
    try:
        out.update(json.loads(text.strip().splitlines()[-1]))
    except (ValueError, IndexError):
        out["error"] = text.strip()[-300:]
    return out


# --------------------------------------------------------------------------- report
def _fmt(x, spec=".1f") -> str:
    return "-" if x is None else format(x, spec)


def row(label: str, d: dict) -> str:
    return (f"{label:<34} {d.get('count', 0):>7} " + " ".join(f"{_fmt(d.get(f'p{q:g}')):>7}" for q in QUANTILES)
            + f" {_fmt(d.get('max')):>8}")


def periods_lost(hist: np.ndarray, max_us: float, period_us: int) -> int:
    """The deadlines cyclictest skipped: a cycle woken L us late skips floor(L / period) of them
    (its ``while (tsgreater(&now, &next))``). From the 1 us histogram; the overflow bin counts
    at the max."""
    i = np.arange(hist.size)
    lost = (i // period_us) * hist
    if hist[-1]:
        lost[-1] = hist[-1] * int(max_us // period_us)
    return int(lost.sum())


def _ratio(a: float, b: float) -> float:
    """a / b; with b = 0: 0 if a is 0 too, else inf."""
    return a / b if b else (0.0 if a == 0 else math.inf)


def labelled_parts(runs: list[dict], ct: dict, wls: list[dict]) -> list[tuple[str, str, dict]]:
    """(kind, label, result) of every part of the run, for the machine-load checks and lines."""
    return ([("rtctl", r["label"], r) for r in runs]
            + [("cyclictest", "cyclictest" if c.get("label", "c1") == "c1" else f"cyclictest {c['label']}", c)
               for c in ct["parts"]]
            + [("workloop", f"work loop {w['label']}", w) for w in wls])


def per_round(runs: list[dict], ct: dict, interval_us: int) -> list[dict]:
    """Each round's rtctl missed ticks (its two halves) against the periods its cyclictest skipped."""
    out = []
    for i, c in enumerate(ct["parts"]):
        mine = runs[2 * i:2 * i + 2] if len(runs) >= 2 * len(ct["parts"]) else runs[i:i + 1]
        out.append({"round": i + 1, "missed_ticks": sum((r.get("summary") or {}).get("missed_ticks", 0) for r in mine),
                    "cyclictest_periods": periods_lost(c["hist"], c["max_us"], interval_us)})
    return out


def summarise_workloop(res: dict, wls: list[dict], note: str) -> dict:
    """The C work loop's counts beside rtctl's: not a target, the host's share. A loop with
    rtctl's rule, spin and tick time, with no Python, no recorder and no other thread, misses
    what the host's stops of a working vCPU make any such loop miss here."""
    ok = [w for w in wls if "missed_ticks" in w]
    if not ok:
        return {"note": note or "; ".join(w.get("error", "no output") for w in wls) or "not run"}
    missed = sum(w["missed_ticks"] for w in ok)
    return {"runs": [{k: w.get(k) for k in ("label", "ticks", "missed_ticks", "overruns", "work_us_asked",
                                            "compute_p50_us", "sched_fifo", "machine")} for w in ok],
            "missed_ticks": missed, "overruns": sum(w["overruns"] for w in ok),
            "ratio_rtctl": _ratio(res["missed_ticks"], missed),
            "note": note}


def summarise(args, runs: list[dict], ct: dict, wls: list[dict], interval_us: int) -> dict:
    """Both distributions, rtctl's counters, the ratio, and the checks (what, ok, detail, counted)."""
    summ = [r.get("summary") or {} for r in runs]
    lat = np.concatenate([r.get("latency_us", np.array([])) for r in runs])
    res = {
        "rtctl": describe(hist_of(lat), float(lat.max()) if lat.size else 0.0),
        "cyclictest": describe(ct["hist"], ct["max_us"]),
        "full_period_late": {"rtctl_ticks": int((lat >= interval_us).sum()),
                             "cyclictest_cycles": int(ct["hist"][min(interval_us, HIST_MAX_US):].sum()),
                             # per round: each overflow bin counts at that round's own max
                             "cyclictest_periods": sum(periods_lost(c["hist"], c["max_us"], interval_us)
                                                       for c in ct["parts"])},
        "missed_ticks": sum(s.get("missed_ticks", 0) for s in summ),
        "missed_at_start": sum(g["missed"] for r in runs for g in r.get("gaps", []) if g["after_tick"] == 0),
        "overruns": sum(s.get("overruns", 0) for s in summ),
        "late_samples": sum(s.get("late_samples", 0) for s in summ),
        "sched": [s.get("sched") for s in summ],
        "cyclictest_sched": ct.get("fifo_live"),
        "rounds": per_round(runs, ct, interval_us),
    }
    work = [((s.get("compute_us") or {}).get("p50"), s.get("ticks") or 0) for s in summ]
    work = [(w, n) for w, n in work if w is not None and n]
    res["compute_p50_us"] = sum(w * n for w, n in work) / sum(n for _, n in work) if work else 0.0
    rt_p99, ct_p99 = res["rtctl"].get("p99"), res["cyclictest"].get("p99")
    res["ratio_p99"] = ratio = rt_p99 / ct_p99 if rt_p99 is not None and ct_p99 else math.nan
    faults = [f"{r['label']}: {f['kind']}: {f['cause']} (at {_fmt(f['t_s'], '.3f')} s)"
              for r in runs for f in r.get("faults", [])]
    completed = bool(runs) and all(r.get("end_reason") == "completed" for r in runs)
    missed, overruns = res["missed_ticks"], res["overruns"]
    ct_late = res["full_period_late"]["cyclictest_cycles"]
    ct_lost = res["full_period_late"]["cyclictest_periods"]
    # Like with like. cyclictest, woken L late, skips the floor(L / period) deadlines already
    # past and counts ONE late cycle; rtctl's loop skips the deadlines a whole period past when
    # it comes to them and counts those as missed ticks. So missed ticks are judged against the
    # periods cyclictest skipped, and overruns (ticks that ended after the next deadline) against
    # its period-late cycles.
    res["missed_ratio"] = mr = _ratio(missed, ct_lost)
    res["overrun_ratio"] = missed and (overruns / ct_late if ct_late else math.inf) or 0.0
    checks = [(f"rtctl p99 / cyclictest p99 <= {RATIO_MAX:.1f}", bool(ratio <= RATIO_MAX),
               f"{ratio:.2f} ({_fmt(rt_p99)} / {_fmt(ct_p99)} us)", True),
              # A host that stops the vCPU makes any loop miss ticks: cyclictest's cycles woken a
              # full period late, in the same interleaved run, are what no loop could have kept.
              (f"missed ticks / periods cyclictest skipped <= {MISSED_RATIO_MAX:.1f}", bool(mr <= MISSED_RATIO_MAX),
               f"{mr:.2f} ({missed} missed in {overruns} overrun(s), {res['missed_at_start']} of them right "
               f"after tick 0; cyclictest skipped {ct_lost} periods in {ct_late} cycles a period late; "
               f"overruns / late cycles {res['overrun_ratio']:.2f})", True),
              ("rtctl runs completed without a fault", completed and not faults,
               "; ".join(faults) or "completed", True)]
    res["workloop"] = summarise_workloop(res, wls, args.workloop_note)
    parts = labelled_parts(runs, ct, wls)
    # busy cores each part makes itself (the work loop: its spin and tick, ~0.3 of a core at 1 kHz)
    expect = {"rtctl": 0.8 + args.hog, "cyclictest": 0.25 + args.hog, "workloop": 0.5 + args.hog}
    loaded = [f"{lbl} {x['machine']['busy_cores']} > {expect[kind]:g}" for kind, lbl, x in parts
              if x.get("machine", {}).get("busy_cores", 0) > expect[kind]]
    if loaded:
        checks.append(("machine quiet (busy cores as expected)", False,
                       f"other work ran meanwhile ({', '.join(loaded)} cores): numbers not trustworthy", False))
    stolen = [f"{lbl} {x['machine']['steal_ms']} ms" for _, lbl, x in parts
              if x.get("machine", {}).get("steal_ms", 0) > 0]
    if stolen:
        causes = {}
        for r in runs:
            for k, v in ((r.get("trace") or {}).get("missed_causes") or {}).items():
                causes[k] = causes.get(k, 0) + v
        checks.append(("host idle (no vCPU time stolen by the hypervisor)", False,
                       f"stolen: {', '.join(stolen)}" + (f"; causes of the missed ticks (trace): {causes}"
                                                         if causes else ""), False))
    if args.foreign:
        checks.append(("machine quiet (no other real-time process)", False,
                       f"{len(args.foreign)} other real-time process(es) ran meanwhile: numbers not trustworthy",
                       False))
    if args.priority and not (all(x == "SCHED_FIFO" for x in res["sched"]) and res["cyclictest_sched"]):
        checks.append(("SCHED_FIFO granted to both", False, f"rtctl {res['sched']}, cyclictest "
                       f"{res['cyclictest_sched']}", True))
    res["checks"] = checks
    return res


def print_report(args, mach: dict, runs: list[dict], ct: dict, wls: list[dict], res: dict,
                 before: dict | None) -> None:
    m, halves = mach, args.halves
    print(f"machine: {m['host']}, {m['cores']} cores (affinity {m['affinity']}), kernel {m['kernel']}"
          f"{' PREEMPT_RT' if m['preempt_rt'] else ''}, Python {m['python']}, {m['cpu']}"
          f"{' (hypervisor)' if m['hypervisor'] else ''}, cpuidle {m['cpuidle']}, load avg before "
          f"{' '.join(f'{x:.2f}' for x in m['loadavg_before'])}, {m['date_utc']}")
    wl = " and the work loop" if "runs" in (res.get("workloop") or {}) else ""
    order = (f"ABA: rtctl {halves[0]:g} s | cyclictest{wl} {args.seconds:g} s each | rtctl {halves[1]:g} s"
             if len(halves) > 1 else f"AB: rtctl {args.seconds:g} s, then cyclictest{wl} {args.seconds:g} s each")
    order += f", {args.rounds} rounds" if args.rounds > 1 else ""
    print(f"settings: {args.rate:g} Hz (interval {args.interval_us} us), priority {args.priority}, "
          f"cpu {'any' if args.cpu is None else args.cpu}, {order}; hog: {args.hog_what or 'none'}; "
          f"PM QoS (/dev/cpu_dma_latency 0): {args.pm_qos}; chambers "
          f"{'2 and the strut (config/sim.yaml)' if args.chambers is None else f'{args.chambers}, no strut'}"
          f"{', mpc.stagger on' if args.stagger else ''}"
          + (f"; safety.max_rate_pa_per_s overridden to {args.max_rate:g}" if args.max_rate else "")
          + (f"; rtctl helper threads on CPU {args.helpers_cpu}" if args.helpers_cpu is not None else "")
          + (f"; rtctl helper threads at nice {args.helpers_nice}" if args.helpers_nice is not None else ""))
    busy = "; ".join(f"{lbl} {x.get('machine', {}).get('busy_cores')} cores, "
                     f"{x.get('machine', {}).get('cpu_pressure_pct')} %, steal {x.get('machine', {}).get('steal_ms')} ms"
                     for _, lbl, x in labelled_parts(runs, ct, wls))
    foreign = "; ".join(f"pid {k} {v}" for k, v in args.foreign.items()) or "none"
    print(f"machine load during each (busy of {m['cores']} cores, ours included; CPU pressure 'some'; "
          f"vCPU time stolen by the host): {busy}; "
          f"real-time threads of other processes: {foreign}")
    if before is not None:
        print(f"before: {'idle' if before['quiet'] else 'NOT idle'} after waiting {before['waited_s']} s "
              f"({before.get('busy_cores')} busy cores)")
    live = sorted({q["fifo_live"] for r in runs for q in r["queries"] if q.get("fifo_live")}) or "not seen"
    rt_ok = all(x == "SCHED_FIFO" for x in res["sched"])
    print(f"SCHED_FIFO: rtctl {'granted' if rt_ok else 'NOT granted'} ({', '.join(map(str, res['sched']))}; "
          f"live {live}), cyclictest " + (f"granted ({res['cyclictest_sched']})" if res["cyclictest_sched"]
                                          else "NOT seen"))
    for r in runs:
        notes = (r.get("summary") or {}).get("realtime_notes")
        if notes:
            print(f"  rtctl {r['label']} real-time notes: {'; '.join(notes)}")
    print()
    print(f"{'wake latency, us':<34} {'count':>7} " + " ".join(f"{'p%g' % q:>7}" for q in QUANTILES) + f" {'max':>8}")
    print(row("rtctl (data.tdms latency_us)", res["rtctl"]))
    for r in runs:
        s = r.get("summary") or {}
        w = s.get("wake_latency_us") or {}
        print(row(f"  {r['label']} summary.json (p90 n/a)", {"count": s.get("ticks", 0), "p50": w.get("p50"),
                  "p99": w.get("p99"), "p99.9": w.get("p999"), "max": w.get("max")}))
    print(row("cyclictest (histogram)", res["cyclictest"]))
    fp = res["full_period_late"]
    print(f"ratio rtctl p99 / cyclictest p99: {res['ratio_p99']:.2f}")
    print(f"woken a full period ({args.interval_us} us) late or more: rtctl {fp['rtctl_ticks']} ticks, cyclictest "
          f"{fp['cyclictest_cycles']} cycles (for cyclictest: ticks that any loop at this priority would miss here)")
    print(f"periods cyclictest skipped: {fp['cyclictest_periods']}; rtctl's tick compute p50 "
          f"{res['compute_p50_us']:.0f} us")
    wl = res.get("workloop") or {}
    if "runs" in wl:
        print(f"the C work loop (benchmarks/workloop.c: rtctl's rule and spin, a tick of "
              f"{', '.join(format(w['work_us_asked'], '.0f') for w in wl['runs'])} us of fixed work, no Python): "
              f"missed {wl['missed_ticks']} in {wl['overruns']} overrun(s) "
              f"({', '.join(str(w['label']) + ' ' + str(w['missed_ticks']) for w in wl['runs'])}); rtctl / work loop "
              f"{wl['ratio_rtctl']:.2f}: the ticks any loop doing rtctl's work missed here")
    else:
        print(f"the C work loop: {wl.get('note')}")
    if len(res["rounds"]) > 1:
        print("each round, rtctl missed ticks / cyclictest periods skipped: "
              + ", ".join(f"{x['missed_ticks']}/{x['cyclictest_periods']}" for x in res["rounds"]))
    print()
    for r in runs:
        s, c = r.get("summary") or {}, (r.get("summary") or {}).get("compute_us") or {}
        print(f"rtctl {r['label']}: {r.get('end_reason')}, {s.get('ticks')} ticks, {r.get('rows')} rows, "
              f"missed {s.get('missed_ticks')}, overruns {s.get('overruns')}, late samples {s.get('late_samples')}; "
              "tick compute p50/p99/p99.9/max "
              + "/".join(_fmt(c.get(k), ".0f") for k in ("p50", "p99", "p999", "max")) + " us;"
              + f" gaps (after tick, missed) {[(g['after_tick'], g['missed']) for g in r.get('gaps', [])]}; "
              f"latest (tick, us) {[(w['tick'], w['latency_us']) for w in r.get('worst', [])[:5]]}")
        qs = r["queries"]
        print(f"  status: {sum(q['rc'] == 0 for q in qs)}/{len(qs)} answered "
              f"(at ticks {[q.get('tick') for q in qs]}, {[q['ms'] for q in qs]} ms); "
              f"notify {r.get('notify') or 'off'}; start-up {r.get('startup_s')} s, wall {r.get('wall_s')} s")
        tr = r.get("trace")
        if tr and "error" in tr:
            print(f"  trace: {tr['error']}")
        elif tr:
            print(f"  trace: {tr['late_ticks']} ticks later than {tr['late_us']:g} us, by cause {tr['causes']}; "
                  f"GIL held by {tr['gil_holders'] or '-'}")
            for w in tr["worst"][:5]:
                print(f"    tick {w['tick']}: {w['latency_us']} us late, {w['cause']} {w['us']}"
                      + (f" from {w['gil_from']}" if w["cause"] == "gil" else "")
                      + (f", holder preempted by {', '.join(w['holder_preempted_by'])}"
                         if w["holder_preempted_by"] else ""))
            for c in tr.get("long_compute", [])[:5]:
                print(f"    overrun after tick {c['tick']}: compute {c['compute_us']} us, {c['cause']} {c['us']}"
                      + (f", {c['page_faults']} page fault(s)" if c["page_faults"] else "")
                      + (f", GIL from {c['gil_from']}" if c["cause"] == "gil" else ""))
    print(f"cyclictest: rc {ct.get('rc')}, {res['cyclictest']['count']} cycles, overflows {ct['overflows']}, "
          f"wall {ct.get('wall_s')} s")
    print()
    for what, ok, detail, counted in res["checks"]:
        print(f"{'PASS' if ok else 'FAIL' if counted else 'info':<5} {what}: {detail}")
    print(f"note: {NOTE}")


def parse_args(argv):
    global LATE_US
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=30.0, help="measured seconds of each (rtctl: two halves)")
    ap.add_argument("--rate", type=float, default=1000.0, help="loop rate, Hz (cyclictest -i 1e6/rate us)")
    ap.add_argument("--priority", type=int, default=80, help="SCHED_FIFO priority of both (0: SCHED_OTHER)")
    ap.add_argument("--cpu", type=int, default=None, help="pin rtctl's loop thread and cyclictest to this CPU")
    ap.add_argument("--spin-us", type=float, default=None, metavar="US",
                    help="rtctl's loop.spin_us (default: config/sim.yaml's); the period or more: never sleep")
    ap.add_argument("--chambers", type=int, default=None, metavar="N",
                    help="N copies of the sim's upper chamber, no strut (default: config/sim.yaml as shipped, 2 chambers and the strut)")
    ap.add_argument("--stagger", action="store_true", help="mpc.stagger on (each chamber's MPC step on its own tick)")
    ap.add_argument("--hog", action="store_true",
                    help="a CPU hog during both, pinned to the other core (the last CPU other than --cpu, or than 0)")
    ap.add_argument("--no-workloop", action="store_true",
                    help="leave out the C loop with rtctl's rule and tick time (benchmarks/workloop.c)")
    ap.add_argument("--rounds", type=int, default=1, metavar="N",
                    help="repeat the interleaved run N times and judge the totals (each round shown)")
    ap.add_argument("--order", choices=("aba", "ab"), default="aba",
                    help="aba: rtctl N/2, cyclictest N, rtctl N/2 (default); ab: rtctl N, then cyclictest N")
    ap.add_argument("--pm-qos", choices=("cyclictest", "both", "none"), default="cyclictest",
                    help="/dev/cpu_dma_latency = 0: as cyclictest does by default (only during its run), "
                         "'both' (also held during rtctl's runs), or 'none' (cyclictest --default-system)")
    ap.add_argument("--wait-quiet", type=float, default=0.0, metavar="S",
                    help="first wait up to S seconds for an idle machine (3 s under 0.25 busy cores, "
                         "no other real-time process); says whether it got one")
    ap.add_argument("--queries", type=int, default=3, help="rtctl status queries per rtctl run")
    ap.add_argument("--query-with", choices=("socket", "process"), default="socket",
                    help="socket: from this process, with the client rtctl status uses (default); process: "
                         "'rtctl status --json', a Python start-up (~0.3 s of a core) during rtctl's halves only")
    ap.add_argument("--no-notify", action="store_true", help="no $NOTIFY_SOCKET: the notify thread stays off")
    ap.add_argument("--helpers-cpu", type=int, default=None, metavar="CPU",
                    help="start rtctl on this CPU, so its threads other than the loop stay there "
                         "(give --cpu for the loop thread); an experiment, see README")
    ap.add_argument("--helpers-nice", type=int, default=None, metavar="N",
                    help="start rtctl at this nice value (its threads other than the loop keep it)")
    ap.add_argument("--max-rate", type=float, default=None, metavar="PA_PER_S",
                    help="override safety.max_rate_pa_per_s of the rig (see README: late wake-ups trip it)")
    ap.add_argument("--trace", action="store_true",
                    help="record scheduler events of rtctl (ftrace, root) and say why each tick later "
                         f"than {LATE_US:g} us was late: timer, cpu, gil, irq or run")
    ap.add_argument("--late-us", type=float, default=LATE_US, metavar="US",
                    help=f"with --trace: classify ticks later than this (default {LATE_US:g} us)")
    ap.add_argument("--check", action="store_true", help="exit 1 if a target is missed")
    ap.add_argument("--json", metavar="FILE", help="write every number to FILE")
    ap.add_argument("--keep", metavar="DIR", help="keep the run folders and cyclictest files in DIR")
    args = ap.parse_args(argv)
    LATE_US = args.late_us
    if not (args.seconds > 0 and args.rate > 0):
        ap.error("--seconds and --rate must be positive")
    if args.helpers_cpu is not None and args.cpu is None:
        ap.error("--helpers-cpu needs --cpu (the loop thread's CPU)")
    return ap, args


def main(argv=None) -> int:
    ap, args = parse_args(argv)
    if shutil.which("cyclictest") is None:
        print("bench_loop: cyclictest not found; it is in Debian's rt-tests package. Install it with",
              file=sys.stderr)
        print(f"    {APT_LINE}", file=sys.stderr)
        print("(after apt-get update if the package lists are stale), as root.", file=sys.stderr)
        return 2
    tracer = None
    if args.trace:
        try:
            tracer = Ftrace()
        except (RuntimeError, OSError) as exc:
            ap.error(f"--trace: {exc}")
    mach = machine_info()
    cores = mach["affinity"]
    if args.rounds < 1:
        ap.error(f"--rounds: at least 1, got {args.rounds}")
    args.interval_us = int(round(1e6 / args.rate))
    args.halves = [args.seconds / 2] * 2 if args.order == "aba" else [args.seconds]
    args.hog_cpu = args.hog_what = None
    if args.hog:
        others = [c for c in cores if c != (cores[0] if args.cpu is None else args.cpu)]
        args.hog_cpu = others[-1] if others else cores[-1]
    work = Path(args.keep) if args.keep else Path(tempfile.mkdtemp(prefix="bench_loop_"))
    work.mkdir(parents=True, exist_ok=True)
    rig = work / "rig.yaml"
    rig_cfg = rig_yaml(args.rate, args.priority, args.cpu, args.max_rate, args.spin_us, args.chambers, args.stagger)
    rig.write_text(yaml.safe_dump(rig_cfg, sort_keys=False))
    wl_exe, args.workloop_note = build_workloop(work) if not args.no_workloop else (None, "left out (--no-workloop)")
    spin_us = rig_cfg["loop"].get("spin_us", 200.0)

    children, runs, ct, wls = Children(), [], None, []
    monitor = Monitor(lambda: [p.pid for _, p in children.procs])
    before = wait_quiet(args.wait_quiet, monitor) if args.wait_quiet > 0 else None
    monitor.foreign.clear()
    monitor.start()
    opts = dict(queries=args.queries, notify=not args.no_notify, pm_qos=args.pm_qos == "both",
                helpers_cpu=args.helpers_cpu, helpers_nice=args.helpers_nice, trace=tracer,
                query_with=args.query_with)
    try:
        if args.hog:
            _, args.hog_what = start_hog(children, args.hog_cpu)
            time.sleep(0.5)
        cts = []
        for i in range(args.rounds):
            runs.append(run_rtctl(children, work, f"a{len(runs) + 1}", rig, args.halves[0], **opts))
            c50 = ((runs[-1].get("summary") or {}).get("compute_us") or {}).get("p50") or 100.0
            ct_run = lambda: cts.append(run_cyclictest(children, work, args.interval_us, args.priority, args.seconds,
                                                       args.cpu, default_system=args.pm_qos == "none",
                                                       label=f"c{i + 1}"))
            wl_run = lambda: wls.append(run_workloop(children, wl_exe, f"w{i + 1}", args.interval_us, c50, spin_us,
                                                     args.priority, args.seconds, args.cpu,
                                                     pm_qos=args.pm_qos != "none"))
            # Between rtctl's halves; the two anchors take turns going first.
            for f in ((ct_run, wl_run) if i % 2 == 0 else (wl_run, ct_run)) if wl_exe else (ct_run,):
                f()
            if len(args.halves) > 1:
                runs.append(run_rtctl(children, work, f"a{len(runs) + 1}", rig, args.halves[1], **opts))
        ct = merge_cyclictest(cts)
    finally:
        monitor.stop()
        if tracer is not None:
            tracer.restore()
        left = [x for x in children.kill_all() if not x.startswith("hog")]   # the hog; anything interrupted
        if left:
            print(f"bench_loop: killed {', '.join(left)}", file=sys.stderr)
        if not args.keep:
            shutil.rmtree(work, ignore_errors=True)
    args.foreign = dict(monitor.foreign)

    res = summarise(args, runs, ct, wls, args.interval_us)
    print_report(args, mach, runs, ct, wls, res, before)
    if args.json:
        strip = lambda r: {k: v for k, v in r.items() if k not in ("latency_us", "tick")}
        out = {"machine": mach, "settings": {k: v for k, v in vars(args).items() if k != "foreign"},
               "before": before, "foreign_realtime": args.foreign,
               "result": {k: v for k, v in res.items() if k != "checks"},
               "checks": [{"check": c[0], "pass": c[1], "detail": c[2], "counted": c[3]} for c in res["checks"]],
               "rtctl_runs": [strip(r) for r in runs],
               "cyclictest": {k: ([{x: y for x, y in c.items() if x != "hist"} for c in v] if k == "parts" else v)
                              for k, v in ct.items() if k != "hist"}, "note": NOTE}
        Path(args.json).write_text(json.dumps(out, indent=2, default=lambda o: o.tolist() if hasattr(o, "tolist")
                                              else str(o)) + "\n")
    failed = [c for c in res["checks"] if c[3] and not c[1]]
    return 1 if (args.check and failed) else 0


if __name__ == "__main__":
    sys.exit(main())

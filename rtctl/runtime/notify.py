"""sd_notify for ``Type=notify`` units: readiness, status text, the watchdog, stopping.

The protocol (sd_notify(3)) is one AF_UNIX datagram of newline-separated ``KEY=VALUE``
lines to the socket named by ``$NOTIFY_SOCKET``; a leading ``@`` names an abstract socket
(``\\0`` + the rest). ``WatchdogSec=`` arrives as ``$WATCHDOG_USEC`` (and ``$WATCHDOG_PID``,
the process it is meant for); the service pings ``WATCHDOG=1`` at half of it.

:class:`Notifier` is the protocol; :class:`NotifyThread` decides what to send from the
loop's state. Neither is real-time: the thread wakes a few times a second, blocked in
``Event.wait`` in between, so it never holds the interpreter against the loop thread.
"""

from __future__ import annotations

import math
import os
import socket
import threading
import time
from typing import Callable, Mapping

from rtctl.runtime.timing import name_thread

__all__ = ["Notifier", "NotifyThread", "status_line"]


class Notifier:
    """Sends sd_notify datagrams; a no-op when there is no ``$NOTIFY_SOCKET``.

    Never raises into the caller: a failed send is counted in ``failures`` and its
    reason kept in ``last_error``. Thread-safe.
    """

    def __init__(self, address: str | None, *, watchdog_usec: str | None = None,
                 watchdog_pid: str | None = None) -> None:
        self.address = address or None
        self.sent = 0
        self.failures = 0
        self.last_error: str | None = None
        self._watchdog_usec, self._watchdog_pid = watchdog_usec, watchdog_pid
        self._lock = threading.Lock()
        self._sock: socket.socket | None = None
        self._target: bytes | None = None
        if self.address is None:
            return
        if self.address.startswith("@"):
            self._target = b"\0" + os.fsencode(self.address[1:])
        elif self.address.startswith("/"):
            self._target = os.fsencode(self.address)
        else:  # e.g. vsock:... (systemd >= 254) or a relative path: sd_notify refuses those too
            self.last_error = f"NOTIFY_SOCKET={self.address!r}: not an absolute path or @abstract name"

    @classmethod
    def from_env(cls, environ: Mapping[str, str] | None = None, *, unset: bool = False) -> "Notifier":
        """From ``$NOTIFY_SOCKET``, ``$WATCHDOG_USEC``, ``$WATCHDOG_PID``.

        ``unset=True`` removes them from ``os.environ`` (only when ``environ`` is None), so
        that child processes do not inherit them.
        """
        env = os.environ if environ is None else environ
        n = cls(env.get("NOTIFY_SOCKET"), watchdog_usec=env.get("WATCHDOG_USEC"),
                watchdog_pid=env.get("WATCHDOG_PID"))
        if unset and environ is None:
            for key in ("NOTIFY_SOCKET", "WATCHDOG_USEC", "WATCHDOG_PID"):
                os.environ.pop(key, None)
        return n

    @property
    def enabled(self) -> bool:
        """True when there is a socket to send to."""
        return self._target is not None

    def watchdog_interval(self) -> float | None:
        """Seconds between ``WATCHDOG=1`` pings: half of ``$WATCHDOG_USEC``.

        None when the watchdog is off: no or a bad ``$WATCHDOG_USEC``, or ``$WATCHDOG_PID``
        names another process.
        """
        try:
            usec = int(self._watchdog_usec or "")
        except ValueError:
            return None
        if usec <= 0:
            return None
        if self._watchdog_pid:
            try:
                if int(self._watchdog_pid) != os.getpid():
                    return None
            except ValueError:
                return None
        return usec / 2e6

    # ------------------------------------------------------------------ messages
    def send(self, *fields: str) -> bool:
        """Send ``fields`` (each ``KEY=VALUE``) in one datagram; False if not sent."""
        if self._target is None:
            return False
        data = "\n".join(fields).encode("utf-8", "replace")
        with self._lock:
            try:
                if self._sock is None:
                    self._sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
                    self._sock.setblocking(False)  # a full queue must not hang the caller: the send fails
                self._sock.sendto(data, self._target)
            except OSError as exc:
                self.failures += 1
                self.last_error = f"{exc.__class__.__name__}: {exc.strerror or exc}"
                return False
            self.sent += 1
            return True

    def ready(self) -> bool:
        """``READY=1``: start-up is over (the unit becomes active)."""
        return self.send("READY=1")

    def status(self, text: str) -> bool:
        """``STATUS=text`` (one line; shown by ``systemctl status``)."""
        return self.send("STATUS=" + " ".join(text.splitlines()))

    def watchdog(self) -> bool:
        """``WATCHDOG=1``: the service is alive."""
        return self.send("WATCHDOG=1")

    def stopping(self) -> bool:
        """``STOPPING=1``: the service is shutting down (ends the watchdog)."""
        return self.send("STOPPING=1")

    def close(self) -> None:
        with self._lock:
            if self._sock is not None:
                self._sock.close()
                self._sock = None


def _kpa(x: float) -> str:
    return "-" if x is None or x != x else f"{x / 1e3:.1f}"


def status_line(loop) -> str:
    """One ``STATUS=`` line from the loop: state, time, per chamber pressure/setpoint in kPa
    abs, late ticks, and the fault if any. Reads a few attributes; not real-time."""
    safety = loop.safety
    state = safety.state
    t = getattr(loop, "tick", 0) * getattr(loop, "period", 0.0)
    parts = [f"{state} t={t:.1f}s"]
    ctl = getattr(loop, "controller", None)
    sample = getattr(loop, "last_sample", None)
    if ctl is not None and sample is not None:
        p, sp = list(sample.pressures_pa), list(ctl.setpoint_pa)
        parts += [f"{n} {_kpa(a)}/{_kpa(b)} kPa" for n, a, b in zip(ctl.names, p, sp)]
    parts.append(f"late {getattr(loop, 'missed_ticks', 0)}")
    fault = getattr(safety, "fault", None)
    if fault is not None:
        parts.append(f"fault {fault.kind}: {fault.cause}")
    return "  ".join(parts)


#: The safety states in which the loop is controlling the rig: READY, then WATCHDOG pings.
HEALTHY = ("running", "degraded")


class NotifyThread(threading.Thread):
    """Tells systemd about the loop: READY, STATUS, WATCHDOG, STOPPING.

    - ``READY=1`` once, when the loop's safety state first is ``running`` or ``degraded``
      (:data:`HEALTHY`; its first good ticks), followed by a ``STATUS=`` line; then
      ``STATUS=`` every ``status_period_s``.
    - ``WATCHDOG=1`` every :meth:`Notifier.watchdog_interval` seconds, only while the loop
      is healthy: its ``tick`` advanced within the last poll (and since the last ping) and
      the state is one of :data:`HEALTHY`.
      A stalled or faulted loop gets no ping, and systemd kills it (ExecStopPost= vents).
    - ``STOPPING=1`` once, when the state leaves :data:`HEALTHY` (the vent then runs under
      ``TimeoutStopSec=``, not the watchdog) or when :meth:`stop` is called.

    ``loop`` needs ``tick`` and ``safety.state`` (and, for the default status text,
    what :func:`status_line` reads). No per-tick work: between checks (every
    ``poll_s``) it is blocked in ``Event.wait``.
    """

    def __init__(self, loop, notifier: Notifier, *, status_period_s: float = 1.0, poll_s: float = 0.1,
                 describe: Callable[[], str] | None = None) -> None:
        super().__init__(name="rtctl-notify", daemon=True)
        self.loop, self.notifier = loop, notifier
        self.status_period_s, self.poll_s = status_period_s, poll_s
        self.describe = describe or (lambda: status_line(loop))
        self.interval = notifier.watchdog_interval()
        self.readied = False
        self.stopped_sent = False
        self.pings = 0
        self._quit = threading.Event()

    def stop(self, join_timeout_s: float | None = 2.0) -> None:
        """Send ``STOPPING=1`` (once) and end the thread. Thread-safe."""
        self._quit.set()
        if self.is_alive() and threading.current_thread() is not self:
            self.join(join_timeout_s)
        self._stopping()

    def _stopping(self) -> None:
        if not self.stopped_sent:
            self.stopped_sent = True
            self.notifier.stopping()

    def _status(self) -> None:
        try:
            text = self.describe()
        except Exception as exc:  # a status text must never take the notifier down
            text = f"status unavailable: {exc.__class__.__name__}"
        self.notifier.status(text)

    def run(self) -> None:
        name_thread("rtctl-notify")
        if not self.notifier.enabled:
            return
        n, loop = self.notifier, self.loop
        last_tick = polled_tick = -1
        next_ping = next_status = math.inf
        while not self._quit.wait(self.poll_s):
            state = loop.safety.state
            # 'degraded' (the outer loop lost its payload sensor) is a run going on: as healthy
            # as 'running' for systemd, or its watchdog would kill and vent a run meant to go on
            healthy = state in HEALTHY
            now = time.monotonic()
            # Healthy means the tick moved within the last poll, not merely since the last
            # ping: a loop that stalled just after a ping gets no further ping.
            tick_now = loop.tick
            progressing, polled_tick = tick_now != polled_tick, tick_now
            if not self.readied:
                if healthy:
                    self.readied = True
                    n.ready()
                    self._status()
                    last_tick = loop.tick
                    next_status = now + self.status_period_s
                    next_ping = now + self.interval if self.interval else math.inf
                elif state != "starting":
                    self._stopping()  # ended before it ever ran (a fault at start)
                    break
                continue
            if not healthy and not self.stopped_sent:
                self._stopping()
                self._status()
                next_status = now + self.status_period_s
            if now >= next_ping:
                if healthy and progressing and tick_now != last_tick:
                    n.watchdog()
                    self.pings += 1
                    last_tick = tick_now
                next_ping = now + self.interval  # no catching up on missed pings
            if now >= next_status:
                self._status()
                next_status = now + self.status_period_s

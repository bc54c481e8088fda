"""The daemon's status socket and ``rtctl status``.

A Unix stream socket, mode 0660 (the daemon's user and group), never a network
listener. A request is one line, ``status\\n``; the reply is one JSON line (state, fault,
time, per chamber pressures, setpoints and commands, late ticks, timing percentiles,
experiment, backend) or ``{"error": ...}``, and the server closes the connection.

The daemon adds two more (``handlers``, :mod:`rtctl.tuning`): ``get`` (the tunable
settings in force) and ``set {json}`` (a group of changes, ``{"changes": {...}, "dry_run":
bool}``, up to :data:`SET_MAX_REQUEST` bytes), answered from a worker thread once the loop has
applied it; the caller's peer credentials (:class:`Peer`, taken at accept) go with each, and
any request over its uid's rate limit (reads and writes apart) is refused here first
(``admit``, :mod:`rtctl.runtime.access`): ``{"refused": one line, "retry_after_s": S}``,
which :func:`request` waits out once for a read.
While a set waits for its answer its socket is not watched and it keeps its place.

The server is one thread blocked in ``selectors`` (epoll) between requests; the reply
comes from a snapshot function the daemon passes in (:func:`loop_snapshot` builds the
usual one). A request costs the loop thread only the interpreter for the snapshot,
about 0.2 ms, taken in steps of a few microseconds. Garbage, oversized, slow and half-closed requests get
an error line or a close; none of them stops the server. Not real-time.
"""

from __future__ import annotations

import json
import math
import os
import pwd
import re
import selectors
import socket
import stat
import struct
import sys
import threading
from dataclasses import dataclass
import time
from pathlib import Path
from typing import Any, Callable, Mapping

from rtctl.runtime.access import WRITES, user_name
from rtctl.runtime.timing import name_thread

__all__ = ["StatusServer", "StatusError", "StatusUnavailable", "loop_snapshot", "histogram_summary",
           "server_path", "default_socket", "bind_unix", "request", "Peer", "query", "format_status", "format_line", "follow", "status_main",
           "add_arguments"]

MAX_REQUEST = 256            # bytes, newline included
SET_MAX_REQUEST = 8192       # a 'set' request's JSON
MAX_REPLY = 1 << 20          # what query() accepts
MAX_CLIENTS = 8
SOCKET_MODE = 0o660
RUNTIME_DIR = "/run/rtctl"   # $RTCTL_RUNTIME_DIR overrides, for rtctl status
_SUN_PATH_MAX = 107          # bytes of sun_path, without the terminating NUL


class StatusError(Exception):
    """The status socket cannot be created, or a daemon answered with an error."""


class StatusUnavailable(StatusError):
    """No daemon is listening there (no socket, refused, or no answer in time)."""


# --------------------------------------------------------------------------- snapshot
def histogram_summary(h, chunk: int = 256) -> dict[str, float | int | None]:
    """p50/p99/p999/max (us) and count of a :class:`rtctl.runtime.timing.Histogram`.

    Same values as ``Histogram.percentile``, in small steps: ``sum`` over ``chunk`` bins at
    a time (a few microseconds of C each), and only up to the largest value seen, so that
    this thread never holds the interpreter long against the loop thread (one C call over
    all 20,001 bins would hold it for about 0.4 ms). None values when nothing was counted.
    """
    bins, mx = h.bins, float(h.max)
    n = len(bins) if mx >= h.max_us else min(int(mx) + 2, len(bins))
    sums = [sum(bins[i:i + chunk]) for i in range(0, n, chunk)]
    total = sum(sums)
    if not total:
        return {"count": 0, "p50": None, "p99": None, "p999": None, "max": None}
    out: dict[str, float | int | None] = {"count": total}
    seen, ci = 0, 0
    for key, q in (("p50", 50.0), ("p99", 99.0), ("p999", 99.9)):
        need = q / 100.0 * total
        while ci < len(sums) - 1 and seen + sums[ci] < need:
            seen += sums[ci]
            ci += 1
        i, stop, cum = ci * chunk, min(n, (ci + 1) * chunk), seen
        while i < stop - 1:  # the loop may add counts meanwhile: never past this chunk
            c = bins[i]
            cum += c
            if cum >= need and c:
                break
            i += 1
        out[key] = mx if i >= h.max_us else min(i + 0.5, mx)
    out["max"] = mx
    return out


def loop_snapshot(loop, *, experiment: str, backend: str, run_dir: str | None = None,
                  tap: str | None = None, refusals: Callable[[], list] | None = None) -> Callable[[], dict]:
    """The snapshot function for :class:`StatusServer` over a :class:`rtctl.runtime.loop.Loop`.

    Reads the loop's public counters, ``safety.state``/``fault``, ``last_sample``,
    ``controller.names``/``setpoint_pa``, ``backend.last_commands()``, the two Histograms
    and ``recorder.state()`` (the recording: its files, ``mode`` full or decimated); copies
    lists before use (the loop refills them in place). ``run_dir``: the run folder (its
    ``events.jsonl``); ``tap``: the live tap's socket (``rtctl.runtime.tap``), or None;
    ``refusals``: the requests refused so far, per uid and reason
    (:meth:`rtctl.runtime.access.Limits.counts`). Not real-time.
    """

    def snapshot() -> dict:
        safety, ctl, sample = loop.safety, loop.controller, loop.last_sample
        names = list(ctl.names)
        f = safety.fault
        try:
            commands = list(loop.backend.last_commands())
        except Exception:  # the backend's own problem; the status still answers
            commands = [math.nan] * len(names)
        pressures = list(sample.pressures_pa) if sample is not None else [math.nan] * len(names)
        d, outer = safety.degraded, getattr(ctl, "outer", None)
        recorder = getattr(loop, "recorder", None)
        recording = recorder.state() if hasattr(recorder, "state") else None
        strut = None if outer is None else {
            "outer_loop": outer.state, "force_demand_n": outer.force_demand_n, "force_n": outer.force_n,
            "force_saturated_ticks": outer.saturated_ticks,
            "stroke_m": sample.stroke_m if sample is not None else math.nan,
            "payload_velocity_m_s": sample.payload_velocity_m_s if sample is not None else math.nan}
        if strut is not None and hasattr(outer, "strut_force_n"):   # a platform: its struts, one entry each
            strut["struts"] = platform_struts(outer, sample)
        platform = {} if getattr(safety, "struts", None) is None else {
            # a platform's struts taken out (platform.on_strut_fault: hold), and active isolation's end
            "held_struts": [{"strut": h["strut"], "kind": h["kind"], "cause": h["cause"], "t_s": h["t_s"]}
                            for h in list(safety.held)],
            "active_isolation_ended": getattr(outer, "active_ended", None)}
        return {
            **platform,
            "state": safety.state,
            "fault": None if f is None else {"kind": f.kind, "cause": f.cause, "t_s": f.t_s, "tick": f.tick},
            "degraded": None if d is None else {"kind": d.kind, "cause": d.cause, "t_s": d.t_s, "tick": d.tick},
            "isolation": strut,
            "recording": recording,                         # files, full or decimated, free space
            "qp": ctl.qp_counts(timings=False),            # None with the gain law
            "t_s": loop.tick * loop.period,
            "tick": loop.tick,
            "pressures_pa": dict(zip(names, pressures)),
            "setpoints_pa": dict(zip(names, list(ctl.setpoint_pa))),
            "commands_v": dict(zip(names, commands)),
            "late_ticks": loop.missed_ticks,
            "missed_ticks": loop.missed_ticks,
            "overruns": loop.overruns,
            "late_samples": loop.late_samples,
            "timing": {"wake_latency_us": histogram_summary(loop.wake),
                       "compute_us": histogram_summary(loop.compute), **ctl.mpc_counts()},
            "experiment": experiment,
            "backend": backend,
            "run_dir": run_dir,
            "tap": tap,
            "refusals": refusals() if refusals is not None else [],   # per uid: counts, not a list of each
        }

    return snapshot


def platform_struts(outer, sample) -> list[dict]:
    """A platform's struts as the status gives them (``isolation.struts``), in config order:
    each strut's ``name``, ``stroke_m`` (its LVDT), ``geophone_m_s`` (its colocated geophone),
    ``force_n`` (the axial force its outer loop asks for) and ``sensor_dropped`` (its geophone
    left out of the modal estimate by the residual test). Copies of the loop's lists."""
    n = len(outer.strut_force_n)
    nan = [math.nan] * n
    stroke = list(getattr(sample, "strut_stroke_m", None) or nan)
    geophone = list(getattr(sample, "strut_velocity_m_s", None) or nan)
    names = list(getattr(outer, "names", None) or [f"s{i + 1}" for i in range(n)])
    return [{"name": names[i], "stroke_m": stroke[i], "geophone_m_s": geophone[i], "force_n": f,
             "sensor_dropped": bool(dropped)}
            for i, (f, dropped) in enumerate(zip(list(outer.strut_force_n), list(outer.sensor_dropped)))]


def _finite(x: Any) -> Any:
    """JSON has no NaN/inf: they become null."""
    if isinstance(x, float):
        return x if math.isfinite(x) else None
    if isinstance(x, dict):
        return {str(k): _finite(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_finite(v) for v in x]
    return x


def _line(obj: dict) -> bytes:
    return (json.dumps(_finite(obj), allow_nan=False, default=str, separators=(",", ":")) + "\n").encode()


# --------------------------------------------------------------------------- server
SO_PEERGROUPS = getattr(socket, "SO_PEERGROUPS", 59)   # Linux >= 4.13; Python names only SO_PEERCRED


@dataclass(frozen=True)
class Peer:
    """Who is on the other end of a socket: its credentials as the kernel took them at its
    ``connect()`` (``SO_PEERCRED``: pid, uid, gid; ``SO_PEERGROUPS``: its supplementary
    groups), read at accept time (:meth:`of`). Never judged by the pid later: the process may
    have handed its socket to a child and exited, and the pid be another process's now."""

    pid: int
    uid: int
    gid: int
    gids: tuple[int, ...] | None = None      # SO_PEERGROUPS; None: the kernel did not say

    @classmethod
    def of(cls, sock: socket.socket) -> "Peer":
        """The peer of a connected Unix socket. Raises OSError."""
        pid, uid, gid = struct.unpack("3i", sock.getsockopt(socket.SOL_SOCKET, socket.SO_PEERCRED,
                                                            struct.calcsize("3i")))
        gids = None
        for n in (64, 65536):                    # groups; NGROUPS_MAX is 65536
            try:
                raw = sock.getsockopt(socket.SOL_SOCKET, SO_PEERGROUPS, 4 * n)
            except OSError:                      # ERANGE: more than n groups; ENOPROTOOPT: an old kernel
                continue
            gids = struct.unpack(f"{len(raw) // 4}I", raw[:len(raw) // 4 * 4])
            break
        return cls(pid, uid, gid, gids)

    @property
    def user(self) -> str:
        return user_name(self.uid)

    def groups(self) -> set[int]:
        """The peer's groups: those the kernel took at its connect (``SO_PEERGROUPS``), else its
        uid's in the group database (``os.getgrouplist`` of its passwd entry)."""
        if self.gids is not None:
            return {self.gid, *self.gids}
        try:
            return set(os.getgrouplist(pwd.getpwuid(self.uid).pw_name, self.gid))
        except KeyError:
            return {self.gid}


class _Client:
    __slots__ = ("sock", "inbuf", "outbuf", "deadline", "pending", "peer")

    def __init__(self, sock: socket.socket, deadline: float, peer: "Peer | None") -> None:
        #: a request in the worker thread: its answer still to come. Meanwhile the socket is
        #: not watched (extra bytes or a half-close would wake the thread without end) and the
        #: client keeps its place (never the one a new connection evicts)
        self.pending = False
        self.sock, self.inbuf, self.outbuf, self.deadline, self.peer = sock, b"", b"", deadline, peer


class StatusServer(threading.Thread):
    """Serves ``status`` requests on a Unix stream socket at ``path`` (mode 0660).

    Build it (creates and binds the socket; raises :class:`StatusError` with the reason
    if it cannot), ``start()``, and ``close()`` at the end (removes the socket). A
    context manager does both. A stale socket left by a killed daemon is replaced; a
    live one, or a file that is not a socket, is refused. Build it before the loop and
    the recorder start: the umask set around ``bind`` applies to the whole process.
    """

    def __init__(self, path: str | os.PathLike, snapshot: Callable[[], dict], *,
                 client_timeout_s: float = 2.0, max_request: int = MAX_REQUEST,
                 max_clients: int = MAX_CLIENTS, handlers: Mapping[str, Callable] | None = None,
                 admit: Callable[[str, Peer], str | None] | None = None) -> None:
        super().__init__(name="rtctl-status", daemon=True)
        self.path = Path(path)
        self.snapshot = snapshot
        #: more requests than ``status``: word -> ``f(argument text, Peer) -> dict``; ``set``
        #: (a change, which waits for the loop's tick) runs in a worker thread, one at a time
        self.handlers = dict(handlers or {})
        #: ``admit(word, peer)``: None, or the one-line refusal of a request over its rate limit
        #: (:class:`rtctl.runtime.access.Limits`), answered here before any parsing; asked of
        #: every request (``status``, a handler's word, ``unknown`` for any other), reads too
        self.admit = admit
        self.refused = 0                         # requests refused by admit
        self._done: list = []                    # (fd, reply bytes) from the worker thread
        self._worker = None
        self.client_timeout_s, self.max_request, self.max_clients = client_timeout_s, max_request, max_clients
        self.requests = 0
        self.errors = 0
        self._clients: dict[int, _Client] = {}
        self._sel = selectors.DefaultSelector()
        self._closed = False
        self._wake_r, self._wake_w = socket.socketpair()
        self._sock = self._bind()
        self._inode = os.stat(self.path).st_ino
        self._sock.setblocking(False)
        self._wake_r.setblocking(False)
        self._sel.register(self._sock, selectors.EVENT_READ, "listen")
        self._sel.register(self._wake_r, selectors.EVENT_READ, "wake")

    def _bind(self) -> socket.socket:
        return bind_unix(self.path, "status socket")

    # ------------------------------------------------------------------ lifecycle
    def __enter__(self) -> "StatusServer":
        self.start()
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self, join_timeout_s: float = 2.0) -> None:
        """Stop serving, close every connection, remove the socket (if still ours)."""
        if self._closed:
            return
        self._closed = True
        if self._worker is not None:
            self._worker.shutdown(wait=False, cancel_futures=True)
        try:
            self._wake_w.send(b"x")
        except OSError:
            pass
        if self.is_alive() and threading.current_thread() is not self:
            self.join(join_timeout_s)
        try:
            if os.stat(self.path).st_ino == self._inode:
                os.unlink(self.path)
        except OSError:
            pass
        for fd in list(self._clients):
            self._drop(fd)
        for s in (self._sock, self._wake_r, self._wake_w):
            s.close()
        self._sel.close()

    # ------------------------------------------------------------------ the thread
    def run(self) -> None:
        name_thread("rtctl-status")
        while not self._closed:
            timeout = None
            waiting = [c.deadline for c in self._clients.values() if not c.pending]
            if waiting:                  # a pending client has no deadline: its answer wakes us
                timeout = max(0.0, min(waiting) - time.monotonic())
            try:
                events = self._sel.select(timeout)
            except (OSError, ValueError):  # closed under us
                return
            for key, mask in events:
                if self._closed:
                    return
                try:
                    if key.data == "listen":
                        self._accept()
                    elif key.data == "wake":
                        if self._closed:
                            return
                        try:
                            self._wake_r.recv(4096)
                        except (BlockingIOError, InterruptedError):
                            pass
                        self._deliver()
                    else:
                        self._service(key.fd, mask)
                except Exception:  # one bad connection never ends the server
                    self.errors += 1
                    if isinstance(key.data, int):
                        self._drop(key.fd)
            now = time.monotonic()
            for fd in [fd for fd, c in self._clients.items() if c.deadline <= now and not c.pending]:
                self._drop(fd)  # slow or silent client

    def _accept(self) -> None:
        while True:
            try:
                conn, _ = self._sock.accept()
            except (BlockingIOError, InterruptedError):
                return
            if len(self._clients) >= self.max_clients:  # the oldest gives way: a new query is served
                self._read_waiting()
                idle = [fd for fd, c in self._clients.items() if not c.pending]
                if len(self._clients) >= self.max_clients:
                    if not idle:                        # ... but a pending change keeps its place
                        self._busy(conn)
                        continue
                    self._drop(min(idle, key=lambda fd: self._clients[fd].deadline))
            try:                                        # credentials as the kernel took them at connect
                peer = Peer.of(conn)
            except OSError:
                peer = None
            conn.setblocking(False)
            fd = conn.fileno()
            self._clients[fd] = _Client(conn, time.monotonic() + self.client_timeout_s, peer)
            self._sel.register(conn, selectors.EVENT_READ, fd)

    def _read_waiting(self) -> None:
        """Before an idle client gives way: the requests already sent are read (a status
        answered, a set made pending), so that none is lost to a newcomer."""
        for fd, c in list(self._clients.items()):
            if c.pending or c.outbuf:
                continue
            try:
                if c.sock.recv(1, socket.MSG_PEEK | socket.MSG_DONTWAIT):
                    self._service(fd, selectors.EVENT_READ)
            except (BlockingIOError, InterruptedError):
                pass
            except Exception:                        # as in run(): one bad connection never ends the server
                self.errors += 1
                self._drop(fd)

    def _busy(self, conn: socket.socket) -> None:
        """Every place is a pending change's: the new connection gets one line and goes."""
        self.errors += 1
        try:
            conn.setblocking(False)
            conn.send(_line({"error": f"busy: {self.max_clients} requests are being answered; try again"}))
        except OSError:
            pass
        conn.close()

    def _service(self, fd: int, mask: int) -> None:
        c = self._clients.get(fd)
        if c is None:
            return
        if c.pending:
            return                      # its answer is being made; anything more it sends waits
        limit = SET_MAX_REQUEST if c.inbuf.startswith((b"set ", b"capture ")) else self.max_request
        if mask & selectors.EVENT_READ and not c.outbuf:
            try:
                data = c.sock.recv(limit + 1)
            except (BlockingIOError, InterruptedError):
                return
            except OSError:
                self._drop(fd)
                return
            if not data:  # peer closed (or shut down its side) before a full line
                if c.inbuf.strip():
                    self._reply(c, self._answer(c, c.inbuf))
                else:
                    self._drop(fd)
                return
            c.inbuf += data
            limit = SET_MAX_REQUEST if c.inbuf.startswith((b"set ", b"capture ")) else self.max_request
            if b"\n" in c.inbuf:
                line = c.inbuf.split(b"\n", 1)[0]
                self._reply(c, self._answer(c, line) if len(line) < limit else
                            _line({"error": f"request longer than {limit - 1} bytes"}))
            elif len(c.inbuf) >= limit:
                self.errors += 1
                self._reply(c, _line({"error": f"request longer than {limit - 1} bytes"}))
            return
        if mask & selectors.EVENT_WRITE and c.outbuf:
            self._flush(c)

    def _answer(self, c: _Client, line: bytes) -> bytes | None:
        req = line.strip()
        word, _, arg = req.partition(b" ")
        name = word.decode("ascii", "replace")[:32]
        if self.admit is not None and c.peer is not None:
            why = self.admit(name if name == "status" or name in self.handlers else "unknown", c.peer)
            if why is not None:                  # over its rate limit: refused before any work
                self.requests += 1
                self.refused += 1
                wait = getattr(why, "retry_after_s", None)
                return _line({"refused": str(why), **({} if wait is None else {"retry_after_s": wait})})
        handler = self.handlers.get(name) if word != b"status" else None
        if handler is not None:
            peer = c.peer
            if peer is None:
                self.errors += 1
                return _line({"error": "bad request: the peer's credentials are unknown"})
            try:
                text = arg.decode("utf-8")
            except UnicodeDecodeError as exc:
                self.errors += 1
                return _line({"error": f"bad request: {exc}"})
            if word == b"set":                   # waits for the loop's tick: not in this thread
                quick = getattr(handler, "quick", None)     # ... but a refusal it can give at once
                try:
                    answer = None if quick is None else quick(text, peer)
                except Exception:                # the tuner then answers it, as any set
                    answer = None
                if answer is not None:
                    self.requests += 1
                    return _line(answer)
                return self._defer(c, handler, text, peer)
            return self._call(handler, text, peer)
        if req != b"status":
            self.errors += 1
            known = ", ".join(repr(w) for w in ["status", *self.handlers])
            return _line({"error": f"unknown request; send one of {known}"})
        self.requests += 1
        try:
            snap = self.snapshot()
        except Exception as exc:
            self.errors += 1
            return _line({"error": f"snapshot failed: {exc.__class__.__name__}: {exc}"})
        return _line(snap)

    def _call(self, handler, text: str, peer) -> bytes:
        self.requests += 1
        try:
            return _line(handler(text, peer))
        except Exception as exc:                 # a handler's failure is an answer, not a dead server
            self.errors += 1
            return _line({"error": f"{exc.__class__.__name__}: {exc}"})

    def _defer(self, c: _Client, handler, text: str, peer) -> None:
        """Run ``handler`` in the worker thread; its answer goes out when it comes (``_deliver``)."""
        import concurrent.futures as cf

        if self._worker is None:
            self._worker = cf.ThreadPoolExecutor(max_workers=1, thread_name_prefix="rtctl-tune",
                                                 initializer=name_thread, initargs=("rtctl-tune",))
        c.pending, c.inbuf = True, b""
        fd = c.sock.fileno()
        sock = c.sock
        self._sel.unregister(sock)               # not watched until its answer (_deliver)

        def done(fut) -> None:
            try:
                data = fut.result()
            except BaseException as exc:         # cancelled at the close, or failed
                data = _line({"error": f"{exc.__class__.__name__}: {exc}"})
            self._done.append((fd, sock, data))
            try:
                self._wake_w.send(b"r")
            except OSError:
                pass

        self._worker.submit(self._call, handler, text, peer).add_done_callback(done)
        return None

    def _deliver(self) -> None:
        """The worker's answers, to their clients (still connected: the same socket)."""
        while self._done:
            fd, sock, data = self._done.pop(0)
            c = self._clients.get(fd)
            if c is not None and c.sock is sock:
                c.pending = False
                c.deadline = time.monotonic() + self.client_timeout_s
                self._sel.register(sock, selectors.EVENT_READ, fd)   # _flush may wait to write
                self._reply(c, data)

    def _reply(self, c: _Client, data: bytes | None) -> None:
        if data is None:                          # deferred: the answer comes from the worker
            return
        c.outbuf = data
        c.inbuf = b""
        self._flush(c)

    def _flush(self, c: _Client) -> None:
        fd = c.sock.fileno()
        try:
            n = c.sock.send(c.outbuf)
        except (BlockingIOError, InterruptedError):
            n = 0
        except OSError:
            self._drop(fd)
            return
        c.outbuf = c.outbuf[n:]
        if c.outbuf:
            self._sel.modify(c.sock, selectors.EVENT_WRITE, fd)
        else:
            self._drop(fd)  # one request per connection

    def _drop(self, fd: int) -> None:
        c = self._clients.pop(fd, None)
        if c is None:
            return
        try:
            self._sel.unregister(c.sock)
        except (KeyError, ValueError, OSError):
            pass
        c.sock.close()


def _alive(path: str | os.PathLike) -> bool:
    s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    s.settimeout(0.5)
    try:
        s.connect(os.fspath(path))
        return True
    except OSError:
        return False
    finally:
        s.close()


def bind_unix(p: Path, what: str) -> socket.socket:
    """A listening Unix stream socket at ``p``, born mode 0660 (the daemon's user and group):
    a stale socket left by a killed daemon is replaced; a live one, or a file that is not a
    socket, is refused (:class:`StatusError`, one line naming ``what``)."""
    if len(os.fsencode(p)) > _SUN_PATH_MAX:
        raise StatusError(f"{p}: path too long for a Unix socket ({len(os.fsencode(p))} > {_SUN_PATH_MAX} bytes)")
    try:
        st = os.lstat(p)
    except FileNotFoundError:
        pass
    else:
        if not stat.S_ISSOCK(st.st_mode):
            raise StatusError(f"{p}: exists and is not a socket; not replacing it")
        if _alive(p):
            raise StatusError(f"{p}: another daemon is listening there")
        os.unlink(p)  # stale: its daemon died without removing it
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    old = os.umask(0o117)  # born 0660: no moment at which others could connect
    try:
        sock.bind(os.fspath(p))
    except OSError as exc:
        sock.close()
        raise StatusError(f"{p}: cannot create the {what}: {exc.strerror or exc}") from None
    finally:
        os.umask(old)
    os.chmod(p, SOCKET_MODE)
    sock.listen(64)
    return sock


# --------------------------------------------------------------------------- paths
def server_path(experiment: str, run_dir: str | os.PathLike, environ: Mapping[str, str] | None = None) -> Path:
    """Where the daemon puts its socket: ``$RUNTIME_DIRECTORY/<experiment>.sock`` (systemd's
    RuntimeDirectory=), else ``/run/rtctl/<experiment>.sock`` if that folder is writable,
    else ``<run_dir>/status.sock``."""
    env = os.environ if environ is None else environ
    name = "".join(ch if ch.isalnum() or ch in "-_." else "_" for ch in experiment) or "rtctl"
    rt = env.get("RUNTIME_DIRECTORY", "").split(":")[0]
    if rt:
        return Path(rt) / f"{name}.sock"
    base = Path(env.get("RTCTL_RUNTIME_DIR") or RUNTIME_DIR)
    if base.is_dir() and os.access(base, os.W_OK | os.X_OK):
        return base / f"{name}.sock"
    return Path(run_dir) / "status.sock"


def default_socket(environ: Mapping[str, str] | None = None) -> Path:
    """The socket ``rtctl status`` uses without ``--socket``: the one ``*.sock`` in
    ``$RTCTL_RUNTIME_DIR`` (default /run/rtctl). With several, the one a daemon answers on.
    Raises :class:`StatusUnavailable` with the reason otherwise."""
    env = os.environ if environ is None else environ
    base = Path(env.get("RTCTL_RUNTIME_DIR") or RUNTIME_DIR)
    try:
        socks = sorted(p for p in base.glob("*.sock") if stat.S_ISSOCK(p.lstat().st_mode))
    except OSError as exc:
        raise StatusUnavailable(f"no daemon: cannot read {base}: {exc.strerror or exc}") from None
    if not socks:
        raise StatusUnavailable(f"no daemon: no status socket in {base} (give --socket PATH)")
    if len(socks) == 1:
        return socks[0]
    live = [p for p in socks if _alive(p)]
    if len(live) == 1:
        return live[0]
    which = live or socks
    raise StatusUnavailable(f"{len(which)} {'daemons' if live else 'sockets'} in {base} "
                            f"({', '.join(p.name for p in which)}): give --socket PATH")


# --------------------------------------------------------------------------- client
_EXPONENT = re.compile(r"[-+]?(\d+\.?\d*|\.\d+)[eE][-+]?\d+")


def parse_assignment(text: str) -> tuple[str, Any]:
    """``KEY=VALUE`` as ``rtctl set`` (and the panel's tuning form) takes it: the value read as a YAML scalar (``0.5``,
    ``true``, ``4.5 kgf/cm2 gauge``), as the file would give it. Raises ValueError."""
    import yaml

    key, sep, raw = text.partition("=")
    key = key.strip()
    if not sep or not key:
        raise ValueError(f"{text!r}: give KEY=VALUE (e.g. isolation.skyhook_damping_ratio=0.5)")
    try:
        value = yaml.safe_load(raw) if raw.strip() else None
    except yaml.YAMLError:
        value = raw
    if isinstance(value, str) and _EXPONENT.fullmatch(value.strip()):
        value = float(value)                 # 1e300: a number in YAML 1.2 and JSON (1.1 wants 1.0e+300)
    if isinstance(value, (dict, list)):
        raise ValueError(f"{key}: give one value, not a {type(value).__name__}")
    return key, value


def set_line(changes: dict, *, dry_run: bool = False, client: str = "cli", take_over: bool = False) -> bytes:
    """The ``set`` request of one group of changes (``rtctl set``, the panel's form): the
    daemon's tuner checks it (:meth:`rtctl.tuning.Tuner.set`)."""
    return b"set " + json.dumps({"changes": changes, "dry_run": bool(dry_run), "client": str(client),
                                 "take_over": bool(take_over)}).encode() + b"\n"


def query(path: str | os.PathLike, timeout: float = 2.0) -> dict:
    """Ask the daemon at ``path`` for its status; the decoded JSON reply.

    Raises :class:`StatusUnavailable` when nothing answers there, :class:`StatusError`
    when the daemon answers with an error, a refusal (over the reads' rate limit even after
    the wait it asked) or not with JSON.
    """
    reply = request(path, b"status\n", timeout)
    if "refused" in reply:
        raise StatusError(f"{path}: {reply['refused']}")
    if not isinstance(reply.get("state"), str):
        raise StatusError(f"{path}: the reply has no 'state': not an rtctl daemon's status")
    return reply


def request(path: str | os.PathLike, line: bytes, timeout: float = 2.0) -> dict:
    """One request ``line`` (newline included) to the daemon at ``path``; the decoded JSON
    reply (``status``, ``get``, ``set ...``). A read the daemon refused over its rate limit
    is asked again once after the wait the refusal says (``retry_after_s``), if that fits in
    ``timeout``; a write never is (its refusal is the reply). Raises as :func:`query`."""
    deadline = time.monotonic() + timeout
    reply = _request(path, line, timeout)
    wait = reply.get("retry_after_s") if "refused" in reply else None
    if isinstance(wait, (int, float)) and line.split(b" ", 1)[0].strip().decode("ascii", "replace") not in WRITES and \
            0 <= wait < deadline - time.monotonic() - 0.05:
        time.sleep(wait)
        reply = _request(path, line, max(0.05, deadline - time.monotonic()))
    return reply


def _request(path: str | os.PathLike, line: bytes, timeout: float) -> dict:
    try:
        mode = os.stat(path).st_mode
    except FileNotFoundError:
        raise StatusUnavailable(f"no daemon: {path} does not exist") from None
    except OSError as exc:
        raise StatusUnavailable(f"no daemon at {path}: {exc.strerror or exc}") from None
    if not stat.S_ISSOCK(mode):
        what = "a directory" if stat.S_ISDIR(mode) else "a regular file" if stat.S_ISREG(mode) else "not a socket"
        raise StatusUnavailable(f"{path} is not a daemon's socket ({what}); give --socket the path from "
                                f"the run's events.jsonl (event status_socket)")
    s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    s.settimeout(timeout)
    deadline = time.monotonic() + timeout
    try:
        try:
            while True:
                try:
                    s.connect(os.fspath(path))
                    break
                except BlockingIOError:  # the server's backlog is full for a moment
                    if time.monotonic() >= deadline:
                        raise StatusUnavailable(f"no answer from {path} within {timeout:g} s") from None
                    time.sleep(0.01)
        except FileNotFoundError:
            raise StatusUnavailable(f"no daemon: {path} does not exist") from None
        except ConnectionRefusedError:
            raise StatusUnavailable(f"no daemon listening on {path} (stale socket)") from None
        except PermissionError:
            raise StatusUnavailable(f"{path}: permission denied (join the daemon's group)") from None
        except OSError as exc:
            raise StatusUnavailable(f"no daemon at {path}: {exc.strerror or exc}") from None
        buf = b""
        try:
            try:
                s.sendall(line)
            except (BrokenPipeError, ConnectionResetError):
                pass                                  # closed on us: read what it said, if anything
            while b"\n" not in buf and len(buf) <= MAX_REPLY:
                left = deadline - time.monotonic()   # the whole reply within the timeout, not each chunk
                if left <= 0:
                    raise socket.timeout
                s.settimeout(left)
                try:
                    chunk = s.recv(65536)
                except ConnectionResetError:
                    break
                if not chunk:
                    break
                buf += chunk
        except socket.timeout:
            raise StatusUnavailable(f"no answer from {path} within {timeout:g} s") from None
        except OSError as exc:
            raise StatusUnavailable(f"{path}: {exc.strerror or exc}") from None
    finally:
        s.close()
    if b"\n" not in buf and len(buf) > MAX_REPLY:
        raise StatusError(f"{path}: the reply is longer than {MAX_REPLY} bytes: not an rtctl daemon")
    if not buf:
        raise StatusError(f"{path}: closed without a reply: not an rtctl daemon, or it is stopping")
    try:
        reply = json.loads(buf.split(b"\n", 1)[0])
    except ValueError:
        raise StatusError(f"{path}: the reply is not JSON ({len(buf)} bytes): not an rtctl daemon") from None
    if not isinstance(reply, dict):
        raise StatusError(f"{path}: the reply is not a JSON object: not an rtctl daemon")
    if "error" in reply:
        raise StatusError(f"{path}: {reply['error']}")
    return reply


# --------------------------------------------------------------------------- rtctl status
def _f(x, fmt: str) -> str:
    return "-" if x is None else format(x, fmt)


def format_status(s: dict) -> str:
    """The human table of ``rtctl status``."""
    lines = [f"experiment {s.get('experiment')} on {s.get('backend')}: {s.get('state')}   "
             f"t {_f(s.get('t_s'), '.3f')} s   tick {s.get('tick')}"]
    f = s.get("fault")
    lines.append("fault: none" if not f else
                 f"fault: {f.get('kind')}: {f.get('cause')} (at {_f(f.get('t_s'), '.3f')} s)")
    d = s.get("degraded")
    if d:
        lines.append(f"degraded: {d.get('kind')}: {d.get('cause')} (at {_f(d.get('t_s'), '.3f')} s); "
                     f"the outer loop is out, the passive strut goes on")
    for h in s.get("held_struts") or []:
        lines.append(f"degraded: strut {h.get('strut')} held (at {_f(h.get('t_s'), '.3f')} s): {h.get('kind')}: "
                     f"{h.get('cause')}; its valves at their work-point command, the platform goes on without it")
    if s.get("active_isolation_ended"):
        lines.append(f"isolation: {s['active_isolation_ended']}: the platform is held passive")
    iso = s.get("isolation")
    if iso:
        stroke = iso.get("stroke_m")
        lines.append(f"isolation: outer loop {iso.get('outer_loop')}   force {_f(iso.get('force_n'), '.1f')} N "
                     f"(demand {_f(iso.get('force_demand_n'), '.1f')} N, saturated {iso.get('force_saturated_ticks')} "
                     f"ticks)   stroke {_f(None if stroke is None else stroke * 1e3, '.2f')} mm")
        if iso.get("struts"):
            mm = lambda v: None if v is None else v * 1e3
            lines.append(f"{'strut':<10} {'stroke mm':>10} {'geophone mm/s':>14} {'force N':>10}  geophone")
            for st in iso["struts"]:
                lines.append(f"{st.get('name'):<10} {_f(mm(st.get('stroke_m')), '10.2f')} "
                             f"{_f(mm(st.get('geophone_m_s')), '14.3f')} {_f(st.get('force_n'), '10.1f')}  "
                             f"{'DROPPED' if st.get('sensor_dropped') else 'in use'}")
    rec = s.get("recording")
    if rec:
        files = rec.get("files") or ["-"]
        free = rec.get("free_gb")
        where = f"{files[-1]}" + (f" ({len(files)} files)" if len(files) > 1 else "") + \
            (f", {free:g} GB free" if free is not None else "")
        if rec.get("mode") == "decimated":
            lines.append(f"recording: DECIMATED since tick {rec.get('decimated_since_tick')} (free space below "
                         f"recording.min_free_gb {_f(rec.get('min_free_gb'), 'g')}): min/max/mean per 0.1 s, "
                         f"{rec.get('decimated_bins')} bins; {where}")
        else:
            lines.append(f"recording: every row, {rec.get('rows_written')} written; {where}")
    p, sp, u = s.get("pressures_pa") or {}, s.get("setpoints_pa") or {}, s.get("commands_v") or {}
    kpa = lambda v: None if v is None else v / 1e3
    lines.append(f"{'chamber':<10} {'pressure kPa abs':>17} {'setpoint kPa abs':>17} {'command V':>10}")
    for n in dict.fromkeys([*p, *sp, *u]):
        lines.append(f"{n:<10} {_f(kpa(p.get(n)), '17.1f')} {_f(kpa(sp.get(n)), '17.1f')} {_f(u.get(n), '10.3f')}")
    lines.append(f"late ticks {s.get('late_ticks')}   overruns {s.get('overruns')}   "
                 f"late samples {s.get('late_samples')}")
    t = s.get("timing") or {}
    if t.get("mpc_steps_due"):
        lines.append(f"MPC steps {t.get('mpc_steps')} of {t.get('mpc_steps_due')} due   late {t.get('mpc_steps_late')}")
    qp = s.get("qp")
    if qp:
        lines.append(f"QP steps {qp.get('steps')}   limit active {qp.get('constrained_steps')}   "
                     f"fallbacks {qp.get('fallbacks')}   largest slack {_f(qp.get('max_slack_pa'), '.0f')} Pa")
    refused = s.get("refusals") or []
    if refused:
        lines.append("refused: " + "; ".join(
            f"{r.get('user')} {r.get('refused')} (" + ", ".join(f"{k} {n}" for k, n in (r.get("by_reason") or {}).items())
            + ")" for r in refused))
    lines.append(f"{'timing us':<14} {'p50':>8} {'p99':>8} {'p99.9':>8} {'max':>8} {'count':>9}")
    for label, key in (("wake latency", "wake_latency_us"), ("compute", "compute_us")):
        h = t.get(key) or {}
        lines.append(f"{label:<14} {_f(h.get('p50'), '8.0f')} {_f(h.get('p99'), '8.0f')} "
                     f"{_f(h.get('p999'), '8.0f')} {_f(h.get('max'), '8.0f')} {h.get('count', 0):>9}")
    return "\n".join(lines)


def format_line(s: dict) -> str:
    """One line of ``rtctl status --follow`` where the output is not a terminal (a log, a
    pipe): ``key=value`` fields, space-separated, the same ones on every line."""
    kpa = lambda v: "-" if v is None or not math.isfinite(v) else f"{v / 1e3:.1f}"
    f, d, t = s.get("fault"), s.get("degraded"), s.get("timing") or {}
    p, sp, u = s.get("pressures_pa") or {}, s.get("setpoints_pa") or {}, s.get("commands_v") or {}
    fields = [time.strftime("%H:%M:%S"), f"t={_f(s.get('t_s'), '.3f')}", f"tick={s.get('tick')}",
              f"state={s.get('state')}"]
    for n in dict.fromkeys([*p, *sp, *u]):
        fields.append(f"{n}={kpa(p.get(n))}/{kpa(sp.get(n))}kPa,{_f(u.get(n), '.3f')}V")
    fields += [f"overruns={s.get('overruns')}", f"missed={s.get('missed_ticks')}",
               f"late_samples={s.get('late_samples')}"]
    if t.get("mpc_steps_due"):
        fields.append(f"mpc={t.get('mpc_steps')}/{t.get('mpc_steps_due')},late={t.get('mpc_steps_late')}")
    iso = s.get("isolation")
    if iso:
        fields.append(f"outer={iso.get('outer_loop')},force={_f(iso.get('force_n'), '.1f')}N,"
                      f"saturated={iso.get('force_saturated_ticks')}")
    rec = s.get("recording")
    if rec:
        fields.append(f"recording={rec.get('mode', 'full')}")
    if d:
        fields.append(f"degraded={d.get('kind')}")
    if s.get("held_struts"):
        fields.append(f"held={','.join(h.get('strut') for h in s['held_struts'])}")
    fields.append("fault=-" if not f else f"fault={f.get('kind')}")
    if f:
        fields.append(f"cause={json.dumps(str(f.get('cause')))}")
    return " ".join(fields)


_HOME_CLEAR = "\x1b[H\x1b[J"          # cursor home, clear to the end of the screen


def follow(path: str | os.PathLike, *, interval_s: float = 1.0, count: int | None = None, timeout_s: float = 2.0,
           out=None, tty: bool | None = None) -> int:
    """``rtctl status --follow``: the status every ``interval_s`` (on a fixed schedule, so
    the refreshes do not drift), redrawn in place on a terminal, one :func:`format_line` per
    refresh otherwise; ``count`` refreshes, else until the daemon goes or Ctrl-C.

    Returns 0 when it stops (counted out, Ctrl-C, or the daemon gone after it had answered:
    a run that ended, said on the last line); 2 with one line on stderr when no daemon
    answers at the start or an answer is not a daemon's status.
    """
    out = sys.stdout if out is None else out
    tty = out.isatty() if tty is None else tty
    shown, last, deadline = 0, None, time.monotonic()
    try:
        while count is None or shown < count:
            try:
                reply = query(path, timeout=timeout_s)
            except StatusUnavailable as exc:
                if last is None:
                    raise
                ended = f"state {last.get('state')} at t {_f(last.get('t_s'), '.3f')} s, tick {last.get('tick')}"
                out.write(f"the daemon at {path} is gone ({exc}); its last status: {ended}\n")
                out.flush()
                return 0
            try:
                text = format_status(reply) if tty else format_line(reply)
            except (AttributeError, KeyError, TypeError, ValueError) as exc:   # some other JSON shape
                raise StatusError(f"{path}: the reply is not an rtctl daemon's status "
                                  f"({exc.__class__.__name__}: {exc})") from None
            if tty:
                text = f"{_HOME_CLEAR}{text}\n\nevery {interval_s:g} s from {path}; Ctrl-C to stop"
            out.write(text + "\n")
            out.flush()
            last, shown = reply, shown + 1
            if count is not None and shown >= count:
                break
            deadline += interval_s
            now = time.monotonic()
            if deadline < now:                       # a slow answer: the next refresh on the schedule
                deadline += math.ceil((now - deadline) / interval_s) * interval_s
            time.sleep(deadline - now)
    except KeyboardInterrupt:
        out.write("\n")
        out.flush()
    except BrokenPipeError:                          # rtctl status -f | head: the reader has had enough
        os.dup2(os.open(os.devnull, os.O_WRONLY), out.fileno())   # no second error at exit
    return 0


def add_arguments(parser) -> None:
    """The options of ``rtctl status`` on an argparse (sub)parser."""
    parser.add_argument("--socket", metavar="PATH",
                        help=f"the daemon's status socket (default: the one *.sock in {RUNTIME_DIR})")
    parser.add_argument("--json", action="store_true", help="print the daemon's JSON reply")
    parser.add_argument("--timeout", type=float, default=2.0, metavar="S", help="seconds to wait for the answer")
    parser.add_argument("--follow", "-f", action="store_true",
                        help="refresh until the daemon ends or Ctrl-C: the table in place on a terminal, "
                             "one key=value line per refresh otherwise")
    parser.add_argument("--interval", type=float, default=1.0, metavar="S",
                        help="with --follow: seconds between refreshes (default 1, at least 0.05)")
    parser.add_argument("--count", type=int, metavar="N", help="with --follow: stop after N refreshes")


def status_main(args) -> int:
    """``rtctl status [--socket PATH] [--json] [--follow [--interval S] [--count N]]``: 0 and
    the table (or JSON, or the followed refreshes); 2 and one line on stderr when no daemon
    answers or an option is out of range."""
    follow_, interval, count = getattr(args, "follow", False), getattr(args, "interval", 1.0), getattr(args, "count", None)
    if follow_ or count is not None or interval != 1.0:
        problem = ("--interval and --count go with --follow" if not follow_ else
                   "--follow prints tables or lines, not --json" if getattr(args, "json", False) else
                   f"--interval {interval:g}: give at least 0.05 s" if not interval >= 0.05 else
                   f"--count {count}: give at least 1" if count is not None and count < 1 else None)
        if problem:
            print(f"rtctl status: {problem}", file=sys.stderr)
            return 2
    try:
        path = Path(args.socket) if getattr(args, "socket", None) else default_socket()
        if follow_:
            return follow(path, interval_s=interval, count=count, timeout_s=getattr(args, "timeout", 2.0))
        reply = query(path, timeout=getattr(args, "timeout", 2.0))
    except StatusError as exc:
        print(f"rtctl: {exc}", file=sys.stderr)
        return 2
    if getattr(args, "json", False):
        print(json.dumps(reply, indent=2))
    else:
        try:
            table = format_status(reply)
        except (AttributeError, KeyError, TypeError, ValueError) as exc:  # a reply of some other JSON shape
            print(f"rtctl: {path}: the reply is not an rtctl daemon's status ({exc.__class__.__name__}: {exc})",
                  file=sys.stderr)
            return 2
        print(table)
    return 0

"""Who may act on a running rtctl, and how often (issue 25: LinuxCNC HAL's and LabVIEW DSC's
rule that a watcher only watches).

The status socket's group may watch (``status``, ``get``, ``captures``). A write, i.e. a
request that changes the running controller or costs it work or disk (``set``, its dry run,
``capture`` armed or stopped), needs the daemon's own user or the rig config's
``tuning.group``: :func:`write_refusal` is the one home of that check, judged from the peer's
credentials as the kernel took them at ``connect()`` (``SO_PEERCRED``, ``SO_PEERGROUPS``,
:class:`rtctl.runtime.status.Peer`), never from a pid looked up later.

Every write is rate-limited per uid (:class:`Limits`, a token bucket of :data:`BURST`
requests refilled at :data:`RATE_PER_S`): past it the request is refused at once by the
status thread, before any parsing or validation. Refusals are recorded per uid in windows of
:data:`WINDOW_S`: the first :data:`IN_FULL` of a window each (their values cut to
:data:`VALUE_CHARS`), the rest summed into one record ("refused 312 times in 10 s"), so that a
flood costs the daemon bounded work and bounded disk. Not real-time: the status server's
threads and the main thread.
"""

from __future__ import annotations

import os
import pwd
import grp
import threading
import time
from typing import Any, Callable

__all__ = ["user_name", "write_refusal", "bounded", "cut", "Limits", "RATE_PER_S", "BURST", "WINDOW_S", "IN_FULL",
           "VALUE_CHARS", "REASON_CHARS", "WRITES"]

RATE_PER_S = 5.0          # writes per second per uid, sustained
BURST = 20                # writes a uid may make at once
WINDOW_S = 10.0           # refusals of a uid are summed over this window
IN_FULL = 5               # of a window's refusals, recorded each (the rest summed)
VALUE_CHARS = 200         # a recorded value's text at most (a key's: KEY_CHARS)
KEY_CHARS = 100
KEYS = 32                 # keys of one refused group recorded at most
REASON_CHARS = 400        # a recorded reason's
#: the status socket's requests that are writes (rate-limited, checked by write_refusal)
WRITES = ("set", "capture")


def user_name(uid: int) -> str:
    """The user name of ``uid`` (its number when it has none): the one lookup of the
    status socket's peers (:attr:`rtctl.runtime.status.Peer.user`) and of the refusals."""
    try:
        return pwd.getpwuid(uid).pw_name
    except KeyError:
        return str(uid)


def write_refusal(peer, group: str | None, act: str) -> str | None:
    """None when ``peer`` may write (the daemon's own user, or a member of ``group``, the rig
    config's ``tuning.group``); else one line saying who may not ``act`` and who may."""
    if peer.uid == os.geteuid():
        return None
    if group is not None:
        try:
            gid = grp.getgrnam(group).gr_gid
        except KeyError:
            gid = None
        if gid is not None and gid in peer.groups():
            return None
    allowed = f"the daemon's user ({user_name(os.geteuid())})" + (f" or group {group}" if group else "")
    return (f"user {peer.user} (uid {peer.uid}) may observe but not {act}: that needs {allowed} "
            f"(rig config tuning.group)")


def cut(value: Any, n: int = VALUE_CHARS) -> Any:
    """``value`` as recorded: scalars as they are, a text longer than ``n`` characters (or
    anything else, as its repr) cut to ``n`` with its length said."""
    if value is None or isinstance(value, (bool, int, float)):
        return value
    text = value if isinstance(value, str) else repr(value)
    return text if len(text) <= n else f"{text[:n]}... ({len(text)} characters)"


def bounded(changes: dict) -> dict:
    """A group of changes as recorded: at most :data:`KEYS` keys, each key and value cut."""
    out = {cut(str(k), KEY_CHARS): v for k, v in list(changes.items())[:KEYS]}
    if len(changes) > KEYS:
        out[f"... {len(changes) - KEYS} more keys"] = None
    return out


class _Uid:
    __slots__ = ("tokens", "filled", "start", "in_full", "summed", "what", "last")

    def __init__(self, now: float) -> None:
        self.tokens, self.filled = float(BURST), now
        self.start, self.in_full, self.summed, self.what, self.last = None, 0, 0, {}, None


class Limits:
    """The writes' rate limit and the refusals' record, per uid.

    ``summary(rec)`` is called with one record per uid and window that had refusals past the
    first :data:`IN_FULL`: ``{"uid", "user", "refused_times", "refused_in_s", "refused_from_utc",
    "refused_requests": {what: count}, "reason"}`` (the last reason, cut). Thread-safe; the
    callback runs outside the lock.
    """

    def __init__(self, summary: Callable[[dict], None], *, rate_per_s: float = RATE_PER_S, burst: int = BURST,
                 window_s: float = WINDOW_S, in_full: int = IN_FULL, clock: Callable[[], float] = time.monotonic):
        self.summary, self.rate_per_s, self.burst = summary, rate_per_s, burst
        self.window_s, self.in_full, self.clock = window_s, in_full, clock
        self._uids: dict[int, _Uid] = {}
        self._lock = threading.Lock()

    def _of(self, uid: int, now: float) -> _Uid:
        u = self._uids.get(uid)
        if u is None:
            u = self._uids[uid] = _Uid(now)
        return u

    def admit(self, peer, what: str) -> str | None:
        """None when ``peer`` may make one more write now; else the refusal (one line, counted
        in the uid's window, never recorded alone). Cheap: no parsing, no I/O."""
        now = self.clock()
        with self._lock:
            u = self._of(peer.uid, now)
            u.tokens = min(float(self.burst), u.tokens + (now - u.filled) * self.rate_per_s)
            u.filled = now
            if u.tokens >= 1.0:
                u.tokens -= 1.0
                return None
            wait = (1.0 - u.tokens) / self.rate_per_s
        why = (f"rtctl {what}: too many requests from user {peer.user} (uid {peer.uid}): at most {self.burst} "
               f"at once and {self.rate_per_s:g} per s (the daemon's rate limit); try again in {wait:.1f} s")
        self.refused(peer, what, why, summed=True)
        return why

    def refused(self, peer, what: str, reason: str, summed: bool = False) -> bool:
        """Count a refusal of ``peer``'s; True when it is to be recorded in full (one of the
        first :data:`IN_FULL` of its uid's window), False when it is summed (``summed``: always)."""
        now, due = self.clock(), None
        with self._lock:
            u = self._of(peer.uid, now)
            if u.start is not None and now - u.start >= self.window_s:
                due = self._close(peer.uid, u, now)
            if u.start is None:
                u.start = now
            if not summed and u.in_full < self.in_full:
                u.in_full += 1
                full = True
            else:
                u.summed += 1
                u.what[what] = u.what.get(what, 0) + 1
                u.last = reason
                full = False
        if due is not None:
            self.summary(due)
        return full

    def flush(self, final: bool = False) -> None:
        """The summaries of the windows that ended (``final``: of every window, at the run's
        end). The main thread calls it now and then."""
        now = self.clock()
        with self._lock:
            due = [self._close(uid, u, now) for uid, u in self._uids.items()
                   if u.start is not None and (final or now - u.start >= self.window_s)]
        for rec in due:
            if rec is not None:
                self.summary(rec)

    def _close(self, uid: int, u: _Uid, now: float) -> dict | None:
        """The window's summary (None: nothing summed), the window reset. Under the lock."""
        rec = None
        if u.summed:
            span = min(self.window_s, now - u.start)
            since = time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime(time.time() - (now - u.start)))
            rec = {"uid": uid, "user": user_name(uid), "refused_times": u.summed, "refused_in_s": round(span, 3),
                   "refused_from_utc": since, "refused_requests": dict(u.what),
                   "reason": cut(f"refused {u.summed} times in {span:.0f} s (past the {self.in_full} recorded "
                                 f"each); the last: {u.last}", REASON_CHARS)}
        u.start, u.in_full, u.summed, u.what, u.last = None, 0, 0, {}, None
        return rec

"""sd_notify: the exact datagrams, to a socket the test binds itself (no systemd anywhere)."""

import os
import socket
import tempfile
import threading
import time
import uuid
from types import SimpleNamespace

import pytest

from rtctl.runtime.notify import Notifier, NotifyThread, status_line


@pytest.fixture
def path_socket():
    """A datagram socket bound at a short filesystem path (sun_path holds 107 bytes)."""
    d = tempfile.mkdtemp(prefix="rtctl-n-", dir="/tmp")
    p = os.path.join(d, "notify")
    s = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    s.bind(p)
    s.settimeout(2.0)
    yield p, s
    s.close()
    os.unlink(p)
    os.rmdir(d)


@pytest.fixture
def abstract_socket():
    name = f"rtctl-test-{os.getpid()}-{uuid.uuid4().hex[:8]}"
    s = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    s.bind("\0" + name)
    s.settimeout(2.0)
    yield "@" + name, s
    s.close()


def drain(s: socket.socket, wait_s: float = 0.0) -> list[bytes]:
    """Every datagram queued now (and arriving within wait_s)."""
    out, end = [], time.monotonic() + wait_s
    s.settimeout(0.01)
    while True:
        try:
            out.append(s.recv(4096))
        except socket.timeout:
            if time.monotonic() >= end:
                break
    s.settimeout(2.0)
    return out


@pytest.mark.parametrize("which", ["path_socket", "abstract_socket"])
def test_each_message_is_one_exact_datagram(which, request):
    address, s = request.getfixturevalue(which)
    n = Notifier.from_env({"NOTIFY_SOCKET": address})
    assert n.enabled
    assert n.ready() and s.recv(4096) == b"READY=1"
    assert n.status("running  upper 533.0/533.0 kPa") and s.recv(4096) == b"STATUS=running  upper 533.0/533.0 kPa"
    assert n.status("two\nlines") and s.recv(4096) == b"STATUS=two lines"   # STATUS is one line
    assert n.watchdog() and s.recv(4096) == b"WATCHDOG=1"
    assert n.stopping() and s.recv(4096) == b"STOPPING=1"
    assert n.send("READY=1", "STATUS=up") and s.recv(4096) == b"READY=1\nSTATUS=up"
    assert (n.sent, n.failures) == (6, 0)
    n.close()


def test_without_notify_socket_everything_is_a_silent_no_op():
    n = Notifier.from_env({})
    assert not n.enabled
    assert n.ready() is False and n.watchdog() is False and n.status("x") is False and n.stopping() is False
    assert (n.sent, n.failures) == (0, 0)
    assert n.watchdog_interval() is None


def test_a_send_failure_is_counted_never_raised(tmp_path):
    n = Notifier(str(tmp_path / "nobody-listens"))
    assert n.enabled
    assert n.ready() is False and n.watchdog() is False
    assert n.failures == 2 and n.sent == 0
    assert "FileNotFoundError" in n.last_error or "ConnectionRefused" in n.last_error


def test_a_relative_or_unknown_address_is_refused_like_sd_notify():
    n = Notifier("relative/sock")
    assert not n.enabled and "absolute" in n.last_error
    assert n.ready() is False


@pytest.mark.parametrize("usec, pid, expected", [
    ("2000000", None, 1.0),
    ("2000000", "self", 1.0),
    ("2000000", "other", None),     # the watchdog is meant for another process
    ("500000", None, 0.25),
    (None, None, None),
    ("0", None, None),
    ("soon", None, None),
    ("2000000", "garbage", None),
])
def test_watchdog_interval_is_half_of_watchdog_usec(usec, pid, expected):
    env = {"NOTIFY_SOCKET": "@x"}
    if usec is not None:
        env["WATCHDOG_USEC"] = usec
    if pid is not None:
        env["WATCHDOG_PID"] = {"self": str(os.getpid()), "other": str(os.getpid() + 1)}.get(pid, pid)
    assert Notifier.from_env(env).watchdog_interval() == expected


def test_from_env_can_hide_the_variables_from_child_processes(monkeypatch):
    monkeypatch.setenv("NOTIFY_SOCKET", "@rtctl-x")
    monkeypatch.setenv("WATCHDOG_USEC", "2000000")
    monkeypatch.setenv("WATCHDOG_PID", str(os.getpid()))
    n = Notifier.from_env(unset=True)
    assert n.enabled and n.watchdog_interval() == 1.0
    assert not {"NOTIFY_SOCKET", "WATCHDOG_USEC", "WATCHDOG_PID"} & set(os.environ)


# --------------------------------------------------------------------------- NotifyThread
class FakeLoop:
    """What NotifyThread reads: ``tick`` and ``safety.state`` (plus the status text's fields).

    ``advance()`` starts a ticker thread (1 kHz-ish), ``freeze()`` stops it: a stalled loop.
    """

    def __init__(self) -> None:
        self.tick = 0
        self.period = 0.001
        self.missed_ticks = 0
        self.safety = SimpleNamespace(state="starting", fault=None)
        self.controller = SimpleNamespace(names=["upper", "lower"], setpoint_pa=[533000.0, 533000.0])
        self.last_sample = SimpleNamespace(pressures_pa=[532900.0, 533100.0])
        self._go = threading.Event()
        self._quit = threading.Event()
        threading.Thread(target=self._run, daemon=True).start()

    def _run(self) -> None:
        while not self._quit.is_set():
            if self._go.wait(0.01):
                self.tick += 1
                time.sleep(0.001)

    def advance(self) -> None:
        self._go.set()

    def freeze(self) -> None:
        self._go.clear()

    def close(self) -> None:
        self._quit.set()


@pytest.fixture
def fake_loop():
    loop = FakeLoop()
    yield loop
    loop.close()


def _thread(address, loop, *, wd_usec=200_000, status_period_s=0.3):
    n = Notifier.from_env({"NOTIFY_SOCKET": address, "WATCHDOG_USEC": str(wd_usec)})
    t = NotifyThread(loop, n, status_period_s=status_period_s, poll_s=0.01)
    t.start()
    return t


def test_ready_once_pings_while_ticking_none_when_stalled_stopping_on_stop(path_socket, fake_loop):
    address, s = path_socket
    t = _thread(address, fake_loop)           # watchdog interval 0.1 s
    try:
        fake_loop.advance()
        got = drain(s, 0.3)
        assert got == [], "nothing before the loop's state is running"
        fake_loop.safety.state = "running"
        got = drain(s, 0.75)
        assert got[0] == b"READY=1" and got.count(b"READY=1") == 1
        assert got[1].startswith(b"STATUS=running")
        pings = got.count(b"WATCHDOG=1")
        assert 3 <= pings <= 9, got
        assert any(g.startswith(b"STATUS=") for g in got[2:]), "STATUS every status_period_s"

        fake_loop.freeze()                    # the loop stalls: at most the ping in flight, then none
        drain(s, 0.25)
        stalled = drain(s, 0.6)
        assert b"WATCHDOG=1" not in stalled, stalled
        assert any(g.startswith(b"STATUS=running") for g in stalled), "status goes on, pings do not"

        fake_loop.advance()                   # ticking again: pings again (systemd decides the rest)
        assert b"WATCHDOG=1" in drain(s, 0.4)
    finally:
        t.stop()
    after = drain(s, 0.1)
    assert after.count(b"STOPPING=1") == 1
    assert b"READY=1" not in after
    assert not t.is_alive()


def test_no_ping_once_faulted_and_stopping_sent_once(abstract_socket, fake_loop):
    address, s = abstract_socket
    t = _thread(address, fake_loop)
    try:
        fake_loop.advance()
        fake_loop.safety.state = "running"
        assert b"WATCHDOG=1" in drain(s, 0.4)
        fake_loop.safety.state = "venting"    # a fault: the loop vents (its tick still advances)
        fake_loop.safety.fault = SimpleNamespace(kind="over_pressure", cause="upper: 700000 Pa abs > max")
        first = drain(s, 0.15)
        assert b"STOPPING=1" in first
        seq = first + drain(s, 0.6)
        assert b"WATCHDOG=1" not in seq[seq.index(b"STOPPING=1"):], seq
        assert any(b"fault over_pressure" in g for g in seq)
    finally:
        t.stop()
    assert (seq + drain(s, 0.1)).count(b"STOPPING=1") == 1


@pytest.mark.parametrize("first", ["running", "degraded"])
def test_a_degraded_run_stays_healthy_for_systemd(path_socket, fake_loop, first):
    """A run that lost the outer loop's payload sensor goes on: READY (even if it degrades while
    still starting), pings while it ticks, no STOPPING; systemd's watchdog must not kill it."""
    address, s = path_socket
    t = _thread(address, fake_loop)
    try:
        fake_loop.advance()
        fake_loop.safety.state = first
        got = drain(s, 0.4)
        fake_loop.safety.state = "degraded"
        got += drain(s, 0.6)
        assert got.count(b"READY=1") == 1 and b"STOPPING=1" not in got, got
        after = got[got.index(b"READY=1"):]
        assert after.count(b"WATCHDOG=1") >= 5, got
        assert any(g.startswith(b"STATUS=degraded") for g in got), got
    finally:
        t.stop()
    assert drain(s, 0.1).count(b"STOPPING=1") == 1


def test_a_fault_before_running_never_says_ready(path_socket, fake_loop):
    address, s = path_socket
    t = _thread(address, fake_loop)
    fake_loop.safety.state = "venting"
    got = drain(s, 0.3)
    t.stop()
    got += drain(s, 0.05)
    assert b"READY=1" not in got and got.count(b"STOPPING=1") == 1


def test_without_a_socket_the_thread_does_nothing(fake_loop):
    t = NotifyThread(fake_loop, Notifier.from_env({}), poll_s=0.01)
    t.start()
    fake_loop.safety.state = "running"
    time.sleep(0.05)
    t.stop()
    assert not t.is_alive() and t.notifier.sent == 0


def test_without_watchdog_usec_no_pings(path_socket, fake_loop):
    address, s = path_socket
    n = Notifier.from_env({"NOTIFY_SOCKET": address})
    t = NotifyThread(fake_loop, n, status_period_s=0.1, poll_s=0.01)
    t.start()
    fake_loop.advance()
    fake_loop.safety.state = "running"
    got = drain(s, 0.4)
    t.stop()
    assert got[0] == b"READY=1" and b"WATCHDOG=1" not in got


def test_status_line_names_state_pressures_setpoints_and_late_ticks(fake_loop):
    fake_loop.safety.state = "running"
    fake_loop.tick, fake_loop.missed_ticks = 12345, 3
    line = status_line(fake_loop)
    assert line == "running t=12.3s  upper 532.9/533.0 kPa  lower 533.1/533.0 kPa  late 3"
    fake_loop.last_sample = None
    assert status_line(fake_loop) == "running t=12.3s  late 3"

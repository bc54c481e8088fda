"""``rtctl status --follow``: the view for an SSH session without a browser. A table redrawn
in place on a terminal, one key=value line per refresh otherwise, until the daemon ends."""

import itertools
import os
import pty
import select
import subprocess
import sys
import tempfile
import threading
import time

import pytest

from rtctl.runtime.status import StatusServer
from test_status import SNAP


@pytest.fixture
def counting(tmp_path):
    """A status server whose tick advances by 100 at each request, and its socket path."""
    d = tempfile.mkdtemp(prefix="rtctl-f-", dir="/tmp")   # short: sun_path holds 107 bytes
    n = itertools.count()
    lock = threading.Lock()

    def snapshot():
        with lock:
            k = next(n)
        return {**SNAP, "tick": 1500 + 100 * k, "t_s": 1.5 + 0.1 * k}

    srv = StatusServer(os.path.join(d, "f.sock"), snapshot, client_timeout_s=0.5)
    srv.start()
    yield srv
    srv.close()
    os.rmdir(d)


def status(*args, timeout=30):
    return subprocess.run([sys.executable, "-m", "rtctl", "status", *args], capture_output=True, text=True,
                          timeout=timeout)


def test_follow_prints_one_line_per_refresh_with_the_same_fields_each_time(counting):
    t0 = time.monotonic()
    p = status("--socket", str(counting.path), "--follow", "--interval", "0.2", "--count", "4")
    took = time.monotonic() - t0
    assert p.returncode == 0, p.stderr
    lines = p.stdout.splitlines()
    assert len(lines) == 4, p.stdout
    fields = [dict(f.split("=", 1) for f in line.split()[1:]) for line in lines]
    assert [int(f["tick"]) for f in fields] == [1500, 1600, 1700, 1800]       # a new answer each refresh
    assert all(f.keys() == fields[0].keys() for f in fields)
    assert fields[0]["state"] == "running" and fields[0]["fault"] == "-"
    assert fields[0]["upper"] == "533.0/533.0kPa,6.020V" and fields[0]["lower"] == "-/533.0kPa,6.000V"
    assert took >= 0.6                                                          # three intervals waited


def test_follow_redraws_the_table_in_place_on_a_terminal(counting):
    pid, fd = pty.fork()
    if pid == 0:                                                                # the child: rtctl on the tty
        os.execv(sys.executable, [sys.executable, "-m", "rtctl", "status", "--socket", str(counting.path),
                                  "--follow", "--interval", "0.1", "--count", "3"])
    out = b""
    deadline = time.monotonic() + 30
    while time.monotonic() < deadline:
        r, _, _ = select.select([fd], [], [], 1.0)
        if r:
            try:
                chunk = os.read(fd, 65536)
            except OSError:                                                     # EIO: the child closed the tty
                break
            if not chunk:
                break
            out += chunk
    _, st = os.waitpid(pid, 0)
    os.close(fd)
    assert os.waitstatus_to_exitcode(st) == 0
    text = out.decode()
    frames = text.split("\x1b[H\x1b[J")[1:]                                     # cursor home, clear: one a frame
    assert len(frames) == 3, text
    assert all("chamber" in f and "pressure kPa abs" in f and "Ctrl-C to stop" in f for f in frames)
    assert ["tick 1500" in frames[0], "tick 1600" in frames[1], "tick 1700" in frames[2]] == [True] * 3


def test_follow_ends_0_with_the_last_status_when_the_daemon_goes(counting):
    proc = subprocess.Popen([sys.executable, "-m", "rtctl", "status", "--socket", str(counting.path), "--follow",
                             "--interval", "0.1"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        first = proc.stdout.readline()
        assert "state=running" in first
        counting.close()                                                        # the daemon ends
        out, err = proc.communicate(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == 0, err
    last = out.splitlines()[-1]
    assert last.startswith(f"the daemon at {counting.path} is gone") and "its last status: state running" in last


BAD_FOLLOW = [
    (["--follow", "--interval", "0.01"], "--interval 0.01: give at least 0.05 s"),
    (["--follow", "--count", "0"], "--count 0: give at least 1"),
    (["--count", "3"], "--interval and --count go with --follow"),
    (["--follow", "--json"], "--follow prints tables or lines, not --json"),
]


@pytest.mark.parametrize("args, says", BAD_FOLLOW)
def test_bad_follow_options_are_one_line_exit_2(counting, args, says, cli):
    """A bad --follow option: exit 2, nothing on stdout, one line saying what is allowed (the
    first as the process ``python -m rtctl status``, the others through its main() here)."""
    if args == BAD_FOLLOW[0][0]:
        p = status("--socket", str(counting.path), *args)
    else:
        p = cli("status", "--socket", counting.path, *args)
    assert p.returncode == 2 and p.stdout == ""
    assert p.stderr.strip().splitlines() == [f"rtctl status: {says}"]


def test_follow_with_no_daemon_is_one_line_exit_2(tmp_path):
    p = status("--socket", str(tmp_path / "none.sock"), "--follow", "--count", "2")
    assert p.returncode == 2 and p.stdout == "" and len(p.stderr.strip().splitlines()) == 1
    assert "Traceback" not in p.stderr

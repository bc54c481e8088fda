"""rtctl run as systemd runs it: the notify socket, a stalled loop, SIGINT, the status socket.

The notify socket is one the test binds itself (no systemd manager is started).
"""

import concurrent.futures as cf
import json
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

from conftest import read_or_empty, signal_after, signal_at, start_run, wait_for
from rtctl.runtime.record import controlled, read_run_data

ROOT = Path(__file__).resolve().parents[1]
SIM = ROOT / "config" / "sim.yaml"


def experiment(tmp_path: Path, extra: str = "", duration: str = "hold") -> Path:
    path = tmp_path / "exp.yaml"
    path.write_text(f"kind: experiment\nrig: {SIM}\nname: daemon\nduration_s: {duration}\n"
                    "setpoints:\n  all:\n    - hold: {duration_s: 1}\n    - step: {to: 4.5 kgf/cm2 gauge, "
                    "duration_s: 1}\n" + extra)
    return path


def start(tmp_path: Path, exp: Path, env: dict | None = None) -> tuple[subprocess.Popen, Path]:
    out = tmp_path / "run"
    return start_run(out, "--sim", "--experiment", str(exp), env=env), out


@pytest.fixture
def notify_socket(tmp_path):
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    path = tmp_path / "notify.sock"
    sock.bind(str(path))
    sock.settimeout(0.2)
    yield sock, path
    sock.close()


def drain(sock, proc: subprocess.Popen, timeout_s: float = 60.0) -> list[tuple[float, str]]:
    """The notifications (time received, text) until the process has exited and the socket
    holds no more: not a fixed time, which a slow start-up would cut short."""
    got = []
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        exited = proc.poll() is not None
        try:
            got.append((time.monotonic(), sock.recv(4096).decode()))
        except socket.timeout:         # 0.2 s without one
            if exited:
                break
    return got


@pytest.mark.slow                  # a real-time daemon: the slow set, one test at a time (.ci/run)
def test_notify_ready_watchdog_while_healthy_none_after_a_stall_then_stopping(tmp_path, notify_socket):
    sock, path = notify_socket
    # The read blocks for 3 s at t = 2.5 s: the loop stalls, the supervisor vents and ends it.
    exp = experiment(tmp_path, "faults:\n  - {kind: read_block, at_s: 2.5, block_s: 3.0}\n")
    proc, out = start(tmp_path, exp, {"NOTIFY_SOCKET": str(path), "WATCHDOG_USEC": "400000"})
    try:
        msgs = drain(sock, proc)
        proc.wait(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 3, proc.stderr.read()[-2000:]
    texts = [m for _, m in msgs]
    assert texts.count("READY=1") == 1
    ready_at = next(t for t, m in msgs if m == "READY=1")
    pings = [t for t, m in msgs if m == "WATCHDOG=1"]
    stopping = [t for t, m in msgs if m == "STOPPING=1"]
    assert len(pings) >= 6, texts                   # every 0.2 s for ~2.5 s while healthy
    assert all(t > ready_at for t in pings)
    assert len(stopping) == 1 and stopping[0] > pings[-1]
    # No ping once the loop stalled (at most one poll, 0.1 s, after it): the supervisor
    # trips 0.2 s into the stall, so the last ping is well before STOPPING.
    assert stopping[0] - pings[-1] >= 0.05
    assert any(m.startswith("STATUS=") and "running" in m for m in texts)
    s = json.loads((out / "summary.json").read_text())
    assert s["end_reason"] == "fault" and s["faults"][0]["kind"] == "stall"
    assert "stalled" in s["faults"][0]["cause"]
    assert s["final_commands_v"] == [0.0, 0.0]          # vented by the supervisor
    assert len(read_run_data(out / "data.tdms")["t_s"]) >= 2000   # the data before the stall is kept


def test_sigint_vents_and_exits_0(tmp_path):
    proc, out = start(tmp_path, experiment(tmp_path))
    signal_after(proc, out, 1.0, signal.SIGINT)
    assert proc.returncode == 0
    s = json.loads((out / "summary.json").read_text())
    assert s["end_reason"] == "signal" and s["final_state"] == "vented"
    assert any("SIGINT" in t["cause"] for t in s["transitions"])
    assert s["rows"] == len(read_run_data(out / "data.tdms")["t_s"])


@pytest.mark.slow                  # a real-time daemon: the slow set, one test at a time (.ci/run)
def test_status_of_a_running_daemon(tmp_path):
    proc, out = start(tmp_path, experiment(tmp_path))
    try:
        assert wait_for(lambda: (out / "events.jsonl").exists() and "status_socket" in (out / "events.jsonl").read_text())
        event = next(json.loads(line) for line in (out / "events.jsonl").read_text().splitlines()
                     if '"status_socket"' in line)
        sock_path = event["path"]
        assert oct(os.stat(sock_path).st_mode & 0o777) == "0o660"
        time.sleep(1.0)
        # Its threads carry their names for top -H, ps -L and ftrace; the TDMS writer is a process.
        names = {Path(t, "comm").read_text().strip() for t in Path(f"/proc/{proc.pid}/task").iterdir()}
        assert {"rtctl-loop", "rtctl-status", "rtctl-supervis"} <= names, names
        writers = [p for p in Path("/proc").glob("[0-9]*")
                   if (p / "stat").exists() and f" {proc.pid} " in read_or_empty(p / "stat")
                   and read_or_empty(p / "comm").strip() == "rtctl-writer"]
        assert writers, "no rtctl-writer child process"
        # The loop at SCHED_FIFO 80; its helpers and the writer at loop.helper_priority (1):
        # above every ordinary process, so a busy machine cannot stop one holding the
        # interpreter lock the loop waits for, nor starve the writer (README, bench_panel.py).
        def policy(tid: int) -> tuple[int, int]:
            return os.sched_getscheduler(tid), os.sched_getparam(tid).sched_priority

        threads = {Path(t, "comm").read_text().strip(): int(t.name) for t in Path(f"/proc/{proc.pid}/task").iterdir()}
        assert policy(threads["rtctl-loop"]) == (os.SCHED_FIFO, 80)
        for name in ("rtctl-status", "rtctl-supervis"):
            assert policy(threads[name]) == (os.SCHED_FIFO, 1), name
        assert policy(int(writers[0].name)) == (os.SCHED_FIFO, 1)
        # The design ran in a child: the daemon never mapped scipy (~120 MB locked otherwise).
        maps = Path(f"/proc/{proc.pid}/maps").read_text()
        assert "site-packages/scipy/" not in maps
        q = subprocess.run([sys.executable, "-m", "rtctl", "status", "--socket", sock_path, "--json"],
                           capture_output=True, text=True, timeout=30)
        assert q.returncode == 0, q.stderr
        st = json.loads(q.stdout)
        assert st["state"] == "running" and st["experiment"] == "daemon"
        assert set(st["pressures_pa"]) == {"upper", "lower"}
        human = subprocess.run([sys.executable, "-m", "rtctl", "status", "--socket", sock_path],
                               capture_output=True, text=True, timeout=30)
        assert human.returncode == 0 and "running" in human.stdout
        # --follow, as over SSH: a line a refresh while it runs, then the end, exit 0.
        follow = subprocess.Popen([sys.executable, "-m", "rtctl", "status", "--socket", sock_path, "--follow",
                                   "--interval", "0.2"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        try:
            seen = [follow.stdout.readline() for _ in range(3)]
            proc.send_signal(signal.SIGTERM)
            proc.wait(timeout=60)
            rest, ferr = follow.communicate(timeout=30)
        finally:
            if follow.poll() is None:
                follow.kill()
                follow.wait()
        ticks = [int(line.split(" tick=")[1].split()[0]) for line in seen]
        assert all("state=running" in line for line in seen) and ticks == sorted(set(ticks)), seen
        assert follow.returncode == 0, ferr
        assert rest.splitlines()[-1].startswith(f"the daemon at {sock_path} is gone")
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 0
    gone = subprocess.run([sys.executable, "-m", "rtctl", "status", "--socket", sock_path],
                          capture_output=True, text=True, timeout=30)
    assert gone.returncode == 2 and len(gone.stderr.strip().splitlines()) == 1


@pytest.mark.slow                  # a real-time daemon: the slow set, one test at a time (.ci/run)
def test_end_hold_keeps_holding_after_the_profile_until_stopped_then_vents(tmp_path):
    exp = tmp_path / "exp.yaml"
    exp.write_text(f"kind: experiment\nrig: {SIM}\nname: holdend\nduration_s: 1\nend: hold\n"
                   "setpoints:\n  all:\n    - step: {to: 4.5 kgf/cm2 gauge, duration_s: 1}\n")
    proc, out = start(tmp_path, exp)
    signal_at(proc, out, 3.0)                   # well past the experiment's 1 s: holding
    assert proc.returncode == 0
    s = json.loads((out / "summary.json").read_text())
    assert s["end_reason"] == "completed" and s["final_state"] == "vented"
    d = read_run_data(out / "data.tdms")
    after = (d["t_s"] > 1.5) & controlled(d["state"])
    held = after & (d["state"] == 1)
    assert held.sum() == after.sum() > 1000   # running, every controlled row after the profile's end
    assert abs(d["upper.pressure_pa"][held] - d["upper.setpoint_pa"][held]).mean() < 2000


def _abuse(path: str, stop_at: float) -> int:
    """Garbage, oversized, half-closed and silent clients on the status socket until ``stop_at``."""
    sent = 0
    while time.monotonic() < stop_at:
        for payload, shut, linger in ((b"\x00\xff garbage\n", False, 0.0), (b"s" * (1 << 20), False, 0.0),
                                      (b"stat", True, 0.0), (b"", False, 0.3)):
            s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
            s.settimeout(2.0)
            try:
                s.connect(path)
                if payload:
                    s.sendall(payload)
                if shut:
                    s.shutdown(socket.SHUT_WR)
                time.sleep(linger)
                sent += 1
            except OSError:
                pass
            finally:
                s.close()
    return sent


@pytest.mark.slow                  # a real-time daemon: the slow set, one test at a time (.ci/run)
def test_bad_status_clients_do_not_disturb_the_loop(tmp_path):
    """While four threads feed the socket garbage, 1 MB requests, half-closed and silent
    connections, the loop keeps ticking, status still answers, and the run ends complete."""
    proc, out = start(tmp_path, experiment(tmp_path, duration="4"))
    try:
        assert wait_for(lambda: (out / "events.jsonl").exists() and "status_socket" in (out / "events.jsonl").read_text())
        sock_path = next(json.loads(line) for line in (out / "events.jsonl").read_text().splitlines()
                         if '"status_socket"' in line)["path"]
        stop_at = time.monotonic() + 2.5
        with cf.ThreadPoolExecutor(4) as pool:
            abusers = [pool.submit(_abuse, sock_path, stop_at) for _ in range(4)]
            ticks = []
            for _ in range(2):
                time.sleep(0.8)
                q = subprocess.run([sys.executable, "-m", "rtctl", "status", "--socket", sock_path, "--json",
                                    "--timeout", "10"], capture_output=True, text=True, timeout=60)
                assert q.returncode == 0, q.stderr
                ticks.append(json.loads(q.stdout)["tick"])
            assert sum(a.result() for a in abusers) > 20
        assert ticks[1] > ticks[0] + 300, f"the loop did not advance while the socket was abused: {ticks}"
        _, stderr = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == 0, stderr[-2000:]
    s = json.loads((out / "summary.json").read_text())
    assert s["end_reason"] == "completed" and not s["faults"]
    assert s["rows"] == len(read_run_data(out / "data.tdms")["t_s"])
    tm = s["timing"]
    # Few of the 4000 deadlines missed, few ticks late past the next deadline: generous bounds,
    # as the host alone once took 345 of them (ticks >= 3900 failed then, none to the socket).
    assert tm["missed_ticks"] <= 400 and tm["overruns"] <= 0.05 * tm["ticks"], tm

"""The live tap (#19 item 1): every tick of a running rtctl to subscribers, from the writer
process; decimated by min/max so no spike is lost; a slow subscriber loses blocks (the
sequence numbers say which), a stuck one is dropped, never waited for."""

import json
import os
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import pytest

from conftest import ended, reaped, start_run, wait_for
from rtctl.runtime.record import read_run_data
from rtctl.runtime.status import bind_unix
from rtctl.runtime.tap import FRAME, MAX_SUBSCRIBERS, Subscription, TapError, TapServer

ROOT = Path(__file__).resolve().parents[1]
SIM = ROOT / "config" / "sim.yaml"
COLUMNS = ["t_s", "tick", "state", "upper.pressure_pa", "upper.command_v"]


# --------------------------------------------------------------------------- the server alone
@pytest.fixture
def tap():
    """A TapServer on its own socket, fed synthetic blocks by the test (the writer's part)."""
    d = tempfile.mkdtemp(prefix="rtctl-t-", dir="/tmp")
    path = Path(d) / "x.tap"
    srv = TapServer(bind_unix(path, "tap socket"), path, COLUMNS, period_s=1e-3, block_rows=100, stall_s=1.0,
                    queue_blocks=5)
    srv.start()
    yield srv
    srv.close(flush_s=0.2)
    os.rmdir(d)


def block(seq: int, rows: int = 100) -> np.ndarray:
    k = np.arange(seq * rows, (seq + 1) * rows, dtype=float)
    return np.column_stack([k * 1e-3, k, np.ones(rows), 5e5 + 1e3 * np.sin(k / 7.0), np.cos(k / 3.0)])


def test_every_row_of_every_block_after_the_subscription_in_order(tap):
    tap.publish(block(0))                                   # before it subscribed: not its
    with Subscription(tap.path) as sub:
        assert sub.header["columns"] == COLUMNS and sub.header["kind"] == "rows"
        first = sub.header["next_seq"]
        assert first == 1
        for s in range(1, 6):
            tap.publish(block(s))
        frames = []
        for f in sub:
            frames.append(f)
            if len(frames) == 5:
                break
    assert [f.seq for f in frames] == [1, 2, 3, 4, 5]
    assert np.array_equal(np.concatenate([f.data for f in frames]), np.concatenate([block(s) for s in range(1, 6)]))


def test_min_max_bins_keep_a_one_tick_spike_and_straddle_blocks(tap):
    with Subscription(tap.path, bin_ticks=30, channels=["upper.pressure_pa"]) as sub:
        assert sub.header["columns"] == ["t_s", "tick", "upper.pressure_pa"]
        assert sub.header["kind"] == "minmax" and sub.header["bin_ticks"] == 30
        rows = np.concatenate([block(s) for s in range(3)])
        rows[137, 3] = 9e5                                   # one tick's spike
        for s in range(3):
            tap.publish(rows[100 * s:100 * (s + 1)])
        got = []
        for f in sub:
            got.append(f.data)
            if sum(len(g) for g in got) == 10:               # 300 rows: ten whole bins
                break
    mm = np.concatenate(got)
    want = rows[:, [0, 1, 3]].reshape(10, 30, 3)
    assert np.array_equal(mm[:, 0], want.min(axis=1)) and np.array_equal(mm[:, 1], want.max(axis=1))
    assert mm[4, 1, 2] == 9e5                               # tick 137 is in bin 4 (120..149)


def test_a_subscriber_that_falls_behind_loses_the_oldest_blocks_and_sees_the_gap(tap):
    sub = Subscription(tap.path)
    sub.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
    for s in range(200):                                     # 200 blocks while it reads nothing
        tap.publish(block(s))
    time.sleep(0.3)
    seqs = []
    for f in sub:
        seqs.append(f.seq)
        if f.seq == 199:
            break
    sub.close()
    assert seqs == sorted(seqs) and seqs[-1] == 199
    first = sub.header["next_seq"]                                   # what it subscribed from
    got = [first - 1] + seqs
    assert len(seqs) < 200 and any(b - a > 1 for a, b in zip(got, got[1:]))   # a gap, said by the numbers


def test_a_stuck_subscriber_is_dropped_and_the_others_go_on(tap):
    stuck = Subscription(tap.path)
    stuck.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
    with Subscription(tap.path, bin_ticks=100) as good:
        t0 = time.monotonic()
        n = 0
        while time.monotonic() - t0 < 3.0:                   # the stall limit is 1 s here
            tap.publish(block(n))
            n += 1
            time.sleep(0.01)
        assert len(tap._subs) == 1 and tap.dropped == 1
        tap.publish(block(n))
        last = None
        for f in good:
            last = f.seq
            if f.seq == n:
                break
        assert last == n
    stuck.sock.settimeout(5)
    while stuck.sock.recv(1 << 16):                          # what was in flight, then the end: dropped
        pass
    stuck.close()


def test_the_ninth_subscriber_is_refused_in_one_line(tap):
    subs = [Subscription(tap.path, bin_ticks=10) for _ in range(MAX_SUBSCRIBERS)]
    try:
        with pytest.raises(TapError, match="serves 8 subscribers, all taken"):
            Subscription(tap.path)
    finally:
        for s in subs:
            s.close()
    assert wait_for(lambda: not tap._subs, 5)
    Subscription(tap.path).close()                          # room again


@pytest.mark.parametrize("request_line, says", [
    (b"{\"bin_ticks\": 0}\n", "bin_ticks 0: give an integer 1..100000"),
    (b"{\"bin_ticks\": 2.5}\n", "bin_ticks 2.5: give an integer 1..100000"),
    (b"{\"channels\": [\"upper.presure_pa\"]}\n", "channels 'upper.presure_pa' not recorded; the run records t_s, tick"),
    (b"{\"rate\": 3}\n", "the request's keys are bin_ticks and channels"),
    (b"garbage\n", "the request is one JSON line"),
    (b"x" * 5000, "request longer than 4096 bytes"),
], ids=["bins-0", "bins-float", "unknown-channel", "unknown-key", "garbage", "oversized"])
def test_a_bad_request_gets_one_error_line_and_the_tap_goes_on(tap, request_line, says):
    s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    s.settimeout(5)
    s.connect(str(tap.path))
    s.sendall(request_line)
    reply = b""
    while chunk := s.recv(65536):
        reply += chunk
    s.close()
    assert says in json.loads(reply)["error"] and reply.count(b"\n") == 1
    with Subscription(tap.path) as sub:                      # still serving
        tap.publish(block(0))
        assert next(iter(sub)).data.shape == (100, len(COLUMNS))


def test_silent_and_half_closed_clients_do_not_stay(tap):
    silent = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    silent.connect(str(tap.path))
    half = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    half.connect(str(tap.path))
    half.sendall(b"{}")
    half.shutdown(socket.SHUT_WR)                            # the request without its newline, then EOF
    half.settimeout(5)
    assert json.loads(half.makefile("rb").readline())["kind"] == "rows"   # subscribed all the same
    tap.publish(block(0))
    head = half.recv(FRAME.size, socket.MSG_WAITALL)
    assert FRAME.unpack(head)[0] == b"RTAP"
    assert wait_for(lambda: len(tap._subs) == 1, 5)          # the silent one went after 2 s
    silent.close()
    half.close()


# --------------------------------------------------------------------------- through a run
def experiment(tmp_path: Path) -> Path:
    path = tmp_path / "exp.yaml"
    path.write_text(f"kind: experiment\nrig: {SIM}\nname: tap\nduration_s: 4\n"
                    "setpoints:\n  all:\n    - hold: {duration_s: 1}\n    - step: {to: 4.5 kgf/cm2 gauge, "
                    "duration_s: 3}\n")
    return path


def tap_of(out: Path) -> str:
    assert wait_for(lambda: (out / "events.jsonl").exists() and '"tap_socket"' in (out / "events.jsonl").read_text())
    return next(json.loads(line)["path"] for line in (out / "events.jsonl").read_text().splitlines()
                if '"tap_socket"' in line)


@pytest.mark.slow                  # a real-time daemon: the slow set, one test at a time (.ci/run)
def test_a_real_time_run_taps_every_tick_as_recorded_and_a_killed_subscriber_costs_nothing(tmp_path):
    out = tmp_path / "run"
    with reaped(start_run(out, "--sim", "--experiment", str(experiment(tmp_path)))) as proc:
        path = tap_of(out)
        assert wait_for(lambda: Path(path).with_suffix(".sock").exists())   # made once the loop runs
        q = subprocess.run([sys.executable, "-m", "rtctl", "status", "--socket", str(Path(path).with_suffix(".sock")),
                            "--json", "--timeout", "10"], capture_output=True, text=True, timeout=30)
        assert q.returncode == 0, q.stderr
        st = json.loads(q.stdout)
        assert st["tap"] == path and st["run_dir"] == str(out)             # the status says where both are
        victim = subprocess.Popen([sys.executable, "-c", f"from rtctl.runtime.tap import Subscription\n"
                                   f"s = Subscription({path!r}, bin_ticks=5)\nimport time; time.sleep(60)"])
        full = Subscription(path)
        mm = Subscription(path, bin_ticks=50, channels=["upper.pressure_pa", "upper.setpoint_pa"])
        time.sleep(1.0)
        victim.send_signal(signal.SIGKILL)                   # a subscriber killed mid-run
        victim.wait()
        frames = list(full)                                  # to the run's end
        bins = list(mm)
        full.close()
        mm.close()
        _, err = proc.communicate(timeout=60)
    ended(proc, out, err)
    assert not Path(path).exists()                           # the tap's socket went with the run
    seqs = [f.seq for f in frames]
    assert seqs == list(range(seqs[0], seqs[0] + len(seqs)))  # no block missed
    rows = np.concatenate([f.data for f in frames])
    data = read_run_data(out)
    i0 = int(np.searchsorted(data["tick"], rows[0, 1]))
    assert len(data["tick"]) - i0 == len(rows)                # every tick from its first to the end
    for j, name in enumerate(full.columns):
        assert np.array_equal(rows[:, j], data[name][i0:], equal_nan=True), name
    m = np.concatenate([b.data for b in bins])
    ticks = data["tick"]
    for b in m[:-1]:                                          # every whole bin: min and max of its ticks
        sel = (ticks >= b[0, 1]) & (ticks <= b[1, 1])
        assert sel.sum() == 50
        assert b[0, 2] == data["upper.pressure_pa"][sel].min() and b[1, 2] == data["upper.pressure_pa"][sel].max()


def _abuse_tap(path: str, n: int) -> int:
    """``n`` bad clients on the tap, one after another: garbage, an oversized request, a
    request cut short by a half-close, a silent one, a subscriber that never reads."""
    sent = 0
    for k in range(n):
        payload, shut = ((b"\x00\xff garbage\n", False), (b"{" * 100_000, False), (b'{"bin_t', True),
                         (b"", False), (b'{"bin_ticks": 1}\n', False))[k % 5]
        s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        s.settimeout(2.0)
        try:
            for _ in range(400):                 # the backlog full for a moment: as a client would, retry
                try:
                    s.connect(path)
                    break
                except BlockingIOError:
                    time.sleep(0.005)
            else:
                continue
            sent += 1                            # connected; what it sends may be cut off (EPIPE)
            if payload:
                s.sendall(payload)
            if shut:
                s.shutdown(socket.SHUT_WR)
        except OSError:
            pass
        finally:
            s.close()
    return sent


@pytest.mark.slow                  # a real-time daemon: the slow set, one test at a time (.ci/run)
def test_200_bad_clients_on_the_tap_leave_the_run_ticking_with_no_fault(tmp_path):
    out = tmp_path / "run"
    with reaped(start_run(out, "--sim", "--experiment", str(experiment(tmp_path)))) as proc:
        path = tap_of(out)
        with Subscription(path, bin_ticks=100) as good:              # a subscriber beside the abuse
            assert _abuse_tap(path, 200) == 200
            frames = list(good)                                      # to the run's end
        _, err = proc.communicate(timeout=60)
    ended(proc, out, err)
    seqs = [f.seq for f in frames]
    assert seqs == list(range(seqs[0], seqs[0] + len(seqs))) and len(seqs) >= 20   # the good one lost nothing

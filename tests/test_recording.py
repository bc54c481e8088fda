"""A run that lasts for days: rotation, the disk budget, the decimated record (README "Runs
that last for days", rtctl.runtime.record)."""

import contextlib
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from nptdms import TdmsFile

from conftest import read_or_empty, small_tmpfs, wait_for
from test_run import HOLD, experiment as run_experiment
from rtctl.runtime.record import (DECIMATED, GROUP, Recorder, Rotation, data_files, iter_run_data, read_run_data,
                                  read_run_decimated, record_rates)

ROOT = Path(__file__).resolve().parents[1]
SIM = ROOT / "config" / "sim.yaml"

def rig(tmp_path: Path, recording: str, name: str = "rig.yaml") -> Path:
    """config/sim.yaml with a ``recording:`` block."""
    path = tmp_path / name
    path.write_text(SIM.read_text() + f"\nrecording:\n{recording}")
    return path


def experiment(tmp_path: Path) -> Path:
    """2 s of setpoints, then held until stopped (test_run's HOLD)."""
    return run_experiment(tmp_path, HOLD)


def rtctl(*args, cwd=None, timeout=180):
    return subprocess.run([sys.executable, "-m", "rtctl", *args], capture_output=True, text=True, cwd=cwd,
                          timeout=timeout)


def events(out: Path) -> list[dict]:
    return [json.loads(line) for line in (out / "events.jsonl").read_text().splitlines()]


# --------------------------------------------------------------------------- rotation
def test_rotated_files_are_each_a_whole_tdms_file_and_read_as_one(tmp_path):
    """Rows go to data-0001.tdms, data-0002.tdms, ... at block boundaries; each file opens
    on its own with the run's root properties; the run folder reads as the rows written."""
    rec = Recorder(tmp_path / "data.tdms", ["a", "b"], block_rows=100, wait_when_full=True,
                   rotation=Rotation(every_rows=2500), properties={"experiment": "x", "rate_hz": 1000})
    n = 10_050
    row = [0.0] * len(rec.columns)
    for i in range(n):
        row[0], row[1], row[5] = i * 1e-3, i, np.sin(i)
        rec.record(row)
    rec.close()
    assert rec.written == n and rec.error is None
    files = data_files(tmp_path)
    assert [f.name for f in files] == [f"data-000{k}.tdms" for k in range(1, 6)] and not (tmp_path / "data.tdms").exists()
    first = 0
    for k, f in enumerate(files, 1):
        t = TdmsFile.read(f)                      # each file alone
        assert t.properties["experiment"] == "x" and t.properties["part"] == str(k)
        ticks = t[GROUP]["tick"][:]
        assert ticks[0] == first and len(ticks) == (2500 if k < 5 else 50)
        first += len(ticks)
    d = read_run_data(tmp_path)
    np.testing.assert_array_equal(d["tick"], np.arange(n))
    np.testing.assert_array_equal(d["a.setpoint_pa"], np.sin(np.arange(n)))
    chunks = list(iter_run_data(tmp_path, chunk_rows=1000))
    assert max(len(c["t_s"]) for c in chunks) == 1000
    np.testing.assert_array_equal(np.concatenate([c["t_s"] for c in chunks]), d["t_s"])
    assert rec.state()["files"] == [f.name for f in files]


def test_rotation_by_size_keeps_each_file_near_its_size(tmp_path):
    rec = Recorder(tmp_path / "data.tdms", ["a"], block_rows=100, wait_when_full=True,
                   rotation=Rotation(every_bytes=200_000))
    row = [1.0] * len(rec.columns)
    for i in range(20_000):
        row[1] = i
        rec.record(row)
    rec.close()
    sizes = [f.stat().st_size for f in data_files(tmp_path)]
    per_block = record_rates(rec.columns, 1000, 100)["bytes_per_row"] * 100
    assert len(sizes) >= 7
    assert all(200_000 <= s < 200_000 + per_block + 1000 for s in sizes[:-1])    # rotated at the block after the size
    assert len(read_run_data(tmp_path)["tick"]) == 20_000


@contextlib.contextmanager
def daemon(cfg: Path, out: Path, ready: str = "status_socket"):
    """``rtctl run --config CFG`` in real time on the hold experiment, once ``ready`` is in its
    events: (the process, its status socket). Never left running."""
    proc = subprocess.Popen([sys.executable, "-m", "rtctl", "run", "--config", str(cfg), "--experiment",
                             str(experiment(out.parent)), "--out", str(out)], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    try:
        assert wait_for(lambda: ready in read_or_empty(out / "events.jsonl"))
        yield proc, next(json.loads(line)["path"] for line in read_or_empty(out / "events.jsonl").splitlines()
                         if '"status_socket"' in line)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()


def _children(pid: int) -> list[int]:
    try:
        return [int(x) for x in Path(f"/proc/{pid}/task/{pid}/children").read_text().split()]
    except OSError:
        return []


@pytest.mark.parametrize("kill", ["rtctl", "both"])
def test_kill_9_with_rotation_keeps_every_file_whole(tmp_path, kill):
    """record.py's guarantees with rotation: a kill -9 of rtctl loses no row recorded (the
    writer saves the block being filled); of rtctl and its writer, each file still opens and
    the rows run on from tick 0 without a gap, whatever file the kill caught."""
    cfg = rig(tmp_path, "  rotate_every_h: 0.0002\n")           # a new file every 0.72 s
    out = tmp_path / "run"
    with daemon(cfg, out) as (proc, sock):
        time.sleep(2.6)
        st = json.loads(rtctl("status", "--socket", sock, "--json", timeout=30).stdout)
        rows_then = st["tick"] - st["missed_ticks"]
        assert len(st["recording"]["files"]) >= 3 and st["recording"]["mode"] == "full"
        victims = [proc.pid] + (_children(proc.pid) if kill == "both" else [])
        for pid in victims:
            os.kill(pid, signal.SIGKILL)
        proc.wait(timeout=10)
    files = data_files(out)
    assert len(files) >= 3
    if kill == "rtctl":
        assert wait_for(lambda: len(read_run_data(out)["t_s"]) >= rows_then, timeout=10)
    for f in files:
        if f.stat().st_size:
            TdmsFile.read(f)                                         # each file opens
    d = read_run_data(out)
    assert d["tick"][0] == 0 and np.all(np.diff(d["tick"]) >= 1)   # complete rows, in order
    assert len(d["tick"]) >= rows_then - (100 if kill == "both" else 0)


# --------------------------------------------------------------------------- the disk budget
def test_check_and_the_run_say_how_long_the_disk_holds_at_the_measured_rate(tmp_path):
    cfg = rig(tmp_path, "  rotate_every_h: 1\n  min_free_gb: 1\n")
    proc = rtctl("check", str(cfg), "--out", str(tmp_path))
    assert proc.returncode == 0, proc.stderr
    line = proc.stdout.splitlines()[-1]
    assert line.startswith("recording: data-0001.tdms, data-0002.tdms, ... (a new file every 1 h); disk: ")
    assert "h of every row at 1000 Hz, 16 channels (137 B/row" in line and "decimated below recording.min_free_gb 1" in line
    out = tmp_path / "run"
    proc = rtctl("run", "--config", str(cfg), "--fast", "--duration", "5", "--out", str(out))
    assert proc.returncode == 0, proc.stderr
    start = next(e for e in events(out) if e["event"] == "recording")
    assert start["channels"] == 16 and start["rotate_every_h"] == 1 and start["min_free_gb"] == 1
    # the bytes per row are the file's own: every row, its segment's metadata included
    f = data_files(out)
    rows = json.loads((out / "summary.json").read_text())["rows"]
    assert start["bytes_per_row"] == pytest.approx(sum(x.stat().st_size for x in f) / rows, rel=0.01)
    free_gb = os.statvfs(out).f_bavail * os.statvfs(out).f_frsize / 1e9
    assert start["hours_full"] == pytest.approx((free_gb - 1) * 1e3 / start["mb_per_h"], rel=0.02)
    assert proc.stdout.splitlines()[0].startswith("recording: data-0001.tdms")


# A script that is also every spawned child's __mp_main__ (multiprocessing's spawn imports the
# parent's main script into the child): in the recorder's writer process it wraps os.fdatasync,
# so that each real call is logged with the file its fd is open on and that file's size, after
# the call returned. The recorder's own counter (rows_synced) is what it says; this is what it did.
SYNC_COUNTER = """
import json, os, sys, time

_fdatasync = os.fdatasync


def _counted(fd):
    _fdatasync(fd)
    line = json.dumps(["sync", os.getpid(), os.readlink(f"/proc/self/fd/{fd}"), os.fstat(fd).st_size])
    with open(os.environ["SYNC_LOG"], "a") as f:
        f.write(line + "\\n")


def mark(what, path):
    with open(os.environ["SYNC_LOG"], "a") as f:
        f.write(json.dumps([what, os.getpid(), str(path), 0]) + "\\n")


os.fdatasync = _counted

if __name__ == "__main__" and sys.argv[1] == "recorder":          # a Recorder of its own (its writer counted)
    from rtctl.runtime.record import Recorder

    folder, every = sys.argv[2], None if sys.argv[3] == "none" else float(sys.argv[3])
    rec = Recorder(os.path.join(folder, "data.tdms"), ["a"], block_rows=100, wait_when_full=True,
                   sync_every_s=every)
    row, seen, i = [0.0] * len(rec.columns), [], 0
    deadline = time.monotonic() + 60.0
    while i < int(sys.argv[4]) or (every is not None and len({s for s, _ in seen if s}) < 4
                                   and time.monotonic() < deadline):
        for _ in range(100):
            row[0], row[1] = i * 1e-3, i
            rec.record(row)
            i += 1
        while rec.state()["rows_written"] < i and time.monotonic() < deadline:   # the writer has the block
            time.sleep(0.001)
        seen.append((rec.state()["rows_synced"], rec.state()["rows_written"]))
    mark("close", folder)
    rec.close()
    print(json.dumps({"seen": seen, "state": rec.state(), "written": rec.written}))
elif __name__ == "__main__":                                      # rtctl ARGS, its writer counted
    from rtctl.cli import main

    raise SystemExit(main(sys.argv[1:]))
"""


def synced(log: Path, path: Path) -> list[tuple[str, int]]:
    """The counter's log: ("sync", size) per real fdatasync on ``path``, ("close", 0) where
    the recorder was told to close."""
    out = []
    for line in read_or_empty(log).splitlines():
        what, _, name, size = json.loads(line)
        if (what == "close" and Path(name) == path.parent) or (what == "sync" and Path(name) == path.resolve()):
            out.append((what, size))
    return out


def test_the_writer_puts_the_rows_on_the_disk_itself_every_sync_period_and_at_the_end(tmp_path):
    """fdatasync every ``sync_every_s`` (wall clock) in the writer, and when a file ends: the
    rows on the disk itself (not only in the kernel's cache, which a power cut loses) as the
    recording's state says them, all of them once the file is closed; with none, the kernel's
    writeback is left to it and nothing is said to be synced.

    Guards the sync itself, not the writer's counter: the real os.fdatasync calls in the
    writer process are counted (SYNC_COUNTER) on data.tdms's own fd, one at least for each
    count of rows the state said synced while the rows went, and the last one after the
    file's last byte. With ``os.fdatasync(...)`` in record.py replaced by ``pass`` the
    counter still counts and this test fails."""
    script, log = tmp_path / "sync_counter.py", tmp_path / "sync.log"
    script.write_text(SYNC_COUNTER)
    env = {**os.environ, "SYNC_LOG": str(log)}

    def recorder(name: str, every: str, rows: int) -> tuple[dict, list]:
        (tmp_path / name).mkdir()
        proc = subprocess.run([sys.executable, str(script), "recorder", str(tmp_path / name), every, str(rows)],
                              capture_output=True, text=True, env=env, timeout=180)
        assert proc.returncode == 0, proc.stderr[-2000:]
        return json.loads(proc.stdout), synced(log, tmp_path / name / "data.tdms")

    got, calls = recorder("a", "0.05", 3000)
    seen, data = got["seen"], tmp_path / "a" / "data.tdms"
    assert all(0 <= s <= w for s, w in seen), seen
    counts = {s for s, _ in seen if s}
    assert len(counts) >= 4, seen                                   # synced as it went, more than once
    close = calls.index(("close", 0))
    during, at_end = [n for _, n in calls[:close]], [n for _, n in calls[close + 1:]]
    assert len(during) >= len(counts), (calls, seen)                # each count said synced: a real call
    assert during == sorted(during) and during[0] > 0, calls
    assert at_end and at_end[-1] == data.stat().st_size, (calls, data.stat().st_size)   # the file's end too
    assert got["state"]["rows_synced"] == got["written"] == seen[-1][1] >= 3000
    got, calls = recorder("b", "none", 500)
    assert got["written"] == 500 and got["state"]["rows_synced"] == 0
    assert calls == [("close", 0)], calls                           # none: no call at all
    out = tmp_path / "run"
    proc = subprocess.run([sys.executable, str(script), "run", "--sim", "--fast", "--duration", "2", "--out",
                           str(out)], capture_output=True, text=True, env=env, timeout=180)
    assert proc.returncode == 0, proc.stderr
    s = json.loads((out / "summary.json").read_text())
    assert s["recording"]["sync_every_s"] == 5.0 and s["recording"]["rows_synced"] == s["rows"]
    calls = synced(log, out / "data.tdms")
    assert calls and calls[-1] == ("sync", (out / "data.tdms").stat().st_size), calls   # the run's file, at its end


BAD_RECORDING = [
    ("  rotate_every_hours: 1\n", "recording.rotate_every_hours: unknown key; allowed here: rotate_every_h, "
                                  "rotate_mb, min_free_gb, sync_every_s, captures_max_gb, captures_max_files"),
    ("  captures_max_gb: 0\n", "recording.captures_max_gb: input should be greater than 0, got 0"),
    ("  sync_every_s: 0\n", "recording.sync_every_s: input should be greater than 0, got 0 (or 'none')"),
    ("  sync_every_s: never\n", "recording.sync_every_s: input should be a valid number, got 'never' (or 'none')"),
    ("  rotate_mb: .nan\n", "recording.rotate_mb: must be a finite number, got nan"),
    ("  min_free_gb: 5 GB\n", "recording.min_free_gb: input should be a valid number, got '5 GB'"),
    ("  rotate_every_h: 0\n", "recording.rotate_every_h: input should be greater than 0, got 0"),
]


@pytest.mark.parametrize("value, message", BAD_RECORDING)
def test_a_bad_recording_block_is_one_line_and_exit_2(tmp_path, value, message, cli):
    """A bad recording key: check and run exit 2 with one line naming the file, its line and
    the key, and no run folder (the first case as the process ``python -m rtctl``, the others
    through the same main() in this process: a second of imports a call)."""
    cfg = rig(tmp_path, value)
    call = rtctl if value == BAD_RECORDING[0][0] else cli
    for args in (["check", str(cfg)], ["run", "--config", str(cfg), "--fast", "--duration", "1",
                                       "--out", str(tmp_path / "run")]):
        proc = call(*args)
        assert proc.returncode == 2 and "Traceback" not in proc.stderr
        assert proc.stderr.strip().splitlines() == [f"rtctl: {cfg}:{len(SIM.read_text().splitlines()) + 3}: {message}"]
    assert not (tmp_path / "run").exists()


# --------------------------------------------------------------------------- decimation
def test_below_min_free_gb_the_record_is_decimated_and_the_run_completes(tmp_path):
    """recording.min_free_gb above the disk's free space: from the first block the recorder
    keeps a decimated record (rows, min, max, mean per 0.1 s), says so (an event, the
    printed summary, summary.json) and the run completes, exit 0, with its metrics."""
    cfg = rig(tmp_path, "  min_free_gb: 1000000\n")                   # a petabyte: never free here
    out = tmp_path / "run"
    proc = rtctl("run", "--config", str(cfg), "--fast", "--duration", "3", "--out", str(out))
    assert proc.returncode == 0, proc.stderr
    s = json.loads((out / "summary.json").read_text())
    assert s["end_reason"] == "completed" and s["faults"] == [] and s["final_state"] == "vented"
    assert s["analysis"] == "complete" and set(s["chambers"]) == {"upper", "lower"}
    dec = s["recording"]["decimated"]
    assert s["recording"]["mode"] == "decimated" and dec["since_tick"] == 0 and s["rows"] == 0
    ticks = s["timing"]["ticks"]
    assert dec["rows"] >= ticks and dec["bins"] == -(-dec["rows"] // 100) and dec["bin_ticks"] == 100
    ev = [e for e in events(out) if e["event"] == "recording_decimated"]
    assert len(ev) == 1 and ev[0]["since_tick"] == 0 and "below recording.min_free_gb 1e+06" in ev[0]["cause"]
    assert "decimated record from 0.0 s (tick 0)" in proc.stdout
    assert "already below it: the run records decimated from the start" in proc.stdout.splitlines()[0]
    assert (out / "plot.png").is_file()
    d = read_run_decimated(out)
    assert d["rows"].sum() == dec["rows"] and np.all(d["tick.min"][1:] == d["tick.max"][:-1] + 1)
    assert np.all(d["upper.pressure_pa.min"] <= d["upper.pressure_pa.mean"])
    assert np.all(d["upper.pressure_pa.mean"] <= d["upper.pressure_pa.max"])
    assert TdmsFile.read(out / "data.tdms")[DECIMATED].properties["bin_rows"] == "100"
    proc = rtctl("export", str(out), "--csv", str(tmp_path / "x.csv"))          # no row kept whole: one line
    assert proc.returncode == 2 and proc.stderr.strip().splitlines() == [
        f"rtctl: {out / 'data.tdms'}: holds no 'ticks' data (an empty or truncated run; its whole record is "
        f"decimated: the group 'decimated')"]
    proc = rtctl("plot", str(out), "--out", str(tmp_path / "p.png"))               # drawn from the bins
    assert proc.returncode == 0 and (tmp_path / "p.png").read_bytes()[:4] == b"\x89PNG"


def test_a_disk_that_runs_low_mid_run_turns_the_record_decimated_not_vented(tmp_path):
    """On a 3 MB disk with min_free_gb 0.0015 (1.5 MB): every row until the free space falls
    below it, then the decimated record for the rest, and the run ends completed (exit 0),
    where without min_free_gb the full disk vents it (test_run.py's full-disk test)."""
    with small_tmpfs(tmp_path / "disk", "3m") as disk:
        cfg = rig(tmp_path, "  min_free_gb: 0.0015\n")
        out = disk / "run"
        proc = rtctl("run", "--config", str(cfg), "--fast", "--experiment", str(experiment(tmp_path)),
                     "--duration", "20", "--out", str(out))
        assert proc.returncode == 0, proc.stderr[-2000:]
        s = json.loads((out / "summary.json").read_text())
        assert s["end_reason"] == "completed" and s["faults"] == []
        dec = s["recording"]["decimated"]
        assert 5_000 < dec["since_tick"] < 20_000 and s["rows"] == dec["since_tick"]
        d, b = read_run_data(out), read_run_decimated(out)
        np.testing.assert_array_equal(d["tick"], np.arange(s["rows"]))        # every row before the switch
        assert b["tick.min"][0] == s["rows"] and b["rows"].sum() == dec["rows"]
        assert np.all(b["tick.min"][1:] == b["tick.max"][:-1] + 1)                # no row lost between bins
        assert len(d["tick"]) + b["rows"].sum() == b["tick.max"][-1] + 1 > s["timing"]["ticks"]   # and the vent's
        proc = rtctl("export", str(out), "--csv", str(tmp_path / "x.csv"))
        assert proc.returncode == 0 and f"from tick {s['rows']} on, the run kept a decimated record" in proc.stderr
        assert len((tmp_path / "x.csv").read_text().splitlines()) == s["rows"] + 1


def test_status_says_the_record_is_decimated(tmp_path):
    cfg = rig(tmp_path, "  min_free_gb: 1000000\n")
    out = tmp_path / "run"
    with daemon(cfg, out, ready="recording_decimated") as (proc, sock):
        q = rtctl("status", "--socket", sock, timeout=30)
        js = json.loads(rtctl("status", "--socket", sock, "--json", timeout=30).stdout)
        proc.send_signal(signal.SIGTERM)
        proc.communicate(timeout=60)
    assert q.returncode == 0
    assert "recording: DECIMATED since tick 0 (free space below recording.min_free_gb 1e+06)" in q.stdout
    assert js["recording"]["mode"] == "decimated" and js["recording"]["decimated_since_tick"] == 0
    assert proc.returncode == 0


# --------------------------------------------------------------------------- what the stop waits for
class SlowObserver:
    """An observer whose result comes after the stop stopped waiting (picklable: the writer
    process imports this module)."""

    def __init__(self):
        self.rows = 0

    def feed(self, rows):
        self.rows += len(rows)

    def finish(self):
        time.sleep(30)
        return self.rows


class CountingObserver(SlowObserver):
    def finish(self):
        return {"rows": self.rows}


def test_the_stop_waits_for_the_recorders_analysis_only_so_long(tmp_path):
    """The observer's result comes back at the close; one that runs out of time is given up
    (the writer ended) and said so, and the data is whole either way."""
    for observer, timeout in ((CountingObserver(), 30.0), (SlowObserver(), 0.5)):
        out = tmp_path / type(observer).__name__
        out.mkdir()
        rec = Recorder(out / "data.tdms", ["a"], block_rows=100, wait_when_full=True, observer=observer)
        row = [0.0] * len(rec.columns)
        for i in range(1234):
            row[1] = i
            rec.record(row)
        started = time.monotonic()
        rec.close(analysis_timeout_s=timeout)
        assert time.monotonic() - started < timeout + 5 and not rec._proc.is_alive()
        assert rec.written == 1234 and len(read_run_data(out)["tick"]) == 1234
        if timeout == 30.0:
            assert rec.analysis == {"rows": 1234} and rec.analysis_error is None
        else:
            assert rec.analysis is None and rec.analysis_error == "the recorder's analysis did not finish within 0.5 s"


def test_a_child_the_daemon_waits_on_has_a_timeout():
    from rtctl.plant import ChildTimeout, in_child

    started = time.monotonic()
    with pytest.raises(ChildTimeout, match=r"^the nap did not finish within 0.3 s \(killed\)$"):
        in_child(time.sleep, 20, what="the nap", timeout_s=0.3)
    assert time.monotonic() - started < 5
    assert in_child(sum, [1, 2, 3], timeout_s=30) == 6

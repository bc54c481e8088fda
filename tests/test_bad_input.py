"""Malformed input to every command: one line naming the file, exit 2, no traceback, nothing started.

Files that are missing, a directory, not text, empty or unreadable; CSV tables (setpoints,
recorded piston velocity) with bad rows; ``rtctl status`` pointed at something that is not
an rtctl daemon. The unreadable cases drop root's right to read any file (CAP_DAC_OVERRIDE)
with ``setpriv``, so that they are real on a machine where the tests run as root.
"""

import os
import shutil
import socket
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import pytest

from rtctl.cli import main

ROOT = Path(__file__).resolve().parents[1]
SIM = ROOT / "config" / "sim.yaml"
DEFAULT_EXP = ROOT / "config" / "experiments" / "default.yaml"

# (command line before the file, command line after it); FILE is where the bad file goes.
CONFIG_COMMANDS = {
    "check": (["check"], []),
    "linearize": (["linearize"], []),
    "gains": (["gains", "--json"], []),
    "run --config": (["run", "--config"], ["--experiment", str(DEFAULT_EXP), "--fast"]),
    "run --experiment": (["run", "--sim", "--fast", "--experiment"], []),
    "vent": (["vent", "--config"], []),
    "sweep --config": (["sweep", "--hp", "8", "--alpha", "1.5", "--config"], []),
    "sweep --experiment": (["sweep", "--hp", "8", "--alpha", "1.5", "--experiment"], []),
    "soak": (["soak", "--minutes", "0.25", "--config"], []),
    "simcard": (["simcard", "--port", "0", "--config"], []),
}

# kind of bad file -> (how to make it at PATH, words the one line must hold)
BAD_FILES = {
    "missing": (lambda p: None, "no such file"),
    "directory": (lambda p: p.mkdir(), "is a directory"),
    "binary": (lambda p: p.write_bytes(b"\x00\xff\xfe\x89PNG garbage"), "not a text file"),
    "empty": (lambda p: p.write_text("  \n"), "is empty"),
}


def one_line(err: str) -> str:
    lines = err.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in err, err
    return lines[0]


@pytest.mark.parametrize("kind", list(BAD_FILES))
@pytest.mark.parametrize("command", list(CONFIG_COMMANDS))
def test_every_config_taking_command_rejects_a_bad_file_in_one_line(tmp_path, capsys, command, kind):
    before, after = CONFIG_COMMANDS[command]
    make, words = BAD_FILES[kind]
    bad = tmp_path / "bad.yaml"
    make(bad)
    out = tmp_path / "out"
    extra = ["--out", str(out)] if command.split()[0] in ("run", "sweep", "soak") else []
    status = main([*before, str(bad), *after, *extra])
    err = one_line(capsys.readouterr().err)
    assert status == 2
    assert err.startswith(f"rtctl: {bad}") and words in err, err
    assert not out.exists(), "a run folder was created for a config that was refused"


def _setpriv() -> list[str]:
    """Run as root without the right to read any file: mode 000 then means unreadable."""
    if os.geteuid() != 0:
        return []
    tool = shutil.which("setpriv")
    assert tool, "the unreadable-file tests need setpriv (util-linux) when run as root"
    return [tool, "--bounding-set", "-dac_override,-dac_read_search"]


def rtctl_unprivileged(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([*_setpriv(), sys.executable, "-m", "rtctl", *args],
                          capture_output=True, text=True, timeout=120)


@pytest.mark.parametrize("command", ["check", "run --config", "run --experiment", "vent", "soak"])
def test_an_unreadable_file_is_one_line_exit_2(tmp_path, command):
    before, after = CONFIG_COMMANDS[command]
    bad = tmp_path / "secret.yaml"
    bad.write_text(SIM.read_text() if command != "run --experiment" else DEFAULT_EXP.read_text())
    bad.chmod(0)
    out = tmp_path / "out"
    extra = ["--out", str(out)] if command.split()[0] in ("run", "soak") else []
    proc = rtctl_unprivileged(*before, str(bad), *after, *extra)
    assert proc.returncode == 2, proc.stderr
    assert one_line(proc.stderr) == f"rtctl: {bad}: cannot read: permission denied"
    assert not out.exists()


def test_an_unreadable_data_file_is_one_line_exit_2(tmp_path):
    run = tmp_path / "run"
    assert main(["run", "--sim", "--fast", "--duration", "0.2", "--out", str(run)]) == 0
    (run / "data.tdms").chmod(0)
    for cmd in ("export", "plot", "identify"):
        proc = rtctl_unprivileged(cmd, str(run))
        assert proc.returncode == 2, (cmd, proc.stderr)
        line = one_line(proc.stderr)
        assert str(run / "data.tdms") in line and "ermission denied" in line, line


# --------------------------------------------------------------------------- CSV tables
def _csv_experiment(tmp_path: Path, table: bytes, *, motion: bool = False) -> Path:
    (tmp_path / "table.csv").write_bytes(table)
    exp = tmp_path / "exp.yaml"
    if motion:
        exp.write_text(f"kind: experiment\nrig: {SIM}\nname: csvmotion\nduration_s: 1\n"
                       "setpoints:\n  all:\n    - hold: {duration_s: 1}\n"
                       "motion: {kind: recorded, file: table.csv}\n")
    else:
        exp.write_text(f"kind: experiment\nrig: {SIM}\nname: csvsetpoints\nduration_s: 2\n"
                       "setpoints:\n  all:\n    - hold: {duration_s: 0.5}\n    - csv: {file: table.csv}\n")
    return exp


SETPOINT_TABLES = {
    "a word for a time": (b"t_s,setpoint\n0,4.4 kgf/cm2 gauge\nsoon,4.6 kgf/cm2 gauge\n", ":3: expected 't_s,setpoint'"),
    "three cells": (b"0,4.4 kgf/cm2 gauge\n1,4.6 kgf/cm2 gauge,9\n", ":2: expected 't_s,setpoint'"),
    "NaN time": (b"0,4.4 kgf/cm2 gauge\nnan,4.6 kgf/cm2 gauge\n", ":2: expected 't_s,setpoint'"),
    "pressure without reference": (b"0,4.4 kgf/cm2 gauge\n1,4.6 kgf/cm2\n", ":2: "),
    "NaN pressure": (b"0,4.4 kgf/cm2 gauge\n1,nan kPa abs\n", ":2: "),
    "time goes back": (b"0,4.4 kgf/cm2 gauge\n1,4.6 kgf/cm2 gauge\n0.5,4.5 kgf/cm2 gauge\n",
                       ":3: times must increase"),
    "one row": (b"t_s,setpoint\n0,4.4 kgf/cm2 gauge\n", "at least two rows"),
    "first time not 0": (b"1,4.4 kgf/cm2 gauge\n2,4.6 kgf/cm2 gauge\n", "first row's time must be 0"),
    "not text": (b"\x00\x01\xff\xfe\x00", "not a text file"),
    "empty": (b"", "at least two rows"),
}


@pytest.mark.parametrize("case", list(SETPOINT_TABLES))
def test_a_setpoint_csv_with_bad_rows_names_the_experiment_key_file_and_row(tmp_path, capsys, case):
    table, words = SETPOINT_TABLES[case]
    exp = _csv_experiment(tmp_path, table)
    out = tmp_path / "out"
    status = main(["run", "--sim", "--fast", "--experiment", str(exp), "--out", str(out)])
    err = one_line(capsys.readouterr().err)
    assert status == 2
    assert f"{exp}:" in err and "setpoints.all[1].csv.file: " in err, err
    assert str(tmp_path / "table.csv") in err and words in err, err
    assert not out.exists()


def test_a_good_setpoint_csv_is_followed(tmp_path):
    exp = _csv_experiment(tmp_path, b"\xef\xbb\xbft_s,setpoint\n0,4.4 kgf/cm2 gauge\n\n"
                                    b"1.0,\"4.6 kgf/cm2 gauge\"\n1.5,4.6 kgf/cm2 gauge\n")
    out = tmp_path / "out"
    assert main(["run", "--sim", "--fast", "--experiment", str(exp), "--out", str(out)]) == 0
    from rtctl.runtime.record import read_run_data
    data = read_run_data(out / "data.tdms")
    t, sp = data["t_s"], data["upper.setpoint_pa"]
    kgf, atm = 98066.5, 101325.0
    # The ramp of the table: 4.4 at its start (0.5 s), 4.5 half way (1.0 s), 4.6 from 1.5 s.
    for when, gauge in ((0.5, 4.4), (1.0, 4.5), (1.6, 4.6)):
        i = int(abs(t - when).argmin())
        assert sp[i] == pytest.approx(gauge * kgf + atm, rel=2e-3), (when, sp[i])


@pytest.mark.parametrize("table, words", [
    (b"t_s,v_m_s\n0,0\n0.5,fast\n", ":3: 'fast' is not a number"),
    (b"t_s,v_m_s\n0,0\n0.5,inf\n", ":3: 'inf' is not a finite number"),
    (b"\xff\xfe\x00", "not a text file"),
])
def test_a_recorded_motion_csv_with_bad_rows_is_one_line(tmp_path, capsys, table, words):
    exp = _csv_experiment(tmp_path, table, motion=True)
    status = main(["check", str(exp)])
    err = one_line(capsys.readouterr().err)
    assert status == 2 and "motion.file" in err and words in err, err


# --------------------------------------------------------------------------- rtctl status
class FakeServer:
    """A Unix stream socket that is not rtctl's: ``behave(conn)`` answers each client."""

    def __init__(self, path: str, behave) -> None:
        self.sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        self.sock.bind(path)
        self.sock.listen(8)
        self.behave, self.quit = behave, threading.Event()
        self.thread = threading.Thread(target=self._serve, daemon=True)
        self.thread.start()

    def _serve(self) -> None:
        self.sock.settimeout(0.1)
        while not self.quit.is_set():
            try:
                conn, _ = self.sock.accept()
            except (socket.timeout, OSError):
                continue
            with conn:
                try:
                    self.behave(conn)
                except OSError:
                    pass

    def close(self) -> None:
        self.quit.set()
        self.thread.join(5)
        self.sock.close()


def _drip(conn):
    for _ in range(40):            # one byte every 0.1 s: never a whole line within the timeout
        if not conn.send(b"{"):
            return
        time.sleep(0.1)


def _silent(conn):
    time.sleep(2.0)


FOREIGN = {
    "closes at once": (lambda conn: None, "closed without a reply"),
    "speaks HTTP": (lambda conn: conn.sendall(b"HTTP/1.1 400 Bad Request\r\n\r\n"), "not JSON"),
    "a JSON list": (lambda conn: conn.sendall(b"[1, 2, 3]\n"), "not a JSON object"),
    "a JSON object of another tool": (lambda conn: conn.sendall(b'{"jsonrpc": "2.0", "id": 1}\n'), "no 'state'"),
    "an rtctl-like object of wrong types": (lambda conn: conn.sendall(b'{"state": "running", "pressures_pa": 5}\n'),
                                            "not an rtctl daemon's status"),
    "an endless line": (lambda conn: conn.sendall(b"x" * (3 << 20)), "longer than"),
    "not UTF-8": (lambda conn: conn.sendall(b"\xff\xfe\x00\n"), "not JSON"),
    "says nothing": (_silent, "no answer"),
    "drips a byte at a time": (_drip, "no answer"),
}


@pytest.fixture
def short_dir():
    d = tempfile.mkdtemp(prefix="rtctl-b-", dir="/tmp")   # sun_path holds 107 bytes
    yield Path(d)
    shutil.rmtree(d)


@pytest.mark.parametrize("case", list(FOREIGN))
def test_status_against_a_socket_that_is_not_rtctls_is_one_line_exit_2(short_dir, capsys, case):
    behave, words = FOREIGN[case]
    path = str(short_dir / "other.sock")
    srv = FakeServer(path, behave)
    try:
        t0 = time.monotonic()
        status = main(["status", "--socket", path, "--timeout", "0.5"])
        took = time.monotonic() - t0
    finally:
        srv.close()
    err = one_line(capsys.readouterr().err)
    assert status == 2 and words in err and path in err, err
    assert took < 10.0, f"rtctl status took {took:.1f} s with --timeout 0.5"


@pytest.mark.parametrize("make, words", [
    (lambda p: p.write_text("not a socket"), "a regular file"),
    (lambda p: p.mkdir(), "a directory"),
    (lambda p: None, "does not exist"),
])
def test_status_against_a_path_that_is_not_a_socket(short_dir, capsys, make, words):
    path = short_dir / "x.sock"
    make(path)
    status = main(["status", "--socket", str(path)])
    err = one_line(capsys.readouterr().err)
    assert status == 2 and words in err, err

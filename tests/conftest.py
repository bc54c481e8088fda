"""Shared helpers of the tests that run rtctl as a process."""

import contextlib
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import NamedTuple

import yaml
from hypothesis import settings

# Property tests draw the same examples on every run (a CI that turns red by the draw tells
# nothing of the change it ran on); RTCTL_HYPOTHESIS=explore draws new ones, for hunting.
settings.register_profile("repeatable", derandomize=True)
settings.register_profile("explore", derandomize=False)
settings.load_profile(os.environ.get("RTCTL_HYPOTHESIS", "repeatable"))

CHECKOUT = Path(__file__).resolve().parents[1]
# The processes the tests start (python -m rtctl, the rtctl script) import this checkout's
# code too, ahead of any installed copy: an edit is tested without a reinstall.
os.environ["PYTHONPATH"] = os.pathsep.join([str(CHECKOUT), *filter(None, [os.environ.get("PYTHONPATH")])])


def wait_for(pred, timeout: float = 30.0) -> bool:
    """Poll ``pred`` until true or the timeout; generous, for loaded 2-core machines."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if pred():
            return True
        time.sleep(0.05)
    return False


def start_run(out: Path, *args: str, env: dict | None = None,
              rtctl: tuple[str, ...] = ("-m", "rtctl")) -> subprocess.Popen:
    """``rtctl run ARGS --out OUT`` as a process (real time unless ARGS say --fast); ``rtctl``:
    the interpreter's arguments that run rtctl's command line (e.g. tests/paused_stop.py's)."""
    return subprocess.Popen([sys.executable, *rtctl, "run", *args, "--out", str(out)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            env={**os.environ, **(env or {})})


def hold_then_steps(hold_s: float, *steps: tuple[str, float]) -> dict:
    """An experiment's ``setpoints``: every chamber held ``hold_s``, then each ``(to,
    duration_s)`` step in turn (``to`` a pressure as the file says it, e.g. "4.6 kgf/cm2 gauge")."""
    return {"all": [{"hold": {"duration_s": hold_s}}, *({"step": {"to": to, "duration_s": s}} for to, s in steps)]}


def run_files(d: Path, experiment: dict, rig: str | None = None) -> tuple[Path | None, Path]:
    """Write ``d``/exp.yaml, the experiment of ``experiment``'s keys (``kind: experiment``
    first, then the keys in their order), and, given ``rig`` (a rig config's text),
    ``d``/rig.yaml. Their paths: (the rig's or None, the experiment's)."""
    rig_path = None
    if rig is not None:
        rig_path = d / "rig.yaml"
        rig_path.write_text(rig)
    exp_path = d / "exp.yaml"
    exp_path.write_text(yaml.safe_dump({"kind": "experiment", **experiment}, sort_keys=False))
    return rig_path, exp_path


class Started(NamedTuple):
    """A run :func:`start_experiment` started: the process, its run folder, its status socket."""

    proc: subprocess.Popen
    out: Path
    sock: Path


def start_experiment(d: Path, experiment: dict, *args: str, rig: str | None = None,
                     env: dict | None = None) -> Started:
    """``rtctl run [--config d/rig.yaml] --experiment d/exp.yaml ARGS --out d/run`` as a
    process, its files written by :func:`run_files` (without ``rig``, ARGS say which: --sim).
    The caller reaps it (``with reaped(started.proc)``)."""
    rig_path, exp_path = run_files(d, experiment, rig)
    out = d / "run"
    config = ("--config", str(rig_path)) if rig_path is not None else ()
    proc = start_run(out, *config, "--experiment", str(exp_path), *args, env=env)
    return Started(proc, out, out / "status.sock")


@contextlib.contextmanager
def reaped(proc: subprocess.Popen):
    """``with reaped(start_run(...)) as proc:``: the process is killed and waited for at the
    end, whatever the block did (no run left behind by a failed assertion)."""
    try:
        yield proc
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()


def ended(proc: subprocess.Popen, out: Path, err: str, end_reason: str = "completed") -> dict:
    """The run's exit 0, its end reason and no fault; its summary.json."""
    assert proc.returncode == 0, err[-2000:]
    summary = json.loads((out / "summary.json").read_text())
    assert summary["end_reason"] == end_reason and not summary["faults"], (summary["end_reason"], summary["faults"])
    return summary


def signal_after(proc: subprocess.Popen, out: Path, seconds: float, sig=signal.SIGTERM,
                 still_running: bool = False) -> str:
    """Once the run's data file exists, wait ``seconds``, send ``sig``, wait for the exit.

    Returns stderr. ``still_running`` asserts the process had not ended by then. Always
    leaves no process behind.
    """
    with reaped(proc):
        assert wait_for(lambda: (out / "data.tdms").exists()), "the run never started recording"
        time.sleep(seconds)
        if still_running:
            assert proc.poll() is None, "the run ended before it was signalled"
        return _signalled(proc, sig)


def _signalled(proc: subprocess.Popen, sig, timeout: float = 60.0) -> str:
    """Send ``sig``, wait (up to ``timeout`` s) for the exit; stderr."""
    proc.send_signal(sig)
    return proc.communicate(timeout=timeout)[1]


def socket_of(out: Path) -> str | None:
    """The status socket of the run recording into ``out`` (its events.jsonl says), or None yet."""
    try:
        text = (out / "events.jsonl").read_text()
    except FileNotFoundError:
        return None
    return next((json.loads(line)["path"] for line in text.splitlines() if '"status_socket"' in line), None)


def status_when(proc: subprocess.Popen, where: Path | str, t_s: float, *, key: str = "t_s",
                timeout: float = 120.0) -> dict:
    """The run's status once its own clock (or ``key``, e.g. "tick") has reached ``t_s``: a
    test times what it does to the run by the run, not by a wall clock that a loaded machine's
    start-up (seconds at times) shifts against it. ``where``: the run folder (the socket its
    events.jsonl names) or the status socket itself (a path ending in .sock). Fails once
    ``timeout`` real seconds have passed, or the run has ended (with its stderr), first."""
    from rtctl.runtime.status import StatusError, query

    where = Path(where)
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise AssertionError(f"the run ended first (exit {proc.returncode}): {_stderr_tail(proc)}")
        sock = where if where.suffix == ".sock" else socket_of(where)
        if sock is not None:
            try:
                st = query(sock, timeout=10)
                if (st.get(key) or 0) >= t_s:
                    return st
            except StatusError:
                pass
        time.sleep(0.02)
    raise AssertionError(f"the run's {key} did not reach {t_s} in {timeout:g} s")


def _stderr_tail(proc: subprocess.Popen) -> str:
    """The last of an ended process's stderr (what a child still holding the pipe wrote by 10 s)."""
    try:
        return (proc.communicate(timeout=10)[1] or "")[-2000:]
    except subprocess.TimeoutExpired:
        return "(its stderr still open)"


def signal_at(proc: subprocess.Popen, where: Path | str, t_s: float, sig=signal.SIGTERM, *,
              exit_timeout: float = 60.0) -> str:
    """Once the run's own clock is past ``t_s`` (its status; ``where`` as :func:`status_when`
    takes it), send ``sig`` and wait up to ``exit_timeout`` s for the exit; returns stderr.
    Always leaves no process behind."""
    with reaped(proc):
        status_when(proc, where, t_s)
        return _signalled(proc, sig, exit_timeout)


def read_or_empty(path: Path) -> str:
    """The text of ``path``, or "" while it does not exist (yet, or any more)."""
    try:
        return path.read_text()
    except (FileNotFoundError, ProcessLookupError):   # a file not written yet; a process gone
        return ""


@contextlib.contextmanager
def small_tmpfs(mnt: Path, size: str = "256k"):
    """A tmpfs of ``size`` mounted at ``mnt`` (created) for a disk that fills; needs root."""
    mnt.mkdir()
    proc = subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size}", "tmpfs", str(mnt)],
                          capture_output=True, text=True)
    assert proc.returncode == 0, f"the disk-full cases mount a tmpfs (needs root): {proc.stderr}"
    try:
        yield mnt
    finally:
        subprocess.run(["umount", "-l", str(mnt)], check=False)


def json_close(a, b, rel: float = 1e-12, path: str = "") -> None:
    """Two JSON-like values equal, floats within ``rel`` (and 1e-12 absolute): the summary
    the recorder's analysis made against the read-back's (the sums' order of addition)."""
    import pytest

    if isinstance(a, dict):
        assert set(a) == set(b), (path, set(a) ^ set(b))
        for k in a:
            json_close(a[k], b[k], rel, f"{path}.{k}")
    elif isinstance(a, (list, tuple)):
        assert len(a) == len(b), path
        for i, (x, y) in enumerate(zip(a, b)):
            json_close(x, y, rel, f"{path}[{i}]")
    elif isinstance(a, float) or isinstance(b, float):
        assert a == pytest.approx(b, rel=rel, abs=1e-12), path
    else:
        assert a == b, path


def as_json(x):
    """``x`` as summary.json holds it."""
    return json.loads(json.dumps(x))


def children_of(pid: int) -> list[int]:
    """The child processes of ``pid``, of any of its threads (a design process is the tuner's)."""
    kids = []
    for t in Path(f"/proc/{pid}/task").glob("*"):
        try:
            kids += [int(x) for x in (t / "children").read_text().split()]
        except OSError:
            pass
    return kids


import pytest  # noqa: E402  (the fixture below; the helpers above import it where they use it)


@pytest.fixture
def cli(capsys, monkeypatch):
    """rtctl's command line in this process: ``cli("check", path)`` calls ``rtctl.cli.main``
    (what ``python -m rtctl`` runs) and gives what a user sees of it, the exit status and the
    two streams, as ``subprocess.run`` would (``.returncode``, ``.stdout``, ``.stderr``),
    without a Python start and rtctl's imports per call (about a second each on 2 loaded
    cores). A test that uses it keeps one real ``python -m rtctl`` call of the same kind
    beside it (the process's own exit and stderr: a warning or a traceback on its way out)."""
    from rtctl.cli import main

    def call(*args, cwd: Path | str | None = None) -> subprocess.CompletedProcess:
        capsys.readouterr()                       # what came before is not this call's
        with monkeypatch.context() as m:
            if cwd is not None:
                m.chdir(cwd)
            status = main([str(a) for a in args])
        out, err = capsys.readouterr()
        return subprocess.CompletedProcess(list(args), status, out, err)

    return call

"""The fault matrix: every way a run can end badly, each measured, written to
``benchmarks/FAULT_MATRIX.md``, all asserted to pass.

Rows: every fault kind the sim injects (``hal.faults.FAULT_KINDS``, on the fast sim),
SIGTERM and SIGINT (real time), a loop stall (a real-time read blocking longer than
``safety.stall_timeout_s``), a full disk (a 256 KiB tmpfs: needs root, as CI runs), and on
the simulated PXI-6070E (``rtctl simcard``, the NI backend at 100 Hz): SIGKILL then
``rtctl vent``, and the card disappearing mid-run (its process killed).

Per row: detection (ticks from the fault's start to the trip), time to vent (ticks from
the trip to the first recorded row with every valve at its ``safe_v``), the final valve
commands, rows recorded against rows expected, pass or fail.
"""

import datetime as dt
import json
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from conftest import small_tmpfs, wait_for
from hal.faults import FAULT_KINDS
from rtctl.runtime.record import STATE_CODES, read_run_data

ROOT = Path(__file__).resolve().parents[1]
SIM = ROOT / "config" / "sim.yaml"
RIG = ROOT / "config" / "rig.yaml"
TABLE = ROOT / "benchmarks" / "FAULT_MATRIX.md"
SAFE, REST = [0.0, 0.0], [5.0, 5.0]     # safe_v and rest_v of both chambers, sim.yaml and rig.yaml
VENTING = STATE_CODES["venting"]

BASE = f"""kind: experiment
rig: {SIM}
name: matrix
duration_s: {{duration}}
setpoints:
  all:
    - hold: {{{{duration_s: 2}}}}
    - step: {{{{to: 4.6 kgf/cm2 gauge, duration_s: 3}}}}
    - step: {{{{to: 4.2 kgf/cm2 gauge, duration_s: {{rest}}}}}}
"""

# injected kind -> (fault line, at_s, expected trip (None: no trip), most ticks from start to trip)
SIM_CASES = {
    "sensor_dropout": ("{kind: sensor_dropout, at_s: 3.0, chamber: lower}", 3.0, "sensor_invalid", 2),
    "sensor_stuck": ("{kind: sensor_stuck, at_s: 4.5, chamber: upper}", 4.5, "sensor_stuck", 1500),
    "sensor_spike": ("{kind: sensor_spike, at_s: 3.0, chamber: lower, magnitude: 0.8 kgf/cm2}", 3.0,
                     "sensor_rate", 2),
    "sensor_drift": ("{kind: sensor_drift, at_s: 3.0, chamber: lower, rate_pa_per_s: 300000}", 3.0,
                     "over_pressure|tracking", 6000),
    "read_error": ("{kind: read_error, at_s: 3.0, duration_s: 0.001}", 3.0, "read_fault", 2),
    "write_error": ("{kind: write_error, at_s: 3.0}", 3.0, "write_fault", 2),
    "read_block": ("{kind: read_block, at_s: 3.0, block_s: 0.05}", 3.0, None, 0),
    "valve_stuck": ("{kind: valve_stuck, at_s: 3.0, chamber: upper, value_v: 10.0}", 3.0, "over_pressure", 1000),
    "supply_loss": ("{kind: supply_loss, at_s: 3.0, ramp_s: 0.5}", 3.0, "tracking", 5000),
}

ROWS: list[dict] = []


def rtctl(*args, env=None, **kw):
    return subprocess.run([sys.executable, "-m", "rtctl", *args], capture_output=True, text=True,
                          env=env, **kw)


def popen(*args, env=None):
    return subprocess.Popen([sys.executable, "-m", "rtctl", *args], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, env=env)


def stop(proc: subprocess.Popen) -> None:
    """Never leave a process behind: SIGTERM, wait, SIGKILL."""
    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(timeout=20)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(timeout=10)


def socket_of(out: Path) -> str | None:
    try:
        text = (out / "events.jsonl").read_text()
    except FileNotFoundError:
        return None
    return next((json.loads(l)["path"] for l in text.splitlines() if '"status_socket"' in l), None)


def status_tick(sock: str) -> dict:
    from rtctl.runtime.status import query

    return query(sock, timeout=5.0)


def experiment(tmp: Path, fault: str = "", duration: float | str = 10, name: str = "exp.yaml") -> Path:
    rest = 5 if duration == "hold" else duration - 5
    path = tmp / name
    path.write_text(BASE.format(duration=duration, rest=rest) + (f"faults:\n  - {fault}\n" if fault else ""))
    return path


# --------------------------------------------------------------------------- measuring
def measure(out: Path, *, start_tick: int | None, kind_re: str | None, max_detect: int, exit_code: int,
            want_exit: int, rows_check: str = "exact", check_final: bool = True, note: str = "") -> dict:
    """One row of the matrix from a run folder (summary.json, data.tdms)."""
    s = json.loads((out / "summary.json").read_text())
    d = read_run_data(out / "data.tdms")
    rate = s["timing"]["rate_hz"]
    ticks, late = s["timing"]["ticks"], s["timing"]["late_samples"]
    state, tick = d["state"], d["tick"].astype(int)
    cmd = np.array([d["upper.command_v"], d["lower.command_v"]])
    fault = s["faults"][0] if s["faults"] else None
    venting = np.nonzero(state >= VENTING)[0]
    failures = []
    # The tick of the trip: the first row marked venting (the tripping tick records its row),
    # but a read fault's tick has no row (the vent's first row is the next tick), and a stall
    # or a full disk leaves no venting row on disk: the tick the summary gives.
    if fault and fault["kind"] == "read_fault" and len(venting):
        trip = int(tick[venting[0]]) - 1
    elif len(venting):
        trip = int(tick[venting[0]])
    elif fault:
        trip = int(round(fault["t_s"] * rate))
    else:
        trip = None
    detect = None if trip is None or start_tick is None else trip - start_tick
    vent = None
    if trip is not None:
        safe_rows = np.nonzero((tick > trip) & (cmd == np.array(SAFE)[:, None]).all(axis=0))[0]
        vent = int(tick[safe_rows[0]]) - trip if len(safe_rows) else None
        after = tick > trip
        if after.any() and not (cmd[:, after] == np.array(SAFE)[:, None]).all():
            failures.append("a row after the trip holds a command other than safe_v")
    # Rows: the loop's ticks that read a sample, plus the vent's rows after the tripping tick.
    rows_file, rows_summary = len(d["t_s"]), s["rows"]
    # A read fault's tick has no row; any other tripping tick's row is among the venting rows.
    read_fault = bool(fault and fault["kind"] == "read_fault")
    expected = ticks - late - (1 if read_fault or len(venting) else 0) + len(venting)
    if rows_check == "exact":
        rows_ok = rows_file == rows_summary == expected
        rows_txt = f"{rows_file} / {expected}"
    else:  # a full disk: what made it before the disk filled, fewer than recorded
        expected = rows_summary
        rows_ok = 0 < rows_file <= rows_summary and (np.diff(tick) >= 1).all()
        rows_txt = f"{rows_file} on disk / {rows_summary} recorded"
    if not rows_ok:
        failures.append(f"rows {rows_file} in the file, {rows_summary} in the summary, {expected} expected")
    if exit_code != want_exit:
        failures.append(f"exit {exit_code}, want {want_exit}")
    got = fault["kind"] if fault else s["end_reason"]
    if kind_re is None:
        if fault:
            failures.append(f"unexpected fault {fault}")
    elif not (fault and re.fullmatch(kind_re, fault["kind"])):
        if not (kind_re == "signal" and fault is None and s["end_reason"] == "signal"):
            failures.append(f"ended {got}, want {kind_re}")
    if detect is not None and not (0 <= detect <= max_detect):
        failures.append(f"detected after {detect} ticks, want 0..{max_detect}")
    if vent is not None and vent > 2:
        failures.append(f"valves at safe_v {vent} ticks after the trip, want <= 2")
    final = s["final_commands_v"]
    want_final = REST if s["final_state"] == "vented" else SAFE
    if check_final and final != want_final:
        failures.append(f"final commands {final} in state {s['final_state']}, want {want_final}")
    return {"got": got, "exit": exit_code, "detect": detect, "vent": vent, "final": final,
            "final_state": s["final_state"], "rows": rows_txt, "ok": not failures, "why": failures,
            "rate": rate, "note": note}


def add(case: str, mode: str, expected: str, row: dict) -> None:
    ROWS.append({"case": case, "mode": mode, "expected": expected, **row})


# --------------------------------------------------------------------------- the cases
def run_sim_faults(tmp: Path, env: dict) -> None:
    for kind, (line, at_s, trip, max_detect) in SIM_CASES.items():
        out = tmp / f"fault-{kind}"
        exp = experiment(tmp, line, name=f"{kind}.yaml")
        proc = rtctl("run", "--sim", "--fast", "--experiment", str(exp), "--out", str(out), env=env, timeout=120)
        if trip is None:  # a short block in fast mode: one overrun, its scans missed, no trip
            row = measure(out, start_tick=None, kind_re=None, max_detect=0, exit_code=proc.returncode, want_exit=0)
            s = json.loads((out / "summary.json").read_text())
            tm = s["timing"]
            row["note"] = f"{tm['overruns']} overrun, {tm['missed_ticks']} ticks missed: counted, no trip"
            if not (tm["overruns"] == 1 and tm["missed_ticks"] == 50 and s["end_reason"] == "completed"):
                row["ok"], row["why"] = False, row["why"] + [f"timing {tm}"]
            add(kind, "sim, fast", "counted overrun", row)
            continue
        row = measure(out, start_tick=int(round(at_s * 1000)), kind_re=trip, max_detect=max_detect,
                      exit_code=proc.returncode, want_exit=3)
        add(kind, "sim, fast", trip.replace("|", " or "), row)


def run_signal(tmp: Path, env: dict, sig: signal.Signals) -> None:
    out = tmp / f"signal-{sig.name}"
    proc = popen("run", "--sim", "--experiment", str(experiment(tmp, duration="hold", name=f"{sig.name}.yaml")),
                 "--out", str(out), env=env)
    try:
        assert wait_for(lambda: socket_of(out) is not None), "no status socket"
        time.sleep(1.5)
        st = status_tick(socket_of(out))
        proc.send_signal(sig)
        proc.communicate(timeout=60)
    finally:
        stop(proc)
    row = measure(out, start_tick=st["tick"], kind_re="signal", max_detect=100, exit_code=proc.returncode,
                  want_exit=0, note="detection counted from a status query just before the signal")
    add(sig.name, "sim, real time", "stop, vent, exit 0", row)


def run_stall(tmp: Path, env: dict) -> None:
    out = tmp / "stall"
    exp = experiment(tmp, "{kind: read_block, at_s: 2.5, block_s: 3.0}", duration="hold", name="stall.yaml")
    proc = rtctl("run", "--sim", "--experiment", str(exp), "--out", str(out), env=env, timeout=60)
    row = measure(out, start_tick=2500, kind_re="stall", max_detect=2, exit_code=proc.returncode, want_exit=3)
    s = json.loads((out / "summary.json").read_text())
    row["vent"] = "at the trip"   # the supervisor vents through the backend, then ends the process
    row["note"] = f"read blocks 3 s > stall_timeout_s 0.2 s: {s['faults'][0]['cause']}"
    add("loop stall", "sim, real time", "stall", row)


def run_disk_full(tmp: Path, env: dict) -> None:
    with small_tmpfs(tmp / "disk") as mnt:
        # data.tdms on the full disk, the rest of the run folder beside it, so the summary (and
        # the final commands) can still be written: tests/test_run.py fills the whole folder.
        out = tmp / "disk-full"
        out.mkdir()
        (out / "data.tdms").symlink_to(mnt / "data.tdms")
        exp = experiment(tmp, duration=60, name="fill.yaml")
        proc = rtctl("run", "--sim", "--fast", "--experiment", str(exp), "--out", str(out), env=env, timeout=120)
        # The fault starts when the disk fills: after the last row that made it to the disk.
        last_on_disk = int(read_run_data(out / "data.tdms")["tick"][-1])
        # On simulated time the loop runs ahead of the writer process by up to the recorder's
        # pool of blocks (32 x 0.1 s) before it waits; the full disk shows when the writer
        # reaches it. In real time the writer keeps up and the lag is a block or two.
        pool_ticks = 32 * 100
        row = measure(out, start_tick=last_on_disk, kind_re="record_error", max_detect=pool_ticks,
                      exit_code=proc.returncode, want_exit=3, rows_check="disk",
                      note="detection from the last row on disk (the writer saves 0.1 s blocks); the vent's "
                           "rows cannot reach the full disk, the final commands are the summary's")
        if "No space left on device" not in proc.stdout:
            row["ok"], row["why"] = False, row["why"] + ["no 'No space left on device' in the output"]
        add("disk full", "sim, fast, data.tdms on a 256 KiB tmpfs", "record_error", row)


# --- on the simulated card -------------------------------------------------------------
def start_card() -> tuple[subprocess.Popen, int]:
    proc = popen("simcard", "--config", str(RIG), "--port", "0")
    line = proc.stdout.readline()
    m = re.search(r"127\.0\.0\.1:(\d+)", line)
    if not m:
        stop(proc)
        raise AssertionError(f"simcard did not start: {line!r}")
    return proc, int(m.group(1))


def rig_on_card(tmp: Path, port: int) -> Path:
    """rig.yaml pointed at the card at 100 Hz, on-demand timing, overrun limits a loaded box meets."""
    text = re.sub(r"  rate_hz: 1000.*", "  rate_hz: 100", RIG.read_text())
    text += "\nsafety: {overrun_consecutive: 50, overrun_window_max: 500}\n"
    text = re.sub(r"  timing: hardware.*", "  timing: on_demand", text)
    text = re.sub(r"  heartbeat_line: .*\n", "", text)
    text = re.sub(r"  # grpc: .*", f'  grpc: {{address: "127.0.0.1:{port}", session: rtctl}}', text)
    path = tmp / f"rig-on-card-{port}.yaml"
    path.write_text(text)
    return path


CARD_HOLD = "kind: experiment\nname: {name}\nduration_s: hold\nstart_at: atmosphere\n" \
            "setpoints:\n  all:\n    - hold: {{duration_s: 1}}\n"


def run_kill9_vent(tmp: Path, env: dict) -> None:
    card, port = start_card()
    try:
        cfg = rig_on_card(tmp, port)
        exp = tmp / "card-hold.yaml"
        exp.write_text(CARD_HOLD.format(name="kill9"))
        out = tmp / "kill9"
        proc = popen("run", "--config", str(cfg), "--experiment", str(exp), "--out", str(out), env=env)
        try:
            assert wait_for(lambda: socket_of(out) is not None), "no status socket"
            time.sleep(1.5)    # filling: the valves well open when the process dies
            st = status_tick(socket_of(out))
            rows_then = st["tick"] - st["missed_ticks"]
            proc.kill()
            proc.wait(timeout=10)
        finally:
            stop(proc)
        t0 = time.monotonic()
        vent = rtctl("vent", "--config", str(cfg), env=env, timeout=60)
        vent_s = time.monotonic() - t0
    finally:
        stop(card)
    wait_for(lambda: len(read_run_data(out / "data.tdms")["t_s"]) >= rows_then, timeout=10)  # the writer's last block
    rows = len(read_run_data(out / "data.tdms")["t_s"])
    m = re.search(r"vented: upper valve (\S+) V, lower valve (\S+) V", vent.stdout)
    final = [float(m.group(1)), float(m.group(2))] if m else None
    why = []
    if proc.returncode != -signal.SIGKILL:
        why.append(f"exit {proc.returncode}")
    if (out / "summary.json").exists():
        why.append("a summary after SIGKILL")
    if vent.returncode != 0 or final != SAFE:
        why.append(f"rtctl vent: {vent.returncode} {vent.stdout[-300:]} {vent.stderr[-300:]}")
    if rows < rows_then:
        why.append(f"{rows} rows on disk < {rows_then} recorded by the status query")
    add("SIGKILL + rtctl vent", "NI backend on simcard, 100 Hz", "no vent by rtctl; rtctl vent to safe_v",
        {"got": "killed", "exit": f"-9, vent {vent.returncode}", "detect": None,
         "vent": f"rtctl vent {vent_s:.1f} s", "final": final, "final_state": "-",
         "rows": f"{rows} / >= {rows_then}", "ok": not why, "why": why, "rate": 100,
         "note": "rows expected: ticks run at a status query just before the kill"})


def run_card_gone(tmp: Path, env: dict) -> None:
    card, port = start_card()
    try:
        cfg = rig_on_card(tmp, port)
        exp = tmp / "card-gone.yaml"
        exp.write_text(CARD_HOLD.format(name="gone"))
        out = tmp / "card-gone"
        proc = popen("run", "--config", str(cfg), "--experiment", str(exp), "--out", str(out), env=env)
        try:
            assert wait_for(lambda: socket_of(out) is not None), "no status socket"
            time.sleep(1.5)
            st = status_tick(socket_of(out))
            card.kill()       # the device is gone: every gRPC call from now on fails
            card.wait(timeout=10)
            proc.communicate(timeout=60)
        finally:
            stop(proc)
    finally:
        stop(card)
    # rtctl vents at once, but the card is gone: the vent's writes fail too, which the cause
    # says; the final commands are the last ones the card took (nothing can reach it now).
    row = measure(out, start_tick=st["tick"], kind_re="read_fault|write_fault", max_detect=10,
                  exit_code=proc.returncode, want_exit=3, check_final=False,
                  note="detection from a status query just before the card's process was killed; "
                       "the vent is attempted at once and fails (card gone): final commands are the last "
                       "the card took")
    s = json.loads((out / "summary.json").read_text())
    last_cause = s["transitions"][-1]["cause"] if s["transitions"] else ""
    if not (s["final_state"] == "fault" and "vent FAILED" in s["faults"][0]["cause"]
            and s["vent_confirmed"] is False and "VENT FAILED: the valves could not be reached" in last_cause):
        row["ok"], row["why"] = False, row["why"] + [f"vent failure not reported: {s['faults']} {s['final_state']}"]
    row["vent"] = "attempted, failed"
    add("backend disappears", "NI backend on simcard, 100 Hz", "read_fault, vent attempted", row)


# --------------------------------------------------------------------------- the table
def fmt(v) -> str:
    if v is None:
        return "-"
    if isinstance(v, list):
        return " / ".join(f"{x:g}" for x in v)
    return str(v)


def write_table(seconds: float) -> None:
    lines = [
        "# Fault matrix",
        "",
        f"Generated {dt.datetime.now(dt.timezone.utc):%Y-%m-%d %H:%M} UTC by `python -m pytest "
        f"tests/test_fault_matrix.py` (as root, for the tmpfs) in {seconds:.0f} s on {os.uname().nodename}.",
        "",
        "Detection: ticks from the fault's start to the trip. Vent: ticks from the trip to the first "
        "recorded row with every valve at `safe_v` (0 V). Final commands: upper / lower valve, V "
        "(5 V = `rest_v`, after a confirmed vent; 0 V = `safe_v`, vent not confirmed). Rows: in "
        "`data.tdms` / expected (the loop's ticks that read a sample, plus the vent's rows). The sim "
        "runs at 1 kHz (a tick is 1 ms), the NI backend on `rtctl simcard` at 100 Hz (10 ms).",
        "",
        "| case | mode | expected | got | exit | detection, ticks | vent, ticks | final commands, V | rows | pass | notes |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in ROWS:
        lines.append(f"| {r['case']} | {r['mode']} | {r['expected']} | {r['got']} ({r['final_state']}) | "
                     f"{r['exit']} | {fmt(r['detect'])} | {fmt(r['vent'])} | {fmt(r['final'])} | {r['rows']} | "
                     f"{'pass' if r['ok'] else 'FAIL: ' + '; '.join(r['why'])} | {r['note']} |")
    TABLE.write_text("\n".join(lines) + "\n")


def test_fault_matrix(tmp_path):
    assert set(SIM_CASES) == set(FAULT_KINDS)
    env = {**os.environ, "RUNTIME_DIRECTORY": str(tmp_path)}   # status sockets of our own
    env.pop("NOTIFY_SOCKET", None)
    t0 = time.monotonic()
    ROWS.clear()
    run_sim_faults(tmp_path, env)
    run_signal(tmp_path, env, signal.SIGTERM)
    run_signal(tmp_path, env, signal.SIGINT)
    run_stall(tmp_path, env)
    run_disk_full(tmp_path, env)
    run_kill9_vent(tmp_path, env)
    run_card_gone(tmp_path, env)
    write_table(time.monotonic() - t0)
    bad = [(r["case"], r["why"]) for r in ROWS if not r["ok"]]
    assert not bad, bad
    assert len(ROWS) == len(FAULT_KINDS) + 6

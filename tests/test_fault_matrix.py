"""The fault matrix: every way a run can end badly, each measured, written to
``benchmarks/FAULT_MATRIX.md``, all asserted to pass.

Rows: every fault kind the sim injects (``hal.faults.FAULT_KINDS``, on the fast sim),
SIGTERM and SIGINT (real time), a loop stall (a real-time read blocking longer than
``safety.stall_timeout_s``), a full disk (a 256 KiB tmpfs: needs root, as CI runs), and on
the simulated PXI-6070E (``rtctl simcard``, the NI backend at 100 Hz): SIGKILL then
``rtctl vent``, and the card disappearing mid-run (its process killed). The cascade's own,
on the fast sim and on the card: the stroke beyond its limit (a resonant shake of the
passive strut: a latched fault), the outer loop's payload sensor failing (NaN, stuck, at
its range's end: the run goes on ``degraded``), and the force demand saturating (counted).

The table is written to ``benchmarks/FAULT_MATRIX.md`` only when ``RTCTL_WRITE_FAULT_MATRIX=1``
is set, so that a test run leaves the tree clean.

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
import pytest

from conftest import small_tmpfs, socket_of, wait_for
from hal.faults import FAULT_KINDS
from rtctl.runtime.record import STATE_CODES, ending, read_run_data

ROOT = Path(__file__).resolve().parents[1]
SIM = ROOT / "config" / "sim.yaml"
RIG = ROOT / "config" / "rig.yaml"
TABLE = ROOT / "benchmarks" / "FAULT_MATRIX.md"
SAFE, REST = [0.0, 0.0], [5.0, 5.0]     # safe_v and rest_v of both chambers, sim.yaml and rig.yaml
VENTING = STATE_CODES["venting"]
DEGRADED = STATE_CODES["degraded"]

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
            want_exit: int, rows_check: str = "exact", check_final: bool = True, note: str = "",
            min_detect: int = 0) -> dict:
    """One row of the matrix from a run folder (summary.json, data.tdms)."""
    s = json.loads((out / "summary.json").read_text())
    d = read_run_data(out / "data.tdms")
    rate = s["timing"]["rate_hz"]
    ticks = s["timing"]["ticks"]
    state, tick = d["state"], d["tick"].astype(int)
    cmd = np.array([d["upper.command_v"], d["lower.command_v"]])
    fault = s["faults"][0] if s["faults"] else None
    venting = np.nonzero(ending(state))[0]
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
    # Rows: the loop's ticks that read a sample (summary ticks: a late read or a failed read is
    # not one, and has no row), plus the vent's rows after the tripping tick.
    rows_file, rows_summary = len(d["t_s"]), s["rows"]
    # A tripping tick that read a sample has its row among the venting rows (counted once); a
    # read fault's tick read none.
    read_fault = bool(fault and fault["kind"] == "read_fault")
    expected = ticks - (1 if len(venting) and not read_fault else 0) + len(venting)
    if rows_check == "exact":
        rows_ok = rows_file == rows_summary == expected
        rows_txt = f"{rows_file} / {expected}"
    elif rows_check == "stall":   # the loop thread lives on while the supervisor stops the run: the read
        rows_ok = rows_file == rows_summary and expected - 1 <= rows_file <= expected   # it was stuck in
        rows_txt = f"{rows_file} / {expected}"                                         # may return first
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
    if detect is not None and not (min_detect <= detect <= max_detect):
        failures.append(f"detected after {detect} ticks, want {min_detect}..{max_detect}")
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
    """The loop stall's row. Guards the tick the supervisor names: the read that blocked, after
    the last row read before the block by no more than the ticks skipped between the two."""
    out = tmp / "stall"
    exp = experiment(tmp, "{kind: read_block, at_s: 2.5, block_s: 3.0}", duration="hold", name="stall.yaml")
    proc = rtctl("run", "--sim", "--experiment", str(exp), "--out", str(out), env=env, timeout=60)
    # In real time the sim's faults go by its own clock (from the backend's start), the ticks'
    # numbers by the loop's deadlines (from tick 0's end) and a host's stalls skip ticks: the
    # read that blocks is the first at 2.5 s or later on the sim's clock, which need not be
    # tick 2500 (CI saw 2499). It is the tick after the last row read before 2.5 s; that row
    # must be near 2.5 s (the block came when the experiment said), and the supervisor must
    # name the tick that blocked.
    # The read that blocked may come after the last row by the ticks a late wake skipped just
    # before it, and only by those: the run's missed ticks less those before that row (each a
    # tick with no row, up to it), not the missed ticks anywhere in the run.
    d = read_run_data(out / "data.tdms")
    before = np.flatnonzero(d["t_s"] < 2.5)
    last = int(d["tick"][before[-1]]) if len(before) else -10
    missed = json.loads((out / "summary.json").read_text())["timing"]["missed_ticks"]
    skipped = missed - (last + 1 - int(np.count_nonzero(d["tick"] <= last)))
    row = measure(out, start_tick=last + 1, kind_re="stall", max_detect=skipped,
                  exit_code=proc.returncode, want_exit=3, rows_check="stall")
    if not len(before) or not 2.4 <= d["t_s"][before[-1]] < 2.5:
        row["ok"] = False
        row["why"].append(f"the last row before the block at {d['t_s'][before[-1]] if len(before) else None} s, "
                          "want 2.4 .. 2.5 s")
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


# --- the cascade ------------------------------------------------------------------------
# The strut's own: a shake of the passive strut at its resonance (0.6 m/s^2 at 1.95 Hz grows
# the stroke past limits.max_stroke_mm, 15 mm); the outer loop on random excitation with its
# payload sensor failing at 8 s; the outer loop with its setpoints held to a narrow window
# (isolation.setpoint_range 4.2 .. 4.45 kgf/cm2 gauge: 74 N up and 110 N down about the air
# spring's) shaken three times as hard, so the demand exceeds what the chambers may give. The
# strut as configured has far more force than its stroke limit lets the skyhook ask for
# (about k x 15 mm = 270 N against 1,600 N up and 2,400 N down). The window lifts the payload
# more gently than it brakes it: on the card the run starts with the payload on its end stop
# (rtctl vents when it opens the card), and a window as strong up as down overshoots past
# the stroke limit when it lifts the payload off (seen: a 'stroke' trip 1.5 s in).
RESONANT = "excitation: {{kind: sine, amplitude_m_s2: {amp}, frequency_hz: 1.95, duration_s: 30, start_s: 0.5}}\n"
SHAKE = "excitation: {{kind: random, rms_m_s2: {rms}, band_hz: [0.5, 20], duration_s: {dur}, start_s: 0.5}}\n"
ACTIVE = "isolation: {skyhook_damping_ratio: 0.3, geophone_extend_to_hz: 0.2}\n"
NARROW = ("isolation: {skyhook_damping_ratio: 0.3, geophone_extend_to_hz: 0.2, "
          "setpoint_range: [4.2 kgf/cm2 gauge, 4.45 kgf/cm2 gauge]}\n")
# On the card the rig is config/rig.yaml's, whose geophone is flat to DC (no natural frequency
# given): nothing to compensate, and the experiment may not ask for it.
ACTIVE_CARD = "isolation: {skyhook_damping_ratio: 0.3}\n"
NARROW_CARD = "isolation: {skyhook_damping_ratio: 0.3, setpoint_range: [4.2 kgf/cm2 gauge, 4.45 kgf/cm2 gauge]}\n"
CASCADE_SENSOR_CASES = {   # case -> (fault line, at_s, the cause's words, most ticks from start to degraded)
    "payload sensor dropout": ("{kind: sensor_dropout, sensor: payload_velocity, at_s: 8.0}", 8.0, "reading is nan", 1),
    "payload sensor stuck": ("{kind: sensor_stuck, sensor: payload_velocity, at_s: 8.0}", 8.0, "unchanged", 700),
    "payload sensor out of range": ("{kind: sensor_spike, sensor: payload_velocity, at_s: 8.0, duration_s: 2.0, "
                                    "offset: 1.0}", 8.0, "range limit", 1),
}


def cascade_experiment(tmp: Path, name: str, body: str, faults: str = "", duration: float = 16,
                       rig: Path = SIM) -> Path:
    path = tmp / f"{name}.yaml"
    path.write_text(f"kind: experiment\nrig: {rig}\nname: {name}\nduration_s: {duration}\n" + body
                    + (f"faults:\n  - {faults}\n" if faults else ""))
    return path


def first_row(d: dict, mask: np.ndarray) -> int | None:
    idx = np.nonzero(mask)[0]
    return int(d["tick"][idx[0]]) if len(idx) else None


def first_beyond(d: dict, limit: float = 0.015) -> int | None:
    """The first controlled row beyond the stroke limit after the stroke was inside it (a run on
    the card starts with the payload on its end stop: the limit arms once it is lifted)."""
    inside = np.nonzero(np.abs(d["stroke_m"]) <= limit)[0]
    if not len(inside):
        return None
    later = np.arange(len(d["t_s"])) > inside[0]
    return first_row(d, later & (np.abs(d["stroke_m"]) > limit))    # the tripping tick's row says venting


def stuck_since(d: dict, name: str = "payload_velocity_m_s") -> int | None:
    """The tick from which a sensor's reading stayed bit-identical up to the degradation."""
    x, deg = d[name], np.nonzero(d["state"] == DEGRADED)[0]
    if not len(deg):
        return None
    i = deg[0]
    while i > 0 and x[i - 1] == x[deg[0]]:
        i -= 1
    return int(d["tick"][i])


def degraded_row(out: Path, s: dict, start_tick: int, max_detect: int, words: str, exit_code: int,
                 note: str) -> dict:
    """A run that should go on degraded: its detection, the force ramped down, the run complete."""
    d = read_run_data(out / "data.tdms")
    why = []
    deg = s.get("isolation", {}).get("outer_loop", {}) or {}
    at = first_row(d, d["state"] == DEGRADED)
    detect = None if at is None else at - start_tick
    if exit_code != 0 or s["end_reason"] != "completed" or s["faults"]:
        why.append(f"exit {exit_code}, end {s['end_reason']}, faults {s['faults']}")
    if deg.get("state") != "dropped" or not deg.get("dropped") or words not in deg["dropped"]["cause"]:
        why.append(f"outer loop {deg}")
    if detect is None or not 0 <= detect <= max_detect:
        why.append(f"degraded after {detect} ticks, want 0..{max_detect}")
    if not any(t["to"] == "degraded" for t in s["transitions"]):
        why.append("no transition to degraded")
    events = (out / "events.jsonl").read_text()
    if '"to": "degraded"' not in events:
        why.append("no degraded state event in events.jsonl")
    rate = s["timing"]["rate_hz"]
    if at is not None:     # the force ramps to nothing within dropout_ramp_s (1 s) and stays there
        after = d["tick"] >= at + int(1.1 * rate)
        if not (np.abs(d["force_n"][after & (d["state"] == DEGRADED)]) < 1e-6).all():
            why.append("the force did not ramp to zero")
    rows_ok = len(d["t_s"]) == s["rows"]
    if not rows_ok:
        why.append(f"rows {len(d['t_s'])} in the file, {s['rows']} in the summary")
    return {"got": f"degraded: {deg.get('dropped', {}).get('cause', '?') if deg.get('dropped') else '?'}",
            "exit": exit_code, "detect": detect, "vent": None, "final": s["final_commands_v"],
            "final_state": s["final_state"], "rows": f"{len(d['t_s'])} / {s['rows']}", "ok": not why,
            "why": why, "rate": rate, "note": note}


def run_cascade_sim(tmp: Path, env: dict) -> None:
    # the stroke beyond its limit: a latched fault, vented
    out = tmp / "stroke"
    exp = cascade_experiment(tmp, "stroke", "isolation: off\n" + RESONANT.format(amp=0.6), duration=30)
    proc = rtctl("run", "--sim", "--fast", "--experiment", str(exp), "--out", str(out), env=env, timeout=120)
    d = read_run_data(out / "data.tdms")
    row = measure(out, start_tick=first_beyond(d), kind_re="stroke", max_detect=1, exit_code=proc.returncode,
                  want_exit=3, note="passive strut, 0.6 m/s^2 at 1.95 Hz; detection from the first row beyond 15 mm")
    add("stroke beyond its limit", "sim, fast", "stroke", row)
    # the payload sensor fails: degraded, the run goes on
    for case, (line, at_s, words, max_detect) in CASCADE_SENSOR_CASES.items():
        out = tmp / case.replace(" ", "-")
        exp = cascade_experiment(tmp, case.replace(" ", "-"), ACTIVE + SHAKE.format(rms=0.2, dur=15), line)
        proc = rtctl("run", "--sim", "--fast", "--experiment", str(exp), "--out", str(out), env=env, timeout=120)
        s = json.loads((out / "summary.json").read_text())
        add(case, "sim, fast", "degraded, run goes on",
            degraded_row(out, s, int(round(at_s * 1000)), max_detect, words, proc.returncode,
                         "the force ramps to zero over dropout_ramp_s (1 s): the passive strut goes on"))
    # the force demand saturating: counted
    out = tmp / "saturation"
    exp = cascade_experiment(tmp, "saturation", NARROW + SHAKE.format(rms=0.6, dur=15))
    proc = rtctl("run", "--sim", "--fast", "--experiment", str(exp), "--out", str(out), env=env, timeout=120)
    add("force saturation", "sim, fast", "counted, no trip", saturation_row(out, proc.returncode))


def saturation_row(out: Path, exit_code: int) -> dict:
    s = json.loads((out / "summary.json").read_text())
    row = measure(out, start_tick=None, kind_re=None, max_detect=0, exit_code=exit_code, want_exit=0)
    sat = (s.get("isolation") or {}).get("outer_loop", {}).get("force_saturated_ticks", 0)
    d = read_run_data(out / "data.tdms")
    running = ~ending(d["state"])
    clipped = int(np.sum(np.abs(d["force_demand_n"] - d["force_n"])[running] > 1e-3))
    row["got"] = f"{sat} ticks saturated"
    row["note"] = (f"setpoints held to 4.2 .. 4.45 kgf/cm2 gauge, 0.6 m/s^2 random: {sat} ticks counted, "
                   f"{clipped} rows with the force limited")
    if not (sat > 0 and abs(sat - clipped) <= 2 and s["end_reason"] == "completed"):
        row["ok"], row["why"] = False, row["why"] + [f"saturated {sat}, clipped rows {clipped}, {s['end_reason']}"]
    return row


# --- on the simulated card -------------------------------------------------------------
def start_card(*extra: str) -> tuple[subprocess.Popen, int]:
    proc = popen("simcard", "--config", str(RIG), "--port", "0", *extra)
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


def run_cascade_card(tmp: Path, env: dict) -> None:
    """The cascade's rows on the card (NI backend, 100 Hz): the card plays the shaker
    (``rtctl simcard --excitation``) and the sensor's fault; the run's experiment has neither."""
    cases = [
        ("stroke beyond its limit", "isolation: off\n", RESONANT.format(amp=0.6), "", 30),
        ("payload sensor stuck", ACTIVE_CARD, SHAKE.format(rms=0.2, dur=20),
         "{kind: sensor_stuck, sensor: payload_velocity, at_s: 8.0}", 16),
        ("force saturation", NARROW_CARD, SHAKE.format(rms=0.6, dur=20), "", 16),
    ]
    for case, run_body, card_body, fault, duration in cases:
        name = "card-" + case.replace(" ", "-")
        card_exp = cascade_experiment(tmp, name + "-shaker", "isolation: off\n" + card_body, fault,
                                      duration=duration, rig=RIG)
        card, port = start_card("--start-at", "work_point", "--excitation", str(card_exp))
        try:
            cfg = rig_on_card(tmp, port)
            exp = cascade_experiment(tmp, name, run_body, duration=duration, rig=cfg)
            out = tmp / name
            proc = rtctl("run", "--config", str(cfg), "--experiment", str(exp), "--out", str(out), env=env,
                         timeout=180)
        finally:
            stop(card)
        assert proc.returncode != 2, f"{name}: refused: {proc.stderr[-500:]}"      # bad input, not a run
        mode = "NI backend on simcard, 100 Hz"
        if case.startswith("stroke"):
            d = read_run_data(out / "data.tdms")
            row = measure(out, start_tick=first_beyond(d), kind_re="stroke", max_detect=1, exit_code=proc.returncode,
                          want_exit=3, note="the card shakes the passive strut at resonance; it starts with the "
                                            "payload on its end stop (the limit arms once it is lifted)")
            add(case, mode, "stroke", row)
        elif case.startswith("payload"):
            s = json.loads((out / "summary.json").read_text())
            since = stuck_since(read_run_data(out / "data.tdms"))   # the card's 8 s are its own clock's
            add(case, mode, "degraded, run goes on",
                degraded_row(out, s, since if since is not None else -1, 70, "unchanged", proc.returncode,
                             "the card freezes the geophone's volts at its 8 s; detection from the first "
                             "frozen reading"))
        else:
            add(case, mode, "counted, no trip", saturation_row(out, proc.returncode))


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
        f"Generated {dt.datetime.now(dt.timezone.utc):%Y-%m-%d %H:%M} UTC by `RTCTL_WRITE_FAULT_MATRIX=1 python -m pytest -m slow -n 0 "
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
    if os.environ.get("RTCTL_WRITE_FAULT_MATRIX") == "1":   # only when asked: a test run leaves the tree clean
        TABLE.write_text("\n".join(lines) + "\n")


@pytest.mark.slow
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
    run_cascade_sim(tmp_path, env)
    run_cascade_card(tmp_path, env)
    write_table(time.monotonic() - t0)
    bad = [(r["case"], r["mode"], r["why"], r["note"]) for r in ROWS if not r["ok"]]
    assert not bad, bad
    assert len(ROWS) == len(FAULT_KINDS) + 6 + 2 + len(CASCADE_SENSOR_CASES) + 3

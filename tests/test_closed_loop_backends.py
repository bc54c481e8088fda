"""The same closed-loop step on both backends: the sim, and the NI backend through the real
nidaqmx gRPC client against ``rtctl simcard`` (the simulated PXI-6070E, the rig's physics
behind its channels). Both must track within the same bounds.

Also: ``kill -9`` of a run on the card, then ``rtctl vent``, leaves the card's outputs at
the safe commands (E-series cards hold their last output; only an active write vents).
"""

import json
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from conftest import status_when, wait_for
from hal.physics import KGF_CM2

ROOT = Path(__file__).resolve().parents[1]
RIG = ROOT / "config" / "rig.yaml"
SIM = ROOT / "config" / "sim.yaml"

EXPERIMENT = """kind: experiment
name: step-both
duration_s: 8
start_at: atmosphere
setpoints:
  all:
    - hold: {duration_s: 4}
    - step: {to: 4.6 kgf/cm2 gauge, duration_s: 4}
"""


def rtctl(*args, **kw):
    return subprocess.run([sys.executable, "-m", "rtctl", *args], capture_output=True, text=True, **kw)


def card(*extra: str):
    """``rtctl simcard`` on a free loopback port; yields the port; always stopped."""
    proc = subprocess.Popen([sys.executable, "-m", "rtctl", "simcard", "--config", str(RIG), "--port", "0", *extra],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        line = proc.stdout.readline()
        m = re.search(r"127\.0\.0\.1:(\d+)", line)
        assert m, (line, proc.stderr.read() if proc.poll() is not None else "")
        yield int(m.group(1))
    finally:
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            proc.kill()


@pytest.fixture
def simcard(tmp_path):
    yield from card()


RATE = 100  # Hz: each gRPC call to the Python card costs 0.3-1 ms on these shared machines


def loosened(text: str) -> str:
    """The loop rate for the card, and overrun limits that a loaded 2-core CI box can meet."""
    text = re.sub(r"  rate_hz: 1000.*", f"  rate_hz: {RATE}", text)
    text = re.sub(r"\n  overrun_consecutive: .*\n  overrun_window_max: .*\n", "\n", text)   # sim.yaml's own
    loose = "  overrun_consecutive: 50\n  overrun_window_max: 500\n"
    if "\nsafety:" in text:                   # a key given twice is refused: add to the block
        return re.sub(r"\nsafety:[^\n]*\n", lambda m: m.group(0) + loose, text, count=1)
    return text + "\nsafety:\n" + loose


def rig_on_card(tmp_path: Path, port: int, timing: str = "hardware") -> Path:
    """The rig config pointed at the simulated card, no heartbeat line. ``hardware`` timing,
    the rig's: the card paces the loop and stamps each scan with its own clock (on demand, a
    host timestamp taken after a gRPC reply that a loaded machine delayed can make two scans
    50 ms apart look 4 ms apart, and the rate check trips). ``on_demand`` where a run is held
    to the sim's bounds: hardware timing puts each command out a clock later (10 ms at 100 Hz,
    1 ms on the rig at 1 kHz), a delay the sim has not."""
    text = loosened(RIG.read_text())
    assert "  timing: hardware" in text
    if timing != "hardware":
        text = re.sub(r"  timing: hardware.*", f"  timing: {timing}", text)
    text = re.sub(r"  heartbeat_line: .*\n", "", text)
    text = re.sub(r"  # grpc: .*", f'  grpc: {{address: "127.0.0.1:{port}", session: rtctl}}', text)
    path = tmp_path / "rig-on-card.yaml"
    path.write_text(text)
    return path


@pytest.mark.slow
def test_the_card_clocks_the_loop_through_injected_faults_and_a_stopped_process(tmp_path):
    """Hardware timing on the real clock at 100 Hz: ``rtctl simcard`` drops 3 clocks at scan
    300, hands scan 500 over 25 ms late and reports the write after scan 700 late, and the
    test stops the rtctl process twice for 35 ms (SIGSTOP, as a host stalls it). Every row's
    tick is the card's scan (less the first), the run's missed ticks are the scans the card
    took and never handed over, and its late samples are the card's late reads and writes:
    nothing counted twice, no tick ahead of the card. A late write does not end the run.
    Guards each stall's own late read: each stop must have one among the scans the run was at
    when it was stopped (any two late reads elsewhere do not stand for the stops)."""
    report = tmp_path / "card.json"
    gen = card("--start-at", "work_point", "--drop", "300:3", "--delay", "500:0.025", "--late-write", "700",
               "--report", str(report))
    port = next(gen)
    try:
        cfg = rig_on_card(tmp_path, port)
        exp = tmp_path / "exp.yaml"
        exp.write_text(EXPERIMENT.replace("start_at: atmosphere\n", "").replace("duration_s: 8", "duration_s: 12"))
        out = tmp_path / "run"
        proc = subprocess.Popen([sys.executable, "-m", "rtctl", "run", "--config", str(cfg), "--experiment",
                                 str(exp), "--out", str(out)], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                text=True)
        stopped = []                               # per stop: the run's ticks said just before and after
        try:
            for at in (390, 590):                  # two stalls of the whole process, 35 ms each, at the
                before = status_when(proc, out, at, key="tick")["tick"]   # card's scans ~400 and ~600:
                proc.send_signal(signal.SIGSTOP)                          # clear of its faults
                time.sleep(0.035)                  # the stall's length (SIGSTOP to SIGCONT), not a wait
                proc.send_signal(signal.SIGCONT)
                stopped.append((before, status_when(proc, out, 0, key="tick")["tick"]))
            _, stderr = proc.communicate(timeout=120)
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.wait()
    finally:
        gen.close()                                # SIGTERM: the card writes its report
    assert proc.returncode == 0, stderr[-2000:]
    from rtctl.runtime.record import read_run_data

    s = json.loads((out / "summary.json").read_text())
    card_says = json.loads(report.read_text())
    assert s["end_reason"] == "completed" and s["faults"] == [], s["faults"]
    d = read_run_data(out / "data.tdms")
    scans = card_says["scans"]
    n = len(d["tick"])
    assert d["tick"].astype(int).tolist() == [k - scans[0] for k in scans[:n]]      # the card's numbering
    from rtctl.runtime.record import controlled

    end = int(np.flatnonzero(~controlled(d["state"]))[0])      # the tick that ended the run (then the vent's reads)
    last = scans[0] + int(d["tick"][end])                     # ...as the card numbers it
    handed = [k for k in scans if k <= last]
    t = s["timing"]
    assert t["missed_ticks"] == last - scans[0] + 1 - len(handed)
    late = [x for x in card_says["late_reads"] if x[0] <= last]
    assert t["late_samples"] == len(late) + len(card_says["late_writes"])
    assert card_says["late_writes"] == [700] and card_says["faults_left"] == {}
    # A late read reports the clocks it missed and hands over no scan of its own, so each costs
    # its missed clocks + 1. The drop holds scan 300's read for 3 clocks: (303, 3). Scan 500
    # comes 25 ms late, so the next read finds 502: a late read of 1. A 35 ms stop right after
    # scan k misses 1 or 2 clocks: the read pending then is answered with k + 1 while the
    # process is stopped, and the next read comes at k + 3.5 or later, so it finds k + 3 or k + 4.
    assert t["missed_ticks"] == sum(m + 1 for _, m in late), late
    delayed = [x for x in late if 501 <= x[0] <= 510]             # 502, or later if the host stalls too
    assert [303, 3] in late and delayed and delayed[0][1] >= 1, late
    stops = [x for x in late if x != [303, 3] and x != delayed[0]]
    assert all(m >= 1 for _, m in stops), late                 # the stops' (host stalls may add others)
    # Each stop's own late read: the read finds k + 3 or k + 4 for a stop after scan k, which is
    # at or after the tick the status said just before the SIGSTOP and at or before the one it
    # said after the SIGCONT (it may answer before the loop's first read then); from 2 scans
    # past the first (a clock's room) to 10 (100 ms) past the second, for a host's own stalls.
    for before, after in stopped:
        mine = [x for x in stops if scans[0] + before + 2 <= x[0] <= scans[0] + after + 10]
        assert mine, (before, after, scans[0], late)
    assert t["mpc_steps"] + t["mpc_periods_skipped"] == t["mpc_steps_due"]


def step_metrics(out: Path) -> dict:
    s = json.loads((out / "summary.json").read_text())
    assert s["end_reason"] == "completed" and s["final_state"] == "vented", s
    return {n: c["segments"][1] for n, c in s["chambers"].items()}


@pytest.mark.slow                  # a real-time daemon: the slow set, one test at a time (.ci/run)
def test_same_step_tracks_within_the_same_bounds_on_sim_and_on_the_card(tmp_path, simcard):
    exp = tmp_path / "exp.yaml"
    exp.write_text(EXPERIMENT)
    sim_rig = tmp_path / "sim200.yaml"
    sim_rig.write_text(loosened(SIM.read_text()))
    runs = {}
    for name, cfg, extra in (("sim", sim_rig, ["--fast"]), ("ni", rig_on_card(tmp_path, simcard, "on_demand"), [])):
        out = tmp_path / name
        proc = rtctl("run", "--config", str(cfg), "--experiment", str(exp), "--out", str(out), *extra, timeout=120)
        assert proc.returncode == 0, proc.stderr[-2000:]
        runs[name] = step_metrics(out)
    for backend, chambers in runs.items():
        for chamber, seg in chambers.items():
            where = f"{backend}/{chamber}"
            assert seg["overshoot_pct"] is not None and seg["overshoot_pct"] < 6.0, (where, seg)
            assert seg["settling_time_s"] is not None and seg["settling_time_s"] < 3.5, (where, seg)   # settles inside the 4 s step
            assert abs(seg["steady_state_error_pa"]) < 0.015 * KGF_CM2, (where, seg)
    summary = json.loads((tmp_path / "ni" / "summary.json").read_text())
    assert summary["backend"] == "ni" and summary["final_commands_v"] == [5.0, 5.0]


@pytest.mark.slow                  # a real-time daemon: the slow set, one test at a time (.ci/run)
def test_kill_9_then_rtctl_vent_leaves_the_card_at_the_safe_commands(tmp_path, simcard):
    cfg = rig_on_card(tmp_path, simcard)
    exp = tmp_path / "hold.yaml"
    exp.write_text("kind: experiment\nname: hold\nduration_s: hold\nstart_at: atmosphere\n"
                   "setpoints:\n  all:\n    - hold: {duration_s: 1}\n")
    out = tmp_path / "run"
    proc = subprocess.Popen([sys.executable, "-m", "rtctl", "run", "--config", str(cfg), "--experiment", str(exp),
                             "--out", str(out)], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        st = status_when(proc, out, 2.0)  # filling: the valves are well open when the process dies
        rows_then = st["tick"] - st["missed_ticks"]
        proc.kill()
        proc.wait(timeout=10)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == -signal.SIGKILL
    # The data written so far still opens, every row up to a status query just before the kill
    # (the recorder's writer, a process of its own, writes the blocks it was given).
    from rtctl.runtime.record import read_run_data
    wait_for(lambda: len(read_run_data(out / "data.tdms")["t_s"]) >= rows_then, timeout=10)
    rows = len(read_run_data(out / "data.tdms")["t_s"])
    assert rows >= rows_then >= 150, (rows, st)
    # The card held the last commands after the process died: the pressure is still up.
    time.sleep(1.0)
    first = rtctl("vent", "--config", str(cfg), timeout=60)
    assert first.returncode == 0, first.stderr
    assert "vented: upper valve 0 V, lower valve 0 V" in first.stdout
    assert min(gauge(first.stdout)) > 2.0, first.stdout
    # The safe commands stay on the card after rtctl vent exits: the chambers empty.
    time.sleep(2.0)
    second = rtctl("vent", "--config", str(cfg), timeout=60)
    assert second.returncode == 0, second.stderr
    assert max(gauge(second.stdout)) < 0.3, second.stdout


def gauge(stdout: str) -> list[float]:
    """The pressures 'rtctl vent' reports, kgf/cm2 gauge."""
    line = next(l for l in stdout.splitlines() if l.startswith("pressures now:"))
    return [float(x) for x in re.findall(r"(-?\d+\.\d+) kgf/cm2 gauge", line)]


def test_rig_config_without_the_ni_driver_is_one_clear_line(tmp_path):
    proc = rtctl("run", "--config", str(RIG), "--out", str(tmp_path / "run"), cwd=tmp_path, timeout=60)
    assert proc.returncode == 2 and "Traceback" not in proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and "install NI-DAQmx" in lines[0] and f"{RIG}: backend: ni:" in lines[0]
    assert not (tmp_path / "run").exists()       # nothing half-done: no run folder


@pytest.mark.parametrize("edit, words", [
    (("device: PXI1Slot2", "device: PXI1Slot9"), ["PXI1Slot9", "PXI1Slot2"]),          # names what was found
    (("product_type: PXI-6070E", "product_type: PXI-6259"), ["PXI-6259", "PXI-6070E"]),
    (("channel: ai1,", "channel: ai31,"), ["ai31"]),
])
def test_a_wrong_device_product_or_channel_on_the_card_is_one_line_exit_2(tmp_path, simcard, edit, words):
    cfg = rig_on_card(tmp_path, simcard)
    cfg.write_text(cfg.read_text().replace(*edit))
    proc = rtctl("run", "--config", str(cfg), "--out", str(tmp_path / "run"), timeout=60)
    assert proc.returncode == 2 and "Traceback" not in proc.stderr, proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1, lines
    for w in words:
        assert w in lines[0], lines[0]
    assert not (tmp_path / "run").exists()


@pytest.mark.slow
def test_the_cascade_isolates_on_the_card_through_nidaqmx(tmp_path):
    """The outer loop at 100 Hz on the NI backend: the card plays the shaker (random, 0.5-20 Hz)
    under the payload and serves the strut's sensors; the run completes and isolates."""
    shaker = tmp_path / "shaker.yaml"
    shaker.write_text(f"kind: experiment\nrig: {RIG}\nname: shaker\nisolation: off\n"
                      "excitation: {kind: random, rms_m_s2: 0.2, band_hz: [0.5, 20], duration_s: 40, start_s: 0.5}\n")
    gen = card("--start-at", "work_point", "--excitation", str(shaker))
    port = next(gen)
    try:
        cfg = rig_on_card(tmp_path, port, "on_demand")
        exp = tmp_path / "active.yaml"
        exp.write_text(f"kind: experiment\nrig: {cfg}\nname: card-active\nduration_s: 30\n"
                       "isolation: {skyhook_damping_ratio: 0.3}\n"
                       "excitation: {kind: external, band_hz: [0.5, 20]}\n")     # the card's shaker: rtctl plays none
        out = tmp_path / "run"
        proc = rtctl("run", "--config", str(cfg), "--experiment", str(exp), "--out", str(out), timeout=180)
    finally:
        gen.close()
    assert proc.returncode == 0, proc.stderr[-2000:]
    s = json.loads((out / "summary.json").read_text())
    assert s["backend"] == "ni" and s["end_reason"] == "completed" and s["faults"] == []
    assert s["timing"]["rate_hz"] == RATE
    iso = s["isolation"]
    assert iso["outer_loop"]["state"] == "active" and iso["kind"] == "external" and iso["method"] == "H1"
    assert iso["band_hz"] == [0.5, 20.0]                     # the shaker's band, as the experiment says
    # skyhook at zeta 0.3: a few dB at most where the passive strut has +15 dB (tests/test_cascade.py)
    assert iso["peak"]["magnitude_db"] < 6.0, iso["peak"]
    assert abs(iso["peak"]["magnitude_db"] - iso["predicted_peak"]["magnitude_db"]) <= 3.0, iso
    assert iso["base_accel_rms_m_s2"] == pytest.approx(0.2, rel=0.25)

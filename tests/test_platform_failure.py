"""One strut fails (issue 26, part 5): under ``platform.on_strut_fault: hold`` (the default) a
strut's own fault takes that strut out (its valves held at their work-point commands) and the
run goes on degraded, the strut named in the status, events.jsonl, data.tdms and summary.json;
a second strut's fault, a pressure past its limits, or ``on_strut_fault: vent`` vent the
platform; the hexapod, left with rank 5, ends active isolation and says why.

The runs are short fast-sim runs through ``rtctl.cli.main`` in this process, the stop's plot
and 6x6 estimate left out (no test here reads them). The fault in each is strut s3's lower
valve stuck closed (5.0 V, the valve's centre): the chamber drains through its bleed and the
strut sinks onto its end stop a few tenths of a second later, which the stroke check sees."""

import json
import math
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import yaml

from rtctl.analysis.transmissibility6 import degraded_from
from rtctl.cli import EXIT_FAULT, main
from rtctl.config import load_rig
from rtctl.plant import chamber_models, with_static_work_points
from rtctl.platform import load_platform
from rtctl.runtime.record import STATE_CODES, read_run_changes, read_run_data
from rtctl.runtime.status import format_status
from rtctl.runtime.status import loop_snapshot as real_snapshot

ROOT = Path(__file__).resolve().parents[1]
PLATFORM = ROOT / "config" / "platform.yaml"
HEXAPOD = ROOT / "config" / "hexapod.yaml"
STRUCK = {"kind": "valve_stuck", "at_s": 0.5, "chamber": "s3_lower", "value_v": 5.0}   # s3's valve stuck closed
#: Each run's own status at its end, by run folder: what rtctl status answers from the run's loop
#: (rtctl.runtime.status.loop_snapshot, as rtctl.run gives it to its status socket) once it stopped
FINAL_STATUS: dict = {}


def run(tmp_path: Path, faults: list, *, rig: Path = PLATFORM, mode: str = "modal", duration_s: float = 2.0,
        name: str = "run") -> tuple[int, Path, dict, list]:
    """A short run of the rig's outer loop (``mode``) on a six-axis random base with
    ``faults``: exit status, run folder, summary, events."""
    exp = tmp_path / f"{name}.yaml"
    iso = ({"mode": mode, "skyhook_damping_ratio": 0.5} if mode != "modal" else
           {"mode": "modal", "modes": [{"damping_ratio": 0.5}] * 6})
    exp.write_text(yaml.safe_dump({
        "kind": "experiment", "name": "platform_failure", "isolation": iso,
        "excitation": {"kind": "random", "axis": "all", "rms_m_s2": 0.05, "rms_rad_s2": 0.1, "band_hz": [0.3, 20.0],
                       "duration_s": duration_s, "seed": 1, "start_s": 0.1, "ramp_s": 0.2},
        "faults": faults}))
    out = tmp_path / name
    snapshots = []

    def keep(*a, **k):                         # the run's own status snapshot, as its socket answers
        snapshots.append(real_snapshot(*a, **k))
        return snapshots[-1]

    with pytest.MonkeyPatch.context() as mp:
        mp.setattr("rtctl.analysis.report.plot_runs", lambda *a, **k: None)
        mp.setattr("rtctl.run._platform_transmissibility", lambda *a, **k: None)   # the stop's 6x6: not read here
        mp.setattr("rtctl.run.loop_snapshot", keep)
        status = main(["run", "--config", str(rig), "--fast", "--experiment", str(exp), "--out", str(out)])
    FINAL_STATUS[out] = snapshots[-1]() if snapshots else None
    events = [json.loads(line) for line in (out / "events.jsonl").read_text().splitlines()]
    return status, out, json.loads((out / "summary.json").read_text()), events


@pytest.fixture(scope="module")
def held(tmp_path_factory):
    """The octo-strut's modal run, s3's valve stuck closed at 0.5 s, 2 s long."""
    return run(tmp_path_factory.mktemp("held"), [STRUCK])


def test_the_strut_failed_run_completes_degraded_with_the_strut_named(held):
    """s3's stuck valve: the run completes (exit 0, vented), degraded from s3's hold on, s3
    named with its fault's cause in summary.json (platform.held_struts), events.jsonl (one
    strut_held, the state's move to degraded), data.tdms (the state channel degraded from
    the hold to the vent, a safety record of kind strut_held) and the run's own status (its
    held_struts, and rtctl status's text of it, from the run's loop as its socket answers); no fault.
    rtctl.analysis.transmissibility6.degraded_from finds the hold's time."""
    status, out, summary, events = held
    assert status == 0 and summary["end_reason"] == "completed" and summary["final_state"] == "vented", summary
    assert summary["faults"] == []
    (h,) = summary["platform"]["held_struts"]
    assert h["strut"] == "s3" and h["kind"] == "stroke" and h["cause"].startswith("strut s3: stroke -"), h
    assert 0.5 < h["t_s"] < 1.5
    logged = [e for e in events if e["event"] == "strut_held"]
    assert len(logged) == 1 and logged[0]["strut"] == "s3" and logged[0]["cause"] == h["cause"]
    assert any(e["event"] == "state" and e["to"] == "degraded" and e["cause"].startswith("strut s3 held: stroke: ")
               for e in events)
    assert summary["platform"]["active_isolation_ended"] is None       # seven struts: rank 6, the loop goes on
    data = read_run_data(out / "data.tdms")
    t, state = data["t_s"], data["state"]
    ran = state != STATE_CODES["venting"]
    ran &= state != STATE_CODES["vented"]
    assert np.all(state[ran & (t > 0.01) & (t < h["t_s"] - 1e-6)] == STATE_CODES["running"])
    assert np.all(state[ran & (t >= h["t_s"] - 1e-6)] == STATE_CODES["degraded"])
    assert (ran & (t >= h["t_s"])).sum() > 900
    (note,) = [c for c in read_run_changes(out) if c.get("type") == "safety"]
    assert note["kind"] == "strut_held" and note["strut"] == "s3" and note["cause"] == h["cause"], note
    assert degraded_from(out) == pytest.approx(h["t_s"], abs=1.5e-3)
    final = FINAL_STATUS[out]                  # the run's own status record, as rtctl status reads it
    assert final is not None and final["state"] == "vented", final
    assert final["held_struts"] == [{"strut": "s3", "kind": h["kind"], "cause": h["cause"], "t_s": h["t_s"]}]
    assert final["active_isolation_ended"] is None
    text = format_status(final)
    assert f"degraded: strut s3 held (at {h['t_s']:.3f} s): {h['kind']}: {h['cause']}" in text, text
    tm = summary["timing"]
    assert tm["mpc_steps"] + tm["mpc_periods_skipped"] == tm["mpc_steps_due"]   # the held MPCs still counted


def test_the_failed_struts_valves_are_held_from_the_fault_on(held):
    """From the hold to the vent, s3's two valves are commanded their work-point commands
    (the chamber model's u0: the opening that balances the bleed at the work point) and
    nothing else (no feed-forward), while before they moved; the other struts' valves go on
    moving (the modal loop on seven struts) and their strokes stay inside their stops."""
    status, out, summary, _ = held
    t_h = summary["platform"]["held_struts"][0]["t_s"]
    data = read_run_data(out / "data.tdms")
    t, state = data["t_s"], data["state"]
    models = chamber_models(with_static_work_points(load_rig(PLATFORM), load_platform(PLATFORM)[1]))
    after = (t >= t_h + 1e-6) & (state == STATE_CODES["degraded"])
    before = (t > 0.2) & (t < 0.5)
    for c in ("s3_lower", "s3_upper"):
        u = data[f"{c}.command_v"]
        assert np.all(np.abs(u[after] - models[c].u0_v) < 1e-9), (c, u[after].min(), u[after].max(), models[c].u0_v)
        assert np.all(data[f"{c}.feedforward_v"][after] == 0.0)
        assert np.ptp(u[before]) > 0.01, c
    for s in ("s1", "s2", "s4", "s5", "s6", "s7", "s8"):
        assert np.ptp(data[f"{s}_lower.command_v"][after]) > 0.01, s
        x = data[f"{s}.stroke"][after]
        assert np.all(np.abs(x) < 0.020), (s, np.abs(x).max())
        assert np.any(np.abs(data[f"{s}.force"][after]) > 1.0), s
    assert np.all(data["s3.force"][after] == 0.0)


def test_a_lost_lvdt_holds_its_strut(tmp_path):
    """s6's LVDT lost (NaN) at 0.5 s in a modal run: s6 held at once (kind sensor_invalid, its
    cause the LVDT's), its NaN stroke no longer checked, the run completes degraded; the other
    struts' strokes inside their stops."""
    status, out, summary, events = run(tmp_path, [{"kind": "sensor_dropout", "at_s": 0.5, "sensor": "stroke",
                                                   "strut": "s6"}], duration_s=1.5)
    assert status == 0 and summary["end_reason"] == "completed" and summary["faults"] == [], summary
    (h,) = summary["platform"]["held_struts"]
    assert h == {"strut": "s6", "t_s": pytest.approx(0.5, abs=2e-3), "kind": "sensor_invalid",
                 "cause": "strut s6: LVDT reading is nan"}, h
    data = read_run_data(out / "data.tdms")
    after = (data["t_s"] > 0.51) & (data["state"] == STATE_CODES["degraded"])
    assert after.sum() > 900 and np.all(np.isnan(data["s6.stroke"][after]))
    for s in ("s1", "s2", "s3", "s4", "s5", "s7", "s8"):
        assert np.all(np.abs(data[f"{s}.stroke"][after]) < 0.020), s


def test_a_second_struts_fault_vents_naming_it(tmp_path):
    """With s3 held, s5's LVDT lost (NaN) at 1.2 s vents the platform: one strut may fail; the
    fault names s5 and says s3 was held, summary.json keeps s3 held."""
    status, out, summary, events = run(tmp_path, [STRUCK, {"kind": "sensor_dropout", "at_s": 1.2, "sensor": "stroke",
                                                           "strut": "s5"}])
    assert status == EXIT_FAULT and summary["end_reason"] == "fault" and summary["final_state"] == "vented", summary
    (fault,) = summary["faults"]
    assert fault["kind"] == "sensor_invalid" and fault["cause"].startswith("strut s5: LVDT reading is nan; a second "
                                                                           "strut's fault (strut s3 held since "), fault
    assert 1.2 <= fault["t_s"] < 1.202
    assert summary["platform"]["fault_strut"] == "s5"
    assert [h["strut"] for h in summary["platform"]["held_struts"]] == ["s3"]
    assert any(e["event"] == "fault" and e["cause"] == fault["cause"] for e in events)


def test_on_strut_fault_vent_vents_as_before(tmp_path):
    """A rig with platform.on_strut_fault: vent: s3's stroke at its stop vents the platform
    (the fault names s3), nothing held."""
    data = yaml.safe_load(PLATFORM.read_text())
    data["platform"]["on_strut_fault"] = "vent"
    rig = tmp_path / "platform_vent.yaml"
    rig.write_text(yaml.safe_dump(data, sort_keys=False))
    status, out, summary, events = run(tmp_path, [STRUCK], rig=rig)
    assert status == EXIT_FAULT and summary["end_reason"] == "fault", summary
    (fault,) = summary["faults"]
    assert fault["kind"] == "stroke" and fault["cause"].startswith("strut s3: stroke -"), fault
    assert summary["platform"]["fault_strut"] == "s3" and summary["platform"]["held_struts"] == []
    assert not any(e["event"] == "strut_held" for e in events)


OVER = {"another strut's chamber": ({"kind": "sensor_spike", "at_s": 1.2, "chamber": "s1_lower",
                                      "magnitude": "200 kPa"}, "s1_lower"),
        "the held strut's chamber": ({"kind": "valve_stuck", "at_s": 1.2, "duration_s": 0.5, "chamber": "s3_upper",
                                      "value_v": 10.0}, "s3_upper")}


@pytest.mark.parametrize("case", list(OVER))
def test_a_pressure_past_its_limit_still_vents(tmp_path, case):
    """With s3 held, a chamber's pressure past limits.max_pressure at 1.2 s vents the platform,
    the chamber named, as without a held strut: s1_lower's reading 200 kPa up (another
    strut's), or s3_upper's valve stuck open at 10 V (the held strut's own: its pressure
    checks stay)."""
    fault, chamber = OVER[case]
    status, out, summary, _ = run(tmp_path, [STRUCK, fault])
    assert status == EXIT_FAULT and summary["end_reason"] == "fault", summary
    (f,) = summary["faults"]
    assert f["kind"] == "over_pressure" and f["cause"].startswith(f"{chamber}: "), f
    assert f["t_s"] >= 1.2
    assert [h["strut"] for h in summary["platform"]["held_struts"]] == ["s3"]


def test_the_hexapod_ends_active_isolation_and_says_why(tmp_path):
    """The cubic hexapod, s3's valve stuck closed: five struts have rank 5, the active loop
    cannot go on: one active_isolation_ended event and summary.json's
    platform.active_isolation_ended say 'active isolation ended: 5 struts left, rank 5 < 6',
    the outer loop is dropped (every strut's loop ramped to its passive pressures), the run
    completes degraded with s3 held."""
    status, out, summary, events = run(tmp_path, [STRUCK], rig=HEXAPOD)
    assert status == 0 and summary["end_reason"] == "completed", summary
    why = "active isolation ended: 5 struts left, rank 5 < 6"
    assert [h["strut"] for h in summary["platform"]["held_struts"]] == ["s3"]
    ended = summary["platform"]["active_isolation_ended"]
    assert ended["cause"] == why and ended["t_s"] == pytest.approx(summary["platform"]["held_struts"][0]["t_s"],
                                                                   abs=2e-3)
    logged = [e for e in events if e["event"] == "active_isolation_ended"]
    assert len(logged) == 1 and logged[0]["cause"] == why
    assert summary["isolation"]["outer_loop"]["state"] == "dropped"
    data = read_run_data(out / "data.tdms")
    after = (data["t_s"] > ended["t_s"] + 1.0) & (data["state"] == STATE_CODES["degraded"])
    assert after.sum() > 100
    for s in ("s1", "s2", "s4", "s5", "s6"):                 # the drop's ramp over: no force asked
        assert np.all(np.abs(data[f"{s}.force"][after]) < 1e-6), s
    text = format_status({"state": "degraded", "active_isolation_ended": why, "experiment": "x", "backend": "sim"})
    assert why in text


def test_a_bad_on_strut_fault_is_one_line_exit_2(tmp_path, capsys):
    """platform.on_strut_fault: seal: one line naming the file, the key and the values allowed, exit 2."""
    data = yaml.safe_load(PLATFORM.read_text())
    data["platform"]["on_strut_fault"] = "seal"
    path = tmp_path / "bad.yaml"
    path.write_text(yaml.safe_dump(data, sort_keys=False))
    assert main(["check", str(path)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith(f"rtctl: {path}:") and "platform.on_strut_fault: " in err[0]
    assert "'hold' or 'vent'" in err[0] and "Traceback" not in err[0]


@pytest.mark.slow
def test_decentralized_goes_on_with_seven_struts(tmp_path):
    """The decentralized loops, s3's valve stuck closed: s3 held, the other seven struts'
    loops go on (each asks a force), s3's asks none; the run completes degraded."""
    status, out, summary, _ = run(tmp_path, [STRUCK], mode="decentralized")
    assert status == 0 and summary["end_reason"] == "completed", summary
    (h,) = summary["platform"]["held_struts"]
    assert h["strut"] == "s3" and summary["platform"]["active_isolation_ended"] is None
    data = read_run_data(out / "data.tdms")
    after = (data["t_s"] > h["t_s"]) & (data["state"] == STATE_CODES["degraded"])
    assert np.all(data["s3.force"][after] == 0.0)
    for s in ("s1", "s2", "s4", "s5", "s6", "s7", "s8"):
        assert np.any(np.abs(data[f"{s}.force"][after]) > 1.0), s
    assert math.isfinite(summary["platform"]["struts"][0]["last_stroke_mm"])


@pytest.mark.slow
def test_rtctl_status_names_the_held_strut(tmp_path):
    """A running platform (rtctl run in its own process, 60 s of fast sim), s3's valve stuck
    closed at 0.5 s: rtctl status --socket RUN/status.sock says the run is degraded and
    names s3 held with its cause (the table and --json's held_struts), polled with a deadline;
    the run is then stopped (SIGTERM) and vents."""
    exp = tmp_path / "exp.yaml"
    exp.write_text(yaml.safe_dump({
        "kind": "experiment", "name": "platform_failure_status", "duration_s": 60,
        "isolation": {"mode": "modal", "modes": [{"damping_ratio": 0.5}] * 6}, "faults": [STRUCK]}))
    out = tmp_path / "run"
    cmd = [sys.executable, "-m", "rtctl", "run", "--config", str(PLATFORM), "--fast", "--experiment", str(exp),
           "--out", str(out)]
    proc = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        sock = out / "status.sock"
        deadline, text, reply = time.monotonic() + 120.0, "", {}
        while time.monotonic() < deadline and proc.poll() is None:
            if sock.exists():
                r = subprocess.run([sys.executable, "-m", "rtctl", "status", "--socket", str(sock), "--json"], cwd=ROOT,
                                   capture_output=True, text=True)
                if r.returncode == 0:
                    reply = json.loads(r.stdout)
                    if reply.get("held_struts"):
                        text = subprocess.run([sys.executable, "-m", "rtctl", "status", "--socket", str(sock)],
                                              cwd=ROOT, capture_output=True, text=True).stdout
                        break
            time.sleep(0.2)
        assert reply.get("state") == "degraded", reply
        (h,) = reply["held_struts"]
        assert h["strut"] == "s3" and h["kind"] == "stroke" and h["cause"].startswith("strut s3: stroke -"), h
        assert f"degraded: strut s3 held (at " in text and h["cause"] in text, text
    finally:
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=60) == 0

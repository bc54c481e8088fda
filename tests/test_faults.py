"""Every fault kind the sim can inject, through a whole run: detected, vented within 2 ticks
of being detectable, recorded with its cause, the data kept.

"Detectable" is computed here from the recorded data by each check's definition (the
thresholds of config/sim.yaml), independently of rtctl's safety code.
"""

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from hal.faults import FAULT_KINDS
from hal.physics import KGF_CM2, P_ATM
from rtctl.runtime.record import STATE_CODES, read_run_data

ROOT = Path(__file__).resolve().parents[1]
SIM = ROOT / "config" / "sim.yaml"
MAX_PA = 5.8 * KGF_CM2 + P_ATM
MAX_RATE = 5.0e6
TRACKING_PA, TRACKING_S = 0.5 * KGF_CM2, 3.0
STUCK_S, STUCK_MOVE = 1.0, 0.5
DT = 1e-3

BASE = f"""kind: experiment
rig: {SIM}
name: fault
duration_s: 12
setpoints:
  all:
    - hold: {{duration_s: 2}}
    - step: {{to: 4.6 kgf/cm2 gauge, duration_s: 3}}
    - step: {{to: 4.2 kgf/cm2 gauge, duration_s: 3}}
    - step: {{to: 4.4 kgf/cm2 gauge, duration_s: 4}}
faults:
"""

# injected kind -> (fault line, the check expected to trip, the chamber named in the cause)
CASES = {
    "sensor_dropout": ("{kind: sensor_dropout, at_s: 3.0, chamber: lower}", "sensor_invalid", "lower"),
    "sensor_stuck": ("{kind: sensor_stuck, at_s: 4.5, chamber: upper}", "sensor_stuck", "upper"),
    "sensor_spike": ("{kind: sensor_spike, at_s: 3.0, chamber: lower, magnitude: 0.8 kgf/cm2}", "sensor_rate",
                     "lower"),
    "sensor_drift": ("{kind: sensor_drift, at_s: 3.0, chamber: lower, rate_pa_per_s: 300000}", None, "lower"),
    "read_error": ("{kind: read_error, at_s: 3.0, duration_s: 0.005}", "read_fault", None),
    "write_error": ("{kind: write_error, at_s: 3.0}", "write_fault", None),
    "valve_stuck": ("{kind: valve_stuck, at_s: 3.0, chamber: upper, value_v: 10.0}", "over_pressure", "upper"),
    "supply_loss": ("{kind: supply_loss, at_s: 3.0, ramp_s: 0.5}", "tracking", None),
}


def run_fault(tmp_path: Path, line: str, fast: bool = True):
    exp = tmp_path / "exp.yaml"
    exp.write_text(BASE + f"  - {line}\n")
    out = tmp_path / "run"
    proc = subprocess.run([sys.executable, "-m", "rtctl", "run", "--sim", *(["--fast"] if fast else []),
                           "--experiment", str(exp), "--out", str(out)], capture_output=True, text=True, timeout=180)
    summary = json.loads((out / "summary.json").read_text())
    return proc, summary, read_run_data(out / "data.tdms")


def detectable_tick(kind: str, d: dict, at_s: float) -> int:
    """The first tick at which the check ``kind`` can see the fault in the recorded data."""
    t, tick = d["t_s"], d["tick"].astype(int)
    names = [k[:-len(".pressure_pa")] for k in d if k.endswith(".pressure_pa")]
    p = np.array([d[f"{n}.pressure_pa"] for n in names])
    sp = np.array([d[f"{n}.setpoint_pa"] for n in names])
    u = np.array([d[f"{n}.command_v"] for n in names])
    if kind == "read_fault":             # no row: the read that fails is the tick at at_s (fast only)
        return int(round(at_s / DT))
    if kind == "write_fault":            # the write after the first scan at or after at_s (in real time
        i = np.nonzero(t >= at_s)[0][0]  # the sim's clock runs up to a tick ahead of the tick count)
    elif kind == "sensor_invalid":
        i = np.nonzero(~np.isfinite(p).all(axis=0))[0][0]
    elif kind == "sensor_rate":
        i = np.nonzero((np.abs(np.diff(p, axis=1)) > MAX_RATE * DT).any(axis=0))[0][0] + 1
    elif kind == "over_pressure":
        i = np.nonzero((p > MAX_PA).any(axis=0))[0][0]
    elif kind == "sensor_stuck":
        hits = []
        for c in range(len(names)):
            changed = np.concatenate([[True], np.diff(p[c]) != 0])
            last = np.maximum.accumulate(np.where(changed, np.arange(len(t)), 0))
            for j in range(len(t)):
                if t[j] - t[last[j]] >= STUCK_S:
                    seg = u[c, last[j]:j + 1]
                    if seg.max() - seg.min() >= STUCK_MOVE:
                        hits.append(j)
                        break
        i = min(hits)
    elif kind == "tracking":
        hits = []
        for c in range(len(names)):
            err = sp[c] - p[c]
            bad = (((u[c] >= 10.0) & (err > 0)) | ((u[c] <= 0.0) & (err < 0))) & (np.abs(err) > TRACKING_PA)
            start = None
            for j in range(len(t)):
                if bad[j]:
                    start = j if start is None else start
                    if t[j] - t[start] >= TRACKING_S:
                        hits.append(j)
                        break
                else:
                    start = None
        i = min(hits)
    else:
        raise AssertionError(kind)
    return int(tick[i])


def test_every_sim_fault_kind_is_covered():
    assert set(CASES) | {"read_block"} == set(FAULT_KINDS)


REAL_TIME = ["sensor_dropout", "sensor_spike", "write_error", "valve_stuck"]


@pytest.mark.parametrize("injected, fast", [(k, True) for k in CASES]
                         + [pytest.param(k, False, marks=pytest.mark.slow) for k in REAL_TIME],
                         ids=[f"{k}-fast" for k in CASES] + [f"{k}-real-time" for k in REAL_TIME])
def test_fault_vents_within_two_ticks_of_being_detectable(tmp_path, injected, fast):
    line, expected, chamber = CASES[injected]
    proc, s, d = run_fault(tmp_path, line, fast)
    assert proc.returncode == 3, proc.stderr[-2000:]
    assert s["end_reason"] == "fault" and len(s["faults"]) == 1
    f = s["faults"][0]
    if expected is not None:
        assert f["kind"] == expected, f
    else:  # a drifting sensor: the controller follows it until a check sees it
        assert f["kind"] in ("over_pressure", "tracking"), f
    if chamber:
        assert f["cause"].startswith(chamber + ":"), f
    # The tick of the trip: in real time the scan's own clock runs a little ahead of the
    # tick count after overruns, so take the recorded row of the trip.
    trip_tick = int(d["tick"][np.nonzero(d["state"] >= STATE_CODES["venting"])[0][0]]) if f["kind"] not in (
        "read_fault",) else int(round(f["t_s"] / DT))
    seen = detectable_tick(f["kind"], d, float(line.split("at_s: ")[1].split(",")[0].rstrip("}")))
    assert 0 <= trip_tick - seen <= 2, (f, seen)
    # Vented: every row after the trip holds the safe commands; nothing recorded is lost.
    after = d["tick"] > trip_tick
    assert after.any() and (d["upper.command_v"][after] == 0.0).all() and (d["lower.command_v"][after] == 0.0).all()
    assert (d["state"][after] >= STATE_CODES["venting"]).all()
    assert s["rows"] == len(d["t_s"])
    assert s["final_state"] in ("vented", "fault")
    if s["final_state"] == "vented":
        assert s["final_commands_v"] == [5.0, 5.0]
    else:
        assert s["final_commands_v"] == [0.0, 0.0]


def test_a_short_read_block_in_fast_mode_is_counted_not_a_fault(tmp_path):
    proc, s, d = run_fault(tmp_path, "{kind: read_block, at_s: 3.0, block_s: 0.05}")
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert s["end_reason"] == "completed"
    # The scan after the block comes 51 ms after the one before it: 50 scans missed.
    assert s["timing"]["overruns"] == 1 and s["timing"]["missed_ticks"] == 50
    assert np.diff(d["t_s"]).max() == pytest.approx(0.051, abs=1e-6)
    assert np.diff(d["tick"]).max() == 51          # the tick count follows the card's clock

"""The whole cascade on the sim, as a user runs it: the shipped isolation experiments, passive
and active, judged the way the issue asks (the peak, the roll-off, the coherence, the
prediction); a real-time run; the payload sensor that fails; the stroke beyond its limit; an
accelerometer instead of the geophone; the air spring that holds a payload off its weight."""

from __future__ import annotations

import json
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from conftest import wait_for
from rtctl.runtime.record import STATE_CODES, controlled, read_run_data

ROOT = Path(__file__).resolve().parents[1]
SIM = ROOT / "config" / "sim.yaml"
EXP = ROOT / "config" / "experiments"


def rtctl(*args, timeout=300, cwd=None):
    return subprocess.run([sys.executable, "-m", "rtctl", *args], capture_output=True, text=True, timeout=timeout,
                          cwd=cwd)


def run(out: Path, experiment: Path, *extra: str, config: Path | None = None) -> subprocess.CompletedProcess:
    where = ["--config", str(config)] if config else ["--sim"]
    return rtctl("run", *where, "--experiment", str(experiment), "--out", str(out), *extra)


def curves(*runs: Path) -> list[dict]:
    proc = rtctl("transmissibility", *map(str, runs), "--json", "--out", str(runs[0] / "t.png"))
    assert proc.returncode == 0, proc.stderr
    return json.loads(proc.stdout)["runs"]


@pytest.fixture(scope="module")
def shipped(tmp_path_factory):
    """The two shipped experiments on the fast sim, and their transmissibility."""
    base = tmp_path_factory.mktemp("isolation")
    out = {}
    for name in ("isolation_passive", "isolation_active"):
        proc = run(base / name, EXP / f"{name}.yaml", "--fast")
        assert proc.returncode == 0, proc.stderr[-2000:]
        out[name] = base / name
    passive, active = curves(out["isolation_passive"], out["isolation_active"])
    return out, passive, active


def test_the_active_peak_is_at_least_10_db_below_the_passive_one(shipped):
    _, passive, active = shipped
    assert passive["peak"]["magnitude_db"] - active["peak"]["magnitude_db"] >= 10.0, (passive["peak"], active["peak"])
    assert passive["peak"]["magnitude_db"] > 12.0        # a real resonance to isolate (zeta under 0.1)


def test_above_three_times_the_resonance_the_active_curve_is_no_worse(shipped):
    _, passive, active = shipped
    f = np.array(passive["frequency_hz"])
    assert f.tolist() == active["frequency_hz"]
    hi = f >= 3.0 * passive["peak"]["frequency_hz"]
    assert hi.sum() > 50
    gap = np.array(active["magnitude_db"])[hi] - np.array(passive["magnitude_db"])[hi]
    assert gap.mean() <= 1.0, gap.mean()


def test_coherence_is_high_within_an_octave_of_the_resonance(shipped):
    _, passive, active = shipped
    f_n = passive["peak"]["frequency_hz"]
    for r in (passive, active):
        f, coh = np.array(r["frequency_hz"]), np.array(r["coherence"])
        octave = (f >= f_n / 2) & (f <= 2 * f_n)
        assert octave.sum() > 10 and coh[octave].min() >= 0.9, (r["run"], coh[octave].min())


def test_predicted_and_measured_curves_agree(shipped):
    """The linearised cascade's curve beside the measured one: the peaks within 1 dB and 10 %
    in frequency (the active peak is only +3-4 dB: a looser bound would pass a curve with
    half the isolation gone), and the whole curve within 1.5 dB where the coherence is 0.95
    or more, over 0.5-2 f_n."""
    _, passive, active = shipped
    f_n = passive["peak"]["frequency_hz"]
    for r in (passive, active):
        m, p = r["peak"], r["predicted_peak"]
        assert abs(m["magnitude_db"] - p["magnitude_db"]) <= 1.0, (r["run"], m, p)
        assert abs(m["frequency_hz"] - p["frequency_hz"]) <= 0.10 * p["frequency_hz"], (r["run"], m, p)
        f, db = np.array(r["frequency_hz"]), np.array(r["magnitude_db"])
        pred, coh = np.array(r["predicted_db"], dtype=float), np.array(r["coherence"])
        sel = (f >= 0.5 * f_n) & (f <= 2.0 * f_n) & (coh >= 0.95)
        assert sel.sum() > 10 and np.abs(db[sel] - pred[sel]).max() <= 1.5, (r["run"], np.abs(db[sel] - pred[sel]).max())


def test_the_run_folder_holds_the_cascade(shipped):
    runs, _, active = shipped
    folder = runs["isolation_active"]
    s = json.loads((folder / "summary.json").read_text())
    iso = s["isolation"]
    assert iso["outer_loop"]["state"] == "active" and iso["outer_loop"]["force_saturated_ticks"] == 0
    # the same estimate and prediction as the command's (made in the writer process from the
    # cascade in memory, there from cascade.json: the last bit may differ)
    for key in ("peak", "predicted_peak"):
        assert iso[key] == pytest.approx(active[key], rel=1e-12), key
    assert iso["base_accel_rms_m_s2"] == pytest.approx(0.2, rel=0.1)        # the experiment's 0.2 m/s^2
    assert 0 < iso["payload_accel_rms_m_s2"] < iso["base_accel_rms_m_s2"]
    assert json.loads((folder / "cascade.json").read_text())["isolation"]["active"] is True
    d = read_run_data(folder / "data.tdms")
    for col in ("payload_velocity_m_s", "base_accel_m_s2", "stroke_m", "force_demand_n", "force_n"):
        assert np.isfinite(d[col][controlled(d["state"])]).all(), col
    ctl = controlled(d["state"])
    assert np.abs(d["stroke_m"][ctl]).max() < 0.015                      # inside the stroke limit
    assert (runs["isolation_passive"] / "t.png").read_bytes()[:4] == b"\x89PNG"   # curves() put the plot there
    passive = json.loads((runs["isolation_passive"] / "summary.json").read_text())["isolation"]
    assert passive["outer_loop"]["state"] == "off"


@pytest.mark.slow
def test_a_real_time_active_run_isolates_as_the_fast_one(shipped, tmp_path):
    """60 s at 1 kHz in real time: every deadline is accounted for (a tick run or a missed
    tick: 60,001 of them), the missed ones few, and the isolation that of the fast run."""
    runs, passive, _ = shipped
    out = tmp_path / "realtime"
    proc = run(out, EXP / "isolation_active.yaml", "--duration", "60")
    assert proc.returncode == 0, proc.stderr[-2000:]
    s = json.loads((out / "summary.json").read_text())
    t = s["timing"]
    assert s["backend"] == "sim" and t["ticks"] + t["missed_ticks"] == 60 * 1000 + 1, t
    assert t["missed_ticks"] <= 0.02 * 60_000, t
    assert t["mpc_steps"] + t["mpc_periods_skipped"] == t["mpc_steps_due"], t
    fast = tmp_path / "fast60"
    assert run(fast, EXP / "isolation_active.yaml", "--fast", "--duration", "60").returncode == 0
    rt, ft = curves(out, fast)
    drop_rt = passive["peak"]["magnitude_db"] - rt["peak"]["magnitude_db"]
    drop_fast = passive["peak"]["magnitude_db"] - ft["peak"]["magnitude_db"]
    assert abs(drop_rt - drop_fast) <= 2.0, (rt["peak"], ft["peak"], s["timing"]["missed_ticks"])


def experiment(tmp: Path, name: str, body: str, rig: Path = SIM) -> Path:
    path = tmp / f"{name}.yaml"
    path.write_text(f"kind: experiment\nrig: {rig}\nname: {name}\n" + body)
    return path


SHAKE = "excitation: {kind: random, rms_m_s2: 0.2, band_hz: [0.5, 20], duration_s: 16, start_s: 0.5}\n"


def test_a_failed_payload_sensor_degrades_the_run_which_goes_on(tmp_path):
    exp = experiment(tmp_path, "dropout", "duration_s: 16\nisolation: {skyhook_damping_ratio: 0.3, dropout_ramp_s: 1.0, geophone_extend_to_hz: 0.2}\n"
                     + SHAKE + "faults:\n  - {kind: sensor_dropout, sensor: payload_velocity, at_s: 6.0}\n")
    out = tmp_path / "run"
    proc = run(out, exp, "--fast")
    assert proc.returncode == 0, proc.stderr[-2000:]
    s = json.loads((out / "summary.json").read_text())
    assert s["end_reason"] == "completed" and s["faults"] == [] and s["final_state"] == "vented"
    assert [t["to"] for t in s["transitions"]] == ["running", "degraded", "venting", "vented"]
    deg = next(t for t in s["transitions"] if t["to"] == "degraded")
    assert deg["t_s"] == pytest.approx(6.0, abs=0.002) and "payload_velocity: reading is nan" in deg["cause"]
    assert s["isolation"]["outer_loop"]["state"] == "dropped"
    assert '"to": "degraded"' in (out / "events.jsonl").read_text()
    d = read_run_data(out / "data.tdms")
    t, state = d["t_s"], d["state"]
    assert (state[(t > 6.001) & (t < 15.9)] == STATE_CODES["degraded"]).all()
    before, after = (t > 2) & (t < 6), (t > 7.1) & (t < 15.9)
    assert np.abs(d["force_n"][before]).max() > 5.0                 # the skyhook worked before...
    assert np.abs(d["force_n"][after]).max() == 0.0                 # ...and is gone a second after
    for c in ("upper", "lower"):                                      # the inner loop goes on tracking
        err = d[f"{c}.setpoint_pa"][after] - d[f"{c}.pressure_pa"][after]
        assert np.sqrt(np.mean(err ** 2)) < 2000.0, c
    assert np.abs(d["stroke_m"][after]).max() < 0.015


@pytest.mark.slow                  # a real-time daemon: the slow set, one test at a time (.ci/run)
def test_rtctl_status_shows_the_degraded_state_of_a_running_daemon(tmp_path):
    exp = experiment(tmp_path, "live", "duration_s: hold\nend: hold\nisolation: {skyhook_damping_ratio: 0.3, geophone_extend_to_hz: 0.2}\n"
                     "excitation: {kind: random, rms_m_s2: 0.2, band_hz: [0.5, 20], duration_s: 30, start_s: 0.5}\n"
                     "faults:\n  - {kind: sensor_stuck, sensor: payload_velocity, at_s: 1.5}\n")
    out = tmp_path / "run"
    proc = subprocess.Popen([sys.executable, "-m", "rtctl", "run", "--sim", "--experiment", str(exp), "--out",
                             str(out)], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        def socket():
            text = (out / "events.jsonl").read_text() if (out / "events.jsonl").exists() else ""
            return next((json.loads(x)["path"] for x in text.splitlines() if '"status_socket"' in x), None)

        assert wait_for(lambda: socket() is not None)
        sock = socket()

        def status():
            q = rtctl("status", "--socket", sock, "--json", timeout=30)
            return json.loads(q.stdout) if q.returncode == 0 else {}

        assert wait_for(lambda: status().get("state") == "degraded", timeout=60)
        st = status()
        assert st["degraded"]["kind"] == "payload_sensor" and "unchanged" in st["degraded"]["cause"]
        assert st["isolation"]["outer_loop"] == "dropped" and st["fault"] is None
        table = rtctl("status", "--socket", sock, timeout=30)
        assert table.returncode == 0 and "degraded: payload_sensor:" in table.stdout
        assert "isolation: outer loop dropped" in table.stdout
        proc.send_signal(2)
        proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == 0
    s = json.loads((out / "summary.json").read_text())
    assert s["end_reason"] == "signal" and "degraded" in [t["to"] for t in s["transitions"]]


def test_the_stroke_beyond_its_limit_is_a_latched_fault_that_vents(tmp_path):
    exp = experiment(tmp_path, "resonant", "duration_s: 30\nisolation: off\n"
                     "excitation: {kind: sine, amplitude_m_s2: 0.6, frequency_hz: 1.95, duration_s: 30, start_s: 0.5}\n")
    out = tmp_path / "run"
    proc = run(out, exp, "--fast")
    assert proc.returncode == 3, proc.stderr[-2000:]
    s = json.loads((out / "summary.json").read_text())
    (f,) = s["faults"]
    assert f["kind"] == "stroke" and re.search(r"stroke [+-]15\.\d\d mm beyond the limit of \+/- 15\.00 mm", f["cause"])
    assert s["final_state"] == "vented" and s["final_commands_v"] == [5.0, 5.0]
    d = read_run_data(out / "data.tdms")
    trip = np.nonzero(d["state"] == STATE_CODES["venting"])[0][0]
    assert abs(d["stroke_m"][trip]) > 0.015 and np.abs(d["stroke_m"][:trip]).max() <= 0.015 + 1e-9
    assert (d["upper.command_v"][trip + 1:] == 0.0).all() or d["upper.command_v"][-1] == 5.0


@pytest.mark.slow                  # a 16 s isolation run: the default set keeps under 5 minutes
def test_an_accelerometer_on_the_payload_does_as_well_as_the_geophone(tmp_path, shipped):
    _, passive, _ = shipped
    rig = accel_rig(tmp_path)
    exp = experiment(tmp_path, "accel", "isolation: {skyhook_damping_ratio: 0.3, accel_integrator_hz: 0.1}\n"
                     "excitation: {kind: random, rms_m_s2: 0.2, band_hz: [0.5, 20], duration_s: 120, start_s: 1, "
                     "ramp_s: 2}\n", rig=rig)
    out = tmp_path / "run"
    proc = run(out, exp, "--fast", config=rig)
    assert proc.returncode == 0, proc.stderr[-2000:]
    (r,) = curves(out)
    assert passive["peak"]["magnitude_db"] - r["peak"]["magnitude_db"] >= 10.0
    assert abs(r["peak"]["magnitude_db"] - r["predicted_peak"]["magnitude_db"]) <= 3.0
    assert "payload_accel_m_s2" in read_run_data(out / "data.tdms")


@pytest.mark.slow                  # a 13 s isolation run: the default set keeps under 5 minutes
def test_a_block_in_the_reads_does_not_kick_the_valves(tmp_path):
    """Issue 18: after a read blocked for 20 and for 60 ms (a stalled host), the outer loop
    steps its derivatives and filters over the time that passed, so its force feed-forward
    after each block is no larger than it gets anyway (1.2x the largest of the same run
    without blocks; dividing the change over the block by one period gave 0.66 and 1.58 V
    against 0.17 V)."""
    text = (EXP / "isolation_active.yaml").read_text().replace("rig: ../sim.yaml", f"rig: {SIM}")
    outs = {}
    for name, faults in (("clean", ""), ("blocked", "faults:\n  - {kind: read_block, at_s: 10.0, block_s: 0.02}\n"
                                                     "  - {kind: read_block, at_s: 20.0, block_s: 0.06}\n")):
        exp = tmp_path / f"{name}.yaml"
        exp.write_text(text + faults)
        outs[name] = tmp_path / name
        proc = run(outs[name], exp, "--fast", "--duration", "30")
        assert proc.returncode == 0, proc.stderr[-2000:]
    s = json.loads((outs["blocked"] / "summary.json").read_text())
    assert s["timing"]["missed_ticks"] == 20 + 60 and s["timing"]["overruns"] == 2
    clean, blocked = (read_run_data(outs[n] / "data.tdms") for n in ("clean", "blocked"))
    ff = lambda d, m: max(np.abs(d["upper.feedforward_v"][m]).max(), np.abs(d["lower.feedforward_v"][m]).max())
    largest = ff(clean, controlled(clean["state"]))
    for at, block in ((10.0, 0.02), (20.0, 0.06)):
        t = blocked["t_s"]
        after = (t > at) & (t < at + block + 0.5)
        assert ff(blocked, after) <= 1.2 * largest, (at, ff(blocked, after), largest)


def accel_rig(tmp_path: Path, gain_m_s2_per_v: float = 0.5) -> Path:
    """The sim with an accelerometer on the payload instead of the geophone."""
    text = re.sub(r"\npayload_velocity:.*\n  channel: ai3\n  gain_m_s_per_v: 0.025.*\n(  [a-z_]+: .*\n)*",
                  f"\npayload_accel:\n  channel: ai3\n  gain_m_s2_per_v: {gain_m_s2_per_v}\n", SIM.read_text())
    assert "\npayload_accel:" in text and "\npayload_velocity:" not in text
    rig = tmp_path / "rig-accel.yaml"
    rig.write_text(text)
    return rig


@pytest.mark.slow
def test_an_accelerometers_offset_or_gravity_never_pushes_the_payload(tmp_path):
    """Issue 18: a DC-coupled accelerometer reads 1 g at rest, and any accelerometer has a
    bias. With either from the first sample on (the sim's ``sim.sensors``), the run completes,
    the force demand stays under 5 N in the first second, and the isolation is that of the run
    without: its transmissibility peak within 1 dB. (Before, the integrator started at zero
    whatever the first reading: 26 N for 0.05 m/s^2, and for 1 g a 771 N push that vented the
    run on the stroke limit at 0.13 s.) The accelerometer's range holds 1 g: +/- 20 m/s^2."""
    rig = accel_rig(tmp_path, gain_m_s2_per_v=2.0)
    runs, first_s = {}, {}
    for name, offset in (("none", 0.0), ("bias", 0.05), ("gravity", 9.81)):
        exp = experiment(tmp_path, name, "isolation: {skyhook_damping_ratio: 0.3}\n"
                         "excitation: {kind: random, rms_m_s2: 0.2, band_hz: [0.5, 20], duration_s: 60, start_s: 1, "
                         f"ramp_s: 2}}\nsim: {{sensors: {{payload_accel: {{offset_m_s2: {offset}}}}}}}\n", rig=rig)
        out = tmp_path / name
        proc = run(out, exp, "--fast", config=rig)
        assert proc.returncode == 0, (name, proc.stderr[-2000:])
        s = json.loads((out / "summary.json").read_text())
        assert s["end_reason"] == "completed" and s["faults"] == [], (name, s["faults"])
        d = read_run_data(out / "data.tdms")
        first_s[name] = float(np.abs(d["force_demand_n"][d["t_s"] < 1.0]).max())
        runs[name] = out
    assert max(first_s.values()) < 5.0, first_s
    peaks = {name: r["peak"]["magnitude_db"] for name, r in zip(runs, curves(*runs.values()))}
    assert abs(peaks["bias"] - peaks["none"]) <= 1.0 and abs(peaks["gravity"] - peaks["none"]) <= 1.0, peaks


def test_the_air_spring_holds_a_heavier_payload_where_eq4_says(tmp_path):
    """The passive cascade keeps Eq. 4's stiffness at DC: 1.5 kg more sags 1.5 g / k = 0.81 mm."""
    rig = tmp_path / "rig-heavy.yaml"
    rig.write_text(SIM.read_text().replace("  payload_kg: 110.0", "  payload_kg: 111.5"))
    exp = experiment(tmp_path, "heavy", "duration_s: 20\nisolation: off\nexcitation: {kind: still}\n", rig=rig)
    out = tmp_path / "run"
    proc = run(out, exp, "--fast", config=rig)
    assert proc.returncode == 0, proc.stderr[-2000:]
    d = read_run_data(out / "data.tdms")
    t, stroke = d["t_s"], d["stroke_m"]
    k = 1.2 * (4.4 * 98066.5 + 101325.0) * (50e-4 ** 2 + 25e-4 ** 2) / 1.106e-3
    settled = stroke[(t > 5) & (t < 19.9)]
    assert settled.mean() == pytest.approx(-1.5 * 9.80665 / k, rel=0.2)
    # held there, not drifting to an end stop: the sensors' noise and 12 bits (244 Pa a step
    # on the pressures) move it by a tenth of a millimetre
    assert np.abs(settled - settled.mean()).max() < 0.3e-3

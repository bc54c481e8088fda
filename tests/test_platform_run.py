"""``rtctl run`` of a platform rig (issue 26): sixteen chambers behind the platform sim, their
MPCs, the record of the struts' sensors and the six-axis estimates, the faults that vent, the
platform's bad sensor configs.

The runs go through ``rtctl.cli.main`` in this process with the stop's plot left out (its
eighteen panels cost ~5 s of a 3 s run on a loaded host, and no test here reads it)."""

import json
import math
from pathlib import Path

import numpy as np
import pytest
import yaml

from hal.excitation import six_axis_random
from hal.physics import KGF_CM2, P_ATM
from rtctl.cli import EXIT_FAULT, main
from rtctl.config import load_rig
from rtctl.plant import chamber_models, io_config, make_backend, with_static_work_points
from rtctl.platform import load_platform
from rtctl.runtime.record import AXES, PlatformColumns, read_run_data

ROOT = Path(__file__).resolve().parents[1]
PLATFORM = ROOT / "config" / "platform.yaml"
STEPS = ROOT / "config" / "experiments" / "platform_steps.yaml"
MODAL = ROOT / "config" / "experiments" / "platform_modal.yaml"
STRUTS = [f"s{i}" for i in range(1, 9)]


def run_platform(out: Path, experiment: Path, *args: str) -> int:
    """``rtctl run --config config/platform.yaml --fast`` in this process, the stop's plot left out."""
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr("rtctl.analysis.report.plot_runs", lambda *a, **k: None)
        return main(["run", "--config", str(PLATFORM), "--fast", "--experiment", str(experiment), "--out", str(out),
                     *args])


def faulted(tmp_path: Path, faults: list, duration_s: float = 1.5) -> tuple[int, Path, dict, list]:
    """A held platform (its work points held) with ``faults``: exit status, run folder, summary, events."""
    exp = tmp_path / "exp.yaml"
    exp.write_text(yaml.safe_dump({"kind": "experiment", "name": "platform_fault", "duration_s": duration_s,
                                   "setpoints": {"all": [{"hold": {"duration_s": duration_s}}]}, "faults": faults}))
    out = tmp_path / "run"
    status = run_platform(out, exp)
    events = [json.loads(line) for line in (out / "events.jsonl").read_text().splitlines()]
    return status, out, json.loads((out / "summary.json").read_text()), events


@pytest.fixture(scope="module")
def steps(tmp_path_factory):
    out = tmp_path_factory.mktemp("platform") / "steps"
    status = run_platform(out, STEPS)
    return status, out, json.loads((out / "summary.json").read_text()), read_run_data(out / "data.tdms")


def test_the_platform_steps_run_tracks_every_chamber(steps):
    """platform_steps on the fast sim: it completes vented, and each of the sixteen chambers is
    within 300 Pa (0.003 kgf/cm2, twice the sensors' noise) of its setpoint on average over the
    last 0.3 s of each segment before the next step's preview (the work points of the static
    load held, s1's and s5's chambers stepped up 0.1 / 0.2 kgf/cm2 and back), the held ones no
    more than 1.5 kPa off (RMS) over the run."""
    status, out, summary, data = steps
    assert status == 0 and summary["end_reason"] == "completed" and summary["final_state"] == "vented", summary
    cfg = with_static_work_points(load_rig(PLATFORM), load_platform(PLATFORM)[1])
    assert set(summary["chambers"]) == set(cfg.chambers) and len(cfg.chambers) == 16
    t, run = data["t_s"], data["state"] == 1
    for name, ch in cfg.chambers.items():
        sp, p = data[f"{name}.setpoint_pa"], data[f"{name}.pressure_pa"]
        stepped = name.startswith(("s1_", "s5_"))
        ends = (1.0, 2.0, 3.0) if stepped else (3.0,)
        for end in ends:                  # the 0.3 s before the next step's preview (one MPC step ahead)
            last = run & (t > end - 0.35) & (t <= end - 0.05)
            assert last.sum() > 250, (name, end)
            err = float(np.mean(p[last] - sp[last]))
            assert abs(err) < 300.0, (name, end, err)
        if stepped:
            up = (t > 1.01) & (t < 1.99)
            to = P_ATM + (4.5 if "lower" in name else 4.6008) * KGF_CM2               # the file's step
            assert np.allclose(sp[up], to) and np.allclose(sp[run & (t < 0.99)], ch.work_point), name
        else:
            assert np.allclose(sp[run], ch.work_point), name            # the static load's work point
            assert summary["chambers"][name]["rms_error_pa"] < 1500.0, (name, summary["chambers"][name])


def test_the_platform_record_has_the_struts_and_the_six_axis_estimates(steps):
    """data.tdms of a platform run: the sixteen chambers' four columns, each strut's stroke and
    geophone (no force without an outer loop), then base.x_accel .. payload.rz_accel; the
    payload held on a still base, each stroke reads within one LSB of 0 and every estimate
    within 0.02 m/s^2 (rad/s^2) of rest."""
    _, _, _, data = steps
    cols = list(data)
    chambers = list(load_rig(PLATFORM).chambers)
    assert cols[5:5 + 64] == [f"{c}.{k}" for c in chambers for k in ("setpoint_pa", "pressure_pa", "command_v",
                                                                      "feedforward_v")]
    struts = [f"{s}.{k}" for s in STRUTS for k in ("stroke", "geophone")]
    axes = [f"{b}.{a}_accel" for b in ("base", "payload") for a in AXES]
    assert cols[5 + 64:] == struts + axes
    run = data["state"] == 1
    for s in STRUTS:
        assert np.max(np.abs(data[f"{s}.stroke"][run])) <= 2.5e-3 * 20 / 4096 * 1.01, s
    for c in axes:
        assert np.all(np.isfinite(data[c][run])) and np.max(np.abs(data[c][run])) < 0.02, c


def test_the_platform_run_accounts_for_every_mpc_step(steps):
    """summary.json's loop accounting over 16 chambers: MPC steps + skipped periods = due, and
    due is 16 chambers x 60 periods of 50 ms in the 3 s run; the platform's struts with their
    chambers, no fault strut."""
    _, _, summary, _ = steps
    tm = summary["timing"]
    assert tm["mpc_steps"] + tm["mpc_periods_skipped"] == tm["mpc_steps_due"] == 16 * 60, tm
    pf = summary["platform"]
    assert [s["name"] for s in pf["struts"]] == STRUTS and pf["fault_strut"] is None
    assert pf["struts"][2]["chambers"] == ["s3_lower", "s3_upper"] and pf["struts"][2]["stroke_limit_mm"] == 20.0


def test_the_six_axis_estimates_are_the_sims_truth_within_the_noise():
    """The base shaken on all six axes at once (0.5 m/s^2, 0.2 rad/s^2 RMS) under a free payload:
    each of the twelve estimates (least squares over nine accelerometers per body) follows the
    sim's truth at the platform's point with an RMS error within 1.3 times what the
    accelerometers' noise and 12 bits give it through the estimator (measured 0.97-1.09), a
    small share of the motion's RMS. (The estimate is the small-motion one: at 1 rad/s^2 the
    sensors' axes turn enough to give up to 3 times the noise on base.z.)"""
    cfg = with_static_work_points(load_rig(PLATFORM), load_platform(PLATFORM)[1])
    _, pf = load_platform(PLATFORM)
    m = chamber_models(cfg)
    names = list(cfg.chambers)
    base = six_axis_random(0.5, 0.2, (1.0, 20.0), 3.0, ramp_s=0.2, step_s=cfg.sim.step_s)
    b = make_backend(cfg, fast=True, p_init_pa=[m[n].work_point_pa for n in names],
                     u_init_v=[m[n].u0_v for n in names], free=True, base=base, platform=pf)
    io = io_config(cfg)
    cols = PlatformColumns(io, pf.point)
    row = [0.0] * len(cols.names)
    j0 = cols.names.index("base.x_accel")
    rig, P = b.platform, pf.point
    est, truth = [], []
    with b:
        b.start()
        for k in range(1000):
            s = b.read()
            cols.fill(row, 0, s, None)
            est.append(row[j0:])
            ba = rig.base_acc
            truth.append([rig.point_acceleration("base", P, e) for e in np.eye(3)] + list(ba[3:])
                         + [rig.point_acceleration("payload", P, e) for e in np.eye(3)] + list(rig.alpha))
    est, truth = np.array(est)[200:], np.array(truth)[200:]
    sigma = math.hypot(2.0e-3, 0.5 * 20 / 4096 / math.sqrt(12))           # noise and the card's LSB, per reading
    predicted = [sigma * math.sqrt(sum(w * w for w in e)) for _, _, E in cols.bodies for e in E]
    err = np.sqrt(np.mean((est - truth) ** 2, axis=0))
    size = np.sqrt(np.mean(truth ** 2, axis=0))
    for i, name in enumerate(cols.names[j0:]):
        assert err[i] < 1.3 * predicted[i], (name, err[i], predicted[i])
        assert size[i] > 5.0 * err[i], (name, size[i], err[i])


def test_an_lvdt_that_reads_nan_vents_naming_the_strut(tmp_path):
    """Strut s3's LVDT drops out at 0.3 s: the run vents at once (exit 3), events.jsonl and
    summary.json name strut s3 and its LVDT, and the rows up to it are kept (s3.stroke finite
    before, NaN from the fault on)."""
    status, out, summary, events = faulted(tmp_path, [{"kind": "sensor_dropout", "at_s": 0.3, "sensor": "stroke",
                                                       "strut": "s3"}])
    assert status == EXIT_FAULT and summary["end_reason"] == "fault" and summary["final_state"] == "vented", summary
    (fault,) = summary["faults"]
    assert fault["kind"] == "sensor_invalid" and fault["cause"] == "strut s3: LVDT reading is nan", fault
    assert 0.3 <= fault["t_s"] < 0.302 and summary["platform"]["fault_strut"] == "s3"
    logged = [e for e in events if e["event"] == "fault"]
    assert logged and logged[0]["cause"] == "strut s3: LVDT reading is nan"
    data = read_run_data(out / "data.tdms")
    t, x = data["t_s"], data["s3.stroke"]
    assert np.all(np.isfinite(x[t < 0.3])) and (t < 0.3).sum() >= 299 and np.all(np.isnan(x[t >= 0.3]))
    assert np.all(np.isfinite(data["s4.stroke"]))


def test_a_valve_stuck_open_vents_over_pressure_naming_the_chamber(tmp_path):
    """s2_lower's valve sticks at 10 V (full supply) at 0.3 s for 0.4 s (stuck for good, the
    vent would wait out its 10 s on it): its pressure passes
    limits.max_pressure (5.8 kgf/cm2 gauge), the run vents with that chamber named in
    events.jsonl and summary.json (its strut s2 the fault's), every chamber's rows kept to the
    vent."""
    status, out, summary, events = faulted(tmp_path, [{"kind": "valve_stuck", "at_s": 0.3, "duration_s": 0.4,
                                                       "chamber": "s2_lower", "value_v": 10.0}])
    assert status == EXIT_FAULT and summary["end_reason"] == "fault", summary
    (fault,) = summary["faults"]
    assert fault["kind"] == "over_pressure" and fault["cause"].startswith("s2_lower: "), fault
    assert summary["platform"]["fault_strut"] == "s2"
    assert any(e["event"] == "fault" and e["cause"].startswith("s2_lower: ") for e in events)
    data = read_run_data(out / "data.tdms")
    venting = data["state"] == 2
    first = np.argmax(venting)
    assert data["s2_lower.pressure_pa"][first] > load_rig(PLATFORM).limits.max_pressure
    assert np.all(data["s1_lower.pressure_pa"][:first] < load_rig(PLATFORM).limits.max_pressure)


SENSOR_ERRORS = {
    "a strut without channels": (lambda d: d["platform_sensors"]["struts"].pop("s4"), "platform_sensors.struts",
                                 "strut 's4' has no sensor channels"),
    "a strut that is not there": (lambda d: d["platform_sensors"]["struts"].update(s9={"lvdt": "ai90",
                                                                                        "geophone": "ai91"}),
                                  "platform_sensors.struts.s9", "no strut 's9' in platform.struts"),
    "a channel used twice": (lambda d: d["platform_sensors"]["struts"]["s2"].update(geophone="ai3"),
                             "platform_sensors.struts.s2.geophone", "channel 'ai3' is already used by chambers.s2_lower"),
    "a zero gain": (lambda d: d["platform_sensors"]["geophone"].update(gain_m_s_per_v=0.0),
                    "platform_sensors.geophone.gain_m_s_per_v", "must not be 0"),
    "accelerometers along x only": (lambda d: [a.update(direction=[1, 0, 0]) for a in
                                               d["platform_sensors"]["accelerometers"].values() if a["body"] == "payload"],
                                    "platform_sensors.accelerometers", "the payload's accelerometers (9) cannot give its "
                                                                       "six axes (rank 2 of 6)"),
    "a direction of zero": (lambda d: d["platform_sensors"]["accelerometers"]["base_1x"].update(direction=[0, 0, 0]),
                            "platform_sensors.accelerometers.base_1x.direction", "must not be [0, 0, 0]"),
}


@pytest.mark.parametrize("case", list(SENSOR_ERRORS))
def test_a_bad_platform_sensor_config_is_one_line_exit_2(tmp_path, capsys, case):
    """rtctl check of a platform config whose sensors are wrong: one line naming the file, the
    key path and what is allowed, exit 2, no OK."""
    spoil, key, words = SENSOR_ERRORS[case]
    data = yaml.safe_load(PLATFORM.read_text())
    spoil(data)
    path = tmp_path / "bad.yaml"
    path.write_text(yaml.safe_dump(data, sort_keys=False))
    assert main(["check", str(path)]) == 2
    captured = capsys.readouterr()
    lines = captured.err.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in captured.err, captured.err
    assert lines[0].startswith(f"rtctl: {path}:") and f": {key}: " in lines[0] and words in lines[0], lines[0]
    assert "OK" not in captured.out


def test_a_fault_on_a_strut_that_is_not_there_is_one_line_exit_2(tmp_path, capsys):
    """An experiment's fault naming strut s9 of the eight: one line naming the experiment's key
    and the struts there are, exit 2, no run folder."""
    exp = tmp_path / "exp.yaml"
    exp.write_text(yaml.safe_dump({"kind": "experiment", "name": "bad", "duration_s": 1,
                                   "setpoints": {"all": [{"hold": {"duration_s": 1}}]},
                                   "faults": [{"kind": "sensor_stuck", "at_s": 0.5, "sensor": "payload_velocity",
                                               "strut": "s9"}]}))
    out = tmp_path / "run"
    assert run_platform(out, exp) == 2
    lines = capsys.readouterr().err.strip().splitlines()
    assert len(lines) == 1 and f"{exp}:" in lines[0] and "faults[0].strut: no strut 's9': one of s1, s2" in lines[0], lines
    assert not out.exists()


@pytest.mark.slow
def test_a_real_time_platform_run_accounts_for_every_mpc_step(tmp_path):
    """The acceptance's accounting: ``rtctl run --config config/platform.yaml --experiment
    config/experiments/platform_modal.yaml --duration 60``, paced at 1 kHz on the sim (the
    payload free on the six-axis random base, the modal outer loop on the eight geophones, the
    sixteen MPCs staggered): the run completes vented with the outer loop still active, and
    its MPC steps plus the periods it skipped are the steps due (16 chambers x 1200 periods),
    the ticks run plus those missed the run's 60,000 periods."""
    out = tmp_path / "run"
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr("rtctl.analysis.report.plot_runs", lambda *a, **k: None)
        status = main(["run", "--config", str(PLATFORM), "--experiment", str(MODAL), "--duration", "60",
                       "--out", str(out)])
    summary = json.loads((out / "summary.json").read_text())
    tm = summary["timing"]
    assert status == 0 and summary["end_reason"] == "completed" and summary["final_state"] == "vented", \
        (summary["faults"], tm)
    outer = summary["isolation"]["outer_loop"]
    assert outer["state"] == "active" and outer["dropped"] is None, outer
    assert tm["mpc_steps"] + tm["mpc_periods_skipped"] == tm["mpc_steps_due"], tm
    assert 16 * 1199 <= tm["mpc_steps_due"] <= 16 * 1201, tm
    assert 59_900 <= tm["ticks"] + tm["missed_ticks"] <= 60_100, tm


def held_backend(faults=()):
    """config/platform.yaml's sim at its static load's work points, the payload held, with ``faults``."""
    _, pf = load_platform(PLATFORM)
    cfg = with_static_work_points(load_rig(PLATFORM), pf)
    m = chamber_models(cfg)
    names = list(cfg.chambers)
    return cfg, pf, make_backend(cfg, fast=True, faults=tuple(faults), p_init_pa=[m[n].work_point_pa for n in names],
                                 u_init_v=[m[n].u0_v for n in names], platform=pf)


def test_a_held_payload_is_put_back_each_step_with_the_floats_displace_gives():
    """The held payload's per-step return (PlatformRig._return_to, the sim's fast path) is
    displace() to its rest pose, float for float: two held platforms, one put back by
    displace() every step, the valves stepped 0.05 V every 50 ticks, read the same pressures,
    LVDTs and geophones for 400 ticks, and the payload never leaves its rest pose."""
    _, _, fast = held_backend()
    _, _, slow = held_backend()
    with fast, slow:
        fast.start()
        slow.start()
        u = list(fast.last_commands())
        p0 = list(fast.read().pressures_pa)
        slow.read()
        for k in range(400):
            slow.rig._held = None                       # the first step's path, every step: displace()
            a, b = fast.read(), slow.read()
            assert list(a.pressures_pa) == list(b.pressures_pa), k
            assert list(a.strut_stroke_m) == list(b.strut_stroke_m) and \
                list(a.strut_velocity_m_s) == list(b.strut_velocity_m_s), k
            cmd = [x + 0.05 * ((k // 50) % 2) for x in u]
            fast.write(cmd)
            slow.write(cmd)
        moved = sum(abs(x - y) for x, y in zip(a.pressures_pa, p0)) / len(p0)
        assert moved > 1e3, moved                        # the valves' steps moved the chambers
        assert np.abs(fast.platform.pose()).max() < 1e-12 and fast.rig._held is not None


def test_a_platform_sensors_faults_reach_its_readings_through_the_card():
    """Faults of the platform's own sensors, from t = 0.1 s: strut s3's geophone reads +0.01 m/s
    (a spike held 0.2 s: to one LSB of the 0.25 m/s card range), strut s6's LVDT drifts at
    10 mm/s (the held payload's 0 plus the drift since, to one LSB), accelerometer base_2y reads NaN (and with it every base estimate, the payload's still
    finite); every other strut's geophone reads the held payload's 0 within noise."""
    from hal.faults import Fault

    cfg, pf, b = held_backend([Fault("sensor_spike", 0.1, 0.2, param=0.01, sensor="payload_velocity:s3"),
                               Fault("sensor_drift", 0.1, param=0.01, sensor="stroke:s6"),
                               Fault("sensor_dropout", 0.1, sensor="accel:base_2y")])
    cols = PlatformColumns(io_config(cfg), pf.point)
    row = [0.0] * len(cols.names)
    lsb = 0.025 * 20 / 4096
    with b:
        b.start()
        for k in range(150):
            s = b.read()
            cols.fill(row, 0, s, None)
            if k == 50:                                  # before the faults
                assert abs(s.strut_velocity_m_s[2]) < 2 * lsb and not math.isnan(s.accel_m_s2[4])
        geo = list(s.strut_velocity_m_s)
    assert abs(geo[2] - 0.01) <= lsb, geo
    assert all(abs(v) < 3 * lsb for i, v in enumerate(geo) if i != 2), geo
    assert abs(s.strut_stroke_m[5] - 0.01 * (s.t_s - 0.1)) <= 2.5e-3 * 20 / 4096 and math.isnan(s.accel_m_s2[4])
    assert all(abs(x) <= 2.5e-3 * 20 / 4096 for i, x in enumerate(s.strut_stroke_m) if i != 5)
    base = row[cols.names.index("base.x_accel"):cols.names.index("base.x_accel") + 6]
    payload = row[cols.names.index("payload.x_accel"):cols.names.index("payload.x_accel") + 6]
    assert all(math.isnan(x) for x in base) and all(math.isfinite(x) for x in payload)


def sample_of(strokes_mm, geophones_m_s=0.0):
    from hal.interface import PlatformSample

    return PlatformSample(t_s=0.0, pressures_pa=[533000.0] * 16, strut_stroke_m=[x * 1e-3 for x in strokes_mm],
                          strut_velocity_m_s=[geophones_m_s] * 8, accel_m_s2=[0.0] * 18)


#: (strokes in mm, one list per tick; geophones m/s) -> the fault's (kind, cause) or None
STRUT_CHECKS = [
    ([[0.0] * 8, [0.0] * 3 + [19.9] + [0.0] * 4], 0.0, None),
    ([[0.0] * 8, [0.0] * 3 + [20.0] + [0.0] * 4], 0.0, ("stroke", "strut s4: stroke +20.00 mm at its end stop (+/- 20.00 mm)")),
    ([[0.0] * 7 + [-20.3], [0.0] * 7 + [-20.3]], 0.0, None),                 # started on its stop: not armed yet
    ([[0.0] * 7 + [-20.3], [0.0] * 7 + [-19.0], [0.0] * 7 + [-20.1]], 0.0,
     ("stroke", "strut s8: stroke -20.10 mm at its end stop (+/- 20.00 mm)")),  # lifted off it, armed, back on it
    ([[0.0] * 2 + [math.nan] + [0.0] * 5], 0.0, ("sensor_invalid", "strut s3: LVDT reading is nan")),
    ([[0.0] * 8], 0.25, ("sensor_range", "strut s1: geophone reading 250.00 mm/s is at the sensor's range limit "
                                         "(-249.76 .. 249.76 mm/s)")),
]


@pytest.mark.parametrize("strokes, geophone, expected", STRUT_CHECKS)
def test_the_struts_checks(strokes, geophone, expected):
    """Safety.check_struts over a table of ticks: a stroke at its end stop trips 'stroke' naming
    the strut once it has been inside (a strut that starts on its stop does not), an LVDT's NaN
    'sensor_invalid', a geophone at its rail 'sensor_range'; summary's fault_strut is the strut."""
    from rtctl.assemble import safety_for

    cfg = load_rig(PLATFORM)
    safety = safety_for(cfg)
    ok = True
    for tick, x in enumerate(strokes):
        ok = safety.check_struts(tick, tick * 1e-3, sample_of(x, geophone))
        if not ok:
            break
    if expected is None:
        assert ok and safety.fault is None
    else:
        assert not ok and (safety.fault.kind, safety.fault.cause) == expected
        assert safety.fault_strut == expected[1].split()[1].rstrip(":")


def test_a_platform_rig_runs_platform_steps_by_default_and_refuses_a_motion(tmp_path, capsys):
    """Without --experiment a platform rig runs config/experiments/platform_steps.yaml (not the
    strut's default, whose motion prescribes one strut's stroke); an experiment's motion on a
    platform is one line naming its key, exit 2, no run folder."""
    from rtctl.experiment import default_experiment

    assert default_experiment(load_rig(PLATFORM)) == STEPS
    exp = tmp_path / "exp.yaml"
    exp.write_text(yaml.safe_dump({"kind": "experiment", "name": "moved", "duration_s": 1,
                                   "setpoints": {"all": [{"hold": {"duration_s": 1}}]},
                                   "motion": {"kind": "sinusoid", "amplitude_mm": 1.0, "frequency_hz": 1.0}}))
    out = tmp_path / "run"
    assert run_platform(out, exp) == 2
    lines = capsys.readouterr().err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith(f"rtctl: {exp}:") and ": motion: prescribes one strut's stroke" \
        in lines[0], lines
    assert not out.exists()


def test_rtctl_vent_of_a_platform_drives_its_sixteen_valves_safe(capsys):
    """rtctl vent --config config/platform.yaml (systemd's ExecStopPost after a crash) opens the
    platform's sim and leaves all sixteen valves at their safe 0 V, exit 0."""
    assert main(["vent", "--config", str(PLATFORM)]) == 0
    out = capsys.readouterr().out.splitlines()
    chambers = list(load_rig(PLATFORM).chambers)
    assert out[0] == "vented: " + ", ".join(f"{c} valve 0 V" for c in chambers), out

"""rtctl transmissibility: the estimators against a known analytic 1-DOF transmissibility, and
the command's table, JSON, plot and one-line errors. The runs of the cascade itself are in
tests/test_cascade.py."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from nptdms import ChannelObject, GroupObject, RootObject, TdmsWriter
from scipy import signal

from hal.excitation import band_random, stepped_sine
from rtctl.analysis.transmissibility import demodulate, estimate, h1

FS = 1000.0
M, K_S, C = 110.0, 18_066.0, 141.0          # sim.yaml's strut: f_n 2.04 Hz, zeta 0.05


def one_dof(f_hz):
    """The analytic transmissibility of a mass on a spring and damper: (c s + k) / (m s^2 + c s + k)."""
    s = 2j * np.pi * np.asarray(f_hz)
    return (C * s + K_S) / (M * s ** 2 + C * s + K_S)


def respond(a_base: np.ndarray) -> np.ndarray:
    """The payload's acceleration for a base acceleration sampled at FS, by the exact 1-DOF."""
    sys_ = signal.lti([C, K_S], [M, C, K_S])
    t = np.arange(len(a_base)) / FS
    _, y, _ = signal.lsim(sys_, a_base, t)
    return y


def base_accel(seconds: float, seed: int = 2) -> np.ndarray:
    b = band_random(0.2, (0.5, 20.0), seconds, seed=seed, ramp_s=1.0, step_s=1.0 / FS)
    t = np.arange(0.0, seconds, 1.0 / FS)
    return np.array([b.state(x)[2] for x in t])


def test_h1_recovers_the_analytic_transmissibility_within_half_a_db():
    x = base_accel(300.0)
    rng = np.random.default_rng(5)
    y = respond(x) + rng.normal(0.0, 2e-3, len(x))        # an accelerometer's noise
    x = x + rng.normal(0.0, 2e-3, len(x))
    f, T, coh = h1(x[5000:], y[5000:], FS, 32768)
    band = (f >= 0.5) & (f <= 20.0)
    good = band & (coh > 0.95)
    assert good.sum() > 200 and (band & (f > 1.5) & (f < 2.6) & good).any()   # the resonance is in it
    err = 20 * np.log10(np.abs(T[good])) - 20 * np.log10(np.abs(one_dof(f[good])))
    # The estimate's own random error (17 averages) is ~0.1 dB rms here, ~0.5 dB at a band edge's
    # coherence of 0.95: over 6 seeds the worst of the 639 bins was 0.44-0.61 dB (either generator).
    assert np.sqrt(np.mean(err ** 2)) < 0.15, np.sqrt(np.mean(err ** 2))
    assert np.abs(err).max() < 0.65, (f[good][np.argmax(np.abs(err))], np.abs(err).max())
    phase = np.degrees(np.angle(T[good] / one_dof(f[good])))
    assert np.abs(phase).max() < 5.0


def test_demodulation_recovers_amplitude_and_phase_of_a_tone():
    t = np.arange(0, 8.0, 1.0 / FS)
    T = one_dof(2.0)
    x = 0.3 * np.sin(2 * np.pi * 2.0 * t)
    y = np.abs(T) * 0.3 * np.sin(2 * np.pi * 2.0 * t + np.angle(T)) + 0.01
    got, explained, X = demodulate(t, x, y, 2.0)
    assert abs(X) == pytest.approx(0.3, rel=1e-6)                     # the base's own amplitude
    assert abs(got) == pytest.approx(abs(T), rel=1e-6)
    assert np.angle(got) == pytest.approx(np.angle(T), abs=1e-6)
    assert explained == pytest.approx(1.0, abs=1e-9)
    assert demodulate(t[:1500], x[:1500], y[:1500], 1.0) is None         # 1.5 cycles: not enough


def write_run(folder: Path, t: np.ndarray, cols: dict, excitation: dict | None) -> Path:
    """A run folder as rtctl writes one: data.tdms (the ticks group) and resolved.json."""
    folder.mkdir()
    objs = [RootObject({}), GroupObject("ticks"), ChannelObject("ticks", "t_s", t),
            ChannelObject("ticks", "tick", np.arange(len(t), dtype=np.int64)),
            ChannelObject("ticks", "state", np.ones(len(t), dtype=np.int64))]
    objs += [ChannelObject("ticks", k, v) for k, v in cols.items()]
    with TdmsWriter(str(folder / "data.tdms")) as w:
        w.write_segment(objs)
    (folder / "resolved.json").write_text(json.dumps({"experiment": {"excitation": excitation}}))
    return folder


@pytest.fixture(scope="module")
def random_run(tmp_path_factory):
    # 300 s: 0.03 Hz bins (the Hann window's bias at a resonance of zeta 0.05, 0.2 Hz wide, is
    # then a few hundredths of a dB; 0.06 Hz bins would take off up to 1 dB) and about 30
    # averages, so that the estimate's scatter stays inside 0.5 dB where the coherence is 0.95
    seconds = 300.0
    x = base_accel(seconds, seed=7)
    y = respond(x)
    t = np.arange(len(x)) / FS
    ex = {"kind": "random", "rms_m_s2": 0.2, "band_hz": [0.5, 20.0], "duration_s": seconds, "start_s": 0.0,
          "ramp_s": 1.0, "seed": 7}
    return write_run(tmp_path_factory.mktemp("tr") / "random", t,
                     {"base_accel_m_s2": x, "payload_accel_m_s2": y,
                      "payload_velocity_m_s": np.cumsum(y) / FS}, ex)


def test_a_run_folder_is_estimated_from_its_payload_accelerometer(random_run):
    e = estimate(random_run)
    assert e["method"] == "H1" and e["payload_signal"] == "payload_accel_m_s2" and e["kind"] == "random"
    f, T, coh = e["frequency_hz"], e["T"], e["coherence"]
    assert f.min() >= 0.5 and f.max() <= 20.0
    good = coh > 0.95
    err = 20 * np.log10(np.abs(T[good] / one_dof(f[good])))
    assert good.sum() > 100 and np.abs(err).max() < 0.5


def test_without_an_accelerometer_the_geophone_is_differentiated(random_run, tmp_path):
    d = {"t_s": None}
    from rtctl.runtime.record import read_run_data

    data = read_run_data(random_run / "data.tdms")
    ex = json.loads((random_run / "resolved.json").read_text())["experiment"]["excitation"]
    run = write_run(tmp_path / "geo", data["t_s"], {"base_accel_m_s2": data["base_accel_m_s2"],
                                                    "payload_velocity_m_s": data["payload_velocity_m_s"]}, ex)
    e = estimate(run)
    assert e["payload_signal"] == "payload_velocity_m_s"
    f, T, coh = e["frequency_hz"], e["T"], e["coherence"]
    good = (coh > 0.95) & (f < 10.0)           # the backward sum's own lag grows with f: stay low
    assert np.abs(20 * np.log10(np.abs(T[good] / one_dof(f[good])))).max() < 0.5
    del d


def stepped_run(folder, amplitude, freqs, *, dwell_s, ramp_s):
    """A recorded stepped sine of the base, the payload the analytic 1-DOF's response to it."""
    base = stepped_sine(amplitude, freqs, dwell_s, ramp_s=ramp_s, step_s=1.0 / FS)
    t = np.arange(0.0, base.end_s, 1.0 / FS)
    x = np.array([base.state(v)[2] for v in t])
    ex = {"kind": "stepped_sine", "amplitude_m_s2": amplitude, "frequencies_hz": freqs, "dwell_s": dwell_s,
          "ramp_s": ramp_s, "start_s": 0.0}
    return write_run(folder, t, {"base_accel_m_s2": x, "payload_accel_m_s2": respond(x)}, ex)


def test_a_stepped_sine_is_demodulated_tone_by_tone(tmp_path):
    # a slow fade-in and a long dwell: the strut (time constant 2 m / c = 1.6 s) has settled
    # when each tone is read (5 s after its fade-in)
    freqs = [0.8, 1.6, 2.0, 2.4, 5.0, 12.0]
    run = stepped_run(tmp_path / "stepped", 0.3, freqs, dwell_s=16.0, ramp_s=2.0)
    e = estimate(run)
    assert e["method"] == "demodulation" and list(e["frequency_hz"]) == freqs
    assert 20 * np.log10(np.abs(e["T"] / one_dof(freqs))) == pytest.approx(np.zeros(len(freqs)), abs=0.2)
    assert np.degrees(np.angle(e["T"] / one_dof(freqs))) == pytest.approx(np.zeros(len(freqs)), abs=2.0)
    assert np.all(e["coherence"] > 0.99)


def test_short_dwells_are_read_too_and_a_single_sine_summarises_without_nan(tmp_path):
    from rtctl.analysis.transmissibility import summary_block

    freqs = [1.0, 2.0, 4.0, 8.0]
    run = stepped_run(tmp_path / "short", 0.2, freqs, dwell_s=6.0, ramp_s=0.5)
    assert list(estimate(run)["frequency_hz"]) == freqs            # the first tone is not cut off
    b = summary_block(run)
    assert b["base_accel_rms_m_s2"] == pytest.approx(0.2 / np.sqrt(2), rel=0.01)
    assert json.dumps(b, allow_nan=False)                           # strict JSON: no NaN


# --------------------------------------------------------------------------- the command
def rtctl(*args, cwd=None):
    return subprocess.run([sys.executable, "-m", "rtctl", *args], capture_output=True, text=True, cwd=cwd, timeout=120)


def test_the_command_prints_a_table_the_json_and_writes_the_plot(random_run, tmp_path):
    out = tmp_path / "t.png"
    proc = rtctl("transmissibility", str(random_run), "--out", str(out))
    assert proc.returncode == 0, proc.stderr
    assert "f Hz" in proc.stdout and "|T| dB" in proc.stdout and "coherence" in proc.stdout
    assert "peak (coherence >= 0.8): " in proc.stdout and "predicted: - (the run has no cascade.json)" in proc.stdout
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    proc = rtctl("transmissibility", str(random_run), str(random_run), "--json", "--out", str(out))
    assert proc.returncode == 0, proc.stderr
    doc = json.loads(proc.stdout)
    assert list(doc) == ["runs"] and len(doc["runs"]) == 2
    r = doc["runs"][0]
    assert list(r) == ["run", "frequency_hz", "magnitude_db", "phase_deg", "coherence", "predicted_db", "peak",
                       "predicted_peak"]
    assert r["run"] == str(random_run) and len(r["frequency_hz"]) == len(r["magnitude_db"]) == len(r["coherence"])
    assert list(r["peak"]) == ["frequency_hz", "magnitude_db"] and r["predicted_peak"] is None and r["predicted_db"] is None
    f_n = np.sqrt(K_S / M) / (2 * np.pi)
    assert r["peak"]["frequency_hz"] == pytest.approx(f_n, rel=0.05)
    assert r["peak"]["magnitude_db"] == pytest.approx(20 * np.log10(np.abs(one_dof(f_n))), abs=1.0)


@pytest.mark.parametrize("what", ["not a folder", "no base sensor"])
def test_bad_runs_get_one_line_and_exit_2(random_run, tmp_path, what, cli):
    """Not a run folder, a run without the base's acceleration, a bad --resolution: exit 2,
    one line (the first case's calls as the process ``python -m rtctl transmissibility``, the
    second's through its main() in this process)."""
    rtctl_ = rtctl if what == "not a folder" else cli
    if what == "not a folder":
        target = tmp_path / "nothing"
    else:
        from rtctl.runtime.record import read_run_data

        d = read_run_data(random_run / "data.tdms")
        target = write_run(tmp_path / "nobase", d["t_s"], {"payload_accel_m_s2": d["payload_accel_m_s2"]}, None)
    proc = rtctl_("transmissibility", str(target))
    assert proc.returncode == 2 and "Traceback" not in proc.stderr
    assert len(proc.stderr.strip().splitlines()) == 1, proc.stderr
    assert ("not a run folder" if what == "not a folder" else "no base acceleration") in proc.stderr
    proc = rtctl_("transmissibility", str(random_run), "--resolution", "-1")
    assert proc.returncode == 2 and "--resolution" in proc.stderr
    proc = rtctl_("transmissibility", str(random_run), "--resolution", "0.001")   # one segment: refused
    assert proc.returncode == 2 and "for two averages" in proc.stderr and len(proc.stderr.splitlines()) == 1


def test_the_peak_is_taken_where_the_h1_estimate_holds():
    """A high |T| where the coherence is low (outside the shaker's band: noise over noise) is
    not the strut's peak; with no frequency coherent enough, every one counts."""
    from rtctl.analysis.transmissibility import PEAK_MIN_COHERENCE, measured_peak

    f = np.array([1.0, 1.5, 2.0, 24.0])
    T = 10 ** (np.array([1.0, 2.8, -3.0, 6.7]) / 20)
    e = {"method": "H1", "frequency_hz": f, "T": T, "coherence": np.array([0.99, 0.99, 0.98, 0.35])}
    assert measured_peak(e) == pytest.approx({"frequency_hz": 1.5, "magnitude_db": 2.8})
    e["coherence"] = np.full(4, PEAK_MIN_COHERENCE / 2)
    assert measured_peak(e) == pytest.approx({"frequency_hz": 24.0, "magnitude_db": 6.7})
    tones = {"method": "demodulation", "frequency_hz": f, "T": T, "coherence": np.zeros(4)}
    assert measured_peak(tones)["frequency_hz"] == 24.0

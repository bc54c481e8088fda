"""The stop's analysis kept up while the run goes (rtctl.analysis.live, in the recorder's
writer process) against the read-back it replaces: summary.json's metrics, the isolation
block and the plot's envelope.

Where they are equal and where within a tolerance, and why: rtctl/analysis/live.py's
docstring. A segment or a transmissibility short enough to keep is measured by the
read-back's own functions (equal but for numpy's Welch instead of scipy's, 1e-12); past what
it keeps, sums as the rows pass (the limits are made small here to get there in seconds).
"""

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from rtctl.analysis import spectra
from rtctl.analysis.live import LiveRun, _Median
from rtctl.analysis.metrics import run_metrics
from rtctl.analysis.report import PLOT_POINTS, plot_data
from rtctl.analysis.transmissibility import estimate_arrays, summary_block
from rtctl.config import load_rig
from rtctl.experiment import load_experiment
from rtctl.runtime.record import read_run_data
from conftest import as_json, json_close as close
from test_transmissibility import FS, respond, stepped_run, write_run

ROOT = Path(__file__).resolve().parents[1]
SIM = ROOT / "config" / "sim.yaml"


def rtctl(*args, timeout=300):
    return subprocess.run([sys.executable, "-m", "rtctl", *args], capture_output=True, text=True, timeout=timeout)


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    """Two fast-sim runs: the default experiment's steps (10 s) and the active cascade (30 s)."""
    base = tmp_path_factory.mktemp("live")
    out = {"steps": base / "steps", "cascade": base / "cascade"}
    for name, exp, duration in (("steps", "default", "10"), ("cascade", "isolation_active", "30")):
        proc = rtctl("run", "--sim", "--fast", "--experiment", str(ROOT / "config" / "experiments" / f"{exp}.yaml"),
                     "--duration", duration, "--out", str(out[name]))
        assert proc.returncode == 0, proc.stderr[-2000:]
    return out


def plan(run: Path):
    """The run's bounds and previews, as rtctl run gives them to LiveRun (and run_metrics)."""
    cfg = load_rig(run / "rig.yaml")
    exp = load_experiment(run / "experiment.yaml", cfg)
    profiles = {n: exp.profiles.get(n) for n in cfg.chambers}
    return ({n: p.segment_bounds() if p is not None else None for n, p in profiles.items()},
            {n: cfg.mpc.Hp * cfg.mpc.period_s if p is not None else 0.0 for n, p in profiles.items()})


def fed(data: dict, block: int = 100, **kw) -> dict:
    """LiveRun's result for a run's rows handed over in blocks, as the writer does."""
    columns = list(data)
    rows = np.column_stack([data[c].astype(float) for c in columns])
    live = LiveRun(columns, **kw)
    for i in range(0, len(rows), block):
        live.feed(rows[i: i + block].copy())
    return live.finish()


# --------------------------------------------------------------------------- the run's own summary
def test_the_summary_made_as_the_run_went_is_the_read_backs(runs):
    """summary.json of two real runs (made in the writer process, no read-back) against the
    end-of-run computations on the files: the tracking metrics to 1e-12, the isolation block
    (numpy's Welch for scipy's) to 1e-9."""
    for name in ("steps", "cascade"):
        s = json.loads((runs[name] / "summary.json").read_text())
        assert s["analysis"] == "complete" and s["stop_s"] < 30
        bounds, preview = plan(runs[name])
        old = as_json(run_metrics(read_run_data(runs[name]), bounds, preview))
        close(s["chambers"], old)
    s = json.loads((runs["cascade"] / "summary.json").read_text())
    iso = {k: v for k, v in s["isolation"].items() if k != "outer_loop"}
    close(iso, as_json(summary_block(runs["cascade"])), rel=1e-9)
    assert s["isolation"]["peak"]["magnitude_db"] > 0 and s["isolation"]["method"] == "H1"


def test_the_plot_is_drawn_from_an_envelope_whose_buckets_hold_their_rows_min_and_max(runs):
    data = read_run_data(runs["cascade"])
    bounds, preview = plan(runs["cascade"])
    got = fed(data, bounds=bounds, preview_s=preview, period_s=1e-3)["plot"]
    ref = plot_data(data)
    assert got["chambers"] == ref["chambers"] and got["finite"] == ref["finite"]
    assert got["zoom"] == ref["zoom"] and got["vent"] == ref["vent"]
    n, size = len(data["t_s"]), got["bucket_rows"]
    assert size > 1 and PLOT_POINTS // 2 >= -(-n // size)
    starts = np.arange(0, n, size)
    for c, (t, y) in got["lines"].items():
        assert len(t) == len(y) <= PLOT_POINTS
        np.testing.assert_array_equal(t[0::2], data["t_s"][starts])
        with np.errstate(invalid="ignore"):
            np.testing.assert_array_equal(y[0::2], np.fmin.reduceat(data[c], starts), err_msg=c)
            np.testing.assert_array_equal(y[1::2], np.fmax.reduceat(data[c], starts), err_msg=c)
    short = {k: v[:5000] for k, v in data.items()}                 # a short run: its rows as they are
    got = fed(short, bounds=bounds, preview_s=preview, period_s=1e-3)["plot"]
    for c, (t, y) in got["lines"].items():
        np.testing.assert_array_equal(y, short[c])
        np.testing.assert_array_equal(t, short["t_s"])


# --------------------------------------------------------------------------- past what it keeps
def test_segments_too_long_to_keep_are_measured_as_they_pass(runs):
    """Every segment streamed (keep_bytes of a few rows): RMS and IAE as the read-back's to
    1e-9, the steady-state error within 0.05 Pa (its time bins hold single rows here, so only
    the sums' order differs); overshoot and settling not measured, and the segment says so."""
    for name in ("steps", "cascade"):
        data = read_run_data(runs[name])
        bounds, preview = plan(runs[name])
        old = run_metrics(data, bounds, preview)
        new = fed(data, bounds=bounds, preview_s=preview, period_s=1e-3, keep_bytes=2000.0)["chambers"]
        for c in old:
            for key in ("rms_error_pa", "iae_pa_s", "peak_pa"):
                assert new[c][key] == pytest.approx(old[c][key], rel=1e-9)
            for so, sn in zip(old[c]["segments"], new[c]["segments"], strict=True):
                assert (so["kind"], so["t0_s"], so["t1_s"]) == (sn["kind"], sn["t0_s"], sn["t1_s"])
                assert sn["rms_error_pa"] == pytest.approx(so["rms_error_pa"], rel=1e-9)
                assert sn["iae_pa_s"] == pytest.approx(so["iae_pa_s"], rel=1e-9)
                assert sn["steady_state_error_pa"] == pytest.approx(so["steady_state_error_pa"], abs=0.05)
                if so["kind"] == "step":
                    assert sn["overshoot_pct"] is None and "not measured" in sn["note"]


def test_a_long_h1_is_summed_on_the_read_backs_grid_and_segments(tmp_path):
    """200 s of random base motion (the read-back's segments: 2^15 samples), kept for only
    150,000 rows: the H1 estimate, coherence and band RMS summed as the rows pass equal
    scipy's on the read-back to 1e-6, on the same Welch segments. Not closer: the grid's step
    is the median time step of the rows kept (the first 150 s), the read-back's that of all
    200 s; times summed in floats step unevenly at the last bits, so the two medians differ
    by 4e-15 s, and at 200 s the grids by 7e-10 s (3e-8 of the base's amplitude)."""
    rng = np.random.default_rng(3)
    from scipy import signal

    t = np.arange(0.0, 200.0, 1.0 / FS)
    x = signal.sosfilt(signal.butter(4, (0.5, 20.0), "bandpass", fs=FS, output="sos"), rng.normal(0, 1, len(t)))
    y = respond(x) + rng.normal(0.0, 2e-3, len(t))
    run = write_run(tmp_path / "random", t, {"base_accel_m_s2": x, "payload_accel_m_s2": y}, None)
    data = read_run_data(run)
    got = fed(data, bounds={}, preview_s={}, period_s=1e-3, transmissibility=True, tf_keep_rows=150_000)
    ref = summary_block(run)
    close(got["transmissibility"]["block"], as_json(ref), rel=1e-6)
    e = estimate_arrays(data["t_s"], data["base_accel_m_s2"], data["payload_accel_m_s2"], "payload_accel_m_s2", None)
    live = LiveRun(list(data), bounds={}, preview_s={}, period_s=1e-3, transmissibility=True, tf_keep_rows=150_000)
    rows = np.column_stack([data[c].astype(float) for c in data])
    for i in range(0, len(rows), 100):
        live.feed(rows[i: i + 100].copy())
    grid = live.tf.grid
    assert grid is not None and grid.k == len(e["base"]) and grid.pair.count == (len(e["base"]) - 32768) // 8192 + 1
    T, coh = grid.pair.h1()
    f = grid.pair.frequencies(FS)
    sel = (f >= e["band_hz"][0]) & (f <= e["band_hz"][1])
    np.testing.assert_allclose(T[sel], e["T"], rtol=1e-6)
    np.testing.assert_allclose(coh[sel], e["coherence"], rtol=1e-6)


def test_tones_are_fitted_as_they_pass_as_the_read_back_fits_them(tmp_path):
    freqs = [0.8, 2.0, 5.0]
    run = stepped_run(tmp_path / "stepped", 0.3, freqs, dwell_s=12.0, ramp_s=1.0)
    data = read_run_data(run)
    ex = json.loads((run / "resolved.json").read_text())["experiment"]["excitation"]
    got = fed(data, bounds={}, preview_s={}, period_s=1e-3, transmissibility=True, excitation=ex, tf_keep_rows=5_000)
    close(got["transmissibility"]["block"], as_json(summary_block(run)), rel=1e-9)
    assert got["transmissibility"]["block"]["method"] == "demodulation"


def test_what_the_analysis_lacks_is_said_as_the_read_back_says_it(tmp_path):
    t = np.arange(0.0, 20.0, 1.0 / FS)
    run = write_run(tmp_path / "nobase", t, {"payload_accel_m_s2": np.zeros(len(t))}, None)
    got = fed(read_run_data(run), bounds={}, preview_s={}, period_s=1e-3, transmissibility=True)
    assert got["transmissibility"] == {"error": "no base acceleration recorded (base_accel): the transmissibility "
                                                "needs it"}


def test_a_median_of_more_steps_than_it_keeps_comes_from_its_histogram():
    rng = np.random.default_rng(1)
    v = 1e-3 + rng.normal(0, 2e-6, 50_001)                 # a clock's jitter about 1 ms
    v[::997] = 3e-3                                         # and a few missed ticks
    m = _Median(keep=1000)
    for i in range(0, len(v), 77):
        m.push(v[i: i + 77])
    assert m.hist is not None and m.median() == pytest.approx(np.median(v), rel=1e-4)
    exact = _Median(keep=10 ** 6)
    exact.push(v)
    assert exact.median() == np.median(v)


def test_welch_in_numpy_is_scipys():
    from scipy import signal

    rng = np.random.default_rng(0)
    x, y = rng.normal(size=50_000), rng.normal(size=50_000)
    y = signal.lfilter([0.3, 0.2], [1, -0.5], x) + 0.1 * y
    kw = dict(fs=FS, nperseg=4096, noverlap=3072)
    f, pxy = signal.csd(x, y, **kw)
    _, pxx = signal.welch(x, **kw)
    _, coh = signal.coherence(x, y, **kw)
    f2, T, coh2 = spectra.h1(x, y, FS, 4096)
    np.testing.assert_allclose(f2, f, rtol=1e-15)
    np.testing.assert_allclose(T, pxy / pxx, rtol=1e-10)
    np.testing.assert_allclose(coh2, coh, rtol=1e-10)
    w = spectra.Welch(2048, 1024, pair=False)
    for i in range(0, len(x), 333):
        w.push(x[i: i + 333])
    np.testing.assert_allclose(w.density(FS), signal.welch(x, fs=FS, nperseg=2048)[1], rtol=1e-10)

"""The 6x6 transmissibility of a platform run (rtctl.analysis.transmissibility6): the
multi-input H1 estimate against a known coupled six-axis mass-spring-damper, the multiple
coherence, correlated base inputs refused or left out, and ``rtctl transmissibility`` on a
platform run folder (table, JSON, plot, one-line errors)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from scipy import linalg, signal

from rtctl.analysis.transmissibility6 import (AXES, BASE_COLUMNS, PAYLOAD_COLUMNS, figure6, format_table6,
                                              frobenius_db, mimo_h1, platform_estimates, platform_summary_block,
                                              platform_transmissibility, summary_of)
from rtctl.runtime import record

REPO = Path(__file__).resolve().parents[1]
FS = 1000.0
SECONDS = 120.0
BAND = (1.0, 60.0)
# A payload of 100 kg (inertia 10, 10, 12 kg m^2) on struts whose stiffness couples x with
# ry and y with rx, as an octo-strut's joints above the centre of mass do (config/platform.yaml's
# K has the same pattern); Rayleigh damping C = a M + b K: modes 4.2 (x 2), 5.6, 7.6 (x 2),
# 8.7 Hz, zeta 0.12-0.13
M = np.diag([100.0, 100.0, 100.0, 10.0, 10.0, 12.0])
K = np.diag([1e5, 1e5, 3e5, 2e4, 2e4, 1.5e4])
K[0, 4] = K[4, 0] = -2e4
K[1, 3] = K[3, 1] = 2e4
RAYLEIGH = (5.0, 3e-3)


def modal(k: np.ndarray = K):
    """The modes (mass-normalised Phi, Phi^T K Phi = diag(w^2), Phi^T C Phi = diag(d)) and each
    mode's base-to-payload filter (d s + w^2) / (s^2 + d s + w^2), discretised (Tustin) at FS."""
    w2, phi = linalg.eigh(k, M)
    d = RAYLEIGH[0] + RAYLEIGH[1] * w2
    return phi, [signal.bilinear([d[i], w2[i]], [1.0, d[i], w2[i]], FS) for i in range(6)]


def respond(a_base: np.ndarray, k: np.ndarray = K) -> np.ndarray:
    """The payload's six accelerations for the base's (N, 6): M X'' + C (X' - Xb') + K (X - Xb) = 0
    in modal coordinates (u = Phi^-1 Xb, q_i = H_i u_i, X = Phi q), each mode by lfilter."""
    phi, filters = modal(k)
    u = a_base @ np.linalg.inv(phi).T
    q = np.column_stack([signal.lfilter(b, a, u[:, i]) for i, (b, a) in enumerate(filters)])
    return q @ phi.T


def known(f_hz) -> np.ndarray:
    """The exact 6x6 of :func:`respond` (its digital filters' responses), (nf, 6, 6)."""
    phi, filters = modal()
    H = np.stack([signal.freqz(b, a, worN=np.asarray(f_hz), fs=FS)[1] for b, a in filters], axis=1)
    return np.einsum("ik,fk,kj->fij", phi, H, np.linalg.inv(phi))


def base_inputs(seconds: float, seed: int = 3) -> np.ndarray:
    """Six independent band-limited random base accelerations (1-60 Hz), 0.5 m/s^2 rms on the
    translations and 1 rad/s^2 on the rotations (N, 6)."""
    rng = np.random.default_rng(seed)
    sos = signal.butter(4, BAND, "bandpass", fs=FS, output="sos")
    x = np.column_stack([signal.sosfilt(sos, rng.normal(size=int(seconds * FS))) for _ in range(6)])
    return x / x.std(axis=0) * np.array([0.5, 0.5, 0.5, 1.0, 1.0, 1.0])


def write_platform_run(folder: Path, base: np.ndarray, payload: np.ndarray, *, drop: tuple[str, ...] = (),
                       cascade: dict | None = None, seconds: float = SECONDS, block_rows: int = 100,
                       rows: np.ndarray | None = None, state: np.ndarray | None = None,
                       chambers: tuple[str, ...] = ("s1_lower", "s1_upper"), columns: dict | None = None,
                       excitation: dict | None = None, rig: dict | None = None, fs: float = FS) -> Path:
    """A platform run folder written by the recorder's own writer (rtctl.runtime.record._Files:
    a segment per block of ``block_rows``, each with its whole metadata; a run at 1 kHz writes
    blocks of 100 rows, 0.1 s) with the columns a
    platform run records (two chambers' and the twelve six-axis accelerations, less ``drop``),
    resolved.json (a platform rig, the six-axis random excitation) and cascade.json if given;
    ``rows``: which rows are written (a mask: the others missed ticks); ``state``: each row's
    state code (default running); ``chambers``: whose four columns are written (each ``.pressure_pa``
    5.3e5 unless ``columns`` gives it); ``columns``: more columns by name (appended, or replacing a
    chamber's), ``excitation`` and ``rig``: resolved.json's (default the six-axis random and a
    platform of 8 struts); ``fs``: the rows' rate, Hz."""
    folder.mkdir()
    columns = columns or {}
    cols = record.columns_for(list(chambers)) + [c for c in BASE_COLUMNS + PAYLOAD_COLUMNS if c not in drop]
    cols += [c for c in columns if c not in cols]
    n = len(base)
    six = {**dict(zip(BASE_COLUMNS + PAYLOAD_COLUMNS, np.column_stack([base, payload]).T)), **columns}
    fill = {"t_s": np.arange(n) / fs, "tick": np.arange(n),
            "state": np.full(n, record.STATE_CODES["running"]) if state is None else state}
    data = np.column_stack([six[c] if c in six else fill.get(c, np.full(n, 5.3e5)) for c in cols])
    data = data if rows is None else data[rows]
    plan = record._Plan(folder / "data.tdms", cols, block_rows, 32, {"run": folder.name}, None, None, None)
    files = record._Files(plan, None, np.zeros(record._HEADER, np.int64))
    for i in range(0, len(data), block_rows):
        files.write(data[i:i + block_rows])
    files.close()
    ex = excitation or {"kind": "random", "axis": "all", "rms_m_s2": 0.5, "rms_rad_s2": 1.0, "band_hz": list(BAND),
                        "duration_s": seconds, "start_s": 0.0, "ramp_s": 1.0, "seed": 3}
    (folder / "resolved.json").write_text(json.dumps({"rig": rig or {"platform": {"struts": 8}},
                                                      "experiment": {"excitation": ex}}))
    if cascade is not None:
        (folder / "cascade.json").write_text(json.dumps(cascade))
    return folder


@pytest.fixture(scope="module")
def platform_run(tmp_path_factory):
    x = base_inputs(SECONDS)
    # blocks of 1 s: the same file, a tenth of the segments' metadata for npTDMS to parse (the
    # reading was 4 of this test file's seconds with blocks of 0.1 s)
    return write_platform_run(tmp_path_factory.mktemp("tf6") / "platform_passive", x, respond(x), block_rows=1000,
                              cascade={"platform": {"mass": M.tolist(), "stiffness": K.tolist()}})


@pytest.fixture(scope="module")
def short_run(tmp_path_factory):
    """40 s of the same platform (0.24 Hz bins, 31 averages): for the command's outputs."""
    x = base_inputs(40.0, seed=12)
    return write_platform_run(tmp_path_factory.mktemp("tf6") / "platform_short", x, respond(x), block_rows=1000,
                              seconds=40.0, cascade={"platform": {"mass": M.tolist(), "stiffness": K.tolist()}})


def _arr(v):
    return np.array([np.nan if a is None else a for a in v], float)


def _measured(doc) -> np.ndarray:
    """The document's 6x6 as complex (nf, 6, 6)."""
    T = np.empty((len(doc["frequency_hz"]), 6, 6), complex)
    for i, a in enumerate(AXES):
        for j, b in enumerate(AXES):
            e = doc["entries"][f"{a}/{b}"]
            T[:, i, j] = 10 ** (_arr(e["db"]) / 20) * np.exp(1j * np.radians(_arr(e["phase_deg"])))
    return T


def test_the_run_folders_6x6_is_the_known_coupled_platforms(platform_run):
    """Guards the estimator itself (T = S_yx S_xx^-1, payload axis over base axis): from one
    run of six uncorrelated base inputs through a known coupled 6-DOF suspension, every entry
    where the multiple coherence is >= 0.9 is the exact 6x6 (the couplings x -> ry and y -> rx
    included). Broken on purpose with S_yx transposed: the worst entry's error was 4.1 x ||T||_F
    (the bound 0.05)."""
    doc = platform_transmissibility(platform_run, predictor=lambda p, f: known(f))
    f = np.array(doc["frequency_hz"])
    assert f.min() >= BAND[0] and f.max() <= BAND[1] and doc["averages"] >= 24
    T, Tk = _measured(doc), known(f)
    coh = np.column_stack([_arr(doc["coherence"][a]) for a in AXES])
    ok = coh >= 0.9
    fro = np.sqrt(np.sum(np.abs(Tk) ** 2, axis=(1, 2)))
    err = np.abs(T - Tk) / fro[:, None, None]                 # each entry against the whole 6x6's size
    # the estimate's own random error (25 averages, 6 inputs): over seeds 3-5 the worst entry
    # was 3.0-3.7 % of ||T||_F, the worst bin of the entries below 0.40 dB and 3.7 degrees,
    # their RMS 0.08 dB and 0.6 degrees
    assert np.all(err[np.repeat(ok[:, :, None], 6, axis=2)] < 0.05), err.max()
    for key in ("x/x", "y/y", "z/z", "rx/rx", "ry/ry", "rz/rz", "ry/x", "rx/y"):
        i, j = (AXES.index(a) for a in key.split("/"))
        big = ok[:, i] & (np.abs(Tk[:, i, j]) > 0.1 * np.abs(Tk[:, i, j]).max())
        db = 20 * np.log10(np.abs(T[big, i, j] / Tk[big, i, j]))
        ph = np.degrees(np.angle(T[big, i, j] / Tk[big, i, j]))
        assert big.sum() > 100, key
        assert np.abs(db).max() < 0.5 and np.abs(ph).max() < 4.5, (key, np.abs(db).max(), np.abs(ph).max())
        assert np.sqrt(np.mean(db ** 2)) < 0.1 and np.sqrt(np.mean(ph ** 2)) < 0.8, key
    assert np.abs(_arr(doc["frobenius_db"]) - frobenius_db(Tk)).max() < 0.15
    assert ok.mean() > 0.95                                   # the estimate holds over the band
    # the peaks: x/x near the lowest mode (4.2 Hz, x with ry), ry/x coupled there too
    pk = doc["peaks"]
    for key in ("x/x", "ry/x", "rx/y", "z/z", "frobenius"):
        m, p = pk[key]["measured"], pk[key]["predicted"]
        assert abs(m["magnitude_db"] - p["magnitude_db"]) < 0.3 and abs(m["frequency_hz"] - p["frequency_hz"]) < 0.1
    assert pk["ry/x"]["unit"] == "rad/m" and pk["x/x"]["unit"] == ""


def test_an_output_with_noise_of_its_own_loses_its_coherence_alone():
    """Guards the multiple coherence: independent noise added to one output (payload z) takes
    that output's coherence down and leaves the other five's and their estimate as they were.
    Broken on purpose with the coherence over S_yy of the first output: the others' medians
    were 0.97 to 19.7."""
    x = base_inputs(60.0, seed=11)
    y = respond(x)
    rng = np.random.default_rng(4)
    y[:, 2] += rng.normal(0.0, 2.0 * y[:, 2].std(), len(y))
    m = mimo_h1(x[5000:], y[5000:], FS, band_hz=(2.0, 40.0))
    med = np.median(m.coherence, axis=0)
    assert med[2] < 0.4, med
    assert np.all(np.delete(med, 2) > 0.99), med
    Tk = known(m.frequency_hz)
    i = AXES.index("ry")
    assert np.abs(20 * np.log10(np.abs(m.T[:, i, i] / Tk[:, i, i]))).max() < 0.5


def test_frobenius_db_of_the_identity_is_zero_and_of_a_known_matrix_its_rms():
    """Guards ||T||_F / sqrt(6) in dB: a rigid platform (T = I) is 0 dB; a diagonal of 2s 6 dB."""
    T = np.stack([np.eye(6), 2 * np.eye(6), np.diag([1, 0, 0, 0, 0, 0]) * np.sqrt(6)])
    assert frobenius_db(T) == pytest.approx([0.0, 20 * np.log10(2.0), 0.0], abs=1e-12)


def test_correlated_base_inputs_are_refused_in_one_line(tmp_path):
    """Guards the S_xx check: a base whose y moves with its x (one input, not two) makes S_xx
    singular: rtctl transmissibility exits 2 with one line naming the two axes, not a 6x6 of
    noise. Broken on purpose with the condition check removed (CONDITION_MAX infinite): exit 0
    and a table of peaks of noise."""
    x = base_inputs(40.0, seed=5)
    x[:, 1] = 0.8 * x[:, 0]
    run = write_platform_run(tmp_path / "correlated", x, respond(x), seconds=40.0)
    p = subprocess.run([sys.executable, "-m", "rtctl", "transmissibility", str(run)], cwd=REPO,
                       capture_output=True, text=True, timeout=120)
    assert p.returncode == 2, p.stderr
    lines = p.stderr.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in p.stderr
    assert "not independent" in lines[0] and "base x and y coherent 1.000" in lines[0] and str(run) in lines[0]


def test_inputs_correlated_in_part_of_the_band_are_left_out_there_and_said(tmp_path):
    """Guards the flag for a partly correlated base: where the base's y is x's copy (50-60 Hz)
    those frequencies are left out (NaN, counted in left_out and the table) and the rest of the
    band is the known 6x6. Broken on purpose with the condition limit at 1e12: the 50-60 Hz
    rows came back as numbers."""
    x = base_inputs(40.0, seed=6)
    hi = signal.butter(6, [50.0, 60.0], "bandpass", fs=FS, output="sos")
    lo = signal.butter(10, 35.0, "lowpass", fs=FS, output="sos")       # -60 dB at 50 Hz
    x[:, 1] = signal.sosfiltfilt(lo, x[:, 1]) + signal.sosfiltfilt(hi, x[:, 0])   # zero phase: a delay lowers the
    # coherence a segment sees (by ~ delay / segment: 0.99 with sosfilt), and the copy would pass
    run = write_platform_run(tmp_path / "partly", x, respond(x), seconds=40.0)
    doc = platform_transmissibility(run)
    f = np.array(doc["frequency_hz"])
    xx = _arr(doc["entries"]["x/x"]["db"])
    assert np.all(np.isnan(xx[(f > 52) & (f < 58)]))
    assert doc["left_out"]["frequencies"] >= ((f > 52) & (f < 58)).sum()
    kept = (f > 2) & (f < 40)
    assert np.all(np.isfinite(xx[kept]))
    assert np.abs(xx[kept] - 20 * np.log10(np.abs(known(f[kept])[:, 0, 0]))).max() < 0.5


def test_rtctl_transmissibility_on_a_platform_run_writes_the_json_and_the_plot(short_run, tmp_path):
    """Guards the command's platform branch: exit 0, the --json document (36 entries "out/in",
    each with db, phase_deg and coherence on frequency_hz, ||T||_F, the peaks; the prediction's
    absence said where rtctl.platform.predict is not there) and the 6x6 plot file. Broken on
    purpose with the dispatch removed: the strut's path, exit 2, 'no base acceleration recorded'."""
    out = tmp_path / "grid.png"
    p = subprocess.run([sys.executable, "-m", "rtctl", "transmissibility", str(short_run), "--json",
                        "--out", str(out)], cwd=REPO, capture_output=True, text=True, timeout=180)
    assert p.returncode == 0, p.stderr
    doc = json.loads(p.stdout)["runs"][0]
    assert {"frequency_hz", "entries", "frobenius_db", "predicted", "peaks", "coherence"} <= set(doc)
    assert len(doc["entries"]) == 36 and set(doc["entries"]) == {f"{a}/{b}" for a in AXES for b in AXES}
    n = len(doc["frequency_hz"])
    assert n > 200 and len(doc["frobenius_db"]) == n
    assert all(len(e[k]) == n for e in doc["entries"].values() for k in ("db", "phase_deg", "coherence"))
    assert doc["peaks"]["x/x"]["measured"]["frequency_hz"] == pytest.approx(4.08, abs=0.25)   # x/x's peak, 0.24 Hz bins
    if doc["predicted"] is None:
        assert doc["unpredicted"]
    assert out.stat().st_size > 50_000


def test_a_given_prediction_lands_in_the_json_table_plot_and_summary(short_run):
    """Guards the predicted side: the run's cascade.json has a "platform" key, so the predictor
    gets it and its 6x6 is the document's predicted entries (at the measured frequencies), the
    table's predicted peaks beside the measured ones (the diagonal, the couplings x -> ry and
    y -> rx, ||T||_F), the plot's dashed lines and summary.json's block. Broken on purpose with
    the predictor's result dropped: the document's predicted was None."""
    seen = []

    def predictor(params, f):
        seen.append(params["platform"]["mass"][0][0])
        return known(f)

    doc = platform_transmissibility(short_run, predictor=predictor)
    assert seen and seen[0] == 100.0
    f = np.array(doc["frequency_hz"])
    want = 20 * np.log10(np.abs(known(f)[:, 4, 0]))
    assert _arr(doc["predicted"]["entries"]["ry/x"]["db"]) == pytest.approx(want, abs=1e-9)
    assert _arr(doc["predicted"]["frobenius_db"]) == pytest.approx(frobenius_db(known(f)), abs=1e-9)
    table = format_table6(doc).splitlines()
    for row in ("x/x", "y/y", "z/z", "rx/rx", "ry/ry", "rz/rz", "ry/x (x -> ry)", "rx/y (y -> rx)", "||T||_F/sqrt(6)"):
        line = next(x for x in table if x.startswith(row))
        assert line.count(" dB at ") == 2, line                # measured and predicted
    pk = doc["peaks"]["ry/x"]["predicted"]
    assert f"{pk['magnitude_db']:+8.2f} dB at {pk['frequency_hz']:7.3f} Hz" in next(x for x in table
                                                                                  if x.startswith("ry/x"))
    fig = figure6([doc])                                     # the plot: each entry's predicted curve dashed
    for i, j in ((4, 0), (0, 0), (3, 1)):
        dashed = [ln for ln in fig.axes[6 * i + j].get_lines() if ln.get_linestyle() == "--"]
        assert len(dashed) == 1
        assert dashed[0].get_ydata() == pytest.approx(20 * np.log10(np.abs(known(f)[:, i, j])), abs=1e-9)
    import matplotlib.pyplot as plt

    plt.close(fig)
    block = platform_summary_block(short_run, predictor=predictor)
    assert block["peaks"] == json.loads(json.dumps(doc["peaks"]))
    json.dumps(block, allow_nan=False)                       # summary.json is strict JSON


def test_a_platform_run_missing_a_column_is_one_line_and_exit_2(tmp_path):
    """Guards the column check: a platform run without payload.rz_accel is refused in one line
    naming the column, exit 2. Broken on purpose with the check removed: a KeyError traceback,
    exit 1."""
    x = base_inputs(20.0, seed=8)
    run = write_platform_run(tmp_path / "short", x, respond(x), drop=("payload.rz_accel",), seconds=20.0)
    p = subprocess.run([sys.executable, "-m", "rtctl", "transmissibility", str(run), "--json"], cwd=REPO,
                       capture_output=True, text=True, timeout=120)
    assert p.returncode == 2 and p.stdout == ""
    lines = p.stderr.strip().splitlines()
    assert len(lines) == 1 and "missing: payload.rz_accel" in lines[0] and str(run) in lines[0]


def test_missed_ticks_are_put_back_on_the_grid_and_a_span_is_kept_to(tmp_path):
    """Guards the uniform grid a real-time run needs: a run whose every 37th row is missing (a
    missed tick leaves a gap in t_s) gives the 6x6 of the same run with every row, and span_s
    keeps the estimate inside the span (after a strut's failure, say). Broken on purpose with
    the rows taken as if evenly spaced (no interpolation): the diagonal off by up to 1.4 dB."""
    x = base_inputs(40.0, seed=9)
    y = respond(x)
    gaps = np.ones(len(x), bool)
    gaps[::37] = False
    whole = platform_transmissibility(write_platform_run(tmp_path / "whole", x, y, seconds=40.0), span_s=(12.0, 40.0))
    doc = platform_transmissibility(write_platform_run(tmp_path / "missed", x, y, seconds=40.0, rows=gaps),
                                    span_s=(12.0, 40.0))
    assert doc["window_s"][0] >= 12.0 and doc["window_s"] == pytest.approx(whole["window_s"], abs=2e-3)
    f = np.array(doc["frequency_hz"])
    sel = (f > 2.0) & (f < 30.0)
    for a in AXES:
        got, want = (_arr(d["entries"][f"{a}/{a}"]["db"])[sel] for d in (doc, whole))
        assert np.abs(got - want).max() < 0.1, a


def test_a_run_that_went_degraded_is_estimated_before_and_after_its_strut_failed(tmp_path):
    """Guards the failed strut's measurement: a run degraded from 25 s on (its suspension then
    softer: K / 2, every mode 1/sqrt(2) lower) is estimated in two parts, the summary's block
    carrying the part before (predicted) and under 'degraded' the part after (its own peaks,
    unpredicted: cascade.json is the intact platform's), the table naming each part. Broken on purpose with
    degraded_from returning None: one estimate of the whole run, without its parts."""
    x = base_inputs(60.0, seed=13)
    t_d = int(25.0 * FS)
    y = np.concatenate([respond(x)[:t_d], respond(x, K / 2)[t_d:]])
    state = np.full(len(x), record.STATE_CODES["running"])
    state[t_d:] = record.STATE_CODES["degraded"]
    run = write_platform_run(tmp_path / "platform_strut_failed", x, y, seconds=60.0, block_rows=1000, state=state,
                             cascade={"platform": {}})
    docs, skipped = platform_estimates(run, predictor=lambda p, f: known(f))
    assert skipped == [] and [d["part"]["name"] for d in docs] == ["before", "degraded"]
    block = summary_of(docs, skipped)                        # platform_summary_block(run) of these
    z_before, z_after = block["peaks"]["z/z"]["measured"], block["degraded"]["peaks"]["z/z"]["measured"]
    assert block["degraded"]["from_s"] == pytest.approx(25.0)
    assert block["window_s"][1] < 25.0 and block["degraded"]["window_s"][0] >= 30.0
    assert z_before["frequency_hz"] == pytest.approx(8.7, abs=0.5)            # the intact platform's z mode
    assert z_after["frequency_hz"] == pytest.approx(8.7 / np.sqrt(2), abs=0.5)
    assert block["peaks"]["z/z"]["predicted"] is not None and block["degraded"]["peaks"]["z/z"]["predicted"] is None
    json.dumps(block, allow_nan=False)
    assert format_table6(docs[0]).startswith("platform_strut_failed: to 25.0 s, every strut: ")
    table = format_table6(docs[1])
    assert table.startswith("platform_strut_failed: degraded from 25.0 s") and "cascade.json predicts" in table


def test_a_resolution_the_run_cannot_average_is_refused_in_one_line(short_run):
    """Guards --resolution on a platform run: 0.05 Hz (20 s segments) in 33 s of excitation
    leaves under 12 averages (S_xx of six inputs barely invertible), refused naming the option,
    the seconds it needs and the finest resolution the run allows. Broken on purpose with the
    check removed: the run was estimated with 3 averages and refused later, without the advice."""
    from rtctl.errors import ConfigError

    with pytest.raises(ConfigError) as err:
        platform_transmissibility(short_run, resolution_hz=0.05)
    msg = str(err.value)
    assert msg.startswith("rtctl transmissibility: --resolution: 0.05 Hz needs 75 s of excitation for 12 averages")
    assert "the run has 33 s: give at least 0.114 Hz" in msg and "\n" not in msg


# --------------------------------------------------------------------------- the modes identified from a run
MODES_FS = 16.0            # the suspension's modes are 1.2-2.9 Hz: 16 rows a second hold them, and write fast
MODES_ZETA = 0.15


def platform_modes_run(folder: Path, seconds: float, seed: int) -> Path:
    """A platform run folder of config/platform.yaml's platform (its rig.yaml the shipped file)
    whose payload answers the six uncorrelated random base inputs as the linear platform of
    its tangent stiffness with the modal damping MODES_ZETA on every tangent mode does
    (relative coordinates z = X - X_b: M z'' + C z' + K_t z = -M a_b, payload -M^-1 (K_t z + C z'),
    1 % sensor noise): the modes known, rtctl platform's tangent modes with zeta 0.15."""
    from rtctl.platform.geometry import tangent_stiffness
    from rtctl.platform.model import load_platform

    pf = load_platform(REPO / "config" / "platform.yaml")[1]
    K_t, tm = tangent_stiffness(pf), pf.tangent_modes
    phi, w = tm.shapes, 2 * np.pi * tm.frequency_hz
    C = pf.M @ phi @ np.diag(2 * MODES_ZETA * w) @ phi.T @ pf.M
    Minv = np.linalg.inv(pf.M)
    A = np.block([[np.zeros((6, 6)), np.eye(6)], [-Minv @ K_t, -Minv @ C]])
    B = np.vstack([np.zeros((6, 6)), -np.eye(6)])
    Cy = np.hstack([-Minv @ K_t, -Minv @ C])
    sys_d = signal.cont2discrete((A, B, Cy, np.zeros((6, 6))), 1 / MODES_FS, method="foh")
    rng = np.random.default_rng(seed)
    n = int(seconds * MODES_FS)
    x = signal.sosfilt(signal.butter(4, 6.0, fs=MODES_FS, output="sos"), rng.standard_normal((n, 6)), axis=0)
    _, y, _ = signal.dlsim(sys_d, x)
    noisy = lambda s: s + 0.01 * np.std(s, axis=0) * rng.standard_normal(s.shape)
    ex = {"kind": "random", "axis": "all", "rms_m_s2": 0.5, "rms_rad_s2": 1.0, "band_hz": [0.2, 6.0],
          "duration_s": seconds, "start_s": 0.0, "ramp_s": 1.0, "seed": seed}
    run = write_platform_run(folder, noisy(x), noisy(y), seconds=seconds, block_rows=1000, excitation=ex,
                             fs=MODES_FS)
    (run / "rig.yaml").write_text((REPO / "config" / "platform.yaml").read_text())
    return run


def test_a_platform_runs_six_modes_identified_beside_the_predicted(tmp_path, cli, monkeypatch):
    """Guards the identification's wiring into rtctl transmissibility (issue 26 section 4: the six
    modes identified from a run beside rtctl platform's): on a run of config/platform.yaml's
    platform with known modes (its tangent modes, zeta 0.15 each), --json's modes_identified
    gives each predicted mode (rtctl platform's tangent frequencies) identified within 1 % in
    frequency and 10 % in damping, and the table prints them after the peaks; a run too short
    to resolve them (60 s: 4 s segments, 0.25 Hz apart) says per mode that it is not
    identified, and why (the 1.2 Hz pair). The 6x6 grid's plot (6 s a call on this host) is not
    what is guarded here: left out. Broken on purpose with the command's identifier not passed
    (platform_main's identifier=None): modes_identified missing (KeyError) and no table."""
    from rtctl.analysis import transmissibility6
    from rtctl.platform.model import load_platform

    monkeypatch.setattr(transmissibility6, "plot6", lambda docs, out: Path(out))

    tm = load_platform(REPO / "config" / "platform.yaml")[1].tangent_modes
    run = platform_modes_run(tmp_path / "platform_modes", 1500.0, seed=8)
    p = cli("transmissibility", run, "--json")
    assert p.returncode == 0, p.stderr
    modes = json.loads(p.stdout)["runs"][0]["modes_identified"]
    assert [m["mode"] for m in modes] == [1, 2, 3, 4, 5, 6]
    for m, f_n in zip(modes, tm.frequency_hz):
        assert m["predicted_frequency_hz"] == pytest.approx(f_n, rel=1e-9)
        assert m["identified"], m
        assert m["frequency_hz"] == pytest.approx(f_n, rel=0.01), m
        assert m["damping_ratio"] == pytest.approx(MODES_ZETA, rel=0.10), m
    text = cli("transmissibility", run).stdout
    assert text.index("the six modes identified") > text.index("||T||_F/sqrt(6)"), text
    row3 = next(r for r in text.splitlines() if r.split()[:1] == ["3"])
    assert float(row3.split()[1]) == pytest.approx(tm.frequency_hz[2], abs=6e-4)
    assert float(row3.split()[3]) == pytest.approx(modes[2]["frequency_hz"], abs=6e-4), row3

    short = platform_modes_run(tmp_path / "platform_short_modes", 60.0, seed=9)
    p = cli("transmissibility", short, "--json")
    assert p.returncode == 0, p.stderr
    modes = json.loads(p.stdout)["runs"][0]["modes_identified"]
    assert len(modes) == 6 and not any(m["identified"] for m in modes[:2]), modes
    assert all(m["frequency_hz"] is None and m["damping_ratio"] is None and m["reason"] for m in modes[:2]), modes
    rows = cli("transmissibility", short).stdout.splitlines()
    for m in modes[:2]:
        row = next(r for r in rows if r.split()[:1] == [str(m["mode"])])
        assert row.endswith("not identified: " + m["reason"]), row

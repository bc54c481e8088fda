"""The launch environment on the platform (issue 26: "platform_launch_sine: every stroke and
pressure inside its limits for the whole sweep; the payload's lateral acceleration over the
base's plotted"): the level by the linearised platform (rtctl.platform.launch) against a direct
predict_platform computation, and a launch-sine run's measurement (rtctl.analysis.transmissibility6's
sweep branch: tone tracking along the sweep, the strokes' and pressures' envelopes against the
limits) on a synthetic run written through the recorder's own writer, whose payload, strokes and
pressures are config/platform.yaml's predicted responses applied along the sweep."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
import yaml

from hal import excitation as hx
from rtctl.analysis.cascade import strut_response
from rtctl.cli import main
from rtctl.analysis.transmissibility6 import (format_sweep, platform_summary_block, sweep_frequency, sweep_of,
                                              sweep_transmissibility, sweep_windows)
from rtctl.platform.launch import launch_level, launch_params, sweep_check, sweep_response
from rtctl.platform.model import load_platform
from rtctl.platform.predict import dynamic_stiffness, predict_platform
from test_transmissibility6 import write_platform_run

REPO = Path(__file__).resolve().parents[1]
CONFIG = REPO / "config" / "platform.yaml"
FS = 500.0
A = 0.5 * hx.G0
#: The lateral launch sine as resolved.json has it, at 4 octaves a minute (64.8 s: the test's
#: rows; the sweep's windows follow its rate)
LATERAL = {"kind": "launch_sine", "axis": "lateral", "direction": None, "amplitude_m_s2": A, "f0_hz": 5.0,
           "f1_hz": 100.0, "octaves_per_min": 4.0, "ramp_s": 1.0, "start_s": 1.0}


@pytest.fixture(scope="module")
def platform():
    """config/platform.yaml, its platform, and its passive cascade parameters (cascade.json's)."""
    cfg, pf = load_platform(CONFIG)
    return cfg, pf, launch_params(cfg, pf, "passive")


def _fade(u: np.ndarray, D: float, ramp: float) -> np.ndarray:
    """hal.excitation's raised-cosine fade in and out over ``ramp`` of a motion ``D`` long."""
    k = np.clip(np.minimum(u, D - u), 0.0, None)
    return np.where(k < ramp, 0.5 - 0.5 * np.cos(np.pi * np.minimum(k, ramp) / ramp), 1.0) * ((u >= 0) & (u <= D))


def synthetic_sweep(folder: Path, platform, ex: dict, *, over: tuple[str, float, float] | None = None,
                    noise: float = 1e-4) -> dict:
    """A launch-sine run of config/platform.yaml's platform written by the recorder's writer: the
    base's x acceleration A fade(t) sin(theta(t)) (theta the sweep's phase, its other axes noise of
    ``noise`` m/s^2), the payload's six axes, each strut's stroke and each chamber's pressure the
    predicted steady response at the sweep's instantaneous frequency (amplitude and phase
    interpolated from :func:`sweep_response`); ``over``: (strut, at_s, stroke_m) sets that strut's
    stroke there for 20 ms. Returns the arrays written."""
    cfg, pf, params = platform
    sw = sweep_of(ex)
    D = sw["duration_s"]
    t = np.arange(int((sw["start_s"] + D + 1.0) * FS)) / FS
    u = t - sw["start_s"]
    f = sweep_frequency(sw, t)
    r = np.log(sw["f1_hz"] / sw["f0_hz"])
    theta = 2 * np.pi * sw["f0_hz"] * D * (np.exp(r * np.clip(u, 0, D) / D) - 1.0) / r
    env = A * _fade(u, D, sw["ramp_s"])
    grid = np.geomspace(4.0, 110.0, 1500)
    resp = sweep_response(params, grid, sw["direction"])

    def along(H):                     # a response per unit base acceleration, played along the sweep
        lf = np.log(np.clip(f, grid[0], grid[-1]))
        h = np.interp(lf, np.log(grid), H.real) + 1j * np.interp(lf, np.log(grid), H.imag)
        return env * np.abs(h) * np.sin(theta + np.angle(h))

    rng = np.random.default_rng(5)
    base = rng.normal(scale=noise, size=(len(t), 6))
    base[:, 0] = env * np.sin(theta)
    payload = np.column_stack([along(resp.T[:, i]) for i in range(6)]) + rng.normal(scale=noise, size=(len(t), 6))
    strokes = {f"{s}.stroke": along(resp.stroke_m[:, i]) for i, s in enumerate(pf.names)}
    if over:
        name, at, value = over
        strokes[f"{name}.stroke"][(t >= at) & (t < at + 0.02)] = value
    work = np.asarray(pf.work_points_pa, float).reshape(-1)
    pressures = {f"{c}.pressure_pa": work[j] + along(resp.pressure_pa[:, j]) for j, c in enumerate(resp.chambers)}
    write_platform_run(folder, base, payload, seconds=t[-1], block_rows=1000, fs=FS,
                       chambers=tuple(resp.chambers), columns={**strokes, **pressures}, excitation=ex,
                       rig=json.loads(json.dumps(cfg.model_dump(), default=list)), cascade=params)
    return {"t": t, "strokes": strokes, "pressures": pressures, "grid": grid, "resp": resp, "sw": sw}


@pytest.fixture(scope="module")
def lateral_run(tmp_path_factory, platform):
    folder = tmp_path_factory.mktemp("launch") / "platform_launch_sine"
    return folder, synthetic_sweep(folder, platform, LATERAL)


def _known(written, f, i):
    lf = np.log(f)
    H = written["resp"].T[:, i]
    return np.interp(lf, np.log(written["grid"]), H.real) + 1j * np.interp(lf, np.log(written["grid"]), H.imag)


def test_the_sweeps_column_is_the_known_response_along_the_sweep(lateral_run):
    """Guards the tone tracking (the sweep's frequency from resolved.json, demodulation in windows
    of whole cycles): the payload's x over the base's x and its rocking ry over x equal the known
    response the run was written with within 0.5 dB and 3 degrees at every window from 5.5 to 90 Hz
    (away from the sweep's ends), and the prediction of its cascade.json is the same curve."""
    folder, written = lateral_run
    doc = sweep_transmissibility(folder, predictor=predict_platform)
    assert doc["input"] == "x" and doc["method"] == "tone tracking"
    f = np.array(doc["frequency_hz"])
    inner = (f > 5.5) & (f < 90.0)
    assert inner.sum() > 100
    for key, i in (("x/x", 0), ("ry/x", 4)):
        want = _known(written, f[inner], i)
        db = np.array(doc["entries"][key]["db"])[inner]
        ph = np.array(doc["entries"][key]["phase_deg"])[inner]
        assert np.max(np.abs(db - 20 * np.log10(np.abs(want)))) < 0.5, key
        assert np.max(np.abs((ph - np.degrees(np.angle(want)) + 180) % 360 - 180)) < 3.0, key
        pred = np.array(doc["predicted"]["entries"][key]["db"])[inner]
        assert np.max(np.abs(pred - 20 * np.log10(np.abs(want)))) < 0.05, key
    print("x/x worst dB:", np.max(np.abs(np.array(doc["entries"]["x/x"]["db"])[inner]
                                           - 20 * np.log10(np.abs(_known(written, f[inner], 0))))))


def test_the_envelopes_are_the_written_strokes_and_pressures_maxima(lateral_run):
    """Guards the envelopes: each strut's largest |stroke| over the run and each chamber's highest
    and lowest pressure are the written columns' own (to 1e-12), each window's envelope is the
    largest |stroke| of the rows inside it, every one inside the limits (config/platform.yaml's
    20 mm end stops, 81.7-670.1 kPa abs), and summary.json's block says so."""
    folder, written = lateral_run
    doc = sweep_transmissibility(folder, predictor=predict_platform)
    t = written["t"]
    for s in doc["strokes"]:
        col = np.abs(written["strokes"][f"{s['strut']}.stroke"])
        assert s["largest_m"] == pytest.approx(col.max(), rel=1e-12)
        assert s["t_s"] == pytest.approx(t[np.argmax(col)])
        assert s["limit_m"] == pytest.approx(0.020) and s["inside"] is True
    for p in doc["pressures"]:
        col = written["pressures"][f"{p['chamber']}.pressure_pa"]
        assert (p["max_pa"], p["min_pa"]) == (pytest.approx(col.max(), rel=1e-12), pytest.approx(col.min(), rel=1e-12))
        assert p["inside"] is True
    win = sweep_windows(written["sw"])
    env = doc["envelope"]["strokes_m"]
    for k in (0, len(win) // 3, len(win) - 1):
        m = (t >= win[k, 1]) & (t < win[k, 2])
        for s in ("s1", "s6"):
            assert env[s][k] == pytest.approx(np.abs(written["strokes"][f"{s}.stroke"][m]).max(), rel=1e-12)
    assert doc["within_limits"] is True and doc["over_limits"] == []
    block = platform_summary_block(folder, predict_platform)
    assert block["within_limits"] is True and block["strokes_m"]["s2"] == pytest.approx(doc["strokes"][1]["largest_m"])


def test_a_stroke_over_its_limit_is_reported(tmp_path, platform):
    """Guards the limit check: a strut's stroke at 21 mm for 20 ms (over its 20 mm end stops) at
    8 s of a short lateral sweep is reported by name, with its time and the sweep's frequency
    there, in the JSON (within_limits false) and in rtctl transmissibility's table."""
    ex = {**LATERAL, "f1_hz": 20.0, "octaves_per_min": 8.0}
    folder = tmp_path / "over"
    synthetic_sweep(folder, platform, ex, over=("s3", 8.0, 0.021))
    doc = sweep_transmissibility(folder)
    bad = [s for s in doc["strokes"] if s["inside"] is False]
    assert [s["strut"] for s in bad] == ["s3"] and bad[0]["largest_m"] == pytest.approx(0.021)
    assert doc["within_limits"] is False and len(doc["over_limits"]) == 1 and "s3" in doc["over_limits"][0]
    f_at = float(sweep_frequency(sweep_of(ex), 8.0))
    assert bad[0]["frequency_hz"] == pytest.approx(f_at, rel=1e-3)
    line = next(x for x in format_sweep(doc).splitlines() if x.startswith("OVER A LIMIT"))
    assert "s3: stroke 21.00 mm at 8.00 s" in line and f"({f_at:.1f} Hz)" in line and "20 mm" in line


def test_rtctl_transmissibility_prints_plots_and_dumps_a_sweep(lateral_run, tmp_path, capsys):
    """Guards the command: rtctl transmissibility RUN on a launch-sine run prints the tone-tracked
    table (frequency, x/x dB measured and predicted, ry/x, the largest stroke and pressure so far)
    and the limits' verdict; --json gives the document; --out writes the plot."""
    folder, _ = lateral_run
    png = tmp_path / "sweep.png"
    assert main(["transmissibility", str(folder), "--out", str(png)]) == 0
    text = capsys.readouterr().out
    lines = text.splitlines()
    head = next(i for i, x in enumerate(lines) if x.lstrip().startswith("f [Hz]"))
    assert "x/x dB" in lines[head] and "ry/x dB" in lines[head] and "stroke so far" in lines[head]
    first = lines[head + 1].split()
    assert 6.0 < float(first[0]) < 7.5 and first[1].startswith("-") and first[2] != "-"
    assert "every stroke and pressure inside its limits" in text
    assert png.stat().st_size > 20_000
    assert main(["transmissibility", str(folder), "--json", "--out", str(tmp_path / "b.png")]) == 0
    doc = json.loads(capsys.readouterr().out)["runs"][0]
    assert doc["kind"] == "launch_sine" and doc["predicted"] is not None and len(doc["strokes"]) == 8
    assert len(doc["pressures"]) == 16 and doc["pressure_limits_pa"] == pytest.approx([81711.7, 670110.7])


def test_the_level_is_a_direct_predict_platform_computation(platform):
    """Guards rtctl.platform.launch.launch_level on config/platform.yaml: every strut's largest
    stroke over the 5-100 Hz lateral and axial sweeps at 0.5 g is |J (T - I) g| A / w^2 of
    predict_platform's T (passive and modal zeta 0.3), to 1e-9; each chamber's pressure, summed
    side A P - c jw S over a strut, is that strut's strut_response force A S + G F under the outer
    loop's demand F of the platform's equations (dynamic_stiffness), to 1e-9: the pressures are
    the platform's; 0.5 g fits (the passive axial sweep's largest stroke 3.34 mm of 20 at 5 Hz),
    and the level the limits allow is 20 mm over the largest stroke, times 0.5 g."""
    cfg, pf, _ = platform
    doc = launch_level(cfg, pf, points=120)
    f = np.geomspace(5.0, 100.0, 120)
    w = 2 * np.pi * f
    for case in doc["cases"]:
        params = launch_params(cfg, pf, case["loop"])
        g = hx.launch_direction(case["axis"])
        T = predict_platform(params, f)
        S = np.abs((T @ g - g) @ pf.J.T) * (A / w ** 2)[:, None]
        got = [s["stroke_m"] for s in case["struts"]]
        assert np.allclose(got, S.max(axis=0), rtol=1e-9), case["loop"]
        assert case["allowed_m_s2"] <= A * 0.020 / S.max() * (1 + 1e-9)
        # the chambers' pressures against the strut's force under the loop's demand
        r = sweep_response(params, f, g)
        X, xb = T @ g * (-1 / w ** 2)[:, None], -g[None, :] / (w ** 2)[:, None]
        _, _, Dx, Ds = dynamic_stiffness(params, f, demand=True)
        F = np.einsum("fnj,fj->fn", Dx, X) + np.einsum("fnj,fj->fn", Ds, X - xb)
        for i, strut in enumerate(params["struts"]):
            ch = [r.chambers.index(c) for c in strut["chambers"]]
            side_a = np.array([strut["chambers"][c]["side"] * strut["chambers"][c]["area_m2"] for c in strut["chambers"]])
            chambers = r.pressure_pa[:, ch] @ side_a - strut["strut"]["damping_n_s_per_m"] * 1j * w * r.stroke_m[:, i]
            resp = strut_response(strut, f)
            whole = resp.stroke * r.stroke_m[:, i] + resp.demand * F[:, i]
            assert np.max(np.abs(chambers - whole) / np.abs(whole)) < 1e-9
            assert case["loop"] == "passive" or np.max(np.abs(F[:, i])) > 0      # the modal loop pushes
        assert np.max(np.abs(r.stroke_m - (X - xb) @ pf.J.T)) < 1e-9 * np.max(np.abs(r.stroke_m))
    axial = next(c for c in doc["cases"] if (c["loop"], c["axis"]) == ("passive", "axial"))
    assert axial["largest_stroke"]["stroke_m"] == pytest.approx(3.34e-3, abs=0.01e-3)
    assert axial["largest_stroke"]["frequency_hz"] == pytest.approx(5.0)
    assert doc["fits"] is True and doc["level_m_s2"] == pytest.approx(A)


def test_a_level_that_does_not_fit_is_lowered_to_one_that_does(platform, tmp_path):
    """Guards the level: with end stops at 2.5 mm (under the 3.34 mm that 0.5 g takes), launch_level
    says 0.5 g does not fit and gives the level that keeps 3 dB below the first limit reached (the
    axial stroke of a strut): 0.5 g x 2.5 / 3.34 / sqrt(2); at that level, the largest
    stroke is 2.5 mm / sqrt(2) (3 dB)."""
    doc = yaml.safe_load(CONFIG.read_text())
    for s in doc["platform"]["struts"].values():
        s["stroke_limit_mm"] = 2.5
    path = tmp_path / "stops.yaml"
    path.write_text(yaml.safe_dump(doc))
    cfg, pf = load_platform(path)
    got = launch_level(cfg, pf, points=120)
    assert got["fits"] is False
    worst = min(got["cases"], key=lambda c: c["allowed_m_s2"])
    assert "stroke" in worst["limited_by"] and worst["axis"] == "axial"
    s = worst["largest_stroke"]["stroke_m"]
    assert got["level_m_s2"] == pytest.approx(A * 2.5e-3 / s / math.sqrt(10 ** 0.3), rel=1e-9)
    again = launch_level(cfg, pf, amplitude_m_s2=got["level_m_s2"], points=120)
    assert again["fits"] is True
    assert max(c["largest_stroke"]["stroke_m"] for c in again["cases"]) == pytest.approx(2.5e-3 / 10 ** 0.15, rel=1e-9)


def test_the_sweep_is_steady_against_the_platforms_modes(platform):
    """Guards the steady-state assumption of the level (rtctl.platform.launch.sweep_check): the
    linear platform's exact response to the whole lateral sweep as hal.excitation plays it (2
    octaves a minute, its 1 s fade-in starting the modes), by FFT, never exceeds the steady-state
    envelope: the largest stroke in time is 0.93-1.0 of it (0.95: the fade-in ends at 5.1 Hz,
    where the steady stroke is already 5 % less than at 5 Hz)."""
    _, _, params = platform
    got = sweep_check(params, hx.launch_direction("lateral"), points=2500)
    assert np.all(np.array(got["ratio"]) > 0.93) and np.all(np.array(got["ratio"]) < 1.0)


def test_a_resolution_on_a_sweep_is_one_line(lateral_run, capsys):
    """Guards the command's input: --resolution (the random 6x6's Welch bins) on a sine sweep is
    refused in one line naming the option and why, exit 2, no plot written."""
    folder, _ = lateral_run
    assert main(["transmissibility", str(folder), "--resolution", "0.1", "--out", str(folder / "r.png")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--resolution" in err[0] and "sine sweep" in err[0]
    assert not (folder / "r.png").exists()

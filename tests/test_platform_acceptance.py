"""Issue 26's acceptance on the platform sim: the shipped experiments run through ``rtctl run``
and measured as a rig engineer would (``rtctl transmissibility RUN``: the 6x6 H1, its multiple
coherence, ||T||_F / sqrt 6, the predicted 6x6 of the run's cascade.json beside it).

Slow (each 300 s platform run is minutes on the fast sim): every experiment is run once, in a
module fixture, and every assertion is made on it. The numbers the docstrings quote are of

    rtctl run --config config/platform.yaml --fast --experiment config/experiments/platform_{passive,decentralized,modal}.yaml
    rtctl transmissibility RUN_passive RUN_decentralized RUN_modal

(seed 1, the shipped files; 32 averages of 32.8 s, 0.0305 Hz), peaks in dB, measured where the
output's multiple coherence is at least 0.9 / predicted:

    entry      passive          decentralized    modal
    x/x        +20.17 / +19.20  +2.93 / +2.78    +1.45 / +1.24
    y/y        +19.74 / +19.20  +2.79 / +2.78    +1.29 / +1.24
    z/z        +17.57 / +17.86  +2.05 / +1.96    +1.23 / +1.17
    rx/rx      +12.53 / +12.29  +1.64 / +1.49    +1.49 / +1.40
    ry/ry      +12.44 / +12.29  +1.67 / +1.49    +1.46 / +1.40
    rz/rz      +12.98 / +12.75  +0.20 / +0.21    +0.59 / +0.57
    x -> ry    +17.96 / +17.13  -4.32 / -4.89    -4.10 / -4.68   (dB rad/m)
    y -> rx    +17.52 / +17.13  -4.49 / -4.89    -3.97 / -4.68   (dB rad/m)
    ||T||_F    +17.53 / +17.12  +2.09 / +2.04    +1.37 / +1.35   (/ sqrt 6)

The acceptance's 60 s real-time platform run (platform_modal paced at 1 kHz, MPC steps + skipped
periods = due) is tests/test_platform_run.py's slow accounting test.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import yaml

from rtctl.analysis.transmissibility6 import AXES, COHERENCE_MIN, DIAGONAL, platform_transmissibility
from rtctl.cli import main
from rtctl.platform import load_platform
from rtctl.platform.predict import predict_platform

ROOT = Path(__file__).resolve().parents[1]
PLATFORM = ROOT / "config" / "platform.yaml"
EXPERIMENTS = ROOT / "config" / "experiments"
#: the acceptance's bounds (issue 26, 'Acceptance')
ACTIVE_GAIN_DB = 12.0           # the peak of ||T||_F / sqrt 6, passive over modal
PREDICTED_DB = 1.0              # each diagonal peak and ||T||_F's, measured against predicted
HIGH_ABOVE_DB = 1.0             # above 3 x the highest mode: active over passive at most
FAULTED_DB = 1.0                # ||T||_F's peak with a geophone dropped, against the clean run
FAULT_AT_S = 20.0               # the geophone's fault, s into the run (the excitation runs from 1 s)
FAULT_RUN_S = 60.0              # the faulted runs' length: the modal peak is broad (zeta 0.5)
FOUND_WITHIN_S = 0.5            # the residual finds it within


def _run(out: Path, experiment: Path, *args: str) -> tuple[int, dict, list[dict]]:
    """``rtctl run --config config/platform.yaml --fast --experiment E --out OUT`` in this
    process, the stop's plot left out (no test reads it): exit status, summary.json, events."""
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr("rtctl.analysis.report.plot_runs", lambda *a, **k: None)
        status = main(["run", "--config", str(PLATFORM), "--fast", "--experiment", str(experiment), "--out", str(out),
                       *args])
    events = [json.loads(line) for line in (out / "events.jsonl").read_text().splitlines()]
    return status, json.loads((out / "summary.json").read_text()), events


class Runs:
    """The module's runs, each made on first use: ``get(name)`` -> (status, summary, events,
    the 6x6 document of ``rtctl transmissibility RUN --json`` with its prediction, or None for
    the faulted runs, whose summary.json's peaks (the same estimate, made at the stop) are read)."""

    def __init__(self, base: Path) -> None:
        self.base, self.done = base, {}

    def get(self, name: str) -> tuple[int, dict, list[dict], dict]:
        if name not in self.done:
            out = self.base / name
            status, summary, events = _run(out, *self._how(name))
            doc = None if "_" in name else platform_transmissibility(out, predictor=predict_platform)
            self.done[name] = (status, summary, events, doc)
        return self.done[name]

    def _how(self, name: str) -> tuple:
        if name in ("passive", "decentralized", "modal"):
            return (EXPERIMENTS / f"platform_{name}.yaml",)
        kind, strut = name.split("_")           # "offset_s3", "stuck_s6": platform_modal with the fault
        exp = yaml.safe_load((EXPERIMENTS / "platform_modal.yaml").read_text())
        fault = {"kind": "sensor_spike" if kind == "offset" else "sensor_stuck", "at_s": FAULT_AT_S,
                 "sensor": "payload_velocity", "strut": strut}
        if kind == "offset":
            fault.update(offset=0.01, duration_s=1000.0)
        exp.update(name=f"platform_modal_{name}", rig=str(PLATFORM), faults=[fault])
        path = self.base / f"{name}.yaml"
        path.write_text(yaml.safe_dump(exp))
        return path, "--duration", str(FAULT_RUN_S)


@pytest.fixture(scope="module")
def runs(tmp_path_factory) -> Runs:
    return Runs(tmp_path_factory.mktemp("acceptance"))


def _curve(doc: dict, key: str, predicted: bool = False) -> np.ndarray:
    src = doc["predicted"] if predicted else doc
    vals = src["frobenius_db"] if key == "frobenius" else src["entries"][key]["db"]
    return np.array([np.nan if v is None else v for v in vals], float)


def _coherent(doc: dict, key: str) -> np.ndarray:
    """Where the output (every output, for ||T||_F) has multiple coherence >= 0.9."""
    coh = np.array([[np.nan if v is None else v for v in doc["coherence"][a]] for a in AXES], float)
    ok = np.nan_to_num(coh) >= COHERENCE_MIN
    return ok.all(axis=0) if key == "frobenius" else ok[AXES.index(key.split("/")[0])]


def _against_prediction(doc: dict) -> dict:
    """Each diagonal entry's and ||T||_F's peak, measured (where coherent) and predicted, dB,
    and whether the measured peak's frequency and the predicted peak's are coherent."""
    f = np.asarray(doc["frequency_hz"], float)
    out = {}
    for key in DIAGONAL + ("frobenius",):
        pk = doc["peaks"][key]
        ok = _coherent(doc, key)
        fp = pk["predicted"]["frequency_hz"]
        at = int(np.argmin(np.abs(f - fp)))
        out[key] = {"measured": pk["measured"]["magnitude_db"], "predicted": pk["predicted"]["magnitude_db"],
                    "coherent_at_peak": bool(ok[int(np.argmin(np.abs(f - pk["measured"]["frequency_hz"])))]),
                    "coherent_at_predicted_peak": bool(ok[at])}
    return out


def _assert_as_predicted(doc: dict) -> None:
    table = _against_prediction(doc)
    bad = {k: v for k, v in table.items()
           if not (v["coherent_at_peak"] and v["coherent_at_predicted_peak"]
                   and abs(v["measured"] - v["predicted"]) <= PREDICTED_DB)}
    assert not bad, (bad, table)


def _highest_mode_hz() -> float:
    _, pf = load_platform(PLATFORM)
    return float(np.max(pf.tangent_modes.frequency_hz))


# --------------------------------------------------------------------------- (a) passive and modal
@pytest.mark.slow
def test_the_modal_loop_lowers_the_frobenius_peak_by_12_db(runs):
    """platform_passive and platform_modal (the six-axis random base, the fast sim): both
    complete; the peak of ||T||_F / sqrt 6 is at least 12 dB lower with the modal skyhook than
    passive (measured +17.53 dB at 1.13 Hz passive, +1.37 dB at 0.79 Hz modal: 16.2 dB;
    predicted 15.8 dB)."""
    sp, passive, _, dp = runs.get("passive")
    sm, modal, _, dm = runs.get("modal")
    assert sp == 0 and passive["end_reason"] == "completed", passive["faults"]
    assert sm == 0 and modal["end_reason"] == "completed", modal["faults"]
    drop = dp["peaks"]["frobenius"]["measured"]["magnitude_db"] - dm["peaks"]["frobenius"]["measured"]["magnitude_db"]
    assert drop >= ACTIVE_GAIN_DB, (drop, dp["peaks"]["frobenius"], dm["peaks"]["frobenius"])


@pytest.mark.slow
@pytest.mark.parametrize("name", ["passive", "modal"])
def test_each_diagonal_peak_and_the_frobenius_peak_are_as_predicted(runs, name):
    """Each diagonal entry's peak and ||T||_F / sqrt 6's, measured where the output's multiple
    coherence is at least 0.9, within 1 dB of the linearised platform's prediction (the run's
    cascade.json through rtctl.platform.predict.predict_platform), both peaks' frequencies
    coherent. Measured - predicted: passive x/x +0.97 dB (the tightest: 19.26 against 19.21 dB
    with --resolution 0.04, so the estimate's random error at the default 0.0305 Hz, not the
    model), y/y +0.54, z/z -0.29, rx/rx +0.24, ry/ry +0.15, rz/rz +0.23, ||T||_F +0.41; modal
    +0.21, +0.05, +0.06, +0.09, +0.06, +0.03, ||T||_F +0.02 dB."""
    _assert_as_predicted(runs.get(name)[3])


def _third_octaves(f: np.ndarray, db: np.ndarray, lo: float, hi: float) -> list[tuple[float, float, float]]:
    """(from, to, dB): the power mean of 10^(db/10) over each third of an octave from ``lo``
    up to ``hi`` (the last band ends at ``hi``)."""
    edges = list(lo * 2.0 ** (np.arange(0, 30) / 3.0))
    edges = [e for e in edges if e < hi] + [hi]
    out = []
    for a, b in zip(edges[:-1], edges[1:]):
        s = (f >= a) & (f < b)
        out.append((a, b, float(10.0 * np.log10(np.mean(10.0 ** (db[s] / 10.0))))))
    return out


@pytest.mark.slow
def test_above_three_times_the_highest_mode_active_is_no_worse_than_passive(runs):
    """Above three times the highest suspension mode (rtctl platform's tangent modes: 8.5 Hz)
    up to the excitation's 20 Hz, ||T||_F / sqrt 6 of the modal run is no more than 1 dB above
    the passive run's in each third of an octave (|T|_F^2 averaged over the band's bins: a
    single bin's random error, ~0.5 dB at the coherence 0.75 there, is the estimate's, not the
    platform's). Measured 0.60-0.88 dB, predicted 0.71-0.81 dB: the force feed-forward of the
    skyhook's demand (without it the prediction is within 0.05 dB of passive there)."""
    dp, dm = runs.get("passive")[3], runs.get("modal")[3]
    lo, hi = 3.0 * _highest_mode_hz(), dp["band_hz"][1]
    assert 8.0 < lo < hi and dm["band_hz"][1] == hi
    active, passive = (_third_octaves(np.asarray(d["frequency_hz"], float), _curve(d, "frobenius"), lo, hi)
                       for d in (dm, dp))
    over = [(a, b, x - y) for (a, b, x), (_, _, y) in zip(active, passive)]
    assert len(over) >= 3 and all(np.isfinite(d) and d <= HIGH_ABOVE_DB for _, _, d in over), over


# --------------------------------------------------------------------------- (b) decentralized
@pytest.mark.slow
def test_the_decentralized_loop_is_as_predicted(runs):
    """platform_decentralized (Preumont's skyhook on each strut's own geophone) completes, and
    each diagonal peak and ||T||_F's are within 1 dB of the prediction where coherent (measured
    - predicted: +0.15, +0.00, +0.09, +0.15, +0.18, -0.00 dB, ||T||_F +0.05 dB at 0.92 Hz)."""
    status, summary, _, doc = runs.get("decentralized")
    assert status == 0 and summary["end_reason"] == "completed", summary["faults"]
    _assert_as_predicted(doc)


# --------------------------------------------------------------------------- (c) a geophone fails
@pytest.mark.slow
@pytest.mark.parametrize("name", ["offset_s3", "stuck_s6"])
def test_a_failed_geophone_is_dropped_and_the_modal_loop_goes_on(runs, name):
    """platform_modal with one strut's geophone offset by 0.01 m/s (s3) or stuck (s6) from 20 s:
    the residual drops that geophone, and only it, within 0.5 s (a ``sensor_dropped`` event
    naming the strut, and summary.json's outer loop), the run completes with the loop active,
    and ||T||_F / sqrt 6's peak is within 1 dB of the clean modal run's. Measured (60 s runs):
    s3 dropped at 20.101 s, s6 at 20.215 s; the peak +1.33 and +1.35 dB against +1.37 dB."""
    strut = name.split("_")[1]
    status, summary, events, _ = runs.get(name)
    assert status == 0 and summary["end_reason"] == "completed", summary["faults"]
    drops = [e for e in events if e["event"] == "sensor_dropped"]
    assert [e["strut"] for e in drops] == [strut], drops
    assert FAULT_AT_S < drops[0]["t_s"] <= FAULT_AT_S + FOUND_WITHIN_S, drops
    outer = summary["isolation"]["outer_loop"]
    assert outer["state"] == "active" and [d["strut"] for d in outer["sensors_dropped"]] == [strut], outer
    clean = runs.get("modal")[3]["peaks"]["frobenius"]["measured"]["magnitude_db"]
    got = summary["transmissibility6"]["peaks"]["frobenius"]["measured"]["magnitude_db"]
    assert abs(got - clean) <= FAULTED_DB, (got, clean)


def test_the_residual_names_the_offset_geophone_while_the_payload_moves():
    """The residual test's choice within a group of struts it cannot tell apart (the
    octo-strut's parallel residual columns): eight geophones reading a rigid payload's motion
    at its suspension modes (4-5 mm/s, as the six-axis random base gives; 2e-5 m/s noise), one
    offset by +/- 0.01 m/s at 2 s (s1 or s6), at four phases of the motion: the test drops
    the offset one every time, within 0.5 s. (A step of 50 ms means before and after took
    the payload's own motion over the window for one, and named s7 in 2 of these 16:
    in the platform_modal run with s3 offset at 20 s it dropped s1.)"""
    from rtctl.control.platform_loops import ResidualTest

    _, pf = load_platform(PLATFORM)
    dt, rng = 1e-3, np.random.default_rng(3)
    amp = np.array([0.005, 0.005, 0.004, 0.004, 0.004, 0.004])        # m/s, rad/s: each mode's axis
    f = np.array([1.13, 1.13, 1.40, 1.95, 1.95, 2.70])                  # Hz: the passive platform's peaks
    wrong = []
    for strut in (0, 5):
        for offset in (0.01, -0.01):
            for phase in np.linspace(0.0, 2.0 * np.pi, 4, endpoint=False):
                ph = phase + 1.1 * np.arange(6)
                test = ResidualTest(pf.J, threshold_m_s=5e-4, time_s=0.1, lowpass_hz=5.0, dt=dt)
                test.reset(pf.J @ (amp * np.sin(ph)))
                got, at = -1, None
                for k in range(2600):
                    t = k * dt
                    v = pf.J @ (amp * np.sin(2.0 * np.pi * f * t + ph)) + rng.normal(0.0, 2e-5, 8)
                    if t >= 2.0:
                        v[strut] += offset
                    got = test.step(v, dt)
                    if got >= 0:
                        at = t
                        break
                if got != strut or not (2.0 <= at <= 2.0 + FOUND_WITHIN_S):
                    wrong.append((strut, offset, round(float(phase), 2), got, at))
    assert not wrong, wrong


@pytest.mark.slow
def test_a_failed_strut_leaves_the_run_degraded_and_well_below_passive(runs, tmp_path):
    """Guards the acceptance's 'platform_strut_failed': the shipped run (modal, s3_lower's valve
    stuck at 150 s) completes (exit 0) degraded with the strut named (summary.json's
    platform.held_struts, the strut_held event), and from the hold on the peak of ||T||_F / sqrt 6
    (summary.json's transmissibility6, its degraded part) stays at least 6 dB under the passive
    run's. Measured: the hold 0.35 s after the fault (s3 at its stop), +10.51 dB at 19.1 Hz after
    against 17.53 passive."""
    status, summary, events, _ = runs.get("passive")
    passive = summary["transmissibility6"]["peaks"]["frobenius"]["measured"]["magnitude_db"]
    out = tmp_path / "strut_failed"
    status, summary, events = _run(out, EXPERIMENTS / "platform_strut_failed.yaml")
    assert status == 0 and summary["end_reason"] == "completed", summary["transitions"]
    assert "degraded" in [t["to"] for t in summary["transitions"]]
    held = summary["platform"]["held_struts"]
    assert [h["strut"] for h in held] == ["s3"] and held[0]["t_s"] > 150.0
    assert any(e.get("event") == "strut_held" and "s3" in json.dumps(e) for e in events)
    after = summary["transmissibility6"]["degraded"]
    assert after["from_s"] == pytest.approx(held[0]["t_s"], abs=0.01)
    peak = after["peaks"]["frobenius"]["measured"]["magnitude_db"]
    assert peak <= passive - 6.0, (peak, passive)


@pytest.mark.slow
def test_the_launch_sine_keeps_every_stroke_and_pressure_inside_its_limits(tmp_path):
    """Guards the acceptance's 'platform_launch_sine': the shipped run (modal, the lateral sweep
    5-100 Hz at 0.5 g, 2 octaves a minute) completes, every strut's stroke and every chamber's
    pressure stays inside its limits for the whole sweep (rtctl transmissibility's sweep
    envelopes: largest stroke 3.10 of 20 mm, chambers 523.9-541.5 kPa abs), and the payload's
    lateral acceleration over the base's follows the prediction within 1 dB from 5.5 to 90 Hz
    (measured within 0.4)."""
    from rtctl.analysis.transmissibility6 import sweep_transmissibility

    out = tmp_path / "launch"
    status, summary, _ = _run(out, EXPERIMENTS / "platform_launch_sine.yaml")
    assert status == 0 and summary["end_reason"] == "completed", summary["transitions"]
    doc = sweep_transmissibility(out, predictor=predict_platform)
    assert doc["within_limits"] and doc["over_limits"] == []
    assert len(doc["strokes"]) == 8 and all(s["inside"] and s["largest_m"] < s["limit_m"] for s in doc["strokes"])
    assert max(s["largest_m"] for s in doc["strokes"]) > 1e-3          # the sweep moved the struts
    assert len(doc["pressures"]) == 16 and all(p["inside"] for p in doc["pressures"])
    f = np.asarray(doc["frequency_hz"], float)
    band = (f >= 5.5) & (f <= 90.0)
    measured = np.asarray(doc["entries"]["x/x"]["db"], float)[band]
    predicted = np.asarray(doc["predicted"]["entries"]["x/x"]["db"], float)[band]
    assert band.sum() > 100 and np.nanmax(np.abs(measured - predicted)) < 1.0

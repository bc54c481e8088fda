"""The platform's 6x6 kept up while a run goes (issue 26 section 4: "summary.json carries the
peaks. The panel shows the diagonal building up"): rtctl.analysis.live.Platform6Feed in the
recorder's writer against the read-back it replaces at the stop
(rtctl.analysis.transmissibility6.platform_summary_block on data.tdms), the panel's live
diagonal (rtctl.panel.tf6) building up to the file's, and the status's per-strut fields.

Where they are equal and why: Platform6Feed's docstring (the same grid, segments and bins; the
sums added in another order: 1e-12). The synthetic runs are tests/test_transmissibility6.py's
known coupled platform, written by the recorder's own writer; one short fast-sim run of
config/platform.yaml goes end to end (its status read while it runs)."""

import json
import math
import pickle
import shutil
import threading
import time
from pathlib import Path

import numpy as np
import pytest
import yaml

from conftest import json_close, socket_of
from rtctl.analysis.live import LiveRun, platform6_documents
from rtctl.analysis.transmissibility6 import AXES, platform_estimates, platform_summary_block, summary_of
from rtctl.runtime import record
from rtctl.runtime.runfolder import RunFolder
from test_transmissibility6 import FS, K, base_inputs, known, respond, write_platform_run

ROOT = Path(__file__).resolve().parents[1]
PLATFORM = ROOT / "config" / "platform.yaml"
MODAL = ROOT / "config" / "experiments" / "platform_modal.yaml"
REL = 1e-9


def rows_of(run: Path) -> tuple[list[str], np.ndarray]:
    """The recorded columns and rows of a run folder, as the writer handed them to its observer."""
    with RunFolder(run) as folder:
        cols = list(folder.columns)
        data = np.vstack([np.column_stack([np.asarray(b[c], float) for c in cols]) for b in folder.blocks()])
    return cols, data


def live_block(run: Path, *, duration_s: float | None, block: int = 100, predictor=None) -> dict:
    """summary.json's transmissibility6 from LiveRun fed the run's rows in blocks of ``block``
    (the writer's), the run's duration planned as ``duration_s``."""
    cols, data = rows_of(run)
    folder = RunFolder(run)
    live = LiveRun(cols, bounds={}, preview_s={}, period_s=1.0 / FS, excitation=folder.excitation,
                   platform6={"duration_s": duration_s})
    for i in range(0, len(data), block):
        live.feed(data[i:i + block])
    result = pickle.loads(pickle.dumps(live.finish()["transmissibility6"]))     # as the writer's pipe gives it
    return summary_of(*platform6_documents(result, run=str(run), experiment=run.name,
                                           cascade=folder.cascade, predictor=predictor))


@pytest.fixture(scope="module")
def short(tmp_path_factory):
    """40 s of the known coupled platform (31 averages of 4.1 s), with a prediction."""
    x = base_inputs(40.0, seed=12)
    return write_platform_run(tmp_path_factory.mktemp("p6") / "platform_short", x, respond(x), seconds=40.0,
                              cascade={"platform": {}})


def test_the_live_sums_give_the_summary_of_the_file(short, tmp_path):
    """Guards summary.json's transmissibility6 without the stop's read: LiveRun fed the run's
    blocks gives platform_summary_block's of the finished file (every peak measured and
    predicted, the window, the averages) to 1e-9, whether the run's length was planned right
    (40 s, blocks of 100 rows) or the run stopped before its excitation's end (a 300 s
    excitation planned, the run stopped at 40 s: the sums kept at the shorter segments too,
    the window up to the last row; blocks of 37 rows). Broken on purpose with the planned
    segment used whatever the run's length (300 s planned: one average of 32.8 s, refused,
    against the file's 31 of 4.1 s): it fails."""
    predictor = lambda p, f: known(f)
    stopped = tmp_path / "platform_stopped"
    shutil.copytree(short, stopped)
    resolved = json.loads((stopped / "resolved.json").read_text())
    resolved["experiment"]["excitation"]["duration_s"] = 300.0
    (stopped / "resolved.json").write_text(json.dumps(resolved))
    for run, duration_s, block in ((short, 40.0, 100), (stopped, 300.0, 37)):
        want = platform_summary_block(run, predictor)
        got = live_block(run, duration_s=duration_s, block=block, predictor=predictor)
        json_close(got, want, rel=REL, path=run.name)
        assert want["averages"] >= 24 and want["peaks"]["z/z"]["predicted"] is not None
    assert want["window_s"][1] == pytest.approx(39.998)           # the stopped run's: to its last row


def test_a_run_that_went_degraded_is_summed_in_its_two_parts(tmp_path):
    """Guards the failed strut's parts live: a run degraded from 25 s on (its suspension K / 2)
    gives, from the sums as the rows passed, the file's two parts (before, predicted; from 30 s,
    unpredicted) to 1e-9. Broken on purpose with the degraded row not split on (one estimate
    of the whole run): the block has no 'degraded' and fails."""
    x = base_inputs(60.0, seed=13)
    degraded = np.arange(len(x)) / FS >= 25.0                  # the strut fails at 25 s: K / 2 after
    y = np.where(degraded[:, None], respond(x, K / 2), respond(x))
    state = np.where(degraded, record.STATE_CODES["degraded"], record.STATE_CODES["running"])
    run = write_platform_run(tmp_path / "platform_strut_failed", x, y, seconds=60.0, block_rows=1000, state=state,
                             cascade={"platform": {}})
    predictor = lambda p, f: known(f)
    want = platform_summary_block(run, predictor)
    got = live_block(run, duration_s=60.0, predictor=predictor)
    assert "degraded" in got and got["degraded"]["from_s"] == pytest.approx(25.0)
    json_close(got, want, rel=REL)


def test_missed_ticks_are_gridded_as_the_read_back_grids_them(tmp_path):
    """Guards a real-time run's gaps: every 37th row missing (missed ticks), the live sums'
    grid is the file's (rows interpolated onto a uniform grid of the measured time step) and
    so is the summary (1e-9). Broken on purpose with the time step taken as the mean of the
    rows' differences instead of their median (1.027 ms here: the grid stretched): it fails."""
    x = base_inputs(40.0, seed=9)
    gaps = np.ones(len(x), bool)
    gaps[::37] = False
    run = write_platform_run(tmp_path / "missed", x, respond(x), seconds=40.0, rows=gaps)
    json_close(live_block(run, duration_s=40.0), platform_summary_block(run), rel=REL)


def test_the_panels_diagonal_builds_up_to_the_files(short):
    """Guards the panel's view (rtctl.panel.tf6.LiveTransmissibility6 fed the tap's rows): no
    curve before the window has enough averages, then six diagonal entries whose number of
    averages grows as the rows come (and the segment with them, the longest that has enough
    averages), each finite where the estimate holds, and at the run's
    end the same diagonal as rtctl transmissibility's document of the file (1e-9 dB), with
    the prediction of cascade.json beside it. Broken on purpose with the panel drawing the
    planned (longest) segment only: no curve until its 12 averages, and at 20 s still none."""
    from rtctl.panel import tf6

    cols, data = rows_of(short)
    chans = ["t_s", "tick", *tf6.CHANNELS]
    sub = data[:, [cols.index(c) for c in chans]]
    est = tf6.LiveTransmissibility6(chans, short)               # cascade.json here has no model: no prediction
    assert est._pred[0] is None and "prediction failed" in est._pred[2]
    seen, first = [], None
    for i in range(0, len(sub), 500):
        est.push(sub[i:i + 500])
        curve, text = est.curve()
        if curve is None:
            assert "builds up" in text and not seen
            continue
        first = first if first is not None else sub[min(i + 499, len(sub) - 1), 0]
        seen.append((curve["nperseg"], curve["averages"]))
    assert first is not None and first < 20.0                  # a curve half-way through the run
    # the averages come in: at each segment length more of them, and longer segments (finer
    # bins) once they have enough
    assert seen == sorted(seen) and seen[-1] > seen[0] and len({n for n, _ in seen}) >= 2
    doc = platform_estimates(short)[0][0]
    assert curve["averages"] == doc["averages"]
    for a in AXES:
        want = np.array([np.nan if v is None else v for v in doc["entries"][f"{a}/{a}"]["db"]])
        np.testing.assert_allclose(curve["diagonal_db"][a], want, rtol=REL, atol=1e-9)
    assert f"{doc['averages']} averages" in text


# --------------------------------------------------------------------------- end to end
@pytest.fixture(scope="module")
def fast_run(tmp_path_factory):
    """config/platform.yaml's modal loop on the fast sim (6 s on an idle 2-core host, 25 s on
    one running eight helpers' work), shaken on six axes from 0 s (the
    window 5.1 .. 13.5 s): its run folder, its summary and the status read at 6 s of its clock
    (a watcher's query while it runs). In this process, the stop's plot left out (as
    tests/test_platform_run.py: its panels cost seconds and nothing here reads it)."""
    from rtctl.cli import main
    from rtctl.runtime.status import query

    d = tmp_path_factory.mktemp("p6run")
    exp = yaml.safe_load(MODAL.read_text())
    exp.update(name="platform_live", rig=str(PLATFORM))
    exp["excitation"].update(start_s=0.0, ramp_s=0.1)
    (d / "exp.yaml").write_text(yaml.safe_dump(exp))
    out, seen, done = d / "run", {}, threading.Event()

    def watch() -> None:
        while not done.is_set():
            sock = socket_of(out)
            if sock is not None:
                try:
                    st = query(sock, timeout=5)
                    if (st.get("t_s") or 0) >= 6.0:
                        seen.update(st)
                        return
                except Exception:  # not answering yet, or gone
                    pass
            time.sleep(0.02)

    watcher = threading.Thread(target=watch, daemon=True)
    watcher.start()
    try:
        with pytest.MonkeyPatch.context() as mp:
            mp.setattr("rtctl.analysis.report.plot_runs", lambda *a, **k: None)
            status = main(["run", "--config", str(PLATFORM), "--fast", "--experiment", str(d / "exp.yaml"),
                           "--duration", "13.5", "--out", str(out)])
    finally:
        done.set()
        watcher.join(10)
    assert status == 0
    return out, json.loads((out / "summary.json").read_text()), seen


@pytest.mark.slow   # a fast-sim platform run (17 s of the default set's time): the synthetic tests above hold live = file
def test_a_platform_runs_summary_6x6_is_the_files_without_reading_it(fast_run):
    """Guards the run's stop end to end: summary.json's transmissibility6 of a fast-sim modal
    run of config/platform.yaml is platform_summary_block's of its data.tdms (to 1e-9: peaks
    measured and predicted by rtctl.platform.predict, and the six modes identified beside the
    predicted ones by rtctl.platform.identify), with no warning. Broken on purpose with the
    stop's prediction left out (predictor None): the predicted peaks are None, it fails; with
    the stop's identifier left out: no modes_identified, it fails."""
    from rtctl.platform.identify import run_identifier
    from rtctl.platform.predict import predict_platform

    out, summary, _ = fast_run
    assert summary["end_reason"] == "completed" and "transmissibility6" in summary, summary.get("analysis")
    want = platform_summary_block(out, predict_platform, run_identifier())
    modes = summary["transmissibility6"]["modes_identified"]
    assert [m["mode"] for m in modes] == [1, 2, 3, 4, 5, 6], modes
    assert all(m["identified"] or m["reason"] for m in modes), modes
    json_close(summary["transmissibility6"], want, rel=REL)
    assert summary["transmissibility6"]["window_s"][0] == pytest.approx(5.1)
    events = [json.loads(x) for x in (out / "events.jsonl").read_text().splitlines()]
    assert not [e for e in events if e["event"] == "transmissibility6_failed"]


def test_the_stop_does_not_read_the_file_for_the_6x6(tmp_path, monkeypatch):
    """Guards the stop's cost: rtctl.run's transmissibility6 comes from the recorder's sums;
    with the read-back made to fail, the summary block is still there (and were the sums
    missing, the warning path: transmissibility6_failed with its cause, the data safe).
    Broken on purpose with the stop calling platform_summary_block again: it fails."""
    import rtctl.analysis.transmissibility6 as t6
    from rtctl import run as run_mod

    def no_read(*a, **k):
        raise AssertionError("the stop read data.tdms for the 6x6")

    monkeypatch.setattr(t6, "platform_summary_block", no_read)
    monkeypatch.setattr(t6, "platform_estimates", no_read)
    warned = []

    class Ev:
        def warning(self, event, **kw):
            warned.append((event, kw))

    from types import SimpleNamespace

    spec = SimpleNamespace(name="x", model_dump=lambda warnings=False: {"excitation": {"kind": "random", "axis": "all"}})
    prep = SimpleNamespace(cfg=SimpleNamespace(platform=object()), exp=SimpleNamespace(spec=spec))
    x = base_inputs(40.0, seed=12)
    run = write_platform_run(tmp_path / "r", x, respond(x), seconds=40.0)
    cols, data = rows_of(run)
    live = LiveRun(cols, bounds={}, preview_s={}, period_s=1.0 / FS, excitation=RunFolder(run).excitation,
                   platform6={"duration_s": 40.0})
    for i in range(0, len(data), 100):
        live.feed(data[i:i + 100])
    block = run_mod._platform_transmissibility(prep, run, live.finish(), Ev())
    assert block is not None and block["averages"] >= 24 and not warned
    assert run_mod._platform_transmissibility(prep, run, {"transmissibility6": None}, Ev()) is None
    assert warned and warned[0][0] == "transmissibility6_failed" and "no 6x6 sums" in warned[0][1]["cause"]


@pytest.mark.slow   # a fast-sim platform run (17 s of the default set's time): the synthetic tests above hold live = file
def test_the_status_names_each_struts_stroke_force_and_geophone(fast_run):
    """Guards what a watcher reads of a platform (rtctl status, the panel's strip): the status
    at 6 s of a modal run has isolation.struts, one per strut of config/platform.yaml in its
    order, each with a finite stroke (m, a few mm at most), geophone (m/s), the axial force the
    outer loop asks (N, not all zero: the skyhook acts) and its geophone in use; and the human
    table of rtctl status lists them. Broken on purpose: the struts left out of the snapshot
    (the key is missing), the stroke taken from the strut's scalar field (NaN: null)."""
    from rtctl.runtime.status import format_status

    _, _, st = fast_run
    struts = (st.get("isolation") or {}).get("struts")
    assert struts and [s["name"] for s in struts] == list(yaml.safe_load(PLATFORM.read_text())["platform"]["struts"])
    for s in struts:
        assert s["stroke_m"] is not None and abs(s["stroke_m"]) < 0.01, s
        assert s["geophone_m_s"] is not None and math.isfinite(s["geophone_m_s"]), s
        assert s["force_n"] is not None and s["sensor_dropped"] is False, s
    assert any(abs(s["force_n"]) > 0.0 for s in struts)
    table = format_status(st)
    assert "strut" in table and all(f"\n{s['name']} " in table for s in struts) and "in use" in table


def test_the_status_fields_of_a_platforms_struts():
    """Guards the snapshot's per-strut fields (rtctl.runtime.status.platform_struts, what the
    status of a platform run carries under isolation.struts, in the default set; the slow test
    above reads them from a running daemon): each strut's name, its LVDT and geophone from the
    sample, its outer loop's force and whether its geophone was dropped, copies of the loop's
    lists; NaN readings become null on the wire, and the human table marks the dropped one.
    Broken on purpose: the dropped flag read from the next strut (s2 shows dropped, s3 not)."""
    from types import SimpleNamespace

    from rtctl.runtime.status import _finite, format_status, platform_struts

    outer = SimpleNamespace(names=["s1", "s2", "s3"], strut_force_n=[10.0, -4.5, 0.0],
                            sensor_dropped=[False, False, True])
    sample = SimpleNamespace(strut_stroke_m=[0.001, -0.002, math.nan], strut_velocity_m_s=[0.01, 0.0, 0.02])
    got = platform_struts(outer, sample)
    assert got[2]["sensor_dropped"] is True and not got[1]["sensor_dropped"]
    assert [s["name"] for s in got] == ["s1", "s2", "s3"] and got[0]["force_n"] == 10.0
    assert got[1]["stroke_m"] == -0.002 and got[0]["geophone_m_s"] == 0.01
    outer.strut_force_n[0] = 99.0
    assert got[0]["force_n"] == 10.0                              # a copy: the loop refills its lists
    wire = _finite({"struts": got})["struts"]
    assert wire[2]["stroke_m"] is None
    table = format_status({"isolation": {"outer_loop": "active", "struts": wire}})
    rows = {line.split()[0]: line for line in table.splitlines() if line.startswith("s")}
    assert "DROPPED" in rows["s3"] and "in use" in rows["s2"] and "-2.00" in rows["s2"]

"""What the front panel costs the loop, and how late the page is.

    python benchmarks/bench_panel.py                    # 3 rounds of 30 s, the table
    python benchmarks/bench_panel.py --rounds 5 --seconds 30 --json out.json

Side by side in one run, interleaved round by round so that the host's drift hits all alike:

- ``no panel``: a real-time isolation run of the sim (random base motion, the outer loop on;
  ``--seconds`` long), nothing watching it;
- ``cyclictest``: the anchor, ``cyclictest`` at the loop's interval and priority for as long
  (Debian's rt-tests; left out, and said so, without it): the periods it skipped are what
  the host takes from any loop at that priority;
- ``three panels``: the same run, with ``rtctl panel`` on its socket, three pages of it
  opened in Debian's chromium once the run answers (headless; the traces at 10 Hz, the
  strip, the events and the transmissibility), and a capture armed with the page's request
  (``normal``, on a level that is never crossed: the trigger looks at every tick to the end).

For each run, from its ``summary.json``: the tick's compute time p50 and p99 (read, check,
compute, write, record: ``timing.compute_us``), the wake latency p99 and the missed ticks.
Target (issue 19): with three panels, each figure within the run-to-run noise of the runs
without: its mean no worse than theirs by more than their spread (the ``no panel`` rounds'
max - min; for the missed ticks at least cyclictest's most lost periods of a round, and at
least what the no-panel rounds leave open of their rate: a count of k in n rounds bounds the
rate at chi2(0.95, 2k + 2) / 2n a round, 1.0 for none in 3). Better than without is within.

The page's latency, measured in the browser, once every page streams (built, and two
updates drawn: a page's first seconds, while BokehJS builds it and takes the whole window,
are its opening time, given as the run time the measurement starts at): every 10 ms each
page reads the last time of its traces (the last tick of the newest bin it was sent), and
when it is new, its age: the browser's clock now minus the wall time of that tick (the
run's time plus the run's start on the wall clock, which the status socket gives: the
least of ``time.time() - t_s`` over the queries made while the run goes). Target: p95 <=
250 ms.
Chromium runs on the same 2 cores as the run here (the worst case: README says to open the
page on another machine).
"""

from __future__ import annotations

import argparse
import json
import os
import re
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np
from scipy.stats import chi2

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))
sys.path.insert(0, str(ROOT))

from bench_loop import Children, periods_lost, run_cyclictest  # noqa: E402

CHROMIUM = "/usr/bin/chromium"
ARGS = ["--no-sandbox", "--headless", "--disable-gpu", "--disable-background-networking",
        "--disable-component-update", "--disable-sync", "--no-first-run"]
LATENCY_P95_MAX_MS = 250.0
EXPERIMENT = """kind: experiment
name: bench-panel
rig: {rig}
duration_s: {seconds}
isolation:
  skyhook_damping_ratio: 0.3
  highpass_hz: 0.05
  geophone_extend_to_hz: 0.2
  force_feedforward: true
excitation:
  kind: random
  rms_m_s2: 0.2
  band_hz: [0.5, 20.0]
  duration_s: {seconds}
  seed: 1
  start_s: 0.5
  ramp_s: 0.5
"""
# A page streams: its traces built and two updates drawn (the flow control's acknowledgements).
STREAMING = """() => { const d = window.Bokeh && Bokeh.documents[0];
  const m = d && d.get_model_by_name('traces'), a = d && d.get_model_by_name('ack');
  return !!(m && a && m.data.t && m.data.t.length && a.data.n[0] >= 2) }"""
# In the page: every 10 ms, the newest point of the trace, and when it is new its age.
# The newest point already there when the probe starts is not counted (it came before: its
# age now is not its age when it came).
PROBE = """() => {
  window.__lat = [];
  const newest = () => { const d = window.Bokeh && Bokeh.documents[0];
    const m = d && d.get_model_by_name('traces');
    return (m && m.data.t && m.data.t.length) ? m.data.t[m.data.t.length - 1] : null; };
  let last = newest();
  setInterval(() => {
    const t = newest();
    if (Number.isFinite(t) && t !== last) { last = t; window.__lat.push([Date.now() / 1000, t]); }
  }, 10);
}"""


def _summary(out: Path) -> dict:
    s = json.loads((out / "summary.json").read_text())
    t = s["timing"]
    return {"compute_p50_us": t["compute_us"]["p50"], "compute_p99_us": t["compute_us"]["p99"],
            "wake_p99_us": t["wake_latency_us"]["p99"], "missed_ticks": t["missed_ticks"], "ticks": t["ticks"],
            "end_reason": s["end_reason"], "faults": len(s["faults"])}


def _prepare(work: Path, label: str, seconds: float) -> tuple[list[str], Path, Path, dict]:
    """The run's command line, its folder, its status socket (known before it starts, so the
    pages can wait for it), its environment."""
    d = work / label
    d.mkdir()
    exp = d / "exp.yaml"
    exp.write_text(EXPERIMENT.format(rig=ROOT / "config" / "sim.yaml", seconds=seconds))
    rt = d / "rt"
    rt.mkdir()
    out = d / "run"
    argv = [sys.executable, "-m", "rtctl", "run", "--sim", "--experiment", str(exp), "--out", str(out)]
    return argv, out, rt / "bench-panel.sock", {**os.environ, "RTCTL_RUNTIME_DIR": str(rt)}


def _start(argv: list[str], out: Path, env: dict) -> subprocess.Popen:
    return subprocess.Popen(argv, stdout=subprocess.DEVNULL, stderr=open(out.parent / "run.err", "w"), env=env)


def _wall_offset(sock: Path, proc: subprocess.Popen, stop: threading.Event, got: list) -> None:
    """The run's start on the wall clock: the least of time.time() - t_s over status queries."""
    from rtctl.runtime.status import StatusError, query

    while not stop.is_set() and proc.poll() is None:
        try:
            st = query(sock, timeout=2.0)
            now = time.time()
            if st.get("t_s"):
                got.append(now - float(st["t_s"]))
        except StatusError:
            pass
        time.sleep(0.2)


def _arm(sock: Path, proc: subprocess.Popen) -> None:
    """A capture armed on the run (the request the page's arm button sends; made here, as
    three pages streaming on 2 cores make a clicked one slow): normal mode, on a level the
    pressure never reaches, so the trigger looks at every tick to the end."""
    from rtctl.runtime.status import StatusError, request

    req = {"channel": "upper.pressure_pa", "level": 2e6, "edge": "rising", "pre": 0.2, "length_s": 1.0,
           "mode": "normal", "count": 10}
    deadline = time.monotonic() + 30
    while time.monotonic() < deadline and proc.poll() is None:
        try:
            reply = request(sock, b"capture " + json.dumps(req).encode() + b"\n", 5.0)
            assert "armed" in reply, reply
            return
        except StatusError:
            time.sleep(0.1)
    raise AssertionError("the run's status socket never answered: no capture armed")


def run_plain(work: Path, label: str, seconds: float) -> dict:
    argv, out, _, env = _prepare(work, label, seconds)
    proc = _start(argv, out, env)
    proc.wait(seconds + 120)
    return {"label": label, **_summary(out)}


def run_with_panels(work: Path, label: str, seconds: float, pages: int, browser) -> dict:
    """The run with ``pages`` pages of one ``rtctl panel`` open on it, opened once the run
    answers (as a user opens the page on a running service). The latency is measured from
    the moment every page streams (it has drawn two updates: built, and the first full
    window taken) to the run's end; how long that took is ``ready_s`` (run time)."""
    argv, out, sock, env = _prepare(work, label, seconds)
    proc = None
    panel = subprocess.Popen([sys.executable, "-m", "rtctl", "panel", "--socket", str(sock), "--port", "0"],
                             stdout=subprocess.PIPE, stderr=open(work / label / "panel.err", "w"), text=True)
    stop, offsets = threading.Event(), []
    try:
        url = None
        for line in panel.stdout:
            m = re.search(r"http://127\.0\.0\.1:\d+/\?token=[\w-]+", line)
            if m:
                url = m.group(0)
                break
        assert url, "rtctl panel printed no URL"
        threading.Thread(target=lambda: [None for _ in panel.stdout], daemon=True).start()
        proc = _start(argv, out, env)
        threading.Thread(target=_wall_offset, args=(sock, proc, stop, offsets), daemon=True).start()
        _arm(sock, proc)                          # the run answers: open the pages
        opened = []
        for _ in range(pages):
            page = browser.new_page(viewport={"width": 1500, "height": 1050})
            page.goto(url)
            opened.append(page)
        for page in opened:
            page.wait_for_function(STREAMING, timeout=60000)
        ready = time.time()
        for page in opened:
            page.evaluate(PROBE)
        proc.wait(seconds + 120)
        samples = [p.evaluate("() => window.__lat") for p in opened]
        for p in opened:
            p.close()
    finally:
        stop.set()
        if proc is not None and proc.poll() is None:
            proc.kill()
        panel.send_signal(signal.SIGTERM)
        try:
            panel.wait(10)
        except subprocess.TimeoutExpired:
            panel.kill()
    off = min(offsets) if offsets else float("nan")
    ages = np.concatenate([np.array([w - (off + t) for w, t in s]) for s in samples if s]) * 1e3
    return {"label": label, **_summary(out), "latency_ms": ages.tolist(), "armed": True,
            "ready_s": round(ready - off, 2)}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--seconds", type=float, default=30.0)
    ap.add_argument("--pages", type=int, default=3)
    ap.add_argument("--json", type=Path)
    args = ap.parse_args(argv)
    if not Path(CHROMIUM).exists():
        print("bench_panel: needs Debian's chromium (apt-get install chromium) and playwright", file=sys.stderr)
        return 2
    from playwright.sync_api import sync_playwright

    work = Path(tempfile.mkdtemp(prefix="bench-panel-"))
    children = Children()
    plain, panels, cts = [], [], []
    have_ct = shutil.which("cyclictest") is not None
    try:
        with sync_playwright() as p:
            browser = p.chromium.launch(executable_path=CHROMIUM, args=ARGS)
            try:
                for r in range(args.rounds):
                    order = ("plain", "ct", "panels") if r % 2 == 0 else ("panels", "ct", "plain")
                    for what in order:
                        if what == "plain":
                            plain.append(run_plain(work, f"plain-{r}", args.seconds))
                        elif what == "panels":
                            panels.append(run_with_panels(work, f"panels-{r}", args.seconds, args.pages, browser))
                        elif have_ct:
                            c = run_cyclictest(children, work, 1000, 80, args.seconds, None, False, label=f"c{r}")
                            cts.append(periods_lost(c["hist"], c["max_us"], 1000))
                        print(f"round {r + 1}/{args.rounds}: {what} done", file=sys.stderr, flush=True)
            finally:
                browser.close()
    finally:
        children.kill_all()
    res = summarise(plain, panels, cts, args)
    print_report(res)
    if args.json:
        args.json.write_text(json.dumps(res, indent=2))
    shutil.rmtree(work, ignore_errors=True)
    return 0


def summarise(plain: list[dict], panels: list[dict], cts: list[int], args) -> dict:
    keys = ("compute_p50_us", "compute_p99_us", "wake_p99_us", "missed_ticks")
    rows = {}
    for k in keys:
        a = np.array([r[k] for r in plain], float)
        b = np.array([r[k] for r in panels], float)
        noise = float(a.max() - a.min())
        if k == "missed_ticks":
            if cts:                                      # the host's own: cyclictest's lost periods
                noise = max(noise, float(max(cts)))
            # A count's own noise: the no-panel rounds' rate is known only to its Poisson
            # bound (95 %; none in 3 rounds bounds it at 1.0 a round, the "rule of three").
            noise = max(noise, float(chi2.ppf(0.95, 2 * (a.sum() + 1)) / 2 / len(a) - a.mean()))
        # a cost: only worse than the runs without by more than their spread counts
        rows[k] = {"no_panel": a.tolist(), "three_panels": b.tolist(), "no_panel_mean": float(a.mean()),
                   "three_panels_mean": float(b.mean()), "noise": noise,
                   "within_noise": bool(b.mean() <= a.mean() + noise)}
    lat = np.concatenate([np.array(r["latency_ms"]) for r in panels]) if panels else np.array([])
    p95 = float(np.percentile(lat, 95)) if len(lat) else float("nan")
    return {"rounds": args.rounds, "seconds": args.seconds, "pages": args.pages, "rows": rows,
            "cyclictest_periods_lost": cts, "runs": [{k: v for k, v in r.items() if k != "latency_ms"}
                                                     for r in plain + panels],
            "latency_ms": {"samples": int(len(lat)), "p50": float(np.percentile(lat, 50)) if len(lat) else None,
                           "p95": p95, "max": float(lat.max()) if len(lat) else None,
                           "from_run_time_s": [r["ready_s"] for r in panels],
                           "target_p95": LATENCY_P95_MAX_MS, "met": bool(p95 <= LATENCY_P95_MAX_MS)}}


def print_report(res: dict) -> None:
    print(f"bench_panel: {res['rounds']} rounds of {res['seconds']:g} s, {res['pages']} pages, interleaved")
    print(f"{'':18} {'no panel (each round)':>28} {'three panels (each round)':>30} {'noise':>8} {'verdict':>14}")
    for k, r in res["rows"].items():
        a = " ".join(f"{x:7.1f}" for x in r["no_panel"])
        b = " ".join(f"{x:7.1f}" for x in r["three_panels"])
        print(f"{k:18} {a:>28} {b:>30} {r['noise']:8.1f} {'within noise' if r['within_noise'] else 'OUTSIDE':>14}")
    ct = res["cyclictest_periods_lost"]
    print(f"{'cyclictest lost':18} {' '.join(str(x) for x in ct) if ct else 'not installed (apt-get install rt-tests)'}")
    lat = res["latency_ms"]
    print(f"tick -> page latency (in the browser, from run time {lat['from_run_time_s']} s, once every "
          f"page streams): {lat['samples']} samples, p50 {lat['p50']:.0f} ms, "
          f"p95 {lat['p95']:.0f} ms, max {lat['max']:.0f} ms: target p95 <= {lat['target_p95']:g} ms "
          f"{'MET' if lat['met'] else 'NOT MET'}")
    bad = [r for r in res["runs"] if r["end_reason"] != "completed" or r["faults"]]
    if bad:
        print(f"runs that did not complete cleanly: {[r['label'] for r in bad]}")


if __name__ == "__main__":
    sys.exit(main())

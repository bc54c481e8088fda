"""rtctl panel (#19 item 2): the page in a real browser (Debian's chromium, driven by
Playwright) over a real-time sim run and over its recorded folder.

The page is read through BokehJS in the browser (``Bokeh.documents[0].get_model_by_name``):
what the plots hold is what the user sees. ``RTCTL_PANEL_SCREENSHOT=docs/panel.png pytest
tests/test_panel.py -k isolation`` saves README's picture (the test always takes one)."""

import html
import json
import os
import queue
import re
import signal
import socket
import subprocess
import sys
import threading
import time
import urllib.request
from pathlib import Path

import numpy as np
import pytest

from conftest import start_run, wait_for
from rtctl.runtime.record import read_run_data

ROOT = Path(__file__).resolve().parents[1]
SIM = ROOT / "config" / "sim.yaml"
CHROMIUM = "/usr/bin/chromium"
ARGS = ["--no-sandbox", "--headless", "--disable-gpu", "--disable-background-networking",
        "--disable-component-update", "--disable-sync", "--no-first-run"]

needs_chromium = pytest.mark.skipif(not Path(CHROMIUM).exists(),
                                    reason="Debian's chromium drives these tests: apt-get install chromium")

# An isolation run: random base acceleration from 0.5 s, the estimate's window 6 .. 30 s (long
# enough for the page's checks on a loaded 2-core machine, where a browser answers slowly).
ISOLATION = """kind: experiment
name: panel-isolation
rig: {sim}
isolation:
  skyhook_damping_ratio: 0.3
  highpass_hz: 0.05
  geophone_extend_to_hz: 0.2
  force_feedforward: true
excitation:
  kind: random
  rms_m_s2: 0.2
  band_hz: [0.5, 20.0]
  duration_s: 30
  seed: 1
  start_s: 0.5
  ramp_s: 0.5
"""
STEPS = ("kind: experiment\nrig: {sim}\nname: panel-steps\nduration_s: {d}\nsetpoints:\n  all:\n"
         "    - hold: {{duration_s: 1}}\n    - step: {{to: 4.5 kgf/cm2 gauge, duration_s: {s}}}\n")


# --------------------------------------------------------------------------- helpers
class Panel:
    """``rtctl panel ARGS --port 0`` as a process; ``url`` (watch, tune, capture) and
    ``watch_url`` (watch only; a live panel's) from its first lines, ``said`` all of them,
    its stderr kept. Stopped (SIGTERM, then kill) on exit: no process left behind."""

    def __init__(self, *args: str, log: Path) -> None:
        self.log = log
        self.proc = subprocess.Popen([sys.executable, "-m", "rtctl", "panel", *args, "--port", "0"],
                                     stdout=subprocess.PIPE, stderr=open(log, "w"), text=True)
        lines: queue.Queue = queue.Queue()
        threading.Thread(target=lambda: [lines.put(x) for x in self.proc.stdout], daemon=True).start()
        self.said, deadline = [], time.monotonic() + 30
        while not any(x.startswith("  (") for x in self.said) and time.monotonic() < deadline:
            try:
                self.said.append(lines.get(timeout=0.5))
            except queue.Empty:
                assert self.proc.poll() is None, f"rtctl panel exited: {self.stderr()}"
        urls = re.findall(r"(?m)^  (watch only: )?(https?://\S+/\?token=[\w-]+)$", "".join(self.said))
        self.url = next((u for w, u in urls if not w), None)
        self.watch_url = next((u for w, u in urls if w), None)
        assert self.url, f"rtctl panel printed no URL: {self.said} {self.stderr()}"
        self.origin = self.url.split("/?")[0]

    def stderr(self) -> str:
        return self.log.read_text() if self.log.exists() else ""

    def __enter__(self) -> "Panel":
        return self

    def __exit__(self, *exc) -> None:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(10)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()


def js(page, name: str, expr: str):
    """``expr`` of the page's Bokeh model named ``name`` (as ``m``), or None without it."""
    return page.evaluate(f"() => {{ const d = window.Bokeh && Bokeh.documents[0]; "
                         f"const m = d && d.get_model_by_name({json.dumps(name)}); return m ? ({expr}) : null }}")


def until(page, name: str, expr: str, timeout: float = 30.0, show: str | None = None):
    """Wait until ``expr`` of model ``name`` is truthy; its value. An ``expr`` that throws
    (``SPAN[2]`` of a trace with no points yet) is not true yet."""
    got = None
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        got = js(page, name, f"(() => {{ try {{ return {expr} }} catch (e) {{ return null }} }})()")
        if got:
            return got
        time.sleep(0.1)
    seen = f"; {show}: {js(page, name, show)!r}" if show else ""
    raise AssertionError(f"{name}: {expr} never true within {timeout:g} s (last {got!r}{seen})")


SPAN = "(() => { const t = Array.from(m.data.t).filter(Number.isFinite); return t.length ? " \
       "[t.length, Math.min(...t), Math.max(...t)] : null })()"


def opened(browser, url: str):
    """A page on ``url``, with what it requested and any error it raised."""
    page = browser.new_page(viewport={"width": 1500, "height": 1050})
    page.requests, page.errors = [], []
    page.on("request", lambda r: page.requests.append(r.url))
    page.on("websocket", lambda w: page.requests.append(w.url))
    page.on("pageerror", lambda e: page.errors.append(str(e)))
    page.goto(url)
    page.wait_for_function("() => window.Bokeh && Bokeh.documents.length > 0 && "
                           "Bokeh.documents[0].get_model_by_name('state') !== null", timeout=30000)
    return page


def loads_only_from(page, url: str) -> None:
    host = url.split("//")[1].split("/")[0]
    foreign = [u for u in page.requests if u.split("//")[1].split("/")[0] != host]
    assert page.requests and not foreign, foreign
    html = urllib.request.urlopen(url, timeout=10).read().decode()
    hosts = {u.split("//")[1].split("/")[0] for u in re.findall(r"https?://[^\s\"'<>)]+", html)}
    assert hosts <= {host}, hosts                           # no CDN: BokehJS comes from the panel


# --------------------------------------------------------------------------- the levels
def test_every_window_keeps_a_one_tick_spike_and_a_gap_breaks_the_line():
    """The tap's min/max bins merged into each window's: what the tap would send for bins of
    that size (a one-tick spike at every window), and a gap in the sequence numbers a NaN bin."""
    from rtctl.panel.traces import WINDOWS_S, Levels, minmax_bins, points
    from rtctl.runtime.tap import _minmax_frame

    cols = ["t_s", "tick", "p"]
    lv = Levels(cols, 1e-3, 2, block_rows=100)
    ticks = np.arange(60_000, dtype=float)
    rows = np.column_stack([ticks * 1e-3, ticks, np.sin(ticks / 500.0)])
    rows[33_333, 2] = 50.0                                      # one tick's spike
    for seq in range(600):                                      # 60 s of 0.1 s blocks, as the tap bins them
        block = rows[100 * seq: 100 * (seq + 1)]
        lv.push(seq, np.frombuffer(_minmax_frame(seq, block, 2)[24:], "<f8").reshape(-1, 2, 3))
    for w, level in zip(WINDOWS_S, lv.levels):
        bins, _, fresh = lv.since(WINDOWS_S.index(w), None)
        k = 2 * level.k
        assert fresh and 1500 <= 2 * w / (k * 1e-3) <= 2600, w    # about 2000 points across the window
        want = minmax_bins(rows[len(rows) - len(bins) * k - (len(rows) % k):len(rows) - len(rows) % k], k)
        assert np.array_equal(bins, want), w                    # exactly the tap's bins of that size
        if bins[0, 0, 0] <= 33.333:
            assert points(bins, 0, 2)[1].max() == 50.0, w       # the spike, whatever the window
        assert len(bins) * k * 1e-3 >= min(w, 59.9)             # the window's time, at least
    _, cursor, _ = lv.since(2, None)
    lv.push(605, np.frombuffer(_minmax_frame(605, rows[:100], 2)[24:], "<f8").reshape(-1, 2, 3))
    new, _, fresh = lv.since(2, cursor)
    assert not fresh and np.isnan(new[0]).all()                 # blocks 600..604 missed: the line breaks


# --------------------------------------------------------------------------- fixtures
@pytest.fixture(scope="module")
def chromium():
    if not Path(CHROMIUM).exists():
        pytest.skip("Debian's chromium drives these tests: apt-get install chromium")
    from playwright.sync_api import sync_playwright

    with sync_playwright() as p:
        b = p.chromium.launch(executable_path=CHROMIUM, args=ARGS)
        yield b
        b.close()


@pytest.fixture
def browser(chromium):
    """The module's chromium; every page a test opened is closed after it, passed or not (a
    page left streaming would load the next test's)."""
    yield chromium
    for context in chromium.contexts:
        context.close()


class Run:
    """A real-time run of ``experiment`` (its name ``name``) whose sockets go to a runtime
    folder of its own (``RTCTL_RUNTIME_DIR``): their paths are known before it starts, so
    that the panel and its page can be ready first (on a loaded machine, a page takes seconds
    to open). ``start()`` starts it; ``finished()`` waits for its end (starting it if need be)."""

    def __init__(self, d: Path, experiment: str, name: str, fast: bool = False, rig: tuple = ("--sim",)) -> None:
        d.mkdir(parents=True, exist_ok=True)
        self.out, self.proc, self.summary, self.fast, self.rig = d / "run", None, None, fast, rig
        self.exp = d / "exp.yaml"
        self.exp.write_text(experiment)
        self.runtime = d / "rt"
        self.runtime.mkdir()
        self.socket, self.tap = self.runtime / f"{name}.sock", self.runtime / f"{name}.tap"

    def start(self) -> "Run":
        self.proc = start_run(self.out, *self.rig, "--experiment", str(self.exp), *(["--fast"] if self.fast else []),
                              env={"RTCTL_RUNTIME_DIR": str(self.runtime)})
        return self

    def finished(self) -> dict:
        """Wait for the run's end; its summary.json (the run must have completed cleanly)."""
        if self.proc is None:
            self.start()
        return self._ended("completed")

    def stopped(self) -> dict:
        """SIGTERM, as systemd stops the service; its summary.json (a clean stop: exit 0, no fault)."""
        self.proc.send_signal(signal.SIGTERM)
        return self._ended("signal")

    def _ended(self, end_reason: str) -> dict:
        if self.summary is None:
            _, err = self.proc.communicate(timeout=90)
            assert self.proc.returncode == 0, err[-2000:]
            self.summary = json.loads((self.out / "summary.json").read_text())
        assert self.summary["end_reason"] == end_reason and not self.summary["faults"], self.summary["faults"]
        assert self.summary["rows_dropped"] == 0
        return self.summary

    def stop(self) -> None:
        if self.proc is not None and self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait()


@pytest.fixture(scope="module")
def isolation_run(tmp_path_factory):
    """The real-time isolation run (30.5 s) that the live page watches and the replay replays."""
    run = Run(tmp_path_factory.mktemp("iso"), ISOLATION.format(sim=SIM), "panel-isolation")
    try:
        yield run
    finally:
        run.stop()


@pytest.fixture(scope="module")
def isolation_recorded(tmp_path_factory):
    """The same isolation run on simulated time (a few seconds): a recorded run to replay."""
    run = Run(tmp_path_factory.mktemp("iso-fast"), ISOLATION.format(sim=SIM), "panel-isolation-fast", fast=True)
    try:
        yield run
    finally:
        run.stop()


# --------------------------------------------------------------------------- live
@pytest.mark.slow                  # 30 s of real time and a browser: the slow set (.ci/run runs it)
@needs_chromium
def test_the_page_watches_a_real_time_isolation_run(isolation_run, browser, tmp_path):
    """The traces move, pause holds them (the run a second on by the strip's clock, no update
    sent to the page), the events come, the transmissibility builds up
    (rtctl transmissibility's estimate, to the last digit at the end), and the end is said
    with the last data kept; everything the page loads comes from the panel."""
    from rtctl.analysis.transmissibility import estimate, transmissibility_json

    out = isolation_run.out
    with Panel("--socket", str(isolation_run.socket), log=tmp_path / "panel.err") as panel:
        page = opened(browser, panel.url)
        until(page, "state", "m.text == 'waiting'")                    # no daemon yet: the page waits
        assert "waiting for one" in js(page, "strip", "m.text")
        isolation_run.start()
        until(page, "state", "m.text == 'running'")
        # pause holds the traces, resume brings them up to date
        until(page, "traces", SPAN, 20)
        # (force: on a loaded 2-core machine the streaming plots keep the page's animation frames
        # busy, and Playwright's wait for two still frames before a click can outlast the run)
        page.get_by_role("button", name="pause").click(force=True)
        until(page, "pause", "m.label == 'paused: resume'")            # the server's word: no stream after it
        held_t, held_n = js(page, "traces", SPAN)[2], js(page, "ping", "m.data.n[0]")
        # the run goes on (the strip's own clock, the daemon's t, a second past the held trace's
        # end) and nothing more of the traces comes: no update sent, none drawn
        until(page, "strip", f"(() => {{ const t = m.text.match(/ t ([0-9.]+) s /); "
                             f"return t && Number(t[1]) > {held_t} + 1.0 }})()", 20, show="m.text")
        assert js(page, "traces", SPAN)[2] == held_t and js(page, "ping", "m.data.n[0]") == held_n
        page.get_by_role("button", name="paused: resume").click(force=True)
        until(page, "traces", f"{SPAN}[2] > {held_t}", 10)
        # the traces move: at least 2 s of the run in the plot, and more a moment later
        n, t0, t1 = until(page, "traces", f"(() => {{ const s = {SPAN}; "
                                                           f"return s && s[2] - s[1] >= 2 ? s : null }})()", 20)
        assert 150 < n / (t1 - t0) < 300        # the 10 s window's min/max bins: about 2000 points across it
        until(page, "traces", f"{SPAN}[2] > {t1}", 10)
        assert until(page, "traces", "Array.from(m.data.force_n || []).some(Number.isFinite)")   # a strut run:
                                                                       # the outer loop's force
        # flow control: the page acknowledges each update once drawn (the panel sends the next
        # only then), and the acknowledgements keep coming
        taken = int(until(page, "ack", "m.data.n[0] > 3 ? m.data.n[0] : null", 10))
        until(page, "ack", f"m.data.n[0] > {taken}", 10)
        sent, drawn = page.evaluate("() => { const d = Bokeh.documents[0]; return ['ping', 'ack'].map("
                                    "n => d.get_model_by_name(n).data.n[0]) }")     # both at one moment
        assert 0 <= sent - drawn <= 1, (sent, drawn)
        # the events as they come
        until(page, "events", "m.data.detail.some(d => d.includes('starting → running'))", 10)
        assert js(page, "events", "m.data.event.includes('tap_socket')")
        # the transmissibility builds up (its window opens at 6 s, 4 s of it make the first estimate)
        until(page, "tf_note", "m.text.includes('H1 of payload_velocity_m_s')", 30)
        until(page, "tf", "m.data.f.length > 0")
        assert js(page, "tf_predicted", "m.data.f.length") > 100        # beside the predicted curve
        until(page, "traces", f"{SPAN}[2] > 22", 30)      # the picture: 16 s of estimate
        shot = Path(os.environ.get("RTCTL_PANEL_SCREENSHOT") or tmp_path / "panel.png")
        page.screenshot(path=str(shot), full_page=True)
        assert shot.stat().st_size > 50_000
        # the end: said on the strip, with the summary's word; the traces keep the last data
        until(page, "state", "m.text == 'ended'", 40)
        until(page, "strip", "m.text.includes('completed')", 20)
        assert js(page, "traces", SPAN)[2] > 30.0
        summary = isolation_run.finished()
        want = transmissibility_json([estimate(out)])["runs"][0]
        got = until(page, "tf", f"m.data.db.length == {len(want['magnitude_db'])} ? Array.from(m.data.db) : null",
                    20)
        np.testing.assert_allclose(got, want["magnitude_db"], atol=1e-6)   # the command's estimate
        assert summary["isolation"]["peak"]["magnitude_db"] == pytest.approx(max(got), abs=1e-6)
        loads_only_from(page, panel.url)
        assert not page.errors, page.errors
        page.close()
    assert panel.proc.returncode == 0
    err = panel.stderr()
    assert "traces: subscribed" in err and "transmissibility: subscribed" in err and "Traceback" not in err, err


# A platform run (issue 26): config/platform.yaml's modal loop, its base shaken on six axes at
# once from 0 s; the 6x6's window opens at 5.1 s, the panel's first diagonal a few seconds on.
# On the fast sim: a real-time platform beside a browser on a loaded 2-core machine overran
# (20 consecutive overruns at 25 s) - the page is the same for both.
PLATFORM_RIG = ROOT / "config" / "platform.yaml"


def platform_experiment(seconds: float) -> str:
    import yaml

    exp = yaml.safe_load((ROOT / "config" / "experiments" / "platform_modal.yaml").read_text())
    exp.update(name="panel-platform", rig=str(PLATFORM_RIG), duration_s=seconds)
    exp["excitation"].update(start_s=0.0, ramp_s=0.1)
    return yaml.safe_dump(exp)


@pytest.mark.slow                  # a 30 s platform run on the fast sim and a browser: 1-2 min loaded, the slow set
@needs_chromium
def test_the_page_shows_a_platforms_diagonal_building_up_and_its_struts(browser, tmp_path):
    """Guards the platform's page: the six diagonal entries of the 6x6 (payload axis over the
    same base axis) in six plots, the strut's single curve hidden; each filled as the averages
    come in (the header's line counts them, and the count or the segment grows between two
    reads), the predicted entries of cascade.json dashed beside them; the default traces are
    the chambers' pressures and each strut's stroke (mm) and force. At the end, the six entries are rtctl transmissibility's of the file
    (1e-6 dB) and the averages summary.json's. Broken on purpose: the page's six plots left hidden (visible false: it fails), the
    panel subscribing the strut's channels (not an isolation run: no curve, it fails)."""
    from rtctl.analysis.transmissibility6 import platform_estimates

    run = Run(tmp_path / "pf", platform_experiment(30.0), "panel-platform", fast=True,
              rig=("--config", str(PLATFORM_RIG)))
    try:
        with Panel("--socket", str(run.socket), log=tmp_path / "panel.err") as panel:
            page = opened(browser, panel.url)
            run.start()
            until(page, "state", "m.text == 'running'", 60)
            for a in ("x", "y", "z", "rx", "ry", "rz"):
                until(page, f"plot:tf6:{a}", "m.visible", 20)
            assert not js(page, "plot:tf", "m.visible")
            assert js(page, "channels", "m.value.includes('s1.stroke') && m.value.includes('s8.force') && "
                                        "!m.value.includes('s1.geophone')")
            until(page, "plot:strut_stroke", "m.visible", 20)
            assert js(page, "plot:strut_force", "m.visible")
            until(page, "traces", "Array.from(m.data['s1.stroke'] || []).some(Number.isFinite)", 20)
            stroke_mm = np.array(js(page, "traces", "Array.from(m.data['s1.stroke'])"), float)
            assert np.all(np.abs(stroke_mm[np.isfinite(stroke_mm)]) < 30)           # mm, the plot's unit
            note = until(page, "tf_note", "m.text.includes('6x6 transmissibility') ? m.text : null", 40)
            first = [int(v) for v in re.search(r"(\d+) averages of ([0-9.]+) s", note).groups()[:1]] + \
                [float(re.search(r"averages of ([0-9.]+) s", note).group(1))]
            until(page, "tf6", "m.data.f.length > 0 && ['x', 'y', 'z', 'rx', 'ry', 'rz'].every("
                               "a => Array.from(m.data[a]).some(Number.isFinite))", 20)
            assert js(page, "tf6_predicted", "m.data.f.length") > 100
            later = until(page, "tf_note", "(() => { const g = m.text.match(/(\\d+) averages of ([0-9.]+) s/); "
                                           f"return g && (Number(g[2]) > {first[1]} || Number(g[1]) > {first[0]}) "
                                           "? [Number(g[1]), Number(g[2])] : null })()", 30, show="m.text")
            assert later[1] >= first[1]
            until(page, "state", "m.text == 'ended'", 180)     # 30 s of fast sim beside a browser, loaded
            summary = run.finished()
            doc = platform_estimates(run.out)[0][0]            # rtctl transmissibility's document
            assert summary["transmissibility6"]["averages"] == doc["averages"]
            n = len(doc["frequency_hz"])
            until(page, "tf6", f"m.data.f.length == {n}", 30)
            for a in ("x", "y", "z", "rx", "ry", "rz"):
                got = np.array(js(page, "tf6", f"Array.from(m.data.{a})"), float)
                want = np.array([np.nan if v is None else v for v in doc["entries"][f"{a}/{a}"]["db"]], float)
                np.testing.assert_allclose(got, want, atol=1e-6, err_msg=a)
            shot = Path(os.environ.get("RTCTL_PANEL_PLATFORM_SCREENSHOT") or tmp_path / "panel-platform.png")
            page.screenshot(path=str(shot), full_page=True)
            assert not page.errors, page.errors
            page.close()
        err = panel.stderr()
        assert "transmissibility: subscribed" in err and "base.x_accel" in err and "Traceback" not in err, err
    finally:
        run.stop()


@needs_chromium
@pytest.mark.slow                  # a browser on a recorded run: 23 s; the default set keeps under 5 minutes
def test_the_page_replays_a_recorded_run(isolation_recorded, browser, tmp_path):
    """--run DIR: the whole run at first, a window picked shows its span at a finer grain,
    the summary on the strip, every event, the run's transmissibility; no daemon."""
    isolation_recorded.finished()
    out = isolation_recorded.out
    with Panel("--run", str(out), log=tmp_path / "panel.err") as panel:
        page = opened(browser, panel.url)
        assert until(page, "state", "m.text") == "vented"
        until(page, "strip", "m.text.includes('completed')")
        n, t0, t1 = until(page, "traces", SPAN)
        assert t0 < 0.05 and t1 > 30.4 and 1500 < n <= 2100             # the whole run, about 2000 points
        assert js(page, "events", "m.data.event[0]") == "stop"           # newest first
        until(page, "tf", "m.data.f.length > 0", 20)
        page.locator("select:not([multiple])").select_option("5 s", force=True)
        n5, a, b = until(page, "traces", f"(() => {{ const s = {SPAN}; "
                                                          f"return s && s[2] - s[1] < 5.1 ? s : null }})()", 10)
        assert b - a > 4.9 and n5 > 1500                                 # 5 s at 2.5 ms a point
        assert js(page, "span", "m.value[1] - m.value[0]") == pytest.approx(5.0)
        # the channels: by default the chambers and the outer loop's force (three plots); one
        # more chosen is a line in its unit's plot, one taken away leaves the page (its plot too)
        assert js(page, "channels", "m.value.includes('force_n') && !m.value.includes('stroke_m')")
        assert not js(page, "plot:stroke", "m.visible") and js(page, "plot:valve", "m.visible")
        page.evaluate("() => { const m = Bokeh.documents[0].get_model_by_name('channels'); "
                      "m.value = m.value.filter(c => !c.endsWith('command_v')).concat(['stroke_m']) }")
        until(page, "traces", "Array.from(m.data.stroke_m || []).some(Number.isFinite)", 10)
        assert js(page, "traces", "!('upper.command_v' in m.data)")
        mm = np.array(js(page, "traces", "Array.from(m.data.stroke_m)"))
        assert 1500 < len(mm) and np.all(np.abs(mm[np.isfinite(mm)]) < 25)      # in mm, the plot's unit
        assert js(page, "plot:stroke", "m.visible") and not js(page, "plot:valve", "m.visible")
        loads_only_from(page, panel.url)
        assert not page.errors, page.errors
        page.close()
    assert panel.proc.returncode == 0


@pytest.mark.slow                  # a real-time daemon: the slow set, one test at a time (.ci/run)
@needs_chromium
def test_a_tap_that_refuses_is_said_and_a_panel_killed_with_sigkill_costs_the_run_nothing(browser, tmp_path):
    """Every place of the tap taken: the page says so in one line and the strip goes on; the
    places free again, the traces come. Then the panel is killed -9, its page open: the run
    completes, every row recorded, no fault."""
    from rtctl.runtime.tap import MAX_SUBSCRIBERS, Subscription, TapError

    run = Run(tmp_path, STEPS.format(sim=SIM, d=12, s=11), "panel-steps")
    out = run.out
    try:
        with Panel("--socket", str(run.socket), log=tmp_path / "panel.err") as panel:
            page = opened(browser, panel.url)
            proc = run.start().proc
            assert wait_for(lambda: run.tap.exists(), 20)
            held = []                             # every place the panel has not taken already
            for _ in range(MAX_SUBSCRIBERS):      # (the tap answers 0.4 s before the status socket)
                try:
                    held.append(Subscription(run.tap, bin_ticks=100_000))
                except TapError:
                    break
            until(page, "strip", "m.text.includes('the tap serves 8 subscribers, all taken')", 10)
            until(page, "state", "m.text == 'running'")                  # the status goes on
            assert js(page, "strip", "m.text.includes('overruns')")
            for s in held:
                s.close()
            until(page, "traces", SPAN, 10)             # subscribed again within 2 s
            until(page, "strip", "!m.text.includes('all taken')")
            assert proc.poll() is None, "the run ended before the panel was killed"
            panel.proc.send_signal(signal.SIGKILL)                        # mid-run, its page open
            panel.proc.wait()
            page.close()
        run.finished()                                                  # completed, no fault, no row lost
    finally:
        run.stop()
    assert len(read_run_data(out)["tick"]) == run.summary["rows"]
    assert "all taken" in panel.stderr() and "traces: subscribed" in panel.stderr()


# --------------------------------------------------------------------------- the command line
@pytest.fixture(scope="module")
def recorded(tmp_path_factory) -> Path:
    """A short run on simulated time: a folder to replay."""
    d = tmp_path_factory.mktemp("fast")
    exp = d / "steps.yaml"
    exp.write_text(STEPS.format(sim=SIM, d=2, s=1))
    proc = subprocess.run([sys.executable, "-m", "rtctl", "run", "--sim", "--fast", "--experiment", str(exp),
                           "--out", str(d / "run")], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr[-2000:]
    return d / "run"


def panel_says(*args: str, env: dict | None = None) -> str:
    """rtctl panel's one line of refusal (asserting exit status 2 and no traceback)."""
    proc = subprocess.run([sys.executable, "-m", "rtctl", "panel", *args], capture_output=True, text=True,
                          timeout=60, env={**os.environ, **(env or {})})
    assert proc.returncode == 2, (proc.returncode, proc.stdout, proc.stderr)
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in proc.stderr, proc.stderr
    return lines[0]


def test_a_bind_beyond_loopback_needs_allow_remote():
    assert panel_says("--bind", "0.0.0.0") == ("rtctl panel: --bind 0.0.0.0 serves the panel beyond this machine: "
                                               "give --allow-remote, or keep it on loopback and reach it through an "
                                               "SSH tunnel (ssh -L)")


BAD_PANEL = [
    (["--socket", "/tmp/x.sock", "--run", "/tmp"], "not both"),
    (["--run", "/nonexistent/run"], "/nonexistent/run: no such run folder"),
    (["--socket", "/nonexistent/dir/x.sock"], "no folder /nonexistent/dir"),
    (["--port", "70000", "--run", "/tmp"], "--port 70000: give 0..65535"),
]


@pytest.mark.parametrize("args, says", BAD_PANEL)
def test_bad_input_is_one_line_and_exit_2(args, says, cli):
    """A bad panel option: exit 2, one line saying what (the first as the process ``python -m
    rtctl panel``, the others through its main() in this process)."""
    if args == BAD_PANEL[0][0]:
        assert says in panel_says(*args)
    else:
        proc = cli("panel", *args)
        lines = proc.stderr.strip().splitlines()
        assert proc.returncode == 2 and len(lines) == 1 and says in lines[0], (proc.returncode, proc.stderr)


def test_a_run_folder_that_is_not_one_and_a_file_for_a_socket(tmp_path):
    assert "not a run folder: no data.tdms" in panel_says("--run", str(tmp_path))
    (tmp_path / "plain").write_text("")
    assert "is not a socket" in panel_says("--socket", str(tmp_path / "plain"))


def test_no_daemon_to_be_found_without_socket(tmp_path):
    line = panel_says(env={"RTCTL_RUNTIME_DIR": str(tmp_path)})
    assert "no status socket in" in line and "give --socket PATH" in line


def test_a_port_in_use_is_one_line(recorded):
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        port = s.getsockname()[1]
        line = panel_says("--run", str(recorded), "--port", str(port))
    assert line == (f"rtctl panel: port {port} on 127.0.0.1 is in use (another rtctl panel?): give another --port, "
                    f"or --port 0 for a free one")


def test_without_bokeh_the_panel_says_how_to_install_it():
    code = ("import sys; sys.modules['bokeh'] = None\nfrom rtctl.cli import main\n"
            "raise SystemExit(main(['panel', '--run', '/tmp']))")
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2
    assert proc.stderr.strip() == "rtctl: rtctl panel needs bokeh: pip install 'rtctl[panel]'"


def test_the_daemon_maps_nothing_of_the_panel():
    code = ("import sys, rtctl.run, rtctl.runtime.loop, rtctl.runtime.record, rtctl.runtime.tap, "
            "rtctl.runtime.status, rtctl.analysis.live, rtctl.cli\nrtctl.cli.build_parser()\n"
            "bad = sorted(m for m in sys.modules if m.split('.')[0] in ('bokeh', 'tornado') "
            "or m.startswith('rtctl.panel'))\nprint(bad)\nraise SystemExit(1 if bad else 0)")
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert proc.returncode == 0, proc.stdout + proc.stderr


def test_the_websocket_takes_loopback_origins_only(recorded, tmp_path):
    """No other web site open in the browser reads the rig through the panel (any loopback
    port is the panel's own or an SSH tunnel's)."""
    import http.client

    with Panel("--run", str(recorded), log=tmp_path / "panel.err") as panel:
        port = int(panel.origin.rsplit(":", 1)[1])
        said = {}
        for origin in ("http://evil.example", "http://192.0.2.7:8765", "http://localhost:9999", panel.origin):
            c = http.client.HTTPConnection("127.0.0.1", port, timeout=10)
            c.request("GET", "/ws", headers={"Upgrade": "websocket", "Connection": "Upgrade", "Origin": origin,
                                             "Sec-WebSocket-Key": "dGhlIHNhbXBsZSBub25jZQ==",
                                             "Sec-WebSocket-Version": "13"})
            said[origin] = c.getresponse().status
            c.close()
    assert said == {"http://evil.example": 403, "http://192.0.2.7:8765": 403, "http://localhost:9999": 101,
                    panel.origin: 101}


def upgrade(port: int, origin: str, host: str | None = None) -> int:
    """The status of a websocket handshake on the panel's /ws from a page of ``origin``, by a
    browser that reached the panel as ``host`` (its Host header; default 127.0.0.1:port)."""
    import http.client

    c = http.client.HTTPConnection("127.0.0.1", port, timeout=10)
    try:
        c.request("GET", "/ws", headers={"Upgrade": "websocket", "Connection": "Upgrade", "Origin": origin,
                                         "Host": host or f"127.0.0.1:{port}",
                                         "Sec-WebSocket-Key": "dGhlIHNhbXBsZSBub25jZQ==", "Sec-WebSocket-Version": "13"})
        return c.getresponse().status
    finally:
        c.close()


def test_allow_remote_takes_pages_of_the_bound_host_port_and_the_origins_given_only(recorded, tmp_path):
    """#25 item 2: --allow-remote no longer takes every origin ("*"): in a browser that reached
    the panel by this machine's name, a page of another web site, of another port or of a
    web application on the browser's own loopback is refused at the websocket's handshake;
    the bound host:port (this machine's name, for 0.0.0.0) and each --allow-origin given are
    taken. (A page whose origin is the very Host it asked, the panel's own page at whatever
    name the browser reached it, is same-origin: Tornado takes it, and it needs the token.)
    The panel says it is plain HTTP and that an SSH tunnel is the way."""
    with Panel("--run", str(recorded), "--bind", "0.0.0.0", "--allow-remote", "--allow-origin", "rig.lab.example:9443",
               log=tmp_path / "panel.err") as panel:
        port = int(panel.origin.rsplit(":", 1)[1])
        host = f"{socket.gethostname()}:{port}"
        assert panel.url.startswith(f"http://{host}/?token=")
        said = {o: upgrade(port, o, host) for o in ("http://evil.example", f"http://evil.example:{port}",
                                                    "http://127.0.0.1:8888", f"http://{socket.gethostname()}:1",
                                                    f"http://{host}", "https://rig.lab.example:9443")}
        printed = "".join(panel.said)
    assert said == {"http://evil.example": 403, f"http://evil.example:{port}": 403, "http://127.0.0.1:8888": 403,
                    f"http://{socket.gethostname()}:1": 403, f"http://{host}": 101, "https://rig.lab.example:9443": 101}
    assert "plain HTTP: the token and the data cross the network in clear; an SSH tunnel (ssh -L" in printed
    assert "refused a websocket from origin http://evil.example: not this panel's (rtctl panel --allow-origin" \
        in panel.stderr()
    from rtctl.panel.server import PanelError, origins_for                 # an origin mistyped: one line

    for bad in ("rig.lab", "http://rig.lab:8765", "rig.lab:99999"):
        with pytest.raises(PanelError, match=re.escape(f"--allow-origin {bad}: give HOST:PORT")):
            origins_for("0.0.0.0", 8765, True, [bad])


def _self_signed(d: Path, name: str) -> tuple[Path, Path]:
    """A self-signed certificate for 127.0.0.1 and its key (openssl, as a rig engineer makes one)."""
    cert, key = d / f"{name}.crt", d / f"{name}.key"
    subprocess.run(["openssl", "req", "-x509", "-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:prime256v1", "-nodes", "-days", "1", "-subj", "/CN=127.0.0.1",
                    "-addext", "subjectAltName=IP:127.0.0.1", "-keyout", str(key), "-out", str(cert)],
                   check=True, capture_output=True, timeout=60)
    return cert, key


@pytest.mark.slow                  # two certificates made and a panel over TLS: ~12 s on a loaded 2-core machine
def test_certfile_and_keyfile_serve_the_panel_over_tls_and_a_bad_pair_is_one_line(recorded, tmp_path):
    """#25 item 2: --certfile/--keyfile serve the page over https (the certificate checked by
    the client), plain HTTP no longer answered; a pair that does not load (a key of another
    certificate, a file that is none, one without the other) is one line and exit 2."""
    import ssl

    cert, key = _self_signed(tmp_path, "panel")
    _, other_key = _self_signed(tmp_path, "other")
    with Panel("--run", str(recorded), "--certfile", str(cert), "--keyfile", str(key), log=tmp_path / "panel.err") as panel:
        assert panel.url.startswith("https://127.0.0.1:")
        ctx = ssl.create_default_context(cafile=str(cert))
        assert urllib.request.urlopen(panel.url, timeout=10, context=ctx).status == 200
        with pytest.raises(OSError):
            urllib.request.urlopen(panel.url.replace("https", "http", 1), timeout=10)
    assert panel_says("--run", str(recorded), "--certfile", str(cert), "--keyfile", str(other_key)) == (
        f"rtctl panel: --certfile {cert} --keyfile {other_key}: not a certificate and its private key in PEM "
        f"(KEY_VALUES_MISMATCH)")
    from rtctl.panel.server import PanelError, _tls_context      # the other bad pairs' lines, in-process

    for certfile, keyfile, says in ((str(recorded / "summary.json"), str(key), "not a certificate and its private key"),
                                    (str(tmp_path / "none.crt"), str(key), f"--certfile {tmp_path / 'none.crt'}: no such file"),
                                    (str(cert), None, "give both --certfile PEM and --keyfile PEM (TLS), or neither")):
        with pytest.raises(PanelError, match=re.escape(says)):
            _tls_context(certfile, keyfile)


def test_a_page_without_the_token_gets_nothing_of_the_rig(recorded, tmp_path):
    """#25 item 2: every page needs the token, on loopback too (TCP says nothing of who asks,
    and the status socket lets only its group watch): the page, autoload.js and the metadata
    are 403 without it or with a wrong one, before any session is made; a client that makes
    up its own session (bokeh.client's, unsigned) is refused at the websocket; the same
    client with the session token that a request with the token got pulls the page's
    document, with the run's traces in it."""
    from bokeh.client import pull_session
    from bokeh.client.session import ClientSession
    from bokeh.util.token import get_session_id

    with Panel("--run", str(recorded), log=tmp_path / "panel.err") as panel:
        status = {}
        for path in ("/", "/?token=", "/?token=" + "x" * 32, "/autoload.js?bokeh-autoload-element=x", "/metadata"):
            try:
                status[path] = urllib.request.urlopen(panel.origin + path, timeout=10).status
            except urllib.error.HTTPError as exc:
                status[path] = exc.code
        assert set(status.values()) == {403}, status
        with pytest.raises(OSError, match="HTTP-Error"):
            pull_session(url=panel.origin)                            # a session id of its own: refused
        with pytest.raises(OSError, match="HTTP-Error"):
            pull_session(url=panel.origin, arguments={"token": panel.url.split("token=")[1]})   # even naming it
        assert wait_for(lambda: panel.stderr().count("refused a websocket request that is not a Bokeh page's: "
                                                     "Invalid token signature") == 2, 10), panel.stderr()
        page = urllib.request.urlopen(panel.url, timeout=10).read().decode()
        token = json.loads(re.search(r'"token":("[^"]+")', page).group(1))

        class Given(ClientSession):                                   # the session the page was given
            @property
            def token(self):
                return token

        got = Given(session_id=get_session_id(token), websocket_url=panel.origin.replace("http", "ws", 1) + "/ws")
        got.pull()
        try:
            traces = got.document.get_model_by_name("traces")
            assert traces is not None and len(traces.data["t"]) > 1000
        finally:
            got.close()


@pytest.mark.slow
@needs_chromium
def test_a_new_run_on_the_same_socket_starts_the_page_anew(browser, tmp_path):
    """The service restarted: after the first run's end, a second daemon on the same socket is
    a new run (its events, its traces from its own start), on the page that stayed open."""
    first = Run(tmp_path / "a", STEPS.format(sim=SIM, d=3, s=2), "panel-steps")
    second = Run(tmp_path / "b", STEPS.format(sim=SIM, d=60, s=59), "panel-steps")     # stopped when seen
    second.runtime.rmdir()
    second.runtime, second.socket, second.tap = first.runtime, first.socket, first.tap
    try:
        with Panel("--socket", str(first.socket), log=tmp_path / "panel.err") as panel:
            page = opened(browser, panel.url)
            first.start()
            until(page, "traces", f"{SPAN}[2] > 2.5", 30)
            first.finished()
            until(page, "state", "m.text == 'ended'", 20)
            second.start()
            until(page, "state", "m.text == 'running'", 30)
            # the second run's trace from its own start, with nothing of the first's before it
            # (both begin at t 0: a page not emptied would hold a trace that goes back in time)
            rising = "(() => { const t = Array.from(m.data.t).filter(Number.isFinite); " \
                     "return t.length > 10 && t[0] < 1 && t[t.length - 1] > 3.5 && t.every((x, i) => !i || x >= t[i - 1]) })()"
            until(page, "traces", rising, 30, show=SPAN)
            assert js(page, "strip", f"m.text.includes({json.dumps(str(second.socket))})") is not None
            second.stopped()                                  # its stop event names its run folder
            until(page, "events", f"m.data.detail.some(d => d.includes({json.dumps(str(second.out))}))", 20)
            assert not js(page, "events", f"m.data.detail.some(d => d.includes({json.dumps(str(first.out))}))")
            page.close()
    finally:
        first.stop()
        second.stop()


# --------------------------------------------------------------------------- the page's writes
def typed(page, css: str, text: str) -> None:
    """``text`` typed into the page's text field of class ``css``, committed as a user does (Enter)."""
    field = page.locator(f".{css} input")
    field.fill(text, force=True)
    field.press("Enter")


def in_force(run: "Run", key: str):
    """The value of ``key`` in force, as the daemon says it (``get`` on its status socket)."""
    from rtctl.runtime.status import request

    return request(run.socket, b"get\n", timeout=5.0)["values"][key]


@pytest.mark.slow                  # a real-time daemon and a browser: the slow set (.ci/run)
@needs_chromium
def test_a_skyhook_ratio_changed_through_the_page_is_recorded_with_the_user(browser, tmp_path):
    """#19 and #25 acceptance: through the page, a bad value shows the daemon's one-line error
    and changes nothing (the daemon's own get says so, no wait); a page of the watching URL is
    refused and nothing reaches the daemon; the ratio changed reaches events.jsonl, data.tdms
    and summary.json with the user's name (the panel's process's) and the page's own client
    (its session and address); a second browser session on the same panel is another client:
    refused while the first controls the tuning, then taking it over, and the two are told
    apart in all three records."""
    import pwd

    from rtctl.runtime.record import read_run_changes

    user = pwd.getpwuid(os.geteuid()).pw_name
    key = "isolation.skyhook_damping_ratio"
    # Long enough for a page that answers slowly (a browser on the run's 2 cores); stopped when
    # done. Changes as often as they come (tuning.min_interval_s 0): the takeover below is not
    # a race with the rate limit.
    rig = tmp_path / "rig.yaml"
    rig.write_text(SIM.read_text() + "\ntuning:\n  min_interval_s: 0\n")
    run = Run(tmp_path, ISOLATION.format(sim=rig).replace("duration_s: 30", "duration_s: 400"), "panel-isolation")
    value = f"m.data.value[m.data.key.indexOf('{key}')]"
    try:
        with Panel("--socket", str(run.socket), log=tmp_path / "panel.err") as panel:
            # (one page at a time beside the first: three pages that load at once on a busy
            # 2-core machine each wait for their data longer than the run lasts)
            page = opened(browser, panel.url)
            run.start()
            until(page, "tuning_values", f"m.data.key.includes('{key}')", 60)
            assert js(page, "tuning_values", value) == "0.3"
            # every page paused once it shows the values (pause holds the traces only): three
            # streaming pages on a busy 2-core machine answer Playwright too slowly
            js(page, "pause", "(m.active = true, true)")
            watcher = opened(browser, panel.watch_url)                         # the watching URL: watch only
            until(watcher, "tuning_values", "m.data.key.length > 0", 60)       # it watches
            js(watcher, "pause", "(m.active = true, true)")
            assert "watching only" in js(watcher, "tune_reply", "m.text")
            # (the value set on the field's model and the click dispatched to the button: on a
            # busy machine typing and clicking into a second streaming page, which Playwright
            # scrolls to and waits on, can outlast its 30 s; the refusal comes before the field is read)
            js(watcher, "tune_input", f"(m.value = '{key}=0.5', true)")
            watcher.locator(".tune_apply button").dispatch_event("click")
            said = until(watcher, "tune_reply", "m.text.includes('refused: this page') ? m.text : null", 20)
            assert "refused: this page was opened with the watching URL" in said
            assert not watcher.errors, watcher.errors
            watcher.close()
            typed(page, "tune_input", f"{key}=abc")
            page.locator(".tune_apply button").click(force=True)
            said = until(page, "tune_reply", "m.text.includes('abc') ? m.text : null", 20, show="m.text")
            assert f"{key}: input should be a valid number, got 'abc'" in said
            assert "<br" not in said and "\n" not in said
            assert in_force(run, key) == 0.3                                   # refused: nothing changed
            typed(page, "tune_input", f"{key}=0.5")
            page.locator(".tune_apply button").click(force=True)
            said = html.unescape(until(page, "tune_reply", "m.text.includes('0.5') ? m.text : null", 30))
            assert "applied at tick" in said and f"{key}: 0.3 -> 0.5" in said
            until(page, "tuning_values", f"{value} == '0.5'", 10)
            # the second session: another client, refused while the first controls the tuning
            other = opened(browser, panel.url)
            until(other, "tuning_values", f"{value} == '0.5'", 60)
            js(other, "pause", "(m.active = true, true)")
            clients = [re.search(r"recorded as (panel \w{8} from 127\.0\.0\.1)<", js(p, "tune_client", "m.text"))
                       for p in (page, other)]
            assert all(clients), [js(p, "tune_client", "m.text") for p in (page, other)]
            mine, theirs = (c.group(1) for c in clients)
            assert mine != theirs
            js(other, "tune_input", f"(m.value = '{key}=0.6', true)")     # (as the watcher's, above)
            other.locator(".tune_apply button").dispatch_event("click")
            said = html.unescape(until(other, "tune_reply", "m.text.includes('controls') ? m.text : null", 20,
                                       show="m.text"))
            assert f"{user} ({mine}) controls the tuning of this run" in said
            assert in_force(run, key) == 0.5
            js(other, "tune_take_over", "(m.active = [0], true)")                # take over the tuning
            other.locator(".tune_apply button").dispatch_event("click")
            said = html.unescape(until(other, "tune_reply", "m.text.includes('0.6') ? m.text : null", 30,
                                       show="m.text"))
            assert f"{key}: 0.5 -> 0.6" in said
            summary = run.stopped()
            assert not page.errors and not other.errors, (page.errors, other.errors)
            page.close()
            other.close()
    finally:
        run.stop()
    events = [json.loads(x) for x in (run.out / "events.jsonl").read_text().splitlines()]
    tuning = [e for e in events if e["event"] in ("tuning", "tuning_refused")]
    assert [(e["accepted"], e["user"], e["client"]) for e in tuning] == \
        [(False, user, mine), (True, user, mine), (False, user, theirs), (True, user, theirs)]
    assert tuning[1]["changes"] == {key: {"old": 0.3, "new": 0.5}}
    assert tuning[3]["changes"] == {key: {"old": 0.5, "new": 0.6}}
    assert tuning[3]["took_over_from"] == f"{user} ({mine})"
    in_file = read_run_changes(run.out)                                        # data.tdms itself
    assert [(r["accepted"], r["user"], r["client"], r["tick"]) for r in in_file] == \
        [(e["accepted"], e["user"], e["client"], e["tick"]) for e in tuning]
    assert [(r["accepted"], r["user"], r["client"], r["tick"]) for r in summary["changes"]] == \
        [(e["accepted"], e["user"], e["client"], e["tick"]) for e in tuning]
    assert "a watch-only page (panel " in panel.stderr() and "tried to write (set): refused" in panel.stderr()


@pytest.mark.slow                  # a real-time daemon and a browser: the slow set (.ci/run)
@needs_chromium
def test_a_capture_armed_from_the_page_holds_the_share_asked_before_a_setpoint_step(browser, tmp_path):
    """#19 acceptance: a capture armed on the page, triggered by a setpoint step, saves a
    file whose pre-trigger share is the one asked, within one tick, and the page lists it."""
    # The step at 40 s: time for a page that answers slowly to arm first; stopped when done.
    exp = (f"kind: experiment\nrig: {SIM}\nname: panel-capture\nduration_s: 60\n"
           "setpoints:\n  all:\n    - hold: {duration_s: 40}\n    - step: {to: 4.6 kgf/cm2 gauge, duration_s: 20}\n")
    run = Run(tmp_path, exp, "panel-capture")
    level = 101325.0 + 4.5 * 98066.5                                        # between 4.4 and 4.6 kgf/cm2 gauge
    try:
        with Panel("--socket", str(run.socket), log=tmp_path / "panel.err") as panel:
            page = opened(browser, panel.url)
            run.start()
            until(page, "capture_channel", "m.options.includes('upper.setpoint_pa')", 30)
            page.locator(".capture_channel select").select_option("upper.setpoint_pa", force=True)
            typed(page, "capture_level", "1e999")                            # not finite: refused by the daemon
            page.locator(".capture_arm button").click(force=True)
            said = until(page, "capture_reply", "m.text.includes('level') ? m.text : null", 20)
            assert "give a finite number" in said
            typed(page, "capture_level", f"{level}")
            typed(page, "capture_pre", "0.3")
            typed(page, "capture_length", "0.8")
            page.locator(".capture_arm button").click(force=True)
            said = until(page, "capture_reply", "m.text.includes('armed:') ? m.text : null", 20)
            assert "upper.setpoint_pa rising" in said
            assert js(page, "state", "m.text") == "running"
            until(page, "captures", "m.data.capture.includes('capture-0001')", 60)
            summary = run.stopped()
            page.close()
    finally:
        run.stop()
    folder = run.out / "captures" / "capture-0001"
    meta = json.loads((folder / "capture.json").read_text())
    data = read_run_data(run.out)
    step = int(data["tick"][np.argmax(data["upper.setpoint_pa"] >= level)])
    assert meta["trigger_tick"] == step and meta["rows"] == 800
    assert abs(meta["trigger_row"] - 0.3 * meta["rows"]) <= 1                # the share asked, within one tick
    got = read_run_data(folder)
    assert len(got["tick"]) == 800 and int(got["tick"][meta["trigger_row"]]) == step
    assert summary["end_reason"] == "signal"


def _bad_http_client(i: int, host: str, port: int, token: str) -> None:
    """One of 200 bad clients of the panel's HTTP and websocket side: garbage, an oversized
    request, a half-closed one, a silent one, a websocket upgrade from a foreign origin, a
    websocket frame of garbage after a good upgrade."""
    import base64
    import random

    rnd = random.Random(i)
    s = socket.create_connection((host, port), timeout=5)
    try:
        kind = i % 6
        if kind == 0:
            s.sendall(bytes(rnd.getrandbits(8) for _ in range(rnd.randint(1, 4000))))
        elif kind == 1:
            s.sendall(b"GET /?token=" + b"A" * 200_000 + b" HTTP/1.1\r\nHost: x\r\n\r\n")
        elif kind == 2:
            s.sendall(b"GET / HTTP/1.1\r\nHost: 127.0.0.1\r\nX-Half: ")
            s.shutdown(socket.SHUT_WR)
        elif kind == 3:
            pass                                                  # connects, says nothing, goes
        else:
            key = base64.b64encode(os.urandom(16)).decode()
            origin = "http://evil.example" if kind == 4 else f"http://{host}:{port}"
            s.sendall((f"GET /ws?token={token} HTTP/1.1\r\nHost: {host}:{port}\r\nUpgrade: websocket\r\n"
                       f"Connection: Upgrade\r\nSec-WebSocket-Key: {key}\r\nSec-WebSocket-Version: 13\r\n"
                       f"Origin: {origin}\r\n\r\n").encode())
            if kind == 5:
                s.sendall(bytes([0x81, 0xFE, 0xFF, 0xFF]) + os.urandom(64))   # a frame far longer than sent
        s.settimeout(0.5)
        try:
            s.recv(65536)
        except OSError:
            pass
    finally:
        s.close()


@pytest.mark.slow                  # a real-time daemon: the slow set, one test at a time (.ci/run)
@needs_chromium
def test_200_bad_clients_on_the_panel_leave_the_run_ticking_and_the_page_served(browser, tmp_path):
    """#19 acceptance (the panel's side; tests/test_tap.py has the tap's): 200 garbage,
    oversized, half-closed and foreign-origin requests on the panel's port while a page
    watches a real-time run: the run completes with no fault and every row, the panel
    still serves the page, and the page's traces still move."""
    run = Run(tmp_path, STEPS.format(sim=SIM, d=120, s=119), "panel-steps")   # stopped below, when done
    try:
        with Panel("--socket", str(run.socket), log=tmp_path / "panel.err") as panel:
            page = opened(browser, panel.url)
            run.start()
            until(page, "state", "m.text == 'running'", 30)
            host, port = panel.origin.split("//")[1].split(":")
            token = panel.url.split("token=")[1]
            threads = [threading.Thread(target=_bad_http_client, args=(i, host, int(port), token)) for i in range(200)]
            for k in range(0, 200, 20):                          # 20 at a time
                for t in threads[k:k + 20]:
                    t.start()
                for t in threads[k:k + 20]:
                    t.join(30)
            assert urllib.request.urlopen(panel.url, timeout=10).status == 200     # still served
            _, _, t1 = until(page, "traces", SPAN, 10)
            until(page, "traces", f"{SPAN}[2] > {t1}", 10)        # still moving
            assert panel.proc.poll() is None
            assert not page.errors, page.errors
            assert js(page, "state", "m.text") == "running"
            page.close()
        summary = run.stopped()                                   # a clean stop, no fault, no row lost
    finally:
        run.stop()
    assert len(read_run_data(run.out)["tick"]) == summary["rows"]
    assert panel.proc.returncode == 0 and "Traceback" not in panel.stderr(), panel.stderr()[-3000:]


def test_an_encrypted_key_is_one_line_not_a_passphrase_prompt(tmp_path):
    """#25 item 2: --keyfile with an encrypted key (a passphrase) is one line naming the key,
    never OpenSSL's prompt on the terminal (which a service's journal would hang on)."""
    from rtctl.panel.server import PanelError, _tls_context

    cert, key = tmp_path / "rig.crt", tmp_path / "rig.key"
    subprocess.run(["openssl", "req", "-x509", "-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:prime256v1",
                    "-days", "1", "-subj", "/CN=127.0.0.1", "-passout", "pass:secret", "-keyout", str(key),
                    "-out", str(cert)], check=True, capture_output=True, timeout=60)
    assert b"ENCRYPTED" in key.read_bytes()
    with pytest.raises(PanelError, match=re.escape(f"--keyfile {key}: the key is encrypted (a passphrase)")):
        _tls_context(str(cert), str(key))


def test_a_refused_read_of_the_settings_keeps_the_pages_last_ones(tmp_path):
    """Guards the panel keeping its last tuning table and captures list when the daemon
    refuses the reads that refresh them (over the reads' rate limit, after the client's one
    wait): a refusal is a reply, not new settings; before, the page's table and list emptied."""
    from rtctl.panel.live import LiveSource
    from rtctl.runtime.status import StatusServer

    refuse = []
    answer = {"get": {"values": {"mpc.alpha": 2.0}, "tunable": {"mpc.alpha": "the forgetting factor"}},
              "captures": {"captures": [{"name": "capture-0001"}]}}

    def handler(word):
        return lambda text, peer: {"refused": f"rtctl {word}: too many requests"} if refuse else answer[word]

    with StatusServer(str(tmp_path / "p.sock"), lambda: {"state": "running"},
                      handlers={w: handler(w) for w in answer}) as srv:
        live = LiveSource(srv.path)
        live._settings()
        assert live.tuning() == ({"mpc.alpha": 2.0}, {"mpc.alpha": "the forgetting factor"})
        assert live.captures() == [{"name": "capture-0001"}]
        refuse.append(True)
        live._settings()
        assert live.tuning() == ({"mpc.alpha": 2.0}, {"mpc.alpha": "the forgetting factor"})
        assert live.captures() == [{"name": "capture-0001"}]

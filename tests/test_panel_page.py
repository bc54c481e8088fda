"""The panel's page (rtctl.panel.page) over a real Bokeh Document, without a browser: when the
traces go out and when the state strip changes (#19: the page's latency with three pages on
2 cores). What the browser then draws is tests/test_panel.py's.

The source is a stand-in for LiveSource with its public face (strip, traces, ...), the
clock a settable one: the page's rules are about time."""

import numpy as np
import pytest

pytest.importorskip("bokeh")
from bokeh.document import Document  # noqa: E402

from rtctl.panel import page as page_mod  # noqa: E402
from rtctl.panel.page import FRAME_GONE_S, STRIP_S, Page  # noqa: E402
from conftest import wait_for  # noqa: E402

COLUMNS = ["t_s", "tick", "upper.setpoint_pa", "upper.pressure_pa", "upper.command_v"]


class Clock:
    def __init__(self):
        self.t = 1000.0

    def monotonic(self):
        return self.t


class Source:
    """What a page reads of a live daemon: a running state, and a new min/max bin per frame."""
    live, title, socket = True, "test", "/nonexistent"

    def __init__(self, columns=COLUMNS):
        self.columns = list(columns)
        self.state, self.t_s, self.fault, self.note = "running", 0.0, None, None
        self.bins, self.wakes, self.forgotten = [], [], 0

    def layout_key(self):
        return (1, tuple(self.columns))

    def strip(self):
        fields = [("fault", "none" if self.fault is None else self.fault, "ok" if self.fault is None else "bad"),
                  ("timing", f"{int(self.t_s * 1000)} ticks", "ok")]
        return {"state": self.state, "headline": f"t {self.t_s:.1f} s", "fields": fields, "note": self.note}

    def frame(self, t_s):
        """A frame of the tap: one bin more (its min and max rows)."""
        row = np.array([t_s, t_s * 1000, 3e5, 3e5 + t_s, 5.0])
        self.bins.append(np.stack([row, row]))
        self.t_s = t_s

    def traces(self, window, cursor):
        n = len(self.bins)
        if cursor is None:
            return np.array(self.bins).reshape(-1, 2, len(self.columns)), n, True, 2000
        return np.array(self.bins[cursor:]).reshape(-1, 2, len(self.columns)), n, False, 2000

    def on_frame(self, wake):
        self.wakes.append(wake)
        return self._forget

    def _forget(self):
        self.forgotten += 1

    def events_since(self, cursor):
        return [], 0, cursor is None

    def transmissibility(self):
        return 0, None, "transmissibility: not an isolation run"

    def tuning(self):
        return None

    def captures(self):
        return None

    def say(self, text):
        pass


@pytest.fixture
def clock(monkeypatch):
    c = Clock()
    monkeypatch.setattr(page_mod, "time", c)
    return c


def _page(source, access="watch"):
    doc = Document()
    return Page(doc, source, access), doc


def _sent(page):
    return page.ping.data["n"][0]


def _draw(page, clock, took_s=0.02):
    """The browser draws the last update: its acknowledgement, ``took_s`` after it went."""
    clock.t = page.sent_at + took_s
    page.ack.data = {"n": [page.sent]}


def test_a_state_change_shows_at_once_and_the_figures_at_most_once_a_second(clock):
    src = Source()
    page, _ = _page(src)
    first = page.strip.text
    assert "t 0.0 s" in first and page.state.text == "running"
    src.t_s = 0.3                                  # new figures within STRIP_S: not yet
    clock.t += STRIP_S / 4
    page._update_strip()
    assert page.strip.text == first
    src.fault = "over_pressure: upper 7.1 bar"     # a field turns bad: at once
    clock.t += STRIP_S / 4
    page._update_strip()
    assert "over_pressure" in page.strip.text
    src.state = "venting"                          # the state: at once, badge and strip
    clock.t += 0.01
    page._update_strip()
    assert page.state.text == "venting"
    shown = page.strip.text
    src.t_s = 0.9
    clock.t += 0.01
    page._update_strip()
    assert page.strip.text == shown                # the figures alone: held
    clock.t += STRIP_S
    page._update_strip()
    assert "t 0.9 s" in page.strip.text            # ... until STRIP_S has gone by
    src.note = "traces: the tap's connection failed"
    clock.t += 0.01
    page._update_strip()
    assert "the tap&#x27;s connection failed" in page.strip.text


def test_the_traces_go_out_with_a_frame_of_the_tap_and_the_poll_sends_only_when_frames_stop(clock):
    src = Source()
    page, _ = _page(src)
    page.channels.value = ["upper.pressure_pa"]
    src.frame(0.1)
    page._on_frame()                               # the first window: everything so far
    assert _sent(page) == 1 and list(page.traces.data["t"]) == [0.1, 0.1]
    clock.t += 0.05
    src.frame(0.2)
    page._on_frame()                               # not drawn yet: nothing goes
    assert _sent(page) == 1
    _draw(page, clock, took_s=0.06)                # drawn 60 ms after it went
    clock.t += 0.03                                # the rest (as long as that took) not over
    page._poll_traces()                            # frames come: the poll sends nothing
    assert _sent(page) == 1
    clock.t += 0.04
    page._poll_traces()                            # rest over, but frames come: the next frame's
    assert _sent(page) == 1
    src.frame(0.3)
    page._on_frame()
    assert _sent(page) == 2 and list(page.traces.data["t"])[-1] == 0.3
    assert list(page.traces.data["t"]) == [0.1, 0.1, 0.2, 0.2, 0.3, 0.3]   # nothing lost on the way
    _draw(page, clock)
    src.frame(0.4)                                 # a last bin, then the run ends: no frame more
    clock.t += FRAME_GONE_S / 2
    page._poll_traces()
    assert _sent(page) == 2                        # frames may still come
    clock.t += FRAME_GONE_S
    page._poll_traces()
    assert _sent(page) == 3 and list(page.traces.data["t"])[-1] == 0.4


def test_a_frame_of_the_tap_wakes_the_page_on_its_documents_next_tick_and_a_closed_page_forgets(clock):
    """The source's traces thread calls the wake-up: it may only queue the page's work on the
    Document's loop (Bokeh's models are not thread-safe), and the page's next tick sends."""
    from bokeh.server.callbacks import NextTickCallback

    src = Source()
    page, doc = _page(src)
    page.channels.value = ["upper.pressure_pa"]
    assert len(src.wakes) == 1                     # one wake-up per page
    src.frame(0.1)
    src.wakes[0]()                                 # as the traces thread does
    assert _sent(page) == 0                        # nothing sent from that thread
    queued = [cb for cb in doc.session_callbacks if isinstance(cb, NextTickCallback)]
    assert len(queued) == 1
    queued[0].callback()                           # the Document's loop runs it
    assert _sent(page) == 1 and list(page.traces.data["t"]) == [0.1, 0.1]
    assert src.forgotten == 0
    for cb in doc.session_destroyed_callbacks:     # the session ends (the tab closed)
        cb(None)
    assert src.forgotten == 1                      # a page gone: its wake-up is dropped


def test_a_paused_page_gets_no_traces_and_resumes_with_the_whole_window(clock):
    src = Source()
    page, _ = _page(src)
    page.channels.value = ["upper.pressure_pa"]
    src.frame(0.1)
    page._on_frame()
    _draw(page, clock)
    page.pause.active = True
    for t in (0.2, 0.3):
        clock.t += 0.1
        src.frame(t)
        page._on_frame()
    assert _sent(page) == 1 and list(page.traces.data["t"])[-1] == 0.1
    page.pause.active = False
    clock.t += 0.1
    src.frame(0.4)
    page._on_frame()
    assert _sent(page) == 2 and list(page.traces.data["t"]) == [0.1, 0.1, 0.2, 0.2, 0.3, 0.3, 0.4, 0.4]


class Writes(Source):
    """The source's writes: each request the page would send to the daemon."""

    def __init__(self):
        super().__init__()
        self.sent, self.said = [], []

    def request(self, line, timeout):
        self.sent.append(line)
        return {"applied": {}, "tick": 1, "t_s": 0.001}

    def say(self, text):
        self.said.append(text)


@pytest.fixture
def parses(monkeypatch):
    """How often the tuning field is parsed: calls of the real shlex.split and yaml.safe_load
    (one given megabytes fails the test at once instead of parsing them for minutes)."""
    import shlex

    import yaml

    calls = {"shlex": 0, "yaml": 0}

    def counted(name, real):
        def f(text, *a, **k):
            calls[name] += 1
            assert len(text) < 1_000_000, f"{name} was given {len(text)} characters to parse"
            return real(text, *a, **k)
        return f

    monkeypatch.setattr(shlex, "split", counted("shlex", shlex.split))
    monkeypatch.setattr(yaml, "safe_load", counted("yaml", yaml.safe_load))
    return calls


def test_a_20_mb_field_is_refused_before_it_is_parsed(parses):
    """#25 item 2: a page of the watching URL that sends a 20 MB tuning field is refused in
    one line with shlex and YAML never called and nothing sent (the field's parse would hold
    Bokeh's event loop, every page's, for seconds); a page of the tuning URL is refused
    unparsed too past MAX_FIELD; a field of the usual size is parsed and sent."""
    from rtctl.panel.controls import MAX_FIELD, NO_TOKEN, TuningForm

    huge = "isolation.skyhook_damping_ratio=" + "'0" * 10_000_000
    src = Writes()
    watch = TuningForm(Document(), src, can_write=False, client="panel aaaaaaaa from 192.0.2.7")
    watch.field.value = huge
    watch.submit(dry_run=False)
    assert NO_TOKEN in watch.reply.text and parses == {"shlex": 0, "yaml": 0} and src.sent == []
    assert src.said == ["a watch-only page (panel aaaaaaaa from 192.0.2.7) tried to write (set): refused"]
    tune = TuningForm(Document(), src, can_write=True, client="panel bbbbbbbb from 192.0.2.8")
    tune.field.value = huge
    tune.submit(dry_run=False)
    assert f"{len(huge)} characters; at most {MAX_FIELD}" in tune.reply.text
    assert parses == {"shlex": 0, "yaml": 0} and src.sent == []
    tune.field.value = "isolation.skyhook_damping_ratio=0.5"
    tune.submit(dry_run=False)
    assert parses["shlex"] == 1 and parses["yaml"] == 1
    assert wait_for(lambda: len(src.sent) == 1, 10)
    assert b'"client": "panel bbbbbbbb from 192.0.2.8"' in src.sent[0]


def test_a_page_without_a_token_holds_one_line_and_nothing_of_the_rig():
    """A session made without the panel's token (were Bokeh's own refusals bypassed) builds no
    page: one line, no traces, no callbacks, the source never asked."""
    class Asked(Source):
        def layout_key(self):
            raise AssertionError("the source was asked")

    doc = Document()
    Page(doc, Asked(), None)
    assert [r.name for r in doc.roots] == ["no_token"] and not doc.session_callbacks


def test_two_sessions_are_two_clients_within_the_tuners_64_characters():
    """Each page's changes are recorded under its own session and address, told apart, and
    the longest address still fits the tuner's 64 characters with the session in it."""
    from rtctl.panel.page import client_of

    a, b = client_of("3fa9c2d1XYZ.sig", "127.0.0.1"), client_of("77e0b5aaXYZ.sig", "127.0.0.1")
    assert a == "panel 3fa9c2d1 from 127.0.0.1" and a != b
    v6 = client_of("3fa9c2d1XYZ", "0000:0000:0000:0000:0000:ffff:255.255.255.255")
    assert len(v6) <= 64 and v6.startswith("panel 3fa9c2d1 from ")

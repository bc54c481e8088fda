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


def _page(source):
    doc = Document()
    return Page(doc, source), doc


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

"""The page of ``rtctl panel``: one Bokeh document per open browser tab, fed from a source.

Laid out top to bottom: the title; the state strip (the state's badge, then the daemon's
figures: fault, degraded, timing, MPC steps, outer loop, recording, and the panel's own
problems such as a tap that refused it); the transmissibility's line (what was estimated
over which span, its peak and the predicted one); the controls (the channels, the window, pause; on a
recorded run the span of the run shown); then the traces, one plot per unit, every plot on
one time axis (zoom and pan with Bokeh's tools), beside a column with the transmissibility
(|T| measured and predicted, its coherence), the events, the tuning form and the triggered
captures (:mod:`rtctl.panel.controls`; on a recorded run, the changes made and the captures
saved).

The traces come from :meth:`LiveSource.traces` up to ten times a second, as the tap's frames
come, streamed into one ``ColumnDataSource`` (``traces``: ``t`` and a column per channel shown)
with a rollover of the window's points; the rest four times a second, the strip's figures at
most once a second. Bokeh draws everything; no JavaScript of ours but the one line
that acknowledges an update once it is drawn (the flow control). Not real-time: the panel's
process (Bokeh's event loop).

What costs the browser: in BokehJS a change of any Div's text lays the whole root out again
(every plot and table measured: about half of a 2-core machine's renderer at the strip's
four changes a second, measured with Chrome's profiler). So the title, the state strip and the
transmissibility's line, which change all the time, are a root of their own (``header``), the
rest another (``root``), and the flow control's counters are ColumnDataSources, which have no
view at all. Three pages on 2 cores (``benchmarks/bench_panel.py``) drew a tick 0.69 s late at
the 95th percentile before four changes: an update goes with a frame of the tap, never with a
poll that finds it up to 0.1 s old; the strip's figures once a second; the transmissibility's
line in the header; the traces 1 px wide (docs/panel.md, "What it costs the run", has the numbers
after).
"""

from __future__ import annotations

import html
import secrets
import time

import numpy as np

from bokeh.layouts import column, row
from bokeh.models import (ColumnDataSource, CustomJS, DataRange1d, DataTable, Div, Legend, LegendItem, MultiChoice,
                          RangeSlider, Range1d, Select, Span, TableColumn, Toggle)
from bokeh.palettes import Category10_10
from bokeh.plotting import figure

from rtctl.panel import tf, tf6
from rtctl.panel.controls import CaptureForm, TuningForm, recorded_block
from rtctl.panel.traces import GROUPS, WINDOWS_S, default_channels, group_of, plotted, points

__all__ = ["Page", "window_label", "access_of", "client_of", "TRACE_MS", "SLOW_MS", "TUNE", "WATCH"]

TRACE_MS = 100                   # the traces, ten times a second
SLOW_MS = 250                    # the strip, the events, the transmissibility
STRIP_S = 1.0                    # the strip's figures at most once a second (a state, a level or a note at once)
FRAME_GONE_S = 0.25              # no frame of the tap this long: the poll sends what is left
LINE_PX = 1.0                    # a trace's width: 1 px draws as Skia's hairline (see Page.on_channels)
DEFAULT_WINDOW_S = 10
ACK_TIMEOUT_S = 2.0              # an update the page has not acknowledged this long: the next goes anyway
MAX_REST_S = 1.0                 # the longest rest between two updates (see Page._may_send)
WHOLE = "whole run"
SIDE_PX = 470
TUNE, WATCH = "tune", "watch"    # what a page's token lets it do
CLIENT_CHARS = 64                # the tuner keeps a client's name to this many characters
NO_TOKEN_PAGE = "this page has no token of the panel's: open one of the URLs that rtctl panel printed"
STRIP_PX = 60                    # three lines of the strip
TF_NOTE_PX = 20                  # one line: the transmissibility's
BADGE = {"running": "#2e7d32", "starting": "#1565c0", "degraded": "#ef6c00", "venting": "#ef6c00",
         "fault": "#c62828", "vented": "#546e7a", "ended": "#37474f", "waiting": "#78909c"}
LEVEL = {"ok": "#2e7d32", "warn": "#ef6c00", "bad": "#c62828", "": "#333"}


def window_label(w: float) -> str:
    return f"{w:g} s" if w < 60 else f"{w / 60:g} min"


def access_of(given: str | None, tokens: dict[str, str]) -> str | None:
    """Which of ``tokens`` (``{access: token}``, :mod:`rtctl.panel.server`'s) ``given`` is,
    compared in constant time with every one of them (the time says nothing of which
    matched); None for none."""
    got = None
    raw = (given or "").encode(errors="replace")
    for access, token in tokens.items():
        if secrets.compare_digest(raw, token.encode()):
            got = access
    return got


def client_of(session_id: str | None, address: str | None) -> str:
    """The name a page's changes are recorded under (the tuner's ``client``, at most 64
    characters): its Bokeh session, shortened, and the browser's address, so that two people
    on one panel are told apart in events.jsonl, data.tdms and summary.json
    (``panel 3fa9c2d1 from 10.0.0.5``; through an SSH tunnel the address is the tunnel's)."""
    return f"panel {(session_id or '?')[:8]} from {address or '?'}"[:CLIENT_CHARS]


class Page:
    """One browser tab's document over ``source`` (a LiveSource or a ReplaySource).
    ``access``: what the page's token lets it do (``"tune"``: watch, tune, capture;
    ``"watch"``: watch only; None: nothing, the page holds one line and nothing of the rig);
    ``client``: the name its changes are recorded under (:func:`client_of`)."""

    def __init__(self, doc, source, access: str | None, client: str = "panel") -> None:
        self.doc, self.source, self.access, self.client = doc, source, access, client
        self.can_write = access == TUNE
        doc.title = "rtctl panel"
        if access not in (TUNE, WATCH):
            doc.add_root(Div(text=html.escape(NO_TOKEN_PAGE), name="no_token"))
            return
        self.key, self.root = None, None
        # Flow control: the page says which update it has drawn (the browser copies ``ping``'s
        # number into ``ack`` after the frame that drew it), and the next goes only then, after
        # a rest as long as that update took (:meth:`_may_send`). A page that draws slower than
        # the updates come (a busy machine) gets fewer, each with everything since the last,
        # instead of a queue that grows, and keeps half its time for the user's clicks and keys.
        self.ping = ColumnDataSource({"n": [0]}, name="ping")
        self.ack = ColumnDataSource({"n": [0]}, name="ack")
        self.ping.js_on_change("data", CustomJS(args={"ack": self.ack}, code=(
            "const n = cb_obj.data.n; requestAnimationFrame(() => setTimeout(() => { ack.data = {n: n} }, 0))")))
        self.ack.on_change("data", lambda attr, old, new: self._acked(new["n"][0]))
        self.sent, self.taken, self.sent_at, self.taken_at = 0, 0, 0.0, 0.0
        doc.add_root(self.ping)                  # no view: models of the document only
        doc.add_root(self.ack)
        self.build()
        # The traces go out as the tap's bins come in (ten times a second: a block of the
        # loop's), so that the newest point a page gets is as young as it can be: an update
        # that may not go yet (the last one not drawn, or its rest not over) waits for the next
        # frame, which brings younger points, not for a poll. The poll at TRACE_MS sends only
        # when frames stop coming (a run's last bins, the first window of a page); the strip
        # and the rest at SLOW_MS.
        self.frame_at = 0.0
        if getattr(source, "live", False):
            undo = source.on_frame(lambda: doc.add_next_tick_callback(self._on_frame))
            doc.on_session_destroyed(lambda ctx: undo())
        doc.add_periodic_callback(self._poll_traces, TRACE_MS)
        doc.add_periodic_callback(self.update_slow, SLOW_MS)

    @classmethod
    def for_session(cls, doc, source, tokens: dict[str, str]) -> "Page":
        """The page of a session Bokeh's server made: its access from the request's
        ``?token=`` (:func:`access_of`), its client from the session's id and address."""
        ctx = doc.session_context
        req = getattr(ctx, "request", None)
        given = req.arguments.get("token", [b""])[0].decode(errors="replace") if req is not None else ""
        address = getattr(req, "remote_ip", None) if req is not None else None
        return cls(doc, source, access_of(given, tokens), client_of(getattr(ctx, "id", None), address))

    # ------------------------------------------------------------------ layout
    def build(self) -> None:
        """The page for the source's channels: the strip alone until they are known, then the
        whole page, as a new root (BokehJS draws it from scratch; the old root's names are
        cleared, as BokehJS keeps the models that fell out of the page). A new run on other
        channels builds it again; on the same ones, :meth:`reset` empties it."""
        src = self.source
        if self.root is not None:
            for root in (self.header, self.root):
                for m in root.references():
                    m.name = None
                self.doc.remove_root(root)
        self.key, self._strip_html, self._strip_news, self._strip_at = src.layout_key(), None, None, 0.0
        self.columns = list(src.columns)
        self.index = {c: i for i, c in enumerate(self.columns)}
        chans = plotted(self.columns)
        self.cursor, self.ev_cursor, self.ev_rows, self.tf_version = None, None, [], None
        self.tf_version_ranged = None
        self.title = Div(text=f"<b>rtctl panel</b> &middot; {html.escape(src.title)}", name="title")
        self.state = Div(text="", name="state", width=130)
        self.strip = Div(text="", name="strip", sizing_mode="stretch_width", height=STRIP_PX,
                         styles={"overflow": "hidden"})     # a fixed height: the page does not jump
        # The transmissibility's line (what was estimated, its peak, the predicted peak) changes
        # with every estimate: here in the header, as the strip, since a Div's change in the
        # page's root lays every plot and table out again (a trace update behind it waited
        # ~40-100 ms on 2 cores, every 2 s on each page). One line, the whole text on hover.
        self.tf_note = Div(text="", name="tf_note", sizing_mode="stretch_width", height=TF_NOTE_PX,
                           styles={"overflow": "hidden", "white-space": "nowrap", "text-overflow": "ellipsis"})
        self.header = column([self.title, row(self.state, self.strip, sizing_mode="stretch_width"), self.tf_note],
                             sizing_mode="stretch_width", name="header")
        if not self.columns:                     # no daemon, or no tap yet: the strip alone
            self.lines, self.figures, self.forms = {}, [], []
            self.traces = ColumnDataSource({"t": []}, name="traces")
            self.root = column([Div(text="<i>the traces, the events and the transmissibility come with the "
                                         "run's channels, from its tap</i>")], sizing_mode="stretch_width",
                               name="root")
            self.doc.add_root(self.header)
            self.doc.add_root(self.root)
            self._update_strip()
            return
        if src.live:                                   # the writes: rtctl set and rtctl capture
            self.forms = [TuningForm(self.doc, src, self.can_write, self.client),
                          CaptureForm(self.doc, src, self.can_write, chans)]
            writes = [f.block for f in self.forms]
        else:                                          # a recorded run: what was changed and captured
            self.forms, writes = [], [recorded_block(src.run, src.summary)]
        side = column([*self._tf_block(), *self._tf6_block(), *self._events_block(), *writes], width=SIDE_PX)
        six = tf6.is_platform(self.columns)
        for fig in self.tf_figures:
            fig.visible = not six and tf.channels_for(self.columns) is not None
        for fig in self.tf6_figures:
            fig.visible = six
        self.channels = MultiChoice(title="channels", options=chans, value=default_channels(self.columns),
                                    name="channels", sizing_mode="stretch_width")
        self.channels.on_change("value", lambda attr, old, new: self.on_channels())
        windows = [window_label(w) for w in WINDOWS_S] + ([] if src.live else [WHOLE])
        self.window = Select(title="window", options=windows, name="window", width=110,
                             value=window_label(DEFAULT_WINDOW_S) if src.live else WHOLE)
        self.window.on_change("value", lambda attr, old, new: self.on_window())
        controls = [self.channels, self.window]
        if src.live:
            self.pause = Toggle(label="pause", name="pause", active=False, width=90, margin=(24, 5, 5, 5))
            self.pause.on_change("active", lambda attr, old, new: self.on_pause())
            controls.append(self.pause)
            self.x_range = DataRange1d(follow="end", follow_interval=float(DEFAULT_WINDOW_S), range_padding=0,
                                       only_visible=True)
        else:
            t0, t1 = src.span_s
            self.span = RangeSlider(title="span of the run shown, s", start=t0, end=t1, value=(t0, t1),
                                    step=max((t1 - t0) / 2000, 1e-3), name="span", sizing_mode="stretch_width")
            self.span.on_change("value_throttled", lambda attr, old, new: self.load_span())
            self.x_range = DataRange1d(range_padding=0, only_visible=True)
        # One source for every trace: the bins' times and a column per channel shown, streamed
        # as one message per update (a source per channel was a message each: on 2 cores the
        # page then got its update 0.1-0.3 s later). A line is made when its channel is first
        # chosen, its column with it (:meth:`on_channels`).
        self.traces = ColumnDataSource({"t": []}, name="traces")
        self.figures, self.group_fig, self.lines = [], {}, {}
        for g in GROUPS:
            if not any(group_of(c) is g for c in chans):
                continue
            fig = figure(height=175, sizing_mode="stretch_width", x_range=self.x_range, title=g.title,
                         y_axis_label=g.unit, tools="xpan,xwheel_zoom,box_zoom,reset,save,crosshair",
                         active_scroll="xwheel_zoom", name=f"plot:{g.key}", visible=False)
            fig.xaxis.axis_label = "run time, s"
            fig.min_border_left = 80                  # the y axis' room fixed: its labels change as
                                                      # the data does, and a new width is a new layout
            fig.add_layout(Legend(items=[], location="top_left", click_policy="hide", label_text_font_size="8pt",
                                  background_fill_alpha=0.6))
            self.figures.append(fig)
            self.group_fig[g.key] = fig
        self.colour = {c: Category10_10[[m for m in chans if group_of(m) is group_of(c)].index(c) % 10]
                       for c in chans}
        traces = column(self.figures, sizing_mode="stretch_width")
        self.root = column([row(controls, sizing_mode="stretch_width"), *([self.span] if not src.live else []),
                            row(traces, side, sizing_mode="stretch_width")], sizing_mode="stretch_width", name="root")
        # the lines made before the roots go in: each renderer added to a model of the document
        # has Bokeh collect the document's models again (a platform's 32 default lines: 8 s)
        self.on_channels(load=False)
        self.doc.add_root(self.header)
        self.doc.add_root(self.root)
        if not src.live:
            self.load_span()
        self.update_slow()

    def _tf_block(self) -> list:
        self.tf_cds = ColumnDataSource({"f": [], "db": [], "coherence": []}, name="tf")
        self.tf_pred = ColumnDataSource({"f": [], "db": []}, name="tf_predicted")
        # Ranges of their own until the first estimate: a DataRange1d without data has BokehJS
        # try again at every frame (a busy page for nothing).
        mag = figure(x_axis_type="log", height=230, width=SIDE_PX, title="transmissibility: payload / base",
                     x_range=Range1d(0.3, 30.0), y_range=Range1d(-40.0, 20.0), y_axis_label="|T| dB",
                     tools="pan,wheel_zoom,box_zoom,reset,save", name="plot:tf")
        mag.line("f", "db", source=self.tf_cds, color="#1f77b4", line_width=1.5, legend_label="measured (H1)")
        mag.line("f", "db", source=self.tf_pred, color="#d62728", line_dash="dashed", line_width=1.2,
                 legend_label="predicted (cascade.json)")
        mag.add_layout(Span(location=0, dimension="width", line_color="#999", line_width=0.8))
        mag.legend.location = "bottom_left"
        mag.legend.label_text_font_size = "8pt"
        coh = figure(x_axis_type="log", height=120, width=SIDE_PX, x_range=mag.x_range, y_range=(0, 1.05),
                     y_axis_label="coherence", tools="pan,wheel_zoom,reset", name="plot:coherence")
        coh.line("f", "coherence", source=self.tf_cds, color="#2ca02c", line_width=1.2)
        coh.xaxis.axis_label = "frequency, Hz"
        self.tf_figures = (mag, coh)
        self.tf_mag = mag
        return [mag, coh]

    def _tf6_block(self) -> list:
        """A platform's six diagonal entries of the 6x6 (payload axis i over base axis i), two
        a row: the measured H1 so far and the predicted dashed (:mod:`rtctl.panel.tf6`)."""
        self.tf6_cds = ColumnDataSource({"f": [], **{a: [] for a in tf6.AXES}}, name="tf6")
        self.tf6_pred = ColumnDataSource({"f": [], **{a: [] for a in tf6.AXES}}, name="tf6_predicted")
        self.tf6_figures = []
        for a in tf6.AXES:
            fig = figure(x_axis_type="log", height=150, width=SIDE_PX // 2, title=f"payload {a} / base {a}",
                         x_range=Range1d(0.3, 30.0), y_range=Range1d(-40.0, 30.0), y_axis_label="dB",
                         tools="pan,wheel_zoom,box_zoom,reset,save", name=f"plot:tf6:{a}", visible=False)
            fig.line("f", a, source=self.tf6_cds, color="#1f77b4", line_width=1.3)
            fig.line("f", a, source=self.tf6_pred, color="#d62728", line_dash="dashed", line_width=1.1)
            fig.add_layout(Span(location=0, dimension="width", line_color="#999", line_width=0.8))
            fig.title.text_font_size = "9pt"
            fig.xaxis.major_label_text_font_size = fig.yaxis.major_label_text_font_size = "7pt"
            self.tf6_figures.append(fig)
        return [row(self.tf6_figures[k: k + 2]) for k in range(0, 6, 2)]

    def _events_block(self) -> list:
        self.ev_cds = ColumnDataSource({k: [] for k in ("time", "t_s", "event", "level", "detail")}, name="events")
        table = DataTable(source=self.ev_cds, width=SIDE_PX, height=300, index_position=None, name="events_table",
                          columns=[TableColumn(field="time", title="time", width=62),
                                   TableColumn(field="t_s", title="t s", width=62),
                                   TableColumn(field="event", title="event", width=90),
                                   TableColumn(field="detail", title="detail", width=256)])
        return [Div(text="<b>events</b> (events.jsonl, newest first)", width=SIDE_PX), table]

    # ------------------------------------------------------------------ the controls
    def on_channels(self, load: bool = True) -> None:
        """The channels chosen: a line for each (made the first time, in its unit's plot), the
        shared source's columns for them alone (a channel not shown costs nothing), then the
        data again from the source (the next update sends everything: ``cursor`` None)."""
        chosen = [c for c in self.channels.value if c in self.colour]
        for c in [c for c in self.lines if c not in chosen]:   # the lines go first, then their columns
            r, fig = self.lines.pop(c)
            fig.renderers = [x for x in fig.renderers if x is not r]
        self.traces.data = {"t": [], **{c: [] for c in chosen}}
        for c in chosen:
            if c not in self.lines:
                g = group_of(c)
                fig = self.group_fig[g.key]
                # LINE_PX, not more: Chromium draws a canvas in software (Skia) without a GPU, and
                # a stroke 1 px wide goes Skia's hairline path, a wider one is stroked into a
                # polygon first: 1.2 px cost the renderer ~110 ms an update against ~70 ms
                # (benchmarks/bench_panel.py's page, three pages on 2 cores, 2026-12-22).
                self.lines[c] = (fig.line("t", c, source=self.traces, color=self.colour[c], line_width=LINE_PX), fig)
        for fig in self.figures:
            shown = [(c, r) for c, (r, f) in self.lines.items() if f is fig]
            fig.visible = bool(shown)
            fig.legend.items = [LegendItem(label=c, renderers=[r]) for c, r in shown]
        if load:
            self.cursor = None
            if not self.source.live:
                self.load_span()

    def _window_index(self) -> int | None:
        labels = [window_label(w) for w in WINDOWS_S]
        return labels.index(self.window.value) if self.window.value in labels else None

    def on_window(self) -> None:
        i = self._window_index()
        if self.source.live:
            self.x_range.follow_interval = float(WINDOWS_S[i])
            self.cursor = None
            return
        t0, t1 = self.source.span_s
        if i is None:
            self.span.value = (t0, t1)
        else:
            lo = max(t0, min(self.span.value[0], t1 - WINDOWS_S[i]))
            self.span.value = (lo, min(t1, lo + WINDOWS_S[i]))
        self.load_span()

    def on_pause(self) -> None:
        self.pause.label = "paused: resume" if self.pause.active else "pause"
        self.cursor = None

    # ------------------------------------------------------------------ the data
    def _columns(self, bins: np.ndarray, idx: dict) -> dict:
        """The shared source's columns from min/max bins: the times, each line's channel in its unit."""
        t = bins[:, :, idx["t_s"]].ravel()
        return {"t": t, **{c: points(bins, idx["t_s"], idx[c], group_of(c).scale)[1] for c in self.lines}}

    def _acked(self, n) -> None:
        try:
            n = int(n)
        except (TypeError, ValueError):
            return
        if n > self.taken:
            self.taken, self.taken_at = n, time.monotonic()

    def _may_send(self) -> bool:
        """Whether the next update may go: the last one drawn, and a rest since as long as it
        took from its sending to its drawing (at most MAX_REST_S), so that drawing the traces
        keeps a slow page busy half the time at most; or the last one unacknowledged for
        ACK_TIMEOUT_S (a page reloaded, an acknowledgement lost)."""
        now = time.monotonic()
        if now - self.sent_at > ACK_TIMEOUT_S:
            return True
        return self.taken >= self.sent and now - self.taken_at >= min(self.taken_at - self.sent_at, MAX_REST_S)

    def _sent(self) -> None:
        self.sent += 1
        self.sent_at = time.monotonic()
        self.ping.data = {"n": [self.sent]}

    def _on_frame(self) -> None:
        self.frame_at = time.monotonic()
        self.update_traces()

    def _poll_traces(self) -> None:
        if time.monotonic() - self.frame_at > FRAME_GONE_S:
            self.update_traces()

    def update_traces(self) -> None:
        if not self.source.live or not self.columns or self.pause.active or self.key != self.source.layout_key():
            return
        if not self._may_send():
            return
        bins, cursor, fresh, keep = self.source.traces(self._window_index(), self.cursor)
        if bins is None or (not fresh and not len(bins)):
            return
        self.cursor = cursor
        data = self._columns(bins, self.index)
        if fresh:
            self.traces.data = data
        else:
            self.traces.stream(data, rollover=keep)
        self._sent()

    def load_span(self) -> None:
        """A recorded run: the span the slider shows, in bins of about 2000 points."""
        t0, t1 = self.span.value
        bins, idx = self.source.span(t0, t1, list(self.lines))
        self.traces.data = self._columns(bins, idx)

    def update_slow(self) -> None:
        key = self.source.layout_key()
        if key != self.key:
            if key[1] == self.key[1]:            # a new run on the same channels: the same page, emptied
                self.reset(key)
            else:
                self.build()
                return
        self._update_strip()
        if not self.columns:
            return
        self._update_events()
        self._update_tf()
        for form in self.forms:
            form.update()

    def reset(self, key: tuple) -> None:
        """A new run: every plot and list emptied, then filled from the new run's data."""
        self.key = key
        self.cursor, self.ev_cursor, self.ev_rows, self.tf_version = None, None, [], None
        self.traces.data = {k: [] for k in self.traces.data}
        for cds in (self.ev_cds, self.tf_cds, self.tf_pred, self.tf6_cds, self.tf6_pred):
            cds.data = {k: [] for k in cds.data}
        for form in self.forms:
            form.reset()

    def _update_strip(self) -> None:
        s = self.source.strip()
        text = html.escape(s["state"])
        if text != self.state.text:
            self.state.text = text
            self.state.styles = {"background": BADGE.get(s["state"], "#455a64"), "color": "white",
                                 "font-weight": "bold", "font-size": "15px", "padding": "6px 10px",
                                 "border-radius": "4px", "text-align": "center"}
        parts = [f"<span style='color:#333'>{html.escape(s['headline'])}</span>"]
        parts += [f"<span style='margin-right:14px'><b>{html.escape(label)}</b> "
                  f"<span style='color:{LEVEL.get(level, '#333')}'>{html.escape(text)}</span></span>"
                  for label, text, level in s["fields"]]
        if s.get("note"):
            parts.append(f"<span style='color:#c62828'><b>{html.escape(s['note'])}</b></span>")
        body = "<div style='font-size:12.5px;line-height:1.5'>" + parts[0] + "<br>" + " ".join(parts[1:]) + "</div>"
        # A new text lays the header out again in the browser (~10 ms of a renderer on 2 cores):
        # the figures (time, ticks, counters) at most every STRIP_S; what a user must see at
        # once (the state, a field turning warn or bad, a new field, the panel's note) at once.
        news = (s["state"], tuple((label, level) for label, _, level in s["fields"]), s.get("note"))
        now, urgent = time.monotonic(), news != self._strip_news
        self._strip_news = news
        if body != self._strip_html and (urgent or now - self._strip_at >= STRIP_S):
            self._strip_html, self._strip_at = body, now
            self.strip.text = body

    def _update_events(self) -> None:
        rows, cursor, fresh = self.source.events_since(self.ev_cursor)
        if not fresh and not rows:
            return
        self.ev_cursor = cursor
        self.ev_rows = (rows[::-1] + ([] if fresh else self.ev_rows))[:500]
        self.ev_cds.data = {k: [r[k] for r in self.ev_rows] for k in ("time", "t_s", "event", "level", "detail")}

    def _update_tf(self) -> None:
        version, curve, text = self.source.transmissibility()
        if version == self.tf_version:
            return
        self.tf_version = version
        self.tf_note.text = f"<span style='font-size:12px' title='{html.escape(text)}'>{html.escape(text)}</span>"
        if curve is None:
            return
        if curve.get("six"):
            self._update_tf6(version, curve)
            return
        self.tf_cds.data = {"f": curve["frequency_hz"], "db": curve["magnitude_db"], "coherence": curve["coherence"]}
        db = [curve["magnitude_db"]]
        if curve["predicted_hz"] is not None:
            self.tf_pred.data = {"f": curve["predicted_hz"], "db": curve["predicted_db"]}
            db.append(curve["predicted_db"])
        f, db = curve["frequency_hz"], np.concatenate(db)
        db = db[np.isfinite(db)]
        if len(f) and len(db) and self.tf_version_ranged is None:     # once: the user may zoom after
            self.tf_version_ranged = version
            self.tf_mag.x_range.update(start=float(f[0]), end=float(f[-1]))
            self.tf_mag.y_range.update(start=float(db.min()) - 3.0, end=float(db.max()) + 3.0)

    def _update_tf6(self, version, curve: dict) -> None:
        """A platform's six diagonal entries of the estimate so far, the predicted beside them;
        the ranges once, from the first estimate (the user may zoom after)."""
        self.tf6_cds.data = {"f": curve["frequency_hz"], **curve["diagonal_db"]}
        dbs = list(curve["diagonal_db"].values())
        if curve["predicted_hz"] is not None:
            self.tf6_pred.data = {"f": curve["predicted_hz"], **curve["predicted_db"]}
            dbs += list(curve["predicted_db"].values())
        f = curve["frequency_hz"]
        db = np.concatenate(dbs)
        db = db[np.isfinite(db)]
        if len(f) and len(db) and self.tf_version_ranged is None:
            self.tf_version_ranged = version
            for fig in self.tf6_figures:
                fig.x_range.update(start=float(f[0]), end=float(f[-1]))
                fig.y_range.update(start=max(float(db.min()), float(db.max()) - 60.0) - 3.0, end=float(db.max()) + 3.0)

"""The page's writes: the tuning form (``rtctl set`` from the browser) and the captures
(``rtctl capture`` from the browser), with what is in force and what was saved.

Both go to the daemon's status socket as the command line's requests do (``set {json}``,
``capture {json}``), from the panel's process: the daemon checks them as it checks any
(the same schema, rules, rate limit and one controller at a time; ``SO_PEERCRED`` gives it
the panel's user, and the client is the page's own, its Bokeh session and the browser's
address, ``panel 3fa9c2d1 from 10.0.0.5``: two people on one panel are two clients, each
recorded as who they are, one controlling the tuning at a time). Before anything of a write
is looked at, the page must have been opened with the tuning URL that ``rtctl panel``
printed (``Page.can_write``, its token compared in constant time): a page of the watching
URL may watch, and each write it tries is refused here in one line, before its field is
parsed; a field longer than :data:`MAX_FIELD` characters is refused unparsed too (a page
that sent megabytes would otherwise hold Bokeh's event loop, every page's, in ``shlex``
and YAML for seconds). A request
waits in a worker thread of the panel (a group waits for its tick, up to seconds), never in
Bokeh's event loop; its reply comes back to the page in one line.

On a recorded run (``--run DIR``) the same places list the changes made during the run
(``summary.json``'s ``changes``) and the captures saved in it, read-only.
"""

from __future__ import annotations

import concurrent.futures as cf
import html
import json
import shlex
from functools import partial
from typing import Callable

from bokeh.layouts import column, row
from bokeh.models import Button, CheckboxGroup, ColumnDataSource, DataTable, Div, Select, TableColumn, TextInput

from rtctl.runtime.capture import EDGES, MODES, captures_in
from rtctl.runtime.status import parse_assignment, set_line

__all__ = ["TuningForm", "CaptureForm", "NO_TOKEN", "MAX_FIELD", "WIDTH"]

WIDTH = 470
MAX_FIELD = 4096                 # the tuning field's characters: a group of changes is a line, not a file
NO_TOKEN = ("refused: this page was opened with the watching URL, not the tuning one (rtctl panel printed "
            "both): it may watch, not tune or capture")
WATCH_ONLY = "watching only: this page was opened with the watching URL, so its writes are refused"
OK, BAD, MUTED = "#2e7d32", "#c62828", "#555"
_pool = cf.ThreadPoolExecutor(max_workers=2, thread_name_prefix="rtctl-panel-write")


def _line(text: str, color: str) -> str:
    return f"<span style='color:{color};font-size:12.5px'>{html.escape(text, quote=False)}</span>"


def _show(v) -> str:
    return json.dumps(v)


def applied_line(reply: dict) -> str:
    """One line of an accepted (or dry-run) ``set``'s reply, as ``rtctl set`` prints it."""
    done = reply.get("applied") or reply.get("would_apply") or {}
    what = ", ".join(f"{k}: {_show(c.get('old'))} -> {_show(c.get('new'))}" for k, c in done.items())
    if "would_apply" in reply:
        return f"would apply (dry run; nothing changed): {what}"
    ramp = f", ramped over {reply['ramp_s']:g} s" if reply.get("ramp_s") else ""
    return f"applied at tick {reply.get('tick')} (t {reply.get('t_s', 0.0):.3f} s){ramp}: {what}"


class _Form:
    """What the two forms share: the page's document, the write permission, the requests in
    a worker thread with the reply back on the document's own loop."""

    def __init__(self, doc, source, can_write: bool, client: str = "panel") -> None:
        self.doc, self.source, self.can_write, self.client = doc, source, can_write, client

    def _may_write(self, reply_div: Div, what: str) -> bool:
        """Whether this page may write; if not, its one line on the page and the panel's
        terminal. Checked before anything of the request is read."""
        if self.can_write:
            return True
        reply_div.text = _line(NO_TOKEN, BAD)
        self.source.say(f"a watch-only page ({self.client}) tried to write ({what}): refused")
        return False

    def _send(self, reply_div: Div, line: bytes, timeout: float, said: Callable[[dict], tuple[str, str]]) -> None:
        reply_div.text = _line("sent; waiting for the daemon's reply ...", MUTED)

        def done(fut) -> None:
            try:
                text, color = said(fut.result())
            except Exception as exc:                  # no daemon, a closed socket: one line
                text, color = f"refused: {exc}", BAD
            reply_div.text = _line(text, color)

        def back(fut) -> None:                       # the worker's thread: the reply to the page's loop
            try:
                self.doc.add_next_tick_callback(partial(done, fut))
            except Exception:                        # the page was closed meanwhile: nobody to tell
                pass

        _pool.submit(self.source.request, line, timeout).add_done_callback(back)


class TuningForm(_Form):
    """``rtctl set`` from the page: the values in force (a click on one puts ``KEY=VALUE`` in
    the field), the field (``KEY=VALUE [KEY=VALUE ...]``, applied together on one tick),
    apply, dry run, take over, and the daemon's reply in one line."""

    def __init__(self, doc, source, can_write: bool, client: str = "panel") -> None:
        super().__init__(doc, source, can_write, client)
        head = Div(text="<b>tuning</b> (rtctl set: checked as the file is, applied on one tick)", width=WIDTH)
        self.values = ColumnDataSource({"key": [], "value": [], "what": []}, name="tuning_values")
        self.table = DataTable(source=self.values, width=WIDTH, height=200, index_position=None,
                               name="tuning_table",
                               columns=[TableColumn(field="key", title="setting", width=200),
                                        TableColumn(field="value", title="in force", width=70),
                                        TableColumn(field="what", title="", width=200)])
        self.values.selected.on_change("indices", lambda attr, old, new: self._pick(new))
        self.field = TextInput(title="KEY=VALUE, several together: space between", name="tune_input", css_classes=["tune_input"],
                               placeholder="isolation.skyhook_damping_ratio=0.5", width=WIDTH,
                               max_length=MAX_FIELD)
        self.apply = Button(label="apply", name="tune_apply", css_classes=["tune_apply"], button_type="primary", width=90)
        self.dry = Button(label="dry run", name="tune_dry", css_classes=["tune_dry"], width=90)
        self.take_over = CheckboxGroup(labels=["take over the tuning (recorded)"], active=[], name="tune_take_over", css_classes=["tune_take_over"])
        self.reply = Div(text="" if can_write else _line(WATCH_ONLY, MUTED), name="tune_reply", width=WIDTH)
        self.who = Div(text=_line(f"this page's changes are recorded as {client}", MUTED), name="tune_client",
                       width=WIDTH)
        self.apply.on_click(lambda: self.submit(dry_run=False))
        self.dry.on_click(lambda: self.submit(dry_run=True))
        self.block = column([head, self.table, self.field, row(self.apply, self.dry, self.take_over), self.reply,
                             self.who],
                            width=WIDTH, name="tuning")
        self._shown = None

    def _pick(self, indices) -> None:
        if indices:
            k, v = self.values.data["key"][indices[0]], self.values.data["value"][indices[0]]
            self.field.value = f"{k}={v}"          # as JSON: '"4.5 kgf/cm2 gauge"' stays one value

    def submit(self, dry_run: bool) -> None:
        if not self._may_write(self.reply, "set"):
            return
        text = self.field.value or ""
        if len(text) > MAX_FIELD:
            self.reply.text = _line(f"rtctl set: the field holds {len(text)} characters; at most {MAX_FIELD} "
                                    f"(KEY=VALUE, several together: space between)", BAD)
            return
        try:
            parts = shlex.split(text)
            if not parts:
                raise ValueError("give KEY=VALUE (e.g. isolation.skyhook_damping_ratio=0.5)")
            changes = dict(parse_assignment(p) for p in parts)
        except ValueError as exc:
            self.reply.text = _line(f"rtctl set: {exc}", BAD)
            return
        line = set_line(changes, dry_run=dry_run, client=self.client, take_over=bool(self.take_over.active))

        def said(reply: dict) -> tuple[str, str]:
            if "refused" in reply:
                return reply["refused"], BAD
            return applied_line(reply), OK

        self._send(self.reply, line, 20.0, said)

    def reset(self) -> None:
        self._shown = None
        self.values.data = {k: [] for k in self.values.data}
        self.reply.text = "" if self.can_write else _line(WATCH_ONLY, MUTED)

    def update(self) -> None:
        """The values in force, as the daemon last said them (``get``)."""
        got = self.source.tuning()
        if got is None or got == self._shown:
            return
        self._shown = got
        values, what = got
        self.values.data = {"key": list(values), "value": [_show(v) for v in values.values()],
                            "what": [what.get(k, "") for k in values]}


class CaptureForm(_Form):
    """``rtctl capture`` from the page: channel, level (SI), edge, pre-trigger share, length,
    mode; arm, disarm; the captures saved in the run folder, newest first."""

    def __init__(self, doc, source, can_write: bool, channels: list[str]) -> None:
        super().__init__(doc, source, can_write)
        head = Div(text="<b>triggered capture</b> (rtctl capture: exact to the tick, saved in the run folder)",
                   width=WIDTH)
        first = next((c for c in channels if c.endswith("setpoint_pa")), channels[0] if channels else "")
        self.channel = Select(title="channel", options=channels, value=first, name="capture_channel", css_classes=["capture_channel"], width=220)
        self.level = TextInput(title="level (SI: Pa, V, m/s ...)", name="capture_level", css_classes=["capture_level"], width=150)
        self.edge = Select(title="edge", options=list(EDGES), value="rising", name="capture_edge", css_classes=["capture_edge"], width=90)
        self.pre = TextInput(title="pre-trigger share", value="0.2", name="capture_pre", css_classes=["capture_pre"], width=110)
        self.length = TextInput(title="length, s", value="1.0", name="capture_length", css_classes=["capture_length"], width=90)
        self.mode = Select(title="mode", options=list(MODES), value="single", name="capture_mode", css_classes=["capture_mode"], width=90)
        self.arm = Button(label="arm", name="capture_arm", css_classes=["capture_arm"], button_type="primary", width=90)
        self.stop = Button(label="disarm all", name="capture_stop", css_classes=["capture_stop"], width=90)
        self.reply = Div(text="", name="capture_reply", width=WIDTH)
        self.saved = ColumnDataSource({k: [] for k in ("capture", "channel", "trigger", "rows", "by")},
                                      name="captures")
        table = DataTable(source=self.saved, width=WIDTH, height=140, index_position=None, name="captures_table",
                          columns=[TableColumn(field="capture", title="folder", width=110),
                                   TableColumn(field="channel", title="trigger", width=190),
                                   TableColumn(field="trigger", title="tick", width=60),
                                   TableColumn(field="rows", title="rows", width=50),
                                   TableColumn(field="by", title="by", width=60)])
        self.arm.on_click(self.submit)
        self.stop.on_click(self.disarm)
        self.block = column([head, row(self.channel, self.level, self.edge),
                             row(self.pre, self.length, self.mode), row(self.arm, self.stop), self.reply, table],
                            width=WIDTH, name="captures_block")
        self._shown = None

    def submit(self) -> None:
        if not self._may_write(self.reply, "capture"):
            return
        num = {}
        for key, w in (("level", self.level), ("pre", self.pre), ("length_s", self.length)):
            try:
                num[key] = float(w.value)
            except ValueError:
                self.reply.text = _line(f"rtctl capture: {key} {w.value!r}: give a number", BAD)
                return
        level, pre, length = num["level"], num["pre"], num["length_s"]
        req = {"channel": self.channel.value, "level": level, "edge": self.edge.value, "pre": pre,
               "length_s": length, "mode": self.mode.value}

        def said(reply: dict) -> tuple[str, str]:
            if "refused" in reply:
                return reply["refused"], BAD
            return (f"armed: trigger {reply['armed']}, {req['channel']} {req['edge']} through {level:g}; "
                    f"captures into {reply['saves_to']}", OK)

        self._send(self.reply, b"capture " + json.dumps(req).encode() + b"\n", 5.0, said)

    def disarm(self) -> None:
        if not self._may_write(self.reply, "capture stop"):
            return
        self._send(self.reply, b'capture {"stop": true}\n', 5.0,
                   lambda reply: ("every trigger disarmed", OK) if reply.get("stopped") else (str(reply), BAD))

    def reset(self) -> None:
        self._shown = None
        self.saved.data = {k: [] for k in self.saved.data}
        self.reply.text = ""

    def update(self) -> None:
        got = self.source.captures()
        if got is None or got == self._shown:
            return
        self._shown = got
        rows = got[::-1]
        self.saved.data = {"capture": [f"capture-{c['capture']:04d}" for c in rows],
                           "channel": [f"{c['channel']} {c['edge']} {c['level']:g}" for c in rows],
                           "trigger": ["auto" if c.get("auto") else c.get("trigger_tick") for c in rows],
                           "rows": [c.get("rows") for c in rows], "by": [c.get("armed_by") for c in rows]}


def recorded_block(run, summary: dict | None) -> column:
    """A recorded run's changes (accepted or refused, with who and when) and its captures."""
    changes = (summary or {}).get("changes") or []
    ch = ColumnDataSource({"t_s": [round(c.get("t_s") or 0.0, 3) for c in changes],
                           "user": [f"{c.get('user')} ({c.get('client') or 'cli'})" for c in changes],
                           "what": [("" if c.get("accepted") else "refused: ") +
                                    ", ".join(f"{k}: {_show(v.get('old'))} -> {_show(v.get('new'))}"
                                              for k, v in (c.get("changes") or {}).items()) for c in changes]},
                          name="tuning_values")
    caps = captures_in(run)
    cp = ColumnDataSource({"capture": [f"capture-{c['capture']:04d}" for c in caps],
                           "channel": [f"{c['channel']} {c['edge']} {c['level']:g}" for c in caps]}, name="captures")
    return column([Div(text=f"<b>changes made during the run</b> ({len(changes)}; rtctl set)", width=WIDTH),
                   DataTable(source=ch, width=WIDTH, height=120, index_position=None,
                             columns=[TableColumn(field="t_s", title="t s", width=60),
                                      TableColumn(field="user", title="by", width=110),
                                      TableColumn(field="what", title="change", width=300)]),
                   Div(text=f"<b>captures saved</b> ({len(caps)}; in {html.escape(str(run))}/captures)", width=WIDTH),
                   DataTable(source=cp, width=WIDTH, height=100, index_position=None,
                             columns=[TableColumn(field="capture", title="folder", width=120),
                                      TableColumn(field="channel", title="trigger", width=340)])],
                  width=WIDTH, name="tuning")

"""``rtctl panel``'s source on a running daemon (a recorded run: :mod:`rtctl.panel.replay`).

:class:`LiveSource` runs three threads in the panel's process, whatever the number of open
pages:

- the status poller: ``status`` on the daemon's socket every 0.25 s (``rtctl.runtime.status.
  query``), the run folder's events.jsonl tailed (``run_dir`` of the reply), and once the
  daemon is gone its summary.json. A daemon that answers again afterwards (the service
  restarted) is a new run: the page starts anew. No daemon at the start: it waits for one;
- the traces: one subscription to the live tap (``tap`` of the reply), every channel in
  min/max bins of a few ticks, merged into each window's level (:class:`traces.Levels`);
- in an isolation run, the transmissibility: a second subscription, at the full rate, of
  the state and the base's and payload's sensors (:mod:`rtctl.panel.tf`).

A tap that refuses the panel (all its subscribers taken) or is not there is retried every
2 s, and the strip says so; the status goes on. The daemon never waits for the panel: the tap
drops a subscriber that falls behind (the levels then show a gap), and a panel killed costs
the run nothing. Not real-time: the panel's process.
"""

from __future__ import annotations

import sys
import threading
import time
from pathlib import Path
from typing import Callable

import numpy as np

from rtctl.panel import strip, tf
from rtctl.panel.store import EventTail, Store, read_summary
from rtctl.panel.traces import Levels, base_bin
from rtctl.runtime.status import StatusError, query, request
from rtctl.runtime.tap import Subscription, TapError

__all__ = ["LiveSource"]

POLL_S = 0.25                    # the status, 4 times a second
SETTINGS_EVERY = 4               # the values in force and the captures saved: every 4th poll (1 s)
GONE_AFTER = 2                   # unanswered requests in a row: the daemon is gone
RETRY_S = 2.0                    # a tap that refused or is not there, tried again
TF_MIN_S = 2.0                   # the transmissibility at most every 2 s, and at most 5 % of a core


def _say(line: str) -> None:
    """What the panel tells its terminal (or journal): a subscription made or refused, a run
    begun or gone."""
    print(f"rtctl panel: {line}", file=sys.stderr, flush=True)


class LiveSource(Store):
    """A running daemon, from its status socket ``socket`` (see the module docstring).
    ``start()`` starts the threads, ``close()`` ends the subscriptions."""

    live = True

    def __init__(self, socket: str | Path, *, poll_s: float = POLL_S, retry_s: float = RETRY_S,
                 say: Callable[[str], None] | None = None) -> None:
        super().__init__()
        self.socket, self.poll_s, self.retry_s = Path(socket), poll_s, retry_s
        self.say = say or _say
        self.status: dict | None = None       # the last reply
        self.alive = False
        self.why: str | None = None           # no daemon (yet, or any more): the client's line
        self.summary: dict | None = None
        self.run_dir: Path | None = None
        self.generation = 0                   # a new run: the page starts anew
        self.columns: list[str] = []
        self.levels: Levels | None = None
        self.tap_note: str | None = "traces: waiting for the daemon"
        self._tuning: tuple[dict, dict] | None = None     # (values in force, what each is), from get
        self._captures: list[dict] | None = None
        self._closing = threading.Event()
        self._subs: set = set()
        self._on_frame: set[Callable[[], None]] = set()    # the pages' wake-ups (on_frame)
        self._threads = [threading.Thread(target=f, name=f"rtctl-panel-{n}", daemon=True)
                         for n, f in (("status", self._poll), ("traces", self._traces), ("tf", self._tf))]

    @property
    def title(self) -> str:
        return f"live from {self.socket}"

    def start(self) -> "LiveSource":
        for t in self._threads:
            t.start()
        return self

    def close(self) -> None:
        self._closing.set()
        with self.lock:
            subs = list(self._subs)
        for s in subs:
            s.close()

    def on_frame(self, wake: Callable[[], None]) -> Callable[[], None]:
        """Call ``wake`` (from the traces thread: it must be thread-safe, as Bokeh's
        ``Document.add_next_tick_callback`` is) each time the tap's bins come in, so that a
        page sends them at once rather than at its next poll; the function that undoes it."""
        with self.lock:
            self._on_frame.add(wake)
        return lambda: self._forget(wake)

    def _forget(self, wake: Callable[[], None]) -> None:
        with self.lock:                  # the traces thread copies the set under the lock
            self._on_frame.discard(wake)

    # ------------------------------------------------------------------ what the page asks
    def layout_key(self) -> tuple:
        """Changes when the page must be built anew (a new run, the channels known)."""
        with self.lock:
            return self.generation, tuple(self.columns)

    def strip(self) -> dict:
        with self.lock:
            st, alive, why, summary = self.status, self.alive, self.why, self.summary
            note = self.tap_note
        if st is None:
            return {"state": "waiting", "headline": f"no daemon at {self.socket} yet ({why}): waiting for one",
                    "fields": [], "note": None}
        if not alive:
            return strip.ended(st, why or "the daemon is gone", summary)
        out = strip.of_status(st)
        out["note"] = note
        return out

    def traces(self, window: int, cursor: int | None) -> tuple[np.ndarray | None, int | None, bool, int]:
        """The bins of window ``window`` after ``cursor`` (``Levels.since``), and the points a
        page keeps for it; None bins before the tap has answered."""
        with self.lock:
            if self.levels is None:
                return None, None, True, 0
            return (*self.levels.since(window, cursor), self.levels.keep_points(window))

    def tuning(self) -> tuple[dict, dict] | None:
        """The values in force and what each is (the daemon's ``get``, at most 1 s old)."""
        with self.lock:
            return self._tuning

    def captures(self) -> list[dict] | None:
        """The captures saved in the run folder (the daemon's ``captures``), oldest first."""
        with self.lock:
            return self._captures

    def request(self, line: bytes, timeout: float) -> dict:
        """One write (``set {json}``, ``capture {json}``) to the daemon; its reply. Blocks:
        called in the page's worker thread. The reply's refusal is a reply, not an error."""
        try:
            reply = request(self.socket, line, timeout)
        except StatusError as exc:
            return {"refused": str(exc)}
        self._settings()
        return reply

    def _settings(self) -> None:
        for line, key in ((b"get\n", "_tuning"), (b"captures\n", "_captures")):
            try:
                got = request(self.socket, line, 2.0)
            except StatusError:
                continue                          # an rtctl without the request, or gone: keep the last
            if "refused" in got:                  # over the reads' rate limit even after its wait: keep the last
                continue
            val = (got.get("values") or {}, got.get("tunable") or {}) if key == "_tuning" else got.get("captures")
            with self.lock:
                setattr(self, key, val)

    # ------------------------------------------------------------------ the threads
    def _sleep(self, s: float) -> bool:
        return self._closing.wait(s)

    def _poll(self) -> None:
        tail: EventTail | None = None
        fails = polls = 0
        while not self._closing.is_set():
            try:
                st = query(self.socket, timeout=2.0)
            except StatusError as exc:
                fails += 1
                with self.lock:
                    self.why = str(exc)
                    gone = fails >= GONE_AFTER and self.alive
                    if fails >= GONE_AFTER:
                        self.alive = False
                    run = self.run_dir if self.status is not None and self.summary is None else None
                if gone:
                    self.say(f"the daemon is gone ({exc}); the page keeps the run's last data")
                if tail is not None:
                    self._add_events(tail.poll())
                if run is not None:
                    s = read_summary(run)
                    with self.lock:
                        self.summary = s
                self._sleep(self.poll_s if self.status is not None else self.retry_s / 4)
                continue
            fails = 0
            run = Path(st["run_dir"]) if st.get("run_dir") else None
            with self.lock:
                last = self.status
                new = last is None or run != self.run_dir or (st.get("tick") or 0) < (last.get("tick") or 0)
                begun = new or not self.alive
                if new:
                    if last is not None:                      # not the first: a new run
                        self.generation += 1
                        self.columns, self.levels, self.summary = [], None, None
                        self._tuning = self._captures = None
                        self._events.clear()
                        self.tf_curve, self.tf_text = None, "transmissibility: waiting for the run's channels"
                        self.tf_version += 1
                    self.run_dir = run
                    tail = EventTail(run / "events.jsonl") if run is not None else None
                    if run is None:
                        self._events.append({"time": "", "t_s": "", "event": "-", "level": "warning",
                                             "detail": "the daemon does not say its run folder: no events"})
                        self._events_total += 1
                self.status, self.alive, self.why = st, True, None
            if begun:
                self.say(f"watching {st.get('experiment')} on {st.get('backend')} ({self.socket}; run folder {run})")
            if tail is not None:
                self._add_events(tail.poll())
            polls = 0 if begun else polls + 1
            if polls % SETTINGS_EVERY == 0:
                self._settings()
            self._sleep(self.poll_s)

    def _live(self) -> tuple[dict | None, int]:
        with self.lock:
            return (self.status if self.alive else None), self.generation

    def _subscribe(self, st: dict, gen: int, what: str, **kw) -> Subscription | None:
        """A subscription to the daemon's tap, or None (the strip's note says why)."""
        path = st.get("tap")
        if not path:
            self._note(gen, f"{what}: this daemon serves no live tap (an rtctl without one)")
            return None
        try:
            sub = Subscription(path, timeout_s=2.0, **kw)
        except TapError as exc:
            self._note(gen, f"{what}: {exc}; trying again every {self.retry_s:g} s")
            return None
        with self.lock:
            if gen != self.generation or self._closing.is_set():
                sub.close()
                return None
            self._subs.add(sub)
        return sub

    def _note(self, gen: int, text: str | None) -> None:
        with self.lock:
            changed = gen == self.generation and text != self.tap_note
            if changed:
                self.tap_note = text
        if changed and text:
            self.say(text)

    def _drop(self, sub: Subscription) -> None:
        with self.lock:
            self._subs.discard(sub)
        sub.close()

    def _traces(self) -> None:
        while not self._closing.is_set():
            st, gen = self._live()
            if st is None:
                self._sleep(0.1)
                continue
            tick, t_s = st.get("tick") or 0, st.get("t_s") or 0.0
            period = t_s / tick if tick > 0 and t_s > 0 else 1e-3
            sub = self._subscribe(st, gen, "traces", bin_ticks=base_bin(period))
            if sub is None:
                self._sleep(self.retry_s)
                continue
            with self.lock:
                if self.levels is None or self.columns != sub.columns:
                    self.columns = list(sub.columns)
                    self.levels = Levels(sub.columns, sub.header["period_s"], sub.header["bin_ticks"],
                                         sub.header.get("block_rows", 100))
                self.tap_note = None
                levels = self.levels
            self.say(f"traces: subscribed to the tap {sub.path} ({len(sub.columns)} channels, min/max bins of "
                     f"{sub.header['bin_ticks']} ticks)")
            try:
                for frame in sub:
                    if frame.kind == "minmax":
                        with self.lock:
                            if gen != self.generation:
                                break
                            levels.push(frame.seq, frame.data)
                            wakes = list(self._on_frame)
                        for wake in wakes:
                            try:
                                wake()
                            except Exception:            # a page going away: its own poll is gone too
                                self._forget(wake)
            except (OSError, TapError) as exc:
                self._note(gen, f"traces: the tap's connection failed ({exc}); subscribing again")
            finally:
                self._drop(sub)
            self._sleep(0.5)

    def _tf(self) -> None:
        while not self._closing.is_set():
            st, gen = self._live()
            with self.lock:
                columns, run = list(self.columns), self.run_dir
            if st is None or not columns:
                self._sleep(0.2)
                continue
            chans = tf.channels_for(columns)
            if chans is None:
                self._set_tf(None, "transmissibility: not an isolation run (no base and payload sensors recorded)")
                while self._live()[1] == gen and not self._closing.is_set():
                    self._sleep(0.5)
                continue
            sub = self._subscribe(st, gen, "transmissibility", channels=chans)
            if sub is None:
                self._sleep(self.retry_s)
                continue
            est = tf.live_for(sub.columns, run)
            self.say(f"transmissibility: subscribed to the tap {sub.path} ({', '.join(chans)} at the full rate)")
            next_at = time.monotonic() + 1.0
            try:
                for frame in sub:
                    if self._live()[1] != gen:
                        break
                    if not est.rows and (st.get("tick") or 0) <= tf.BACKFILL_TICKS:
                        est.backfill(frame.data[0, 1])          # the rows before the panel began
                    est.push(frame.data)
                    if time.monotonic() >= next_at:
                        next_at = self._estimate(est)
            except (OSError, TapError):
                pass
            finally:
                self._drop(sub)
            if est.rows:
                self._estimate(est)
            self._sleep(0.5)

    def _estimate(self, est) -> float:
        """The curve so far into the page's hands; when to estimate again (at most 5 % of a core)."""
        t0 = time.monotonic()
        try:
            curve, text = est.curve()
        except Exception as exc:                  # never the end of the panel: say it
            curve, text = None, f"transmissibility: the estimate failed ({exc.__class__.__name__}: {exc})"
        self._set_tf(curve, text)
        spent = time.monotonic() - t0
        return time.monotonic() + max(TF_MIN_S, 20.0 * spent)

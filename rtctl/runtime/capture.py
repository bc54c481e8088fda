"""Triggered capture, as halscope does it, on every tick of a running rtctl.

``rtctl capture --channel upper.setpoint_pa --level 5.3e5 --edge rising --pre 0.2 --length-s 2``
(or the status socket's ``capture {json}`` request, which the panel uses) arms a trigger in
the recorder's writer process, which sees every tick as the blocks pass (the same place as
the live tap: the loop does nothing more for it). The trigger is exact to the tick: the
first tick whose reading crosses ``level`` (rising: the tick before below, this one at or
above; falling: the reverse; either). A capture holds ``length`` ticks, ``pre`` of them (a
share) before the trigger tick, and is saved into the run folder as a run folder of its
own, ``captures/capture-0001/`` (``data.tdms``, group ``ticks``, the recorded columns;
``capture.json``, the trigger and who armed it), which ``rtctl plot`` and ``rtctl export``
open as any run.

Modes: ``single`` (one capture, then disarmed), ``normal`` (re-armed after each capture, up
to ``count``), ``auto`` (as normal, and a capture of the last ticks when no trigger came
within a capture's length: the scope's free-running view). Not real-time: the writer
process (and, for the request's checks, the status server's thread).

The disk: the captures of a run have a budget of their own (``recording.captures_max_gb``,
:data:`CAPTURES_MAX_GB` by default), and never take the space ``recording.min_free_gb``
keeps for the run's own record. A capture that would pass either is refused at arm time
(:func:`budget_refusal`: a capture's size is known from its length) or, armed for many,
stopped when it gets there (the trigger disarmed, the cause in the index and, by the
daemon, in events.jsonl; ``rtctl capture`` says it in one line); the run goes on. The writer
appends each capture saved, and each stop, to ``captures/index.jsonl``, which
:class:`CaptureIndex` reads only as it grows: ``captures`` never rereads every capture.json.
"""

from __future__ import annotations

import json
import math
import os
import shutil
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import numpy as np

__all__ = ["CaptureSpec", "Captures", "CaptureIndex", "check_request", "captures_in", "capture_bytes",
           "budget_refusal", "MAX_CAPTURE_S", "MAX_ARMED", "CAPTURES_MAX_GB", "INDEX"]

MAX_CAPTURE_S = 60.0          # the longest capture (its rows are held in the writer)
MAX_ARMED = 4                 # triggers armed at once
#: The captures' budget by default, 10^9 bytes (recording.captures_max_gb): a week of heavy
#: use never meets it. The longest capture (60 s at 1 kHz of the strut's 19 channels, 8 bytes
#: each) is 9.1 MB; 30 of those a day for 7 days is 1.9 GB, and 200 a day (one every ~7
#: minutes around the clock) 12.8 GB.
CAPTURES_MAX_GB = 20.0
INDEX = "index.jsonl"         # captures/index.jsonl: one line per capture saved, and per stop
_SEGMENT_OVERHEAD = 4096      # a capture file's TDMS metadata and its capture.json, bytes (at most)
EDGES = ("rising", "falling", "either")
MODES = ("single", "normal", "auto")


@dataclass(frozen=True)
class CaptureSpec:
    """One armed trigger (checked by :func:`check_request`)."""

    id: int
    channel: str
    level: float
    edge: str
    pre_rows: int
    length_rows: int
    mode: str
    count: int                   # captures to take (single: 1)
    armed_by: str
    armed_tick: int


def check_request(req, columns: Sequence[str], rate_hz: float) -> dict:
    """The capture request's fields, checked (one line naming the field and what is allowed,
    as a ValueError): ``channel`` (a recorded one), ``level`` (finite), ``edge``, ``pre``
    (0..1 of the capture before the trigger), ``length_s`` (at most :data:`MAX_CAPTURE_S`),
    ``mode``, ``count``."""
    if not isinstance(req, dict):
        raise ValueError('the request is capture {"channel": ..., "level": ..., "edge": "rising", "pre": 0.2, '
                         '"length_s": 2.0, "mode": "single"}')
    unknown = set(req) - {"channel", "level", "edge", "pre", "length_s", "mode", "count"}
    if unknown:
        raise ValueError(f"{sorted(unknown)[0]}: unknown; allowed: channel, level, edge, pre, length_s, mode, count")
    ch = req.get("channel")
    if ch not in columns or ch in ("t_s", "tick"):
        raise ValueError(f"channel {ch!r}: not a recorded channel; the run records "
                         f"{', '.join(c for c in columns if c not in ('t_s', 'tick'))}")
    level = req.get("level")
    if isinstance(level, bool) or not isinstance(level, (int, float)) or not math.isfinite(level):
        raise ValueError(f"level {level!r}: give a finite number, in the channel's unit (SI)")
    edge = req.get("edge", "rising")
    if edge not in EDGES:
        raise ValueError(f"edge {edge!r}: give one of {', '.join(EDGES)}")
    pre = req.get("pre", 0.1)
    if isinstance(pre, bool) or not isinstance(pre, (int, float)) or not 0.0 <= pre <= 1.0:
        raise ValueError(f"pre {pre!r}: give the share of the capture before the trigger, 0..1")
    length = req.get("length_s", 1.0)
    if isinstance(length, bool) or not isinstance(length, (int, float)) or not 0.0 < length <= MAX_CAPTURE_S:
        raise ValueError(f"length_s {length!r}: give seconds, more than 0 and at most {MAX_CAPTURE_S:g}")
    mode = req.get("mode", "single")
    if mode not in MODES:
        raise ValueError(f"mode {mode!r}: give one of {', '.join(MODES)}")
    count = req.get("count", 1 if mode == "single" else 10)
    if isinstance(count, bool) or not isinstance(count, int) or not 1 <= count <= 1000 or (mode == "single" and count != 1):
        raise ValueError(f"count {count!r}: give 1..1000 captures (single: 1)")
    rows = max(2, round(length * rate_hz))
    return {"channel": ch, "level": float(level), "edge": edge, "pre_rows": min(rows - 1, round(pre * rows)),
            "length_rows": rows, "mode": mode, "count": count}


def capture_bytes(rows: int, width: int) -> int:
    """A capture's bytes on the disk: its rows of float64 and its file's metadata."""
    return 8 * int(rows) * int(width) + _SEGMENT_OVERHEAD


def budget_refusal(spec: dict, width: int, used_bytes: int, max_bytes: float | None, folder: Path,
                   min_free_bytes: float | None) -> str | None:
    """Why a capture of ``spec`` (``check_request``'s) cannot be armed (one line), or None: the
    captures' budget ``max_bytes`` with ``used_bytes`` taken, or the free space of ``folder``'s
    disk, which keeps ``min_free_bytes`` for the run's record."""
    need = capture_bytes(spec["length_rows"], width)
    size = f"a capture of {spec['length_rows']} rows takes {need / 1e6:.1f} MB"
    if max_bytes is not None and used_bytes + need > max_bytes:
        return (f"{size}; the captures have {max(0.0, max_bytes - used_bytes) / 1e6:.1f} MB left of their budget "
                f"(recording.captures_max_gb {max_bytes / 1e9:g}, {used_bytes / 1e6:.1f} MB used): nothing armed")
    try:
        free = shutil.disk_usage(folder).free
    except OSError:
        return None
    if free - need < (min_free_bytes or 0.0):
        return (f"{size}; the disk has {free / 1e9:.3f} GB free, and recording.min_free_gb "
                f"{(min_free_bytes or 0.0) / 1e9:g} is kept for the run's record: nothing armed")
    return None


class CaptureIndex:
    """The captures of a run folder as its ``captures/index.jsonl`` says, read only as it
    grows (its new lines since the last call): what was saved, the bytes they take, the
    triggers stopped and why. Without an index (a run older than it), their capture.json,
    read once. Any thread (a lock of its own)."""

    def __init__(self, run_dir: str | Path) -> None:
        self.path = Path(run_dir, "captures", INDEX)
        self.run_dir = Path(run_dir)
        self._lock = threading.Lock()
        self._at = 0
        self._legacy = None
        self.captures: list[dict] = []
        self.stopped: list[dict] = []
        self.bytes = 0

    def read(self) -> "CaptureIndex":
        with self._lock:
            try:
                size = self.path.stat().st_size
            except OSError:
                size = None
            if size is None:                            # a run older than the index: read once
                if self._legacy is None:
                    self._legacy = [c for c in map(_meta, sorted(Path(self.run_dir, "captures").glob(
                        "capture-*/capture.json"))) if c is not None]
                    self.captures = list(self._legacy)
                return self
            if self._legacy is not None or size < self._at:     # an index now, or a new one: from its start
                self._legacy, self._at, self.captures, self.stopped, self.bytes = None, 0, [], [], 0
            if size > self._at:
                with open(self.path, "rb") as fh:
                    fh.seek(self._at)
                    chunk = fh.read(size - self._at)
                done = chunk.rfind(b"\n") + 1           # whole lines only: the writer may be mid-line
                for line in chunk[:done].splitlines():
                    try:
                        rec = json.loads(line)
                    except ValueError:
                        continue
                    if "stopped" in rec:
                        self.stopped.append(rec)
                    else:
                        self.captures.append(rec)
                        self.bytes += int(rec.get("bytes") or 0)
                self._at += done
            return self


def _meta(p: Path) -> dict | None:
    try:
        return json.loads(p.read_text())
    except (OSError, ValueError):
        return None


_INDEXES: dict[Path, CaptureIndex] = {}
_INDEXES_LOCK = threading.Lock()


def captures_in(run_dir: str | Path) -> list[dict]:
    """The captures saved in a run folder, in order (from its index, read as it grows)."""
    key = Path(run_dir).absolute()
    with _INDEXES_LOCK:
        index = _INDEXES.setdefault(key, CaptureIndex(key))
    return list(index.read().captures)


class _Armed:
    """One trigger as the blocks pass: the ticks before it (up to ``pre_rows``), the crossing,
    the ticks after."""

    def __init__(self, spec: CaptureSpec, width: int, col: int) -> None:
        self.spec, self.col = spec, col
        self.pre = np.empty((0, width))          # the last pre_rows ticks before any trigger
        self.taking: list | None = None          # rows of the capture being taken
        self.trigger_row = None                  # the trigger tick's row (within taking)
        self.prev = math.nan                     # the channel's last reading (the edge needs it)
        self.taken = 0
        self.since = 0                           # ticks since armed (or the last capture): auto

    def feed(self, rows: np.ndarray, save) -> bool:
        """Rows in, in order; ``save(spec, rows, trigger_row, auto)`` for each capture complete.
        False once it has taken its count."""
        s, col, n, i = self.spec, self.col, len(rows), 0
        while i < n:
            if self.taking is not None:          # after the trigger: the rest of the capture
                need = s.length_rows - sum(len(r) for r in self.taking)
                part = rows[i:i + need]
                self.taking.append(part)
                i += len(part)
                self.prev = float(rows[i - 1, col])
                if len(part) == need:
                    self._done(save, auto=False)
                    if self.taken >= s.count:
                        return False
                continue
            x = rows[i:, col]
            before = np.concatenate([[self.prev], x[:-1]])
            up = (before < s.level) & (x >= s.level)
            down = (before > s.level) & (x <= s.level)
            hit = up if s.edge == "rising" else down if s.edge == "falling" else up | down
            if not hit.any():
                self._keep(rows[i:])
                self.since += n - i
                self.prev = float(rows[-1, col])
                if s.mode == "auto" and self.since >= s.length_rows:
                    self._auto(save)
                    if self.taken >= s.count:
                        return False
                return True
            t = i + int(np.argmax(hit))          # the trigger tick: the first crossing
            self._keep(rows[i:t])
            head = self.pre[len(self.pre) - s.pre_rows:] if s.pre_rows else self.pre[:0]
            self.trigger_row = len(head)
            self.taking = [head, rows[t:t + 1]]
            self.prev = float(rows[t, col])
            i = t + 1
            if len(head) + 1 >= s.length_rows:
                self._done(save, auto=False)
                if self.taken >= s.count:
                    return False
        return True

    def _keep(self, rows: np.ndarray) -> None:
        keep = max(self.spec.pre_rows, self.spec.length_rows if self.spec.mode == "auto" else 0)
        if keep:
            self.pre = np.concatenate([self.pre, rows])[-keep:]

    def _done(self, save, auto: bool) -> None:
        data = np.concatenate(self.taking)
        save(self.spec, data, self.trigger_row, auto)
        self.taken += 1
        self.since = 0
        self.taking, self.trigger_row = None, None
        self.pre = data[-self.spec.pre_rows:] if self.spec.pre_rows else self.pre[:0]   # the next one's before

    def _auto(self, save) -> None:
        """No trigger within a capture's length: the last ticks, as a free-running scope."""
        data = self.pre[-self.spec.length_rows:]
        save(self.spec, data, None, True)
        self.taken += 1
        self.since = 0


class _OverBudget(Exception):
    """A capture that would pass the captures' budget or eat into min_free_gb: its trigger stops."""


class Captures:
    """The writer process's triggers: ``arm(record)`` from a capture request, ``feed(rows)``
    with every block, captures saved under ``run_dir/captures`` within ``max_bytes`` (None:
    no budget) and never below ``min_free_bytes`` of free space; each saved, and each
    trigger stopped by them, appended to the index."""

    def __init__(self, run_dir: Path, columns: Sequence[str], props: dict, *, max_bytes: float | None = None,
                 min_free_bytes: float | None = None) -> None:
        self.dir, self.columns, self.props = Path(run_dir) / "captures", list(columns), dict(props)
        self.max_bytes, self.min_free_bytes = max_bytes, min_free_bytes
        self.index = {c: i for i, c in enumerate(self.columns)}
        self.armed: list[_Armed] = []
        known = CaptureIndex(run_dir).read()
        self.saved, self.used = len(known.captures), known.bytes

    def request(self, rec: dict) -> None:
        """A record from rtctl (``Recorder.note``): ``type`` capture (arm) or capture_stop."""
        try:
            if rec["type"] == "capture":
                self.arm(rec)
            elif rec["type"] == "capture_stop":
                self.disarm(rec.get("id"))
        except (KeyError, TypeError, ValueError):
            pass                                  # checked by rtctl before; never stops the writer

    def arm(self, rec: dict) -> None:
        spec = CaptureSpec(**{k: rec[k] for k in CaptureSpec.__dataclass_fields__})
        self.armed = [a for a in self.armed if a.spec.id != spec.id][-(MAX_ARMED - 1):] + \
            [_Armed(spec, len(self.columns), self.index[spec.channel])]

    def disarm(self, ident: int | None) -> None:
        self.armed = [a for a in self.armed if ident is not None and a.spec.id != ident]

    def feed(self, rows: np.ndarray) -> None:
        keep = []
        for a in self.armed:
            try:
                if a.feed(rows, self._save):
                    keep.append(a)
            except _OverBudget as exc:            # the trigger stops; the run and the others go on
                self._append({"stopped": a.spec.id, "taken": a.taken, "cause": str(exc),
                              "saved_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())})
            except OSError:                       # the disk: the capture is lost, the recording goes on
                pass
        self.armed = keep

    def _append(self, rec: dict) -> None:
        """One line of the index (the capture saved, or a trigger stopped), whole or not at all."""
        self.dir.mkdir(parents=True, exist_ok=True)
        fd = os.open(self.dir / INDEX, os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o644)
        try:
            os.write(fd, (json.dumps(rec) + "\n").encode())
        finally:
            os.close(fd)

    def _room(self, spec: CaptureSpec, rows: int) -> None:
        """Raises _OverBudget when a capture of ``rows`` would pass the budget or eat into min_free_gb."""
        need = capture_bytes(rows, len(self.columns))
        if self.max_bytes is not None and self.used + need > self.max_bytes:
            raise _OverBudget(f"trigger {spec.id} stopped after {self.saved} captures of the run: the next "
                              f"({need / 1e6:.1f} MB) would pass the captures' budget (recording.captures_max_gb "
                              f"{self.max_bytes / 1e9:g}, {self.used / 1e6:.1f} MB used)")
        try:
            free = shutil.disk_usage(self.dir.parent).free
        except OSError:
            return
        if free - need < (self.min_free_bytes or 0.0):
            raise _OverBudget(f"trigger {spec.id} stopped: the next capture ({need / 1e6:.1f} MB) would leave "
                              f"{max(0.0, free - need) / 1e9:.3f} GB free, below recording.min_free_gb "
                              f"{(self.min_free_bytes or 0.0) / 1e9:g}, kept for the run's record")

    def _save(self, spec: CaptureSpec, data: np.ndarray, trigger_row: int | None, auto: bool) -> None:
        from nptdms import ChannelObject, GroupObject, RootObject, TdmsWriter

        self._room(spec, len(data))
        self.saved += 1
        folder = self.dir / f"capture-{self.saved:04d}"
        folder.mkdir(parents=True, exist_ok=True)
        tick = self.index["tick"]
        trig = None if trigger_row is None else int(data[trigger_row, tick])
        meta = {"capture": self.saved, "id": spec.id, "channel": spec.channel, "level": spec.level,
                "edge": spec.edge, "mode": spec.mode, "auto": auto, "trigger_tick": trig,
                "trigger_row": trigger_row, "rows": len(data), "pre_rows": trigger_row,
                "pre_share": None if trigger_row is None else trigger_row / len(data),
                "first_tick": int(data[0, tick]) if len(data) else None,
                "armed_by": spec.armed_by, "armed_tick": spec.armed_tick,
                "saved_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())}
        with open(folder / "data.tdms", "wb") as fh, TdmsWriter(fh) as w:
            w.write_segment([RootObject({**self.props, "capture": str(self.saved), "trigger": json.dumps(meta)}),
                             GroupObject("ticks"),
                             *[ChannelObject("ticks", c, data[:, i]) for i, c in enumerate(self.columns)]])
        (folder / "capture.json").write_text(json.dumps(meta, indent=2) + "\n")
        meta["bytes"] = sum(p.stat().st_size for p in folder.iterdir())
        self.used += meta["bytes"]
        self._append(meta)


# --------------------------------------------------------------------------- rtctl capture
def add_arguments(parser) -> None:
    parser.add_argument("--channel", help="the recorded channel to trigger on (e.g. upper.setpoint_pa)")
    parser.add_argument("--level", type=float, help="the level, in the channel's SI unit (Pa, V, m/s, ...)")
    parser.add_argument("--edge", default="rising", choices=EDGES)
    parser.add_argument("--pre", type=float, default=0.1, metavar="SHARE",
                        help="share of the capture before the trigger, 0..1 (default 0.1)")
    parser.add_argument("--length-s", type=float, default=1.0, metavar="S", help="capture length (default 1 s)")
    parser.add_argument("--mode", default="single", choices=MODES)
    parser.add_argument("--count", type=int, help="normal/auto: captures to take (default 10)")
    parser.add_argument("--wait", type=float, default=60.0, metavar="S",
                        help="wait this long for the (first) capture and print its folder (0: only arm)")
    parser.add_argument("--list", action="store_true", help="list the captures saved in the run folder")
    parser.add_argument("--stop", action="store_true", help="disarm every trigger")
    parser.add_argument("--socket", metavar="PATH", help="the daemon's status socket (default: the one *.sock "
                                                         "in /run/rtctl)")


def capture_main(args) -> int:
    """``rtctl capture ...``: 0 and the capture's folder (or, --wait 0, once armed; --list,
    the captures); 2 with one line when refused, no daemon answers, or no trigger came."""
    import sys

    from rtctl.runtime.status import StatusError, default_socket, request

    path = Path(args.socket) if args.socket else default_socket()
    try:
        if args.list:
            for c in request(path, b"captures\n", 5.0)["captures"]:
                when = "auto" if c["auto"] else f"tick {c['trigger_tick']}"
                print(f"capture-{c['capture']:04d}: {c['channel']} {c['edge']} {c['level']:g} ({when}), "
                      f"{c['rows']} rows, by {c['armed_by']}")
            return 0
        if args.stop:
            reply = request(path, b'capture {"stop": true}\n', 5.0)
            if "refused" in reply:
                print(f"rtctl: {reply['refused']}", file=sys.stderr)
                return 2
            print("disarmed")
            return 0
        if args.channel is None or args.level is None:
            print("rtctl: rtctl capture: give --channel and --level (or --list, --stop)", file=sys.stderr)
            return 2
        req = {"channel": args.channel, "level": args.level, "edge": args.edge, "pre": args.pre,
               "length_s": args.length_s, "mode": args.mode} | ({} if args.count is None else {"count": args.count})
        reply = request(path, b"capture " + json.dumps(req).encode() + b"\n", 5.0)
        if "refused" in reply:
            print(f"rtctl: {reply['refused']}", file=sys.stderr)
            return 2
        print(f"armed: trigger {reply['armed']}, {args.channel} {args.edge} through {args.level:g}; "
              f"captures into {reply['saves_to']}", flush=True)
        if args.wait <= 0:
            return 0
        deadline = time.monotonic() + args.wait
        while time.monotonic() < deadline:
            listed = request(path, b"captures\n", 5.0)
            got = [c for c in listed["captures"] if c["id"] == reply["armed"]]
            stop = [s for s in listed.get("stopped", []) if s["stopped"] == reply["armed"]]
            if stop and not got:                 # its first capture would have passed the budget
                print(f"rtctl: rtctl capture: {stop[0]['cause']}", file=sys.stderr)
                return 2
            if got:
                c = got[0]
                print(Path(reply["saves_to"]) / f"capture-{c['capture']:04d}")
                return 0
            time.sleep(0.1)
    except StatusError as exc:
        print(f"rtctl: {exc}", file=sys.stderr)
        return 2
    print(f"rtctl: rtctl capture: no trigger within {args.wait:g} s (still armed: rtctl capture --stop)",
          file=sys.stderr)
    return 2

"""What the state strip and the events list of ``rtctl panel`` say, from the daemon's words.

A strip is a dict: ``state`` (the badge: the daemon's state, ``ended`` once it is gone,
``waiting`` before one answers, the final state of a recorded run), ``headline`` (one line),
``fields`` (label, text, level: ``ok``, ``warn``, ``bad`` or ``""``) and ``note`` (a problem
of the panel's own, such as a tap that refused it, or None). :func:`of_status` reads the
status socket's reply (``rtctl.runtime.status``), :func:`of_summary` a run's summary.json.
:func:`event_row` is one events.jsonl line as the page lists it. Standard library only.
"""

from __future__ import annotations

import datetime as _dt
import json
import math

__all__ = ["of_status", "of_summary", "ended", "event_row", "SKIPPED_EVENTS"]

#: events.jsonl lines the page does not list: the 5 s progress lines (the strip says more, and
#: more often).
SKIPPED_EVENTS = ("progress",)


def _n(x, fmt: str, none: str = "-") -> str:
    return none if x is None or (isinstance(x, float) and not math.isfinite(x)) else format(x, fmt)


def _timing_fields(t: dict, overruns, missed, late_samples) -> list[tuple[str, str, str]]:
    fields = [("timing", f"overruns {overruns} · missed ticks {missed} · late samples {late_samples}",
               "warn" if any(x for x in (overruns, missed, late_samples)) else "ok")]
    if t.get("mpc_steps_due"):
        late = t.get("mpc_steps_late")
        fields.append(("MPC steps", f"{t.get('mpc_steps')} of {t.get('mpc_steps_due')} due · late {late}",
                       "warn" if late else "ok"))
    w = t.get("wake_latency_us") or {}
    if w.get("count") or w.get("max") is not None:
        fields.append(("wake latency", f"p99 {_n(w.get('p99'), '.0f')} µs · max {_n(w.get('max'), '.0f')} µs", ""))
    return fields


def of_status(s: dict) -> dict:
    """The strip of a running daemon's status reply."""
    f, d, t = s.get("fault"), s.get("degraded"), s.get("timing") or {}
    fields = [("fault", "none" if not f else f"{f.get('kind')}: {f.get('cause')} (at {_n(f.get('t_s'), '.3f')} s)",
               "bad" if f else "ok")]
    if d:
        fields.append(("degraded", f"{d.get('kind')}: {d.get('cause')} (at {_n(d.get('t_s'), '.3f')} s): the outer "
                                   f"loop is out, the passive strut goes on", "warn"))
    fields += _timing_fields(t, s.get("overruns"), s.get("missed_ticks"), s.get("late_samples"))
    iso = s.get("isolation")
    if iso:
        stroke = iso.get("stroke_m")
        sat = iso.get("force_saturated_ticks")
        fields.append(("outer loop", f"{iso.get('outer_loop')} · force {_n(iso.get('force_n'), '.1f')} N of "
                                     f"{_n(iso.get('force_demand_n'), '.1f')} N demanded · saturated {sat} ticks · "
                                     f"stroke {_n(None if stroke is None else stroke * 1e3, '.2f')} mm",
                       "warn" if sat else "ok"))
    rec = s.get("recording")
    if rec:
        dec = rec.get("mode") == "decimated"
        files = rec.get("files") or []
        fields.append(("recording", (f"DECIMATED since tick {rec.get('decimated_since_tick')} (disk below "
                                     f"min_free_gb)" if dec else "every row")
                       + (f" · {files[-1]}" if files else ""), "warn" if dec else "ok"))
    headline = (f"{s.get('experiment')} on {s.get('backend')} · t {_n(s.get('t_s'), '.1f')} s · tick {s.get('tick')}")
    return {"state": str(s.get("state")), "headline": headline, "fields": fields, "note": None}


def ended(last: dict | None, why: str, summary: dict | None) -> dict:
    """The strip once the daemon is gone: ``last`` its last status reply, ``why`` the
    client's line, ``summary`` the run's summary.json once written (else None)."""
    base = of_status(last) if last else {"fields": []}
    said = (f"its last status: {last.get('state')} at t {_n(last.get('t_s'), '.1f')} s"
            if last else "it never answered")
    fields = list(base["fields"])
    if summary:
        faults = summary.get("faults") or []
        fields.insert(0, ("end", f"{summary.get('end_reason')} · final state {summary.get('final_state')} · "
                                 f"{len(faults)} fault(s)" + (f": {faults[0].get('kind')}: {faults[0].get('cause')}"
                                                              if faults else ""),
                          "bad" if faults else "ok"))
    else:
        fields.insert(0, ("end", "summary.json not written yet", ""))
    return {"state": "ended", "headline": f"the run ended: {why}; {said}", "fields": fields, "note": None}


def of_summary(summary: dict | None, run: str) -> dict:
    """The strip of a recorded run (``rtctl panel --run``) from its summary.json (None: the
    run never wrote one)."""
    if summary is None:
        return {"state": "unknown", "headline": f"replay of {run}: no summary.json (the run did not stop cleanly: "
                                                f"a kill -9 or a crash); its events say what happened",
                "fields": [], "note": None}
    faults = summary.get("faults") or []
    fields = [("end", f"{summary.get('end_reason')} · final state {summary.get('final_state')}", "ok"),
              ("faults", "none" if not faults else "; ".join(f"{f.get('kind')}: {f.get('cause')}" for f in faults),
               "bad" if faults else "ok")]
    t = summary.get("timing") or {}
    fields += _timing_fields(t, t.get("overruns"), t.get("missed_ticks"), t.get("late_samples"))
    outer = (summary.get("isolation") or {}).get("outer_loop")
    if outer:
        sat = outer.get("force_saturated_ticks")
        fields.append(("outer loop", f"{outer.get('state')} · saturated {sat} ticks", "warn" if sat else "ok"))
    rec = summary.get("recording") or {}
    if rec:
        fields.append(("recording", f"{rec.get('mode')} · {', '.join(rec.get('files') or [])}",
                       "warn" if rec.get("mode") == "decimated" else "ok"))
    headline = (f"replay of {run}: {summary.get('experiment')} on {summary.get('backend')}, "
                f"{_n(summary.get('duration_s'), '.1f')} s, started {summary.get('started_utc')}")
    return {"state": str(summary.get("final_state")), "headline": headline, "fields": fields, "note": None}


def _local_time(ts) -> str:
    try:
        return _dt.datetime.fromisoformat(str(ts).replace("Z", "+00:00")).astimezone().strftime("%H:%M:%S")
    except ValueError:
        return ""


def event_row(ev: dict) -> dict | None:
    """One events.jsonl line as the page lists it ({time, t_s, event, level, detail}), or None
    for the lines it skips (:data:`SKIPPED_EVENTS`)."""
    name = str(ev.get("event", ""))
    if name in SKIPPED_EVENTS:
        return None
    rest = {k: v for k, v in ev.items() if k not in ("run", "event", "level", "timestamp", "t_s")}
    if name == "state":
        detail = f"{rest.pop('from', '?')} → {rest.pop('to', '?')}: {rest.pop('cause', '')}"
        detail += "".join(f" · {k}={json.dumps(v)}" for k, v in rest.items())
    else:
        detail = " · ".join(f"{k}={v if isinstance(v, str) else json.dumps(v)}" for k, v in rest.items())
    t = ev.get("t_s")
    return {"time": _local_time(ev.get("timestamp")), "t_s": _n(t, ".3f", "") if isinstance(t, (int, float)) else "",
            "event": name, "level": str(ev.get("level", "")), "detail": detail}

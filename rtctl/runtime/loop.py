"""The real-time loop: one thread, absolute deadlines, read -> check -> compute -> write -> record.

The loop thread does nothing else. It is paced by its own deadlines (CLOCK_MONOTONIC,
sleep then spin) or, when the backend is hardware-timed, by the backend's blocking read.
A tick that ends after the next deadline is an overrun: the next tick then runs at once,
late. A deadline that is a whole period past when the loop comes to it is a missed tick:
skipped and counted, as cyclictest skips it, never run in a burst to catch up.

Paced by the card (``hardware_timed``), the card's clock numbers the ticks: each scan's
tick is its ``Sample.scan``, taken before anything is computed, so the MPC schedule, the
profile's time and the record follow the card. Scans the card took but the loop never got
(a late read, a stalled host) are missed ticks; the late read and the jump in the scan
numbers that follows it are one overrun, not two. A late hardware-timed write is counted
the same way (an overrun, the commands taken a clock late) and trips only through the
overrun limits, as a late read does. Every missed tick also goes into the share of the
last ``loop.max_missed_share.window_s`` missed (:meth:`Safety.note_missed`): past its first
bound the outer loop ramps to the passive strut (the run goes on, degraded), past its
second the run vents. Whatever
ends the run (the experiment's end, a signal, a fault), the loop then vents: every valve
to its safe command until the pressures fall below the vent level (or the vent time runs
out), then the rest command (only once the vent is confirmed; otherwise the valves stay at
their safe, exhausting command).
"""

from __future__ import annotations

import gc
import math
import sys
import threading
from dataclasses import dataclass

from hal.interface import Backend, BackendError, LateSample
from rtctl.control.pressure import Controller
from rtctl.runtime.record import STATE_CODES, PlatformColumns, Recorder
from rtctl.runtime.safety import Safety
from rtctl.runtime.timing import Histogram, RealtimeReport, make_realtime, name_thread, now, release_realtime, wait_until

__all__ = ["LoopSettings", "Loop"]

# The interpreter lock, from the loop's side. While the loop waits (its sleep, or the card's
# blocking read) the other threads run; one that still holds the lock when the loop wakes
# must give it up within SWITCH_WAIT_S. While the loop spins and ticks, a thread that asks
# for the lock may force it away only after SWITCH_TICK_S, which a tick never lasts: so the
# others run when the loop next waits, not in the middle of its spin or tick. (One global
# interval of 100 us let them break into the spin: 2 kHz ticks started up to 60 us late.)
SWITCH_WAIT_S = 20e-6
SWITCH_TICK_S = 5e-3
#: The safety records waiting for the recorder's notes' lock (a ring, preallocated): a run has
#: few transitions (a degradation, a held strut, a trip); beyond this many pending at once the
#: newest are dropped and counted (:attr:`Loop.safety_notes_dropped`).
PENDING_NOTES = 8


@dataclass(frozen=True)
class LoopSettings:
    rate_hz: float
    duration_s: float | None        # None: until stopped
    spin_s: float = 200e-6
    priority: int = 0
    cpu: int | None = None
    lock_memory: bool = False
    vent_until_pa: float = 0.0
    vent_timeout_s: float = 10.0
    hold_at_end: bool = False       # 'end: hold': on completion keep holding the last setpoints until stopped


class Loop:
    """Owns the tick. Build, then :meth:`run` on the loop thread; others may :meth:`request_stop`."""

    def __init__(self, backend: Backend, controller: Controller, safety: Safety, recorder: Recorder | None,
                 settings: LoopSettings, platform: PlatformColumns | None = None) -> None:
        self.backend, self.controller, self.safety, self.recorder = backend, controller, safety, recorder
        self.s = settings
        self.period = 1.0 / settings.rate_hz
        self.n = len(controller.names)
        self.tick = 0                      # the heartbeat the supervisor watches
        self.ticks_run = 0
        self.missed_ticks = 0
        self.overruns = 0
        self.late_samples = 0
        self.wake = Histogram()
        self.compute = Histogram()
        self.end_reason: str | None = None  # completed | signal | fault
        self.stop_cause: str | None = None
        self.rt = RealtimeReport()
        self._hw = backend.hardware_timed
        self.vent_confirmed = False
        self.last_sample = None
        # Columns after the chambers' (the strut's sensors, the outer loop's force), from the recorder:
        # (True: an attribute of the outer loop, False: of the sample, name)
        outer = getattr(controller, "outer", None)
        extra = list(getattr(recorder, "columns", ()))[5 + 4 * self.n:]   # a recorder without columns: none
        self._platform = platform if recorder is not None else None    # a platform's columns fill the rest
        if self._platform is not None:
            extra = extra[:len(extra) - len(platform.names)]
        self._extra = [(c.startswith("force"), c) for c in extra]
        if outer is None and any(o for o, _ in self._extra):
            raise ValueError("the recorder has force columns but the controller has no outer loop")
        self._outer = outer
        self._row = [0.0] * (5 + 4 * self.n + len(self._extra) + (len(platform.names) if self._platform else 0))
        self._k_prev = -1                # card-paced: the tick of the last scan, and whether a
        self._late = False               # late read came since (one overrun with the gap it leaves)
        self._started = False
        self._t_scan = 0.0
        self.k = 0                       # the tick that ran last
        self._applied = [0.0] * self.n   # the commands last written, as the rig holds them
        self._stop = threading.Event()
        self.done = threading.Event()
        # the safety transitions' records waiting for data.tdms (a ring of PENDING_NOTES)
        self._notes: list = [None] * PENDING_NOTES
        self._notes_head = 0                     # the oldest pending record's slot
        self._notes_n = 0                        # records pending
        self.safety_notes_dropped = 0            # records dropped for want of a slot
        self._held_n = 0                         # the safety block's held struts applied so far

    # ------------------------------------------------------------------ control from outside
    def request_stop(self, cause: str) -> None:
        """Ask the loop to end at its next tick (signals, status requests). Thread-safe."""
        self.stop_cause = cause
        self._stop.set()

    # ------------------------------------------------------------------ the tick
    def _record(self, t: float, tick: int, latency_us: float, sample, commands) -> None:
        """Fill the preallocated row and hand it to the recorder. Real-time safe."""
        if self.recorder is None:
            return
        r, c = self._row, self.controller
        r[0], r[1], r[2], r[3], r[4] = t, tick, STATE_CODES[self.safety.state], sample.velocity_m_s, latency_us
        for i in range(self.n):
            b = 5 + 4 * i
            r[b], r[b + 1], r[b + 2], r[b + 3] = c.setpoint_pa[i], sample.pressures_pa[i], commands[i], c.u_ff[i]
        j, outer = 5 + 4 * self.n, self._outer
        if self._extra:
            for of_outer, name in self._extra:
                r[j] = getattr(outer if of_outer else sample, name)
                j += 1
        if self._platform is not None:
            self._platform.fill(r, j, sample, outer)
        self.recorder.record(r)

    def _tick(self, k: int, latency_us: float) -> bool:
        """One control tick: read, check, compute, write, record. False ends the run.

        ``k`` is the tick the loop's deadlines give; paced by the card, the scan's own
        number replaces it (``self.k``: the tick that ran). Real-time safe until something
        trips. The row recorded holds the commands the rig was left with (those written, or
        the previous ones when the tick stopped short).
        """
        sample = self._read(k)                                            # read
        if sample is None:
            return self.safety.ok       # a late scan (counted) or a read fault (tripped)
        self.ticks_run += 1
        if self._hw:
            k = sample.scan                                               # the card's clock numbers it
        self.k = k
        go = self._check(k, sample)                                       # check
        if go:
            commands = self.controller.compute(k, sample)                 # compute
            go = self._check_commands(k, sample, commands) and self._write(k, commands)   # write
        self._record(sample.t_s, k, latency_us, sample, self._applied)    # record
        return go

    def _read(self, k: int):
        try:
            if self._hw:                # the card's blocking read is the loop's wait
                sys.setswitchinterval(SWITCH_WAIT_S)
                sample = self.backend.read()
                sys.setswitchinterval(SWITCH_TICK_S)
            else:
                sample = self.backend.read()
            self._t_scan = now()        # a tick's compute time counts from here (not the card's wait)
        except LateSample:              # the card's clock went on: the next scan's number says how far
            self.late_samples += 1
            if self._late:              # late again with no scan between: an overrun of its own
                self._overrun(k, 0)
            self._late = True
            return None
        except BackendError as exc:
            self._tripped_by(exc, k)
            return None
        self.last_sample = sample
        return sample

    def _check(self, k: int, sample) -> bool:
        """The scan's checks, and the run's ends (the experiment's duration, a stop request)."""
        b, safety = self.backend, self.safety
        if not safety.ok:               # tripped from another thread (the supervisor): stop here
            return False
        if self._hw and not self._on_the_clock(k, sample.t_s):
            return False
        if not self._started:           # the first scan (tick 0, unless a late read came first)
            self._started = True
            self._applied[:] = b.last_commands()
            self.controller.start(sample, self._applied)
        if not safety.check_sample(k, sample, self._applied):
            return False
        outer = self._outer
        if outer is not None and getattr(outer, "sensor_fault_strut", -1) >= 0:
            i, outer.sensor_fault_strut = outer.sensor_fault_strut, -1   # the residual's verdict, undroppable
            if not safety.strut_fault(i, sample.t_s, k, "geophone_residual", outer.sensor_fault_cause):
                return False                            # on_strut_fault: vent, or a second strut: tripped
        if len(safety.held) > self._held_n:
            self._hold_struts()                         # a strut out: its valves held, the rest go on
        if self._notes_n:
            self._note_safety(wait=False)               # a safety record still pending: try again
        if safety.degraded is not None and self._outer is not None and self._outer.state == "active":
            self._outer.drop(safety.degraded.cause)     # the cascade goes on with the passive strut
        if self.recorder is not None and self.recorder.error is not None:
            safety.trip(sample.t_s, k, "record_error", self.recorder.error)
            return False
        if self._stop.is_set():
            self.end_reason = self.end_reason or "signal"
            safety.end(sample.t_s, f"stopped: {self.stop_cause}")
            return False
        if self.s.duration_s is not None and k * self.period >= self.s.duration_s and self.end_reason is None:
            self.end_reason = "completed"
            if not self.s.hold_at_end:
                safety.end(sample.t_s, "experiment completed")
                return False
            # 'end: hold': go on holding the last setpoints until stopped, then vent.
        return True

    def _check_commands(self, k: int, sample, commands) -> bool:
        ctl, safety = self.controller, self.safety
        go = (safety.check_commands(k, sample.t_s, commands)
              and safety.check_tracking(k, sample.t_s, ctl.setpoint_pa, sample.pressures_pa, commands))
        if go and len(safety.held) > self._held_n:   # a valve stuck (tracking): held before this write
            self._hold_struts()
        return go

    def _hold_struts(self) -> None:
        """The struts the safety block newly held (``platform.on_strut_fault: hold``): each
        one's two valves held at their work-point command (:meth:`Controller.hold`, this
        tick's commands included), the outer loop on without it
        (:meth:`PlatformIsolation.hold_strut`: with fewer than rank 6 left, it ends active
        isolation), and a record of type ``safety`` (kind ``strut_held``) into data.tdms.
        Not real-time safe (once per strut: a pseudo-inverse, a record)."""
        safety, ctl, outer = self.safety, self.controller, self._outer
        for rec in safety.held[self._held_n:]:
            i = rec["index"]
            held_v = [ctl.hold(c) for c in safety.struts.chambers[i]] if hasattr(ctl, "hold") else []
            ended = outer.hold_strut(i, f"strut {rec['strut']} held", rec["kind"]) if hasattr(outer, "hold_strut") else None
            self._pend_note({"type": "safety", "to": safety.state, "t_s": rec["t_s"], "tick": rec["tick"],
                             "kind": "strut_held", "strut": rec["strut"], "cause": rec["cause"],
                             "held_v": held_v, "isolation": ended})
            self._note_safety(wait=False)
        self._held_n = len(safety.held)

    def _write(self, k: int, commands) -> bool:
        if not self.safety.ok:          # vented from another thread while this tick computed
            return False
        go = True
        try:
            self.backend.write(commands)
        except LateSample:              # taken, out a clock late: counted as a late read is
            self.late_samples += 1
            go = self._overrun(k, 0)
        except BackendError as exc:
            return self._tripped_by(exc, k)
        applied = self._applied
        for i, u in enumerate(commands):  # what the rig now holds, without a new list per tick
            applied[i] = u
        return go

    def _on_the_clock(self, k: int, t: float) -> bool:
        """Paced by the card: the scans it took since the last one we got are missed ticks,
        and they (with any late read that left them) are one overrun. Real-time safe."""
        gap = k - self._k_prev - 1 if self._k_prev >= 0 else 0
        late, self._late, self._k_prev = self._late, False, k
        if gap > 0 or late:
            self.overruns += 1
            if gap > 0:
                self.missed_ticks += gap
                if not self._missed(k, t, gap):
                    return False
            return self.safety.note_overrun(k, t, gap)
        self.safety.note_on_time()
        return True

    def _tripped_by(self, exc: BackendError, k: int | None = None) -> bool:
        k = self.tick if k is None else k
        self.safety.trip(k * self.period, k, exc.kind, str(exc))
        return False

    # ------------------------------------------------------------------ the loop
    def run(self) -> None:
        """Run until the end, a stop request or a fault; then vent. Call on the loop thread."""
        name_thread("rtctl-loop")
        s, interval = self.s, sys.getswitchinterval()
        try:
            self.rt = make_realtime(s.priority, s.cpu, s.lock_memory)
            gc.collect()
            gc.freeze()
            gc.disable()
            self._loop()
        except BaseException as exc:  # anything unforeseen still ends vented, with its cause
            self.safety.trip(self.tick * self.period, self.tick, "exception", f"{exc.__class__.__name__}: {exc}")
        finally:
            gc.enable()
            try:
                self._vent()
            finally:
                sys.setswitchinterval(interval)
                release_realtime(self.rt)
                self.done.set()

    def _loop(self) -> None:
        b, period, hw = self.backend, self.period, self.backend.hardware_timed
        b.start()
        k, t0, behind = 0, now(), False
        while True:
            skipped = 0
            if hw:
                wake = now()
                latency = math.nan
            else:
                deadline = t0 + k * period
                wake = wait_until(deadline, self.s.spin_s, SWITCH_WAIT_S, SWITCH_TICK_S)
                latency = (wake - deadline) * 1e6     # against the deadline waited for, as cyclictest
                self.wake.add(latency)
                skipped = int((wake - t0) / period) - k if k else 0   # deadlines a whole period past
                if skipped >= 1:                      # skipped, as cyclictest skips them: no burst
                    self.missed_ticks += skipped
                    k += skipped
                    self.tick = k                     # the heartbeat names the tick now running
                    if not behind and not self._overrun(k, skipped):   # woken late: an overrun of its own
                        break
                    if not self._missed(k, k * period, skipped):
                        break
            ran = self.ticks_run
            ok = self._tick(k, latency)
            done = now()
            if self.ticks_run != ran:                  # a scan came (not a late read): its tick's
                self.compute.add((done - (self._t_scan if hw else wake)) * 1e6)   # time, not the card's wait
            if hw:
                k = self.k                             # the card's clock moved on: follow it
            if not ok:
                self.tick = k + 1               # the vent's rows follow on from the next tick
                break
            if k == 0 and not hw:
                # Tick 0 starts the controller (numpy, cold code) and takes most of a period:
                # the deadlines count from its end (tick 1 half a period later), not an overrun.
                t0 = done - 0.5 * period
            if not hw:
                # Ended after the next deadline: that tick runs at once, late (or is skipped
                # when its deadline too is a period past by then).
                behind = done > t0 + (k + 1) * period
                if behind:
                    if not self._overrun(k + 1, 0):
                        self.tick = k + 1
                        break
                elif not skipped:               # a tick woken a period late is not on time
                    self.safety.note_on_time()
            k += 1
            self.tick = k
        if self.end_reason is None:
            self.end_reason = "fault" if self.safety.fault else "signal"

    def _missed(self, k: int, t: float, missed: int) -> bool:
        """The ``missed`` ticks before tick ``k`` into the missed-share rule, under the outer
        loop's bounds while it runs (active, or dropped from active); False when it vents.
        The first degradation or trip also goes into data.tdms (group ``changes``, a record
        of type ``safety``). Real-time safe until then."""
        safety, outer = self.safety, self._outer
        degraded = safety.degraded
        go = safety.note_missed(k, t, missed, outer is not None and outer.state != "off")
        rec = safety.degraded if safety.degraded is not degraded else None
        if not go and safety.fault is not None and safety.fault.kind == "missed_ticks":
            rec = safety.fault
        if rec is not None:
            self._pend_note({"type": "safety", "to": safety.state, "t_s": rec.t_s, "tick": rec.tick,
                             "kind": rec.kind, "cause": rec.cause})
        self._note_safety(wait=False)
        return go

    def _pend_note(self, record: dict) -> None:
        """A safety transition's record queued for data.tdms behind those still pending (none
        is replaced by a later one); with every slot of the ring taken it is dropped and
        counted in :attr:`safety_notes_dropped` (the events have it). Real-time safe (a slot
        of a preallocated list)."""
        if self._notes_n >= PENDING_NOTES:
            self.safety_notes_dropped += 1
            return
        self._notes[(self._notes_head + self._notes_n) % PENDING_NOTES] = record
        self._notes_n += 1

    def _note_safety(self, wait: bool) -> None:
        """The pending safety records, oldest first, into the recorder's notes; from the loop
        thread without waiting for the notes' lock (another thread may hold it: the rest stay
        pending, tried again on the next tick and by the vent, which may wait). Each written
        or dropped for want of room in the recorder (counted there) is done."""
        while self._notes_n:
            rec = self._notes[self._notes_head]
            if self.recorder is not None and self.recorder.note(rec, wait=wait) is None and not wait:
                return                                 # the lock is busy: later
            self._notes[self._notes_head] = None
            self._notes_head = (self._notes_head + 1) % PENDING_NOTES
            self._notes_n -= 1

    def _overrun(self, k: int, missed: int) -> bool:
        self.overruns += 1
        return self.safety.note_overrun(k, k * self.period, missed)

    # ------------------------------------------------------------------ vent
    def _vent(self) -> None:
        """Safe commands until the pressures are below the vent level, then rest. Not real-time."""
        b, s, safety = self.backend, self.s, self.safety
        sys.setswitchinterval(SWITCH_WAIT_S)   # venting: whoever holds the interpreter hands it back fast
        vent_error = None
        try:
            b.vent()
        except BackendError as exc:
            vent_error = str(exc)
            safety.trip(self.tick * self.period, self.tick, exc.kind, f"vent failed: {exc}")
        try:                                   # the valves safe first; then a safety record still due
            self._note_safety(wait=True)
        except Exception:                      # the vent goes on regardless (the events have it too)
            self._notes_n = 0
        ticks = max(1, int(s.vent_timeout_s / self.period))
        hw, k0, t0 = b.hardware_timed, self.tick, now()
        failures, confirmed, t = 0, False, self.tick * self.period
        safe = b.last_commands()
        for j in range(ticks):
            self.tick = k0 + j           # the supervisor's heartbeat goes on while venting
            if not hw:
                wait_until(t0 + j * self.period, self.s.spin_s)
            try:
                sample = b.read()
            except Exception:            # a backend error, or a bug: the vent goes on regardless
                failures += 1
                if failures >= 10:
                    break
                continue
            t = sample.t_s
            self._record(t, sample.scan if hw else k0 + j, math.nan, sample, safe)
            p = sample.pressures_pa
            if all(x == x and x <= s.vent_until_pa for x in p):
                confirmed = True
                break
        self.vent_confirmed = confirmed
        if confirmed:
            try:
                b.rest()
            except BackendError:
                confirmed = False
        if vent_error is not None:  # the safe commands never reached the valves: say so
            try:
                b.vent()            # one more try, now that the loop has stopped using the backend
                vent_error = None
            except BackendError as exc:
                vent_error = str(exc)
        if confirmed:
            cause = "pressures below the vent level"
        elif vent_error is not None:
            held = ", ".join(f"{u:g} V" for u in b.last_commands())
            cause = (f"VENT FAILED: the valves could not be reached ({vent_error}); the card may still hold "
                     f"the last commands written ({held}): vent the rig by hand or with rtctl vent")
        else:
            cause = "vent not confirmed: valves left at their safe commands"
        safety.vent_done(t, confirmed, cause)

"""Live tuning: ``rtctl get`` and ``rtctl set`` on a running rtctl (README "Live tuning").

A change is a group of ``key: value`` pairs, the keys the experiment file's own dotted paths
(``isolation.skyhook_damping_ratio``). It is checked as the file is: the experiment as it
was given, with the group written in, goes through the same schema and rules
(:func:`rtctl.config.validate`, :func:`rtctl.experiment.resolve`), so a refused value gets the
same one line naming its key and what is allowed, and nothing of the group is applied. An
accepted group is built whole here, off the loop, and handed to the loop as one pending
change (``Controller.pending``), which the loop applies at the start of one tick; the reply
says that tick. Gains go over ``tuning.ramp_s`` from the old value to the new (bumpless);
accepted changes come at most every ``tuning.min_interval_s``.

Who: observing (``get``) needs the status socket (its group); a change needs the daemon's
own user or the rig config's ``tuning.group``, decided from the socket's peer credentials
as the kernel took them at connect (:mod:`rtctl.runtime.access`, which also rate-limits every
``set`` per uid). Every accepted change is recorded at its tick with who (uid and user), when
(tick and time), old and new values; refusals with the reason, each for the first few of a
uid's in a window (and its first hundred in the run), their values cut to a bounded length:
in ``events.jsonl``, in the data file itself (group ``changes``) and in ``summary.json``
(``changes``). The rest are counted per uid and reason (summary.json's and the status's
``refusals``) and summed in events.jsonl (``refused_summed``, one per uid and 10 s), never
listed one by one: the records stay bounded however long a flood goes on.

Not real-time: the status server's worker thread.
"""

from __future__ import annotations

import copy
import dataclasses
import math
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

from rtctl.errors import ConfigError
from rtctl.runtime.access import REASON_CHARS, Limits, bounded, cut, write_refusal
from rtctl.runtime.status import Peer, parse_assignment, set_line
from rtctl.units import format_pressure, parse_pressure

__all__ = ["Tuner", "TUNABLE", "parse_assignment", "refusal_for"]

#: A chamber's held setpoint: ``setpoints.<chamber>.held`` (or ``setpoints.all.held``).
HELD = "setpoints.<chamber>.held"
#: One suspension mode's added damping ratio of a platform's modal loop: ``isolation.modes.<n>.damping_ratio``.
MODE = "isolation.modes.<n>.damping_ratio"
#: What may change while the loop runs, with what each is (``rtctl set --help``, README).
TUNABLE = {
    "isolation.active": "the outer loop on (true) or off (false: the passive strut)",
    "isolation.skyhook_damping_ratio": "c_sky as a damping ratio of the strut at its work point",
    "isolation.skyhook_n_s_per_m": "c_sky, N s/m (setting one of the two skyhook keys drops the other)",
    "isolation.relative_damping_n_s_per_m": "c_rel, N s/m",
    "isolation.position_n_per_m": "k_pos, N/m",
    "isolation.highpass_hz": "the payload velocity's high-pass corner, Hz",
    "isolation.force_feedforward": "the force feed-forward on or off",
    MODE: "a platform's modal loop: suspension mode n's added damping ratio (n 0-5, "
                                         "lowest first as rtctl platform lists them), ramped over tuning.ramp_s",
    "velocity_compensation": "Sec. 5.4's velocity feed-forward on or off",
    "mpc.q": "the tracking error's weight, (kgf/cm^2)^-2 (Eq. 36): redesigned, swapped in at an MPC step",
    "mpc.alpha": "the reference trajectory's shape (Eq. 37): redesigned, swapped in at an MPC step",
    "mpc.rho": "the move weight: redesigned, swapped in at an MPC step",
    "mpc.Hp": "the prediction horizon, MPC steps: redesigned, swapped in at an MPC step",
    "mpc.Hu": "the control horizon, MPC steps: redesigned, swapped in at an MPC step",
    "mpc.H": "the model error correction's gain (Eq. 38)",
    "mpc.preview_steps": "the setpoint lookahead, MPC steps (0..Hp)",
    "mpc.max_move_v": "the move limit per MPC step, V (null: none)",
    "mpc.solver": "the inner loop's law: gain (the paper's precomputed gains) or qp (the constrained law, DAQP, "
                  "with the file's mpc.qp): built off the loop, swapped in at an MPC step",
    "excitation.amplitude_m_s2": "on the sim, the base excitation's amplitude (sine, stepped or swept sine), m/s^2: "
                                 "ramped over tuning.ramp_s",
    "excitation.rms_m_s2": "on the sim, a random base excitation's RMS, m/s^2: ramped over tuning.ramp_s",
    HELD: "a chamber's setpoint while it is held (a manual segment, or after the profile with end: hold), "
          "a pressure as in the file ('4.6 kgf/cm2 gauge'): a step, from the change's tick",
}
_MPC = ("q", "alpha", "rho", "Hp", "Hu", "H", "preview_steps", "max_move_v", "solver")
#: The excitation's size key of each kind that has one (rtctl set excitation.<key>).
_EXCITATION_SIZE = {"sine": "amplitude_m_s2", "stepped_sine": "amplitude_m_s2", "swept_sine": "amplitude_m_s2",
                    "launch_sine": "amplitude_m_s2", "random": "rms_m_s2"}
_SKYHOOK = ("isolation.skyhook_damping_ratio", "isolation.skyhook_n_s_per_m")
#: Keys that are not tunable, by prefix, and why (the refusal says it).
_NOT_TUNABLE = (
    ("limits", "limits are the rig's protection: not tunable while it runs (change the rig config, restart)"),
    ("safety", "safety settings are not tunable while the rig runs (change the config, restart)"),
    ("loop", "the loop rate and timing are fixed for a run (change the rig config, restart)"),
    ("ni", "channels are wired at the start: not tunable while running"),
    ("mpc", "of the inner loop, q, alpha, rho, Hp, Hu, H, preview_steps, max_move_v and solver are tunable; "
            "the MPC period, stagger and the qp settings are fixed for a run (restart)"),
    ("excitation", "of the sim's excitation only its size is tunable: excitation.amplitude_m_s2 (sine, stepped "
                   "or swept sine) or excitation.rms_m_s2 (random)"),
    ("setpoints", "the setpoint profile is the experiment's: of it, only a held setpoint is tunable "
                  "(setpoints.<chamber>.held, in a manual segment or after the profile with end: hold)"),
    ("commands", "the open-loop commands are the experiment's: not tunable while running"),
)


def held_chamber(key: str) -> str | None:
    """The chamber (or ``all``) of a ``setpoints.<chamber>.held`` key, else None."""
    parts = key.split(".")
    return parts[1] if len(parts) == 3 and parts[0] == "setpoints" and parts[2] == "held" and parts[1] else None


def mode_index(key: str) -> int | None:
    """The mode n of an ``isolation.modes.<n>.damping_ratio`` key (0-5), else None."""
    parts = key.split(".")
    if len(parts) == 4 and parts[:2] == ["isolation", "modes"] and parts[3] == "damping_ratio" \
            and parts[2].isdigit() and int(parts[2]) < 6:
        return int(parts[2])
    return None


def refusal_for(key: str) -> str | None:
    """Why ``key`` may not change while running (one line), or None when it may."""
    if key in TUNABLE or held_chamber(key) is not None or mode_index(key) is not None:
        return None
    head = key.split(".", 1)[0]
    for prefix, why in _NOT_TUNABLE:
        if head == prefix:
            return why
    if key.endswith(".channel") or ".channels" in key:
        return "channels are wired at the start: not tunable while running"
    return f"not a tunable key; tunable: {', '.join(TUNABLE)}"


class Tuner:
    """The running experiment's settings, their changes and their records.

    Parameters
    ----------
    data : the experiment file's content as given (a dict, before validation)
    rig : the rig config as loaded (before the experiment's overrides)
    exp : the experiment as resolved at the start (``LoadedExperiment``)
    controller : the running ``Controller`` (``pending``, ``outer``, ``vel_gain``)
    plans : the chambers' plans (their velocity gains)
    clock : ``() -> (tick, t_s, running)``: the loop's tick now, and whether it still ticks
    record : called with every change's record (events, the data file, the summary)
    limits : the refusals' record per uid (:class:`rtctl.runtime.access.Limits`, shared with the
        daemon's other writes); None: one of its own
    """

    def __init__(self, data: dict, rig, exp, controller, plans: dict, *, clock: Callable[[], tuple],
                 record: Callable[[dict], None], limits: Limits | None = None) -> None:
        self.data, self.rig, self.exp, self.ctl, self.plans = copy.deepcopy(data), rig, exp, controller, plans
        self.clock, self.record = clock, record
        self.tuning = rig.tuning
        self.active = bool(exp.isolation is not None and exp.isolation.active)
        self.started_active = self.active
        self.mpc = exp.rig.mpc                   # the inner loop's settings in force
        self.velocity_compensation = bool(exp.velocity_compensation)
        self.records: list[dict] = []
        self._last_accept = -math.inf
        self._lock = threading.Lock()            # one change at a time
        self._closed = False                     # the run is stopping (close): no more changes
        self.limits = Limits(lambda summary: None) if limits is None else limits
        #: who controls the tuning: (uid, user, client) of the first accepted change, until
        #: another client takes over explicitly (``take_over``, recorded)
        self.controller: tuple | None = None

    # ------------------------------------------------------------------ values in force
    def values(self) -> dict:
        """The tunable settings in force, keyed by their dotted paths (``rtctl get --json``)."""
        out: dict[str, Any] = {"velocity_compensation": self.velocity_compensation}
        if hasattr(self.ctl, "laws"):
            out.update({f"mpc.{k}": getattr(self.mpc, k) for k in _MPC})
            size = self._excitation_size()
            if size is not None:
                out[f"excitation.{size}"] = self.data["excitation"][size]
            _, t_s, _ = self.clock()
            for i, prof in self._held_profiles():          # null: not in a held window now
                out[f"setpoints.{self.ctl.names[i]}.held"] = (
                    format_pressure(prof.value(t_s), self.rig.gas.atmosphere) if prof.held_window(t_s) else None)
        outer = getattr(self.ctl, "outer", None)
        if outer is not None:
            iso = self.data.get("isolation") if isinstance(self.data.get("isolation"), dict) else {}
            g = outer.gains
            out.update({"isolation.active": self.active,
                        "isolation.skyhook_damping_ratio": iso.get("skyhook_damping_ratio"),
                        "isolation.skyhook_n_s_per_m": g.skyhook_n_s_per_m,
                        "isolation.relative_damping_n_s_per_m": g.relative_damping_n_s_per_m,
                        "isolation.position_n_per_m": g.position_n_per_m,
                        "isolation.highpass_hz": g.highpass_hz,
                        "isolation.force_feedforward": g.force_feedforward})
            if getattr(g, "mode", None) == "modal":            # a platform's modal loop (rtctl.control.platform_loops)
                out.update({f"isolation.modes.{j}.damping_ratio": z for j, z in enumerate(g.mode_damping)})
        return dict(sorted(out.items()))

    def _held_profiles(self) -> list:
        """(index, profile) of the chambers whose setpoint may be held (a closed-loop run
        without the outer loop, a profile with held windows)."""
        if getattr(self.ctl, "outer", None) is not None or not hasattr(self.ctl, "laws"):
            return []
        return [(i, p) for i, p in enumerate(self.ctl.profiles) if p is not None and p.held_windows]

    def _excitation_size(self) -> str | None:
        """The key of the sim's excitation's size in this run (``amplitude_m_s2`` or
        ``rms_m_s2``), or None: no excitation on the sim's base, or one without a size."""
        e = self.exp.spec.excitation
        if self.rig.backend != "sim" or self.exp.base is None or e is None:
            return None
        return _EXCITATION_SIZE.get(e.kind)

    def _excitation_scale(self, changes: dict) -> float | None:
        """The excitation's new scale against the file's (None: not in the group). Raises
        ConfigError for a run without a sizable excitation on the sim."""
        if not any(k.startswith("excitation.") for k in changes):
            return None
        size, e = self._excitation_size(), self.exp.spec.excitation
        return float(getattr(self._resolved.spec.excitation, size)) / float(getattr(e, size))

    def _check_excitation_key(self, key: str) -> None:
        """Raises ConfigError unless ``key`` is the size of this run's excitation on the sim."""
        size, e = self._excitation_size(), self.exp.spec.excitation
        if self.rig.backend != "sim":
            raise ConfigError("rtctl set", key, f"the excitation is the sim's: this run is on the rig ({self.rig.backend})")
        if self.exp.base is None or e is None:
            raise ConfigError("rtctl set", key, "this run has no base excitation (no excitation: in the experiment)")
        if size is None:
            raise ConfigError("rtctl set", key, f"a {e.kind} excitation has no size to tune"
                                                + (" (a csv's is its file's)" if e.kind == "csv" else ""))
        if key != f"excitation.{size}":
            raise ConfigError("rtctl set", key, f"a {e.kind} excitation's size is excitation.{size}")

    def tunable(self) -> dict:
        """What each of this run's tunable keys is (``rtctl get``, the panel's table)."""
        size = self._excitation_size()
        out = {k: v for k, v in TUNABLE.items() if k not in (HELD, MODE) and (not k.startswith("excitation.")
                                                                              or k == f"excitation.{size}")}
        out.update({f"setpoints.{self.ctl.names[i]}.held": TUNABLE[HELD] for i, _ in self._held_profiles()})
        outer = getattr(self.ctl, "outer", None)
        if outer is not None and getattr(outer.gains, "mode", None) == "modal":
            out.update({MODE.replace("<n>", str(j)): TUNABLE[MODE] for j in range(6)})
        return out

    def _held(self, changes: dict) -> dict[int, float]:
        """The held setpoints of a group, checked: {chamber index: Pa abs}. Raises ConfigError."""
        from rtctl.experiment import setpoint_outside_limits

        out: dict[int, float] = {}
        for key, value in changes.items():
            name = held_chamber(key)
            if name is None:
                continue
            if getattr(self.ctl, "outer", None) is not None:
                raise ConfigError("rtctl set", key, "the outer loop gives this run's setpoints: none is held")
            if not hasattr(self.ctl, "laws"):
                raise ConfigError("rtctl set", key, "this run drives the valves open loop: no setpoint to hold")
            names = list(self.ctl.names)
            if name != "all" and name not in names:
                raise ConfigError("rtctl set", key, f"no chamber {name!r}; chambers: {', '.join(names)}, or all")
            try:
                pa = parse_pressure(value, self.rig.gas.atmosphere)
            except ValueError as exc:
                raise ConfigError("rtctl set", key, str(exc)) from None
            why = setpoint_outside_limits(pa, self.rig)
            if why:
                raise ConfigError("rtctl set", key, why)
            _, t_s, _ = self.clock()
            for i in (range(len(names)) if name == "all" else [names.index(name)]):
                if self.ctl.profiles[i].held_window(t_s) is None:
                    raise ConfigError("rtctl set", key, f"chamber {names[i]} is not held now (t {t_s:.1f} s): a "
                                                        f"setpoint is held in a manual segment, or after the "
                                                        f"profile with end: hold")
                out[i] = pa
        return out

    # ------------------------------------------------------------------ a change
    def set(self, changes: dict, peer: Peer, *, dry_run: bool = False, client: str = "cli",
            take_over: bool = False) -> dict:
        """Check, build and apply one group of changes. Returns the reply: ``{"applied":
        {key: value}, "tick", "t_s", "ramp_s", "in_force"}`` or ``{"refused": one line}``
        (``dry_run``: ``{"would_apply": ...}``). Each call is recorded (:attr:`records`)."""
        client = str(client)[:64]
        with self._lock:
            old = self.values()
            kind = "stopping"                    # what a refusal is counted as (access.REASONS): the check failing
            try:
                if self._closed:
                    raise ConfigError("rtctl set", "", "the run is stopping: nothing applied")
                kind = "permission"
                self._may_write(peer)
                who = (peer.uid, peer.user, client)
                kind = "control"
                took = self._control(who, take_over, dry_run)
                kind = "invalid"
                new_data, active, vc = self._checked(changes)
                held = self._held(changes)
                scale = self._excitation_scale(changes)
                gains = self._gains(new_data, active) if getattr(self.ctl, "outer", None) is not None else None
                if not dry_run:
                    kind = "interval"
                    self._rate_limit()
                kind = "design"
                new_mpc = self._resolved.rig.mpc
                swap = self._design(new_mpc) if any(k.startswith("mpc.") for k in changes) and not dry_run else None
            except ConfigError as exc:
                return self._refused(changes, peer, old, str(exc), dry_run, client, kind)
            except Exception as exc:             # the design process failed: nothing applied
                return self._refused(changes, peer, old, f"rtctl set: mpc: the new design failed: "
                                                         f"{exc.__class__.__name__}: {exc}", dry_run, client, "design")
            if dry_run:
                rec = self._record(changes, peer, old, None, accepted=True, dry_run=True)
                return {"would_apply": rec["changes"], "in_force": old}
            change = _Change(gains, [p.model.velocity_gain_v_per_m_s if vc else 0.0 for p in self._plans()],
                             self.tuning.ramp_s, swap, held,
                             None if scale is None else (self.exp.base, scale))
            if swap is not None:
                self.ctl.keep_qp_counts()
            self.ctl.pending = change
            if not self._taken(change):
                return self._refused(changes, peer, old, "rtctl set: the loop is not ticking: nothing applied",
                                     False, client, "stopping")
            # Applied at change.tick: recorded now, whatever comes of a swap still due (a run
            # that stops first has the change in its records, and its swap ticks say None).
            self.data, self.active, self.velocity_compensation, self.mpc = new_data, active, vc, new_mpc
            self._last_accept = time.monotonic()
            if took is not None or self.controller is None:
                self.controller = who
            rec = self._record(changes, peer, old, change, accepted=True, client=who[2], took_over_from=took)
            reply = {"applied": rec["changes"], "tick": change.tick, "t_s": rec["t_s"],
                     "ramp_s": self.tuning.ramp_s, "in_force": self.values()}
            if swap is not None:
                self._wait(lambda: self.ctl.swap is None, 2.0 + self.mpc.period_s * 2)
                reply["mpc_swapped_at_tick"] = dict(zip(self.ctl.names, self.ctl.swapped_tick))
            return reply

    def _wait(self, done: Callable[[], bool], timeout_s: float) -> bool:
        """Poll ``done`` until true (True), the loop stops ticking, the run closes or
        ``timeout_s`` passes (False)."""
        deadline = time.monotonic() + timeout_s
        while not done():
            if self._closed or not self.clock()[2] or time.monotonic() > deadline:
                return done()
            time.sleep(0.001)
        return True

    def _taken(self, change: "_Change") -> bool:
        """Whether the loop applied ``change`` (its tick set). Once the loop stops ticking (or
        in 5 s and two MPC periods) the change is taken back, unless the loop took it first:
        then its tick comes within the apply's few assignments."""
        if self._wait(lambda: change.tick is not None, 5.0 + self.mpc.period_s * 2):
            return True
        if change.cancel():                      # before the loop took it: nothing of it applies
            if self.ctl.pending is change:
                self.ctl.pending = None
            return False
        deadline = time.monotonic() + 1.0        # the loop has it: tick is its apply's last line
        while change.tick is None and time.monotonic() < deadline:
            time.sleep(0.001)
        return change.tick is not None

    def close(self, timeout_s: float = 2.0) -> None:
        """The run is stopping (before its records close): no more changes; a change in hand
        ends (the loop no longer ticks: its wait stops) and is recorded first, within
        ``timeout_s``. The main thread."""
        self._closed = True
        if self._lock.acquire(timeout=timeout_s):
            self._lock.release()

    def _design(self, mpc) -> list:
        """The new MPC design of every chamber, made in a child process as at the start (the
        daemon never maps scipy), and its laws and horizons built here, off the loop: per
        chamber (law, horizon, preview steps) for ``Controller.swap``."""
        from rtctl.assemble import qp_for
        from rtctl.control.gainlaw import GainLaw
        from rtctl.control.qplaw import QpLaw
        from rtctl.plant import plan_spawned

        plans = plan_spawned(self._resolved.rig)
        qp = qp_for(self._resolved.rig)              # {} for the gain law
        if qp and self.ctl.qp_timers[0] is None:     # a run that started on the gain law: timers now
            self.ctl.qp_timers = qp["qp_timers"]
        out = []
        for i, name in enumerate(self.ctl.names):
            p, old = plans[name], self.ctl.laws[i]
            lo, hi = self.ctl.limits[i]
            if qp:
                law = QpLaw(p.design, u0=p.model.u0_v, y0=p.model.work_point_pa, u_min=lo, u_max=hi, H=mpc.H,
                            du_max=mpc.max_move_v, qp=qp["qp"], solve_timer=self.ctl.qp_timers[0],
                            step_timer=self.ctl.qp_timers[1])
            else:
                law = GainLaw(p.design, u0=p.model.u0_v, y0=p.model.work_point_pa, u_min=lo, u_max=hi, H=mpc.H,
                              du_max=mpc.max_move_v)
            if law.nx != old.nx:
                raise ConfigError("rtctl set", "mpc", f"chamber {name}: the new design's model has {law.nx} states, "
                                                      f"the running one {old.nx}: not swappable")
            P = p.design.Hp if mpc.preview_steps is None else max(0, min(int(mpc.preview_steps), p.design.Hp))
            out.append((law, law.new_horizon(), P))
        return out

    def _plans(self):
        return [self.plans[n] for n in self.ctl.names]

    def _may_write(self, peer: Peer) -> None:
        why = write_refusal(peer, self.tuning.group, "tune")
        if why is not None:
            raise ConfigError("rtctl set", "", why)

    def refuse_watcher(self, changes: dict, peer: Peer, dry_run: bool, client: str) -> dict | None:
        """The refusal of a peer who may not write, recorded as :meth:`set` records it; None
        for a peer who may. For the status thread: no lock of the tuner's (the values in force
        read as they stand), so a watcher never waits behind a change being made."""
        try:
            self._may_write(peer)
        except ConfigError as exc:
            return self._refused(changes, peer, self.values(), str(exc), dry_run, str(client)[:64], "permission")
        return None

    def _control(self, who: tuple, take_over: bool, dry_run: bool):
        """One client controls the tuning; the others observe. Returns whom ``who`` takes it
        over from (a description, recorded), or None. Raises ConfigError for another client's
        change without ``take_over``."""
        c = self.controller
        if c is None or c == who:
            return None
        if not take_over:
            raise ConfigError("rtctl set", "", f"{c[1]} ({c[2]}) controls the tuning of this run; "
                                               f"give --take-over to take it (recorded)")
        return None if dry_run else f"{c[1]} ({c[2]})"

    def _rate_limit(self) -> None:
        wait = self._last_accept + self.tuning.min_interval_s - time.monotonic()
        if wait > 0:
            raise ConfigError("rtctl set", "", f"changes come at most every {self.tuning.min_interval_s:g} s "
                                               f"(rig config tuning.min_interval_s): try again in {wait:.1f} s")

    def _checked(self, changes: dict) -> tuple[dict, bool, bool]:
        """The experiment's data with the group written in, validated and resolved as the file
        is; the outer loop's on/off and velocity compensation after it."""
        from rtctl.config import validate
        from rtctl.experiment import Experiment, resolve

        if not changes:
            raise ConfigError("rtctl set", "", "give at least one KEY=VALUE")
        outer = getattr(self.ctl, "outer", None)
        for key in changes:
            why = refusal_for(key)
            if why is not None:
                raise ConfigError("rtctl set", key, why)
            if held_chamber(key) is not None:
                continue                             # checked by _held (not a key of the file)
            if key.startswith("excitation."):
                self._check_excitation_key(key)
            if key.startswith("mpc.") and not hasattr(self.ctl, "laws"):
                raise ConfigError("rtctl set", key, "this run drives the valves open loop: no MPC to tune")
            if key.startswith("isolation.") and outer is None:
                raise ConfigError("rtctl set", key, "this run has no outer loop (no isolation: in the experiment)")
            if key.startswith("isolation.") and outer.state == "dropped":
                raise ConfigError("rtctl set", key, f"the outer loop dropped out ({outer.drop_cause}): "
                                                    f"the run goes on passive, not tunable")
            if mode_index(key) is not None and getattr(outer.gains, "mode", None) != "modal":
                raise ConfigError("rtctl set", key, "only a platform's modal loop (isolation.mode: modal) damps "
                                                    "each suspension mode; this run's outer loop is not modal")
        data = copy.deepcopy(self.data)
        active = self.active
        for key, value in changes.items():
            if held_chamber(key) is not None:
                continue
            if key == "isolation.active":
                if not isinstance(value, bool):
                    raise ConfigError("rtctl set", key, f"must be true or false, got {value!r}")
                active = value
                continue
            if key == "velocity_compensation":
                data["velocity_compensation"] = value
                continue
            if key.startswith("mpc.") or key.startswith("excitation."):
                head, name = key.split(".", 1)
                node = data.get(head)
                if not isinstance(node, dict):
                    node = data[head] = {}
                node[name] = value
                continue
            node = data.get("isolation")
            if not isinstance(node, dict):           # 'off' in the file: the gains start here
                node = data["isolation"] = {}
            name = key.split(".", 1)[1]
            j = mode_index(key)
            if j is not None:                        # one mode's ratio: the file's list, the others as in force
                modes = node.get("modes")
                if not isinstance(modes, list) or len(modes) != 6:
                    modes = node["modes"] = [{"damping_ratio": z} for z in self.ctl.outer.gains.mode_damping]
                modes[j] = {"damping_ratio": value}
                continue
            if key in _SKYHOOK:                      # one of the two: the other goes
                for other in _SKYHOOK:
                    node.pop(other.split(".", 1)[1], None)
            node[name] = value
        if active and not self.started_active:
            # The safety block watches the payload sensor only when the run starts active
            # (assemble.safety_for): switched on here, a stuck or out-of-range sensor would go unseen.
            raise ConfigError("rtctl set", "isolation.active", "the run started passive, so its safety block does "
                                                               "not watch the payload sensor: start it active "
                                                               "(isolation: with its gains) to switch it off and on")
        spec = validate(data, Experiment, "rtctl set", None, {"p_atm": self.rig.gas.atmosphere})
        exp = resolve(spec, self.rig, "rtctl set", None)
        self._resolved = exp
        return data, active, bool(exp.velocity_compensation)

    def _gains(self, data: dict, active: bool):
        """The outer loop's new gains (as ``assemble.outer_loop_for`` makes them), on or off."""
        g = self._resolved.isolation
        outer = self.ctl.outer
        if g is None or not g.active:                # the file's 'off': keep the gains in force, off
            g = outer.gains
        lo, up = getattr(outer, "lower", None), getattr(outer, "upper", None)   # a platform's loop: its own check
        if lo is not None and not (lo.T_s == lo.T_s and up.T_s == up.T_s):   # a state-space model has no single T
            g = dataclasses.replace(g, force_feedforward=False)
        return dataclasses.replace(g, active=active)

    # ------------------------------------------------------------------ the records
    def _refused(self, changes: dict, peer: Peer, old: dict, reason: str, dry_run: bool,
                 client: str | None = None, kind: str = "invalid") -> dict:
        """The refusal's reply; recorded in full if one of its uid's first in the window (and
        in the run), else summed; counted as ``kind`` (:class:`rtctl.runtime.access.Limits`)."""
        kept = cut(reason, REASON_CHARS)          # the reply says it whole, the record bounded
        if self.limits.refused(peer, "dry_run" if dry_run else "set", kept, summed=dry_run,   # a dry run: summed
                               kind=kind):
            self._record(changes, peer, old, None, accepted=False, reason=kept, dry_run=dry_run, client=client)
        return {"refused": reason}

    def _record(self, changes: dict, peer: Peer, old: dict, change, *, accepted: bool, reason: str | None = None,
                dry_run: bool = False, client: str | None = None, took_over_from: str | None = None) -> dict:
        tick, t_s, _ = self.clock()
        if change is not None:
            tick, t_s = change.tick, change.tick * self.ctl.dt
        now = self.values() if accepted and not dry_run else old
        changes = bounded(changes)
        rec = {"accepted": accepted, "dry_run": dry_run, "uid": peer.uid, "user": peer.user, "pid": peer.pid,
               "tick": tick, "t_s": t_s, "time_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
               "changes": {k: {"old": old.get(k), "new": cut(v if not accepted or dry_run else now.get(k, v))}
                           for k, v in changes.items()},
               "reason": reason, "ramp_s": self.tuning.ramp_s if accepted and not dry_run else None,
               "in_force": now if accepted and not dry_run else None,   # the whole set from here on
               "client": client, "took_over_from": took_over_from}
        if not dry_run:
            self.records.append(rec)
            self.record(rec)
        return rec


class _Change:
    """One accepted group, built whole off the loop; ``apply`` runs on the loop thread at the
    start of a tick (``Controller.compute``; with a new design, a tick on which the first
    chamber's MPC step is due: ``at_step``) and sets :attr:`tick` last."""

    __slots__ = ("gains", "vel_gain", "ramp_s", "swap", "held", "excitation", "at_step", "tick", "_claim")

    def __init__(self, gains, vel_gain: list[float], ramp_s: float, swap: list | None = None,
                 held: dict[int, float] | None = None, excitation: tuple | None = None) -> None:
        self.gains, self.vel_gain, self.ramp_s, self.swap, self.tick = gains, vel_gain, ramp_s, swap, None
        self.held = list((held or {}).items())
        self.excitation = excitation             # (the sim's BaseMotion, its new scale) or None
        self.at_step = swap is not None
        #: whoever pops it first has the change: the loop (apply) or the tuner taking it back
        #: (cancel); one list.pop, atomic under the interpreter lock
        self._claim = [True]

    def cancel(self) -> bool:
        """Take the change back before the loop applies it: True, or False when the loop has it."""
        try:
            self._claim.pop()
            return True
        except IndexError:
            return False

    def apply(self, controller, tick: int) -> None:
        """Real-time safe: a few assignments (the ramps and the swaps run in the ticks that follow)."""
        try:
            self._claim.pop()
        except IndexError:                       # taken back by the tuner (the run stopping)
            return
        if self.swap is not None:
            controller.swap = list(self.swap)    # each chamber's law at its next MPC step
        if self.gains is not None and controller.outer is not None:
            controller.outer.retune(self.gains, self.ramp_s)
        if self.vel_gain != controller.vel_gain:
            controller.ramp_velocity_gain(self.vel_gain, self.ramp_s)
        for i, pa in self.held:                  # a step of the setpoint (the law's own alpha shapes it)
            controller.hold_setpoint(i, pa, tick)
        if self.excitation is not None:          # the sim's base: its next read steps the plant with it
            base, scale = self.excitation
            base.rescale(scale, tick * controller.dt, self.ramp_s)
        self.tick = tick


# --------------------------------------------------------------------------- rtctl get / rtctl set
def add_get_arguments(parser) -> None:
    parser.add_argument("key", nargs="?", metavar="KEY", help="one setting (default: all tunable ones)")
    parser.add_argument("--socket", metavar="PATH", help="the daemon's status socket (default: the one *.sock "
                                                         "in /run/rtctl)")
    parser.add_argument("--json", action="store_true", help="the values in force as one JSON object")


def add_set_arguments(parser) -> None:
    parser.add_argument("assignments", nargs="+", metavar="KEY=VALUE",
                        help="settings to change together, on one tick (e.g. isolation.skyhook_damping_ratio=0.5)")
    parser.add_argument("--dry-run", action="store_true", help="check the group and say what it would change")
    parser.add_argument("--take-over", action="store_true",
                        help="take the control of the tuning from the client that has it (recorded)")
    parser.add_argument("--socket", metavar="PATH", help="the daemon's status socket (default: the one *.sock "
                                                         "in /run/rtctl)")
    parser.add_argument("--json", action="store_true", help="print the daemon's reply as JSON")


def _ask(args, line: bytes, timeout: float) -> dict:
    from rtctl.runtime.status import default_socket, request

    path = Path(args.socket) if args.socket else default_socket()
    return request(path, line, timeout)


def _show(v) -> str:
    import json

    return json.dumps(v)


def get_main(args) -> int:
    """``rtctl get [KEY] [--json]``: 0 and the values in force; 2 and one line when no daemon
    answers, the daemon refuses (its reads' rate limit) or KEY is not a tunable setting."""
    import json
    import sys

    from rtctl.runtime.status import StatusError

    try:
        reply = _ask(args, b"get\n", 5.0)
    except StatusError as exc:
        print(f"rtctl: {exc}", file=sys.stderr)
        return 2
    if "refused" in reply:                       # over the reads' rate limit, after the wait it asked
        print(f"rtctl: {reply['refused']}", file=sys.stderr)
        return 2
    values = reply.get("values") or {}
    if args.key is not None:
        if args.key not in values:
            why = refusal_for(args.key) or "not a setting of this run"
            print(f"rtctl: rtctl get: {args.key}: {why}", file=sys.stderr)
            return 2
        print(json.dumps({args.key: values[args.key]}) if args.json else _show(values[args.key]))
        return 0
    if args.json:
        print(json.dumps(values, indent=2))
        return 0
    what = reply.get("tunable") or TUNABLE
    width = max((len(k) for k in values), default=0)
    for k, v in values.items():
        print(f"{k:<{width}}  {_show(v):>10}  {what.get(k, '')}")
    return 0


def set_main(args) -> int:
    """``rtctl set KEY=VALUE ... [--dry-run]``: 0 when applied (or, dry, when it would be),
    2 with one line on stderr when refused or no daemon answers."""
    import json
    import sys

    from rtctl.runtime.status import StatusError

    try:
        changes = dict(parse_assignment(a) for a in args.assignments)
    except ValueError as exc:
        print(f"rtctl: rtctl set: {exc}", file=sys.stderr)
        return 2
    line = set_line(changes, dry_run=bool(args.dry_run), client="cli", take_over=bool(args.take_over))
    try:
        reply = _ask(args, line, 15.0)           # the group waits for its tick (and the ramp's start)
    except StatusError as exc:
        print(f"rtctl: {exc}", file=sys.stderr)
        return 2
    if args.json:
        print(json.dumps(reply, indent=2))
    if "refused" in reply:
        print(f"rtctl: {reply['refused']}", file=sys.stderr)
        return 2
    if args.json:
        return 0
    done = reply.get("applied") or reply.get("would_apply") or {}
    head = (f"would apply (dry run; nothing changed):" if "would_apply" in reply else
            f"applied at tick {reply.get('tick')} (t {reply.get('t_s', 0.0):.3f} s)"
            + (f", ramped over {reply.get('ramp_s'):g} s" if reply.get("ramp_s") else "") + ":")
    print(head)
    for k, ch in done.items():
        print(f"  {k}: {_show(ch.get('old'))} -> {_show(ch.get('new'))}")
    return 0

"""``rtctl run``: validate everything, open the rig, run the loop, vent, leave a run folder.

The run folder ``runs/<UTC timestamp>-<experiment>/`` (or ``--out DIR``) holds:
``data.tdms`` (every tick; with the rig's ``recording.rotate_*``, ``data-0001.tdms``, ...),
``rig.yaml`` and ``experiment.yaml`` (the files as given),
``resolved.json`` (the config and experiment as run, SI), ``gains.json``, ``run.json``
(versions, host, backend), ``events.jsonl`` and ``summary.json``.

Not real-time: this is the set-up and tear-down around ``rtctl.runtime.loop``; it runs on the
main thread, which handles the signals, while the loop thread runs the tick.
"""

from __future__ import annotations

import dataclasses
import datetime as dt
import importlib.metadata
import json
import math
import os
import platform
import shutil
import signal
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from hal.interface import BackendError
from rtctl import __version__
from rtctl.runtime import log
from rtctl.config import ConfigError, RigConfig, load_rig
from rtctl.assemble import backend_for, controller_for, platform_for, safety_for
from rtctl.control.pressure import Controller
from rtctl.control.qplaw import QpLaw, fallback_cause
from rtctl.experiment import (LoadedExperiment, default_experiment, default_paths, load_experiment, shipped_rig,
                              sim_rig_named_by)
from rtctl.runtime.loop import Loop, LoopSettings
from rtctl.runtime.notify import Notifier, NotifyThread
from rtctl.plant import cascade_params, gains_json, io_config, plan_isolated, with_static_work_points
from rtctl.runtime.record import DATA_FILE, Recorder, Rotation, budget_line, columns_for, data_files, disk_budget, \
    platform_columns, strut_columns
from rtctl.runtime.safety import Safety
from rtctl.runtime.status import StatusError, StatusServer, bind_unix, loop_snapshot, server_path
from rtctl.runtime.tap import tap_path
from rtctl.runtime.timing import make_helpers_realtime, name_thread, ordinary_priority

__all__ = ["RunRequest", "prepare", "execute"]

EXIT_OK, EXIT_BAD_INPUT, EXIT_FAULT = 0, 2, 3
FAST_STALL_S = 10.0   # the supervisor's stall timeout on simulated time (see _run)
# The stop waits this long for the recorder's analysis (the summary's metrics, the plot's
# envelope, the transmissibility, kept up while the run went: well under a second after a
# day); past it the summary says the analysis ran out, with everything else in it.
ANALYSIS_TIMEOUT_S = 20.0


@dataclass(frozen=True)
class RunRequest:
    config: str | None          # rig config path; None with sim: a shipped simulated rig
    experiment: str | None      # None: the built-in default
    sim: bool | str = False     # True: the sim rig the experiment names (rig: paper), else the built-in sim;
                                # a name (SIM_RIGS): that one
    duration_s: float | None = None
    fast: bool = False
    out: str | None = None
    seed: int | None = None     # the sim's noise seed instead of the config's (sim.seed)


@dataclass
class Prepared:
    request: RunRequest
    rig_path: Path
    exp_path: Path
    exp: LoadedExperiment
    cfg: RigConfig
    plans: dict
    duration_s: float | None


def prepare(req: RunRequest) -> Prepared:
    """Load and check every input; nothing touches the rig. Raises ConfigError (exit 2)."""
    sim_cfg, _ = default_paths()
    if req.config is None and not req.sim:
        raise ConfigError("rtctl run", "", "give --sim or --config FILE")
    if req.config:
        rig_path = Path(req.config)
    else:
        name = req.sim if isinstance(req.sim, str) else (sim_rig_named_by(req.experiment) if req.experiment else None)
        rig_path = shipped_rig(name) if name else sim_cfg
    rig = load_rig(rig_path)
    rig = with_static_work_points(rig, platform_for(rig))    # a platform's chambers at the pressures that carry it
    if req.sim and rig.backend != "sim":
        raise ConfigError(rig_path, "backend", f"--sim needs a sim rig config, this one is {rig.backend!r}")
    if req.fast and rig.backend != "sim":
        raise ConfigError(rig_path, "backend", "--fast runs on simulated time: only for the sim backend")
    exp_path = Path(req.experiment) if req.experiment else default_experiment(rig)
    exp = load_experiment(exp_path, rig)
    if req.seed is not None:
        exp = _seeded(exp, req.seed, rig_path)
    duration = exp.duration_s if req.duration_s is None else req.duration_s
    if req.duration_s is not None and not (req.duration_s > 0 and np.isfinite(req.duration_s)):
        raise ConfigError("rtctl run", "--duration", f"must be a positive number of seconds, got {req.duration_s}")
    if duration is None and req.fast:
        raise ConfigError(exp_path, "duration_s", "'hold' (or a manual segment without duration_s) runs until "
                                                  "stopped: give --duration with --fast")
    if req.fast and exp.spec.end == "hold" and req.duration_s is None:
        # On simulated time nothing stops a hold but a signal: --duration bounds the run then.
        raise ConfigError(exp_path, "end", "'hold' goes on until stopped: with --fast give --duration "
                                           "(simulated time would run away), or use end: vent")
    try:
        plans = plan_isolated(exp.rig)
    except RuntimeError as exc:          # the design's own failure, or its child out of time: one line
        raise ConfigError(exp.rig.path, "mpc", str(exc)) from None
    return Prepared(req, rig_path, exp_path, exp, exp.rig, plans, duration)


def _seeded(exp: LoadedExperiment, seed: int, rig_path: Path) -> LoadedExperiment:
    """The experiment with the sim's noise seed ``seed`` (``rtctl run --seed``: one of ``rtctl
    paper``'s seeds by hand). Raises ConfigError on a rig that is not simulated."""
    from rtctl.config import SimCfg

    cfg = exp.rig
    if cfg.backend != "sim":
        raise ConfigError("rtctl run", "--seed", f"the sim's noise seed: only for a simulated rig; "
                                                 f"{rig_path} uses backend {cfg.backend!r}")
    if not -2**63 <= seed < 2**63:
        raise ConfigError("rtctl run", "--seed", f"must be a 64-bit integer, got {seed}")
    sim = (cfg.sim or SimCfg()).model_copy(update={"seed": int(seed)})
    return dataclasses.replace(exp, rig=cfg.model_copy(update={"sim": sim}))


def output_dir(out: str | None, name: str, marker: str, what: str = "run") -> Path:
    """``out``, or a new ``runs/<UTC time>-<name>`` folder; refused if it already holds
    ``marker`` (a previous run's data). Raises ConfigError (one line)."""
    if out:
        path = Path(out)
    else:
        stamp = dt.datetime.now(dt.timezone.utc).strftime("%Y%m%dT%H%M%SZ")
        path, n = Path("runs") / f"{stamp}-{name}", 1
        while path.exists():
            n += 1
            path = Path("runs") / f"{stamp}-{name}-{n}"
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise ConfigError(path, "", f"cannot create the {what} folder: {exc.strerror or exc}") from None
    if (path / marker).exists() or (marker == DATA_FILE and data_files(path)):
        raise ConfigError(path, "", f"already holds a {what} ({marker}); give another --out")
    return path


def _versions() -> dict:
    out = {"rtctl": __version__, "python": platform.python_version()}
    for dist in ("numpy", "scipy", "pydantic", "pyyaml", "structlog", "nidaqmx", "npTDMS"):
        try:
            out[dist] = importlib.metadata.version(dist)
        except importlib.metadata.PackageNotFoundError:
            out[dist] = None
    return out


def _write_json(path: Path, data: dict) -> None:
    """Write whole or not at all (a temporary file renamed over the target)."""
    tmp = path.with_suffix(f".{os.getpid()}.{threading.get_ident()}.tmp")   # two writers never share one
    try:
        tmp.write_text(json.dumps(data, indent=2, default=str) + "\n")
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)


class StopSignals:
    """SIGTERM and SIGINT once the loop has vented: the stop finishes what it has begun.

    ``systemctl stop`` at an experiment's end, or a second Ctrl-C, comes while the summary
    and the plot are written; the default action would end the process there (exit 143, no
    plot, at worst no summary.json). From :meth:`take_over` to :meth:`give_back` a signal
    is only noted (the handler appends to a list: nothing that can block or re-enter) and
    recorded in events.jsonl as ``signal_during_stop`` at the stop's next point; the exit
    status is the run's (README's table). The vent has come before: the loop vents on its
    way out, whatever signals follow.

    :meth:`at` marks the stop's points (``POINTS``, in order; tests/paused_stop.py waits at
    each for a signal).
    """

    POINTS = ("vented", "summary", "analysis", "plot", "written")

    def __init__(self, ev) -> None:
        self.ev = ev
        self.point = "vented"
        self.noted: list[tuple[str, str]] = []        # (signal, point), appended by the handler
        self._logged = 0
        self._old: dict = {}
        self.parts_s: dict[str, float] = {}           # each point's time to the next, s
        self._t = time.monotonic()

    def _note(self, signum, _frame) -> None:
        self.noted.append((signal.Signals(signum).name, self.point))

    def take_over(self, previous: dict) -> None:
        """From now on a signal is noted, not acted on; ``previous``: the handlers to give back."""
        self._old = dict(previous)
        for sig in self._old:
            signal.signal(sig, self._note)

    def give_back(self, ignore: bool = False) -> None:
        """The handlers from before the run (the stop is done: its events are written);
        ``ignore``: the signals ignored instead, the process about to exit (a signal from
        here on has nothing left to stop, and must not make the run's exit status 143)."""
        for sig, old in self._old.items():
            signal.signal(sig, signal.SIG_IGN if ignore else old)
        self._old = {}

    def at(self, point: str) -> None:
        """The stop reached ``point``: record the signals noted so far; the time from the last
        point is kept (:attr:`parts_s`, summary.json ``stop_parts_s``)."""
        self.log()
        t = time.monotonic()
        self.parts_s[self.point] = round(self.parts_s.get(self.point, 0.0) + t - self._t, 3)
        self.point, self._t = point, t

    def log(self) -> None:
        for name, point in self.noted[self._logged:]:
            self.ev.warning("signal_during_stop", signal=name, point=point,
                            cause="the stop finishes what it has begun (summary.json, plot.png): ignored")
        self._logged = len(self.noted)


class Supervisor(threading.Thread):
    """Independent of the loop: if its tick stops advancing for ``timeout_s``, vent and end.

    Ends the process with the fault status after venting through the backend and saving
    what was recorded (``on_stall`` does that). Blocked in ``Event.wait`` between checks.
    """

    def __init__(self, loop: Loop, timeout_s: float, on_stall) -> None:
        super().__init__(name="rtctl-supervisor", daemon=True)
        self.loop, self.timeout_s, self.on_stall = loop, timeout_s, on_stall
        self._quit = threading.Event()

    #: The first tick (real-time set-up, the controller's start) may take this long.
    START_S = 5.0

    def run(self) -> None:
        name_thread("rtctl-supervis")
        last, since = 0, time.monotonic()
        while not self._quit.wait(self.timeout_s / 4):
            if self.loop.done.is_set():
                return
            tick = self.loop.tick
            t = time.monotonic()
            if tick != last:
                last, since = tick, t
            elif t - since >= (self.timeout_s if tick else self.START_S):
                self.on_stall(tick, t - since)
                return

    def stop(self) -> None:
        self._quit.set()


def execute(prep: Prepared, *, progress: bool | None = None, exiting: bool = False) -> int:
    """Open the backend, run, vent, write the run folder. Returns the exit status.
    ``exiting``: the process ends when this returns (the CLI's own command line), so a
    signal after the stop is ignored instead of ending it with 143."""
    req, cfg, exp = prep.request, prep.cfg, prep.exp
    names = list(cfg.chambers)
    backend_name = cfg.backend + (" (fast)" if req.fast else "")
    backend = backend_for(exp, prep.plans, fast=req.fast)
    try:  # first, so that a rig that cannot be opened leaves nothing behind: no run folder
        backend.open()
    except BackendError as exc:
        raise ConfigError(prep.rig_path, "backend", f"{cfg.backend}: {exc}") from None
    try:
        run_dir = output_dir(req.out, exp.spec.name, DATA_FILE)
    except ConfigError:
        backend.close()
        raise
    log.configure()
    log.events_to(run_dir / "events.jsonl")
    ev = log.get(run=str(run_dir))
    started = dt.datetime.now(dt.timezone.utc)
    try:
        _describe_run(prep, run_dir, started, backend_name)
    except OSError as exc:
        backend.close()
        log.events_to(None)
        raise ConfigError(run_dir, "", f"cannot write the run folder: {exc.strerror or exc}") from None
    ev.info("config", rig=cfg.name, rig_config=str(prep.rig_path), experiment=exp.spec.name,
            backend=backend_name, chambers=names, rate_hz=cfg.loop.rate_hz, mpc_period_s=cfg.mpc.period_s,
            Hp=cfg.mpc.Hp, Hu=cfg.mpc.Hu, alpha=cfg.mpc.alpha, H=cfg.mpc.H, duration_s=prep.duration_s,
            channels=[f"{c.role}:{c.name}:{c.physical}" for c in backend.channels()])
    return _run(prep, run_dir, started, backend, backend_name, ev, progress, exiting)


def _describe_run(prep: Prepared, run_dir: Path, started, backend_name: str) -> None:
    """The files describing the run, written before anything moves."""
    cfg, exp = prep.cfg, prep.exp
    shutil.copyfile(prep.rig_path, run_dir / "rig.yaml")
    shutil.copyfile(prep.exp_path, run_dir / "experiment.yaml")
    _write_json(run_dir / "resolved.json", {"rig": cfg.model_dump(), "experiment": exp.spec.model_dump(warnings=False),
                                             "duration_s": prep.duration_s})
    _write_json(run_dir / "gains.json", gains_json(prep.plans))
    cascade = _cascade_of(prep)
    if cascade is not None:
        _write_json(run_dir / "cascade.json", cascade)
    _write_json(run_dir / "run.json", {"versions": _versions(), "host": platform.node(),
                                        "platform": platform.platform(), "backend": backend_name,
                                        "rig_config": str(prep.rig_path), "experiment": str(prep.exp_path),
                                        "started_utc": started.isoformat()})


def _cascade_of(prep: Prepared) -> dict | None:
    """What ``cascade.json`` holds (the transmissibility's prediction): for a run on the strut,
    its cascade (``rtctl.plant.cascade_params``); for a platform run with its outer loops, the
    platform's (``rtctl.platform.predict.platform_cascade_params``: every strut's cascade at its
    share of the load, the joints, the modes the modal loop acts on)."""
    cfg, exp = prep.cfg, prep.exp
    if cfg.platform is not None:
        if exp.isolation is None:
            return None
        from rtctl.platform.predict import platform_cascade_params

        return platform_cascade_params(cfg, exp, platform_for(cfg), plans=prep.plans)
    if cfg.strut is None or not (exp.isolation is not None or exp.free):
        return None
    return cascade_params(cfg, prep.plans, isolation=exp.isolation, open_loop=exp.open_loop)


def _platform_transmissibility(prep: Prepared, run_dir: Path, live: dict | None, ev) -> dict | None:
    """summary.json's ``transmissibility6`` of a platform run shaken on six axes at once
    (``excitation: {kind: random, axis: all}``): the diagonal peaks, the rocking couplings and
    ||T||_F's peak, measured by the recorder's analysis as the rows passed (``live``:
    ``rtctl.analysis.live.Platform6Feed``, the numbers of
    ``rtctl.analysis.transmissibility6.platform_summary_block`` on data.tdms, which the stop no
    longer reads) and predicted from cascade.json, and the six modes identified from them beside
    the predicted (``modes_identified``); None for other runs, and a warning (the data
    are safe) when the estimate cannot be made."""
    if prep.cfg.platform is None or not _six_axis(prep):
        return None
    from rtctl.analysis.live import platform6_documents
    from rtctl.analysis.transmissibility6 import summary_of
    from rtctl.platform.identify import run_identifier
    from rtctl.platform.predict import predict_platform

    try:
        if live is None or live.get("transmissibility6") is None:
            raise RuntimeError("the recorder's analysis has no 6x6 sums")
        return summary_of(*platform6_documents(live["transmissibility6"], run=str(run_dir),
                                               experiment=prep.exp.spec.name, cascade=_cascade_json(run_dir),
                                               predictor=predict_platform, identifier=run_identifier()))
    except Exception as exc:  # noqa: BLE001 - a run's estimate that cannot be made is said, not fatal
        ev.warning("transmissibility6_failed", cause=f"{exc.__class__.__name__}: {exc}")
        return None


def _cascade_json(run_dir: Path) -> dict | None:
    """The run folder's cascade.json as written at the start (None: none)."""
    path = run_dir / "cascade.json"
    return json.loads(path.read_text()) if path.exists() else None


def _six_axis(prep: Prepared) -> bool:
    """A platform run's base shaken on all six axes at once (uncorrelated random): its 6x6."""
    from rtctl.analysis.live import six_axis

    return six_axis(_as_json(prep.exp.spec.model_dump(warnings=False)).get("excitation"))


def _tuner(prep: Prepared, ctl, loop: Loop, safety: Safety, recorder: Recorder, ev):
    """Live tuning of this run (``rtctl.tuning``): None for open-loop valves; and the writes'
    rate limit and refusals' record per uid (``rtctl.runtime.access.Limits``), shared by
    ``set`` and ``capture``."""
    from rtctl.config import load_yaml
    from rtctl.runtime.access import Limits
    from rtctl.tuning import Tuner

    def record(rec: dict) -> None:
        (ev.info if rec["accepted"] else ev.warning)("tuning" if rec["accepted"] else "tuning_refused", **rec)
        recorder.note(rec)

    def clock() -> tuple[int, float, bool]:
        return loop.tick, loop.tick * loop.period, (safety.state in ("running", "degraded")
                                                    and not loop.done.is_set())

    def summed(summary: dict) -> None:           # one uid's refusals past the first few, summed: events only
        ev.warning("refused_summed", tick=loop.tick, t_s=loop.tick * loop.period, **summary)

    tuner, limits = None, Limits(summed)
    if isinstance(ctl, Controller):
        data, _ = load_yaml(prep.exp_path)
        tuner = Tuner(data, load_rig(prep.rig_path), prep.exp, ctl, prep.plans, clock=clock, record=record,
                      limits=limits)
    return tuner, limits


def _tuning_group(tuner, prep: Prepared) -> str | None:
    """Who besides the daemon's user may write: the rig config's ``tuning.group`` (as loaded,
    before the experiment's overrides, as the tuner reads it)."""
    return tuner.tuning.group if tuner is not None else load_rig(prep.rig_path).tuning.group


def _tuning_handlers(tuner) -> dict:
    """The status socket's ``get`` and ``set`` (``rtctl get``, ``rtctl set``)."""
    if tuner is None:
        refuse = lambda text, peer: {"refused": "rtctl set: this run drives the valves open loop: nothing to tune"}
        return {"get": lambda text, peer: {"values": {}, "tunable": {}}, "set": refuse}

    def request(text: str) -> dict | None:
        try:
            req = json.loads(text)
        except ValueError:
            req = None
        if not isinstance(req, dict) or not isinstance(req.get("changes"), dict) or \
                not all(isinstance(req.get(k, False), bool) for k in ("dry_run", "take_over")) or \
                not isinstance(req.get("client", "cli"), str):
            return None
        return req

    def set_(text: str, peer) -> dict:
        req = request(text)
        if req is None:
            return {"refused": 'rtctl set: the request is set {"changes": {KEY: VALUE, ...}, "dry_run": false, '
                               '"client": NAME, "take_over": false}'}
        return tuner.set(req["changes"], peer, dry_run=req.get("dry_run", False), client=req.get("client", "cli"),
                         take_over=req.get("take_over", False))

    def watcher(text: str, peer) -> dict | None:
        """In the status thread, before the set waits for the tuner: a peer who may only watch
        is refused there (and recorded, as in Tuner.set), so that it never holds a pending
        place or the tuner's worker."""
        req = request(text) or {"changes": {}}
        return tuner.refuse_watcher(req["changes"], peer, bool(req.get("dry_run", False)),
                                    str(req.get("client", "cli")))

    set_.quick = watcher
    return {"get": lambda text, peer: {"values": tuner.values(), "tunable": tuner.tunable()}, "set": set_}


def _capture_handlers(recorder: Recorder, loop: Loop, run_dir: Path, rate_hz: float, ev, limits,
                      group: str | None, max_bytes: float | None = None, min_free: float | None = None,
                      max_files: int | None = None) -> dict:
    """The status socket's ``capture {json}`` (arm a trigger; ``{"stop": true}`` disarms) and
    ``captures [{json}]`` (the newest saved with their total, older ones by paging, and the
    triggers the budget stopped: ``CaptureIndex.reply``), ``rtctl.runtime.capture``:
    the triggers run in the writer, within the captures' budget. Arming and stopping are
    writes: the daemon's user or ``group`` (``tuning.group``), refusals recorded with who tried
    (``capture_refused``; past the first few of a uid's, summed)."""
    from rtctl.runtime.access import REASON_CHARS, cut, write_refusal
    from rtctl.runtime.capture import CaptureIndex, budget_refusal, check_request

    index = CaptureIndex(run_dir)

    ids = iter(range(1, 1 << 30))

    def refused(peer, text: str, why: str, kind: str = "invalid") -> dict:
        why = f"rtctl capture: {why}"
        kept = cut(why, REASON_CHARS)               # the reply says it whole, the record bounded
        if limits.refused(peer, "capture", kept, kind=kind):
            ev.warning("capture_refused", user=peer.user, uid=peer.uid, pid=peer.pid, request=cut(text), reason=kept)
        return {"refused": why}

    def capture(text: str, peer) -> dict:
        why = write_refusal(peer, group, "arm or stop captures")
        if why is not None:
            return refused(peer, text, why, "permission")
        try:
            req = json.loads(text) if text.strip() else None
            if isinstance(req, dict) and req.get("stop") is True and len(req) == 1:
                if not recorder.note({"type": "capture_stop", "id": None}):
                    return refused(peer, text, "the recorder's writer is behind (its notes' ring is full): "
                                               "nothing disarmed, try again", "busy")
                ev.info("capture_stopped", user=peer.user, uid=peer.uid)
                return {"stopped": True}
            spec = check_request(req, recorder.columns, rate_hz)
        except ValueError as exc:
            return refused(peer, text, str(exc))
        got = index.read()
        why, kind = budget_refusal(spec, len(recorder.columns), got.bytes, max_bytes, run_dir, min_free,
                                   files=got.files, max_files=max_files), "budget"
        rec = {"type": "capture", "id": next(ids), **spec, "armed_by": peer.user, "armed_tick": loop.tick}
        if why is None and not recorder.note(rec):
            why, kind = "the recorder's writer is behind (its notes' ring is full): nothing armed, try again", "busy"
        if why is not None:
            return refused(peer, text, why, kind)
        ev.info("capture_armed", **{("trigger_level" if k == "level" else k): v for k, v in rec.items() if k != "type"})
        return {"armed": rec["id"], "saves_to": str(run_dir / "captures"), **spec}

    def captures(text: str, peer) -> dict:
        return index.reply(text) | {"max_bytes": max_bytes, "max_files": max_files, "run_dir": str(run_dir)}

    return {"capture": capture, "captures": captures}


def _tap_socket(sock_path: Path, ev) -> "socket.socket | None":
    """The live tap's listening socket beside the status socket (``rtctl.runtime.tap``), served
    by the recorder's writer process; None (and a warning event) where it cannot be made."""
    try:
        sock = bind_unix(tap_path(sock_path), "tap socket")
    except StatusError as exc:
        ev.warning("tap_socket", cause=str(exc))
        return None
    ev.info("tap_socket", path=str(tap_path(sock_path)))
    return sock


def _as_json(x):
    """``x`` as it reads back from the run folder's JSON files."""
    return json.loads(json.dumps(x, default=str))


def _live_analysis(prep: Prepared, columns: list[str], outer) -> "LiveRun":
    """The recorder's observer: summary.json's metrics, the isolation block and the plot,
    kept up while the run goes (``rtctl.analysis.live``), from what the read-back used."""
    from rtctl.analysis.live import LiveRun

    cfg, exp = prep.cfg, prep.exp
    names = list(cfg.chambers)
    profiled = {n: exp.profiles.get(n) for n in names}
    bounds = {} if exp.open_loop else {n: prof.segment_bounds() if prof is not None else None
                                       for n, prof in profiled.items()}
    preview = {n: cfg.mpc.Hp * cfg.mpc.period_s if prof is not None else 0.0 for n, prof in profiled.items()}
    cascade = _cascade_of(prep)
    return LiveRun(columns, bounds=bounds, preview_s=preview, period_s=1.0 / cfg.loop.rate_hz,
                   transmissibility=(outer is not None or exp.free) and cfg.platform is None,   # a platform's: 6x6
                   excitation=_as_json(exp.spec.model_dump(warnings=False)).get("excitation"),
                   cascade=None if cascade is None else _as_json(cascade),
                   geophone=_as_json(cfg.payload_velocity.model_dump()) if cfg.payload_velocity is not None else None,
                   platform6={"duration_s": prep.duration_s} if cfg.platform is not None and _six_axis(prep) else None)


def recording_plan(cfg: RigConfig) -> tuple[Rotation | None, float | None]:
    """The rig config's ``recording``: when to rotate (None: one data.tdms) and the free space,
    bytes, below which the record is decimated (None: never)."""
    r = cfg.recording
    rotation = None
    if r.rotate_every_h is not None or r.rotate_mb is not None:
        rotation = Rotation(
            every_rows=max(1, round(r.rotate_every_h * 3600.0 * cfg.loop.rate_hz)) if r.rotate_every_h else None,
            every_bytes=max(1, round(r.rotate_mb * 1e6)) if r.rotate_mb else None)
    return rotation, None if r.min_free_gb is None else r.min_free_gb * 1e9


def recording_line(cfg: RigConfig, columns: list[str], folder: Path) -> tuple[str, dict]:
    """The recording as ``rtctl check`` and the start of a run say it: where the rows go and
    how many hours the disk holding ``folder`` takes at this rate and channel count; and
    the numbers (:func:`rtctl.runtime.record.disk_budget`)."""
    rotation, min_free = recording_plan(cfg)
    r = cfg.recording
    every = " or ".join(x for x in (r.rotate_every_h and f"{r.rotate_every_h:g} h", r.rotate_mb and f"{r.rotate_mb:g} MB")
                        if x)
    files = DATA_FILE if rotation is None else f"data-0001.tdms, data-0002.tdms, ... (a new file every {every})"
    budget = disk_budget(folder, columns, cfg.loop.rate_hz, block_rows(cfg), min_free)
    return f"recording: {files}; {budget_line(budget)}", budget


def block_rows(cfg: RigConfig) -> int:
    """Rows per recorded block (segment): 0.1 s at the loop rate."""
    return max(1, int(round(0.1 * cfg.loop.rate_hz)))


def _run(prep: Prepared, run_dir: Path, started, backend, backend_name: str, ev, progress: bool | None,
         exiting: bool = False) -> int:
    """With the backend open and the run folder described: the loop and its threads."""
    req, cfg, exp = prep.request, prep.cfg, prep.exp
    names = list(cfg.chambers)
    period = 1.0 / cfg.loop.rate_hz
    sc = cfg.safety
    safety = safety_for(cfg, exp.isolation)
    ctl = controller_for(exp, prep.plans)
    _keep_off_the_loop_cpu(cfg.loop.cpu if not req.fast else None, ev)
    if not req.fast and cfg.loop.priority:     # before the recorder's writer and the threads: they inherit it
        note = make_helpers_realtime(cfg.loop.helper_priority)
        if note:
            ev.warning("realtime", notes=[note])
    outer = getattr(ctl, "outer", None)
    io = io_config(cfg)
    pf = platform_for(cfg)
    platform_cols = platform_columns(io, pf.point, outer) if pf is not None else None
    extra = strut_columns(io, outer) + (platform_cols.names if platform_cols is not None else [])
    columns = columns_for(names, extra)
    rotation, min_free = recording_plan(cfg)
    sock_path = server_path(exp.spec.name, run_dir)
    tap = _tap_socket(sock_path, ev)
    try:
        recorder = Recorder(run_dir / DATA_FILE, names, block_rows=block_rows(cfg),
                            properties={"experiment": exp.spec.name, "rig": cfg.name, "backend": backend_name,
                                        "rate_hz": cfg.loop.rate_hz, "started_utc": started.isoformat()},
                            wait_when_full=req.fast, extra=extra, rotation=rotation, min_free_bytes=min_free,
                            sync_every_s=None if cfg.recording.sync_every_s == "none" else cfg.recording.sync_every_s,
                            captures_max_bytes=cfg.recording.captures_max_gb * 1e9,
                            captures_max_files=cfg.recording.captures_max_files,
                            observer=_live_analysis(prep, columns, outer),
                            tap=None if tap is None else (tap, tap_path(sock_path), 1.0 / cfg.loop.rate_hz))
    except OSError as exc:
        if tap is not None:
            tap.close()
            tap_path(sock_path).unlink(missing_ok=True)
        backend.close()
        log.events_to(None)
        raise ConfigError(run_dir / DATA_FILE, "", f"cannot create: {exc.strerror or exc}") from None
    recording = RecordingEvents(recorder, period, ev)
    line, budget = recording_line(cfg, columns, run_dir)
    print(line, flush=True)
    ev.info("recording", file=recorder.state()["files"][0], rotate_every_h=cfg.recording.rotate_every_h,
            rotate_mb=cfg.recording.rotate_mb, min_free_gb=cfg.recording.min_free_gb, channels=len(columns),
            bytes_per_row=round(budget["bytes_per_row"], 1), mb_per_h=round(budget["bytes_per_h"] / 1e6, 1),
            free_gb=round(budget["free_bytes"] / 1e9, 3), hours_full=round(budget["hours_full"], 1),
            hours_decimated=None if budget["hours_decimated"] is None else round(budget["hours_decimated"], 1))
    loop = Loop(backend, ctl, safety, recorder, LoopSettings(
        rate_hz=cfg.loop.rate_hz, duration_s=prep.duration_s, spin_s=cfg.loop.spin_us * 1e-6,
        priority=0 if req.fast else cfg.loop.priority, cpu=cfg.loop.cpu,
        lock_memory=cfg.loop.lock_memory and not req.fast, vent_until_pa=sc.vent_until,
        # 'end: hold' on simulated time: --duration (required there) ends the hold, then the vent.
        vent_timeout_s=sc.vent_timeout_s, hold_at_end=exp.spec.end == "hold" and not req.fast), platform=platform_cols)
    tuner, limits = _tuner(prep, ctl, loop, safety, recorder, ev)

    def write_summary(summary: dict) -> None:
        try:
            _write_json(run_dir / "summary.json", summary)
        except OSError as exc:  # the disk that stopped the recorder: say so, the summary is printed below
            print(f"rtctl: {run_dir / 'summary.json'}: cannot write: {exc.strerror or exc}", file=sys.stderr)

    def finish(stalled: str | None = None) -> int:
        stop_t0 = time.monotonic()
        stop.at("vented")
        stop.parts_s.clear()
        ordinary_priority()                     # the read-back and the plot: an ordinary process's work
        if tuner is not None:                   # a change in hand recorded before the records close
            tuner.close()
        limits.flush(final=True)
        recorder.close_data()
        close_s = time.monotonic() - stop_t0    # the writer's last blocks, its fdatasync and close
        # First what needs no analysis (end reason, faults, vent, rows, timing): on disk at
        # once, so that a stop cut short (systemd's TimeoutStopSec) still leaves it. Then
        # the recorder's analysis, kept up while the run went: what it costs does not grow
        # with the run (rtctl.analysis.live).
        stop.at("summary")
        summary = _summary(prep, started, backend_name, loop, safety, recorder, stalled, pending=True, tuner=tuner,
                           limits=limits)
        write_summary(summary)
        if recorder.written or recorder.state()["decimated_rows"]:
            stop.at("analysis")
            recorder.collect_analysis(ANALYSIS_TIMEOUT_S)
            summary = _summary(prep, started, backend_name, loop, safety, recorder, stalled, tuner=tuner, limits=limits)
            live = recorder.analysis
            if live is not None:
                stop.at("plot")
                try:
                    from rtctl.analysis.report import plot_runs

                    plot_runs([run_dir], run_dir / "plot.png", p_atm=cfg.gas.atmosphere,
                              loaded=[(summary, live["plot"])])
                except Exception as exc:  # the data is safe; a plot that fails is reported, not fatal
                    ev.warning("plot_failed", cause=f"{exc.__class__.__name__}: {exc}")
            if cfg.platform is not None:
                stop.at("transmissibility6")
                six = _platform_transmissibility(prep, run_dir, live, ev)
                if six is not None:
                    summary["transmissibility6"] = six
            stop.at("written")
            summary["stop_s"] = round(time.monotonic() - stop_t0, 3)
            summary["stop_close_s"] = round(close_s, 3)      # of stop_s: the data files' close
            summary["stop_parts_s"] = dict(stop.parts_s)     # from each point of the stop to the next
            write_summary(summary)
        stop.log()
        recording.poll()
        ev.info("stop", end_reason=summary["end_reason"], final_state=summary["final_state"],
                rows=summary["rows"], run_dir=str(run_dir), stop_s=summary["stop_s"])
        log.events_to(None)
        _print_summary(summary, run_dir)
        return EXIT_FAULT if summary["end_reason"] == "fault" else EXIT_OK

    def on_stall(tick: int, for_s: float) -> None:
        try:
            backend.vent()
            notify.stop()
            if status is not None:
                status.close()
        finally:
            cause = f"loop stalled at tick {tick} for {for_s:.3f} s"
            safety.trip(tick * period, tick, "stall", cause)
            safety.vent_done(tick * period, False, "vented by the supervisor: safe commands written, the "
                                                   "pressures not watched (the loop is stuck)")
            ev.error("fault", kind="stall", cause=cause)
            code = finish(stalled=cause)
            sys.stdout.flush()
            os._exit(code or EXIT_FAULT)

    # Not safety-critical, so set up after the loop and allowed to fail: the systemd notify
    # protocol (READY, STATUS, WATCHDOG while healthy, STOPPING) and the status socket.
    notify = NotifyThread(loop, Notifier.from_env(unset=True))
    try:
        status = StatusServer(sock_path,
                              loop_snapshot(loop, experiment=exp.spec.name, backend=backend_name, run_dir=str(run_dir),
                                            tap=None if tap is None else str(tap_path(sock_path)),
                                            refusals=limits.counts),
                              handlers={**_tuning_handlers(tuner),
                                        **_capture_handlers(recorder, loop, run_dir, cfg.loop.rate_hz, ev, limits,
                                                            _tuning_group(tuner, prep),
                                                            cfg.recording.captures_max_gb * 1e9, min_free,
                                                            cfg.recording.captures_max_files)},
                              admit=lambda word, peer: limits.admit(peer, word))     # reads and writes
        ev.info("status_socket", path=str(status.path))
    except StatusError as exc:
        status = None
        ev.warning("status_socket", cause=str(exc))

    handled = {}
    stop = StopSignals(ev)

    def on_signal(signum, _frame):
        loop.request_stop(signal.Signals(signum).name)

    for sig in (signal.SIGTERM, signal.SIGINT):
        handled[sig] = signal.signal(sig, on_signal)
    thread = threading.Thread(target=loop.run, name="rtctl-loop", daemon=True)
    # On simulated time (--fast) the loop has no deadline and waits for the TDMS writer when it runs
    # ahead of it: on a loaded machine that can take longer than a real-time stall timeout.
    supervisor = Supervisor(loop, max(sc.stall_timeout_s, FAST_STALL_S) if req.fast else sc.stall_timeout_s, on_stall)
    ev.info("start", state=safety.state)
    slow = [law.daqp_calls_reason for law in getattr(loop.controller, "laws", ())
            if isinstance(law, QpLaw) and law.daqp_calls != "direct"]
    if slow:  # the QP through the binding's calls: slower, and the binding releases the GIL mid-tick
        ev.warning("daqp_calls", calls="binding", cause=slow[0])
    try:
        if status is not None:  # the helpers first: the loop's first ticks meet no thread start-up
            status.start()
        supervisor.start()
        notify.start()
        thread.start()
        try:
            _wait(loop, safety, ev, prep.duration_s, progress, recording, limits.flush)
        except Exception as exc:  # the main thread's own trouble must not cut the run short of its vent
            ev.error("main_thread", cause=f"{exc.__class__.__name__}: {exc}")
            loop.request_stop(f"internal error: {exc.__class__.__name__}")
        thread.join()
    finally:
        if thread.is_alive():  # leaving early (e.g. a second Ctrl-C): let the loop vent first
            loop.request_stop("rtctl exiting")
            thread.join(timeout=cfg.safety.vent_timeout_s + 5.0)
        notify.stop()
        if status is not None:
            status.close()
        supervisor.stop()
        stop.take_over(handled)      # the loop has vented: the stop that follows is not cut short
        if sys.exc_info()[0] is not None:
            stop.give_back()         # no stop follows: the exception goes on up
        try:
            backend.close()
        except BackendError as exc:
            ev.error("backend_close_failed", cause=str(exc))
    try:
        if loop.rt.notes:
            ev.warning("realtime", notes=list(loop.rt.notes))
        return finish()
    finally:
        stop.give_back(ignore=exiting)


def _keep_off_the_loop_cpu(cpu: int | None, ev) -> None:
    """With ``loop.cpu`` set, every other thread (recorder, status, notify, supervisor, main)
    runs on the other CPUs: threads inherit this affinity, and the loop thread then pins
    itself to its own CPU. They hold the interpreter lock at times; off the loop's CPU a
    preempted holder at least does not also take the loop's core."""
    if cpu is None:
        return
    try:
        others = os.sched_getaffinity(0) - {cpu}
        if others:
            os.sched_setaffinity(0, others)
    except (OSError, ValueError) as exc:
        ev.warning("realtime", notes=[f"could not keep the helper threads off CPU {cpu}: {exc}"])


def _wait(loop: Loop, safety: Safety, ev, duration_s: float | None, progress: bool | None,
          recording: RecordingEvents | None = None, poll=None) -> None:
    """Main thread: log state changes, the recording's and progress while the loop runs
    (never per tick)."""
    seen, fb, drops, last_progress = 0, 0, [], time.monotonic()
    held = [0, False]
    tty = sys.stderr.isatty() if progress is None else progress
    while not loop.done.wait(0.1 if tty else 0.25):
        seen = _log_transitions(safety, ev, seen)
        _log_held(loop, safety, ev, held)
        fb = _log_qp_fallbacks(loop, ev, fb)
        _log_sensor_drops(loop, ev, drops)
        if recording is not None:
            recording.poll()
        if poll is not None:                    # the refusals' summaries of windows that ended
            poll()
        now = time.monotonic()
        if tty:
            _progress_bar(loop, duration_s)
        elif now - last_progress >= 5.0:
            last_progress = now
            s = loop.last_sample
            ev.info("progress", t_s=round(loop.tick * loop.period, 3), state=safety.state,
                    pressures_pa=[_pa(x) for x in s.pressures_pa] if s else None,
                    setpoints_pa=[_pa(x) for x in loop.controller.setpoint_pa], late_ticks=loop.missed_ticks)
    if tty:
        sys.stderr.write("\n")
    _log_transitions(safety, ev, seen)
    _log_held(loop, safety, ev, held)
    _log_qp_fallbacks(loop, ev, fb)
    _log_sensor_drops(loop, ev, drops)


def _sensor_drops(outer) -> list[dict]:
    """The geophones a platform's modal loop dropped from its estimate (the residual test):
    [{strut, t_s, cause}] in the struts' order; [] for any other outer loop."""
    if not getattr(outer, "sensor_drops", 0):
        return []
    return [{"strut": outer.names[i], "t_s": round(outer.sensor_drop_t_s[i], 4), "cause": outer.sensor_drop_cause[i]}
            for i, d in enumerate(outer.sensor_dropped)     # the loop thread sets the flag, then the cause, the time
            if d and outer.sensor_drop_cause[i] is not None and math.isfinite(outer.sensor_drop_t_s[i])]


def _log_sensor_drops(loop: Loop, ev, logged: list) -> None:
    """One ``sensor_dropped`` event per geophone the modal loop dropped since the last call
    (``logged``: the struts already told, appended to)."""
    for d in _sensor_drops(getattr(loop.controller, "outer", None)):
        if d["strut"] not in logged:
            logged.append(d["strut"])
            ev.warning("sensor_dropped", **d)


def _log_held(loop: Loop, safety: Safety, ev, seen: list) -> None:
    """A platform's struts taken out (``platform.on_strut_fault: hold``): one ``strut_held``
    event each (the strut, its fault's kind and cause, when), and one ``active_isolation_ended``
    when too few struts were left for the active loop. ``seen``: [struts logged, ended logged],
    updated."""
    held = getattr(safety, "held", [])
    for rec in held[seen[0]:]:
        ev.warning("strut_held", strut=rec["strut"], t_s=round(rec["t_s"], 4), kind=rec["kind"], cause=rec["cause"],
                   rule="platform.on_strut_fault: hold: its valves held at their work-point command, the outer "
                        "loop on without it")
    seen[0] = len(held)
    outer = getattr(loop.controller, "outer", None)
    ended = getattr(outer, "active_ended", None)
    if ended and not seen[1]:
        ev.warning("active_isolation_ended", t_s=round(outer.active_ended_t_s, 4), cause=ended,
                   held="every strut's loop ramped to its passive pressures, the failed strut's valves held")
        seen[1] = True


class RecordingEvents:
    """The recording's events, from the main thread (never per tick): a ``recording_rotated``
    for each new file, one ``recording_decimated`` when the record turned decimated."""

    def __init__(self, recorder: Recorder, period_s: float, ev) -> None:
        self.recorder, self.period_s, self.ev = recorder, period_s, ev
        self.files, self.mode = 1, "full"
        self.notes_dropped = 0
        from rtctl.runtime.capture import CaptureIndex

        self.captures, self.stops = CaptureIndex(recorder.path.parent), 0

    def poll(self) -> None:
        st = self.recorder.state()
        for name in st["files"][self.files:]:
            self.ev.info("recording_rotated", file=name, rows_written=st["rows_written"])
        self.files = len(st["files"])
        if st["mode"] == "decimated" and self.mode != "decimated":
            self.ev.warning("recording_decimated", since_tick=st["decimated_since_tick"],
                            since_t_s=round(st["decimated_since_tick"] * self.period_s, 4), free_gb=st["free_gb"],
                            min_free_gb=st["min_free_gb"],
                            cause=f"{st['free_gb']} GB free, below recording.min_free_gb {st['min_free_gb']:g}: the "
                                  f"record keeps the rows, min, max and mean of each {self.recorder.block_rows} "
                                  f"ticks from here on")
        self.mode = st["mode"]
        if st["notes_dropped"] > self.notes_dropped:
            self.ev.warning("recording_notes_dropped", notes_dropped=st["notes_dropped"],
                            cause=f"{st['notes_dropped']} notes (records of changes, capture requests) found the "
                                  f"writer's ring full (it is behind) and were dropped, not waited for")
            self.notes_dropped = st["notes_dropped"]
        stopped = self.captures.read().stopped
        for s in stopped[self.stops:]:            # a trigger the captures' budget (or min_free_gb) stopped
            self.ev.warning("capture_over_budget", id=s["stopped"], taken=s["taken"], cause=s["cause"])
        self.stops = len(stopped)


def _log_qp_fallbacks(loop: Loop, ev, seen: int) -> int:
    """One ``qp_fallback`` event per MPC step the QP did not solve (the gain law's command
    was applied instead): its time, chamber and cause; the first ``QP_FALLBACKS_KEPT``, then
    one event saying the rest are only counted."""
    c = loop.controller
    n = c.qp_fallbacks_n             # first: the loop adds entries meanwhile
    for j in range(seen, n):
        flag = c.qp_fallback_flag[j]
        ev.warning("qp_fallback", t_s=round(c.qp_fallback_tick[j] * loop.period, 4),
                   chamber=c.names[c.qp_fallback_chamber[j]], exit=flag, cause=fallback_cause(flag),
                   applied="the gain law's clipped command")
    if n == c.QP_FALLBACKS_KEPT and seen < n:
        ev.warning("qp_fallbacks_not_logged", cause=f"{n} fallbacks logged: any more are only counted "
                                                  "(summary.json qp.fallbacks)")
    return n


def _pa(x: float) -> int | None:
    """A pressure for a log line: whole Pa, or None for a reading that is not a number."""
    return round(x) if math.isfinite(x) else None


def _log_transitions(safety: Safety, ev, seen: int) -> int:
    tr = safety.transitions
    for x in tr[seen:]:
        ev.info("state", t_s=round(x.t_s, 4), **{"from": x.from_state, "to": x.to_state}, cause=x.cause)
        if x.cause.startswith("fault:") and safety.fault:
            f = safety.fault
            ev.error("fault", t_s=round(f.t_s, 4), kind=f.kind, cause=f.cause)
    return len(tr)


def _progress_bar(loop: Loop, duration_s: float | None) -> None:
    t = loop.tick * loop.period
    s = loop.last_sample
    c = loop.controller
    if duration_s:
        frac = min(1.0, t / duration_s)
        bar = "#" * int(frac * 30) + "-" * (30 - int(frac * 30))
        head = f"[{bar}] {t:6.1f}/{duration_s:.1f} s"
    else:
        head = f"{t:8.1f} s"
    chambers = ""
    if s is not None:
        chambers = "  ".join(f"{n} {p / 1e3:6.1f}/{sp / 1e3:6.1f} kPa"
                             for n, p, sp in zip(c.names, s.pressures_pa, c.setpoint_pa))
    sys.stderr.write(f"\r{head}  {chambers}  late {loop.missed_ticks}  {loop.safety.state}   ")
    sys.stderr.flush()


def _summary(prep: Prepared, started, backend_name: str, loop: Loop, safety: Safety, recorder: Recorder,
             stalled: str | None, pending: bool = False, tuner=None, limits=None) -> dict:
    """summary.json: counts, timing, faults, the recording, and the tracking metrics and the
    isolation block from the recorder's analysis (``recorder.analysis``, kept up while the
    run went; ``recorder.analysis_error`` if there is none). ``pending``: written before the
    analysis is collected, without it; ``analysis`` says which."""
    exp = prep.exp
    faults = [{"t_s": f.t_s, "kind": f.kind, "cause": f.cause} for f in ([safety.fault] if safety.fault else [])]
    if recorder.error and not any(f["kind"] == "record_error" for f in faults):
        faults.append({"t_s": loop.tick * loop.period, "kind": "record_error", "cause": recorder.error})
    end_reason = "fault" if (safety.fault or stalled) else (loop.end_reason or "signal")
    rec = recorder.state()
    live = None if pending else recorder.analysis
    timing = {"rate_hz": prep.cfg.loop.rate_hz, "sched": loop.rt.sched, "ticks": loop.ticks_run,
              "missed_ticks": loop.missed_ticks, "overruns": loop.overruns, "late_samples": loop.late_samples,
              **loop.controller.mpc_counts(), "wake_latency_us": loop.wake.summary(), "compute_us": loop.compute.summary(),
              "realtime_notes": list(loop.rt.notes),
              "safety_notes_dropped": getattr(loop, "safety_notes_dropped", 0)}
    analysis = ("none: no rows recorded" if not (recorder.written or rec["decimated_rows"])
                else "pending: the recorder's analysis" if pending
                else f"failed: {recorder.analysis_error}" if live is None else "complete")
    return {"experiment": exp.spec.name, "backend": backend_name, "started_utc": started.isoformat(),
            "rig": prep.cfg.name, "duration_s": prep.duration_s, "open_loop": exp.open_loop,
            "rows": recorder.written, "rows_dropped": recorder.dropped, "end_reason": end_reason,
            "final_state": safety.state, "analysis": analysis, "stop_s": None,
            "vent_confirmed": loop.vent_confirmed, "faults": faults,
            "transitions": [{"t_s": x.t_s, "from": x.from_state, "to": x.to_state, "cause": x.cause}
                            for x in safety.transitions],
            "final_commands_v": loop.backend.last_commands(), "timing": timing,
            "recording": _recording_summary(prep.cfg, rec, loop.period),
            "changes": list(tuner.records) if tuner is not None else [],   # rtctl set, accepted or refused
            "refusals": limits.counts() if limits is not None else [],       # every refusal, counted per uid
            # the run's parts between accepted changes, each with its own figures ([] without)
            "by_change": (live or {}).get("by_change") or [],
            "chambers": live["chambers"] if live is not None else {},
            "qp": loop.controller.qp_counts(),
            "isolation": _isolation_summary(prep, loop, safety, live["transmissibility"]) if live is not None else None,
            "platform": _platform_summary(prep.cfg, loop, safety)}


def _platform_summary(cfg: RigConfig, loop: Loop, safety: Safety) -> dict | None:
    """summary.json's ``platform`` (None for a strut): each strut's chambers, end stops and last
    stroke (mm, its LVDT), and the strut of the fault that ended the run (its sensor, its stroke,
    one of its chambers) or None."""
    if cfg.platform is None:
        return None
    s = loop.last_sample
    strokes = getattr(s, "strut_stroke_m", None) or []
    struts, of_chamber = [], {}
    for i, (name, st) in enumerate(cfg.platform.struts.items()):
        of_chamber[st.lower] = of_chamber[st.upper] = name
        struts.append({"name": name, "chambers": [st.lower, st.upper], "stroke_limit_mm": st.stroke_limit_mm,
                       "last_stroke_mm": _finite(strokes[i] * 1e3) if i < len(strokes) else None})
    fault = safety.fault
    where = None if fault is None else (safety.fault_strut or next(
        (of_chamber[c] for c in cfg.chambers if fault.cause.startswith(f"{c}:")), None))
    outer = getattr(loop.controller, "outer", None)
    ended = getattr(outer, "active_ended", None)
    return {"struts": struts, "fault_strut": where, "on_strut_fault": cfg.platform.on_strut_fault,
            "held_struts": [{"strut": h["strut"], "t_s": h["t_s"], "kind": h["kind"], "cause": h["cause"]}
                            for h in getattr(safety, "held", [])],
            "active_isolation_ended": None if not ended else {"t_s": outer.active_ended_t_s, "cause": ended}}


def _finite(x: float) -> float | None:
    return x if math.isfinite(x) else None


def _recording_summary(cfg: RigConfig, rec: dict, period_s: float) -> dict:
    """summary.json's ``recording``: the files in order, the config's rules, and the
    decimated record (None: every row kept)."""
    r = cfg.recording
    since = rec["decimated_since_tick"]
    return {"files": rec["files"], "rotate_every_h": r.rotate_every_h, "rotate_mb": r.rotate_mb,
            "min_free_gb": r.min_free_gb, "mode": rec["mode"], "free_gb": rec["free_gb"],
            "sync_every_s": r.sync_every_s, "rows_synced": rec["rows_synced"], "notes_dropped": rec["notes_dropped"],
            "decimated": None if since is None else {
                "since_tick": since, "since_t_s": round(since * period_s, 6), "bins": rec["decimated_bins"],
                "rows": rec["decimated_rows"], "bin_ticks": block_rows(cfg),
                "cause": f"free space below recording.min_free_gb {r.min_free_gb:g}"}}


def _isolation_summary(prep: Prepared, loop: Loop, safety: Safety, measured: dict | None) -> dict | None:
    """The cascade's block of summary.json: the outer loop's counts and, where the run was
    excited and recorded the base, the measured and predicted transmissibility peaks and the
    RMS accelerations (``measured``: the recorder's analysis, ``rtctl.analysis.live``, made
    as the rows passed; the daemon never maps scipy). None for a run without a strut."""
    exp = prep.exp
    outer = getattr(loop.controller, "outer", None)
    if outer is None and not exp.free:
        return None
    gains = getattr(outer, "gains", None)           # a platform's outer loop has gains per strut or mode
    out: dict = {"outer_loop": None if outer is None else {
        "state": outer.state, "force_saturated_ticks": outer.saturated_ticks, "ticks": loop.ticks_run,
        "skyhook_n_s_per_m": gains.skyhook_n_s_per_m if gains is not None and gains.active else 0.0,
        "dropped": None if safety.degraded is None else {"t_s": safety.degraded.t_s, "cause": safety.degraded.cause},
        "sensors_dropped": _sensor_drops(outer)}}
    if measured is None:
        out["transmissibility_error"] = "not estimated"
    elif "error" in measured:
        out["transmissibility_error"] = measured["error"]
    else:
        out.update(measured["block"])
    return out


def _print_summary(s: dict, run_dir: Path) -> None:
    print(f"run folder: {run_dir}")
    rec = s["recording"]
    files = rec["files"][0] if len(rec["files"]) == 1 else f"{rec['files'][0]} .. {rec['files'][-1]}"
    print(f"experiment {s['experiment']} on {s['backend']}: {s['end_reason']}, final state {s['final_state']}, "
          f"{s['rows']} rows in {files}" + ("" if s["stop_s"] is None else f"; the stop took {s['stop_s']:.2f} s"))
    dec = rec["decimated"]
    if dec:
        print(f"  decimated record from {dec['since_t_s']:.1f} s (tick {dec['since_tick']}): {dec['bins']} bins of "
              f"{dec['bin_ticks']} ticks ({dec['rows']} rows), {dec['cause']}")
    for f in s["faults"]:
        print(f"  fault at {f['t_s'] if f['t_s'] is None else round(f['t_s'], 3)} s: {f['kind']}: {f['cause']}")
    tm = s["timing"]
    w = tm["wake_latency_us"]
    print(f"timing: {tm['ticks']} ticks at {tm['rate_hz']:g} Hz ({tm['sched']}), {tm['missed_ticks']} missed, "
          f"{tm['overruns']} overruns; wake latency p50/p99/max {w['p50']:.0f}/{w['p99']:.0f}/{w['max']:.0f} us")
    if tm.get("mpc_steps_due"):
        print(f"MPC steps: {tm['mpc_steps']} of {tm['mpc_steps_due']} due, {tm['mpc_steps_late']} late")
    qp = s.get("qp")
    if qp:
        sv, st = qp["solve_us"] or {}, qp["step_us"] or {}
        print(f"QP (DAQP): {qp['steps']} steps, {qp['constrained_steps']} with a limit active, {qp['fallbacks']} "
              f"fallbacks to the gain law; solve p50/p99 {sv.get('p50', 0):.2f}/{sv.get('p99', 0):.2f} us, "
              f"step p50/p99 {st.get('p50', 0):.1f}/{st.get('p99', 0):.1f} us; largest slack "
              f"{qp['max_slack_pa']:.0f} Pa")
    if s["chambers"]:
        print(f"{'chamber':<10} {'overshoot %':>12} {'settling s':>11} {'ss error Pa':>12} {'rms error Pa':>13} "
              f"{'peak kPa abs':>13}")
        fmt = lambda v, f: ("-" if v is None else format(v, f))
        for n, m in s["chambers"].items():
            pk = m.get("peak_pa")
            print(f"{n:<10} {fmt(m['overshoot_pct'], '12.2f')} {fmt(m['settling_time_s'], '11.3f')} "
                  f"{fmt(m['steady_state_error_pa'], '12.1f')} {fmt(m['rms_error_pa'], '13.1f')} "
                  f"{fmt(None if pk is None else pk / 1e3, '13.1f')}")

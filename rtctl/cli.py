"""The ``rtctl`` command line.

Exit status: 0 success; 2 bad input (one line on stderr naming file, key path and what is
allowed; never a traceback); 3 a run that ended vented on a fault.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path
from typing import Callable, Sequence

from rtctl import __version__
from rtctl.config import ConfigError

EXIT_OK, EXIT_BAD_INPUT, EXIT_FAULT = 0, 2, 3


class BadInput(Exception):
    """Any bad input found by a command; its text is the one line shown."""


# --------------------------------------------------------------------------- commands
def cmd_check(args: argparse.Namespace) -> int:
    from rtctl.config import check_file, load_yaml

    data, _ = load_yaml(args.file)
    if isinstance(data, dict) and data.get("kind") == "experiment":
        from rtctl.experiment import load_experiment

        rig = None
        if args.config:
            from rtctl.config import load_rig

            rig = load_rig(args.config)
        e = load_experiment(args.file, rig)
        length = "until stopped" if e.duration_s is None else f"{e.duration_s:g} s"
        extras = [f"{len(e.faults)} fault(s)"] if e.faults else []
        extras += ["piston motion"] if e.spec.motion and not e.free else []
        extras += [f"{e.base.kind} base excitation"] if e.base is not None else []
        ex = e.spec.excitation
        extras += [f"the base shaken from outside rtctl, {ex.band_hz[0]:g}-{ex.band_hz[1]:g} Hz"] \
            if ex is not None and ex.kind == "external" else []
        extras += ["MPC solver qp (DAQP)"] if e.rig.mpc.solver == "qp" else []
        if e.isolation is not None and hasattr(e.isolation, "summary"):    # a platform's outer loop
            what = _without_residual(e.isolation, len(e.rig.platform.struts))
        elif e.isolation is not None:
            what = (f"the cascade, skyhook {e.isolation.skyhook_n_s_per_m:.0f} N s/m" if e.isolation.active
                    else "the passive strut (isolation off)")
        else:
            what = f"{len(e.profiles)} chamber profile(s)"
        print(f"{args.file}: experiment '{e.spec.name}' OK against rig config {e.rig.path} "
              f"({length}, {what}{', ' if extras else ''}{', '.join(extras)})")
        print(_recording(e.rig, e.isolation is not None, args.out))
        return EXIT_OK
    line = check_file(args.file)
    from rtctl.config import load_rig

    cfg = load_rig(args.file)
    platform = _platform_line(cfg, args.file) if cfg.platform is not None else None   # its checks before any OK
    print(line)
    if platform:
        print(platform)
    print(_recording(cfg, False, args.out))
    return EXIT_OK


def _without_residual(gains, struts: int) -> str:
    """A platform outer loop's line (``PlatformGains.summary``), without the residual test where
    the modal loop has none: the residual (I - J J^+) v needs more geophones than the six axes
    (PlatformIsolation builds its ResidualTest for more than six struts only)."""
    what = gains.summary()
    if gains.active and gains.mode == "modal" and struts <= 6:
        what = what.split(", residual test")[0] + f", no residual test ({struts} struts: no redundant reading)"
    return what


def _platform_line(cfg, path: str) -> str:
    """``rtctl check``'s line on a platform: its checks (rtctl.platform.model), rank, modes, failures."""
    from rtctl.platform import failer, platform_of

    pf = platform_of(cfg, failer(path))
    f, ft = pf.modes.frequency_hz, pf.tangent_modes.frequency_hz
    ranks = sorted({x.rank for x in pf.failed})
    falls = [x.strut for x in pf.failed if not x.stable]
    which = "any one" if len(falls) == len(pf.failed) else ", ".join(falls)
    vented = ("stands (tangent stiffness positive definite)" if not falls else
              f"falls with {which} (rank 5: a mechanism)" if min(ranks) < 6 else
              f"falls with {which} (tangent stiffness not positive definite)")
    return (f"platform: {len(pf.names)} struts, rank 6 (condition {pf.condition:.2f}), payload {pf.mass_kg:g} kg "
            f"carried within the pressure limits, modes {f[0]:.2f}-{f[-1]:.2f} Hz (tangent {ft[0]:.2f}-{ft[-1]:.2f} "
            f"Hz); any one strut failed leaves rank {'/'.join(map(str, ranks))}; one strut vented, the payload "
            f"{vented} (rtctl platform {path})")


def _recording(cfg, outer: bool, out: str | None) -> str:
    """The disk budget of a run on ``cfg`` (with the outer loop's force columns if ``outer``)."""
    from rtctl.assemble import platform_for
    from rtctl.plant import io_config
    from rtctl.run import recording_line
    from rtctl.runtime.record import columns_for, platform_columns, strut_columns

    io, pf = io_config(cfg), platform_for(cfg)
    platform = platform_columns(io, pf.point, True if outer else None) if pf is not None else None
    columns = columns_for(list(cfg.chambers), strut_columns(io, True if outer else None)
                          + (platform.names if platform is not None else []))
    return recording_line(cfg, columns, Path(out or "runs"))[0]


def cmd_linearize(args: argparse.Namespace) -> int:
    from rtctl.config import load_rig
    from rtctl.plant import chamber_models
    from rtctl.units import KGF_CM2, format_pressure

    cfg = load_rig(args.config)
    models = chamber_models(cfg)
    if args.json:
        out = {
            "units": {"u0": "V", "K": "Pa/V", "T": "s", "velocity_gain": "V/(m/s)", "work_point_pa": "Pa abs"},
            "chambers": {
                name: {"u0": m.u0_v, "K": m.K_pa_per_v, "T": m.T_s,
                       "velocity_gain": m.velocity_gain_v_per_m_s, "work_point_pa": m.work_point_pa}
                for name, m in models.items()
            },
        }
        json.dump(out, sys.stdout, indent=2)
        print()
        return EXIT_OK
    print(f"{'chamber':<10} {'work point':>24} {'u0 [V]':>8} {'K [kgf/cm2/V]':>14} {'K [Pa/V]':>10} "
          f"{'T [s]':>8} {'vel. gain [V/(m/s)]':>20}")
    for name, m in models.items():
        print(f"{name:<10} {format_pressure(m.work_point_pa, cfg.gas.atmosphere):>24} {m.u0_v:>8.3f} "
              f"{m.K_pa_per_v / KGF_CM2:>14.4f} {m.K_pa_per_v:>10.0f} {m.T_s:>8.4f} "
              f"{m.velocity_gain_v_per_m_s:>20.3f}")
    return EXIT_OK


def cmd_gains(args: argparse.Namespace) -> int:
    import numpy as np

    from rtctl.config import load_rig
    from rtctl.plant import gains_json, plan

    cfg = load_rig(args.config)
    plans = plan(cfg)
    if args.json:
        json.dump(gains_json(plans), sys.stdout, indent=2)
        print()
        return EXIT_OK
    for name, p in plans.items():
        d = p.design
        km = np.asarray(d.km)[0]
        radius = max(abs(z) for z in d.poles)
        print(f"{name}: Ts {d.Ts:g} s, Hp {d.Hp}, Hu {d.Hu}, dead time {d.dead_time_steps} step(s), "
              f"A {np.array2string(np.asarray(d.A), precision=4)}, B {np.array2string(np.asarray(d.B), precision=1)}")
        print(f"  km (first row of K): {' '.join(f'{x:.3e}' for x in km)}")
        print(f"  sum(km) {km.sum():.4e} V/Pa   km.Upsilon {float((km @ np.asarray(d.Upsilon)).item()):.4f}   "
              f"pole radius {radius:.4f}   {'stable' if d.stable else 'UNSTABLE'}")
    return EXIT_OK


def cmd_run(args: argparse.Namespace) -> int:
    from rtctl.run import RunRequest, execute, prepare

    if args.sim and args.config:
        raise BadInput("give either --sim or --config FILE, not both")
    req = RunRequest(config=args.config, experiment=args.experiment, sim=args.sim, duration_s=args.duration,
                     fast=args.fast, out=args.out, seed=args.seed)
    # The process's own command line: vented and the run folder written, a signal from then
    # to the exit has nothing left to stop (systemctl stop at the end): ignored, not exit 143.
    return execute(prepare(req), exiting=getattr(args, "own_process", False))


def cmd_vent(args: argparse.Namespace) -> int:
    from rtctl.vent import vent_main

    return vent_main(args.config)


def cmd_export(args: argparse.Namespace) -> int:
    from rtctl.analysis.report import export_main

    return export_main(args.run, args.csv)


def cmd_plot(args: argparse.Namespace) -> int:
    from rtctl.analysis.report import plot_runs

    out = args.out or str(Path(args.runs[0]) / ("plot.png" if len(args.runs) == 1 else "overlay.png"))
    print(plot_runs(args.runs, out))
    return EXIT_OK


def cmd_transmissibility(args: argparse.Namespace) -> int:
    from rtctl.analysis.transmissibility import transmissibility_main
    from rtctl.analysis.transmissibility6 import is_platform_run, platform_main

    if any(is_platform_run(r) for r in args.runs):        # a platform's 6x6, its prediction passed in
        return platform_main(args.runs, as_json=args.json, out=args.out, resolution_hz=args.resolution,
                             by_change=args.by_change, predictor=platform_predictor(),
                             identifier=platform_identifier())
    return transmissibility_main(args.runs, as_json=args.json, out=args.out, resolution_hz=args.resolution,
                                 by_change=args.by_change)


def platform_predictor():
    """``rtctl.platform.predict.predict_platform`` (the 6x6 of a platform run's cascade.json), or
    why there is none: the analysis room below cannot import it."""
    try:
        from rtctl.platform.predict import predict_platform
    except ImportError as exc:
        return f"no platform prediction in this rtctl ({exc})"
    return predict_platform


def platform_identifier():
    """``rtctl.platform.identify.run_identifier()`` (the six modes of a platform run identified
    from its measured 6x6 beside the predicted ones), or why there is none: the analysis room
    below cannot import it."""
    try:
        from rtctl.platform.identify import run_identifier
    except ImportError as exc:
        return f"no modes' identification in this rtctl ({exc})"
    return run_identifier()


def cmd_simcard(args: argparse.Namespace) -> int:
    """A simulated PXI-6070E on loopback with the config's chambers behind its channels."""
    from hal.simcard_server import run_simcard
    from rtctl.config import load_rig
    from rtctl.experiment import default_paths, load_experiment
    from rtctl.plant import card_plant, card_rig

    cfg = load_rig(args.config or default_paths()[0])
    device = cfg.ni.device if cfg.ni else "Dev1"
    exp = load_experiment(args.excitation, card_rig(cfg)) if args.excitation else None
    plant = card_plant(cfg, start_at=args.start_at, experiment=exp)
    faults = [_timing_fault("--drop", x) for x in args.drop or ()]
    faults += [_timing_fault("--delay", x) for x in args.delay or ()]
    faults += [_timing_fault("--late-write", x) for x in args.late_write or ()]
    return run_simcard(args.port, plant, device=device, timing_faults=faults, report=args.report,
                       late_as_warning=args.late_as_warning)


_TIMING_FAULTS = {"--drop": ("drop", "TICK:N", "N sample clocks, a whole number >= 1", int),
                  "--delay": ("delay", "TICK:SECONDS", "SECONDS > 0", float),
                  "--late-write": ("late_write", "TICK", None, None)}


def _timing_fault(flag: str, text: str) -> tuple[str, int, float]:
    """One ``rtctl simcard`` timing fault, ``(kind, tick, parameter)``. Raises BadInput."""
    kind, form, what, cast = _TIMING_FAULTS[flag]
    tick, sep, value = text.partition(":")
    try:
        t = int(tick)
        v = cast(value) if cast else (1.0 if not sep else math.nan)
    except ValueError:
        t, v = 0, math.nan
    if t < 1 or not v > 0 or (cast is int and v != int(v)):
        allowed = "TICK a whole number >= 1" + (f", {what}" if what else "")
        raise BadInput(f"rtctl simcard {flag} {text}: expected {form}, {allowed}")
    return kind, t, float(v)


def cmd_status(args: argparse.Namespace) -> int:
    from rtctl.runtime.status import status_main

    return status_main(args)


def cmd_panel(args: argparse.Namespace) -> int:
    import importlib

    try:
        importlib.import_module("bokeh")                # the panel's one extra dependency
    except ImportError:
        raise BadInput("rtctl panel needs bokeh: pip install 'rtctl[panel]'") from None
    from rtctl.panel.server import panel_main

    return panel_main(args)


def cmd_identify(args: argparse.Namespace) -> int:
    from rtctl.analysis.identify import identify_main

    return identify_main(args.run, args.json)


def cmd_sweep(args: argparse.Namespace) -> int:
    from rtctl.sweep import sweep_main

    return sweep_main(args)


def cmd_paper(args: argparse.Namespace) -> int:
    from rtctl.paper import paper_main

    return paper_main(args)


def cmd_platform(args: argparse.Namespace) -> int:
    from rtctl.platform.report import platform_main

    return platform_main(args)


def cmd_soak(args: argparse.Namespace) -> int:
    from rtctl.soak import soak_main

    return soak_main(args)


# --------------------------------------------------------------------------- parser
def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="rtctl", description=__doc__.splitlines()[0])
    p.add_argument("--version", action="version", version=f"rtctl {__version__}")
    sub = p.add_subparsers(dest="command", metavar="COMMAND", required=True)

    c = sub.add_parser("check", help="validate a rig config or an experiment; exit 0 or 2")
    c.add_argument("file")
    c.add_argument("--config", metavar="FILE", help="the rig config to check an experiment against "
                                                     "(default: the one it names, or the built-in sim)")
    c.add_argument("--out", metavar="DIR", help="where the run would write, for the disk budget (default: runs/)")
    c.set_defaults(func=cmd_check)

    c = sub.add_parser("linearize", help="work point, K, T and velocity gain of each chamber")
    c.add_argument("config")
    c.add_argument("--json", action="store_true")
    c.set_defaults(func=cmd_linearize)

    c = sub.add_parser("gains", help="the precomputed MPC design of each chamber")
    c.add_argument("config")
    c.add_argument("--json", action="store_true")
    c.set_defaults(func=cmd_gains)

    c = sub.add_parser("run", help="run an experiment on the rig (or the sim) and record it")
    c.add_argument("--sim", nargs="?", const=True, default=False, metavar="NAME",
                   help="a simulated rig: NAME (sim: the isolation strut; paper: the paper's rig), or without "
                        "NAME the one the experiment names (rig: paper), else sim")
    c.add_argument("--config", metavar="FILE", help="rig config")
    c.add_argument("--experiment", metavar="FILE", help="experiment (default: the built-in default)")
    c.add_argument("--duration", type=float, metavar="S", help="override the experiment's duration, s")
    c.add_argument("--fast", action="store_true", help="sim only: unpaced, on simulated time")
    c.add_argument("--seed", type=int, metavar="N", help="sim only: the sensors' noise seed instead of the "
                                                         "config's sim.seed")
    c.add_argument("--out", metavar="DIR", help="run folder (default runs/<UTC time>-<experiment>)")
    c.set_defaults(func=cmd_run)

    c = sub.add_parser("export", help="write a run's data as CSV with a header row")
    c.add_argument("run", metavar="RUN")
    c.add_argument("--csv", metavar="FILE", nargs="?", const="-", default="-", help="file, or - for stdout")
    c.set_defaults(func=cmd_export)

    c = sub.add_parser("plot", help="plot a run (several: overlaid) as PNG")
    c.add_argument("runs", metavar="RUN", nargs="+")
    c.add_argument("--out", metavar="FILE", help="PNG file (default: RUN/plot.png)")
    c.set_defaults(func=cmd_plot)

    c = sub.add_parser("transmissibility", help="payload over base acceleration of runs, measured and "
                                                "predicted: a table, the peaks, a plot")
    c.add_argument("runs", metavar="RUN", nargs="+")
    c.add_argument("--json", action="store_true", help="print the curves and peaks as JSON")
    c.add_argument("--out", metavar="FILE", help="PNG file (default: RUN/transmissibility.png)")
    c.add_argument("--by-change", action="store_true",
                   help="one curve per parameter set of a run tuned while it ran (rtctl set), "
                        "split at each accepted change")
    c.add_argument("--resolution", type=float, metavar="HZ",
                   help="frequency resolution of the H1 estimate (default: at least 8 averages)")
    c.set_defaults(func=cmd_transmissibility)

    c = sub.add_parser("simcard", help="serve a simulated PXI-6070E (NI gRPC device protocol) on loopback")
    c.add_argument("--config", metavar="FILE", help="rig config whose chambers sit behind the card "
                                                     "(default: the built-in sim)")
    c.add_argument("--port", type=int, default=31763, help="TCP port on 127.0.0.1 (0: any free)")
    c.add_argument("--start-at", choices=("atmosphere", "work_point"), default="atmosphere",
                   help="the chambers' pressure when the card starts")
    c.add_argument("--excitation", metavar="EXPERIMENT",
                   help="an experiment whose excitation the card plays: the base moves under a payload "
                        "free on the strut (the config's strut block); its faults of the strut's sensors too")
    c.add_argument("--drop", action="append", metavar="TICK:N",
                   help="from the read of scan TICK, N sample clocks pass without a read (a stalled host); "
                        "the read is then late (DAQmx -209800). Repeatable")
    c.add_argument("--delay", action="append", metavar="TICK:SECONDS",
                   help="scan TICK's data is handed over SECONDS late; past the next clock, the read "
                        "after it is late. Repeatable")
    c.add_argument("--late-write", action="append", metavar="TICK",
                   help="the first write after scan TICK reports -209801 (late); its value goes out a "
                        "clock later. Repeatable")
    c.add_argument("--late-as-warning", action="store_true",
                   help="report late reads as the warning +209800 with the newest scan "
                        "(DAQmx RealTime.ConvLateErrorsToWarnings)")
    c.add_argument("--report", metavar="FILE",
                   help="on exit, write the card's account of its clock (scans handed over, late "
                        "reads and writes) to FILE as JSON")
    c.set_defaults(func=cmd_simcard)

    c = sub.add_parser("status", help="state, pressures, faults and timing of a running rtctl, from its socket")
    from rtctl.runtime.status import add_arguments  # standard library only: cheap to import

    add_arguments(c)
    c.set_defaults(func=cmd_status)

    c = sub.add_parser("get", help="the tunable settings in force in a running rtctl")
    from rtctl import tuning  # the standard library, rtctl.errors and the status client at import

    tuning.add_get_arguments(c)
    c.set_defaults(func=lambda args: tuning.get_main(args))

    c = sub.add_parser("set", help="change settings of a running rtctl, together on one tick (live tuning)")
    tuning.add_set_arguments(c)
    c.set_defaults(func=lambda args: tuning.set_main(args))

    c = sub.add_parser("capture", help="a triggered capture of every tick of a running rtctl, saved in its run folder")
    from rtctl.runtime import capture as capture_cmd  # numpy at import; the capture runs in the daemon's writer

    capture_cmd.add_arguments(c)
    c.set_defaults(func=lambda args: capture_cmd.capture_main(args))

    c = sub.add_parser("panel", help="a web page (on loopback) that watches a running rtctl, or replays a run")
    c.add_argument("--socket", metavar="PATH", help="the daemon's status socket (default: the one *.sock in "
                                                     "/run/rtctl or $RTCTL_RUNTIME_DIR)")
    c.add_argument("--run", metavar="DIR", help="a recorded run folder to replay instead (no daemon needed)")
    c.add_argument("--port", type=int, default=8765, help="TCP port (default 8765; 0: a free one, printed)")
    c.add_argument("--bind", metavar="ADDR", default="127.0.0.1",
                   help="the address to serve on (default 127.0.0.1; any other needs --allow-remote)")
    c.add_argument("--allow-remote", action="store_true",
                   help="serve on a --bind address other machines reach (pages of the bound host:port only)")
    c.add_argument("--allow-origin", metavar="HOST:PORT", action="append",
                   help="also take pages of this origin (as the browser's address bar shows the panel; repeatable)")
    c.add_argument("--certfile", metavar="PEM", help="serve over TLS (https) with this certificate (and --keyfile)")
    c.add_argument("--keyfile", metavar="PEM", help="the certificate's private key (with --certfile)")
    c.set_defaults(func=cmd_panel)

    c = sub.add_parser("sweep", help="Figs. 7-8: tracking-error norm over Hp x alpha on the fast sim, in parallel")
    from rtctl.sweep import add_arguments as sweep_arguments  # standard library and rtctl.config only

    sweep_arguments(c)
    c.set_defaults(func=cmd_sweep)

    c = sub.add_parser("paper", help="the paper's figures on its own rig over noise seeds: claim, rtctl's figure, verdict")
    from rtctl.paper import add_arguments as paper_arguments  # standard library and rtctl.config only

    paper_arguments(c)
    c.set_defaults(func=cmd_paper)

    c = sub.add_parser("soak", help="run the daemon for minutes on a changing experiment; check faults, rows, RSS")
    from rtctl.soak import add_arguments as soak_arguments  # standard library only at import

    soak_arguments(c)
    c.set_defaults(func=cmd_soak)

    c = sub.add_parser("platform", help="a platform's joints, Jacobian, stiffness, mass, modes and static load, "
                                        "and each strut failed")
    c.add_argument("config", metavar="CONFIG", help="a rig config with a platform block (config/platform.yaml)")
    c.add_argument("--json", action="store_true", help="print the joints, matrices and modes as JSON")
    c.add_argument("--out", metavar="FILE.png", help="draw the joints and struts from above and from the side")
    c.add_argument("--predict", action="store_true", help="the predicted 6x6 transmissibility's peaks: ||T||_F/sqrt6 "
                                                          "and each diagonal entry, passive, decentralized and modal")
    c.add_argument("--zeta", metavar="Z", help="with --predict: the damping ratio of the decentralized loop's "
                                               "skyhook per strut and of the modal loop's per tangent mode "
                                               "(default 0.3; 0 .. 2)")
    c.set_defaults(func=cmd_platform)

    c = sub.add_parser("identify", help="fit K, T and dead time of each chamber from a recorded open-loop step")
    c.add_argument("run", metavar="RUN")
    c.add_argument("--json", action="store_true")
    c.set_defaults(func=cmd_identify)

    c = sub.add_parser("vent", help="open the backend, drive every valve to its safe command, exit")
    c.add_argument("--config", metavar="FILE", required=True, help="rig config")
    c.set_defaults(func=cmd_vent)
    return p


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
    except SystemExit as exc:  # argparse prints its own one-line usage error
        return int(exc.code or 0) and EXIT_BAD_INPUT
    func: Callable[[argparse.Namespace], int] = args.func
    args.own_process = argv is None          # the process's own command line (not a caller's list)
    try:
        return func(args)
    except (ConfigError, BadInput) as exc:
        print(f"rtctl: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except BrokenPipeError:
        return EXIT_OK

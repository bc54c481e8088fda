"""``rtctl vent --config FILE``: open the backend, drive every valve to its safe command, exit.

For use after a crash (systemd's ExecStopPost runs it even after SIGKILL or a watchdog
kill): E-series cards hold their last analog output, so a dead process leaves the valves
where they were until something writes the safe commands. The valves are left at their
safe (exhausting) commands; the pressures are read once and reported where the sensors can
be read.
"""

from __future__ import annotations

from hal.interface import BackendError
from rtctl.config import ConfigError, load_rig
from rtctl.plant import make_backend
from rtctl.units import format_pressure

__all__ = ["vent_main"]


def vent_main(config: str) -> int:
    """Vent the rig a config names. Returns 0, or raises ConfigError (exit 2) if it cannot."""
    cfg = load_rig(config)
    platform = None
    if cfg.platform is not None:               # a platform's sim: its joints and payload
        from rtctl.assemble import platform_for

        platform = platform_for(cfg)
    backend = make_backend(cfg, reclaim=True, platform=platform)  # a crashed run's sessions may still be on the server
    try:
        backend.open()
    except BackendError as exc:
        raise ConfigError(config, "backend", f"{cfg.backend}: cannot vent: {exc}") from None
    try:
        backend.vent()
        safe = backend.last_commands()
        pressures = None
        try:
            backend.start()
            pressures = backend.read().pressures_pa
        except BackendError:
            pass  # venting is what matters; the reading is for information
        backend.vent()
    finally:
        backend.close()
    names = list(cfg.chambers)
    print("vented: " + ", ".join(f"{n} valve {v:g} V" for n, v in zip(names, safe)))
    if pressures is not None:
        print("pressures now: " + ", ".join(f"{n} {format_pressure(p, cfg.gas.atmosphere)}"
                                            for n, p in zip(names, pressures)))
    return 0

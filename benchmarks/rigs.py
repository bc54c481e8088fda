"""Rig configs for the benchmarks, derived from ``config/sim.yaml`` (one home for both
bench_tick.py and bench_loop.py)."""

from __future__ import annotations

import yaml


def replicate_chambers(data: dict, n: int, stagger: bool = False) -> dict:
    """A copy of the rig config ``data`` with ``n`` copies of its upper chamber: channels
    ai{i}/ao{i}, sides alternating upper/lower, the velocity sensor on ai{n}, and
    ``mpc.stagger`` as given. The strut and its sensors are dropped (a rig of chambers only:
    the mechanics couple exactly two chambers), and with them the stroke limit."""
    data = yaml.safe_load(yaml.safe_dump(data))          # deep copy, YAML-safe
    template = data["chambers"]["upper"]
    data["name"] = f"sim-isolator-{n}ch"
    data["mpc"]["stagger"] = bool(stagger)
    data["chambers"] = {}
    for i in range(n):
        ch = yaml.safe_load(yaml.safe_dump(template))
        ch["side"] = "upper" if i % 2 == 0 else "lower"
        ch["sensor"]["channel"] = f"ai{i}"
        ch["output"]["channel"] = f"ao{i}"
        data["chambers"][f"c{i:02d}"] = ch
    if data.get("velocity"):
        data["velocity"]["channel"] = f"ai{n}"
    for key in ("strut", "payload_velocity", "payload_accel", "base_accel", "stroke"):
        data.pop(key, None)
    data["limits"].pop("max_stroke_mm", None)
    return data

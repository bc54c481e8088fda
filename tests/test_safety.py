"""The safety block's checks of the strut (rtctl.runtime.safety): the stroke and the outer
loop's payload sensor, as tables of readings in and states out."""

from __future__ import annotations

import math
from pathlib import Path

import pytest

from hal.interface import Sample
from rtctl.assemble import safety_for
from rtctl.config import load_rig
from rtctl.control.isolation import IsolationGains
from rtctl.plant import io_config

ROOT = Path(__file__).resolve().parents[1]
P0 = 4.4 * 98066.5 + 101325.0


def safety(config: Path | None = None, text: str | None = None, tmp: Path | None = None, active: bool = True):
    if text is not None:
        config = tmp / "rig.yaml"
        config.write_text(text)
    cfg = load_rig(config or ROOT / "config" / "sim.yaml")
    gains = IsolationGains(active=active, skyhook_n_s_per_m=800.0) if active else None
    return safety_for(cfg, gains), io_config(cfg)


def feed(s, rows):
    """Feed (t, stroke m, payload velocity m/s) rows; the state after each."""
    out = []
    for k, (t, stroke, v) in enumerate(rows):
        ok = s.check_sample(k, Sample(t_s=t, pressures_pa=[P0, P0], stroke_m=stroke, payload_velocity_m_s=v),
                            [6.0, 6.0])
        out.append((ok, s.state))
    return out


def ticks(n, stroke=lambda k: 0.0, v=lambda k: 1e-3 * math.sin(k)):
    return [(k * 1e-3, stroke(k), v(k)) for k in range(n)]


# rows -> (the fault's kind or None, the degradation's words or None)
CASES = {
    "quiet": (ticks(800), None, None),
    "beyond the stroke limit": (ticks(50, stroke=lambda k: 0.0151 if k == 40 else 0.0), "stroke", None),
    "the stroke is NaN": (ticks(50, stroke=lambda k: math.nan if k == 20 else 0.0), "sensor_invalid", None),
    "the geophone is NaN": (ticks(50, v=lambda k: math.nan if k >= 30 else 1e-3), None, "reading is nan"),
    "the geophone at its rail": (ticks(50, v=lambda k: 0.25 if k >= 30 else 1e-3), None, "range limit"),
    "stuck while the stroke moves": (ticks(900, stroke=lambda k: 1e-3 * math.sin(k / 30), v=lambda k: 0.01),
                                     None, "unchanged"),
    "still while nothing moves": (ticks(900, v=lambda k: 0.0), None, None),
}


@pytest.mark.parametrize("case", list(CASES))
def test_the_struts_checks(case):
    rows, fault, words = CASES[case]
    s, _ = safety()
    out = feed(s, rows)
    assert (s.fault.kind if s.fault else None) == fault, (s.fault, s.degraded)
    assert (words in s.degraded.cause) if words else s.degraded is None, s.degraded
    if words:
        assert s.state == "degraded" and s.ok          # the run goes on
        assert s.fault is None
    if fault:
        first_bad = next(k for k, (ok, _) in enumerate(out) if not ok)
        assert s.state == "venting" and s.fault.tick == first_bad


def test_the_stroke_limit_arms_once_the_payload_is_inside_it():
    s, _ = safety()
    rows = [(k * 1e-3, -0.0205 + k * 1e-4, 1e-3 * math.sin(k)) for k in range(300)]   # lifted off the stop
    rows += [(0.3 + k * 1e-3, 0.0152, 1e-3 * math.sin(k)) for k in range(3)]
    out = feed(s, rows)
    assert all(ok for ok, _ in out[:300]) and s.fault.kind == "stroke"


def test_a_card_at_its_rail_reads_one_code_short_of_full_scale_and_still_counts():
    """A 12-bit card's top code is 10 V less one LSB: a geophone stuck at its rail reads that."""
    s, io = safety(ROOT / "config" / "rig.yaml")
    ch = io.payload_velocity
    top = ch.to_si(ch.max_v - (ch.max_v - ch.min_v) / 4096)
    feed(s, ticks(20) + [(0.02 + k * 1e-3, 0.0, top) for k in range(3)])
    assert s.state == "degraded" and "range limit" in s.degraded.cause


def test_a_negative_lvdt_gain_is_a_working_lvdt(tmp_path):
    text = (ROOT / "config" / "sim.yaml").read_text().replace("  gain_mm_per_v: 2.5", "  gain_mm_per_v: -2.5")
    s, _ = safety(text=text, tmp=tmp_path)
    out = feed(s, ticks(100, stroke=lambda k: 0.002))
    assert all(ok for ok, _ in out) and s.fault is None
    feed(s, [(0.2, 0.016, 1e-3)])
    assert s.fault.kind == "stroke"


def test_without_the_outer_loop_the_payload_sensor_is_not_watched():
    s, _ = safety(active=False)
    feed(s, ticks(50, v=lambda k: math.nan))
    assert s.degraded is None and s.state == "running"

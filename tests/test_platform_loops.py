"""The outer loops of a platform (rtctl.control.platform_loops) in closed loop on the fast sim.

The harness (tests/platform_harness.py) ticks hal.platform's sim of config/platform.yaml (eight
of today's struts under 706 kg) with the real Controller (16 MPC loops, staggered) and the
outer loop; the oracles are the platform's own: its payload's pose, its chambers' pressures,
its modal coordinates q = Phi^T M X (Phi from rtctl.platform.model's eig(K, M)).
"""

from __future__ import annotations

import math
import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent))
from platform_harness import Harness, gains, platform  # noqa: E402

from rtctl.control.isolation import StrutIsolation  # noqa: E402


def modal_envelope(h: Harness, seconds: float, windows: int) -> np.ndarray:
    """The largest |q_j| of each mode in each of ``windows`` equal windows over ``seconds``."""
    pf = h.pf
    r = h.run(seconds, every=10)
    q = r["pose"] @ (pf.M @ pf.modes.shapes)
    per = len(q) // windows
    return np.array([np.abs(q[k * per:(k + 1) * per]).max(axis=0) for k in range(windows)])


KICK = [0.002, 0.0, 0.002, 0.0, 0.0, 0.003]     # m, m, m, rad, rad, rad: rings x, z, rz and the ry rocking


# --------------------------------------------------------------------------- decentralized
def test_the_passive_platform_holds_its_payload_without_drift():
    """``active: false``: every strut's loop holds its sealed-chamber pressures (Eq. 2) at its
    stroke. At rest for 4 s the payload neither sags nor drifts (its pose within 0.5 mm and
    0.5 mrad, the last second's mean within 0.3 mm of the first's), every chamber stays
    within 10 kPa of its work point, and no strut's force is asked for."""
    h = Harness(gains("decentralized", active=False))
    assert h.outer.state == "off" and len(h.outer.loops) == 8
    r = h.run(4.0, every=10)
    pose = r["pose"]
    assert np.abs(pose).max() < 5e-4, np.abs(pose).max(axis=0)
    assert np.abs(pose[-100:].mean(axis=0) - pose[:100].mean(axis=0)).max() < 3e-4
    wp = h.pf.work_points_pa.T
    assert np.abs(r["p"] - wp).max() < 10e3
    assert h.outer.strut_force_n == [0.0] * 8
    assert math.isnan(h.outer.velocity_estimate[0])


def test_decentralized_loops_write_every_chamber_from_their_own_strut():
    """Each strut's StrutIsolation writes its own two chambers of the controller's one list
    (the 16 setpoints all set, each pair about its strut's own air spring): a strut pushed
    out by 3 mm (held there) gets its lower chamber's setpoint below its work point and its
    upper's above (Eq. 2), the others' stay at theirs."""
    h = Harness(gains("decentralized", active=False))
    out = h.outer
    assert all(isinstance(loop, StrutIsolation) for loop in out.loops)
    assert all(loop.setpoint_pa is out.setpoint_pa for loop in out.loops)
    s = h.sample
    s.strut_stroke_m[:] = [0.003] + [0.0] * 7
    out.update(s, h.dt)
    wp = h.pf.work_points_pa
    lo, up = h.il[0], h.iu[0]
    assert out.setpoint_pa[lo] < wp[0, 0] - 1e3 and out.setpoint_pa[up] > wp[0, 1] + 1e3
    for i in range(1, 8):
        assert out.setpoint_pa[h.il[i]] == pytest.approx(wp[i, 0], abs=1.0)
        assert out.setpoint_pa[h.iu[i]] == pytest.approx(wp[i, 1], abs=1.0)


def test_decentralized_skyhook_damps_every_ringing_mode():
    """Decentralized (each strut's skyhook on its own geophone, c_sky 1500 N s/m): a kick
    that rings four of the six modes (x, z, rz, the ry rocking) has died to under 1/2.5 of the passive platform's
    ringing in every one of them 2-3 s after the kick (passive: zeta 0.02-0.06; measured:
    x 0.37, z 0.10, rz 0.23, ry 0.37 of passive)."""
    out = {}
    for name, g in (("passive", gains("decentralized", active=False)),
                    ("active", gains("decentralized", skyhook_n_s_per_m=1500.0))):
        h = Harness(g)
        h.rig.displace(KICK)
        out[name] = modal_envelope(h, 3.0, 3)
    ringing = out["passive"][0] > 0.01
    assert ringing.sum() == 4
    assert np.all(out["active"][2][ringing] < out["passive"][2][ringing] / 2.5), (out["active"][2], out["passive"][2])

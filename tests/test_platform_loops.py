"""The outer loops of a platform (rtctl.control.platform_loops) in closed loop on the fast sim.

The harness (tests/platform_harness.py) ticks hal.platform's sim of config/platform.yaml (its
struts under its payload, as rtctl.platform.model loads them) with the real Controller (16 MPC
loops, staggered) and the outer loop; the oracles are the platform's own: its payload's pose,
its chambers' pressures, its modal coordinates q = Phi^T M X (Phi from rtctl.platform.model's
tangent modes, eig(K_t, M): what the payload rings at and what the modal loop acts on).
"""

from __future__ import annotations

import math
import os
import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent))
from platform_harness import Harness, gains, platform, six_axis_random  # noqa: E402

from rtctl.control.isolation import StrutIsolation  # noqa: E402


def modal_envelope(h: Harness, seconds: float, windows: int) -> np.ndarray:
    """The largest |q_j| of each tangent mode in each of ``windows`` equal windows over ``seconds``."""
    pf = h.pf
    r = h.run(seconds, every=10)
    q = r["pose"] @ (pf.M @ pf.tangent_modes.shapes)
    per = len(q) // windows
    return np.array([np.abs(q[k * per:(k + 1) * per]).max(axis=0) for k in range(windows)])


KICK = [0.002, 0.0, 0.002, 0.0, 0.0, 0.003]     # m, m, m, rad, rad, rad: rings x, z, rz and the ry rocking


def kicked_modes() -> np.ndarray:
    """The tangent modes KICK puts a share into (its modal coordinates q0 = Phi^T M KICK at
    least a tenth of the largest): on the octo-strut x, z, the ry rocking and rz."""
    pf = platform()[1]
    q0 = np.abs(pf.tangent_modes.shapes.T @ pf.M @ np.array(KICK))
    return q0 >= 0.1 * q0.max()


@pytest.fixture(scope="module")
def passive_kick() -> np.ndarray:
    """The passive platform's ringing after KICK: each mode's largest |q| in the seconds
    0-1 and 1-2 after it (two rows)."""
    h = Harness(gains("decentralized", active=False))
    h.rig.displace(KICK)
    return modal_envelope(h, 2.0, 2)


# --------------------------------------------------------------------------- decentralized
def test_the_passive_platform_holds_its_payload_without_drift():
    """``active: false``: every strut's loop holds its sealed-chamber pressures (Eq. 2) at its
    stroke. At rest for 3 s the payload neither sags nor drifts (its pose within 0.5 mm and
    0.5 mrad, the last second's mean within 0.3 mm of the first's), every chamber stays
    within 10 kPa of its work point, and no strut's force is asked for."""
    h = Harness(gains("decentralized", active=False))
    assert h.outer.state == "off" and len(h.outer.loops) == 8
    r = h.run(3.0, every=10)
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


def test_decentralized_skyhook_damps_every_ringing_mode(passive_kick):
    """Decentralized (each strut's skyhook on its own geophone, c_sky 1500 N s/m): a kick
    that rings four of the six tangent modes (x, z, rz, the ry rocking) has died to under
    1/2.5 of the passive platform's ringing in every one of them 1-2 s after the kick
    (passive: zeta 0.04-0.07; measured: x 0.06, z 0.07, ry 0.17, rz 0.24 of passive; a third
    of the skyhook, 500 N s/m, gives 0.33, 0.24, 0.22, 0.16, a tenth 0.70, 0.66, 0.44, 0.21).
    Not later: by 2 s the passive rz mode (2.84 Hz at zeta 0.073 on config/platform.yaml)
    has died to the size of the active payload's slow return through its geophones'
    0.05 Hz high-pass (c/(k tau) of the kick), which the largest |q| then compares."""
    h = Harness(gains("decentralized", skyhook_n_s_per_m=1500.0))
    h.rig.displace(KICK)
    active = modal_envelope(h, 2.0, 2)
    ringing = kicked_modes()
    assert ringing.sum() == 4
    assert np.all(active[1][ringing] < passive_kick[1][ringing] / 2.5), (active[1], passive_kick[1])


# --------------------------------------------------------------------------- modal
def skyhook_wrench(pf, zeta, xd):
    """Eq. M1, computed here on the platform's tangent modes (Phi, w_j of eig(K_t, M)):
    W = -M Phi diag(2 zeta_j w_j) Phi^T M X'."""
    Phi, M = pf.tangent_modes.shapes, pf.M
    w = 2.0 * np.pi * np.asarray(pf.tangent_modes.frequency_hz)
    return -M @ Phi @ np.diag(2.0 * np.asarray(zeta) * w) @ Phi.T @ M @ xd


def at_rest(h: Harness, strokes=None):
    """The harness's loop started at rest on still geophones (and the given strokes)."""
    s = h.sample
    s.strut_stroke_m[:] = [0.0] * 8 if strokes is None else list(strokes)
    s.strut_velocity_m_s[:] = [0.0] * 8
    h.outer.start(s)
    return s


def test_modal_estimate_and_wrench_are_the_platforms():
    """Geophones reading a rigid payload's velocity X' (v = J X', the residual zero): the
    loop's velocity_estimate is X' (to the high-pass's first step, 0.1 %), and the struts'
    forces, carried back to the payload (J^T f), are the skyhook wrench of Eq. M1 computed
    here from rtctl.platform.model's M and tangent modes (the loop's default: what the payload
    rings at) with different damping ratios per mode
    (1e-9 relative); the forces are the minimum-norm ones (no part in the null space of J^T)."""
    zeta = (0.2, 0.3, 0.4, 0.5, 0.6, 0.7)
    h = Harness(gains("modal", mode_damping=zeta))
    pf, out = h.pf, h.outer
    s = at_rest(h)
    xd = np.array([0.004, -0.003, 0.002, 0.01, -0.008, 0.006])
    s.strut_velocity_m_s[:] = (pf.J @ xd).tolist()
    out.update(s, h.dt)
    est = np.array(out.velocity_estimate)
    assert est == pytest.approx(xd, rel=1e-3)
    f = np.array(out.strut_force_n)
    W = skyhook_wrench(pf, zeta, est)
    assert pf.J.T @ f == pytest.approx(W, rel=1e-9, abs=1e-9 * np.abs(W).max())
    null = np.linalg.svd(pf.J.T)[2][6:]
    assert np.abs(null @ f).max() < 1e-9 * np.abs(f).max()
    assert out.saturated_ticks == 0 and out.balanced_ticks == 0


def test_the_null_space_keeps_a_strut_inside_its_range_with_the_wrench_unchanged():
    """Strut s1 extended 12 mm (its upper chamber's spring pressure high: little pull left)
    and asked to pull more than its chambers give while the other seven have room: the loop
    moves the excess along the null space of J^T (Eq. M3). Every strut's force is given in
    full (no saturation counted), every setpoint inside its limits, s1 at its pull limit, and
    the wrench J^T f on the payload is the one asked for (1e-6 relative). Without the
    balancing, s1's force is clipped and the wrench is not the one asked for."""
    h = Harness(gains("modal"))
    pf, out = h.pf, h.outer
    s = at_rest(h, [0.012] + [0.0] * 7)
    J = pf.J
    G = np.linalg.pinv(J.T) @ skyhook_wrench(pf, out.gains.mode_damping, np.eye(6))
    H = J @ np.linalg.pinv(J)
    lo, up = out.struts[0].lower, out.struts[0].upper
    from hal.physics import sealed_pressure
    bu = sealed_pressure(0.012, up.p0_pa, up.geometry, h.cfg.gas.n)
    bl = sealed_pressure(0.012, lo.p0_pa, lo.geometry, h.cfg.gas.n)
    f_min = lo.geometry.area_m2 * (lo.lo_pa - bl) + up.geometry.area_m2 * (bu - up.hi_pa)
    tau = -1.3 * abs(f_min) / H[0, 0] * H[:, 0]                   # s1 pulls 1.3 x what it can
    xd = np.linalg.lstsq(G, tau, rcond=None)[0]
    s.strut_velocity_m_s[:] = (J @ xd).tolist()
    out.update(s, h.dt)
    f = np.array(out.strut_force_n)
    asked = G @ np.array(out.velocity_estimate)
    assert asked[0] < 1.2 * f_min                                  # really beyond s1's range
    assert out.balanced_ticks == 1 and out.saturated_ticks == 0
    assert f[0] == pytest.approx(f_min, rel=1e-6)
    assert J.T @ f == pytest.approx(J.T @ asked, rel=1e-6, abs=1e-6 * np.abs(J.T @ asked).max())
    sp = np.array(out.setpoint_pa)
    assert np.all(sp >= lo.lo_pa - 1e-6) and np.all(sp <= lo.hi_pa + 1e-6)


def test_modal_skyhook_damps_every_ringing_mode(passive_kick):
    """Modal skyhook with the default damping ratios (0.5 per mode): the kick's four ringing
    modes have died to under a third of the passive platform's 1-2 s after the kick
    (measured: x 0.06, z 0.07, ry 0.17, rz 0.19), with no strut saturated."""
    out = {"passive": passive_kick}
    h = Harness(gains("modal"))
    h.rig.displace(KICK)
    out["modal"] = modal_envelope(h, 2.0, 2)
    assert h.outer.saturated_ticks == 0 and h.outer.state == "active"
    assert not any(h.outer.sensor_dropped)
    ringing = kicked_modes()
    assert ringing.sum() == 4
    assert np.all(out["modal"][1][ringing] < out["passive"][1][ringing] / 3.0), (out["modal"][1], out["passive"][1])


@pytest.mark.slow
def test_six_axis_random_base_active_peaks_far_below_passive():
    """The acceptance's numbers with the harness's own estimate (tests/platform_harness.py's
    multi-input H1 from the payload's and base's six-axis accelerations at the centre of
    mass; the run's is rtctl.analysis.transmissibility6): on 30 s of uncorrelated six-axis
    random base (0.01 m/s^2, 0.02 rad/s^2 RMS, 0.3-40 Hz), the peak of ||T||_F / sqrt 6 is
    at least 12 dB lower with the modal loop (default damping ratios) and with the
    decentralized one (c_sky 1500 N s/m) than passive (measured 12.8 and 13.7 dB); above three
    times the highest tangent mode (8.5 Hz on config/platform.yaml, to 30 Hz) each loop's mean
    excess over passive is its predicted one (rtctl.platform.predict with the same gains)
    within 0.5 dB: the skyhook's own price up there, which this geometry's prediction puts
    at 0.67 dB modal and 0.94 dB decentralized on the band's mean (up to 0.81 and 1.12 dB),
    measured 0.79 and 1.16 dB (the 30 s estimate's single bins scatter +-0.6 dB about it);
    every run's strokes inside the end stops, its chambers inside the pressure limits (the
    passive platform's too: on this geometry its lowest mode dies out, test_the_passive_
    platforms_lowest_mode_dies_out)."""
    from platform_harness import frobenius_db

    from rtctl.platform.predict import PlatformLoop, platform_cascade_params, predict_platform

    cfg, pf = platform()[:2]
    runs, loops = {}, {}
    for name, g in (("passive", gains("decentralized", active=False)), ("modal", gains("modal")),
                    ("decentralized", gains("decentralized", skyhook_n_s_per_m=1500.0))):
        h = Harness(g, base=six_axis_random(0.01, 0.02, band_hz=(0.3, 40.0), duration_s=36.0))
        r = h.run(32.0, every=4)
        assert np.abs(r["stroke"]).max() < pf.stroke_limit_m.min(), name
        assert cfg.limits.min_pressure < r["p"].min() and r["p"].max() < cfg.limits.max_pressure, name
        f, db, _ = frobenius_db(r["base"][500:], r["payload"][500:], 250.0, segment_s=6.0)
        runs[name] = db
        loops[name] = PlatformLoop(g.mode, (g,) * len(pf.names),
                                   [{"damping_ratio": z} for z in g.mode_damping] if g.mode == "modal" else None)
    band, high = (f > 0.3) & (f < 30.0), (f > 3.0 * pf.tangent_modes.frequency_hz.max()) & (f < 30.0)
    predicted = {}
    for name, loop in loops.items():
        T = predict_platform(platform_cascade_params(cfg, None, pf, loop=loop), f[high])
        predicted[name] = 10.0 * np.log10(np.sum(np.abs(T) ** 2, axis=(1, 2)) / 6.0)
    passive = runs["passive"][band].max()
    for name in ("modal", "decentralized"):
        assert passive - runs[name][band].max() >= 12.0, (name, passive, runs[name][band].max())
        excess = (runs[name][high] - runs["passive"][high]).mean()
        expected = (predicted[name] - predicted["passive"]).mean()
        assert abs(excess - expected) <= 0.5, (name, excess, expected)


@pytest.mark.slow
def test_the_passive_platforms_lowest_mode_dies_out():
    """Kicked along x (1 mm), the passive platform's lowest tangent mode (modal coordinate 1:
    1.23 Hz, x with ry, on config/platform.yaml) dies out under the chambers' MPC loops
    tracking Eq. 2: from the kick's first second to its fifth at least as fast as the
    struts' oil dampers alone make it (its damping ratio from C, 0.036: e^(-zeta w 4 s) =
    0.33; measured 0.16), and in the eighth second it rings smaller than in the first
    (measured 0.07; the sensors' and pressures' noise keeps it ringing at about 0.1 of the
    kick). On the first geometry (706 kg, 0.33 Hz) the cascade's lag grew it about 0.12/s."""
    h = Harness(gains("decentralized", active=False))
    h.rig.displace([0.001, 0.0, 0.0, 0.0, 0.0, 0.0])
    env = modal_envelope(h, 8.0, 8)[:, 0]
    m = h.pf.tangent_modes
    decay = math.exp(-m.damping_ratio[0] * 2.0 * math.pi * m.frequency_hz[0] * 4.0)
    assert env[4] < env[0] * decay, (env, decay)
    assert env[7] < env[0], env


# --------------------------------------------------------------------------- the residual test
from hal.faults import Fault  # noqa: E402

FAULT_AT_S = 1.0


def shaken_modal(faults=(), seconds=2.5, **kw):
    """A modal run on the six-axis random base (0.05 m/s^2, 0.1 rad/s^2 RMS, 0.3-40 Hz),
    with the given geophone faults; returns the harness after ``seconds``."""
    h = Harness(gains("modal", **kw), base=six_axis_random(0.05, 0.1, band_hz=(0.3, 40.0), duration_s=seconds + 5),
                faults=faults)
    h.run(seconds, every=50)
    return h


def test_the_residual_test_raises_no_alarm_on_the_clean_sims_noise():
    """A clean modal run on the shaken base (its geophones' own noise, 2e-5 m/s, their
    common offset, the exact kinematics' departure from J): no sensor dropped over 2 s; the
    normalised residual's RMS stays at least five times below its threshold (measured
    5.4e-5 m/s against 5e-4; 3e-5 at half this base's level)."""
    h = Harness(gains("modal"), base=six_axis_random(0.05, 0.1, band_hz=(0.3, 40.0), duration_s=8))
    worst = h.run(2.0, every=1, record=lambda h: h.outer.residual.rms_m_s)["extra"].max()
    assert not any(h.outer.sensor_dropped) and h.outer.sensor_drops == 0
    assert worst < h.outer.residual.threshold_m_s / 5.0, worst


@pytest.mark.parametrize("kind, strut, param", [("sensor_spike", "s3", 0.01),
                                                pytest.param("sensor_spike", "s2", -0.01, marks=pytest.mark.slow),
                                                ("sensor_stuck", "s6", None)],
                         ids=["offset+0.01-s3", "offset-0.01-s2", "stuck-s6"])
def test_the_residual_finds_a_failed_geophone_and_the_loop_goes_on_with_seven(kind, strut, param):
    """A geophone offset by 0.01 m/s (either sign), or stuck, at 1 s in a modal run: the
    residual test drops that strut's geophone, and only it, within 0.5 s (the octo-strut's
    symmetry leaves four candidates with the same residual: the faulty reading is the one
    that stepped, or stopped); the cause names the strut; J^+ is then the other seven's
    (the dropped column zero) and the loop goes on active, unsaturated, its estimate finite."""
    fault = Fault(kind, FAULT_AT_S, 100.0 if kind == "sensor_spike" else None, param=param,
                  sensor=f"payload_velocity:{strut}")
    h = shaken_modal((fault,))
    out = h.outer
    i = h.pf.names.index(strut)
    assert out.sensor_dropped == [k == i for k in range(8)], out.sensor_dropped
    assert FAULT_AT_S < out.sensor_drop_t_s[i] <= FAULT_AT_S + 0.5, out.sensor_drop_t_s[i]
    assert f"strut {strut}" in out.sensor_drop_cause[i] and out.sensor_drops == 1
    assert np.abs(out._Jp[:, i]).max() < 1e-12                    # J^+ of the other seven
    assert out._Jp @ h.pf.J == pytest.approx(np.eye(6), abs=1e-9)
    assert out.state == "active" and out.saturated_ticks == 0
    assert all(math.isfinite(x) for x in out.velocity_estimate)


@pytest.mark.slow
def test_after_the_drop_the_modal_loop_still_damps(passive_kick):
    """With s3's geophone offset at 1 s and dropped, a kick given after (at 1.3 s) still
    dies fast on the seven: each ringing mode's largest |q| 1-2 s after the kick under a
    third of the passive platform's (measured x 0.08, z 0.06, ry 0.11, rz 0.27; the clean
    modal loop's 0.06-0.19)."""
    h = Harness(gains("modal"), faults=(Fault("sensor_spike", FAULT_AT_S, 100.0, param=0.01,
                                              sensor="payload_velocity:s3"),))
    h.run(1.3, every=100)
    assert h.outer.sensor_dropped[2]
    h.rig.displace(KICK)
    env = modal_envelope(h, 2.0, 2)[1]
    ringing = kicked_modes()
    assert ringing.sum() == 4
    assert np.all(env[ringing] < passive_kick[1][ringing] / 3.0), (env, passive_kick[1])


# --------------------------------------------------------------------------- the experiment's keys
from rtctl.cli import main  # noqa: E402
from rtctl.experiment import load_experiment  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
EXCITE = {"kind": "random", "axis": "all", "rms_m_s2": 0.01, "rms_rad_s2": 0.02, "band_hz": [0.3, 40],
          "duration_s": 10}


def experiment_file(tmp_path, isolation, rig="platform.yaml", excitation=EXCITE) -> Path:
    import yaml

    exp = {"kind": "experiment", "name": "platform_loops", "rig": str(ROOT / "config" / rig), "duration_s": 5,
           "isolation": isolation}
    if excitation is not None:
        exp["excitation"] = excitation
    path = tmp_path / "exp.yaml"
    path.write_text(yaml.safe_dump(exp, sort_keys=False))
    return path


def test_a_modal_experiment_resolves_to_the_loops_gains(tmp_path, capsys):
    """``isolation: {mode: modal, modes: [...six...], residual: {...}}`` on config/platform.yaml
    passes ``rtctl check`` (exit 0, its line naming the modal loop and its ratios) and resolves
    to the gains platform_outer_loop builds from: each mode's ratio, the residual's settings;
    the defaults (0.5 per mode, 5e-4 m/s for 0.1 s) when left out; ``isolation: off`` is the
    passive platform."""
    zeta = [0.3, 0.3, 0.6, 0.4, 0.5, 0.5]
    path = experiment_file(tmp_path, {"mode": "modal", "modes": [{"damping_ratio": z} for z in zeta],
                                      "residual": {"threshold_m_s": 0.001, "time_s": 0.2}})
    assert main(["check", str(path)]) == 0
    assert "modal loop, added damping ratios 0.3, 0.3, 0.6, 0.4, 0.5, 0.5" in capsys.readouterr().out
    g = load_experiment(path).isolation
    assert g.mode == "modal" and g.active and g.mode_damping == tuple(zeta)
    assert (g.residual_threshold_m_s, g.residual_time_s) == (0.001, 0.2)
    g = load_experiment(experiment_file(tmp_path, {"mode": "modal"})).isolation
    assert g.mode_damping == (0.5,) * 6 and (g.residual_threshold_m_s, g.residual_time_s) == (5e-4, 0.1)
    g = load_experiment(experiment_file(tmp_path, {"mode": "decentralized", "skyhook_damping_ratio": 0.3})).isolation
    pf = platform()[1]                              # c_sky = 2 zeta sqrt(k_i m_i), m_i = f_i / g: each strut's share
    assert g.mode == "decentralized"
    assert [g.skyhook_n_s_per_m] * 8 == pytest.approx(2 * 0.3 * np.sqrt(pf.stiffness_n_per_m * pf.force_n / pf.g), rel=1e-6)
    g = load_experiment(experiment_file(tmp_path, "off")).isolation
    assert not g.active and g.mode == "decentralized"


BAD = [
    ("sim.yaml", {"mode": "modal", "skyhook_damping_ratio": 0.3}, None, "isolation.mode",
     "modal is a platform's outer loop"),
    ("platform.yaml", {"mode": "strut", "skyhook_damping_ratio": 0.3}, EXCITE, "isolation.mode", "is a platform"),
    ("platform.yaml", {"skyhook_damping_ratio": 0.3}, EXCITE, "isolation.mode", "is a platform"),
    ("platform.yaml", {"mode": "modal", "modes": [{"damping_ratio": 0.5}] * 5}, EXCITE, "isolation.modes",
     "give six modes' damping ratios"),
    ("platform.yaml", {"mode": "modal", "modes": [{"damping_ratio": 0.5}] * 2 + [{"damping_ratio": -0.1}]
                       + [{"damping_ratio": 0.5}] * 3}, EXCITE, "isolation.modes[2].damping_ratio", "greater than or equal to 0"),
    ("platform.yaml", {"mode": "modal", "modes": [{"damping_ratio": 3.0}] * 6}, EXCITE,
     "isolation.modes[0].damping_ratio", "within 0 .. 2"),
    ("platform.yaml", {"mode": "decentralized", "skyhook_n_s_per_m": 900, "modes": [{"damping_ratio": 0.5}] * 6},
     EXCITE, "isolation.modes", "the modal loop's"),
    ("platform.yaml", {"mode": "modal", "skyhook_n_s_per_m": 900}, EXCITE, "isolation.skyhook_n_s_per_m",
     "give isolation.modes"),
    ("platform.yaml", {"mode": "modal", "residual": {"threshold_m_s": 0}}, EXCITE, "isolation.residual.threshold_m_s",
     "greater than 0"),
]


@pytest.mark.parametrize("rig, isolation, excitation, key, words", BAD,
                         ids=["strut-rig-modal", "platform-strut", "platform-no-mode", "five-modes", "negative-ratio",
                              "ratio-too-large", "decentralized-with-modes", "modal-with-skyhook", "zero-threshold"])
def test_bad_isolation_keys_get_one_line_naming_the_key(tmp_path, capsys, rig, isolation, excitation, key, words):
    """A strut rig asked for the modal loop, a platform asked for the strut's (or no mode),
    five modes, a negative or too large damping ratio, modal keys on the decentralized loop
    (and a strut skyhook on the modal one), a zero residual threshold: ``rtctl check`` prints
    one line naming the file and the key path, and exits 2."""
    path = experiment_file(tmp_path, isolation, rig, excitation)
    assert main(["check", str(path)]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1, err
    assert str(path) in err and key in err and words in err, err


# --------------------------------------------------------------------------- rtctl set
def test_a_modes_damping_ratio_is_set_live_with_a_ramp_and_a_watcher_may_not(tmp_path):
    """``rtctl set isolation.modes.3.damping_ratio=0.4`` on a modal run (the Tuner of the
    run's tuning, the harness's loop ticking in its own thread as the daemon's does): a
    watcher (uid 65534, not the daemon's user nor in tuning.group) is refused in one line and
    nothing changes; the daemon's user's change is applied between two ticks and ramps mode
    3's ratio from 0.5 to 0.4 over tuning.ramp_s (1 s: halfway after half of it), the other
    modes' left at 0.5; the struts' forces are then Eq. M1's with the new ratios; ``rtctl
    get`` says 0.4, and the change is recorded with its old and new values. A negative
    ratio is refused naming the key."""
    import threading

    import yaml

    from rtctl.config import load_rig
    from rtctl.runtime.status import Peer
    from rtctl.tuning import Tuner

    path = experiment_file(tmp_path, {"mode": "modal"})
    exp = load_experiment(path)
    h = Harness(exp.isolation)
    records = []
    stop = threading.Event()
    tuner = Tuner(yaml.safe_load(path.read_text()), load_rig(ROOT / "config" / "platform.yaml"), exp, h.ctl,
                  h.plans, clock=lambda: (h.k, h.k * h.dt, not stop.is_set()), record=records.append)
    assert "isolation.modes.3.damping_ratio" in tuner.tunable()

    def loop():
        while not stop.is_set():
            h.tick()

    watcher = Peer(pid=1, uid=65534, gid=65534)
    me = Peer(pid=os.getpid(), uid=os.geteuid(), gid=os.getegid())
    thread = threading.Thread(target=loop)
    thread.start()
    try:
        reply = tuner.set({"isolation.modes.3.damping_ratio": 0.4}, watcher)
        assert "may observe but not tune" in reply["refused"] and "\n" not in reply["refused"]
        assert h.outer.mode_damping_in_force == (0.5,) * 6
        reply = tuner.set({"isolation.modes.3.damping_ratio": 0.4}, me)
        assert "applied" in reply, reply
    finally:
        stop.set()
        thread.join()
    tick = records[-1]["tick"]
    assert records[-1]["changes"]["isolation.modes.3.damping_ratio"] == {"old": 0.5, "new": 0.4}
    while h.k < tick + 500:
        h.tick()
    w = (h.k - tick) * h.dt / 1.0
    assert 0.0 < w < 1.0
    z = h.outer.mode_damping_in_force
    assert z[3] == pytest.approx(0.5 - 0.1 * w, abs=1e-9) and z[:3] + z[4:] == (0.5,) * 5
    while h.k < tick + 1001:
        h.tick()
    assert h.outer.mode_damping_in_force == (0.5, 0.5, 0.5, 0.4, 0.5, 0.5)
    s = at_rest(h)
    xd = np.array([0.004, -0.003, 0.002, 0.01, -0.008, 0.006])
    s.strut_velocity_m_s[:] = (h.pf.J @ xd).tolist()
    h.outer.update(s, h.dt)
    W = skyhook_wrench(h.pf, (0.5, 0.5, 0.5, 0.4, 0.5, 0.5), np.array(h.outer.velocity_estimate))
    assert h.pf.J.T @ np.array(h.outer.strut_force_n) == pytest.approx(W, rel=1e-9, abs=1e-9 * np.abs(W).max())
    assert tuner.values()["isolation.modes.3.damping_ratio"] == 0.4
    tuner._last_accept = -math.inf                                  # past tuning.min_interval_s
    reply = tuner.set({"isolation.modes.2.damping_ratio": -0.1}, me)
    assert "isolation.modes[2].damping_ratio" in reply["refused"], reply


def test_a_decentralized_struts_lost_geophone_leaves_that_strut_passive_and_the_others_on():
    """Decentralized: strut s5's geophone reads NaN from 0.5 s (a dropout). Its own loop
    drops out (its force ramped to zero: that strut passive), the platform's outer loop stays
    active with the other seven, the drop is told (sensor_dropped, the cause naming s5 and
    the NaN, its time), and no command goes NaN."""
    h = Harness(gains("decentralized", skyhook_n_s_per_m=1500.0),
                faults=(Fault("sensor_dropout", 0.5, sensor="payload_velocity:s5"),))
    h.run(2.0, every=100)
    out = h.outer
    assert out.sensor_dropped == [i == 4 for i in range(8)]
    assert "strut s5" in out.sensor_drop_cause[4] and "NaN" in out.sensor_drop_cause[4]
    assert 0.5 <= out.sensor_drop_t_s[4] < 0.6
    assert out.state == "active" and out.loops[4].state == "dropped" and out.strut_force_n[4] == 0.0
    assert all(math.isfinite(u) for u in h.ctl.commands_v)

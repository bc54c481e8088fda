"""The platform's predicted 6x6 transmissibility (rtctl.platform.predict) and the strut's responses
it is made of (rtctl.analysis.cascade).

The oracles are the test's own: cascade.predict's numbers as main computed them before its
responses were split out (a table); today's strut cascade for a platform of one vertical strut;
hal.platform.PlatformRig's exact wrench (finite differences, the chambers' pressures held) for
the static terms; and PlatformRig itself, driven directly with the valves held at their
work-point commands (the open-loop platform, no controller), for the dynamics.
"""

from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path

import numpy as np
import pytest
import yaml

from hal.platform import Payload, PlatformParameters, PlatformRig, PlatformStrut, rotation_matrix
from rtctl.analysis import cascade
from rtctl.experiment import load_experiment
from rtctl.plant import bleed_of, cascade_params, gas_of, plan, valve_of
from rtctl.platform.model import load_platform
from rtctl.platform.predict import dynamic_stiffness, platform_cascade_params, predict_platform

CONFIG = Path(__file__).resolve().parents[1] / "config"
EXPERIMENTS = CONFIG / "experiments"

# cascade.predict at F_HZ as main computed it (e3bcfca, before strut_response / outer_demand were
# split out of it), on the shipped experiments' cascade parameters.
F_HZ = [0.1, 0.7, 1.5, 1.95, 4.0, 12.0, 60.0]
MAINS = {
    "isolation_passive": [(1.0024578379101516+9.724996018423138e-05j), (1.1528103979809103-0.004364719725340027j), (2.41485015049966-0.44479513626900924j), (0.44938852086938663-5.974777809994617j), (-0.3274496449551029-0.12308379106458457j), (-0.02941843252898133-0.018612677246881718j), (-0.001145270578723657-0.0034122355189923504j)],
    "isolation_active": [(1.0042784148323347+0.006291169573223621j), (1.2123396528366006-0.29761309344164855j), (0.8505625625968272-1.3119701701635886j), (0.01759835744985372-1.2739124525134489j), (-0.23313778674118446-0.22453332158013165j), (-0.029132154874840815-0.022040994219306033j), (-0.0011597516381355484-0.0034290259693393523j)],
    "isolation_active_no_feedforward": [(1.0043704392456925+0.0064022389407176195j), (1.0957672617030731-0.3002515369903534j), (1.0289316139660982-0.60699243768205j), (1.1525406872843866-0.9211731519879167j), (-0.41358463401320783-0.10581791895699799j), (-0.02942348079529787-0.018413088970126897j), (-0.0011452727811996832-0.0034122328112027975j)],
    "identify_step": [(1.0023298685469568-0.005302223113685674j), (1.127722970389666-0.05196247044290836j), (1.9898383292540802-0.4929665079489923j), (2.3794288351829596-3.913624343250914j), (-0.33948685538642415-0.11816976902819672j), (-0.02940291758140345-0.018585886520467207j), (-0.0011452704703969593-0.0034122353472546027j)],
    "rig_isolation_active": [(1.013727668139175-0.024161593939529935j), (1.0965759633973673-0.2675011982186048j), (0.9405042587097322-1.1409817693298432j), (0.13930818487074714-1.3250773192499334j), (-0.2344158245363285-0.21070552453086153j), (-0.027822198525989168-0.021851737956626677j), (-0.0011277632703591467-0.003456415064335706j)],
}


def strut_cascade(name: str, **gains) -> dict:
    """The cascade.json parameters of a shipped strut experiment (its outer loop's gains changed
    by ``gains``)."""
    exp = load_experiment(EXPERIMENTS / f"{name}.yaml")
    iso = dataclasses.replace(exp.isolation, **gains) if gains else exp.isolation
    return cascade_params(exp.rig, plan(exp.rig), isolation=iso, open_loop=exp.open_loop)


#: The octo-strut this file's numbers are for: config/platform.yaml's struts, chambers and gas
#: under its first layout (0.6 m rings 0.35 m apart, 20-degree pairs, 0.436 m struts) and a 706 kg
#: cylinder 1.2 m across and 1.0 m high (centre of mass 0.5 m above the payload ring): tall on
#: short, leaning struts, its tangent lateral-rocking modes at 0.40 Hz.
TALL = {"layout": {"kind": "octo_strut", "base_radius_m": 0.6, "payload_radius_m": 0.6, "base_height_m": 0.0,
                   "payload_height_m": 0.35, "base_pair_deg": 20.0, "payload_pair_deg": 20.0, "rotation_deg": 0.0},
        "payload": {"mass_kg": 706.0, "com_m": [0.0, 0.0, 0.85],
                    "inertia_kg_m2": [[122.4, 0.0, 0.0], [0.0, 122.4, 0.0], [0.0, 0.0, 127.1]]}}


def open_loop(path):
    """A platform rig config, its platform, and its open-loop cascade (the valves held at the
    commands that hold the platform's work points)."""
    cfg, pf = load_platform(path)
    return cfg, pf, platform_cascade_params(cfg, None, pf)


@pytest.fixture(scope="module")
def octo(tmp_path_factory):
    """:data:`TALL`: config/platform.yaml with its layout and payload replaced (whatever the
    shipped ones are), open loop (:func:`open_loop`)."""
    doc = yaml.safe_load((CONFIG / "platform.yaml").read_text())
    doc["platform"].update(TALL)
    doc["platform"].pop("point_m", None)
    path = tmp_path_factory.mktemp("tall") / "platform.yaml"
    path.write_text(yaml.safe_dump(doc))
    return open_loop(path)


@pytest.fixture(scope="module")
def shipped():
    """config/platform.yaml as shipped, open loop (:func:`open_loop`)."""
    return open_loop(CONFIG / "platform.yaml")


# --------------------------------------------------------------------------- the strut's responses
@pytest.mark.parametrize("name", sorted(MAINS))
def test_the_struts_prediction_is_mains_to_1e_12(name):
    """cascade.predict, now the composition of strut_response and outer_demand, gives the numbers
    main's one linear solve gave on the shipped experiments (passive, active with and without
    the force feed-forward, open loop, the rig's): to 1e-12 relative at every frequency."""
    got = cascade.predict(strut_cascade(name), F_HZ)
    want = np.array(MAINS[name])
    assert np.max(np.abs(got - want) / np.abs(want)) < 1e-12


def one_strut_platform(strut: dict, mode: str = "decentralized") -> dict:
    """A platform of one vertical strut (0.3 m long) under its payload's centre of mass: the
    payload's mass is the strut's, its weight the strut's static force."""
    m, g = strut["strut"]["payload_kg"], strut["strut"]["gravity_m_s2"]
    iso = strut["isolation"]
    return {"platform": {"base_m": [[0.0, 0.0, 0.0]], "payload_m": [[0.0, 0.0, 0.3]], "point_m": [0.0, 0.0, 0.3],
                         "com_m": [0.0, 0.0, 0.3], "mass_kg": m, "inertia_kg_m2": np.diag([4.0, 5.0, 6.0]).tolist(),
                         "gravity_m_s2": g, "force_n": [m * g]},
            "struts": [strut],
            "isolation": None if iso is None else {"mode": mode, "active": iso["active"]}}


@pytest.mark.parametrize("name,gains", [("isolation_passive", {}), ("isolation_active", {}),
                                        ("isolation_active", {"sensor": "payload_accel"}),
                                        ("isolation_active", {"relative_damping_n_s_per_m": 200.0,
                                                              "position_n_per_m": 500.0}),
                                        ("identify_step", {})])
def test_one_vertical_strut_under_its_centre_of_mass_is_todays_strut(name, gains):
    """A platform of one vertical strut under its payload's centre of mass, the strut today's
    cascade (passive; active on the geophone; active on the accelerometer; with relative damping
    and a position term; the valves held): its z/z entry is cascade.predict's to 1e-9, and the
    base's z moves nothing else."""
    strut = strut_cascade(name, **gains)
    f = np.geomspace(0.05, 100.0, 200)
    T = predict_platform(one_strut_platform(strut), f)
    want = cascade.predict(strut, f)
    assert np.max(np.abs(T[:, 2, 2] - want) / np.abs(want)) < 1e-9
    assert np.max(np.abs(np.delete(T[:, :, 2], 2, axis=1))) < 1e-12


# --------------------------------------------------------------------------- the static terms
class Still:
    """A base at a constant pose (at the base frame's origin; m, rad), not moving."""

    def __init__(self, pose) -> None:
        self.pose, self.zero = np.array(pose, float), np.zeros(6)

    def state(self, t):
        return self.pose, self.zero, self.zero


def sim_platform(cfg, pf, params, base=None) -> PlatformRig:
    """PlatformRig on a platform rig config's struts, payload and gas, each chamber at the
    platform's work point and each valve at the command that holds it (the cascade's u0_v)."""
    valve, bleed = valve_of(cfg), bleed_of(cfg)
    struts = tuple(PlatformStrut(n, lo, up, valve, valve, bleed, float(pf.damping_n_s_per_m[i]), float(pf.stroke_limit_m[i]))
                   for i, (n, (lo, up)) in enumerate(zip(pf.names, pf.geometry)))
    u0 = [[next(c["u0_v"] for c in s["chambers"].values() if c["side"] == side) for s in params["struts"]]
          for side in (1, -1)]
    pp = PlatformParameters(pf.base, pf.top, struts, Payload(pf.mass_kg, pf.inertia_kg_m2, pf.com), gas_of(cfg),
                            pf.work_points_pa.T, u0, g=pf.g)
    return PlatformRig(pp, step_s=cfg.sim.step_s, valve_time_constant_s=cfg.sim.valve_time_constant_s, base=base)


def at_origin(X, P) -> np.ndarray:
    """A base pose given at P (translation of P, rotation) as the base's pose at its origin."""
    X = np.asarray(X, float)
    R = rotation_matrix(X[3:])
    return np.concatenate([X[:3] + P - R @ P, X[3:]])


def exact_wrench(rig: PlatformRig, X, Xb, P) -> np.ndarray:
    """The wrench (N, N m) on the payload about its point at P, gravity included, with the base
    at pose Xb and the payload at pose X (both about P, m and rad), the chambers' pressures held
    where they were: hal.platform's exact kinematics and strut forces."""
    p = rig.p.copy()
    rig.base = Still(at_origin(Xb, P))
    rig._base_state(0.0)
    rig.displace(X, point_m=P)
    rig.p[...] = p
    rig._strut_forces()
    F = rig.force_n[:, None] * rig.axis
    c = np.array(rig.c)
    R = rig.R
    B = c + (rig.params.payload_joints_m - rig.c0) @ R.T
    Pn = c + R @ (P - rig.c0)
    weight = np.array([0.0, 0.0, -rig.m * rig.g])
    return np.concatenate([F.sum(axis=0) + weight, np.cross(B - Pn, F).sum(axis=0) + np.cross(c - Pn, weight)])


@pytest.mark.parametrize("which", ["octo", "shipped"])
def test_the_static_terms_are_the_sims_exact_wrench_differentiated(request, which):
    """The static terms of predict's equations are the sim's: at 0 Hz the open-loop platform's
    air holds nothing (its bleed takes every chamber back to its work point, so its pressures
    stay where they were) and ``Z X = R Xb`` is the static wrench's alone, Z(0) = K_f + K_g
    (-dW/dX) and R(0) = K_f + turned_wrench(J^T tau) (dW/dXb), rtctl.platform.geometry's.
    Central differences of PlatformRig's exact wrench (its kinematics, strut forces and weight)
    with the chambers' pressures held, over every axis of the payload's pose and the base's,
    about an off-centre point P (the prediction taken about it): to 1e-6 of the largest entry.
    The base's rotation turns the struts' forces, the payload's the weight's arm. On the
    :data:`TALL` octo-strut and on config/platform.yaml as shipped."""
    cfg, pf, params = request.getfixturevalue(which)
    P = np.array([0.1, -0.05, 0.5])
    Z, R = (x[0].real for x in dynamic_stiffness({**params, "platform": {**params["platform"], "point_m": P.tolist()}},
                                                 [0.0]))
    rig = sim_platform(cfg, pf, params)
    h = 1e-6
    dW_dX, dW_dXb = np.empty((6, 6)), np.empty((6, 6))
    for j in range(6):
        d = np.zeros(6)
        d[j] = h
        dW_dX[:, j] = (exact_wrench(rig, d, 0 * d, P) - exact_wrench(rig, -d, 0 * d, P)) / (2 * h)
        dW_dXb[:, j] = (exact_wrench(rig, 0 * d, d, P) - exact_wrench(rig, 0 * d, -d, P)) / (2 * h)
    scale = np.abs(Z).max()
    assert np.abs(exact_wrench(rig, np.zeros(6), np.zeros(6), P)).max() < 1e-6   # at rest: in balance
    assert np.abs(dW_dX + Z).max() < 1e-6 * scale
    assert np.abs(dW_dXb - R).max() < 1e-6 * scale
    assert np.abs(R - Z).max() > 0.1 * scale      # not the relative pose alone: the weight stays, the base turns the struts


# --------------------------------------------------------------------------- against the sim
class SinesAtP:
    """Base motion: a sine on each axis (amplitudes ``amp`` m / rad, frequencies ``f_hz``) of
    the point P, ramped in over ``ramp_s``; state() at the base frame's origin (small motion)."""

    def __init__(self, amp, f_hz, P, ramp_s: float = 1.0) -> None:
        self.amp, self.w, self.P, self.ramp = np.asarray(amp, float), 2 * np.pi * np.asarray(f_hz, float), P, ramp_s

    def state(self, t):
        k = min(1.0, t / self.ramp)
        s, c = np.sin(self.w * t), np.cos(self.w * t)
        out = []
        for y in (self.amp * s * k, self.amp * self.w * c * k, -self.amp * self.w ** 2 * s * k):
            y = y.copy()
            y[:3] -= np.cross(y[3:], self.P)
            out.append(y)
        return out


def sine_response(cfg, pf, params, amp, f_hz, settle_s: float, fit_s: float) -> np.ndarray:
    """The payload's pose at P over the base's, (6, 6) complex, column j at axis j's frequency:
    PlatformRig driven on all axes at once (distinct frequencies, whole cycles in the fit),
    each column the six outputs' sine at its axis's frequency (least squares, a cubic taken out
    with it: the open loop's slow drift, see the toppling test)."""
    P = pf.point
    rig = sim_platform(cfg, pf, params, base=SinesAtP(amp, f_hz, P))
    dt = 1e-3
    for _ in range(round(settle_s / dt)):
        rig.advance(dt)
    n = round(fit_s / dt)
    t, Y = np.empty(n), np.empty((n, 6))
    for k in range(n):
        rig.advance(dt)
        pose = rig.pose()
        t[k] = rig.t
        Y[k, :3] = pose[:3] - np.cross(pose[3:], pf.com - P)
        Y[k, 3:] = pose[3:]
    out = np.zeros((6, 6), complex)
    u = (t - t.mean()) / np.ptp(t)
    for j in np.flatnonzero(amp):     # least squares on the sine and a cubic (the open loop's slow drift)
        w = 2.0 * np.pi * f_hz[j]
        basis = np.column_stack([np.sin(w * t), np.cos(w * t), np.ones_like(u), u, u ** 2, u ** 3])
        b_sin, b_cos = np.linalg.lstsq(basis, Y, rcond=None)[0][:2]
        out[:, j] = (b_sin + 1j * b_cos) / amp[j]                  # y = Im((b_sin + j b_cos) e^(j w t))
    return out


def test_the_open_loop_platform_rings_in_z_and_rz_as_predicted(octo):
    """The open-loop :data:`TALL` octo-strut (valves held, the chambers with their bleed) on
    PlatformRig, the base shaken in z at 1.75 Hz and in rz at 1.5 Hz at once (near the open loop's predicted z/z
    and rz/rz peaks, 1.76 Hz and 1.62 Hz): z/z and rz/rz within 0.5 dB and 5 degrees of the prediction
    (measured 0.06 and 0.15 dB), and neither moves the payload in x, y, rx or ry (the octo-strut is
    symmetric): 1e-4 of the diagonal in the sim, nothing in the prediction."""
    cfg, pf, params = octo
    f = np.array([1.0, 1.0, 1.75, 1.0, 1.0, 1.5])
    amp = np.array([0.0, 0.0, 2e-4, 0.0, 0.0, 5e-4])
    got = sine_response(cfg, pf, params, amp, f, settle_s=2.0, fit_s=4.0)
    for j in (2, 5):
        want = predict_platform(params, [f[j]])[0][:, j]
        assert abs(20 * np.log10(abs(got[j, j] / want[j]))) < 0.5, (j, got[j, j], want[j])
        assert abs(np.angle(got[j, j] / want[j], deg=True)) < 5.0
        assert abs(want[j]) > 2.0                                  # near the mode: +6 dB and more
        still = [0, 1, 3, 4]                                       # x, y, rx, ry: neither drives them
        assert np.all(np.abs(got[still, j]) < 1e-4 * abs(got[j, j])) and np.all(np.abs(want[still]) < 1e-9)
    print("z/z, rz/rz:", [round(20 * np.log10(abs(got[j, j] / predict_platform(params, [f[j]])[0][j, j])), 3)
                          for j in (2, 5)], "dB")


@pytest.mark.slow
@pytest.mark.parametrize("f_z,f_rz", [(1.0, 0.75), (1.5, 1.25), (2.25, 2.0), (3.0, 2.75), (5.0, 4.0)])
def test_the_open_loop_platform_follows_the_prediction_across_its_modes(shipped, f_z, f_rz):
    """As the test above, on config/platform.yaml as shipped, at frequencies from below to above
    its open loop's z/z and rz/rz peaks (the slow set: 9 s of sim each): z/z and rz/rz within
    0.5 dB and 5 degrees of the prediction (on the first layout, measured 0.09 dB at most)."""
    cfg, pf, params = shipped
    f = np.array([1.0, 1.0, f_z, 1.0, 1.0, f_rz])
    amp = np.array([0.0, 0.0, 2e-4, 0.0, 0.0, 5e-4])
    got = sine_response(cfg, pf, params, amp, f, settle_s=5.0, fit_s=4.0)
    for j in (2, 5):
        ratio = got[j, j] / predict_platform(params, [f[j]])[0][j, j]
        assert abs(20 * np.log10(abs(ratio))) < 0.5 and abs(np.angle(ratio, deg=True)) < 5.0, (f[j], ratio)


def real_poles(params, idx, s_max: float = 10.0) -> np.ndarray:
    """The predicted real poles s > 0 (1/s) of the axes ``idx`` (a block the others leave
    alone): where det Z(s) of the block changes sign."""
    s = np.linspace(1e-3, s_max, 20000)
    Z, _ = dynamic_stiffness(params, s / (2j * np.pi))
    d = np.linalg.det(Z[:, idx][:, :, idx]).real
    i = np.flatnonzero(np.sign(d[1:]) != np.sign(d[:-1]))
    return s[i] - d[i] * (s[i + 1] - s[i]) / (d[i + 1] - d[i])


def test_the_open_loop_platform_topples_in_x_and_ry_at_the_predicted_rate(octo):
    """With the valves held the bleed lets every chamber back to its work point, so the air
    holds nothing at rest, and the struts' preload and the weight topple the payload: the
    prediction has a real pole s > 0 in the x/ry rocking; PlatformRig, the payload nudged
    1 um along x, diverges along x and ry at that rate (within 3 %, the log of the motion's
    growth between 2.5 s and 4 s), x and ry in the ratio of the predicted unstable shape."""
    cfg, pf, params = octo
    s = real_poles(params, [0, 4]).max()
    assert s > 0.5
    rig = sim_platform(cfg, pf, params, base=Still(np.zeros(6)))
    rig.displace([1e-6, 0.0, 0.0, 0.0, 0.0, 0.0], point_m=pf.point)
    poses = {}
    while rig.t < 4.0 - 1e-9:
        rig.advance(1e-3)
        for t in (2.5, 4.0):
            if abs(rig.t - t) < 5e-4:
                poses[t] = rig.pose()
    rate = math.log(poses[4.0][0] / poses[2.5][0]) / 1.5
    assert rate == pytest.approx(s, rel=0.03)
    Z, _ = dynamic_stiffness(params, [s / (2j * np.pi)])
    _, _, vt = np.linalg.svd(Z[0][np.ix_([0, 4], [0, 4])].real)
    shape = vt[-1] / vt[-1][0]
    assert poses[4.0][4] / poses[4.0][0] == pytest.approx(shape[1], rel=0.03)
    assert abs(poses[4.0][0]) < 1e-3                             # still small: linear


# --------------------------------------------------------------------------- the params and the modes
def test_the_cascade_params_are_json_with_each_strut_carrying_its_share(shipped):
    """platform_cascade_params writes plain JSON (what cascade.json holds): the joints, P, the
    mass matrix and the static forces as rtctl platform has them, and each of the eight struts
    today's strut cascade of its two chambers at the platform's work points, its payload its
    share of the weight along its axis (f_i / g), its held valves' commands holding it; a
    predict_platform of the JSON read back equals the one of the dict (config/platform.yaml as
    shipped)."""
    cfg, pf, params = shipped
    back = json.loads(json.dumps(params))
    assert np.allclose(back["platform"]["mass_matrix"], pf.M, rtol=1e-12)
    assert np.allclose(back["platform"]["force_n"], pf.force_n, rtol=1e-12)
    assert len(back["struts"]) == 8
    for i, s in enumerate(back["struts"]):
        assert s["strut"]["payload_kg"] == pytest.approx(pf.force_n[i] / pf.g, rel=1e-12)
        p0 = sorted((c["side"], c["p0_pa"]) for c in s["chambers"].values())
        assert [p for _, p in p0] == pytest.approx([pf.work_points_pa[i][1], pf.work_points_pa[i][0]], rel=1e-9)
        assert s["mpc"] is None
    f = [0.3, 1.8, 7.0]
    assert np.array_equal(predict_platform(back, f), predict_platform(params, f))


def modal_params(octo, zetas, **gains) -> dict:
    """The platform of ``octo`` (a fixture's) under the outer loop of isolation_active.yaml (its
    geophone chain, high-pass, feed-forward), in ``modal`` mode with the modal damping ratios
    ``zetas``."""
    cfg, pf, _ = octo
    gains = dataclasses.replace(load_experiment(EXPERIMENTS / "isolation_active.yaml").isolation, **gains)
    exp = _Experiment(gains, "modal", [{"damping_ratio": z} for z in zetas])
    return platform_cascade_params(cfg, exp, pf)


@dataclasses.dataclass
class _Spec:
    mode: str
    modes: list


class _Experiment:
    """What platform_cascade_params reads of a LoadedExperiment (open_loop, isolation, spec.isolation)."""

    def __init__(self, gains, mode, modes) -> None:
        self.open_loop, self.isolation, self.spec = False, gains, type("S", (), {"isolation": _Spec(mode, modes)})()


def test_the_modal_loop_damps_each_suspension_mode_it_is_given(shipped):
    """Modal skyhook on config/platform.yaml with the strut's active gains (isolation_active):
    with every damping ratio 0 (and no relative or position term) it is the passive platform to
    1e-12; with zeta 0.3 on the vertical tangent mode alone the z/z peak falls at least 6 dB
    (predicted 17.9 -> 4.8 dB) while x/x's moves less than 1 dB; with zeta 0.5 on every mode the
    peak of ||T||_F / sqrt 6 falls at least 6 dB (17.1 -> 3.2 dB). (On the :data:`TALL` octo-strut,
    whose tangent lateral-rocking pair is at 0.40 Hz, the strut rig's 1 Hz geophone extended to
    0.2 Hz leads by 50 degrees there and the same loop softens that pair instead: 20.8 -> 20.5 dB.)"""
    octo = shipped
    f = np.geomspace(0.15, 30.0, 600)
    zero = modal_params(octo, [0.0] * 6, relative_damping_n_s_per_m=0.0, position_n_per_m=0.0)
    passive = predict_platform({**zero, "isolation": {**zero["isolation"], "active": False}}, f)
    assert np.max(np.abs(predict_platform(zero, f) - passive)) < 1e-12
    fro = lambda T: np.max(20 * np.log10(np.linalg.norm(T, axis=(1, 2)) / math.sqrt(6)))
    peak = lambda T, i: np.max(20 * np.log10(np.abs(T[:, i, i])))
    _, pf, _ = octo
    vertical = int(np.argmax(np.abs(pf.tangent_modes.shapes[2])))  # the tangent mode that moves z
    only = [0.0] * 6
    only[vertical] = 0.3
    T = predict_platform(modal_params(octo, only), f)
    assert peak(T, 2) < peak(passive, 2) - 6.0
    assert abs(peak(T, 0) - peak(passive, 0)) < 1.0
    assert fro(predict_platform(modal_params(octo, [0.5] * 6), f)) < fro(passive) - 6.0


def test_a_held_strut_is_the_open_loop_one_and_the_modal_loop_goes_on_with_the_rest(shipped):
    """A strut held (platform.on_strut_fault: hold) is the open-loop strut with its bleed and no
    demand: every strut held is the open-loop platform to 1e-12. With s3 held the modal loop
    (zeta 0.5) goes on with the seven (rank 6): the peak of ||T||_F / sqrt 6 stays at least 6 dB
    below the passive platform's (predicted 3.0 against 17.1 dB on config/platform.yaml). On
    the hexapod the five left have rank 5: one line says so."""
    octo = shipped
    cfg, pf, open_params = octo
    f = np.geomspace(0.15, 30.0, 600)
    exp = _Experiment(load_experiment(EXPERIMENTS / "isolation_active.yaml").isolation, "modal",
                      [{"damping_ratio": 0.5}] * 6)
    every = platform_cascade_params(cfg, exp, pf, held=pf.names)
    assert np.max(np.abs(predict_platform(every, f) - predict_platform(open_params, f))) < 1e-12
    fro = lambda T: np.max(20 * np.log10(np.linalg.norm(T, axis=(1, 2)) / math.sqrt(6)))
    zero = modal_params(octo, [0.0] * 6)
    passive = predict_platform({**zero, "isolation": {**zero["isolation"], "active": False}}, f)
    held = predict_platform(platform_cascade_params(cfg, exp, pf, held=("s3",)), f)
    assert fro(held) < fro(passive) - 6.0
    assert np.max(np.abs(held - predict_platform(platform_cascade_params(cfg, exp, pf), f))) > 0.01   # it matters
    hex_cfg, hex_pf = load_platform(CONFIG / "hexapod.yaml")
    with pytest.raises(ValueError, match="rank 5"):
        predict_platform(platform_cascade_params(hex_cfg, exp, hex_pf, held=(hex_pf.names[0],)), f)
    with pytest.raises(ValueError, match="no strut s9"):
        platform_cascade_params(cfg, exp, pf, held=("s9",))


def test_the_modal_loop_damps_each_tangent_mode_by_the_ratio_it_is_given(shipped):
    """The modal loop's shapes and frequencies are the tangent stiffness's (eig(K_t, M), the
    modes the sim and the rig have, not J^T diag(k) J's), so that in those modal coordinates its
    skyhook adds to mode k alone 2 zeta_k w_k times the strut's demand-to-force and sensor chain
    (G V / j w, strut_response and sensed_velocity: the same on every strut of the symmetric
    octo-strut): on config/platform.yaml with a different ratio on each mode (0.1 .. 0.35), each
    mode's added dynamic stiffness at its own frequency is j w_k 2 zeta_k w_k times that chain
    to 1e-6 (the chain's real part, the damping's share, within 15 % of 1 there: 0.89 .. 1.04), and the loop couples no two tangent modes (1e-9 of the diagonal);
    cascade.json's modes are rtctl platform's tangent modes. A tangent mode that is not one (a
    divergence, frequency < 0) is refused in one line."""
    cfg, pf, _ = shipped
    assert np.ptp(pf.force_n) < 1e-9 * np.max(pf.force_n)                # every strut the same
    zetas = np.array([0.1, 0.15, 0.2, 0.25, 0.3, 0.35])
    gains = load_experiment(EXPERIMENTS / "isolation_active.yaml").isolation
    params = platform_cascade_params(cfg, _Experiment(gains, "modal", [{"damping_ratio": z} for z in zetas]), pf)
    zero = platform_cascade_params(cfg, _Experiment(gains, "modal", [{"damping_ratio": 0.0}] * 6), pf)
    tm = pf.tangent_modes
    assert np.allclose(params["platform"]["modes"]["frequency_hz"], tm.frequency_hz, rtol=1e-12)
    assert np.allclose(params["platform"]["modes"]["shapes"], tm.shapes, rtol=1e-12)
    phi, fk = tm.shapes, tm.frequency_hz
    wk = 2 * np.pi * fk
    Z, _ = dynamic_stiffness(params, fk)
    Z0, _ = dynamic_stiffness(zero, fk)
    s = params["struts"][0]
    chain = (cascade.strut_response(s, fk).demand * cascade.sensed_velocity(s["isolation"], fk, 1 / s["loop_rate_hz"])
             / (1j * wk))
    assert np.all(np.abs(chain.real - 1.0) < 0.15)                        # the damping's share of it
    for k in range(6):
        added = phi.T @ (Z[k] - Z0[k]) @ phi                             # the loop in modal coordinates, at w_k
        assert abs(added[k, k] / (1j * wk[k] * 2 * wk[k]) - zetas[k] * chain[k]) < 1e-6 * zetas[k], k
        assert np.abs(added - np.diag(np.diag(added))).max() < 1e-9 * abs(added[k, k]), k
    bad = json.loads(json.dumps(params))
    bad["platform"]["modes"]["frequency_hz"][0] = -0.3
    with pytest.raises(ValueError, match="divergence"):
        dynamic_stiffness(bad, [1.0])


# --------------------------------------------------------------------------- rtctl platform --predict
def run_cli(capsys, *argv) -> tuple[int, str, str]:
    from rtctl.cli import main

    rc = main(list(argv))
    out, err = capsys.readouterr()
    return rc, out, err


def test_rtctl_platform_predict_prints_the_predicted_peaks(capsys, shipped):
    """``rtctl platform config/platform.yaml --predict --json --zeta 0.4``: exit 0, ``predicted``
    with that damping ratio, and for the passive platform (outer loop off), the
    decentralized loop (each strut's skyhook 2 zeta sqrt(k_i f_i / g), the default gains) and
    the modal loop (zeta on each tangent mode) the peak of ||T||_F / sqrt 6 and of each diagonal
    entry: each the dB of predict_platform's T at its frequency (to 1e-9 dB), none exceeded on
    a grid of its own (3000 points over 0.1-100 Hz) by 0.01 dB; the modal loop's Frobenius peak
    below the passive one's by at least 12 dB (17.1 -> 2.2). Without --zeta the text prints
    predicted_peaks' numbers of zeta 0.3 in a table, a loop per column."""
    from rtctl.control.isolation import IsolationGains
    from rtctl.platform.predict import PlatformLoop, predicted_peaks

    cfg, pf, _ = shipped
    rc, out, err = run_cli(capsys, "platform", str(CONFIG / "platform.yaml"), "--predict", "--json", "--zeta", "0.4")
    assert rc == 0, err
    pred = json.loads(out)["predicted"]
    assert pred["damping_ratio"] == 0.4 and "jacobian" in json.loads(out)
    z = 0.4
    sky = [2 * z * math.sqrt(k * f / pf.g) for k, f in zip(pf.stiffness_n_per_m, pf.force_n)]
    n = len(pf.names)
    loops = {"passive": PlatformLoop("decentralized", (IsolationGains(active=False),) * n),
             "decentralized": PlatformLoop("decentralized", tuple(IsolationGains(active=True, skyhook_n_s_per_m=c)
                                                                  for c in sky)),
             "modal": PlatformLoop("modal", (IsolationGains(active=True),) * n, [{"damping_ratio": z}] * 6)}
    assert set(pred["loops"]) == set(loops)
    assert pred["loops"]["decentralized"]["skyhook_n_s_per_m"] == pytest.approx(sky, rel=1e-12)
    grid = np.geomspace(0.1, 100.0, 3000)
    for name, loop in loops.items():
        params = platform_cascade_params(cfg, None, pf, loop=loop)
        got = pred["loops"][name]
        T = predict_platform(params, grid)
        peaks = [("frobenius", got["frobenius"], lambda T: np.linalg.norm(T, axis=(1, 2)) / math.sqrt(6))]
        peaks += [(f"{a}/{a}", got["entries"][f"{a}/{a}"], lambda T, k=k: np.abs(T[:, k, k]))
                  for k, a in enumerate("x y z rx ry rz".split())]
        for key, p, of in peaks:
            at = of(predict_platform(params, [p["frequency_hz"]]))[0]
            assert abs(20 * np.log10(at) - p["magnitude_db"]) < 1e-9, (name, key)
            assert np.max(20 * np.log10(of(T))) < p["magnitude_db"] + 0.01, (name, key)
    fro = {name: pred["loops"][name]["frobenius"]["magnitude_db"] for name in loops}
    assert fro["modal"] < fro["passive"] - 12.0
    from rtctl.platform.launch import launch_level

    launch = json.loads(out)["launch"]                 # the launch sine's strokes, at --zeta's modal loop
    want = json.loads(json.dumps(launch_level(cfg, pf, damping_ratio=0.4)))
    assert launch["damping_ratio"] == 0.4 and launch == want
    rc, text, err = run_cli(capsys, "platform", str(CONFIG / "platform.yaml"), "--predict")   # zeta 0.3
    assert rc == 0, err
    assert "modal 0.3" in text and "decentralized 0.3" in text
    pred = predicted_peaks(cfg, pf, 0.3)
    lines = text.splitlines()
    top = next(i for i, line in enumerate(lines) if line.startswith("predicted transmissibility"))
    rows = {line.split()[0]: line for line in lines[top + 3:top + 10]}
    assert "0.5 g fits" in text and "launch sine 5-100 Hz at 0.5 g" in text   # the launch sine's check below
    for name, col in zip(("passive", "decentralized", "modal"), range(3)):
        cells = rows["||T||_F/sqrt6"].split("dB")[col].split()[-1], rows["rz/rz"].split("dB")[col].split()[-1]
        assert float(cells[0]) == pytest.approx(pred["loops"][name]["frobenius"]["magnitude_db"], abs=0.006)
        assert float(cells[1]) == pytest.approx(pred["loops"][name]["entries"]["rz/rz"]["magnitude_db"], abs=0.006)


@pytest.mark.parametrize("argv", [["--predict", "--zeta", "-0.1"], ["--predict", "--zeta", "nan"],
                                  ["--predict", "--zeta", "abc"], ["--predict", "--zeta", "2.5"], ["--zeta", "0.3"]])
def test_a_bad_zeta_is_one_line_and_exit_2(capsys, argv):
    """``rtctl platform CONFIG --predict --zeta Z`` with Z not a damping ratio from 0 to 2
    (negative, NaN, not a number, too large), or --zeta without --predict: one line on stderr
    naming --zeta, exit 2, nothing on stdout."""
    rc, out, err = run_cli(capsys, "platform", str(CONFIG / "platform.yaml"), *argv)
    assert rc == 2 and out == ""
    assert len(err.strip().splitlines()) == 1 and "--zeta" in err and "Traceback" not in err


def test_predict_on_a_platform_that_falls_is_one_line_and_exit_2(capsys, tmp_path):
    """``rtctl platform CONFIG --predict`` on a platform whose tangent stiffness is not positive
    definite (the :data:`TALL` octo-strut with its centre of mass raised to 2.5 m: its lateral
    tangent modes are divergences) has no transmissibility to predict: one line naming the
    config, 'not positive definite', exit 2, nothing on stdout (rtctl platform alone still
    shows it)."""
    doc = yaml.safe_load((CONFIG / "platform.yaml").read_text())
    doc["platform"].update(TALL)
    doc["platform"].pop("point_m", None)
    doc["platform"]["payload"]["com_m"] = [0.0, 0.0, 2.5]
    path = tmp_path / "top_heavy.yaml"
    path.write_text(yaml.safe_dump(doc))
    rc, out, err = run_cli(capsys, "platform", str(path), "--predict")
    assert rc == 2 and out == ""
    assert len(err.strip().splitlines()) == 1 and str(path) in err and "not positive definite" in err
    assert run_cli(capsys, "platform", str(path))[0] == 0

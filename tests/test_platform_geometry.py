"""``rtctl platform``: the platform's joints, Jacobian, stiffness, mass, modes and static load,
and each strut failed (issue 26, part 1), held to a computation written out here from what it
prints (the joints, the payload's mass and inertia, the work points) with numpy and scipy
alone; the tangent stiffness (the preload's and the weight's geometric stiffness added) and
each strut vented against central differences of hal.platform's exact wrench; J against the
sim's exact strut lengths; the geometry picture's coordinates against the printed joints; and
every bad platform config refused in one line naming the file and the key path."""

import contextlib
import io
import json
from pathlib import Path

import numpy as np
import pytest
import scipy.linalg
import yaml
from PIL import Image

from hal.physics import pneumatic_force
from hal.platform import Payload, PlatformParameters, PlatformRig, PlatformStrut, rotation_matrix
from rtctl.cli import main
from rtctl.plant import bleed_of, gas_of, valve_of
from rtctl.platform.geometry import gravity_stiffness, preload_stiffness, turned_wrench
from rtctl.platform.model import load_platform
from rtctl.platform.picture import drawn_coordinates

ROOT = Path(__file__).resolve().parents[1]
PLATFORM = ROOT / "config" / "platform.yaml"
HEXAPOD = ROOT / "config" / "hexapod.yaml"
KGF = 9.80665                       # N per kgf
TODAY_KGF = 110.0                   # what today's strut carries at its work point (config/sim.yaml)


def platform_json(capsys, path) -> dict:
    assert main(["platform", str(path), "--json"]) == 0
    return json.loads(capsys.readouterr().out)


def chambers_of(path) -> tuple[dict, dict]:
    """The rig file's chambers (areas m^2, volumes m^3, sides) and gas, read plainly from the YAML."""
    data = yaml.safe_load(Path(path).read_text())
    ch = {n: {"A": c["area_cm2"] * 1e-4, "V": c["volume_l"] * 1e-3, "side": c["side"]}
          for n, c in data["chambers"].items()}
    return ch, data["gas"]


def skew(v):
    return np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]])


def independent(out: dict, n_poly: float = 1.2):
    """J, K, C, M about the printed point from the printed joints, stiffnesses, damping, mass, inertia."""
    a = np.array([s["base_m"] for s in out["struts"]])
    b = np.array([s["payload_m"] for s in out["struts"]])
    P = np.array(out["point_m"])
    s = (b - a) / np.linalg.norm(b - a, axis=1)[:, None]
    J = np.array([np.concatenate([s[i], np.cross(b[i] - P, s[i])]) for i in range(len(a))])
    k = np.array([s_["stiffness_n_per_m"] for s_ in out["struts"]])
    c = np.array([s_["damping_n_s_per_m"] for s_ in out["struts"]])
    K = J.T @ np.diag(k) @ J
    C = J.T @ np.diag(c) @ J
    m = out["payload"]["mass_kg"]
    r = skew(np.array(out["payload"]["com_m"]) - P)
    Ic = np.array(out["payload"]["inertia_kg_m2"])
    M = np.block([[m * np.eye(3), -m * r], [m * r, Ic - m * r @ r]])
    return J, K, C, M, k, c


def close(x, y, rel=1e-9):
    x, y = np.asarray(x, float), np.asarray(y, float)
    np.testing.assert_allclose(x, y, rtol=rel, atol=rel * max(np.max(np.abs(y)), 1e-300))


def test_platform_json_equals_an_independent_computation(capsys):
    """J, K, M, the modes and the static load of config/platform.yaml equal the textbook formulas
    applied here to the printed joints, mass and inertia (1e-9 relative); each k_i is Eq. 4 at
    the printed work points, which carry the printed force by Eq. 3, and the forces hold the
    payload's weight (J^T tau = W). Guards the kinematics, the mass matrix, the modes and the
    work points against any slip (a sign, a cross product's order, the point)."""
    out = platform_json(capsys, PLATFORM)
    assert set(out) == {"struts", "payload", "point_m", "jacobian", "singular_values", "condition", "stiffness",
                        "mass", "modes", "tangent_stiffness", "tangent_modes", "one_strut_failed", "kinematics_error"}
    assert set(out["struts"][0]) == {"name", "base_m", "payload_m", "stiffness_n_per_m", "damping_n_s_per_m",
                                     "force_n", "work_points_pa"}
    J, K, C, M, k, c = independent(out)
    assert len(out["struts"]) == 8 and np.array(out["jacobian"]).shape == (8, 6)
    close(out["jacobian"], J)
    close(out["stiffness"], K)
    close(out["mass"], M)
    sv = np.linalg.svd(J, compute_uv=False)
    close(out["singular_values"], sv)
    close(out["condition"], sv[0] / sv[-1])
    # the modes: frequencies from eig(K, M); each printed shape an eigenvector, mass-normalised;
    # its damping ratio the diagonal of Phi^T C Phi over 2 w
    w2 = scipy.linalg.eigh(K, M, eigvals_only=True)
    f = np.sqrt(w2) / (2 * np.pi)
    close([m_["frequency_hz"] for m_ in out["modes"]], f)
    assert 0.3 < f[0] and f[-1] < 5.0                       # a pneumatic suspension's band
    for m_ in out["modes"]:
        phi, w = np.array(m_["shape"]), 2 * np.pi * m_["frequency_hz"]
        close(K @ phi, w ** 2 * (M @ phi), rel=1e-8)
        close(phi @ M @ phi, 1.0)
        close(m_["damping_ratio"], phi @ C @ phi / (2 * w))
    phis = np.array([m_["shape"] for m_ in out["modes"]]).T
    close(phis.T @ M @ phis, np.eye(6), rel=1e-8)
    # the static load: J^T tau = the wrench that holds the weight, least-norm (in the row space of J^T)
    tau = np.array([s["force_n"] for s in out["struts"]])
    m, com, P = out["payload"]["mass_kg"], np.array(out["payload"]["com_m"]), np.array(out["point_m"])
    W = np.concatenate([[0, 0, m * KGF], np.cross(com - P, [0, 0, m * KGF])])
    close(J.T @ tau, W)
    close(tau, np.linalg.pinv(J.T) @ W)
    assert np.all(np.abs(tau / KGF - TODAY_KGF) < 0.01 * TODAY_KGF)   # each carries about today's payload
    # the work points: Eq. 3 carries tau, Eq. 4 gives k; inside the pressure limits
    ch, gas = chambers_of(PLATFORM)
    p_a = 101325.0
    assert gas["atmosphere"] == "101325 Pa abs" and gas["n"] == 1.2
    for s, k_i, t in zip(out["struts"], k, tau):
        (lower, p_l), (upper, p_u) = s["work_points_pa"].items()
        assert ch[lower]["side"] == "lower" and ch[upper]["side"] == "upper"
        close((p_l - p_a) * ch[lower]["A"] - (p_u - p_a) * ch[upper]["A"], t)
        close(k_i, 1.2 * (p_l * ch[lower]["A"] ** 2 / ch[lower]["V"] + p_u * ch[upper]["A"] ** 2 / ch[upper]["V"]))
        for p in (p_l, p_u):
            assert abs(p - (p_a + 4.4 * 98066.5)) < 0.005 * 4.4 * 98066.5     # today's work point, within 0.5 %


def test_cubic_hexapod_translational_stiffness_is_2k_on_every_axis_at_the_cube_centre(capsys):
    """config/hexapod.yaml (six equal struts on a cube's edges, P and the centre of mass at the
    cube's centre): K's translational block is 2k I, its coupling to the rotations zero, so the
    three translational modes sit together at sqrt(2k/m) / 2 pi (the closed form)."""
    out = platform_json(capsys, HEXAPOD)
    K = np.array(out["stiffness"])
    k = np.array([s["stiffness_n_per_m"] for s in out["struts"]])
    assert len(k) == 6 and np.ptp(k) < 1e-9 * k[0]
    close(K[:3, :3], 2 * k[0] * np.eye(3))
    assert np.max(np.abs(K[:3, 3:])) < 1e-9 * k[0]
    s = np.array(out["jacobian"])[:, :3]
    close(s.T @ s, 2 * np.eye(3))                            # sum s_i s_i^T = 2 I
    assert out["point_m"] == out["payload"]["com_m"] == [0.0, 0.0, 0.45]
    f = sorted(m["frequency_hz"] for m in out["modes"])
    close(f[:3], [np.sqrt(2 * k[0] / out["payload"]["mass_kg"]) / (2 * np.pi)] * 3)


def test_each_single_strut_failed_leaves_rank_6_on_the_platform_and_5_on_the_hexapod(capsys):
    """Liu, Zheng & Huang's reason for eight struts: with any one strut out the octo-strut keeps
    rank 6 (finite condition, every mode above 0 Hz), the hexapod falls to rank 5 with a mode at
    0 Hz, which the table names as the payload's free direction."""
    out = platform_json(capsys, PLATFORM)
    J, K, C, M, k, _ = independent(out)
    names = [s["name"] for s in out["struts"]]
    assert [f["strut"] for f in out["one_strut_failed"]] == names
    for i, f in enumerate(out["one_strut_failed"]):
        Ji = np.delete(J, i, axis=0)
        assert f["rank"] == np.linalg.matrix_rank(Ji) == 6
        sv = np.linalg.svd(Ji, compute_uv=False)
        close(f["condition"], sv[0] / sv[-1])
        Ki = Ji.T @ np.diag(np.delete(k, i)) @ Ji
        close(f["modes_hz"], np.sqrt(scipy.linalg.eigh(Ki, M, eigvals_only=True)) / (2 * np.pi))
        assert min(f["modes_hz"]) > 0.3
    hexa = platform_json(capsys, HEXAPOD)
    Jh = independent(hexa)[0]
    for i, f in enumerate(hexa["one_strut_failed"]):
        assert f["rank"] == np.linalg.matrix_rank(np.delete(Jh, i, axis=0)) == 5
        assert f["condition"] is None and f["modes_hz"][0] == 0.0 and min(f["modes_hz"][1:]) > 1.0
    assert main(["platform", str(HEXAPOD)]) == 0
    text = capsys.readouterr().out
    assert text.count("a mode at 0 Hz: the payload is free along") == 6


def test_modes_do_not_depend_on_the_point(capsys, tmp_path):
    """The same platform about another point P: J, K and M change (they are about P), the modes'
    frequencies and damping ratios do not (platform.md), and the static forces neither."""
    data = yaml.safe_load(PLATFORM.read_text())
    data["platform"]["point_m"] = [0.3, -0.2, 0.1]
    moved = tmp_path / "moved.yaml"
    moved.write_text(yaml.safe_dump(data))
    at_com, at_p = platform_json(capsys, PLATFORM), platform_json(capsys, moved)
    assert at_p["point_m"] == [0.3, -0.2, 0.1] and at_com["point_m"] == [0.0, 0.0, 0.7]
    assert not np.allclose(at_com["jacobian"], at_p["jacobian"])
    assert not np.allclose(at_com["mass"], at_p["mass"])
    J, K, _, M, _, _ = independent(at_p)
    close(at_p["jacobian"], J)
    close(at_p["stiffness"], K)
    close(at_p["mass"], M)
    m, com, P = at_p["payload"]["mass_kg"], np.array(at_p["payload"]["com_m"]), np.array(at_p["point_m"])
    W = np.concatenate([[0, 0, m * KGF], np.cross(com - P, [0, 0, m * KGF])])
    close(J.T @ np.array([s["force_n"] for s in at_p["struts"]]), W)
    for key in ("frequency_hz", "damping_ratio"):
        close([m[key] for m in at_p["modes"]], [m[key] for m in at_com["modes"]])
    close([s["force_n"] for s in at_p["struts"]], [s["force_n"] for s in at_com["struts"]])


@pytest.fixture(scope="module")
def joints_text() -> str:
    """config/platform.yaml with the layout replaced by each strut's own joints (as printed)."""
    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        assert main(["platform", str(PLATFORM), "--json"]) == 0
    data = yaml.safe_load(PLATFORM.read_text())
    del data["platform"]["layout"]
    for s in json.loads(out.getvalue())["struts"]:
        data["platform"]["struts"][s["name"]].update(base_m=s["base_m"], payload_m=s["payload_m"])
    return yaml.safe_dump(data, sort_keys=False)


def _missing_chamber(d):
    d["platform"]["struts"]["s3"]["lower"] = "s3_lowr"


def _chamber_twice(d):
    d["platform"]["struts"]["s2"]["lower"] = "s1_lower"


def _zero_length(d):
    d["platform"]["struts"]["s4"]["payload_m"] = d["platform"]["struts"]["s4"]["base_m"]


def _rank_below_6(d):
    for st in d["platform"]["struts"].values():           # every strut vertical: no lateral or torsion stiffness
        st["base_m"] = [st["payload_m"][0], st["payload_m"][1], 0.0]


def _too_heavy(d):
    d["platform"]["payload"]["mass_kg"] = 3000.0


def _inertia_not_positive(d):
    d["platform"]["payload"]["inertia_kg_m2"] = [[83.1, 0.0, 0.0], [0.0, -5.0, 0.0], [0.0, 0.0, 151.9]]


def _stroke_past_half_a_chamber(d):
    d["platform"]["struts"]["s5"]["stroke_limit_mm"] = 120.0


BAD = {
    "a strut naming a chamber that is not there": (_missing_chamber, "platform.struts.s3.lower",
                                                    "no chamber 's3_lowr' in chambers"),
    "a chamber in two struts": (_chamber_twice, "platform.struts.s2.lower",
                                "chamber 's1_lower' is already held by platform.struts.s1.lower"),
    "a zero-length strut": (_zero_length, "platform.struts.s4.payload_m", "strut s4's joints coincide"),
    "a geometry of rank < 6": (_rank_below_6, "platform.struts", "the struts' geometry has rank 3"),
    "a payload the struts cannot carry": (_too_heavy, "platform.payload.mass_kg", "the struts cannot carry 3000 kg"),
    "an inertia that is not positive definite": (_inertia_not_positive, "platform.payload.inertia_kg_m2",
                                                 "must be positive definite"),
    "end stops past half a chamber": (_stroke_past_half_a_chamber, "platform.struts.s5.stroke_limit_mm",
                                      "must stay below half the shortest chamber length"),
}


@pytest.mark.parametrize("command", ["platform", "check"])
@pytest.mark.parametrize("case", list(BAD))
def test_a_bad_platform_config_is_one_line_naming_file_and_key_path(capsys, tmp_path, joints_text, case, command):
    """Each bad platform config: exit 2, one line on stderr with the file, the key path and what
    is wrong, no traceback, nothing on stdout, from ``rtctl platform`` and ``rtctl check``."""
    data = yaml.safe_load(joints_text)
    spoil, key, words = BAD[case]
    spoil(data)
    path = tmp_path / "bad.yaml"
    path.write_text(yaml.safe_dump(data, sort_keys=False))
    assert main([command, str(path)]) == 2
    captured = capsys.readouterr()
    lines = captured.err.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in captured.err, captured.err
    assert lines[0].startswith(f"rtctl: {path}:") and f": {key}: " in lines[0] and words in lines[0], lines[0]
    assert "OK" not in captured.out


def test_the_explicit_joints_give_the_layouts_platform(capsys, tmp_path, joints_text):
    """The joints written per strut (the base for every bad config above) give the same platform
    as the layout: the bad configs differ from a good one only by what they spoil."""
    path = tmp_path / "joints.yaml"
    path.write_text(joints_text)
    close(platform_json(capsys, path)["stiffness"], platform_json(capsys, PLATFORM)["stiffness"])


def test_a_typo_in_the_layout_names_the_layouts_keys(capsys, tmp_path):
    """A key the layout does not have: one line naming the key path and the keys the layout's
    kind allows (the kind-tagged union resolved to its member, as model.source always was)."""
    data = yaml.safe_load(PLATFORM.read_text())
    data["platform"]["layout"]["edge_m"] = 1.0
    path = tmp_path / "typo.yaml"
    path.write_text(yaml.safe_dump(data, sort_keys=False))
    assert main(["platform", str(path)]) == 2
    err = capsys.readouterr().err.strip()
    assert "platform.layout.edge_m: unknown key; allowed here: kind, base_radius_m, payload_radius_m" in err, err


@pytest.mark.parametrize("what, words", [("missing", "no such file"), ("sim", "has no platform block")])
def test_rtctl_platform_on_a_missing_file_or_a_strut_rig_is_one_line(capsys, tmp_path, what, words):
    """``rtctl platform`` on a file that is not there, or on today's one-strut rig config: exit 2,
    one line naming the file."""
    path = tmp_path / "nothing.yaml" if what == "missing" else ROOT / "config" / "sim.yaml"
    assert main(["platform", str(path)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith(f"rtctl: {path}") and words in err[0], err


# --------------------------------------------------------------------------- the tangent stiffness
class Still:
    """A base held at a pose about P (m, rad), given to hal.platform as its pose about the
    base frame's origin: ``p_b = t + P - R(theta) P``."""

    def __init__(self, pose, point) -> None:
        R = rotation_matrix(pose[3:])
        self.pose = np.concatenate([pose[:3] + point - R @ point, pose[3:]])
        self.zero = np.zeros(6)

    def state(self, t):
        return self.pose, self.zero, self.zero


def sim_of(cfg, pf, work_points_pa=None, base=None) -> PlatformRig:
    """hal.platform's rig of the config's platform, its chambers at the work points (or the given
    ones), the base still (at ``base``, a :class:`Still`): the sim's exact kinematics and Eq. 3
    force per strut."""
    valve, bleed = valve_of(cfg), bleed_of(cfg)
    struts = tuple(PlatformStrut(n, lo, up, valve, valve, bleed, float(pf.damping_n_s_per_m[i]),
                                 float(pf.stroke_limit_m[i]))
                   for i, (n, (lo, up)) in enumerate(zip(pf.names, pf.geometry)))
    wp = pf.work_points_pa if work_points_pa is None else work_points_pa
    params = PlatformParameters(pf.base, pf.top, struts, Payload(pf.mass_kg, pf.inertia_kg_m2, pf.com), gas_of(cfg),
                                np.array(wp, float).T, np.full((2, len(struts)), 5.0), g=pf.g)
    return PlatformRig(params, step_s=5e-4, valve_time_constant_s=0.0, base=base)


def exact_wrench(cfg, pf, X, parts: str, held=None, work_points_pa=None, vented=None, base=None) -> np.ndarray:
    """The wrench on the payload pushed to pose X about P (hal.platform displace: the chambers
    sealed on the way, p V^n held), its moment about the moved P, from the sim's joints and axes:
    ``parts`` "s" the struts' forces (Eq. 3 at the chambers' pressures; ``held``: at these
    instead, the forces unchanged), "g" the weight, "sg" both; ``vented``: that strut's chambers
    at atmosphere (no force); ``base``: the base at that pose about P (the payload carried by it
    first, then pushed to X)."""
    rig = sim_of(cfg, pf, work_points_pa, None if base is None else Still(np.asarray(base, float), pf.point))
    rig.displace(X, point_m=pf.point)
    if held is not None:
        rig.p[...] = np.array(held, float).T
    if vented is not None:
        rig.p[:, vented] = cfg.gas.atmosphere
    area_l = np.array([g[0].area_m2 for g in pf.geometry])
    area_u = np.array([g[1].area_m2 for g in pf.geometry])
    f = pneumatic_force(rig.p[1], rig.p[0], area_u, area_l, cfg.gas.atmosphere)
    moved = pf.point + np.asarray(X)[:3]
    joints = np.array(rig.c) + (rig.R @ (pf.top - pf.com).T).T
    W = np.zeros(6)
    if "s" in parts:
        W[:3] += (f[:, None] * rig.axis).sum(axis=0)
        W[3:] += np.cross(joints - moved, f[:, None] * rig.axis).sum(axis=0)
    if "g" in parts:
        w = np.array([0.0, 0.0, -pf.mass_kg * pf.g])
        W[:3] += w
        W[3:] += np.cross(np.array(rig.c) - moved, w)
    return W


def differenced(wrench, h: float = 1e-6) -> np.ndarray:
    """-dW/dX by central differences, column by column."""
    K = np.zeros((6, 6))
    for j in range(6):
        e = np.zeros(6)
        e[j] = h
        K[:, j] = -(wrench(e) - wrench(-e)) / (2.0 * h)
    return K


@pytest.fixture(scope="module")
def off_centre(tmp_path_factory) -> Path:
    """config/platform.yaml about a point P off the centre of mass: the weight's term is not 0."""
    data = yaml.safe_load(PLATFORM.read_text())
    data["platform"]["point_m"] = [0.3, -0.2, 0.1]
    path = tmp_path_factory.mktemp("off") / "off_centre.yaml"
    path.write_text(yaml.safe_dump(data, sort_keys=False))
    return path


@pytest.mark.parametrize("which", ["platform", "hexapod", "platform off its centre of mass"])
def test_the_tangent_stiffness_is_the_sims_exact_wrench_differenced(capsys, off_centre, which):
    """preload_stiffness, gravity_stiffness and the JSON's tangent_stiffness against central
    differences (1 um, 1 urad) of hal.platform.PlatformRig's exact wrench on the payload: the
    struts' forces held at their work points (their axes and arms turning), the weight alone,
    and both with the chambers sealed as the payload moves (Eq. 1): each to 1e-7 of its largest
    entry; and the base moved instead, the split the prediction needs: K + K_f on the pose
    relative to the base, turned_wrench(J^T tau) on the base's rotation, K_g on the payload's.
    The printed K = J^T k J is the tangent minus the two geometric terms, which soften the
    lateral axes and the rocking; the tangent modes are eig(K_t, M)."""
    path = {"platform": PLATFORM, "hexapod": HEXAPOD}.get(which, off_centre)
    cfg, pf = load_platform(path)
    out = platform_json(capsys, path)
    wp = pf.work_points_pa
    K_f = preload_stiffness(pf.base, pf.top, pf.point, pf.force_n)
    K_g = gravity_stiffness(pf.mass_kg, pf.com, pf.point, pf.g)
    close(differenced(lambda X: exact_wrench(cfg, pf, X, "s", held=wp)), K_f, rel=1e-7)
    if which.endswith("centre of mass"):
        assert np.abs(K_g).max() > 1e3
        close(differenced(lambda X: exact_wrench(cfg, pf, X, "g")), K_g, rel=1e-7)
    else:
        assert np.abs(K_g).max() == 0.0                                  # about the centre of mass
    K_t = np.array(out["tangent_stiffness"])
    close(differenced(lambda X: exact_wrench(cfg, pf, X, "sg")), K_t, rel=1e-7)
    close(K_t, np.array(out["stiffness"]) + K_f + K_g)
    close(K_t, K_t.T, rel=1e-9)                                           # at equilibrium: symmetric
    assert K_t[0, 0] < 0.9 * out["stiffness"][0][0]                       # the preload softens the lateral axes
    # the base moved (the payload held at rest): the relative pose's K + K_f, and the struts'
    # static wrench turning with the base; K_g not (the payload has not turned)
    W_s = np.array(out["jacobian"]).T @ np.array([s["force_n"] for s in out["struts"]])
    close(-differenced(lambda Xb: exact_wrench(cfg, pf, np.zeros(6), "sg", base=Xb)),
          np.array(out["stiffness"]) + K_f + turned_wrench(W_s), rel=1e-7)
    M = np.array(out["mass"])
    f = np.sqrt(scipy.linalg.eigh(0.5 * (K_t + K_t.T), M, eigvals_only=True)) / (2 * np.pi)
    close([m["frequency_hz"] for m in out["tangent_modes"]], f)
    for m in out["tangent_modes"]:
        phi = np.array(m["shape"])
        close(K_t @ phi, (2 * np.pi * m["frequency_hz"]) ** 2 * (M @ phi), rel=1e-8)


def test_any_one_strut_vented_leaves_the_platform_standing_and_the_hexapod_a_mechanism(capsys):
    """config/platform.yaml with any one strut vented (no force, no stiffness), the other seven
    carrying the weight by their minimum-norm forces: those forces hold the weight, their chambers
    carry them, and the tangent stiffness is the sim's exact wrench differenced (the vented
    strut's chambers at atmosphere, the others sealed at the case's work points) and positive
    definite: stable, every tangent mode above 0.4 Hz. The hexapod with one strut out is a
    mechanism: not stable, no tangent modes. ``rtctl check`` says which in its platform line."""
    cfg, pf = load_platform(PLATFORM)
    out = platform_json(capsys, PLATFORM)
    J, *_ = independent(out)
    W = np.concatenate([[0, 0, pf.mass_kg * KGF], np.zeros(3)])
    for i, (f, row) in enumerate(zip(pf.failed, out["one_strut_failed"])):
        tau = np.array(row["force_n"])
        assert tau[i] == 0.0 and row["carried"] is True and row["stable"] is True
        keep = np.arange(len(tau)) != i
        close(J[keep].T @ tau[keep], W)
        close(tau[keep], np.linalg.pinv(J[keep].T) @ W)
        K = differenced(lambda X: exact_wrench(cfg, pf, X, "sg", work_points_pa=f.work_points_pa, vented=i))
        close(K, f.tangent, rel=1e-7)
        assert np.linalg.eigvalsh(0.5 * (K + K.T)).min() > 0.0
        close(row["tangent_modes_hz"], np.sqrt(scipy.linalg.eigh(0.5 * (K + K.T), pf.M, eigvals_only=True))
              / (2 * np.pi), rel=1e-6)
        assert min(row["tangent_modes_hz"]) > 0.4
    for row in platform_json(capsys, HEXAPOD)["one_strut_failed"]:
        assert row["rank"] == 5 and row["stable"] is False and row["tangent_modes_hz"] is None
    assert main(["platform", str(PLATFORM)]) == 0
    assert capsys.readouterr().out.count("  stable") == 8
    for path, words in ((PLATFORM, "one strut vented, the payload stands (tangent stiffness positive definite)"),
                        (HEXAPOD, "one strut vented, the payload falls with any one (rank 5: a mechanism)")):
        assert main(["check", str(path)]) == 0
        assert words in capsys.readouterr().out


def test_the_first_layout_falls_with_a_strut_vented_and_says_so(capsys, tmp_path):
    """The layout config/platform.yaml had before (0.6 m rings 0.35 m apart, 20-degree pairs,
    706 kg, the struts' f/l = 0.137 k): with all eight struts its tangent modes are the review's
    (0.395 Hz twice, 1.644, 1.758, 2.07 twice, from the sim's wrench), and with any strut vented
    its tangent stiffness has a negative eigenvalue: ``stable`` false, a negative tangent
    "frequency" (a divergence), UNSTABLE in the table, "falls" in ``rtctl check``."""
    data = yaml.safe_load(PLATFORM.read_text())
    data["platform"]["layout"].update(base_radius_m=0.6, payload_radius_m=0.6, payload_height_m=0.35,
                                      base_pair_deg=20.0, payload_pair_deg=20.0)
    data["platform"]["payload"] = {"mass_kg": 706.0, "com_m": [0.0, 0.0, 0.85],
                                   "inertia_kg_m2": [[122.4, 0.0, 0.0], [0.0, 122.4, 0.0], [0.0, 0.0, 127.1]]}
    path = tmp_path / "first.yaml"
    path.write_text(yaml.safe_dump(data, sort_keys=False))
    out = platform_json(capsys, path)
    f = [m["frequency_hz"] for m in out["tangent_modes"]]
    assert np.allclose(f, [0.395, 0.395, 1.644, 1.758, 2.07, 2.07], atol=6e-4), f
    for row in out["one_strut_failed"]:
        assert row["rank"] == 6 and row["stable"] is False and row["tangent_modes_hz"][0] < 0.0
    assert main(["platform", str(path)]) == 0
    assert capsys.readouterr().out.count("UNSTABLE: K_t not positive definite") == 8
    assert main(["check", str(path)]) == 0
    assert "the payload falls with any one (tangent stiffness not positive definite)" in capsys.readouterr().out


# --------------------------------------------------------------------------- J against the exact lengths
def test_the_kinematics_error_is_the_sims_exact_strokes_against_j_dx(capsys):
    """``kinematics_error``: for each axis alone at largest strokes of 5, 10 and 20 mm, the pose
    printed has max |J X| = that stroke, and the error is the largest difference between
    hal.platform's exact strokes (PlatformRig.displace) and J X; second order, so four times
    the error for twice the stroke (within 5 %). The platform's worst is rocking: 4.4 % of a
    20 mm stroke (0.89 mm), measured; held within a tenth."""
    cfg, pf = load_platform(PLATFORM)
    out = platform_json(capsys, PLATFORM)
    J = np.array(out["jacobian"])
    rows = out["kinematics_error"]
    assert [(r["axis"], r["stroke_m"]) for r in rows] == [(a, s) for a in ("x", "y", "z", "rx", "ry", "rz")
                                                         for s in (0.005, 0.01, 0.02)]
    for r in rows:
        X = np.array(r["pose"])
        assert np.count_nonzero(X) == 1
        close(np.abs(J @ X).max(), r["stroke_m"])
        rig = sim_of(cfg, pf)
        rig.displace(X, point_m=pf.point)
        close(np.abs(rig.stroke_m - J @ X).max(), r["error_m"], rel=1e-6)
        close(r["relative"], r["error_m"] / r["stroke_m"])
    for a in range(6):
        e5, e10, e20 = (rows[3 * a + k]["error_m"] for k in range(3))
        assert 3.8 < e10 / e5 < 4.2 and 3.8 < e20 / e10 < 4.2
    worst = max(rows, key=lambda r: r["relative"])
    assert worst["axis"] in ("rx", "ry") and worst["stroke_m"] == 0.02
    assert worst["relative"] == pytest.approx(0.0443, rel=0.1)


# --------------------------------------------------------------------------- the picture
@pytest.mark.parametrize("path", [PLATFORM, HEXAPOD], ids=["platform", "hexapod"])
def test_the_geometry_picture_draws_the_configs_joints(capsys, tmp_path, path):
    """``rtctl platform CONFIG --out FILE.png`` writes a PNG of two views, not blank; what it
    draws (drawn_coordinates) is the printed joints: from above their x, y, from the side their
    x, z, each strut from its base joint to its payload joint, named, the centre of mass and P."""
    png = tmp_path / "geometry.png"
    assert main(["platform", str(path), "--json", "--out", str(png)]) == 0
    out = json.loads(capsys.readouterr().out)
    with Image.open(png) as im:
        assert im.format == "PNG" and im.size[0] >= 1000 and im.size[1] >= 500
        grey = np.asarray(im.convert("L"), float)
    assert grey.std() > 5.0 and np.mean(grey < 128) > 0.005               # lines drawn on a white page
    _, pf = load_platform(path)
    drawn = drawn_coordinates(pf)
    a = np.array([s["base_m"] for s in out["struts"]])
    b = np.array([s["payload_m"] for s in out["struts"]])
    assert drawn["names"] == [s["name"] for s in out["struts"]]
    for view, cols in (("top", [0, 1]), ("side", [0, 2])):
        d = drawn[view]
        close(d["base"], a[:, cols])
        close(d["payload"], b[:, cols])
        close(d["struts"][:, 0], a[:, cols])
        close(d["struts"][:, 1], b[:, cols])
        close(d["com"], np.array(out["payload"]["com_m"])[cols])
        close(d["point"], np.array(out["point_m"])[cols])


def test_a_picture_into_a_missing_folder_is_one_line(capsys, tmp_path):
    """``--out`` into a folder that is not there: exit 2, one line naming the file and the
    folder, before any table is printed (no traceback from matplotlib)."""
    png = tmp_path / "nowhere" / "geometry.png"
    assert main(["platform", str(PLATFORM), "--out", str(png)]) == 2
    captured = capsys.readouterr()
    lines = captured.err.strip().splitlines()
    assert lines == [f"rtctl: {png}: --out: {png.parent} is not a folder"], captured.err
    assert captured.out == "" and not png.parent.exists()

"""``rtctl check`` of a platform experiment: its line says what the outer loop will run."""

from __future__ import annotations

from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
MODAL = REPO / "config" / "experiments" / "platform_modal.yaml"


def test_the_modal_loop_on_six_struts_has_no_residual_test(cli):
    """Guards the check's line against promising what the run will not do: the modal loop's
    residual test (I - J J^+) v needs a redundant geophone, so on config/hexapod.yaml's six
    struts (PlatformIsolation builds no ResidualTest) rtctl check says 'no residual test (6
    struts: no redundant reading)' and names no threshold, while on config/platform.yaml's
    eight it gives the test's threshold and time. Broken on purpose with the six-strut case
    left out (the line as PlatformGains.summary has it): 'residual test 0.0005 m/s for 0.1 s'
    on the hexapod, the test fails."""
    six = cli("check", MODAL, "--config", REPO / "config" / "hexapod.yaml", cwd=REPO)
    assert six.returncode == 0, six.stderr
    line = six.stdout.splitlines()[0]
    assert "modal loop" in line and "no residual test (6 struts: no redundant reading)" in line, line
    assert "m/s for" not in line, line
    eight = cli("check", MODAL, "--config", REPO / "config" / "platform.yaml", cwd=REPO)
    assert eight.returncode == 0, eight.stderr
    line = eight.stdout.splitlines()[0]
    assert "residual test 0.0005 m/s for 0.1 s" in line and "no residual test" not in line, line


def _with(tmp_path: Path, name: str, source: Path, change) -> Path:
    """``source``'s experiment with ``change(data)`` applied, written as tmp_path/name."""
    import yaml

    data = yaml.safe_load(source.read_text())
    change(data)
    path = tmp_path / name
    path.write_text(yaml.safe_dump(data))
    return path


def test_an_unknown_key_under_isolation_lists_the_keys_allowed_there(tmp_path, cli):
    """Guards the one-line error's 'allowed here' under an experiment's isolation block (a
    plain union, IsolationCfg | 'off', which pydantic names by its class): a typo in a mode's
    damping ratio lists damping_ratio, in the residual test its two keys, in the block itself
    (on the platform and on the strut rig) the block's keys; exit 2. Broken on purpose with
    the union's member not found by its class name (rtctl/config.py _model_at): 'allowed here:
    none' on every case, the test fails."""
    def mode_typo(d):
        d["isolation"]["modes"][0] = {"damping_ratoi": 0.5}

    def residual_typo(d):
        d["isolation"]["residual"] = {"time_ss": 0.1}

    def block_typo(d):
        d["isolation"]["skyhok"] = 1.0

    def strut(d):
        d["isolation"]["skyhok"] = 1.0
        d["rig"] = str(REPO / "config" / "sim.yaml")

    strut_exp = REPO / "config" / "experiments" / "isolation_active.yaml"
    cases = [(_with(tmp_path, "a.yaml", MODAL, mode_typo), "isolation.modes[0].damping_ratoi", "damping_ratio"),
             (_with(tmp_path, "b.yaml", MODAL, residual_typo), "isolation.residual.time_ss", "threshold_m_s, time_s"),
             (_with(tmp_path, "c.yaml", MODAL, block_typo), "isolation.skyhok", "mode, active, modes, residual, "),
             (_with(tmp_path, "d.yaml", strut_exp, strut), "isolation.skyhok", "mode, active, modes, residual, ")]
    for path, key, allowed in cases:
        args = ("check", path) + (("--config", REPO / "config" / "platform.yaml") if path.name != "d.yaml" else ())
        p = cli(*args, cwd=REPO)
        assert p.returncode == 2, (path.name, p.stdout, p.stderr)
        (line,) = p.stderr.strip().splitlines()
        assert f"{path}:" in line and f": {key}: unknown key; allowed here: {allowed}" in line, line
        assert "Traceback" not in p.stderr

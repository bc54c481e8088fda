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

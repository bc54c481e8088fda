"""The tests run the code of this checkout, not an installed copy (issue 11): in this process
and in the processes they start."""

import subprocess
import sys
from pathlib import Path

import hal
import rtctl

CHECKOUT = Path(__file__).resolve().parents[1]


def test_the_tests_import_the_checkout():
    assert Path(rtctl.__file__).resolve() == CHECKOUT / "rtctl" / "__init__.py"
    assert Path(hal.__file__).resolve() == CHECKOUT / "hal" / "__init__.py"


def test_a_started_process_imports_the_checkout_from_anywhere(tmp_path):
    out = subprocess.run([sys.executable, "-c", "import rtctl, hal; print(rtctl.__file__); print(hal.__file__)"],
                         cwd=tmp_path, capture_output=True, text=True, check=True).stdout.split()
    assert [Path(p).resolve() for p in out] == [CHECKOUT / "rtctl" / "__init__.py", CHECKOUT / "hal" / "__init__.py"]


def test_the_shipped_configs_come_from_the_checkout():
    from rtctl.experiment import default_paths

    rig, exp = default_paths()
    assert rig.resolve() == CHECKOUT / "config" / "sim.yaml" and exp.resolve() == CHECKOUT / "config" / "experiments" / "default.yaml"

"""``rtctl paper`` (#20 item 2): the paper's figures on its own rig over noise seeds."""

import json
import subprocess
import sys

import pytest

from rtctl.paper import verdict


def rtctl(*args, timeout=900):
    return subprocess.run([sys.executable, "-m", "rtctl", *args], capture_output=True, text=True, timeout=timeout)


def test_the_verdict_follows_the_mean_and_its_spread():
    assert verdict("negative", [-1.0, -1.2, -0.8]) == "reproduced"
    assert verdict("negative", [-1.0, 0.9, -0.1]) == "not reproduced"        # within two standard errors of 0
    assert verdict("negative", [0.5, 0.6]) == "not reproduced"                # the other sign
    assert verdict("band:10:inf", [29.0, 28.5]) == "reproduced"
    assert verdict("band:10:inf", [9.0, 9.5]) == "not reproduced"
    assert verdict("band:1.15:1.19", [1.17]) == "reproduced"


@pytest.mark.parametrize("args, said", [(["--seeds", "0"], "--seeds: give a whole number from 1 to 100, got '0'"),
                                        (["--seeds", "x"], "--seeds: give a whole number from 1 to 100, got 'x'"),
                                        (["--workers", "0"], "--workers: give a whole number from 1 to 256, got '0'")])
def test_bad_options_are_one_line_exit_2(tmp_path, args, said):
    p = rtctl("paper", *args, "--out", str(tmp_path / "p"), timeout=60)
    assert p.returncode == 2 and p.stderr.strip() == f"rtctl: rtctl paper: {said}", p.stderr
    assert not (tmp_path / "p").exists()


@pytest.mark.slow                  # 2 seeds of every figure and two sweeps of 200 points: a minute or two
def test_two_seeds_give_the_table_the_json_and_the_overlays(tmp_path):
    out = tmp_path / "paper"
    p = rtctl("paper", "--seeds", "2", "--out", str(out), "--json")
    assert p.returncode == 0, p.stderr[-2000:]
    doc = json.loads(p.stdout)
    assert [f["figure"] for f in doc["figures"]] == ["3", "7-8", "9", "10", "13", "15"]
    by = {f["figure"]: f for f in doc["figures"]}
    for f in doc["figures"]:
        assert f["verdict"] in ("reproduced", "not reproduced", "paper in doubt")
        assert {"figure", "claim", "mean", "sd", "unit", "verdict"} <= set(f) and len(f["values"]) == 2
        assert f["mean"] == pytest.approx(sum(f["values"]) / 2)
    # on the paper's rig: Fig. 3's ratio, Fig. 13's offset gone, Fig. 15's compensation at least 10x
    assert by["3"]["mean"] == pytest.approx(1.17, abs=0.01) and by["3"]["verdict"] == "reproduced"
    assert by["13"]["mean"] < 10 and by["13"]["verdict"] == "reproduced"
    assert by["15"]["mean"] >= 10 and by["15"]["verdict"] == "reproduced"
    assert by["9"]["mean"] < 0 and by["9"]["sd"] > 0                # the noise differs from seed to seed
    assert json.loads((out / "paper.json").read_text())["figures"] == doc["figures"]
    table = (out / "paper.md").read_text()
    assert table.startswith("| figure | the paper says |") and "`rtctl paper --seeds 2`" in table
    for png in ("fig09.png", "fig10.png", "fig13.png", "fig15.png"):
        assert (out / png).stat().st_size > 20_000, png
    again = rtctl("paper", "--seeds", "2", "--out", str(out))
    assert again.returncode == 2 and "holds a paper.json already" in again.stderr

"""``rtctl paper`` (#20 item 2): the paper's figures on its own rig over noise seeds, and
README's table of them (issue 25 item 8: README and the command cannot disagree silently)."""

import json
import re
import subprocess
import sys
from pathlib import Path

import pytest

from rtctl.paper import FIGURES, verdict, verdict_of

README = Path(__file__).resolve().parents[1] / "README.md"


def rtctl(*args, timeout=900):
    return subprocess.run([sys.executable, "-m", "rtctl", *args], capture_output=True, text=True, timeout=timeout)


def readme_table() -> dict[str, dict]:
    """README's table of the paper's figures (what ``rtctl paper`` printed, pasted): figure ->
    its claim, rtctl's figure, mean, sd, unit, verdict and the seeds it says."""
    text = README.read_text()
    section = text[text.index("## The paper's figures"):]
    rows = {}
    for line in section.splitlines():
        m = re.match(r"\| ([\w -]+?) \| (.+?) \| (.+?) \| (\S+) ± (\S+) (.+?) \| (reproduced|not reproduced|paper in doubt)"
                     r"(?: \((.*)\))? \|$", line)
        if m:
            fig, claim, what, mean, sd, unit, v, why = m.groups()
            rows[fig] = {"claim": claim, "rtctl": what, "mean": float(mean), "sd": float(sd), "unit": unit,
                         "verdict": v, "why": why}
        elif rows and not line.startswith("|"):
            break
    seeds = re.search(r"(\d+) noise seeds on `config/paper.yaml`; made .+ by `rtctl paper --seeds (\d+)`", section)
    assert seeds and seeds.group(1) == seeds.group(2), "README's table says how it was made"
    for r in rows.values():
        r["seeds"] = int(seeds.group(1))
    return rows


def test_readme_holds_rtctl_papers_table_with_the_verdicts_its_numbers_give():
    """README's table is the command's: one row per figure of rtctl/paper.py (Fig. 9's settling
    its own), in order, with the code's claim, figure and unit, and each verdict the one its own
    mean ± sd over its seeds gives; the direction claims reproduced but Fig. 9's settling, which
    rtctl's measurement contradicts (paper in doubt, with the reason)."""
    rows = readme_table()
    assert list(rows) == [f.figure for f in FIGURES]
    for f in FIGURES:
        r = rows[f.figure]
        assert (r["claim"], r["rtctl"], r["unit"]) == (f.claim, f.what, f.unit), f.figure
        assert r["verdict"] == verdict_of(f.test, r["mean"], r["sd"], r["seeds"]), f.figure
    assert {k: r["verdict"] for k, r in rows.items()} == {
        "3": "reproduced", "7-8": "reproduced", "9": "reproduced", "9 settling": "paper in doubt",
        "10": "reproduced", "13": "reproduced", "15": "reproduced"}
    assert rows["9 settling"]["mean"] < 0 and "shorter at Hp 16" in rows["9 settling"]["why"]
    section = README.read_text().split("## The paper's figures", 1)[1]
    assert "- **7-8**: from alpha 1 " in section and "A second minimum below 1" in section   # what it does to the verdict
    assert "- **9 settling**: median 2 % settling " in section


def test_the_verdict_follows_the_mean_and_its_spread():
    """A direction is reproduced with the paper's sign two standard errors from zero, the paper
    in doubt with the other sign as far, not reproduced within the noise; a size by its band."""
    assert verdict("negative", [-1.0, -1.2, -0.8]) == "reproduced"
    assert verdict("negative", [-1.0, 0.9, -0.1]) == "not reproduced"        # within two standard errors of 0
    assert verdict("negative", [0.5, 0.6]) == "paper in doubt"                # the other sign: contradicted
    assert verdict("negative", [0.5, -0.4]) == "not reproduced"               # the other sign, within the noise
    assert verdict("positive", [0.2, 0.25]) == "reproduced"
    assert verdict("positive", [-0.1, -0.11, -0.09]) == "paper in doubt"
    assert verdict_of("negative", -0.714, 0.2, 5) == "reproduced"
    assert verdict("band:10:inf", [29.0, 28.5]) == "reproduced"
    assert verdict("band:10:inf", [9.0, 9.5]) == "not reproduced"
    assert verdict("band:1.15:1.19", [1.17]) == "reproduced"


def _sweep_of(norms: dict[int, dict[float, float]]) -> dict:
    """A sweep result (``rtctl sweep``'s) of the given total norms, Pa, per Hp and alpha."""
    from rtctl import sweep

    rows = [{"Hp": h, "Hu": 3, "alpha": a, "norm_total_pa": n} for h, by in norms.items() for a, n in by.items()]
    return {"Hp": list(norms), "alpha": sorted({a for by in norms.values() for a in by}), "points": rows,
            "best": sweep.best_alpha(rows, list(norms))}


def test_a_second_minimum_below_alpha_1_is_said_and_the_slope_is_the_wide_grids():
    """Figs. 7-8's row: per Hp, the least norm below alpha 1 and from 1 up; where the one below is
    the lower, the note says so (and what it does to the verdict), and the slope is the wide
    grid's argmin's, with the minimum from 1 alone said beside it."""
    from rtctl.paper import _fig78_note, _minima

    wide = _sweep_of({8: {0.6: 26.0, 1.0: 25.0, 1.5: 24.0}, 12: {0.6: 27.0, 1.0: 28.0, 1.5: 29.0},
                      16: {0.6: 27.0, 1.0: 29.0, 1.5: 30.0}})
    m = _minima(wide)
    assert m[8] == {"below_1": [0.6, 26.0], "from_1": [1.5, 24.0]} and m[16]["below_1"] == [0.6, 27.0]
    seed = {"seed": 1, "at_edge": [12, 16], "grid": "0.2:3.0:57", "minima": m, "slope_from_1": -0.0625,
            "best": {b["Hp"]: b["alpha"] for b in wide["best"]}}
    note, extra = _fig78_note([seed])
    assert extra["best_alpha"] == {"8": [1.5], "12": [0.6], "16": [0.6]} and extra["slope_from_1"] == [-0.0625]
    assert "the lower edge held the best alpha at Hp 12, 16, so 1 of 1 seeds swept from 0.2" in note
    assert "A second minimum below 1 (at alpha 0.6 whatever Hp) is the lower at Hp 12 (1 of 1 seeds), 16 (1 of 1 seeds)" in note
    assert "the minimum from 1 alone moves to a smaller alpha with Hp (slope -0.0625" in note
    # no edge: the default grid's best alphas, nothing more
    note, extra = _fig78_note([{**seed, "at_edge": [], "grid": "1.0:3.0:40"}])
    assert note == "best alpha (median of 1 seeds): Hp 8 1.5, Hp 12 0.6, Hp 16 0.6" and "minima" not in extra


def test_the_papers_own_model_settles_sooner_at_hp_16():
    """Fig. 9's settling row's reason: the nominal loop of Eq. 34's model with Fig. 9's weights
    settles (2 %) in 0.30 s at Hp 12 and 0.20 s at Hp 16, as rtctl's runs do: the paper's
    "adjustment time ... increased" is in doubt by its own model."""
    from rtctl.paper import _linear_settling

    assert _linear_settling(12) == pytest.approx(0.30) and _linear_settling(16) == pytest.approx(0.20)


@pytest.mark.parametrize("args, said", [(["--seeds", "0"], "--seeds: give a whole number from 1 to 100, got '0'"),
                                        (["--seeds", "x"], "--seeds: give a whole number from 1 to 100, got 'x'"),
                                        (["--workers", "0"], "--workers: give a whole number from 1 to 256, got '0'")])
def test_bad_options_are_one_line_exit_2(tmp_path, args, said):
    p = rtctl("paper", *args, "--out", str(tmp_path / "p"), timeout=60)
    assert p.returncode == 2 and p.stderr.strip() == f"rtctl: rtctl paper: {said}", p.stderr
    assert not (tmp_path / "p").exists()


@pytest.mark.slow                  # 2 seeds of every figure and four sweeps (two from alpha 0.2): a few minutes
def test_two_seeds_give_readmes_verdicts_the_json_and_the_overlays(tmp_path):
    """A run of ``rtctl paper`` gives README's verdict and README's sign of the mean for every
    figure (Fig. 9's settling row included), the same document in paper.json, the table in
    paper.md and the overlays: a figure whose measurement turned (a sign flipped in paper.py, a
    regression in the law) fails here, and so does README left behind the code."""
    out = tmp_path / "paper"
    p = rtctl("paper", "--seeds", "2", "--out", str(out), "--json")
    assert p.returncode == 0, p.stderr[-2000:]
    doc = json.loads(p.stdout)
    readme = readme_table()
    assert [f["figure"] for f in doc["figures"]] == list(readme)
    for f in doc["figures"]:
        r = readme[f["figure"]]
        assert {"figure", "claim", "mean", "sd", "unit", "verdict"} <= set(f) and len(f["values"]) == 2
        assert f["mean"] == pytest.approx(sum(f["values"]) / 2)
        assert (f["verdict"], f["mean"] > 0) == (r["verdict"], r["mean"] > 0), (f["figure"], f["mean"], f["verdict"])
    by = {f["figure"]: f for f in doc["figures"]}
    # on the paper's rig: Fig. 3's ratio, Fig. 13's offset gone, Fig. 15's compensation at least 10x
    assert by["3"]["mean"] == pytest.approx(1.17, abs=0.01)
    assert by["13"]["mean"] < 10 and by["15"]["mean"] >= 10
    assert by["9"]["sd"] > 0                                          # the noise differs from seed to seed
    # Fig. 9's settling: the medians at each Hp, the paper's own linear model's, and why the paper is in doubt
    s = by["9 settling"]
    assert s["median_s"]["Hp 16"] < s["median_s"]["Hp 12"] and s["linear_model_s"]["Hp 16"] < s["linear_model_s"]["Hp 12"]
    assert "shorter at Hp 16" in s["doubt"] and "median 2 % settling" in s["note"]
    # Figs. 7-8: the default grid's lower edge held a best alpha, so the sweep went from 0.2 and says
    # where the second minimum below 1 is the lower
    e = by["7-8"]
    assert e["grids"] == ["0.2:3.0:57", "0.2:3.0:57"] and "is the lower at Hp 12 (2 of 2 seeds)" in e["note"]
    assert min(min(a) for a in e["best_alpha"].values()) < 1.0
    assert json.loads((out / "paper.json").read_text())["figures"] == doc["figures"]
    table = (out / "paper.md").read_text()
    assert table.startswith("| figure | the paper says |") and "`rtctl paper --seeds 2`" in table
    assert "| 9 settling |" in table and "- **7-8**: from alpha 1" in table
    for png in ("fig09.png", "fig10.png", "fig13.png", "fig15.png"):
        assert (out / png).stat().st_size > 20_000, png
    again = rtctl("paper", "--seeds", "2", "--out", str(out))
    assert again.returncode == 2 and "holds a paper.json already" in again.stderr

"""``rtctl paper``: the paper's figures on its own rig (``config/paper.yaml``), over noise seeds.

Each figure's claim, in the paper's words, beside rtctl's figure of it as mean +/- standard
deviation over ``--seeds`` noise seeds (``rtctl run --seed``; each sensor draws from a
stream of its own), and a verdict:

- **3** (stiffness against stroke, Eq. 4): k(4 mm) / k(0) of the rig's chambers (no noise:
  the same for every seed);
- **7-8** (the tracking error's norm over Hp x alpha; the best alpha of each Hp): the slope
  of the best alpha against Hp, alpha per MPC step of Hp (``rtctl sweep``'s grid, full
  preview, on the paper's rig);
- **9** (Hp 12 -> 16 at alpha 2): the overshoot's change, percentage points, over both
  chambers and both steps;
- **10** (alpha 1.5 -> 2.1): the RMS tracking error's change, percent;
- **13** (the model error correction, H 0 -> 1): the steady error left with H = 1, percent
  of that without, over both chambers and both steps;
- **15** (velocity compensation while the piston moves): the RMS pressure error without it
  over that with it.

Verdicts: a claim of a direction (7-8, 9, 10) is *reproduced* when the mean has the paper's
sign and lies two standard errors (sd / sqrt(seeds)) from zero, *not reproduced* otherwise;
the claims of a size (3, 13, 15) when the mean lies within the stated band. A claim that the
paper's own model contradicts is *paper in doubt*, with the reason (:data:`DOUBTS`).

It writes ``paper.json`` (the ``--json`` document), ``paper.md`` (the table, as README
holds it) and one overlay plot per figure pair (``fig09.png`` ...), seed 1's runs, into
``--out`` (default ``runs/<UTC time>-paper``). The runs go in parallel over ``--workers``
processes (``rtctl run --fast`` each, on simulated time, so the numbers do not depend on
the number of workers). Not real-time: a batch tool.
"""

from __future__ import annotations

import argparse
import concurrent.futures as cf
import datetime as dt
import json
import math
import os
import statistics
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

from rtctl.config import ConfigError

__all__ = ["FIGURES", "add_arguments", "paper_main", "verdict"]

WHERE = "rtctl paper"
VERDICTS = ("reproduced", "not reproduced", "paper in doubt")
#: Claims the paper's own text or model contradicts: figure -> the reason (README, "The paper's figures").
DOUBTS: dict[str, str] = {}


@dataclass(frozen=True)
class Figure:
    """One figure: the paper's claim in its words, the experiments it compares (run over the
    seeds) and what rtctl's figure of it is (``metric`` of their summaries, one seed's)."""

    figure: str
    claim: str
    unit: str
    experiments: tuple[str, ...]
    metric: Callable[[list[dict]], float] | None
    test: str                    # how the verdict is decided: 'negative', 'band:<lo>:<hi>'
    what: str                    # rtctl's figure, in words


def _segments(s: dict, steps=(1, 2)):
    return [s["chambers"][c]["segments"][k] for c in s["chambers"] for k in steps]


def _overshoot_change(runs: list[dict]) -> float:
    a, b = runs
    diffs = [y["overshoot_pct"] - x["overshoot_pct"] for x, y in zip(_segments(a), _segments(b))]
    return sum(diffs) / len(diffs)


def _rms_change_pct(runs: list[dict]) -> float:
    a, b = runs
    ch = list(a["chambers"])
    return sum(100.0 * (b["chambers"][c]["rms_error_pa"] - a["chambers"][c]["rms_error_pa"])
               / a["chambers"][c]["rms_error_pa"] for c in ch) / len(ch)


def _steady_left_pct(runs: list[dict]) -> float:
    a, b = runs
    pairs = list(zip(_segments(a), _segments(b)))
    return sum(100.0 * abs(y["steady_state_error_pa"]) / abs(x["steady_state_error_pa"]) for x, y in pairs) / len(pairs)


def _rms_ratio(runs: list[dict]) -> float:
    a, b = runs
    ch = list(a["chambers"])
    return sum(a["chambers"][c]["rms_error_pa"] / b["chambers"][c]["rms_error_pa"] for c in ch) / len(ch)


FIGURES = (
    Figure("3", "stiffness of the pneumatic spring at s = 4 mm is 1.17 times of the value when the piston is at "
                "the initial position", "ratio", (), None, "band:1.15:1.19",
           "k(4 mm) / k(0) of config/paper.yaml's chambers (Eq. 4)"),
    Figure("7-8", "a longer predictive horizon generates a smaller forgetting factor", "alpha per Hp step",
           (), None, "negative", "slope of the best alpha (least tracking-error norm) against Hp, 8..16"),
    Figure("9", "with an increment of H_p from 12 to 16, overshoot of the response is decreased 1.2%",
           "points", ("fig09_hp12", "fig09_hp16"), _overshoot_change, "negative",
           "overshoot at Hp 16 minus at Hp 12, both chambers, both steps"),
    Figure("10", "the dynamic performance of the system can be improved by adding the forgetting factor alpha "
                 "(alpha = 1.5 and 2.1)", "%", ("fig10_alpha15", "fig10_alpha21"), _rms_change_pct, "negative",
           "RMS tracking error at alpha 2.1 against 1.5"),
    Figure("13", "with the feedback correction item, the steady error is reduced effectively", "% left",
           ("fig13_H0", "fig13_H1"), _steady_left_pct, "band:0:10",
           "steady error with H = 1 as a share of that with H = 0, both chambers, both steps"),
    Figure("15", "pressure responses of upper and low chamber when the piston moves (with velocity compensation)",
           "x", ("fig15_novc", "fig15_vc"), _rms_ratio, "band:10:inf",
           "RMS pressure error without velocity compensation over with it, piston moving 2 mm at 1 Hz"),
)


def verdict(test: str, values: list[float]) -> str:
    """The verdict of a figure's values over the seeds (see the module's doc)."""
    n = len(values)
    mean = sum(values) / n
    sd = _sd(values)
    if test == "negative":
        return "reproduced" if mean < 0 and (sd == 0.0 or -mean >= 2.0 * sd / math.sqrt(n)) else "not reproduced"
    _, lo, hi = test.split(":")
    return "reproduced" if float(lo) <= mean <= float(hi) else "not reproduced"


def _sd(values: list[float]) -> float:
    """The sample standard deviation over the seeds (0 for one seed)."""
    return statistics.stdev(values) if len(values) > 1 else 0.0


# --------------------------------------------------------------------------- the runs
def _shipped() -> Path:
    """The shipped configs' folder (where config/paper.yaml and the figure experiments are)."""
    from rtctl.experiment import shipped_rig

    return shipped_rig("paper").parent


def _run(exp: str, seed: int, out: Path) -> dict:
    """``rtctl run --sim --fast`` of a shipped figure experiment with ``--seed``; its summary."""
    path = _shipped() / "experiments" / f"{exp}.yaml"
    p = subprocess.run([sys.executable, "-m", "rtctl", "run", "--sim", "--fast", "--experiment", str(path),
                        "--seed", str(seed), "--out", str(out)], capture_output=True, text=True)
    if p.returncode != 0:
        raise RuntimeError(f"{exp} (seed {seed}): rtctl run exited {p.returncode}: "
                           f"{(p.stderr.strip().splitlines() or ['?'])[-1]}")
    return json.loads((out / "summary.json").read_text())


def _stiffness_ratio() -> float:
    from hal.physics import spring_stiffness
    from rtctl.config import load_rig
    from rtctl.plant import geometry_of

    cfg = load_rig(_shipped() / "paper.yaml")
    out = []
    for name, ch in cfg.chambers.items():
        g, p0 = geometry_of(cfg, name), ch.work_point
        l0 = g.half_length_m
        k = [spring_stiffness(s, p0, p0, l0, l0, g.area_m2, g.area_m2, cfg.gas.n) for s in (0.0, 0.004)]
        out.append(k[1] / k[0])
    return sum(out) / len(out)


def _sweep_slope(seed: int, out: Path, workers: int) -> float:
    """Figs. 7-8 on the paper's rig with noise seed ``seed``: the slope of the best alpha
    against Hp (``rtctl sweep``'s default grid, full preview)."""
    from rtctl import sweep

    out.mkdir(parents=True, exist_ok=True)
    exp = out / "fig10_alpha21-seed.yaml"
    text = (_shipped() / "experiments" / "fig10_alpha21.yaml").read_text()
    exp.write_text(text.replace("rig: paper", f"rig: {_shipped() / 'paper.yaml'}") + f"\nsim: {{seed: {int(seed)}}}\n")
    parser = argparse.ArgumentParser()
    sweep.add_arguments(parser)
    args = parser.parse_args(["--config", str(_shipped() / "paper.yaml"), "--experiment", str(exp),
                              "--workers", str(workers), "--out", str(out)])
    result = sweep.run_sweep(sweep.prepare_sweep(args))
    sweep.write_outputs(result, out)
    pts = [(b["Hp"], b["alpha"]) for b in result["best"] if b["alpha"] is not None]
    if len(pts) < 2:
        raise RuntimeError(f"Figs. 7-8 (seed {seed}): fewer than two horizons have a best alpha")
    return statistics.linear_regression([h for h, _ in pts], [a for _, a in pts]).slope


def run_paper(seeds: int, out: Path, workers: int) -> dict:
    """Every figure over ``seeds`` seeds (1 .. seeds); the ``--json`` document."""
    jobs = {}
    with cf.ThreadPoolExecutor(max_workers=workers) as pool:      # each job is an rtctl run process
        for f in FIGURES:
            for exp in f.experiments:
                for s in range(1, seeds + 1):
                    jobs[(exp, s)] = pool.submit(_run, exp, s, out / "runs" / f"{exp}-seed{s}")
        summaries = {k: v.result() for k, v in jobs.items()}
    slopes = [_sweep_slope(s, out / "sweep" / f"seed{s}", workers) for s in range(1, seeds + 1)]
    figures = []
    for f in FIGURES:
        if f.figure == "3":
            values = [_stiffness_ratio()] * seeds
        elif f.figure == "7-8":
            values = slopes
        else:
            values = [f.metric([summaries[(e, s)] for e in f.experiments]) for s in range(1, seeds + 1)]
        v = "paper in doubt" if f.figure in DOUBTS else verdict(f.test, values)
        figures.append({"figure": f.figure, "claim": f.claim, "rtctl": f.what, "mean": sum(values) / len(values),
                        "sd": _sd(values), "unit": f.unit, "verdict": v, "seeds": seeds, "values": values,
                        **({"doubt": DOUBTS[f.figure]} if f.figure in DOUBTS else {})})
    _plots(out)
    return {"figures": figures, "rig": str(_shipped() / "paper.yaml"), "seeds": seeds,
            "made_utc": dt.datetime.now(dt.timezone.utc).strftime("%Y-%m-%d %H:%M UTC"),
            "command": f"rtctl paper --seeds {seeds}"}


def _plots(out: Path) -> None:
    """One overlay per figure pair, seed 1's runs (``rtctl plot A B``)."""
    from rtctl.analysis.report import plot_runs

    for f in FIGURES:
        if len(f.experiments) == 2:
            plot_runs([str(out / "runs" / f"{e}-seed1") for e in f.experiments],
                      str(out / f"fig{f.figure.zfill(2)}.png"))


def table(doc: dict) -> str:
    """The Markdown table (``paper.md``, README's "The paper's figures")."""
    lines = ["| figure | the paper says | rtctl's figure | mean ± sd | verdict |", "|---|---|---|---|---|"]
    for f in doc["figures"]:
        lines.append(f"| {f['figure']} | {f['claim']} | {f['rtctl']} | {f['mean']:.3g} ± {f['sd']:.2g} {f['unit']} "
                     f"| {f['verdict']}{' (' + f['doubt'] + ')' if f.get('doubt') else ''} |")
    lines.append(f"\n{doc['seeds']} noise seeds on `config/paper.yaml`; made {doc['made_utc']} by `{doc['command']}`.")
    return "\n".join(lines)


# --------------------------------------------------------------------------- the command
def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--seeds", default="5", metavar="N", help="noise seeds per figure (default 5)")
    p.add_argument("--out", metavar="DIR", help="output folder (default runs/<UTC time>-paper)")
    p.add_argument("--workers", default=None, metavar="N", help="processes (default: the number of CPUs)")
    p.add_argument("--json", action="store_true", help="print paper.json instead of the table")


def _count(option: str, text: str, lo: int, hi: int) -> int:
    try:
        n = int(text)
    except (TypeError, ValueError):
        n = None
    if n is None or not lo <= n <= hi:
        raise ConfigError(WHERE, option, f"give a whole number from {lo} to {hi}, got {text!r}")
    return n


def paper_main(args: argparse.Namespace) -> int:
    """``rtctl paper``: 0 and the table; 2 and one line on bad input or a run that failed."""
    seeds = _count("--seeds", args.seeds, 1, 100)
    workers = _count("--workers", args.workers, 1, 256) if args.workers is not None else (os.cpu_count() or 1)
    out = Path(args.out) if args.out else Path("runs") / (dt.datetime.now(dt.timezone.utc).strftime("%Y%m%dT%H%M%SZ")
                                                          + "-paper")
    if (out / "paper.json").exists():
        raise ConfigError(out, "", "holds a paper.json already: give another --out")
    out.mkdir(parents=True, exist_ok=True)
    try:
        doc = run_paper(seeds, out, workers)
    except RuntimeError as exc:
        raise ConfigError(WHERE, "", str(exc)) from None
    (out / "paper.json").write_text(json.dumps(doc, indent=2) + "\n")
    (out / "paper.md").write_text(table(doc) + "\n")
    if args.json:
        print(json.dumps(doc, indent=2))
    else:
        print(table(doc))
        print(f"\n{out}: paper.json, paper.md, the overlays fig*.png, the runs")
    return 0

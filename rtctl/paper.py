"""``rtctl paper``: the paper's figures on its own rig (``config/paper.yaml``), over noise seeds.

Each figure's claim, in the paper's words, beside rtctl's figure of it as mean +/- standard
deviation over ``--seeds`` noise seeds (``rtctl run --seed``; each sensor draws from a
stream of its own), and a verdict:

- **3** (stiffness against stroke, Eq. 4): k(4 mm) / k(0) of the rig's chambers (no noise:
  the same for every seed);
- **7-8** (the tracking error's norm over Hp x alpha; the best alpha of each Hp): the slope
  of the best alpha against Hp, alpha per MPC step of Hp (``rtctl sweep``'s grid, full
  preview, on the paper's rig). Where that grid's lower edge (alpha 1) holds a best alpha,
  the grid is swept again from alpha 0.2 (:data:`WIDE_ALPHA`), and the slope is the wide
  grid's: the row then says, per Hp, the least norm below alpha 1 and from 1 up, and where
  the one below is the lower (a second minimum, the argmin jumping to it);
- **9** (Hp 12 -> 16 at alpha 2): the overshoot's change, percentage points, over both
  chambers and both steps;
- **9 settling** (the same runs: "the adjustment time of the response is also increased"):
  the 2 % settling time's change, s, over both chambers and both steps, with the medians at
  each Hp and the settling of the paper's own linear model (Eq. 34, the nominal loop);
- **10** (alpha 1.5 -> 2.1): the RMS tracking error's change, percent;
- **13** (the model error correction, H 0 -> 1): the steady error left with H = 1, percent
  of that without, over both chambers and both steps;
- **15** (velocity compensation while the piston moves): the RMS pressure error without it
  over that with it.

Verdicts: a claim of a direction (7-8, 9, 9 settling, 10) is *reproduced* when the mean has
the paper's sign and lies two standard errors (sd / sqrt(seeds)) from zero, *paper in doubt*
when it has the other sign two standard errors from zero (rtctl's measurement contradicts
the paper: the row says why, :data:`DOUBTS`), *not reproduced* otherwise; the claims of a
size (3, 13, 15) are *reproduced* when the mean lies within the stated band, *not
reproduced* otherwise.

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

__all__ = ["FIGURES", "add_arguments", "paper_main", "table", "verdict", "verdict_of"]

WHERE = "rtctl paper"
VERDICTS = ("reproduced", "not reproduced", "paper in doubt")
#: Why a measurement against a claim puts the paper in doubt: figure -> the reason, said in the row
#: (with the row's own numbers) when its verdict is ``paper in doubt``.
DOUBTS: dict[str, str] = {
    "9 settling": "the settling is shorter at Hp 16, in rtctl's runs and in the paper's own linear model",
}
#: Figs. 7-8 again from below 1 where the default grid's lower edge holds a best alpha (0.05 apart).
WIDE_ALPHA = "0.2:3.0:57"


@dataclass(frozen=True)
class Figure:
    """One figure: the paper's claim in its words, the experiments it compares (run over the
    seeds) and what rtctl's figure of it is (``metric`` of their summaries, one seed's)."""

    figure: str
    claim: str
    unit: str
    experiments: tuple[str, ...]
    metric: Callable[[list[dict]], float] | None
    test: str                    # how the verdict is decided: 'negative', 'positive', 'band:<lo>:<hi>'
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


def _settling_change(runs: list[dict]) -> float:
    a, b = runs
    pairs = list(zip(_segments(a), _segments(b)))
    if any(x["settling_time_s"] is None or y["settling_time_s"] is None for x, y in pairs):
        raise RuntimeError(f"Fig. 9: a step of {a['experiment']} or {b['experiment']} did not settle within its segment")
    return sum(y["settling_time_s"] - x["settling_time_s"] for x, y in pairs) / len(pairs)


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
    Figure("9 settling", "the adjustment time of the response is also increased accordingly", "s",
           ("fig09_hp12", "fig09_hp16"), _settling_change, "positive",
           "2 % settling time at Hp 16 minus at Hp 12, both chambers, both steps"),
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
    return verdict_of(test, sum(values) / len(values), _sd(values), len(values))


def verdict_of(test: str, mean: float, sd: float, seeds: int) -> str:
    """The verdict of a mean +/- sd over ``seeds`` seeds (a row of the table says all three)."""
    if test in ("negative", "positive"):
        if mean == 0.0 or abs(mean) < 2.0 * sd / math.sqrt(seeds):
            return "not reproduced"
        return "reproduced" if (mean < 0) == (test == "negative") else "paper in doubt"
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


def _sweep(seed: int, out: Path, workers: int, alpha: str) -> dict:
    """``rtctl sweep`` on the paper's rig with noise seed ``seed`` over ``alpha`` (its default
    Hp, full preview); its result (``sweep.json``), the outputs written into ``out``."""
    from rtctl import sweep

    out.mkdir(parents=True, exist_ok=True)
    exp = out / "fig10_alpha21-seed.yaml"
    text = (_shipped() / "experiments" / "fig10_alpha21.yaml").read_text()
    exp.write_text(text.replace("rig: paper", f"rig: {_shipped() / 'paper.yaml'}") + f"\nsim: {{seed: {int(seed)}}}\n")
    parser = argparse.ArgumentParser()
    sweep.add_arguments(parser)
    args = parser.parse_args(["--config", str(_shipped() / "paper.yaml"), "--experiment", str(exp),
                              "--alpha", alpha, "--workers", str(workers), "--out", str(out)])
    result = sweep.run_sweep(sweep.prepare_sweep(args))
    sweep.write_outputs(result, out)
    return result


def _minima(result: dict) -> dict[int, dict]:
    """Per Hp, the least total norm below alpha 1 and from 1 up: {Hp: {"below_1": [alpha, Pa],
    "from_1": [alpha, Pa]}} (None where the grid has no point there)."""
    out = {}
    for h in result["Hp"]:
        ok = [r for r in result["points"] if r["Hp"] == h and r["norm_total_pa"] is not None]
        side = {}
        for name, mine in (("below_1", [r for r in ok if r["alpha"] < 1.0]),
                           ("from_1", [r for r in ok if r["alpha"] >= 1.0])):
            b = min(mine, key=lambda r: r["norm_total_pa"]) if mine else None
            side[name] = [b["alpha"], b["norm_total_pa"]] if b else None
        out[h] = side
    return out


def _fig78(seed: int, out: Path, workers: int) -> dict:
    """Figs. 7-8 with noise seed ``seed``: ``rtctl sweep``'s default grid, and from alpha 0.2
    (:data:`WIDE_ALPHA`) where its lower edge holds a best alpha. The slope of the best alpha
    against Hp is the last grid's."""
    from rtctl import sweep

    result = _sweep(seed, out / f"seed{seed}", workers, sweep.DEFAULT_ALPHA)
    edge = min(result["alpha"])
    at_edge = [b["Hp"] for b in result["best"] if b["alpha"] == edge]
    doc = {"seed": seed, "at_edge": at_edge, "grid": sweep.DEFAULT_ALPHA,
           "best_from_1": {b["Hp"]: b["alpha"] for b in result["best"]}}
    if at_edge:
        result = _sweep(seed, out / f"seed{seed}-from-0.2", workers, WIDE_ALPHA)
        doc["grid"] = WIDE_ALPHA
        doc["minima"] = _minima(result)
        own = [(h, m["from_1"][0]) for h, m in doc["minima"].items() if m["from_1"]]
        doc["slope_from_1"] = statistics.linear_regression([h for h, _ in own], [a for _, a in own]).slope
    pts = [(b["Hp"], b["alpha"]) for b in result["best"] if b["alpha"] is not None]
    if len(pts) < 2:
        raise RuntimeError(f"Figs. 7-8 (seed {seed}): fewer than two horizons have a best alpha")
    doc["best"] = dict(pts)
    doc["slope"] = statistics.linear_regression([h for h, _ in pts], [a for _, a in pts]).slope
    return doc


def _fig78_note(sweeps: list[dict]) -> tuple[str, dict]:
    """What the sweeps of every seed say beyond the slope: the grid's edge, the second minimum."""
    n = len(sweeps)
    hp = sorted(sweeps[0]["best"])
    med = {h: statistics.median(s["best"][h] for s in sweeps) for h in hp}
    extra = {"best_alpha": {str(h): [s["best"][h] for s in sweeps] for h in hp},
             "grids": [s["grid"] for s in sweeps]}
    edge = sorted({h for s in sweeps for h in s["at_edge"]})
    best = ", ".join(f"Hp {h} {med[h]:.3g}" for h in hp)
    if not edge:
        return f"best alpha (median of {n} seeds): {best}", extra
    wide = [s for s in sweeps if "minima" in s]
    lower = {h: sum(1 for s in wide if s["minima"][h]["below_1"] and s["minima"][h]["from_1"]
                    and s["minima"][h]["below_1"][1] < s["minima"][h]["from_1"][1]) for h in hp}
    extra["minima"] = {str(h): [s["minima"][h] for s in wide] for h in hp}
    below = [h for h in hp if lower[h]]
    extra["slope_from_1"] = [s["slope_from_1"] for s in wide]

    def _m(h: int, side: str) -> str:
        vals = [s["minima"][h][side] for s in wide if s["minima"][h][side]]
        return (f"{statistics.median(v[0] for v in vals):.3g} ({statistics.median(v[1] for v in vals) / 1e3:.1f} kPa)"
                if vals else "-")
    note = (f"from alpha 1 (rtctl sweep's default) the lower edge held the best alpha at Hp "
            f"{', '.join(map(str, edge))}, so {len(wide)} of {n} seeds swept from 0.2 ({WIDE_ALPHA}): best alpha "
            f"(median) {best}; least norm below 1 / from 1: "
            + "; ".join(f"Hp {h} {_m(h, 'below_1')} / {_m(h, 'from_1')}" for h in hp))
    low = [s["minima"][h]["below_1"][0] for s in wide for h in hp if s["minima"][h]["below_1"]]
    own = statistics.median(extra["slope_from_1"])
    if below:
        where = f"{min(low):.3g}" if min(low) == max(low) else f"{min(low):.3g}-{max(low):.3g}"
        note += (f". A second minimum below 1 (at alpha {where} whatever Hp) is the lower at Hp "
                 f"{', '.join(f'{h} ({lower[h]} of {len(wide)} seeds)' for h in below)}: there the best alpha jumps to "
                 f"it instead of moving with Hp, and lies below the paper's 1.5-2.1. The verdict is the wide grid's "
                 f"slope; the minimum from 1 alone {'moves to a smaller alpha' if own < 0 else 'does not move down'} "
                 f"with Hp (slope {own:.3g} alpha per Hp step, median)")
    return note, extra


_LINEAR = {"K": 2.22, "T_s": 0.7191}       # Eq. 34: the paper's model of its chamber at 4.4 kgf/cm2 (per V, s)


def _linear_settling(Hp: int) -> float:
    """2 % settling of a unit step in the nominal loop of the paper's own model (:data:`_LINEAR`;
    the weights of ``config/paper.yaml`` with Hu 3, rho 1, alpha 2 as Fig. 9; no preview), s."""
    import numpy as np

    from rtctl.config import load_rig
    from rtctl.control.mpc import design_mpc, first_order_ss

    m = load_rig(_shipped() / "paper.yaml").mpc
    d = design_mpc(*first_order_ss(_LINEAR["K"], _LINEAR["T_s"]), Ts=m.period_s, Hp=Hp, Hu=3, q=m.q,
                   alpha=2.0, rho=1.0)
    n = d.A.shape[0]
    gamma = np.ones((Hp, 1))
    x, u, outside = np.zeros((n, 1)), np.zeros((1, 1)), 0
    for k in range(1, 400):                 # u(k) = (1 - km Upsilon) u(k-1) + km (Gamma - Psi x): Eq. 33, erratum
        u = u + d.km @ (gamma - d.Psi @ x - d.Upsilon @ u)
        x = d.A @ x + d.B @ u
        if abs(float((d.C @ x)[0, 0]) - 1.0) > 0.02:
            outside = k
    return (outside + 1) * m.period_s


def _settling_detail(summaries: dict, f: Figure, seeds: int) -> tuple[str, dict]:
    """Fig. 9's settling: the medians at each Hp over seeds, chambers and steps, and the paper's linear model's."""
    med, lin = {}, {}
    for exp, hp in zip(f.experiments, (12, 16)):            # fig09_hp12, fig09_hp16
        med[hp] = statistics.median(x["settling_time_s"] for s in range(1, seeds + 1)
                                    for x in _segments(summaries[(exp, s)]))
        lin[hp] = _linear_settling(hp)
    note = (f"median 2 % settling {med[12]:.3g} s at Hp 12, {med[16]:.3g} s at Hp 16 ({seeds} seeds x 2 chambers"
            f" x 2 steps); the paper's linear model (K {_LINEAR['K']}, T {_LINEAR['T_s']} s, nominal loop):"
            f" {lin[12]:.3g} s, {lin[16]:.3g} s")
    return note, {"median_s": {"Hp 12": med[12], "Hp 16": med[16]}, "linear_model_s": {"Hp 12": lin[12], "Hp 16": lin[16]}}


def run_paper(seeds: int, out: Path, workers: int) -> dict:
    """Every figure over ``seeds`` seeds (1 .. seeds); the ``--json`` document."""
    jobs = {}
    with cf.ThreadPoolExecutor(max_workers=workers) as pool:      # each job is an rtctl run process
        for f in FIGURES:
            for exp in f.experiments:
                for s in range(1, seeds + 1):
                    if (exp, s) not in jobs:
                        jobs[(exp, s)] = pool.submit(_run, exp, s, out / "runs" / f"{exp}-seed{s}")
        summaries = {k: v.result() for k, v in jobs.items()}
    sweeps = [_fig78(s, out / "sweep", workers) for s in range(1, seeds + 1)]
    figures = []
    for f in FIGURES:
        note, extra = "", {}
        if f.figure == "3":
            values = [_stiffness_ratio()] * seeds
        elif f.figure == "7-8":
            values = [s["slope"] for s in sweeps]
            note, extra = _fig78_note(sweeps)
        else:
            values = [f.metric([summaries[(e, s)] for e in f.experiments]) for s in range(1, seeds + 1)]
            if f.figure == "9 settling":
                note, extra = _settling_detail(summaries, f, seeds)
        v = verdict(f.test, values)
        figures.append({"figure": f.figure, "claim": f.claim, "rtctl": f.what, "mean": sum(values) / len(values),
                        "sd": _sd(values), "unit": f.unit, "verdict": v, "seeds": seeds, "values": values,
                        **({"note": note} if note else {}), **extra,
                        **({"doubt": DOUBTS[f.figure]} if v == "paper in doubt" and f.figure in DOUBTS else {})})
    _plots(out)
    return {"figures": figures, "rig": str(_shipped() / "paper.yaml"), "seeds": seeds,
            "made_utc": dt.datetime.now(dt.timezone.utc).strftime("%Y-%m-%d %H:%M UTC"),
            "command": f"rtctl paper --seeds {seeds}"}


def _plots(out: Path) -> None:
    """One overlay per figure pair, seed 1's runs (``rtctl plot A B``; Fig. 9's settling row shares Fig. 9's)."""
    from rtctl.analysis.report import plot_runs

    pairs = set()
    for f in FIGURES:
        if len(f.experiments) == 2 and f.experiments not in pairs:
            pairs.add(f.experiments)
            plot_runs([str(out / "runs" / f"{e}-seed1") for e in f.experiments],
                      str(out / f"fig{f.figure.zfill(2)}.png"))


def table(doc: dict) -> str:
    """The Markdown table (``paper.md``, README's "The paper's figures"), each row's note under it."""
    lines = ["| figure | the paper says | rtctl's figure | mean ± sd | verdict |", "|---|---|---|---|---|"]
    for f in doc["figures"]:
        lines.append(f"| {f['figure']} | {f['claim']} | {f['rtctl']} | {f['mean']:.3g} ± {f['sd']:.2g} {f['unit']} "
                     f"| {f['verdict']}{' (' + f['doubt'] + ')' if f.get('doubt') else ''} |")
    lines.append(f"\n{doc['seeds']} noise seeds on `config/paper.yaml`; made {doc['made_utc']} by `{doc['command']}`.")
    notes = [f"- **{f['figure']}**: {f['note']}." for f in doc["figures"] if f.get("note")]
    return "\n".join(lines + ([""] + notes if notes else []))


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

"""``rtctl platform CONFIG --out FILE.png``: the platform's geometry drawn from its config.

Two views in the base frame, metres: from above (x right, y up: the base ring's joints, the
payload ring's joints, each strut from its base joint to its payload joint, named) and from the
side (x right, z up, looking along +y: the same joints and struts, the base plane, the payload's
centre of mass and the point P that J, K and M are taken about). :func:`drawn_coordinates` is
what is drawn, so that a test can hold it to the config; :func:`draw_platform` draws it with
matplotlib (Agg, as rtctl's other plots). Not real-time; layering: numpy, matplotlib and
``rtctl.platform.model``.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from rtctl.platform.model import Platform

__all__ = ["drawn_coordinates", "draw_platform", "VIEWS"]

#: The two views: their name and the base frame's axes they show (indices into x, y, z).
VIEWS = {"top": (0, 1), "side": (0, 2)}


def drawn_coordinates(pf: Platform) -> dict:
    """What :func:`draw_platform` draws, per view (``top``: x, y; ``side``: x, z), m: ``base``
    and ``payload`` ((n, 2): the joints a_i and b_i), ``struts`` ((n, 2, 2): each strut's two
    ends, base joint first), ``labels`` ((n, 2): where each strut's name goes, at its middle),
    ``com`` and ``point`` ((2,): the payload's centre of mass and P); and ``names``."""
    out: dict = {"names": list(pf.names)}
    for view, axes in VIEWS.items():
        ax = list(axes)
        a, b = pf.base[:, ax], pf.top[:, ax]
        out[view] = {"base": a, "payload": b, "struts": np.stack([a, b], axis=1), "labels": 0.5 * (a + b),
                     "com": pf.com[ax], "point": pf.point[ax]}
    return out


def _labels(names: list[str], at: np.ndarray) -> list[tuple[int, str, np.ndarray]]:
    """The struts' names at their middles, those drawn on top of each other (a side view sees
    struts behind struts) in one label: [(the first one's index, names, where)]."""
    out: list[tuple[int, str, np.ndarray]] = []
    for i, (name, xy) in enumerate(zip(names, at)):
        for j, (first, other, where) in enumerate(out):
            if np.allclose(where, xy, atol=1e-3):
                out[j] = (first, f"{other}, {name}", where)
                break
        else:
            out.append((i, name, xy))
    return out


def draw_platform(pf: Platform, out: str | Path, title: str = "") -> Path:
    """The top and the side view (module docstring) in one PNG at ``out``; returns its path."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    drawn = drawn_coordinates(pf)
    fig, axes = plt.subplots(1, 2, figsize=(12, 6))
    for ax, (view, (h, v)) in zip(axes, VIEWS.items()):
        d = drawn[view]
        for k, seg in enumerate(d["struts"]):
            ax.plot(seg[:, 0], seg[:, 1], color=f"C{k % 10}", lw=2.0)
        for k, names, at in _labels(drawn["names"], d["labels"]):
            ax.annotate(names, at, fontsize=8, color=f"C{k % 10}" if "," not in names else "k", ha="center",
                        va="bottom", xytext=(0, 3), textcoords="offset points")
        ax.plot(*d["base"].T, "s", color="0.25", ms=6, label="base joints a_i")
        ax.plot(*d["payload"].T, "o", color="0.25", mfc="white", ms=6, label="payload joints b_i")
        if view == "top":   # the rings the joints sit on
            t = np.linspace(0.0, 2.0 * np.pi, 361)
            for joints, ls in ((pf.base, "-"), (pf.top, "--")):
                r = float(np.mean(np.hypot(joints[:, 0], joints[:, 1])))
                ax.plot(r * np.cos(t), r * np.sin(t), color="0.7", lw=0.6, ls=ls, zorder=0)
        else:               # the base plane and the payload's plane
            ax.axhline(float(np.mean(pf.base[:, 2])), color="0.7", lw=0.6, zorder=0)
            ax.axhline(float(np.mean(pf.top[:, 2])), color="0.7", lw=0.6, ls="--", zorder=0)
        ax.plot(*d["com"], "P", color="k", ms=10, label=f"centre of mass ({pf.mass_kg:g} kg)")
        if not np.allclose(pf.point, pf.com):
            ax.plot(*d["point"], "x", color="C3", ms=10, mew=2, label="P (J, K, M about it)")
        names = "xyz"
        ax.set_xlabel(f"{names[h]}, m")
        ax.set_ylabel(f"{names[v]}, m")
        ax.set_title("from above (z toward you)" if view == "top" else "from the side (looking along +y)")
        ax.set_aspect("equal", adjustable="datalim")
        ax.grid(True, lw=0.3)
        ax.legend(loc="best", fontsize=7)
    f = pf.tangent_modes.frequency_hz
    fig.suptitle(f"rtctl platform: {title + ': ' if title else ''}{len(pf.names)} struts, payload {pf.mass_kg:g} kg, "
                 f"tangent modes {f[0]:.2f}-{f[-1]:.2f} Hz (base frame, m)")
    fig.tight_layout()
    out = Path(out)
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return out

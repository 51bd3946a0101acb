"""The trade-off figures of hil.campaign.tradeoff: each family a colour, each of its lines a
marker and line style, one marker per setting with 95 % CI bars in both directions and its
value written beside it (hollow markers: a reference family), the passive truck as a black
cross at (0, 0), and the Pareto front (hil.campaign.tradeoff.pareto_of: every point but the
references', the passive truck included) ringed and joined by its attainment staircase.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

from hil.campaign.spec import PASSIVE
from hil.campaign.tradeoff import FIGURES, Point

MARKERS = ("o", "s", "^", "D", "v", "P", "X", "*")
STYLES = ("-", "--", ":", "-.")


def _lines(points: Sequence[Point]) -> dict[str, dict[str, list[Point]]]:
    """family -> knob -> its points in spec order (the passive point left out)."""
    out: dict[str, dict[str, list[Point]]] = {}
    for p in points:
        if p.family != PASSIVE:
            out.setdefault(p.family, {}).setdefault(p.knob or "", []).append(p)
    return out


def _means(points: Sequence[Point], key: str) -> list[float]:
    """The points' mean changes of ``key`` (the caller left out the points without one)."""
    return [float(p.change[key].mean or 0.0) for p in points]


def _figure(points: Sequence[Point], front: Sequence[int], xkey: str, ykey: str, xlabel: str,
            ylabel: str, title: str) -> Any:
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(10.5, 6.5))
    for ci, (family, lines) in enumerate(_lines(points).items()):
        colour = f"C{ci % 10}"
        for li, (knob, pts) in enumerate(lines.items()):
            pts = [p for p in pts if p.change[xkey].mean is not None
                   and p.change[ykey].mean is not None]
            if not pts:
                continue
            xs, ys = _means(pts, xkey), _means(pts, ykey)
            ax.errorbar(xs, ys, xerr=[p.change[xkey].ci95 or 0.0 for p in pts],
                        yerr=[p.change[ykey].ci95 or 0.0 for p in pts],
                        fmt=MARKERS[li % len(MARKERS)], ls=STYLES[li % len(STYLES)],
                        color=colour, ms=5, lw=1.0, elinewidth=0.6, capsize=2, alpha=0.9,
                        mfc="none" if pts[0].reference else colour,
                        label=f"{family}: {knob.split('.', 1)[-1]}"
                        + (" (reference)" if pts[0].reference else ""))
            for p, x, y in zip(pts, xs, ys, strict=True):
                ax.annotate(f"{p.value:g}", (x, y), textcoords="offset points",
                            xytext=(3, 3), fontsize=6, color=colour)
    on = [points[i] for i in front]
    fx, fy = _means(on, xkey), _means(on, ykey)
    ax.plot(fx, fy, "k--", lw=0.9, drawstyle="steps-post", label="Pareto front (all but references)")
    ax.scatter(fx, fy, s=150, facecolors="none", edgecolors="k", linewidths=1.0)
    ax.scatter([0.0], [0.0], marker="x", s=60, color="k", zorder=5, label=PASSIVE)
    ax.axhline(0.0, color="0.8", lw=0.5, zorder=0)
    ax.axvline(0.0, color="0.8", lw=0.5, zorder=0)
    ax.set_title(f"{title}: mean % change vs passive (paired by seed), 95 % CI", fontsize=9)
    ax.set_xlabel(f"{xlabel}: % change vs passive")
    ax.set_ylabel(f"{ylabel}: % change vs passive")
    ax.grid(True, color="0.92", lw=0.5)
    ax.legend(fontsize=7, loc="center left", bbox_to_anchor=(1.01, 0.5))
    fig.tight_layout()
    return fig


def save_figures(points: Sequence[Point], fronts: dict[str, list[int]], outdir: Path,
                 title: str) -> list[Path]:
    """Write <stem>.png of every figure of FIGURES into outdir; returns the files."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    files = []
    for stem, xkey, ykey, xlabel, ylabel in FIGURES:
        fig = _figure(points, fronts[stem], xkey, ykey, xlabel, ylabel, title)
        path = outdir / f"{stem}.png"
        fig.savefig(path, dpi=110)
        plt.close(fig)
        files.append(path)
    return files

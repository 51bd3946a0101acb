"""The trade-off figures of hil.campaign.tradeoff: each family a colour, each of its lines a
marker and line style, one marker per setting with 95 % CI bars in both directions and its
value written beside it (hollow markers: a reference family), the passive truck as a black
cross at (0, 0), and the Pareto front (hil.campaign.tradeoff.pareto_of: every point but the
references', the passive truck included) ringed and joined by its attainment staircase.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

from hil.campaign.spec import PASSIVE

if TYPE_CHECKING:  # (hil.campaign.tradeoff imports this module to draw its figures)
    from hil.campaign.tradeoff import Point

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


def _draw(ax: Any, points: Sequence[Point], front: Sequence[int], xkey: str,
          ykey: str) -> None:
    """Every family's lines, the Pareto front and the passive truck into one axes."""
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
                            xytext=(3, 3), fontsize=6, color=colour, annotation_clip=True)
    on = [points[i] for i in front]
    fx, fy = _means(on, xkey), _means(on, ykey)
    ax.plot(fx, fy, "k--", lw=0.9, drawstyle="steps-post",
            label="Pareto front (all but references)")
    ax.scatter(fx, fy, s=150, facecolors="none", edgecolors="k", linewidths=1.0)
    ax.scatter([0.0], [0.0], marker="x", s=60, color="k", zorder=5, label=PASSIVE)
    ax.axhline(0.0, color="0.8", lw=0.5, zorder=0)
    ax.axvline(0.0, color="0.8", lw=0.5, zorder=0)
    ax.grid(True, color="0.92", lw=0.5)


def _zoom(points: Sequence[Point], xkey: str, ykey: str) -> tuple[tuple[float, float],
                                                                  tuple[float, float]] | None:
    """Axis limits around the candidates (the passive truck and every non-reference point,
    CI bars included), or None when no reference point lies outside them."""
    cand = [p for p in points if not p.reference and p.change[xkey].mean is not None
            and p.change[ykey].mean is not None]
    lims = []
    for key in (xkey, ykey):
        lo = min(float(p.change[key].mean or 0.0) - (p.change[key].ci95 or 0.0) for p in cand)
        hi = max(float(p.change[key].mean or 0.0) + (p.change[key].ci95 or 0.0) for p in cand)
        pad = 0.05 * (hi - lo or 1.0)
        lims.append((lo - pad, hi + pad))
    (x0, x1), (y0, y1) = lims
    outside = any(not (x0 <= float(p.change[xkey].mean or 0.0) <= x1
                       and y0 <= float(p.change[ykey].mean or 0.0) <= y1)
                  for p in points if p.reference and p.change[xkey].mean is not None
                  and p.change[ykey].mean is not None)
    return (lims[0], lims[1]) if outside else None


def _figure(points: Sequence[Point], front: Sequence[int], xkey: str, ykey: str, xlabel: str,
            ylabel: str, title: str) -> Any:
    """One panel; two (all points | the candidates enlarged) when a reference lies outside
    the candidates' range."""
    import matplotlib.pyplot as plt

    zoom = _zoom(points, xkey, ykey)
    if zoom is None:
        fig, ax = plt.subplots(figsize=(10.5, 6.5))
        axes = [ax]
    else:
        fig, axes = plt.subplots(1, 2, figsize=(16, 6.8), width_ratios=(1, 1.5))
    for ax in axes:
        _draw(ax, points, front, xkey, ykey)
        ax.set_xlabel(f"{xlabel}: % change vs passive")
        ax.set_ylabel(f"{ylabel}: % change vs passive")
    if zoom is not None:
        axes[0].set_title("all points", fontsize=9)
        axes[1].set_xlim(*zoom[0])
        axes[1].set_ylim(*zoom[1])
        axes[1].set_title("the semi-active candidates enlarged", fontsize=9)
    fig.suptitle(f"{title}: mean % change vs passive (paired by seed), 95 % CI", fontsize=10)
    axes[-1].legend(fontsize=7, loc="center left", bbox_to_anchor=(1.01, 0.5))
    fig.tight_layout()
    return fig


def save_figures(points: Sequence[Point], fronts: dict[str, list[int]], outdir: Path,
                 title: str, figures: Sequence[tuple[str, str, str, str, str]]) -> list[Path]:
    """Write <stem>.png of every figure (hil.campaign.tradeoff.FIGURES: stem, x key, y key,
    x label, y label) into outdir; returns the files."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    files = []
    for stem, xkey, ykey, xlabel, ylabel in figures:
        fig = _figure(points, fronts[stem], xkey, ykey, xlabel, ylabel, title)
        path = outdir / f"{stem}.png"
        fig.savefig(path, dpi=110)
        plt.close(fig)
        files.append(path)
    return files

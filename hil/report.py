"""Evaluation reports: thesis-style tables (Tables 4.1 / 4.2), the JSON object, and PNG plots.

Results layout (also the JSON printed by ``truck-hil simulate/evaluate --json``)::

    {"<scenario>": {"<controller>": {"metrics": {...}, "change_pct": {...}}}}

``passive`` (the passive reference truck) is always present; its change_pct is 0 everywhere
(None where its own value is zero). Over seeds (``evaluate --seeds``, hil.campaign.evaluate)
each entry also has ``change_pct_ci95`` and ``seeds``; the tables then print ``mean
±half-width``. ``truck-hil evaluate`` adds ``headroom_share_pct`` to every entry (over seeds
also ``headroom_share_pct_ci95``): the entry's share of the physical headroom, its az_w gain
over the active bound's (``ACTIVE_BOUND``, the ideal active actuator; ``headroom_share``),
None where the bound did not run on that load case. Plots follow Appendix A: spectra of the
weighted cab accelerations, cab pitch/roll and tyre forces (A.1-A.3, random road) and time segments
(A.4-A.18) of every load case, each controller overlaid on the passive truck.
"""

from __future__ import annotations

import json
import math
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from hil.metrics import change_pct, compute_metrics, psd, weighted_cab_acc, zero_tolerance
from plant.scenarios import SCENARIOS
from plant.trajectory import Trajectory

PASSIVE = "passive"
ACTIVE_BOUND = "active-lq"  # the physical upper bound (ideal active actuator, issue 17)
HEADROOM_METRIC = "az_w_rms"
DASH = "--"  # the thesis's dash: not applicable (reference is zero)

# (header, metric key, list index or None): thesis Table 4.1 columns tf1..tf4, x'', y'', z'',
# phi_c, theta_c, plus the yaw-rate deviation (Sec. 4.2.2 text) and, for MA, Delta_i max.
RMS_COLUMNS: tuple[tuple[str, str, int | None], ...] = (
    ("tf1", "tire_force_rms", 0), ("tf2", "tire_force_rms", 1),
    ("tf3", "tire_force_rms", 2), ("tf4", "tire_force_rms", 3),
    ("ax_w", "ax_w_rms", None), ("ay_w", "ay_w_rms", None), ("az_w", "az_w_rms", None),
    ("roll", "roll_rms", None), ("pitch", "pitch_rms", None), ("yawdev", "yaw_rate_dev_rms", None),
)
MA_COLUMNS: tuple[tuple[str, str, int | None], ...] = tuple(
    (h, k.replace("_rms", "_ma"), i) for h, k, i in RMS_COLUMNS) + (
    ("defl", "defl_ma_max", None),)
UNITS = {"tire_force": "N", "ax_w": "m/s2", "ay_w": "m/s2", "az_w": "m/s2", "roll": "rad",
         "pitch": "rad", "yaw_rate_dev": "rad/s", "defl": "m"}


# -- results -------------------------------------------------------------------------------------
def scenario_results(trajs: Mapping[str, Trajectory]) -> dict[str, dict[str, Any]]:
    """{controller: {"metrics", "change_pct"}} for the runs of one load case (needs 'passive')."""
    if PASSIVE not in trajs:
        raise ValueError(f"the passive reference run is missing (got {', '.join(trajs)})")
    metrics = {name: compute_metrics(tr) for name, tr in trajs.items()}
    return metrics_results(metrics)


def metrics_results(metrics: Mapping[str, dict[str, Any]]) -> dict[str, dict[str, Any]]:
    """Like scenario_results, from already computed metrics {controller: metrics}."""
    ref = metrics[PASSIVE]
    out = {PASSIVE: {"metrics": ref, "change_pct": change_pct(ref, ref)}}
    for name, m in metrics.items():
        if name != PASSIVE:
            out[name] = {"metrics": m, "change_pct": change_pct(m, ref)}
    return out


def headroom_share(change: Mapping[str, Any], bound: Mapping[str, Any]) -> float | None:
    """A controller's share of the headroom, %: its az_w gain over the active bound's, with
    gain = -change_pct of az_w RMS vs passive (so 100 = the bound, 0 = passive, < 0 = worse
    than passive). change, bound: change_pct dicts. None where a value is missing or the bound
    gains nothing (no headroom to share)."""
    c, b = change.get(HEADROOM_METRIC), bound.get(HEADROOM_METRIC)
    if c is None or b is None or not b < 0:
        return None
    return 100.0 * (float(c) / float(b)) + 0.0  # the bound itself exactly 100; -0.0 as 0.0


def add_headroom_shares(results: dict[str, dict[str, dict[str, Any]]]
                        ) -> dict[str, dict[str, dict[str, Any]]]:
    """Set ``headroom_share_pct`` on every entry of one-road results (in place; returned):
    headroom_share against the ACTIVE_BOUND entry of the same load case (None without one)."""
    for per in results.values():
        bound = per.get(ACTIVE_BOUND)
        for entry in per.values():
            entry["headroom_share_pct"] = (None if bound is None else
                                           headroom_share(entry["change_pct"],
                                                          bound["change_pct"]))
    return results


def _clean(obj: Any) -> Any:
    """JSON-safe copy: numpy scalars/arrays to Python, NaN/inf to None."""
    if isinstance(obj, Mapping):
        return {str(k): _clean(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple, np.ndarray)):
        return [_clean(v) for v in list(obj)]
    if isinstance(obj, (bool, np.bool_)):
        return bool(obj)
    if isinstance(obj, (int, np.integer)):
        return int(obj)
    if isinstance(obj, (float, np.floating)):
        v = float(obj)
        return v if math.isfinite(v) else None
    return obj


def to_json(results: Mapping[str, Any], indent: int | None = 2) -> str:
    """The results object as strict JSON (no NaN)."""
    return json.dumps(_clean(results), indent=indent, allow_nan=False)


# -- text tables ---------------------------------------------------------------------------------
def _cell(d: Mapping[str, Any], key: str, idx: int | None) -> Any:
    v = d.get(key)
    if v is None:
        return None
    return v[idx] if idx is not None else v


def _fmt_pct(v: Any) -> str:
    if v is None:
        return DASH
    return f"{v:+.1f}" if abs(v) < 1000 else f"{v:+.0f}"


def _fmt_change(entry: Mapping[str, Any], key: str, idx: int | None) -> str:
    """A % change cell: the value, with '±half-width' where the entry has a 95 % CI (over
    seeds: ``evaluate --seeds``) for it."""
    text = _fmt_pct(_cell(entry["change_pct"], key, idx))
    ci = _cell(entry.get("change_pct_ci95") or {}, key, idx)
    return text if ci is None else f"{text} ±{ci:.1f}"


def _fmt_count(v: Any, mean: bool) -> str:
    """A count (bump-stop contacts); a mean over seeds with :g."""
    if v is None or v == "":
        return ""
    return f"{v:g}" if mean else str(v)


def seeds_note(results: Mapping[str, Any]) -> str | None:
    """The line that says what the tables of a result over seeds hold (None: one road)."""
    seeds: list[Any] = []
    for per in results.values():
        for entry in per.values():
            seeds += [x for x in entry.get("seeds", []) if x is not None and x not in seeds]
    if not any("seeds" in e for per in results.values() for e in per.values()):
        return None
    if not seeds:
        return "--seeds: none of these load cases uses the seed (one run each, no interval)"
    return (f"Means over the random-road seeds {', '.join(str(x) for x in seeds)} "
            f"(n = {len(seeds)}; each run against the passive truck on its own seed); "
            "±: half-width of the 95 % t confidence interval of the mean; the other load cases "
            "are deterministic: one run, no interval")


def _fmt_abs(v: Any, key: str = "") -> str:
    """Absolute value; '~0' at or below the zero tolerance of change_pct (numerical zero)."""
    if v is None:
        return DASH
    if v == 0:
        return "0"
    if abs(v) <= zero_tolerance(key):
        return "~0"
    return f"{v:.3g}" if abs(v) >= 1e-3 else f"{v:.2e}"


def _ordered(names: Iterable[str]) -> list[str]:
    names = list(names)
    return [s for s in SCENARIOS if s in names] + [s for s in names if s not in SCENARIOS]


def _table(header: list[str], rows: list[list[str]]) -> str:
    widths = [max(len(r[i]) for r in [header, *rows]) for i in range(len(header))]
    lines = ["  ".join(c.rjust(w) if i else c.ljust(w) for i, (c, w) in
                       enumerate(zip(r, widths, strict=True))) for r in [header, *rows]]
    lines.insert(1, "-" * len(lines[0]))
    return "\n".join(lines)


def _entries(results: Mapping[str, Any], controller: str):
    """(load case, entry) of ``controller`` for every load case that has it, in table order."""
    for scen in _ordered(results):
        entry = results[scen].get(controller)
        if entry is not None:
            yield scen, entry


def format_change_table(results: Mapping[str, Any], controller: str, kind: str = "rms") -> str:
    """Thesis Table 4.1 (kind='rms') or 4.2 (kind='ma'): % change vs passive per load case."""
    cols = RMS_COLUMNS if kind == "rms" else MA_COLUMNS
    rows = [[scen] + [_fmt_change(entry, k, i) for _, k, i in cols]
            for scen, entry in _entries(results, controller)]
    title = (f"Percentage change in {'RMS' if kind == 'rms' else 'MA (maximum absolute)'} values, "
             f"{controller} vs passive ({DASH}: not applicable, passive value is zero)")
    return title + "\n" + _table(["Scenario"] + [h for h, _, _ in cols], rows)


def format_metrics_table(results: Mapping[str, Any], controller: str = PASSIVE,
                         kind: str = "rms") -> str:
    """Absolute metric values (SI) of one controller for every load case."""
    cols = RMS_COLUMNS if kind == "rms" else MA_COLUMNS
    rows = []
    for scen, entry in _entries(results, controller):
        m = entry["metrics"]
        rows.append([scen] + [_fmt_abs(_cell(m, k, i), k) for _, k, i in cols]
                    + [_fmt_abs(m.get("rattle_margin_min")),
                       _fmt_count(m.get("bumpstop_contacts", ""), "seeds" in entry)])
    units = " ".join(f"{k}={u}" for k, u in UNITS.items())
    title = (f"{'RMS' if kind == 'rms' else 'MA'} values, {controller} (SI: {units}; "
             "margin = min rattle-space margin m, stops = bump-stop contacts; ~0 = numerically 0)")
    return title + "\n" + _table(["Scenario"] + [h for h, _, _ in cols] + ["margin", "stops"],
                                 rows)


def format_comparison(results: Mapping[str, Any], kind: str = "rms") -> str:
    """All controllers side by side: per load case, passive absolute values then % changes."""
    cols = RMS_COLUMNS if kind == "rms" else MA_COLUMNS
    blocks = []
    for scen in _ordered(results):
        per = results[scen]
        rows = []
        if PASSIVE in per:
            rows.append([f"{PASSIVE} (abs)"]
                        + [_fmt_abs(_cell(per[PASSIVE]["metrics"], k, i), k) for _, k, i in cols])
        for name, entry in per.items():
            if name == PASSIVE:
                continue
            rows.append([f"{name} (%)"] + [_fmt_change(entry, k, i) for _, k, i in cols])
        header = ["Controller"] + [h for h, _, _ in cols]
        blocks.append(f"[{scen}] {kind.upper()}\n" + _table(header, rows))
    return "\n\n".join(blocks)


def format_headroom(results: Mapping[str, Any]) -> str | None:
    """Every controller's headroom share per load case (None when no entry has one): its az_w
    gain over the active bound's, %, '±half-width' over seeds."""
    if not any(e.get("headroom_share_pct") is not None
               for per in results.values() for e in per.values()):
        return None
    scenarios = _ordered(results)
    names: list[str] = []
    for scen in scenarios:
        names += [c for c in results[scen] if c not in names]
    rows = []
    for name in names:
        cells = []
        for scen in scenarios:
            entry = results[scen].get(name)
            share = None if entry is None else entry.get("headroom_share_pct")
            ci = None if entry is None else entry.get("headroom_share_pct_ci95")
            cells.append(_fmt_pct(share) if ci is None else f"{_fmt_pct(share)} ±{ci:.1f}")
        rows.append([name] + cells)
    title = (f"Share of the headroom, %: az_w gain over {ACTIVE_BOUND}'s (the ideal active "
             f"actuator; gain = -change of az_w RMS vs passive; 100 = the bound; {DASH}: the "
             "bound did not run or gains nothing)")
    return title + "\n" + _table(["Controller"] + scenarios, rows)


def format_report(results: Mapping[str, Any]) -> str:
    """The full text report: passive absolute tables, then Tables 4.1/4.2 per controller, the
    side-by-side comparison when more than one controller ran, and the headroom shares when
    the active bound ran."""
    controllers: list[str] = []
    for per in results.values():
        controllers += [c for c in per if c not in controllers]
    parts = [format_metrics_table(results, PASSIVE, "rms"), format_metrics_table(results, PASSIVE,
                                                                                 "ma")]
    others = [c for c in controllers if c != PASSIVE]
    for c in others:
        parts.append(format_change_table(results, c, "rms"))
        parts.append(format_change_table(results, c, "ma"))
    if len(others) > 1:
        parts.append(format_comparison(results, "rms"))
        parts.append(format_comparison(results, "ma"))
    headroom = format_headroom(results)
    if headroom:
        parts.append(headroom)
    note = seeds_note(results)
    return "\n\n".join(([note] if note else []) + parts) + "\n"



# -- the true state against the estimate (evaluate --estimator kalman|both) ----------------------
KEPT_METRICS = ("az_w_rms", "ax_w_rms")


def kept_pct(true: Mapping[str, Any], est: Mapping[str, Any]) -> dict[str, dict[str, Any]]:
    """{scenario: {controller: {metric: 100 x est change / true change}}} (KEPT_METRICS; None
    where a change is missing or the true one is zero)."""
    out: dict[str, dict[str, Any]] = {}
    for scen, per in est.items():
        for name, entry in per.items():
            if name == PASSIVE or name not in true.get(scen, {}):
                continue
            row = {}
            for m in KEPT_METRICS:
                c_est = entry["change_pct"].get(m)
                c_true = true[scen][name]["change_pct"].get(m)
                row[m] = (None if c_est is None or c_true is None or c_true == 0
                          else 100.0 * c_est / c_true)
            out.setdefault(scen, {})[name] = row
    return out


def format_side_by_side(true: Mapping[str, Any], est: Mapping[str, Any]) -> str:
    """One line per load case and controller: az_w, ax_w and the tyre forces' change against
    passive on the true state and on the estimate, and the share kept."""
    kept = kept_pct(true, est)

    def f(v: Any) -> str:
        if isinstance(v, list):
            return "/".join(f(x) for x in v)
        return "-" if v is None else f"{v:+.1f}"

    def ci(entry: Mapping[str, Any], key: str) -> str:
        c = entry.get("change_pct_ci95", {}).get(key) if "change_pct_ci95" in entry else None
        return "" if c is None or isinstance(c, list) else f" +-{c:.1f}"

    lines = ["", "True state (none) against the estimate (kalman): % change against passive; "
             "kept = estimate / true x 100", ""]
    head = (f"{'load case':<12} {'controller':<22} {'az_w true':>14} {'az_w est':>14} "
            f"{'kept':>5} {'ax_w true':>14} {'ax_w est':>14} {'kept':>5}  tyre true | est")
    lines += [head, "-" * len(head)]
    for scen, per in kept.items():
        for name, k in per.items():
            t, e = true[scen][name], est[scen][name]
            cells = []
            for m in KEPT_METRICS:
                cells += [f"{f(t['change_pct'].get(m)) + ci(t, m):>14}",
                          f"{f(e['change_pct'].get(m)) + ci(e, m):>14}",
                          f"{'-' if k[m] is None else format(k[m], '.0f'):>5}"]
            tyre = (f"{f(t['change_pct'].get('tire_force_rms'))} | "
                    f"{f(e['change_pct'].get('tire_force_rms'))}")
            lines.append(f"{scen:<12} {name:<22} {' '.join(cells)}  {tyre}")
    return "\n".join(lines) + "\n"


def format_estimation_error(results: Mapping[str, Any]) -> str:
    """One line per load case and controller: the estimate's error RMS / the true RMS per
    state group (mean over the group's states; t >= t_start)."""
    from hil.metrics import STATE_GROUPS

    groups = list(STATE_GROUPS)
    head = f"{'load case':<12} {'controller':<22} " + " ".join(f"{g[:12]:>12}" for g in groups)
    lines = ["", "Estimation error RMS / true RMS per state group (mean over its states)", "",
             head, "-" * len(head)]
    for scen, per in results.items():
        for name, entry in per.items():
            err = entry.get("estimation_error") or {}
            if not err:
                continue
            cells = []
            for g in groups:
                r = [x for x in err[g]["ratio"] if x == x]  # NaN: a state that never moved
                cells.append(f"{sum(r) / len(r):>12.3f}" if r else f"{'-':>12}")
            lines.append(f"{scen:<12} {name:<22} " + " ".join(cells))
    return "\n".join(lines) + "\n"

# -- plots ---------------------------------------------------------------------------------------
TIME_SEGMENTS: dict[str, tuple[float, float]] = {  # s, like the thesis's Appendix A windows
    "random-road": (43.0, 48.0), "bump-single": (5.5, 10.5), "bump-double": (5.5, 10.5),
    "braking": (5.0, 15.0), "steering": (5.0, 15.0),
}
WHEELS = ("Front, left", "Front, right", "Rear, left", "Rear, right")


def _fs(tr: Trajectory) -> float:
    return (tr.t.size - 1) / float(tr.t[-1] - tr.t[0])


def _decades(ax, n: int = 6) -> None:
    """Show the top n decades of a log-log spectrum (the filtered tail is of no interest)."""
    top = max((float(np.nanmax(line.get_ydata())) for line in ax.get_lines()), default=0.0)
    if top > 0 and np.isfinite(top):
        ax.set_ylim(top * 10.0**-n, top * 3.0)


def save_plots(trajs: Mapping[str, Trajectory], outdir: str | Path, scenario: str) -> list[Path]:
    """Write the PNG plots of one load case into outdir; returns the files written."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out = Path(outdir)
    out.mkdir(parents=True, exist_ok=True)
    names = [PASSIVE] + [n for n in trajs if n != PASSIVE] if PASSIVE in trajs else list(trajs)
    figs = _Figures(plt, out, scenario, trajs, names,
                    {n: weighted_cab_acc(trajs[n]) for n in names})
    win_len = {n: float(np.sum(trajs[n].window())) / _fs(trajs[n]) for n in names}
    if scenario == "random-road" or min(win_len.values()) >= 20.0:
        _spectra_plots(figs)
    _time_plots(figs)
    if scenario == "steering":
        _yaw_rate_plot(figs)
    return figs.files


CAB_ACC_LABELS = ("Long. acc (Wd)", "Lat. acc (Wd)", "Vert. acc (Wk)")


@dataclass
class _Figures:
    """What every plot of one load case shares: pyplot, where they go, the runs (passive
    first) and their weighted cab accelerations, and the files written so far."""

    plt: Any
    out: Path
    scenario: str
    trajs: Mapping[str, Trajectory]
    names: list[str]
    weighted: dict[str, np.ndarray]
    files: list[Path] = field(default_factory=list)

    def save(self, fig: Any, stem: str) -> None:
        path = self.out / f"{self.scenario}_{stem}.png"
        fig.tight_layout()
        fig.savefig(path, dpi=90)
        self.plt.close(fig)
        self.files.append(path)

    def save_column(self, fig: Any, axes: Any, xlabel: str, stem: str) -> None:
        """A column of axes: the x label under the last, the legend in the first; saved."""
        axes[-1].set_xlabel(xlabel)
        axes[0].legend()
        self.save(fig, stem)

    def segment(self, tr: Trajectory) -> np.ndarray:
        """The time segment shown in the time plots (the load case's, else the window)."""
        lo, hi = TIME_SEGMENTS.get(self.scenario, (tr.t_start, float(tr.t[-1])))
        sel = (tr.t >= lo) & (tr.t <= hi)
        return sel if np.any(sel) else tr.window()

    def spectrum(self, ax: Any, series: Mapping[str, np.ndarray], col: int | None, title: str,
                 ylabel: str) -> None:
        """One log-log PSD axis: every run's ``series`` (column ``col``) over its window."""
        for n in self.names:
            tr = self.trajs[n]
            win = tr.window()
            f, p = psd(series[n][win] if col is None else series[n][win, col], _fs(tr),
                       resolution=0.2)
            ax.loglog(f[1:], p[1:], label=n)
        ax.set_title(title)
        ax.set_ylabel(ylabel)
        ax.set_xlim(0.2, 50)
        _decades(ax)

    def time_series(self, ax: Any, series: Mapping[str, np.ndarray], col: int | None,
                    title: str, ylabel: str) -> None:
        """One time axis: every run's ``series`` (column ``col``) over its segment."""
        for n in self.names:
            sel = self.segment(self.trajs[n])
            ax.plot(self.trajs[n].t[sel], series[n][sel] if col is None else series[n][sel, col],
                    label=n, lw=0.8)
        ax.set_title(title)
        ax.set_ylabel(ylabel)

    def of(self, attr: str, degrees: bool = False) -> dict[str, np.ndarray]:
        """Every run's trajectory attribute ``attr`` (in degrees: an angle in rad)."""
        return {n: np.degrees(getattr(self.trajs[n], attr)) if degrees
                else getattr(self.trajs[n], attr) for n in self.names}


ATTITUDES = ("cab_pitch", "cab_roll")


def _spectra_plots(figs: _Figures) -> None:
    """PSDs of the weighted cab accelerations, the cab's attitude and the tyre forces."""
    fig, axes = figs.plt.subplots(3, 1, figsize=(7, 8))
    for i, ax in enumerate(axes):
        figs.spectrum(ax, figs.weighted, i, CAB_ACC_LABELS[i], "(m/s^2)^2/Hz")
    figs.save_column(fig, axes, "f (Hz)", "spectra_cab_acc")
    fig, axes = figs.plt.subplots(2, 1, figsize=(7, 6))
    for ax, attr, title in zip(axes, ATTITUDES, ("PSD cab pitch angle", "PSD cab roll angle"),
                               strict=True):
        figs.spectrum(ax, figs.of(attr, degrees=True), None, title, "deg^2/Hz")
    figs.save_column(fig, axes, "f (Hz)", "spectra_cab_attitude")
    fig, axes = figs.plt.subplots(2, 2, figsize=(9, 6))
    for j, ax in enumerate(axes.flat):
        figs.spectrum(ax, figs.of("tire_force_dyn"), j, WHEELS[j], "N^2/Hz")
        ax.set_xlabel("Frequency (Hz)")
    axes.flat[0].legend()
    figs.save(fig, "spectra_tire_force")


def _time_plots(figs: _Figures) -> None:
    """Time segments of the weighted cab accelerations, the cab's attitude, the tyre forces
    and the suspension deflections."""
    fig, axes = figs.plt.subplots(3, 1, figsize=(8, 8), sharex=True)
    for i, ax in enumerate(axes):
        figs.time_series(ax, figs.weighted, i, CAB_ACC_LABELS[i], "m/s^2")
    figs.save_column(fig, axes, "t (s)", "time_cab_acc")
    fig, axes = figs.plt.subplots(2, 1, figsize=(8, 6), sharex=True)
    for ax, attr, title in zip(axes, ATTITUDES, ("Cab pitch angle", "Cab roll angle"),
                               strict=True):
        figs.time_series(ax, figs.of(attr, degrees=True), None, title, "deg")
    figs.save_column(fig, axes, "t (s)", "time_cab_attitude")
    for attr, stem, unit in (("tire_force_dyn", "time_tire_force", "F (N)"),
                             ("susp_defl", "time_deflection", "y (m)")):
        fig, axes = figs.plt.subplots(2, 2, figsize=(9, 6), sharex=True)
        for j, ax in enumerate(axes.flat):
            figs.time_series(ax, figs.of(attr), j, WHEELS[j], unit)
            ax.set_xlabel("t (s)")
        axes.flat[0].legend()
        figs.save(fig, stem)


def _yaw_rate_plot(figs: _Figures) -> None:
    """The steering case: yaw rates against the ideal one (thesis Eq. 1.1) and their errors."""
    fig, axes = figs.plt.subplots(2, 1, figsize=(8, 6), sharex=True)
    for n in figs.names:
        tr = figs.trajs[n]
        sel = figs.segment(tr)
        axes[0].plot(tr.t[sel], tr.yaw_rate[sel], label=n, lw=0.8)
        axes[1].plot(tr.t[sel], (tr.yaw_rate - tr.yaw_rate_ideal)[sel], label=n, lw=0.8)
    tr = figs.trajs[figs.names[0]]
    sel = figs.segment(tr)
    axes[0].plot(tr.t[sel], tr.yaw_rate_ideal[sel], "k--", label="ideal (Eq. 1.1)", lw=0.8)
    axes[0].set_title("Yaw rates")
    axes[1].set_title("Yaw rate errors")
    for ax in axes:
        ax.set_ylabel("rad/s")
    axes[-1].set_xlabel("t (s)")
    axes[0].legend()
    figs.save(fig, "time_yaw_rate")

"""``truck-hil sweep`` through the campaign engine: the weight study of thesis Table 3.1.

    result = run_sweep([6.1, 10.1], solver="ipm", preset="thesis", seed=0)

``sweep_spec`` is the campaign: the MPC of ``preset`` (solver 'ipm': registry 'mpc', 'osqp':
'mpc-osqp') with only Q_zc_ddot (``Weights.cab_z_acc``) replaced, one setting per value, on one
random road, and its passive reference. ``sweep_result`` puts the rows into the layout that
``truck-hil sweep --json`` has always printed::

    {"scenario": "random-road", "road_class", "speed_kmh", "seed", "duration", "solver",
     "preset", "passive": {KEYS...}, "rows": [{"cab_z_acc", "metrics", "change_pct"}, ...]}

with ``duration`` the road's length after the settling (s) and the rows in the order of the
values (a repeated value repeats its row; it runs once).
"""

from __future__ import annotations

import math
import tempfile
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from hil.campaign.engine import CampaignResult, run_campaign
from hil.campaign.spec import Campaign, SpecError, campaign_from_dict
from hil.campaign.table import unflatten_metrics
from hil.metrics import METRIC_KEYS, change_pct

KEYS = ("tire_force_rms", "ax_w_rms", "ay_w_rms", "az_w_rms")
SOLVERS = {"ipm": "mpc", "osqp": "mpc-osqp"}


def sweep_spec(values: Sequence[float], solver: str = "ipm", preset: str = "thesis", *,
               params: str | None = None, design_params: str | None = None,
               road_class: str = "B", speed: float = 70.0, seed: int = 0,
               duration: float | None = None) -> dict[str, Any]:
    """The campaign spec of a sweep (SpecError naming ``--values`` or ``--solver``)."""
    bad = [v for v in values if not (math.isfinite(v) and v >= 0)]
    if not values or bad:
        raise SpecError(f"--values must be finite weights >= 0, got {bad or list(values)}")
    if solver not in SOLVERS:
        raise SpecError(f"--solver must be one of {', '.join(SOLVERS)}, got {solver!r}")
    return {"name": "sweep",
            "controllers": [{"name": SOLVERS[solver], "label": "mpc",
                             "options": {"preset": preset},
                             "weights": [{"cab_z_acc": float(v)} for v in dict.fromkeys(values)]}],
            "scenarios": ["random-road"], "seeds": [seed], "road_classes": [road_class],
            "speeds": [speed], "durations": [duration], "params": [params],
            "design_params": [design_params], "report": {"metrics": list(KEYS), "plots": False}}


def road_duration(campaign: Campaign) -> float:
    """Length (s) after the settling of the campaign's random road, as the load case builds it
    (ValueError for a road it cannot build)."""
    from hil.campaign.runner import params_of
    from hil.offline import PLANT_DT
    from plant.scenarios import build_scenario

    run = campaign.runs[0]
    exc = build_scenario(run.scenario, params_of(run.params), PLANT_DT,
                         road_class=run.road_class or "B", speed_kmh=run.speed,
                         seed=run.seed or 0, duration=run.duration)
    return float(exc.t[-1] - exc.t_start)


def sweep_result(campaign: Campaign, rows: Sequence[dict[str, Any]], values: Sequence[float],
                 *, solver: str, preset: str, duration: float) -> dict[str, Any]:
    """The sweep JSON layout (module docstring); RuntimeError naming a run that failed."""
    by_key = {r["key"]: r for r in rows}
    ref_run = next(r for r in campaign.runs if r.is_reference)
    for row in rows:
        if row.get("status") != "ok":
            raise RuntimeError(f"sweep run {row['label']} failed: {row['error']}")
    ref = unflatten_metrics(by_key[ref_run.key])
    by_value = {r.controller.weights["cab_z_acc"]: unflatten_metrics(by_key[r.key])
                for r in campaign.runs if not r.is_reference}
    out_rows = []
    for q in values:
        m = by_value[float(q)]
        ch = change_pct(m, ref)
        out_rows.append({"cab_z_acc": q, "metrics": {k: m[k] for k in KEYS},
                         "change_pct": {k: ch[k] for k in METRIC_KEYS if k in KEYS}})
    return {"scenario": "random-road", "road_class": ref_run.road_class,
            "speed_kmh": ref_run.speed, "seed": ref_run.seed, "duration": duration,
            "solver": solver, "preset": preset, "passive": {k: ref[k] for k in KEYS},
            "rows": out_rows}


def run_sweep(values: Sequence[float], solver: str = "ipm", preset: str = "thesis", *,
              scheduler: str | None = None, workers: int | None = None, progress: bool = True,
              **spec: Any) -> tuple[dict[str, Any], CampaignResult]:
    """The whole of ``truck-hil sweep``: (the JSON layout, the engine's result).

    spec: sweep_spec's keywords. SpecError or ValueError for bad input, before any run; the
    runs' table goes to a temporary directory.
    """
    campaign = campaign_from_dict(sweep_spec(values, solver, preset, **spec))
    duration = road_duration(campaign)
    with tempfile.TemporaryDirectory(prefix="truck-hil-sweep-") as tmp:
        res = run_campaign(campaign, Path(tmp), scheduler=scheduler, workers=workers,
                           progress=progress)
    return sweep_result(campaign, res.rows, values, solver=solver, preset=preset,
                        duration=duration), res

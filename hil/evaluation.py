"""The load cases of ``truck-hil simulate`` / ``evaluate`` on one road, run by the campaign engine.

    done = run_load_case("random-road", ["mpc", "skyhook"], params, design, road, ("none",))
    results = load_case_results(done["none"])     # {controller: {"metrics", "change_pct"}}

The runs are the campaign engine's (hil.campaign): evaluate's spec on the one seed
(hil.campaign.evaluate.evaluate_spec) gives the RunSpecs, and ``run_in_process`` runs them in
this process with the engine's own run function, keeping each run's Trajectory for the plots and
the estimation error. ``--seeds`` (hil.campaign.evaluate.run_evaluate) sends the same runs to a
Dask cluster. ``road`` is anything with evaluate's option attributes (an argparse Namespace):
seed, road_class, speed, duration, and optionally params and design_params (file paths).

With the estimate (``estimators`` holding 'kalman'), each controller also runs on the state
estimate from the sensor set (controller.estimation EstimatedStateSource, sensor noise seeded by
``road.seed`` on every load case, the filter designed on the design truck, else on the plant's).
``kept_pct`` (hil.report) compares the estimate's change against passive with the true
state's.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import replace
from typing import Any

from hil.campaign.runner import Backend, InProcessRun, RunInputError, real_backend, run_in_process
from hil.campaign.spec import PASSIVE, RunSpec, SpecError, campaign_from_dict
from hil.progress import Progress
from hil.report import KEPT_METRICS, kept_pct  # noqa: F401 - evaluate's names
from plant.params.loader import ParamsError, TruckParams


class BadInput(Exception):
    """Bad user input (a parameter file, an option, a controller): the CLI's exit 2."""


def backend() -> tuple[Backend, tuple[str, ...]]:
    """(the closed loop and controller factories the runs call, the controller names)."""
    from controller.registry import CONTROLLERS

    return real_backend(), tuple(CONTROLLERS)


def load_truck(params: str | None, design_params: str | None
               ) -> tuple[TruckParams, TruckParams | None]:
    """(plant params, design params or None) from the files (None: the loaded truck / the
    controllers' default); ParamsError -> BadInput."""
    from plant.params import load_params

    try:
        truck = load_params(params)
        design = load_params(design_params) if design_params else None
    except ParamsError as exc:
        raise BadInput(str(exc)) from exc
    return truck, design


def load_case_runs(scenario: str, controllers: Sequence[str], road: Any,
                   estimators: Sequence[str] = ("none",)) -> list[RunSpec]:
    """The passive truck, then every controller on the true state, then on the estimate (as
    ``estimators`` asks), on one load case and ``road``'s seed; BadInput for a bad option."""
    from hil.campaign.evaluate import evaluate_spec

    try:
        spec = evaluate_spec(list(controllers), [scenario], [road.seed],
                             params=getattr(road, "params", None),
                             design_params=getattr(road, "design_params", None),
                             road_class=road.road_class, speed=road.speed,
                             duration=road.duration, estimators=estimators)
        runs = campaign_from_dict(spec).runs
    except SpecError as exc:
        raise BadInput(str(exc)) from exc
    # evaluate seeds the sensors with --seed on every load case (a campaign: the road seed)
    runs = tuple(replace(r, sensor_seed=road.seed) if r.estimator == "kalman" else r
                 for r in runs)
    order = {"none": 1, "kalman": 2}
    return sorted(runs, key=lambda r: 0 if r.is_reference else order[r.estimator])


def run_load_case(scenario: str, controllers: Sequence[str], params: TruckParams,
                  design: TruckParams | None, road: Any, estimators: Sequence[str] = ("none",),
                  progress: Progress | None = None, be: Backend | None = None
                  ) -> dict[str, dict[str, InProcessRun]]:
    """Run load_case_runs in this process: {"none": {controller: run}, "kalman": {...}}; the
    passive truck under "none" always. params, design: the loaded truck of road.params /
    road.design_params. progress: one step per run. BadInput for a load case or a controller
    that refuses its inputs."""
    runs = load_case_runs(scenario, controllers, road, estimators)
    be = be or backend()[0]

    def label(run: RunSpec) -> str:
        tag = " (estimate)" if run.estimator == "kalman" else ""
        return f"{scenario} / {run.controller.name}{tag}"

    before: Callable[[RunSpec], None] | None = None
    after: Callable[[InProcessRun], None] | None = None
    if progress is not None:
        def before(run: RunSpec) -> None:
            progress.show(label(run))

        def after(done: InProcessRun) -> None:
            progress.step(label(done.run))
    try:
        done = run_in_process(runs, "evaluate", backend=be, params=params, design=design,
                              before=before, after=after)
    except RunInputError as exc:
        raise BadInput(str(exc)) from exc
    out: dict[str, dict[str, InProcessRun]] = {"none": {}}
    for d in done:
        out.setdefault(d.run.estimator, {})[d.run.controller.name] = d
    return out


def trajectories(done: dict[str, InProcessRun]) -> dict[str, Any]:
    """{controller: Trajectory} of run_load_case's runs on one state."""
    return {name: d.trajectory for name, d in done.items()}


def load_case_results(done: dict[str, InProcessRun]) -> dict[str, dict[str, Any]]:
    """{controller: {"metrics", "change_pct"}} (hil.report.metrics_results; needs the passive
    truck among the runs)."""
    from hil.report import metrics_results

    return metrics_results({name: d.metrics for name, d in done.items()})


def run_scenario(scenario: str, controllers: Sequence[str], params: TruckParams,
                 design: TruckParams | None, road: Any, progress: Progress | None = None,
                 be: Backend | None = None) -> dict[str, Any]:
    """The passive truck and every controller on the true state: {name: Trajectory}."""
    done = run_load_case(scenario, controllers, params, design, road, ("none",), progress, be)
    return trajectories(done["none"])


def evaluate_road(scenarios: Sequence[str], controllers: Sequence[str], params: TruckParams,
                  design: TruckParams | None, road: Any, estimators: Sequence[str] = ("none",),
                  progress: Progress | None = None, be: Backend | None = None,
                  on_trajectories: Callable[[str, str, dict[str, Any]], None] | None = None
                  ) -> dict[str, dict[str, dict[str, Any]]]:
    """The whole of plain ``truck-hil evaluate``: every load case on ``road``, one after
    another: {estimator: {scenario: {controller: entry}}}, each entry evaluate's ("metrics",
    "change_pct", "headroom_share_pct"; on the estimate also "estimation_error"); the
    passive truck (true state) in each. on_trajectories(scenario, estimator, {controller:
    Trajectory}) after each load case and state (the plots), before its trajectories go."""
    from hil.report import add_headroom_shares

    out: dict[str, dict[str, dict[str, Any]]] = {e: {} for e in estimators}
    for scen in scenarios:
        done = run_load_case(scen, controllers, params, design, road, estimators, progress, be)
        true = done["none"]  # the passive truck always, the controllers with "none"
        for est in estimators:
            runs = true if est == "none" else {PASSIVE: true[PASSIVE], **done.get(est, {})}
            trajs = trajectories(runs)
            out[est][scen] = load_case_results(runs)
            if est == "kalman":
                add_estimation_error(out[est][scen], trajs)
            if on_trajectories is not None:
                on_trajectories(scen, est, trajs)
    for res in out.values():
        add_headroom_shares(res)
    return out


def add_estimation_error(results: dict[str, Any], trajs: dict[str, Any]) -> dict[str, Any]:
    """Set ``estimation_error`` (hil.metrics.estimation_error: per state group, error RMS,
    true RMS and their ratio) on every estimated run's entry (in place; returned)."""
    from hil.metrics import estimation_error

    for name, tr in trajs.items():
        if name != PASSIVE and name in results:
            results[name]["estimation_error"] = estimation_error(tr.extra, tr.t_start)
    return results

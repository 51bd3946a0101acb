"""``truck-hil evaluate``: the five load cases of thesis Section 4.1, tables like Tables 4.1-4.2.

    truck-hil evaluate [--controller NAME[,NAME...]|all] [--params FILE] [--design-params FILE]
        [--json] [--plots DIR] [--scenarios random-road bump-single ...]
        [--seeds 0-9 [--workers N | --scheduler tcp://HOST:8786] [--out DIR]]
        [--estimator none|kalman|both]

Every load case runs the passive reference truck plus the chosen controller(s) ('all' = every
name in controller.registry.CONTROLLERS). A progress bar goes to stderr; stdout carries the text
tables or, with --json, one JSON object {"<scenario>": {"<controller>": {...}}}.

--seeds runs the random road on each seed through the campaign engine (hil/campaign, Dask: a
LocalCluster with one worker process per core, or --scheduler), each controller paired with the
passive truck on its own seed; the tables give the mean and ±95 % CI over the seeds, the JSON
keeps "metrics" and "change_pct" as means and adds "change_pct_ci95" (half-widths) and "seeds".
Without --seeds the one road of --seed runs on the same engine in this process
(hil/evaluation.py: the engine's runs, their trajectories kept for --plots and the estimation
error).

Reference rows: active-lq (the ideal active actuator, run on plant dampers="active" because the
controller declares it) is the physical bound; every entry gets "headroom_share_pct", its az_w
gain over active-lq's in % (with --seeds the mean over seeds and "headroom_share_pct_ci95"),
None when active-lq did not run (it does with --controller all or e.g. mpc,active-lq), and the
text report ends with a table of the shares.

--estimator: what state every controller sees. none (default): the plant's true 22 states, the
output as it always was. kalman: the estimate from the sensor set (plant/params/sensors.yaml)
by controller/estimation (EstimatedStateSource: sensor noise and biases seeded by the road
seed; the filter designed on --design-params, else on --params); same layout. both: each
controller on both, the JSON {"none": <layout>, "kalman": <layout>, "kept_pct": {"<scenario>":
{"<controller>": {"az_w_rms", "ax_w_rms"}}}} (kept_pct: 100 x the estimate's change against
passive over the true state's; None where the true change is 0 or missing), the text report
both reports and a side-by-side table. With --seeds the means over seeds.
"""

from __future__ import annotations

import argparse
import sys
from typing import Any

from hil.commands import simulate as sim
from hil.commands.simulate import (
    PASSIVE,
    CommandError,
    Progress,
    add_common_arguments,
    emit,
    guarded,
    load_truck,
    plots,
)
from hil.evaluation import (  # noqa: F401 - evaluate's library names, importable here
    KEPT_METRICS,
    add_estimation_error,
    evaluate_road,
    kept_pct,
)
from hil.report import format_estimation_error, format_side_by_side
from plant.scenarios import SCENARIOS

ESTIMATOR_CHOICES = ("none", "kalman", "both")


def _controllers(name: str) -> list[str]:
    """--controller: a name, 'all', or names separated by commas (e.g. mpc,active-lq: a
    controller beside the active bound for its headroom share); passive is always run."""
    _, _, known, _ = sim._backend()
    out: list[str] = []
    for part in name.split(","):
        part = part.strip()
        if part == "all":
            out += [c for c in known if c != PASSIVE]
        elif part in known:
            out += [part] if part != PASSIVE else []
        elif part != PASSIVE:
            raise CommandError(f"unknown controller {part!r}; valid: all, {', '.join(known)}")
    return list(dict.fromkeys(out))


def _over_seeds(args: argparse.Namespace, controllers: list[str], scenarios: list[str]) -> int:
    from hil.campaign import SpecError
    from hil.campaign.engine import check_engine_options
    from hil.campaign.evaluate import parse_seed_args, run_evaluate

    if args.plots:
        raise CommandError("--plots draws one road's time series; with --seeds use "
                           "--seed N --plots DIR for that road, or truck-hil campaign's "
                           "trade-off plots")
    try:
        check_engine_options(args.scheduler, args.workers)
        seeds = parse_seed_args(args.seeds)
    except (ValueError, SpecError) as exc:
        raise CommandError(str(exc)) from exc
    try:
        results, res = run_evaluate(
            controllers, scenarios, seeds, out=args.out, scheduler=args.scheduler,
            workers=args.workers, params=args.params, design_params=args.design_params,
            road_class=args.road_class, speed=args.speed, duration=args.duration,
            estimators=_estimators(args))
    except SpecError as exc:
        raise CommandError(str(exc)) from exc
    if args.estimator == "both":
        _emit_both(results["none"], results["kalman"], args)
    else:
        emit(results, args)
    for row in res.rows:
        if row.get("status") != "ok":
            print(f"truck-hil evaluate: {row['scenario']} / {row['label']} seed {row['seed']} "
                  f"failed: {row['error']}", file=sys.stderr)
    return 0 if res.failed == 0 else 1


def _evaluate(args: argparse.Namespace) -> int:
    params, design = load_truck(args)
    controllers = _controllers(args.controller)
    scenarios = list(dict.fromkeys(args.scenarios))  # keep order, drop repeats
    if args.seeds is not None:
        return _over_seeds(args, controllers, scenarios)
    if args.workers is not None or args.scheduler is not None or args.out is not None:
        raise CommandError("--workers, --scheduler and --out go with --seeds (the campaign "
                           "engine)")
    ests = _estimators(args)
    progress = Progress(len(scenarios) * (1 + len(ests) * len(controllers)))

    def plot(scenario: str, estimator: str, trajs: dict[str, Any]) -> None:
        if estimator == ests[0]:  # the state whose report is printed first
            plots(trajs, scenario, args.plots, progress)

    by_est = evaluate_road(scenarios, controllers, params, design, args, ests, progress,
                           sim.backend(), plot)
    if args.estimator == "both":
        _emit_both(by_est["none"], by_est["kalman"], args)
    else:
        emit(by_est[ests[0]], args)
    if "kalman" in ests and not args.json:
        sys.stdout.write(format_estimation_error(by_est["kalman"]))
    return 0


def _estimators(args: argparse.Namespace) -> list[str]:
    return ["none", "kalman"] if args.estimator == "both" else [args.estimator]


def _emit_both(true: dict[str, Any], est: dict[str, Any], args: argparse.Namespace) -> None:
    from hil.report import format_report, to_json

    if args.json:
        sys.stdout.write(to_json({"none": true, "kalman": est, "kept_pct": kept_pct(true, est)})
                         + "\n")
    else:
        sys.stdout.write("== true state (--estimator none) ==\n" + format_report(true)
                         + "\n== estimated state (--estimator kalman) ==\n" + format_report(est)
                         + format_side_by_side(true, est))
    sys.stdout.flush()


def add_engine_arguments(p: argparse.ArgumentParser) -> None:
    """--workers and --scheduler: where the campaign engine runs (docs/campaign.md)."""
    p.add_argument("--workers", type=int, default=None, metavar="N",
                   help="worker processes of the engine's LocalCluster (default: one per core)")
    p.add_argument("--scheduler", metavar="ADDRESS",
                   help="an existing Dask scheduler, e.g. tcp://HOST:8786 (default: a "
                        "LocalCluster on 127.0.0.1)")


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("evaluate", help="run all load cases and print Tables 4.1/4.2",
                       description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--controller", default="all",
                   help="controller name, names separated by commas (mpc,active-lq), or "
                        "'all' for every registered one (default all)")
    p.add_argument("--scenarios", nargs="+", default=list(SCENARIOS), choices=SCENARIOS,
                   metavar="NAME", help=f"load cases (default all: {', '.join(SCENARIOS)})")
    add_common_arguments(p)
    p.add_argument("--seeds", nargs="+", metavar="SEEDS",
                   help="random-road seeds, ints or ranges A-B (e.g. 0-9): mean and 95 %% CI "
                        "over them, run on the campaign engine (default: the one --seed, "
                        "in this process)")
    add_engine_arguments(p)
    p.add_argument("--estimator", choices=ESTIMATOR_CHOICES, default="none",
                   help="the state the controllers see: none = the plant's true states "
                        "(default), kalman = the estimate from the sensors, both = side by side")
    p.add_argument("--out", metavar="DIR",
                   help="with --seeds: keep the runs' Parquet table in DIR (runs already there "
                        "are not run again; default: a temporary directory)")
    p.set_defaults(func=guarded(_evaluate))

"""``truck-hil simulate``: one load case, one controller, against the passive reference truck.

    truck-hil simulate --scenario random-road --controller passive [--params FILE]
        [--design-params FILE] [--json] [--plots DIR] [--road-class B --speed 70 --seed 0]

The passive reference (passive dampers fitted, controller 'passive') always runs too, so that
change_pct can be computed. The runs are the campaign engine's, in this process
(hil/evaluation.py). Text tables (or, with --json, one JSON object) go to stdout;
progress and messages go to stderr. Exit codes: 0 ok, 2 bad input (parameter file, option).
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

from hil import evaluation
from hil.campaign.runner import DT_CTRL, TAU_C, Backend  # noqa: F401 - the commands' names
from hil.evaluation import BadInput
from hil.progress import Progress
from plant.params.loader import TruckParams
from plant.road import ROAD_CLASSES
from plant.scenarios import SCENARIOS
from plant.trajectory import Trajectory

PASSIVE = "passive"
CommandError = BadInput  # bad user input: printed on stderr, exit code 2


def _backend() -> tuple[Callable[..., Trajectory], Callable[..., Any], Sequence[str], float]:
    """(run_closed_loop, make_controller, CONTROLLERS, dt): what the runs call (tests put a
    fake here) and the plant's sample interval."""
    from hil.offline import PLANT_DT

    be, names = evaluation.backend()
    return be.run_closed_loop, be.make_controller, names, PLANT_DT


def backend() -> Backend:
    """_backend's closed loop and factories for the engine's runs (hil.evaluation)."""
    run_closed_loop, make_controller, _, _ = _backend()
    return Backend(run_closed_loop, make_controller)


def add_common_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--params", metavar="FILE", help="truck parameter YAML (default: loaded truck)")
    p.add_argument("--design-params", metavar="FILE",
                   help="parameter YAML for the controller's design model "
                        "(default: the loaded truck, the controllers' own default)")
    p.add_argument("--json", action="store_true", help="print one JSON object on stdout")
    p.add_argument("--plots", metavar="DIR", help="write PNG spectra and time segments into DIR")
    p.add_argument("--road-class", default="B", type=str.upper, choices=ROAD_CLASSES,
                   help="ISO 8608 class of the random road (default B)")
    p.add_argument("--speed", type=float, default=70.0, help="speed in km/h (default 70)")
    p.add_argument("--seed", type=int, default=0, help="random-road seed (default 0)")
    p.add_argument("--duration", type=float, default=None,
                   help="seconds after the 5 s settling (default: the load case's own)")


def load_truck(args: argparse.Namespace) -> tuple[TruckParams, TruckParams | None]:
    """(plant params, design params or None) of --params / --design-params."""
    return evaluation.load_truck(args.params, args.design_params)


def run_scenario(scenario: str, controllers: Sequence[str], params: TruckParams,
                 design: TruckParams | None, args: argparse.Namespace,
                 progress: Progress | None = None) -> dict[str, Trajectory]:
    """The passive truck and every controller on one load case, on the campaign engine in
    this process (hil.evaluation.run_scenario): {name: Trajectory}."""
    return evaluation.run_scenario(scenario, controllers, params, design, args, progress,
                                   backend())


def emit(results: dict[str, Any], args: argparse.Namespace) -> None:
    from hil.report import format_report, to_json

    if args.json:
        sys.stdout.write(to_json(results) + "\n")
    else:
        sys.stdout.write(format_report(results))
    sys.stdout.flush()


def plots(trajs: dict[str, Trajectory], scenario: str, outdir: str | None,
          progress: Progress | None = None) -> None:
    if not outdir:
        return
    from hil.report import save_plots

    files = save_plots(trajs, Path(outdir), scenario)
    message = f"wrote {len(files)} plots for {scenario} into {outdir}"
    if progress is not None and progress.done < progress.total:
        progress.note(message)
    else:
        print(message, file=sys.stderr)


def guarded(func: Callable[[argparse.Namespace], int]) -> Callable[[argparse.Namespace], int]:
    """Map CommandError to exit 2 and a missing backend to exit 1, message on stderr."""

    def wrapper(args: argparse.Namespace) -> int:
        try:
            return func(args)
        except CommandError as exc:
            print(f"truck-hil {args.command}: error: {exc}", file=sys.stderr)
            return 2
        except RuntimeError as exc:
            print(f"truck-hil {args.command}: {exc}", file=sys.stderr)
            return 1

    return wrapper


def _simulate(args: argparse.Namespace) -> int:
    from hil.report import scenario_results

    params, design = load_truck(args)
    controllers = [args.controller]
    if args.controller != PASSIVE:
        _, _, known, _ = _backend()
        if args.controller not in known:
            raise CommandError(f"unknown controller {args.controller!r}; "
                               f"valid: {', '.join(known)}")
    progress = Progress(1 + (args.controller != PASSIVE))
    trajs = run_scenario(args.scenario, controllers, params, design, args, progress)
    results = {args.scenario: scenario_results(trajs)}
    emit(results, args)
    plots(trajs, args.scenario, args.plots)
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("simulate", help="run one load case offline against the passive truck",
                       description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--scenario", default="random-road", choices=SCENARIOS,
                   help="load case (default random-road)")
    p.add_argument("--controller", default=PASSIVE, help="controller name (default passive)")
    add_common_arguments(p)
    p.set_defaults(func=guarded(_simulate))

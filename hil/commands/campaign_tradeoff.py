"""``truck-hil campaign tradeoff``: the trade-off figures from one spec (docs/tradeoff.md).

    truck-hil campaign tradeoff --out docs/img [--spec examples/tradeoff/tradeoff.yaml]
        [--cache out/tradeoff/VERSION] [--seeds 0-4] [--duration S] [--quick]
        [--workers N | --scheduler tcp://HOST:8786] [--rerun] [--json] [--no-progress]

The word ``tradeoff`` in place of SPEC.yaml selects this mode of ``truck-hil campaign`` (a
spec file of that name: ``./tradeoff``). Runs are kept in --cache (Parquet, one row a run; by
default one folder per ``git describe``, since the engine keys a run by its inputs, not by the
code) and not run again; written into --out: tradeoff_az_tyre.png, tradeoff_az_ax.png,
tradeoff_points.json, tradeoff_points.csv. stdout: one line a point (or the points JSON);
families whose controller is not registered are named on stderr. No ``register``: the
campaign command (hil/commands/campaign.py) adds these options and dispatches here.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from hil.commands.simulate import CommandError

MODE = "tradeoff"
ROOT = Path(__file__).resolve().parents[2]
DEFAULT_SPEC = ROOT / "examples" / "tradeoff" / "tradeoff.yaml"
CACHE_ROOT = Path("out") / "tradeoff"  # default cache: CACHE_ROOT / <git describe>
OPTIONS = ("tradeoff_spec", "cache", "seeds", "duration", "quick")


def add_tradeoff_arguments(p: argparse.ArgumentParser) -> None:
    """The options of ``truck-hil campaign tradeoff`` (refused with a spec file)."""
    g = p.add_argument_group("truck-hil campaign tradeoff (docs/tradeoff.md)")
    g.add_argument("--spec", dest="tradeoff_spec", metavar="FILE", default=None,
                   help=f"trade-off spec (default {DEFAULT_SPEC.relative_to(ROOT)})")
    g.add_argument("--cache", metavar="DIR", default=None,
                   help=f"results table of the runs, reused (default {CACHE_ROOT}/VERSION, "
                        f"VERSION the checkout's git describe)")
    g.add_argument("--seeds", nargs="+", metavar="SEEDS", default=None,
                   help="random-road seeds, ints or ranges A-B (default: the spec's)")
    g.add_argument("--duration", type=float, default=None,
                   help="s after the 5 s settling (default: the spec's)")
    g.add_argument("--quick", action="store_true", default=None,
                   help="the spec's quick block: fewer seeds and values, a short road")


def refuse_tradeoff_options(args: argparse.Namespace) -> None:
    """CommandError when a trade-off option comes with a campaign spec file."""
    given = [o for o in OPTIONS if getattr(args, o, None) is not None]
    if given:
        flags = ", ".join("--" + ("spec" if o == "tradeoff_spec" else o) for o in given)
        raise CommandError(f"{flags}: only with 'truck-hil campaign {MODE}', not with a "
                           f"spec file ({args.spec})")


def run_tradeoff_command(args: argparse.Namespace) -> int:
    """Parse the trade-off options, run the study, print the points."""
    import json

    from hil.campaign import SpecError
    from hil.campaign.engine import check_engine_options, project_version
    from hil.campaign.evaluate import parse_seed_args
    from hil.campaign.tradeoff import (
        format_points,
        load_tradeoff_spec,
        point_json,
        run_tradeoff,
        with_overrides,
    )

    try:
        check_engine_options(args.scheduler, args.workers)
        spec = load_tradeoff_spec(args.tradeoff_spec or DEFAULT_SPEC)
        seeds = None if args.seeds is None else parse_seed_args(args.seeds)
        spec = with_overrides(spec, seeds=seeds, duration=args.duration,
                              quick=bool(args.quick))
    except ValueError as err:  # SpecError included
        raise CommandError(str(err)) from err
    try:
        cache = args.cache or CACHE_ROOT / project_version()
        result = run_tradeoff(spec, args.out, cache=cache,
                              scheduler=args.scheduler, workers=args.workers,
                              rerun=args.rerun, progress=not args.no_progress)
    except SpecError as err:  # from the plan, before any run
        raise CommandError(str(err)) from err
    for msg in result.skipped:
        sys.stderr.write(msg + "\n")
    if args.json:
        sys.stdout.write(json.dumps({"points": [point_json(p, result.pareto, i) for i, p
                                                in enumerate(result.points)],
                                     "skipped": result.skipped, "failed": result.failed,
                                     "files": [str(f) for f in result.files]},
                                    allow_nan=False) + "\n")
    else:
        sys.stdout.write(format_points(result))
        sys.stdout.write(f"{result.ran} runs ran, {result.cached} from the cache, "
                         f"{len(result.failed)} failed, {result.wall_time_s:.1f} s; wrote "
                         f"{', '.join(str(f) for f in result.files)}\n")
    return 0 if not result.failed else 1

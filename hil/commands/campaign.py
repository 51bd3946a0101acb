"""``truck-hil campaign``: a study of many runs from a YAML spec, on Dask (docs/campaign.md).

    truck-hil campaign SPEC.yaml --out DIR [--scheduler tcp://HOST:8786] [--workers N]
        [--rerun] [--json] [--no-progress]

The spec is validated before any run (exit 2 and a message naming the key). Runs already in
DIR/runs/ are skipped unless --rerun. Default cluster: a LocalCluster on 127.0.0.1 with one
worker process per core. stdout: the summary tables (mean % change vs passive with 95 % CI over
seeds) or, with --json, the summary object; the progress bar goes to stderr. Written into DIR:
runs/*.parquet (one row a run), summary.json, summary.txt, tradeoff_*.png.

    truck-hil campaign tradeoff --out docs/img [--seeds 0-4] [--quick] ...

runs the trade-off study of examples/tradeoff/tradeoff.yaml instead
(hil/commands/campaign_tradeoff.py, docs/tradeoff.md).
"""

from __future__ import annotations

import argparse
import json
import re
import sys
from pathlib import Path

from hil.commands.campaign_tradeoff import (
    MODE,
    add_tradeoff_arguments,
    refuse_tradeoff_options,
    run_tradeoff_command,
)
from hil.commands.simulate import CommandError, guarded


def _campaign(args: argparse.Namespace) -> int:
    from hil.campaign import SpecError, load_campaign, run_and_report

    if args.spec == MODE:
        return run_tradeoff_command(args)
    refuse_tradeoff_options(args)
    if args.workers is not None and args.workers < 1:
        raise CommandError(f"--workers must be >= 1, got {args.workers}")
    if args.scheduler is not None:
        if args.workers is not None:
            raise CommandError("--workers is for the LocalCluster; an existing cluster has its "
                               "own workers (--scheduler)")
        if not re.fullmatch(r"(tcp|tls|inproc|ucx)://\S+", args.scheduler):
            raise CommandError(f"--scheduler must be an address like tcp://HOST:8786, got "
                               f"{args.scheduler!r}")
    try:
        campaign = load_campaign(args.spec)
    except SpecError as exc:
        raise CommandError(f"{args.spec}: {exc}") from exc
    summary = run_and_report(campaign, args.out, scheduler=args.scheduler,
                             workers=args.workers, rerun=args.rerun,
                             progress=not args.no_progress)
    if args.json:
        sys.stdout.write(json.dumps(summary, allow_nan=False) + "\n")
    else:
        sys.stdout.write((Path(args.out) / "summary.txt").read_text())
        sys.stdout.write(f"{summary['runs']} runs ({summary['ran']} ran, {summary['skipped']} "
                         f"already done, {summary['failed']} failed) in "
                         f"{summary['wall_time_s']:.1f} s on {summary['workers']} worker(s); "
                         f"table: {summary['table']}\n")
    return 0 if summary["failed"] == 0 else 1


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("campaign", help="run a study of many simulations from a YAML spec on Dask",
                       description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("spec", metavar="SPEC.yaml",
                   help=f"campaign spec (docs/campaign.md), or '{MODE}' (docs/tradeoff.md)")
    p.add_argument("--out", required=True, metavar="DIR", help="results directory")
    p.add_argument("--scheduler", metavar="ADDRESS",
                   help="existing Dask scheduler, e.g. tcp://HOST:8786 (default: a LocalCluster)")
    p.add_argument("--workers", type=int, default=None,
                   help="LocalCluster worker processes (default: one per core)")
    p.add_argument("--rerun", action="store_true", help="run again the runs already in DIR")
    p.add_argument("--no-progress", action="store_true", help="no progress bar on stderr")
    p.add_argument("--json", action="store_true", help="print the summary as one JSON object")
    add_tradeoff_arguments(p)
    p.set_defaults(func=guarded(_campaign))

"""The MPC's own objective along plant runs, as the table of docs/control.md ("The MPC's own
objective evaluated on the plant"): J over the 21 design-model outputs and J with the
ISO-filtered b-pillar terms (controller.mpc.objective.iso_terms), per controller, on one random
road.

    python -m hil.objective_table [--duration 15] [--seed 0] [--controllers mpc skyhook ...]
"""

from __future__ import annotations

import argparse
import sys

from controller.mpc.settings import TUNED_WEIGHTS
from plant.params import load_params


def main(argv: list[str] | None = None) -> int:
    from controller.registry import make_controller
    from hil.offline import PLANT_DT
    from hil.tuning import mpc_objective_on_plant
    from plant.scenarios import build_scenario

    ap = argparse.ArgumentParser(prog="python -m hil.objective_table", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--duration", type=float, default=15.0, help="s of random road after t_start")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--controllers", nargs="+",
                    default=["passive", "skyhook", "hybrid", "clipped-lq", "sh-add", "mpc"])
    args = ap.parse_args(argv)
    params = load_params()
    exc = build_scenario("random-road", params, PLANT_DT, seed=args.seed, duration=args.duration)
    sys.stdout.write("| controller | J (21 outputs) | J (with ISO terms) |\n|---|---|---|\n")
    for name in args.controllers:
        j0, j1 = (mpc_objective_on_plant(params, exc, make_controller(name, params),
                                         weights=TUNED_WEIGHTS, iso=iso) for iso in (False, True))
        sys.stdout.write(f"| {name} | {j0:.2f} | {j1:.2f} |\n")
        sys.stdout.flush()
    return 0


if __name__ == "__main__":
    sys.exit(main())

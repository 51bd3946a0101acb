"""Fair tuning of the baseline controllers: one objective, one road, one search for all.

Rule (docs/baselines.md, "How the baselines were tuned"):

* load case: the random road (ISO 8608 class B, 70 km/h) of plant/scenarios.py, short runs
  (``duration`` s after the 5 s settling, default 20 s) on tuning seeds that differ from the
  evaluation seed (evaluate/simulate use seed 0; we tune on seeds 1 and 2);
* objective: minimise the ISO 2631-1 Wk-weighted vertical cab acceleration RMS (az_w_rms, mean
  over the seeds) subject to (a) the mean front tyre-force RMS not worse than the passive truck's
  by more than ``tyre_tol`` (default 0 %) and (b) no more bump-stop contacts than the passive
  truck. If no candidate of a grid is feasible, the one with the smallest front tyre-force
  excess wins (and is reported as infeasible);
* search: a fixed grid of each controller's main gain(s), the same number of plant runs per
  candidate, the same plant, damper, delay (tau_c, dbc/timing.py) and controller period (5 ms).

Pure evaluation and selection functions; ``python -m hil.tuning`` runs the grids and prints
one JSON record per controller (progress on stderr). Tuning never runs in the tests.

:func:`mpc_objective_on_plant` is the second yardstick (reported, not tuned on): the MPC's own
stage cost (Eq. 3.7-3.9, Table B.1 weights) averaged over the controller samples of a plant run.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field, replace
from itertools import product
from typing import Any

import numpy as np

from controller.base import Controller
from dbc.timing import ACTUATION_DELAY, CYCLE
from hil.metrics import compute_metrics
from hil.offline import PLANT_DT, run_closed_loop
from plant.params import TruckParams, load_params
from plant.scenarios import build_scenario

TUNING_SEEDS = (1, 2)
TUNING_DURATION = 20.0  # s after t_start
DT_CTRL = CYCLE
TAU_C = ACTUATION_DELAY


def _builders() -> dict[str, Callable[..., Controller]]:
    """name -> builder(params, **knobs) mapping the tuning knobs onto constructor arguments."""
    from controller.baselines.clipped_lq import ClippedLqController
    from controller.baselines.groundhook import GroundhookController
    from controller.baselines.hybrid import HybridController
    from controller.baselines.sh_add import ShAddController
    from controller.baselines.skyhook import SkyhookController
    from controller.mpc.settings import Weights

    def sky(p: TruckParams, ratio: float, cp: float) -> Controller:
        c = SkyhookController(p)
        c.c_sky, c.c_p = ratio * c.b_pass, cp * c.b_pass
        return c

    def gnd(p: TruckParams, ratio: float, cp: float) -> Controller:
        c = GroundhookController(p)
        c.c_gnd, c.c_p = ratio * c.b_pass, cp * c.b_pass
        return c

    def hyb(p: TruckParams, ratio: float, alpha: float, cp: float) -> Controller:
        c = HybridController(p, alpha=alpha)
        c.gain, c.c_p = ratio * c.b_pass, cp * c.b_pass
        return c

    def lq(p: TruckParams, rho: float, q_zacc: float = 18.0, lag: float = 0.0) -> Controller:
        return ClippedLqController(p, rho=rho, weights=replace(Weights(), cab_z_acc=q_zacc),
                                   damper_lag=bool(lag))

    def shadd(p: TruckParams, f_cross: float, c_high_frac: float, lag: float = 0.0) -> Controller:
        c_high = c_high_frac * p.dampers.c_max
        return ShAddController(p, alpha=2 * np.pi * f_cross, c_high=c_high,
                               acc_source="model-lag" if lag else "model")

    return {"skyhook": sky, "groundhook": gnd, "hybrid": hyb, "clipped-lq": lq, "sh-add": shadd}


# The grids of the main gains: ratio = gain / passive damping (15 kNs/m), cp = parallel passive
# damping / passive damping, f_cross = alpha / 2 pi in Hz, c_high_frac = c_high / region c_max.
# The grids reach past every optimum found so far, so none sits on an edge (q_zacc: clipped
# LQ's Q_zc_ddot, the MPC's own Table 3.1 knob, 18 = Table B.1; lag: 1 = the design model with
# the damper-lag state; for SH-ADD: the acceleration predicted with the lag-estimated applied
# force, acc_source="model-lag"). The tuning history is in docs/baselines.md.
GRIDS: dict[str, dict[str, tuple[float, ...]]] = {
    "skyhook": {"ratio": (2.0, 3.0, 4.0, 6.0, 8.0, 12.0), "cp": (0.0, 0.2, 0.4)},
    "groundhook": {"ratio": (1.0, 2.0, 3.0, 4.0, 6.0, 8.0, 12.0),
                   "cp": (0.0, 0.2, 0.4, 0.67, 1.0, 1.5)},
    "hybrid": {"ratio": (3.0, 4.0, 6.0, 8.0), "alpha": (0.5, 0.7, 0.9), "cp": (0.0, 0.2, 0.4)},
    "clipped-lq": {"rho": (0.35, 0.5, 0.6, 0.7, 0.85, 1.0, 1.4), "q_zacc": (2.0, 4.0, 6.1, 18.0),
                   "lag": (0.0, 1.0)},
    "sh-add": {"f_cross": (1.0, 1.5, 2.0, 3.0, 4.0, 6.0, 8.0, 12.0, 20.0),
               "c_high_frac": (0.6, 1.0), "lag": (0.0, 1.0)},
}


@dataclass
class Record:
    """Seed-averaged metrics of one candidate (knobs) on the tuning runs."""

    knobs: dict[str, float]
    az_w_rms: float  # m/s^2
    ax_w_rms: float  # m/s^2
    tyre_front_rms: float  # N, mean of FL, FR
    tyre_rear_rms: float  # N, mean of RL, RR
    bumpstop_contacts: int
    feasible: bool = False
    tyre_front_excess_pct: float = 0.0


@dataclass
class TuningResult:
    controller: str
    best: Record
    passive: Record
    records: list[Record] = field(default_factory=list)
    seeds: tuple[int, ...] = TUNING_SEEDS
    duration: float = TUNING_DURATION
    tyre_tol_pct: float = 0.0


def summarise(metrics: Sequence[dict[str, Any]], knobs: dict[str, float]) -> Record:
    """Average the metrics of several runs (one per seed) into a Record."""
    tf = np.array([m["tire_force_rms"] for m in metrics], dtype=float)
    return Record(knobs=dict(knobs),
                  az_w_rms=float(np.mean([m["az_w_rms"] for m in metrics])),
                  ax_w_rms=float(np.mean([m["ax_w_rms"] for m in metrics])),
                  tyre_front_rms=float(np.mean(tf[:, :2])),
                  tyre_rear_rms=float(np.mean(tf[:, 2:])),
                  bumpstop_contacts=int(sum(m["bumpstop_contacts"] for m in metrics)))


def select(records: Sequence[Record], passive: Record, tyre_tol_pct: float = 0.0) -> Record:
    """The tuning rule (module docstring): marks feasibility on every record, returns the best."""
    if not records:
        raise ValueError("select: no candidates")
    for r in records:
        r.tyre_front_excess_pct = 100.0 * (r.tyre_front_rms / passive.tyre_front_rms - 1.0)
        r.feasible = (r.tyre_front_excess_pct <= tyre_tol_pct
                      and r.bumpstop_contacts <= passive.bumpstop_contacts)
    feasible = [r for r in records if r.feasible]
    if feasible:
        return min(feasible, key=lambda r: r.az_w_rms)
    return min(records, key=lambda r: (r.tyre_front_excess_pct, r.az_w_rms))


def run_candidate(params: TruckParams, make: Callable[[], Controller] | None,
                  seeds: Sequence[int], duration: float) -> list[dict[str, Any]]:
    """Metrics of one controller (None: the passive truck) on each tuning seed."""
    out = []
    for seed in seeds:
        exc = build_scenario("random-road", params, PLANT_DT, seed=seed, duration=duration)
        if make is None:
            tr = run_closed_loop(params, exc, None, dampers="passive")
        else:
            tr = run_closed_loop(params, exc, make(), dt_ctrl=DT_CTRL, tau_c=TAU_C)
        out.append(compute_metrics(tr))
    return out


def tune(name: str, params: TruckParams, *, grid: dict[str, Sequence[float]] | None = None,
         seeds: Sequence[int] = TUNING_SEEDS, duration: float = TUNING_DURATION,
         tyre_tol_pct: float = 0.0, passive: Record | None = None,
         progress: Callable[[str], None] | None = None) -> TuningResult:
    """Grid-search controller ``name`` under the tuning rule."""
    builders = _builders()
    if name not in builders:
        raise ValueError(f"tune: unknown baseline {name!r} (known: {', '.join(builders)})")
    space: dict[str, Sequence[float]] = dict(grid) if grid else dict(GRIDS[name])
    if passive is None:
        passive = summarise(run_candidate(params, None, seeds, duration), {})
    keys = list(space)
    records = []
    build = builders[name]
    for values in product(*(space[k] for k in keys)):
        knobs = dict(zip(keys, (float(v) for v in values), strict=True))

        def make(kn: dict[str, float] = knobs) -> Controller:
            return build(params, **kn)

        metrics = run_candidate(params, make, seeds, duration)
        records.append(summarise(metrics, knobs))
        if progress is not None:
            progress(f"{name} {knobs}")
    best = select(records, passive, tyre_tol_pct)
    return TuningResult(name, best, passive, records, tuple(seeds), duration, tyre_tol_pct)


class RecordingController:
    """Wraps a controller and keeps the measured states it was given (for the objective)."""

    def __init__(self, inner: Controller) -> None:
        self.inner = inner
        self.name = inner.name
        self.states: list[np.ndarray] = []

    def reset(self) -> None:
        self.states = []
        self.inner.reset()

    def command(self, meas: Any) -> np.ndarray:
        self.states.append(np.array(meas.x, dtype=float))
        return self.inner.command(meas)


def mpc_stage_cost(states: np.ndarray, forces: np.ndarray, tyre_forces: np.ndarray,
                   design: TruckParams | None = None, weights: Any = None) -> np.ndarray:
    """Per-sample MPC stage cost y^T Q_y^2 y + u^T Q_u^2 u (normalised, Eq. 3.7-3.9).

    states (n, 22) measured, forces (n, 4) N applied, tyre_forces (n, 4) N the plant's dynamic
    tyre forces (the design model's tyre rows need the road, which the MPC does not see, so the
    plant's own values replace them). Other outputs: y = C x + D u of the design model's
    semi-active system (accelerations are the model's, from the measured state and force).
    """
    from controller.design_model import Y_TIRE, build_design_model
    from controller.mpc.settings import Weights

    model = build_design_model(design if design is not None else load_params())
    sys = model.relative(cb=0.0)
    w = (weights or Weights())
    y = states @ sys.C.T + forces @ sys.D.T
    y[:, Y_TIRE] = tyre_forces
    yn = y / model.maxima.outputs()
    un = forces / model.maxima.u
    qy = w.outputs() ** 2
    return np.sum(qy * yn**2, axis=1) + w.u**2 * np.sum(un**2, axis=1)


def mpc_objective_on_plant(params: TruckParams, excitation: Any, controller: Controller,
                           design: TruckParams | None = None, weights: Any = None,
                           iso: bool = False) -> float:
    """Mean MPC stage cost over the controller samples at t >= t_start of a closed-loop run.

    weights: controller.mpc.settings.Weights (default Table B.1). ``iso``: add the
    ISO-filtered b-pillar terms (Weights.iso_outputs; controller.mpc.objective.iso_terms, the
    filter fits of the prediction run over the measured states); without them only the 21
    design-model outputs are scored.
    """
    rec = RecordingController(controller)
    tr = run_closed_loop(params, excitation, rec, dt_ctrl=DT_CTRL, tau_c=TAU_C)
    tc = np.asarray(tr.extra["controller_t"], dtype=float)
    X = np.asarray(rec.states)
    F = np.column_stack([np.interp(tc, tr.t, tr.damper_force[:, i]) for i in range(4)])
    TF = np.column_stack([np.interp(tc, tr.t, tr.tire_force_dyn[:, i]) for i in range(4)])
    cost = mpc_stage_cost(X, F, TF, design, weights)
    if iso:
        from controller.mpc.objective import iso_terms
        from controller.mpc.settings import Weights

        cost = cost + iso_terms(X, F, DT_CTRL, weights or Weights(), design)
    win = tc >= tr.t_start
    return float(np.mean(cost[win]))


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m hil.tuning", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--controller", nargs="+", default=list(GRIDS), choices=list(GRIDS))
    ap.add_argument("--params", metavar="FILE", help="truck parameter YAML (default loaded)")
    ap.add_argument("--duration", type=float, default=TUNING_DURATION)
    ap.add_argument("--seeds", type=int, nargs="+", default=list(TUNING_SEEDS))
    ap.add_argument("--tyre-tol", type=float, default=0.0, help="allowed front tyre excess, %%")
    args = ap.parse_args(argv)
    from hil.progress import Progress

    params = load_params(args.params)
    total = 1 + sum(int(np.prod([len(v) for v in GRIDS[c].values()])) for c in args.controller)
    bar = Progress(total)
    bar.show("passive")
    passive = summarise(run_candidate(params, None, args.seeds, args.duration), {})
    bar.step("passive")
    results = {}
    for name in args.controller:
        res = tune(name, params, seeds=args.seeds, duration=args.duration,
                   tyre_tol_pct=args.tyre_tol, passive=passive, progress=bar.step)
        results[name] = asdict(res)
    sys.stdout.write(json.dumps(results, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())

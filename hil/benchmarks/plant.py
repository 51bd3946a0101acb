"""Plant speed: the 50 s random road (+5 s settling) with the passive truck, as realtime factor.

Each repetition is one full ``run_closed_loop(params, excitation, None, dampers='passive')``
(plant construction, RK4 integration, every Trajectory output), timed with perf_counter on the
same excitation. Reported: wall time p50/p99/max over ``--repeats`` runs, the realtime factor
(simulated seconds / p50 wall seconds; requirement >= 20), and two baselines measured in the
same process: the same run integrated stage by stage (``simulate(affine=False)``: four
derivative evaluations per RK4 step, what any semi-active run pays), as a speed ratio, and the
cost of one derivative evaluation (p50 over ``--evals`` calls at a random-road state).
Optionally (``--closed-loop``) the same road with the semi-active dampers and the
PassiveController in the loop.
"""

from __future__ import annotations

import argparse
import os
import platform
import time

import numpy as np

from controller.simple import PassiveController
from hil.offline import run_closed_loop
from hil.stats import percentiles
from plant.params import load_params
from plant.scenarios import build_scenario
from plant.truck import DT, TruckPlant


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--repeats", type=int, default=5, help="timed runs (default 5)")
    parser.add_argument("--evals", type=int, default=20000,
                        help="derivative evaluations for the baseline (default 20000)")
    parser.add_argument("--params", default=None, help="truck parameter YAML (default: loaded)")
    parser.add_argument("--closed-loop", action="store_true",
                        help="also time the semi-active truck with the PassiveController")


def _stats(x: list[float]) -> dict:
    """The percentile schema (hil.stats.percentiles) in the unit of ``x``."""
    return percentiles(x)


def run(args: argparse.Namespace) -> dict:
    repeats = max(1, int(getattr(args, "repeats", 5)))
    n_evals = max(100, int(getattr(args, "evals", 20000)))
    params = load_params(getattr(args, "params", None))
    exc = build_scenario("random-road", params, DT)
    simulated = float(exc.duration)
    walls = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        tr = run_closed_loop(params, exc, None, dampers="passive")
        walls.append(time.perf_counter() - t0)
    assert tr.t.shape == exc.t.shape
    # Baseline: one derivative evaluation at a state taken from the run.
    plant = TruckPlant(params, "passive")
    raw = plant.simulate(exc)
    f = plant._derivative_fn(lateral=False, braking=False)
    rows = raw.rows
    k = len(rows) // 2
    s = raw.states[k].copy()
    e = rows[k]
    for _ in range(200):
        f(s, e)
    block = 100
    per_eval = []
    clock = time.perf_counter
    for _ in range(max(1, n_evals // block)):
        t0 = clock()
        for _ in range(block):
            f(s, e)
        per_eval.append((clock() - t0) / block)
    ev = _stats(per_eval)
    stagewise = []
    for _ in range(min(3, repeats)):
        t0 = time.perf_counter()
        plant.trajectory(exc, plant.simulate(exc, affine=False))
        stagewise.append(time.perf_counter() - t0)
    sw = _stats(stagewise)
    evals_per_run = 4 * ((len(exc.t) - 1) // 2) + 4 * ((len(exc.t) - 1) % 2)
    wall = _stats(walls)
    report: dict = {
        "date": time.strftime("%Y-%m-%d %H:%M"),
        "machine": f"{platform.machine()} {platform.processor() or ''} "
                   f"({os.cpu_count()} cpu)".strip(),
        "python": platform.python_version(), "numpy": np.__version__,
        "scenario": "random-road", "simulated_s": simulated, "output_rate_hz": 1.0 / DT,
        "rk4_step_s": 2 * DT, "wall_s": wall, "realtime_factor": simulated / wall["p50"],
        "realtime_factor_worst": simulated / wall["max"],
        "derivative_eval_us": {k2: (v * 1e6 if k2 != "n" else v) for k2, v in ev.items()},
        "evals_per_run": evals_per_run,
        "stagewise_wall_s": sw, "speedup_vs_stagewise": sw["p50"] / wall["p50"],
        "stagewise_realtime_factor": simulated / sw["p50"],
        "stagewise_over_model_ratio": sw["p50"] / (evals_per_run * ev["p50"]),
        "load_average": list(os.getloadavg()),
    }
    if getattr(args, "closed_loop", False):
        ctrl = PassiveController.from_params(params)
        cl = []
        for _ in range(repeats):
            t0 = time.perf_counter()
            run_closed_loop(params, exc, ctrl)
            cl.append(time.perf_counter() - t0)
        report["closed_loop_wall_s"] = _stats(cl)
        report["closed_loop_realtime_factor"] = simulated / report["closed_loop_wall_s"]["p50"]
    return report


def format_report(r: dict) -> str:
    w, e = r["wall_s"], r["derivative_eval_us"]
    lines = [
        f"plant benchmark ({r['date']}, {r['machine']}, Python {r['python']}, numpy {r['numpy']},"
        f" load {r['load_average'][0]:.2f})",
        f"random road {r['simulated_s']:.1f} s simulated, passive truck, RK4 step "
        f"{r['rk4_step_s'] * 1e3:.2f} ms, output {r['output_rate_hz']:.0f} Hz",
        f"wall per run   p50 {w['p50']:.3f} s  p99 {w['p99']:.3f} s  max {w['max']:.3f} s"
        f"  ({w['n']} runs)",
        f"realtime factor {r['realtime_factor']:.1f}x (worst run {r['realtime_factor_worst']:.1f}x;"
        " requirement >= 20x)",
        f"baseline 1, stage-by-stage RK4: p50 {r['stagewise_wall_s']['p50']:.3f} s "
        f"({r['stagewise_realtime_factor']:.1f}x realtime); closed-form steps are "
        f"{r['speedup_vs_stagewise']:.1f}x faster",
        f"baseline 2, one derivative evaluation p50 {e['p50']:.2f} us p99 {e['p99']:.2f} us; "
        f"stage-by-stage run / ({r['evals_per_run']} evaluations) = "
        f"{r['stagewise_over_model_ratio']:.2f}",
    ]
    if "closed_loop_realtime_factor" in r:
        c = r["closed_loop_wall_s"]
        lines.append(f"closed loop (semi-active + PassiveController): p50 {c['p50']:.3f} s, "
                     f"realtime factor {r['closed_loop_realtime_factor']:.1f}x")
    return "\n".join(lines)

"""Per-cycle time of the generated C state estimator beside the Python OnlineEstimator.

One closed-loop random-road run (ISO 8608 class B, 70 km/h, sh-add on the estimate) through
EstimatedStateSource: every cycle the Python ``OnlineEstimator.update`` and the C
``tsc_est_update`` (through ctypes, controller/codegen/ctypes_estimator.py) get the same sensor
readings and command, each timed with perf_counter around its own call (the order alternates
each cycle). The readings are then replayed through a native harness
(controller/codegen/bench_est_main.c, same -O2 build, clock_gettime around each call) for the C
time without the ctypes/numpy call overhead, and its estimates are compared with Python's.
Ratios are Python / C. On a shared machine read p99/max with the load.
"""

from __future__ import annotations

import argparse
import os
import tempfile
from pathlib import Path

import numpy as np

from controller.codegen.build import build
from controller.codegen.ctypes_estimator import CEstimator, PairedEstimator
from controller.codegen.emitter import emit_estimator
from controller.codegen.export import export_estimator
from hil.benchmarks.c_controller import _summary, finish, run_harness, table
from hil.benchmarks.c_controller import add_arguments as add_arguments  # same options

HARNESS = Path(__file__).resolve().parents[2] / "controller" / "codegen" / "bench_est_main.c"


def _native(out: Path, readings: np.ndarray, forces: np.ndarray) -> tuple[np.ndarray, ...]:
    n = readings.shape[0]
    t = run_harness(out, HARNESS, "tsc_est", {"readings.bin": readings.astype("<f8"),
                                              "forces.bin": forces.astype("<f8")}, n)
    return t[:n], t[n:].reshape(n, -1)


def run(args: argparse.Namespace) -> dict:
    from controller.estimation.source import EstimatedStateSource
    from controller.registry import make_controller
    from hil.offline import PLANT_DT, run_closed_loop
    from plant.params import load_params
    from plant.scenarios import build_scenario

    params = load_params()
    duration = getattr(args, "duration", 10.0)
    seed = getattr(args, "seed", 0)
    exc = build_scenario("random-road", params, PLANT_DT, duration=duration, seed=seed,
                         t_start=getattr(args, "t_start", 5.0))
    load0 = os.getloadavg()
    with tempfile.TemporaryDirectory(prefix="tsc_est_bench_") as tmp:
        out = Path(tmp)
        src = EstimatedStateSource(params, seed=seed)
        emit_estimator(export_estimator(src.estimator), out)
        pair = PairedEstimator(src.estimator, CEstimator(build(out)))
        src.estimator = pair  # type: ignore[assignment]
        run_closed_loop(params, exc, make_controller("sh-add", params), state_source=src)
        readings = np.array([i[0] for i in pair.inputs])
        forces = np.array([i[1] for i in pair.inputs])
        t_native, x_native = _native(out, readings, forces)
    x_py = np.array([r[0] for r in pair.rows])
    x_c = np.array([r[1] for r in pair.rows])
    rep: dict = {"python": _summary(pair.t_py), "c_ctypes": _summary(pair.t_c),
                 "c_native_update": _summary(t_native)}
    rep["_meta"] = finish(rep, load0, duration,
                          max_abs_estimate_diff=float(np.max(np.abs(x_c - x_py))),
                          max_abs_estimate_diff_native=float(np.max(np.abs(x_native - x_py))))
    return rep


def format_report(report: dict) -> str:
    meta = report.get("_meta", {})
    labels = {"python": "python (online)", "c_ctypes": "C via ctypes",
              "c_native_update": "C tsc_est_update"}
    lines = table(report, "C estimator vs Python OnlineEstimator per cycle, closed-loop random "
                  "road, same run", "estimator", labels, 18)
    lines.append(f"(native = the same readings replayed through a C harness, "
                 f"{meta.get('cflags')}; largest |x_C - x_Py| in the run "
                 f"{meta.get('max_abs_estimate_diff', float('nan')):.1e} via ctypes, "
                 f"{meta.get('max_abs_estimate_diff_native', float('nan')):.1e} native)")
    return "\n".join(lines)

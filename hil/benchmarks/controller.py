"""Per-cycle MPC controller time (state in, four forces out) in a closed-loop random-road run.

Each controller runs the same load case (hil.offline.run_closed_loop on the truck plant, ISO 8608
class B at 70 km/h); every ``command()`` call is timed with perf_counter around the call only
(the plant is not timed). The passive controller is measured in the same run as the baseline,
and the ratios are against it. ``mpc-ref`` is the interior-point MPC on the straightforward
first implementation of the QP build and Algorithm 2 (controller/mpc/reference.py, the same
answers bit for bit). Besides its own closed-loop run, it is timed in *lockstep* with ``mpc``:
one more run in which every measurement goes to both (the order alternating cycle by cycle,
the plant driven by ``mpc``), so that both see the same machine load; the speed-up ratios
(reference time / mpc time) come from that run, and ``max_rel`` there checks that the two
returned the same forces on every cycle (the reference shares the precomputed matrices of the
mpc controller in that run, so neither evicts the other's from the cache). In the same way
``mpc-osqp-old`` (the OSQP path with the settings before its iteration budget: eps 1e-3, 200
iterations per solve, one problem with the rattle-space slots) is timed in lockstep with
``mpc-osqp``; there the force difference (p50/p99/max N) measures what the budget costs in
accuracy. ``mpc-c`` (the
generated C) is skipped, with the reason in ``_meta.skipped``, when it cannot be built. Times
on a shared machine include preemption by other processes: read p99/max together with the load
average printed in the report, and the thread CPU time.
"""

from __future__ import annotations

import argparse
import gc
import os
import platform
import subprocess
import time
from datetime import UTC, datetime
from typing import Any

import numpy as np

from controller.mpc.controller import MpcController
from controller.mpc.osqp_solver import OsqpSolver
from controller.mpc.reference import ReferenceFormulation, reference_controller
from controller.registry import C_CONTROLLERS, make_controller
from hil.stats import unit_stats
from plant.params import TruckParams, load_params
from plant.state import Measurement

SOLVERS = ("mpc", "mpc-osqp", "mpc-c", "mpc-ref", "mpc-osqp-old")
BASELINE = "passive"
REFERENCE = "mpc-ref"  # bench-only: the unoptimised interior-point path, for the speed-up
OSQP_OLD = "mpc-osqp-old"  # bench-only: the OSQP path with the settings before the budget
OSQP_OLD_SETTINGS = dict(eps=1e-3, max_iter=200, max_iter_cycle=400, split_rattle=False)
# (fast, baseline) pairs timed in lockstep when both are requested
PAIRS = (("mpc", REFERENCE), ("mpc-osqp", OSQP_OLD))


def osqp_old_controller(params: TruckParams) -> MpcController:
    """``mpc-osqp`` with the OSQP settings before the iteration budget and the split problem
    (eps 1e-3, 200 iterations per solve, so up to 400 per cycle; one OSQP problem with the
    rattle-space slots for every cycle): the baseline of the OSQP path's before/after ratios."""
    ctrl = MpcController(params, solver="osqp")
    ctrl.solver = OsqpSolver(ctrl.formulation, **OSQP_OLD_SETTINGS)  # type: ignore[arg-type]
    ctrl.name = OSQP_OLD
    return ctrl


def _make(name: str, params: TruckParams):
    if name == REFERENCE:
        return reference_controller(params)
    if name == OSQP_OLD:
        return osqp_old_controller(params)
    return make_controller(name, params)


class _Timed:
    """Wraps a Controller and records the wall time of each command() call."""

    def __init__(self, inner) -> None:
        self.inner = inner
        self.name = inner.name
        self.times: list[float] = []
        self.cpu: list[float] = []
        self.commands: list[np.ndarray] = []

    def reset(self) -> None:
        self.inner.reset()
        self.times.clear()
        self.cpu.clear()
        self.commands.clear()

    def command(self, meas: Measurement) -> np.ndarray:
        c0 = time.thread_time()
        t0 = time.perf_counter()
        u = self.inner.command(meas)
        t1 = time.perf_counter()
        self.cpu.append(time.thread_time() - c0)
        self.times.append(t1 - t0)
        self.commands.append(u)
        return u


class _Lockstep:
    """Two timed controllers on the same measurements, the call order alternating per cycle;
    returns the first one's command."""

    name = "lockstep"

    def __init__(self, a: _Timed, b: _Timed) -> None:
        self.a, self.b = a, b
        self.k = 0

    def reset(self) -> None:
        self.a.reset()
        self.b.reset()
        self.k = 0

    def command(self, meas: Measurement) -> np.ndarray:
        self.k += 1
        if self.k % 2:
            u = self.a.command(meas)
            self.b.command(meas)
        else:
            self.b.command(meas)
            u = self.a.command(meas)
        return u


def _split_timers(ctrl) -> dict[str, list[float]]:
    """Record the thread CPU time of the QP build and of the solver inside an MpcController's
    command() (wraps the two bound methods on the instances; benchmark only)."""
    rec: dict[str, list[float]] = {"qp": [], "solve": []}

    def timed(fn, key):
        def call(*a, **k):
            c0 = time.thread_time()
            out = fn(*a, **k)
            rec[key].append(time.thread_time() - c0)
            return out
        return call

    ctrl.formulation.qp = timed(ctrl.formulation.qp, "qp")
    ctrl.solver.solve = timed(ctrl.solver.solve, "solve")
    return rec


def _timing(ctrl: _Timed) -> dict:
    entry = _summary(np.array(ctrl.times))
    cpu = _summary(np.array(ctrl.cpu))  # thread CPU time: excludes preemption
    entry.update({"cpu_p50_ms": cpu["p50_ms"], "cpu_p99_ms": cpu["p99_ms"],
                  "cpu_max_ms": cpu["max_ms"]})
    return entry


def _run(params, exc, ctrl, gc_off: bool) -> float:
    """Closed-loop run; wall time, s."""
    from hil.offline import run_closed_loop

    if gc_off:
        gc.collect()
        gc.disable()
    try:
        t0 = time.perf_counter()
        run_closed_loop(params, exc, ctrl)
        return time.perf_counter() - t0
    finally:
        if gc_off:
            gc.enable()


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--duration", type=float, default=10.0,
                        help="random-road seconds after the 5 s settling (default 10: 3000 cycles)")
    parser.add_argument("--solvers", default=",".join(SOLVERS),
                        help=f"comma-separated controller names (default {','.join(SOLVERS)})")
    parser.add_argument("--gc-off", action="store_true",
                        help="disable the garbage collector during the runs (as a daemon would)")
    parser.add_argument("--seed", type=int, default=0, help="road seed")


def _summary(times: np.ndarray) -> dict[str, Any]:
    """The percentile schema (hil.stats.unit_stats, ms) of per-cycle times in s, with the mean
    and the cycle count."""
    ms = np.asarray(times) * 1e3
    return {**unit_stats(times, "ms", 1e3), "mean_ms": float(ms.mean()), "cycles": int(ms.size)}


def _lock_key(fast_name: str, base_name: str) -> str:
    return f"_lockstep_{fast_name}_vs_{base_name}"


def _lockstep(params, exc, fast_name: str, base_name: str, report: dict, gc_off: bool) -> dict:
    """Both controllers on the same measurements, alternating order (the plant driven by the
    first): their times (and, for the MPCs, the QP build / solver split) under the same load,
    the ratios base / fast, and how far their forces differ (N, and relative)."""
    if base_name == REFERENCE:
        fast_ctrl, ref_ctrl = MpcController(params), reference_controller(params)  # = "mpc"
        ref_ctrl.formulation = ReferenceFormulation(fast_ctrl.formulation)  # shared matrices
    else:
        fast_ctrl, ref_ctrl = _make(fast_name, params), _make(base_name, params)
    split = {fast_name: _split_timers(fast_ctrl), base_name: _split_timers(ref_ctrl)}
    fast, ref = _Timed(fast_ctrl), _Timed(ref_ctrl)
    _run(params, exc, _Lockstep(fast, ref), gc_off)
    lock: dict = {fast_name: _timing(fast), base_name: _timing(ref)}
    for name, rec in split.items():
        for part, times in rec.items():
            ms = np.array(times) * 1e3
            lock[name][f"cpu_{part}_p50_ms"] = float(np.percentile(ms, 50))
            lock[name][f"cpu_{part}_p99_ms"] = float(np.percentile(ms, 99))
    for key in ("p50_ms", "p99_ms", "max_ms", "cpu_p50_ms", "cpu_p99_ms"):
        lock[key.removesuffix("_ms") + "_base_over_fast"] = lock[base_name][key] / lock[
            fast_name][key]
        if base_name == REFERENCE:  # the earlier key names
            lock[key.removesuffix("_ms") + "_ref_over_mpc"] = lock[key.removesuffix("_ms")
                                                                   + "_base_over_fast"]
    ua, ub = np.array(fast.commands), np.array(ref.commands)
    diff = np.abs(ua - ub).max(axis=1)
    lock["max_rel"] = float(np.max(np.abs(ua - ub) / np.maximum(np.abs(ub), 1.0)))
    lock["force_diff_p50_n"] = float(np.percentile(diff, 50))
    lock["force_diff_p99_n"] = float(np.percentile(diff, 99))
    lock["force_diff_max_n"] = float(diff.max())
    lock["run_wall_base_over_fast"] = (report[base_name]["run_wall_s"]
                                       / report[fast_name]["run_wall_s"])
    if base_name == REFERENCE:
        lock["run_wall_ref_over_mpc"] = lock["run_wall_base_over_fast"]
    lock["fast"], lock["base"] = fast_name, base_name
    stats = {n: getattr(c, "stats", None) for n, c in ((fast_name, fast_ctrl),
                                                       (base_name, ref_ctrl))}
    for n, st in stats.items():
        if st is not None and hasattr(st, "budget_stops"):
            lock[n]["budget_stops"] = int(st.budget_stops)
    return lock


def run(args: argparse.Namespace) -> dict:
    from controller.blas_threads import single_threaded_blas
    from hil.offline import PLANT_DT
    from plant.scenarios import build_scenario

    single_threaded_blas()  # as in the daemon's processes (controller/blas_threads.py)
    params = load_params()
    duration = getattr(args, "duration", 10.0)
    names = [s.strip() for s in getattr(args, "solvers", ",".join(SOLVERS)).split(",") if s]
    exc = build_scenario("random-road", params, PLANT_DT, duration=duration,
                         seed=getattr(args, "seed", 0))
    gc_off = getattr(args, "gc_off", False)
    report: dict = {}
    load0 = os.getloadavg()
    skipped: dict[str, str] = {}
    for name in [BASELINE, *names]:
        try:
            inner = _make(name, params)
        except (OSError, RuntimeError, subprocess.CalledProcessError) as err:
            if name not in C_CONTROLLERS:
                raise
            skipped[name] = f"{type(err).__name__}: {err}"  # no C compiler / build failed
            continue
        ctrl = _Timed(inner)
        wall = _run(params, exc, ctrl, gc_off)
        entry = _timing(ctrl)
        entry["run_wall_s"] = wall
        entry["realtime_factor"] = float(exc.t[-1] / wall)
        stats = getattr(ctrl.inner, "stats", None)
        if stats is not None:
            # MpcStats (Python) and TscStats (generated C) share `fallbacks`; only the
            # Python path counts clipped forces
            entry["fallbacks"] = int(stats.fallbacks)
            if hasattr(stats, "clipped"):
                entry["clipped"] = int(stats.clipped)
                entry["clip_max_n"] = float(stats.clip_max)
            if hasattr(stats, "budget_stops"):
                entry["budget_stops"] = int(stats.budget_stops)
        report[name] = entry
    base = report[BASELINE]
    for name in names:
        if name in skipped:
            continue
        e = report[name]
        e["p50_vs_passive"] = e["p50_ms"] / base["p50_ms"]
        e["p99_vs_passive"] = e["p99_ms"] / base["p99_ms"]
    for fast_name, base_name in PAIRS:
        if fast_name in names and base_name in names:
            report[_lock_key(fast_name, base_name)] = _lockstep(params, exc, fast_name,
                                                                base_name, report, gc_off)
    if "mpc" in names and REFERENCE in names:
        report["_lockstep"] = report[_lock_key("mpc", REFERENCE)]  # the earlier key
    report["_meta"] = {
        "date": datetime.now(UTC).strftime("%Y-%m-%d %H:%M UTC"),
        "machine": f"{platform.machine()} {os.cpu_count()} CPU, {platform.python_version()}",
        "loadavg_start": list(load0), "loadavg_end": list(os.getloadavg()),
        "duration_s": duration, "gc_off": gc_off, "skipped": skipped,
    }
    return report


def format_report(report: dict) -> str:
    meta = report.get("_meta", {})
    lines = [f"controller time per cycle (state in -> 4 forces out), closed-loop random road, "
             f"{meta.get('date', '')}, {meta.get('machine', '')}, load "
             f"{meta.get('loadavg_start', [0])[0]:.2f}->{meta.get('loadavg_end', [0])[0]:.2f}",
             f"{'controller':<13} {'cycles':>6} {'p50 ms':>8} {'p99 ms':>8} {'max ms':>8} "
             f"{'p50/pass':>9} {'p99/pass':>9} {'x realtime':>10} {'cpu p50':>8} {'cpu p99':>8}"]
    for name, e in report.items():
        if name.startswith("_"):
            continue
        r50 = f"{e['p50_vs_passive']:.1f}" if "p50_vs_passive" in e else "1"
        r99 = f"{e['p99_vs_passive']:.1f}" if "p99_vs_passive" in e else "1"
        lines.append(f"{name:<13} {e['cycles']:>6} {e['p50_ms']:>8.3f} {e['p99_ms']:>8.3f} "
                     f"{e['max_ms']:>8.3f} {r50:>9} {r99:>9} {e['realtime_factor']:>10.1f} "
                     f"{e['cpu_p50_ms']:>8.3f} {e['cpu_p99_ms']:>8.3f}")
    lines.append("(wall time per call; cpu = the thread's CPU time, i.e. without preemption by "
                 "other processes)")
    for key, lock in report.items():
        if not key.startswith("_lockstep_"):
            continue
        fa, ba = lock["fast"], lock["base"]
        lines.append(f"lockstep {fa} | {ba} (same cycles, alternating order): p50 "
                     f"{lock[fa]['p50_ms']:.3f} | {lock[ba]['p50_ms']:.3f} ms, p99 "
                     f"{lock[fa]['p99_ms']:.3f} | {lock[ba]['p99_ms']:.3f} ms, cpu p50 "
                     f"{lock[fa]['cpu_p50_ms']:.3f} | {lock[ba]['cpu_p50_ms']:.3f} ms, "
                     f"cpu p99 {lock[fa]['cpu_p99_ms']:.3f} | {lock[ba]['cpu_p99_ms']:.3f} ms")
        lines.append("  of which (cpu p50/p99 ms) QP build " + " | ".join(
            f"{lock[n]['cpu_qp_p50_ms']:.3f}/{lock[n]['cpu_qp_p99_ms']:.3f}" for n in
            (fa, ba)) + ", solver " + " | ".join(
            f"{lock[n]['cpu_solve_p50_ms']:.3f}/{lock[n]['cpu_solve_p99_ms']:.3f}" for n in
            (fa, ba)))
        lines.append(f"  speed-up of {fa} over {ba}: p50 {lock['p50_base_over_fast']:.2f}x, "
                     f"p99 {lock['p99_base_over_fast']:.2f}x, cpu p50 "
                     f"{lock['cpu_p50_base_over_fast']:.2f}x, cpu p99 "
                     f"{lock['cpu_p99_base_over_fast']:.2f}x (closed-loop runs above: "
                     f"{lock['run_wall_base_over_fast']:.2f}x); forces differ by p50 "
                     f"{lock['force_diff_p50_n']:.3g} / p99 {lock['force_diff_p99_n']:.3g} / max "
                     f"{lock['force_diff_max_n']:.3g} N (max rel. {lock['max_rel']:.1e})")
    skipped = meta.get("skipped") or {}
    for name, why in skipped.items():
        lines.append(f"{name} skipped: {why}")
    return "\n".join(lines)

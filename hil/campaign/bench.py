"""Campaign engine benchmark: the same campaign on 1 worker and on all cores, and a bare loop.

    python -m hil.campaign.bench [--runs 20] [--duration 10] [--workers 1 2] [--repeat 1] [--cold]
        [--json]

The campaign: ``--runs`` runs on the random road (``--duration`` s after the settling), four
baselines and their passive references over as many seeds as that takes. Reported: the bare
loop (``run_serial``: the same runs one after another in this process), the engine on each
worker count (a new LocalCluster each, start and close included, into a fresh directory), the
speed-up of the most workers against 1 worker (issue 21's goal: >= 1.7x on 2 cores), the
engine's overhead per run on 1 worker against the bare loop (goal: < 5 %), each run's own wall
time (p50/p99/max over the repeats) in the bare loop and on each worker count, and whether
every metric equals the bare loop's. Times: the fastest of ``--repeat``, measured interleaved,
after one untimed warm-up run in this process (its imports; the workers pay theirs inside the
engine's time, in the cluster's start: hil/campaign/warmup.py).

What the overhead counts: ``overhead_pct`` / ``overhead_per_run_s`` the engine's whole wall
time on 1 worker (the cluster's start with the workers' imports and warm-up, the runs, the
close) against the warm bare loop, the strictest figure, though start and close are paid once
per campaign, not per run; ``overhead_running_pct`` without the start;
``overhead_runs_only_pct`` without start and close: what each run costs more on the engine.
``fixed_s`` is start plus close on 1 worker and ``runs_for_5pct`` the campaign size (runs of
this length) from which the whole overhead, fixed cost included, is under 5 %. The bare loop
runs with the process's BLAS threads (OpenBLAS: one per core), the workers with one (Dask sets
``OPENBLAS_NUM_THREADS=1``); ``bare_loop_1blas_s`` is the bare loop limited to one BLAS thread
too (threadpoolctl) and ``overhead_runs_only_1blas_pct`` the runs-only overhead against it, the
engine's own cost without the difference in BLAS threads (at load average 8.5 the bare loop
took 53.5 s with two BLAS threads, 29.5 s with one: docs/campaign.md). ``--cold``
adds ``bare_cold_s``, ``engine_cold_s`` and ``overhead_cold_pct``: both timed from a fresh
Python process to its exit (the engine on 1 worker), interpreter start and imports included on
both sides, as a user waits for a script or for ``truck-hil campaign``.
Meant for ``truck-hil bench campaign`` (hil/benchmarks/ protocol: add_arguments, run,
format_report).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from collections.abc import Sequence
from typing import Any

import numpy as np
from threadpoolctl import threadpool_limits

from hil.campaign.engine import run_campaign, run_serial
from hil.campaign.spec import Campaign, campaign_from_dict
from hil.campaign.table import METRIC_COLUMNS

BASELINES = ("skyhook", "groundhook", "hybrid", "sh-add")


def bench_campaign(runs: int, duration: float) -> Campaign:
    """About ``runs`` runs: seeds x (passive + the four baselines), at least one seed; under 5
    runs, one seed with passive and the first ``runs - 1`` baselines (at least one)."""
    seeds = max(1, round(runs / (1 + len(BASELINES))))
    controllers = list(BASELINES[:max(1, runs - 1)])
    return campaign_from_dict({"name": "bench", "controllers": controllers,
                               "seeds": list(range(seeds)), "durations": [duration],
                               "report": {"plots": False}})


def spread(times: Sequence[float | None]) -> dict[str, Any]:
    """n, p50, p99 and max (s) of per-run wall times (None: a run without its time)."""
    xs = np.array([t for t in times if t is not None], dtype=float)
    if xs.size == 0:
        return {"n": 0, "p50_s": None, "p99_s": None, "max_s": None}
    return {"n": int(xs.size), "p50_s": float(np.percentile(xs, 50)),
            "p99_s": float(np.percentile(xs, 99)), "max_s": float(xs.max())}


# A fresh process: the bare loop, or the engine on 1 worker into a temporary directory.
_COLD = {"bare": "from hil.campaign.runner import run_serial; run_serial(c.runs, c.name)",
         "engine": "import tempfile; from hil.campaign.engine import run_campaign\n"
                   "with tempfile.TemporaryDirectory() as d:\n"
                   "    run_campaign(c, d, workers=1, progress=False)"}


def cold_run_s(kind: str, runs: int, duration: float) -> float:
    """Wall time (s) of a fresh Python process running the bench campaign ('bare' or
    'engine'), from its start to its exit."""
    code = (f"from hil.campaign.bench import bench_campaign\n"
            f"c = bench_campaign({runs}, {duration!r})\n{_COLD[kind]}\n")
    if kind == "engine":
        code = "if __name__ == '__main__':\n" + "".join(
            f"    {line}\n" for line in code.splitlines())
    t0 = time.perf_counter()
    subprocess.run([sys.executable, "-c", code], check=True)
    return time.perf_counter() - t0


def runs_for_overhead(fixed_s: float, per_run_s: float, bare_run_s: float,
                      share: float) -> int | None:
    """Fewest runs n with (fixed_s + n per_run_s) / (n bare_run_s) < share; None if the
    per-run overhead alone is not below it."""
    margin = share * bare_run_s - per_run_s
    if margin <= 0:
        return None
    return max(1, int(fixed_s / margin) + 1)


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--runs", type=int, default=20, help="runs in the campaign (default 20)")
    p.add_argument("--duration", type=float, default=10.0,
                   help="random-road seconds after the settling (default 10)")
    p.add_argument("--workers", type=int, nargs="+",
                   default=[1, len(os.sched_getaffinity(0))],
                   help="worker counts to measure (default: 1 and one per core)")
    p.add_argument("--repeat", type=int, default=1,
                   help="measure each this often, interleaved, and keep the fastest (default 1)")
    p.add_argument("--cold", action="store_true",
                   help="also time both from a fresh process (interpreter, imports, runs, "
                        "exit): the bare loop and the engine on 1 worker, as a user runs them")


def run(args: argparse.Namespace) -> dict[str, Any]:
    """Measure (module docstring) and return the JSON report."""
    campaign = bench_campaign(args.runs, args.duration)
    repeat = max(1, int(getattr(args, "repeat", 1)))
    counts = list(dict.fromkeys(args.workers))
    load = list(os.getloadavg())
    bare = bare_1blas = float("inf")
    engine: dict[int, dict[str, Any]] = {}
    serial: list[dict[str, Any]] = []
    bare_runs: list[float | None] = []
    engine_runs: dict[int, list[float | None]] = {n: [] for n in counts}
    run_serial(campaign.runs[:1], campaign.name)  # warm-up: this process's imports and caches
    cold: dict[str, float] = {}
    for _ in range(repeat):  # interleaved, so that a change of the machine's load hits all
        for kind in ("bare", "engine") if getattr(args, "cold", False) else ():
            cold[kind] = min(cold.get(kind, float("inf")),
                             cold_run_s(kind, args.runs, args.duration))
        t0 = time.perf_counter()
        serial = run_serial(campaign.runs, campaign.name)
        bare = min(bare, time.perf_counter() - t0)
        bare_runs += [r["wall_time_s"] for r in serial]
        with threadpool_limits(limits=1):  # the workers' BLAS setting (Dask's default)
            t0 = time.perf_counter()
            run_serial(campaign.runs, campaign.name)
            bare_1blas = min(bare_1blas, time.perf_counter() - t0)
        for n in counts:
            with tempfile.TemporaryDirectory(prefix="truck-hil-bench-campaign-") as out:
                t0 = time.perf_counter()
                res = run_campaign(campaign, out, workers=n, progress=False)
                wall = time.perf_counter() - t0
            same = all(a[c] == b[c] for a, b in zip(serial, res.rows, strict=True)
                       for c in METRIC_COLUMNS)
            e = engine.setdefault(n, {"workers": n, "wall_s": wall, "failed": 0,
                                      "start_s": res.extra["start_s"],
                                      "close_s": res.extra["close_s"],
                                      "running_s": wall - res.extra["start_s"]
                                      - res.extra["close_s"],
                                      "equal_to_bare_loop": True})
            e["wall_s"] = min(e["wall_s"], wall)
            e["start_s"] = min(e["start_s"], res.extra["start_s"])
            e["close_s"] = min(e["close_s"], res.extra["close_s"])
            e["running_s"] = min(e["running_s"],
                                 wall - res.extra["start_s"] - res.extra["close_s"])
            e["failed"] += res.failed
            e["equal_to_bare_loop"] = e["equal_to_bare_loop"] and same
            e["run_s_sum"] = sum(r["wall_time_s"] or 0.0 for r in res.rows)
            engine_runs[n] += [r["wall_time_s"] for r in res.rows]
            e["run_s"] = spread(engine_runs[n])
    report: dict[str, Any] = {"runs": len(campaign.runs), "duration": args.duration,
                              "repeat": repeat, "cores": len(os.sched_getaffinity(0)),
                              "load_average": load, "bare_loop_s": bare,
                              "bare_loop_1blas_s": bare_1blas,
                              "bare_run_s_sum": sum(r["wall_time_s"] for r in serial),
                              "bare_run_s": spread(bare_runs),
                              "engine": [engine[n] for n in counts]}
    one = next((e for e in report["engine"] if e["workers"] == 1), None)
    most = max(report["engine"], key=lambda e: e["workers"])
    if one is not None:
        report["overhead_per_run_s"] = (one["wall_s"] - bare) / len(campaign.runs)
        report["overhead_pct"] = 100.0 * (one["wall_s"] / bare - 1.0)
        # without the cluster's start (a fixed cost, not one per run)
        running = one["wall_s"] - one["start_s"]
        report["overhead_per_run_running_s"] = (running - bare) / len(campaign.runs)
        report["overhead_running_pct"] = 100.0 * (running / bare - 1.0)
        # the runs alone: without the cluster's start and close (fixed costs, not per run)
        report["overhead_per_run_runs_only_s"] = (one["running_s"] - bare) / len(campaign.runs)
        report["overhead_runs_only_pct"] = 100.0 * (one["running_s"] / bare - 1.0)
        # the same against the bare loop with one BLAS thread, as the workers have
        report["overhead_runs_only_1blas_pct"] = 100.0 * (one["running_s"] / bare_1blas - 1.0)
        report["speedup_runs_only"] = one["running_s"] / most["running_s"]
        # the fixed cost (start: worker processes, imports, warm-up; close) and the campaign
        # size (runs of this length) from which it and the per-run overhead stay under 5 %
        report["fixed_s"] = one["start_s"] + one["close_s"]
        report["runs_for_5pct"] = runs_for_overhead(
            report["fixed_s"], report["overhead_per_run_runs_only_s"],
            bare / len(campaign.runs), 0.05)
        report["speedup"] = one["wall_s"] / most["wall_s"]
        report["speedup_workers"] = most["workers"]
    if cold:  # both from a fresh process: what a user waits for either way
        report["bare_cold_s"], report["engine_cold_s"] = cold["bare"], cold["engine"]
        report["overhead_cold_pct"] = 100.0 * (cold["engine"] / cold["bare"] - 1.0)
    report["load_average_after"] = list(os.getloadavg())
    return report


def format_report(report: dict[str, Any]) -> str:
    lines = [f"campaign of {report['runs']} random-road runs ({report['duration']:g} s each, "
             f"fastest of {report['repeat']}), "
             f"{report['cores']} cores, load average {report['load_average'][0]:.2f} before, "
             f"{report['load_average_after'][0]:.2f} after",
             f"bare loop (one process): {report['bare_loop_s']:.2f} s (with one BLAS thread, "
             f"as the workers: {report['bare_loop_1blas_s']:.2f} s)"]
    for e in report["engine"]:
        lines.append(f"engine, {e['workers']} worker(s): {e['wall_s']:.2f} s (start "
                     f"{e['start_s']:.2f} s, close {e.get('close_s', 0.0):.2f} s, runs' own time "
                     f"{e['run_s_sum']:.2f} s, failed {e['failed']}, metrics equal to the bare "
                     f"loop: {e['equal_to_bare_loop']})")
    lines.append(f"one run's own time, s: {'':14} {'n':>4} {'p50':>7} {'p99':>7} {'max':>7}")

    def row(name: str, s: dict[str, Any]) -> str:
        cells = " ".join("      -" if s[k] is None else f"{s[k]:7.3f}"
                         for k in ("p50_s", "p99_s", "max_s"))
        return f"  {name:<36} {s['n']:>4} {cells}"

    if "bare_run_s" in report:
        lines.append(row("bare loop", report["bare_run_s"]))
    lines += [row(f"engine, {e['workers']} worker(s)", e["run_s"])
              for e in report["engine"] if "run_s" in e]
    if "speedup" in report:
        lines.append(f"speed-up {report['speedup_workers']} workers vs 1: "
                     f"{report['speedup']:.2f}x (goal >= 1.7x on 2 cores)")
        lines.append(f"engine overhead on 1 worker: {report['overhead_per_run_s'] * 1e3:.0f} ms "
                     f"a run, {report['overhead_pct']:+.1f} % (goal < 5 %); without the "
                     f"cluster's start {report['overhead_per_run_running_s'] * 1e3:.0f} ms a "
                     f"run, {report['overhead_running_pct']:+.1f} %")
        lines.append(f"the runs alone (without the cluster's start and close): speed-up "
                     f"{report['speedup_runs_only']:.2f}x, overhead "
                     f"{report['overhead_per_run_runs_only_s'] * 1e3:.0f} ms a run, "
                     f"{report['overhead_runs_only_pct']:+.1f} % (against the bare loop with "
                     f"one BLAS thread: {report['overhead_runs_only_1blas_pct']:+.1f} %)")
        if "bare_cold_s" in report:
            lines.append(f"from a fresh process (interpreter, imports, runs, exit): bare loop "
                         f"{report['bare_cold_s']:.2f} s, engine on 1 worker "
                         f"{report['engine_cold_s']:.2f} s, overhead "
                         f"{report['overhead_cold_pct']:+.1f} %")
        n5 = report["runs_for_5pct"]
        lines.append(f"fixed cost on 1 worker (start, warm-up, close): {report['fixed_s']:.2f} s; "
                     f"overhead under 5 % from "
                     + ("- (the per-run overhead alone is 5 % or more)" if n5 is None
                        else f"{n5} runs of this length"))
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m hil.campaign.bench", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    add_arguments(ap)
    ap.add_argument("--json", action="store_true", help="print one JSON object on stdout")
    args = ap.parse_args(argv)
    report = run(args)
    print(json.dumps(report, indent=2) if args.json else format_report(report))
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""Solver process start and restart: forkserver vs spawn (controller.worker_start), same run.

For each start method, one ``SolverWorker`` (controller/daemon/worker/process.py, the daemon's
solver process) is started, then restarted ``--restarts`` times the way the daemon restarts a
dead or hung solver (``restart()``: SIGKILL, start the next without waiting). Each figure is
wall time from the call to the solver's READY (controller built and warmed up: the first cycle
it can answer), p50/p99/max over the restarts, plus the cold start (round 1's first start: for
the forkserver it includes starting the server and its imports; later rounds reuse the server,
as the daemon's restarts do). Memory: RSS and PSS (/proc/PID/smaps_rollup: shared pages split
between the processes that map them) of the last solver and, for the forkserver, of the server
itself. Ratios: spawn / forkserver (> 1 = the forkserver is faster). Cases alternate (spawn,
forkserver, spawn, ...) in ``--rounds`` rounds so that a change in the machine's speed during
the run hits both."""

from __future__ import annotations

import argparse
import os
import platform
import time

from controller.daemon.worker import SolverWorker, WorkerSpec
from hil.soak import children, is_forkserver
from hil.stats import unit_stats

METHODS = ("spawn", "forkserver")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--controller", default="mpc-c", help="controller name (registry)")
    parser.add_argument("--restarts", type=int, default=5, help="restarts per round and method")
    parser.add_argument("--rounds", type=int, default=2, help="alternating rounds")


def _kb(pid: int, key: str) -> float | None:
    """A ``key:`` line (kB) of /proc/PID/smaps_rollup, None if unreadable."""
    try:
        with open(f"/proc/{pid}/smaps_rollup") as f:
            for line in f:
                if line.startswith(key + ":"):
                    return float(line.split()[1])
    except OSError:
        pass
    return None


def _forkserver_pid() -> int | None:
    """This process's forkserver (its child with a forkserver's command line), if one runs."""
    return next((c for c in children(os.getpid()) if is_forkserver(c)), None)


def _ready_after(w: SolverWorker, t0: float, timeout: float = 300.0) -> float:
    while not w.poll_ready(0.005):
        if time.monotonic() - t0 > timeout:
            raise RuntimeError(f"solver not ready within {timeout:g} s")
    return time.monotonic() - t0


def one_round(method: str, controller: str, restarts: int) -> dict:
    """First start and ``restarts`` restarts of one solver process, s to READY each."""
    w = SolverWorker(WorkerSpec(controller=controller, start_method=method))
    try:
        t0 = time.monotonic()
        w.start(wait=None)
        first = _ready_after(w, t0)
        times = []
        for _ in range(restarts):
            t0 = time.monotonic()
            w.restart()
            times.append(_ready_after(w, t0))
        pid = w.pid
        mem = {"solver_rss_kb": _kb(pid, "Rss") if pid else None,
               "solver_pss_kb": _kb(pid, "Pss") if pid else None}
        fs = _forkserver_pid() if method == "forkserver" else None
        if fs is not None:
            mem.update(forkserver_rss_kb=_kb(fs, "Rss"), forkserver_pss_kb=_kb(fs, "Pss"))
    finally:
        w.stop()
    return {"first_s": first, "restart_s": times, **mem}


def _stats(x: list[float]) -> dict:
    """The percentile schema (hil.stats.unit_stats) of times in s."""
    return unit_stats(x, "s")


def run(args: argparse.Namespace) -> dict:
    controller = getattr(args, "controller", "mpc-c")
    restarts = int(getattr(args, "restarts", 5))
    rounds = int(getattr(args, "rounds", 2))
    if restarts < 1 or rounds < 1:
        raise SystemExit("truck-hil bench restart: --restarts and --rounds must be >= 1")
    raw: dict[str, list[dict]] = {m: [] for m in METHODS}
    for _ in range(rounds):
        for m in METHODS:
            raw[m].append(one_round(m, controller, restarts))
    cases = {}
    for m, rs in raw.items():
        last = rs[-1]
        cases[m] = {"cold_start_s": rs[0]["first_s"],
                    "restart": _stats([t for r in rs for t in r["restart_s"]]),
                    **{k: v for k, v in last.items() if k.endswith("_kb")}}
    sp, fs = cases["spawn"], cases["forkserver"]
    return {"machine": f"{platform.machine()} {platform.processor() or ''}".strip(),
            "python": platform.python_version(), "date": time.strftime("%Y-%m-%d %H:%M %Z"),
            "cpus": os.cpu_count(), "controller": controller, "rounds": rounds,
            "restarts_per_round": restarts, "cases": cases,
            "ratio_restart_p50": sp["restart"]["p50_s"] / fs["restart"]["p50_s"],
            "ratio_restart_p99": sp["restart"]["p99_s"] / fs["restart"]["p99_s"],
            "ratio_cold_start": sp["cold_start_s"] / fs["cold_start_s"]}


def format_report(r: dict) -> str:
    lines = [f"solver start/restart to READY ({r['date']}, {r['machine']}, Python {r['python']}, "
             f"{r['controller']}, {r['rounds']} rounds x {r['restarts_per_round']} restarts); s",
             f"{'method':11} {'restart p50':>11} {'p99':>7} {'max':>7} | {'cold start':>10} | "
             f"{'solver RSS/PSS MB':>17} | {'server RSS/PSS MB':>17}"]

    def mb(v):
        return f"{v / 1024:.1f}" if isinstance(v, (int, float)) else "-"

    for m, c in r["cases"].items():
        rs = c["restart"]
        lines.append(
            f"{m:11} {rs['p50_s']:11.3f} {rs['p99_s']:7.3f} {rs['max_s']:7.3f} | "
            f"{c['cold_start_s']:10.3f} | "
            f"{mb(c.get('solver_rss_kb')) + ' / ' + mb(c.get('solver_pss_kb')):>17} | "
            f"{mb(c.get('forkserver_rss_kb')) + ' / ' + mb(c.get('forkserver_pss_kb')):>17}")
    lines.append(f"spawn / forkserver: restart p50 {r['ratio_restart_p50']:.2f}x, p99 "
                 f"{r['ratio_restart_p99']:.2f}x; cold start {r['ratio_cold_start']:.2f}x")
    return "\n".join(lines)

"""The campaign engine: every run is one Dask task; rows go to the results table as they finish.

``execute_run(RunSpec)`` (hil/campaign/runner.py) is the task: it builds the truck from the
parameter text carried in the spec, the load case and the controller, runs the closed loop and
returns one row (status 'error' and the message if the run raises). ``run_serial`` and
``run_in_process`` run the same function in this process.

``run_campaign`` sends the runs not yet in DIR to a Dask cluster: a new
``dask.distributed.LocalCluster`` on 127.0.0.1 with one single-threaded worker process per core
by default, or an existing scheduler (``tcp://HOST:8786``). Dask reschedules the tasks of a
worker that dies on another worker (up to ``distributed.scheduler.allowed-failures``, default 3);
a run that exhausts that becomes a row with status 'error' (KilledWorker), so every run is
accounted for. Before the first task every worker warms up (hil/campaign/warmup.py: imports and
one build of each controller), inside the cluster's start. The LocalCluster's workers run with
quieter event loops and without Dask's ``MALLOC_TRIM_THRESHOLD_`` (QUIET_WORKERS).
"""

from __future__ import annotations

import os
import re
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TextIO

from hil.campaign.runner import (  # noqa: F401 - the engine's names, re-exported
    DT_CTRL,
    TAU_C,
    base_row,
    build_controller,
    execute_run,
    project_version,
    run_in_process,
    run_serial,
)
from hil.campaign.spec import Campaign
from hil.campaign.table import ResultStore


class ProgressBar:
    """One line on stderr: [####....] done/total, running, failed, ETA."""

    def __init__(self, total: int, stream: TextIO | None = None, width: int = 24) -> None:
        self.total, self.width = max(total, 1), width
        self.stream = stream if stream is not None else sys.stderr
        self.t0 = time.monotonic()

    def show(self, done: int, running: int, failed: int) -> None:
        filled = int(self.width * done / self.total)
        elapsed = time.monotonic() - self.t0
        eta = "--" if done == 0 else f"{elapsed / done * (self.total - done):.0f} s"
        bar = "#" * filled + "." * (self.width - filled)
        self.stream.write(f"\r[{bar}] {done}/{self.total} done, {running} running, "
                          f"{failed} failed, ETA {eta}   ")
        self.stream.flush()

    def close(self) -> None:
        self.stream.write("\n")
        self.stream.flush()


@dataclass
class CampaignResult:
    """What run_campaign did: every row of the campaign and how many runs it ran or skipped.

    wall_time_s: the whole call (cluster start and close included); extra['start_s']: until
    the cluster had its workers; extra['close_s']: closing the LocalCluster (0 for --scheduler).
    """

    rows: list[dict[str, Any]]
    ran: int
    skipped: int
    failed: int
    wall_time_s: float
    workers: int
    scheduler: str
    extra: dict[str, Any] = field(default_factory=dict)


# Dask settings of the LocalCluster (scheduler, nannies, workers) for CPU-bound tasks of 0.1-10 s
# and no dashboard. Dask's defaults wake each worker's event loop every 20 ms (tick), sample the
# running task's stack every 10 ms (profile), read its memory every 100 ms and the system's every
# 500 ms: about 28 ms of CPU per second of a busy worker, each wake-up taking the GIL from the
# task; with these, under 4 ms (a Python loop of 8 s on one worker, 2 vCPU under load: 0.54-0.72
# s against 0.06-0.08 s of the worker's other threads). MALLOC_TRIM_THRESHOLD_ (Dask sets 65536
# to hand memory back to the OS): set at all, it turns off glibc's adaptive mmap threshold, so
# every numpy temporary above 128 KiB is a fresh mmap: 2.5x the page faults of the bare loop and
# +0.35 s of system time over the bench's 20 runs; the runs hold little memory: glibc's default.
QUIET_WORKERS: dict[str, Any] = {
    "distributed.admin.tick.interval": "1s",
    "distributed.worker.profile.enabled": False,
    "distributed.worker.memory.monitor-interval": "1s",
    "distributed.admin.system-monitor.interval": "2s",
    "distributed.nanny.pre-spawn-environ.MALLOC_TRIM_THRESHOLD_": None,
}


def local_cluster(n_workers: int | None = None) -> Any:
    """A LocalCluster on 127.0.0.1: n_workers (default: one per core) single-threaded worker
    processes, no dashboard (the scheduler's health/metrics HTTP server on 127.0.0.1, any port).
    """
    import dask
    from distributed import LocalCluster

    n = n_workers or len(os.sched_getaffinity(0))
    with dask.config.set(QUIET_WORKERS):  # the Nannies pass it on to their worker processes
        return LocalCluster(n_workers=n, threads_per_worker=1, processes=True,
                            host="127.0.0.1", scheduler_port=0, dashboard_address=None,
                            scheduler_kwargs={"dashboard": False,
                                              "dashboard_address": "127.0.0.1:0"})


def check_engine_options(scheduler: str | None, workers: int | None) -> None:
    """ValueError naming the option: workers < 1, a scheduler address that is not
    ``tcp://HOST:PORT``-like, or both (an existing cluster has its own workers)."""
    if workers is not None and workers < 1:
        raise ValueError(f"--workers must be >= 1, got {workers}")
    if scheduler is None:
        return
    if workers is not None:
        raise ValueError("--workers is for the LocalCluster, --scheduler names a cluster with "
                         "workers of its own: give one of them")
    if not re.fullmatch(r"(tcp|tls|inproc|ucx)://\S+", scheduler):
        raise ValueError(f"--scheduler must be an address like tcp://HOST:8786, got "
                         f"{scheduler!r}")


def run_campaign(campaign: Campaign, out: str | Path, *, scheduler: str | None = None,
                 workers: int | None = None, rerun: bool = False, progress: bool = True,
                 on_row: Callable[[dict[str, Any], Any], None] | None = None,
                 stream: TextIO | None = None, connect_timeout: float = 60.0
                 ) -> CampaignResult:
    """Run every run of ``campaign`` not yet in ``out`` (all with rerun) on Dask.

    scheduler: an existing scheduler's address (tcp://HOST:8786), else a new LocalCluster
    with ``workers`` processes (default: one per core). on_row(row, client) is called in the
    client after each new row is written (tests use it to kill a worker mid-run).
    connect_timeout (s): for reaching the scheduler and for its first worker (RuntimeError).
    """
    from distributed import Client, as_completed

    store = ResultStore(out)
    version = project_version()
    runs = {r.key: r for r in campaign.runs}
    done = {} if rerun else store.done(runs)
    todo = [r for k, r in runs.items() if k not in done]
    rows: dict[str, dict[str, Any]] = dict(done)
    t0 = time.perf_counter()
    cluster = None
    failed = 0
    try:
        if scheduler:
            try:
                client = Client(scheduler, timeout=connect_timeout)
            except (OSError, TimeoutError) as exc:
                raise RuntimeError(f"cannot reach the Dask scheduler {scheduler}: {exc}") from exc
        else:
            cluster = local_cluster(workers)
            client = Client(cluster)
        with client:
            try:
                client.wait_for_workers(1, timeout=connect_timeout)
            except TimeoutError as exc:
                raise RuntimeError(f"the Dask scheduler {scheduler} has no worker after "
                                   f"{connect_timeout:g} s (start some: docs/campaign.md)"
                                   ) from exc
            if todo:
                from hil.campaign.warmup import WarmUp

                client.register_plugin(WarmUp(todo))  # every worker, before the first task
            nworkers = len(client.scheduler_info(n_workers=-1)["workers"])
            start_s = time.perf_counter() - t0
            bar = ProgressBar(len(todo), stream) if progress and todo else None
            threads = _Threads(client)
            futures = {client.submit(execute_run, r, campaign.name, version,
                                     key=f"run-{r.key}", pure=False): r for r in todo}
            n_done = 0
            for fut in as_completed(list(futures)):
                run = futures[fut]
                try:
                    row = fut.result()
                except Exception as err:  # noqa: BLE001 - e.g. KilledWorker after retries
                    row = base_row(run, campaign.name, version)
                    row.update(status="error", error=f"{type(err).__name__}: {err}",
                               wall_time_s=None, worker=None)
                store.append(row)
                rows[run.key] = row
                n_done += 1
                failed += row["status"] != "ok"
                if bar is not None:  # all submitted: the rest runs as far as threads allow
                    bar.show(n_done, min(len(todo) - n_done, threads.count()), failed)
                if on_row is not None:
                    on_row(row, client)
            if bar is not None:
                bar.close()
            address = str(client.scheduler.address) if client.scheduler else ""
    finally:
        t_close = time.perf_counter()
        if cluster is not None:
            cluster.close()
        close_s = time.perf_counter() - t_close
    ordered = [rows[k] for k in runs if k in rows]
    return CampaignResult(ordered, len(todo), len(done), failed, time.perf_counter() - t0,
                          nworkers, address, {"start_s": start_s, "close_s": close_s})


class _Threads:
    """The cluster's worker threads for the progress bar, asked of the scheduler at most once a
    second (a round trip per finished run before)."""

    def __init__(self, client: Any, every_s: float = 1.0) -> None:
        self.client, self.every_s = client, every_s
        self.t, self.n = -float("inf"), 0

    def count(self) -> int:
        now = time.monotonic()
        if now - self.t >= self.every_s:
            self.t, self.n = now, sum(self.client.nthreads().values())
        return self.n

"""The control loop's real-time set-up from its config: SCHED_FIFO, CPU affinity, one BLAS
thread (controller/realtime.py does the set-up itself; this applies the daemon's settings)."""

from __future__ import annotations

from dataclasses import dataclass

from controller import realtime
from controller.blas_threads import single_threaded_blas
from controller.daemon.config import DaemonConfig


@dataclass
class RealtimeReport:
    """What :func:`setup_realtime` got: SCHED_FIFO granted, the CPUs, why not (warnings)."""

    sched_fifo: bool = False
    affinity: tuple[int, ...] = ()
    warnings: tuple[str, ...] = ()


def setup_realtime(cfg: DaemonConfig) -> RealtimeReport:
    """SCHED_FIFO / affinity for the calling thread (skipped with a warning when denied).

    Returns:
        What was granted (SCHED_FIFO, the CPUs now allowed) and the warnings.
    """
    rt = cfg.realtime
    warnings = []
    fifo = False
    if rt.cpu_affinity:
        why = realtime.set_affinity(rt.cpu_affinity)
        if why is not None:
            warnings.append(f"realtime.cpu_affinity {list(rt.cpu_affinity)} not applied: {why}")
    if rt.sched_fifo:
        # reset-on-fork: a solver process (re)started from this thread begins at
        # SCHED_OTHER (it takes its own priority once built: worker.normal_priority)
        why = realtime.set_fifo(rt.priority, reset_on_fork=True)
        fifo = why is None
        if why is not None:
            warnings.append(f"realtime.sched_fifo (priority {rt.priority}) not permitted: {why};"
                            " running at SCHED_OTHER (grant CAP_SYS_NICE or LimitRTPRIO)")
    single_threaded_blas()  # one BLAS thread: its pool's wake-ups cost milliseconds a cycle
    return RealtimeReport(fifo, realtime.affinity(), tuple(warnings))

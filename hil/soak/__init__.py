"""Soak: the closed loop (plant node + controller daemon) in real time for minutes to hours.

``run_soak(SoakConfig)`` runs, on one CAN channel (or two, with the fault injector between them):

- the controller daemon: ``truck-hil controller`` as its own OS process (socketcan), or the
  daemon's control loop in a thread of this process (``virtual``, the host-only quick soak);
- the plant node: :class:`SoakPlant` (hil.plant_node.PlantNode driven segment after segment
  with the state carried over, so the run has no length limit and bounded memory) as its own
  OS process (``python -m hil.soak plant ...``) or in this process (``virtual``);
- a recorder on the plant's channel: ``candump -L`` (kernel receive timestamps, C, cheap on
  UML's one CPU) when the log is a candump ``.log`` on socketcan, else a python-can Logger
  (any python-can format, chosen by the suffix);
- optionally the fault injector (hil/faults.py) between plant side and controller side;
- a memory sampler (VmRSS of the plant, the daemon and its solver process every few seconds);
- optionally (``kill_solver_every``) a killer that SIGKILLs the daemon's solver process at a
  fixed interval after the warm-up: the daemon must restart it (``worker_restarts``) while it
  answers every cycle with the passive fallback, and MPC must resume.

The road: ISO 8608 class-B random road at 70 km/h in segments of ``segment`` s (a few seeds,
cycled), each starting and ending flat (raised-cosine fade in and out), so the road height is
continuous across segments.

The report (JSON-ready dict) holds: cycles (states sent), commands, the bus-log audit
(hil.audit's object: states, commands, unmatched_commands, unanswered_states, non_passive,
fallbacks, e2e_errors, latency_ms, period_ms, ...), the plant's own audit of what the damper
received and applied, the daemon's exit summary (deadline misses, fallbacks by reason, input
faults), lost/invalid frames by cause, memory over time, the injector's counters and the
verdict. The soak fails (exit 1) when any command was non-passive (bus log or applied at the
damper), any cycle was left without a command (beyond the cycles the injector broke on purpose),
or a process's memory grew by more than ``memory_limit_mb`` after the warm-up; with the killer
also when the daemon restarted its solver fewer times than it was killed, when a kill found
no solver running, or when MPC did not answer again after a kill.

With ``estimator="kalman"`` the plant sends the sensor frames (noise from the seed) and feeds
its sensor model at every integration point, the daemon runs estimation.estimator kalman, the
plant's audit judges passivity at the true damper velocity (no command active; the log carries
no velocity and matches and times the commands only), and the schedule's sensor faults go to
the plant (the bus faults to the proxy): each must be detected by the daemon (its summary's
``sensor_faults``) and left behind (ACTIVE again after it; the report's ``sensor_faults``).

One module per concern: ``config`` (exit codes, defaults, SoakConfig, parse_duration),
``segments`` (the road), ``node`` (SoakPlant and its running audit SoakTally, imported only
by the plant process), ``plant`` (run_plant, the plant process), ``probes``
(/proc: memory, CPU, solver processes, the solver killer, the memory sampler), ``log_audit``
(the bus-log audit, solver recovery), ``verdict`` (report dict -> verdict), ``processes``
(the rig as OS processes), ``runner`` (run_soak: the rig started, audited and judged) and
``report`` (the text report). The names below are the
package's interface (``from hil import soak as S``; ``S.run_soak``, ``S.verdict``, ...).
"""

from hil.soak.config import (
    ESTIMATORS,
    EXIT_BUS,
    EXIT_INPUT,
    EXIT_OK,
    EXIT_PROCESS,
    EXIT_VIOLATION,
    FADE_OUT_S,
    FAULTS_RT_PRIORITY,
    MAX_SLIP_FRACTION,
    MIN_STATE_GAP_S,
    N_ROADS,
    PLANT_ANSWER_WAIT_S,
    SEGMENT_S,
    SLIP_AFTER_S,
    SoakConfig,
    SoakError,
    parse_duration,
)
from hil.soak.log_audit import (
    ActiveAfter,
    SolverRecovery,
    solver_recovery,
)
from hil.soak.plant import (
    plant_main,
    run_plant,
)
from hil.soak.probes import (
    MemorySampler,
    SolverKiller,
    children,
    cpu_s,
    is_forkserver,
    is_spawned_worker,
    memory_report,
    rss_kb,
    solver_pid,
    solver_pids,
)
from hil.soak.processes import (
    DAEMON_SOCKETCAN,
    MALLOC_ENV,
    rig_env,
    start_lean_recorder,
    wait_for_frame,
)
from hil.soak.report import (
    format_report,
)
from hil.soak.runner import (
    run_soak,
    split_schedule,
)
from hil.soak.segments import (
    soak_segments,
)
from hil.soak.verdict import (
    alias_check,
    allowed_unanswered,
    cpu_budget,
    sensor_fault_report,
    sensor_fault_unanswered,
    sensor_problems,
    solver_ready,
    unanswered_causes,
    unanswered_stalls,
    verdict,
)

__all__ = [
    "DAEMON_SOCKETCAN",
    "ESTIMATORS",
    "EXIT_BUS",
    "EXIT_INPUT",
    "EXIT_OK",
    "EXIT_PROCESS",
    "EXIT_VIOLATION",
    "FADE_OUT_S",
    "FAULTS_RT_PRIORITY",
    "MALLOC_ENV",
    "MAX_SLIP_FRACTION",
    "MIN_STATE_GAP_S",
    "MemorySampler",
    "N_ROADS",
    "PLANT_ANSWER_WAIT_S",
    "SEGMENT_S",
    "SLIP_AFTER_S",
    "SoakConfig",
    "SoakError",
    "SolverKiller",
    "ActiveAfter",
    "SolverRecovery",
    "alias_check",
    "allowed_unanswered",
    "children",
    "cpu_budget",
    "cpu_s",
    "format_report",
    "is_forkserver",
    "is_spawned_worker",
    "memory_report",
    "parse_duration",
    "plant_main",
    "rig_env",
    "rss_kb",
    "run_plant",
    "run_soak",
    "sensor_fault_report",
    "sensor_fault_unanswered",
    "sensor_problems",
    "soak_segments",
    "solver_pid",
    "solver_pids",
    "solver_ready",
    "solver_recovery",
    "split_schedule",
    "start_lean_recorder",
    "unanswered_causes",
    "unanswered_stalls",
    "verdict",
    "wait_for_frame",
]

"""The solver executors: where the controller runs and how the control loop asks it.

Three executors satisfy one :class:`Worker` protocol (protocol.py), chosen by
``controller.executor`` (config.resolved_executor, :func:`make_worker`):

- process (:class:`SolverWorker`, process.py; the solver process's main in child.py): the
  controller in its own process, so a solve stuck in C code holding the GIL cannot delay the
  daemon's timing path; one fixed-size binary record each way per cycle over a pipe (pipe.py);
- thread (:class:`ThreadWorker`, thread.py): a solver thread of the daemon's own process;
- inline (:class:`InlineWorker`, inline.py): the loop thread itself, for bounded numpy laws.

The loop waits for an answer only until the cycle's deadline; late answers are recognised by
their request id and discarded. The solver always solves the *newest* request it has: older
ones still queued are answered as ``SKIPPED`` straight away, so after a long stall it resumes
with the current state. Every request gets exactly one answer (ledger.py), so the loop knows
how many are outstanding and never fills the pipe.

The controller is built once (solver.py: ``controller.registry.make_controller`` or, for tests,
a ``module:function`` factory of the :class:`WorkerSpec`, spec.py), warmed up, and then used for
every cycle; an anytime controller's time budget is set for each request.
"""

from __future__ import annotations

from collections.abc import Callable

from controller.realtime import normal_priority

from .child import WORKER_GC_EVERY, busy_poll_window
from .inline import InlineWorker
from .ledger import RequestLedger
from .pipe import (
    ANSWER_BYTES,
    ERROR,
    K_ANS,
    K_FAIL,
    K_READY,
    K_REQ,
    K_REQ_PREVIEW,
    K_STOP,
    OK,
    PREVIEW_POINTS,
    REQUEST_BYTES,
    REQUEST_PREVIEW_BYTES,
    SKIPPED,
    STATUS_NAMES,
    Answer,
    RequestDecoder,
    RequestEncoder,
)
from .process import SolverWorker
from .protocol import Worker, WorkerError
from .solver import (
    apply_realtime,
    build_controller,
    build_warm_controller,
    controller_timing,
    solve_one,
)
from .spec import (
    FORKSERVER_PRELOAD,
    NO_STALL,
    STALL_BLOCK,
    STALL_NAMES,
    STALL_SLOW,
    Injection,
    WorkerSpec,
)
from .thread import SWITCH_INTERVAL, ThreadWorker

# controller.executor (config.resolved_executor) -> its executor; typed, so mypy checks that
# each one satisfies Worker
EXECUTORS: dict[str, Callable[[WorkerSpec], Worker]] = {SolverWorker.kind: SolverWorker,
                                                        ThreadWorker.kind: ThreadWorker,
                                                        InlineWorker.kind: InlineWorker}


def make_worker(cfg, spec: WorkerSpec) -> Worker:
    """The solver executor ``controller.executor`` names (config.resolved_executor).

    Args:
        cfg: the daemon's DaemonConfig.
        spec: what the executor builds.

    Returns:
        The executor, not started yet (:meth:`Worker.start`).
    """
    from controller.daemon.config import resolved_executor

    return EXECUTORS[resolved_executor(cfg)](spec)


__all__ = [
    "ANSWER_BYTES", "ERROR", "EXECUTORS", "FORKSERVER_PRELOAD", "K_ANS", "K_FAIL", "K_READY",
    "K_REQ", "K_REQ_PREVIEW", "K_STOP", "NO_STALL", "OK", "PREVIEW_POINTS", "REQUEST_BYTES",
    "REQUEST_PREVIEW_BYTES", "SKIPPED", "STALL_BLOCK", "STALL_NAMES", "STALL_SLOW",
    "STATUS_NAMES", "SWITCH_INTERVAL", "WORKER_GC_EVERY",
    "Answer", "InlineWorker", "Injection", "RequestDecoder", "RequestEncoder", "RequestLedger",
    "SolverWorker", "ThreadWorker", "Worker", "WorkerError", "WorkerSpec", "apply_realtime",
    "build_controller", "build_warm_controller", "busy_poll_window", "controller_timing",
    "make_worker", "normal_priority", "solve_one",
]

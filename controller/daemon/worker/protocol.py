"""What the daemon uses of a solver executor: the :class:`Worker` protocol, satisfied by the
process (:class:`~controller.daemon.worker.process.SolverWorker`), thread
(:class:`~controller.daemon.worker.thread.ThreadWorker`) and inline
(:class:`~controller.daemon.worker.inline.InlineWorker`) executors.

All times are seconds; dates (``now``, ``deadline``, what ``clock`` returns) are on the
monotonic clock (``time.monotonic``), the control loop's.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Protocol, runtime_checkable

from plant.state import Measurement

from .pipe import Answer
from .spec import NO_STALL

Clock = Callable[[], float]  # monotonic s


class WorkerError(RuntimeError):
    """The solver worker failed to start or died."""


@runtime_checkable
class Worker(Protocol):
    """A solver executor as the control loop (controller/daemon/loop.py), the daemon's entry
    point (main.py) and the rig (hil/) use it. Every request gets exactly one answer (solved,
    ERROR or SKIPPED); only the newest request is solved."""

    kind: str  # "process", "thread" or "inline" (controller.executor; the summary's executor)
    ready: bool  # the controller is built and warmed up: requests are answered
    outstanding: int  # requests sent and not answered yet
    late_discarded: int  # answers dropped as late (the loop adds the ones past the deadline)
    skipped: int  # requests answered SKIPPED (a newer request came before the solve began)
    discarded: int  # answers to discarded (speculative) requests, dropped on arrival
    restarts: int  # restarts so far
    controller_info: dict  # the controller's design timing (ts, tau_c in s); {} if it says none

    def start(self, wait: float | None = 60.0) -> None:
        """Start building the controller; unless ``wait`` is None, block until it is ready.

        Args:
            wait: s to block until ready; None: return at once (then :meth:`poll_ready`).

        Raises:
            WorkerError: not ready within ``wait`` s, or the build failed.
        """

    def poll_ready(self, timeout: float = 0.0) -> bool:
        """Whether the controller is built and warmed up, waiting up to ``timeout`` s (0: no wait).

        Raises:
            WorkerError: the build failed or the solver died during start-up.
        """

    def stop(self, timeout: float = 2.0) -> None:
        """Stop the solver, waiting up to ``timeout`` s for it to end (else killed or abandoned)."""

    def kill(self) -> None:
        """End the solver now, whatever it is doing (a solve hung in C): the process is
        killed, a thread abandoned (its answers ignored), the inline call marked not ready."""

    def restart(self) -> None:
        """Kill the solver and start a fresh one, waiting for neither (poll_ready says when the
        new one is ready); counted in ``restarts``."""

    def reap(self) -> int:
        """Reap killed solvers that have exited, without blocking.

        Returns:
            How many killed solvers are still exiting (0: none).
        """

    @property
    def pid(self) -> int | None:
        """The solver's process id (the daemon's own for the thread and inline executors);
        None when no solver is running."""

    @property
    def dead(self) -> bool:
        """The solver was started and has ended by itself (a restart is due); False before
        the first start, while it runs and for the inline executor."""

    def discard(self, rid: int) -> None:
        """Drop request ``rid``'s answer on arrival, counted in ``discarded``, not as late."""

    def oldest_age(self, now: float) -> float:
        """Age of the oldest request still unanswered.

        Args:
            now: monotonic s.

        Returns:
            s; 0 if none is outstanding.
        """

    def request(self, seq64: int, meas: Measurement, budget: float, now: float,
                stall: int = NO_STALL) -> int:
        """Ask for the forces of one state.

        Args:
            seq64: the state's unwrapped sequence number.
            meas: the state, with its road preview if any.
            budget: s of solver time (an anytime controller's time budget).
            now: monotonic s the request is sent at.
            stall: test only: the solver stalls first (spec.STALL_SLOW / STALL_BLOCK: the
                Injection's slow_s / block_s); NO_STALL: not.

        Returns:
            The request id.

        Raises:
            OSError, ValueError: the solver's pipe is gone.
        """

    def wait(self, rid: int, deadline: float, clock: Clock = time.monotonic,
             spin: float = 0.0) -> Answer | None:
        """The answer to request ``rid`` if it arrives before ``deadline``.

        Answers to other requests read meanwhile are dropped (late).

        Args:
            rid: the id :meth:`request` returned.
            deadline: monotonic s, on ``clock``.
            clock: dates the answers read (Answer.received).
            spin: s to poll without sleeping first (the process executor; the others ignore
                it).

        Returns:
            The Answer; None if it did not come by ``deadline`` (or the solver is gone).
        """

    def drain(self, clock: Clock = time.monotonic) -> int:
        """Read and drop every answer already waiting (late ones), without blocking.

        Returns:
            How many were dropped.
        """

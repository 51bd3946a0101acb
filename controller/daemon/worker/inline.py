"""The controller called in the loop thread itself (controller.executor inline):
:class:`InlineWorker`."""

from __future__ import annotations

import os
import time

from plant.state import Measurement

from .pipe import Answer
from .protocol import Clock, WorkerError
from .solver import build_warm_controller, controller_timing, solve_one
from .spec import NO_STALL
from .thread import ThreadWorker, build_error


class InlineWorker(ThreadWorker):
    """The controller called in the loop thread itself (controller.executor inline): no pipe,
    no thread, no wake-up. Only for the bounded numpy laws of config.INLINE_CONTROLLERS
    (passive, constant: a few operations on 4-vectors, ~0.03 ms): such a call cannot hang in a
    way that would not stop the loop anyway, so the separate timing path buys nothing there and
    the other executors' IPC is the largest part of the passive controller's cycle
    (docs/daemon.md). A :class:`Worker` as the other executors: :meth:`request` solves at once
    (the speculative request then solves before the checks), :meth:`wait` hands the answer
    over."""

    kind = "inline"

    def start(self, wait: float | None = 60.0) -> None:
        """Build and warm up the controller now, in the calling thread (``wait`` is unused).

        Raises:
            WorkerError: the build failed.
        """
        spec = self.spec
        try:
            ctrl, budget_attr = build_warm_controller(spec)
        except BaseException as exc:  # noqa: BLE001 - reported like the other executors
            self.failed = build_error(exc)
            raise WorkerError(f"inline controller {spec.controller!r} failed to build: "
                              f"{self.failed}") from exc
        self._ctrl = ctrl
        self._budget_attr = budget_attr
        self.controller_info = controller_timing(ctrl)
        self._answers.clear()
        self._forget()
        self.ready = True

    def request(self, seq64: int, meas: Measurement, budget: float, now: float,
                stall: int = NO_STALL) -> int:
        """Solve one state at once, in the calling thread; :meth:`wait` hands the answer over.

        Args:
            seq64: the state's unwrapped sequence number.
            meas: the state, with its road preview if any.
            budget: s of solver time (an anytime controller's time budget).
            now: monotonic s of the request.
            stall: the test stall asked for (spec.NO_STALL: none).

        Returns:
            The request id.
        """
        rid = self._new_id()
        u, dt, cpu, status = solve_one(self._ctrl, self._budget_attr, self.spec.injection,
                                       seq64, float(meas.t), float(meas.speed), budget,
                                       meas.x, meas.preview, stall)
        self._answers.append((rid, seq64, u, dt, cpu, status))
        self._sent(rid, now)
        return rid

    def wait(self, rid: int, deadline: float, clock: Clock = time.monotonic,
             spin: float = 0.0) -> Answer | None:
        """The answer to request ``rid``, solved by :meth:`request` (``deadline``, ``spin`` unused).

        Returns:
            The Answer (answers queued before it are dropped); None if it is not queued.
        """
        while self._answers:
            ans = self._take(self._answers.popleft(), clock)
            if ans is not None and ans.req_id == rid:
                return ans
        return None

    def drain(self, clock: Clock = time.monotonic) -> int:
        """Drop every answer still queued.

        Returns:
            How many were dropped (not counted as late).
        """
        n = 0
        while self._answers:
            if self._take(self._answers.popleft(), clock) is not None:
                n += 1
        return n

    def poll_ready(self, timeout: float = 0.0) -> bool:
        """Whether the controller is built (``timeout`` unused: :meth:`start` builds it)."""
        return self.ready

    def stop(self, timeout: float = 2.0) -> None:
        """Mark the controller not ready (nothing runs to be stopped: ``timeout`` is unused)."""
        self.ready = False

    def kill(self) -> None:
        """Mark the controller not ready."""
        self.ready = False

    def restart(self) -> None:
        """Build a fresh controller now, in the calling thread; counted in ``restarts``."""
        self.restarts += 1
        self.start()

    @property
    def pid(self) -> int | None:
        """The daemon's own process id while the controller is ready, else None."""
        return os.getpid() if self.ready else None

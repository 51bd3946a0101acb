"""The controller in a solver thread of the daemon's own process (controller.executor thread):
:class:`ThreadWorker`."""

from __future__ import annotations

import collections
import os
import sys
import threading
import time
from typing import Any

import numpy as np

from controller.realtime import GIL_SWITCH_INTERVAL
from plant.state import Measurement

from .ledger import RequestLedger
from .pipe import FAIL_BYTES, SKIPPED, Answer, RawAnswer
from .protocol import Clock, WorkerError
from .solver import apply_realtime, build_warm_controller, controller_timing, solve_one
from .spec import NO_STALL, WorkerSpec

# Interpreter switch interval while a solver thread runs: a loop thread woken at its fallback
# time while the solver thread executes Python bytecode gets the GIL within this
SWITCH_INTERVAL = GIL_SWITCH_INTERVAL
READY_POLL = 0.05  # s: the longest single wait of start(wait) for the thread's readiness


def build_error(exc: BaseException) -> str:
    """A failed build as the executors report it: ``exc``'s type and text, at most FAIL_BYTES."""
    return f"{type(exc).__name__}: {exc}"[:FAIL_BYTES]


class ThreadWorker(RequestLedger):
    """The controller in a solver thread of the daemon's own process (controller.executor
    thread): no pipe, no second process to wake up.

    A :class:`Worker` as :class:`SolverWorker` is. Safe only for solves that release the GIL
    while they work (one ctypes call into C: mpc-c) or are a few short numpy operations: the loop
    thread waits on a condition with a timeout and gets the GIL back within SWITCH_INTERVAL
    even while the solver thread runs Python; a C solve that hangs with the GIL released
    cannot delay it. A C call that holds the GIL would stop the loop too: such controllers
    (and the ``testing.hold_gil`` injection) need the process executor. A hung thread cannot be
    killed: :meth:`restart` abandons it (its answers are ignored, generation counter) and
    builds a fresh controller in a new thread. Only the newest request is solved (an older
    one not yet started is answered SKIPPED), exactly as in the solver process.
    """

    kind = "thread"

    def __init__(self, spec: WorkerSpec) -> None:
        super().__init__()
        self.spec = spec
        self._cv = threading.Condition()
        self._req: tuple | None = None
        self._answers: collections.deque[RawAnswer] = collections.deque()
        self._gen = 0
        self._stopping = False
        self._thread: Any = None
        self._proc: Any = None  # the thread while it is the solver (``dead``)
        self._switch_old: float | None = None
        self.ready = False
        self.failed = ""
        self.restarts = 0
        self.controller_info: dict = {}

    # -- lifecycle -----------------------------------------------------------------------------
    def start(self, wait: float | None = 60.0) -> None:
        """Start a solver thread that builds the controller; unless ``wait`` is None, wait.

        Sets the interpreter's switch interval to at most SWITCH_INTERVAL until :meth:`stop`.

        Args:
            wait: s to wait until ready; None: return at once (then :meth:`poll_ready`).

        Raises:
            WorkerError: not ready within ``wait`` s (the thread is abandoned), or the build
                failed.
        """
        if self._switch_old is None:
            self._switch_old = sys.getswitchinterval()
            sys.setswitchinterval(min(self._switch_old, SWITCH_INTERVAL))
        with self._cv:
            self._gen += 1
            gen = self._gen
            self.ready, self.failed, self._stopping = False, "", False
            self._req = None
            self._answers.clear()
            self._forget()
        self._thread = threading.Thread(target=self._main, args=(gen,), daemon=True,
                                        name=f"truck-hil-solver-{gen}")
        self._proc = self._thread
        self._thread.start()
        if wait is not None:
            deadline = time.monotonic() + wait
            while not self.poll_ready(min(READY_POLL, max(0.0, deadline - time.monotonic()))):
                if time.monotonic() >= deadline:
                    self.kill()
                    raise WorkerError(f"solver thread not ready within {wait:g} s")

    def _main(self, gen: int) -> None:
        # this thread only (Linux: 0 = the calling thread), as the solver process does
        apply_realtime(self.spec)
        try:
            ctrl, budget_attr = build_warm_controller(self.spec)
        except BaseException as exc:  # noqa: BLE001 - reported by poll_ready
            with self._cv:
                if gen == self._gen:
                    self.failed = build_error(exc)
                    self._cv.notify_all()
            return
        with self._cv:
            if gen != self._gen:
                return
            self.controller_info = controller_timing(ctrl)
            self.ready = True
            self._cv.notify_all()
        self._serve(gen, ctrl, budget_attr)

    def _next_request(self, gen: int) -> tuple | None:
        """The newest request, waiting for one; None once this generation is over."""
        with self._cv:
            while self._req is None and not self._stopping and gen == self._gen:
                self._cv.wait()
            if gen != self._gen or self._stopping:
                return None
            req = self._req
            self._req = None
            return req

    def _serve(self, gen: int, ctrl: Any, budget_attr: str | None) -> None:
        """Solve the newest request until stopped or abandoned (generation ``gen`` over)."""
        inj = self.spec.injection
        while True:
            req = self._next_request(gen)
            if req is None:
                return
            rid, s64, t, speed, budget, xs, preview, stall = req
            u, dt, cpu, status = solve_one(ctrl, budget_attr, inj, s64, t, speed, budget, xs,
                                           preview, stall)
            with self._cv:
                if gen != self._gen:
                    return  # abandoned while it hung: nobody waits for this answer
                self._answers.append((rid, s64, u, dt, cpu, status))
                self._cv.notify_all()

    def poll_ready(self, timeout: float = 0.0) -> bool:
        """Whether the controller is built and warmed up, waiting up to ``timeout`` s (0: no wait).

        Raises:
            WorkerError: the build failed.
        """
        if self.ready:
            return True
        with self._cv:
            if not self.ready and not self.failed and timeout > 0:
                self._cv.wait(timeout)
            if self.failed:
                raise WorkerError(f"solver thread failed to build controller "
                                  f"{self.spec.controller!r}: {self.failed}")
        return self.ready

    def stop(self, timeout: float = 2.0) -> None:
        """Stop the solver thread, joined up to ``timeout`` s; restore the switch interval."""
        with self._cv:
            self._stopping = True
            self._cv.notify_all()
        if self._thread is not None:
            self._thread.join(timeout)  # a hung solve: left behind (daemon thread)
        self._thread = self._proc = None
        if self._switch_old is not None:
            sys.setswitchinterval(self._switch_old)
            self._switch_old = None

    def kill(self) -> None:
        """Abandon the solver thread (a thread cannot be killed; its answers are ignored)."""
        with self._cv:
            self._gen += 1
            self.ready = False
            self._cv.notify_all()

    def restart(self) -> None:
        """Abandon the solver thread and start a fresh one, not waiting; counted in ``restarts``."""
        self.kill()
        self.restarts += 1
        self.start(wait=None)

    def reap(self) -> int:
        """Nothing to reap (a thread is abandoned, not killed): 0, for the Worker interface."""
        return 0

    @property
    def pid(self) -> int | None:
        """The daemon's own process id while a solver thread is started, else None."""
        return os.getpid() if self._thread is not None else None

    @property
    def dead(self) -> bool:
        """The solver thread was started and has ended (its build failed, or it returned)."""
        return self._proc is not None and not self._proc.is_alive()

    # -- per cycle -----------------------------------------------------------------------------
    def request(self, seq64: int, meas: Measurement, budget: float, now: float,
                stall: int = NO_STALL) -> int:
        """Hand one state to the solver thread (as ``Worker.request``); an older one not
        started yet is answered SKIPPED."""
        rid = self._new_id()
        req = (rid, seq64, float(meas.t), float(meas.speed), budget,
               np.array(meas.x, dtype=float), meas.preview, stall)  # (RoadPreview: immutable)
        with self._cv:
            if self._req is not None:  # not started yet: answered skipped, like the process
                old = self._req
                self._answers.append((old[0], old[1], (0.0,) * 4, 0.0, 0.0, SKIPPED))
            self._req = req
            self._cv.notify_all()
        self._sent(rid, now)
        return rid

    def wait(self, rid: int, deadline: float, clock: Clock = time.monotonic,
             spin: float = 0.0) -> Answer | None:
        """``Worker.wait``: the answer to ``rid`` by ``deadline``; ``spin`` is ignored (spinning
        would hold the GIL the solver thread needs)."""
        while True:
            with self._cv:
                while not self._answers:
                    remaining = deadline - clock()
                    if remaining <= 0:
                        return None
                    self._cv.wait(remaining)
                raw = self._answers.popleft()
            ans = self._take(raw, clock)
            if ans is None:
                continue
            if self._is_for(ans, rid):
                return ans
            if deadline - clock() <= 0:
                return None

    def drain(self, clock: Clock = time.monotonic) -> int:
        """Drop every answer already queued (late ones), without waiting.

        Returns:
            How many were dropped.
        """
        n = 0
        while True:
            with self._cv:
                if not self._answers:
                    return n
                raw = self._answers.popleft()
            ans = self._take(raw, clock)
            if ans is not None:
                self._late(ans.status)
                n += 1

"""The solver executor as the control loop uses it: the request with its time budget, the wait
for the answer (classified for the decision: controller/daemon/decision.py ``Outcome``), the
readiness poll, and the restart of a dead or hung solver between cycles."""

from __future__ import annotations

import math

from controller.daemon.decision import Outcome
from controller.daemon.loop_base import LoopBase
from controller.daemon.worker import ERROR, NO_STALL, STALL_NAMES, Answer, Worker, WorkerError
from plant.state import Measurement


class WorkerMixin(LoopBase):
    """The control loop's side of its solver executor (``self.worker``)."""

    def _request(self, w: Worker, seq64: int, meas: Measurement, send_at: float
                 ) -> tuple[int | None, float]:
        """Send one state to the solver; (request id or None if the pipe failed, send time).
        The anytime solver must stop early enough for its answer to cross the pipe and be
        checked before send_at: deadline_margin is reserved for that as well. Test only: the
        stall testing.inject_after_active picks for this state goes along, logged."""
        t_req = self.clock()
        cap = math.inf if self.cfg.testing.lockstep_plant else self.cfg.controller.time_budget
        budget = min(cap, max(send_at - t_req - self.cfg.timing.deadline_margin, 0.0))
        stall = NO_STALL
        inj = self._injector
        if inj is not None:
            stall = inj.pick(seq64)
            if stall:
                self.log.emit("warning", "injection", seq64=seq64, stall=STALL_NAMES[stall],
                              burst=inj.burst, position=seq64 - inj.burst_start,
                              after_active=inj.plan.after_active)
        try:
            return w.request(seq64, meas, budget, t_req, stall), t_req
        except (OSError, ValueError):
            self._worker_down = True
            return None, t_req

    def _await_answer(self, w: Worker, rid: int | None, send_at: float, deadline: float
                      ) -> tuple[Outcome, Answer | None]:
        """The answer to request ``rid`` by ``send_at`` and what it is: NONE (none in time, or
        no request went out), LATE (received after the cycle's ``deadline``: discarded, as if
        it had not come), ERROR or FORCES (with the answer)."""
        ans = None
        if rid is not None:
            try:
                # (spin only when set: subclasses may override wait(rid, t, clock))
                ans = (w.wait(rid, send_at, self.clock, self._spin) if self._spin
                       else w.wait(rid, send_at, self.clock))
            except (OSError, ValueError):
                self._worker_down = True
        if ans is None:
            return Outcome.NONE, None
        if ans.received > deadline + self.late_after:
            # already queued when the wait began, but past the cycle's deadline (the
            # loop picked the state up late, or the inline call overran): a late answer
            # is discarded and the cycle falls back, as if it had not come at all
            w.late_discarded += 1
            return Outcome.LATE, None
        return (Outcome.ERROR if ans.status == ERROR else Outcome.FORCES), ans

    def _poll_worker(self) -> bool:
        """Whether the solver is ready now, without blocking (a WorkerError: logged once, down)."""
        assert self.worker is not None
        try:
            return self.worker.poll_ready(0.0)
        except WorkerError as exc:
            if not self._worker_down:
                self.log.emit("error", "worker_failed", error=str(exc))
            self._worker_down = True
            return False

    def _maybe_restart_worker(self, now: float) -> None:
        """Between cycles (``now``: monotonic s): drop late answers, reap, and restart a dead or
        hung solver, at most once per timing.worker_restart_after."""
        w = self.worker
        if w is None:
            return
        if w.ready:
            w.drain(self.clock)  # late answers also in cycles that did not ask (not ACTIVE)
        w.reap()  # a solver process killed by a restart, once it has exited (non-blocking)
        if now - self._last_restart < self.cfg.timing.worker_restart_after:
            return  # back off: at most one restart per worker_restart_after
        dead = w.dead
        hung = w.oldest_age(now) > self.cfg.timing.worker_restart_after
        if dead or hung:
            self._last_restart = now
            self.log.emit("error", "worker_restart", dead=dead, hung=hung,
                          oldest_age_s=round(w.oldest_age(now), 4), pid=w.pid)
            w.restart()
            self.stats.worker_restarts = w.restarts
            self._worker_down = False

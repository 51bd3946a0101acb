"""The 200 Hz control loop: receive a state, ask the solver process, check, send on time.

One thread does all the timing-relevant work (openpilot controlsd style): it blocks on the bus,
feeds each frame to the wire (codec receiver), and when state n is complete it

1. runs the watchdog (sequence, arrival interval, content) to get the mode;
2. computes and encodes the passive fallback for n *before* asking the solver;
3. in ACTIVE mode sends n to the solver process and waits for the answer until
   ``deadline - deadline_margin`` (deadline = arrival of n's first frame + ``timing.deadline``);
4. sends the command controller/daemon/decision.py decides from the cycle's facts: the checked
   answer (safety layer, on the quantised forces) or a fallback -- nothing if the state is by
   then as old as the alias window (checked again right before the send).

Everything the solver does happens in another process, so a solver stuck in C code holding its
GIL cannot delay step 4. Between states the loop sends the 10 Hz status frame, the fail-safe
frames in FAILSAFE, pings the systemd watchdog (only after a cycle met its deadline) and runs
young-generation GC. No logging or file I/O happens inside a cycle: log records are queued to
the logger thread, statistics are plain counters and preallocated rings.

The parts, one concern a module: ``loop_base`` (what the loop owns, built from the config, and
the helpers every part uses), this module (one state's cycle: admit, decide, transmit,
account), ``decision`` (which command a state gets: a pure function of the cycle's facts),
``skipped`` (a state skipped unsolved), ``supervision`` (asking the solver executor, its
restart), ``frames`` (the frames of a read batch to the wire and the watchdog), ``runloop``
(the run loop, the status and fail-safe frames, shutdown) and ``realtime_setup``.
"""

from __future__ import annotations

import gc
import math

import can
import numpy as np

from controller.daemon import safety as S
from controller.daemon import watchdog as W
from controller.daemon.decision import (
    LATE_SEND,
    CycleInputs,
    Decision,
    Forces,
    Outcome,
    decide,
    in_alias_window,
    solver_forces_late,
)
from controller.daemon.loop_base import LOCKSTEP_MAX_SPREAD
from controller.daemon.realtime_setup import RealtimeReport, setup_realtime
from controller.daemon.runloop import RunMixin
from controller.daemon.skipped import SkipMixin
from controller.daemon.supervision import WorkerMixin
from controller.daemon.wire import CommandMode, StateEvent
from controller.daemon.worker import Worker
from plant.state import Measurement

# re-exported: the loop's set-up as imported from here (tests, hil)
__all__ = ["LOCKSTEP_MAX_SPREAD", "ControlLoop", "RealtimeReport", "setup_realtime"]

GC_EVERY = 20  # cycles between young-generation collections (outside the cycle)
GC_FULL_EVERY = 2000  # cycles between full collections of the unfrozen objects
_FALLBACK = CommandMode.FALLBACK_DEADLINE_MISS  # the ACTIVE cycle's frame encoded before asking


class _Cycle:
    """What one state's cycle carries from :meth:`ControlLoop._admit` through decide and
    transmit to account (monotonic s; ``v``, ``forces``: N_DAMPERS arrays)."""

    __slots__ = ("now", "t_arr", "deadline", "send_at", "seq64", "rate_ref", "mode", "worker",
                 "rid", "t_req", "v", "passive_u", "forces", "cmd_mode", "msg", "fallback",
                 "reason", "solve", "solve_cpu", "roundtrip", "t_answer", "sent", "t_sent")

    def __init__(self, now: float, t_arr: float, deadline: float, send_at: float, seq64: int,
                 rate_ref: tuple[np.ndarray | None, float | None], mode: W.Mode,
                 worker: Worker | None, rid: int | None, t_req: float,
                 v: np.ndarray, passive_u: np.ndarray) -> None:
        self.now, self.t_arr, self.deadline, self.send_at = now, t_arr, deadline, send_at
        self.seq64, self.rate_ref, self.mode, self.worker = seq64, rate_ref, mode, worker
        self.rid, self.t_req, self.v, self.passive_u = rid, t_req, v, passive_u
        self.forces: np.ndarray = passive_u
        self.cmd_mode = _FALLBACK
        self.msg: can.Message  # encoded by ControlLoop._ask_solver / _decide
        self.fallback: can.Message | None = None  # ACTIVE: the deadline fallback, same counter
        self.reason = ""
        self.solve = self.solve_cpu = self.roundtrip = self.t_answer = math.nan
        self.sent = False
        self.t_sent = math.nan


class ControlLoop(RunMixin, SkipMixin, WorkerMixin):
    """The daemon's control loop: one state's cycle here, the rest in its mixins (module
    docstring); built by :class:`controller.daemon.loop_base.LoopBase`."""

    # -- one cycle ----------------------------------------------------------------------------
    def on_state(self, ev: StateEvent, superseded: bool = False, newer: int = 0) -> None:
        """One complete state: a cycle, unless it is stale (older than timing.max_state_age
        at pick-up) or superseded.

        The cycle in four steps: :meth:`_admit` (skip or check the state, the watchdog's
        verdict), :meth:`_decide` (the facts -- in ACTIVE the solver's answer through the
        safety layer -- and the command they decide: controller/daemon/decision.py),
        :meth:`_transmit` (the send, unless the state is as old as the alias window) and
        :meth:`_account` (bookkeeping only, after the send).

        Args:
            superseded: a newer state was read in the same batch.
            newer: sequence steps from it to the newest state of its batch (0: the newest).
        """
        cy = self._admit(ev, superseded, newer)
        if cy is None:
            return
        d = self._decide(cy, ev)
        if self._transmit(cy, ev, d):
            self._account(cy, ev)

    def _admit(self, ev: StateEvent, superseded: bool, newer: int) -> _Cycle | None:
        """The state's timing, the skip of a stale or superseded state (answered at once or
        not at all), the speculative solver request, the plausibility checks and the
        watchdog. None: no cycle follows (skipped, or not to be answered)."""
        now = self.clock()
        t_arr = min(ev.t_arrival, now)
        deadline = t_arr + self.cfg.timing.deadline
        send_at = deadline - self.cfg.timing.deadline_margin
        if self.cfg.testing.lockstep_plant:
            # simulated time: the plant waits for this answer, so the loop waits for its
            # solver (and gives it no budget): the answers then depend on the states only,
            # as in the offline loop (the wall-clock deadline is the real-time runs' test)
            send_at = max(send_at, t_arr + self.cfg.testing.lockstep_solve_wait)
        st = self.stats
        st.states += 1
        rate_ref = self.safety.rate_reference()
        seq64 = self._unwrap(ev.seq)
        faults = list(ev.faults)
        age = now - ev.t_arrival
        st.worst_pickup.offer(age, seq64, now)
        late = superseded or age > self.max_state_age
        if late and not faults:
            # a state skipped unsolved gets the fresh path's checks (range, and consistency
            # with the previous valid state): an implausible or inconsistent one is bad input
            # (not answered, not valid input for the watchdog) on the path below, like a fresh
            # one
            faults = W.plausibility_faults(ev.meas, self._prev_state(seq64, t_arr), self.plaus)
        if late and not faults:
            # The loop got to this state too late to solve it within its deadline (the daemon
            # lagged: stall, burst, slow host), or it already holds a newer one. Not solved:
            # the loop moves on to the newest. Answered at once with the passive command
            # marked FALLBACK_DEADLINE_MISS (timing.answer_skipped) while it is younger than
            # the alias window, so the cycle has a command and the bus says it was missed;
            # older than that its 4-bit state_seq could name a newer state: left unanswered,
            # the ECU's command timeout covers the gap (decision.decide, rule 1).
            answered = self._answer_skipped(ev, seq64, t_arr, deadline, superseded, newer,
                                            now - t_arr)
            self._skip_stale(ev, seq64, now, age, superseded, answered=answered, newer=newer)
            if W.REPEATED not in self.wd.last_kinds:
                # valid input (the watchdog's on_skipped): the previous state of the next one
                self._prev_meas, self._prev_seq64, self._prev_t = ev.meas, seq64, t_arr
            return None
        if self._stale_run:
            self.log.emit("info", "stale_run_end", skipped=self._stale_run, seq64=seq64)
            self._stale_run = 0
        w = self.worker
        rid: int | None = None
        t_req = math.nan
        if (not faults and self.wd.mode == W.Mode.ACTIVE and w is not None and w.ready
                and self.cfg.timing.speculative_request):
            # Speculative request: a clean state in ACTIVE mode almost always stays ACTIVE, so
            # the solve starts now and overlaps the checks below; if the checks degrade the
            # daemon, the answer is discarded when it arrives.
            w.drain(self.clock)
            if w.outstanding < self.cfg.timing.max_outstanding:
                rid, t_req = self._request(w, seq64, ev.meas, send_at)
        if not faults:
            faults += W.plausibility_faults(ev.meas, self._prev_state(seq64, t_arr), self.plaus)
        before = self.wd.mode
        mode, answer = self.wd.on_state(t_arr, ev.seq, faults)
        for f in faults:
            st.input_faults[f] += 1
        if ev.sensors or self._sensors_now:
            self._sensor_faults(ev.sensors, seq64)
        self._mode_changed(before, seq64)
        if not answer or mode != W.Mode.ACTIVE:
            if rid is not None and w is not None:
                w.discard(rid)
                rid = None
        if not answer:
            st.unanswered += 1
            return None
        self._prev_meas, self._prev_seq64, self._prev_t = ev.meas, seq64, t_arr
        v = np.asarray(ev.meas.damper_velocity, dtype=float)
        passive_u, _ = self.safety.passive(v)
        return _Cycle(now, t_arr, deadline, send_at, seq64, rate_ref, mode, w, rid, t_req, v,
                      passive_u)

    def _prev_state(self, seq64: int, t_arr: float) -> Measurement | None:
        """The previous valid state for the consistency check of state ``seq64`` (arrived at
        ``t_arr``): the last one taken as valid input (answered, or skipped clean), if it is
        state seq64 - 1 and arrived at most watchdog.late_after before; else None."""
        if self._prev_seq64 == seq64 - 1 and t_arr - self._prev_t <= self.wd.cfg.late_after:
            return self._prev_meas
        return None

    def _decide(self, cy: _Cycle, ev: StateEvent) -> Decision:
        """The command of an admitted state: its facts (in ACTIVE with a solver: the solver
        asked, its answer checked; the state's age at pick-up) to :func:`decision.decide`;
        sets ``cy.cmd_mode``, ``cy.reason``, ``cy.forces`` and encodes ``cy.msg``. A passive
        command is recorded as the safety layer's rate reference."""
        outcome, verdict = Outcome.NOT_ASKED, None
        active = cy.mode == W.Mode.ACTIVE and self.worker is not None
        if active:
            outcome, verdict = self._ask_solver(cy, ev)
        accepted, why = (False, "") if verdict is None else (
            verdict.accepted, verdict.reasons[0] if verdict.reasons else "")
        d = decide(CycleInputs(cy.mode, self.wd.last_kinds, self.worker is not None, outcome,
                               accepted, why, self.passive_controller, "", True, 0,
                               cy.now - cy.t_arr, self.alias_age))  # (positional: cheaper)
        assert d.mode is not None  # a cycle always has a mode (only a skip sends nothing)
        cy.cmd_mode, cy.reason = d.mode, d.reason
        if d.forces is Forces.CHECKED and verdict is not None:
            cy.forces = verdict.forces
        if not active:
            self.safety.record(cy.passive_u, cy.now)
            cy.msg = self._encode(cy.forces, cy.cmd_mode, ev.seq)
            return d
        if cy.cmd_mode != _FALLBACK or d.forces is not Forces.PASSIVE:
            # not the fallback encoded before asking: the same E2E counter as that one, which
            # stays at hand for a send found past the deadline (decision rule 5)
            cy.fallback = cy.msg
            cy.msg = self._encode(cy.forces, cy.cmd_mode, ev.seq, counter=cy.msg.data[1] & 0x0F)
        if d.forces is Forces.PASSIVE:
            self.safety.record(cy.passive_u, self.clock())  # what is sent: the fallback
        return d

    def _ask_solver(self, cy: _Cycle, ev: StateEvent) -> tuple[Outcome, S.Verdict | None]:
        """ACTIVE: the fallback frame is encoded before asking (sent as it is if no answer
        comes); the solver's answer by ``cy.send_at``, its forces through the safety layer."""
        w = cy.worker
        assert w is not None
        cy.msg = self._encode(cy.passive_u, _FALLBACK, ev.seq)  # ready before asking
        if cy.rid is None and w.ready:
            w.drain(self.clock)
        if cy.rid is None and not w.ready and not self._poll_worker():
            return Outcome.DOWN, None  # no solver process (dead, or restarting)
        if cy.rid is None and w.outstanding >= self.cfg.timing.max_outstanding:
            return Outcome.BUSY, None
        if cy.rid is None:  # unless the speculative request already went out
            cy.rid, cy.t_req = self._request(w, cy.seq64, ev.meas, cy.send_at)
        outcome, ans = self._await_answer(w, cy.rid, cy.send_at, cy.deadline)
        if ans is None:
            return outcome, None
        cy.t_answer = ans.received
        cy.roundtrip = cy.t_answer - cy.t_req
        cy.solve, cy.solve_cpu = ans.solve_s, ans.cpu_s
        if outcome is not Outcome.FORCES:
            return outcome, None
        return outcome, self._check_answer(cy.v, ans.forces)

    def _check_answer(self, v: np.ndarray, u: np.ndarray) -> S.Verdict:
        """The solver's forces ``u`` for damper velocity ``v`` through the safety layer:
        saturated onto the region (with safety.saturate_demand), 0 N inside the velocity dead
        band, then checked (the verdict's rejections counted)."""
        st = self.stats
        if self.cfg.safety.saturate_demand and np.all(np.isfinite(u)):
            sat = self.region.saturate(v, u)
            if np.any(np.abs(sat - u) > self.limits.region_tolerance):
                st.demands_saturated += 1
            u = sat
        if self.limits.velocity_deadband:
            # a damper whose velocity sign the estimate cannot tell: 0 N
            u = np.where(self.safety.band(v), 0.0, u)
        verdict = self.safety.check(u, v, self.clock(), True)
        for r in verdict.reasons:
            st.safety_rejections[r] += 1
        return verdict

    def _transmit(self, cy: _Cycle, ev: StateEvent, d: Decision) -> bool:
        """The last age check (decision rule 4, again at the send) and the send; False: not
        sent, the state would be as old as the alias window when the command reaches the bus
        (counted as stale instead)."""
        st = self.stats
        t_check = self.clock()
        age_at_send = t_check - cy.t_arr
        if not (d.send and in_alias_window(age_at_send, self.alias_age)):
            # Fresh at pick-up, but the loop stalled before the send (descheduled, host stall):
            # the answer would reach the ECU when its state_seq may already name a newer state.
            # Not sent; counted as stale; the rate reference and the E2E counter are as if
            # this command had never been made.
            self.safety.restore_rate_reference(cy.rate_ref)
            self._reuse_counter = cy.msg.data[1] & 0x0F
            st.late_unsent += 1
            self._skip_stale(ev, cy.seq64, cy.now, age_at_send, False, counted_state=True)
            return False
        if age_at_send > st.answer_age_max:
            st.answer_age_max = age_at_send
        if cy.fallback is not None and solver_forces_late(cy.cmd_mode, t_check,
                                                          cy.deadline + self.late_after):
            self._late_send(cy, t_check)
        cy.sent = self._send(cy.msg)
        cy.t_sent = self.clock()
        if cy.sent and self._wire_commanded is not None:
            self._wire_commanded(ev.seq, cy.forces, cy.cmd_mode.name)
        return True

    def _late_send(self, cy: _Cycle, t: float) -> None:
        """Decision rule 5: the solver's forces found past the deadline at the send (the loop
        was preempted after the answer) are replaced by the deadline fallback encoded before
        asking (same E2E counter), and the rate reference by the passive law sent at ``t``."""
        self.safety.restore_rate_reference(cy.rate_ref)
        self.safety.record(cy.passive_u, t)
        assert cy.fallback is not None
        cy.msg, cy.forces = cy.fallback, cy.passive_u
        cy.cmd_mode, cy.reason = _FALLBACK, LATE_SEND.reason
        self.stats.late_sends += 1

    def _account(self, cy: _Cycle, ev: StateEvent) -> None:
        """The cycle is over: bookkeeping only (counters, rings, the watchdog ping, the
        command hook, garbage collection, a worker restart when due)."""
        st = self.stats
        t_sent = cy.t_sent
        st.worst_cycle.offer(t_sent - cy.now, cy.seq64, t_sent)
        self._answered += 1
        self._count_command(ev.seq, cy.seq64, cy.t_arr, t_sent, cy.cmd_mode, cy.reason)
        if math.isfinite(cy.solve):
            st.r_solve.put(cy.solve)
            st.solve.observe(cy.solve)
            st.r_roundtrip.put(cy.roundtrip)
            st.r_solve_cpu.put(cy.solve_cpu)
            st.roundtrip.observe(cy.roundtrip)
            self._last_solve = cy.solve
            self._solve_max_window = max(self._solve_max_window, cy.solve)
        if self.worker is not None:
            st.late_answers = self.worker.late_discarded
        if t_sent > cy.deadline or not cy.sent:
            st.deadline_misses += 1
        else:
            self.pinger.tick(t_sent)  # only after a cycle that met its deadline
        if self.on_command is not None:
            self.on_command(cy.msg, {"seq": ev.seq, "seq64": cy.seq64, "mode": cy.cmd_mode,
                                     "reason": cy.reason, "t_arrival": cy.t_arr,
                                     "t_sent": t_sent, "sent": cy.sent,
                                     "t_start": cy.now, "deadline": cy.deadline,
                                     "t_drained": self._t_drained,
                                     "forces": np.asarray(cy.forces), "v": cy.v,
                                     "solve": cy.solve, "solve_cpu": cy.solve_cpu,
                                     "roundtrip": cy.roundtrip, "t_request": cy.t_req,
                                     "t_answer": cy.t_answer})
        if self._answered % GC_EVERY == 0 and self.cfg.realtime.gc_freeze:
            # right after a command was sent (the slack before the next state): young
            # generation every 20 cycles, everything not frozen every 2000 (10 s)
            gc.collect(2 if self._answered % GC_FULL_EVERY == 0 else 0)
        self._maybe_restart_worker(t_sent)

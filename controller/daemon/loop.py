"""The 200 Hz control loop: receive a state, ask the solver process, check, send on time.

One thread does all the timing-relevant work (openpilot controlsd style): it blocks on the bus,
feeds each frame to the wire (codec receiver), and when state n is complete it

1. runs the watchdog (sequence, arrival interval, content) to get the mode;
2. computes and encodes the passive fallback for n *before* asking the solver;
3. in ACTIVE mode sends n to the solver process and waits for the answer until
   ``deadline - deadline_margin`` (deadline = arrival of n's first frame + ``timing.deadline``);
4. sends either the checked answer (safety layer, on the quantised forces) or the fallback.

Everything the solver does happens in another process, so a solver stuck in C code holding its
GIL cannot delay step 4. Between states the loop sends the 10 Hz status frame, the fail-safe
frames in FAILSAFE, pings the systemd watchdog (only after a cycle met its deadline) and runs
young-generation GC. No logging or file I/O happens inside a cycle: log records are queued to
the logger thread, statistics are plain counters and preallocated rings.
"""

from __future__ import annotations

import gc
import math
import time
from collections.abc import Callable
from dataclasses import dataclass

import can
import numpy as np

from controller import realtime
from controller.blas_threads import single_threaded_blas
from controller.daemon import safety as S
from controller.daemon import watchdog as W
from controller.daemon.config import DaemonConfig
from controller.daemon.logs import JsonLog
from controller.daemon.metrics import Stats
from controller.daemon.sdnotify import Notifier, WatchdogPinger
from controller.daemon.wire import (
    FOREIGN_STATUS,
    CommandMode,
    ControllerStatus,
    FrameEvent,
    StateEvent,
    Wire,
    log_due,
)
from controller.daemon.worker import ERROR, Answer, Worker, WorkerError
from dbc.sequence import ANSWER_CYCLES
from plant.damper_region import PassivityRegion
from plant.params import TruckParams
from plant.state import N_DAMPERS, Measurement

# Input faults that make a state "stale" (vs. "bad") in the command mode.
_STALE = {W.LATE, W.MISSING, W.REPEATED, W.TIMEOUT, W.STALE}
_WATCHDOG_MODE_TO_COMMAND = {W.Mode.FAULT: CommandMode.FAULT_LATCHED,
                             W.Mode.FAILSAFE: CommandMode.FAILSAFE_NO_INPUT}
# The fail-safe frame's mode by the watchdog's reason for FAILSAFE (failsafe_cause).
_FAILSAFE_MODE = {W.NO_INPUT: CommandMode.FAILSAFE_NO_INPUT,
                  W.INVALID_INPUT: CommandMode.FAILSAFE_INVALID_INPUT}
GC_EVERY = 20  # cycles between young-generation collections (outside the cycle)
LOCKSTEP_MAX_SPREAD = 1.0  # s, a lockstep state's frame spread (DbcWire.set_max_spread)
GC_FULL_EVERY = 2000  # cycles between full collections of the unfrozen objects
CYCLE_WAIT = 0.001  # s the loop waits in place (at most) for the rest of a state cycle
MAX_BATCH = 256  # frames read from the bus before they are handled (about 50 states)
FOREIGN_STATUS_LOG_EVERY = 100  # foreign_status records: the first ten, then every 100th


@dataclass
class RealtimeReport:
    sched_fifo: bool = False
    affinity: tuple[int, ...] = ()
    warnings: tuple[str, ...] = ()


def setup_realtime(cfg: DaemonConfig) -> RealtimeReport:
    """SCHED_FIFO / affinity for the calling thread (skipped with a warning when denied)."""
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


class _Cycle:
    """What one state's cycle carries from :meth:`ControlLoop._admit` through decide and
    transmit to account (monotonic s; ``v``, ``forces``: N_DAMPERS arrays)."""

    __slots__ = ("now", "t_arr", "deadline", "send_at", "seq64", "rate_ref", "mode", "worker",
                 "rid", "t_req", "v", "passive_u", "forces", "cmd_mode", "msg", "reason",
                 "solve", "solve_cpu", "roundtrip", "t_answer", "sent", "t_sent")

    def __init__(self, now: float, t_arr: float, deadline: float, send_at: float, seq64: int,
                 rate_ref: tuple[np.ndarray | None, float | None], mode: W.Mode,
                 worker: Worker | None, rid: int | None, t_req: float,
                 v: np.ndarray, passive_u: np.ndarray) -> None:
        self.now, self.t_arr, self.deadline, self.send_at = now, t_arr, deadline, send_at
        self.seq64, self.rate_ref, self.mode, self.worker = seq64, rate_ref, mode, worker
        self.rid, self.t_req, self.v, self.passive_u = rid, t_req, v, passive_u
        self.forces: np.ndarray = passive_u
        self.cmd_mode = CommandMode.FALLBACK_DEADLINE_MISS
        self.msg: can.Message  # set by ControlLoop._decide
        self.reason = ""
        self.solve = self.solve_cpu = self.roundtrip = self.t_answer = math.nan
        self.sent = False
        self.t_sent = math.nan


class ControlLoop:
    """Owns the bus, the wire, the worker handle, the safety model and the watchdog."""

    def __init__(self, cfg: DaemonConfig, bus: can.BusABC, wire: Wire,
                 worker: Worker | None,
                 params: TruckParams, log: JsonLog, clock: Callable[[], float] = time.monotonic
                 ) -> None:
        self.cfg, self.bus, self.wire, self.worker, self.log = cfg, bus, wire, worker, log
        self.clock = clock
        d = params.dampers
        s = cfg.safety
        self.region = PassivityRegion.from_params(d)
        tol = s.region_tolerance if s.region_tolerance is not None else \
            0.5 * wire.force_resolution + 1e-6
        self.limits = S.SafetyLimits(
            force_max=(s.force_max if s.force_max is not None
                       else S.grid_floor(d.f_max, wire.force_resolution)),
            force_rate_max=s.force_rate_max,
            passive_coefficient=(s.passive_coefficient if s.passive_coefficient is not None
                                 else d.failsafe_coefficient),
            region_tolerance=tol, cycle_time=cfg.timing.period,
            velocity_deadband=(cfg.estimation.velocity_uncertainty
                               if cfg.estimation.estimator != "none" else 0.0))
        ext = wire.is_extended_id
        self.safety = S.SafetyModel(self.region, self.limits, quantize=wire.quantize_forces,
                                    tx_whitelist=(S.TxRule(wire.command_id, wire.command_dlc, ext),
                                                  S.TxRule(wire.status_id, wire.status_dlc, ext)))
        w = cfg.watchdog
        self.wd = W.InputWatchdog(W.WatchdogConfig(
            period=cfg.timing.period, late_after=w.late_after, state_timeout=w.state_timeout,
            recover_cycles=w.recover_cycles, seq_modulus=wire.seq_modulus), t0=clock())
        su, pl = params.suspension, cfg.plausibility
        self.plaus = W.PlausibilityLimits(
            deflection_min=-(max(su.rattle_compression_front, su.rattle_compression_rear)
                             + pl.deflection_margin),
            deflection_max=su.rattle_extension + pl.deflection_margin,
            velocity_max=pl.velocity_max, speed_max=pl.speed_max,
            consistency_tolerance=pl.consistency_tolerance, period=cfg.timing.period)
        self.stats = Stats(cfg.observability.ring_size)
        # the wire's own road-preview counters (DbcWire.preview_counts), shared, not copied
        self.stats.preview = getattr(wire, "preview_counts", self.stats.preview)
        self.sd = Notifier(None if cfg.observability.systemd_notify else "")
        try:
            self.pinger = WatchdogPinger(self.sd)
        except ValueError as exc:  # malformed WATCHDOG_USEC: run without the watchdog
            log.emit("warning", "systemd_watchdog", detail=str(exc))
            self.pinger = WatchdogPinger(self.sd, period=None, env={})
        self.passive_controller = cfg.controller.name == "passive"
        self.rt = RealtimeReport()
        self._stop = False
        self.stop_reason = ""
        self._seq64 = -1
        self._last_wire_seq: int | None = None
        self._prev_meas: Measurement | None = None
        self._prev_seq64 = -10
        self._prev_t = -math.inf
        self._last_cmd_t: float | None = None
        self._last_seq = 0
        self._last_solve = 0.0
        self._solve_max_window = 0.0
        self._fallback_total = 0
        self._answered = 0
        self._worker_down = False
        self._last_restart = -math.inf
        self.max_state_age = cfg.timing.state_age_limit
        self._spin = cfg.realtime.busy_poll
        self._t_drained = -math.inf  # when the loop last finished reading the bus queue
        self._loop_stalls = frozenset(cfg.testing.loop_stall_seqs)
        self._stale_run = 0  # consecutive stale states (one log record per run)
        # An answer must be on the bus before its 4-bit state_seq can name a newer state
        # (dbc/sequence.py: the ECU and the audit match within ALIAS_CYCLES, the daemon answers
        # within ANSWER_CYCLES): re-checked right before the send. A lockstep plant sends no
        # newer state meanwhile: no limit.
        self.alias_age = (math.inf if cfg.testing.lockstep_plant
                          else ANSWER_CYCLES * cfg.timing.period)
        # An answer received after its cycle's deadline is discarded (the cycle falls back);
        # a lockstep plant waits for the answer instead (simulated time): never late there.
        self.late_after = math.inf if cfg.testing.lockstep_plant else 0.0
        # A lockstep plant sends the next state only after this one's answer (or its own wait):
        # frames of one cycle spread by a stalled sender cannot mix with a later cycle's, so
        # they are assembled however far apart (a state dropped here would leave the plant
        # waiting for an answer that never comes).
        if cfg.testing.lockstep_plant:
            wire.set_max_spread(LOCKSTEP_MAX_SPREAD)
        self._reuse_counter: int | None = None  # E2E counter of an encoded, unsent command
        self.on_command: Callable[[can.Message, dict], None] | None = None  # test hook
        self.on_skip: Callable[[dict], None] | None = None  # test hook: a stale state skipped
        # a wire that estimates the state (SensorWire) is told every state-answering command
        self._wire_commanded: Callable[[int, np.ndarray, str], None] | None = getattr(
            wire, "commanded", None)
        self._sensors_now: tuple[tuple[str, str], ...] = ()  # faulty sensors, last state
        self.stats.sensor_faults_of = getattr(wire, "sensor_stats", None)

    # -- control ----------------------------------------------------------------------------
    def request_stop(self, reason: str = "signal") -> None:
        self._stop = True
        self.stop_reason = self.stop_reason or reason

    def _unwrap(self, seq: int) -> int:
        """Unwrapped state number: the wire's seq (mod M) accumulated by its forward steps
        (1..M-1; 0 = repeated). A gap of M or more cycles aliases (the frames carry no time);
        the number keys the test injections and the logs, never a safety decision."""
        m = self.wire.seq_modulus
        if self._last_wire_seq is None:
            self._seq64, self._last_wire_seq = seq, seq
            return seq
        d = (seq - self._last_wire_seq) % m
        if d:
            self._seq64 += d
            self._last_wire_seq = seq
        return self._seq64

    def _encode(self, forces: np.ndarray, mode: CommandMode, seq: int,
                counter: int | None = None) -> can.Message:
        """wire.encode_command, reusing the alive counter of a command that was encoded but
        not sent (late_unsent), so the transmitted frames still count +1 each."""
        if counter is None and self._reuse_counter is not None:
            counter, self._reuse_counter = self._reuse_counter, None
        return self.wire.encode_command(forces, mode, seq, counter)

    def _send(self, msg: can.Message) -> bool:
        if not self.safety.tx_allowed(msg.arbitration_id, msg.dlc, msg.is_extended_id):
            self.stats.tx_blocked += 1
            return False
        try:
            self.bus.send(msg, timeout=0.001)
            return True
        except (can.CanError, OSError, ValueError):
            self.stats.tx_errors += 1
            return False

    def _mode_changed(self, before: W.Mode, seq64: int | None = None) -> None:
        """Log a watchdog mode change; ``seq64``: the state (64-bit sequence) that caused it,
        where one did (the HIL checks tie a fallback to the input fault behind it)."""
        if self.wd.mode != before:
            self.stats.mode = int(self.wd.mode)
            self.log.emit("warning" if self.wd.mode != W.Mode.ACTIVE else "info", "mode",
                          old=before.name, new=self.wd.mode.name,
                          faults=dict(self.wd.faults),
                          reason=self.wd.fault_reason or self._sensor_reason() or None,
                          kinds=list(self.wd.last_kinds) if seq64 is not None else None,
                          seq64=seq64)

    # -- one cycle ----------------------------------------------------------------------------
    def on_state(self, ev: StateEvent, superseded: bool = False, newer: int = 0) -> None:
        """One complete state: a cycle, unless it is stale (older than timing.max_state_age
        at pick-up) or superseded (a newer state was read in the same batch). ``newer``: the
        sequence steps from it to the newest state of its batch (0 for the newest).

        The cycle in four steps: :meth:`_admit` (skip or check the state, the watchdog's
        verdict), :meth:`_decide` (the command: the solver's answer through the safety layer,
        or a fallback), :meth:`_transmit` (the last age check and the send), :meth:`_account`
        (bookkeeping only, after the send)."""
        cy = self._admit(ev, superseded, newer)
        if cy is None:
            return
        self._decide(cy, ev)
        if self._transmit(cy, ev):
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
            # the ECU's command timeout covers the gap.
            answered = (self.cfg.timing.answer_skipped and newer < ANSWER_CYCLES
                        and self._answer_skipped(ev, seq64, t_arr, deadline, superseded))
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

    def _decide(self, cy: _Cycle, ev: StateEvent) -> None:
        """The command of an admitted state (``cy.forces``, ``cy.cmd_mode``, ``cy.msg``,
        ``cy.reason``): ACTIVE with a solver, its answer through the safety layer (else the
        cycle's fallback); degraded, the passive command of the watchdog's mode."""
        if cy.mode == W.Mode.ACTIVE and self.worker is not None:
            self._decide_active(cy, ev)
            return
        cy.forces = cy.passive_u
        cy.cmd_mode = self._degraded_mode(cy.mode, list(self.wd.last_kinds))
        cy.reason = cy.cmd_mode.name.lower()
        self.safety.record(cy.passive_u, cy.now)
        cy.msg = self._encode(cy.forces, cy.cmd_mode, ev.seq)

    def _decide_active(self, cy: _Cycle, ev: StateEvent) -> None:
        """ACTIVE: the fallback frame is encoded before asking; the solver's answer, if it
        comes by ``cy.send_at`` and passes the safety layer, replaces it (same E2E counter)."""
        w = cy.worker
        assert w is not None
        fb_mode = CommandMode.FALLBACK_DEADLINE_MISS
        cy.msg = self._encode(cy.passive_u, fb_mode, ev.seq)  # ready before asking
        cy.forces, cy.cmd_mode = cy.passive_u, fb_mode
        if cy.rid is None and w.ready:
            w.drain(self.clock)
        if cy.rid is None and not w.ready and not self._poll_worker():
            # no solver process (dead, or restarting): on the wire a solver failure, not a
            # missed deadline (same E2E counter as the unsent fallback)
            cy.reason, cy.cmd_mode = "worker_down", CommandMode.FALLBACK_SOLVER_FAILURE
            cy.msg = self._encode(cy.passive_u, cy.cmd_mode, ev.seq,
                                  counter=cy.msg.data[1] & 0x0F)
        elif cy.rid is None and w.outstanding >= self.cfg.timing.max_outstanding:
            cy.reason = "worker_busy"
        else:
            ans = self._await_answer(cy, ev, w)
            if ans is None:
                cy.reason = "deadline"
            else:
                cy.t_answer = ans.received
                cy.roundtrip = cy.t_answer - cy.t_req
                cy.solve, cy.solve_cpu = ans.solve_s, ans.cpu_s
                if ans.status == ERROR:
                    cy.reason = "solver_error"
                    cy.cmd_mode = CommandMode.FALLBACK_SOLVER_FAILURE
                else:
                    self._check_answer(cy, ans.forces)
                if cy.cmd_mode != fb_mode:  # same E2E counter as the unsent fallback
                    cy.msg = self._encode(cy.forces, cy.cmd_mode, ev.seq,
                                          counter=cy.msg.data[1] & 0x0F)
        if cy.reason in ("deadline", "worker_busy", "worker_down", "solver_error"):
            self.safety.record(cy.passive_u, self.clock())  # what was sent: the fallback

    def _await_answer(self, cy: _Cycle, ev: StateEvent,
                      w: Worker) -> Answer | None:
        """The solver's answer for this state by ``cy.send_at`` (requested now unless the
        speculative request already went out), or None: none in time, or one received after
        the cycle's deadline (discarded, as if it had not come)."""
        if cy.rid is None:
            cy.rid, cy.t_req = self._request(w, cy.seq64, ev.meas, cy.send_at)
        ans = None
        if cy.rid is not None:
            try:
                # (spin only when set: subclasses may override wait(rid, t, clock))
                ans = (w.wait(cy.rid, cy.send_at, self.clock, self._spin) if self._spin
                       else w.wait(cy.rid, cy.send_at, self.clock))
            except (OSError, ValueError):
                self._worker_down = True
        if ans is not None and ans.received > cy.deadline + self.late_after:
            # already queued when the wait began, but past the cycle's deadline (the
            # loop picked the state up late, or the inline call overran): a late answer
            # is discarded and the cycle falls back, as if it had not come at all
            w.late_discarded += 1
            ans = None
        return ans

    def _check_answer(self, cy: _Cycle, u: np.ndarray) -> None:
        """The solver's forces through the safety layer: saturated onto the region (with
        safety.saturate_demand), 0 N inside the velocity dead band, then checked; accepted as
        ACTIVE (PASSIVE for a passive controller), else the fallback its first reason names."""
        st = self.stats
        v = cy.v
        if self.cfg.safety.saturate_demand and np.all(np.isfinite(u)):
            sat = self.region.saturate(v, u)
            if np.any(np.abs(sat - u) > self.limits.region_tolerance):
                st.demands_saturated += 1
            u = sat
        if self.limits.velocity_deadband:
            # a damper whose velocity sign the estimate cannot tell: 0 N
            u = np.where(self.safety.band(v), 0.0, u)
        verdict = self.safety.check(u, v, self.clock(), True)
        cy.forces = verdict.forces
        if verdict.accepted:
            cy.cmd_mode = (CommandMode.PASSIVE if self.passive_controller
                           else CommandMode.ACTIVE)
        elif verdict.reasons[0] in (S.NON_FINITE, S.BAD_SHAPE):
            cy.reason = verdict.reasons[0]
            cy.cmd_mode = CommandMode.FALLBACK_SOLVER_FAILURE
        else:
            cy.reason = verdict.reasons[0]
            cy.cmd_mode = CommandMode.FALLBACK_SAFETY_REJECT
        for r in verdict.reasons:
            st.safety_rejections[r] += 1

    def _transmit(self, cy: _Cycle, ev: StateEvent) -> bool:
        """The last age check and the send; False: not sent, the answer would be older than
        the alias window when it reaches the bus (counted as stale instead)."""
        st = self.stats
        age_at_send = self.clock() - cy.t_arr
        if age_at_send >= self.alias_age:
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
        cy.sent = self._send(cy.msg)
        cy.t_sent = self.clock()
        if cy.sent and self._wire_commanded is not None:
            self._wire_commanded(ev.seq, cy.forces, cy.cmd_mode.name)
        return True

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

    def _count_command(self, seq: int, seq64: int, t_arr: float, t_sent: float,
                       mode: CommandMode, reason: str) -> None:
        """Counts, latency and period of one state-answering command put on the bus."""
        st = self.stats
        self._last_seq = seq
        latency = t_sent - t_arr
        st.r_latency.put(latency)
        st.latency.observe(latency)
        if self._last_cmd_t is not None:
            st.r_period.put(t_sent - self._last_cmd_t)
            st.worst_period.offer(t_sent - self._last_cmd_t, seq64, t_sent)
        self._last_cmd_t = t_sent
        st.commands[mode.name] += 1
        if reason:
            st.fallbacks[reason] += 1
            self._fallback_total += 1

    def _answer_skipped(self, ev: StateEvent, seq64: int, t_arr: float, deadline: float,
                        superseded: bool) -> bool:
        """Send the passive command for a state the loop skips (stale at pick-up or
        superseded), mode FALLBACK_DEADLINE_MISS (FAULT_LATCHED while latched), fallback
        reason ``superseded`` or ``late_pickup``. True if it went out; False if it is already
        as old as the alias window (not sent: the E2E counter is kept for the next command).
        The passive command is always allowed (safety layer); it is recorded as the rate
        reference, because the ECU applies it at this state's actuation instant."""
        v = np.asarray(ev.meas.damper_velocity, dtype=float)
        forces, _ = self.safety.passive(v)
        mode = (CommandMode.FAULT_LATCHED if self.wd.mode == W.Mode.FAULT
                else CommandMode.FALLBACK_DEADLINE_MISS)
        msg = self._encode(forces, mode, ev.seq)
        age = self.clock() - t_arr
        if age >= self.alias_age:
            self._reuse_counter = msg.data[1] & 0x0F
            return False
        st = self.stats
        if age > st.answer_age_max:
            st.answer_age_max = age
        sent = self._send(msg)
        t_sent = self.clock()
        self.safety.record(forces, t_sent)
        if sent and self._wire_commanded is not None:
            self._wire_commanded(ev.seq, forces, mode.name)
        reason = "superseded" if superseded else "late_pickup"
        st.stale_answered += 1
        self._count_command(ev.seq, seq64, t_arr, t_sent, mode, reason)
        if t_sent > deadline or not sent:
            st.deadline_misses += 1
        if self.on_command is not None:
            self.on_command(msg, {"seq": ev.seq, "seq64": seq64, "mode": mode,
                                  "reason": reason, "t_arrival": t_arr, "t_sent": t_sent,
                                  "sent": sent,
                                  "t_start": t_sent, "deadline": deadline,
                                  "t_drained": self._t_drained, "forces": np.asarray(forces),
                                  "v": v, "solve": math.nan, "solve_cpu": math.nan,
                                  "roundtrip": math.nan, "t_request": math.nan,
                                  "t_answer": math.nan})
        return True

    def _skip_stale(self, ev: StateEvent, seq64: int, now: float, age: float,
                    superseded: bool, counted_state: bool = False,
                    answered: bool = False, newer: int = 0) -> None:
        """``counted_state``: the watchdog already took the state as valid input (an answer
        dropped at the send): only the counts and the hooks. ``answered``: a passive fallback
        went out for it (:meth:`_answer_skipped`): skipped, but not unanswered."""
        st = self.stats
        st.unanswered += not answered
        st.stale_skipped += 1
        st.stale_superseded += superseded
        st.stale_age_max = max(st.stale_age_max, age)
        if counted_state:
            st.input_faults[W.STALE] += 1
        else:
            before = self.wd.mode
            self.wd.on_skipped(min(ev.t_arrival, now), ev.seq)
            # its sequence kinds (a gap, a repeat, late) are the watchdog's counts only, as
            # for a solved state: input_faults would otherwise depend on the read batches
            st.input_faults[W.STALE] += 1
            self._mode_changed(before, seq64)
        if not self._stale_run:
            self.log.emit("warning", "stale_state", seq=ev.seq, seq64=seq64,
                          age_ms=round(age * 1e3, 3), superseded=superseded,
                          answered=answered,
                          max_state_age_ms=round(self.max_state_age * 1e3, 3))
        self._stale_run += 1
        if self.on_skip is not None:
            self.on_skip({"seq": ev.seq, "seq64": seq64, "age": age,
                          "t_arrival": min(ev.t_arrival, now), "t_start": now,
                          "superseded": superseded, "answered": answered, "newer": newer,
                          "v": np.asarray(ev.meas.damper_velocity, dtype=float)})

    def _request(self, w: Worker, seq64: int, meas: Measurement, send_at: float
                 ) -> tuple[int | None, float]:
        """Send one state to the solver; (request id or None if the pipe failed, send time).
        The anytime solver must stop early enough for its answer to cross the pipe and be
        checked before send_at: deadline_margin is reserved for that as well."""
        t_req = self.clock()
        cap = math.inf if self.cfg.testing.lockstep_plant else self.cfg.controller.time_budget
        budget = min(cap, max(send_at - t_req - self.cfg.timing.deadline_margin, 0.0))
        try:
            return w.request(seq64, meas, budget, t_req), t_req
        except (OSError, ValueError):
            self._worker_down = True
            return None, t_req

    @staticmethod
    def _degraded_mode(mode: W.Mode, faults: list[str]) -> CommandMode:
        if mode in _WATCHDOG_MODE_TO_COMMAND:
            return _WATCHDOG_MODE_TO_COMMAND[mode]
        if not faults:
            return CommandMode.FALLBACK_RECOVERING
        if set(faults) <= _STALE:
            return CommandMode.FALLBACK_STALE_INPUT
        return CommandMode.FALLBACK_BAD_INPUT

    def _poll_worker(self) -> bool:
        assert self.worker is not None
        try:
            return self.worker.poll_ready(0.0)
        except WorkerError as exc:
            if not self._worker_down:
                self.log.emit("error", "worker_failed", error=str(exc))
            self._worker_down = True
            return False

    def _maybe_restart_worker(self, now: float) -> None:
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

    # -- between cycles -----------------------------------------------------------------------
    def _sensor_faults(self, found: tuple[tuple[str, str], ...], seq64: int) -> None:
        """Count the sensors an estimated state found faulty; log when the set changes."""
        for key in found:
            self.stats.sensor_faults[key] += 1
        if found != self._sensors_now:
            self.log.emit("warning" if found else "info",
                          "sensor_fault" if found else "sensor_ok", seq64=seq64,
                          sensors=[f"{c}/{k}" for c, k in found],
                          cleared=[f"{c}/{k}" for c, k in self._sensors_now
                                   if (c, k) not in found])
            self._sensors_now = found

    def _sensor_reason(self) -> str:
        """The faulty sensors of the last state as text, e.g. 'sensor height_fl stuck'."""
        return ", ".join(f"sensor {c} {k}" for c, k in self._sensors_now)

    def on_frame_event(self, ev: FrameEvent, now: float) -> None:
        if ev.kind == "unknown_id":
            self.stats.unknown_frames += 1
            return
        if ev.kind == FOREIGN_STATUS:  # counted and logged; not state input: no fault
            n = self.stats.foreign_status_frames = self.stats.foreign_status_frames + 1
            if log_due(n, FOREIGN_STATUS_LOG_EVERY):
                self.log.emit("warning", FOREIGN_STATUS, id=f"0x{ev.arbitration_id:08X}",
                              detail=ev.detail, count=n)
            return
        before = self.wd.mode
        if ev.kind == "own_id":
            self.stats.own_id_frames += 1
            self.wd.on_own_id(now, f"{ev.detail} (id 0x{ev.arbitration_id:08X})")
        else:
            self.stats.input_faults[ev.kind] += 1
            self.wd.on_frame_fault(now, ev.kind)
        self._mode_changed(before)

    def on_frame(self, msg: can.Message) -> None:
        self.on_frames([msg])

    def on_frames(self, batch: list[can.Message], now: float | None = None) -> None:
        """Feed every frame read in one go; of the states they complete only the newest is a
        cycle (solved): the older ones are skipped as superseded (input fault stale) and, with
        fewer than ANSWER_CYCLES newer states read, answered at once with a passive fallback;
        with more, left unanswered (after a backlog or a burst from the sender the 4-bit
        state_seq could otherwise alias). ``now``: when the
        batch was read (monotonic s; default: now), the local receive time of all its frames
        (one clock read per batch, not per frame: a read costs ~8-20 us inside UML)."""
        t_read = self.clock() if now is None else now
        events: list[StateEvent | FrameEvent] = []
        for msg in batch:
            if (msg.arbitration_id == self.wire.command_id
                    and msg.is_extended_id == self.wire.is_extended_id
                    and not msg.is_error_frame):
                self.stats.own_id_frames += 1
                before = self.wd.mode
                self.wd.on_own_id(t_read,
                                  f"command id 0x{msg.arbitration_id:08X} from another sender")
                self._mode_changed(before)
                continue
            events += self.wire.feed(msg, t_read)
        # sequence steps from each state to the newest of the batch (a burst of states read
        # at once: an older one is answered only while fewer than ANSWER_CYCLES newer ones
        # exist). Counted only over an unbroken chain (+1 each): behind a gap or a repeat
        # the distance is not known (lost states count too, and mod 15 a gap of 16 looks
        # like 1), so such a state counts as too far (left unanswered).
        newer: dict[int, int] = {}
        steps, nxt, broken = 0, None, False
        for i in range(len(events) - 1, -1, -1):
            ev = events[i]
            if isinstance(ev, StateEvent):
                if nxt is not None:
                    d = (nxt - ev.seq) % self.wire.seq_modulus
                    broken |= d != 1
                    steps += d
                newer[i], nxt = (ANSWER_CYCLES if broken else steps), ev.seq
        last = max(newer, default=-1)
        for i, ev in enumerate(events):
            if isinstance(ev, StateEvent):
                self.on_state(ev, superseded=i != last, newer=newer[i])
                if self._loop_stalls and self._seq64 in self._loop_stalls:
                    # test injection: the daemon itself lags after this state (answered or not)
                    self._loop_stalls = self._loop_stalls - {self._seq64}
                    time.sleep(self.cfg.testing.loop_stall_s)
            else:
                self.on_frame_event(ev, self.clock())

    def failsafe_mode(self, now: float) -> CommandMode:
        """The mode of a fail-safe frame at ``now``: FAILSAFE_INVALID_INPUT while state input
        arrives that is not valid (the watchdog's failsafe_cause), else FAILSAFE_NO_INPUT."""
        return _FAILSAFE_MODE[self.wd.failsafe_cause(now)]

    def send_failsafe(self, mode: CommandMode = CommandMode.FAILSAFE_NO_INPUT) -> None:
        """Zero forces (passive at any velocity): the damper applies its own fail-safe law."""
        zero = np.zeros(N_DAMPERS)
        self.safety.record(zero, self.clock())
        if self._send(self._encode(zero, mode, self._last_seq)):
            self.stats.failsafe_frames += 1
            self.stats.commands[mode.name] += 1

    def send_status(self) -> None:
        m = self.wd.mode
        cmd_mode = {W.Mode.ACTIVE: (CommandMode.PASSIVE if self.passive_controller
                                    else CommandMode.ACTIVE),
                    W.Mode.DEGRADED: CommandMode.FALLBACK_RECOVERING,
                    W.Mode.INIT: CommandMode.FALLBACK_RECOVERING,
                    W.Mode.FAILSAFE: self.failsafe_mode(self.clock()),
                    W.Mode.FAULT: CommandMode.FAULT_LATCHED}[m]
        status = ControllerStatus(
            mode=cmd_mode, solve_time=self._last_solve, solve_time_max=self._solve_max_window,
            deadline_misses=self.stats.deadline_misses, fallbacks=self._fallback_total,
            fault_latched=m == W.Mode.FAULT, foreign_sender=self.stats.own_id_frames > 0,
            input_degraded=m in (W.Mode.DEGRADED, W.Mode.FAILSAFE),
            rt_sched=self.rt.sched_fifo)
        self._solve_max_window = 0.0
        try:
            msg = self.wire.encode_status(status)
        except ValueError:
            return
        if self._send(msg):
            self.stats.status_frames += 1

    def run(self) -> dict:
        """Run until :meth:`request_stop` (signal) or a testing limit; returns the summary."""
        cfg = self.cfg
        self.rt = setup_realtime(cfg)
        for w in self.rt.warnings:
            self.log.emit("warning", "realtime", detail=w)
        if cfg.realtime.gc_freeze:
            gc.collect()
            gc.freeze()
            gc.disable()
        self.sd.ready(f"controller {cfg.controller.name} on {cfg.bus.interface}:"
                      f"{cfg.bus.channel}")
        t_start = self.clock()
        self.wd.t0 = t_start
        self.log.emit("info", "ready", sched_fifo=self.rt.sched_fifo,
                      affinity=list(self.rt.affinity), controller=cfg.controller.name,
                      worker_pid=self.worker.pid if self.worker else None)
        period = cfg.timing.period
        next_status = t_start + cfg.observability.status_period
        next_failsafe: float | None = None
        max_cycles = cfg.testing.max_cycles
        max_seconds = cfg.testing.max_seconds
        pending = getattr(self.wire, "cycle_pending", None)
        try:
            while not self._stop:
                now = self.clock()
                before = self.wd.mode
                mode = self.wd.tick(now)
                self._mode_changed(before)
                if mode == W.Mode.FAILSAFE:
                    if next_failsafe is None or now >= next_failsafe:
                        self.send_failsafe(self.failsafe_mode(now))
                        next_failsafe = (now if next_failsafe is None else next_failsafe) \
                            + cfg.watchdog.failsafe_period
                        if next_failsafe < now:
                            next_failsafe = now + cfg.watchdog.failsafe_period
                else:
                    next_failsafe = None
                if now >= next_status:
                    self.send_status()
                    next_status += cfg.observability.status_period
                    if next_status < now:
                        next_status = now + cfg.observability.status_period
                for ev in self.wire.poll(now):
                    if isinstance(ev, StateEvent):
                        self.on_state(ev)
                    else:
                        self.on_frame_event(ev, now)
                if max_cycles is not None and self._answered >= max_cycles:
                    self.request_stop("max_cycles")
                    break
                if max_seconds is not None and now - t_start >= max_seconds:
                    self.request_stop("max_seconds")
                    break
                wake = next_status
                if next_failsafe is not None:
                    wake = min(wake, next_failsafe)
                ref = self.wd.last_valid_t if self.wd.last_valid_t is not None else self.wd.t0
                if mode != W.Mode.FAILSAFE:
                    wake = min(wake, ref + self.wd.cfg.state_timeout + 1e-4)
                timeout = min(max(wake - self.clock(), 0.0), period)
                msg = self._next_frame(timeout)
                t_in_place = math.inf  # bound: back to the loop's own duties (set below)
                while msg is not None:
                    # read what is already queued without blocking, then handle it as one
                    # batch (only its newest complete state is answered)
                    batch = [msg]
                    while len(batch) < MAX_BATCH:
                        msg = self.bus.recv(0.0)
                        if msg is None:
                            break
                        batch.append(msg)
                    self._t_drained = t_read = self.clock()
                    if t_in_place == math.inf:
                        t_in_place = t_read + CYCLE_WAIT
                    self.on_frames(batch, t_read)
                    # a cycle half in: wait here for its other frames (they follow within
                    # microseconds) rather than going round the whole loop per frame
                    msg = None
                    if pending is not None and pending() and not self._stop:
                        left = t_in_place - self.clock()
                        if left > 0:
                            msg = self.bus.recv(left)
        finally:
            self.shutdown()
        return self.summary()

    def _next_frame(self, timeout: float) -> can.Message | None:
        """bus.recv(timeout), but with realtime.busy_poll > 0 poll without sleeping in the
        window of +-busy_poll around the next state's expected arrival."""
        spin = self._spin
        last = self.wd.last_state_t
        if spin <= 0 or last is None:
            return self.bus.recv(timeout)
        now = self.clock()
        t0 = last + self.cfg.timing.period - spin
        t1 = min(t0 + 2 * spin, now + timeout)
        if now < t0:
            msg = self.bus.recv(min(timeout, t0 - now))
            if msg is not None or now + timeout <= t0:
                return msg
        while self.clock() < t1:
            msg = self.bus.recv(0.0)
            if msg is not None:
                return msg
        return self.bus.recv(max(now + timeout - self.clock(), 0.0))

    def shutdown(self) -> None:
        """Last command passive (SHUTDOWN, zero forces), tell systemd, stop the worker."""
        self.sd.stopping(self.stop_reason or "stop")
        try:
            self.send_failsafe(CommandMode.SHUTDOWN)
        except Exception as exc:  # noqa: BLE001 - shutting down anyway
            self.log.emit("error", "shutdown_send_failed", error=repr(exc))
        if self.cfg.realtime.gc_freeze:
            gc.enable()
        if self.worker is not None:
            self.worker.stop()

    def summary(self) -> dict:
        s = self.stats.summary()
        s["mode"] = self.wd.mode.name
        s["stop_reason"] = self.stop_reason
        s["watchdog_faults"] = dict(self.wd.faults)
        s["transitions"] = {f"{a}->{b}": n for (a, b), n in self.wd.transitions.items()}
        s["sched_fifo"] = self.rt.sched_fifo
        s["affinity"] = list(self.rt.affinity)
        s["executor"] = getattr(self.worker, "kind", None)
        s["deadline_ms"] = self.cfg.timing.deadline * 1e3
        if self.worker is not None:
            s["worker_skipped"] = self.worker.skipped
            s["speculative_discarded"] = self.worker.discarded
        return s

"""The control loop's run loop and what it sends between states.

:meth:`RunMixin.run` blocks on the bus, reads what is queued as one batch (``on_frames``) and,
between the states, runs the watchdog's timeout, sends the 10 Hz status frame and, in
FAILSAFE, the fail-safe frames (zero forces, mode by controller/daemon/decision.py). On stop it
sends the last command (SHUTDOWN, zero forces) and stops the solver; :meth:`RunMixin.summary`
is its result.
"""

from __future__ import annotations

import gc
import math
import sys

import can
import numpy as np

from controller import realtime
from controller.daemon import decision
from controller.daemon import watchdog as W
from controller.daemon.frames import FrameMixin
from controller.daemon.realtime_setup import setup_realtime
from controller.daemon.wire import CommandMode, ControllerStatus, StateEvent
from plant.state import N_DAMPERS

CYCLE_WAIT = 0.001  # s the loop waits in place (at most) for the rest of a state cycle
MAX_BATCH = 256  # frames read from the bus before they are handled (about 50 states)


def wake_at(now: float, mode: W.Mode, next_status: float, next_failsafe: float | None,
            state_timeout_at: float) -> float:
    """When the run loop must next be back from waiting for a frame.

    The next status frame, the next fail-safe frame (in FAILSAFE), and the watchdog's state
    timeout while it is still ahead and can still fire, i.e. not in FAILSAFE (already timed
    out) or FAULT (latched: the watchdog never times out from there). A moment already past is
    no reason to wake: the loop's tick at ``now`` has dealt with it (a past one kept would make
    every wait 0 s: a busy loop, at SCHED_FIFO a CPU taken from everything below the daemon).

    Args:
        now, next_status: monotonic s.
        next_failsafe: monotonic s (None: not in FAILSAFE).
        state_timeout_at: monotonic s, the last valid state + watchdog.state_timeout.

    Returns:
        Monotonic s.
    """
    wake = next_status if next_failsafe is None else min(next_status, next_failsafe)
    if mode not in (W.Mode.FAILSAFE, W.Mode.FAULT) and state_timeout_at > now:
        wake = min(wake, state_timeout_at + 1e-4)
    return wake


class RunMixin(FrameMixin):
    """The loop's run, its between-state frames, its shutdown and summary."""

    def failsafe_mode(self, now: float) -> CommandMode:
        """The mode of a fail-safe frame at ``now`` (monotonic s): FAILSAFE_INVALID_INPUT while
        state input arrives that is not valid (the watchdog's failsafe_cause), else
        FAILSAFE_NO_INPUT."""
        return decision.failsafe_mode(self.wd.failsafe_cause(now))

    def send_failsafe(self, mode: CommandMode = CommandMode.FAILSAFE_NO_INPUT) -> None:
        """Send zero forces in ``mode`` (passive at any velocity): the damper applies its own
        fail-safe law."""
        zero = np.zeros(N_DAMPERS)
        self.safety.record(zero, self.clock())
        if self._send(self._encode(zero, mode, self._last_seq)):
            self.stats.failsafe_frames += 1
            self.stats.commands[mode.name] += 1

    def send_status(self) -> None:
        """The 10 Hz ControllerStatus frame (mode, solve times, counts, flags)."""
        m = self.wd.mode
        cmd_mode = decision.status_mode(m, self.passive_controller,
                                        self.wd.failsafe_cause(self.clock()))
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
        """Run until :meth:`request_stop` (signal) or a testing limit, then :meth:`shutdown`.

        Returns:
            :meth:`summary`.
        """
        cfg = self.cfg
        self.rt = setup_realtime(cfg)
        self._helpers_realtime(True)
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
                ref = self.wd.last_valid_t if self.wd.last_valid_t is not None else self.wd.t0
                wake = wake_at(now, mode, next_status, next_failsafe,
                               ref + self.wd.cfg.state_timeout)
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
        self._helpers_realtime(False)
        if self.worker is not None:
            self.worker.stop()

    def _helpers_realtime(self, on: bool) -> None:
        """The GIL's hand-over to the loop thread while it runs at SCHED_FIFO (``on``; off:
        back as before). The helper threads, started before the loop took its priority (the
        logger, and ``helper_tids``: the metrics HTTP server, whose request threads inherit its
        policy), run at the loop's priority too: at SCHED_OTHER, preempted (by the solver one
        below the loop, or ordinary load) while one holds the GIL, it would hold up the loop
        until it ran again. And the switch interval is GIL_SWITCH_INTERVAL, so the loop gets
        the GIL from a running holder within about that."""
        if not self.rt.sched_fifo:
            return
        log_tid = getattr(self.log, "native_id", None)
        tids = [(t, "logger thread") for t in (log_tid,) if t is not None]
        tids += [(t, f"helper thread {t}") for t in self.helper_tids]
        if on:
            self._switch_old = sys.getswitchinterval()
            sys.setswitchinterval(min(self._switch_old, realtime.GIL_SWITCH_INTERVAL))
            for tid, who in tids:
                why = realtime.set_fifo(self.cfg.realtime.priority, tid=tid)
                if why is not None:
                    self.rt.warnings += (f"{who} not at SCHED_FIFO: {why}",)
        elif self._switch_old is not None:
            sys.setswitchinterval(self._switch_old)
            self._switch_old = None
            for tid, _ in tids:
                realtime.normal_priority(tid)

    def summary(self) -> dict:
        """The run's summary: the statistics, the mode and its transitions, the set-up.

        Returns:
            ``Stats.summary()`` with mode, stop_reason, watchdog_faults, transitions
            ("A->B": count), sched_fifo, affinity, executor, deadline_ms and, with a worker,
            worker_skipped and speculative_discarded.
        """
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

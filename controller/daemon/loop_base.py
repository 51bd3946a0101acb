"""What the control loop owns and the helpers its parts share.

:class:`LoopBase` builds the loop's parts from the config (the safety model and its limits,
the input watchdog and the plausibility limits, the statistics, the systemd notifier) and holds
the state the cycle, the skipped-state path, the worker supervision, the frame handling and the
run loop share (controller/daemon/loop.py puts them together as ``ControlLoop``). The helpers
here are the ones every part uses: the state number, encoding and sending a command, the mode
change record and the command counts.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable

import can
import numpy as np

from controller.daemon import safety as S
from controller.daemon import watchdog as W
from controller.daemon.config import DaemonConfig
from controller.daemon.injection import InjectionPlan, Injector
from controller.daemon.logs import JsonLog
from controller.daemon.metrics import Stats
from controller.daemon.realtime_setup import RealtimeReport
from controller.daemon.sdnotify import Notifier, WatchdogPinger
from controller.daemon.wire import CommandMode, StateEvent, Wire
from controller.daemon.worker import Worker
from dbc.sequence import ANSWER_CYCLES
from plant.damper_region import PassivityRegion
from plant.params import TruckParams
from plant.state import Measurement

LOCKSTEP_MAX_SPREAD = 1.0  # s, a lockstep state's frame spread (DbcWire.set_max_spread)


class LoopBase:
    """Owns the bus, the wire, the worker handle, the safety model and the watchdog.

    Args:
        cfg: the daemon's config (safety, watchdog, plausibility, timing, testing, ...).
        worker: the solver executor (None: no solver, the passive law only).
        params: the truck (the dampers' region and limits, the rattle space).
        log: the structured log (inside a cycle records are only queued).
        clock: monotonic s.
    """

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
        plan = InjectionPlan.from_testing(cfg.testing)  # testing.inject_after_active
        self._injector: Injector | None = Injector(plan) if plan is not None else None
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
        self._switch_old: float | None = None  # the switch interval before the run (runloop)
        # native ids of the threads besides the logger that take the GIL during the run (the
        # metrics HTTP server's): at SCHED_FIFO they run at the loop's priority (runloop)
        self.helper_tids: list[int] = []
        self._reuse_counter: int | None = None  # E2E counter of an encoded, unsent command
        self.on_command: Callable[[can.Message, dict], None] | None = None  # test hook
        self.on_skip: Callable[[dict], None] | None = None  # test hook: a stale state skipped
        # a wire that estimates the state (SensorWire) is told every state-answering command
        self._wire_commanded: Callable[[int, np.ndarray, str], None] | None = getattr(
            wire, "commanded", None)
        self._sensors_now: tuple[tuple[str, str], ...] = ()  # faulty sensors, last state
        self.stats.sensor_faults_of = getattr(wire, "sensor_stats", None)

    # -- shared helpers ---------------------------------------------------------------------
    def request_stop(self, reason: str = "signal") -> None:
        """Stop the run loop after its pass; the first ``reason`` is the summary's stop_reason."""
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
        """Put a whitelisted frame on the bus; False (counted) if blocked or the send failed."""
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
        if self._injector is not None:  # test only: counts the ACTIVE run before a stall
            self._injector.commanded(seq64, mode is CommandMode.ACTIVE)
        if reason:
            st.fallbacks[reason] += 1
            self._fallback_total += 1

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

    def on_state(self, ev: StateEvent, superseded: bool = False, newer: int = 0) -> None:
        """One complete state: the cycle (``ControlLoop.on_state``, controller/daemon/loop.py)."""
        raise NotImplementedError

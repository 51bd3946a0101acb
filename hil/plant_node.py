"""The plant emulator node: the truck plant on a CAN bus, as sensor node + damper ECU.

Every control period Ts (5 ms) the node samples the plant's 22-state measurement, sends it as
the five TruckState frames (sequence n, E2E counter n mod 15), and acts as the damper ECU for
the DamperCommand frames it receives. Actuation is **time-triggered** (thesis Eq. 3.1, Fig. 3.1,
and the daemon's ``timing.actuation_delay``): the command answering state n is applied at the
actuation instant A_n = t_n + tau_c (default dbc/timing.py's Ts = 5 ms, the thesis's; a
shorter delay puts it between two state instants) and held (zero order) until the
next one, exactly as :func:`hil.offline.run_closed_loop` does. The damper model (lag, Algorithm-1
saturation at the current velocity) is inside the plant, so the bus path and the offline loop
drive the same actuator.

The pieces, one module each:

- hil/plant_config.py: :class:`NodeConfig` and its checks;
- hil/plant_matching.py: the damper ECU's receive side (which state a command answers, the
  flags of those not applied, the after-the-fact re-attribution of an aliased tail, the audit
  fields of each :class:`CommandRecord`, hil/plant_records.py);
- hil/plant_apply.py: the apply rule at each actuation instant A_n (``apply_rule``, a pure
  function: on time, late, hold, the fail-safe law after ``command_timeout_cycles`` missed
  instants, at startup or on the controller's request), and the saturation of a command at
  application (region at the true velocity at A_n);
- hil/plant_frames.py: the messages the node sends: the states (or, ``outputs = "sensors"``,
  the sensor frames), the road preview, DamperStatus;
- this module: :class:`PlantNode`, the clocks, the sends (DamperStatus at the DBC's cycle,
  50 ms), the run and its summary.

Two clocks:

- ``realtime``: the plant is advanced against the wall clock with absolute deadlines (instant
  n at T0 + n Ts, no drift); commands are whatever has arrived by A_n. For HIL and timing.
- ``lockstep``: simulated time. At A_n the node waits (wall time, up to ``lockstep_wait``) for
  the command answering n, then steps; a missing command is a missed instant as above. Once
  the fail-safe law is engaged by the timeout, it waits only ``lockstep_failsafe_wait`` per
  instant (so a dead controller does not stall the run). A run takes as long as the controller
  needs, and gives the offline loop's trajectory within the wire quantisation.

Outputs (``NodeConfig.outputs``): ``state`` sends the 22 model states as the five TruckState
frames (above); ``sensors`` runs the sensor model instead and sends the sensor frames of the DBC
(hil/plant_frames.py). Everything else (commands, matching, actuation, audit, preview,
lockstep) is the same; the audit's margin of a command is then taken at the damper velocity of
the *true* state at its instant (no velocity is sent), and ``saturated_commands`` counts the
commands the damper had to saturate at the true velocity (the passivity clip). Drivers other
than :meth:`PlantNode.run` must call :meth:`PlantNode.on_sample` at every integration point.

State values outside the DBC ranges are clipped (a saturating sensor) and counted. With
``skip_state_after`` set, a realtime state that is already later than that is not sent (and
counted): a sensor node does not burst stale samples after a stall. With ``slip_after`` set,
a realtime instant reached later than that re-bases the node's clock instead (T0 moves by the
lateness, counted in ``clock_slips`` / ``clock_slip_s``): after a stall of the machine (e.g. a
host that deschedules User-Mode Linux) the node sends one late state and continues at the
normal cadence, so no state is skipped and none is burst (a burst of more than 15 states makes
the 4-bit sequence ambiguous). The slip is the real-time simulator's overrun: reported, and
bounded by the soak's verdict.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Sequence
from typing import Any

import can
import numpy as np

from controller.ring import Ring
from dbc import database as dbm
from dbc.codec import Codec, DamperMode
from hil.faults import Fault
from hil.offline import control_grid
from hil.plant_apply import HOW, EcuInputs, apply_rule
from hil.plant_clock import TIMING_RING, NodeClock
from hil.plant_config import CLOCKS, OUTPUTS, NodeConfig, NodeConfigError
from hil.plant_frames import (
    PreviewFrames,
    SensorFrames,
    StateFrames,
    check_state_outputs,
    status_message,
)
from hil.plant_matching import FAILSAFE_REQUEST_MODES, REALIAS_CHAIN, CommandMatcher
from hil.plant_records import CommandRecord, NodeResult
from plant.damper_region import PassivityRegion
from plant.excitation import Excitation
from plant.params import TruckParams
from plant.preview import PreviewParams, PreviewSensor, sensor_for
from plant.sensors.model import N_CHANNELS
from plant.sensors.params import SensorParams
from plant.state import DEFL_RATE
from plant.truck import TruckPlant

# the names this module has always offered (``from hil.plant_node import X``)
__all__ = ["CLOCKS", "FAILSAFE_REQUEST_MODES", "HOW", "OUTPUTS", "PLANT_RECEIVE_IDS",
           "REALIAS_CHAIN", "TIMING_RING", "CommandRecord", "NodeConfig", "NodeConfigError",
           "NodeResult", "PlantNode", "Ring"]

# The only frames the damper ECU acts on: the kernel filter of its socket on SocketCAN
# (dbc.rawcan), so the node is not woken for the states it sends itself or for status frames.
PLANT_RECEIVE_IDS = ((dbm.ID_COMMAND, True),)


def _forward(part: str, name: str, doc: str) -> Any:
    """A node attribute that is ``name`` of its part ``part`` (read and write)."""

    def get(self: PlantNode) -> Any:
        return getattr(getattr(self, part), name)

    def put(self: PlantNode, value: Any) -> None:
        setattr(getattr(self, part), name, value)

    return property(get, put, doc=doc)


class PlantNode:
    """Runs one load case of the plant on a python-can bus (see the module docstring)."""

    def __init__(self, params: TruckParams, excitation: Excitation, bus: can.BusABC,
                 config: NodeConfig | None = None, codec: Codec | None = None,
                 stop: threading.Event | None = None,
                 preview: PreviewSensor | PreviewParams | None = None,
                 sensors: SensorParams | None = None,
                 sensor_faults: Sequence[Fault] = ()) -> None:
        self.params, self.exc, self.bus = params, excitation, bus
        self.cfg = cfg = config or NodeConfig()
        self.codec = codec or Codec()
        self.stop = stop or threading.Event()
        self.plant = TruckPlant(params, "semi-active")
        self.region = PassivityRegion.from_params(params.dampers)
        # road preview sensor (plant/preview.py): its profiles go out as RoadPreview1..4
        self.preview = sensor_for(preview, excitation)
        self.preview_out = PreviewFrames(self.preview, self.codec, cfg.period)
        self._setup_timing()
        lay = self.codec.layouts[dbm.COMMAND_MESSAGE]
        self.force_resolution = float(lay.scales[lay.index("force_fl")])
        self.state_out = StateFrames(self.plant, self.codec)
        self.matcher = CommandMatcher(cfg, self.codec, self.region)
        self._setup_run_state()
        self.sensors_mode = cfg.outputs == "sensors"
        self.sensor_out: SensorFrames | None = None
        if self.sensors_mode:
            self.sensor_out = SensorFrames(cfg, self.plant, excitation, self.codec, sensors,
                                           sensor_faults)
        else:
            check_state_outputs(sensors, sensor_faults)

    def _setup_timing(self) -> None:
        """Control period, actuation delay and status cadence in plant samples / cycles, and
        the samples per RK4 step (hil.offline.control_grid, the offline loop's rule: two, or
        one where the period or tau_c is not a whole number of two-sample steps)."""
        cfg, dt = self.cfg, self.exc.dt
        try:
            self.sub, self.n_ctrl, self.n_delay = control_grid(dt, cfg.period, cfg.tau_c)
        except ValueError as exc:
            raise NodeConfigError(f"plant node timing: {exc}") from None
        # A_n = t_n + tau_c = t_{n + delay_cycles} + delay_rem samples: on a state instant
        # (delay_rem 0) or between two, on an integration point of the plant (sub above)
        self.delay_cycles, self.delay_rem = divmod(self.n_delay, self.n_ctrl)
        self._waited_between = 0.0  # wall s waited at actuation instants since the last state
        st_period = (cfg.status_period if cfg.status_period is not None else
                     self.codec.layouts[dbm.DAMPER_STATUS_MESSAGE].cycle_time)
        self.status_every = max(1, int(round(st_period / cfg.period)))

    def _setup_run_state(self) -> None:
        """The damper ECU's state and the run's counters."""
        self._timed_out = False
        self._how: list[str] = []
        self._modes: list[str] = []
        self._sticky_sat = np.zeros(4, dtype=bool)
        self._damper_mode = DamperMode.STARTUP
        self._t_sent: list[float] = []
        self.states_skipped = 0  # realtime: states not sent, later than skip_state_after
        self.tx_errors = 0
        self.waits = 0.0  # lockstep: wall s spent waiting for commands
        self.clock = NodeClock(self.cfg.period, self.cfg.slip_after)

    # -- the parts' state under the names drivers and tests read (hil/soak/node.py) -------
    records = _forward("matcher", "records", "the command records (hil/plant_matching.py)")
    _answers = _forward("matcher", "answers", "state n -> its (first) answer")
    _sent = _forward("matcher", "sent", "state n -> (wall s before, after its frames, v)")
    _n_next = _forward("matcher", "n_next", "the next state number (sent or skipped so far)")
    realiased = _forward("matcher", "realiased", "answers re-attributed after the fact")
    realiased_applied = _forward("matcher", "realiased_applied", "of those, applied")
    other_frames = _forward("matcher", "other_frames", "frames that are not DamperCommands")
    clipped_states = _forward("state_out", "clipped", "states with a value clipped")
    previews_sent = _forward("preview_out", "sent", "road preview profiles sent")
    previews_out_of_range = _forward("preview_out", "out_of_range",
                                     "profiles sent invalid (a height outside the DBC range)")
    _sensor_faults = _forward("sensor_out", "faults", 'outputs "sensors": the SensorFaults')
    overruns = _forward("clock", "overruns", "realtime: instants reached late (> Ts / 2)")
    clock_slips = _forward("clock", "clock_slips", "realtime: instants that re-based T0")
    slip_s = _forward("clock", "slip_s", "s, realtime: total wall time the clock slipped")
    max_lateness = _forward("clock", "max_lateness", "s, realtime: worst lateness")
    busy = _forward("clock", "busy", "wall s of work per cycle (hil/plant_clock.py)")
    busy_cpu = _forward("clock", "busy_cpu", "the same in thread CPU time")
    send_lateness = _forward("clock", "send_lateness", "s, realtime: deadline to state sent")
    _t_exit = _forward("clock", "t_exit", "monotonic s the previous instant ended")
    _exc_rows = _forward("sensor_out", "exc_rows",
                         'outputs "sensors": the excitation rows the sensors read (a driver of '
                         "segments sets its segment's)")

    # -- bus ------------------------------------------------------------------------------
    def _on_frame(self, msg: can.Message) -> None:
        self.matcher.on_frame(msg)

    def _drain(self, until_wall: float | None) -> None:
        """Receive frames until the monotonic time ``until_wall`` (None: only what is queued)."""
        bus = self.bus
        on_frame = self.matcher.on_frame
        while True:
            if until_wall is None:
                timeout = 0.0
            else:
                timeout = until_wall - time.monotonic()
                if timeout <= 0.0:
                    timeout = 0.0
            msg = bus.recv(timeout)
            if msg is None:
                if until_wall is None or time.monotonic() >= until_wall:
                    return
                continue
            on_frame(msg)
            if until_wall is not None and timeout == 0.0:
                until_wall = None  # past the deadline: take the rest of the queue only

    def _receive_until_answered(self, n: int, t_end: float, poll: float | None) -> None:
        """Receive until state n is answered, stop is set or the monotonic time t_end (each
        receive waits at most ``poll`` s; an empty one ends the wait if poll is None)."""
        answers = self.matcher.answers
        while n not in answers and not self.stop.is_set():
            left = t_end - time.monotonic()
            if left <= 0.0:
                break
            msg = self.bus.recv(left if poll is None else min(left, poll))
            if msg is not None:
                self.matcher.on_frame(msg)
                answers = self.matcher.answers
            elif poll is None:
                break

    def _wait_for_answer(self, n: int, wait: float) -> None:
        """Lockstep: receive until state n is answered or ``wait`` wall seconds passed."""
        t0 = time.monotonic()
        t_end = t0 + wait
        self._drain(None)
        self._receive_until_answered(n, t_end, 0.05)
        self.waits += time.monotonic() - t0

    def _send(self, msg: can.Message) -> None:
        try:
            self.bus.send(msg, timeout=0.005)
        except (can.CanError, OSError, ValueError):
            self.tx_errors += 1

    # -- damper ECU -------------------------------------------------------------------------
    def _actuate(self, n: int, t_sim: float, s: np.ndarray) -> None:
        """Actuation instant A_n: what the damper drives (hil/plant_apply.py), applied."""
        m = self.matcher
        inp = EcuInputs(n=n, due=m.answers.get(n), newest=m.newest_answer,
                        newest_rec=m.answers.get(m.newest_answer),
                        failsafe_requested=m.failsafe_requested,
                        bad_since_valid=m.bad_since_valid > 0,
                        timeout_cycles=self.cfg.command_timeout_cycles,
                        mode=self._damper_mode, timed_out=self._timed_out)
        v_true = self.plant.measure_rows[DEFL_RATE] @ s
        act = apply_rule(inp, v_true, self.region, self.cfg.saturation_tolerance)
        rec = act.record
        if rec is not None:
            assert act.deviation is not None and act.saturated is not None
            rec.applied, rec.t_applied = act.how, t_sim
            rec.saturation = float(act.deviation.max())
            rec.saturated = bool(act.saturated.any())
            self._sticky_sat |= act.saturated
            self.plant.set_command(rec.forces)
        elif act.failsafe_law:
            self.plant.set_command(None)  # the damper's own fail-safe law
        self._timed_out, self._damper_mode = act.timed_out, act.mode
        self._how.append(act.how)
        self._modes.append(act.mode.name)

    def _status(self, s: np.ndarray) -> None:
        sat = self._sticky_sat.copy()
        self._sticky_sat[:] = False
        try:
            self._send(status_message(self.plant, self.codec, s, sat, self._damper_mode))
        except ValueError:
            self.tx_errors += 1

    # -- what the node sends ----------------------------------------------------------------
    def _send_state(self, n: int, k: int, s: np.ndarray) -> float:
        msgs, v_q = self.state_out.frames(n, self.exc, k, s)
        return self._transmit(n, msgs, v_q)

    def _transmit(self, n: int, msgs: list[can.Message], v: np.ndarray) -> float:
        """Send cycle n's frames and keep (send times, damper velocity v) for the matching."""
        t_start = time.time()  # no frame of this state is on the bus before this
        send_many = getattr(self.bus, "send_many", None)
        if send_many is not None:  # dbc.rawcan: the five frames in one syscall
            try:
                send_many(msgs)
            except (can.CanError, OSError, ValueError):
                self.tx_errors += 1
        else:
            for m in msgs:
                self._send(m)
        t_sent = time.time()
        self.matcher.note_sent(n, t_start, t_sent, v)
        self._t_sent.append(t_sent)
        return t_sent

    def on_sample(self, k: int, s: np.ndarray) -> None:
        """outputs "sensors": plant state s at sample k (every integration point): feed the
        sensors' low-pass (plant.sensors SensorStream)."""
        assert self.sensor_out is not None
        self.sensor_out.push(k, s)

    def _send_sensors(self, n: int, k: int, s: np.ndarray, t_sim: float) -> float:
        """Cycle n in sensors mode: one frame of readings, the sensor faults, the frames."""
        out = self.sensor_out
        assert out is not None
        if out.pushed != k:  # a driver that does not call on_sample: feed the instant
            out.pushes_at_instant += 1
            self.on_sample(k, s)
        msgs = out.frames(n, t_sim)
        v_true = self.plant.measure_rows[DEFL_RATE] @ s  # the audit's velocity (none is sent)
        return self._transmit(n, msgs, v_true)

    def _sensor_summary(self) -> dict[str, Any]:
        out = self.sensor_out
        return {} if out is None else out.summary(self.cfg.sensor_seed)

    def _send_preview(self, t_sim: float) -> None:
        """After state n: the newest road preview profile, if not sent yet."""
        for m in self.preview_out.frames(t_sim):
            self._send(m)

    # -- one control instant ----------------------------------------------------------------
    def on_instant(self, n: int, k: int, t_sim: float, s: np.ndarray, send: bool = True) -> None:
        """Control instant n (plant sample k, simulated time t_sim, plant state s): wait for
        it (realtime: the wall clock, T0 + t_sim; lockstep: the answer due now), actuate the
        command due (A_{n - delay}), send state n (unless ``send`` is False) and, every
        status period, the DamperStatus. Drivers other than :meth:`run` (e.g. a segmented
        soak) call this from their own plant hook.

        Realtime: the node sleeps until the instant, then takes whatever the kernel queued
        (the commands carry their kernel receive timestamps, and actuation is time-triggered,
        so nothing is gained by waking for each frame). Few clock reads per cycle: each is a
        syscall of ~21 us inside User-Mode Linux."""
        realtime = self.cfg.clock == "realtime"
        due, waited = self._await_instant(t_sim) if realtime else (0.0, 0.0)
        m = n - self.delay_cycles  # the state whose command is due at this instant
        if m >= 0 and not self.delay_rem:
            if not realtime:
                waited += self._await_answer(m, send)
            self._actuate(m, t_sim, s)
        waited += self._waited_between
        self._waited_between = 0.0
        if send:
            waited += self._send_cycle(n, k, s, t_sim, due)
        if n % self.status_every == 0:
            self._status(s)
        if send and realtime and self.cfg.answer_wait:
            waited += self._yield_to_controller(n, due)
        self.clock.account(waited)

    def on_actuation(self, m: int, t_sim: float, s: np.ndarray, send: bool = True) -> None:
        """Actuation instant A_m between two state instants (tau_c not a whole number of
        periods): wait for it (realtime: the wall clock; lockstep: the answer to state m,
        unless ``send`` is False: no more states go out) and actuate the command due."""
        if self.cfg.clock == "realtime":
            waited = self._await_instant(t_sim)[1]
        else:
            waited = self._await_answer(m, send)
        self._actuate(m, t_sim, s)
        self._waited_between += waited

    def actuation_between(self, k: int) -> int | None:
        """The offset in control periods of the state whose command is due at integration
        point ``k`` (samples since a state instant grid's origin) when that is an actuation
        instant between state instants: k // n_ctrl - delay_cycles; None otherwise."""
        if not self.delay_rem or k % self.n_ctrl != self.delay_rem:
            return None
        return k // self.n_ctrl - self.delay_cycles

    def _await_instant(self, t_sim: float) -> tuple[float, float]:
        """Realtime: sleep until the instant (hil/plant_clock.py), then take what the kernel
        queued; returns (its deadline, s slept)."""
        inst = self.clock.reach(t_sim)
        self._drain(None)
        return inst.due, inst.slept

    def _await_answer(self, m: int, send: bool) -> float:
        """Lockstep: wait for the answer to state m (only what is queued once no more states
        are sent); returns the wall s waited."""
        if not send:
            self._drain(None)
            return 0.0
        cfg = self.cfg
        wait = cfg.lockstep_failsafe_wait if self._timed_out else cfg.lockstep_wait
        w0 = self.waits
        self._wait_for_answer(m, wait)
        return self.waits - w0

    def _send_cycle(self, n: int, k: int, s: np.ndarray, t_sim: float, due: float) -> float:
        """Send state n (or its sensor frames) and the newest road preview; a realtime state
        already later than ``skip_state_after`` is skipped. Returns the wall s waited."""
        cfg = self.cfg
        realtime = cfg.clock == "realtime"
        if realtime and cfg.skip_state_after is not None and \
                time.monotonic() - due > cfg.skip_state_after:
            # a sensor node does not send samples that are already stale, in a burst
            self.states_skipped += 1
            self.matcher.n_next = n + 1
            return 0.0
        gap = cfg.min_state_gap if realtime else None
        waited = self.clock.keep_gap(gap) if gap else 0.0
        t_sent = (self._send_sensors(n, k, s, t_sim) if self.sensors_mode
                  else self._send_state(n, k, s))
        if gap:
            self.clock.mark_send()
        if realtime:
            self.clock.note_send(t_sent, due)
        if self.preview is not None:
            self._send_preview(t_sim)
        return waited

    def _yield_to_controller(self, n: int, due: float) -> float:
        """Realtime, ``answer_wait``: receive until state n is answered (or answer_wait
        passed) before integrating on, so a node above the controller's priority does not
        preempt it in the middle of its cycle (the commands are matched now instead of at the
        next instant: same records, same actuation instants). Never past A_n when it comes
        before the next state (``due``: state n's wall deadline, monotonic s): a command that
        arrives after its instant is late, not on time. Returns the wall s waited."""
        wait = self.cfg.answer_wait
        assert wait is not None
        t_w = time.monotonic()
        end = t_w + wait
        if not self.delay_cycles:
            end = min(end, due + self.n_delay * self.exc.dt)
        self._receive_until_answered(n, end, None)
        return time.monotonic() - t_w

    # -- the run ----------------------------------------------------------------------------
    def prune(self, keep_from: int) -> list[CommandRecord]:
        """Drop what can no longer change for states before ``keep_from`` (bounded memory on
        long runs); returns the command records dropped (for a running audit)."""
        done = self.matcher.prune(keep_from)
        self._how.clear()
        self._modes.clear()
        self._t_sent.clear()
        if self.sensor_out is not None:
            self.sensor_out.readings.clear()
        return done

    def start_clock(self) -> None:
        """t = 0 of the run: ``start_delay`` from now (realtime), now (lockstep)."""
        realtime = self.cfg.clock == "realtime"
        self.clock.start(self.cfg.start_delay if realtime else 0.0)

    def run(self) -> NodeResult:
        """Integrate the whole load case with the bus in the loop; returns the result."""
        cfg = self.cfg
        exc = self.exc
        n_ctrl = self.n_ctrl
        self._drain(None)  # whatever queued before we started is not ours
        self.start_clock()
        t_grid = exc.t
        stopped = False

        def hook(k: int, s: np.ndarray) -> bool:
            nonlocal stopped
            if self.sensors_mode and k % 2 == 0:  # the sensors' stream steps 2 samples
                self.on_sample(k, s)
            m = self.actuation_between(k)
            if m is not None and m >= 0:
                self.on_actuation(m, float(t_grid[k]), s, send=not stopped)
            if k % n_ctrl or stopped:
                return False
            if self.stop.is_set():
                if cfg.end_on_stop:
                    return True
                stopped = True
            self.on_instant(k // n_ctrl, k, float(t_grid[k]), s, send=not stopped)
            return False

        raw = self.plant.simulate(exc, hook=hook, sub=self.sub)
        if raw.states.shape[0] < t_grid.shape[0]:  # ended on stop
            exc = exc.head(raw.states.shape[0])
        # Commands still in flight for the last state(s).
        self._drain(time.monotonic() + (0.02 if cfg.clock == "realtime" else 0.05))
        return self._result(exc, raw)

    def _result(self, exc: Excitation, raw: Any) -> NodeResult:
        """The run's trajectory, records and summary (exc: the part of the load case run)."""
        extra = {"state_send_time": np.asarray(self._t_sent)}
        if self.sensor_out is not None:  # the readings as sent, one row per cycle (NaN: none)
            extra["sensor_readings"] = np.asarray(self.sensor_out.readings).reshape(
                -1, N_CHANNELS)
        traj = self.plant.trajectory(exc, raw, controller="bus", extra=extra)
        res = NodeResult(trajectory=traj, commands=self.records, states_sent=self._n_next,
                         state_send_times=np.asarray(self._t_sent), applied_how=self._how,
                         damper_modes=self._modes)
        res.summary = self.summary()
        return res

    def summary(self) -> dict[str, Any]:
        """Counts of the run (JSON-ready); the per-command audit is in hil.audit form."""
        from hil.audit import percentiles_ms, summarize_records

        how = {h: self._how.count(h) for h in HOW if h in self._how}
        recs = self.records
        sat = [r for r in recs if r.saturated]
        out: dict[str, Any] = {
            "clock": self.cfg.clock,
            "states_sent": self._n_next,
            "actuation": how,
            "command_timeout_cycles": self.cfg.command_timeout_cycles,
            "tau_c_s": self.cfg.tau_c,
            "commands_saturated_at_application": len(sat),
            "saturated_commands": len(sat),
            "outputs": self.cfg.outputs,
            "saturation_max_N": max((r.saturation for r in recs), default=0.0),
            "states_clipped": self.clipped_states,
            "states_skipped_late": self.states_skipped,
            "overruns": self.overruns,
            "max_lateness_ms": 1e3 * self.max_lateness,
            "clock_slips": self.clock_slips, "clock_slip_s": self.slip_s,
            "state_send_lateness_ms": percentiles_ms(self.send_lateness.values()),
            "busy_cpu_ms": percentiles_ms(self.busy_cpu.values()),
            "tx_errors": self.tx_errors,
            "other_frames": self.other_frames,
            "previews_sent": self.previews_sent,
            "previews_out_of_range": self.previews_out_of_range,
            "lockstep_wait_s": self.waits,
            "realiased_commands": self.realiased,
            "realiased_applied": self.realiased_applied,
            **self._sensor_summary(),
            "audit": summarize_records(recs, n_states=self._n_next,
                                       tolerance=0.5 * self.force_resolution + 1e-6),
        }
        return out

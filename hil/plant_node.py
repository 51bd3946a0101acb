"""The plant emulator node: the truck plant on a CAN bus, as sensor node + damper ECU.

Every control period Ts (5 ms) the node samples the plant's 22-state measurement, sends it as
the five TruckState frames (sequence n, E2E counter n mod 15), and acts as the damper ECU for
the DamperCommand frames it receives. Actuation is **time-triggered** (thesis Eq. 3.1, Fig. 3.1,
and the daemon's ``timing.actuation_delay``): the command answering state n is applied at the
actuation instant A_n = t_n + tau_c (default tau_c = Ts = 5 ms) and held (zero order) until the
next one, exactly as :func:`hil.offline.run_closed_loop` does. The damper model (lag, Algorithm-1
saturation at the current velocity) is inside the plant, so the bus path and the offline loop
drive the same actuator.

At each actuation instant A_n the damper ECU decides (``apply_rule``):

- command n received (valid E2E, matched to state n)      -> apply it ("on_time");
- no command n, newest received answers m < n:
    missed = n - m >= ``command_timeout_cycles``           -> fail-safe law ("failsafe");
    command m arrived after A_m (late) and not yet applied -> apply it now ("late");
    otherwise                                              -> hold the last one ("hold");
- no command yet at all                                    -> fail-safe law ("startup");
- the controller asked for the fail-safe law (mode FAILSAFE_NO_INPUT, FAILSAFE_INVALID_INPUT or
  SHUTDOWN, zero forces: "use your own law")               -> fail-safe law ("requested").

So with the default timeout of 2 cycles the dampers are on the fail-safe law no later than
2 Ts after the first actuation instant without a fresh command, like a real damper ECU's
command timeout. Frames that fail E2E or range checks never reach the damper.

Two clocks:

- ``realtime``: the plant is advanced against the wall clock with absolute deadlines (instant
  n at T0 + n Ts, no drift); commands are whatever has arrived by A_n. For HIL and timing.
- ``lockstep``: simulated time. At A_n the node waits (wall time, up to ``lockstep_wait``) for
  the command answering n, then steps; a missing command is a missed instant as above. Once
  the fail-safe law is engaged by the timeout, it waits only ``lockstep_failsafe_wait`` per
  instant (so a dead controller does not stall the run). A run takes as long as the controller
  needs, and gives the offline loop's trajectory within the wire quantisation.

Matching (the damper ECU, online): a command answers the newest state of its 4-bit sequence
sent before it, if that was sent not more than ``max_age_cycles`` (14) periods before it: the
controller daemon never answers an older state (a state it lags behind is skipped, and answered
at once with a passive fallback only while it is younger than 13 periods), so any number of skipped
states before it does not matter. Not applied (and flagged): no such state (unmatched), a
second state of the sequence in that window after the last answered one (a burst: ambiguous),
an answer to an older state than the last answer (out of order: the controller answers in
order, so one of the two aliased), a second answer to a state (duplicate).

An answer older than 15 periods where the node sees it (a controller that breaks its age
guarantee, or a gateway or fault proxy upstream that delays the frames) matches the newest state
of its sequence, which is the wrong one, and nothing online tells at that moment. The answers
that follow show it: the controller answers in order, so an in-order answer to a state *below*
the recent chain means that the chain's tail above it was attributed too new. That tail (up to
``REALIAS_CHAIN`` answers back, none already pruned) is then re-attributed after the fact as
ambiguous, as the log audit (hil.audit.resolve_answers) does with hindsight: its checks are
withdrawn (its true state is unknown), unapplied answers are taken back from the damper, and the
new answer continues the chain. Answers that were already applied stay recorded as applied
(``realiased_applied``). An alias that never inverts the order (a delay held above 15 periods)
cannot be seen from the 4-bit sequence at all.

Audit (per received command frame): the state it answers (sequence, send time), latency from
the state's send time to the command's bus timestamp, passivity margin
(``PassivityRegion.margin``) against the damper velocity *of that state as sent* (quantised),
whether the damper had to saturate it at application time (region at the true velocity at
A_n), E2E status, mode and reason. The node also sends DamperStatus at the DBC's cycle (50 ms):
forces applied, sticky saturation flags, damper mode.

Outputs (``NodeConfig.outputs``): ``state`` sends the 22 model states as the five TruckState
frames (above); ``sensors`` runs the sensor model instead (plant/sensors: the true sensor
quantities pushed into ``SensorStream`` at every plant integration step, one frame of readings
per control instant, noise and biases from ``sensor_seed``) and sends the sensor frames of the
DBC (dbc/sensors.py: SensorHeights, SensorAxleAccel, SensorChassisAccel and ACCS every cycle
with the cycle's sequence number as their counter, CCVS1 before them whenever the speed sensor
has a new sample, every 100 ms, with its own counter). The sensor faults of a schedule
(hil.faults SensorFaults: stuck, dropout, frame drop, out of range, offset) act on the readings
before they are encoded. Everything else (commands, matching, actuation, audit, preview,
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

import math
import threading
import time
from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import can
import numpy as np

from controller.ring import Ring
from dbc import database as dbm
from dbc.codec import (
    SEQ_MODULUS,
    Codec,
    CommandMode,
    DamperMode,
    DamperStatus,
    SignalRangeError,
    TruckStateFrame,
)
from dbc.preview import PreviewCodec, wire_problem
from dbc.receiver import FrameReceiver
from dbc.sensors import SensorCodec
from dbc.sequence import ALIAS_CYCLES
from hil.faults import SENSOR_FAULTS, Fault, FaultConfigError, SensorFaults
from plant.damper_region import PassivityRegion
from plant.excitation import Excitation
from plant.params import TruckParams
from plant.preview import PreviewParams, PreviewSensor, RoadPreview, sensor_for
from plant.sensors.model import (
    CHANNELS,
    N_CHANNELS,
    SPEED,
    SensorModel,
    SensorStream,
    SignalRows,
    true_signals,
)
from plant.sensors.params import SensorParams, load_sensors
from plant.state import DEFL_RATE, N_STATES
from plant.trajectory import Trajectory
from plant.truck import I_LAG, TruckPlant

CLOCKS = ("realtime", "lockstep")
OUTPUTS = ("state", "sensors")
# Command modes that do not answer a state: "apply your own fail-safe law" (zero forces).
FAILSAFE_REQUEST_MODES = frozenset(m for m in CommandMode if m.requests_failsafe)
HOW = ("on_time", "late", "hold", "failsafe", "startup", "requested")
# The only frames the damper ECU acts on: the kernel filter of its socket on SocketCAN
# (dbc.rawcan), so the node is not woken for the states it sends itself or for status frames.
PLANT_RECEIVE_IDS = ((dbm.ID_COMMAND, True),)
# In-order answers kept for the after-the-fact re-attribution of an aliased tail (320 ms).
REALIAS_CHAIN = 64
# Cycles kept by the node's timing rings (busy, busy_cpu, send_lateness): 2^18, 22 min.
TIMING_RING = 1 << 18


class NodeConfigError(ValueError):
    """Bad plant-node configuration (names the field and the value)."""


@dataclass(frozen=True)
class NodeConfig:
    """Plant-node settings. Times in s; counts in control cycles."""

    clock: str = "realtime"  # "realtime" | "lockstep"
    period: float = dbm.CYCLE  # Ts, state period
    tau_c: float = dbm.CYCLE  # actuation delay: command n applied at t_n + tau_c (Eq. 3.1)
    command_timeout_cycles: int = 2  # missed actuation instants before the fail-safe law
    status_period: float | None = None  # DamperStatus cadence (None: the DBC's cycle, 50 ms)
    start_delay: float = 0.05  # realtime: wall time between start and t = 0
    lockstep_wait: float = 1.0  # lockstep: wall s to wait for the command due at an instant
    lockstep_failsafe_wait: float = 0.002  # lockstep: wall s per instant while timed out
    max_age_cycles: int = ALIAS_CYCLES  # a command answering an older state is unmatched
    # (realtime: periods of bus time; lockstep: states): the daemon's age guarantee (it skips
    # older; dbc/sequence.py)
    max_lag: float = 0.5  # s of sent states kept for the matching
    skip_state_after: float | None = None  # realtime: a state later than this (s) is not sent
    slip_after: float | None = None  # realtime: an instant later than this (s) re-bases the
    # clock (the plant's time slips by the lateness: no burst of stale states, none skipped)
    saturation_tolerance: float = 1e-6  # N, |saturate(v, u) - u| above this = saturated
    min_state_gap: float | None = None  # realtime: s at least between two states' sends
    answer_wait: float | None = None  # realtime: s to wait for a state's answer after sending
    # it before integrating on (yield to the controller; None: do not wait)
    outputs: str = "state"  # "state": TruckState frames; "sensors": the sensor frames
    sensor_seed: int = 0  # outputs "sensors": noise and biases of the sensor model
    end_on_stop: bool = False  # stop set: end the run at the next instant (False: send no
    # more states but run the damper ECU to the end of the load case)

    def __post_init__(self) -> None:
        if self.clock not in CLOCKS:
            raise NodeConfigError(f"clock must be one of {', '.join(CLOCKS)}, got {self.clock!r}")
        for name in ("period", "status_period", "lockstep_wait", "lockstep_failsafe_wait"):
            v = getattr(self, name)
            if v is None and name == "status_period":
                continue
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise NodeConfigError(f"{name} must be a positive number of seconds, got {v!r}")
        for name in ("tau_c", "start_delay", "saturation_tolerance", "max_lag",
                     "skip_state_after", "slip_after", "min_state_gap", "answer_wait"):
            v = getattr(self, name)
            if v is None and name in ("skip_state_after", "slip_after", "min_state_gap",
                                      "answer_wait"):
                continue
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0):
                raise NodeConfigError(f"{name} must be >= 0, got {v!r}")
        for name in ("command_timeout_cycles", "max_age_cycles"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise NodeConfigError(f"{name} must be an integer >= 1, got {v!r}")
        if self.outputs not in OUTPUTS:
            raise NodeConfigError(f"outputs must be one of {', '.join(OUTPUTS)}, got "
                                  f"{self.outputs!r}")
        if isinstance(self.sensor_seed, bool) or not isinstance(self.sensor_seed, int):
            raise NodeConfigError(f"sensor_seed must be an integer, got {self.sensor_seed!r}")
        if self.max_age_cycles >= SEQ_MODULUS:
            raise NodeConfigError(f"max_age_cycles must be < {SEQ_MODULUS} (the state sequence "
                                  f"number wraps at {SEQ_MODULUS}), got {self.max_age_cycles}")


@dataclass
class CommandRecord:
    """One DamperCommand frame as the damper ECU saw it."""

    t_bus: float  # s, bus timestamp of the frame (time.time() domain)
    e2e: str  # E2EStatus value of the frame
    mode: str = ""  # CommandMode name ("" if the frame was not usable)
    reason: str = ""
    state_seq: int | None = None  # wire sequence (0..14) it claims to answer
    state_n: int | None = None  # matched state number (None = unmatched / not an answer)
    latency: float | None = None  # s, t_bus - send time of the matched state
    margin: float | None = None  # N, min over dampers of the region margin at the state's v
    forces: np.ndarray | None = None  # (4,) N as decoded
    v_state: np.ndarray | None = None  # (4,) m/s, damper velocity of the state as sent
    duplicate: bool = False  # a second answer to the same state (ignored)
    ambiguous: bool = False  # two states of its sequence fit (a burst): not applied; or an
    # alias shown by the order of the answers after it (``realiased``)
    realiased: bool = False  # re-attributed after the fact: first matched to ``matched_n``,
    # which the next in-order answers showed to be too new (module docstring)
    matched_n: int | None = None  # the state it was first matched to (realiased only)
    out_of_order: bool = False  # answers an older state than the last answer did: not applied
    applied: str = ""  # "", "on_time", "late" (how it reached the damper)
    t_applied: float | None = None  # s simulated, actuation instant it was applied at
    saturated: bool | None = None  # the damper had to saturate it at application time
    saturation: float = 0.0  # N, max |saturate(v_true, u) - u| at application


@dataclass
class NodeResult:
    trajectory: Trajectory
    commands: list[CommandRecord]
    states_sent: int
    state_send_times: np.ndarray  # (n,) s, time.time() after the 5th frame of each state
    applied_how: list[str]  # per actuation instant n: one of HOW
    damper_modes: list[str]  # per actuation instant: DamperMode name
    summary: dict[str, Any] = field(default_factory=dict)


def _state_of(rec: CommandRecord) -> int:
    """The matched state of an answer in the in-order chain (always set there)."""
    assert rec.state_n is not None
    return rec.state_n


def _steps(value: float, dt: float, what: str) -> int:
    n = int(round(value / dt))
    if abs(n * dt - value) > 1e-9 * max(1.0, value):
        raise NodeConfigError(f"{what} = {value:g} s is not a whole multiple of the plant's "
                              f"sample time {dt:g} s")
    return n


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
        # road preview sensor (plant/preview.py): its profiles go out as RoadPreview1..4
        self.preview = sensor_for(preview, excitation)
        if self.preview is not None:
            why = wire_problem(self.preview.params, self.codec, cfg.period)
            if why:
                raise NodeConfigError(why)
        self._pcodec = PreviewCodec(self.codec)
        self._preview_last = -1  # index of the newest profile sent
        self.previews_sent = 0
        self.previews_out_of_range = 0  # sent invalid: a height outside the DBC range
        self.stop = stop or threading.Event()
        self.plant = TruckPlant(params, "semi-active")
        self.region = PassivityRegion.from_params(params.dampers)
        dt = excitation.dt
        self.n_ctrl = _steps(cfg.period, dt, "period")
        self.n_delay = _steps(cfg.tau_c, dt, "tau_c")
        if self.n_ctrl < 1:
            raise NodeConfigError(f"period {cfg.period:g} s is shorter than the plant's sample "
                                  f"time {dt:g} s")
        if self.n_delay % self.n_ctrl:
            raise NodeConfigError(f"tau_c = {cfg.tau_c:g} s must be a whole number of periods "
                                  f"({cfg.period:g} s): actuation instants are control instants")
        self.delay_cycles = self.n_delay // self.n_ctrl
        st_period = (cfg.status_period if cfg.status_period is not None else
                     self.codec.layouts[dbm.DAMPER_STATUS_MESSAGE].cycle_time)
        self.status_every = max(1, int(round(st_period / cfg.period)))
        self.rx = FrameReceiver(self.codec)
        lay = self.codec.layouts[dbm.COMMAND_MESSAGE]
        self.force_resolution = float(lay.scales[lay.index("force_fl")])
        # DBC range of the state vector in x order (plus speed): a saturating sensor.
        lo = np.empty(N_STATES + 1)
        hi = np.empty(N_STATES + 1)
        lo[self.codec.state_perm] = self.codec.state.lo
        hi[self.codec.state_perm] = self.codec.state.hi
        self._x_lo, self._x_hi = lo[:N_STATES], hi[:N_STATES]
        self._speed_lo, self._speed_hi = float(lo[N_STATES]), float(hi[N_STATES])
        st = self.codec.layouts[dbm.DAMPER_STATUS_MESSAGE]
        self._status_f = float(st.hi[st.index("force_applied_fl")])
        # run state
        # state n -> (wall time before its first frame, after its last frame, v sent)
        self._sent: dict[int, tuple[float, float, np.ndarray]] = {}
        self._keep_sent = max(4 * SEQ_MODULUS, int(cfg.max_lag / cfg.period) + SEQ_MODULUS)
        self._last_answered = -1  # state n of the last answer (the in-order chain)
        # the newest REALIAS_CHAIN in-order answers (state_n increasing) and the state of the
        # last answer dropped from it (-1: none yet): the floor a re-attribution must stay above
        self._chain: deque[CommandRecord] = deque()
        self._chain_floor = -1
        self.realiased = 0  # answers re-attributed after the fact (ambiguous)
        self.realiased_applied = 0  # of those, already applied at the damper
        self._t_sent: list[float] = []
        self._answers: dict[int, CommandRecord] = {}  # state n -> its (first) answer
        self.records: list[CommandRecord] = []
        self._newest_answer = -1  # state n of the newest answer received
        self._failsafe_requested = False
        self._bad_since_valid = 0
        self._timed_out = False
        self._how: list[str] = []
        self._modes: list[str] = []
        self._sticky_sat = np.zeros(4, dtype=bool)
        self._damper_mode = DamperMode.STARTUP
        self._n_next = 0  # next state number to send
        self._t_prev_send = -math.inf  # monotonic s after the previous state's send
        self._t0_wall = 0.0
        self._wall_offset = 0.0  # s, time.time() - time.monotonic() at the start
        self.clipped_states = 0
        self.states_skipped = 0  # realtime: states not sent, later than skip_state_after
        self.overruns = 0  # realtime: instants reached after their wall deadline
        self.clock_slips = 0  # realtime: instants that re-based the clock (slip_after)
        self.slip_s = 0.0  # s, realtime: total wall time the plant's clock slipped
        self.max_lateness = 0.0  # s, realtime: worst wall lateness of an instant
        self.tx_errors = 0
        self.other_frames = 0
        self.waits = 0.0  # lockstep: wall s spent waiting for commands
        # wall s of work per control cycle (integration since the previous instant + this
        # instant's bus work, waiting excluded): what the node needs of the period Ts; the
        # same in CPU time of the node's thread (no preemption); realtime: s from an instant's
        # deadline to its state on the bus (the jitter of the state stream the controller
        # sees). Rings of the newest TIMING_RING cycles: a long run keeps bounded memory.
        self.busy = Ring(TIMING_RING)
        self.busy_cpu = Ring(TIMING_RING)
        self.send_lateness = Ring(TIMING_RING)
        self._t_exit: float | None = None
        self._c_exit = 0.0
        self._setup_sensors(sensors, sensor_faults)

    def _setup_sensors(self, sensors: SensorParams | None, faults: Sequence[Fault]) -> None:
        """outputs "sensors": the sensor model, its stream, the frames' codec, the faults."""
        self.sensors_mode = self.cfg.outputs == "sensors"
        self.sensor_frames_sent = 0
        self.speed_frames_sent = 0
        self.sensor_frames_dropped = 0
        self.sensor_readings_clipped = 0
        self.sensor_pushes_at_instant = 0  # instants a driver reached without on_sample
        self._readings: list[np.ndarray] = []
        self._speed_counter = -1
        self._pushed = -1
        if not self.sensors_mode:
            if sensors is not None or any(f.kind in SENSOR_FAULTS for f in faults):
                raise NodeConfigError("a sensor set and sensor faults need outputs 'sensors'")
            return
        sp = sensors if sensors is not None else load_sensors()
        self.sensor_model = model = SensorModel.from_params(sp)
        if abs(model.frame_period - self.cfg.period) > 1e-12:
            raise NodeConfigError(f"{sp.source_file or 'sensors'}: frame_period = "
                                  f"{model.frame_period:g} s must be the node's period "
                                  f"{self.cfg.period:g} s (one frame of readings per cycle)")
        self._scodec = SensorCodec(self.codec)
        self._wire_lo, self._wire_hi = self._scodec.limits()
        bad = (model.range_min < self._wire_lo - 1e-9) | (model.range_max > self._wire_hi + 1e-9)
        if bad.any():
            i = int(np.flatnonzero(bad)[0])
            raise NodeConfigError(f"{sp.source_file or 'sensors'}: {CHANNELS[i]} range "
                                  f"[{model.range_min[i]:g}, {model.range_max[i]:g}] is wider "
                                  f"than the wire's [{self._wire_lo[i]:g}, {self._wire_hi[i]:g}]")
        self._signal_rows = SignalRows.build(self.plant)
        self._exc_rows = self.plant.excitation_rows(self.exc)
        # the plant's hook runs at every RK4 integration point: every second sample
        self._stream = SensorStream(model, 2.0 * self.exc.dt, self.cfg.sensor_seed)
        try:
            self._sensor_faults = SensorFaults(faults, model.range_min, model.range_max,
                                               self._wire_lo, self._wire_hi)
        except FaultConfigError as exc:
            raise NodeConfigError(str(exc)) from None

    # -- bus ------------------------------------------------------------------------------
    def _on_frame(self, msg: can.Message) -> None:
        res = self.rx.check(msg)
        if res.name != dbm.COMMAND_MESSAGE:
            self.other_frames += 1
            return
        rec = CommandRecord(t_bus=res.timestamp, e2e=res.status.value)
        self.records.append(rec)
        if res.values is None:
            self._bad_since_valid += 1
            return
        cmd = self.codec._command_from_values(res.values, res.counter, res.timestamp)
        mode = CommandMode(cmd.mode)
        rec.mode, rec.reason, rec.state_seq = mode.name, mode.reason, int(cmd.seq)
        rec.forces = np.asarray(cmd.forces, dtype=float)
        self._bad_since_valid = 0
        if mode in FAILSAFE_REQUEST_MODES:
            self._failsafe_requested = True
            return
        seq = int(cmd.seq)
        newest = self._n_next - 1
        n = newest - (newest - seq) % SEQ_MODULUS  # the newest state with this sequence ...
        sent = self._sent.get(n) if n >= 0 else None
        if sent is not None and sent[0] > rec.t_bus:  # ... sent before the command
            n -= SEQ_MODULUS
            sent = self._sent.get(n) if n >= 0 else None
        if sent is None or not self._within(rec.t_bus, n, sent):
            return  # unmatched: not applied
        # The controller never answers a state older than 14 periods (it skips them), so the
        # newest state of the sequence is the one, however many states it skipped before. A
        # second state of the sequence inside the window (states sent in a burst) that the
        # answer order allows (after the last one answered) cannot be told apart: not applied.
        older = self._sent.get(n - SEQ_MODULUS)
        if older is not None and n - SEQ_MODULUS > self._last_answered and \
                self._within(rec.t_bus, n - SEQ_MODULUS, older):
            rec.ambiguous = True
            return
        _t0, t_state, v = sent
        if n < self._last_answered and n not in self._answers and not self._realias(n):
            # the controller answers in order: an answer to an older state than the last one
            # means one of them carried an aliased sequence; when the chain's tail cannot be
            # the alias (_realias), this one is: not applied
            rec.out_of_order = True
            return
        rec.state_n, rec.latency, rec.v_state = n, rec.t_bus - t_state, v
        rec.margin = float(np.min(self.region.margin(v, rec.forces)))
        if n in self._answers:
            rec.duplicate = True
            return
        self._answers[n] = rec
        self._last_answered = n
        self._newest_answer = max(self._newest_answer, n)
        self._failsafe_requested = False
        chain = self._chain
        chain.append(rec)
        if len(chain) > REALIAS_CHAIN:
            self._chain_floor = _state_of(chain.popleft())

    def _realias(self, n: int) -> bool:
        """An in-order answer to state ``n`` below the chain's newest: re-attribute the tail
        above n as aliased answers if that restores the order (module docstring) and return
        True; False (n is the odd one out) if the tail cannot be the alias: n not above the
        answer before the tail, or a tail answer whose older aliases (15, 30, 45 states back)
        all fall outside (that answer, n)."""
        chain = self._chain
        j = len(chain)
        while j and _state_of(chain[j - 1]) > n:
            j -= 1
        before = _state_of(chain[j - 1]) if j else self._chain_floor
        if n <= before or j == len(chain):
            return False
        tail = list(chain)[j:]
        for r in tail:
            sn = _state_of(r)
            if not any(before < sn - k * SEQ_MODULUS < n for k in (1, 2, 3)):
                return False
        for r in tail:
            sn = _state_of(r)
            if self._answers.get(sn) is r:
                del self._answers[sn]
            r.matched_n, r.state_n = sn, None
            r.latency = r.margin = None
            r.v_state = None
            r.ambiguous = r.realiased = True
            self.realiased += 1
            self.realiased_applied += bool(r.applied)
        for _ in tail:
            chain.pop()
        self._last_answered = before
        self._newest_answer = max(before, max(self._answers, default=-1))
        return True

    def _within(self, t_bus: float, n: int, sent: tuple[float, float, np.ndarray]) -> bool:
        """Whether a command at bus time ``t_bus`` may answer state ``n``: realtime, sent not
        more than ``max_age_cycles`` periods before it (the controller's age guarantee, bus
        time); lockstep (no new state before the answer), not more than ``max_age_cycles``
        states before the newest."""
        if self.cfg.clock == "realtime":
            return t_bus - sent[1] <= self.cfg.max_age_cycles * self.cfg.period
        return self._n_next - 1 - n <= self.cfg.max_age_cycles

    def _drain(self, until_wall: float | None) -> None:
        """Receive frames until the monotonic time ``until_wall`` (None: only what is queued)."""
        bus = self.bus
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
            self._on_frame(msg)
            if until_wall is not None and timeout == 0.0:
                until_wall = None  # past the deadline: take the rest of the queue only

    def _wait_for_answer(self, n: int, wait: float) -> None:
        """Lockstep: receive until state n is answered or ``wait`` wall seconds passed."""
        t_end = time.monotonic() + wait
        t0 = time.monotonic()
        self._drain(None)
        while n not in self._answers and not self.stop.is_set():
            remaining = t_end - time.monotonic()
            if remaining <= 0:
                break
            msg = self.bus.recv(min(remaining, 0.05))
            if msg is not None:
                self._on_frame(msg)
        self.waits += time.monotonic() - t0

    def _send(self, msg: can.Message) -> None:
        try:
            self.bus.send(msg, timeout=0.005)
        except (can.CanError, OSError, ValueError):
            self.tx_errors += 1

    # -- damper ECU -------------------------------------------------------------------------
    def _actuate(self, n: int, t_sim: float, s: np.ndarray) -> None:
        """Actuation instant A_n: decide what the damper drives (module docstring)."""
        plant = self.plant
        rec = self._answers.get(n)
        how: str
        applied_rec: CommandRecord | None = None
        if self._failsafe_requested:
            how = "requested"
        elif rec is not None:
            how, applied_rec = "on_time", rec
        elif self._newest_answer < 0:
            how = "startup"
        elif n - self._newest_answer >= self.cfg.command_timeout_cycles:
            how = "failsafe"
        else:
            late = self._answers.get(self._newest_answer)
            if late is not None and not late.applied:
                how, applied_rec = "late", late
            else:
                how = "hold"
        if applied_rec is not None and applied_rec.forces is not None:
            cmd = applied_rec.forces
            v_true = plant.measure_rows[DEFL_RATE] @ s
            dev = np.abs(self.region.saturate(v_true, cmd) - cmd)
            flags = dev > self.cfg.saturation_tolerance
            applied_rec.applied, applied_rec.t_applied = how, t_sim
            applied_rec.saturation = float(dev.max())
            applied_rec.saturated = bool(flags.any())
            self._sticky_sat |= flags
            plant.set_command(cmd)
            self._timed_out = False
            self._damper_mode = DamperMode.COMMANDED
        elif how != "hold":
            plant.set_command(None)  # the damper's own fail-safe law
            self._timed_out = how == "failsafe"
            if how == "startup":
                self._damper_mode = DamperMode.STARTUP
            elif how == "requested":
                self._damper_mode = DamperMode.COMMANDED  # obeying the controller's request
            else:
                self._damper_mode = (DamperMode.FAILSAFE_BAD_COMMAND if self._bad_since_valid
                                     else DamperMode.FAILSAFE_TIMEOUT)
        self._how.append(how)
        self._modes.append(self._damper_mode.name)

    def _status(self, s: np.ndarray) -> None:
        plant = self.plant
        v = plant.measure_rows[DEFL_RATE] @ s
        u = plant.damper.saturate_fast(v, s[I_LAG])
        u = np.clip(u, -self._status_f, self._status_f)
        st = DamperStatus(forces=u, saturated=self._sticky_sat.copy(), mode=self._damper_mode)
        self._sticky_sat[:] = False
        try:
            self._send(self.codec.encode_damper_status(st))
        except ValueError:
            self.tx_errors += 1

    # -- sensors ----------------------------------------------------------------------------
    def _send_state(self, n: int, k: int, s: np.ndarray) -> float:
        exc = self.exc
        meas = self.plant.measure(s, t=float(exc.t[k]), speed=float(exc.speed[k]), seq=n)
        x = np.clip(meas.x, self._x_lo, self._x_hi)
        speed = min(max(meas.speed, self._speed_lo), self._speed_hi)
        if not np.array_equal(x, meas.x) or speed != meas.speed:
            self.clipped_states += 1
        frame = TruckStateFrame(seq=n, x=x, speed=speed)
        msgs = self.codec.encode_state(frame)
        v_q = self.codec.quantize_state(frame).x[DEFL_RATE].copy()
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
        sent = self._sent
        sent[n] = (t_start, t_sent, v)
        # oldest first (insertion order): states skipped late leave gaps, so pop by age, not
        # by n - keep (that leaked one entry per skipped state: the soak's memory growth)
        old = n - self._keep_sent
        while True:
            first = next(iter(sent))
            if first > old:
                break
            del sent[first]
        self._t_sent.append(t_sent)
        self._n_next = n + 1
        return t_sent

    def on_sample(self, k: int, s: np.ndarray) -> None:
        """outputs "sensors": plant state s at sample k (every integration point): feed the
        sensors' low-pass (plant.sensors SensorStream)."""
        if self._pushed == k:
            return
        self._stream.push(true_signals(self.plant, s[None], self._exc_rows[k][None],
                                       self._signal_rows)[0])
        self._pushed = k

    def _send_sensors(self, n: int, k: int, s: np.ndarray, t_sim: float) -> float:
        """Cycle n in sensors mode: one frame of readings, the sensor faults, the frames."""
        if self._pushed != k:  # a driver that does not call on_sample: feed the instant
            self.sensor_pushes_at_instant += 1
            self.on_sample(k, s)
        new_speed = self._stream.frame % int(self.sensor_model.hold[SPEED]) == 0
        readings = self._stream.read()
        faults = self._sensor_faults
        drop: frozenset[str] = frozenset()
        if faults:
            readings, drop = faults.apply(t_sim, readings)
        clipped = np.clip(readings, self._wire_lo, self._wire_hi)  # NaN stays NaN
        if not np.array_equal(clipped, readings, equal_nan=True):
            self.sensor_readings_clipped += 1
        msgs = []
        if new_speed:
            self._speed_counter = (self._speed_counter + 1) % SEQ_MODULUS
            if dbm.SPEED_MESSAGE in drop:
                self.sensor_frames_dropped += 1
            else:
                msgs.append(self._scodec.encode_speed(clipped[SPEED], self._speed_counter))
                self.speed_frames_sent += 1
        for name, m in zip(dbm.SENSOR_MESSAGES, self._scodec.encode(clipped, n), strict=True):
            if name in drop:
                self.sensor_frames_dropped += 1
            else:
                msgs.append(m)
                self.sensor_frames_sent += 1
        self._readings.append(clipped)
        v_true = self.plant.measure_rows[DEFL_RATE] @ s  # the audit's velocity (none is sent)
        return self._transmit(n, msgs, v_true)

    def _sensor_summary(self) -> dict[str, Any]:
        if not self.sensors_mode:
            return {}
        return {"sensor_seed": self.cfg.sensor_seed,
                "sensor_frames_sent": self.sensor_frames_sent,
                "speed_frames_sent": self.speed_frames_sent,
                "sensor_frames_dropped": self.sensor_frames_dropped,
                "sensor_readings_clipped": self.sensor_readings_clipped,
                "sensor_pushes_at_instant": self.sensor_pushes_at_instant,
                "sensor_faults": self._sensor_faults.stats()}

    def _send_preview(self, t_sim: float) -> None:
        """After state n: the newest profile delivered by t_sim, if not sent yet, with its age
        at the next state cycle (the daemon dates it there: dbc/preview.py)."""
        sensor = self.preview
        assert sensor is not None
        i = sensor.index_at(t_sim)
        if i < 0 or i == self._preview_last:
            return
        self._preview_last = i
        prof = sensor.profile(i)
        age = t_sim + self.cfg.period - prof.t
        try:
            msgs = self._pcodec.encode(prof, i, age)
        except SignalRangeError:  # a height beyond +-0.127 m: say so rather than clip
            self.previews_out_of_range += 1
            msgs = self._pcodec.encode(RoadPreview(t=prof.t, ds=prof.ds, heights=np.zeros_like(
                prof.heights), valid=False), i, age)
        for m in msgs:
            self._send(m)
        self.previews_sent += 1

    # -- the run ----------------------------------------------------------------------------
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
        cfg = self.cfg
        realtime = cfg.clock == "realtime"
        t_a = time.monotonic()
        waited = 0.0
        late = 0.0
        if realtime:
            due = self._t0_wall + t_sim
            late = t_a - due
            if late > 0.0:
                self.overruns += late > 0.5 * cfg.period
                if late > self.max_lateness:
                    self.max_lateness = late
                if cfg.slip_after is not None and late > cfg.slip_after:
                    # the machine stalled us: continue from now (one late state, then the
                    # normal cadence) rather than burst the missed instants' states
                    self._t0_wall += late
                    due += late
                    self.clock_slips += 1
                    self.slip_s += late
                    late = 0.0
            else:
                time.sleep(-late)
                waited = -late
            self._drain(None)
        m = n - self.delay_cycles  # the state whose command is due at this instant
        if m >= 0:
            if not realtime and send:
                wait = cfg.lockstep_failsafe_wait if self._timed_out else cfg.lockstep_wait
                w0 = self.waits
                self._wait_for_answer(m, wait)
                waited = self.waits - w0
            elif not realtime:
                self._drain(None)
            self._actuate(m, t_sim, s)
        if send and realtime and cfg.skip_state_after is not None and \
                time.monotonic() - due > cfg.skip_state_after:
            # a sensor node does not send samples that are already stale, in a burst
            self.states_skipped += 1
            self._n_next = n + 1
        elif send:
            if realtime and cfg.min_state_gap:
                # never two states back to back: a late instant (not late enough to slip)
                # followed at once by the next one leaves the controller no moment to read
                # the first (a plant above the controller's priority would otherwise send
                # both before it runs; the controller then skips the older as superseded)
                gap = time.monotonic() - self._t_prev_send
                if gap < cfg.min_state_gap:
                    time.sleep(cfg.min_state_gap - gap)
                    waited += cfg.min_state_gap - gap
            t_sent = (self._send_sensors(n, k, s, t_sim) if self.sensors_mode
                      else self._send_state(n, k, s))
            if realtime and cfg.min_state_gap:
                self._t_prev_send = time.monotonic()
            if realtime:
                self.send_lateness.append(t_sent - self._wall_offset - due)
            if self.preview is not None:
                self._send_preview(t_sim)
        if n % self.status_every == 0:
            self._status(s)
        if send and realtime and cfg.answer_wait:
            # yield to the controller: receive until state n is answered (or answer_wait
            # passed) before integrating on, so a node above the controller's priority does
            # not preempt it in the middle of its cycle (the commands are matched now instead
            # of at the next instant: same records, same actuation instants)
            t_w = time.monotonic()
            t_end = t_w + cfg.answer_wait
            while n not in self._answers and not self.stop.is_set():
                left = t_end - time.monotonic()
                if left <= 0.0:
                    break
                msg = self.bus.recv(left)
                if msg is None:
                    break
                self._on_frame(msg)
            waited += time.monotonic() - t_w
        t_b = time.monotonic()
        c_b = time.thread_time()
        if self._t_exit is not None:
            self.busy.append((t_b - self._t_exit) - waited)
            self.busy_cpu.append(c_b - self._c_exit)
        self._t_exit, self._c_exit = t_b, c_b

    def prune(self, keep_from: int) -> list[CommandRecord]:
        """Drop what can no longer change for states before ``keep_from`` (bounded memory on
        long runs); returns the command records dropped (for a running audit)."""
        done = [r for r in self.records if r.state_n is None or r.state_n < keep_from]
        self.records = [r for r in self.records if r.state_n is not None and
                        r.state_n >= keep_from]
        self._answers = {n: r for n, r in self._answers.items() if n >= keep_from}
        chain = self._chain
        while chain and _state_of(chain[0]) < keep_from:  # handed on: final now
            self._chain_floor = _state_of(chain.popleft())
        self._how.clear()
        self._modes.clear()
        self._t_sent.clear()
        self._readings.clear()
        return done

    def start_clock(self) -> None:
        """t = 0 of the run: ``start_delay`` from now (realtime), now (lockstep)."""
        realtime = self.cfg.clock == "realtime"
        self._wall_offset = time.time() - time.monotonic()
        self._t0_wall = time.monotonic() + (self.cfg.start_delay if realtime else 0.0)

    def run(self) -> NodeResult:
        """Integrate the whole load case with the bus in the loop; returns the result."""
        cfg = self.cfg
        exc = self.exc
        n_ctrl = self.n_ctrl
        realtime = cfg.clock == "realtime"
        self._drain(None)  # whatever queued before we started is not ours
        self.start_clock()
        t_grid = exc.t
        stopped = False

        def hook(k: int, s: np.ndarray) -> bool:
            nonlocal stopped
            if self.sensors_mode:
                self.on_sample(k, s)
            if k % n_ctrl or stopped:
                return False
            if self.stop.is_set():
                if cfg.end_on_stop:
                    return True
                stopped = True
            self.on_instant(k // n_ctrl, k, float(t_grid[k]), s, send=not stopped)
            return False

        raw = self.plant.simulate(exc, hook=hook)
        if raw.states.shape[0] < t_grid.shape[0]:  # ended on stop
            exc = exc.head(raw.states.shape[0])
        # Commands still in flight for the last state(s).
        self._drain(time.monotonic() + (0.02 if realtime else 0.05))
        extra = {"state_send_time": np.asarray(self._t_sent)}
        if self.sensors_mode:  # the readings as sent, one row per cycle (NaN: not available)
            extra["sensor_readings"] = np.asarray(self._readings).reshape(-1, N_CHANNELS)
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

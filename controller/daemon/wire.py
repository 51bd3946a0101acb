"""What the daemon needs from the wire format, independent of the codec's own API.

The loop talks to a :class:`Wire`: it feeds every received frame in and gets events out (a
complete state, a bad frame, an unknown id), and it asks for command and status frames and for
the quantisation round trip of the forces. :func:`dbc_wire` builds the production Wire over the
project's DBC codec (dbc/); tests may use any object with the same attributes.
"""

from __future__ import annotations

import collections
import logging
import math
from collections.abc import Callable
from dataclasses import dataclass, field
from enum import IntEnum
from typing import Any, Protocol

import can
import numpy as np

from plant.state import Measurement


class CommandMode(IntEnum):
    """Value of DamperCommand.mode / ControllerStatus.mode (the DBC's VAL_ table, by name)."""

    ACTIVE = 0
    PASSIVE = 1
    FALLBACK_DEADLINE_MISS = 2
    FALLBACK_STALE_INPUT = 3
    FALLBACK_BAD_INPUT = 4
    FALLBACK_SOLVER_FAILURE = 5
    FALLBACK_SAFETY_REJECT = 6
    FALLBACK_RECOVERING = 7
    FAILSAFE_NO_INPUT = 8
    FAULT_LATCHED = 9
    SHUTDOWN = 10
    FAILSAFE_INVALID_INPUT = 11


@dataclass
class StateEvent:
    """A complete state of one cycle. ``faults``: content problems (watchdog kinds);
    ``sensors``: (sensor, kind) behind the ``sensor_*`` faults of an estimated state
    (controller/daemon/sensor_wire.py)."""

    meas: Measurement
    seq: int  # wire sequence number (wraps at Wire.seq_modulus)
    t_arrival: float  # monotonic s: when the first frame of the cycle arrived
    faults: list[str] = field(default_factory=list)
    sensors: tuple[tuple[str, str], ...] = ()


@dataclass
class FrameEvent:
    """A frame that is not (part of) a good state: ``kind`` is a watchdog fault kind,
    ``"unknown_id"``, ``"own_id"`` or ``FOREIGN_STATUS``; ``arbitration_id`` for the logs."""

    kind: str
    arbitration_id: int
    detail: str = ""


@dataclass
class ControllerStatus:
    """The content of a ControllerStatus frame (every observability.status_period)."""

    mode: CommandMode
    solve_time: float  # s, last solve
    solve_time_max: float  # s, max since the previous status frame
    deadline_misses: int
    fallbacks: int
    fault_latched: bool
    foreign_sender: bool
    input_degraded: bool
    rt_sched: bool


class Wire(Protocol):
    """What the loop uses of a wire codec (:class:`DbcWire`; tests: any object alike)."""

    command_id: int
    command_dlc: int
    status_id: int
    status_dlc: int
    is_extended_id: bool
    seq_modulus: int
    force_resolution: float  # N, DBC scaling of the force signals

    def quantize_forces(self, forces: np.ndarray) -> np.ndarray:
        """What the receiver decodes from ``forces`` (4,) N, FL FR RL RR: (4,) N on the DBC grid."""
        ...

    def encode_command(self, forces: np.ndarray, mode: CommandMode, seq: int,
                       counter: int | None = None) -> can.Message:
        """The DamperCommand frame of ``forces`` (4,) N, FL FR RL RR, answering state ``seq``.

        Args:
            counter: None: the next E2E alive counter; an int: re-encode with that counter.
        """
        ...

    def encode_status(self, status: ControllerStatus) -> can.Message:
        """The ControllerStatus frame of ``status``."""
        ...

    def feed(self, msg: can.Message, t_mono: float) -> list[StateEvent | FrameEvent]:
        """One received frame ``msg`` in, read at monotonic ``t_mono`` s; its events out."""
        ...

    def poll(self, t_mono: float) -> list[StateEvent | FrameEvent]:
        """Events due at monotonic ``t_mono`` s without a frame (the loop polls every pass)."""
        ...

    def set_max_spread(self, seconds: float) -> None:
        """Set the widest spread of one state cycle's frames that still assembles.

        Args:
            seconds: s of bus time, > 0.
        """


class FrameAge:
    """Age (s) of a received frame at the moment the daemon reads it, from its bus timestamp.

    SocketCAN (kernel receive time, SO_TIMESTAMPNS) and python-can's virtual bus (send time)
    stamp frames with CLOCK_REALTIME, the clock of ``time.time()``: the age is then
    ``time.time() - timestamp`` directly. That is judged once, on the first stamped frame
    (``-1 s < age < 1 h``: "comparable"). A step of the realtime clock only misjudges the frames
    in flight across the step (both sides step together). An interface with its own timestamp
    clock (adapter time since power-on) is not comparable: the age is then the frame's delay
    in excess of the smallest delay seen over the last two ``window`` s (the offset of the two
    clocks, re-estimated continuously so drift does not accumulate). Frames without a
    timestamp (0) have age 0: they cannot be judged.
    """

    def __init__(self, wall=None, window: float = 5.0) -> None:
        import time as _time

        self._wall = wall or _time.time
        self.window = window
        self.comparable: bool | None = None
        self._min_prev = math.inf  # min(t_mono - ts) over the previous window
        self._min_cur = math.inf  # ... and over the current one
        self._win_end = -math.inf

    def age(self, ts: float, t_mono: float) -> float:
        """The age of a frame read now.

        Args:
            ts: its bus timestamp, s (0: none; the age is then 0).
            t_mono: monotonic s now.

        Returns:
            s, >= 0.
        """
        if not ts:
            return 0.0
        d = self._wall() - ts
        if self.comparable is None:
            self.comparable = -1.0 < d < 3600.0
        if self.comparable:
            return d if d > 0.0 else 0.0
        delay = t_mono - ts  # true delay + unknown clock offset
        if t_mono >= self._win_end:
            self._min_prev, self._min_cur = self._min_cur, math.inf
            self._win_end = t_mono + self.window
        self._min_cur = min(self._min_cur, delay)
        return max(delay - min(self._min_prev, self._min_cur), 0.0)


# ------------------------------------------------------------------ production wire: dbc/ codec
STATUS_TO_FAULT = {  # dbc.e2e.E2EStatus name -> watchdog fault kind (state frames only)
    "REPEATED": "repeated",
    "WRONG_SEQUENCE": "missing",
    "WRONG_CRC": "crc",
    "WRONG_LENGTH": "length",
    "WRONG_SOURCE": "wrong_source",
    "TIMED_OUT": "timeout",
    "OUT_OF_RANGE": "out_of_range",
}


FOREIGN_STATUS = "foreign_status"  # a DamperStatus / ControllerStatus frame from another source
# address: counted and logged (rate-limited), never an input fault (the daemon does not read
# status frames; a second node on the bus claiming one of them is worth knowing about)


def log_due(n: int, every: int) -> bool:
    """Whether the ``n``-th occurrence (1-based) of a rate-limited log record is written:
    the first ten, then every ``every``-th."""
    return n <= 10 or n % every == 0


class DbcWire:
    """The daemon's Wire over dbc.codec.Codec and dbc.receiver.StateReceiver.

    Frame verdicts of the codec's receiver map onto watchdog fault kinds (state frames only;
    see ``STATUS_TO_FAULT``); a cycle the receiver had to drop incomplete is a ``timeout``;
    unknown ids are ``unknown_id``; our command PGN from another source address is ``own_id``;
    the DamperStatus or ControllerStatus PGN from another source address is ``foreign_status``
    (``FOREIGN_STATUS``: counted, not an input fault).
    The arrival time of a state is the local monotonic time of its *first* frame, corrected
    by that frame's age from its bus timestamp (kernel receive time on socketcan; FrameAge).

    Road preview (RoadPreview1..4, dbc/preview.py): never a watchdog fault. A complete profile
    is dated at the first state assembled after it: t = meas.t - age, and for every later state
    ``age + k * cycle`` (k states on), so the date follows the sender's clock in lockstep too.
    Each Measurement gets the newest profile while that elapsed time is at most
    ``preview_timeout`` (default 3 profile periods, 0.6 s), else None (stale). Bad frames and
    partial or inconsistent profiles are counted (``preview_counts``), logged through
    ``preview_log`` (a JsonLog.emit-like callable; default the ``logging`` module; at most
    every ``preview_log_every``-th of a kind after the first ten) and ignored.
    """

    def __init__(self, dbc_path: str | None = None, clock_offset=None) -> None:
        import time as _time

        from dbc import database as dbm
        from dbc.codec import SEQ_MODULUS, Codec
        from dbc.codec import CommandMode as DbcMode
        from dbc.receiver import StateReceiver

        self._time = _time.time
        self.frame_age = FrameAge(self._time)
        self._dbm = dbm
        self.codec = Codec(dbc_path)
        self.rx = StateReceiver(self.codec)
        self._input: Any = self.rx  # the receiver of the input group (feed's template)
        self._input_messages: tuple[str, ...] = tuple(dbm.STATE_MESSAGES)
        for m in CommandMode:
            if DbcMode[m.name].value != m.value:
                raise ValueError(f"DBC mode table mismatch: {m.name} is {DbcMode[m.name].value}"
                                 f" in dbc.codec, {m.value} in the daemon")
        self._DbcMode = DbcMode
        from dbc.codec import ControllerStatus as DbcStatus
        from dbc.codec import DamperCommand

        self._DamperCommand, self._DbcStatus = DamperCommand, DbcStatus
        cmd = self.codec.layouts[dbm.COMMAND_MESSAGE]
        st = self.codec.layouts[dbm.CONTROLLER_STATUS_MESSAGE]
        self.command_id, self.command_dlc = cmd.frame_id, cmd.dlc
        self.status_id, self.status_dlc = st.frame_id, st.dlc
        self.is_extended_id = True
        self.seq_modulus = SEQ_MODULUS
        idx = [cmd.index(n) for n in ("force_fl", "force_fr", "force_rl", "force_rr")]
        i = idx[0]
        self.force_resolution = float(cmd.scales[i])
        self._f_lo, self._f_hi = float(cmd.lo[i]), float(cmd.hi[i])
        self._q_scale = np.array([cmd.scales[j] for j in idx], dtype=float)
        self._q_inv = 1.0 / self._q_scale
        self._q_off = np.array([cmd.offsets[j] for j in idx], dtype=float)
        self.fast_quantize = self._verify_fast_quantizer()
        self._state_names = set(dbm.STATE_MESSAGES)
        self._status_names = {dbm.CONTROLLER_STATUS_MESSAGE, dbm.DAMPER_STATUS_MESSAGE}
        self._cycle_starts = 0
        self._first_t = 0.0
        self._incomplete = 0
        from dbc.preview import PreviewAssembler, PreviewCodec

        self.preview_rx = PreviewAssembler(PreviewCodec(self.codec))
        self.preview_counts = self.preview_rx.counts
        self._preview_period = self.codec.layouts[dbm.PREVIEW_MESSAGES[0]].cycle_time
        self.preview_timeout = 3.0 * self._preview_period
        self._cycle = dbm.CYCLE
        self._preview: Any = None  # newest complete WireProfile
        self._preview_elapsed: float | None = None  # s since measured, at the last state
        self.preview_log: Callable[..., None] | None = None
        self.preview_log_every = 100
        self._logged: collections.Counter[str] = collections.Counter()

    def codec_round_trip(self, forces: np.ndarray) -> np.ndarray:
        """The codec's encode -> decode round trip, about 45 us per call.

        The forces are clipped into the DBC range first (the safety layer's force limit is
        below it).

        Args:
            forces: (4,) N, FL FR RL RR.

        Returns:
            (4,) N as the receiver decodes them.
        """
        f = np.clip(np.asarray(forces, dtype=float), self._f_lo, self._f_hi)
        return self.codec.quantize_command(self._DamperCommand(seq=0, forces=f)).forces

    def _fast(self, forces: np.ndarray) -> np.ndarray:
        # np.clip written out as minimum(maximum()) (same result, ~3x cheaper on 4-vectors)
        f = np.minimum(np.maximum(np.asarray(forces, dtype=float), self._f_lo), self._f_hi)
        return np.rint((f - self._q_off) * self._q_inv) * self._q_scale + self._q_off

    def _verify_fast_quantizer(self) -> bool:
        """The DBC's linear scaling (raw = rint((u - offset) / scale), u = raw * scale + offset)
        in numpy, used per cycle only if it reproduces the codec's encode -> decode round trip
        bit for bit on every raw step of the force range and on random and edge values."""
        rng = np.random.default_rng(0)
        steps = np.arange(self._f_lo, self._f_hi + self.force_resolution, self.force_resolution)
        probes = np.concatenate([
            steps, steps + 0.5 * self.force_resolution, steps - 0.5 * self.force_resolution,
            rng.uniform(self._f_lo * 1.1, self._f_hi * 1.1, 4000), [0.0, -0.0, 1e-9, -1e-9]])
        probes = probes[: probes.size // 4 * 4].reshape(-1, 4)
        return all(np.array_equal(self._fast(p), self.codec_round_trip(p)) for p in probes)

    def receive_filters(self) -> list[dict]:
        """python-can ``can_filters`` for the frames the daemon reads.

        They admit the input group's PGNs (the five TruckState frames, or SensorWire's sensor
        frames), the DamperCommand PGN and the four RoadPreview PGNs from any priority and
        source address (J1939: match EDP, DP, PF, PS).

        Returns:
            One {"can_id", "can_mask", "extended"} dict per PGN.
        """
        names = [*self._input_messages, self._dbm.COMMAND_MESSAGE,
                 *self._dbm.PREVIEW_MESSAGES]
        return [{"can_id": (self.codec.layouts[n].pgn << 8), "can_mask": 0x03FFFF00,
                 "extended": True} for n in names]

    def quantize_forces(self, forces: np.ndarray) -> np.ndarray:
        """What the receiver decodes from these forces (the DBC encode -> decode round trip).

        The verified numpy form of the DBC scaling (about 3 us), else the codec itself.

        Args:
            forces: (4,) N, FL FR RL RR.

        Returns:
            (4,) N, clipped into the DBC range and on its force grid.
        """
        return self._fast(forces) if self.fast_quantize else self.codec_round_trip(forces)

    def encode_command(self, forces: np.ndarray, mode: CommandMode, seq: int,
                       counter: int | None = None) -> can.Message:
        """The DamperCommand frame.

        Args:
            forces: (4,) N, FL FR RL RR.
            mode: the command's mode.
            seq: the wire sequence number of the state it answers.
            counter: None: the next E2E alive counter; an int: re-encode with that counter
                (the loop replaces a pre-encoded fallback by the answer without advancing the
                counter, so the receiver sees +1 per transmitted frame).
        """
        return self.codec.encode_command(self._DamperCommand(
            seq=int(seq), forces=np.asarray(forces, dtype=float), mode=self._DbcMode(int(mode))),
            counter)

    def encode_status(self, s: ControllerStatus) -> can.Message:
        """The ControllerStatus frame of ``s``."""
        return self.codec.encode_controller_status(self._DbcStatus(
            mode=self._DbcMode(int(s.mode)), solve_time=s.solve_time,
            solve_time_max=s.solve_time_max, deadline_misses=s.deadline_misses,
            fallbacks=s.fallbacks, fault_latched=s.fault_latched,
            foreign_sender=s.foreign_sender, input_degraded=s.input_degraded,
            rt_sched=s.rt_sched))

    def _arrival(self, msg: can.Message, t_mono: float) -> float:
        """The frame's arrival on the daemon's monotonic clock: now minus its age."""
        return t_mono - self.frame_age.age(float(msg.timestamp or 0.0), t_mono)

    def set_max_spread(self, seconds: float) -> None:
        """Set the widest spread of one cycle's frames (the input receiver's max_spread).

        Args:
            seconds: s of bus time, > 0.

        Raises:
            ValueError: ``seconds`` is not > 0.
        """
        if not seconds > 0:
            raise ValueError(f"max_spread must be > 0 s, got {seconds!r}")
        self._input.max_spread = float(seconds)

    def feed(self, msg: can.Message, t_mono: float) -> list[StateEvent | FrameEvent]:
        """One frame in, its events out.

        A template over the input receiver (``_input``: the state group here, the sensor group
        in SensorWire) and three hooks: ``_is_input`` (this frame belongs to the input group),
        ``_opened`` (it opened a cycle) and ``_state_event`` (the event of a completed cycle).

        Args:
            msg: the received frame (its timestamp dates the arrival, FrameAge).
            t_mono: monotonic s the daemon read it.

        Returns:
            The frame's FrameEvents, then the StateEvent of the cycle it completed, if any.
        """
        rx = self._input
        done = rx.feed(msg)
        res = rx.last_result
        events: list[StateEvent | FrameEvent] = []
        if res is None:
            return events
        if rx.incomplete_cycles != self._incomplete:
            self._incomplete = rx.incomplete_cycles
            events.append(FrameEvent("timeout", res.frame_id,
                                     getattr(rx, "last_error", "") or "state cycle incomplete"))
        status = res.status.name
        if status == "UNKNOWN_ID":
            events.append(FrameEvent("unknown_id", res.frame_id, res.detail))
        elif status == "WRONG_SOURCE" and res.name == self._dbm.COMMAND_MESSAGE:
            events.append(FrameEvent("own_id", res.frame_id, res.detail))
        elif status == "WRONG_SOURCE" and res.name in self._status_names:
            events.append(FrameEvent(FOREIGN_STATUS, res.frame_id, res.detail))
        elif self.preview_rx.is_preview(res.name):
            self._on_preview(res)
        elif self._is_input(res.name):
            if res.values is not None:
                if self._opened(res):
                    self._first_t = self._arrival(msg, t_mono)
            elif status in STATUS_TO_FAULT:
                events.append(FrameEvent(STATUS_TO_FAULT[status], res.frame_id, res.detail))
        if done is not None:
            events.append(self._state_event(done, min(self._first_t, t_mono)))
        return events

    # -- the input group's hooks (TruckState frames) -------------------------------------------
    def _is_input(self, name: str) -> bool:
        return name in self._state_names

    def _opened(self, res) -> bool:
        """True if the frame of ``res`` opened a cycle."""
        if self.rx.cycle_starts == self._cycle_starts:
            return False
        self._cycle_starts = self.rx.cycle_starts
        return True

    def _state_event(self, state, t_arrival: float) -> StateEvent:
        meas = state.to_measurement()
        meas.preview = self._preview_for(meas.t)
        return StateEvent(meas, int(state.seq), t_arrival)

    # -- road preview -------------------------------------------------------------------------
    def _on_preview(self, res) -> None:
        rx = self.preview_rx
        before = dict(rx.counts)
        prof = rx.feed(res)
        if prof is not None:
            self._preview, self._preview_elapsed = prof, None
        for kind in ("bad_frame", "partial", "bad_header", "internal_error"):
            if rx.counts[kind] != before.get(kind, 0):
                self._log_preview(kind, rx.last_error)

    def _log_preview(self, kind: str, detail: str) -> None:
        n = self._logged[kind] = self._logged[kind] + 1
        if not log_due(n, self.preview_log_every):
            return
        fields = {"kind": kind, "detail": detail, "count": self.preview_counts[kind]}
        if self.preview_log is not None:
            self.preview_log("warning", "preview_ignored", **fields)
        else:
            logging.getLogger("controller.daemon.preview").warning(
                "preview ignored: %s (%s), %d so far", kind, detail, fields["count"])

    def _preview_for(self, t_state: float):
        """The newest profile dated for the state at ``t_state`` (None if none or stale)."""
        prof = self._preview
        if prof is None:
            return None
        if self._preview_elapsed is None:  # the first state after the profile: its anchor
            self._preview_elapsed = prof.age
        else:
            self._preview_elapsed += self._cycle
        if self._preview_elapsed > self.preview_timeout + 1e-9:
            self.preview_counts["stale"] += 1
            self._preview = None
            return None
        return prof.dated(t_state - self._preview_elapsed)

    def preview_stats(self) -> dict[str, int]:
        """Counts of the road preview: profiles, invalid, partial, bad_frame, bad_header,
        stale (a profile dropped for age), internal_error."""
        return dict(self.preview_counts)

    def cycle_pending(self) -> bool:
        """Some, not all, frames of a state cycle are in: the rest follow within microseconds
        on a (v)can bus (the sender writes the five frames back to back)."""
        return bool(self.rx._pending)

    def poll(self, t_mono: float) -> list[StateEvent | FrameEvent]:
        """No events come without a frame here, at any ``t_mono``: []."""
        return []

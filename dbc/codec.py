"""Typed, fast encode/decode of the truck-suspension frames, with AUTOSAR-P11-style E2E.

Every layout detail (start bit, length, sign, scale, offset, min/max, Data ID) is read from the
DBC once, at construction, into numpy arrays; per cycle the codec does a handful of vectorised
operations plus the CRCs, instead of cantools' per-signal Python work (see
``truck-hil bench codec`` for the measured ratio). Tests check the bytes against cantools.

Units are SI (m, rad, m/s, rad/s, N, s). On the wire:
- a TruckState cycle = five frames; their E2E alive counter *is* the cycle sequence number
  modulo 15 (``SEQ_MODULUS``), so all five frames of one cycle carry the same counter;
- a DamperCommand carries its own alive counter and ``state_seq`` = the counter of the state
  cycle it answers (``seq % 15``). Decoded ``seq`` values are always in 0..14.

Values outside the DBC [min, max] are rejected *before* sending with ``SignalRangeError`` naming
the message, the signal and the value. ``quantize_state`` / ``quantize_command`` return exactly
what a receiver will decode (encode-then-decode), for safety checks on what is actually sent.
"""

from __future__ import annotations

import enum
import math
import threading
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import can
import numpy as np

from dbc import database as dbm
from dbc.e2e import COUNTER_MODULUS, J1850_TABLE, E2EStatus
from dbc.sequence import SEQ_MODULUS  # state sequence numbers on the wire run 0..14
from plant.state import N_DAMPERS, N_STATES, STATE_NAMES, Measurement


class CommandMode(enum.IntEnum):
    """DamperCommand.mode (DBC value table). Everything but ACTIVE is a passive command."""

    ACTIVE = 0  # the configured controller's own output (MPC, or a baseline under test)
    PASSIVE = 1  # the passive law, selected by configuration
    FALLBACK_DEADLINE_MISS = 2  # passive: the controller missed the deadline
    FALLBACK_STALE_INPUT = 3  # passive: state late, lost, repeated counter or timed out
    FALLBACK_BAD_INPUT = 4  # passive: state with wrong CRC, length, source or out of range
    FALLBACK_SOLVER_FAILURE = 5  # passive: solver failed or returned non-finite output
    FALLBACK_SAFETY_REJECT = 6  # passive: safety layer rejected the controller's command
    FALLBACK_RECOVERING = 7  # passive: inputs good again, waiting for N good cycles
    FAILSAFE_NO_INPUT = 8  # fail-safe at the controller's own cadence: no state input at all
    FAULT_LATCHED = 9  # passive until reset (e.g. foreign sender of the command id)
    SHUTDOWN = 10  # last command on a clean stop
    FAILSAFE_INVALID_INPUT = 11  # fail-safe at the controller's own cadence: state input
    # arrives, but no valid state (E2E/range errors, implausible or inconsistent, repeated)

    @property
    def is_passive(self) -> bool:
        return self is not CommandMode.ACTIVE

    @property
    def is_fallback(self) -> bool:
        return self not in (CommandMode.ACTIVE, CommandMode.PASSIVE)

    @property
    def requests_failsafe(self) -> bool:
        """The command answers no state: "apply your own fail-safe law" (zero forces)."""
        return self in (CommandMode.FAILSAFE_NO_INPUT, CommandMode.FAILSAFE_INVALID_INPUT,
                        CommandMode.SHUTDOWN)

    @property
    def reason(self) -> str:
        """Short reason text ('' for ACTIVE/PASSIVE), e.g. 'deadline_miss'."""
        name = self.name
        for prefix in ("FALLBACK_", "FAILSAFE_"):
            if name.startswith(prefix):
                return name[len(prefix):].lower()
        return {"FAULT_LATCHED": "fault_latched", "SHUTDOWN": "shutdown"}.get(name, "")


class DamperMode(enum.IntEnum):
    """DamperStatus.damper_mode: what drives the damper valves."""

    COMMANDED = 0  # applying valid DamperCommands
    FAILSAFE_TIMEOUT = 1  # no valid command within the timeout: fail-safe passive law
    FAILSAFE_BAD_COMMAND = 2  # commands arrive but fail E2E / range checks
    FAILSAFE_FAULT = 3  # damper ECU fault
    STARTUP = 4  # before the first valid command


class SignalRangeError(ValueError):
    """A value outside its DBC [min, max] (or not finite): names message, signal and value."""

    def __init__(self, message: str, signal: str, value: float, lo: float, hi: float,
                 unit: str) -> None:
        self.message, self.signal, self.value = message, signal, value
        super().__init__(f"{message}.{signal} = {value!r} {unit} is outside the DBC range "
                         f"[{lo:g}, {hi:g}] {unit}; not sent".replace("  ", " "))


class FrameError(ValueError):
    """A received frame that failed a check; ``status`` is the E2EStatus."""

    def __init__(self, status: E2EStatus, detail: str) -> None:
        self.status, self.detail = status, detail
        super().__init__(f"{status.value}: {detail}")


# ----------------------------------------------------------------------------------- dataclasses
@dataclass(eq=False)
class TruckStateFrame:
    """One cycle of truck state. x: (22,) in plant.state.STATE_NAMES order (SI); speed m/s;
    seq: cycle sequence number (any int when encoding; 0..14 when decoded); timestamp: bus time
    (s) of the frame that completed the cycle (decoded), else 0."""

    seq: int
    x: np.ndarray
    speed: float
    timestamp: float = 0.0

    def to_measurement(self) -> Measurement:
        return Measurement(t=self.timestamp, x=np.array(self.x, dtype=float),
                           speed=float(self.speed), seq=int(self.seq))

    @classmethod
    def from_measurement(cls, meas: Measurement) -> TruckStateFrame:
        return cls(seq=int(meas.seq), x=np.asarray(meas.x, dtype=float), speed=float(meas.speed),
                   timestamp=float(meas.t))


@dataclass(eq=False)
class DamperCommand:
    """Four damper forces (N, FL FR RL RR, positive = expanding) answering state ``seq``."""

    seq: int
    forces: np.ndarray
    mode: CommandMode = CommandMode.ACTIVE
    counter: int | None = None  # E2E alive counter (filled on decode)
    timestamp: float = 0.0

    @property
    def reason(self) -> str:
        return CommandMode(self.mode).reason


@dataclass(eq=False)
class DamperStatus:
    """Damper ECU feedback: applied forces (N), sticky saturation flags, valve mode."""

    forces: np.ndarray
    saturated: np.ndarray  # (4,) bool
    mode: DamperMode = DamperMode.COMMANDED
    counter: int | None = None
    timestamp: float = 0.0


@dataclass(eq=False)
class ControllerStatus:
    """Controller heartbeat. solve times in s (saturate at 10 ms on the wire); counts are
    totals (sent modulo 4096)."""

    mode: CommandMode = CommandMode.ACTIVE
    solve_time: float = 0.0
    solve_time_max: float = 0.0
    deadline_misses: int = 0
    fallbacks: int = 0
    fault_latched: bool = False
    foreign_sender: bool = False
    input_degraded: bool = False
    rt_sched: bool = False
    counter: int | None = None
    timestamp: float = 0.0


# ------------------------------------------------------------------------------------ layouts
@dataclass(frozen=True, eq=False)
class MessageLayout:
    """Everything about one DBC message the codec needs, precomputed (E2E signals excluded)."""

    name: str
    frame_id: int
    priority: int
    pgn: int
    source_address: int
    dlc: int
    cycle_time: float  # s
    data_id: int
    signals: tuple[str, ...]
    units: tuple[str, ...]
    starts: np.ndarray
    lengths: np.ndarray
    scales: np.ndarray
    offsets: np.ndarray
    signed: np.ndarray
    lo: np.ndarray
    hi: np.ndarray
    choices: dict[str, dict[int, str]] = field(default_factory=dict)

    def index(self, signal: str) -> int:
        return self.signals.index(signal)


def _layout(msg) -> MessageLayout:
    if not msg.is_extended_frame or msg.length != dbm.DLC:
        raise ValueError(f"DBC message {msg.name}: expected an extended {dbm.DLC}-byte frame")
    names = [s.name for s in msg.signals]
    if names[:2] != list(dbm.E2E_SIGNALS):
        raise ValueError(f"DBC message {msg.name}: first signals must be {dbm.E2E_SIGNALS}")
    crc, ctr = msg.signals[0], msg.signals[1]
    if (crc.start, crc.length, ctr.start, ctr.length) != (0, 8, 8, 4):
        raise ValueError(f"DBC message {msg.name}: E2E header must be CRC 0|8, counter 8|4")
    sigs = msg.signals[2:]
    for s in sigs:
        if s.byte_order != "little_endian":
            raise ValueError(f"DBC signal {msg.name}.{s.name}: only little-endian is supported")
        if s.minimum is None or s.maximum is None:
            raise ValueError(f"DBC signal {msg.name}.{s.name}: min/max missing")
        # [min, max] must be representable, or an in-range value would wrap on the wire.
        lo_raw = -(1 << (s.length - 1)) if s.is_signed else 0
        hi_raw = (1 << (s.length - 1)) - 1 if s.is_signed else (1 << s.length) - 1
        eps = 1e-9 * max(abs(s.minimum), abs(s.maximum), s.scale)
        if s.scale <= 0 or lo_raw * s.scale + s.offset > s.minimum + eps or \
                hi_raw * s.scale + s.offset < s.maximum - eps:
            raise ValueError(f"DBC signal {msg.name}.{s.name}: range [{s.minimum}, "
                             f"{s.maximum}] not representable in {s.length} bits at scale "
                             f"{s.scale}")
    used = 0xFFF  # the E2E header: CRC bits 0-7, counter bits 8-11
    for s in sigs:
        bits = ((1 << s.length) - 1) << s.start
        if s.start + s.length > 8 * msg.length or bits & used:
            raise ValueError(f"DBC signal {msg.name}.{s.name}: bits {s.start}..."
                             f"{s.start + s.length - 1} overlap another field or the frame end")
        used |= bits
    try:
        data_id = int(msg.dbc.attributes["E2EDataID"].value)
        cycle = float(msg.dbc.attributes["GenMsgCycleTime"].value) / 1000.0
    except KeyError as exc:
        raise ValueError(f"DBC message {msg.name}: attribute {exc} missing") from None
    prio, pgn, sa = dbm.j1939_fields(msg.frame_id)
    return MessageLayout(
        name=msg.name, frame_id=msg.frame_id, priority=prio, pgn=pgn, source_address=sa,
        dlc=msg.length, cycle_time=cycle, data_id=data_id,
        signals=tuple(s.name for s in sigs), units=tuple(s.unit or "" for s in sigs),
        starts=np.array([s.start for s in sigs], dtype=np.uint64),
        lengths=np.array([s.length for s in sigs], dtype=np.uint64),
        scales=np.array([s.scale for s in sigs], dtype=float),
        offsets=np.array([s.offset for s in sigs], dtype=float),
        signed=np.array([s.is_signed for s in sigs], dtype=bool),
        lo=np.array([s.minimum for s in sigs], dtype=float),
        hi=np.array([s.maximum for s in sigs], dtype=float),
        choices={s.name: {int(k): str(v) for k, v in s.choices.items()}
                 for s in sigs if s.choices},
    )


class _Group:
    """Vectorised packer/unpacker for a fixed set of messages sent together."""

    def __init__(self, layouts: list[MessageLayout]) -> None:
        self.layouts = layouts
        self.n_msgs = len(layouts)
        self.msg_of = np.concatenate([np.full(len(m.signals), i) for i, m in enumerate(layouts)])
        cat = lambda a: np.concatenate([getattr(m, a) for m in layouts])  # noqa: E731
        self.starts, self.lengths = cat("starts"), cat("lengths")
        self.scales, self.offsets, self.signed = cat("scales"), cat("offsets"), cat("signed")
        self.inv_scales = 1.0 / self.scales
        self.lo, self.hi = cat("lo"), cat("hi")
        self.masks = ((np.uint64(1) << self.lengths) - np.uint64(1)).astype(np.uint64)
        self.sign_bit = (np.int64(1) << (self.lengths.astype(np.int64) - 1))
        self.modulus = (np.int64(1) << self.lengths.astype(np.int64))
        self.first = np.array([0] + list(np.cumsum([len(m.signals) for m in layouts])[:-1]))
        self.names = [(m.name, s, u) for m in layouts for s, u in zip(m.signals, m.units,
                                                                        strict=True)]
        self.data_ids = [m.data_id for m in layouts]
        self.frame_ids = [m.frame_id for m in layouts]
        # Tolerance for the range check of decoded values (float rounding of raw * scale).
        self.tol = 1e-9 * np.maximum(np.abs(self.lo), np.abs(self.hi)) + 1e-12
        # Pure-Python per-signal tuples: for one 8-byte frame they beat numpy's call overhead.
        self.py = tuple(
            (int(st), int(mk), int(sb) if sg else 0, int(md), float(sc), float(of),
             float(lo - t), float(hi + t), float(lo), float(hi), 1.0 / float(sc))
            for st, mk, sb, md, sg, sc, of, lo, hi, t in zip(
                self.starts, self.masks, self.sign_bit, self.modulus, self.signed, self.scales,
                self.offsets, self.lo, self.hi, self.tol, strict=True))
        self.py_unpack = tuple(p[:6] for p in self.py)

    def unpack_one(self, data: bytes | bytearray) -> list[float]:
        """Physical values of a single-message group's frame (pure Python, no checks)."""
        word = int.from_bytes(data, "little")
        out = []
        for start, mask, sign, mod, scale, off in self.py_unpack:
            raw = (word >> start) & mask
            if sign and raw >= sign:
                raw -= mod
            out.append(raw * scale + off)
        return out

    def out_of_range_one(self, values: list[float]) -> str | None:
        for i, (v, p) in enumerate(zip(values, self.py, strict=True)):
            if not p[6] <= v <= p[7]:
                msg, sig, unit = self.names[i]
                return f"{msg}.{sig} = {v:g} {unit} outside [{p[8]:g}, {p[9]:g}]"
        return None

    def pack_one(self, values, counter: int) -> bytearray:
        """Range-checked values -> protected 8-byte frame (single-message group)."""
        word = 0
        for v, (start, mask, _s, _m, _sc, off, _a, _b, _lo, _hi, inv) in zip(values, self.py,
                                                                             strict=True):
            word |= (round((v - off) * inv) & mask) << start
        frame = bytearray(word.to_bytes(8, "little"))
        frame[1] = (frame[1] & 0xF0) | counter
        table = J1850_TABLE
        did = self.data_ids[0]
        crc = table[did & 0xFF]
        crc = table[crc ^ (did >> 8)]
        for b in frame[1:]:
            crc = table[crc ^ b]
        frame[0] = crc
        return frame

    def check_range_one(self, values) -> None:
        for i, (v, p) in enumerate(zip(values, self.py, strict=True)):
            if not p[8] <= v <= p[9]:  # also False for NaN
                msg, sig, unit = self.names[i]
                raise SignalRangeError(msg, sig, float(v), p[8], p[9], unit)

    def check_range(self, values: np.ndarray) -> None:
        bad = ~((values >= self.lo) & (values <= self.hi))  # also catches NaN
        if bad.any():
            i = int(np.flatnonzero(bad)[0])
            msg, sig, unit = self.names[i]
            raise SignalRangeError(msg, sig, float(values[i]), float(self.lo[i]),
                                   float(self.hi[i]), unit)

    def pack(self, values: np.ndarray, counters: list[int]) -> list[bytearray]:
        """values: physical, in group signal order, already range checked."""
        raw = np.rint((values - self.offsets) * self.inv_scales).astype(np.int64)
        fields = (raw.astype(np.uint64) & self.masks) << self.starts
        words = np.bitwise_or.reduceat(fields, self.first)
        buf = words.astype("<u8").tobytes()
        out = []
        table = J1850_TABLE
        for i in range(self.n_msgs):
            frame = bytearray(buf[8 * i: 8 * i + 8])
            frame[1] = (frame[1] & 0xF0) | counters[i]
            did = self.data_ids[i]
            crc = table[did & 0xFF]
            crc = table[crc ^ (did >> 8)]
            for b in frame[1:]:
                crc = table[crc ^ b]
            frame[0] = crc
            out.append(frame)
        return out

    def unpack(self, frames: Sequence[bytes | bytearray]) -> np.ndarray:
        """Physical values (group signal order) of len(layouts) 8-byte frames; no checks."""
        words = np.frombuffer(b"".join(bytes(f) for f in frames), dtype="<u8")
        raw = ((words[self.msg_of] >> self.starts) & self.masks).astype(np.int64)
        raw = np.where(self.signed & (raw >= self.sign_bit), raw - self.modulus, raw)
        return raw * self.scales + self.offsets

    def out_of_range(self, values: np.ndarray) -> str | None:
        bad = ~((values >= self.lo - self.tol) & (values <= self.hi + self.tol))
        if not bad.any():
            return None
        i = int(np.flatnonzero(bad)[0])
        msg, sig, unit = self.names[i]
        return (f"{msg}.{sig} = {float(values[i]):g} {unit} outside "
                f"[{float(self.lo[i]):g}, {float(self.hi[i]):g}]")


def _message(frame_id: int, data: bytearray, timestamp: float) -> can.Message:
    return can.Message(timestamp=timestamp, arbitration_id=frame_id, is_extended_id=True,
                       dlc=len(data), data=data, check=False)


# -------------------------------------------------------------------------------------- codec
class Codec:
    """Encoder/decoder for the truck-suspension DBC. Each sending node should own one instance
    (it holds the transmit alive counters of the command and status frames)."""

    def __init__(self, path: str | Path | None = None) -> None:
        self.db = dbm.load_database(path)
        self.layouts: dict[str, MessageLayout] = {m.name: _layout(m) for m in self.db.messages}
        self.by_id: dict[int, MessageLayout] = {m.frame_id: m for m in self.layouts.values()}
        self.by_pgn: dict[int, MessageLayout] = {m.pgn: m for m in self.layouts.values()}
        missing = [n for n in (*dbm.STATE_MESSAGES, dbm.COMMAND_MESSAGE,
                               dbm.CONTROLLER_STATUS_MESSAGE, dbm.DAMPER_STATUS_MESSAGE)
                   if n not in self.layouts]
        if missing:
            raise ValueError(f"DBC {path or dbm.DEFAULT_DBC}: messages missing: {missing}")
        self.groups = {n: _Group([self.layouts[n]]) for n in self.layouts}
        self.state = _Group([self.layouts[n] for n in dbm.STATE_MESSAGES])
        self.state_ids = [self.layouts[n].frame_id for n in dbm.STATE_MESSAGES]
        # State signal order -> index into v = [x (22), speed].
        names = list(STATE_NAMES) + ["speed"]
        sig_names = [s for _, s, _ in self.state.names]
        if sorted(sig_names) != sorted(names):
            raise ValueError("DBC TruckState* signals do not match plant.state.STATE_NAMES + "
                             f"speed: extra {set(sig_names) - set(names)}, "
                             f"missing {set(names) - set(sig_names)}")
        self.state_perm = np.array([names.index(s) for s in sig_names])
        self._tx_counter: dict[str, int] = {}
        self._tx_lock = threading.Lock()  # a timing thread and the loop may both send

    # ---------------------------------------------------------------------- helpers
    def next_counter(self, name: str) -> int:
        """Next transmit alive counter of message ``name`` (0, 1, ..., 14, 0, ...)."""
        with self._tx_lock:
            c = (self._tx_counter.get(name, -1) + 1) % COUNTER_MODULUS
            self._tx_counter[name] = c
        return c

    def layout_for(self, frame_id: int) -> MessageLayout | None:
        return self.by_id.get(frame_id)

    def state_limits(self) -> tuple[np.ndarray, np.ndarray, float, float]:
        """DBC [min, max] of the state in STATE_NAMES order: (x_lo (22,), x_hi (22,), speed_lo,
        speed_hi); e.g. for a saturating sensor model that never sends out-of-range values."""
        lo, hi = np.empty(N_STATES + 1), np.empty(N_STATES + 1)
        lo[self.state_perm], hi[self.state_perm] = self.state.lo, self.state.hi
        return lo[:N_STATES], hi[:N_STATES], float(lo[N_STATES]), float(hi[N_STATES])

    def command_from_values(self, values, counter: int | None = None,
                            timestamp: float = 0.0) -> DamperCommand:
        """DamperCommand from checked signal values (``FrameResult.values`` of a command)."""
        return self._command_from_values(values, counter, timestamp)

    # ---------------------------------------------------------------------- state
    def _state_values(self, frame: TruckStateFrame) -> np.ndarray:
        x = np.asarray(frame.x, dtype=float)
        if x.shape != (N_STATES,):
            raise ValueError(f"TruckStateFrame.x must have shape ({N_STATES},), got {x.shape}")
        v = np.empty(N_STATES + 1)
        v[:N_STATES] = x
        v[N_STATES] = frame.speed
        vals = v[self.state_perm]
        self.state.check_range(vals)
        return vals

    def encode_state(self, frame: TruckStateFrame, timestamp: float = 0.0) -> list[can.Message]:
        """The five TruckState frames of one cycle; counter = seq % 15 in every frame."""
        vals = self._state_values(frame)
        ctr = int(frame.seq) % COUNTER_MODULUS
        datas = self.state.pack(vals, [ctr] * self.state.n_msgs)
        return [_message(fid, d, timestamp) for fid, d in zip(self.state_ids, datas, strict=True)]

    def _state_from_values(self, vals: np.ndarray, seq: int, ts: float) -> TruckStateFrame:
        v = np.empty(N_STATES + 1)
        v[self.state_perm] = vals
        return TruckStateFrame(seq=seq, x=v[:N_STATES], speed=float(v[N_STATES]), timestamp=ts)

    def decode_state(self, messages: list[can.Message]) -> TruckStateFrame:
        """Decode one complete cycle (five frames, any order), checking id, length, CRC, counter
        consistency and range; raises FrameError. Receivers use StateReceiver instead."""
        vals, counter, ts = self.decode_cycle(messages, self.state_ids, self.state, "state")
        return self._state_from_values(vals, counter, ts)

    def quantize_state(self, frame: TruckStateFrame) -> TruckStateFrame:
        """What a receiver decodes from encode_state(frame): same seq % 15, quantised x."""
        vals = self._state_values(frame)
        datas = self.state.pack(vals, [0] * self.state.n_msgs)
        out = self._state_from_values(self.state.unpack(datas), int(frame.seq) % SEQ_MODULUS,
                                      frame.timestamp)
        return out

    # ---------------------------------------------------------------------- command
    def _command_values(self, cmd: DamperCommand) -> list[float]:
        f = cmd.forces
        if len(f) != N_DAMPERS or np.ndim(f) != 1:
            raise ValueError(f"DamperCommand.forces must have shape ({N_DAMPERS},), "
                             f"got {np.shape(f)}")
        vals = [int(CommandMode(cmd.mode)), int(cmd.seq) % SEQ_MODULUS, *map(float, f)]
        self.groups[dbm.COMMAND_MESSAGE].check_range_one(vals)
        return vals

    def encode_command(self, cmd: DamperCommand, counter: int | None = None,
                       timestamp: float = 0.0) -> can.Message:
        """The DamperCommand frame; counter None = this codec's next alive counter."""
        vals = self._command_values(cmd)
        ctr = self.next_counter(dbm.COMMAND_MESSAGE) if counter is None else int(counter)
        data = self.groups[dbm.COMMAND_MESSAGE].pack_one(vals, ctr)
        return _message(dbm.ID_COMMAND, data, timestamp)

    def _command_from_values(self, vals, counter, ts) -> DamperCommand:
        return DamperCommand(seq=int(round(vals[1])), forces=np.array(vals[2:], dtype=float),
                             mode=CommandMode(int(round(vals[0]))), counter=counter, timestamp=ts)

    def decode_command(self, msg: can.Message) -> DamperCommand:
        """Decode and check one DamperCommand (id, length, CRC, counter value, range)."""
        vals = self._decode_checked(msg, dbm.COMMAND_MESSAGE)
        return self._command_from_values(vals, msg.data[1] & 0x0F, float(msg.timestamp or 0.0))

    def quantize_command(self, cmd: DamperCommand) -> DamperCommand:
        """Exactly what the receiver decodes from encode_command(cmd) (forces on the 16 N grid).
        Does not advance the alive counter."""
        g = self.groups[dbm.COMMAND_MESSAGE]
        vals = g.unpack_one(g.pack_one(self._command_values(cmd), 0))
        return self._command_from_values(vals, cmd.counter, cmd.timestamp)

    # ---------------------------------------------------------------------- statuses
    def encode_damper_status(self, st: DamperStatus, counter: int | None = None,
                             timestamp: float = 0.0) -> can.Message:
        f = np.asarray(st.forces, dtype=float)
        sat = np.asarray(st.saturated, dtype=bool)
        if f.shape != (N_DAMPERS,) or sat.shape != (N_DAMPERS,):
            raise ValueError("DamperStatus.forces and .saturated must have shape (4,)")
        vals = np.concatenate([[int(DamperMode(st.mode))], f, sat.astype(float)])
        g = self.groups[dbm.DAMPER_STATUS_MESSAGE]
        g.check_range(vals)
        ctr = self.next_counter(dbm.DAMPER_STATUS_MESSAGE) if counter is None else int(counter)
        return _message(dbm.ID_DAMPER_STATUS, g.pack(vals, [ctr])[0], timestamp)

    def decode_damper_status(self, msg: can.Message) -> DamperStatus:
        v = self._decode_checked(msg, dbm.DAMPER_STATUS_MESSAGE)
        return DamperStatus(forces=np.array(v[1:5]), saturated=np.array(v[5:9]) > 0.5,
                            mode=DamperMode(int(round(v[0]))), counter=msg.data[1] & 0x0F,
                            timestamp=float(msg.timestamp or 0.0))

    def encode_controller_status(self, st: ControllerStatus, counter: int | None = None,
                                 timestamp: float = 0.0) -> can.Message:
        """Solve times saturate at the DBC max (10 ms); counts are sent modulo 4096."""
        g = self.groups[dbm.CONTROLLER_STATUS_MESSAGE]
        tmax = float(g.hi[1])
        for name in ("solve_time", "solve_time_max"):
            t = getattr(st, name)
            if not (math.isfinite(t) and t >= 0):
                raise SignalRangeError(dbm.CONTROLLER_STATUS_MESSAGE, name, t, 0.0, tmax, "s")
        vals = np.array([int(CommandMode(st.mode)), min(st.solve_time, tmax),
                         min(st.solve_time_max, tmax), int(st.deadline_misses) % 4096,
                         int(st.fallbacks) % 4096, bool(st.fault_latched),
                         bool(st.foreign_sender), bool(st.input_degraded), bool(st.rt_sched)],
                        dtype=float)
        g.check_range(vals)
        ctr = self.next_counter(dbm.CONTROLLER_STATUS_MESSAGE) if counter is None else int(counter)
        return _message(dbm.ID_CONTROLLER_STATUS, g.pack(vals, [ctr])[0], timestamp)

    def decode_controller_status(self, msg: can.Message) -> ControllerStatus:
        v = self._decode_checked(msg, dbm.CONTROLLER_STATUS_MESSAGE)
        return ControllerStatus(
            mode=CommandMode(int(round(v[0]))), solve_time=float(v[1]),
            solve_time_max=float(v[2]), deadline_misses=int(round(v[3])),
            fallbacks=int(round(v[4])), fault_latched=bool(v[5] > 0.5),
            foreign_sender=bool(v[6] > 0.5), input_degraded=bool(v[7] > 0.5),
            rt_sched=bool(v[8] > 0.5), counter=msg.data[1] & 0x0F,
            timestamp=float(msg.timestamp or 0.0))

    # ---------------------------------------------------------------------- generic checks
    def classify(self, msg: can.Message) -> tuple[MessageLayout | None, E2EStatus | None, str]:
        """Stateless id / source / length / CRC / counter-value check of one frame.

        Returns (layout or None, failing status or None if the frame passed, detail)."""
        fid = msg.arbitration_id
        if msg.is_error_frame or msg.is_remote_frame or not msg.is_extended_id:
            kind = ("error" if msg.is_error_frame else "remote" if msg.is_remote_frame
                    else "standard")
            return None, E2EStatus.UNKNOWN_ID, f"{kind} frame 0x{fid:X}"
        lay = self.by_id.get(fid)
        if lay is None:
            prio, pgn, sa = dbm.j1939_fields(fid)
            lay = self.by_pgn.get(pgn)
            if lay is None:
                return None, E2EStatus.UNKNOWN_ID, f"unknown id 0x{fid:08X} (PGN 0x{pgn:04X})"
            if sa != lay.source_address:
                return lay, E2EStatus.WRONG_SOURCE, (
                    f"{lay.name} (PGN 0x{pgn:04X}) from source 0x{sa:02X}, expected "
                    f"0x{lay.source_address:02X}")
            # Same PGN and source, other priority: J1939 receivers match on PGN + SA.
        data = msg.data
        if data is None or len(data) != lay.dlc or msg.dlc != lay.dlc:
            n = 0 if data is None else len(data)
            return lay, E2EStatus.WRONG_LENGTH, f"{lay.name} with {n} bytes, expected {lay.dlc}"
        table = J1850_TABLE
        did = lay.data_id
        crc = table[did & 0xFF]
        crc = table[crc ^ (did >> 8)]
        for b in data[1:]:
            crc = table[crc ^ b]
        if crc != data[0]:
            return lay, E2EStatus.WRONG_CRC, (f"{lay.name} CRC 0x{data[0]:02X}, "
                                              f"computed 0x{crc:02X}")
        if (data[1] & 0x0F) >= COUNTER_MODULUS:
            return lay, E2EStatus.WRONG_SEQUENCE, f"{lay.name} counter 15 is invalid in P11"
        return lay, None, ""

    def checked_cycle(self, messages: list[can.Message], ids: tuple[int, ...] | list[int],
                      what: str) -> list[bytearray]:
        """The payloads of one multi-frame cycle in ``ids`` order (messages in any order),
        each E2E-checked, all with the same counter; FrameError names the missing frame or the
        mixed counters."""
        by_id = {m.arbitration_id: m for m in messages}
        frames = []
        for fid in ids:
            m = by_id.get(fid)
            if m is None:
                raise FrameError(E2EStatus.TIMED_OUT, f"{what} frame 0x{fid:08X} missing")
            self.check_e2e(m)
            frames.append(m.data)
        counters = {f[1] & 0x0F for f in frames}
        if len(counters) != 1:
            raise FrameError(E2EStatus.WRONG_SEQUENCE, f"{what} frames of mixed cycles {counters}")
        return frames

    def decode_cycle(self, messages: list[can.Message], ids: tuple[int, ...] | list[int],
                     group: _Group, what: str) -> tuple[np.ndarray, int, float]:
        """One complete cycle of ``group`` checked (checked_cycle, then range; FrameError):
        (values in group signal order, the alive counter, the newest timestamp s)."""
        frames = self.checked_cycle(messages, ids, what)
        vals = group.unpack(frames)
        bad = group.out_of_range(vals)
        if bad:
            raise FrameError(E2EStatus.OUT_OF_RANGE, bad)
        return vals, frames[0][1] & 0x0F, max(float(m.timestamp or 0.0) for m in messages)

    def check_e2e(self, msg: can.Message) -> MessageLayout:
        lay, status, detail = self.classify(msg)
        if status is not None or lay is None:
            raise FrameError(status or E2EStatus.UNKNOWN_ID, detail)
        return lay

    def values(self, lay: MessageLayout, data: bytes | bytearray) -> list[float]:
        """Physical signal values (layout order, E2E signals excluded), no checks."""
        return self.groups[lay.name].unpack_one(data)

    def range_error(self, lay: MessageLayout, values: list[float]) -> str | None:
        return self.groups[lay.name].out_of_range_one(values)

    def _decode_checked(self, msg: can.Message, name: str) -> list[float]:
        lay = self.check_e2e(msg)
        if lay.name != name:
            raise FrameError(E2EStatus.UNKNOWN_ID, f"expected {name}, got {lay.name}")
        vals = self.values(lay, msg.data)
        bad = self.range_error(lay, vals)
        if bad:
            raise FrameError(E2EStatus.OUT_OF_RANGE, bad)
        return vals

    def decode_any(self, msg: can.Message):
        """Typed object for any DBC frame (checked), or raises FrameError."""
        lay = self.check_e2e(msg)
        if lay.name == dbm.COMMAND_MESSAGE:
            return self.decode_command(msg)
        if lay.name == dbm.DAMPER_STATUS_MESSAGE:
            return self.decode_damper_status(msg)
        if lay.name == dbm.CONTROLLER_STATUS_MESSAGE:
            return self.decode_controller_status(msg)
        vals = self.values(lay, msg.data)
        bad = self.range_error(lay, vals)
        if bad:
            raise FrameError(E2EStatus.OUT_OF_RANGE, bad)
        return dict(zip(lay.signals, vals, strict=True))


# ------------------------------------------------------------------ module-level convenience
_default: Codec | None = None


def default_codec() -> Codec:
    """A process-wide Codec on the packaged DBC (created on first use)."""
    global _default
    if _default is None:
        _default = Codec()
    return _default


def encode_state(frame: TruckStateFrame, timestamp: float = 0.0) -> list[can.Message]:
    return default_codec().encode_state(frame, timestamp)


def decode_state(messages: list[can.Message]) -> TruckStateFrame:
    return default_codec().decode_state(messages)


def quantize_state(frame: TruckStateFrame) -> TruckStateFrame:
    return default_codec().quantize_state(frame)


def encode_command(cmd: DamperCommand, counter: int | None = None,
                   timestamp: float = 0.0) -> can.Message:
    return default_codec().encode_command(cmd, counter, timestamp)


def decode_command(msg: can.Message) -> DamperCommand:
    return default_codec().decode_command(msg)


def quantize_command(cmd: DamperCommand) -> DamperCommand:
    return default_codec().quantize_command(cmd)

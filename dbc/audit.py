"""Audit building block: join every DamperCommand to the TruckState cycle it answers.

A command answers the most recent *completed* state cycle whose sequence number (0..14) equals
its ``state_seq`` and that completed before the command (bus timestamps). With a 5 ms cycle
and a deadline inside it (the daemon's: 4 ms) a valid answer is always to the newest state, so
the 15-value sequence space leaves a 70 ms margin before an answer could be attributed to the
wrong cycle; a command whose matched state is older than ``max_age`` (default 10 cycles) is
reported unmatched instead.
Latency = command timestamp - timestamp of the frame that completed the state.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass, field

import can
import numpy as np

from dbc import database as dbm
from dbc.codec import Codec, DamperCommand, TruckStateFrame, default_codec
from dbc.e2e import E2EStatus
from dbc.receiver import FrameReceiver, StateReceiver
from dbc.sensors import SensorAssembler
from plant.state import N_STATES


@dataclass
class CommandMatch:
    """One command joined to its state (state None if unmatched)."""

    command: DamperCommand
    state: TruckStateFrame | None
    state_index: int | None  # index of the state in AuditJoin.states
    latency: float | None  # s
    duplicate: bool = False  # a second command for an already answered state
    status: E2EStatus = E2EStatus.OK  # the command frame's own E2E verdict


@dataclass
class AuditJoin:
    states: list[TruckStateFrame] = field(default_factory=list)
    matches: list[CommandMatch] = field(default_factory=list)
    e2e_errors: dict[str, int] = field(default_factory=dict)  # status -> count (not OK)
    stats: dict[str, dict[str, int]] = field(default_factory=dict)

    @property
    def matched(self) -> list[CommandMatch]:
        return [m for m in self.matches if m.state is not None and not m.duplicate]

    @property
    def unmatched_commands(self) -> list[CommandMatch]:
        return [m for m in self.matches if m.state is None]

    @property
    def unanswered_states(self) -> list[int]:
        answered = {m.state_index for m in self.matches if m.state_index is not None}
        return [i for i in range(len(self.states)) if i not in answered]


_JOINABLE = (E2EStatus.OK, E2EStatus.OK_SOME_LOST, E2EStatus.REPEATED, E2EStatus.WRONG_SEQUENCE)


class LogFrames:
    """Check the frames of a log one by one (file order) and hand back what an audit joins:
    ``feed(msg)`` -> a completed TruckStateFrame, a (DamperCommand, E2EStatus) pair, or None.
    A plant that sends the sensor frames (dbc/sensors.py) instead of the states gives, for each
    complete sensor cycle, a TruckStateFrame with its sequence number and time and the state
    unknown (x all NaN): the commands are matched and timed against it, their passivity is
    judged where the true velocity is known (the plant node's own audit).

    Every CRC-valid, in-range command is handed back whatever its counter says (a repeated or
    out-of-sequence command is exactly what an audit must see), with that status. State and
    other frames are checked and counted; ``stats()`` and ``e2e_errors()`` give the counts.
    Memory is bounded (the receivers' per-message history), so a log of any length streams."""

    def __init__(self, codec: Codec | None = None, max_spread: float | None = None) -> None:
        """``max_spread``: s, the widest spread of one cycle's frames (default the receivers'
        10 periods; a lockstep run's, where the plant may be held between two frames, is the
        daemon's own, controller.daemon.loop_base.LOCKSTEP_MAX_SPREAD)."""
        self.codec = codec or default_codec()
        self._states = StateReceiver(self.codec)
        self._others = FrameReceiver(self.codec)
        self._sensors = SensorAssembler(self.codec)
        if max_spread is not None:
            if not max_spread > 0:
                raise ValueError(f"max_spread must be > 0 s, got {max_spread!r}")
            self._states.max_spread = self._sensors.max_spread = float(max_spread)
        self._sensor_names = frozenset((*dbm.SENSOR_MESSAGES, dbm.SPEED_MESSAGE))

    def feed(self, msg: can.Message) -> TruckStateFrame | tuple[DamperCommand, E2EStatus] | None:
        codec = self.codec
        lay = codec.layout_for(msg.arbitration_id) if msg.is_extended_id else None
        if lay is not None and lay.name == dbm.COMMAND_MESSAGE:
            res = self._others.check(msg)
            if res.status not in _JOINABLE or res.layout is None:
                return None
            vals = res.values if res.values is not None else codec.values(res.layout, msg.data)
            if codec.range_error(res.layout, vals):
                return None
            return codec._command_from_values(vals, res.counter, res.timestamp), res.status
        if lay is not None and lay.name in self._sensor_names:
            cyc = self._sensors.feed(msg)
            if cyc is None:
                return None
            return TruckStateFrame(seq=cyc.seq, x=np.full(N_STATES, np.nan),
                                   speed=float(cyc.readings[-1]), timestamp=cyc.timestamp)
        if lay is not None and lay.name not in dbm.STATE_MESSAGES:
            self._others.check(msg)
            return None
        return self._states.feed(msg)

    def stats(self) -> dict[str, dict[str, int]]:
        """Frames per DBC message name (or UNKNOWN) per E2E status."""
        merged: dict[str, dict[str, int]] = {}
        for rx in (self._states, self._others, self._sensors):
            for name, cnt in rx.stats().items():
                dst = merged.setdefault(name, {})
                for k, v in cnt.items():
                    dst[k] = dst.get(k, 0) + v
        return merged

    def e2e_errors(self) -> dict[str, int]:
        """Frames per E2E status other than OK, over all messages."""
        errs: dict[str, int] = {}
        for cnt in self.stats().values():
            for k, v in cnt.items():
                if k != E2EStatus.OK.value:
                    errs[k] = errs.get(k, 0) + v
        return errs


def join_commands_to_states(messages: Iterable[can.Message], codec: Codec | None = None,
                            max_age: float = 10 * dbm.CYCLE) -> AuditJoin:
    """Check every frame, assemble states, and join each valid command to its state.

    The last state of the log is not counted as unanswered if the log ends before its command
    could have arrived (within max_age of the end)."""
    frames = LogFrames(codec)
    out = AuditJoin()
    latest: dict[int, int] = {}  # seq -> index of the latest completed state with that seq
    answered: set[int] = set()
    last_ts = 0.0
    for msg in messages:
        last_ts = max(last_ts, float(msg.timestamp or 0.0))
        got = frames.feed(msg)
        if isinstance(got, tuple):
            cmd, status = got
            idx = latest.get(cmd.seq)
            st = out.states[idx] if idx is not None else None
            if st is not None and not (0.0 <= cmd.timestamp - st.timestamp <= max_age):
                idx, st = None, None
            dup = idx is not None and idx in answered
            if idx is not None:
                answered.add(idx)
            out.matches.append(CommandMatch(cmd, st, idx, None if st is None else
                                            cmd.timestamp - st.timestamp, dup, status))
        elif got is not None:
            out.states.append(got)
            latest[got.seq] = len(out.states) - 1
    # A trailing state the log cut off before its answer is not "unanswered".
    while out.states and last_ts - out.states[-1].timestamp < max_age and (
            len(out.states) - 1) not in answered:
        out.states.pop()
    out.stats = frames.stats()
    out.e2e_errors = frames.e2e_errors()
    return out

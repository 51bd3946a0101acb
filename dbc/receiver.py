"""Receivers: check every frame (id, source, length, CRC, counter, range), count the verdicts,
and hand back only good data. Nothing here raises into the caller's loop.

- ``FrameReceiver.check(msg) -> FrameResult``: the per-frame verdict for any frame, with the P11
  counter rule applied per message (its own alive-counter history per DBC message).
- ``StateReceiver.feed(msg) -> TruckStateFrame | None``: assembles one consistent state from
  the five TruckState frames of one cycle (same counter = same sequence number, bus timestamps
  within ``max_spread``); frames of a cycle that never completes are dropped
  (``incomplete_cycles``).
- ``CommandReceiver.feed(msg) -> DamperCommand | None``: the plant / damper ECU side.

Statuses are counted per message name (unknown ids under ``"UNKNOWN"``): ``counts[name][status]``.
Timeouts are time-based, not frame-based: call ``timed_out(now)`` once per cycle; it reports the
messages whose last usable frame is older than ``timeout`` and counts one TIMED_OUT per episode.
"""

from __future__ import annotations

import collections
from dataclasses import dataclass

import can
import numpy as np

from dbc import database as dbm
from dbc.codec import Codec, DamperCommand, MessageLayout, TruckStateFrame, default_codec
from dbc.e2e import E2EStatus, counter_status, lost_frames

UNKNOWN = "UNKNOWN"


def cycle_break(pending_counter: int, pending_ts: float, counter: int, ts: float,
                max_spread: float) -> str | None:
    """Why a usable frame (E2E counter ``counter``, bus time ``ts``) cannot join a pending
    multi-frame cycle opened by a frame with ``pending_counter`` at ``pending_ts``: another
    counter (the next cycle began), or frames further apart than ``max_spread`` s (timestamps
    of 0 are not judged). None: it belongs to the pending cycle. The rule of StateReceiver."""
    if pending_counter != counter:
        return f"cycle {pending_counter} incomplete when cycle {counter} began"
    if ts and pending_ts and abs(ts - pending_ts) > max_spread:
        return f"cycle {counter} spread over more than {max_spread:g} s"
    return None


def join_cycle(pending: dict[int, tuple[int, list[float], float]]) -> tuple[np.ndarray, float]:
    """A completed multi-frame cycle (slot -> (counter, values, bus time)): the values of every
    slot in slot order, and the bus time of its latest frame (s). Empties ``pending``."""
    vals = np.array([v for i in range(len(pending)) for v in pending[i][1]])
    ts = max(p[2] for p in pending.values())
    pending.clear()
    return vals, ts


@dataclass
class FrameResult:
    """Verdict on one frame. values: physical signal values (layout order) when decoded."""

    status: E2EStatus
    name: str  # DBC message name or "UNKNOWN"
    frame_id: int
    timestamp: float
    counter: int | None = None
    lost: int = 0  # frames lost before this one (OK_SOME_LOST)
    values: list[float] | None = None
    detail: str = ""
    layout: MessageLayout | None = None


class FrameReceiver:
    """Stateful per-message E2E checker.

    max_delta_counter: largest counter step still accepted as OK_SOME_LOST (P11
    MaxDeltaCounter); timeout: s without a usable frame before a message counts as TIMED_OUT
    (default 3 cycles of that message).
    """

    def __init__(self, codec: Codec | None = None, max_delta_counter: int = 3,
                 timeout: float | None = None) -> None:
        self.codec = codec or default_codec()
        self.max_delta_counter = int(max_delta_counter)
        self.timeout = timeout
        self._last_counter: dict[str, int] = {}
        self._last_ok_time: dict[str, float] = {}
        self._timed_out: set[str] = set()
        self.counts: dict[str, collections.Counter] = collections.defaultdict(collections.Counter)
        self.last: dict[str, FrameResult] = {}
        self.internal_errors = 0

    def reset(self) -> None:
        self._last_counter.clear()
        self._last_ok_time.clear()
        self._timed_out.clear()

    def _count(self, res: FrameResult) -> FrameResult:
        self.counts[res.name][res.status] += 1
        self.last[res.name] = res
        return res

    def check(self, msg: can.Message) -> FrameResult:
        """Verdict on one frame; never raises (malformed input counts as WRONG_LENGTH)."""
        ts = float(msg.timestamp or 0.0)
        fid = int(msg.arbitration_id)
        try:
            lay, status, detail = self.codec.classify(msg)
        except Exception as exc:  # noqa: BLE001 - a bad frame must never stop the loop
            self.internal_errors += 1
            return self._count(FrameResult(E2EStatus.WRONG_LENGTH, UNKNOWN, fid, ts,
                                           detail=f"malformed frame: {exc!r}"))
        name = lay.name if lay is not None else UNKNOWN
        if status is not None:
            if status is E2EStatus.WRONG_SEQUENCE:
                self._last_counter.pop(name, None)  # resync on the next good frame
            return self._count(FrameResult(status, name, fid, ts, detail=detail, layout=lay))
        assert lay is not None
        counter = msg.data[1] & 0x0F
        prev = self._last_counter.get(name)
        status = counter_status(prev, counter, self.max_delta_counter)
        lost = lost_frames(prev, counter) if status is E2EStatus.OK_SOME_LOST else 0
        self._last_counter[name] = counter  # also resyncs after WRONG_SEQUENCE
        res = FrameResult(status, name, fid, ts, counter=counter, lost=lost, layout=lay)
        if status.usable:
            vals = self.codec.values(lay, msg.data)
            bad = self.range_error(lay, vals)
            if bad:
                res.status, res.detail = E2EStatus.OUT_OF_RANGE, bad
            else:
                res.values = vals
                self._last_ok_time[name] = ts
                self._timed_out.discard(name)
        elif status is E2EStatus.REPEATED:
            res.detail = f"{name} counter {counter} repeated"
        else:
            res.detail = f"{name} counter {prev} -> {counter}"
        return self._count(res)

    def range_error(self, lay: MessageLayout, values: list[float]) -> str | None:
        """Why the decoded ``values`` of a frame of ``lay`` are out of range (None: in range).
        The DBC [min, max] check of the codec; a subclass may accept more (e.g. the J1939
        'not available' codes of the sensor frames, dbc.sensors)."""
        return self.codec.range_error(lay, values)

    def timed_out(self, now: float, names: tuple[str, ...] | None = None) -> list[str]:
        """Messages (default: all seen so far) without a usable frame for > timeout at ``now``.
        A message never received is timed out once ``now`` is past its first deadline, i.e.
        callers should pass ``names`` explicitly for messages they require."""
        out = []
        for name in names if names is not None else tuple(self._last_ok_time):
            lay = self.codec.layouts.get(name)
            limit = self.timeout if self.timeout is not None else (
                3.0 * (lay.cycle_time if lay else dbm.CYCLE))
            last = self._last_ok_time.get(name)
            if last is None or now - last > limit:
                out.append(name)
                if name not in self._timed_out:
                    self._timed_out.add(name)
                    self.counts[name][E2EStatus.TIMED_OUT] += 1
        return out

    def stats(self) -> dict[str, dict[str, int]]:
        """Plain dict {message: {status: count}} (for JSON / metrics)."""
        return {n: {s.value: c for s, c in cnt.items()} for n, cnt in sorted(self.counts.items())}

    def total(self, status: E2EStatus) -> int:
        return sum(cnt[status] for cnt in self.counts.values())


class StateReceiver(FrameReceiver):
    """Assembles TruckStateFrames; other frames are checked and counted, then ignored.

    max_spread (s, default 10 cycles): the frames of one cycle must carry bus timestamps at
    most this far apart. The counter alone cannot tell a cycle from the one 15 cycles later
    (same 4-bit value): after a loss (a full receive buffer, a stalled reader), the partial
    frames of an old cycle would otherwise complete with frames of a later cycle of the same
    counter - a state mixing signals 75 ms apart, e.g. an old damper velocity under new
    positions. The bound must hold the slowest honest cycle and stay below the 15 nominal
    periods (75 ms) after which the counter repeats: five 29-bit frames take ~1.3 ms at
    500 kbit/s and ~5.2 ms at 125 kbit/s, but a sender that is not real time can be preempted
    between two frames of one cycle - inside UML a lockstep plant node sending its five frames
    one by one (python-can) spread them over 9.8 ms in one run, and with a bound of 3 cycles
    a fresh-clone CI run failed the lockstep checks the same way as with 1 (the spread there
    was not measured; 2026-12-13). Residual risk: a sender in a
    catch-up burst faster than 3.3 ms per cycle repeats a counter within the bound. Frames
    without a timestamp (0) are not judged."""

    def __init__(self, codec: Codec | None = None, max_delta_counter: int = 3,
                 timeout: float | None = None, max_spread: float = 10.0 * dbm.CYCLE) -> None:
        super().__init__(codec, max_delta_counter, timeout)
        self.max_spread = float(max_spread)
        c = self.codec
        self._slot = {c.layouts[n].name: i for i, n in enumerate(dbm.STATE_MESSAGES)}
        self._offsets = np.concatenate([[0], np.cumsum(
            [len(c.layouts[n].signals) for n in dbm.STATE_MESSAGES])])
        self._pending: dict[int, tuple[int, list[float], float]] = {}
        self.completed = 0
        self.cycle_starts = 0  # frames that opened a new pending cycle
        self.incomplete_cycles = 0
        self.last_result: FrameResult | None = None

    def reset(self) -> None:
        """Forget counter history, timeouts and any partial cycle (counts are kept)."""
        super().reset()
        self._pending.clear()

    def feed(self, msg: can.Message) -> TruckStateFrame | None:
        """Take one frame; return the completed state when this frame completes a cycle."""
        try:
            res = self.check(msg)
            self.last_result = res
            slot = self._slot.get(res.name)
            if slot is None or res.values is None:
                return None
            counter = res.counter
            assert counter is not None
            if self._pending:
                first = next(iter(self._pending.values()))
                if cycle_break(first[0], first[2], counter, res.timestamp, self.max_spread):
                    self.incomplete_cycles += 1
                    self._pending.clear()
            if not self._pending:
                self.cycle_starts += 1
            self._pending[slot] = (counter, res.values, res.timestamp)
            if len(self._pending) < len(self._slot):
                return None
            vals, ts = join_cycle(self._pending)
            self.completed += 1
            return self.codec._state_from_values(vals, counter, ts)
        except Exception:  # noqa: BLE001 - never raise into the control loop
            self.internal_errors += 1
            self._pending.clear()
            return None

    def state_timed_out(self, now: float) -> bool:
        """True if any TruckState message has had no usable frame for longer than the timeout."""
        return bool(self.timed_out(now, dbm.STATE_MESSAGES))


class CommandReceiver(FrameReceiver):
    """Plant / damper-ECU side: returns checked DamperCommands, counts everything else."""

    def feed(self, msg: can.Message) -> DamperCommand | None:
        try:
            res = self.check(msg)
            if res.name != dbm.COMMAND_MESSAGE or res.values is None:
                return None
            return self.codec._command_from_values(res.values, res.counter, res.timestamp)
        except Exception:  # noqa: BLE001
            self.internal_errors += 1
            return None

    def command_timed_out(self, now: float) -> bool:
        return bool(self.timed_out(now, (dbm.COMMAND_MESSAGE,)))

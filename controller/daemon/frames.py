"""The control loop's input side: the frames read from the bus in one batch, fed to the wire
(codec receiver); the states they complete go to the cycle (``on_state``), newest solved and
older ones skipped, and the frame faults to the watchdog."""

from __future__ import annotations

import time

import can

from controller.daemon.loop_base import LoopBase
from controller.daemon.wire import FOREIGN_STATUS, FrameEvent, StateEvent, log_due
from dbc.sequence import ANSWER_CYCLES

FOREIGN_STATUS_LOG_EVERY = 100  # foreign_status records: the first ten, then every 100th


class FrameMixin(LoopBase):
    """Frames in: batches, frame events, the states of a batch to the cycle."""

    def on_frame_event(self, ev: FrameEvent, now: float) -> None:
        """A frame fault, a foreign status frame or our own id from elsewhere at ``now``
        (monotonic s): counted, and the faults and the own id told to the watchdog."""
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
        """One frame as a batch of one (:meth:`on_frames`), read now."""
        self.on_frames([msg])

    def on_frames(self, batch: list[can.Message], now: float | None = None) -> None:
        """Feed every frame read in one go; of the states they complete only the newest is a
        cycle (solved).

        The older ones are skipped as superseded (input fault stale) and, with fewer than
        ANSWER_CYCLES newer states read, answered at once with a passive fallback; with more,
        left unanswered (after a backlog or a burst from the sender the 4-bit state_seq could
        otherwise alias).

        Args:
            batch: the frames in the order read.
            now: monotonic s, when the batch was read (default: now), the local receive time
                of all its frames (one clock read per batch, not per frame: a read costs
                ~8-20 us inside UML).
        """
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

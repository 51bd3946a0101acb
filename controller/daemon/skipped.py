"""The skipped-state path: a state the loop picked up too late to solve (older than
timing.max_state_age) or already holds a newer one of (superseded in its read batch).

Not solved: the loop moves on to the newest. :meth:`SkipMixin._answer_skipped` answers it at
once with the passive command where the decision allows (controller/daemon/decision.py rule 1:
the bus then says the deadline was missed), :meth:`SkipMixin._skip_stale` counts and logs the
skip and tells the watchdog (valid input: the daemon's lag, not bad input).
"""

from __future__ import annotations

import math

import numpy as np

from controller.daemon import watchdog as W
from controller.daemon.decision import (
    LATE_PICKUP,
    SUPERSEDED,
    CycleInputs,
    decide,
    in_alias_window,
)
from controller.daemon.loop_base import LoopBase
from controller.daemon.wire import StateEvent


class SkipMixin(LoopBase):
    """The control loop's handling of a state it skips unsolved."""

    def _answer_skipped(self, ev: StateEvent, seq64: int, t_arr: float, deadline: float,
                        superseded: bool, newer: int, pickup_age: float) -> bool:
        """Send the passive command for a state the loop skips (stale at pick-up or
        superseded), mode FALLBACK_DEADLINE_MISS (FAULT_LATCHED while latched), fallback
        reason ``superseded`` or ``late_pickup``, when the decision says so. True if it went
        out; False if it is not to be answered, or already as old as the alias window at the
        send (not sent: the E2E counter is kept for the next command).
        The passive command is always allowed (safety layer); it is recorded as the rate
        reference, because the ECU applies it at this state's actuation instant."""
        d = decide(CycleInputs(self.wd.mode, skipped=SUPERSEDED if superseded else LATE_PICKUP,
                               answer_skipped=self.cfg.timing.answer_skipped, newer=newer,
                               age=pickup_age, alias_age=self.alias_age))
        if d.mode is None:
            return False  # not to be answered: nothing encoded
        v = np.asarray(ev.meas.damper_velocity, dtype=float)
        forces, _ = self.safety.passive(v)
        msg = self._encode(forces, d.mode, ev.seq)
        age = self.clock() - t_arr
        if not (d.send and in_alias_window(age, self.alias_age)):  # rule 4, at the send
            self._reuse_counter = msg.data[1] & 0x0F
            return False
        st = self.stats
        if age > st.answer_age_max:
            st.answer_age_max = age
        sent = self._send(msg)
        t_sent = self.clock()
        self.safety.record(forces, t_sent)
        if sent and self._wire_commanded is not None:
            self._wire_commanded(ev.seq, forces, d.mode.name)
        st.stale_answered += 1
        self._count_command(ev.seq, seq64, t_arr, t_sent, d.mode, d.reason)
        if t_sent > deadline or not sent:
            st.deadline_misses += 1
        if self.on_command is not None:
            self.on_command(msg, {"seq": ev.seq, "seq64": seq64, "mode": d.mode,
                                  "reason": d.reason, "t_arrival": t_arr, "t_sent": t_sent,
                                  "sent": sent, "age_at_send": age,
                                  "t_start": t_sent, "deadline": deadline,
                                  "t_drained": self._t_drained, "forces": np.asarray(forces),
                                  "v": v, "solve": math.nan, "solve_cpu": math.nan,
                                  "roundtrip": math.nan, "t_request": math.nan,
                                  "t_answer": math.nan})
        return True

    def _skip_stale(self, ev: StateEvent, seq64: int, now: float, age: float,
                    superseded: bool, counted_state: bool = False,
                    answered: bool = False, newer: int = 0) -> None:
        """Count and log a skipped state and tell the watchdog (``on_skipped``).

        ``counted_state``: the watchdog already took the state as valid input (an answer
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

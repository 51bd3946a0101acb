"""The damper ECU's receive side: each DamperCommand frame becomes a :class:`CommandRecord`,
matched to the state it answers (hil/plant_node.py sends the states and applies the answers).

Matching (online): a command answers the newest state of its 4-bit sequence sent before it, if
that was sent not more than ``max_age_cycles`` (14) periods before it: the controller daemon
never answers an older state (a state it lags behind is skipped, and answered at once with a
passive fallback only while it is younger than 13 periods), so any number of skipped states
before it does not matter. Not applied (and flagged): no such state (unmatched), a second state
of the sequence in that window after the last answered one (a burst: ambiguous), an answer to
an older state than the last answer (out of order: the controller answers in order, so one of
the two aliased), a second answer to a state (duplicate).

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
(``PassivityRegion.margin``) against the damper velocity *of that state as sent* (quantised;
with the sensor frames, of the true state: no velocity is sent), E2E status, mode and reason.
"""

from __future__ import annotations

from collections import deque

import can
import numpy as np

from dbc import database as dbm
from dbc.codec import SEQ_MODULUS, Codec, CommandMode
from dbc.receiver import FrameReceiver
from hil.plant_config import NodeConfig
from hil.plant_records import CommandRecord, state_of
from plant.damper_region import PassivityRegion

# Command modes that do not answer a state: "apply your own fail-safe law" (zero forces).
FAILSAFE_REQUEST_MODES = frozenset(m for m in CommandMode if m.requests_failsafe)
# In-order answers kept for the after-the-fact re-attribution of an aliased tail (320 ms).
REALIAS_CHAIN = 64

# state n -> (wall time before its first frame, after its last frame, damper velocity v)
Sent = tuple[float, float, np.ndarray]


class CommandMatcher:
    """The sent-state table, the command records and the answers matched to states (module
    docstring), plus the two facts of the frames the apply rule reads: a fail-safe request
    since the newest answer, and bad frames since the last valid one."""

    def __init__(self, cfg: NodeConfig, codec: Codec, region: PassivityRegion) -> None:
        self.cfg, self.codec, self.region = cfg, codec, region
        self.rx = FrameReceiver(codec)
        self.sent: dict[int, Sent] = {}
        self.keep_sent = max(4 * SEQ_MODULUS, int(cfg.max_lag / cfg.period) + SEQ_MODULUS)
        self.n_next = 0  # next state number to send
        self.records: list[CommandRecord] = []
        self.answers: dict[int, CommandRecord] = {}  # state n -> its (first) answer
        self.last_answered = -1  # state n of the last answer (the in-order chain)
        self.newest_answer = -1  # state n of the newest answer received
        # the newest REALIAS_CHAIN in-order answers (state_n increasing) and the state of the
        # last answer dropped from it (-1: none yet): the floor a re-attribution must stay above
        self.chain: deque[CommandRecord] = deque()
        self.chain_floor = -1
        self.realiased = 0  # answers re-attributed after the fact (ambiguous)
        self.realiased_applied = 0  # of those, already applied at the damper
        self.failsafe_requested = False
        self.bad_since_valid = 0  # frames that failed E2E / range checks since a valid one
        self.other_frames = 0  # frames that are not DamperCommands

    def note_sent(self, n: int, t_start: float, t_sent: float, v: np.ndarray) -> None:
        """State n went out between wall times t_start and t_sent with damper velocity v."""
        sent = self.sent
        sent[n] = (t_start, t_sent, v)
        # oldest first (insertion order): states skipped late leave gaps, so pop by age, not
        # by n - keep (that leaked one entry per skipped state: the soak's memory growth)
        old = n - self.keep_sent
        while True:
            first = next(iter(sent))
            if first > old:
                break
            del sent[first]
        self.n_next = n + 1

    def on_frame(self, msg: can.Message) -> None:
        """One received frame: a DamperCommand gets its record, matched if it can be."""
        res = self.rx.check(msg)
        if res.name != dbm.COMMAND_MESSAGE:
            self.other_frames += 1
            return
        rec = CommandRecord(t_bus=res.timestamp, e2e=res.status.value)
        self.records.append(rec)
        if res.values is None:
            self.bad_since_valid += 1
            return
        cmd = self.codec._command_from_values(res.values, res.counter, res.timestamp)
        mode = CommandMode(cmd.mode)
        rec.mode, rec.reason, rec.state_seq = mode.name, mode.reason, int(cmd.seq)
        rec.forces = np.asarray(cmd.forces, dtype=float)
        self.bad_since_valid = 0
        if mode in FAILSAFE_REQUEST_MODES:
            self.failsafe_requested = True
            return
        self._match(rec)

    def _candidate(self, rec: CommandRecord) -> tuple[int, Sent] | None:
        """The state a command answers: the newest of its sequence sent before it, if within
        the age window (None: unmatched)."""
        assert rec.state_seq is not None
        newest = self.n_next - 1
        n = newest - (newest - rec.state_seq) % SEQ_MODULUS
        sent = self.sent.get(n) if n >= 0 else None
        if sent is not None and sent[0] > rec.t_bus:  # ... sent before the command
            n -= SEQ_MODULUS
            sent = self.sent.get(n) if n >= 0 else None
        if sent is None or not self._within(rec.t_bus, n, sent):
            return None
        return n, sent

    def _match(self, rec: CommandRecord) -> None:
        """Attribute a valid answer to its state, or flag why it is not applied."""
        found = self._candidate(rec)
        if found is None:
            return  # unmatched: not applied
        n, (_t0, t_state, v) = found
        # The controller never answers a state older than 14 periods (it skips them), so the
        # newest state of the sequence is the one, however many states it skipped before. A
        # second state of the sequence inside the window (states sent in a burst) that the
        # answer order allows (after the last one answered) cannot be told apart: not applied.
        older = self.sent.get(n - SEQ_MODULUS)
        if older is not None and n - SEQ_MODULUS > self.last_answered and \
                self._within(rec.t_bus, n - SEQ_MODULUS, older):
            rec.ambiguous = True
            return
        if n < self.last_answered and n not in self.answers and not self._realias(n):
            # the controller answers in order: an answer to an older state than the last one
            # means one of them carried an aliased sequence; when the chain's tail cannot be
            # the alias (_realias), this one is: not applied
            rec.out_of_order = True
            return
        assert rec.forces is not None
        rec.state_n, rec.latency, rec.v_state = n, rec.t_bus - t_state, v
        rec.margin = float(np.min(self.region.margin(v, rec.forces)))
        if n in self.answers:
            rec.duplicate = True
            return
        self.answers[n] = rec
        self.last_answered = n
        self.newest_answer = max(self.newest_answer, n)
        self.failsafe_requested = False
        chain = self.chain
        chain.append(rec)
        if len(chain) > REALIAS_CHAIN:
            self.chain_floor = state_of(chain.popleft())

    def _realias(self, n: int) -> bool:
        """An in-order answer to state ``n`` below the chain's newest: re-attribute the tail
        above n as aliased answers if that restores the order (module docstring) and return
        True; False (n is the odd one out) if the tail cannot be the alias: n not above the
        answer before the tail, or a tail answer whose older aliases (15, 30, 45 states back)
        all fall outside (that answer, n)."""
        chain = self.chain
        j = len(chain)
        while j and state_of(chain[j - 1]) > n:
            j -= 1
        before = state_of(chain[j - 1]) if j else self.chain_floor
        if n <= before or j == len(chain):
            return False
        tail = list(chain)[j:]
        for r in tail:
            sn = state_of(r)
            if not any(before < sn - k * SEQ_MODULUS < n for k in (1, 2, 3)):
                return False
        for r in tail:
            self._withdraw(r)
        for _ in tail:
            chain.pop()
        self.last_answered = before
        self.newest_answer = max(before, max(self.answers, default=-1))
        return True

    def _withdraw(self, r: CommandRecord) -> None:
        """Re-attribute one answer as aliased: its state is unknown, so are its checks."""
        sn = state_of(r)
        if self.answers.get(sn) is r:
            del self.answers[sn]
        r.matched_n, r.state_n = sn, None
        r.latency = r.margin = None
        r.v_state = None
        r.ambiguous = r.realiased = True
        self.realiased += 1
        self.realiased_applied += bool(r.applied)

    def _within(self, t_bus: float, n: int, sent: Sent) -> bool:
        """Whether a command at bus time ``t_bus`` may answer state ``n``: realtime, sent not
        more than ``max_age_cycles`` periods before it (the controller's age guarantee, bus
        time); lockstep (no new state before the answer), not more than ``max_age_cycles``
        states before the newest."""
        if self.cfg.clock == "realtime":
            return t_bus - sent[1] <= self.cfg.max_age_cycles * self.cfg.period
        return self.n_next - 1 - n <= self.cfg.max_age_cycles

    def prune(self, keep_from: int) -> list[CommandRecord]:
        """Drop the records and answers of states before ``keep_from`` (they can no longer
        change); returns the records dropped."""
        done = [r for r in self.records if r.state_n is None or r.state_n < keep_from]
        self.records = [r for r in self.records if r.state_n is not None and
                        r.state_n >= keep_from]
        self.answers = {n: r for n, r in self.answers.items() if n >= keep_from}
        chain = self.chain
        while chain and state_of(chain[0]) < keep_from:  # handed on: final now
            self.chain_floor = state_of(chain.popleft())
        return done

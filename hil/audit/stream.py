"""The log audit one frame at a time in bounded memory (``StreamAudit``), and the whole-log
entry points built on it (``audit_messages``, ``audit_log``, ``stream_log``)."""

from __future__ import annotations

import bisect
import math
from array import array
from collections import deque
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import can
import numpy as np

from dbc import database as dbm
from dbc.audit import LogFrames
from dbc.codec import SEQ_MODULUS, Codec, CommandMode
from dbc.e2e import E2EStatus
from hil.audit.matching import ALIAS_CYCLES, AnswerChain, newest_candidates
from hil.audit.records import FAILSAFE_REQUEST, AuditResult, Record, force_tolerance, forces_of
from hil.audit.tally import RecordTally
from plant.damper_region import PassivityRegion
from plant.state import DEFL_RATE

STREAM_LAG_S = 2.0  # s: a streaming audit fixes the answer order's choices this far back
REORDER_SLACK_S = 1.0  # s: a streaming audit takes a frame up to this far out of time order
UNANSWERED_LISTED = 50  # unanswered runs described in ``unanswered_at`` (the longest ones)
STALL_CONTEXT_S = 0.3  # s around a run of unanswered states searched for the longest silence


@dataclass(slots=True)
class _Cell:
    """A command record on its way through the streaming audit (file order)."""

    rec: Record
    done: bool = False


@dataclass(slots=True)
class _Answer:
    """A command with candidate states, waiting for the answer order to be resolved."""

    cell: _Cell
    cands: list[int]  # state indices, newest first
    ordered: bool  # in-sequence E2E counter: takes part in the order chain
    choice: int | None = None  # index into cands, once the chain decided
    nxt: int | None = None  # the state the next in-order answer was given


class StreamAudit:
    """The log audit, one frame at a time (file order), in bounded memory.

    ``feed(msg)`` for every frame, then ``finish()`` -> AuditResult. The rules are those of
    ``audit_messages`` (which is this class with every record kept and the answer order
    resolved over the whole log). Streaming (``lag`` s, default STREAM_LAG_S): the answer
    order's choices are fixed ``lag`` s behind the newest command, so only the last few
    seconds of states and commands are held; ``keep_records=False`` keeps no record,
    ``exact=False`` keeps latency and period in fixed 10 us histograms. ``on_record`` gets
    every finished record in file order (a soak derives its own series from them).
    Frames may be out of bus-time order by up to REORDER_SLACK_S (a command is attributed
    once the log has passed it by that much)."""

    def __init__(self, region: PassivityRegion | None = None, codec: Codec | None = None,
                 max_age: float = ALIAS_CYCLES * dbm.CYCLE, tolerance: float | None = None,
                 max_lag: float = 0.5, lag: float | None = STREAM_LAG_S,
                 keep_records: bool = False, exact: bool = False,
                 on_record: Callable[[Record], None] | None = None,
                 max_spread: float | None = None) -> None:
        if region is None:
            from plant.params import load_params

            region = PassivityRegion.from_params(load_params().dampers)
        self.region = region
        self.codec = codec or Codec()
        self.tol = force_tolerance(self.codec) if tolerance is None else float(tolerance)
        self.max_age = float(max_age)
        self.horizon = max(float(max_lag), self.max_age)
        self.lag = None if lag is None else float(lag)
        self.keep_records = keep_records
        self.on_record = on_record
        self.frames = LogFrames(self.codec, max_spread)
        self.tally = RecordTally(self.tol, exact=exact)
        self.records: list[Record] = []
        self.state_times = array("d")
        self.last_ts = 0.0
        self.first_state_t: float | None = None
        # states in the window: index -> bus time, damper velocities; seq -> (indices, times)
        self._n = 0
        self._t: dict[int, float] = {}
        self._v: dict[int, np.ndarray] = {}
        self._by_seq: dict[int, tuple[list[int], list[float]]] = {}
        self._pending: deque[tuple[_Cell, bool]] = deque()  # (command, in order), in the slack
        self._answers: deque[_Answer] = deque()  # file order
        self._out: deque[_Cell] = deque()  # every command, file order
        self._chain = AnswerChain(self.max_age)
        self._prev = -1  # state of the previous in-order answer
        self._answered: set[int] = set()
        self._final = 0  # states below this index are counted (answered or not)
        self.unanswered = 0
        self._runs = {"n": 0, "max": 0, "ge_15": 0}
        self._run = 0
        self.unanswered_at: list[dict[str, Any]] = []  # the first runs, with their context
        self._run_t0 = self._run_t1 = self._run_gap = 0.0  # the current run: times, state gap
        self._cmd_t: deque[float] = deque()  # bus times of the recent commands
        self._ready = 0  # states below this index are old enough to be counted
        self._lo = 0  # states below this index are forgotten
        self._undecided: deque[_Answer] = deque()  # in-order answers awaiting the chain
        self._last_decided: _Answer | None = None
        self._chain_done = False

    # -- input ----------------------------------------------------------------------------
    def feed(self, msg: can.Message) -> None:
        """Take the next frame of the log (file order). Never raises on a bad frame: it is
        counted by its E2E status (``stats``) and left out."""
        self.last_ts = max(self.last_ts, float(msg.timestamp or 0.0))
        got = self.frames.feed(msg)
        if isinstance(got, tuple):
            cmd, status = got
            mode = CommandMode(cmd.mode)
            rec = Record(t_bus=float(cmd.timestamp), e2e=status.value, mode=mode.name,
                         reason=mode.reason, state_seq=int(cmd.seq),
                         forces=np.asarray(cmd.forces, dtype=float))
            cell = _Cell(rec, done=mode.name in FAILSAFE_REQUEST)
            self._out.append(cell)
            if not cell.done:
                self._pending.append((cell, status in (E2EStatus.OK, E2EStatus.OK_SOME_LOST)))
        elif got is not None:
            i, t = self._n, float(got.timestamp)
            self._n += 1
            if self.first_state_t is None:
                self.first_state_t = t
            self._t[i] = t
            self._v[i] = np.asarray(got.x, dtype=float)[DEFL_RATE]
            entry = self._by_seq.setdefault(int(got.seq), ([], []))
            entry[0].append(i)
            entry[1].append(t)
            if self.keep_records:
                self.state_times.append(t)
        self._advance(final=False)

    def finish(self) -> AuditResult:
        """Attribute what is left, count the states, and return the result."""
        self._advance(final=True)
        # A trailing state the log cut off before its answer could arrive is not unanswered.
        n = self._n
        while (n > self._final and (n - 1) not in self._answered
               and self.last_ts - self._t[n - 1] < self.max_age):
            n -= 1
        self._count_states(n)
        if self._run:
            self._close_run(n)
        summary = self.tally.summary(n, e2e_errors=self.frames.e2e_errors(),
                                     unanswered=self.unanswered)
        summary["unanswered_runs"] = dict(self._runs)
        summary["unanswered_at"] = list(self.unanswered_at)
        times = np.frombuffer(self.state_times, dtype=float)[:n] if self.state_times else \
            np.zeros(0)
        return AuditResult(records=self.records, state_times=np.array(times),
                           summary=summary, stats=self.frames.stats(),
                           first_state_t=self.first_state_t)

    # -- the pipeline: pending -> answers (order chain) -> records -> state counts ---------
    def _advance(self, final: bool) -> None:
        limit = math.inf if final else self.last_ts - REORDER_SLACK_S
        while self._pending and (final or self._pending[0][0].rec.t_bus < limit):
            cell, ordered = self._pending.popleft()
            rec = cell.rec
            cands = newest_candidates(self._by_seq, int(rec.state_seq or 0), rec.t_bus,
                                self.horizon)
            if not cands:
                cell.done = True  # no state of its sequence within the horizon: unmatched
                continue
            entry = _Answer(cell, cands, ordered)
            self._answers.append(entry)
            if ordered:
                self._chain.add(rec.t_bus, cands, self._t)
                self._undecided.append(entry)
        self._decide(final)
        while self._answers:
            a = self._answers[0]
            if a.ordered and (a.choice is None or (a.nxt is None and not self._chain_done)):
                break
            self._answers.popleft()
            self._attribute(a.cell.rec, a.cands, a.ordered, a.choice or 0, a.nxt)
            a.cell.done = True
        while self._out and self._out[0].done:
            rec = self._out.popleft().rec
            self.tally.add(rec)
            if rec.mode:
                self._cmd_t.append(rec.t_bus)
            if self.on_record is not None:
                self.on_record(rec)
            if self.keep_records:
                self.records.append(rec)
        if not final:
            front = min(self._answers[0].cell.rec.t_bus if self._answers else math.inf,
                        self._pending[0][0].rec.t_bus if self._pending else math.inf,
                        limit)
            old = front - self.horizon - REORDER_SLACK_S
            while self._ready < self._n and self._t[self._ready] < old:
                self._ready += 1
            if self._ready - self._final >= 256:
                self._count_states(self._ready)
                self._prune(self._ready)

    def _decide(self, final: bool) -> None:
        chain = self._chain
        if final:
            upto = len(chain.t)
        elif self.lag is None or not chain.t or chain.t[-1] - chain.t[0] <= 2.0 * self.lag:
            return
        else:
            cut = chain.t[-1] - self.lag
            upto = bisect.bisect_left(chain.t, cut)
        for k in chain.decide(upto):
            entry = self._undecided.popleft()
            entry.choice = k
            if self._last_decided is not None:
                self._last_decided.nxt = entry.cands[k]
            self._last_decided = entry
        if final:
            self._chain_done = True

    def _attribute(self, rec: Record, cands: list[int], ordered: bool, k: int,
                   nxt: int | None) -> None:
        """``audit_messages``'s rules for one answer (its docstring)."""
        t_state = self._t
        j = cands[k]
        age = rec.t_bus - t_state[j]
        if age > self.max_age:
            if k:  # the newest state of its sequence is an alias: too late to tell
                rec.ambiguous = True
                self._prev = max(self._prev, j) if ordered else self._prev
            return  # k == 0: no state of its sequence within max_age: unmatched
        # the order bounds the states it may answer: after the previous answer's (a copy or
        # a replay outside the order chain: not before it), not after the next answer's
        hi = nxt if (ordered and nxt is not None) else math.inf
        lo = self._prev if ordered else self._prev - 1
        fits = [c for c in cands if rec.t_bus - t_state[c] <= self.max_age and lo < c <= hi]
        if len(fits) > 1:
            rec.ambiguous = True  # a burst: two states of this sequence fit
            if ordered:
                self._prev = max(self._prev, min(fits))  # it answers one of them
            return
        if ordered and j < self._prev:
            rec.out_of_order = True
            return
        if ordered:
            self._prev = j
        rec.state_n, rec.latency = j, age
        v = self._v[j]
        if np.isfinite(v).all():  # (a sensor cycle carries no velocity: not judged here)
            rec.v_state = v
            rec.margin = float(np.min(self.region.margin(v, forces_of(rec))))
        if j in self._answered:
            rec.duplicate = True
        else:
            self._answered.add(j)

    def _count_states(self, upto: int) -> None:
        """States ``_final`` .. ``upto`` - 1 can get no more answers: count them."""
        t = self._t
        for i in range(self._final, upto):
            if i in self._answered:
                self._answered.discard(i)
                if self._run:
                    self._close_run(i)
                continue
            self.unanswered += 1
            if not self._run:  # a run starts: its time and the state gaps before it
                self._run_t0 = t[i]
                self._run_gap = self._state_gap(max(i - 40, self._lo + 1), i)
            else:
                self._run_gap = max(self._run_gap, self._state_gap(i, i))
            self._run_t1 = t[i]
            self._run += 1
        self._final = max(self._final, upto)

    def _state_gap(self, lo: int, hi: int) -> float:
        """The longest interval between consecutive states lo-1 .. hi (those still held), s."""
        t = self._t
        return max((t[k] - t[k - 1] for k in range(lo, hi + 1) if k - 1 in t and k in t),
                   default=0.0)

    def _close_run(self, end: int) -> None:
        """A run of unanswered states ends before state ``end``: count it, and describe the
        UNANSWERED_LISTED longest runs (in time order): when (``t_s``, bus s from the first
        state), how many states, and the longest silence around it of the plant's state
        stream (40 states before to 5 after) and of the commands (within STALL_CONTEXT_S, the
        commands bracketing that window included): ``max_state_gap_ms``,
        ``max_command_gap_ms``. A command silence much longer than the state gap: the
        controller stalled while the plant ran; both long: the whole machine (e.g. a virtual
        machine or UML guest) stopped."""
        r = self._runs
        r["n"] += 1
        r["max"] = max(r["max"], self._run)
        r["ge_15"] += self._run >= SEQ_MODULUS
        at = self.unanswered_at
        if len(at) < UNANSWERED_LISTED or self._run > min(u["states"] for u in at):
            state_gap = max(self._run_gap, self._state_gap(end, min(end + 5, self._n - 1)))
            c, t0, t1 = self._cmd_t, self._run_t0, self._run_t1
            a = max(bisect.bisect_left(c, t0 - STALL_CONTEXT_S) - 1, 0)
            b = min(bisect.bisect_right(c, t1 + STALL_CONTEXT_S) + 1, len(c))
            cmd = [c[k] for k in range(a, b)]
            cmd_gap = max((y - x for x, y in zip(cmd, cmd[1:], strict=False)), default=0.0)
            at.append({
                "t_s": round(t0 - (self.first_state_t or t0), 3), "states": self._run,
                "max_state_gap_ms": round(1e3 * state_gap, 2),
                "max_command_gap_ms": round(1e3 * cmd_gap, 2)})
            if len(at) > UNANSWERED_LISTED:  # the longest runs stay (of a tie, the earlier)
                at.remove(min(reversed(at), key=lambda u: u["states"]))
        self._run = 0

    def _prune(self, upto: int) -> None:
        """Forget the states below ``upto`` (counted, and older than any candidate left)."""
        low = min((a.cands[-1] for a in self._answers), default=upto)
        low = min(low, upto)
        for i in range(self._lo, low):
            self._t.pop(i, None)
            self._v.pop(i, None)
        self._lo = max(self._lo, low)
        keep_from = self._t[self._lo] - 5.0 if self._lo in self._t else -math.inf
        while self._cmd_t and self._cmd_t[0] < keep_from:
            self._cmd_t.popleft()
        for idx, times in self._by_seq.values():
            cut = bisect.bisect_left(idx, low)
            if cut:
                del idx[:cut]
                del times[:cut]


def audit_messages(messages: Iterable[can.Message], region: PassivityRegion | None = None,
                   codec: Codec | None = None, max_age: float = ALIAS_CYCLES * dbm.CYCLE,
                   tolerance: float | None = None, max_lag: float = 0.5,
                   max_spread: float | None = None) -> AuditResult:
    """Audit a sequence of frames (file order), every record kept, exact percentiles, the
    answer order resolved over the whole log. region: the truck's damper passivity region
    (default: the loaded truck's parameter file). ``StreamAudit`` is the same audit in
    bounded memory, for logs of hours.

    Attribution. The daemon answers states in order and never one older than 14 periods
    (``max_age``, its config's guarantee) - it *skips* states it picked up too late. So a
    command answers the newest state of its 4-bit sequence completed before it, not more
    than ``max_age`` before it, whatever the daemon skipped before (any number of states).
    What the log can still show is caught:

    - ``unmatched_commands``: no state of that sequence within ``max_age``;
    - ``ambiguous_commands``: two states of that sequence within ``max_age`` that the answer
      order cannot tell apart (states sent in a burst), or an answer the order of the
      following answers attributes to an *older* state than the newest of its sequence, more
      than ``max_age`` before the command (the daemon broke its guarantee: the 4-bit sequence
      aliases onto a newer state; ``resolve_answers``, up to ``max_lag`` back). Neither kind
      is checked against a state;
    - ``out_of_order_commands``: an answer to an older state than the previous answer's;
    - ``duplicates``: a second answer to a state.

    Only commands with an in-sequence E2E counter (OK, OK_SOME_LOST) take part in the order
    argument: a repeated or out-of-sequence frame (a copy, a replay) is matched to the newest
    state of its sequence and checked, but does not move the others. ``max_spread``: s, the
    widest spread of one state's frames (LogFrames; None: the receivers' default)."""
    audit = StreamAudit(region, codec, max_age=max_age, tolerance=tolerance, max_lag=max_lag,
                        lag=None, keep_records=True, exact=True, max_spread=max_spread)
    for msg in messages:
        audit.feed(msg)
    return audit.finish()


def audit_log(path: str | Path, region: PassivityRegion | None = None,
              codec: Codec | None = None) -> AuditResult:
    """Audit a bus log file (any python-can format, chosen by its suffix), every record
    kept (``audit_messages``); ``stream_log`` for logs of hours."""
    from dbc.logs import read_messages

    return audit_messages(read_messages(path), region, codec)


def stream_log(path: str | Path, audit: StreamAudit) -> AuditResult:
    """Feed a bus log file through ``audit`` (a StreamAudit) frame by frame: the file is
    read as it goes, nothing of it is held."""
    from dbc.logs import read_messages

    for msg in read_messages(path):
        audit.feed(msg)
    return audit.finish()

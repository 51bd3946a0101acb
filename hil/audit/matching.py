"""Attributing commands to the states they answer: the candidates of a command's 4-bit
sequence and the answer order that resolves what the sequence cannot (a Viterbi pass,
``AnswerChain``; ``resolve_answers`` over a whole chain). The rules: ``audit_messages``."""

from __future__ import annotations

import bisect
from collections import deque
from collections.abc import Mapping, Sequence
from typing import NamedTuple

from controller.daemon.loop_base import LOCKSTEP_MAX_SPREAD
from dbc import database as dbm

# The matching window (periods; dbc/sequence.py): the daemon never answers an older state.
from dbc.sequence import ALIAS_CYCLES as ALIAS_CYCLES
from hil.plant_config import CLOCKS, NodeConfig

CANDIDATES = 4  # states of one 4-bit sequence considered per command (newest and 3 older)
_ORDER_COST = 10 ** 6  # an answer before an older one: the daemon answers in order, never
_LATE_COST = 10  # an answer older than the alias window (the daemon promises never)


class AuditWindow(NamedTuple):
    """How far the log audit looks for a command's state (``audit_messages`` keywords)."""

    max_age: float  # s, the oldest state a command may answer
    max_spread: float | None  # s, the widest spread of one state's frames (None: default)


def clock_window(clock: str, period: float = dbm.CYCLE,
                 lockstep_wait: float = NodeConfig.lockstep_wait) -> AuditWindow:
    """The audit window of a run on the plant's ``clock`` ('realtime' or 'lockstep').

    Real time: the daemon's age guarantee, ALIAS_CYCLES periods (s), and the receivers'
    default spread. Lockstep: the plant sends no new state before the answer (or
    ``lockstep_wait`` wall s), so the newest state of a sequence is the one answered however
    long the answer took (2 x lockstep_wait); and the machine may hold the plant between two
    frames of one state, which the daemon's receiver allows for up to LOCKSTEP_MAX_SPREAD s.

    Args:
        clock: 'realtime' or 'lockstep'.
        period: s, the state period (real time).
        lockstep_wait: s, the plant's wall-clock wait for an answer (lockstep).

    Returns:
        AuditWindow(max_age s, max_spread s or None).
    """
    if clock == "realtime":
        return AuditWindow(ALIAS_CYCLES * float(period), None)
    if clock == "lockstep":
        return AuditWindow(2.0 * float(lockstep_wait), LOCKSTEP_MAX_SPREAD)
    raise ValueError(f"clock must be one of {CLOCKS}, got {clock!r}")


def newest_candidates(by_seq: dict[int, tuple[list[int], list[float]]], seq: int,
                      t: float, horizon: float, k: int = CANDIDATES) -> list[int]:
    """Indices of the (up to k) newest states with sequence ``seq`` completed by ``t`` and not
    more than ``horizon`` s before it, newest first. ``by_seq``: seq -> (state indices, their
    completion times), both in completion order."""
    entry = by_seq.get(seq)
    if entry is None:
        return []
    idx, times = entry
    pos = bisect.bisect_right(times, t)
    out: list[int] = []
    while pos > 0 and len(out) < k:
        pos -= 1
        if t - times[pos] > horizon:
            break
        out.append(idx[pos])
    return out


class AnswerChain:
    """The Viterbi pass of ``resolve_answers``, one command at a time, with the traceback
    done on demand: ``decide(upto)`` fixes the choices of the first ``upto`` pending
    commands from the best path so far (fixed-lag decoding). Fixing them only at the end
    (``upto`` = all) is exactly ``resolve_answers``."""

    def __init__(self, window: float) -> None:
        self.window = window
        self.t: deque[float] = deque()  # pending commands' bus times
        self.cands: deque[list[int]] = deque()
        self.back: deque[list[int]] = deque()  # per pending command: best predecessor per cand
        self.cost: list[int] = []
        self._prev_cands: list[int] | None = None

    def add(self, t_cmd: float, cands: list[int],
            t_state: Mapping[int, float] | Sequence[float]) -> None:
        node = [(_LATE_COST if t_cmd - t_state[c] > self.window else 0) + k
                for k, c in enumerate(cands)]
        pc = self._prev_cands
        bp: list[int] = []
        if pc is None:
            self.cost = node
        else:
            cost: list[int] = []
            for k, c in enumerate(cands):
                best, arg = None, 0
                for kp, p in enumerate(pc):
                    v = self.cost[kp] + (_ORDER_COST if c < p else 0)
                    if best is None or v < best:
                        best, arg = v, kp
                cost.append(node[k] + (best or 0))
                bp.append(arg)
            self.cost = cost
        self.t.append(t_cmd)
        self.cands.append(cands)
        self.back.append(bp)
        self._prev_cands = cands

    def decide(self, upto: int) -> list[int]:
        """Choices (index into each command's candidates) of the first ``upto`` pending
        commands, which leave the chain."""
        n = len(self.t)
        if not n or upto <= 0:
            return []
        k = min(range(len(self.cost)), key=self.cost.__getitem__)
        picks = [0] * n
        for m in range(n - 1, -1, -1):
            picks[m] = k
            if m:
                k = self.back[m][k]
        for _ in range(min(upto, n)):
            self.t.popleft()
            self.cands.popleft()
            self.back.popleft()
        return picks[:upto]


def resolve_answers(t_cmd: Sequence[float], cands: Sequence[Sequence[int]],
                    t_state: Sequence[float], window: float) -> list[int]:
    """Which candidate each command of one in-order chain answers (index into its list).

    The daemon answers states in order (a later command never answers an older state) and
    never a state older than ``window`` (its age guarantee). Within that guarantee the newest
    candidate is always right; when a command breaks it (a stall between pick-up and send),
    the newest state with its 4-bit sequence is a *newer* state (the alias) and the order of
    the following answers shows it. Chosen: the assignment with (lexicographically) the fewest
    order inversions, then the fewest answers older than ``window``, then the newest states -
    a Viterbi pass over the chain (``AnswerChain``), at most CANDIDATES^2 steps per command."""
    chain = AnswerChain(window)
    for t, c in zip(t_cmd, cands, strict=True):
        chain.add(float(t), list(c), t_state)
    return chain.decide(len(t_cmd))

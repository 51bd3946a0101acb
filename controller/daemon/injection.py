"""Test only: solver stalls at states the daemon picks at run time (testing.inject_after_active).

With ``testing.inject_after_active`` N > 0, ``testing.slow_seqs`` and ``testing.block_seqs`` are
not the states to stall but a plan (:class:`InjectionPlan`): their numbers in order, each run
of consecutive numbers one :class:`Burst` (back-to-back stalled states). The control loop makes
each burst at the first state that follows N consecutive ACTIVE commands and is no earlier than
the burst's due state: its listed number for the first burst; for each later one, its listed
distance after the state at which the previous burst began. On a daemon that keeps its timing
the stalled states are the listed ones; a burst that had to wait for N ACTIVE cycles moves the
later ones by as much. So every burst's first state follows an ACTIVE cycle, whatever the
machine did before: a stall at a fixed number could meet a daemon that a stopped machine had
already sent into a fallback, and then nothing was left to judge.

The loop asks :meth:`Injector.pick` for the stall of each solver request (carried to the solver
by the request, spec.STALL_SLOW / STALL_BLOCK) and tells :meth:`Injector.commanded` every
state-answering command: a counter compare each unless a burst is due or running. It logs each
pick (event ``injection``, with the state's ``seq64``). Pure: no clock, no I/O.
"""

from __future__ import annotations

import sys
from dataclasses import dataclass
from typing import TYPE_CHECKING

from controller.daemon.worker.spec import NO_STALL, STALL_BLOCK, STALL_SLOW

if TYPE_CHECKING:
    from controller.daemon.config import TestingSection

_NEVER = sys.maxsize  # the due state once the plan is done


@dataclass(frozen=True)
class Burst:
    """One injection: the stalls of back-to-back states, from the first state due on."""

    offset: int  # states after the previous burst's first state (the first burst: after 0)
    stalls: tuple[int, ...]  # STALL_SLOW / STALL_BLOCK of each state, in order


@dataclass(frozen=True)
class InjectionPlan:
    """The bursts, each made after ``after_active`` consecutive ACTIVE commands."""

    after_active: int
    bursts: tuple[Burst, ...]

    @classmethod
    def from_seqs(cls, after_active: int, slow_seqs: tuple[int, ...],
                  block_seqs: tuple[int, ...]) -> InjectionPlan:
        """The plan that the listed slow and blocking state numbers describe (module docstring).

        Raises:
            ValueError: naming the testing key and value: ``after_active`` below 1, nothing
                listed, or a number listed as both slow and blocking.
        """
        if after_active < 1:
            raise ValueError(f"testing.inject_after_active must be >= 1 for a plan, got "
                             f"{after_active}")
        both = sorted(set(slow_seqs) & set(block_seqs))
        if both:
            raise ValueError(f"testing.slow_seqs and testing.block_seqs both list {both}: with "
                             f"testing.inject_after_active each plan state is slow or blocking")
        kinds = {**{n: STALL_SLOW for n in slow_seqs}, **{n: STALL_BLOCK for n in block_seqs}}
        if not kinds:
            raise ValueError(f"testing.inject_after_active = {after_active} but testing."
                             f"slow_seqs and testing.block_seqs are empty: nothing to inject")
        runs: list[list[int]] = []
        for n in sorted(kinds):
            if runs and n == runs[-1][-1] + 1:
                runs[-1].append(n)
            else:
                runs.append([n])
        prev_firsts = [0] + [r[0] for r in runs[:-1]]  # each burst's offset is from these
        bursts = tuple(Burst(r[0] - prev, tuple(kinds[n] for n in r))
                       for prev, r in zip(prev_firsts, runs, strict=True))
        return cls(after_active, bursts)

    @classmethod
    def from_testing(cls, t: TestingSection) -> InjectionPlan | None:
        """The plan of the config's testing section; None when inject_after_active is 0 (the
        listed numbers are then the stalled states themselves, in the solver).

        Raises:
            ValueError: as :meth:`from_seqs`.
        """
        if not t.inject_after_active:
            return None
        return cls.from_seqs(t.inject_after_active, t.slow_seqs, t.block_seqs)


class Injector:
    """Which stall each solver request gets as the run goes: the control loop's, one a daemon.

    ``burst`` is the index of the burst last begun (-1: none yet), ``burst_start`` its first
    state, ``done`` whether every burst has begun and ended.
    """

    def __init__(self, plan: InjectionPlan) -> None:
        self.plan = plan
        self._after = plan.after_active
        self._run = 0  # consecutive ACTIVE commands; the last one answered state _last
        self._last = -2
        self._next = 0  # index of the burst due next
        self._due = plan.bursts[0].offset  # the earliest state it may begin at
        self._stalls: tuple[int, ...] = ()  # the running burst's stalls; (): none running
        self.burst = -1
        self.burst_start = -1

    @property
    def done(self) -> bool:
        """Every burst has begun, and the last one has ended."""
        return self._next >= len(self.plan.bursts) and not self._stalls

    def commanded(self, seq64: int, active: bool) -> None:
        """Note the command of state ``seq64`` (``active``: its mode is ACTIVE); a state
        answered out of order or after a gap starts the count again."""
        if not active:
            self._run = 0
        elif seq64 == self._last + 1:
            self._run += 1
        else:
            self._run = 1
        self._last = seq64

    def pick(self, seq64: int) -> int:
        """The stall of state ``seq64``'s solver request: its place in the running burst, else
        the next burst's first if this state is due and follows ``after_active`` consecutive
        ACTIVE commands, else NO_STALL. Call once per request, states in increasing order."""
        if self._stalls:
            j = seq64 - self.burst_start
            if j < len(self._stalls):
                return self._stalls[j]
            self._stalls = ()  # the burst is over (a state of it not asked: not stalled)
        if self._run < self._after or seq64 < self._due or seq64 != self._last + 1:
            return NO_STALL
        bursts = self.plan.bursts
        self.burst, self.burst_start = self._next, seq64
        self._stalls = bursts[self._next].stalls
        self._next += 1
        self._due = seq64 + bursts[self._next].offset if self._next < len(bursts) else _NEVER
        self._run = 0  # the next burst waits for after_active new ACTIVE commands
        return self._stalls[0]

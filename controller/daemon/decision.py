"""Which command a state gets: the control loop's decision as one pure function.

:func:`decide` maps plain values, gathered by the loop (controller/daemon/loop.py) for one
state, to the command it sends: the mode on the wire (``CommandMode``), which force vector goes
with it, the fallback reason counted in the statistics, and whether anything is sent at all.
It reads no clock, no bus and no solver; all I/O, timing and logging stay in the loop (after
panda's safety hooks: the rule alone, tested from a table in
tests/controller/test_daemon_decision.py).

The rule, in order:

1. A state the loop skipped unsolved (``skipped``: stale at pick-up or superseded in its read
   batch) is answered only with ``timing.answer_skipped`` and fewer than ANSWER_CYCLES newer
   states read (dbc/sequence.py: its 4-bit state_seq could otherwise name a newer state): the
   passive law, FALLBACK_DEADLINE_MISS (FAULT_LATCHED while latched), reason ``superseded`` or
   ``late_pickup``.
2. Outside ACTIVE, or without a solver, the passive law in the mode of the watchdog's verdict
   (:func:`degraded_mode`), reason the mode's name.
3. ACTIVE: by the outcome of asking the solver (:class:`Outcome`). No solver process:
   FALLBACK_SOLVER_FAILURE; too many requests outstanding, no answer by the send time or one
   received after the deadline: FALLBACK_DEADLINE_MISS; a solver error:
   FALLBACK_SOLVER_FAILURE -- each with the passive law. Forces: the safety layer's verdict
   decides and its forces are sent (the checked forces, or its passive replacement): accepted,
   ACTIVE (PASSIVE for the passive controller); rejected as non-finite or misshapen,
   FALLBACK_SOLVER_FAILURE; else FALLBACK_SAFETY_REJECT, reason the verdict's first one.
4. Any command is sent only while the state is younger than the alias window (``age`` <
   ``alias_age``, :func:`in_alias_window`); older, nothing goes out. ``age`` is the state's
   age at the decision; the loop applies the same rule once more right before the send (a
   stall between the two can age the state past the window).
5. The solver's forces (an ACTIVE command) go out only by the cycle's deadline, checked right
   before the send (:func:`solver_forces_late`): a loop preempted between the answer and the
   send sends the deadline fallback instead (:data:`LATE_SEND`: FALLBACK_DEADLINE_MISS, the
   passive law, reason ``deadline``), so that a command on the bus after its deadline always
   says so.

Between states the loop sends fail-safe frames (:func:`failsafe_mode`, zero forces), the
SHUTDOWN frame and the status frame (:func:`status_mode`).
"""

from __future__ import annotations

import math
from enum import Enum
from typing import NamedTuple

from controller.daemon import safety as S
from controller.daemon import watchdog as W
from controller.daemon.wire import CommandMode
from dbc.sequence import ANSWER_CYCLES

# Input faults that make a state "stale" (vs. "bad") in the command mode.
STALE_KINDS = frozenset({W.LATE, W.MISSING, W.REPEATED, W.TIMEOUT, W.STALE})
_WATCHDOG_MODE_TO_COMMAND = {W.Mode.FAULT: CommandMode.FAULT_LATCHED,
                             W.Mode.FAILSAFE: CommandMode.FAILSAFE_NO_INPUT}
# The fail-safe frame's mode by the watchdog's reason for FAILSAFE (failsafe_cause).
_FAILSAFE_MODE = {W.NO_INPUT: CommandMode.FAILSAFE_NO_INPUT,
                  W.INVALID_INPUT: CommandMode.FAILSAFE_INVALID_INPUT}
# safety rejections that say the solver's output itself is broken (not merely unsafe)
_SOLVER_BROKEN = (S.NON_FINITE, S.BAD_SHAPE)

SUPERSEDED = "superseded"  # skipped: a newer state was read in the same batch
LATE_PICKUP = "late_pickup"  # skipped: older than timing.max_state_age at pick-up


class Outcome(Enum):
    """What asking the solver gave for an ACTIVE state, as the loop found it by the send time
    (its value is the fallback reason, where the outcome is a fallback)."""

    NOT_ASKED = "not_asked"  # not ACTIVE, or no solver configured
    DOWN = "worker_down"  # no solver process (dead, restarting) or its pipe failed
    BUSY = "worker_busy"  # timing.max_outstanding requests already in flight
    NONE = "deadline"  # no answer by the send time
    LATE = "late"  # an answer, but received after the cycle's deadline (discarded)
    ERROR = "solver_error"  # the solver reported an error
    FORCES = "forces"  # forces, judged by the safety layer (``accepted``, ``reject_reason``)


class Forces(Enum):
    """Which force vector goes with the command."""

    CHECKED = "checked"  # the safety verdict's forces (the solver's, or the passive replacement)
    PASSIVE = "passive"  # the passive law for the state's damper velocity
    ZERO = "zero"  # 0 N on every damper (fail-safe frames: the damper's own law)
    NONE = "none"  # nothing is sent


class CycleInputs(NamedTuple):
    """One state's facts for :func:`decide` (times in s). Immutable; a NamedTuple rather than a
    frozen dataclass because the loop builds one every cycle (~0.5 us instead of ~3 us)."""

    mode: W.Mode  # the watchdog's mode for the state (after its verdict on it)
    kinds: tuple[str, ...] = ()  # the watchdog's faults on the state (InputWatchdog.last_kinds)
    solver: bool = True  # a solver executor is configured
    outcome: Outcome = Outcome.NOT_ASKED
    accepted: bool = False  # the safety verdict on the solver's forces (outcome FORCES)
    reject_reason: str = ""  # its first rejection reason (safety.REASONS) when not accepted
    passive_controller: bool = False  # the configured controller is the passive one
    skipped: str = ""  # "" (a cycle), SUPERSEDED or LATE_PICKUP
    answer_skipped: bool = True  # config timing.answer_skipped
    newer: int = 0  # sequence steps from a skipped state to the newest of its batch
    age: float = 0.0  # the state's age (since its arrival) at the decision
    alias_age: float = math.inf  # the alias window: no command for a state this old


class Decision(NamedTuple):
    """The command for one state: ``mode`` None and ``send`` False when nothing is sent."""

    mode: CommandMode | None
    forces: Forces
    reason: str = ""  # the fallback reason ("" for the controller's own command)
    send: bool = True


NOTHING = Decision(None, Forces.NONE, "", False)
# rule 5: an ACTIVE command found past its deadline at the send goes out as the deadline fallback
LATE_SEND = Decision(CommandMode.FALLBACK_DEADLINE_MISS, Forces.PASSIVE, "deadline", True)


def degraded_mode(mode: W.Mode, kinds: tuple[str, ...] | list[str]) -> CommandMode:
    """The passive command's mode outside ACTIVE (rule 2).

    Args:
        mode: the watchdog's mode.
        kinds: the watchdog's faults on the state (InputWatchdog.last_kinds).

    Returns:
        FAULT_LATCHED, FAILSAFE_NO_INPUT, FALLBACK_STALE_INPUT (only sequence/timing faults,
        STALE_KINDS), FALLBACK_BAD_INPUT (any content fault) or FALLBACK_RECOVERING (none).
    """
    if mode in _WATCHDOG_MODE_TO_COMMAND:
        return _WATCHDOG_MODE_TO_COMMAND[mode]
    if not kinds:
        return CommandMode.FALLBACK_RECOVERING
    if STALE_KINDS.issuperset(kinds):
        return CommandMode.FALLBACK_STALE_INPUT
    return CommandMode.FALLBACK_BAD_INPUT


# the fallback of each outcome that brings no forces to check (rule 3): mode, reason
_NO_FORCES = {Outcome.DOWN: (CommandMode.FALLBACK_SOLVER_FAILURE, Outcome.DOWN.value),
              Outcome.ERROR: (CommandMode.FALLBACK_SOLVER_FAILURE, Outcome.ERROR.value),
              Outcome.BUSY: (CommandMode.FALLBACK_DEADLINE_MISS, Outcome.BUSY.value),
              Outcome.NONE: (CommandMode.FALLBACK_DEADLINE_MISS, Outcome.NONE.value),
              Outcome.LATE: (CommandMode.FALLBACK_DEADLINE_MISS, Outcome.NONE.value)}
_REASON = {m: m.name.lower() for m in CommandMode}  # a degraded command's fallback reason
# (module names for the members the rule reads every cycle: one lookup, not three)
_ACTIVE, _FAULT = W.Mode.ACTIVE, W.Mode.FAULT
_CHECKED, _PASSIVE = Forces.CHECKED, Forces.PASSIVE


def in_alias_window(age: float, alias_age: float) -> bool:
    """Rule 4: True while a state of ``age`` s is younger than the alias window ``alias_age``
    s (dbc/sequence.py ANSWER_CYCLES periods; inf for lockstep): only then may a command go
    out for it."""
    return age < alias_age


def solver_forces_late(mode: CommandMode | None, t: float, deadline: float) -> bool:
    """Rule 5: True if a command of ``mode`` about to be sent at ``t`` carries the solver's
    forces (ACTIVE) past the cycle's ``deadline`` (monotonic s; inf in lockstep): it is then
    sent as :data:`LATE_SEND`."""
    return mode is CommandMode.ACTIVE and t > deadline


def _skipped(i: CycleInputs, send: bool) -> Decision:
    """Rule 1: a state skipped unsolved."""
    if i.skipped not in (SUPERSEDED, LATE_PICKUP):
        raise ValueError(f"skipped must be {SUPERSEDED!r} or {LATE_PICKUP!r}, got {i.skipped!r}")
    if not i.answer_skipped or i.newer >= ANSWER_CYCLES:
        return NOTHING
    mode = CommandMode.FAULT_LATCHED if i.mode == _FAULT else CommandMode.FALLBACK_DEADLINE_MISS
    return Decision(mode, _PASSIVE, i.skipped, send)


def decide(i: CycleInputs) -> Decision:
    """The command for one state by rules 1-4 of the module docstring (rule 5 is the send's:
    :func:`solver_forces_late`).

    Returns:
        The Decision: mode on the wire, force vector, fallback reason, whether it is sent.

    Raises:
        ValueError: ``i.skipped`` is not a skip reason, or an ACTIVE state with a solver has
            the outcome NOT_ASKED.
    """
    send = in_alias_window(i.age, i.alias_age)  # rule 4
    if i.skipped:
        return _skipped(i, send)
    if i.mode != _ACTIVE or not i.solver:  # rule 2
        mode = degraded_mode(i.mode, i.kinds)
        return Decision(mode, _PASSIVE, _REASON[mode], send)
    # rule 3
    if i.outcome is Outcome.FORCES:
        if i.accepted:
            return Decision(CommandMode.PASSIVE if i.passive_controller else CommandMode.ACTIVE,
                            _CHECKED, "", send)
        mode = (CommandMode.FALLBACK_SOLVER_FAILURE if i.reject_reason in _SOLVER_BROKEN
                else CommandMode.FALLBACK_SAFETY_REJECT)
        return Decision(mode, _CHECKED, i.reject_reason, send)
    fallback = _NO_FORCES.get(i.outcome)
    if fallback is None:
        raise ValueError("an ACTIVE state with a solver needs the outcome of asking it, got "
                         f"{i.outcome.name}")
    return Decision(fallback[0], _PASSIVE, fallback[1], send)


def failsafe_mode(cause: str) -> CommandMode:
    """A fail-safe frame's mode by the watchdog's failsafe_cause: FAILSAFE_INVALID_INPUT while
    state input arrives that is not valid, FAILSAFE_NO_INPUT when none arrives.

    Raises:
        ValueError: ``cause`` is neither watchdog.NO_INPUT nor watchdog.INVALID_INPUT.
    """
    try:
        return _FAILSAFE_MODE[cause]
    except KeyError:
        raise ValueError(f"failsafe cause must be one of {sorted(_FAILSAFE_MODE)}, "
                         f"got {cause!r}") from None


def status_mode(mode: W.Mode, passive_controller: bool, cause: str) -> CommandMode:
    """The status frame's mode for the watchdog's ``mode`` (``cause``: its failsafe_cause)."""
    if mode == W.Mode.ACTIVE:
        return CommandMode.PASSIVE if passive_controller else CommandMode.ACTIVE
    if mode in (W.Mode.DEGRADED, W.Mode.INIT):
        return CommandMode.FALLBACK_RECOVERING
    if mode == W.Mode.FAILSAFE:
        return failsafe_mode(cause)
    return CommandMode.FAULT_LATCHED

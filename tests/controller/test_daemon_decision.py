"""controller/daemon/decision.py: the control loop's decision from a table (after panda's tests
of its safety hooks): each row one state's facts and the command they must give -- the mode on
the wire, the force vector, the fallback reason and whether anything is sent. Then the whole
input space against the rules no row may break, and the frames sent between states."""

from __future__ import annotations

import itertools
import math

import pytest

from controller.daemon import safety as S
from controller.daemon import watchdog as W
from controller.daemon.decision import (
    LATE_PICKUP,
    NOTHING,
    SUPERSEDED,
    CycleInputs,
    Decision,
    Forces,
    Outcome,
    decide,
    degraded_mode,
    failsafe_mode,
    in_alias_window,
    status_mode,
)
from controller.daemon.wire import CommandMode as C
from dbc.sequence import ANSWER_CYCLES

M = W.Mode
ALIAS = ANSWER_CYCLES * 0.005  # s, the daemon's alias window at 200 Hz (realtime plant)
CHECKED, PASSIVE = Forces.CHECKED, Forces.PASSIVE


def _in(mode: M = M.ACTIVE, **kw) -> CycleInputs:
    kw.setdefault("alias_age", ALIAS)
    kw.setdefault("age", 0.002)
    return CycleInputs(mode, **kw)


def _forces(accepted: bool = True, why: str = "", **kw) -> CycleInputs:
    return _in(outcome=Outcome.FORCES, accepted=accepted, reject_reason=why, **kw)


# (row id, inputs, expected decision)
TABLE: list[tuple[str, CycleInputs, Decision]] = [
    # -- ACTIVE with a solver: by the outcome of asking it and the safety verdict ---------------
    ("accepted", _forces(), Decision(C.ACTIVE, CHECKED)),
    ("accepted, passive controller", _forces(passive_controller=True),
     Decision(C.PASSIVE, CHECKED)),
    ("rejected: region", _forces(False, S.REGION),
     Decision(C.FALLBACK_SAFETY_REJECT, CHECKED, S.REGION)),
    ("rejected: rate", _forces(False, S.RATE), Decision(C.FALLBACK_SAFETY_REJECT, CHECKED, S.RATE)),
    ("rejected: active sign", _forces(False, S.ACTIVE_SIGN),
     Decision(C.FALLBACK_SAFETY_REJECT, CHECKED, S.ACTIVE_SIGN)),
    ("rejected: force limit", _forces(False, S.FORCE_LIMIT),
     Decision(C.FALLBACK_SAFETY_REJECT, CHECKED, S.FORCE_LIMIT)),
    ("rejected: uncertain sign", _forces(False, S.UNCERTAIN_SIGN),
     Decision(C.FALLBACK_SAFETY_REJECT, CHECKED, S.UNCERTAIN_SIGN)),
    ("rejected: bad velocity (the state's, not the solver's)", _forces(False, S.BAD_VELOCITY),
     Decision(C.FALLBACK_SAFETY_REJECT, CHECKED, S.BAD_VELOCITY)),
    ("rejected: passive controller too", _forces(False, S.REGION, passive_controller=True),
     Decision(C.FALLBACK_SAFETY_REJECT, CHECKED, S.REGION)),
    ("rejected: non-finite forces = solver failure", _forces(False, S.NON_FINITE),
     Decision(C.FALLBACK_SOLVER_FAILURE, CHECKED, S.NON_FINITE)),
    ("rejected: misshapen forces = solver failure", _forces(False, S.BAD_SHAPE),
     Decision(C.FALLBACK_SOLVER_FAILURE, CHECKED, S.BAD_SHAPE)),
    ("solver error", _in(outcome=Outcome.ERROR),
     Decision(C.FALLBACK_SOLVER_FAILURE, PASSIVE, "solver_error")),
    ("no solver process", _in(outcome=Outcome.DOWN),
     Decision(C.FALLBACK_SOLVER_FAILURE, PASSIVE, "worker_down")),
    ("too many requests outstanding", _in(outcome=Outcome.BUSY),
     Decision(C.FALLBACK_DEADLINE_MISS, PASSIVE, "worker_busy")),
    ("no answer by the send time", _in(outcome=Outcome.NONE),
     Decision(C.FALLBACK_DEADLINE_MISS, PASSIVE, "deadline")),
    ("answer after the deadline: as if none", _in(outcome=Outcome.LATE),
     Decision(C.FALLBACK_DEADLINE_MISS, PASSIVE, "deadline")),
    ("accepted, but as old as the alias window", _forces(age=ALIAS),
     Decision(C.ACTIVE, CHECKED, "", send=False)),
    ("accepted, just inside the alias window", _forces(age=math.nextafter(ALIAS, 0.0)),
     Decision(C.ACTIVE, CHECKED)),
    ("fallback, older than the alias window", _in(outcome=Outcome.NONE, age=1.0),
     Decision(C.FALLBACK_DEADLINE_MISS, PASSIVE, "deadline", send=False)),
    ("lockstep: no alias window", _forces(age=10.0, alias_age=math.inf),
     Decision(C.ACTIVE, CHECKED)),
    # -- not ACTIVE, or no solver: the passive law in the watchdog's mode -----------------------
    ("recovering", _in(M.DEGRADED), Decision(C.FALLBACK_RECOVERING, PASSIVE,
                                              "fallback_recovering")),
    ("starting", _in(M.INIT), Decision(C.FALLBACK_RECOVERING, PASSIVE, "fallback_recovering")),
    ("late state", _in(M.DEGRADED, kinds=(W.LATE,)),
     Decision(C.FALLBACK_STALE_INPUT, PASSIVE, "fallback_stale_input")),
    ("sequence gap after a timeout", _in(M.DEGRADED, kinds=(W.MISSING, W.TIMEOUT)),
     Decision(C.FALLBACK_STALE_INPUT, PASSIVE, "fallback_stale_input")),
    ("stale", _in(M.DEGRADED, kinds=(W.STALE,)),
     Decision(C.FALLBACK_STALE_INPUT, PASSIVE, "fallback_stale_input")),
    ("implausible content", _in(M.DEGRADED, kinds=(W.OUT_OF_RANGE,)),
     Decision(C.FALLBACK_BAD_INPUT, PASSIVE, "fallback_bad_input")),
    ("late and inconsistent: bad wins", _in(M.DEGRADED, kinds=(W.LATE, W.INCONSISTENT)),
     Decision(C.FALLBACK_BAD_INPUT, PASSIVE, "fallback_bad_input")),
    ("a faulty sensor", _in(M.DEGRADED, kinds=(W.SENSOR_STUCK,)),
     Decision(C.FALLBACK_BAD_INPUT, PASSIVE, "fallback_bad_input")),
    ("latched fault", _in(M.FAULT, kinds=(W.CRC,)),
     Decision(C.FAULT_LATCHED, PASSIVE, "fault_latched")),
    ("fail-safe", _in(M.FAILSAFE), Decision(C.FAILSAFE_NO_INPUT, PASSIVE, "failsafe_no_input")),
    ("degraded: the solver's outcome is not looked at",
     _forces(mode=M.DEGRADED), Decision(C.FALLBACK_RECOVERING, PASSIVE, "fallback_recovering")),
    ("ACTIVE without a solver", _in(solver=False),
     Decision(C.FALLBACK_RECOVERING, PASSIVE, "fallback_recovering")),
    ("degraded, older than the alias window", _in(M.DEGRADED, age=ALIAS),
     Decision(C.FALLBACK_RECOVERING, PASSIVE, "fallback_recovering", send=False)),
    # -- a state skipped unsolved (stale at pick-up, superseded) --------------------------------
    ("superseded", _in(skipped=SUPERSEDED, newer=1),
     Decision(C.FALLBACK_DEADLINE_MISS, PASSIVE, SUPERSEDED)),
    ("late pick-up", _in(skipped=LATE_PICKUP),
     Decision(C.FALLBACK_DEADLINE_MISS, PASSIVE, LATE_PICKUP)),
    ("late pick-up while degraded", _in(M.DEGRADED, kinds=(W.CRC,), skipped=LATE_PICKUP),
     Decision(C.FALLBACK_DEADLINE_MISS, PASSIVE, LATE_PICKUP)),
    ("superseded while latched", _in(M.FAULT, skipped=SUPERSEDED),
     Decision(C.FAULT_LATCHED, PASSIVE, SUPERSEDED)),
    ("superseded, the last newer count answered", _in(skipped=SUPERSEDED,
                                                      newer=ANSWER_CYCLES - 1),
     Decision(C.FALLBACK_DEADLINE_MISS, PASSIVE, SUPERSEDED)),
    ("superseded behind too many newer states", _in(skipped=SUPERSEDED, newer=ANSWER_CYCLES),
     NOTHING),
    ("timing.answer_skipped off", _in(skipped=LATE_PICKUP, answer_skipped=False), NOTHING),
    ("skipped, as old as the alias window", _in(skipped=LATE_PICKUP, age=ALIAS),
     Decision(C.FALLBACK_DEADLINE_MISS, PASSIVE, LATE_PICKUP, send=False)),
    ("skipped: the solver's outcome is not looked at", _forces(skipped=SUPERSEDED),
     Decision(C.FALLBACK_DEADLINE_MISS, PASSIVE, SUPERSEDED)),
]


@pytest.mark.parametrize("inputs,expected", [r[1:] for r in TABLE], ids=[r[0] for r in TABLE])
def test_the_decision_table(inputs, expected):
    assert decide(inputs) == expected


def test_the_table_has_one_row_per_case():
    ids = [r[0] for r in TABLE]
    assert len(ids) == len(set(ids))
    assert len({r[1] for r in TABLE}) == len(TABLE)  # no two rows with the same facts


# -- the frames between states ----------------------------------------------------------------
FAILSAFE_TABLE = [(W.NO_INPUT, C.FAILSAFE_NO_INPUT), (W.INVALID_INPUT, C.FAILSAFE_INVALID_INPUT)]
STATUS_TABLE = [
    (M.ACTIVE, False, W.NO_INPUT, C.ACTIVE),
    (M.ACTIVE, True, W.NO_INPUT, C.PASSIVE),
    (M.DEGRADED, False, W.NO_INPUT, C.FALLBACK_RECOVERING),
    (M.INIT, True, W.INVALID_INPUT, C.FALLBACK_RECOVERING),
    (M.FAILSAFE, False, W.NO_INPUT, C.FAILSAFE_NO_INPUT),
    (M.FAILSAFE, False, W.INVALID_INPUT, C.FAILSAFE_INVALID_INPUT),
    (M.FAULT, False, W.INVALID_INPUT, C.FAULT_LATCHED),
    (M.FAULT, True, W.NO_INPUT, C.FAULT_LATCHED),
]


@pytest.mark.parametrize("cause,mode", FAILSAFE_TABLE)
def test_the_failsafe_frame_mode(cause, mode):
    assert failsafe_mode(cause) == mode


@pytest.mark.parametrize("wd_mode,passive,cause,mode", STATUS_TABLE)
def test_the_status_frame_mode(wd_mode, passive, cause, mode):
    assert status_mode(wd_mode, passive, cause) == mode


def test_every_command_mode_is_decided_somewhere():
    """Every CommandMode the loop sends comes from a row above; SHUTDOWN alone is the run
    loop's fixed last frame (runloop.RunMixin.shutdown)."""
    decided = {r[2].mode for r in TABLE} | {m for _, m in FAILSAFE_TABLE}
    decided |= {r[3] for r in STATUS_TABLE}
    assert decided | {C.SHUTDOWN} == set(C) | {None}


# -- the whole input space against the rules --------------------------------------------------
KINDS = [(), (W.LATE,), (W.STALE, W.MISSING), (W.CRC,), (W.LATE, W.OUT_OF_RANGE)]
REASONS = ["", *S.REASONS]


def _space():
    for mode, kinds, solver, outcome, skipped, passive, answer_skipped in itertools.product(
            M, KINDS, (True, False), Outcome, ("", SUPERSEDED, LATE_PICKUP), (False, True),
            (True, False)):
        for accepted, why in ([(True, "")] + [(False, r) for r in REASONS[1:]]
                              if outcome is Outcome.FORCES else [(False, "")]):
            for newer, age in ((0, 0.001), (ANSWER_CYCLES, 0.001), (0, ALIAS)):
                yield CycleInputs(mode, kinds, solver, outcome, accepted, why, passive,
                                  skipped, answer_skipped, newer, age, ALIAS)


def _cases():
    """(inputs, decision) over the space; an ACTIVE cycle with a solver must have asked it."""
    for i in _space():
        if (not i.skipped and i.mode == M.ACTIVE and i.solver
                and i.outcome is Outcome.NOT_ASKED):
            with pytest.raises(ValueError, match="outcome of asking"):
                decide(i)
            continue
        yield i, decide(i)


def test_the_rules_hold_over_the_whole_input_space():
    n = 0
    for i, d in _cases():
        n += 1
        # the controller's own command only for an ACTIVE state whose forces passed the check
        if d.mode in (C.ACTIVE, C.PASSIVE):
            assert (i.mode == M.ACTIVE and i.solver and not i.skipped
                    and i.outcome is Outcome.FORCES and i.accepted), i
            assert d.reason == "" and d.forces is CHECKED
            assert d.mode == (C.PASSIVE if i.passive_controller else C.ACTIVE)
        # every other command is a fallback with its reason, in the passive law or the
        # safety layer's replacement of a rejected demand
        elif d.mode is not None:
            assert d.reason and d.forces in (PASSIVE, CHECKED), (i, d)
            assert (d.forces is CHECKED) == (not i.skipped and i.mode == M.ACTIVE
                                             and i.solver and i.outcome is Outcome.FORCES)
        # nothing, exactly for a skipped state the daemon may not answer
        else:
            assert d == NOTHING
            assert i.skipped and (not i.answer_skipped or i.newer >= ANSWER_CYCLES), i
        # never a command for a state as old as the alias window
        assert d.send == (d.mode is not None and i.age < i.alias_age), (i, d)
        # a latched fault is never hidden by a cycle's command
        if i.mode == M.FAULT and d.mode is not None:
            assert d.mode == C.FAULT_LATCHED, (i, d)
        # fail-safe frames (zero forces) are the run loop's, never a cycle's
        assert d.forces is not Forces.ZERO
    assert n > 10_000


def test_the_alias_window_at_the_send():
    """Rule 4 as the loop applies it again right before a send: younger than the window only."""
    assert in_alias_window(0.0, ALIAS) and in_alias_window(math.nextafter(ALIAS, 0.0), ALIAS)
    assert not in_alias_window(ALIAS, ALIAS) and not in_alias_window(1.0, ALIAS)
    assert in_alias_window(1e9, math.inf)  # lockstep: no window


def test_degraded_mode_reads_only_the_kinds():
    assert degraded_mode(M.DEGRADED, []) == C.FALLBACK_RECOVERING
    assert degraded_mode(M.DEGRADED, [W.REPEATED]) == C.FALLBACK_STALE_INPUT
    assert degraded_mode(M.DEGRADED, [W.REPEATED, W.LENGTH]) == C.FALLBACK_BAD_INPUT
    assert degraded_mode(M.FAULT, []) == C.FAULT_LATCHED


def test_bad_inputs_are_refused_by_name():
    with pytest.raises(ValueError, match="skipped must be"):
        decide(_in(skipped="stale"))
    with pytest.raises(ValueError, match="failsafe cause must be one of"):
        failsafe_mode("tired")
    with pytest.raises(AttributeError):
        _in().age = 1.0  # type: ignore[misc]  # the facts are immutable

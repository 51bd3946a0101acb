"""tests/hil/vcan_judging.py on the host: how the slow/blocking vcan test reads the daemon's
stall picks and what it leaves to the machine (XFAIL) and what it fails, on made-up records
and canary reports (no rig, no timing)."""

from __future__ import annotations

from types import SimpleNamespace

import pytest

from controller.daemon.injection import InjectionPlan
from hil.audit.records import Record
from hil.stall_canary import CanaryReport
from tests.hil.test_hil_vcan import STALL_PLAN
from tests.hil.vcan_judging import (
    _asked_after_active,
    check_picks,
    judge_plan_made,
    judge_stalls,
    machine_judged,
    stall_testing,
    unanswered_events,
)

XFAIL, FAIL = pytest.xfail.Exception, pytest.fail.Exception
TS = 0.005


def states(modes: dict[int, str], n: int = 800) -> dict[int, Record]:
    """Answer records of states 0..n-1, state k completed at k * TS and answered 1 ms later:
    ACTIVE unless ``modes`` says otherwise."""
    return {k: Record(t_bus=k * TS + 0.001, mode=modes.get(k, "ACTIVE"), latency=0.001)
            for k in range(n)}


def canary(late: list[tuple[float, float]]) -> CanaryReport:
    """A stall canary report with these late wake-ups (wall s, ms)."""
    ms = [m for _, m in late]
    return CanaryReport(True, 0.0, 10.0, 10000, max(ms, default=0.0), sum(ms), late)


def pick(seq64: int, burst: int, position: int, stall: str) -> dict:
    return {"event": "injection", "seq64": seq64, "burst": burst, "position": position,
            "stall": stall}


QUIET = [[pick(250, 0, 0, "slow"), pick(251, 0, 1, "slow")], [pick(350, 1, 0, "slow")],
         [pick(450, 2, 0, "block")]]


def test_the_test_s_plan_is_the_daemon_s_plan():
    t = stall_testing(STALL_PLAN, 40, slow_s=0.008)
    assert t == {"slow_seqs": [250, 251, 350], "block_seqs": [450], "inject_after_active": 40,
                 "slow_s": 0.008}
    plan = InjectionPlan.from_seqs(40, tuple(t["slow_seqs"]), tuple(t["block_seqs"]))
    firsts = [b.offset for b in plan.bursts]
    assert firsts == [250, 100, 100] and len(plan.bursts) == len(STALL_PLAN)


def test_picks_are_checked_against_the_daemon_s_rule():
    assert check_picks(QUIET, STALL_PLAN) == [[250, 251], [350], [450]]
    moved = [[pick(270, 0, 0, "slow"), pick(271, 0, 1, "slow")], [pick(370, 1, 0, "slow")]]
    assert check_picks(moved, STALL_PLAN) == [[270, 271], [370]]
    with pytest.raises(AssertionError):  # the second burst before its distance after the first
        check_picks([moved[0], [pick(369, 1, 0, "slow")]], STALL_PLAN)
    with pytest.raises(AssertionError):  # the wrong stall
        check_picks([[pick(250, 0, 0, "block")]], STALL_PLAN)


def test_stalled_states_judged_by_the_rules():
    modes = {250: "FALLBACK_DEADLINE_MISS", 251: "FALLBACK_DEADLINE_MISS",
             252: "FALLBACK_DEADLINE_MISS", 350: "FALLBACK_DEADLINE_MISS",
             450: "FALLBACK_DEADLINE_MISS", **{k: "FALLBACK_RECOVERING" for k in range(451, 480)}}
    bursts = [[250, 251], [350], [450]]
    judge_stalls(states(modes), bursts, STALL_PLAN, set(), canary([]))
    with pytest.raises(AssertionError):  # a stalled state answered ACTIVE
        judge_stalls(states({**modes, 350: "ACTIVE"}), bursts, STALL_PLAN, set(), canary([]))
    # recovering after a slow burst without an input fault: only the machine's with a stop
    rec = {**modes, 351: "FALLBACK_RECOVERING"}
    with pytest.raises(AssertionError):
        judge_stalls(states(rec), bursts, STALL_PLAN, set(), canary([]))
    with pytest.raises(XFAIL):
        judge_stalls(states(rec), bursts, STALL_PLAN, set(), canary([(1.72, 40.0)]))
    judge_stalls(states(rec), bursts, STALL_PLAN, {351}, canary([]))  # its input fault logged


def test_a_burst_s_first_state_after_active_is_a_deadline_fallback_unless_it_came_late():
    by = states({300: "FALLBACK_DEADLINE_MISS", 400: "FALLBACK_RECOVERING",
                 499: "FALLBACK_DEADLINE_MISS", 500: "FALLBACK_DEADLINE_MISS"})
    _asked_after_active(by, 300, set(), None)
    with pytest.raises(AssertionError):  # the daemon began a burst after a fallback
        _asked_after_active(by, 500, set(), None)
    stop = canary([(399.5 * TS, 30.0)])
    with pytest.raises(XFAIL):  # late after a machine stop: the watchdog's input fault
        _asked_after_active(by, 400, {400}, stop)
    with pytest.raises(FAIL):  # no input fault logged for it
        _asked_after_active(by, 400, set(), stop)
    with pytest.raises(FAIL):  # no machine stop before it
        _asked_after_active(by, 400, {400}, canary([]))


def test_a_plan_not_made_is_the_machine_s_only_if_it_never_left_the_daemon_quiet():
    by = states({})
    made = [[250, 251]]  # the next burst due at state 350 (1.75 s)
    judge_plan_made([[250, 251], [350], [450]], STALL_PLAN, by, None, 4.0, 0.3)
    stops_every_200ms = canary([(1.8 + 0.2 * k, 5.0) for k in range(11)])
    with pytest.raises(XFAIL):
        judge_plan_made(made, STALL_PLAN, by, stops_every_200ms, 3.99, 0.3)
    with pytest.raises(FAIL):  # one quiet stretch long enough was left
        judge_plan_made(made, STALL_PLAN, by, canary([(1.8, 5.0), (2.0, 5.0)]), 3.99, 0.3)
    with pytest.raises(FAIL):  # stops too short to break an ACTIVE run
        judge_plan_made(made, STALL_PLAN, by, canary([(1.8 + 0.2 * k, 1.0) for k in range(11)]),
                        3.99, 0.3)
    with pytest.raises(AssertionError, match="ended before state 350"):
        judge_plan_made(made, STALL_PLAN, states({}, n=300), stops_every_200ms, 1.49, 0.3)


def test_a_run_of_unanswered_states_is_a_late_event_of_its_own_window():
    aud = SimpleNamespace(first_state_t=100.0, state_times=[100.0], summary={
        "unanswered_states": 3, "unanswered_at": [{"t_s": 4.7, "states": 1},
                                                  {"t_s": 6.0, "states": 2}]})
    ev = unanswered_events(aud, TS, 0.045, 0.0035)
    # each window opens a period before its first state (the state before it is taken first)
    assert [e for run in ev for e in run] == pytest.approx([104.695, 104.745, 0.0415,
                                                            105.995, 106.05, 0.0465])
    # the first explained by a 45 ms stop inside its window, a 30 ms one is not enough, nor
    # a 45 ms one that ended before the window
    assert canary([(104.746, 45.0)]).explains(*ev[0])
    assert not canary([(104.74, 30.0)]).explains(*ev[0])
    assert not canary([(104.69, 45.0)]).explains(*ev[0])
    aud.summary = {"unanswered_states": 0, "unanswered_at": []}
    assert unanswered_events(aud, TS, 0.045, 0.0035) == []


def test_a_timing_failure_is_the_machine_s_only_inside_a_stop_and_names_the_canary_else():
    def fail():
        raise AssertionError("slipped 3.04 s")

    # a 12 ms stop inside the window: XFAIL, with the canary's account
    with pytest.raises(XFAIL, match="machine stopped.*slipped 3.04 s"):
        with machine_judged(canary([(5.0, 12.0)]), 1.0, 9.0):
            fail()
    # the same stop outside the window, and wake-ups 0.8 ms late: the failure stands, and says
    # what the canary saw in the window (1.6 ms of 8 s lost, 0.8 ms its latest)
    with pytest.raises(AssertionError, match=r"slipped 3.04 s \(no machine stop in the window: "
                                             r"the canary lost 0.00 s of 8 s, its latest "
                                             r"wake-up 0.8 ms late\)"):
        with machine_judged(canary([(0.5, 12.0), (4.0, 0.8), (6.0, 0.8)]), 1.0, 9.0):
            fail()
    with pytest.raises(AssertionError, match=r"^slipped 3.04 s$"):  # no canary: as raised
        with machine_judged(None, 1.0, 9.0):
            fail()
    with machine_judged(canary([]), 1.0, 9.0):  # nothing raised: nothing to judge
        pass

"""controller/daemon/injection.py: the run-time picks of testing.inject_after_active (the plan
from the listed numbers, which state each burst begins at, the config's errors), and their way
through the loop to the solver request and the log. Deterministic: no clock but a simulated
one, no solver time."""

from __future__ import annotations

import io
import json

import pytest

from controller.daemon.config import ConfigError, config_from_dict
from controller.daemon.injection import Burst, InjectionPlan, Injector
from controller.daemon.main import worker_spec
from controller.daemon.wire import CommandMode
from controller.daemon.worker.spec import NO_STALL, STALL_BLOCK, STALL_SLOW, Injection

S, B = STALL_SLOW, STALL_BLOCK
# the vcan test's plan: a slow pair, a slow state, a blocking one
PLAN = InjectionPlan.from_seqs(40, (250, 251, 350), (450,))


def run(inj: Injector, n: int, faulty: frozenset[int] = frozenset(),
        gone: frozenset[int] = frozenset()) -> dict[int, int]:
    """States 0..n-1 through ``inj`` as the loop would: each state not in ``gone`` (skipped
    unsolved) is requested, then commanded; its command is ACTIVE unless the state is in
    ``faulty`` or was stalled (a stall always misses the deadline). Returns {state: stall}."""
    picks = {}
    for k in range(n):
        if k in gone:
            continue
        stall = inj.pick(k)
        if stall != NO_STALL:
            picks[k] = stall
        inj.commanded(k, stall == NO_STALL and k not in faulty)
    return picks


def test_the_listed_numbers_make_bursts_of_consecutive_states_with_relative_offsets():
    assert PLAN.after_active == 40
    assert PLAN.bursts == (Burst(250, (S, S)), Burst(100, (S,)), Burst(100, (B,)))
    mixed = InjectionPlan.from_seqs(3, (10, 12), (11, 30))
    assert mixed.bursts == (Burst(10, (S, B, S)), Burst(20, (B,)))


def test_a_daemon_that_keeps_its_timing_stalls_exactly_the_listed_states():
    assert run(Injector(PLAN), 700) == {250: S, 251: S, 350: S, 450: B}


def test_a_burst_waits_for_the_active_run_and_moves_the_later_ones_by_as_much():
    """Fallbacks over states 230-299: the first burst begins after 40 ACTIVE commands (300-339)
    at state 340, the second one no earlier than 100 after it; a fault in the wait for that
    one (state 420) restarts its count: 421-460 ACTIVE, it begins at 461, the third 100 on."""
    picks = run(Injector(PLAN), 800, faulty=frozenset(range(230, 300)) | {420})
    assert picks == {340: S, 341: S, 461: S, 561: B}


def test_each_burst_begins_after_its_own_active_run():
    """Offsets shorter than a burst plus the ACTIVE run: each burst still waits for 40 ACTIVE
    commands after the previous one's states (the state after a stall is ACTIVE here)."""
    plan = InjectionPlan.from_seqs(40, (100, 101, 103), (105,))
    assert run(Injector(plan), 400) == {100: S, 101: S, 142: S, 183: B}


def test_a_skipped_state_breaks_the_active_run_and_an_unasked_burst_state_is_not_stalled():
    # state 249 skipped unsolved: 250 does not follow an ACTIVE command; 40 more from 250 on
    assert run(Injector(PLAN), 700, gone=frozenset({249})) == {290: S, 291: S, 390: S, 490: B}
    # the pair's second state skipped: not stalled, and the burst ends with it
    inj = Injector(PLAN)
    assert run(inj, 700, gone=frozenset({251})) == {250: S, 350: S, 450: B}
    assert inj.done


def test_the_injector_reports_the_burst_it_is_in():
    inj = Injector(PLAN)
    run(inj, 251)
    assert (inj.burst, inj.burst_start, inj.done) == (0, 250, False)
    run_from(inj, 251, 700)
    assert (inj.burst, inj.burst_start, inj.done) == (2, 450, True)


def run_from(inj: Injector, k0: int, k1: int) -> None:
    """States k0..k1-1 as :func:`run` does, every command ACTIVE unless stalled."""
    for k in range(k0, k1):
        inj.commanded(k, inj.pick(k) == NO_STALL)


@pytest.mark.parametrize("after,slow,block,match", [
    (0, (1,), (), r"testing\.inject_after_active must be >= 1"),
    (5, (), (), r"testing\.inject_after_active = 5 but testing\.slow_seqs and "
                r"testing\.block_seqs are empty"),
    (5, (3, 4), (4,), r"testing\.slow_seqs and testing\.block_seqs both list \[4\]"),
])
def test_a_bad_plan_names_its_keys(after, slow, block, match):
    with pytest.raises(ValueError, match=match):
        InjectionPlan.from_seqs(after, slow, block)


@pytest.mark.parametrize("testing,match", [
    ({"inject_after_active": 40}, r"c\.yaml: testing\.inject_after_active = 40 but "
                                  r"testing\.slow_seqs and testing\.block_seqs are empty"),
    ({"inject_after_active": 40, "slow_seqs": [7], "block_seqs": [7]},
     r"c\.yaml: testing\.slow_seqs and testing\.block_seqs both list \[7\]"),
    ({"inject_after_active": -1, "slow_seqs": [7]},
     r"testing\.inject_after_active: -1 is below the minimum 0"),
    ({"inject_after_active": 2.5, "slow_seqs": [7]},
     r"testing\.inject_after_active: expected an integer, got 2\.5"),
    ({"inject_after_active": True, "slow_seqs": [7]},
     r"testing\.inject_after_active: expected an integer, got True"),
])
def test_a_bad_inject_after_active_config_names_the_key_and_value(testing, match):
    with pytest.raises(ConfigError, match=match):
        config_from_dict({"testing": testing}, "c.yaml")


def test_off_the_listed_numbers_are_the_solver_s_and_on_the_loop_s():
    """inject_after_active 0: no plan, the solver stalls the listed states (unchanged); on:
    the solver's lists are empty (the stalls come with the requests), other knobs stay."""
    t = {"slow_seqs": [300, 301], "block_seqs": [600], "slow_s": 0.008, "nan_seqs": [9]}
    off = config_from_dict({"testing": t})
    assert InjectionPlan.from_testing(off.testing) is None
    assert worker_spec(off).injection == Injection(slow_seqs=(300, 301), slow_s=0.008,
                                                   block_seqs=(600,), nan_seqs=(9,))
    on = config_from_dict({"testing": {**t, "inject_after_active": 20}})
    assert InjectionPlan.from_testing(on.testing) == InjectionPlan.from_seqs(20, (300, 301),
                                                                             (600,))
    assert worker_spec(on).injection == Injection(slow_s=0.008, nan_seqs=(9,))


@pytest.mark.parametrize("s64,stall,want", [
    (5, NO_STALL, 0.0), (5, STALL_SLOW, 0.008), (5, STALL_BLOCK, 0.05), (3, NO_STALL, 0.008),
    (4, NO_STALL, 0.05), (3, STALL_BLOCK, 0.05), (4, STALL_SLOW, 0.05)])
def test_the_solver_stalls_for_a_listed_state_or_the_request_s_stall(s64, stall, want):
    inj = Injection(slow_seqs=(3,), slow_s=0.008, block_seqs=(4,), block_s=0.05)
    assert inj.stall_s(s64, stall) == want


def _stepped_run(plan: InjectionPlan | None, n: int):
    """States 0..n-1 through a loop on a simulated clock (the inline constant-force law: ACTIVE
    commands) with ``plan``'s injector; a stall carried by a request moves the clock on by
    8 ms, as the solve would take. Returns (stall of each request by state, command mode by
    state, the loop's JSON log records)."""
    from controller.daemon.logs import JsonLog
    from tests.controller.daemon_bus import feed_stepped, stepped_loop

    r = stepped_loop(f"inject-{plan is None}", "constant",
                     extra={"safety": {"saturate_demand": True}})
    loop, clock = r.loop, r.clock
    stream = io.StringIO()
    loop.log.close()
    loop.log = JsonLog("warning", stream)
    loop._injector = Injector(plan) if plan is not None else None  # (inline refuses stalls)
    stalls: dict[int, int] = {}
    request = r.worker.request

    def timed_request(seq64, meas, budget, now, stall=NO_STALL):
        stalls[seq64] = stall
        clock[0] += 0.008 if stall else 0.0
        return request(seq64, meas, budget, now)

    r.worker.request = timed_request  # type: ignore[method-assign]
    modes: dict[int, CommandMode] = {}
    loop.on_command = lambda msg, rec: modes.__setitem__(rec["seq64"], rec["mode"])
    feed_stepped(loop, r.wire, r.listener, n, clock, r.cfg.timing.period)
    r.worker.stop()
    r.bus.shutdown()
    r.listener.shutdown()
    loop.log.close()
    return stalls, modes, [json.loads(line) for line in stream.getvalue().splitlines()]


def test_the_loop_sends_each_pick_with_its_request_logs_it_and_falls_back_there():
    plan = InjectionPlan.from_seqs(10, (30, 31, 60), (80,))
    stalls, modes, log = _stepped_run(plan, 100)
    picked = {k: v for k, v in stalls.items() if v != NO_STALL}
    assert picked == {30: S, 31: S, 60: S, 80: B}
    events = [e for e in log if e["event"] == "injection"]
    assert [(e["seq64"], e["stall"], e["burst"], e["position"]) for e in events] == [
        (30, "slow", 0, 0), (31, "slow", 0, 1), (60, "slow", 1, 0), (80, "block", 2, 0)]
    assert all(e["level"] == "warning" and e["after_active"] == 10 for e in events)
    for k in picked:
        assert modes[k] is CommandMode.FALLBACK_DEADLINE_MISS, (k, modes[k])
    # each burst follows an ACTIVE command, and the state after it is ACTIVE again
    assert all(modes[k - 1] is CommandMode.ACTIVE for k in (30, 60, 80))
    assert all(modes[k + 1] is CommandMode.ACTIVE for k in (31, 60, 80))


def test_without_a_plan_the_loop_asks_for_no_stall_and_logs_none():
    stalls, modes, log = _stepped_run(None, 40)
    assert set(stalls.values()) == {NO_STALL} and len(stalls) >= 30
    assert not [e for e in log if e["event"] == "injection"]

"""The daemon on python-can's virtual bus: commands passive and matched one-to-one, deadline
fallback with slow and blocking solvers, input faults. Each run is a few hundred 5 ms cycles.

Timing tolerance: the machine is a shared, non-RT 2-core VM (a plain 5 ms sleep loop measured
here showed p99 lateness of 80 ms while other jobs ran) and the test's state sender runs in the
daemon's process. Mode, matching and passivity assertions are exact. Latency assertions are on
the loop's own part of each cycle (command sent minus the later of arrival and the loop picking
the state up): its median must be within the deadline, for the cycles with an injected stall
within the deadline plus TOL_MS, far below the injected 50 ms stall, so a fallback that waited
for the solver fails them. Per-cycle guarantees need SCHED_FIFO on a quiet machine:
`truck-hil bench loop` measures them.
"""

from __future__ import annotations

import numpy as np

from controller.daemon.config import TimingConfig
from dbc.sequence import ANSWER_CYCLES
from plant.damper_region import PassivityRegion
from tests.controller.daemon_bus import (
    FAILSAFE_REQUESTS,
    LATE_REASONS,
    PARAMS,
    late_answered,
    match_commands,
    run_daemon,
    stale_skipped,
)

REGION = PassivityRegion.from_params(PARAMS.dampers)
F_TOL = 8.0 + 1e-6  # N, half the DBC force step
DEADLINE = TimingConfig().deadline  # s, the daemon's default (2 ms)
TOL_MS = 1.0  # median latency tolerance beyond the deadline
FALLBACKS = {"FALLBACK_DEADLINE_MISS", "FALLBACK_STALE_INPUT", "FALLBACK_BAD_INPUT",
             "FALLBACK_SOLVER_FAILURE", "FALLBACK_SAFETY_REJECT", "FALLBACK_RECOVERING"}


def assert_all_passive(seen):
    """Every state-answering command passive and in the region for the state it answers;
    fail-safe / shutdown frames carry zero force. Returns {state k: (t, command)}."""
    v_of = {k: v for k, _, v in seen.states}
    matched = match_commands(seen)
    for k, (_, cmd) in matched.items():
        v = v_of[k]
        assert np.all(cmd.forces * v <= 0), (k, cmd.forces, v)
        assert np.all(REGION.contains(v, cmd.forces, tol=F_TOL)), (k, cmd.forces, v)
    for _, cmd in seen.commands:
        if cmd.mode.name in FAILSAFE_REQUESTS:
            assert np.all(cmd.forces == 0)
    # no state solved that was older than timing.max_state_age when the loop picked it up;
    # every state the loop skipped as stale was that old or superseded; a skipped state is
    # answered only by the passive fallback, within the alias window (13 periods: an older
    # answer could alias onto a newer state via the 4-bit state_seq), or not at all
    # (match_commands: one or the other, as reported)
    for r in seen.records:
        if r["reason"] in LATE_REASONS:
            # the daemon's promise: the age checked right before the send is inside the
            # answer window (the send itself may be preempted after that check)
            assert r["age_at_send"] < ANSWER_CYCLES * 0.005, r
        else:
            assert r["t_start"] - r["t_arrival"] <= seen.max_state_age + 1e-9, r
    for r in seen.skipped:
        assert r["age"] > seen.max_state_age or r["superseded"], r
    # newest first: when the loop began a cycle for state k, no newer state had reached its
    # socket before it last read the queue (an answer to k could then alias onto a newer
    # state with the same 4-bit number once the sender is 15 states ahead, e.g. in a burst)
    # (a skipped state answered with the fallback: fewer than 13 newer states had arrived)
    late = late_answered(seen)
    for k, _ in matched.items():
        r = rec_by_seq(seen)[k]
        newer = [j for j, t in seen.sent_done.items()
                 if j > k and t + seen.delivery_margin < r["t_drained"]]
        if k in late:
            assert all(j - k < 13 for j in newer), (k, newer)
        else:
            assert not newer, f"state {k} answered although {newer[:3]} had already arrived"
    # E2E alive counter: +1 (mod 15) per transmitted command frame, whatever the path
    ctr = [cmd.counter for _, cmd in seen.commands]
    steps = {(b - a) % 15 for a, b in zip(ctr, ctr[1:], strict=False)}
    assert steps <= {1}, steps
    return matched


# Share of states a loaded machine may make the loop pick up too late (older than
# timing.max_state_age: skipped, counted, never answered); the test sender shares the process.
STALE_MAX = 0.25


def assert_answered_or_skipped_stale(seen, summary, matched, n) -> set[int]:
    """Every state 0..n-1 answered exactly once or skipped as stale unanswered (counted), never
    both; returns the unanswered ones."""
    stale = stale_skipped(seen)
    assert not stale & set(matched), sorted(stale & set(matched))
    assert set(matched) | stale == set(range(n)), sorted(set(range(n)) - set(matched) - stale)
    assert summary["stale_skipped"] == len(seen.skipped)
    assert summary["stale_answered"] == len(late_answered(seen))
    assert summary["unanswered_states"] >= len(stale)
    assert summary["input_faults"].get("stale", 0) == len(seen.skipped)
    assert len(stale) <= STALE_MAX * n, f"{len(stale)} stale states of {n}"
    return stale


DEGRADED_REASONS = ("fallback_recovering", "fallback_stale_input")
# Fraction of cycles a loaded shared machine may push past the deadline (measured up to ~50 %
# at load average 7-10 on 2 cores: a starved solver process makes cycles fall back until it
# catches up); the exact assertions are on the injected cycles.
LOAD_MAX = 0.6


def load_fallbacks(seen, exclude=()):
    """Cycles that fell back on timing without an injected stall (machine load)."""
    return {r["k"] for r in seen.records
            if r["reason"] in ("deadline", "worker_busy") + LATE_REASONS
            and r["k"] not in exclude}


def active_share(seen, ks) -> float:
    """Share of the cycles ks answered while the daemon was in ACTIVE mode: the controller's
    answer, or a per-cycle fallback that only ACTIVE mode makes (deadline, busy, rejected)."""
    recs = rec_by_seq(seen)
    n = sum(1 for k in ks if k in recs and (recs[k]["mode"].name in (
        "ACTIVE", "FALLBACK_DEADLINE_MISS", "FALLBACK_SAFETY_REJECT",
        "FALLBACK_SOLVER_FAILURE")))
    return n / len(ks)


def assert_only_load_effects(seen, summary, ks) -> None:
    """Cycles ks are ACTIVE except for what a loaded machine explains: deadline / busy
    fallbacks, or degraded modes when late states were the only input fault seen."""
    recs = rec_by_seq(seen)
    only_late = set(summary["watchdog_faults"]) <= {"late", "timeout", "stale"}
    for k in ks:
        if k not in recs and k in stale_skipped(seen):
            continue
        r = recs[k]
        ok = (r["mode"].name == "ACTIVE" or r["reason"] in ("deadline", "worker_busy")
              + LATE_REASONS or (only_late and r["reason"] in DEGRADED_REASONS))
        assert ok, (k, r["mode"].name, r["reason"], summary["watchdog_faults"])


def loop_latency(records) -> np.ndarray:
    """s from the later of state arrival and loop pick-up to the command on the bus."""
    return np.array([r["t_sent"] - max(r["t_arrival"], r["t_start"]) for r in records])


def rec_by_seq(seen):
    return {r["k"]: r for r in seen.records}  # "k": set by match_commands


def test_every_command_passive_matched_one_to_one_and_on_time():
    seen, summary, loop = run_daemon(300)
    matched = assert_all_passive(seen)
    stale = assert_answered_or_skipped_stale(seen, summary, matched, 300)
    modes = {k: matched[k][1].mode.name for k in matched}
    assert [modes[k] for k in range(9) if k in modes] == ["FALLBACK_RECOVERING"] * len(
        [k for k in range(9) if k in modes])
    late = load_fallbacks(seen)
    odd = {k: (modes[k], rec_by_seq(seen)[k]["reason"]) for k in range(9, 300)
           if k in modes and k not in late and modes[k] != "ACTIVE"}
    # A machine stall > watchdog.late_after (0.1 s here), or one that made the loop pick up a
    # state too late (stale, skipped), legitimately degrades the daemon; it must then be the
    # only fault seen, and the modes only stale-input / recovering.
    if odd:
        assert set(summary["watchdog_faults"]) <= {"late", "timeout", "stale"}, \
            summary["watchdog_faults"]
        assert {m for m, _ in odd.values()} <= {"FALLBACK_STALE_INPUT", "FALLBACK_RECOVERING"}
    assert len(late) + len(stale) < LOAD_MAX * 300, f"{len(late)} load-induced deadline " \
        f"fallbacks, {len(stale)} stale states"
    lat = loop_latency(seen.records)
    assert np.median(lat) < DEADLINE
    # command period as the bus sees it: the 5 ms of the states (median; jitter is the bench's)
    t_cmd = np.array([t for t, c in seen.commands if c.mode.name not in ("SHUTDOWN",
                                                                       "FAILSAFE_NO_INPUT")])
    assert abs(np.median(np.diff(t_cmd)) - 0.005) < 0.0005
    # status frames: 10 Hz heartbeat with the solve time and the running fallback count
    st = [s for _, s in seen.status]
    assert all(a.fallbacks <= b.fallbacks for a, b in zip(st, st[1:], strict=False))
    assert st[-1].fallbacks >= 9 and max(s.solve_time for s in st) > 0
    assert any(s.mode.name == "ACTIVE" for s in st) and not any(s.fault_latched for s in st)
    assert seen.commands[-1][1].mode.name == "SHUTDOWN"
    assert 5 <= len(seen.status) <= 25  # 10 Hz over ~1.6 s
    assert summary["commands"]["SHUTDOWN"] == 1


def test_slow_and_blocking_solves_fall_back_on_time_and_mpc_resumes():
    slow, blocks = (60, 61, 120), (180, 240)
    seen, summary, loop = run_daemon(300, slow_seqs=list(slow), slow_s=0.006,
                                     block_seqs=list(blocks), block_s=0.05, hold_gil=True)
    matched = assert_all_passive(seen)
    assert_answered_or_skipped_stale(seen, summary, matched, 300)
    recs = rec_by_seq(seen)
    # An injection is exercised when the daemon asked the solver for that state and waited
    # (reason "deadline"); on a loaded machine a state may already have been answered degraded
    # or "worker_busy" without asking, and then nothing stalls.
    exercised_slow = [k for k in slow if k in recs and recs[k]["reason"] == "deadline"]
    exercised_block = [b for b in blocks if b in recs and recs[b]["reason"] == "deadline"]
    assert exercised_slow and exercised_block, {k: recs.get(k, {}).get("reason")
                                                for k in slow + blocks}
    stalled = set(exercised_slow)
    for b in exercised_block:
        # the worker is held from the request for b for 50 ms: every cycle whose deadline
        # falls inside that window must fall back (a state the stalled test sender sent late,
        # in a catch-up burst, has a later deadline and may legitimately get an answer)
        block_end = recs[b]["t_start"] + 0.05
        window = {k for k in range(b, b + 12) if k in recs and recs[k]["deadline"] < block_end}
        # the stall spanned several cycles (states of the window that a loaded machine made the
        # loop skip as stale count: they got no command, which is the stale rule, not a miss)
        skipped_in = {r["seq64"] for r in seen.skipped if b <= r["seq64"] < b + 12
                      and r["t_arrival"] + DEADLINE < block_end}
        assert len(window | skipped_in) >= 8, (sorted(window), sorted(skipped_in))
        stalled |= window
    for k in stalled:
        assert matched[k][1].mode.name in FALLBACKS, k
        assert recs[k]["reason"] in ("deadline", "worker_busy") + DEGRADED_REASONS \
            + LATE_REASONS, recs[k]
    timed = [k for k in stalled if recs[k]["reason"] in ("deadline", "worker_busy")]
    assert all(matched[k][1].mode.name == "FALLBACK_DEADLINE_MISS" for k in timed)
    lat = loop_latency([recs[k] for k in sorted(timed)])
    assert np.median(lat) <= DEADLINE + TOL_MS / 1e3, lat
    # MPC resumes: after the stalls the controller's answers come back
    for k0 in exercised_slow + [b + 12 for b in exercised_block]:
        after = [k for k in range(k0 + 1, k0 + 9) if k not in stalled and k in matched]
        assert any(matched[k][1].mode.name == "ACTIVE" for k in after), (k0, [
            (k, recs[k]["reason"]) for k in after])
    assert summary["late_answers_discarded"] >= 1


def test_states_too_old_at_pick_up_are_skipped_counted_and_never_solved():
    """The loop thread itself stalls for 100 ms (20 periods, beyond the 15 of the 4-bit
    sequence number) after answering states 100 and 200: the states queued meanwhile are read
    in one go and all but the newest are superseded; that one is itself older than
    timing.max_state_age (= the 2 ms deadline) unless it arrived in the last 2 ms. After a
    100 ms stall at 250 with the sender silent for 120 ms from 252 on, state 251 is alone
    but 95 ms old.
    None of them is solved (input fault 'stale', counted). Those with fewer than 13 newer
    states read with them and younger than 13 periods are answered at once with the passive
    command, FALLBACK_DEADLINE_MISS (timing.answer_skipped); the older ones, which could alias
    onto a newer state, are never answered. The daemon then answers the next fresh state; a
    skip alone does not degrade the daemon, but a loop that resumes with nothing newer than
    watchdog.state_timeout goes FAILSAFE, then passive while it recovers."""
    seen, summary, loop = run_daemon(300, loop_stall_seqs=[100, 200, 250], loop_stall_s=0.1,
                                     skip=lambda k: 252 <= k <= 275, state_timeout=0.05,
                                     late_after=0.04)
    matched = assert_all_passive(seen)  # incl. pick-up age <= max_state_age, newest first
    ks = [k for k in range(300) if not 252 <= k <= 275]
    stale, late = stale_skipped(seen), late_answered(seen)
    recs = rec_by_seq(seen)
    # (the codec's P11 receiver drops the first cycle after a gap of > 3 counters: 276)
    assert not stale & set(matched) and set(ks) - set(matched) - stale <= {276}
    assert summary["stale_skipped"] == len(seen.skipped) == summary["input_faults"]["stale"]
    assert summary["stale_answered"] == len(late)
    assert seen.max_state_age == DEADLINE
    skip = {r["k"]: r for r in seen.skipped}
    for b in (100, 200):
        first = min(k for k in matched if k > b and k not in late)  # the first one solved
        during = set(range(b + 1, first))  # all skipped, none solved
        assert during <= set(skip) and len(during) >= 15, (b, first, sorted(during - set(skip)))
        for k in during:  # answered with the fallback exactly when it could not alias
            young = skip[k]["newer"] < 13 and skip[k]["age"] < 0.060
            old = skip[k]["newer"] >= 13 or skip[k]["age"] >= 0.065
            assert (k in late) == skip[k]["answered"]
            assert not (young and k not in late) and not (old and k in late), skip[k]
            if k in late:
                assert matched[k][1].mode.name == "FALLBACK_DEADLINE_MISS"
                assert recs[k]["reason"] == ("superseded" if skip[k]["superseded"]
                                             else "late_pickup"), (recs[k], skip[k])
        assert len(during & late) >= 5 and len(during & stale) >= 5, (sorted(during & late),
                                                                      sorted(during & stale))
        # the late answers went out oldest first, before the fresh state's command
        assert [t for k, (t, _) in sorted(matched.items()) if b < k <= first] == sorted(
            t for k, (t, _) in matched.items() if b < k <= first)
        # the loop resumed 100 ms after the last state it knew > watchdog.state_timeout (50 ms
        # here) -> FAILSAFE (zero-force frames at its own cadence), then passive recovery
        assert matched[first][1].mode.name in ("FALLBACK_RECOVERING", "FALLBACK_STALE_INPUT")
        t_b = next(ts for k, ts, _ in seen.states if k == b)
        assert [c for t, c in seen.commands if c.mode.name == "FAILSAFE_NO_INPUT"
                and t_b < t < matched[first][0]]
        assert all(m in FALLBACKS for m in _modes(seen, matched, range(first, first + 9)))
    (r251,) = [r for r in seen.skipped if r["k"] == 251]
    assert not r251["superseded"] and r251["age"] > 0.065, r251  # too old, nothing newer
    assert 251 in stale  # 19 periods old: never answered
    # the oldest answer at its last check before the send: inside the alias window, and at
    # least the pick-up age of every solved answer
    solved = [r["t_start"] - r["t_arrival"] for r in seen.records if r["reason"] not in
              LATE_REASONS]
    assert max(solved) * 1e3 - 1e-6 <= summary["answer_age_max_ms"] < 65.0
    assert summary["stale_superseded"] >= 30 and summary["stale_age_max_ms"] > 65
    assert summary["watchdog_faults"]["stale"] == summary["stale_skipped"]


def test_skipped_states_are_left_unanswered_with_answer_skipped_off():
    """Control for timing.answer_skipped (the test above can fail): switched off, the same
    stall leaves every skipped state without a command."""
    seen, summary, loop = run_daemon(160, loop_stall_seqs=[100], loop_stall_s=0.1,
                                     timing={"answer_skipped": False})
    matched = assert_all_passive(seen)
    assert not late_answered(seen) and summary["stale_answered"] == 0
    stale = stale_skipped(seen)
    assert len(stale & set(range(101, 115))) >= 14
    assert not stale & set(matched)
    assert summary["fallbacks"].get("superseded", 0) == 0


def test_the_worst_cycles_are_kept_per_episode_with_their_wall_time_and_state():
    """The loop stalls 100 ms after answering states 100 and 350 (1.25 s apart): the exit
    summary's ``worst`` names both as two episodes - the longest pick-up delays (a state
    queued during the stall, read ~100 ms after its arrival) and the longest gaps between
    commands (>= the stall), each with the wall time inside the run and the state number just
    after the stall - not ten states of one stall; the cycle times of a healthy passive loop
    stay far below."""
    import time

    t0 = time.time()
    seen, summary, loop = run_daemon(400, loop_stall_seqs=[100, 350], loop_stall_s=0.1)
    w = summary["worst"]
    assert set(w) == {"pickup", "cycle", "period"}
    for key in w:
        ms = [e["ms"] for e in w[key]]
        assert ms == sorted(ms, reverse=True) and len(ms) <= 10, key
        walls = sorted(e["wall"] for e in w[key])
        assert all(t0 <= x <= time.time() for x in walls), key
        assert all(b - a > 1.0 for a, b in zip(walls, walls[1:], strict=False)), key
    for key, lo in (("pickup", 90.0), ("period", 99.0)):
        top = sorted(w[key][:2], key=lambda e: e["seq64"])
        assert [e["ms"] >= lo for e in top] == [True, True], (key, w[key])
        assert 100 < top[0]["seq64"] <= 125 and 350 < top[1]["seq64"] <= 375, (key, top)
        assert all(e["ms"] < 60.0 for e in w[key][2:]), (key, w[key])  # nothing else stalled
    assert w["cycle"][0]["ms"] < 50.0


def test_without_the_age_limit_the_stalled_loop_answers_an_old_state():
    """Control for the age rule (it can fail): with timing.max_state_age at 65 ms the same
    kind of stall (50 ms) with a silent sender makes the loop answer state 251 about 45 ms
    after it arrived."""
    seen, summary, loop = run_daemon(270, loop_stall_seqs=[250], loop_stall_s=0.05,
                                     skip=lambda k: 252 <= k <= 275,
                                     timing={"max_state_age": 0.065})
    match_commands(seen)
    rec = {r["k"]: r for r in seen.records}
    if 251 in rec:
        assert rec[251]["t_start"] - rec[251]["t_arrival"] > 0.03
    else:  # picked up later than 65 ms: skipped even so
        assert [r for r in seen.skipped if r["k"] == 251 and r["age"] > 0.065]


def test_thread_executor_slow_and_blocking_solves_fall_back_on_time():
    """controller.executor thread: the solver runs in a thread of the daemon's process. Slow
    (6 ms) and 50 ms solves that release the GIL (like a ctypes call into the generated C
    solver) give deadline fallbacks for exactly the cycles they cover, on time; a hang is
    covered by the next test."""
    slow, block, hang = (60, 61), 120, 200
    seen, summary, loop = run_daemon(400, executor="thread", slow_seqs=list(slow),
                                     block_seqs=[block, hang], block_s=0.05,
                                     timing={"worker_restart_after": 0.3})
    assert summary["executor"] == "thread"
    matched = assert_all_passive(seen)
    assert_answered_or_skipped_stale(seen, summary, matched, 400)
    recs = rec_by_seq(seen)
    exercised = [k for k in slow + (block,) if k in recs and recs[k]["reason"] == "deadline"]
    assert exercised, {k: recs.get(k, {}).get("reason") for k in slow + (block,)}
    for k in exercised:
        assert matched[k][1].mode.name == "FALLBACK_DEADLINE_MISS"
    if block in exercised:
        end = recs[block]["t_start"] + 0.05
        window = [k for k in range(block, block + 12) if k in recs and recs[k]["deadline"] < end]
        assert len(window) >= 8 and all(matched[k][1].mode.name in FALLBACKS for k in window)
    lat = loop_latency([recs[k] for k in exercised])
    assert np.median(lat) <= DEADLINE + TOL_MS / 1e3, lat
    assert summary["late_answers_discarded"] >= 1
    assert any(matched[k][1].mode.name == "ACTIVE" for k in range(140, 200) if k in matched)


def test_thread_executor_abandons_a_hung_solve_and_starts_a_fresh_thread():
    # any of 50..69 hangs (on a loaded machine one of them may not have been asked about)
    seen, summary, loop = run_daemon(300, executor="thread", block_seqs=list(range(50, 70)),
                                     block_s=3.0, timing={"worker_restart_after": 0.3})
    matched = assert_all_passive(seen)
    assert_answered_or_skipped_stale(seen, summary, matched, 300)
    assert summary["worker_restarts"] >= 1
    assert sum(k in matched and matched[k][1].mode.name == "ACTIVE"
               for k in range(200, 300)) >= 20


def test_generated_c_mpc_in_a_solver_thread_through_the_daemon():
    """The registry's mpc-c (ctypes, releases the GIL) with controller.executor auto: thread."""
    seen, summary, loop = run_daemon(200, controller="mpc-c", factory=None, executor="auto")
    assert summary["executor"] == "thread"
    matched = assert_all_passive(seen)
    assert_answered_or_skipped_stale(seen, summary, matched, 200)
    assert sum(m == "ACTIVE" for m in _modes(seen, matched, range(30, 200))) >= 50
    assert summary["safety_rejections"] == {}


def test_nan_and_active_solver_output_never_reach_the_bus():
    nan, active = list(range(40, 48)), list(range(60, 68)) + list(range(80, 88))
    seen, summary, loop = run_daemon(120, nan_seqs=nan, active_seqs=active)
    matched = assert_all_passive(seen)
    recs = rec_by_seq(seen)
    timing = ("deadline", "worker_busy") + DEGRADED_REASONS + LATE_REASONS  # machine load
    for k in nan:
        if k in recs and recs[k]["reason"] not in timing:
            assert matched[k][1].mode.name == "FALLBACK_SOLVER_FAILURE", recs[k]
    for k in active:
        if k in recs and recs[k]["reason"] not in timing:
            assert matched[k][1].mode.name == "FALLBACK_SAFETY_REJECT", recs[k]
    for k in nan + active:
        assert k not in matched or matched[k][1].mode.name != "ACTIVE"
    assert summary["safety_rejections"].get("non_finite", 0) >= 1
    assert summary["safety_rejections"].get("active_sign", 0) >= 1


# -- input faults ------------------------------------------------------------------------------
def _modes(seen, matched, ks):
    """Modes of the commands answering ks (None: not answered); states skipped as stale are
    left out (they are never answered, by design)."""
    stale = stale_skipped(seen)
    return [matched[k][1].mode.name if k in matched else None for k in ks if k not in stale]


def test_stopped_state_stream_gives_failsafe_at_own_cadence_then_recovers():
    gap = range(100, 140)  # 200 ms without any state
    seen, summary, loop = run_daemon(260, skip=lambda k: k in gap, state_timeout=0.05,
                                     late_after=0.04)
    matched = assert_all_passive(seen)
    t_gap0 = next(ts for k, ts, _ in seen.states if k == gap.start - 1)
    t_gap1 = next(ts for k, ts, _ in seen.states if k == gap.stop)
    fs = [t for t, c in seen.commands if c.mode.name == "FAILSAFE_NO_INPUT" and
          t_gap0 < t < t_gap1]
    assert len(fs) >= 0.5 * (t_gap1 - t_gap0 - 0.05) / 0.005, len(fs)
    assert fs[0] - t_gap0 >= 0.05 - 0.002  # not before the state timeout
    assert abs(np.median(np.diff(fs)) - 0.005) < 0.001  # its own 5 ms cadence
    # the codec's P11 receiver resyncs on the first cycle after the gap (counter jump)
    first = min(k for k in matched if k >= gap.stop)
    assert first <= gap.stop + 1 and matched[first][1].mode.name == "FALLBACK_STALE_INPUT"
    assert all(m in FALLBACKS for m in _modes(seen, matched, range(first, first + 10)))
    assert summary["watchdog_faults"]["timeout"] >= 1
    assert active_share(seen, range(200, 260)) >= 0.5


def _flip_bit(msg, byte=4, bit=3):
    data = bytearray(msg.data)
    data[byte] ^= 1 << bit
    msg.data = data
    return msg


def test_corrupted_crc_is_never_answered_and_degrades():
    bad = (50, 51, 52)

    def mutate(k, msgs):
        if k in bad:
            msgs[2] = _flip_bit(msgs[2])  # TruckStateBody with a wrong CRC
        return msgs

    seen, summary, loop = run_daemon(160, mutate=mutate)
    matched = assert_all_passive(seen)
    assert not set(bad) & set(matched)
    assert summary["input_faults"]["crc"] == 3
    # the codec's P11 rule (MaxDeltaCounter 3) may also drop state 53 (counter jump of 4)
    first = min(k for k in matched if k > 52)
    assert first <= 54 and matched[first][1].mode.name == "FALLBACK_STALE_INPUT"
    assert all(m in FALLBACKS for m in _modes(seen, matched, range(first, first + 10)))
    assert active_share(seen, range(100, 160)) >= 0.5


def test_replayed_counters_are_never_answered():
    old: dict[int, list] = {}

    def mutate(k, msgs):
        old[k] = [m for m in msgs]
        if k in (80, 120):
            return msgs + [m for m in old[k - 1]]  # replay the previous cycle's frames
        if k == 100:
            return msgs + [m for m in msgs]  # duplicate this cycle (stale counter)
        return msgs

    seen, summary, loop = run_daemon(200, mutate=mutate)
    matched = assert_all_passive(seen)  # also asserts no state answered twice
    faults = summary["input_faults"]
    assert faults.get("repeated", 0) + faults.get("missing", 0) >= 3
    for k in (81, 101, 121):
        assert matched.get(k) is None or matched[k][1].mode.name in FALLBACKS, k


def test_out_of_range_and_implausible_states_are_not_answered():
    from dbc.codec import Codec, TruckStateFrame
    from dbc.e2e import p11_protect
    from tests.controller.daemon_bus import smooth_state

    codec = Codec()

    def mutate(k, msgs):
        if k == 60:  # raw defl_fl = +1023 -> 0.2046 m, outside the DBC range, valid CRC
            m = msgs[0]
            data = bytearray(m.data)
            word = int.from_bytes(data, "little") & ~(0x7FF << 12) | (1023 << 12)
            data = bytearray(word.to_bytes(8, "little"))
            did = codec.layouts["TruckStateDefl"].data_id
            m.data = p11_protect(did, data, k % 15)
        if k == 90:  # inside the DBC range, beyond rattle space + margin: implausible
            x = smooth_state(k)
            x[0] = 0.16
            return codec.encode_state(TruckStateFrame(seq=k, x=x, speed=20.0))
        return msgs

    seen, summary, loop = run_daemon(150, mutate=mutate)
    matched = assert_all_passive(seen)
    assert 60 not in matched and 90 not in matched
    faults = summary["input_faults"]
    assert faults["out_of_range"] >= 2
    assert all(m in FALLBACKS for m in _modes(seen, matched, range(91, 100)))
    # state 90 was sent to the solver speculatively if the daemon was ACTIVE (89 answered
    # ACTIVE); its answer must have been dropped, not used or counted late
    if matched[89][1].mode.name == "ACTIVE":
        assert summary["speculative_discarded"] >= 1


def test_unknown_id_spam_is_counted_and_ignored():
    import can

    from dbc import database as dbm

    rng = np.random.default_rng(1)
    spam = []
    dbc_pgns = {dbm.j1939_fields(m.frame_id)[1] for m in dbm.load_database().messages}

    def mutate(k, msgs):
        if 40 <= k < 140:
            for _ in range(20):
                ext = bool(rng.integers(2))
                ident = int(rng.integers(0x18FE0000, 0x18FEFFFF)) if ext else \
                    int(rng.integers(0, 0x7FF))
                if ext and (ident >> 8) & 0x3FFFF in dbc_pgns:  # e.g. CCVS1 0xFEF1: a
                    continue  # known message (not this wire's input), not an unknown id
                spam.append(ident)
                msgs = msgs + [can.Message(arbitration_id=ident, is_extended_id=ext,
                                           data=rng.integers(0, 256, 8).tolist())]
        return msgs

    seen, summary, loop = run_daemon(180, mutate=mutate)
    assert_all_passive(seen)
    assert summary["unknown_frames"] == len(spam) > 1900
    assert summary["watchdog_faults"].get("crc", 0) == 0
    assert_only_load_effects(seen, summary, range(40, 140))


def test_own_command_id_from_another_sender_latches_fault():
    import can

    from dbc.database import ID_COMMAND

    def mutate(k, msgs):
        if k == 70:
            return msgs + [can.Message(arbitration_id=ID_COMMAND, is_extended_id=True,
                                       data=[0] * 8)]
        return msgs

    seen, summary, loop = run_daemon(150, mutate=mutate)
    matched = assert_all_passive(seen)
    assert summary["mode"] == "FAULT" and summary["own_id_frames"] == 1
    after = _modes(seen, matched, range(71, 150))
    assert set(after) == {"FAULT_LATCHED"}
    st = [s for t, s in seen.status if t > seen.states[75][1]]
    assert st and all(s.fault_latched and s.foreign_sender for s in st)


def test_thesis_mpc_through_the_daemon_is_passive_and_active_when_on_time():
    """The registry's interior-point MPC in the solver process (time budget set per cycle)."""
    seen, summary, loop = run_daemon(200, controller="mpc", factory=None)
    matched = assert_all_passive(seen)
    assert_answered_or_skipped_stale(seen, summary, matched, 200)
    load = load_fallbacks(seen)
    # from the end of start-up recovery on (9 good states; a state skipped as stale on a loaded
    # machine does not count towards it, so it may end after state 10; nor does a cycle whose
    # answer missed the 2 ms deadline on a loaded machine: those are not counted here either)
    k0 = min(k for k in matched if matched[k][1].mode.name == "ACTIVE")
    machine = {k for k in load | stale_skipped(seen) if k < k0}
    assert k0 - len(machine) <= 40, (k0, sorted(machine))
    modes = _modes(seen, matched, range(k0, 200))
    ks = [k for k in range(k0, 200) if k not in stale_skipped(seen)]
    assert all(m == "ACTIVE" for k, m in zip(ks, modes, strict=True) if k not in load)
    assert modes.count("ACTIVE") >= 10  # how many meet the deadline is the benchmark's job
    assert summary["safety_rejections"] == {}


def test_hung_solver_process_is_killed_and_restarted():
    """A solve blocking 3 s inside C code (GIL held): every cycle still gets its fallback, the
    worker is SIGKILLed after timing.worker_restart_after and a fresh one takes over."""
    # three candidate states: on a loaded machine one may be skipped as stale (never asked);
    # the first one the solver gets blocks it, the others queue behind it and die with it
    blocks = [50, 51, 52]
    seen, summary, loop = run_daemon(500, block_seqs=blocks, block_s=3.0, hold_gil=True,
                                     timing={"worker_restart_after": 0.3})
    matched = assert_all_passive(seen)
    assert_answered_or_skipped_stale(seen, summary, matched, 500)
    assert summary["worker_restarts"] >= 1
    recs = rec_by_seq(seen)
    assert all(b not in recs or recs[b]["reason"] in (
        "deadline", "worker_busy", "fallback_recovering", "fallback_stale_input")
        + LATE_REASONS for b in blocks)
    assert sum(b in recs and recs[b]["reason"] == "deadline" for b in blocks) >= 1
    # the old worker would still block until cycle 650: ACTIVE answers come from the new one
    assert sum(k in matched and matched[k][1].mode.name == "ACTIVE"
               for k in range(400, 500)) >= 20


def test_late_answer_while_degraded_is_drained_not_taken_for_a_hang():
    """A late answer that arrives while the daemon is DEGRADED (no requests) must be read and
    discarded, not left pending until it looks like a hung worker (regression)."""
    def mutate(k, msgs):  # a CRC fault every 8 cycles keeps it DEGRADED for 0.5 s
        if 31 <= k <= 131 and (k - 31) % 8 == 0:
            msgs[2] = _flip_bit(msgs[2])
        return msgs

    seen, summary, loop = run_daemon(200, mutate=mutate, slow_seqs=[30], slow_s=0.006,
                                     timing={"worker_restart_after": 0.3})
    assert_all_passive(seen)
    assert summary["worker_restarts"] == 0
    assert summary["late_answers_discarded"] >= 1


def test_systemd_ready_and_watchdog_only_after_cycles_that_met_their_deadline(tmp_path,
                                                                            monkeypatch):
    """READY=1 at start, WATCHDOG=1 only from cycles that met their deadline (none while the
    state stream is stopped and the daemon only sends fail-safe frames), STOPPING=1 at the end."""
    import socket
    import threading
    import time as _time

    path = str(tmp_path / "notify.sock")
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    sock.bind(path)
    sock.settimeout(0.05)
    got: list[tuple[float, str]] = []
    done = threading.Event()

    def listen():
        while not done.is_set():
            try:
                data = sock.recv(4096)
            except OSError:
                continue
            got.append((_time.monotonic(), data.decode()))

    th = threading.Thread(target=listen, daemon=True)
    th.start()
    monkeypatch.setenv("NOTIFY_SOCKET", path)
    monkeypatch.setenv("WATCHDOG_USEC", "100000")  # ping every 50 ms
    monkeypatch.delenv("WATCHDOG_PID", raising=False)
    gap = range(80, 140)
    try:
        seen, summary, loop = run_daemon(220, skip=lambda k: k in gap, state_timeout=0.05,
                                         late_after=0.04, notify=True)
    finally:
        done.set()
        th.join(1)
        sock.close()
    assert got and got[0][1].startswith("READY=1")
    assert any(m.startswith("STOPPING=1") for _, m in got)
    pings = [t for t, m in got if m == "WATCHDOG=1"]
    t_gap0 = next(ts for k, ts, _ in seen.states if k == gap.start - 1)
    t_gap1 = next(ts for k, ts, _ in seen.states if k == gap.stop)
    assert len([t for t in pings if t < t_gap0]) >= 3
    assert not [t for t in pings if t_gap0 + 0.06 < t < t_gap1]  # no cycle, no ping
    met = [r["t_sent"] for r in seen.records if r["t_sent"] <= r["deadline"]]
    for t in pings:  # each ping right after a command that met its deadline
        assert any(0 <= t - m < 0.05 for m in met), t


def test_implausible_states_give_failsafe_invalid_input_not_no_input():
    """E2E-valid states with a damper velocity inside the DBC range (3.1 of +-3.2 m/s) but over
    plausibility.velocity_max (3.0 m/s) for 300 ms, then no states for 200 ms, then good ones:
    while the implausible states arrive the fail-safe frames say FAILSAFE_INVALID_INPUT, once
    nothing arrives for state_timeout (50 ms) FAILSAFE_NO_INPUT; none of the implausible states
    is answered; the status frame carries the same mode."""
    from dbc.codec import Codec, TruckStateFrame
    from tests.controller.daemon_bus import smooth_state

    codec = Codec()
    bad, gap = range(60, 120), range(120, 160)

    def bad_x(k):  # implausible, and unique per state (match_commands tells states by v)
        x = smooth_state(k)
        x[11:15] = [3.1, -3.1, 0.2 + 0.004 * k, -0.2]
        return x

    def implausible(k, msgs):
        if k not in bad:
            return msgs
        return codec.encode_state(TruckStateFrame(seq=k, x=bad_x(k), speed=20.0))

    seen, summary, loop = run_daemon(220, mutate=implausible, skip=lambda k: k in gap,
                                     state_timeout=0.05, late_after=0.04)
    # the sender recorded the unchanged velocities: put in those it sent for the bad states
    seen.states = [(k, t, codec.quantize_state(TruckStateFrame(seq=k, x=bad_x(k), speed=20.0)
                                               ).x[11:15] if k in bad else v)
                   for k, t, v in seen.states]
    matched = assert_all_passive(seen)
    # implausible: never solved or answered in a cycle; a state the loop skipped as superseded
    # or picked up late is answered by its passive fallback before plausibility is looked at
    # (test_skipped_implausible_state_is_answered, xfail)
    recs = {r["seq64"]: r for r in seen.records}
    answered_bad = [k for k in matched if k in bad]
    assert all(recs.get(k, {}).get("reason") in LATE_REASONS for k in answered_bad), [
        (k, recs.get(k)) for k in answered_bad]
    # (each one solved is out_of_range; one the loop skips is not looked at, see the xfail)
    assert summary["input_faults"]["out_of_range"] >= len(bad) // 2
    sent = {k: t for k, t, _ in seen.states}
    t_bad = [sent[k] for k in bad]
    fs = [(t, c.mode.name) for t, c in seen.commands
          if c.mode.name in ("FAILSAFE_NO_INPUT", "FAILSAFE_INVALID_INPUT")]
    inv = [t for t, m in fs if m == "FAILSAFE_INVALID_INPUT"]
    none = [t for t, m in fs if m == "FAILSAFE_NO_INPUT"]
    assert len([t for t in inv if t_bad[0] + 0.06 < t < t_bad[-1]]) >= 20, len(inv)
    assert len([t for t in none if t_bad[-1] + 0.06 < t < sent[gap.stop]]) >= 15, len(none)
    t_after = [sent[k] for k in range(gap.stop, gap.stop + 2)]
    # (times are the sender's: a state's send time, a command's receive time; the slack is the
    # delivery to the sender's thread on a loaded machine)
    for t in inv:  # each one while implausible states arrived (the latest within 50 ms + slack)
        # or at the end of the gap: the P11 receiver drops the first cycle after the counter
        # jump (frames arrived, no valid state yet)
        assert any(0 <= t - tb <= 0.05 + 0.03 for tb in t_bad + t_after), (
            t - t_bad[0], [round(tb - t_bad[0], 4) for tb in t_after])
    for t in none:  # from the first implausible state on: only 50 ms after the last one
        recent = [tb for tb in t_bad if tb <= t]
        if recent and t < sent[gap.stop]:
            assert t - recent[-1] >= 0.05 - 0.005, (t - t_bad[0], t - recent[-1])
    st = [s.mode.name for t, s in seen.status if t_bad[0] + 0.06 < t < t_bad[-1]]
    assert st and set(st) == {"FAILSAFE_INVALID_INPUT"}, st
    assert summary["commands"]["FAILSAFE_INVALID_INPUT"] == len(inv)
    # and it recovers on good states
    assert any(k >= gap.stop for k in matched)


def test_skipped_implausible_state_is_not_answered():
    """Two E2E-valid states read in one batch, the older with |v| = 3.1 m/s > velocity_max:
    the older is superseded; it must not be answered (nor count as valid input)."""
    import can

    from controller.daemon.config import load_config
    from controller.daemon.logs import JsonLog
    from controller.daemon.loop import ControlLoop
    from controller.daemon.wire import DbcWire
    from dbc.codec import Codec, TruckStateFrame

    cfg = load_config(None, {"bus": {"interface": "virtual", "channel": "skip-implausible"},
                             "controller": {"name": "passive", "executor": "inline"},
                             "observability": {"metrics_port": 0, "systemd_notify": False}})
    bus = can.Bus(interface="virtual", channel="skip-implausible")
    try:
        loop = ControlLoop(cfg, bus, DbcWire(), None, PARAMS, JsonLog("error"))
        sent = []
        loop.on_command = lambda msg, info: sent.append(info["seq"])
        codec = Codec()
        x = np.zeros(22)
        batch = []
        for k in range(3):
            xk = x.copy()
            if k == 1:
                xk[11:15] = [3.1, -3.1, 0.2, -0.2]
            batch += codec.encode_state(TruckStateFrame(seq=k, x=xk, speed=10.0))
        loop.on_frames(batch[:5])  # state 0: answered
        loop.on_frames(batch[5:])  # state 1 (implausible) superseded by state 2
        assert 1 not in sent, sent
        assert loop.stats.input_faults, "the implausible state counts as an input fault"
    finally:
        bus.shutdown()

"""The stale-state rule of the daemon's watchdog (controller/daemon/watchdog.py on_skipped):
states the loop picked up too late or already superseded are skipped without answering."""

from __future__ import annotations

from controller.daemon import watchdog as W
from controller.daemon.watchdog import InputWatchdog, Mode
from tests.controller.test_watchdog import CFG, TS, run_good


def test_skipped_stale_states_keep_continuity_and_do_not_degrade():
    """The loop skips states it picked up too late (on_skipped): counted as stale, the next
    state is not a sequence gap, ACTIVE stays ACTIVE however long the run of skips (valid
    input, answered or not); FAILSAFE only when the newest state known is older than
    state_timeout; a gap inside a skipped run still degrades."""
    wd = InputWatchdog(CFG)
    t, seq = run_good(wd, 10, 0.0, 0)
    assert wd.mode == Mode.ACTIVE
    for _ in range(8):  # 40 ms of skips > state_timeout (20 ms)
        assert wd.on_skipped(t, seq % 16) == Mode.ACTIVE
        assert wd.tick(t + 0.001) == Mode.ACTIVE
        t, seq = t + TS, seq + 1
    mode, answer = wd.on_state(t, seq % 16)
    assert (mode, answer) == (Mode.ACTIVE, True) and wd.faults[W.STALE] == 8
    assert wd.faults[W.MISSING] == 0
    # a loop that resumes after 50 ms and finds only a state that arrived 45 ms ago
    t, seq = t + TS, seq + 1
    wd.on_skipped(t, seq % 16)
    assert wd.tick(t + 0.045) == Mode.FAILSAFE
    mode, answer = wd.on_state(t + 0.05, (seq + 1) % 16)
    assert mode == Mode.DEGRADED and answer
    wd2 = InputWatchdog(CFG)
    t, seq = run_good(wd2, 10, 0.0, 0)
    assert wd2.on_skipped(t, (seq + 2) % 16) == Mode.DEGRADED  # a gap is still a gap
    assert wd2.faults[W.MISSING] == 1


def _stalled_send_rig(stall_seq: int, lockstep: bool = False):
    """The loop fed state by state on a simulated clock (one period per state), the inline
    passive controller, and a stall of 80 ms inside the loop thread between picking state
    ``stall_seq`` up (fresh) and sending its answer (the first command encoding of that state
    moves the clock on). The frames carry no bus timestamp, so only the simulated clock dates
    them: the outcome does not depend on the machine's speed."""
    from tests.controller.daemon_bus import feed_stepped, stepped_loop

    r = stepped_loop(f"stalled-send-{stall_seq}-{lockstep}", "passive", lockstep)
    loop, wire, clock = r.loop, r.wire, r.clock
    answered, skipped = [], []
    loop.on_command = lambda msg, r: answered.append(r["seq64"])
    loop.on_skip = lambda r: skipped.append(r)
    encode = wire.encode_command

    stalled = []

    def slow_encode(forces, mode, seq, counter=None):
        if loop._seq64 == stall_seq and not stalled:
            stalled.append(True)
            clock[0] += 0.08
        return encode(forces, mode, seq, counter)

    wire.encode_command = slow_encode
    cmds = feed_stepped(loop, wire, r.listener, stall_seq + 12, clock, r.cfg.timing.period)
    r.bus.shutdown()
    r.listener.shutdown()
    return loop, answered, skipped, cmds


def test_an_answer_stalled_past_the_alias_window_before_its_send_is_not_sent():
    """Picked up fresh, then the loop stalls 80 ms before the send (the UML soak saw answers
    sent 190 ms after their state): past 13 periods its 4-bit state_seq could name a newer
    state, so it is not sent; counted stale (late_unsent), the E2E counter stays continuous and
    the next states are answered. Control: a lockstep plant (no newer state meanwhile) gets it."""
    loop, answered, skipped, cmds = _stalled_send_rig(8)
    assert 8 not in answered and [r["seq64"] for r in skipped] == [8]
    assert skipped[0]["age"] >= 13 * 0.005 and not skipped[0]["superseded"]
    s = loop.summary()
    assert s["late_unsent"] == 1 and s["stale_skipped"] == 1 and s["unanswered_states"] >= 1
    assert set(range(9, 20)) <= set(answered)
    assert 8 not in [c.seq for c in cmds]  # on the bus itself (states 0..19: seq 8 is state 8)
    assert [c.seq for c in cmds] == [k % 15 for k in answered]
    steps = {(b.counter - a.counter) % 15 for a, b in zip(cmds, cmds[1:], strict=False)}
    assert steps == {1}, steps  # every transmitted command +1, the unsent one left no gap
    loop2, answered2, skipped2, _ = _stalled_send_rig(8, lockstep=True)
    assert 8 in answered2 and not skipped2 and loop2.summary()["late_unsent"] == 0


def _inline_passive_loop(ch: str):
    """A ControlLoop (inline passive controller) on the in-process virtual channel ``ch``,
    fed by the test through on_frames: (loop, bus, worker); the caller stops both."""
    import can

    from controller.daemon.config import load_config
    from controller.daemon.logs import JsonLog
    from controller.daemon.loop import ControlLoop
    from controller.daemon.main import worker_spec
    from controller.daemon.wire import DbcWire
    from controller.daemon.worker import make_worker
    from tests.controller.daemon_bus import PARAMS

    cfg = load_config(None, {
        "bus": {"interface": "virtual", "channel": ch},
        "controller": {"name": "passive", "executor": "inline"},
        "observability": {"metrics_port": 0, "systemd_notify": False},
        "watchdog": {"recover_cycles": 3, "late_after": 0.5, "state_timeout": 1.0}})
    bus = can.Bus(interface="virtual", channel=ch)
    worker = make_worker(cfg, worker_spec(cfg))
    worker.start()
    return ControlLoop(cfg, bus, DbcWire(), worker, PARAMS, JsonLog("error")), bus, worker


def test_a_superseded_state_is_answered_only_over_an_unbroken_chain():
    """A state superseded in one read (batch) gets the passive fallback at once when the states
    after it in the batch follow it +1 each; behind a gap (states lost between) the number of
    newer states is not known (mod 15 a gap of 16 looks like 1): left unanswered."""
    import time

    from dbc.codec import Codec
    from hil.benchmarks.loop_states import synthetic_states

    ch = "superseded-chain"
    loop, bus, worker = _inline_passive_loop(ch)
    recs: list[dict] = []
    loop.on_command = lambda msg, r: recs.append(r)
    states = synthetic_states(40, Codec())

    def feed(ks):
        batch = []
        now = time.time()
        for k in ks:
            for m in states[k]:
                m.timestamp = now
                batch.append(m)
        loop.on_frames(batch, loop.clock())

    try:
        for k in range(10):
            feed([k])
        feed([10, 11, 12])  # unbroken: 10 and 11 answered at once, 12 solved
        by = {r["seq"]: r["reason"] for r in recs[-3:]}
        assert len(recs) == 13 and by == {10: "superseded", 11: "superseded", 12: ""}, by
        for k in range(13, 20):
            feed([k])
        n = len(recs)
        feed([20, 23])  # 21, 22 lost: 20 is behind a gap
        new = recs[n:]
        assert [r["seq"] for r in new] == [23 % 15], [(r["seq"], r["reason"]) for r in new]
        assert loop.stats.stale_skipped >= 3 and loop.stats.stale_answered == 2
    finally:
        worker.stop()
        bus.shutdown()


def test_a_sequence_gap_is_counted_alike_whether_its_state_is_solved_or_superseded():
    """A state behind a sequence gap is one watchdog fault `missing` (watchdog_faults) whether
    the loop solves it or skips it as superseded: input_faults counts the frames' and the
    content's faults and, for a skipped state, `stale`; not the gap only when it was skipped
    (the fuzz of tests/controller/test_daemon_fuzz_vcan.py found the count depending on the
    read batches, i.e. on timing)."""
    from dbc.codec import Codec
    from hil.benchmarks.loop_states import synthetic_states

    ch = "gap-counted-alike"
    loop, bus, worker = _inline_passive_loop(ch)
    states = synthetic_states(20, Codec())

    def feed(ks):
        batch = [m for k in ks for m in states[k]]
        for m in batch:
            # no bus timestamp: a frame's age cannot be judged (FrameAge: 0), so no state is
            # stale by age however long a busy machine takes between feed and pick-up; only
            # the superseded one is skipped
            m.timestamp = 0.0
        loop.on_frames(batch, loop.clock())

    try:
        for k in range(10):
            feed([k])
        feed([11])  # 10 lost: 11 solved behind the gap
        feed([13, 14])  # 12 lost: 13 behind the gap, superseded by 14 in the same read
        s = loop.summary()
        assert s["stale_superseded"] == 1
        assert s["watchdog_faults"]["missing"] == 2, s["watchdog_faults"]
        assert s["input_faults"] == {"stale": 1}, s["input_faults"]
    finally:
        worker.stop()
        bus.shutdown()

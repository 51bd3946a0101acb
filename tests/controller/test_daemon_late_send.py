"""Decision rule 5 in the loop (controller/daemon/decision.py): the solver's forces go out only
by the cycle's deadline, checked right before the send. A loop preempted between the answer
and the send (on one CPU a higher-priority task took it) sends the deadline fallback encoded
before asking instead, so that a command on the bus after its deadline always says so.

Run on a simulated clock: the inline constant-force controller (0 N saturated onto the region)
answers at once, and the second encoding of the chosen state's command (the ACTIVE one, after
the fallback encoded before asking) moves the clock on by ``stall`` s, as a preemption there
would. The frames carry no bus timestamp, so the
outcome does not depend on the machine's speed."""

from __future__ import annotations

import numpy as np
import pytest

from controller.daemon.decision import LATE_SEND, solver_forces_late
from controller.daemon.wire import CommandMode  # the loop's modes (dbc.codec has the wire's)

STALL_SEQ = 8


def _late_send_rig(stall: float, lockstep: bool = False):
    """Twenty states through a loop with the inline constant-force controller; the ACTIVE
    encoding of state STALL_SEQ takes ``stall`` s. Returns (loop, on_command records by seq64,
    the decoded commands on the bus)."""
    from tests.controller.daemon_bus import feed_stepped, stepped_loop

    # 0 N saturated onto the region: an ACTIVE command
    r = stepped_loop(f"late-send-{stall}-{lockstep}", "constant", lockstep,
                     {"safety": {"saturate_demand": True}})
    loop, wire, clock = r.loop, r.wire, r.clock
    records: dict[int, dict] = {}
    loop.on_command = lambda msg, r: records.__setitem__(r["seq64"], r)
    encode = wire.encode_command

    def slow_encode(forces, mode, seq, counter=None):
        if loop._seq64 == STALL_SEQ and mode is CommandMode.ACTIVE:
            clock[0] += stall
        return encode(forces, mode, seq, counter)

    wire.encode_command = slow_encode
    cmds = feed_stepped(loop, wire, r.listener, 20, clock, r.cfg.timing.period)
    r.worker.stop()
    r.bus.shutdown()
    r.listener.shutdown()
    return loop, records, cmds


def test_an_active_answer_found_past_the_deadline_at_the_send_goes_out_as_the_fallback():
    """Preempted 6 ms after the answer (past the 4 ms deadline, inside the alias window): the
    state's command is FALLBACK_DEADLINE_MISS with the passive law on the bus, counted as a
    late send, a deadline miss and a 'deadline' fallback; the E2E counter steps +1 across
    it, the rate reference is the passive law sent, and the next states are ACTIVE again."""
    loop, rec, cmds = _late_send_rig(0.006)
    r = rec[STALL_SEQ]
    assert r["mode"] is CommandMode.FALLBACK_DEADLINE_MISS and r["reason"] == "deadline"
    passive_u, _ = loop.safety.passive(np.asarray(r["v"]))
    np.testing.assert_array_equal(r["forces"], passive_u)
    assert r["t_sent"] > r["deadline"]
    s = loop.summary()
    assert s["late_sends"] == 1 and s["deadline_misses"] == 1
    assert s["fallbacks"].get("deadline") == 1
    by_seq = {c.seq: c for c in cmds}
    bus_cmd = by_seq[STALL_SEQ % 15]
    assert int(bus_cmd.mode) == CommandMode.FALLBACK_DEADLINE_MISS
    np.testing.assert_allclose(bus_cmd.forces, passive_u, atol=loop.limits.region_tolerance)
    steps = {(b.counter - a.counter) % 15 for a, b in zip(cmds, cmds[1:], strict=False)}
    assert steps == {1}, steps
    assert all(rec[k]["mode"] is CommandMode.ACTIVE for k in range(STALL_SEQ + 1, 20))
    assert rec[STALL_SEQ - 1]["mode"] is CommandMode.ACTIVE


def test_an_active_answer_sent_by_its_deadline_is_sent_as_it_is():
    """Controls: a 2 ms delay keeps the send inside the 4 ms deadline (ACTIVE, no late send),
    and a lockstep plant (no wall-clock deadline) keeps even a 6 ms one ACTIVE."""
    for stall, lockstep in ((0.002, False), (0.006, True)):
        loop, rec, _ = _late_send_rig(stall, lockstep)
        assert rec[STALL_SEQ]["mode"] is CommandMode.ACTIVE, (stall, lockstep)
        assert loop.summary()["late_sends"] == 0


@pytest.mark.parametrize("mode", list(CommandMode))
def test_rule_5_only_the_solver_forces_are_bound_to_the_deadline(mode):
    """solver_forces_late: True only for an ACTIVE command strictly past its deadline; the
    swap is the deadline fallback with the passive law."""
    assert solver_forces_late(mode, 1.0041, 1.004) is (mode is CommandMode.ACTIVE)
    assert not solver_forces_late(mode, 1.004, 1.004)
    assert not solver_forces_late(mode, 5.0, float("inf"))
    assert LATE_SEND.mode is CommandMode.FALLBACK_DEADLINE_MISS and LATE_SEND.send
    assert LATE_SEND.forces.value == "passive" and LATE_SEND.reason == "deadline"

"""The daemon bus tests again on a real SocketCAN vcan0 (kernel sockets, kernel timestamps):
run with ``truck-hil vcan-run -- .venv/bin/python -m pytest -m vcan`` (User-Mode Linux when the
host kernel has no CAN). Same assertions as tests/controller/test_daemon_bus.py on modes,
matching, passivity and the stale-state rule (nothing answered that was older than
timing.max_state_age at pick-up); timing is not asserted here (UML is far slower than the
host)."""

from __future__ import annotations

import can
import pytest

from tests.controller import test_daemon_bus as T
from tests.controller.daemon_bus import run_daemon, stale_skipped

pytestmark = pytest.mark.vcan


def test_vcan_every_command_passive_matched_and_on_time(vcan0):
    seen, summary, loop = run_daemon(300, interface="socketcan", channel=vcan0)
    matched = T.assert_all_passive(seen)  # incl.: nothing answered older than max_state_age
    stale = stale_skipped(seen)
    assert summary["stale_skipped"] - summary["stale_answered"] == len(stale)
    assert not stale & set(matched)
    missed = set(range(300)) - set(matched) - stale
    # Under User-Mode Linux on a loaded host the daemon can fall behind the 200 Hz stream: the
    # states it picks up too late are skipped as stale (never answered), and the kernel drops
    # frames of a full socket queue: those cycles must show as lost input.
    if missed:
        lost = summary["input_faults"].get("missing", 0) + summary["input_faults"].get(
            "timeout", 0) + summary["watchdog_faults"].get("missing", 0)
        assert lost > 0, missed
    answered = [k for k in range(10, 300) if k in matched]
    assert len(answered) + len(stale) >= 150, (len(answered), len(stale))
    recs = T.rec_by_seq(seen)
    for i, k in enumerate(answered):
        r = recs[k]
        # a rate reject (replaced by passive) is right when the daemon answers a state several
        # periods after the one it answered last, within about one period of wall time: UML
        # delivered the states in between in a burst and they were superseded (newest first).
        # The hard test controller's demand on these states moves at most 10.8 kN over 4
        # periods and 13.2 kN over 5 (computed from smooth_state), force_rate_max * Ts = 12 kN
        # (and passive -> hard stays below 9.6 kN over 3): only a jump of 5 or more states
        jumped = i > 0 and k - answered[i - 1] >= 5
        assert r["mode"].name == "ACTIVE" or r["reason"] in (
            "deadline", "worker_busy") + T.DEGRADED_REASONS + T.LATE_REASONS or (
            r["reason"] == "rate" and jumped), (k, r["mode"].name, r["reason"], answered[i - 1])
    assert seen.commands[-1][1].mode.name == "SHUTDOWN"


def test_vcan_blocking_solve_falls_back_on_time(vcan0):
    """50 ms GIL-holding stalls at three states; each one the daemon actually asked the solver
    about (ACTIVE then, not degraded by lost frames) gives fallbacks for every
    cycle whose deadline falls inside the stall."""
    blocks = (80, 140, 200)
    # The daemon inside UML often picks states up several ms late; this test is about the
    # deadline fallback, so it accepts states up to 50 ms old (still far from the 75 ms at
    # which the 4-bit state_seq wraps).
    seen, summary, loop = run_daemon(260, interface="socketcan", channel=vcan0,
                                     block_seqs=list(blocks), block_s=0.05, hold_gil=True,
                                     timing={"max_state_age": 0.05})
    matched = T.assert_all_passive(seen)
    recs = T.rec_by_seq(seen)
    exercised = [b for b in blocks if b in recs and recs[b]["reason"] == "deadline"]
    if not exercised and set(blocks) <= stale_skipped(seen) | {
            b for b in blocks if b in recs and recs[b]["mode"].name != "ACTIVE"}:
        pytest.skip(f"inside UML the daemon lagged by up to {summary['stale_age_max_ms']:.0f} ms"
                    f" ({summary['stale_skipped']} stale states): it never asked the solver "
                    f"about a blocking state")
    assert exercised, {b: recs.get(b, {}).get("reason") for b in blocks}
    windows = []
    for b in exercised:
        # The worker is held for 50 ms from the request for b: every answered cycle whose
        # deadline falls inside that window must fall back. Under UML the sender itself
        # stalls and sends later states in a burst after the window; those may be ACTIVE.
        block_end = recs[b]["t_start"] + 0.05
        window = [k for k in range(b, b + 12) if k in recs and recs[k]["deadline"] < block_end]
        assert b in window, (b, window)
        windows.append(window)
        for k in window:
            assert matched[k][1].mode.name in T.FALLBACKS, (b, k, recs[k]["reason"])
    assert max(map(len, windows)) >= 3, windows  # a stall that spanned several cycles


def test_vcan_own_command_id_from_another_sender_latches_fault(vcan0):
    from dbc.database import ID_COMMAND

    def mutate(k, msgs):
        if k == 60:
            return msgs + [can.Message(arbitration_id=ID_COMMAND, is_extended_id=True,
                                       data=[0] * 8)]
        return msgs

    seen, summary, loop = run_daemon(120, interface="socketcan", channel=vcan0, mutate=mutate)
    matched = T.assert_all_passive(seen)
    assert summary["mode"] == "FAULT"
    assert {matched[k][1].mode.name for k in range(61, 120) if k in matched} <= {"FAULT_LATCHED"}
    assert any(k in matched for k in range(61, 120)) or summary["stale_skipped"] > 0

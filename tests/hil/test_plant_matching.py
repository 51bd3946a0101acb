"""hil/plant_matching.py alone (no bus, no plant run): what each received frame does to the
records and to the two facts the apply rule reads (a fail-safe request since the newest
answer, bad frames since the last valid one). The matching of answers to states over whole
runs and the re-attribution of an aliased tail: tests/hil/test_plant_node.py."""

from __future__ import annotations

import can
import numpy as np
import pytest

from dbc.codec import Codec, CommandMode, DamperCommand
from hil.plant_config import NodeConfig
from hil.plant_matching import FAILSAFE_REQUEST_MODES, CommandMatcher
from plant.damper_region import PassivityRegion
from plant.params import load_params

CODEC = Codec()
REGION = PassivityRegion.from_params(load_params().dampers)
TS = 0.005


def matcher(clock: str = "realtime", upto: int = 20) -> CommandMatcher:
    """States 0..upto 'sent' at n * Ts."""
    m = CommandMatcher(NodeConfig(clock=clock), CODEC, REGION)
    for n in range(upto + 1):
        m.note_sent(n, n * TS, n * TS + 1e-4, np.zeros(4))
    return m


def frame(n: int, t_bus: float, mode: CommandMode = CommandMode.PASSIVE) -> can.Message:
    msg = CODEC.encode_command(DamperCommand(seq=n % 15, forces=np.zeros(4), mode=mode))
    msg.timestamp = t_bus
    return msg


def corrupt(msg: can.Message) -> can.Message:
    data = bytearray(msg.data)
    data[0] ^= 0xFF  # the E2E CRC no longer fits
    return can.Message(arbitration_id=msg.arbitration_id, data=bytes(data),
                       is_extended_id=msg.is_extended_id, timestamp=msg.timestamp)


def test_the_failsafe_request_modes_are_the_codecs():
    assert FAILSAFE_REQUEST_MODES == {m for m in CommandMode if m.requests_failsafe}
    assert FAILSAFE_REQUEST_MODES  # FAILSAFE_NO_INPUT, FAILSAFE_INVALID_INPUT, SHUTDOWN


@pytest.mark.parametrize("mode", list(CommandMode), ids=lambda m: m.name)
def test_a_valid_frame_sets_the_request_flag_exactly_for_the_request_modes(mode):
    m = matcher()
    m.on_frame(frame(19, 19 * TS + 0.001))  # an answer to 19 first
    assert m.newest_answer == 19 and not m.failsafe_requested
    m.on_frame(frame(20, 20 * TS + 0.001, mode))
    rec = m.records[-1]
    assert rec.mode == mode.name and rec.e2e == "OK"
    assert m.failsafe_requested == mode.requests_failsafe
    if mode.requests_failsafe:  # answers no state
        assert rec.state_n is None and 20 not in m.answers
    else:
        assert rec.state_n == 20 and m.answers[20] is rec


def test_an_answer_after_a_request_clears_it_and_a_duplicate_does_not():
    m = matcher()
    m.on_frame(frame(18, 18 * TS + 0.001))
    m.on_frame(frame(0, 18 * TS + 0.002, CommandMode.SHUTDOWN))
    assert m.failsafe_requested
    m.on_frame(frame(18, 18 * TS + 0.003))  # a second answer to 18: a duplicate
    assert m.records[-1].duplicate and m.failsafe_requested
    m.on_frame(frame(19, 19 * TS + 0.001))
    assert not m.failsafe_requested and m.newest_answer == 19


def test_bad_frames_count_until_a_valid_one():
    m = matcher()
    for i in range(3):
        m.on_frame(corrupt(frame(10 + i, (10 + i) * TS + 0.001)))
        assert m.bad_since_valid == i + 1
    assert [r.e2e for r in m.records] != ["OK"] * 3 and all(r.state_n is None
                                                            for r in m.records)
    assert m.answers == {} and m.newest_answer == -1
    m.on_frame(frame(13, 13 * TS + 0.001))
    assert m.bad_since_valid == 0 and m.answers[13].e2e == "OK"


def test_a_frame_that_is_no_command_is_counted_not_recorded():
    m = matcher()
    m.on_frame(can.Message(arbitration_id=0x7FF, data=b"\x00" * 8, is_extended_id=False))
    assert m.other_frames == 1 and m.records == []


@pytest.mark.parametrize("clock, age_ok, age_bad", [
    ("realtime", 0.0695, 0.0705),  # bus time: max_age_cycles (14) periods after the send
    ("lockstep", None, None),
])
def test_an_answer_older_than_the_window_is_unmatched(clock, age_ok, age_bad):
    if clock == "realtime":
        m = matcher(clock, upto=30)
        t_sent = 10 * TS + 1e-4
        m.on_frame(frame(10, t_sent + age_bad))
        assert m.records[-1].state_n is None
        m.on_frame(frame(10, t_sent + age_ok))
        assert m.records[-1].state_n == 10
    else:  # states: not more than 14 behind the newest state sent
        m = matcher(clock, upto=24)
        m.on_frame(frame(10, 1.0))
        assert m.records[-1].state_n == 10  # 24 - 10 = 14: inside
        for n in range(25, 29):
            m.note_sent(n, 2.0, 2.0, np.zeros(4))
        m.on_frame(frame(13, 1.5))  # before 28 went out: it answers 13, 15 behind
        assert m.records[-1].state_n is None
        m.on_frame(frame(13, 2.5))  # after: the newest state of its sequence
        assert m.records[-1].state_n == 28


def test_the_sent_table_keeps_the_newest_and_counts_the_next_state():
    m = CommandMatcher(NodeConfig(), CODEC, REGION)
    for n in range(0, 3000, 7):
        m.note_sent(n, 0.0, 0.0, np.zeros(4))
    last = 7 * (2999 // 7)
    assert m.n_next == last + 1 and max(m.sent) == last
    assert min(m.sent) > last - m.keep_sent and len(m.sent) <= m.keep_sent // 7 + 1


def test_prune_hands_on_the_finished_records():
    m = matcher(upto=20)
    for n in range(15):
        m.on_frame(frame(n, n * TS + 0.001))
    m.on_frame(corrupt(frame(15, 15 * TS + 0.001)))
    done = m.prune(10)
    assert sorted(-1 if r.state_n is None else r.state_n for r in done) == [-1, *range(10)]
    assert [r.state_n for r in m.records] == list(range(10, 15))
    assert sorted(m.answers) == list(range(10, 15))
    assert m.chain_floor == 9 and [r.state_n for r in m.chain] == list(range(10, 15))

"""join_commands_to_states on the fixture log and on edited traffic."""

from pathlib import Path

import numpy as np
import pytest

from dbc import database as dbm
from dbc.audit import join_commands_to_states
from dbc.logs import read_messages
from dbc.traffic import simulated_traffic

FIXTURE = Path(__file__).parents[1] / "fixtures" / "traffic_1s.log"


def test_fixture_every_command_matched_once():
    j = join_commands_to_states(read_messages(FIXTURE))
    assert len(j.states) == 200 and len(j.matches) == 200
    assert not j.unmatched_commands and not j.unanswered_states
    lat = np.array([m.latency for m in j.matched])
    np.testing.assert_allclose(lat, 6e-4, atol=2e-6)  # the simulated 0.6 ms answer time
    assert j.e2e_errors == {}
    # Each command answers the state it was computed from (passive law on the sent state).
    for m in j.matched[:20]:
        v = m.state.x[11:15]
        np.testing.assert_allclose(m.command.forces, np.clip(-15e3 * v, -15e3, 15e3), atol=8.0)


def test_dropped_and_stale_commands():
    msgs = simulated_traffic(0.1)
    cmds = [i for i, m in enumerate(msgs) if m.arbitration_id == dbm.ID_COMMAND]
    del msgs[cmds[5]]  # one state left unanswered
    late = msgs[cmds[8] - 1]
    assert late.arbitration_id == dbm.ID_COMMAND
    late.timestamp += 0.2  # answer 200 ms later: too old to attribute
    msgs.sort(key=lambda m: m.timestamp)
    j = join_commands_to_states(msgs)
    assert len(j.unmatched_commands) == 1
    assert 5 in j.unanswered_states and len(j.unanswered_states) == 2


def test_duplicate_answer_flagged():
    msgs = simulated_traffic(0.05)
    cmd = next(m for m in msgs if m.arbitration_id == dbm.ID_COMMAND)
    from dbc.codec import Codec
    c = Codec()
    again = c.encode_command(c.decode_command(cmd), timestamp=cmd.timestamp + 1e-4)
    msgs.append(again)
    msgs.sort(key=lambda m: m.timestamp)
    j = join_commands_to_states(msgs)
    assert sum(m.duplicate for m in j.matches) == 1


@pytest.mark.parametrize("corrupt", [True])
def test_corrupt_command_counted(corrupt):
    msgs = simulated_traffic(0.05)
    cmd = next(m for m in msgs if m.arbitration_id == dbm.ID_COMMAND)
    cmd.data = bytearray(cmd.data)
    cmd.data[4] ^= 0x08
    j = join_commands_to_states(msgs)
    assert j.e2e_errors.get("WRONG_CRC") == 1 and len(j.unanswered_states) == 1

"""controller/daemon/worker/child.py: the solver process keeps only the newest request and
answers every older one SKIPPED; the busy-poll window (tables; the process itself runs in
test_daemon_worker.py and the bus tests)."""

from __future__ import annotations

import multiprocessing as mp

import numpy as np
import pytest

from controller.daemon.worker.child import _newest, busy_poll_window
from controller.daemon.worker.pipe import (
    SKIPPED,
    STOP_RECORD,
    RequestEncoder,
    answer_fields,
    request_ids,
)
from plant.state import N_STATES, Measurement


@pytest.mark.parametrize("t_last,period,spin,want", [
    (10.0, 0.005, 0.0, (10.005, 10.005)),
    (10.0, 0.005, 0.001, (10.004, 10.006)),
    (-1e9, 0.005, 0.0005, (-1e9 + 0.0045, -1e9 + 0.0055)),  # before the first request
])
def test_busy_poll_window(t_last, period, spin, want):
    assert busy_poll_window(t_last, period, spin) == pytest.approx(want, abs=1e-12)


def request(rid: int) -> bytes:
    enc = RequestEncoder()
    n = enc.encode(rid, 1000 + rid, Measurement(t=0.005 * rid, x=np.zeros(N_STATES)), 0.004)
    return bytes(enc.buf[:n])


@pytest.mark.parametrize("queued,want_rid,skipped", [
    ([0], 0, []),
    ([0, 1], 1, [0]),
    ([0, 1, 2, 3], 3, [0, 1, 2]),
    ([0, 1, "stop", 2], None, [0]),  # a STOP ends the process: nothing after it is read
    ([0, "stop"], None, []),
])
def test_only_the_newest_request_is_kept_the_older_answered_skipped(queued, want_rid, skipped):
    loop_end, solver_end = mp.Pipe(duplex=True)
    try:
        records = [STOP_RECORD if q == "stop" else request(q) for q in queued]
        for r in records[1:]:  # already queued behind the one just read
            loop_end.send_bytes(r)
        got = _newest(solver_end, solver_end.fileno(), records[0])
        assert (None if got is None else request_ids(got)) == (
            None if want_rid is None else (want_rid, 1000 + want_rid))
        answers = []
        while loop_end.poll(0):
            answers.append(answer_fields(loop_end.recv_bytes()))
        assert answers == [(k, 1000 + k, (0.0,) * 4, 0.0, 0.0, SKIPPED) for k in skipped]
    finally:
        loop_end.close()
        solver_end.close()

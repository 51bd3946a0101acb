"""controller/daemon/worker/ledger.py: the request accounting of the executors, event by event
(tables of scripted sequences: no solver, no clock)."""

from __future__ import annotations

import pytest

from controller.daemon.worker.ledger import RequestLedger
from controller.daemon.worker.pipe import ERROR, OK, SKIPPED


def run(events: list[tuple]) -> tuple[RequestLedger, list]:
    """Apply ``events`` to a fresh ledger: ("send", now), ("answer", rid, status),
    ("discard", rid), ("wait", rid, answer_rid, status), ("forget",); the results of the
    answers and waits in order."""
    led, out = RequestLedger(), []
    for ev in events:
        if ev[0] == "send":
            rid = led._new_id()
            led._sent(rid, ev[1])
            out.append(rid)
        elif ev[0] == "answer":
            ans = led._take((ev[1], 100 + ev[1], (1.0, 2.0, 3.0, 4.0), 0.001, 0.001, ev[2]),
                            lambda: 9.0)
            out.append(None if ans is None else (ans.req_id, ans.status, ans.received))
        elif ev[0] == "discard":
            led.discard(ev[1])
        elif ev[0] == "wait":
            ans = led._take((ev[2], 0, (0.0,) * 4, 0.0, 0.0, ev[3]), lambda: 9.0)
            out.append(ans is not None and led._is_for(ans, ev[1]))
        elif ev[0] == "forget":
            led._forget()
    return led, out


# events, then (next_id, outstanding, oldest_sent, late, discarded, skipped), the results
CASES = {
    "nothing": ([], (0, 0, {}, 0, 0, 0), []),
    "one answered": ([("send", 1.0), ("answer", 0, OK)], (1, 0, {}, 0, 0, 0),
                     [0, (0, OK, 9.0)]),
    "two out, the older answered": ([("send", 1.0), ("send", 1.005), ("answer", 0, OK)],
                                    (2, 1, {1: 1.005}, 0, 0, 0), [0, 1, (0, OK, 9.0)]),
    "skipped then solved": ([("send", 1.0), ("send", 1.005), ("answer", 0, SKIPPED),
                             ("answer", 1, OK)], (2, 0, {}, 0, 0, 1),
                            [0, 1, (0, SKIPPED, 9.0), (1, OK, 9.0)]),
    "an error is an answer": ([("send", 1.0), ("answer", 0, ERROR)], (1, 0, {}, 0, 0, 0),
                              [0, (0, ERROR, 9.0)]),
    "discarded speculative request": ([("send", 1.0), ("discard", 0), ("answer", 0, OK)],
                                      (1, 0, {}, 0, 1, 0), [0, None]),
    "discarded and skipped": ([("send", 1.0), ("discard", 0), ("answer", 0, SKIPPED)],
                              (1, 0, {}, 0, 1, 1), [0, None]),
    "a late answer while waiting for the next": (
        [("send", 1.0), ("send", 1.005), ("wait", 1, 0, OK), ("wait", 1, 1, OK)],
        (2, 0, {}, 1, 0, 0), [0, 1, False, True]),
    "a skipped one while waiting is not late": (
        [("send", 1.0), ("send", 1.005), ("wait", 1, 0, SKIPPED), ("wait", 1, 1, OK)],
        (2, 0, {}, 0, 0, 1), [0, 1, False, True]),
    "a restart forgets what is out, keeps ids and counts": (
        [("send", 1.0), ("send", 1.005), ("discard", 1), ("answer", 0, SKIPPED), ("forget",),
         ("send", 2.0)],
        (3, 1, {2: 2.0}, 0, 0, 1), [0, 1, (0, SKIPPED, 9.0), 2]),
    "a discard waits for its answer": ([("send", 1.0), ("send", 1.005), ("discard", 1),
                                        ("answer", 0, OK)],
                                       (2, 1, {1: 1.005}, 0, 0, 0), [0, 1, (0, OK, 9.0)]),
}


@pytest.mark.parametrize("name", sorted(CASES))
def test_the_ledger_books_each_event(name):
    events, want, results = CASES[name]
    led, out = run(events)
    assert (led.next_id, led.outstanding, led.oldest_sent, led.late_discarded, led.discarded,
            led.skipped) == want
    assert out == results
    # a discard is pending until its answer comes or the solver is replaced
    pending = {e[1] for e in events if e[0] == "discard"} - {e[1] for e in events
                                                             if e[0] == "answer"}
    assert led._discard == (set() if ("forget",) in events else pending)


@pytest.mark.parametrize("sent,now,age", [({}, 5.0, 0.0), ({0: 1.0}, 1.25, 0.25),
                                          ({3: 2.0, 1: 1.5, 7: 2.5}, 3.0, 1.5)])
def test_oldest_age_is_that_of_the_oldest_unanswered_request(sent, now, age):
    led = RequestLedger()
    for rid, t in sent.items():
        led._sent(rid, t)
    assert led.oldest_age(now) == age

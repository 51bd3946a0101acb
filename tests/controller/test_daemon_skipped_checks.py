"""A state the loop skips unsolved (superseded in its read batch) gets the same content checks
as a state it solves (controller/daemon/loop.py ``ControlLoop._admit``): the range bounds and
the consistency with the previous valid state, and a clean skipped state is the previous state
of the one after it. Judged against the same states fed one read at a time (each then solved):
the fault counts and the answers must be the same, except the skip itself (``stale``)."""

from __future__ import annotations

import numpy as np

from dbc.codec import Codec, TruckStateFrame
from plant.state import DEFL
from tests.controller.daemon_bus import smooth_state
from tests.controller.test_daemon_stale import _inline_passive_loop

CODEC = Codec()
SPEED = 15.0
JUMP = 0.03  # m added to one deflection: 3x the consistency tolerance (plausibility, 0.01 m)


def _frames(k: int, jump: bool = False):
    x = smooth_state(k)
    if jump:
        x[DEFL.start] += JUMP
    frames = CODEC.encode_state(TruckStateFrame(seq=k, x=x, speed=SPEED))
    for m in frames:
        # no bus timestamp: the frames' age is not judged (FrameAge: 0), so no state is stale
        # by age however slow the machine; only a superseded one is skipped
        m.timestamp = 0.0
    return frames


class _Clock:
    """A monotonic clock that advances ``step`` s per read: the loop's timing (pick-up age,
    deadlines, the alias window) then never depends on the machine's speed."""

    def __init__(self, t0: float, step: float = 1e-5) -> None:
        self.t, self.step = t0, step

    def __call__(self) -> float:
        self.t += self.step
        return self.t


def _run(name: str, batches: list[list[int]], jumped: set[int]):
    """Feed the states of each batch as one read, 5 ms apart on the loop's clock; (summary,
    {state number: command record})."""
    loop, bus, worker = _inline_passive_loop(name)
    loop.clock = clock = _Clock(loop.clock())
    recs: dict[int, dict] = {}
    loop.on_command = lambda msg, r: recs.__setitem__(r["seq64"], r)
    try:
        for ks in batches:
            clock.t += 0.005
            loop.on_frames([m for k in ks for m in _frames(k, k in jumped)], clock())
        return loop.summary(), recs
    finally:
        worker.stop()
        bus.shutdown()


def _without_stale(counts: dict) -> dict:
    return {k: v for k, v in counts.items() if k != "stale"}


def _judged_alike(name: str, pair: tuple[int, int], jumped: set[int]):
    """The states 0..9 one read each, then ``pair`` as one read (its first state superseded)
    and, as the reference, one read each; both summaries and command records."""
    head = [[k] for k in range(10)]
    got = _run(f"{name}-batched", [*head, list(pair)], jumped)
    ref = _run(f"{name}-single", [*head, [pair[0]], [pair[1]]], jumped)
    for (s, _), what in ((got, "batched"), (ref, "single")):
        assert s["states"] == 12, (what, s)
    (sg, _), (sr, _) = got, ref
    assert _without_stale(sg["input_faults"]) == _without_stale(sr["input_faults"])
    assert _without_stale(sg["watchdog_faults"]) == _without_stale(sr["watchdog_faults"])
    assert sg["unanswered_states"] == sr["unanswered_states"]
    return got, ref


def test_an_inconsistent_superseded_state_is_bad_input_not_a_deadline_miss():
    """State 10 jumps (inconsistent with 9, in range) and is superseded by 11 in one read: it
    is counted inconsistent and left unanswered (bad input), not answered with the passive
    FALLBACK_DEADLINE_MISS; 11 after it is judged as after a solved inconsistent state (no
    previous valid state: answered, recovering)."""
    (s, recs), (_, ref) = _judged_alike("inconsistent-superseded", (10, 11), {10})
    assert s["input_faults"].get("inconsistent") == 1, s["input_faults"]
    assert s["stale_skipped"] == 0 and s["stale_answered"] == 0
    assert 10 not in recs and s["unanswered_states"] == 1
    assert recs[11]["mode"].name == ref[11]["mode"].name == "FALLBACK_RECOVERING"
    assert "FALLBACK_DEADLINE_MISS" not in s["commands"], s["commands"]


def test_the_state_after_a_clean_superseded_one_is_checked_against_it():
    """State 10 (clean) superseded by 11, which jumps: 10 is skipped and answered at once with
    the passive deadline-miss fallback, and it is 11's previous state, so 11 is inconsistent
    (unanswered), as when both are solved."""
    (s, recs), (_, ref) = _judged_alike("clean-superseded", (10, 11), {11})
    assert s["input_faults"] == {"stale": 1, "inconsistent": 1}, s["input_faults"]
    assert s["stale_superseded"] == s["stale_answered"] == 1
    assert recs[10]["mode"].name == "FALLBACK_DEADLINE_MISS" and recs[10]["reason"] == \
        "superseded"
    assert 11 not in recs and 11 not in ref and s["unanswered_states"] == 1


def test_a_clean_superseded_state_passes_its_consistency_check():
    """The control: 10 and 11 both clean, 10 superseded: no content fault, both answered."""
    (s, recs), _ = _judged_alike("clean-pair", (10, 11), set())
    assert s["input_faults"] == {"stale": 1}, s["input_faults"]
    assert {10, 11} <= set(recs) and s["unanswered_states"] == 0
    assert np.isfinite(recs[11]["forces"]).all()

"""controller/realtime.py: the solver's priority under the loop's (the one home of the rule)."""

from __future__ import annotations

import pytest

from controller.daemon.config import load_config
from controller.daemon.main import worker_spec
from controller.realtime import (
    CONTENTION_CANARY_PRIORITY,
    FAULTS_PRIORITY,
    LOOP_PRIORITY,
    PLANT_PRIORITY,
    RECORDER_PRIORITY,
    SOFTIRQ_PRIORITY,
    SOLVER_PRIORITY,
    STALL_CANARY_PRIORITY,
    solver_priority,
)


@pytest.mark.parametrize("loop,solver", [(50, 49), (99, 98), (2, 1), (1, 1)])
def test_the_solver_runs_one_below_the_loop_and_at_least_at_1(loop, solver):
    assert solver_priority(loop) == solver


def test_the_ladder_places_the_solver_between_the_loop_and_the_recorder():
    assert SOLVER_PRIORITY == solver_priority(LOOP_PRIORITY)
    assert LOOP_PRIORITY > SOLVER_PRIORITY > RECORDER_PRIORITY


def test_the_ladder_orders_the_watchers_above_what_they_watch():
    """The stall canary above everything; the wire (softirq, plant, proxy) above the daemon;
    the contention canary right above the daemon's loop and below all of the rig, so it sees
    every CPU the rig takes from the daemon and none the daemon takes itself."""
    assert (STALL_CANARY_PRIORITY > SOFTIRQ_PRIORITY > PLANT_PRIORITY > FAULTS_PRIORITY
            > CONTENTION_CANARY_PRIORITY > LOOP_PRIORITY)
    assert CONTENTION_CANARY_PRIORITY == LOOP_PRIORITY + 1


@pytest.mark.parametrize("fifo,priority,want", [(True, 50, 49), (True, 1, 1), (True, 80, 79),
                                                (False, 50, None)])
def test_the_daemon_gives_its_solver_that_priority(fifo, priority, want):
    cfg = load_config(None, {"realtime": {"sched_fifo": fifo, "priority": priority}})
    assert worker_spec(cfg).sched_priority == want

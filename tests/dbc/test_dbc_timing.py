"""dbc/timing.py: the wire's timing contract and the two loop timings."""

from __future__ import annotations

import pytest

from controller.daemon.config import ConfigError, TimingConfig, load_config
from dbc.timing import (
    ACTUATION_DELAY,
    CYCLE,
    DEADLINE,
    DEFAULT_TIMING,
    FAST_TIMING,
    THESIS_TIMING,
    LoopTiming,
)


def test_the_daemons_timing_defaults_are_the_wires():
    t = TimingConfig()
    assert (t.period, t.actuation_delay, t.deadline) == (CYCLE, ACTUATION_DELAY, DEADLINE)
    assert DEFAULT_TIMING.section() == {"actuation_delay": t.actuation_delay,
                                        "deadline": t.deadline}


def test_the_thesis_timing_is_a_whole_period_and_the_daemon_accepts_it():
    assert THESIS_TIMING.actuation_delay == CYCLE  # tau_c = Ts (Appendix B)
    cfg = load_config(None, {"timing": THESIS_TIMING.section()})
    assert (cfg.timing.actuation_delay, cfg.timing.deadline) == (0.005, 0.004)


def test_a_deadline_after_the_actuation_instant_stops_start_up():
    """The section() keys are the daemon's: a timing whose command would be sent after it
    acts is refused by the daemon's config check, naming the keys."""
    late = LoopTiming(actuation_delay=0.0025, deadline=0.003)
    with pytest.raises(ConfigError, match="deadline"):
        load_config(None, {"timing": late.section()})


def test_the_fast_timing_is_half_a_period_and_the_daemon_accepts_it():
    assert FAST_TIMING.actuation_delay == CYCLE / 2 and FAST_TIMING.deadline < CYCLE / 2
    cfg = load_config(None, {"timing": FAST_TIMING.section()})
    assert (cfg.timing.actuation_delay, cfg.timing.deadline) == (0.0025, 0.002)

"""controller.executor inline (controller/daemon/worker/inline.py InlineWorker): the passive law
called in the loop thread, no solver process. Same contract on the bus as the other executors:
every command passive and matched one-to-one, ACTIVE-mode answers are the controller's (mode
PASSIVE)."""

from __future__ import annotations

import numpy as np
import pytest

from controller.daemon.config import ConfigError, load_config, resolved_executor
from tests.controller.daemon_bus import PARAMS, run_daemon
from tests.controller.test_daemon_bus import assert_all_passive, assert_answered_or_skipped_stale


def test_inline_passive_controller_on_the_bus():
    seen, summary, loop = run_daemon(200, controller="passive", executor="inline", factory=None)
    assert summary["executor"] == "inline" and summary["worker_restarts"] == 0
    matched = assert_all_passive(seen)
    assert_answered_or_skipped_stale(seen, summary, matched, 200)
    modes = [matched[k][1].mode.name for k in sorted(matched)]
    assert modes.count("PASSIVE") >= 100, modes  # the controller's own answers after recovery
    # the passive controller's answer is -c v saturated into the region: independent check of
    # one answer against the region bounds of the state it answers (DBC step 16 N)
    v_of = {k: v for k, _, v in seen.states}
    k = next(k for k in sorted(matched) if matched[k][1].mode.name == "PASSIVE")
    f = np.asarray(matched[k][1].forces)
    assert np.all(f * v_of[k] <= 0.0)
    # a deadline fallback only where the cycle really was late (a loaded machine made the loop
    # pick the state up near its deadline): the inline answer came after it and was discarded
    late = [r for r in seen.records if r["reason"] == "deadline"]
    assert all(r["t_sent"] > r["deadline"] for r in late), late
    assert summary["late_answers_discarded"] == len(late) <= 0.1 * len(matched)
    assert PARAMS.dampers.f_max >= np.max(np.abs(f))


def test_inline_only_for_bounded_laws_without_injections():
    def cfg(**controller_and_testing):
        c = {k: v for k, v in controller_and_testing.items() if k in ("name",)}
        t = {k: v for k, v in controller_and_testing.items() if k != "name"}
        return load_config(None, {"controller": {"executor": "inline", **c}, "testing": t})

    assert resolved_executor(cfg(name="passive")) == "inline"
    assert resolved_executor(cfg(name="constant")) == "inline"
    with pytest.raises(ConfigError, match="executor inline.*'mpc'"):
        cfg(name="mpc")
    with pytest.raises(ConfigError, match="testing.block_seqs"):
        cfg(name="passive", block_seqs=[3])
    with pytest.raises(ConfigError, match="testing.factory"):
        cfg(name="passive", factory="m:f")
    # auto never picks inline (the solver isolation stays the default)
    assert resolved_executor(load_config(None, {"controller": {"name": "passive",
                                                               "executor": "auto"}})) == "thread"

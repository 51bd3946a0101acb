"""The run loop's wake-up (controller/daemon/runloop.py wake_at): it waits for a frame until
its next duty, and a duty already past is no reason to wake. A latched FAULT kept the state
timeout of the last valid state as a duty long past: every wait was 0 s, a busy loop that at
SCHED_FIFO took the CPU from everything below the daemon (in the vcan rig it starved the plant
node and the test for minutes)."""

from __future__ import annotations

import pytest

from controller.daemon import watchdog as W
from controller.daemon.runloop import wake_at

M = W.Mode


@pytest.mark.parametrize("mode,next_failsafe,timeout_at,want", [
    (M.ACTIVE, None, 10.02, 10.02 + 1e-4),  # the state timeout ahead: wake for it
    (M.DEGRADED, None, 10.02, 10.02 + 1e-4),
    (M.INIT, None, 10.02, 10.02 + 1e-4),
    (M.ACTIVE, None, 10.5, 10.1),  # the status frame comes first
    (M.ACTIVE, None, 9.0, 10.1),  # the timeout already past: the tick at now dealt with it
    (M.FAULT, None, 9.0, 10.1),  # latched: it never times out from there
    (M.FAULT, None, 10.02, 10.1),
    (M.FAILSAFE, 10.005, 9.0, 10.005),  # the next fail-safe frame
    (M.FAILSAFE, 10.2, 10.02, 10.1),  # already timed out: only the frames' times
])
def test_wake_at_takes_the_next_duty_still_ahead(mode, next_failsafe, timeout_at, want):
    assert wake_at(10.0, mode, 10.1, next_failsafe, timeout_at) == pytest.approx(want, abs=1e-12)


def test_a_latched_daemon_waits_between_its_duties_instead_of_spinning():
    """A daemon latched in FAULT with no states: over 0.3 s its run loop reads the bus about
    once per period (at most a few hundred reads), not tens of thousands of 0 s polls."""
    import can

    from controller.daemon.config import load_config
    from controller.daemon.logs import JsonLog
    from controller.daemon.loop import ControlLoop
    from controller.daemon.main import worker_spec
    from controller.daemon.wire import DbcWire
    from controller.daemon.worker import make_worker
    from tests.controller.daemon_bus import PARAMS

    ch = "runloop-wake-latched"
    cfg = load_config(None, {"bus": {"interface": "virtual", "channel": ch},
                             "controller": {"name": "passive", "executor": "inline"},
                             "observability": {"metrics_port": 0, "systemd_notify": False},
                             "testing": {"max_seconds": 0.3}})
    bus = can.Bus(interface="virtual", channel=ch)
    worker = make_worker(cfg, worker_spec(cfg))
    worker.start()
    loop = ControlLoop(cfg, bus, DbcWire(), worker, PARAMS, JsonLog("error"))
    waits: list[float] = []
    recv = bus.recv

    def counting_recv(timeout=None):
        waits.append(timeout)
        return recv(timeout)

    bus.recv = counting_recv  # type: ignore[method-assign]
    loop.wd.on_own_id(0.0, "test")
    try:
        summary = loop.run()
    finally:
        bus.shutdown()
    assert summary["mode"] == "FAULT"
    assert len(waits) < 300, f"{len(waits)} bus reads in 0.3 s (a busy loop)"
    assert sum(1 for w in waits if w == 0.0) < 100

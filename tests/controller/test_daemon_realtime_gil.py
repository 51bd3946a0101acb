"""The GIL's hand-over to the control loop at SCHED_FIFO (controller/daemon/runloop.py
_helpers_realtime): the logger thread, started before the loop took its priority, runs at the
loop's priority for the run, and the interpreter's switch interval is GIL_SWITCH_INTERVAL; both
are back as before afterwards. Without SCHED_FIFO nothing changes."""

from __future__ import annotations

import os
import socket
import sys
import threading
import time
from dataclasses import replace

import pytest

from controller.realtime import GIL_SWITCH_INTERVAL, RESET_ON_FORK, fifo_permitted


def _run_loop(fifo: bool) -> tuple[dict, dict]:
    """A 0.3 s inline passive loop on a virtual bus (its own thread) with its metrics server
    on a loopback port: what the logger's and the metrics server's thread policy and the
    switch interval were during the run and after it."""
    import can

    from controller.daemon.config import load_config
    from controller.daemon.logs import JsonLog
    from controller.daemon.loop import ControlLoop
    from controller.daemon.main import start_metrics, worker_spec
    from controller.daemon.wire import DbcWire
    from controller.daemon.worker import make_worker
    from tests.controller.daemon_bus import PARAMS

    ch = f"gil-handover-{fifo}"
    cfg = load_config(None, {"bus": {"interface": "virtual", "channel": ch},
                             "controller": {"name": "passive", "executor": "inline"},
                             "observability": {"metrics_port": 0, "systemd_notify": False},
                             "realtime": {"sched_fifo": fifo},
                             "testing": {"max_seconds": 0.3}})
    bus = can.Bus(interface="virtual", channel=ch)
    worker = make_worker(cfg, worker_spec(cfg))
    worker.start()
    log = JsonLog("error")
    loop = ControlLoop(cfg, bus, DbcWire(), worker, PARAMS, log)
    tid = log.native_id
    assert tid is not None
    server = start_metrics(replace(cfg, observability=replace(
        cfg.observability, metrics_host="127.0.0.1", metrics_port=_free_port())), loop)
    (http_tid,) = loop.helper_tids

    def state() -> dict:
        return {"policy": os.sched_getscheduler(tid) & ~RESET_ON_FORK,
                "priority": os.sched_getparam(tid).sched_priority,
                "http": (os.sched_getscheduler(http_tid) & ~RESET_ON_FORK,
                         os.sched_getparam(http_tid).sched_priority),
                "switch": sys.getswitchinterval()}

    th = threading.Thread(target=loop.run)
    th.start()
    time.sleep(0.15)
    during = state()
    th.join(10)
    assert not th.is_alive()
    after = state()  # (the logger thread lives on until closed)
    server.shutdown()
    bus.shutdown()
    log.close()
    return during, after


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_the_logger_thread_runs_at_the_loop_priority_and_the_gil_switches_fast():
    if not fifo_permitted():
        pytest.skip("SCHED_FIFO not permitted here (needs root or CAP_SYS_NICE)")
    from controller.realtime import LOOP_PRIORITY

    before = sys.getswitchinterval()
    during, after = _run_loop(True)
    assert (during["policy"], during["priority"]) == (os.SCHED_FIFO, LOOP_PRIORITY)
    assert during["http"] == (os.SCHED_FIFO, LOOP_PRIORITY)
    assert during["switch"] == pytest.approx(min(before, GIL_SWITCH_INTERVAL), rel=1e-6)
    assert after == {"policy": os.SCHED_OTHER, "priority": 0, "http": (os.SCHED_OTHER, 0),
                     "switch": before}


def test_without_sched_fifo_the_logger_and_the_switch_interval_stay_as_they_are():
    before = sys.getswitchinterval()
    during, after = _run_loop(False)
    assert during == after == {"policy": os.SCHED_OTHER, "priority": 0,
                               "http": (os.SCHED_OTHER, 0), "switch": before}

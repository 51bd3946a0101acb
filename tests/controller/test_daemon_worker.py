"""controller/daemon/worker/process.py (SolverWorker): restarting a hung solver process must not
stall the loop."""

from __future__ import annotations

import os
import time

from controller.daemon.config import load_config
from controller.daemon.main import worker_spec
from controller.daemon.worker import SolverWorker


class _SlowToDie:
    """A process handle whose reaping takes ``exit_s`` after SIGKILL (a process that is
    slow to exit, as inside User-Mode Linux)."""

    def __init__(self, exit_s: float) -> None:
        self.exit_s, self.t_kill = exit_s, None
        self.pid = 12345

    def kill(self) -> None:
        self.t_kill = time.monotonic()

    def is_alive(self) -> bool:
        return self.t_kill is None or time.monotonic() - self.t_kill < self.exit_s

    def join(self, timeout: float | None = None) -> None:
        if self.t_kill is not None:
            time.sleep(max(0.0, min(timeout or 1e9, self.exit_s - (time.monotonic()
                                                                   - self.t_kill))))


def _worker() -> SolverWorker:
    cfg = load_config(None, {"controller": {"name": "passive", "executor": "process"}})
    return SolverWorker(worker_spec(cfg))


def test_restart_kills_without_waiting_for_the_exit_and_reaps_later(monkeypatch):
    w = _worker()
    old = _SlowToDie(0.3)
    w._proc = old
    started = []
    monkeypatch.setattr(w, "start", lambda wait=None: started.append(wait))
    t0 = time.monotonic()
    w.restart()
    assert time.monotonic() - t0 < 0.05  # the old code joined the killed process for 1 s
    assert old.t_kill is not None and started == [None] and w.restarts == 1
    assert w.reap() == 1  # still exiting: kept
    time.sleep(0.35)
    assert w.reap() == 0  # exited: reaped, forgotten
    # a plain kill (shutdown) still waits for the exit
    slow = _SlowToDie(0.2)
    w._proc = slow
    t0 = time.monotonic()
    w.kill()
    assert time.monotonic() - t0 >= 0.15


def test_restart_of_a_real_solver_process_reaps_the_old_one():
    w = _worker()
    w.start(wait=60)
    old_pid = w.pid
    w.restart()
    assert w.pid != old_pid
    deadline = time.monotonic() + 20
    while not w.poll_ready(0.1):
        assert time.monotonic() < deadline, "new solver process not ready"
    while w.reap() and time.monotonic() < deadline:
        time.sleep(0.01)
    assert w.reap() == 0
    # reaped: no zombie left with the old pid
    assert not os.path.exists(f"/proc/{old_pid}") or "zombie" not in open(
        f"/proc/{old_pid}/status").read().lower()
    w.stop()


def _in_thread(fn):
    import threading

    out: dict = {}

    def run():
        try:
            out["value"] = fn()
        except BaseException as exc:  # noqa: BLE001 - re-raised in the test's thread
            out["error"] = exc

    th = threading.Thread(target=run)
    th.start()
    th.join(30)
    if "error" in out:
        raise out["error"]
    return out["value"]


def test_a_process_started_from_the_realtime_loop_thread_begins_at_normal_priority():
    """The loop thread's SCHED_FIFO carries reset-on-fork: a solver process restarted from it
    does not build its controller at the loop's priority (inside UML that starved the loop for
    ~1 s per restart); worker.normal_priority drops a real-time policy in any case."""
    import subprocess

    import pytest

    from controller.daemon.loop import setup_realtime
    from controller.daemon.worker import normal_priority

    cfg = load_config(None, {"realtime": {"sched_fifo": True, "priority": 10}})

    def check():
        rep = setup_realtime(cfg)
        if not rep.sched_fifo:
            return None
        mine = os.sched_getscheduler(0)
        child = subprocess.Popen(["sleep", "2"])
        try:
            theirs = os.sched_getscheduler(child.pid)
        finally:
            child.kill()
            child.wait()
        normal_priority()
        return mine, theirs, os.sched_getscheduler(0)

    res = _in_thread(check)
    if res is None:
        pytest.skip("SCHED_FIFO not permitted here")
    mine, theirs, after = res
    assert mine & ~getattr(os, "SCHED_RESET_ON_FORK", 0) == os.SCHED_FIFO
    assert theirs == os.SCHED_OTHER
    assert after == os.SCHED_OTHER

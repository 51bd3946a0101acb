"""hil/stall_canary.py: a stopped machine shows as a late canary; the verdict rule."""

from __future__ import annotations

import json
import os
import signal
import time

from hil.stall_canary import STALL_MAX_S, CanaryReport, StallCanary


def test_a_stopped_canary_reports_the_stop_at_its_time(tmp_path):
    """SIGSTOP the canary for 120 ms (what a host that does not run the guest does to every
    task in it): it reports one wake-up at least ~110 ms late (period 1 ms) at that wall time,
    and the window around the stop counts as a machine stall."""
    with StallCanary(tmp_path / "c.json") as c:
        time.sleep(0.3)
        assert c.proc is not None
        t_stop = time.time()
        os.kill(c.proc.pid, signal.SIGSTOP)
        time.sleep(0.12)
        os.kill(c.proc.pid, signal.SIGCONT)
        time.sleep(0.3)
    r = c.report
    assert r is not None and r.wakeups > 50
    near = r.stalls(t_stop, t_stop + 0.5)
    assert near and max(ms for _, ms in near) > 110.0, r.describe()
    assert r.late_max_ms > 110.0
    assert r.machine_stalled(t_stop - 0.1, t_stop + 0.5)
    assert "late" in r.describe()


def _report(late: list[tuple[float, float]], t0: float = 100.0, t1: float = 110.0):
    return CanaryReport(True, t0, t1, 2000, max((ms for _, ms in late), default=0.0),
                        sum(ms for _, ms in late), late)


def test_machine_stall_rule_one_long_or_many_short_late_wakeups():
    assert not _report([]).machine_stalled()
    assert not _report([(101.0, 3.0), (105.0, 4.0)]).machine_stalled()  # 7 ms of 10 s
    assert _report([(101.0, STALL_MAX_S * 1e3)]).machine_stalled()
    many = [(100.0 + 0.1 * i, 3.0) for i in range(40)]  # 120 ms lost in 10 s: > 1 %
    assert _report(many).machine_stalled()
    # a window that does not hold the stall
    r = _report([(101.0, 50.0)])
    assert r.machine_stalled(100.5, 101.5) and not r.machine_stalled(102.0, 110.0)


def test_a_late_deadline_is_explained_only_by_a_stop_inside_its_window():
    """explains(t0, t1, excess): the stop time inside [t0, t1] (each late wake-up at t, late
    by L, stands for [t - L, t]) covers the excess less one canary period; computed here by
    hand for a 6 ms stop ending at 101.0 s."""
    r = _report([(101.0, 6.0)])
    assert r.period_s == 0.001
    assert abs(r.stopped_s(100.0, 102.0) - 0.006) < 1e-9
    assert abs(r.stopped_s(100.997, 102.0) - 0.003) < 1e-9  # the stop's last 3 ms
    assert r.stopped_s(101.001, 102.0) == 0.0  # after the stop
    assert r.explains(100.99, 101.02, 0.006)  # a 6 ms excess in a window holding the stop
    assert r.explains(100.99, 101.02, 0.0069)  # within the period the canary cannot see
    assert not r.explains(100.99, 101.02, 0.008)  # more than the stop
    assert not r.explains(101.5, 101.52, 0.002)  # a window without a stop
    assert not _report([]).explains(100.0, 110.0, 0.0015)


_SPINNER = """
import sys, time
from controller.realtime import set_fifo
assert set_fifo(int(sys.argv[1])) is None
print("ready", flush=True)
sys.stdin.readline()
for _ in range(5):
    t_end = time.monotonic() + 0.03
    while time.monotonic() < t_end:
        pass
    time.sleep(0.05)
"""


def _canary_beside_spinner(tmp_path, spinner_priority: int):
    """The contention canary, the stall canary and a SCHED_FIFO task at ``spinner_priority``
    that takes the CPU for 30 ms five times, all pinned to one CPU: the two canaries' reports
    and the spinner's wall window."""
    import subprocess
    import sys

    from hil.stall_canary import contention_canary

    cpu = max(os.sched_getaffinity(0))
    before = os.sched_getaffinity(0)
    os.sched_setaffinity(0, {cpu})  # the children inherit the one CPU
    try:
        spin = subprocess.Popen([sys.executable, "-c", _SPINNER, str(spinner_priority)],
                                stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
        assert spin.stdout is not None and spin.stdin is not None
        assert spin.stdout.readline().strip() == "ready"
        with StallCanary(tmp_path / "m.json") as m, contention_canary(tmp_path / "c.json") as c:
            time.sleep(0.1)
            t0 = time.time()
            spin.stdin.write("go\n")
            spin.stdin.flush()
            assert spin.wait(10) == 0
            t1 = time.time()
            time.sleep(0.05)
    finally:
        os.sched_setaffinity(0, before)
    assert c.report is not None and c.report.sched_fifo and m.report is not None
    return c.report, m.report, t0, t1


def test_the_contention_canary_sees_what_runs_above_the_daemon_and_not_below(tmp_path):
    """Pinned to one CPU: a task above the daemon's loop (the plant's priority) that takes the
    CPU 5 x 30 ms shows as ~150 ms the contention canary lost; the same task at the loop's own
    priority (the daemon or its solver busy) costs it nothing beyond what the stall canary saw
    the machine itself lose meanwhile. Needs SCHED_FIFO."""
    import pytest

    from controller.realtime import LOOP_PRIORITY, PLANT_PRIORITY, fifo_permitted

    if not fifo_permitted():
        pytest.skip("SCHED_FIFO not permitted here (needs root or CAP_SYS_NICE)")
    above, machine, t0, t1 = _canary_beside_spinner(tmp_path, PLANT_PRIORITY)
    lost = above.stopped_s(t0, t1)
    assert 0.12 <= lost <= 0.18 + machine.stopped_s(t0, t1), (lost, above.describe())
    assert above.explains(t0, t1, 0.12) and above.machine_stalled(t0, t1)
    below, machine, t0, t1 = _canary_beside_spinner(tmp_path, LOOP_PRIORITY)
    assert below.stopped_s(t0, t1) < 0.005 + machine.stopped_s(t0, t1), below.describe()


def test_the_lost_time_of_many_windows_at_once_equals_one_at_a_time():
    """stopped_each_s over random windows against stopped_s window by window (an independent
    loop over every late wake-up)."""
    import numpy as np

    rng = np.random.default_rng(3)
    late = [(100.0 + float(t), float(ms)) for t, ms in
            zip(np.sort(rng.uniform(0, 10, 400)), rng.uniform(0.5, 30, 400), strict=True)]
    r = _report(late)
    t0 = rng.uniform(99.9, 110.1, 300)
    t1 = t0 + rng.uniform(0.0, 0.05, 300)
    want = np.array([r.stopped_s(a, b) for a, b in zip(t0, t1, strict=True)])
    np.testing.assert_allclose(r.stopped_each_s(t0, t1), want, rtol=0, atol=1e-12)
    assert (want > 0).sum() > 50  # the windows do meet the stops
    np.testing.assert_array_equal(_report([]).stopped_each_s(t0, t1), 0.0)


def test_both_canaries_run_at_their_priorities(tmp_path):
    """Canaries: the stall canary at the top of the ladder, the contention canary one above the
    daemon's loop, each writing its report."""
    from controller.realtime import CONTENTION_CANARY_PRIORITY, STALL_CANARY_PRIORITY
    from hil.stall_canary import Canaries

    with Canaries(tmp_path) as c:
        time.sleep(0.2)
    assert c.machine is not None and c.daemon is not None
    assert c.machine.wakeups > 50 and c.daemon.wakeups > 50

    assert json.loads((tmp_path / "canary.json").read_text())["priority"] == \
        STALL_CANARY_PRIORITY
    assert json.loads((tmp_path / "contention.json").read_text())["priority"] == \
        CONTENTION_CANARY_PRIORITY


def test_the_load_canary_sees_a_busy_machine_that_the_stall_canary_cannot(tmp_path):
    """Pinned to one CPU beside two busy SCHED_OTHER processes (a busy machine, nothing
    stopped): the load canary, at that class itself, is late for a share of the time; the stall
    canary at SCHED_FIFO is not (where permitted)."""
    import subprocess
    import sys

    from controller.realtime import fifo_permitted
    from hil.stall_canary import load_canary

    cpu = max(os.sched_getaffinity(0))
    before = os.sched_getaffinity(0)
    os.sched_setaffinity(0, {cpu})  # the children inherit the one CPU
    spin = "import time\nt = time.monotonic() + 1.0\nwhile time.monotonic() < t: pass\n"
    try:
        with load_canary(tmp_path / "l.json") as load, StallCanary(tmp_path / "m.json") as m:
            time.sleep(0.1)
            t0 = time.time()
            busy = [subprocess.Popen([sys.executable, "-c", spin]) for _ in range(2)]
            for b in busy:
                assert b.wait(20) == 0
            t1 = time.time()
    finally:
        os.sched_setaffinity(0, before)
    assert load.report is not None and not load.report.sched_fifo
    assert json.loads((tmp_path / "l.json").read_text())["priority"] == 0
    assert load.report.machine_stalled(t0, t1), load.report.describe()
    assert load.report.describe().startswith("load canary (SCHED_OTHER, ")
    if fifo_permitted():
        assert m.report is not None and m.report.sched_fifo
        assert load.report.stopped_s(t0, t1) > 5 * m.report.stopped_s(t0, t1) + 0.01

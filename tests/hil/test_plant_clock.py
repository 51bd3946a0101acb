"""hil/plant_clock.py on a hand-driven clock (deterministic: no real sleeping): the instants'
deadlines, lateness and overruns, the slip after a stall, the gap between states, the busy
accounting."""

from __future__ import annotations

import pytest

from hil.plant_clock import NodeClock

TS = 0.005


class FakeTime:
    """monotonic / sleep / thread_time driven by the test."""

    def __init__(self) -> None:
        self.t = 100.0
        self.cpu = 1.0
        self.slept: list[float] = []

    def monotonic(self) -> float:
        return self.t

    def sleep(self, dt: float) -> None:
        self.slept.append(dt)
        self.t += dt

    def thread_time(self) -> float:
        return self.cpu


def clock(slip_after=None, ring_size=16) -> tuple[NodeClock, FakeTime]:
    ft = FakeTime()
    c = NodeClock(TS, slip_after, monotonic=ft.monotonic, sleep=ft.sleep,
                  thread_time=ft.thread_time, ring_size=ring_size)
    c.start(0.05)
    return c, ft


def test_an_early_instant_sleeps_to_its_absolute_deadline():
    c, ft = clock()
    inst = c.reach(0.0)
    assert inst.due == pytest.approx(100.05) and inst.slept == pytest.approx(0.05)
    assert ft.t == pytest.approx(100.05)
    ft.t += 0.001  # work of the cycle
    inst = c.reach(TS)  # no drift: T0 + t, not "now + Ts"
    assert inst.due == pytest.approx(100.055) and inst.slept == pytest.approx(0.004)
    assert c.overruns == 0 and c.max_lateness == 0.0


def test_lateness_counts_and_an_overrun_is_more_than_half_a_period():
    c, ft = clock()
    ft.t = 100.05 + 0.002  # 2 ms late: lateness, no overrun
    inst = c.reach(0.0)
    assert inst.slept == 0.0 and inst.due == pytest.approx(100.05)
    assert c.overruns == 0 and c.max_lateness == pytest.approx(0.002)
    ft.t = 100.055 + 0.003  # 3 ms late: an overrun
    c.reach(TS)
    assert c.overruns == 1 and c.max_lateness == pytest.approx(0.003)
    assert ft.slept == [] and c.clock_slips == 0 and c.t0_wall == pytest.approx(100.05)


def test_without_slip_the_deadlines_stay_and_the_node_catches_up():
    c, ft = clock()
    ft.t = 100.05 + 0.040  # a 40 ms stall
    c.reach(0.0)
    due = [c.reach(n * TS).due for n in range(1, 8)]  # the 7 instants due in the stall
    assert due == pytest.approx([100.05 + n * TS for n in range(1, 8)])
    assert ft.slept == []  # all already due: sent back to back (a burst)


def test_a_stall_longer_than_slip_after_rebases_the_clock():
    c, ft = clock(slip_after=0.005)
    ft.t = 100.05 + 0.040
    inst = c.reach(0.0)
    assert inst.due == pytest.approx(100.09) and inst.slept == 0.0
    assert c.clock_slips == 1 and c.slip_s == pytest.approx(0.040)
    assert c.t0_wall == pytest.approx(100.09)
    nxt = c.reach(TS)  # the normal cadence from the new T0
    assert nxt.due == pytest.approx(100.095) and nxt.slept == pytest.approx(TS)
    ft.t += 0.004  # late, but not beyond slip_after: no slip
    c.reach(2 * TS)
    assert c.clock_slips == 1


def test_the_state_gap_is_kept_from_the_previous_send():
    c, ft = clock()
    assert c.keep_gap(0.001) == 0.0  # nothing sent yet
    c.mark_send()
    ft.t += 0.0004
    assert c.keep_gap(0.001) == pytest.approx(0.0006) and ft.slept == [pytest.approx(0.0006)]
    c.mark_send()
    ft.t += 0.002
    assert c.keep_gap(0.001) == 0.0


def test_busy_time_excludes_the_wait_and_cpu_is_the_threads():
    c, ft = clock()
    c.account(0.0)  # the first instant: nothing to compare with yet
    assert len(c.busy) == 0
    ft.t += 0.003
    ft.cpu += 0.0008
    c.account(0.002)
    assert c.busy.values().tolist() == pytest.approx([0.001])
    assert c.busy_cpu.values().tolist() == pytest.approx([0.0008])


def test_send_lateness_is_from_the_deadline_in_wall_time():
    c, _ = clock()
    c.note_send(c.wall_offset + 100.0503, 100.05)
    # (wall time near 1.7e9 s: a double resolves it to ~0.2 us)
    assert c.send_lateness.values().tolist() == pytest.approx([0.0003], abs=1e-6)


def test_the_rings_keep_the_newest_cycles():
    c, ft = clock(ring_size=4)
    for _ in range(10):
        ft.t += 0.001
        c.account(0.0)
    assert len(c.busy) == 4 and len(c.busy_cpu) == 4

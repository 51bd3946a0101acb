"""The plant node's wall clock (hil/plant_node.py): the realtime deadlines of the control
instants (instant n at T0 + t_n, absolute, no drift), the clock slip after a stall
(``slip_after``), the gap kept between two states (``min_state_gap``), and the node's timing
statistics: lateness, overruns, and per control cycle the busy time (wall and thread CPU,
waiting excluded) and the state's send lateness, kept in rings (bounded memory on long runs).

Clock reads are few: each is a syscall of ~21 us inside User-Mode Linux. ``monotonic``,
``sleep`` and ``thread_time`` can be given (tests drive the clock by hand)."""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass

from controller.ring import Ring

# Cycles kept by the timing rings (busy, busy_cpu, send_lateness): 2^18, 22 min at 5 ms.
TIMING_RING = 1 << 18


@dataclass(frozen=True)
class Instant:
    """A realtime instant reached: its wall deadline (monotonic s, after any slip) and the
    wall s slept to reach it."""

    due: float
    slept: float


class NodeClock:
    """T0, the instants' deadlines and the timing statistics of one node run."""

    def __init__(self, period: float, slip_after: float | None = None,
                 monotonic: Callable[[], float] = time.monotonic,
                 sleep: Callable[[float], None] = time.sleep,
                 thread_time: Callable[[], float] = time.thread_time,
                 ring_size: int = TIMING_RING) -> None:
        self.period, self.slip_after = period, slip_after
        self.monotonic, self.sleep, self.thread_time = monotonic, sleep, thread_time
        self.t0_wall = 0.0  # monotonic s of t = 0
        self.wall_offset = 0.0  # s, time.time() - time.monotonic() at the start
        self.overruns = 0  # instants reached more than half a period after their deadline
        self.clock_slips = 0  # instants that re-based the clock (slip_after)
        self.slip_s = 0.0  # s, total wall time the plant's clock slipped
        self.max_lateness = 0.0  # s, worst wall lateness of an instant
        self.t_prev_send = -math.inf  # monotonic s after the previous state's send
        # wall s of work per control cycle (integration since the previous instant + this
        # instant's bus work, waiting excluded): what the node needs of the period Ts; the
        # same in CPU time of the node's thread (no preemption); realtime: s from an instant's
        # deadline to its state on the bus (the jitter of the state stream the controller sees)
        self.busy = Ring(ring_size)
        self.busy_cpu = Ring(ring_size)
        self.send_lateness = Ring(ring_size)
        self.t_exit: float | None = None  # monotonic s the previous instant ended
        self.c_exit = 0.0  # thread CPU s the previous instant ended

    def start(self, delay: float) -> None:
        """t = 0 of the run: ``delay`` s from now."""
        self.wall_offset = time.time() - time.monotonic()
        self.t0_wall = self.monotonic() + delay

    def reach(self, t_sim: float) -> Instant:
        """Realtime: sleep until the deadline of simulated time t_sim. An instant reached
        late counts as lateness (an overrun past half a period); later than ``slip_after``
        it re-bases the clock instead (T0 moves by the lateness): after a stall the node
        sends one late state and continues at the normal cadence rather than burst the
        missed instants' states."""
        due = self.t0_wall + t_sim
        late = self.monotonic() - due
        if late <= 0.0:
            self.sleep(-late)
            return Instant(due, -late)
        self.overruns += late > 0.5 * self.period
        if late > self.max_lateness:
            self.max_lateness = late
        if self.slip_after is not None and late > self.slip_after:
            self.t0_wall += late
            due += late
            self.clock_slips += 1
            self.slip_s += late
        return Instant(due, 0.0)

    def keep_gap(self, gap_min: float) -> float:
        """Never two states closer than ``gap_min`` s: sleep out the rest of the gap since the
        previous send. A late instant (not late enough to slip) followed at once by the next
        one leaves the controller no moment to read the first (a plant above the controller's
        priority would otherwise send both before it runs; the controller then skips the older
        as superseded). Returns the s slept."""
        gap = self.monotonic() - self.t_prev_send
        if gap >= gap_min:
            return 0.0
        self.sleep(gap_min - gap)
        return gap_min - gap

    def mark_send(self) -> None:
        """A state went out now (the start of the next gap)."""
        self.t_prev_send = self.monotonic()

    def note_send(self, t_sent: float, due: float) -> None:
        """State sent at wall time t_sent (time.time()) for the deadline due (monotonic)."""
        self.send_lateness.append(t_sent - self.wall_offset - due)

    def account(self, waited: float) -> None:
        """The end of an instant: the cycle's work since the previous instant's end, the
        ``waited`` s excluded (wall), and its thread CPU time."""
        t_b = self.monotonic()
        c_b = self.thread_time()
        if self.t_exit is not None:
            self.busy.append((t_b - self.t_exit) - waited)
            self.busy_cpu.append(c_b - self.c_exit)
        self.t_exit, self.c_exit = t_b, c_b

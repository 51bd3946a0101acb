"""A machine-stall canary: tells a stall of the whole machine from a slow controller.

A tiny process at the top SCHED_FIFO priority (``STALL_CANARY_PRIORITY`` of the ladder in
:mod:`controller.realtime`: above the rig's tasks and the softirq threads that ``truck-hil
vcan-run`` sets up in UML) wakes every ``period`` on an absolute
schedule and records how late each wake-up was. It needs almost no CPU, so on a healthy machine
it is never late by more than a scheduler tick; if it is late by milliseconds, nothing below it
could run either: the machine (a User-Mode Linux guest that its host did not run, a VM whose
vCPU was stolen) stopped. The rig's timing checks use it to name the cause of a failure: a
timing bound missed while the canary saw the machine stop is the machine's; missed while it did
not, the rig's own (a real failure).

The same process one step above the daemon's control loop (:func:`contention_canary`,
``CONTENTION_CANARY_PRIORITY``) is late whenever anything above the daemon holds the CPU: a
stopped machine, and also the rig's own higher-priority work (the plant node, the fault proxy,
the softirq delivering frames) on a machine with one CPU for all of them, which the stall canary
cannot see. It is never late because of the daemon or its solver, which run below it. The
checks of the daemon's own timing judge it against this canary: what the daemon lost to the
rest of the machine is not the daemon's lateness.

The same process at SCHED_OTHER (:func:`load_canary`, priority 0) also sees a busy machine:
it judges a rig that itself runs at SCHED_OTHER.

    python -m hil.stall_canary OUT.json [--period 0.002] [--priority N]

runs until SIGTERM / SIGINT, then writes its report to OUT.json (``StallCanary`` does this for
a ``with`` block). Lateness is wall time on CLOCK_MONOTONIC, reported in ms.
"""

from __future__ import annotations

import argparse
import json
import signal
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from controller.realtime import CONTENTION_CANARY_PRIORITY, STALL_CANARY_PRIORITY, set_fifo

PERIOD_S = 0.001  # s between wake-ups: a stop of the machine longer than this is seen; two
# syscalls each, ~2 % of UML's one CPU pinned on its host CPU (11 us each, hil/uml_host.py)
PRIORITY = STALL_CANARY_PRIORITY  # SCHED_FIFO, above the rig and the softirq threads
REPORT_LATE_S = 0.0005  # s: wake-ups later than this are listed (time, lateness); UML's own
# wake-up lateness on a quiet host is p99 0.25 ms, max 0.4 ms
MAX_LISTED = 50000
# a machine stall: one wake-up this late, or this fraction of the window lost in late ones
STALL_MAX_S = 0.010
STALL_FRACTION = 0.01


def main(argv: list[str] | None = None) -> int:  # pragma: no cover - runs as its own process
    ap = argparse.ArgumentParser(prog="python -m hil.stall_canary")
    ap.add_argument("out", type=Path)
    ap.add_argument("--period", type=float, default=PERIOD_S)
    ap.add_argument("--priority", type=int, default=PRIORITY)
    a = ap.parse_args(argv)
    stop = []
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda *_: stop.append(1))
    fifo = a.priority > 0 and set_fifo(a.priority) is None  # 0: SCHED_OTHER (load_canary)
    t0 = time.monotonic()
    wall0 = time.time() - t0
    t_next = t0 + a.period
    now = t0
    n = 0
    late_max = 0.0
    late_sum = 0.0  # s lost in wake-ups later than REPORT_LATE_S
    listed: list[tuple[float, float]] = []
    print("ready", flush=True)
    while not stop:
        d = t_next - now  # (the previous wake-up's clock: one clock read per wake-up)
        if d > 0:
            time.sleep(d)
        now = time.monotonic()
        late = now - t_next
        n += 1
        if late > late_max:
            late_max = late
        if late > REPORT_LATE_S:
            late_sum += late
            if len(listed) < MAX_LISTED:
                listed.append((round(wall0 + now, 4), round(late * 1e3, 3)))
        t_next += a.period
        if now > t_next:  # re-base after a stall: one late wake-up, not a burst
            t_next = now + a.period
    t1 = time.monotonic()
    a.out.write_text(json.dumps({
        "period_s": a.period, "priority": a.priority, "sched_fifo": fifo,
        "wall_start": wall0 + t0, "wall_end": wall0 + t1, "wakeups": n,
        "late_max_ms": late_max * 1e3, "late_sum_ms": late_sum * 1e3,
        "late_over_ms": REPORT_LATE_S * 1e3, "late": listed}))
    return 0


@dataclass
class CanaryReport:
    """What the canary saw: its largest lateness, the time lost in late wake-ups, and each
    late wake-up as (wall time s, lateness ms)."""

    sched_fifo: bool
    wall_start: float
    wall_end: float
    wakeups: int
    late_max_ms: float
    late_sum_ms: float
    late: list[tuple[float, float]] = field(default_factory=list)
    period_s: float = PERIOD_S
    priority: int = PRIORITY  # 0: the load canary at SCHED_OTHER

    def stalls(self, t0: float = 0.0, t1: float = float("inf")) -> list[tuple[float, float]]:
        """Late wake-ups (wall s, ms) within [t0, t1]."""
        return [(t, ms) for t, ms in self.late if t0 <= t <= t1]

    def machine_stalled(self, t0: float | None = None, t1: float | None = None) -> bool:
        """The machine stopped within [t0, t1] (default: the canary's whole run): one wake-up
        later than STALL_MAX_S, or more than STALL_FRACTION of the window lost in late ones."""
        a = self.wall_start if t0 is None else t0
        b = self.wall_end if t1 is None else t1
        late = [ms for _, ms in self.stalls(a, b)]
        window_ms = max(b - a, 1e-9) * 1e3
        return bool(late) and (max(late) >= STALL_MAX_S * 1e3
                               or sum(late) >= STALL_FRACTION * window_ms)

    def stopped_s(self, t0: float, t1: float) -> float:
        """Seconds of [t0, t1] (wall s) in which the canary could not run: each listed late
        wake-up at t stands for a stop over [t - lateness, t]."""
        lost = 0.0
        for t, ms in self.late:
            a, b = max(t - ms * 1e-3, t0), min(t, t1)
            if b > a:
                lost += b - a
        return lost

    def stopped_each_s(self, t0: np.ndarray, t1: np.ndarray) -> np.ndarray:
        """:meth:`stopped_s` for many windows [t0[i], t1[i]] (wall s) at once."""
        t0, t1 = np.asarray(t0, dtype=float), np.asarray(t1, dtype=float)
        out = np.zeros(t0.shape)
        if not self.late:
            return out
        late = np.array(sorted(self.late), dtype=float)
        t, start = late[:, 0], late[:, 0] - late[:, 1] * 1e-3
        longest = float(late[:, 1].max()) * 1e-3
        lo = np.searchsorted(t, t0, side="left")
        hi = np.searchsorted(t, t1 + longest, side="right")
        for i in np.nonzero(hi > lo)[0]:
            a, b = lo[i], hi[i]
            overlap = np.minimum(t[a:b], t1[i]) - np.maximum(start[a:b], t0[i])
            out[i] = float(overlap[overlap > 0].sum())
        return out

    def explains(self, t0: float, t1: float, excess_s: float) -> bool:
        """True if the machine was stopped for at least ``excess_s`` (less one canary period,
        the longest stop it can miss) within [t0, t1]: a deadline missed by ``excess_s`` in that
        window would have been met without the stop."""
        return self.stopped_s(t0, t1) >= excess_s - self.period_s

    def describe(self) -> str:
        worst = sorted(self.late, key=lambda x: -x[1])[:3]
        what = "load canary (SCHED_OTHER" if self.priority == 0 else (
            f"stall canary (SCHED_FIFO {'yes' if self.sched_fifo else 'no'}")
        return (f"{what}, "
                f"{self.wakeups} wake-ups): latest {self.late_max_ms:.1f} ms, "
                f"{self.late_sum_ms:.0f} ms lost in {len(self.late)} late wake-ups, worst at "
                + ", ".join(f"{t:.2f} ({ms:.1f} ms)" for t, ms in worst))


class StallCanary:
    """Run the canary process for a ``with`` block; ``report`` is set on exit."""

    def __init__(self, out: Path, period: float = PERIOD_S, priority: int = PRIORITY) -> None:
        self.out = Path(out)
        self.cmd = [sys.executable, "-m", "hil.stall_canary", str(self.out), "--period",
                    str(period), "--priority", str(priority)]
        self.proc: subprocess.Popen | None = None
        self.report: CanaryReport | None = None

    def __enter__(self) -> StallCanary:
        self.proc = subprocess.Popen(self.cmd, stdout=subprocess.PIPE, text=True)
        assert self.proc.stdout is not None
        if self.proc.stdout.readline().strip() != "ready":
            self.proc.kill()
            raise RuntimeError(f"the stall canary did not start: {' '.join(self.cmd)}")
        return self

    def __exit__(self, *exc) -> None:
        assert self.proc is not None
        self.proc.send_signal(signal.SIGTERM)
        try:
            self.proc.wait(10)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait(5)
        if self.out.exists():
            d = json.loads(self.out.read_text())
            self.report = CanaryReport(d["sched_fifo"], d["wall_start"], d["wall_end"],
                                       d["wakeups"], d["late_max_ms"], d["late_sum_ms"],
                                       [tuple(x) for x in d["late"]], d["period_s"],
                                       d["priority"])


def contention_canary(out: Path, period: float = PERIOD_S) -> StallCanary:
    """The canary right above the daemon's control loop (module docstring): its lost time in
    a window is what everything above the daemon took from it there."""
    return StallCanary(out, period, CONTENTION_CANARY_PRIORITY)


def load_canary(out: Path, period: float = PERIOD_S) -> StallCanary:
    """The canary at SCHED_OTHER, the class of a rig that runs without real-time priorities
    (the in-process quick soak): late when the machine stops and also when other work holds
    the CPUs at that class (a busy machine), which a SCHED_FIFO canary cannot see. Judge only
    such a rig against it: at SCHED_OTHER it is late for the rig's own load too, once that
    load needs every CPU."""
    return StallCanary(out, period, 0)


class Canaries:
    """Both canaries for a ``with`` block, their reports set on exit: ``machine`` (the stall
    canary, ``DIR/canary.json``: a stopped machine; judges the plant's and the rig's timing)
    and ``daemon`` (the contention canary, ``DIR/contention.json``: what everything above
    the daemon took from it; judges the daemon's own timing)."""

    def __init__(self, directory: Path, period: float = PERIOD_S) -> None:
        self._machine = StallCanary(Path(directory) / "canary.json", period)
        self._daemon = contention_canary(Path(directory) / "contention.json", period)
        self.machine: CanaryReport | None = None
        self.daemon: CanaryReport | None = None

    def __enter__(self) -> Canaries:
        self._machine.__enter__()
        try:
            self._daemon.__enter__()
        except BaseException:
            self._machine.__exit__(None, None, None)
            raise
        return self

    def __exit__(self, *exc) -> None:
        try:
            self._daemon.__exit__(*exc)
        finally:
            self._machine.__exit__(*exc)
            self.machine, self.daemon = self._machine.report, self._daemon.report


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())

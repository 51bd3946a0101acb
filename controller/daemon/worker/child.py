"""The solver process's main: build the controller, then answer requests until STOP.

It always solves the *newest* request it has: older ones still queued are answered as
``SKIPPED`` straight away, so after a long stall it resumes with the current state. Every
request gets exactly one answer, so the main process knows how many are outstanding and never
fills the pipe.
"""

from __future__ import annotations

import gc
import signal
import time
from typing import Any

from controller.blas_threads import single_threaded_blas
from controller.realtime import normal_priority

from .pipe import (
    K_STOP,
    RequestDecoder,
    answer_record,
    fail_record,
    readable,
    ready_record,
    request_fields,
    request_ids,
    skipped_record,
)
from .solver import apply_realtime, build_warm_controller, controller_timing, solve_one
from .spec import WorkerSpec

WORKER_GC_EVERY = 20  # answers between the solver process's young-generation collections


def busy_poll_window(t_last: float, period: float, spin: float) -> tuple[float, float]:
    """When the wait for the next request sleeps and when it spins.

    The next request is due one ``period`` after the one read at ``t_last``; the worker sleeps
    until ``spin`` before, then polls without sleeping until ``spin`` after (a sleeping process
    takes ~0.1 ms to wake on a VM).

    Args:
        t_last: monotonic s the last request was read.
        period: s between requests.
        spin: s either side of the due date.

    Returns:
        (sleep until, spin until), monotonic s.
    """
    t_next = t_last + period
    return t_next - spin, t_next + spin


class _Pacer:
    """The busy poll of ``spec.busy_poll`` (off at 0): waits for the next request as
    :func:`busy_poll_window` says, bounded either side."""

    def __init__(self, conn: Any, spin: float, period: float) -> None:
        self.conn, self.spin, self.period = conn, spin, period
        self.t_last = -1e9

    def wait(self) -> None:
        """Sleep, then spin, until a request waits or :func:`busy_poll_window`'s window ends."""
        if self.spin <= 0:
            return
        sleep_until, spin_until = busy_poll_window(self.t_last, self.period, self.spin)
        t = time.monotonic()
        if t < sleep_until:
            self.conn.poll(sleep_until - t)
        while time.monotonic() < spin_until and not self.conn.poll(0):
            pass

    def received(self) -> None:
        """Note that a request was read now: the next one is due a period later."""
        if self.spin > 0:
            self.t_last = time.monotonic()


def _newest(conn: Any, fd: int, data: bytes) -> bytes | None:
    """The newest request queued behind ``data``, each older one answered SKIPPED; None if a
    STOP came."""
    while readable(fd, 0.0):
        newer = conn.recv_bytes()
        if newer[0] == K_STOP:
            return None
        conn.send_bytes(skipped_record(*request_ids(data)))
        data = newer
    return data


def _build(conn: Any, spec: WorkerSpec) -> tuple[Any, str | None] | None:
    """The warm controller and its budget attribute, the process set up for the cycles (one
    BLAS thread, garbage collection frozen and off, real-time priority); None after sending
    FAIL."""
    try:
        normal_priority()
        ctrl, budget_attr = build_warm_controller(spec)
        single_threaded_blas()  # as the loop's process (controller/blas_threads.py)
        gc.collect()
        gc.freeze()
        gc.disable()
        apply_realtime(spec)
    except BaseException as exc:  # report why, then exit
        conn.send_bytes(fail_record(exc))
        return None
    return ctrl, budget_attr


def _serve(conn: Any, spec: WorkerSpec, ctrl: Any, budget_attr: str | None) -> None:
    """Answer requests until STOP (or the pipe closes: EOFError ends the process)."""
    inj = spec.injection
    pacer = _Pacer(conn, spec.busy_poll, spec.period)
    fd = conn.fileno()
    answered = 0
    decoder = RequestDecoder()
    while True:
        pacer.wait()
        data = conn.recv_bytes()
        pacer.received()
        if data[0] == K_STOP:
            return
        newest = _newest(conn, fd, data)
        if newest is None:
            return
        rid, s64, t, speed, budget, stall, xs = request_fields(newest)
        u, dt, cpu, status = solve_one(ctrl, budget_attr, inj, s64, t, speed, budget, xs,
                                       decoder.preview(newest), stall)
        conn.send_bytes(answer_record(rid, s64, u, dt, cpu, status))
        answered += 1
        if answered % WORKER_GC_EVERY == 0 and not readable(fd, 0.0):
            gc.collect(0)  # young generation only, between cycles


def _worker_main(conn, spec: WorkerSpec) -> None:  # pragma: no cover - runs in the child
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the parent decides when to stop
    built = _build(conn, spec)
    if built is None:
        return
    ctrl, budget_attr = built
    conn.send_bytes(ready_record(controller_timing(ctrl)))
    _serve(conn, spec, ctrl, budget_attr)
